"""Stable-Baselines3 SAC learns the nominal gyroscope task over gRPC, through ``GyroVectorEnv``.

What it shows
-------------
A third-party agent, unchanged, training against the simulator service: SB3's ``SAC`` steps
``gyro_client.GyroVectorEnv`` (a Gymnasium ``VectorEnv`` over one pipelined ``Session`` stream to
``gyro-server sim``), then its deterministic policy is evaluated with the project's protocol and
success metric (spec/gyroscope.md §8), so the result sits beside our own SAC's
(BENCHMARKS.md "SAC 64×2, nominal").

The recipe is our SAC's (``gyro-server train --algo sac --offline-steps 0 --online-steps 50000
--set hidden=64x2 num_envs=4 updates_per_step=2 warmup_steps=1250``), in SB3's terms:

=========================  ==========================  ====================================
ours (``SacConfig``,        SB3 ``SAC(...)``             note
``TrainConfig``)
=========================  ==========================  ====================================
hidden 64×2, both nets      ``net_arch=[64, 64]``        ReLU in both
num_envs 4                  ``GyroVectorEnv(4)``         4 instances, one batch on the server
updates_per_step 2          ``train_freq=1,              2 updates per batched step of 4 envs
                            gradient_steps=2``
warmup_steps 1250 batched   ``learning_starts=5000``     uniform random actions until then
batch 256, replay 1e6       ``batch_size=256,            (SB3 counts env steps)
                            buffer_size=1_000_000``
lr 3e-4 (actor, critic, α)  ``learning_rate=3e-4``       one rate for all three in SB3
γ 0.99, τ 0.005             ``gamma=0.99, tau=0.005``
α auto from 1.0, H̄ = −2     ``ent_coef="auto"``,         SB3's auto init is 1.0
                            ``target_entropy="auto"``
log σ ∈ [−20, 2]            SB3's clamp [−20, 2]
observation=errors          :func:`encode_errors`        the agent's features, as ours
truncation bootstraps       ``TimeLimit.truncated``      SB3's replay keeps the bootstrap
=========================  ==========================  ====================================

Differences SB3 does not let us remove: SB3 starts updating at ``learning_starts`` while ours
already updates during the random warm-up (97 500 against 99 874 updates in 200 000 env steps);
its Adam ε, weight initialization, the order of actor and critic updates inside one gradient
step, and its ``ent_coef`` loss on log α; and the action noise is SB3's own RNG. Budget: ``--env-steps`` (default 200 000, our row's budget).

Autoreset: the server resets an instance on the step *after* its truncation (Gymnasium's
``AutoresetMode.NEXT_STEP``); SB3's ``VecEnv`` contract is the same-step reset with
``infos[i]["terminal_observation"]``. :class:`SB3VecEnv` maps one onto the other: when the batch
truncates it returns the final observation as ``terminal_observation`` and steps once more at
once (the server ignores those actions) to return the new episodes' first observations. All
instances of the batch truncate together (fixed 110-step episodes, reset together, no
termination), which this needs; anything else raises.

Evaluation (:func:`evaluate`), exactly what is computed: 200 trials = instance i of a
``GyroVectorEnv(200)`` reset with seed 0x5EEDE7A1 (``gyro_sim::eval::DEFAULT_EVAL_SEED``: the
same initial conditions ``gyro-server eval`` and the final evaluation of ``gyro-server train``
use), one 110-step episode each with ``model.predict(..., deterministic=True)`` (a = tanh μ).
The protocol samples 4 states per control step (441 samples, 12.5 ms apart); the service returns
one observation per step, so the 3 samples inside each step are recomputed by integrating that
step from the state its observation shows with the action sent (``bench/numpy_env.py``, the same
model, held to the Rust env within 1e-6 per step by ``bench/test_numpy_env.py``); the samples at the
step ends are the service's own observations. Per axis: e = |wrap(angle − ref)|, converged = every
|Δangle| between consecutive samples of the last 25 % (samples 330–440) ≤ 0.025 rad, in bounds =
converged and final e ≤ 0.05 rad; success = in bounds on both axes; plus MAE (mean e over the 441
samples) and MSSE (final e over converged trials). ``--check-evaluator`` runs the feedback-
linearization controller (spec §7) through the same evaluator, to hold it against
``gyro-server eval --policy fl`` (100 % success, MAE 0.2250 / 0.2094 rad in BENCHMARKS.md).

Run: see client/python/examples/README.md.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import re
import subprocess
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parents[2]
sys.path.insert(0, str(HERE.parent / "bench"))
import numpy_env as ne  # noqa: E402

EVAL_SEED = 0x5EED_E7A1
EVAL_TRIALS = 200
BOUND = 0.05


# --------------------------------------------------------------------------------------------- #
# The agent's observation features (gyro_learner::features, Observation::Errors)
# --------------------------------------------------------------------------------------------- #
def encode_errors(obs):
    """[cos e_θ, sin e_θ, θ̇, cos φ, sin φ, φ̇, cos e_φ, sin e_φ, ω] from N × 9 observations,
    computed as ``Observation::encode_in_place`` does (float64, then float32)."""
    o = np.asarray(obs, dtype=np.float32)
    out = o.copy()
    c_t, s_t = o[:, 0].astype(np.float64), o[:, 1].astype(np.float64)
    c_p, s_p = o[:, 3].astype(np.float64), o[:, 4].astype(np.float64)
    tr = math.pi * o[:, 6].astype(np.float64)
    pr = math.pi * o[:, 7].astype(np.float64)
    out[:, 0] = c_t * np.cos(tr) + s_t * np.sin(tr)
    out[:, 1] = s_t * np.cos(tr) - c_t * np.sin(tr)
    out[:, 6] = c_p * np.cos(pr) + s_p * np.sin(pr)
    out[:, 7] = s_p * np.cos(pr) - c_p * np.sin(pr)
    return out


# --------------------------------------------------------------------------------------------- #
# Gymnasium VectorEnv (next-step autoreset) → SB3 VecEnv (same-step autoreset)
# --------------------------------------------------------------------------------------------- #
def make_sb3_vec_env(venv, observation="errors"):
    from stable_baselines3.common.vec_env import VecEnv

    encode = encode_errors if observation == "errors" else (lambda o: np.asarray(o, np.float32))

    class SB3VecEnv(VecEnv):
        """SB3's VecEnv over a Gymnasium VectorEnv whose batch truncates all at once."""

        def __init__(self):
            super().__init__(venv.num_envs, venv.single_observation_space,
                             venv.single_action_space)
            self._actions = None

        def reset(self):
            seed = self._seeds[0] if getattr(self, "_seeds", None) else None
            obs, _ = venv.reset(seed=seed)
            if hasattr(self, "_reset_seeds"):
                self._reset_seeds()
            return encode(obs)

        def step_async(self, actions):
            self._actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1)

        def step_wait(self):
            obs, rew, term, trunc, _ = venv.step(self._actions)
            done = np.logical_or(term, trunc)
            infos = [{} for _ in range(self.num_envs)]
            if done.any():
                if not done.all():
                    raise RuntimeError(
                        "only some instances ended their episode; this adapter needs the whole "
                        f"batch to end together (done: {np.flatnonzero(done).tolist()})")
                final = encode(obs)
                for i in range(self.num_envs):
                    infos[i]["terminal_observation"] = final[i]
                    infos[i]["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
                # Next-step autoreset: this step's actions are ignored, it returns first obs.
                obs, _, _, _, _ = venv.step(np.zeros_like(self._actions))
            return encode(obs), np.asarray(rew, np.float32), done, infos

        def close(self):
            venv.close()

        def get_attr(self, attr_name, indices=None):
            return [getattr(venv, attr_name)] * len(self._indices(indices))

        def set_attr(self, attr_name, value, indices=None):
            raise NotImplementedError("the remote batch has no per-instance attributes to set")

        def env_method(self, method_name, *args, indices=None, **kwargs):
            raise NotImplementedError("the remote batch has no per-instance methods")

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(self._indices(indices))

        def _indices(self, indices):
            if indices is None:
                return range(self.num_envs)
            return [indices] if isinstance(indices, int) else indices

    return SB3VecEnv()


# --------------------------------------------------------------------------------------------- #
# The evaluation protocol (spec §8) over the service
# --------------------------------------------------------------------------------------------- #
def rollout(make_env, policy, trials=EVAL_TRIALS, seed=EVAL_SEED):
    """Runs one episode per trial; returns observations [111, n, 9] and actions [110, n, 2]."""
    env = make_env(trials)
    try:
        obs, _ = env.reset(seed=seed)
        all_obs, all_act = [np.array(obs)], []
        for _ in range(ne.EPISODE_STEPS):
            a = np.asarray(policy(np.array(obs)), dtype=np.float32)
            obs, _, _, _, _ = env.step(a)
            all_obs.append(np.array(obs))
            all_act.append(a)
    finally:
        env.close()
    return np.stack(all_obs), np.stack(all_act)


def protocol_metrics(observations, actions, bound=BOUND):
    """Spec §8 metrics from the per-step observations and actions of ``rollout``."""
    steps, n = actions.shape[0], actions.shape[1]
    model = ne.Model()
    th = np.empty((steps * 4 + 1, n))
    ph = np.empty_like(th)
    s0 = ne.state_from_observations(observations[0])
    th[0], ph[0] = s0[0], s0[2]
    refs = (s0[4], s0[5])
    for k in range(steps):
        s = ne.state_from_observations(observations[k])
        _, ths, phs = ne.step_samples(model, (s[0], s[1], s[2], s[3], s[6]), actions[k])
        nxt = ne.state_from_observations(observations[k + 1])
        th[4 * k + 1:4 * k + 4], ph[4 * k + 1:4 * k + 4] = ths[:3], phs[:3]
        th[4 * k + 4], ph[4 * k + 4] = nxt[0], nxt[2]
    # Recovered angles are wrapped; within 12.5 ms an angle moves < 0.3 rad, so unwrap is exact.
    th, ph = np.unwrap(th, axis=0), np.unwrap(ph, axis=0)
    out = {}
    in_b = []
    for name, ang, ref in (("theta", th, refs[0]), ("phi", ph, refs[1])):
        err = np.abs(ne.wrap_angle(ang - ref[None, :]))
        tail = (3 * ang.shape[0]) // 4
        converged = (np.abs(np.diff(ang[tail:], axis=0)) <= 0.025).all(axis=0)
        final = err[-1]
        inb = converged & (final <= bound)
        in_b.append(inb)
        out[name] = {"mae": float(err.mean()), "in_bounds": float(inb.mean()),
                     "unsteady": float(1 - converged.mean()),
                     "msse": float(final[converged].mean()) if converged.any() else None}
    out["success_rate"] = float((in_b[0] & in_b[1]).mean())
    out["trials"] = int(n)
    return out


def fl_policy(obs):
    """Feedback linearization (spec §7), σ = 3, the controller's model with Table 3 friction,
    acting on the state each observation shows."""
    th, thd, ph, phd, thr, phr, om = ne.state_from_observations(obs)
    f_vr, f_vb = ne.FRICTION["table3"]
    sig = 3.0
    e_t, e_p = ne.wrap_angle(thr - th), ne.wrap_angle(phr - ph)
    s, c = np.sin(ph), np.cos(ph)
    m = ne.J2 - ne.J1 * s * s
    t_t = (m * (sig * sig * e_t - 2 * sig * thd) + f_vr * thd - ne.J1 * 2 * s * c * thd * phd
           + ne.J_DX3 * om * c * phd)
    t_p = (ne.J3 * sig * (sig * e_p - 2 * phd) + ne.J1 * s * c * thd * thd + f_vb * phd
           - ne.J_DX3 * om * c * thd)
    return np.stack([t_t / (10 * ne.K_THETA), t_p / (10 * ne.K_PHI)], axis=1)


# --------------------------------------------------------------------------------------------- #
def start_server(binary):
    proc = subprocess.Popen([str(binary), "sim", "--listen", "127.0.0.1:0"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    m = re.search(r"listening on (http://\S+)", line)
    if not m:
        proc.kill()
        raise RuntimeError(f"gyro-server sim did not report its address: {line!r}")
    return proc, m.group(1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", help="a running gyro-server sim (default: start one)")
    ap.add_argument("--server", default=str(ROOT / "target/release/gyro-server"),
                    help="the gyro-server binary started when --url is not given")
    ap.add_argument("--env-steps", type=int, default=200_000, help="total env steps (budget)")
    ap.add_argument("--num-envs", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-every", type=int, default=25_000,
                    help="env steps between protocol evaluations (0: only the final one)")
    ap.add_argument("--observation", choices=("errors", "raw"), default="errors")
    ap.add_argument("--torch-threads", type=int, default=1)
    ap.add_argument("--out", default="runs/sb3-sac", help="directory for the model and result")
    ap.add_argument("--check-evaluator", action="store_true",
                    help="evaluate the FL controller with the same evaluator and exit")
    args = ap.parse_args(argv)
    if args.env_steps < 1 or args.num_envs < 1:
        ap.error("--env-steps and --num-envs must be ≥ 1")

    from gyro_client import GyroVectorEnv

    proc = None
    url = args.url
    if url is None:
        proc, url = start_server(args.server)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    make_env = lambda n: GyroVectorEnv(n, url)  # noqa: E731
    try:
        if args.check_evaluator:
            res = protocol_metrics(*rollout(make_env, fl_policy))
            print(json.dumps({"policy": "fl", **res}, indent=1))
            return
        import torch
        from stable_baselines3 import SAC
        from stable_baselines3.common.callbacks import BaseCallback

        torch.set_num_threads(args.torch_threads)
        encode = encode_errors if args.observation == "errors" else (lambda o: o)
        history = []

        def evaluate(model):
            t = time.perf_counter()
            res = protocol_metrics(*rollout(
                make_env, lambda o: model.predict(encode(o), deterministic=True)[0]))
            res["eval_seconds"] = time.perf_counter() - t
            return res

        class Evaluations(BaseCallback):
            def __init__(self):
                super().__init__()
                self.next = args.eval_every
                self.eval_seconds = 0.0

            def _on_step(self):
                if args.eval_every and self.num_timesteps >= self.next < args.env_steps:
                    self.next += args.eval_every
                    res = evaluate(self.model)
                    self.eval_seconds += res["eval_seconds"]
                    res["env_steps"] = int(self.num_timesteps)
                    history.append(res)
                    print(f"{self.num_timesteps} env steps: success {res['success_rate']:.1%}, "
                          f"MAE {res['theta']['mae']:.3f} / {res['phi']['mae']:.3f}", flush=True)
                return True

        venv = make_sb3_vec_env(make_env(args.num_envs), args.observation)
        warmup_batched = 1250
        model = SAC("MlpPolicy", venv, learning_rate=3e-4, buffer_size=1_000_000,
                    learning_starts=warmup_batched * args.num_envs, batch_size=256, tau=0.005,
                    gamma=0.99, train_freq=1, gradient_steps=2, ent_coef="auto",
                    target_entropy="auto", policy_kwargs={"net_arch": [64, 64]},
                    seed=args.seed, device="cpu", verbose=0)
        cb = Evaluations()
        start = time.perf_counter()
        model.learn(total_timesteps=args.env_steps, callback=cb)
        wall = time.perf_counter() - start
        final = evaluate(model)
        final["env_steps"] = int(model.num_timesteps)
        venv.close()
        result = {
            "agent": "stable-baselines3 SAC 64x2 over gRPC (GyroVectorEnv)",
            "seed": args.seed, "env_steps": int(model.num_timesteps),
            "updates": int(model._n_updates),
            "train_wall_seconds": wall - cb.eval_seconds,
            "wall_seconds_with_evals": wall + final["eval_seconds"],
            "final": final, "history": history,
            "versions": {"stable_baselines3": __import__("stable_baselines3").__version__,
                         "torch": torch.__version__, "numpy": np.__version__},
            "torch_threads": args.torch_threads, "observation": args.observation,
        }
        model.save(out / "model")
        (out / "result.json").write_text(json.dumps(result, indent=1))
        print(json.dumps({k: result[k] for k in ("env_steps", "updates", "train_wall_seconds")}))
        print(f"final: success {final['success_rate']:.1%} over {final['trials']} trials; "
              f"MAE {final['theta']['mae']:.4f} / {final['phi']['mae']:.4f} rad; "
              f"MSSE {final['theta']['msse']} / {final['phi']['msse']}")
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=10)


if __name__ == "__main__":
    main()
