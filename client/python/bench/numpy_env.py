"""The 2-DOF gyroscope batch environment in vectorized NumPy: a throughput anchor and a model twin.

What it is for
--------------
``throughput.py`` measures this env beside the in-process Rust ``gyro_sim::BatchEnv`` and the
Python ``GyroVectorEnv`` over gRPC, so BENCHMARKS.md can say what a plain vectorized NumPy
implementation of the same model costs on the same machine. ``client/python/examples/sb3_sac.py``
also uses :func:`step_samples` to rebuild the 12.5 ms samples of the evaluation protocol
(spec §8) between two observations received over gRPC.

Which model
-----------
The same model, integrator, control period, observation, reward and episode length as the Rust
``BatchEnv`` with its default ``EnvConfig`` (read from ``shared/spec/gyroscope.md`` §1–§6 and
``sim/src/{dynamics,batch,reward,config,params}.rs``):

* state (θ, θ̇, φ, φ̇) in **float64** (as the Rust kernel); observations and rewards are cast to
  float32 at the end of a step, as the Rust env does;
* θ̈ = [T_θ − f_vr θ̇ + J1 sin 2φ θ̇ φ̇ − J_dx3 ω cos φ φ̇] / M(φ), M(φ) = J2 − J1 sin²φ (corrected
  sign; ``legacy_inertia_sign=True`` gives the report's J2 + J1 sin²φ);
  φ̈ = [T_φ − f_vb φ̇ − J1 sin φ cos φ θ̇² + J_dx3 ω cos φ θ̇] / J3; frictionless by default
  (``friction="table3"`` adds Table 3's viscous friction; Coulomb friction is 0 in both);
* actions clipped to [−1, 1], torques k·10 V·a held over T_s = 0.05 s; fixed-step RK4 with 4
  substeps of 12.5 ms (same stage order as ``Block::integrate``); after the step both gimbal
  velocities clipped to ±100 RPM;
* observation [cos θ, sin θ, θ̇/v_max, cos φ, sin φ, φ̇/v_max, θ_ref/π, φ_ref/π, ω/ω_max];
* normalized reward (k = 0.05, q = 0.01, p = 0.5) of the wrapped errors after the step, the
  clipped velocities and the applied (clipped) actions;
* 110-step episodes ending in truncation, never termination, with the Rust env's next-step
  autoreset: the step after a truncation ignores that instance's action, resets it and returns
  its first observation with reward 0 and ``first = 1``.

What differs, on purpose: resets draw from one ``numpy.random.Generator`` for the whole batch
(vectorized), not from the Rust per-instance xoshiro streams, so episodes are not seed-compatible
with the Rust env; no domain randomization, no disk-speed variation, no reference schedules, only
the normalized reward. ``test_numpy_env.py`` checks the dynamics against the Rust env's own
trajectories (``gyro-server simulate``).
"""

from __future__ import annotations

import math

import numpy as np

# Motor chain and inertias (spec §1, report Tables 1–2), computed in the Rust order.
K_AMP, K_T, ETA = 0.5, 0.0704, 0.86
K_THETA = K_AMP * K_T * ETA * 1.5
K_PHI = K_AMP * K_T * ETA * 1.0
MAX_VOLTAGE = 10.0
J_RX1, J_BX1, J_BX2, J_BX3, J_DX1, J_DX3 = 0.0179, 0.0019, 0.0008, 0.0012, 0.0028, 0.0056
J1 = J_BX1 - J_BX3 + J_DX1 - J_DX3
J2 = J_RX1 + J_BX1 + J_DX1
J3 = J_BX2 + J_DX1
FRICTION = {"none": (0.0, 0.0), "table3": (0.002679, 0.005308)}

CONTROL_PERIOD = 0.05
EPISODE_STEPS = 110
RPM = 2.0 * math.pi / 60.0
MAX_GIMBAL_SPEED = 100.0 * RPM
MAX_DISK_SPEED = 300.0 * RPM
OBS_DIM, ACT_DIM = 9, 2
SAMPLES_PER_STEP = 4

# Normalized reward weights (spec §6 defaults).
REWARD_K, REWARD_Q_VEL, REWARD_P_ACT = 0.05, 0.01, 0.5


def wrap_angle(x):
    """Wraps to [−π, π) exactly as ``gyro_sim::batch::wrap_angle`` does."""
    return x - 2.0 * math.pi * np.floor((x + math.pi) / (2.0 * math.pi))


