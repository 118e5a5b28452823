#!/usr/bin/env python3
"""Python reference environment for the 2-DOF gyroscope: a throughput anchor.

What it is
----------
A self-contained Python implementation of the gyroscope environment defined in
``shared/spec/gyroscope.md`` (sections 1-6), written the way the seed report's
original code was: a gym-style environment whose ``step(action)`` integrates the
equations of motion with Python/NumPy/SciPy. It exists only so that
``BENCHMARKS.md`` can compare the Rust simulator's env-steps/s against what a
Python environment of the report's kind achieves on the same machine. It is not
used by the Rust crates or their tests.

Physics (spec sections 1-4, 6), shared by both variants:

* corrected inertia M(phi) = J2 - J1 sin^2 phi (``--legacy-inertia-sign`` flips
  it to the original code's J2 + J1 sin^2 phi); frictionless by default
  (``--friction table3`` adds the Table 3 viscous friction; Coulomb is 0);
* k_theta = 0.045408 N m/V, k_phi = 0.030272 N m/V; actions clipped to
  [-1, 1]^2, u = 10 a volts, zero-order hold over the 0.05 s control step;
  non-finite actions raise ``ValueError``;
* after every control step both gimbal velocities are clipped to +-100 RPM;
  angles are not wrapped, errors are wrapped to [-pi, pi);
* 9-D observation [cos th, sin th, thd/vmax, cos ph, sin ph, phd/vmax,
  th_ref/pi, ph_ref/pi, omega/(300 RPM)], vmax = 100 RPM in rad/s;
* normalized reward, k = 0.05, q = 0.01 on both velocities, p = 0.5 on both
  (normalized) actions;
* 110-step episodes ending in truncation; reset th, ph, th_ref, ph_ref ~
  U[-pi, pi], thd, phd ~ U[-vmax, vmax], omega ~ U[-300, 300] RPM.

Variants (``--variant``):

* ``scipy-rk45`` -- one environment, a plain Python ``step(action)`` loop; each
  0.05 s step is one ``scipy.integrate.solve_ivp(method="RK45", rtol=1e-3)``
  call (SciPy's default atol 1e-6, ``t_eval`` at 5 points as the original code
  did). This is the report's setup (spec section 9 quotes ~0.7 ms/step there).
  The right-hand side uses ``math`` on scalars, which is a little faster than
  the original's ``np.sin`` on scalars, so this anchor is, if anything,
  favourable to Python.
* ``numpy-rk4`` -- N environments batched as a struct of NumPy arrays,
  fixed-step RK4 with 4 substeps of 12.5 ms (the Rust simulator's default),
  vectorized over the batch, with autoreset of finished episodes: the Python
  client's ``client/python/bench/numpy_env.py`` (held there to the Rust env's
  own trajectories, step by step, to one float32 ulp). This is the
  best a straightforward vectorized Python environment does. Resets draw from
  one Generator for the whole batch (vectorized), so, unlike the spec's
  per-instance RNG streams, episodes depend on the batch size; that does not
  matter for throughput.

Timing: random actions from a seeded ``numpy.random.Generator`` are drawn inside
the timed loop (as an RL collection loop would); environment construction, the
first reset and one warm-up step are excluded. The loop is timed with
``time.perf_counter``. Each step computes the observation and the reward.

Threads: the script sets OMP_NUM_THREADS, OPENBLAS_NUM_THREADS, MKL_NUM_THREADS,
VECLIB_MAXIMUM_THREADS and NUMEXPR_NUM_THREADS to 1 before importing NumPy
(unless already set), so the anchor is single-threaded; compare it with the
Rust simulator's single-thread figure. (NumPy's element-wise kernels are
single-threaded anyway.)

How to run
----------
::

    pip install numpy scipy
    python3 sim/benches/python_env.py --variant scipy-rk45 --json
    python3 sim/benches/python_env.py --variant numpy-rk4 --batch 4096 --json
    python3 sim/benches/python_env.py --check

Options: ``--batch N`` (numpy-rk4 only; default 4096), ``--steps S`` (control
steps of the loop: default 3000 for scipy-rk45, 100 batched steps for
numpy-rk4), ``--seed K`` (default 0), ``--substeps`` (numpy-rk4, default 4),
``--json`` (print exactly one JSON line). ``env_steps`` = steps x batch.

``--check`` runs a self-consistency test and exits non-zero on failure:

1. one control step of the NumPy RK4 (4 substeps) against ``solve_ivp`` RK45 at
   rtol 1e-10, atol 1e-12 from fixed states/actions across the reset range:
   angles agree to < 1e-4 rad (spec: <= ~5e-5), velocities to < 5e-3 rad/s;
2. the ``scipy-rk45`` environment's step (rtol 1e-3) against the same reference:
   printed for information, checked loosely (< 1e-2 rad);
3. with no torque and no friction, E = 0.5 M(phi) thd^2 + 0.5 J3 phd^2 changes
   by < 1e-6 relative over one 110-step episode with 16 RK4 substeps (velocity
   clipping off, since clipping is not energy-conserving);
4. with T_theta = 0 and no friction, p_theta = M(phi) thd + J_dx3 omega sin phi
   is conserved whatever T_phi does (change < 1e-6 of max(|p0|, J2 vmax);
   a sign error gives O(1e-1)).

Dependencies: Python 3, numpy, scipy (``pip install numpy scipy``).
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
             "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

# --------------------------------------------------------------------------- #
# Constants (spec section 1)
# --------------------------------------------------------------------------- #
K_AMP, K_T, ETA = 0.5, 0.0704, 0.86
K_THETA = K_AMP * K_T * ETA * 1.5   # 0.045408 N m / V (red gimbal, theta)
K_PHI = K_AMP * K_T * ETA * 1.0     # 0.030272 N m / V (blue gimbal, phi)
U_MAX = 10.0                        # V

J_RX1, J_BX1, J_BX2, J_BX3 = 0.0179, 0.0019, 0.0008, 0.0012
J_DX1, J_DX3 = 0.0028, 0.0056
J1 = J_BX1 - J_BX3 + J_DX1 - J_DX3  # -0.0021
J2 = J_RX1 + J_BX1 + J_DX1          # 0.0226
J3 = J_BX2 + J_DX1                  # 0.0036

F_VR_TABLE3, F_VB_TABLE3 = 0.002679, 0.005308  # N m s / rad (Coulomb: 0)

RPM = 2.0 * math.pi / 60.0
V_MAX = 100.0 * RPM                 # 10.472 rad/s, gimbal velocity clip
OMEGA_MAX = 300.0 * RPM             # 31.416 rad/s

DT = 0.05                           # control step, s
EP_LEN = 110                        # steps per episode (5.5 s), truncation

# Normalized reward (spec section 6, the report's final configuration)
REW_K, REW_Q, REW_P = 0.05, 0.01, 0.5

PI = math.pi
TWO_PI = 2.0 * math.pi


def wrap(x):
    """Wrap angle(s) to [-pi, pi)."""
    return (x + PI) % TWO_PI - PI


class Params:
    """Model options shared by both variants."""

    def __init__(self, friction=False, legacy_inertia_sign=False,
                 clip_velocities=True, saturate_actions=True):
        self.friction = friction
        self.legacy_inertia_sign = legacy_inertia_sign
        self.f_vr = F_VR_TABLE3 if friction else 0.0
        self.f_vb = F_VB_TABLE3 if friction else 0.0
        # M(phi) = J2 + s * sin^2 phi, s = -J1 (corrected) or +J1 (legacy)
        self.m_sign = J1 if legacy_inertia_sign else -J1
        self.clip_velocities = clip_velocities
        self.saturate_actions = saturate_actions


def inertia_theta(phi, p):
    s = np.sin(phi)
    return J2 + p.m_sign * s * s


def normalized_reward(e_th, e_ph, thd, phd, a_th, a_ph):
    x = np.abs(e_th) / REW_K
    y = np.abs(e_ph) / REW_K
    return -(x / (1.0 + x) + y / (1.0 + y)
             + REW_Q * thd * thd + REW_Q * phd * phd
             + REW_P * a_th * a_th + REW_P * a_ph * a_ph)


def check_action(a, saturate):
    a = np.asarray(a, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError("non-finite action")
    return np.clip(a, -1.0, 1.0) if saturate else a


# --------------------------------------------------------------------------- #
# Variant 1: one gym-style environment, SciPy solve_ivp RK45 per step
# --------------------------------------------------------------------------- #
class ScipyGyroEnv:
    """Single environment stepped like the report's original gym env."""

    def __init__(self, seed=0, params=None, rtol=1e-3, atol=1e-6, t_eval_points=5):
        self.p = params or Params()
        self.rng = np.random.default_rng(seed)
        self.rtol, self.atol = rtol, atol
        self.t_eval = np.linspace(0.0, DT, t_eval_points) if t_eval_points else None
        self.x = np.zeros(4)           # theta, theta_dot, phi, phi_dot
        self.th_ref = self.ph_ref = self.omega = 0.0
        self.t = 0

    def reset(self, state=None):
        r = self.rng
        if state is None:
            self.x = np.array([r.uniform(-PI, PI), r.uniform(-V_MAX, V_MAX),
                               r.uniform(-PI, PI), r.uniform(-V_MAX, V_MAX)])
            self.th_ref = r.uniform(-PI, PI)
            self.ph_ref = r.uniform(-PI, PI)
            self.omega = r.uniform(-OMEGA_MAX, OMEGA_MAX)
        else:
            th, thd, ph, phd, self.th_ref, self.ph_ref, self.omega = state
            self.x = np.array([th, thd, ph, phd], dtype=np.float64)
        self.t = 0
        return self._obs()

    def _rhs(self, t, x, t_th, t_ph):
        p, w = self.p, self.omega
        thd, ph, phd = x[1], x[2], x[3]
        s, c = math.sin(ph), math.cos(ph)
        m = J2 + p.m_sign * s * s
        thdd = (t_th - p.f_vr * thd + J1 * 2.0 * s * c * thd * phd
                - J_DX3 * w * c * phd) / m
        phdd = (t_ph - p.f_vb * phd - J1 * s * c * thd * thd
                + J_DX3 * w * c * thd) / J3
        return [thd, thdd, phd, phdd]

    def integrate(self, a):
        """Integrate one control step from self.x with normalized action a."""
        res = solve_ivp(self._rhs, (0.0, DT), self.x, method="RK45",
                        t_eval=self.t_eval, rtol=self.rtol, atol=self.atol,
                        args=(K_THETA * U_MAX * a[0], K_PHI * U_MAX * a[1]))
        return res.y[:, -1].copy()

    def step(self, action):
        a = check_action(action, self.p.saturate_actions)
        x = self.integrate(a)
        if self.p.clip_velocities:
            x[1] = min(max(x[1], -V_MAX), V_MAX)
            x[3] = min(max(x[3], -V_MAX), V_MAX)
        self.x = x
        self.t += 1
        e_th = wrap(x[0] - self.th_ref)
        e_ph = wrap(x[2] - self.ph_ref)
        reward = float(normalized_reward(e_th, e_ph, x[1], x[3], a[0], a[1]))
        truncated = self.t >= EP_LEN
        return self._obs(), reward, False, truncated, {}

    def _obs(self):
        th, thd, ph, phd = self.x
        return np.array([math.cos(th), math.sin(th), thd / V_MAX,
                         math.cos(ph), math.sin(ph), phd / V_MAX,
                         self.th_ref / PI, self.ph_ref / PI, self.omega / OMEGA_MAX],
                        dtype=np.float32)


