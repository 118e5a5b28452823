"""Holds the Python evaluator of ``sb3_sac.py`` (spec §8 over ``GyroVectorEnv``) against
``gyro-server eval``, with the feedback-linearization controller (spec §7) acting on the state
each observation shows.

Both evaluate the same 200 initial conditions (the evaluation seed) with the same controller;
the Python side rebuilds the 3 in-step samples of the protocol with the NumPy model from float32
observations, so MAE and MSSE agree to ≈1e-8 rad (measured: 2e-10 and 5e-10), and the success
rate, in-bounds and unsteady shares exactly. Needs gyro_client, numpy and the release
``gyro-server`` (``GYRO_BIN`` overrides the path); no torch. About 5 s.

Run: ``python -m pytest client/python/examples/test_evaluator.py``
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess

import numpy as np
import pytest

import sb3_sac

SERVER = pathlib.Path(os.environ.get("GYRO_BIN", sb3_sac.ROOT / "target/release/gyro-server"))


@pytest.fixture(scope="module")
def server_url():
    if not SERVER.exists():
        pytest.fail(f"{SERVER} is missing: cargo build --release -p gyro-server, or GYRO_BIN")
    proc, url = sb3_sac.start_server(SERVER)
    yield url
    proc.terminate()
    proc.wait(timeout=10)


def test_fl_through_grpc_matches_gyro_server_eval(server_url):
    from gyro_client import GyroVectorEnv

    ours = sb3_sac.protocol_metrics(*sb3_sac.rollout(
        lambda n: GyroVectorEnv(n, server_url), sb3_sac.fl_policy))
    rust = json.loads(subprocess.run([str(SERVER), "eval", "--policy", "fl", "--json"],
                                     capture_output=True, text=True, check=True).stdout)
    assert ours["trials"] == rust["trials"] == 200
    assert ours["success_rate"] == rust["success_rate"]
    for ax in ("theta", "phi"):
        assert ours[ax]["in_bounds"] == rust[ax]["in_bounds"]
        assert ours[ax]["unsteady"] == rust[ax]["unsteady"]
        assert abs(ours[ax]["mae"] - rust[ax]["mae"]) < 1e-7, ax
        assert abs(ours[ax]["msse"] - rust[ax]["msse"]) < 1e-7, ax


def test_the_metrics_see_a_failing_policy():
    """A policy that never moves the gimbals from rest fails: the success criterion is live."""
    obs = np.zeros((111, 3, 9), np.float32)
    obs[:, :, 0] = obs[:, :, 3] = 1.0  # θ = φ = 0 at rest
    obs[:, :, 6] = 0.5  # θ_ref = π/2: 1.57 rad away
    res = sb3_sac.protocol_metrics(obs, np.zeros((110, 3, 2), np.float32))
    assert res["success_rate"] == 0.0
    assert res["theta"]["in_bounds"] == 0.0 and res["phi"]["in_bounds"] == 1.0
    assert abs(res["theta"]["mae"] - np.pi / 2) < 1e-6
