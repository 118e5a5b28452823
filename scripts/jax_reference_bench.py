#!/usr/bin/env python3
"""Updates per second of the official JAX TRQAM / QAM agents on random batches: the anchor of
`gyro-server bench learner` (issue 18). Run through `scripts/bench_jax_reference.sh`, which makes
the venv and alternates this with our bench; by itself:

    python scripts/jax_reference_bench.py --code /path/to/trqam --algo trqam --hidden 64x2 \
        --critics 2 [--batch 256] [--seconds 5] [--json]

`--code` is a checkout of the public TRQAM repository (its `agents/` and `utils/`); nothing of it
is part of this repository. The agent is the code's own `create` + `update` with its
`get_config()` defaults except what the gyroscope needs: the hidden sizes and critic count given,
batch 256, K = 10 flow steps (the default), horizon 1 without action chunking, a 9-D observation
and a 2-D action. Batches have the keys and shapes of the code's sequence sampler:
`observations` (B, 9), `actions` (B, 1, 2), `rewards` / `masks` / `terminals` / `valid` (B, 1),
`next_observations` (B, 1, 9), drawn once (8 different ones, cycled) so that sampling is not
timed. Timing: after JIT compilation and a warm-up, each `update` is followed by
`block_until_ready` on the new parameters, so every update is counted complete.

`utils/networks.py` imports distrax and tensorflow_probability at module level for Gaussian
actors that TRQAM and QAM never create; where they are not installed, stand-ins that only satisfy
those imports and class definitions are registered first (the guarded import the issue asks for).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import sys
import time
import types


def _stand_in(name: str) -> types.ModuleType:
    """A module whose every attribute is a class (usable as a base class), with the same
    property, so `tfp.substrates.jax.distributions.TransformedDistribution` resolves."""

    class Meta(type):
        def __getattr__(cls, attr):
            if attr.startswith("__"):
                raise AttributeError(attr)
            return Meta(attr, (), {})

    module = types.ModuleType(name)
    module.__getattr__ = lambda attr: Meta(attr, (), {})  # type: ignore[attr-defined]
    return module


def guard_unused_imports() -> list[str]:
    stood_in = []
    for name in ("distrax", "tensorflow_probability"):
        try:
            __import__(name)
        except ImportError:
            sys.modules[name] = _stand_in(name)
            stood_in.append(name)
    if "tensorflow_probability" in stood_in:
        substrates = _stand_in("tensorflow_probability.substrates")
        sys.modules["tensorflow_probability.substrates"] = substrates
        sys.modules["tensorflow_probability.substrates.jax"] = _stand_in(
            "tensorflow_probability.substrates.jax")
    return stood_in


def load_agent(code: str, algo: str):
    """The agent class and get_config from `code/agents/<algo>.py`, without the package's
    `__init__` (which imports every agent)."""
    sys.path.insert(0, code)
    path = os.path.join(code, "agents", f"{algo}.py")
    if not os.path.exists(path):
        raise SystemExit(f"--code {code}: no agents/{algo}.py (is it the TRQAM repository?)")
    spec = importlib.util.spec_from_file_location(f"_reference_{algo}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    cls = {"trqam": "TRQAMAgent", "qam": "QAMAgent"}[algo]
    return getattr(module, cls), module.get_config


def parse_hidden(text: str) -> tuple[int, ...]:
    try:
        width, depth = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--hidden must be WIDTHxDEPTH (64x2), got {text!r}")
    if width < 1 or depth < 1:
        raise SystemExit(f"--hidden must be positive, got {text!r}")
    return (width,) * depth


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--code", required=True, help="checkout of the public TRQAM repository")
    ap.add_argument("--algo", choices=("trqam", "qam"), default="trqam")
    ap.add_argument("--hidden", default="64x2", help="WIDTHxDEPTH of actor and critic")
    ap.add_argument("--critics", type=int, default=2)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    stood_in = guard_unused_imports()
    import jax
    import jax.numpy as jnp
    import numpy as np

    agent_cls, get_config = load_agent(os.path.abspath(args.code), args.algo)
    hidden = parse_hidden(args.hidden)
    config = get_config()
    config["actor_hidden_dims"] = hidden
    config["value_hidden_dims"] = hidden
    config["num_qs"] = args.critics
    config["batch_size"] = args.batch
    config["horizon_length"] = 1
    config["action_chunking"] = False
    b, obs_dim, act_dim = args.batch, 9, 2
    agent = agent_cls.create(args.seed, np.zeros(obs_dim, np.float32),
                             np.zeros(act_dim, np.float32), config)

    rng = np.random.default_rng(args.seed)

    def batch():
        ones = np.ones((b, 1), np.float32)
        return {
            "observations": rng.uniform(-1, 1, (b, obs_dim)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (b, 1, act_dim)).astype(np.float32),
            "rewards": rng.normal(size=(b, 1)).astype(np.float32),
            "masks": ones, "terminals": np.zeros((b, 1), np.float32), "valid": ones,
            "next_observations": rng.uniform(-1, 1, (b, 1, obs_dim)).astype(np.float32),
        }

    batches = [jax.device_put(batch()) for _ in range(8)]

    def one(agent, i):
        agent, info = agent.update(batches[i % len(batches)])
        jax.block_until_ready(agent.network.params)
        return agent

    t0 = time.perf_counter()
    agent = one(agent, 0)  # compiles
    compile_s = time.perf_counter() - t0
    for i in range(1, 21):
        agent = one(agent, i)
    updates = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < args.seconds:
        agent = one(agent, updates)
        updates += 1
    elapsed = time.perf_counter() - t0
    rate = updates / elapsed
    result = {
        "impl": "jax-reference", "algo": args.algo, "hidden": args.hidden,
        "critics": args.critics, "batch": b, "flow_steps": int(config["flow_steps"]),
        "updates": updates, "seconds": round(elapsed, 4), "updates_per_s": round(rate, 3),
        "compile_s": round(compile_s, 2), "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()], "python": platform.python_version(),
        "stood_in": stood_in,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"JAX {args.algo} {args.hidden}, {args.critics} critics, batch {b}: "
              f"{rate:.2f} updates/s ({updates} in {elapsed:.2f} s; compile {compile_s:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
