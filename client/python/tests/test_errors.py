"""Bad input to the vector env: client-side checks raise clear ValueErrors before anything is
sent, the server's own refusals surface as GyroError subclasses with its code and message, a sim
server killed mid-step raises Unavailable while the other server keeps serving, and every server
keeps serving after each error."""

import os
import signal
import time

import grpc
import numpy as np
import pytest

import gyro_client as gc


def _twin(address, n=4):
    env = gc.GyroVectorEnv(n, address, seed=21, env_config={"episode_steps": 30})
    env.reset()
    return env


def test_bad_actions_are_refused_and_the_env_goes_on(sim_server):
    env, twin = _twin(sim_server.address), _twin(sim_server.address)
    try:
        good = np.full((4, 2), 0.3, np.float32)
        env.step(good), twin.step(good)
        nan = good.copy()
        nan[2, 1] = np.nan
        cases = [
            (np.zeros((4, 3)), r"shape \(4, 2\).*got \(4, 3\)"),
            (np.zeros((3, 2)), r"shape \(4, 2\).*got \(3, 2\)"),
            (np.zeros(8), r"shape \(4, 2\).*got \(8,\)"),
            (nan, r"finite.*actions\[2, 1\] = nan"),
            (np.full((4, 2), np.inf), "finite"),
            (np.full((4, 2), 1e39), "finite"),  # overflows float32
            (np.array([["a", "b"]] * 4), "numbers"),
        ]
        for actions, match in cases:
            with pytest.raises(ValueError, match=match):
                env.step(actions)
        # The server's own checks still surface (here bypassing the client's): a wrong action
        # count is INVALID_ARGUMENT, an unknown batch NOT_FOUND; neither has any effect.
        shard = env._shards[0]
        (reply,) = env._exchange([[shard.session.step_request(shard.batch_id, np.zeros(3, "<f4"))]])[0]
        assert isinstance(reply, gc.InvalidArgument)
        assert reply.code == grpc.StatusCode.INVALID_ARGUMENT and "action" in reply.message
        (reply,) = env._exchange([[shard.session.step_request(99999, np.zeros(8, "<f4"))]])[0]
        assert isinstance(reply, gc.NotFound) and reply.code == grpc.StatusCode.NOT_FOUND
        # None of that advanced the batch: it still steps in lockstep with its twin.
        for _ in range(3):
            a = np.random.default_rng(0).uniform(-1, 1, (4, 2)).astype(np.float32)
            assert np.array_equal(env.step(a)[0], twin.step(a)[0])
    finally:
        env.close()
        twin.close()


def test_server_refusals_raise_gyro_errors(sim_server):
    with pytest.raises(gc.InvalidArgument) as e:
        gc.GyroVectorEnv(2, sim_server.address, env_config={"episode_steps": 0})
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT and "episode_steps" in e.value.message
    assert "CreateBatch" in str(e.value)
    with pytest.raises(gc.InvalidArgument, match="unknown field `bogus`"):
        gc.GyroVectorEnv(2, sim_server.address, env_config={"bogus": 1})
    with pytest.raises(gc.ResourceExhausted):
        gc.GyroVectorEnv(70_000, sim_server.address)  # above --max-instances (65536)
    with pytest.raises(ValueError, match="env_config"):
        gc.GyroVectorEnv(2, sim_server.address, env_config="{not json")
    with pytest.raises(ValueError, match="num_envs"):
        gc.GyroVectorEnv(0, sim_server.address)
    with pytest.raises(ValueError, match="address"):
        gc.GyroVectorEnv(1, "http://host:1/path")
    env = gc.GyroVectorEnv(2, sim_server.address)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((2, 2)))  # before reset()
    env.close()
    # Nothing listening: Unavailable, promptly.
    t0 = time.monotonic()
    with pytest.raises(gc.Unavailable) as e:
        gc.GyroVectorEnv(1, "127.0.0.1:9")
    assert time.monotonic() - t0 < 10 and e.value.code == grpc.StatusCode.UNAVAILABLE
    # The server kept serving through all of it.
    env = gc.GyroVectorEnv(2, sim_server.address, seed=1)
    env.reset()
    env.step(np.zeros((2, 2)))
    env.close()


def test_a_server_killed_mid_step_raises_unavailable(sim_server, spawn_sim):
    doomed = spawn_sim()
    env = gc.GyroVectorEnv(6, addresses=[sim_server.address, doomed.address], seed=4)
    survivor = gc.GyroVectorEnv(3, sim_server.address, seed=4)
    try:
        env.reset()
        survivor.reset()
        a = np.zeros((6, 2), np.float32)
        for _ in range(5):
            env.step(a)
        doomed.kill()
        t0 = time.monotonic()
        with pytest.raises(gc.Unavailable) as e:
            for _ in range(100):  # the first step after the kill fails; allow for buffering
                env.step(a)
        assert time.monotonic() - t0 < 10
        assert e.value.code == grpc.StatusCode.UNAVAILABLE and doomed.address in str(e.value)
        # The env needs a reset now, and a reset needs the lost server back.
        with pytest.raises(RuntimeError, match="reset"):
            env.step(a)
        with pytest.raises(gc.Unavailable):
            env.reset()
        # The other server keeps serving: the running env and a new one both step.
        survivor.step(np.zeros((3, 2)))
        fresh = gc.GyroVectorEnv(2, sim_server.address, seed=4)
        fresh.reset()
        fresh.step(np.zeros((2, 2)))
        fresh.close()
        # A new server at another address: an env over it and the survivor works.
        replacement = spawn_sim()
        env2 = gc.GyroVectorEnv(6, addresses=[sim_server.address, replacement.address], seed=4)
        env2.reset()
        env2.step(a)
        env2.close()
    finally:
        env.close()
        survivor.close()


def _wait_stopped(pid, secs=5.0):
    """Until every thread of the process is stopped (SIGSTOP takes effect asynchronously)."""
    deadline = time.monotonic() + secs
    while time.monotonic() < deadline:
        states = []
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                states.append(f.read().rsplit(")", 1)[1].split()[0])
        if all(s in ("T", "t") for s in states):
            return
        time.sleep(0.01)
    raise AssertionError(f"process {pid} did not stop")


def test_a_frozen_server_runs_into_the_timeout(spawn_sim):
    frozen = spawn_sim()
    env = gc.GyroVectorEnv(2, frozen.address, seed=1, timeout=1.0)
    try:
        env.reset()
        env.step(np.zeros((2, 2)))
        os.kill(frozen.proc.pid, signal.SIGSTOP)
        _wait_stopped(frozen.proc.pid)
        t0 = time.monotonic()
        with pytest.raises(gc.DeadlineExceeded) as e:
            env.step(np.zeros((2, 2)))
        assert 0.9 < time.monotonic() - t0 < 5 and "within 1.0 s" in e.value.message
        os.kill(frozen.proc.pid, signal.SIGCONT)
        # The streams were dropped; a reset opens new ones and the env goes on.
        env.reset()
        env.step(np.zeros((2, 2)))
    finally:
        os.kill(frozen.proc.pid, signal.SIGCONT)
        env.close()
    with pytest.raises(ValueError, match="timeout"):
        gc.GyroVectorEnv(1, frozen.address, timeout=0)
