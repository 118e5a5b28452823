#!/usr/bin/env python3
"""The ONNX export checked by onnxruntime, an independent runtime (CI runs this).

For every algorithm of the registry: train a tiny run with `gyro-server train`, export it with
`gyro-server export`, run the file in onnxruntime and compare its actions with the native
policy's (`gyro-server act`) on random valid observations, on the file's embedded test vectors,
and — for the flow policies and FQL — with random noise fed to the optional `noise` input and to
a file exported with `--noise required`. An entry ALGO:FEATURES trains with
`observation=FEATURES` (the default list adds `sac:fine-errors` and `trqam:fine-errors`, whose
graphs compute the magnified errors themselves). Prints a table of max |Δaction| and exits 1 when any
exceeds the tolerance (1e-5) or anything fails.

    python3 -m pip install onnxruntime numpy
    python3 scripts/check_onnx.py --bin target/release/gyro-server
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

# ALGO[:FEATURES[:KEY=VALUE]]: the features and one extra setting, when not the defaults.
ALGORITHMS = ["bc", "qam", "trqam", "fql", "sac", "td3", "parpi", "td3bc", "sac:fine-errors",
              "trqam:fine-errors", "sac:errors:anchor=true"]
# Small networks and a short offline phase: the check is about the export, not the learning.
TRAIN_SETTINGS = [
    "batch_size=32",
    "dataset_episodes=4",
    "eval_every=100",
    "eval_trials=2",
    "final_eval_trials=4",
    "checkpoint_every=100",
    "log_every=100",
]
# Algorithms whose critic's width is a key of its own, kept small; QAM and TRQAM pretrain v_ψ.
SEPARATE_CRITIC = {"qam", "trqam", "fql", "sac", "td3", "td3bc"}
PRETRAINED = {"qam", "trqam"}
TOLERANCE = 1e-5


def run(cmd, stdin=None):
    result = subprocess.run(cmd, input=stdin, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({result.returncode}):\n{result.stderr}")
    return result.stdout


def observations(rng, n):
    """Valid observations: cos/sin pairs on the unit circle, the rest uniform in [-1, 1]."""
    theta, phi = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    rest = rng.uniform(-1.0, 1.0, (n, 5))
    obs = np.stack(
        [np.cos(theta), np.sin(theta), rest[:, 0], np.cos(phi), np.sin(phi),
         rest[:, 1], rest[:, 2], rest[:, 3], rest[:, 4]],
        axis=1,
    )
    return obs.astype(np.float32)


def native(binary, run_dir, obs, noise=None):
    request = {"observations": obs.tolist()}
    if noise is not None:
        request["noise"] = noise.tolist()
    out = run([binary, "act", "--checkpoint", run_dir], stdin=json.dumps(request))
    return np.asarray(json.loads(out)["actions"], dtype=np.float32)


def session_of(path):
    options = ort.SessionOptions()
    # Not the warning that the optional noise input keeps its initializer out of constant
    # folding: that is what makes it optional.
    options.log_severity_level = 3
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def onnx_actions(session, obs, noise=None):
    feeds = {"observation": obs}
    if noise is not None:
        feeds["noise"] = noise
    (actions,) = session.run(["action"], feeds)
    return actions


def max_diff(a, b):
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))


def check(binary, work, entry, rng, hidden, updates):
    algo, _, rest = entry.partition(":")
    features, _, extra = rest.partition(":")
    run_dir = work / entry.replace(":", "-").replace("=", "-")
    settings = [*TRAIN_SETTINGS, f"hidden={hidden}"]
    if features:
        settings.append(f"observation={features}")
    if extra:
        settings.append(extra)
    if algo in SEPARATE_CRITIC:
        settings.append("critic_hidden=16x2")
    if algo in PRETRAINED:
        settings.append("pretrain_steps=50")
    run([binary, "train", "--algo", algo, "--dataset", "fl-noisy", "--offline-steps", str(updates),
         "--out", run_dir, "--json", "--set", *settings])
    model = run_dir / "policy.onnx"
    summary = json.loads(run([binary, "export", "--checkpoint", run_dir, "-o", model, "--json"]))
    session = session_of(model)
    meta = session.get_modelmeta().custom_metadata_map
    assert meta["gyro.algorithm"] == algo, meta["gyro.algorithm"]
    assert meta["gyro.observation_features"] == (features or "errors"), meta
    assert ("anchored" in meta["gyro.policy"]) == (extra == "anchor=true"), meta["gyro.policy"]
    inputs = [i.name for i in session.get_inputs()]
    row = {"algo": entry, "updates": summary["updates"], "size": summary["size"]}

    obs = observations(rng, 1000)
    row["random"] = max_diff(onnx_actions(session, obs), native(binary, run_dir, obs))

    vectors = json.loads(meta["gyro.test_vectors"])
    vec_obs = np.asarray(vectors["observations"], dtype=np.float32)
    embedded = max_diff(onnx_actions(session, vec_obs), np.asarray(vectors["actions"], dtype=np.float32))

    # onnxruntime lists an input that has an initializer (the optional noise) apart.
    assert inputs == ["observation"], inputs
    overridable = [i.name for i in session.get_overridable_initializers()]
    if "noise" in vectors:
        assert overridable == ["noise"], overridable
        vec_noise = np.asarray(vectors["noise"], dtype=np.float32)
        embedded = max(embedded, max_diff(onnx_actions(session, vec_obs, vec_noise),
                                          np.asarray(vectors["actions_with_noise"], dtype=np.float32)))
        # Random noise through the optional input, and through a file where it is required.
        noise = rng.standard_normal((1000, 2)).astype(np.float32)
        with_noise = native(binary, run_dir, obs, noise)
        given = max_diff(onnx_actions(session, obs, noise), with_noise)
        if given < 1e-3 and max_diff(with_noise, native(binary, run_dir, obs)) < 1e-3:
            raise RuntimeError(f"{algo}: the noise changes nothing, so the check cannot fail")
        required = run_dir / "policy-noise-required.onnx"
        run([binary, "export", "--checkpoint", run_dir, "-o", required, "--noise", "required"])
        req = session_of(required)
        assert [i.name for i in req.get_inputs()] == ["observation", "noise"]
        given = max(given, max_diff(onnx_actions(req, obs, noise), with_noise))
        row["noise"] = given
    else:
        assert overridable == [], overridable
        row["noise"] = None
    row["embedded"] = embedded
    return row


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bin", default="target/release/gyro-server", help="the gyro-server binary")
    parser.add_argument("--algos", default=",".join(ALGORITHMS), help="comma-separated algorithms")
    parser.add_argument("--work", help="directory for the runs (default: a temporary one)")
    parser.add_argument("--hidden", default="16x2", help="the policies' hidden layers (WIDTHxDEPTH)")
    parser.add_argument("--updates", type=int, default=200, help="offline updates of each run")
    args = parser.parse_args()
    binary = str(Path(args.bin).resolve())
    rng = np.random.default_rng(20261218)
    started = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.work or tmp)
        work.mkdir(parents=True, exist_ok=True)
        rows, failures = [], []
        for algo in args.algos.split(","):
            try:
                rows.append(check(binary, work, algo, rng, args.hidden, args.updates))
            except Exception as e:  # every algorithm is checked; the failures are listed after
                failures.append(f"{algo}: {e}")
    print(f"onnxruntime {ort.__version__}, numpy {np.__version__}; max |Δaction| native vs onnxruntime")
    print("| algorithm | updates | file bytes | random (1000) | embedded vectors | given noise |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        noise = "—" if r["noise"] is None else f"{r['noise']:.1e}"
        print(f"| {r['algo']} | {r['updates']} | {r['size']} | {r['random']:.1e} | {r['embedded']:.1e} | {noise} |")
        worst = max(r["random"], r["embedded"], r["noise"] or 0.0)
        if not worst <= TOLERANCE:
            failures.append(f"{r['algo']}: max |Δaction| {worst:.2e} > {TOLERANCE}")
    print(f"({time.time() - started:.0f} s)")
    for f in failures:
        print("FAILED", f, file=sys.stderr)
    failed = {f.split(":")[0] for f in failures}
    checked = args.algos.split(",")
    print(f"{len(checked) - len(failed)} passed, {len(failed)} failed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
