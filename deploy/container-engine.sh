#!/usr/bin/env bash
# The container engine for socnav's compose stack (docker-compose.yml): find one, prepare one on a
# fresh Debian-like machine, and build the image with it.
#
#   deploy/container-engine.sh prepare   make sure an engine and its compose tool work (idempotent;
#                                        about a second when already done). Docker is used as it is
#                                        when its daemon answers and `docker compose` works; else
#                                        podman is installed and configured (needs root and apt):
#                                        apt podman runc debootstrap iptables, pip podman-compose 1.6,
#                                        a containers.conf drop-in, and a local Debian base image when
#                                        Docker Hub cannot be reached
#   deploy/container-engine.sh env       print engine=... and compose=... (the command line to use);
#                                        exit 1 with the reason when there is no usable engine
#   deploy/container-engine.sh build     build socnav:latest with the engine and the build arguments
#                                        this machine needs (the local base when there is one; the
#                                        torch CPU wheel from pip's find-links folder when it holds it)
#
# SOCNAV_ENGINE=docker|podman picks the engine instead of the first that works.
set -euo pipefail
cd "$(dirname "$0")/.."

PY="${PYTHON:-python3}"
IMAGE="socnav:latest"
DEFAULT_BASE="docker.io/library/python:3.11-slim"
LOCAL_BASE="localhost/socnav-base:bookworm"
PODMAN_COMPOSE="podman-compose>=1.6,<1.7"
DROP_IN=/etc/containers/containers.conf.d/50-socnav.conf

log() { echo "container-engine: $*" >&2; }
trap 'log "failed (status $?) at line $LINENO: $BASH_COMMAND"' ERR

docker_ok() {
  [[ "${SOCNAV_ENGINE:-docker}" == docker ]] && command -v docker >/dev/null \
    && timeout 20 docker info >/dev/null 2>&1 && timeout 20 docker compose version >/dev/null 2>&1
}

# The podman-compose command line, if one of version 1.6 or later is there (Debian's 1.0.3 ignores
# --abort-on-container-exit and hangs).
podman_compose() {
  local cmd version
  for cmd in "podman-compose" "$PY -m podman_compose"; do
    version=$($cmd --version 2>/dev/null | sed -n 's/^podman-compose version \([0-9.]*\).*/\1/p' | head -1) || true
    if [[ -n "$version" ]] && printf '1.6\n%s\n' "$version" | sort -V -C; then
      echo "$cmd"; return 0
    fi
  done
  return 1
}

podman_ok() {
  [[ "${SOCNAV_ENGINE:-podman}" == podman ]] && command -v podman >/dev/null && podman_compose >/dev/null \
    && timeout 60 podman info >/dev/null 2>&1
}

