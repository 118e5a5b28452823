"""Env steps/s of the gyroscope from Python over gRPC, in process in Rust, and in NumPy — one run.

What it measures
----------------
For each batch size N (default 1, 64, 4096), env steps per second (instances × steps / s) of

* **grpc** — ``gyro_client.GyroVectorEnv`` stepping a local ``gyro-server sim`` (the release
  binary, started here on 127.0.0.1:0; the server's batch steps on its default 1 thread) from
  this Python process: ``env.step(actions)`` in a loop, as an agent would call it;
* **rust** — the in-process Rust ``BatchEnv``, 1 thread: ``gyro-server bench sim --batch N
  --threads 1 --randomization none --seconds S --json`` (the figure BENCHMARKS.md already
  quotes; it warms up for 0.2 s, excluded, and steps a fixed pseudo-random action pattern — a
  step's cost does not depend on the action values);
* **numpy** — ``numpy_env.NumpyGyroEnv`` (the same model in vectorized float64 NumPy,
  ``test_numpy_env.py``), in this process, single-threaded BLAS settings.

The Python loops draw uniform random actions in [−1, 1] with ``numpy.random.Generator`` inside the
timed loop (an RL collection loop pays that too) and run across autoresets (episodes are 110
steps). Each measurement runs for ``--seconds`` after its own warm-up (``--warmup`` seconds of
steps on the same env, excluded); envs are built once per (backend, N) and reused across repeats.
The backends alternate: every repeat measures each N on every backend, rotating the backend
order from repeat to repeat, so slow minutes of a shared machine fall on all of them. Reported:
median and range (min–max) over ``--repeats`` (≥ 3).

Run
---
::

    pip install ./client/python            # gyro_client (numpy, grpcio, protobuf, gymnasium)
    cargo build --release -p gyro-server
    python client/python/bench/throughput.py [--sizes 1,64,4096] [--repeats 3] [--seconds 2]
        [--json results.json] [--server target/release/gyro-server]

Prints a Markdown table; ``--json FILE`` also writes every sample, the machine and versions.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from numpy_env import NumpyGyroEnv  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[3]
BACKENDS = ("grpc", "rust", "numpy")
LABELS = {
    "grpc": "Python GyroVectorEnv over gRPC (loopback)",
    "rust": "Rust BatchEnv in process, 1 thread",
    "numpy": "NumPy env (float64), 1 thread",
}


class SimServer:
    """A ``gyro-server sim`` child process on an ephemeral loopback port."""

    def __init__(self, binary):
        self.proc = subprocess.Popen([str(binary), "sim", "--listen", "127.0.0.1:0"],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        m = re.search(r"listening on (http://\S+)", line)
        if not m:
            self.close()
            raise RuntimeError(f"gyro-server sim did not report its address: {line!r} "
                               f"{self.proc.stderr.read()}")
        self.url = m.group(1)

    def close(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=10)


def timed_loop(env, n, seconds, warmup, rng):
    """Steps ``env`` with random actions: ``warmup`` s untimed, then ``seconds`` s timed."""
    def run(duration):
        steps, start = 0, time.perf_counter()
        while True:
            env.step(rng.uniform(-1.0, 1.0, (n, 2)).astype(np.float32))
            steps += 1
            elapsed = time.perf_counter() - start
            if elapsed >= duration:
                return steps, elapsed
    run(warmup)
    steps, elapsed = run(seconds)
    return n * steps / elapsed


def rust_bench(binary, n, seconds):
    out = subprocess.run([str(binary), "bench", "sim", "--batch", str(n), "--threads", "1",
                          "--randomization", "none", "--seconds", str(seconds), "--json"],
                         capture_output=True, text=True, check=True).stdout
    return float(json.loads(out.strip().splitlines()[-1])["env_steps_per_s"])


def machine():
    model = "unknown"
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "loadavg_1_5_15": os.getloadavg(),
            "python": platform.python_version(),
            "numpy": np.__version__, "platform": platform.platform()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1,64,4096", help="batch sizes N, comma-separated")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=2.0, help="timed seconds per measurement")
    ap.add_argument("--warmup", type=float, default=0.3, help="untimed seconds before each")
    ap.add_argument("--backends", default=",".join(BACKENDS))
    ap.add_argument("--server", default=str(ROOT / "target/release/gyro-server"))
    ap.add_argument("--json", metavar="FILE", help="also write all samples as JSON here")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    backends = [b for b in args.backends.split(",") if b]
    if args.repeats < 1 or args.seconds <= 0 or args.warmup < 0:
        ap.error("--repeats ≥ 1, --seconds > 0 and --warmup ≥ 0 are needed")
    if unknown := set(backends) - set(BACKENDS):
        ap.error(f"unknown backends {sorted(unknown)}; known: {', '.join(BACKENDS)}")
    binary = pathlib.Path(args.server)
    if ("rust" in backends or "grpc" in backends) and not binary.exists():
        ap.error(f"{binary} is missing: cargo build --release -p gyro-server, or --server PATH")

    server, envs = None, {}
    rng = np.random.default_rng(0)
    samples = {b: {n: [] for n in sizes} for b in backends}
    started = datetime.datetime.now(datetime.timezone.utc)
    load_before = os.getloadavg()
    try:
        if "grpc" in backends:
            from gyro_client import GyroVectorEnv

            server = SimServer(binary)
        for n in sizes:
            if "numpy" in backends:
                envs["numpy", n] = NumpyGyroEnv(n)
                envs["numpy", n].reset(seed=0)
            if "grpc" in backends:
                envs["grpc", n] = GyroVectorEnv(n, server.url)
                envs["grpc", n].reset(seed=0)
        for rep in range(args.repeats):
            order = backends[rep % len(backends):] + backends[:rep % len(backends)]
            for n in sizes:
                for b in order:
                    if b == "rust":
                        v = rust_bench(binary, n, args.seconds)
                    else:
                        v = timed_loop(envs[b, n], n, args.seconds, args.warmup, rng)
                    samples[b][n].append(v)
                    print(f"repeat {rep + 1}/{args.repeats} N={n} {b}: {v:.4g} env steps/s",
                          file=sys.stderr, flush=True)
    finally:
        for (b, _), env in envs.items():
            if b == "grpc":
                env.close()
        if server:
            server.close()
    finished = datetime.datetime.now(datetime.timezone.utc)

    def cell(vals):
        return f"{statistics.median(vals):.3g} ({min(vals):.3g}–{max(vals):.3g})"

    head = "| N | " + " | ".join(LABELS[b] for b in backends)
    ratio = "grpc" in backends and "rust" in backends
    if ratio:
        head += " | gRPC / Rust"
    if "numpy" in backends and "rust" in backends:
        head += " | NumPy / Rust"
    lines = [head + " |", "|" + "---:|" * (head.count("|"))]
    for n in sizes:
        med = {b: statistics.median(samples[b][n]) for b in backends}
        row = f"| {n} | " + " | ".join(cell(samples[b][n]) for b in backends)
        if ratio:
            row += f" | {med['grpc'] / med['rust']:.3g}"
        if "numpy" in backends and "rust" in backends:
            row += f" | {med['numpy'] / med['rust']:.3g}"
        lines.append(row + " |")
    print(f"env steps/s, median (min–max) of {args.repeats} alternating repeats, "
          f"{args.seconds} s each; {started:%Y-%m-%d %H:%M}–{finished:%H:%M} UTC; load average "
          f"{load_before[0]:.1f} before, {os.getloadavg()[0]:.1f} after")
    print("\n".join(lines))
    if args.json:
        report = {
            "started": started.isoformat(), "finished": finished.isoformat(),
            "loadavg_before": load_before,
            "machine": machine(), "argv": sys.argv, "seconds": args.seconds,
            "warmup": args.warmup, "repeats": args.repeats,
            "results": {b: {str(n): {"median": statistics.median(v), "min": min(v),
                                     "max": max(v), "samples": v}
                            for n, v in samples[b].items()} for b in backends},
        }
        pathlib.Path(args.json).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
