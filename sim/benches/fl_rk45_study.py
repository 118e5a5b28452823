#!/usr/bin/env python3
"""Does the report's RK45 (rtol 1e-3) explain its FL MAE (0.2434 / 0.2931 rad)?

Closed loop: the spec section 7 FL controller (its own model: nominal inertias,
correct sign M = J2 - J1 sin^2 phi, Table 3 viscous friction, sigma = 3, actions
T/(10 k), NOT clipped) driving the plant of ``python_env.py`` configured like the
original code: legacy inertia sign J2 + J1 sin^2 phi, frictionless, no action
saturation, gimbal velocities clipped to +-100 RPM after each 50 ms step.

N trials (default 200) from seeded random starts (spec section 4 reset ranges,
drawn in python_env's order th, thd, ph, phd, th_ref, ph_ref, omega from one
numpy Generator), 110 steps, 441 angle samples per trial (initial + 4 per step),
integrated three ways on the SAME initial conditions:

  a) solve_ivp RK45 rtol 1e-3, atol 1e-6 (the report's), t_eval = quarter points
  b) solve_ivp RK45 rtol 1e-10, atol 1e-12 (accurate reference)
  c) fixed RK4, 4 substeps of 12.5 ms (sample after each substep), vectorized

Extra (same starts): RK45 rtol 1e-3 with saturated actions; RK4 with saturated actions, correct plant sign,
Table 3 plant friction; and a bootstrap of the original "20 seeds drawn with
replacement" sampling over the per-trial results of (a).

Metrics (spec section 8): MAE = mean over samples of |wrap(angle - ref)|,
averaged over trials; converged = all |d angle| <= 0.025 between consecutive
samples from index 330; in bounds = converged and final |error| <= 0.05;
settling = time of last sample with |error| > 0.05, averaged over in-bound trials.

Run:  OMP_NUM_THREADS=1 python3 sim/benches/fl_rk45_study.py [--trials 200] [--seed 0]
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
             "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import python_env as pe  # noqa: E402

PI = math.pi
SIGMA_TH = SIGMA_PH = 3.0
BOUND = 0.05
CONV_TOL = 0.025
N_SAMPLES = 4 * pe.EP_LEN + 1          # 441
CONV_START = 330                       # last 25 % of the samples
DT_SAMPLE = pe.DT / 4
T_EVAL = np.array([0.25, 0.5, 0.75, 1.0]) * pe.DT


def wrap(x):
    return (x + PI) % (2 * PI) - PI


def fl_action(th, thd, ph, phd, th_ref, ph_ref, w):
    """Spec section 7 FL law with the controller's own model (works on scalars or arrays)."""
    s, c = np.sin(ph), np.cos(ph)
    m = pe.J2 - pe.J1 * s * s                       # correct sign
    e_th = wrap(th_ref - th)
    e_ph = wrap(ph_ref - ph)
    t_th = (m * (SIGMA_TH ** 2 * e_th - 2 * SIGMA_TH * thd) + pe.F_VR_TABLE3 * thd
            - pe.J1 * 2 * s * c * thd * phd + pe.J_DX3 * w * c * phd)
    t_ph = (pe.J3 * SIGMA_PH * (SIGMA_PH * e_ph - 2 * phd) + pe.J1 * s * c * thd * thd
            + pe.F_VB_TABLE3 * phd - pe.J_DX3 * w * c * thd)
    return t_th / (pe.U_MAX * pe.K_THETA), t_ph / (pe.U_MAX * pe.K_PHI)


def draw_starts(n, seed):
    r = np.random.default_rng(seed)
    v, om = pe.V_MAX, pe.OMEGA_MAX
    out = []
    for _ in range(n):
        out.append((r.uniform(-PI, PI), r.uniform(-v, v), r.uniform(-PI, PI), r.uniform(-v, v),
                    r.uniform(-PI, PI), r.uniform(-PI, PI), r.uniform(-om, om)))
    return np.array(out)


def run_rk45(starts, params, rtol, atol):
    """Returns angles (n, 441, 2) and total RHS evaluations."""
    n = len(starts)
    ang = np.empty((n, N_SAMPLES, 2))
    nfev = 0
    for i, st in enumerate(starts):
        env = pe.ScipyGyroEnv(params=params, rtol=rtol, atol=atol, t_eval_points=0)
        env.reset(tuple(st))
        x = env.x.copy()
        ang[i, 0] = x[0], x[2]
        for k in range(pe.EP_LEN):
            a = fl_action(x[0], x[1], x[2], x[3], env.th_ref, env.ph_ref, env.omega)
            a = np.array(a)
            if params.saturate_actions:
                a = np.clip(a, -1.0, 1.0)
            res = solve_ivp(env._rhs, (0.0, pe.DT), x, method="RK45", t_eval=T_EVAL,
                            rtol=rtol, atol=atol,
                            args=(pe.K_THETA * pe.U_MAX * a[0], pe.K_PHI * pe.U_MAX * a[1]))
            nfev += res.nfev
            ang[i, 1 + 4 * k:5 + 4 * k, 0] = res.y[0]
            ang[i, 1 + 4 * k:5 + 4 * k, 1] = res.y[2]
            x = res.y[:, -1].copy()
            if params.clip_velocities:
                x[1] = min(max(x[1], -pe.V_MAX), pe.V_MAX)
                x[3] = min(max(x[3], -pe.V_MAX), pe.V_MAX)
    return ang


