"""gyro_client's Gymnasium environments against a real `gyro-server sim`: Gymnasium's env checker
on the registered single env, the vector env's API (spaces, dtypes, fresh arrays, make_vec), the
NEXT_STEP autoreset as Gymnasium's own RecordEpisodeStatistics reads it, the single env as
instance 0 of the vector env's stream, seeds, options and config arguments."""

import asyncio
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.utils.passive_env_checker import check_obs
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers.vector import RecordEpisodeStatistics

import gyro_client as gc


def test_env_checker_passes_on_the_registered_single_env(sim_server):
    # Every warning the checker (or the passive checker gymnasium.make adds) would print fails.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make("gyro/Gyroscope-v0", address=sim_server.address, env_config={"episode_steps": 20})
        try:
            assert isinstance(env.unwrapped, gc.GyroEnv)
            check_env(env.unwrapped)
            # Through the wrappers gymnasium.make adds (PassiveEnvChecker, OrderEnforcing).
            obs, info = env.reset(seed=0)
            assert obs in env.observation_space and info == {}
            for _ in range(25):
                obs, r, term, trunc, info = env.step(env.action_space.sample())
                assert obs in env.observation_space and isinstance(r, float)
                if term or trunc:
                    assert trunc and not term
                    obs, _ = env.reset()
        finally:
            env.close()
    # The module:id form imports gyro_client itself.
    env = gym.make("gyro_client:gyro/Gyroscope-v0", address=sim_server.address)
    env.close()


def test_vector_env_api(sim_server):
    n = 6
    env = gym.make_vec(
        "gyro/Gyroscope-v0",
        num_envs=n,
        vectorization_mode="vector_entry_point",
        address=sim_server.address,
        seed=3,
    )
    try:
        assert isinstance(env, gc.GyroVectorEnv) and env.num_envs == n
        assert env.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
        assert env.single_observation_space == gym.spaces.Box(-1, 1, (9,), np.float32)
        assert env.single_action_space == gym.spaces.Box(-1, 1, (2,), np.float32)
        assert env.observation_space.shape == (n, 9) and env.action_space.shape == (n, 2)
        assert env.episode_steps == 110 and env.control_period_s == pytest.approx(0.05)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            obs, info = env.reset()
            check_obs(obs, env.observation_space, "reset")
            assert info["first"].all() and info["_first"].all()
            seen = [obs]
            env.action_space.seed(0)
            for _ in range(5):
                obs, rew, term, trunc, info = env.step(env.action_space.sample())
                check_obs(obs, env.observation_space, "step")
                assert obs.dtype == np.float32 and obs.shape == (n, 9) and obs.flags.writeable
                assert rew.dtype == np.float32 and rew.shape == (n,)
                assert term.dtype == bool and trunc.dtype == bool and term.shape == (n,)
                assert not info["first"].any()
                assert all(not np.shares_memory(obs, s) for s in seen)
                seen.append(obs)
        # A list of actions and float64 work too (cast to float32).
        env.step([[0.5, -0.5]] * n)
        env.step(np.zeros((n, 2), np.float64))
    finally:
        env.close()
    assert env.closed
    env.close()  # twice is fine
    with pytest.raises(RuntimeError, match="closed"):
        env.step(np.zeros((n, 2)))


def test_next_step_autoreset_as_gymnasium_reads_it(sim_server):
    steps, n = 5, 4
    env = RecordEpisodeStatistics(
        gc.GyroVectorEnv(n, sim_server.address, seed=1, env_config={"episode_steps": steps})
    )
    try:
        obs, _ = env.reset()
        rng = np.random.default_rng(0)
        returns = np.zeros(n)
        for t in range(1, steps + 1):
            last = obs
            obs, rew, term, trunc, info = env.step(rng.uniform(-1, 1, (n, 2)))
            returns += rew
            assert not term.any()
            assert trunc.all() == (t == steps) and trunc.any() == (t == steps)
        # The step that ended the episode returned its final observation and statistics.
        assert info["_episode"].all()
        assert (info["episode"]["l"] == steps).all()
        np.testing.assert_allclose(info["episode"]["r"], returns, rtol=1e-5)
        final = obs
        # NEXT_STEP: the next step ignores the action and returns the first observation.
        obs, rew, term, trunc, info = env.step(np.full((n, 2), 0.9))
        assert info["first"].all() and (rew == 0).all() and not term.any() and not trunc.any()
        assert not np.array_equal(obs, final) and not np.array_equal(obs, last)
        obs, rew, term, trunc, info = env.step(np.zeros((n, 2)))
        assert not info["first"].any() and (rew != 0).all()
    finally:
        env.close()