# --------------------------------------------------------------------------- #
# Variant 2: N environments, struct of NumPy arrays, fixed-step RK4
# --------------------------------------------------------------------------- #
# The batched NumPy environment is the Python client's (client/python/bench/numpy_env.py): one
# implementation, held to the Rust env's trajectories there and to RK45 and the conservation laws
# here (``--check``).
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..",
                                "client", "python", "bench"))
import numpy_env  # noqa: E402


def numpy_model(params, substeps=4):
    """The ``numpy_env.Model`` of these ``Params``."""
    return numpy_env.Model(friction="table3" if params.friction else "none",
                           legacy_inertia_sign=params.legacy_inertia_sign, substeps=substeps,
                           clip_velocities=params.clip_velocities,
                           saturate_actions=params.saturate_actions)


def numpy_integrate(model, state, a_th, a_ph):
    """One control step of ``state`` = (th, thd, ph, phd, omega) arrays under normalized actions
    (velocities not clipped): the new (th, thd, ph, phd)."""
    th, thd, ph, phd, omega = (np.asarray(x, dtype=np.float64) for x in state)
    return numpy_env.integrate(model, th, thd, ph, phd, omega, K_THETA * U_MAX * np.asarray(a_th),
                               K_PHI * U_MAX * np.asarray(a_ph))