class Model:
    """Physical options of the nominal model (what the Rust ``EnvConfig`` calls friction,
    legacy_inertia_sign, substeps, clip_velocities, saturate_actions)."""

    def __init__(self, friction="none", legacy_inertia_sign=False, substeps=4,
                 clip_velocities=True, saturate_actions=True):
        if friction not in FRICTION:
            raise ValueError(f"friction must be one of {sorted(FRICTION)}, got {friction!r}")
        if not isinstance(substeps, int) or not 1 <= substeps <= 4096:
            raise ValueError(f"substeps must be an int in 1..=4096, got {substeps!r}")
        self.friction = friction
        self.f_vr, self.f_vb = FRICTION[friction]
        self.inertia_sign = -1.0 if legacy_inertia_sign else 1.0
        self.substeps = substeps
        self.clip_velocities = clip_velocities
        self.saturate_actions = saturate_actions

    def accelerations(self, theta_dot, phi, phi_dot, omega, tq_theta, tq_phi):
        """(θ̈, φ̈) for arrays of states (spec §2; ``gyro_sim::dynamics::accelerations``)."""
        s = np.sin(phi)
        c = np.cos(phi)
        m = J2 - self.inertia_sign * J1 * s * s
        gyro = J_DX3 * omega * c
        num_t = tq_theta + J1 * (2.0 * s * c) * theta_dot * phi_dot - gyro * phi_dot
        num_p = tq_phi - J1 * s * c * theta_dot * theta_dot + gyro * theta_dot
        if self.f_vr != 0.0:  # skipping zero friction keeps the nominal anchor lean
            num_t = num_t - self.f_vr * theta_dot
            num_p = num_p - self.f_vb * phi_dot
        return num_t / m, num_p / J3

    def applied_actions(self, actions):
        a = np.asarray(actions, dtype=np.float64)
        return np.clip(a, -1.0, 1.0) if self.saturate_actions else a


def check_actions(actions, n):
    """Actions as a float32 [n, 2] array, or a ValueError saying what is wrong with them."""
    a = np.asarray(actions)
    if a.shape != (n, ACT_DIM):
        raise ValueError(f"actions must have shape ({n}, {ACT_DIM}), got {a.shape}")
    a = a.astype(np.float32)
    bad = ~np.isfinite(a)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ValueError(f"non-finite action {a[i, j]} at instance {i}, component {j}")
    return a


def step_samples(model, state, actions):
    """Integrates one control step from ``state`` = (θ, θ̇, φ, φ̇, ω) arrays under ``actions``
    (N × 2, normalized), returning the new state (velocities clipped as the env does) and the
    4 samples of (θ, φ) at 12.5, 25, 37.5 and 50 ms (each [4, N]), as ``BatchEnv::step_recorded``
    records them. Needs a substep count divisible by 4."""
    if model.substeps % SAMPLES_PER_STEP:
        raise ValueError(f"recording needs substeps divisible by 4, got {model.substeps}")
    theta, theta_dot, phi, phi_dot, omega = (np.array(x, dtype=np.float64) for x in state)
    a = model.applied_actions(actions)
    tq_t = K_THETA * MAX_VOLTAGE * a[:, 0]
    tq_p = K_PHI * MAX_VOLTAGE * a[:, 1]
    per = model.substeps // SAMPLES_PER_STEP
    th_s, ph_s = [], []
    for sub in range(model.substeps):
        theta, theta_dot, phi, phi_dot = _rk4(model, theta, theta_dot, phi, phi_dot, omega,
                                              tq_t, tq_p)
        if (sub + 1) % per == 0:
            th_s.append(theta.copy())
            ph_s.append(phi.copy())
    if model.clip_velocities:
        theta_dot = np.clip(theta_dot, -MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED)
        phi_dot = np.clip(phi_dot, -MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED)
    return (theta, theta_dot, phi, phi_dot, omega), np.array(th_s), np.array(ph_s)


def integrate(model, theta, theta_dot, phi, phi_dot, omega, tq_t, tq_p):
    """One control step of ``model.substeps`` RK4 substeps with the torques held, velocities not
    clipped: the new (θ, θ̇, φ, φ̇). ``sim/benches/python_env.py --check`` holds it to SciPy's
    RK45 and to the conservation laws."""
    for _ in range(model.substeps):
        theta, theta_dot, phi, phi_dot = _rk4(model, theta, theta_dot, phi, phi_dot, omega,
                                              tq_t, tq_p)
    return theta, theta_dot, phi, phi_dot