def test_single_env_is_instance_zero_of_the_vector_stream(sim_server):
    cfg = {"episode_steps": 4}
    single = gc.GyroEnv(sim_server.address, env_config=cfg)
    vec = gc.GyroVectorEnv(1, sim_server.address, seed=9, env_config=cfg)
    try:
        rng = np.random.default_rng(5)
        s_obs, _ = single.reset(seed=9)
        v_obs, _ = vec.reset()
        assert np.array_equal(s_obs, v_obs[0])
        for episode in range(3):
            for t in range(4):
                a = rng.uniform(-1, 1, 2).astype(np.float32)
                s_obs, s_r, s_term, s_trunc, _ = single.step(a)
                v_obs, v_r, v_term, v_trunc, v_info = vec.step(a[None])
                assert np.array_equal(s_obs, v_obs[0]) and s_r == v_r[0]
                assert (s_trunc, s_term) == (bool(v_trunc[0]), bool(v_term[0])) == (t == 3, False)
            with pytest.raises(RuntimeError, match="reset"):
                single.step(a)
            s_obs, _ = single.reset()
            v_obs, _, _, _, v_info = vec.step(np.zeros((1, 2)))
            assert v_info["first"][0] and np.array_equal(s_obs, v_obs[0])
    finally:
        single.close()
        vec.close()


def test_seeds_options_and_config_arguments(sim_server, monkeypatch):
    env = gc.GyroVectorEnv(3, sim_server.address, seed=5, env_config={"episode_steps": 10})
    try:
        a, _ = env.reset()
        b, _ = env.reset(seed=5)
        assert np.array_equal(a, b)  # the same seed recreates the same episodes
        c, _ = env.reset(seed=6)
        assert not np.array_equal(a, c)
        d, _ = env.reset()  # no seed: the next episodes of the stream
        assert not np.array_equal(c, d)
        # A new env_config by options, with the same seed: truncation after 3 steps.
        env.reset(options={"env_config": {"episode_steps": 3}})
        assert env.episode_steps == 3 and '"episode_steps": 3' in env.env_config_json
        for t in range(3):
            _, _, _, trunc, _ = env.step(np.zeros((3, 2)))
        assert trunc.all()
        with pytest.raises(ValueError, match="unknown reset options"):
            env.reset(options={"bogus": 1})
        with pytest.raises(ValueError, match="seed"):
            env.reset(seed=-1)
        with pytest.raises(ValueError, match="seed"):
            env.reset(seed=[1, 2, 3])
    finally:
        env.close()

    # The randomization preset lands in the EnvConfig and changes the dynamics.
    runs = {}
    for preset in ("none", "report"):
        e = gc.GyroVectorEnv(4, sim_server.address, seed=2, randomization=preset)
        e.reset()
        for _ in range(10):
            obs, *_ = e.step(np.full((4, 2), 0.7))
        runs[preset] = obs
        assert f'"randomization": "{preset}"' in e.env_config_json
        e.close()
    assert not np.array_equal(runs["none"], runs["report"])
    with pytest.raises(ValueError, match="unknown randomization preset"):
        gc.GyroVectorEnv(1, sim_server.address, randomization="reprot")
    with pytest.raises(ValueError, match="contradicts"):
        gc.GyroVectorEnv(
            1, sim_server.address, randomization="report", env_config={"randomization": "none"}
        )
    # make_vec's max_episode_steps is EnvConfig.episode_steps.
    e = gym.make_vec("gyro/Gyroscope-v0", 2, address=sim_server.address, max_episode_steps=7)
    assert e.episode_steps == 7
    e.close()

    # The address defaults to $GYRO_SIM (the http:// form the server prints works too).
    monkeypatch.setenv("GYRO_SIM", f"http://{sim_server.address}")
    e = gc.GyroVectorEnv(2)
    assert e.addresses == [f"http://{sim_server.address}"]
    e.reset()
    e.close()


def test_works_inside_a_running_event_loop(sim_server):
    # As in Jupyter or an async app: the client's loop then runs in a helper thread.
    def episode():
        env = gc.GyroVectorEnv(3, sim_server.address, seed=8)
        try:
            obs, _ = env.reset()
            for _ in range(5):
                obs, *_ = env.step(np.full((3, 2), 0.2))
            return obs
        finally:
            env.close()

    async def inside():
        return episode()

    assert np.array_equal(asyncio.run(inside()), episode())
