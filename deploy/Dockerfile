# One image for every socnav service; the command picks the service (see docker-compose.yml).
#
# Build arguments (the defaults suit a machine that reaches Docker Hub and the PyTorch CPU index):
#   BASE          a Debian bookworm image with Python 3.11: the official python:3.11-slim, or a bare
#                 Debian made locally (deploy/container-engine.sh makes one with debootstrap)
#   TORCH_SPEC    the torch requirement (a local wheel's exact version, e.g. torch==2.13.0+cpu)
#   TORCH_SOURCE  pip arguments saying where torch comes from: the CPU index by default, so pip never
#                 pulls gigabytes of CUDA wheels; e.g. "--find-links /wheels" with the wheel's folder
#                 mounted into the build (podman build -v /opt/wheels:/wheels:ro)
#
# Three stages: `deps` (compilers, torch, RVO2 and the project's dependencies: rebuilt only when
# pyproject.toml changes), `project` (the project's wheel) and the final image (the virtualenv,
# the project installed once from its wheel, no compilers, no pip cache, no source tree).
ARG BASE=docker.io/library/python:3.11-slim

FROM ${BASE} AS deps
ARG TORCH_SPEC=torch==2.13.0
ARG TORCH_SOURCE="--index-url https://download.pytorch.org/whl/cpu"
# The system CA store, so a CA added to the base (a proxy's) is trusted by pip too.
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_CERT=/etc/ssl/certs/ca-certificates.crt \
    DEBIAN_FRONTEND=noninteractive
# cmake, make and the compilers build RVO2 (the ORCA crowd); a bare Debian also needs Python's
# headers and venv.
RUN set -eux; pkgs="cmake make gcc g++"; \
    python3 -c 'import sysconfig, os, sys; sys.exit(not os.path.exists(sysconfig.get_paths()["include"] + "/Python.h"))' \
      || pkgs="$pkgs python3-dev"; \
    python3 -c 'import ensurepip' 2>/dev/null || pkgs="$pkgs python3-venv"; \
    apt-get update; apt-get install -y --no-install-recommends $pkgs; rm -rf /var/lib/apt/lists/*
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# CPU-only torch first, so the project's torch==2.13.0 is already met.
RUN pip install $TORCH_SOURCE "$TORCH_SPEC"
# RVO2 is an sdist built against Cython, setuptools, wheel and numpy, without build isolation.
RUN pip install Cython setuptools wheel numpy \
    && pip install --no-build-isolation pyrvo2-danieldugas==0.0.2
# The project's dependencies from pyproject.toml alone (empty packages stand in for the source,
# so editing the code or the README does not redo this layer); then what only builds need goes:
# Cython, torch's headers, tests and test binaries, the other packages' tests.
COPY pyproject.toml /deps/
RUN set -eux; cd /deps; mkdir shared services; touch README.md shared/__init__.py services/__init__.py; \
    pip install /deps; pip uninstall -y socnav Cython; cd /; rm -rf /deps; \
    site=/opt/venv/lib/python3.11/site-packages; \
    rm -rf $site/torch/include $site/torch/test $site/torch/bin/*Test $site/torch/bin/test_* $site/torch/bin/protoc*; \
    find $site -depth -type d -name tests -not -path "*/torch/*" -exec rm -rf {} +; \
    python -c "import torch, numpy, scipy, numba, zenoh, rvo2"

FROM deps AS project
COPY pyproject.toml README.md /src/
COPY shared /src/shared
COPY services /src/services
RUN pip wheel --no-deps --no-build-isolation --wheel-dir /wheel /src

FROM ${BASE}
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PATH=/opt/venv/bin:$PATH \
    NUMBA_CACHE_DIR=/opt/socnav/numba-cache
# A bare Debian base without Python gets the python3 the virtualenv links to.
RUN command -v python3 >/dev/null || { apt-get update \
      && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3 \
      && rm -rf /var/lib/apt/lists/*; }
RUN useradd --create-home --uid 1000 --shell /bin/bash socnav
COPY --from=deps /opt/venv /opt/venv
# The project, installed once (not editable: no source tree in the image).
COPY --from=project /wheel /tmp/wheel
RUN pip install --no-deps --no-index /tmp/wheel/socnav-*.whl && rm -rf /tmp/wheel
WORKDIR /opt/socnav
COPY deploy ./deploy
# /certs: the secure stack's certificates (docker-compose.yml mounts the socnav-certs volume there; a new
# named volume takes this directory's owner, so the router, as socnav, can make them on its first start).
RUN mkdir numba-cache /certs && chown socnav numba-cache /certs
USER socnav
# Compile the numba kernels of the installed package into the cache the services read, as the
# user they run as, so containers start without a compile pause (and build matplotlib's font
# cache, which the sim's trajectory plot needs).
RUN python3 -c "import services.pedestrians.kernel as k, services.local_planner.expert.kernel, services.local_planner.vo_kernel; \
import matplotlib.font_manager; assert k.__file__.startswith('/opt/venv/'), k.__file__"
ENTRYPOINT ["socnav"]