def run_rk4(starts, params, substeps=4):
    """Vectorized over trials; records after each substep (substeps must be 4)."""
    assert substeps == 4
    n = len(starts)
    b = pe.NumpyGyroBatch(n, params=params, substeps=1)
    b.h = pe.DT / substeps
    b.set_state(*[starts[:, j].copy() for j in range(7)])
    ang = np.empty((n, N_SAMPLES, 2))
    ang[:, 0, 0], ang[:, 0, 1] = b.th, b.ph
    for k in range(pe.EP_LEN):
        a_th, a_ph = fl_action(b.th, b.thd, b.ph, b.phd, b.th_ref, b.ph_ref, b.omega)
        if params.saturate_actions:
            a_th, a_ph = np.clip(a_th, -1, 1), np.clip(a_ph, -1, 1)
        t_th, t_ph = pe.K_THETA * pe.U_MAX * a_th, pe.K_PHI * pe.U_MAX * a_ph
        for q in range(substeps):
            b.integrate(t_th, t_ph)
            ang[:, 1 + 4 * k + q, 0], ang[:, 1 + 4 * k + q, 1] = b.th, b.ph
        if params.clip_velocities:
            np.clip(b.thd, -pe.V_MAX, pe.V_MAX, out=b.thd)
            np.clip(b.phd, -pe.V_MAX, pe.V_MAX, out=b.phd)
    return ang


def metrics(ang, starts):
    refs = starts[:, [4, 5]]                                   # (n, 2)
    err = np.abs(wrap(ang - refs[:, None, :]))                 # (n, 441, 2)
    mae_trial = err.mean(axis=1)                               # (n, 2)
    conv = np.all(np.abs(np.diff(ang[:, CONV_START:, :], axis=1)) <= CONV_TOL, axis=1)
    inb = conv & (err[:, -1, :] <= BOUND)
    out_idx = np.where(err > BOUND, np.arange(N_SAMPLES)[None, :, None], -1).max(axis=1)
    settle = np.maximum(out_idx, 0) * DT_SAMPLE                # (n, 2)
    res = {}
    for j, ax in enumerate(("th", "ph")):
        res[ax] = {
            "mae": float(mae_trial[:, j].mean()),
            "in_bounds_pct": float(100 * inb[:, j].mean()),
            "settling_s": float(settle[inb[:, j], j].mean()) if inb[:, j].any() else float("nan"),
        }
    res["success_pct"] = float(100 * (inb[:, 0] & inb[:, 1]).mean())
    return res, mae_trial


def compare(ang_x, ang_y, mae_x, mae_y):
    d_final = np.abs(ang_x[:, -1, :] - ang_y[:, -1, :])
    return {
        "final_diff_gt_pi": [int((d_final[:, j] > PI).sum()) for j in range(2)],
        "mae_diff_gt_0.05": [int((np.abs(mae_x[:, j] - mae_y[:, j]) > 0.05).sum()) for j in range(2)],
        "mae_diff_max": [float("%.2e" % np.abs(mae_x[:, j] - mae_y[:, j]).max()) for j in range(2)],
        "angle_diff_max_any_sample": [float("%.2e" % np.abs(ang_x[:, :, j] - ang_y[:, :, j]).max())
                                      for j in range(2)],
    }


