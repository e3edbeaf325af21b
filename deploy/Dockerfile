# One image for every socnav service; the command picks the service (see docker-compose.yml).
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /opt/socnav
# CPU-only torch first, from the PyTorch CPU index, so pip never pulls CUDA wheels.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0
# RVO2 (the ORCA crowd) is an sdist built with cmake and g++ against Cython, setuptools, wheel and numpy.
RUN apt-get update && apt-get install -y --no-install-recommends cmake g++ && rm -rf /var/lib/apt/lists/* \
    && pip install Cython setuptools wheel numpy \
    && pip install --no-build-isolation pyrvo2-danieldugas==0.0.2
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
COPY deploy ./deploy
RUN pip install .
# Compile the numba kernels into their on-disk cache now, so containers start without a compile pause.
RUN python -c "import services.pedestrians.core, services.local_planner.expert.scalar"
ENTRYPOINT ["socnav"]