def _rk4(model, theta, theta_dot, phi, phi_dot, omega, tq_t, tq_p):
    """One RK4 substep, stage by stage as ``Block::integrate`` (same additions, same order)."""
    h = CONTROL_PERIOD / model.substeps
    k1t, k1p = model.accelerations(theta_dot, phi, phi_dot, omega, tq_t, tq_p)
    td2 = theta_dot + k1t * (0.5 * h)
    ph2 = phi + phi_dot * (0.5 * h)
    pd2 = phi_dot + k1p * (0.5 * h)
    k2t, k2p = model.accelerations(td2, ph2, pd2, omega, tq_t, tq_p)
    td3 = theta_dot + k2t * (0.5 * h)
    ph3 = phi + pd2 * (0.5 * h)
    pd3 = phi_dot + k2p * (0.5 * h)
    k3t, k3p = model.accelerations(td3, ph3, pd3, omega, tq_t, tq_p)
    td4 = theta_dot + k3t * h
    ph4 = phi + pd3 * h
    pd4 = phi_dot + k3p * h
    k4t, k4p = model.accelerations(td4, ph4, pd4, omega, tq_t, tq_p)
    w = h / 6.0
    theta = theta + (theta_dot + td2 * 2.0 + td3 * 2.0 + td4) * w
    phi = phi + (phi_dot + pd2 * 2.0 + pd3 * 2.0 + pd4) * w
    theta_dot = theta_dot + (k1t + k2t * 2.0 + k3t * 2.0 + k4t) * w
    phi_dot = phi_dot + (k1p + k2p * 2.0 + k3p * 2.0 + k4p) * w
    return theta, theta_dot, phi, phi_dot