def bootstrap20(mae_trial, n_trials, reps, seed):
    """The original protocol: n_trials episodes, each from one of 20 seeds drawn with
    replacement. Emulated: pick 20 of our starts, then n_trials draws among them."""
    r = np.random.default_rng(seed)
    n = len(mae_trial)
    vals = np.empty((reps, 2))
    for k in range(reps):
        pool = r.choice(n, min(20, n), replace=False)
        picks = pool[r.integers(0, len(pool), n_trials)]
        vals[k] = mae_trial[picks].mean(axis=0)
    q = np.percentile(vals, [5, 50, 95], axis=0)
    return {
        "p5_p50_p95_th": [round(float(v), 4) for v in q[:, 0]],
        "p5_p50_p95_ph": [round(float(v), 4) for v in q[:, 1]],
        "share_th_ge_0.2434": round(float((vals[:, 0] >= 0.2434).mean()), 4),
        "share_ph_ge_0.2931": round(float((vals[:, 1] >= 0.2931).mean()), 4),
        "share_both": round(float(((vals[:, 0] >= 0.2434) & (vals[:, 1] >= 0.2931)).mean()), 4),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--extra-seeds", type=int, default=5,
                    help="further start seeds evaluated with RK4 only (seed spread)")
    args = ap.parse_args(argv)

    plant = pe.Params(friction=False, legacy_inertia_sign=True,
                      clip_velocities=True, saturate_actions=False)
    starts = draw_starts(args.trials, args.seed)
    runs, angs, maes, secs = {}, {}, {}, {}

    def record(name, fn):
        t0 = time.perf_counter()
        angs[name] = fn()
        secs[name] = round(time.perf_counter() - t0, 1)
        runs[name], maes[name] = metrics(angs[name], starts)

    record("a_rk45_rtol1e-3", lambda: run_rk45(starts, plant, 1e-3, 1e-6))
    record("b_rk45_rtol1e-10", lambda: run_rk45(starts, plant, 1e-10, 1e-12))
    record("c_rk4_4sub", lambda: run_rk4(starts, plant))
    # extras
    record("a_rk45_rtol1e-3_saturated", lambda: run_rk45(starts, pe.Params(
        friction=False, legacy_inertia_sign=True, clip_velocities=True, saturate_actions=True),
        1e-3, 1e-6))
    record("rk4_saturated", lambda: run_rk4(starts, pe.Params(
        friction=False, legacy_inertia_sign=True, clip_velocities=True, saturate_actions=True)))
    record("rk4_correct_sign", lambda: run_rk4(starts, pe.Params(
        friction=False, legacy_inertia_sign=False, clip_velocities=True, saturate_actions=False)))
    record("rk4_friction_t3", lambda: run_rk4(starts, pe.Params(
        friction=True, legacy_inertia_sign=True, clip_velocities=True, saturate_actions=False)))

    cmp_ab = compare(angs["a_rk45_rtol1e-3"], angs["b_rk45_rtol1e-10"],
                     maes["a_rk45_rtol1e-3"], maes["b_rk45_rtol1e-10"])
    cmp_cb = compare(angs["c_rk4_4sub"], angs["b_rk45_rtol1e-10"],
                     maes["c_rk4_4sub"], maes["b_rk45_rtol1e-10"])

    seed_spread = []
    for s in range(args.seed + 1, args.seed + 1 + args.extra_seeds):
        st = draw_starts(args.trials, s)
        m, _ = metrics(run_rk4(st, plant), st)
        seed_spread.append((s, round(m["th"]["mae"], 4), round(m["ph"]["mae"], 4)))

    boot = bootstrap20(maes["a_rk45_rtol1e-3"], args.trials, 4000, args.seed + 12345)
    boot_sat = bootstrap20(maes["a_rk45_rtol1e-3_saturated"], args.trials, 4000, args.seed + 12345)

    print(f"FL closed loop, {args.trials} trials, start seed {args.seed}; plant: legacy sign, "
          f"frictionless, unsaturated, velocity clip (extras as named)\n")
    print("| run | θ MAE | φ MAE | θ settle [s] | φ settle [s] | in-bounds θ/φ % | success % | time [s] |")
    print("|---|---|---|---|---|---|---|---|")
    print("| report (spec §9) | 0.2434 | 0.2931 | 1.79 | 1.90 | 100/100 | - | - |")
    for name, r in runs.items():
        print(f"| {name} | {r['th']['mae']:.4f} | {r['ph']['mae']:.4f} | {r['th']['settling_s']:.3f} | "
              f"{r['ph']['settling_s']:.3f} | {r['th']['in_bounds_pct']:.1f}/{r['ph']['in_bounds_pct']:.1f} | "
              f"{r['success_pct']:.1f} | {secs[name]} |")
    print(f"\n(a) vs (b): trials with final angles differing > π (θ, φ): {cmp_ab['final_diff_gt_pi']}; "
          f"per-trial MAE differing > 0.05 (θ, φ): {cmp_ab['mae_diff_gt_0.05']}; "
          f"max per-trial MAE diff: {cmp_ab['mae_diff_max']}; "
          f"max |angle diff| over all samples: {cmp_ab['angle_diff_max_any_sample']}")
    print(f"(c) vs (b): final > π: {cmp_cb['final_diff_gt_pi']}; MAE > 0.05: {cmp_cb['mae_diff_gt_0.05']}; "
          f"max MAE diff: {cmp_cb['mae_diff_max']}; max angle diff: {cmp_cb['angle_diff_max_any_sample']}")
    print(f"RK4 MAE (θ, φ) for start seeds {[s for s, _, _ in seed_spread]}: "
          f"{[(a, b) for _, a, b in seed_spread]}")
    print(f"20-seeds-with-replacement bootstrap of (a): {boot}")
    print(f"same, of (a) saturated: {boot_sat}")
    print(json.dumps({"trials": args.trials, "seed": args.seed, "runs": runs, "seconds": secs,
                      "a_vs_b": cmp_ab, "c_vs_b": cmp_cb, "rk4_seed_spread": seed_spread,
                      "bootstrap20_a": boot,
                      "bootstrap20_a_saturated": boot_sat}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
