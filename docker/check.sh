#!/usr/bin/env bash
# Build the images and run compose.yaml's stack end to end on this host (docker/README.md):
#   docker/check.sh [CLIP]        CLIP: a small real clip (default ../shared/data/clips/skate.mp4)
# - a Docker daemon: the one DOCKER_HOST (or the default socket) answers on, else one started here in a temp folder
#   (`dockerd --bridge=none --iptables=false`), stopped and removed at the end, images and all;
# - the base image: BASE if given, else bt-base:bookworm, made with debootstrap when missing (no registry here);
# - the API, worker and store stand-in images, built with the builder's pip index and CA bundle as build secrets;
# - the stack of compose.yaml + compose.offline.yaml (its stand-ins for the public images), driven over HTTP by check_stack.py;
# - the GPU worker image's torch: its CUDA build, and the worker starting on the cpu queue.
# Prints each step's time and the image sizes; exits non-zero on any failure. Removes the stack and its volumes.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(dirname "$here")
clip=${1:-$root/../shared/data/clips/skate.mp4}
[ -f "$clip" ] || { echo "error: no clip at $clip: give a small mp4 as the first argument" >&2; exit 2; }
clip=$(cd "$(dirname "$clip")" && pwd)/$(basename "$clip")
work=$(mktemp -d /tmp/bt-docker-check.XXXXXX)
project=btcheck
started_daemon=
t_all=$(date +%s)
declare -a times=()

timed() {  # timed NAME CMD...: run CMD, record its wall time
    local name=$1 t0; shift; t0=$(date +%s.%N)
    echo "-- $name ..."
    "$@"
    times+=("$(printf '%7.1f s  %s' "$(echo "$(date +%s.%N) - $t0" | bc)" "$name")")
}

compose_cmd() {
    if docker compose version >/dev/null 2>&1; then echo "docker compose"
    elif command -v docker-compose >/dev/null; then echo "docker-compose"
    else echo "error: neither 'docker compose' nor docker-compose is installed (apt-get install docker-compose)" >&2
        return 1; fi
}

cleanup() {
    local rc=$?
    if [ -n "${compose:-}" ]; then $compose down -v --remove-orphans >/dev/null 2>&1 || true; fi
    if [ -n "$started_daemon" ]; then
        kill "$(cat "$work/docker.pid")" 2>/dev/null || true
        for _ in $(seq 30); do [ -e "$work/docker.pid" ] || break; sleep 1; done
        for m in "$work"/exec/netns/*; do umount "$m" 2>/dev/null || true; done  # dockerd leaves this mounted
    fi
    rm -rf "$work" 2>/dev/null || true
    [ $rc -eq 0 ] && echo "docker check passed in $(( $(date +%s) - t_all )) s" || echo "docker check FAILED (exit $rc)" >&2
    exit $rc
}
trap cleanup EXIT

start_daemon() {
    command -v dockerd >/dev/null || { echo "error: no Docker daemon answers and dockerd is not installed" \
        "(apt-get install docker.io)" >&2; return 1; }
    export DOCKER_HOST=unix://$work/docker.sock
    dockerd --data-root "$work/data" --exec-root "$work/exec" --host "$DOCKER_HOST" --pidfile "$work/docker.pid" \
        --bridge=none --iptables=false >"$work/dockerd.log" 2>&1 &
    started_daemon=1
    for _ in $(seq 60); do docker info >/dev/null 2>&1 && return 0; sleep 1; done
    echo "error: dockerd did not start:" >&2; tail -20 "$work/dockerd.log" >&2; return 1
}
docker info >/dev/null 2>&1 || timed "start a Docker daemon in $work" start_daemon

# BuildKit: buildx where the CLI has it, else Docker 20.10's own CLI with DOCKER_BUILDKIT=1
build=
for cli in docker /usr/bin/docker; do
    if "$cli" buildx version >/dev/null 2>&1; then build="$cli buildx build --load"; break; fi
    major=$("$cli" version --format '{{.Client.Version}}' 2>/dev/null | cut -d. -f1 || true)
    if [ -n "$major" ] && [ "$major" -lt 23 ]; then build="env DOCKER_BUILDKIT=1 $cli build"; break; fi
done
[ -n "$build" ] || { echo "error: no docker CLI here builds with BuildKit (install docker-buildx)" >&2; exit 1; }

base=${BASE:-bt-base:bookworm}
make_base() {
    command -v debootstrap >/dev/null || { echo "error: $base is missing and debootstrap is not installed" >&2; return 1; }
    debootstrap --variant=minbase bookworm "$work/rootfs" "${DEBIAN_MIRROR:-http://deb.debian.org/debian}" \
        >"$work/debootstrap.log" 2>&1 || { tail -20 "$work/debootstrap.log" >&2; return 1; }
    tar -C "$work/rootfs" -c . | docker import - "$base" >/dev/null
    rm -rf "$work/rootfs"
}
docker image inspect "$base" >/dev/null 2>&1 || timed "base image $base (debootstrap + docker import)" make_base

# the builder's own pip configuration, as build secrets: its index (if any) and CA bundle, never in a layer
cert=${PIP_CERT:-$(pip config get global.cert 2>/dev/null || true)}
[ -f "$cert" ] || cert=/etc/ssl/certs/ca-certificates.crt
index=${PIP_INDEX_URL:-$(pip config get global.index-url 2>/dev/null || true)}
{ printf '[global]\ncert = /run/secrets/pipcert\n'; [ -z "$index" ] || printf 'index-url = %s\n' "$index"; } >"$work/pip.conf"
secrets=(--secret "id=pipconf,src=$work/pip.conf" --secret "id=pipcert,src=$cert")
for image in api worker stores; do
    timed "build bullettime-$image" $build --network host "${secrets[@]}" --build-arg "BASE=$base" \
        -f "$here/Dockerfile.$image" -t "bullettime-$image" "$root" -q
done

check_gpu_image() {  # the GPU image's torch and its CUDA build; the worker starts and registers on the cpu queue
    docker run --rm --network host bullettime-worker python -c \
        "import torch; assert torch.version.cuda, 'not a CUDA build'; print('   torch', torch.__version__, 'CUDA', torch.version.cuda, 'GPU here:', torch.cuda.is_available())"
}
timed "worker image: torch and its CUDA build" check_gpu_image

compose="$(compose_cmd) -p $project -f $here/compose.yaml -f $here/compose.offline.yaml"
$compose down -v --remove-orphans >/dev/null 2>&1 || true  # a stack left by an interrupted check
for port in 8000; do
    if (echo >"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then
        echo "error: port $port is taken on this host; the stack publishes it" >&2; exit 1; fi
done
python3 "$here/check_stack.py" --compose "$compose" --clip "$clip"

echo; echo "image sizes:"
for image in "$base" bullettime-api bullettime-worker bullettime-stores; do
    printf '  %-22s %6.0f MB\n' "$image" "$(echo "$(docker image inspect -f '{{.Size}}' "$image") / 1000000" | bc -l)"
done
echo "build and image step times:"; printf '  %s\n' "${times[@]}"
