#!/usr/bin/env bash
# Build fapc-server:cpu (and the nginx proxy image) on a machine that cannot pull from
# Docker Hub or download.pytorch.org but reaches a Debian mirror and PyPI (or has the
# wheels on disk). Run from anywhere, as a user that may run docker (and debootstrap:
# root or sudo):
#
#   docker/build_offline.sh            # base image (once), wheelhouse, fapc-server:cpu, proxy
#   docker/build_offline.sh base       # only the debootstrap base image
#   docker/build_offline.sh wheels     # only the wheelhouse docker/wheels/
#   docker/build_offline.sh server     # only fapc-server:cpu (needs base + wheels)
#   docker/build_offline.sh proxy      # only the nginx proxy image (needs base)
#
# 1. base: debootstrap bookworm (minbase + python3, python3-venv, python-is-python3,
#    ca-certificates) -> `docker import` as $BASE_IMAGE. It stands in for python:3.11-slim
#    (the same Debian release and Python 3.11). Skipped when the image exists.
# 2. wheels: `pip download` on this machine of torch ($TORCH_SPEC, the CPU wheel; pip's
#    find-links, e.g. /opt/wheels, may hold it), the project's dependencies and its build
#    requirements into docker/wheels/ (git-ignored; the image build copies the folder).
# 3. server: `docker build --network host` of docker/Dockerfile with
#    PYTHON_IMAGE=$BASE_IMAGE and PIP_NO_INDEX=1, so pip inside the build installs only
#    from docker/wheels/ (no index, no certificates needed); apt (runtime libraries) uses
#    the Debian mirror through the host network.
# 4. proxy: docker/Dockerfile.nginx FROM $BASE_IMAGE with Debian's nginx, as $PROXY_IMAGE.
#
# Settings (environment): BASE_IMAGE, SERVER_IMAGE, PROXY_IMAGE, DEBIAN_MIRROR, SUITE,
# TORCH_SPEC, PYTHON (the interpreter whose pip downloads the wheels; default
# /usr/bin/python3, Debian's: it must be the image's Python version to the last digit,
# because dependencies carry markers such as redis' `python_full_version < "3.11.3"`),
# ROOTFS_DIR (scratch folder of debootstrap).
set -euo pipefail

HERE="$(cd "$(dirname "$0")" && pwd)"
ROOT="$(dirname "$HERE")"
BASE_IMAGE="${BASE_IMAGE:-fapc-base/python:3.11-bookworm}"
SERVER_IMAGE="${SERVER_IMAGE:-fapc-server:cpu}"
PROXY_IMAGE="${PROXY_IMAGE:-fapc-proxy:nginx}"
DEBIAN_MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
SUITE="${SUITE:-bookworm}"
TORCH_SPEC="${TORCH_SPEC:-torch==2.13.0}"
PYTHON="${PYTHON:-/usr/bin/python3}"
WHEELS="$HERE/wheels"

log() { echo "[build_offline] $*" >&2; }

as_root() {
    if [ "$(id -u)" = 0 ]; then "$@"; else sudo "$@"; fi
}

build_base() {
    if docker image inspect "$BASE_IMAGE" >/dev/null 2>&1; then
        log "base image $BASE_IMAGE exists; skipped (docker rmi it to rebuild)"
        return
    fi
    command -v debootstrap >/dev/null || { log "debootstrap missing (apt-get install debootstrap)"; exit 1; }
    local rootfs="${ROOTFS_DIR:-$(mktemp -d /tmp/fapc-rootfs.XXXXXX)}"
    log "debootstrap $SUITE into $rootfs"
    as_root debootstrap --variant=minbase \
        --include=python3,python3-venv,python-is-python3,ca-certificates \
        "$SUITE" "$rootfs" "$DEBIAN_MIRROR"
    # what python:3.11-slim leaves out too: apt lists and caches, docs, man pages
    as_root rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/*.bin \
        "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/*
    log "import as $BASE_IMAGE"
    as_root tar -C "$rootfs" -c . | docker import \
        --change 'ENV LANG=C.UTF-8' \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'CMD ["python3"]' \
        --message "debootstrap $SUITE minbase + python3 (docker/build_offline.sh)" \
        - "$BASE_IMAGE" >/dev/null
    as_root rm -rf "$rootfs"
    docker run --rm "$BASE_IMAGE" python --version >&2
}

check_python() {
    local here image
    here="$("$PYTHON" -c 'import platform; print(platform.python_version())')"
    image="$(docker run --rm "$BASE_IMAGE" python -c 'import platform; print(platform.python_version())')"
    if [ "$here" != "$image" ]; then
        log "PYTHON=$PYTHON is Python $here but $BASE_IMAGE has $image: the wheelhouse would" \
            "follow the wrong environment markers; set PYTHON to a Python $image"
        exit 1
    fi
}

build_wheels() {
    docker image inspect "$BASE_IMAGE" >/dev/null || { log "no $BASE_IMAGE: run '$0 base'"; exit 1; }
    check_python
    mkdir -p "$WHEELS"
    log "pip download into $WHEELS ($TORCH_SPEC, the project's dependencies, build requirements)"
    # The project's own dependencies come from pyproject.toml through `pip download .`
    # (with the onnxruntime extra the CPU image installs)
    # (pip builds its metadata; the project itself is not saved as an archive).
    "$PYTHON" -m pip download --quiet --dest "$WHEELS" --only-binary=:all: \
        "$TORCH_SPEC" "$ROOT[onnxruntime]" "setuptools>=68" wheel
    rm -f "$WHEELS"/fapc-*
    log "wheelhouse: $(find "$WHEELS" -name '*.whl' | wc -l) wheels, $(du -sh "$WHEELS" | cut -f1)"
}

build_server() {
    docker image inspect "$BASE_IMAGE" >/dev/null || { log "no $BASE_IMAGE: run '$0 base'"; exit 1; }
    find "$WHEELS" -name 'torch-*.whl' | grep -q . || { log "no torch wheel: run '$0 wheels'"; exit 1; }
    log "docker build $SERVER_IMAGE"
    local start=$SECONDS
    docker build --network host -f "$HERE/Dockerfile" \
        --build-arg PYTHON_IMAGE="$BASE_IMAGE" \
        --build-arg PIP_NO_INDEX=1 \
        --build-arg TORCH_SPEC="$TORCH_SPEC" \
        -t "$SERVER_IMAGE" "$ROOT"
    log "built $SERVER_IMAGE in $((SECONDS - start)) s;" \
        "size $(docker image inspect -f '{{.Size}}' "$SERVER_IMAGE" | numfmt --to=iec)"
}

build_proxy() {
    docker image inspect "$BASE_IMAGE" >/dev/null || { log "no $BASE_IMAGE: run '$0 base'"; exit 1; }
    log "docker build $PROXY_IMAGE"
    docker build --network host -f "$HERE/Dockerfile.nginx" \
        --build-arg BASE_IMAGE="$BASE_IMAGE" -t "$PROXY_IMAGE" "$HERE"
}

main() {
    local step="${1:-all}"
    case "$step" in
        base) build_base ;;
        wheels) build_wheels ;;
        server) build_server ;;
        proxy) build_proxy ;;
        all) build_base; build_wheels; build_server; build_proxy ;;
        *) log "unknown step '$step' (base, wheels, server, proxy, all)"; exit 2 ;;
    esac
}

main "$@"
