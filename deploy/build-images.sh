#!/usr/bin/env bash
# Builds the gyro images without pulling anything: gyro-server:TAG, gyroctl:TAG and
# gyro-prometheus:TAG, each `FROM scratch` with one binary built (or found) on this machine,
# exactly the shared libraries `ldd` lists for it, the dynamic loader, a non-root user (gyro,
# uid 10001) and, for gyro-server, a /data volume and a HEALTHCHECK (`gyro-server health`).
#
#   deploy/build-images.sh [--tag TAG] [--build] [--no-prometheus]
#
#   --tag TAG        image tag (default: local, or $GYRO_TAG)
#   --build          run `cargo build --release -p gyro-server -p gyroctl` first (otherwise the
#                    binaries must already be in target/release, or $CARGO_TARGET_DIR/release)
#   --no-prometheus  skip the Prometheus image
#
# The Prometheus binary is /usr/bin/prometheus if installed, otherwise it is extracted from
# Debian's prometheus package (`apt-get download` + `dpkg-deb -x` into target/deploy/; nothing
# is installed). With a registry, deploy/Dockerfile builds gyro-server and gyroctl instead.
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$(pwd)

tag=${GYRO_TAG:-local}
build=0
prometheus=1
while [ $# -gt 0 ]; do
    case "$1" in
        --tag) tag=$2; shift 2 ;;
        --build) build=1; shift ;;
        --no-prometheus) prometheus=0; shift ;;
        -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
        *) echo "unknown option: $1" >&2; exit 2 ;;
    esac
done

target_dir=${CARGO_TARGET_DIR:-$repo/target}
work=$target_dir/deploy
mkdir -p "$work"

if [ "$build" = 1 ]; then
    cargo build --release -p gyro-server -p gyroctl
fi
for b in gyro-server gyroctl; do
    if [ ! -x "$target_dir/release/$b" ]; then
        echo "error: $target_dir/release/$b is missing; run with --build or cargo build --release -p gyro-server -p gyroctl" >&2
        exit 1
    fi
done

revision=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)

# new_context NAME: an empty build context with the base files of every image.
new_context() {
    local ctx=$work/ctx-$1
    rm -rf "$ctx"
    mkdir -p "$ctx/rootfs/etc" "$ctx/data"
    mkdir -m 1777 "$ctx/rootfs/tmp"
    chmod 1777 "$ctx/rootfs/tmp"
    printf 'root:x:0:0:root:/root:/sbin/nologin\ngyro:x:10001:10001:gyro:/data:/sbin/nologin\n' \
        >"$ctx/rootfs/etc/passwd"
    printf 'root:x:0:\ngyro:x:10001:\n' >"$ctx/rootfs/etc/group"
    printf 'hosts: files dns\n' >"$ctx/rootfs/etc/nsswitch.conf"
    echo "$ctx"
}

# add_binary CTX SOURCE DEST: the binary (debug info stripped) and every library ldd lists, at
# the paths ldd reports (the loader included), dereferenced.
add_binary() {
    local ctx=$1 src=$2 dest=$3
    install -D -m 0755 "$src" "$ctx/rootfs$dest"
    strip --strip-debug "$ctx/rootfs$dest" 2>/dev/null || true
    local out
    if ! out=$(ldd "$src" 2>&1); then
        case "$out" in
            *"not a dynamic executable"*|*"statically linked"*) return 0 ;;
            *) echo "error: ldd $src: $out" >&2; exit 1 ;;
        esac
    fi
    if grep -q "not found" <<<"$out"; then
        echo "error: ldd $src: $out" >&2
        exit 1
    fi
    local lib
    for lib in $(awk '$2 == "=>" && $3 ~ /^\// { print $3 } $1 ~ /^\// { print $1 }' <<<"$out" | sort -u); do
        install -D -m 0755 "$(readlink -f "$lib")" "$ctx/rootfs$lib"
    done
}

build_image() { # NAME DOCKERFILE CTX
    if ! docker build \
        --label "org.opencontainers.image.revision=$revision" \
        --label "org.opencontainers.image.title=$1" \
        -t "$1:$tag" -f "$2" "$3" >"$work/build-$1.log" 2>&1; then
        cat "$work/build-$1.log" >&2
        echo "error: docker build of $1:$tag failed" >&2
        exit 1
    fi
    printf '%-22s %s\n' "$1:$tag" "$(docker image inspect -f '{{.Size}}' "$1:$tag" | awk '{ printf "%.1f MB", $1 / 1e6 }')"
}

ctx=$(new_context gyro-server)
add_binary "$ctx" "$target_dir/release/gyro-server" /usr/local/bin/gyro-server
build_image gyro-server deploy/scratch/gyro-server.Dockerfile "$ctx"

ctx=$(new_context gyroctl)
add_binary "$ctx" "$target_dir/release/gyroctl" /usr/local/bin/gyroctl
build_image gyroctl deploy/scratch/gyroctl.Dockerfile "$ctx"

if [ "$prometheus" = 1 ]; then
    prom=$(command -v prometheus || true)
    if [ -z "$prom" ]; then
        prom=$work/prometheus-deb/usr/bin/prometheus
        if [ ! -x "$prom" ]; then
            echo "extracting Debian's prometheus package into $work/prometheus-deb"
            (
                cd "$work"
                rm -f prometheus_*.deb
                apt-get download prometheus >/dev/null 2>&1 ||
                    { apt-get update >/dev/null && apt-get download prometheus >/dev/null; }
                rm -rf prometheus-deb
                dpkg-deb -x prometheus_*.deb prometheus-deb
            )
        fi
    fi
    ctx=$(new_context prometheus)
    add_binary "$ctx" "$prom" /bin/prometheus
    install -D -m 0644 deploy/prometheus/prometheus.yml "$ctx/rootfs/etc/prometheus/prometheus.yml"
    build_image gyro-prometheus deploy/scratch/prometheus.Dockerfile "$ctx"
fi
