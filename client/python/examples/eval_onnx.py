"""Evaluates an exported policy (``gyro-server export`` → ONNX) over gRPC with the Python evaluator.

Why: it puts our own SAC under exactly the evaluator ``sb3_sac.py`` applies to the SB3 agent
(``GyroVectorEnv(200)`` reset with the evaluation seed, 441 samples per trial, spec §8 success),
and it holds that evaluator against ``gyro-server eval --checkpoint RUN`` on a policy that
succeeds only sometimes (``--check`` compares the two and exits non-zero on a mismatch).

The exported graph takes the simulator's 9-D observations (the agent's feature encoding is
inside it) and returns the deterministic actions tanh μ.

Run::

    gyro-server export --checkpoint RUN --output policy.onnx
    python client/python/examples/eval_onnx.py policy.onnx [--url http://HOST:PORT]
        [--check RUN]   # also run gyro-server eval --checkpoint RUN --json and compare

Needs gyro_client, numpy and onnxruntime (``pip install onnxruntime``).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import sb3_sac  # noqa: E402  (the evaluator and the server launcher)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("onnx", help="the exported policy")
    ap.add_argument("--url", help="a running gyro-server sim (default: start one)")
    ap.add_argument("--server", default=str(sb3_sac.ROOT / "target/release/gyro-server"))
    ap.add_argument("--check", metavar="RUN",
                    help="compare with `gyro-server eval --checkpoint RUN --json`")
    args = ap.parse_args(argv)

    import onnxruntime as ort
    from gyro_client import GyroVectorEnv

    sess = ort.InferenceSession(args.onnx, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name

    def policy(obs):
        return sess.run(None, {name: np.asarray(obs, np.float32)})[0]

    proc, url = (None, args.url) if args.url else sb3_sac.start_server(args.server)
    try:
        ours = sb3_sac.protocol_metrics(*sb3_sac.rollout(lambda n: GyroVectorEnv(n, url), policy))
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=10)
    print(json.dumps({"python_evaluator": ours}, indent=1))
    if not args.check:
        return
    out = subprocess.run([args.server, "eval", "--checkpoint", args.check, "--json"],
                         capture_output=True, text=True, check=True).stdout
    rust = json.loads(out)
    print(json.dumps({"gyro_server_eval": {
        "success_rate": rust["success_rate"],
        **{ax: {k: rust[ax][k] for k in ("mae", "msse", "in_bounds", "unsteady")}
           for ax in ("theta", "phi")}}}, indent=1))
    # The ONNX graph runs in float32 (≤2.2e-7 from the native policy, `export`'s own check)
    # and the Python evaluator rebuilds in-step samples to ≈1e-6: MAE agrees to ≈1e-5, the
    # success rate exactly unless a trial sits on a bound.
    ok = abs(ours["success_rate"] - rust["success_rate"]) <= 1.0 / ours["trials"] and all(
        abs(ours[ax]["mae"] - rust[ax]["mae"]) <= 1e-4 for ax in ("theta", "phi"))
    print("evaluators agree" if ok else "EVALUATORS DISAGREE")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