# podman's settings for this kind of machine: runc (crun refuses a hybrid cgroup layout), cgroupfs and
# a file event log (no systemd), and ulimits every container can set (nofile at the hard limit).
drop_in_text() {
  local nofile; nofile=$(ulimit -Hn)
  [[ "$nofile" == unlimited ]] && nofile=1048576
  cat <<EOF
# Written by socnav's deploy/container-engine.sh prepare.
[containers]
default_ulimits = ["nofile=$nofile:$nofile", "nproc=32768:32768"]

[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
EOF
}

# A Debian bookworm base with python3 and venv, made by debootstrap from the mirror apt uses, with
# this machine's added CA certificates (so pip inside a build trusts a proxy's CA).
make_local_base() {
  local mirror rootfs
  mirror=$(cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources 2>/dev/null \
    | grep -v '^[[:space:]]*#' | grep -o -E 'https?://[^ ]+/debian/?' | grep -v -- '-security' | head -1 || true)
  mirror=${mirror:-http://deb.debian.org/debian}
  rootfs=$(mktemp -d /var/tmp/socnav-rootfs.XXXXXX)
  log "making $LOCAL_BASE with debootstrap from $mirror"
  debootstrap --variant=minbase --include=ca-certificates,python3,python3-venv bookworm "$rootfs" "$mirror" \
    >"$rootfs.log" 2>&1 || { tail -20 "$rootfs.log" >&2; rm -rf "$rootfs"; return 1; }
  if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null; then
    cp /usr/local/share/ca-certificates/*.crt "$rootfs/usr/local/share/ca-certificates/"
    chroot "$rootfs" update-ca-certificates >/dev/null 2>&1
  fi
  rm -rf "$rootfs"/var/cache/apt/* "$rootfs"/var/lib/apt/lists/* "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/*
  tar -C "$rootfs" -c . | podman import -q --change 'CMD ["/bin/bash"]' - "$LOCAL_BASE" >/dev/null
  rm -rf "$rootfs" "$rootfs.log"
}

prepare_podman() {
  local missing=() pkg
  for pkg in podman runc debootstrap iptables; do command -v "$pkg" >/dev/null || missing+=("$pkg"); done
  if ((${#missing[@]})) || ! podman_compose >/dev/null || [[ "$(cat "$DROP_IN" 2>/dev/null)" != "$(drop_in_text)" ]]; then
    [[ $(id -u) == 0 ]] || { log "podman needs installing or configuring, which needs root"; return 1; }
  fi
  if ((${#missing[@]})); then
    log "apt-get install ${missing[*]}"
    command -v apt-get >/dev/null || { log "no apt-get: install podman, runc, debootstrap and iptables"; return 1; }
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman runc debootstrap iptables >/dev/null
  fi
  if ! podman_compose >/dev/null; then
    log "pip install $PODMAN_COMPOSE"
    "$PY" -m pip install -q "$PODMAN_COMPOSE"
  fi
  if [[ "$(cat "$DROP_IN" 2>/dev/null)" != "$(drop_in_text)" ]]; then
    log "writing $DROP_IN"
    mkdir -p "$(dirname "$DROP_IN")"
    drop_in_text >"$DROP_IN"
  fi
  timeout 60 podman info >/dev/null
  if ! podman image exists "$DEFAULT_BASE" && ! podman image exists "$LOCAL_BASE"; then
    timeout 300 podman pull -q "$DEFAULT_BASE" >/dev/null 2>&1 || make_local_base
  fi
}

cmd_env() {
  if docker_ok; then
    echo "engine=docker"; echo "compose=docker compose"
  elif podman_ok; then
    echo "engine=podman"; echo "compose=$(podman_compose)"
  else
    log "no usable engine: neither a docker daemon with 'docker compose' nor podman with podman-compose 1.6+" \
        "(deploy/container-engine.sh prepare installs podman on a Debian-like machine, as root)"
    return 1
  fi
}

cmd_prepare() {
  local start=$SECONDS
  if docker_ok; then
    log "docker is ready"
  else
    prepare_podman
    log "podman is ready ($(podman --version | cut -d' ' -f3), $(podman_compose))"
  fi
  log "prepared in $((SECONDS - start)) s"
}

# The torch wheel of pyproject.toml's version for CPU, in pip's find-links folder (pip config list or
# PIP_FIND_LINKS), so the build installs it from there instead of downloading.
local_torch_wheel() {
  local version dir
  version=$(sed -n 's/.*"torch==\([^"]*\)".*/\1/p' pyproject.toml | head -1)
  for dir in ${PIP_FIND_LINKS:-} $("$PY" -m pip config list 2>/dev/null | sed -n "s/.*find-links='\([^']*\)'/\1/p"); do
    dir=${dir#file://}
    compgen -G "$dir/torch-$version+cpu-cp311-cp311-*.whl" >/dev/null && { echo "$dir torch==$version+cpu"; return 0; }
  done
  return 1
}

cmd_build() {
  local engine args=() wheel
  engine=$(cmd_env | sed -n 's/^engine=//p')
  if [[ $engine == podman ]] && ! podman image exists "$DEFAULT_BASE" && podman image exists "$LOCAL_BASE"; then
    args+=(--build-arg "BASE=$LOCAL_BASE")
  fi
  if wheel=$(local_torch_wheel); then
    if [[ $engine == podman ]]; then
      args+=(-v "${wheel% *}:/wheels:ro" --build-arg "TORCH_SPEC=${wheel#* }" --build-arg "TORCH_SOURCE=--find-links /wheels")
    else
      log "docker build cannot mount ${wheel% *}: torch comes from the CPU index"
    fi
  fi
  log "$engine build -t $IMAGE ${args[*]}"
  "$engine" build -f deploy/Dockerfile -t "$IMAGE" "${args[@]}" .
}

case "${1:-prepare}" in
  prepare) cmd_prepare ;;
  env) cmd_env ;;
  build) cmd_build ;;
  *) echo "usage: $0 [prepare|env|build]" >&2; exit 2 ;;
esac