# --------------------------------------------------------------------------- #
# Benchmarks
# --------------------------------------------------------------------------- #
def bench_scipy(steps, seed, params):
    env = ScipyGyroEnv(seed=seed, params=params)
    act_rng = np.random.default_rng(seed + 1)
    env.reset()
    env.step(act_rng.uniform(-1.0, 1.0, 2))  # warm-up, untimed
    env.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(act_rng.uniform(-1.0, 1.0, 2))
        if terminated or truncated:
            env.reset()
    return steps, time.perf_counter() - t0


def bench_numpy(batch, steps, seed, params, substeps):
    m = numpy_model(params, substeps)
    env = numpy_env.NumpyGyroEnv(batch, seed=seed, friction=m.friction,
                                 legacy_inertia_sign=params.legacy_inertia_sign,
                                 substeps=substeps, clip_velocities=params.clip_velocities,
                                 saturate_actions=params.saturate_actions)
    act_rng = np.random.default_rng(seed + 1)
    env.reset()
    env.step(act_rng.uniform(-1.0, 1.0, (batch, 2)))  # warm-up, untimed
    env.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(act_rng.uniform(-1.0, 1.0, (batch, 2)))
    return steps * batch, time.perf_counter() - t0


# --------------------------------------------------------------------------- #
# Self-consistency check
# --------------------------------------------------------------------------- #
CHECK_STATES = [
    # th, thd, ph, phd, th_ref, ph_ref, omega [rad/s], a_th, a_ph
    (0.0, 0.0, 0.0, 0.0, 0.5, -0.3, 200 * RPM, 0.0, 0.0),
    (0.3, 1.0, 0.35, -0.5, 1.0, 0.0, 200 * RPM, 0.8, -0.4),
    (-2.5, V_MAX, 1.5, -V_MAX, 0.0, 0.0, 300 * RPM, 1.0, 1.0),
    (3.0, -V_MAX, -1.57, V_MAX, 0.0, 0.0, -300 * RPM, -1.0, 1.0),
    (1.2, -7.0, 2.8, 9.0, -1.0, 2.0, 150 * RPM, 0.3, -1.0),
    (-0.7, 4.0, -2.2, -3.0, 2.0, -2.0, -250 * RPM, -0.6, 0.9),
]


