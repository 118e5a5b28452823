#!/usr/bin/env bash
# Regenerates the checked-in Python gRPC stubs of gyro_client (gyro_client/_proto/) from the
# repository's .proto files (proto/proto/gyro/{sim,learner}/v1/*.proto) with grpcio-tools, pinned
# to the version in pyproject.toml's `dev` extra so the output is reproducible byte for byte.
#
#   client/python/generate_stubs.sh           rewrite gyro_client/_proto/
#   client/python/generate_stubs.sh --check   regenerate into a temp dir and diff; exit 1 if the
#                                             checked-in stubs are stale (CI runs this)
#
# PYTHON (default: python3) must have that grpcio-tools installed:
#   pip install "./client/python[dev]"   (or: pip install grpcio-tools==VERSION)
#
# protoc writes `from gyro.sim.v1 import sim_pb2` into the *_grpc.py files; those imports are
# rewritten to package-relative ones (`from . import sim_pb2`) so the stubs live inside the
# gyro_client package and never clash with another copy of the protos on sys.path.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
proto_root="$repo/proto/proto"
python="${PYTHON:-python3}"
check=0
case "${1:-}" in
    --check) check=1 ;;
    "") ;;
    *) echo "usage: $0 [--check]" >&2; exit 2 ;;
esac

# The pin: the one line `"grpcio-tools==X.Y.Z"` of pyproject.toml.
pin="$(sed -n 's/.*"grpcio-tools==\([0-9.]*\)".*/\1/p' "$here/pyproject.toml")"
[ -n "$pin" ] || { echo "no grpcio-tools==VERSION pin found in $here/pyproject.toml" >&2; exit 2; }
have="$("$python" -c 'import importlib.metadata as m; print(m.version("grpcio-tools"))' 2>/dev/null || true)"
if [ "$have" != "$pin" ]; then
    echo "$python has grpcio-tools '${have:-none}', the stubs are generated with $pin:" >&2
    echo "  $python -m pip install grpcio-tools==$pin" >&2
    exit 2
fi

out="$(mktemp -d)"
trap 'rm -rf "$out"' EXIT
gen="$out/_proto"
mkdir -p "$gen"
protos=(gyro/sim/v1/sim.proto gyro/learner/v1/learner.proto)
(cd "$proto_root" && "$python" -m grpc_tools.protoc -I . \
    --python_out="$gen" --pyi_out="$gen" --grpc_python_out="$gen" "${protos[@]}")

# Package-relative imports and package markers.
for f in "$gen"/gyro/*/v1/*_grpc.py; do
    sed -i -E 's/^from gyro\.[a-z]+\.v1 import ([a-z_]+_pb2) as /from . import \1 as /' "$f"
done
cat > "$gen/__init__.py" <<'PY'
"""Generated gRPC stubs of gyro.sim.v1 and gyro.learner.v1 (client/python/generate_stubs.sh).

Do not edit: regenerate with `client/python/generate_stubs.sh`; CI checks they are current.
"""
PY
for d in gyro gyro/sim gyro/learner gyro/sim/v1 gyro/learner/v1; do
    echo '"""Generated package (client/python/generate_stubs.sh); do not edit."""' > "$gen/$d/__init__.py"
done
if grep -rn "^from gyro\.\|^import gyro\." "$gen" >/dev/null; then
    echo "absolute gyro.* imports left in the generated stubs:" >&2
    grep -rn "^from gyro\.\|^import gyro\." "$gen" >&2
    exit 1
fi

dest="$here/gyro_client/_proto"
if [ "$check" = 1 ]; then
    if diff -r -x __pycache__ "$gen" "$dest"; then
        echo "gyro_client/_proto is current (grpcio-tools $pin)"
    else
        echo "gyro_client/_proto is stale: run client/python/generate_stubs.sh" >&2
        exit 1
    fi
else
    rm -rf "$dest"
    cp -r "$gen" "$dest"
    echo "wrote $dest (grpcio-tools $pin)"
fi