def state_from_observations(obs):
    """Recovers (θ, θ̇, φ, φ̇, θ_ref, φ_ref, ω) in float64 from N × 9 observations.

    The observation determines the state up to float32 rounding: θ and φ from atan2 of their
    cosine and sine (wrapped to (−π, π]; the dynamics depend on φ only through sin φ and cos φ
    and θ is cyclic, so the wrap changes nothing), the velocities, references and disk speed
    from their scaled values. Errors: ≈1e-7 rad on angles and references, ≈1e-6 rad/s on gimbal
    velocities, ≈2e-6 rad/s on ω.
    """
    o = np.asarray(obs, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != OBS_DIM:
        raise ValueError(f"observations must have shape (N, {OBS_DIM}), got {o.shape}")
    return (np.arctan2(o[:, 1], o[:, 0]), o[:, 2] * MAX_GIMBAL_SPEED,
            np.arctan2(o[:, 4], o[:, 3]), o[:, 5] * MAX_GIMBAL_SPEED,
            o[:, 6] * math.pi, o[:, 7] * math.pi, o[:, 8] * MAX_DISK_SPEED)


class NumpyGyroEnv:
    """N gyroscopes stepped together, with the Rust ``BatchEnv``'s next-step autoreset.

    ``reset(seed)`` returns N × 9 float32 observations; ``step(actions)`` returns
    ``(observations, rewards, terminated, truncated, first)`` like ``BatchEnv::step``'s buffers.
    """

    def __init__(self, num_envs, seed=0, episode_steps=EPISODE_STEPS, **model_options):
        if not isinstance(num_envs, int) or not 1 <= num_envs <= 1 << 22:
            raise ValueError(f"num_envs must be an int in 1..=4194304, got {num_envs!r}")
        if not isinstance(episode_steps, int) or episode_steps < 1:
            raise ValueError(f"episode_steps must be a positive int, got {episode_steps!r}")
        self.num_envs = num_envs
        self.episode_steps = episode_steps
        self.model = Model(**model_options)
        self.rng = np.random.default_rng(seed)
        n = num_envs
        z = np.zeros(n)
        self.theta, self.theta_dot, self.phi, self.phi_dot = z.copy(), z.copy(), z.copy(), z.copy()
        self.theta_ref, self.phi_ref, self.omega = z.copy(), z.copy(), z.copy()
        self.steps = np.zeros(n, dtype=np.int64)
        # Every instance starts as if its previous episode had just ended: the first step resets.
        self.done = np.ones(n, dtype=bool)

    def _draw(self, mask):
        """Draws new episodes for the instances in ``mask`` (spec §4 reset ranges)."""
        k = int(mask.sum())
        if k == 0:
            return
        u = self.rng.uniform
        self.theta[mask] = u(-math.pi, math.pi, k)
        self.theta_dot[mask] = u(-MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED, k)
        self.phi[mask] = u(-math.pi, math.pi, k)
        self.phi_dot[mask] = u(-MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED, k)
        self.theta_ref[mask] = u(-math.pi, math.pi, k)
        self.phi_ref[mask] = u(-math.pi, math.pi, k)
        self.omega[mask] = u(-300.0, 300.0, k) * RPM
        self.steps[mask] = 0
        self.done[mask] = False

    def reset(self, seed=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._draw(np.ones(self.num_envs, dtype=bool))
        return self.observations()

    def set_state(self, theta, theta_dot, phi, phi_dot, theta_ref, phi_ref, omega, steps=0):
        """Puts every instance in the given state (arrays of N, float64) mid-episode."""
        n = self.num_envs
        for name, v in zip(("theta", "theta_dot", "phi", "phi_dot", "theta_ref", "phi_ref",
                            "omega"), (theta, theta_dot, phi, phi_dot, theta_ref, phi_ref, omega)):
            v = np.asarray(v, dtype=np.float64)
            if v.shape != (n,) or not np.isfinite(v).all():
                raise ValueError(f"{name} must be {n} finite values, got shape {v.shape}")
            setattr(self, name, v.copy())
        self.steps = np.broadcast_to(np.asarray(steps, dtype=np.int64), (n,)).copy()
        self.done = np.zeros(n, dtype=bool)

    def set_state_from_observations(self, obs, steps=0):
        """Puts every instance in the state its observation shows (see
        :func:`state_from_observations`), ``steps`` control steps into its episode."""
        self.set_state(*state_from_observations(obs), steps=steps)

    def observations(self):
        o = np.empty((self.num_envs, OBS_DIM), dtype=np.float64)
        o[:, 0] = np.cos(self.theta)
        o[:, 1] = np.sin(self.theta)
        o[:, 2] = self.theta_dot / MAX_GIMBAL_SPEED
        o[:, 3] = np.cos(self.phi)
        o[:, 4] = np.sin(self.phi)
        o[:, 5] = self.phi_dot / MAX_GIMBAL_SPEED
        o[:, 6] = self.theta_ref / math.pi
        o[:, 7] = self.phi_ref / math.pi
        o[:, 8] = self.omega / MAX_DISK_SPEED
        return o.astype(np.float32)

    def step(self, actions):
        a = self.model.applied_actions(check_actions(actions, self.num_envs))
        resetting = self.done.copy()
        tq_t = K_THETA * MAX_VOLTAGE * a[:, 0]
        tq_p = K_PHI * MAX_VOLTAGE * a[:, 1]
        # Every lane is integrated (as in the Rust kernel); resetting lanes are overwritten below.
        th, thd, ph, phd = integrate(self.model, self.theta, self.theta_dot, self.phi,
                                     self.phi_dot, self.omega, tq_t, tq_p)
        if self.model.clip_velocities:
            np.clip(thd, -MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED, out=thd)
            np.clip(phd, -MAX_GIMBAL_SPEED, MAX_GIMBAL_SPEED, out=phd)
        self.theta, self.theta_dot, self.phi, self.phi_dot = th, thd, ph, phd
        self.steps += 1
        e_t = np.abs(wrap_angle(th - self.theta_ref)) / REWARD_K
        e_p = np.abs(wrap_angle(ph - self.phi_ref)) / REWARD_K
        reward = -(e_t / (1.0 + e_t) + e_p / (1.0 + e_p)
                   + REWARD_Q_VEL * thd * thd + REWARD_Q_VEL * phd * phd
                   + REWARD_P_ACT * a[:, 0] * a[:, 0] + REWARD_P_ACT * a[:, 1] * a[:, 1])
        truncated = self.steps >= self.episode_steps
        self._draw(resetting)
        reward[resetting] = 0.0
        truncated[resetting] = False
        self.done = truncated.copy()
        return (self.observations(), reward.astype(np.float32),
                np.zeros(self.num_envs, dtype=np.uint8), truncated.astype(np.uint8),
                resetting.astype(np.uint8))
