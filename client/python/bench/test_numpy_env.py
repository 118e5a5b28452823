"""Holds the NumPy gyroscope (``numpy_env.py``) against the Rust ``BatchEnv``'s own trajectories.

The truth is ``gyro-server simulate`` (the in-process Rust batch env driven by an action file,
writing what it returned as .npy). The Rust state is not written, only float32 observations, so
the NumPy env is put into the state each observation shows (``state_from_observations``: the
9-D observation determines the state up to float32 rounding) and stepped with the same action.

Tolerances, and why
-------------------
* One control step from a recovered state (``ONE_STEP_OBS_TOL`` = 1e-6 on every observation
  component): the recovered state errs by float32 rounding of the observation — ≈6e-8 relative,
  i.e. ≈1e-7 rad on angles, ≈6e-7 rad/s on velocities, ≈2e-6 rad/s on ω — and one 50 ms step
  amplifies that by at most a few (the gyroscopic coupling J_dx3 ω/J3 ≤ 49 1/s gives nutation at
  ≈20 rad/s, i.e. about one radian of phase per step, not exponential growth); the output is then
  rounded to float32 again (≤6e-8). Observed: 1.2e-7 (one float32 ulp near 1), over 7 296 steps
  per config. The bound is still 100× below the smallest model change worth catching here, 4
  instead of 8 RK4 substeps (spec §3: ≈1.2e-3 rad/s on a velocity; observed 1.05e-4 in the
  observation), and ``test_a_different_model_fails_the_comparison`` checks that such changes
  (that one, the legacy inertia sign: 4.6e-2, Table 3 friction: 7.1e-2) do fail it.
* The reward of that step (``ONE_STEP_REWARD_TOL`` = 2e-5): the normalized reward's error terms
  have slope ≤ 1/k = 20 per radian, so ≤ 3e-7 rad of angle error (recovery plus step) moves it
  by ≤ 6e-6; float32 rounding of rewards up to ≈4 adds ≤ 2.4e-7. Observed: 1.9e-6.
* A whole first episode run freely from the reset observation (110 steps, same actions): the
  start's float32 rounding grows along the trajectory, so the bound is the growth of that
  rounding itself, measured with perturbed NumPy runs (see
  ``test_first_episode_runs_freely_on_the_rust_trajectory``).

Run: ``python -m pytest client/python/bench/test_numpy_env.py`` (needs numpy, pytest and a built
``target/release/gyro-server``; ``GYRO_BIN`` overrides the path). A few seconds.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess

import numpy as np
import pytest

from numpy_env import NumpyGyroEnv, state_from_observations

ROOT = pathlib.Path(__file__).resolve().parents[3]
SERVER = pathlib.Path(os.environ.get("GYRO_BIN", ROOT / "target/release/gyro-server"))

ONE_STEP_OBS_TOL = 1e-6
ONE_STEP_REWARD_TOL = 2e-5

N, T, SEED = 32, 230, 7  # 230 steps: two whole episodes and both autoresets

# Rust env configs (serde JSON of gyro_sim::EnvConfig) and the NumPy model options that mirror them.
CONFIGS = {
    "default": ("", {}),
    "table3-friction": (json.dumps({"friction": "table3"}), {"friction": "table3"}),
    "legacy-sign": (json.dumps({"legacy_inertia_sign": True}), {"legacy_inertia_sign": True}),
    "8-substeps": (json.dumps({"substeps": 8}), {"substeps": 8}),
}


def rust_trajectory(tmp_path, actions, env_config=""):
    """What the Rust BatchEnv(N, SEED, env_config) returns for reset + the T actions."""
    if not SERVER.exists():
        pytest.fail(f"{SERVER} is missing: build it (cargo build --release -p gyro-server) "
                    "or point GYRO_BIN at one")
    path = tmp_path / "actions.npy"
    np.save(path, np.ascontiguousarray(actions, dtype=np.float32))
    out = tmp_path / "out"
    # N is the action file's second dimension.
    cmd = [str(SERVER), "simulate", "--seed", str(SEED), "--actions", str(path), "-o", str(out)]
    if env_config:
        cmd += ["--env-config", env_config]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, f"{' '.join(cmd)} failed:\n{done.stderr}"
    arrays = {k: np.load(out / f"{k}.npy")
              for k in ("observations", "rewards", "terminated", "truncated", "first")}
    assert arrays["observations"].shape == (actions.shape[0] + 1, actions.shape[1], 9)
    return arrays


def random_actions(seed=SEED):
    # Beyond ±1 on purpose: both envs must saturate them the same way.
    return np.random.default_rng(seed).uniform(-1.3, 1.3, (T, N, 2)).astype(np.float32)


def one_step_errors(rust, actions, model_options):
    """Max |Δobs| and |Δreward| of NumPy steps from every recovered Rust state that is not about
    to reset, plus how many steps were compared."""
    env = NumpyGyroEnv(N, **model_options)
    obs_err, rew_err, compared = 0.0, 0.0, 0
    for t in range(T):
        mid = rust["first"][t + 1] == 0  # rows where the Rust env integrated instead of resetting
        if not mid.any():
            continue
        env.set_state_from_observations(rust["observations"][t])
        o, r, _, _, first = env.step(actions[t])
        assert not first.any()
        obs_err = max(obs_err, float(np.abs(o[mid] - rust["observations"][t + 1][mid]).max()))
        rew_err = max(rew_err, float(np.abs(r[mid] - rust["rewards"][t + 1][mid]).max()))
        compared += int(mid.sum())
    return obs_err, rew_err, compared


@pytest.mark.parametrize("name", list(CONFIGS))
def test_one_step_from_every_state_matches_rust(tmp_path, name):
    env_config, options = CONFIGS[name]
    actions = random_actions()
    rust = rust_trajectory(tmp_path, actions, env_config)
    obs_err, rew_err, compared = one_step_errors(rust, actions, options)
    print(f"{name}: {compared} steps, max |Δobs| {obs_err:.2e}, max |Δreward| {rew_err:.2e}")
    assert compared == N * (T - 2)  # every step but the two autoresets
    assert obs_err <= ONE_STEP_OBS_TOL
    assert rew_err <= ONE_STEP_REWARD_TOL


def test_episode_structure_matches_rust(tmp_path):
    """Same truncation step, same next-step autoreset rows, zero reward on reset rows."""
    actions = random_actions()
    rust = rust_trajectory(tmp_path, actions)
    env = NumpyGyroEnv(N)
    env.reset(seed=0)
    rows = [env.step(a) for a in actions]
    for k, name in ((2, "terminated"), (3, "truncated"), (4, "first")):
        ours = np.stack([r[k] for r in rows])
        np.testing.assert_array_equal(ours, rust[name][1:], err_msg=name)
    np.testing.assert_array_equal(rust["truncated"][1:].sum(axis=0), 2)  # steps 110 and 221
    assert (np.stack([r[1] for r in rows])[rust["first"][1:] == 1] == 0).all()


def free_run(obs0, actions, perturbation_seed=None):
    """Observations of a NumPy run of the first episode from the state ``obs0`` shows,
    optionally perturbed by uniform noise of the size of float32 rounding of each component."""
    env = NumpyGyroEnv(N)
    env.set_state_from_observations(obs0)
    if perturbation_seed is not None:
        rng = np.random.default_rng(perturbation_seed)
        for name, size in RECOVERY_ERROR.items():
            setattr(env, name, getattr(env, name) + rng.uniform(-size, size, N))
    rows = []
    for t in range(110):
        rows.append(env.step(actions[t])[0])
    return np.stack(rows)


# Half an ulp of float32 at each observed component's largest value, in state units.
RECOVERY_ERROR = {"theta": 6e-8, "phi": 6e-8, "theta_ref": 1.2e-7, "phi_ref": 1.2e-7,
                  "theta_dot": 3.1e-7, "phi_dot": 3.1e-7, "omega": 9.5e-7}


def test_first_episode_runs_freely_on_the_rust_trajectory(tmp_path):
    """Run freely, the two envs drift apart as much as float32 rounding of the start explains.

    The random full-scale voltages make the motion sensitive to its start: perturbations the
    size of the observation's float32 rounding grow ≈1e5-fold over the 110 steps (measured:
    to ≈3e-2 in the observation). So the bound is not a constant but that envelope: at every
    step, the NumPy-vs-Rust gap must stay within twice the largest gap between the NumPy run and
    8 NumPy runs from rounding-sized perturbations of its start (plus 1e-6 for the output's own
    rounding). A different model (sign, constant, integrator) drifts at O(1e-2) from the first
    steps on, where the envelope is ≈1e-7 (see the one-step tests).
    """
    actions = random_actions()
    rust = rust_trajectory(tmp_path, actions)
    ours = free_run(rust["observations"][0], actions)
    gap = np.abs(ours - rust["observations"][1:111]).max(axis=(1, 2))
    envelope = np.max([np.abs(free_run(rust["observations"][0], actions, k) - ours)
                       .max(axis=(1, 2)) for k in range(8)], axis=0)
    print(f"free run: max gap to Rust {gap.max():.2e}; rounding envelope {envelope.max():.2e}")
    worst = int(np.argmax(gap - 2 * envelope))
    assert (gap <= 2 * envelope + 1e-6).all(), (worst + 1, gap[worst], envelope[worst])


@pytest.mark.parametrize("wrong", [{"legacy_inertia_sign": True}, {"substeps": 8},
                                   {"friction": "table3"}])
def test_a_different_model_fails_the_comparison(tmp_path, wrong):
    """The one-step tolerance is tight enough to see each of these model changes."""
    actions = random_actions()
    rust = rust_trajectory(tmp_path, actions)
    obs_err, _, _ = one_step_errors(rust, actions, wrong)
    print(f"{wrong}: max |Δobs| {obs_err:.2e}")
    assert obs_err > 10 * ONE_STEP_OBS_TOL


def test_state_recovery_round_trips():
    env = NumpyGyroEnv(64)
    obs = env.reset(seed=3)
    rec = state_from_observations(obs)
    true = (env.theta, env.theta_dot, env.phi, env.phi_dot, env.theta_ref, env.phi_ref, env.omega)
    for name, a, b, tol in zip(("θ", "θ̇", "φ", "φ̇", "θ_ref", "φ_ref", "ω"), rec, true,
                               (3e-7, 2e-6, 3e-7, 2e-6, 3e-7, 3e-7, 4e-6)):
        d = np.abs(np.angle(np.exp(1j * (a - b)))) if name in ("θ", "φ") else np.abs(a - b)
        assert d.max() <= tol, (name, d.max())


def test_bad_actions_are_clear_errors():
    env = NumpyGyroEnv(4)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((3, 2)))
    bad = np.zeros((4, 2))
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="instance 2, component 1"):
        env.step(bad)