def _reference_step(state, a, params):
    env = ScipyGyroEnv(params=params, rtol=1e-10, atol=1e-12, t_eval_points=0)
    env.reset(state)
    return env.integrate(np.asarray(a))


def run_check():
    ok = True
    nominal = Params(clip_velocities=False)
    friction = Params(friction=True, clip_velocities=False)

    # 1 + 2: one control step vs high-accuracy RK45
    worst_ang = worst_vel = worst_scipy = 0.0
    for params in (nominal, friction):
        for st in CHECK_STATES:
            state, a = st[:7], st[7:]
            ref = _reference_step(state, a, params)
            th, thd, ph, phd, _, _, omega = ([v] for v in state)
            got = np.concatenate(numpy_integrate(numpy_model(params), (th, thd, ph, phd, omega),
                                                 [a[0]], [a[1]]))
            worst_ang = max(worst_ang, abs(got[0] - ref[0]), abs(got[2] - ref[2]))
            worst_vel = max(worst_vel, abs(got[1] - ref[1]), abs(got[3] - ref[3]))
            se = ScipyGyroEnv(params=params)
            se.reset(state)
            sg = se.integrate(np.asarray(a))
            worst_scipy = max(worst_scipy, abs(sg[0] - ref[0]), abs(sg[2] - ref[2]))
    r1 = worst_ang < 1e-4 and worst_vel < 5e-3
    r2 = worst_scipy < 1e-2
    print(f"[{'PASS' if r1 else 'FAIL'}] RK4 (4 substeps) vs RK45 rtol 1e-10: "
          f"max angle err {worst_ang:.2e} rad (< 1e-4), max velocity err {worst_vel:.2e} rad/s (< 5e-3)")
    print(f"[{'PASS' if r2 else 'FAIL'}] scipy-rk45 env step (rtol 1e-3) vs reference: "
          f"max angle err {worst_scipy:.2e} rad (< 1e-2, informational)")
    ok &= r1 and r2

    # 3: energy conservation, no torque, no friction, 16 substeps, one episode
    n = len(CHECK_STATES)
    fine = numpy_model(nominal, substeps=16)
    start = [np.array([s[i] for s in CHECK_STATES]) for i in range(7)]
    omega = start[6]

    def energy(th, thd, ph, phd):
        return 0.5 * inertia_theta(ph, nominal) * thd ** 2 + 0.5 * J3 * phd ** 2

    x = tuple(start[:4])
    e0 = energy(*x)
    zero = np.zeros(n)
    for _ in range(EP_LEN):
        x = numpy_integrate(fine, (*x, omega), zero, zero)
    e1 = energy(*x)
    moving = e0 > 0
    rel = np.abs(e1 - e0)[moving] / e0[moving]
    drift_at_rest = float(np.max(np.abs(e1 - e0)[~moving])) if (~moving).any() else 0.0
    r3 = float(rel.max()) < 1e-6 and drift_at_rest < 1e-12
    print(f"[{'PASS' if r3 else 'FAIL'}] energy, no torque/friction, 16 substeps, {EP_LEN} steps: "
          f"max relative change {rel.max():.2e} (< 1e-6)")
    ok &= r3

    # 4: p_theta conservation with T_theta = 0, arbitrary T_phi, no friction
    def p_theta(th, thd, ph, phd):
        return inertia_theta(ph, nominal) * thd + J_DX3 * omega * np.sin(ph)

    x = tuple(start[:4])
    p0 = p_theta(*x)
    rng = np.random.default_rng(7)
    for _ in range(EP_LEN):
        x = numpy_integrate(fine, (*x, omega), zero, rng.uniform(-1.0, 1.0, n))
    p1 = p_theta(*x)
    # relative to |p0|, floored at the momentum scale J2 * vmax (some start at p0 = 0)
    scale = np.maximum(np.abs(p0), J2 * V_MAX)
    rel_p = float(np.max(np.abs(p1 - p0) / scale))
    r4 = rel_p < 1e-6
    print(f"[{'PASS' if r4 else 'FAIL'}] p_theta, T_theta = 0, random T_phi, 16 substeps: "
          f"max change / max(|p0|, J2 vmax) {rel_p:.2e} (< 1e-6)")
    ok &= r4

    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


