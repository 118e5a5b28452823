#!/usr/bin/env bash
# The learner's update speed against the official JAX TRQAM / QAM agents, side by side (issue 18).
#
# Usage: scripts/bench_jax_reference.sh TRQAM_CODE_DIR [--algos trqam,qam[,td3,sac]]
#            [--sizes 64x2:2,128x2:2,256x3:2,512x4:10] [--rounds 3] [--seconds 5]
#            [--bin target/release/gyro-server] [--venv DIR] [--json FILE]
#
# td3 and sac are timed against CleanRL-style JAX updates (scripts/jax_cleanrl_bench.py: one
# jitted function per update, twin critics; the size's critic count is ignored for them).
#
# TRQAM_CODE_DIR is a checkout of the public TRQAM repository (its agents/ and utils/; it is not
# part of this repository). The script makes a venv from PyPI (jax 0.10.2, flax 0.12.8, optax
# 0.2.9, ml_collections; nothing else is fetched at run time), then for every round, algorithm
# and size runs the JAX agent (scripts/jax_reference_bench.py: its `update` on random batches
# after JIT warm-up, block_until_ready per update) and `gyro-server bench learner` with the same
# network, critics and batch, one after the other, so the two see the same machine minute.
# Prints a Markdown table (median and range over rounds, ours / JAX); --json FILE keeps every
# sample. Both use all cores as they choose (XLA's thread pool; our per-update threads).
set -euo pipefail
cd "$(dirname "$0")/.."

code=${1:-}
if [ -z "$code" ] || [ ! -f "$code/agents/trqam.py" ]; then
    echo "usage: $0 TRQAM_CODE_DIR [options]  (TRQAM_CODE_DIR/agents/trqam.py must exist)" >&2
    exit 2
fi
shift
algos=trqam,qam sizes=64x2:2,128x2:2,256x3:2,512x4:10 rounds=3 seconds=5
bin=target/release/gyro-server venv=${XDG_CACHE_HOME:-$HOME/.cache}/gyro-jax-reference json=""
while [ $# -gt 0 ]; do
    case "$1" in
        --algos) algos=$2; shift 2 ;;
        --sizes) sizes=$2; shift 2 ;;
        --rounds) rounds=$2; shift 2 ;;
        --seconds) seconds=$2; shift 2 ;;
        --bin) bin=$2; shift 2 ;;
        --venv) venv=$2; shift 2 ;;
        --json) json=$2; shift 2 ;;
        *) echo "unknown option $1" >&2; exit 2 ;;
    esac
done
[ -x "$bin" ] || { echo "no $bin: cargo build --release -p gyro-server" >&2; exit 2; }

pins="jax==0.10.2 jaxlib==0.10.2 flax==0.12.8 optax==0.2.9 ml_collections"
if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c 'import jax, flax, optax, ml_collections
assert jax.__version__ == "0.10.2"' 2>/dev/null; then
    echo "== venv $venv: $pins (PyPI)" >&2
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q --upgrade pip
    # shellcheck disable=SC2086
    "$venv/bin/pip" install -q $pins
fi

samples=$(mktemp)
trap 'rm -f "$samples"' EXIT
for round in $(seq 1 "$rounds"); do
    for algo in ${algos//,/ }; do
        for size in ${sizes//,/ }; do
            hidden=${size%%:*} critics=${size##*:}
            echo "== round $round: $algo $hidden, $critics critics" >&2
            ensemble=(--critics "$critics") cleanrl=false
            if [ "$algo" = td3 ] || [ "$algo" = sac ]; then
                critics=2 ensemble=() cleanrl=true
            fi
            if $cleanrl; then
                "$venv/bin/python" scripts/jax_cleanrl_bench.py --algo "$algo" --hidden "$hidden" \
                    --seconds "$seconds" --json
            else
                "$venv/bin/python" scripts/jax_reference_bench.py --code "$code" --algo "$algo" \
                    --hidden "$hidden" --critics "$critics" --seconds "$seconds" --json
            fi |
                python3 -c 'import json,sys; d=json.loads(sys.stdin.read()); d.update(round=int(sys.argv[1]), critics=int(sys.argv[2])); print(json.dumps(d))' "$round" "$critics" >>"$samples"
            "$bin" bench learner --algo "$algo" --hidden "$hidden" "${ensemble[@]}" \
                --batch 256 --seconds "$seconds" --json 2>/dev/null |
                python3 -c 'import json,sys; d=json.loads(sys.stdin.read()); d.update(impl="gyro", algo=sys.argv[2], hidden=sys.argv[3], critics=int(sys.argv[4]), round=int(sys.argv[1])); print(json.dumps(d))' \
                    "$round" "$algo" "$hidden" "$critics" >>"$samples"
        done
    done
done
[ -z "$json" ] || cp "$samples" "$json"

python3 - "$samples" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
print(f"machine: {cpu}, {len([l for l in open('/proc/cpuinfo') if l.startswith('processor')])} cores; "
      f"jax {next(r['jax'] for r in rows if r['impl'].startswith('jax'))}; td3/sac against CleanRL-style JAX updates")
print()
print("| algorithm | network | JAX updates/s | ours updates/s | ours / JAX (per round) |")
print("|---|---|---:|---:|---:|")
keys = []
for r in rows:
    k = (r["algo"], r["hidden"], r["critics"])
    if k not in keys:
        keys.append(k)
def fmt(v):
    return f"{statistics.median(v):.1f} ({min(v):.1f}–{max(v):.1f})"
for algo, hidden, critics in keys:
    jax = {r["round"]: r["updates_per_s"] for r in rows if r["impl"].startswith("jax") and (r["algo"], r["hidden"], r["critics"]) == (algo, hidden, critics)}
    ours = {r["round"]: r["updates_per_s"] for r in rows if r["impl"] == "gyro" and (r["algo"], r["hidden"], r["critics"]) == (algo, hidden, critics)}
    ratios = [ours[k] / jax[k] for k in jax if k in ours]
    print(f"| {algo} | {hidden}, {critics} critics | {fmt(list(jax.values()))} | {fmt(list(ours.values()))} | "
          f"{statistics.median(ratios):.2f} ({min(ratios):.2f}–{max(ratios):.2f}) |")
PY
