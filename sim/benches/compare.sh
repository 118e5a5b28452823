#!/usr/bin/env bash
# Simulator throughput, Rust against faithful Python environments, measured in one run.
# Usage: sim/benches/compare.sh            (needs python3 with numpy and scipy: pip install numpy scipy)
# Prints one table in Markdown; BENCHMARKS.md records its output with the machine and date.
set -euo pipefail
cd "$(dirname "$0")/../.."
cargo build --release -q -p gyro-server
bin=target/release/gyro-server
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
rust() { "$bin" bench sim --json --seconds 3 "$@"; }
py() { python3 sim/benches/python_env.py --json "$@"; }
field() { python3 -c "import json,sys; d=json.loads(sys.argv[1]); print(d$2)" "$1"; }

r1=$(rust --batch 4096 --threads 1)
r2=$(rust --batch 4096 --threads 2)
r64=$(rust --batch 65536 --threads 1 --randomization none)
p_scipy=$(py --variant scipy-rk45)
p_numpy=$(py --variant numpy-rk4 --batch 4096 --steps 200)

rust1=$(field "$r1" "['results'][0]['env_steps_per_s']")
rust1r=$(field "$r1" "['results'][1]['env_steps_per_s']")
rust2=$(field "$r2" "['results'][0]['env_steps_per_s']")
rust2r=$(field "$r2" "['results'][1]['env_steps_per_s']")
rust64=$(field "$r64" "['env_steps_per_s']")
mem64=$(field "$r64" "['env_bytes']")
rss64=$(field "$r64" "['peak_rss_bytes']")
scipy=$(field "$p_scipy" "['env_steps_per_s']")
numpy=$(field "$p_numpy" "['env_steps_per_s']")

python3 - "$rust1" "$rust1r" "$rust2" "$rust2r" "$rust64" "$mem64" "$rss64" "$scipy" "$numpy" <<'PY'
import sys
r1, r1r, r2, r2r, r64, mem64, rss64, scipy, numpy = map(float, sys.argv[1:])
rows = [
    ("Rust gyro-sim, batch 4096, 1 thread, default model", r1),
    ("Rust gyro-sim, batch 4096, 1 thread, `report` randomization", r1r),
    ("Rust gyro-sim, batch 4096, 2 threads, default model", r2),
    ("Rust gyro-sim, batch 4096, 2 threads, `report` randomization", r2r),
    ("Rust gyro-sim, batch 65536, 1 thread, default model", r64),
    ("Python + SciPy solve_ivp RK45 (rtol 1e-3), 1 env (the report's kind)", scipy),
    ("Python + NumPy batched RK4, batch 4096, 1 thread", numpy),
]
print("| environment | env steps/s | × SciPy | × NumPy |")
print("|---|---:|---:|---:|")
for name, v in rows:
    print(f"| {name} | {v:.3e} | {v/scipy:,.0f} | {v/numpy:.1f} |")
print()
print(f"2-thread scaling at batch 4096: {r2/r1:.2f}× (default), {r2r/r1r:.2f}× (report)")
print(f"batch 65536: environment holds {mem64/2**20:.1f} MiB; process peak RSS {rss64/2**20:.1f} MiB")
PY