# --------------------------------------------------------------------------- #
# CLI
# --------------------------------------------------------------------------- #
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variant", choices=("scipy-rk45", "numpy-rk4"), default="numpy-rk4")
    ap.add_argument("--batch", type=int, default=None,
                    help="environments (numpy-rk4: default 4096; scipy-rk45: must be 1)")
    ap.add_argument("--steps", type=int, default=None,
                    help="control steps (default 3000 for scipy-rk45, 100 batched for numpy-rk4)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--substeps", type=int, default=4, help="RK4 substeps per step (numpy-rk4)")
    ap.add_argument("--friction", choices=("none", "table3"), default="none")
    ap.add_argument("--legacy-inertia-sign", action="store_true",
                    help="use the original code's J2 + J1 sin^2 phi (model bug, off by default)")
    ap.add_argument("--json", action="store_true", help="print exactly one JSON line")
    ap.add_argument("--check", action="store_true", help="run the self-consistency test")
    args = ap.parse_args(argv)

    if args.check:
        return run_check()

    params = Params(friction=args.friction == "table3",
                    legacy_inertia_sign=args.legacy_inertia_sign)
    if args.variant == "scipy-rk45":
        batch = 1 if args.batch is None else args.batch
        if batch != 1:
            ap.error("scipy-rk45 is a single environment: --batch must be 1")
        steps = 3000 if args.steps is None else args.steps
        env_steps, secs = bench_scipy(steps, args.seed, params)
    else:
        batch = 4096 if args.batch is None else args.batch
        steps = 100 if args.steps is None else args.steps
        if batch < 1 or args.substeps < 1:
            ap.error("--batch and --substeps must be >= 1")
        env_steps, secs = bench_numpy(batch, steps, args.seed, params, args.substeps)

    rate = env_steps / secs if secs > 0 else float("inf")
    if args.json:
        print(json.dumps({
            "variant": args.variant, "batch": batch, "env_steps": env_steps,
            "seconds": round(secs, 6), "env_steps_per_s": round(rate, 1),
            "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__,
        }))
    else:
        extra = f", {args.substeps} RK4 substeps" if args.variant == "numpy-rk4" else ", RK45 rtol 1e-3"
        print(f"{args.variant}: batch {batch}{extra}: {env_steps} env steps in {secs:.3f} s "
              f"= {rate:,.0f} env steps/s (single thread, Python {platform.python_version()}, "
              f"numpy {np.__version__}, scipy {scipy.__version__})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
