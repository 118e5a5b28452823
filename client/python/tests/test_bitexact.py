"""GyroVectorEnv over gRPC against the Rust in-process BatchEnv (`gyro-server simulate`), bit for
bit: the same seed, config and actions give equal float32 observations and rewards and equal
flags, step by step across autoresets, over one sim server and sharded over two (where the
learner's sharding scheme gives shard j > 0 the seed instance_seed(seed, j))."""

import json

import numpy as np
import pytest

import gyro_client as gc

SEED = 7
T = 50
CONFIG = {"episode_steps": 20}


def _actions(n):
    # Beyond [-1, 1] on purpose: the server's clipping must match the in-process one's.
    rng = np.random.default_rng(1234)
    return rng.uniform(-1.2, 1.2, size=(T, n, 2)).astype(np.float32)


def _run(env, actions):
    """The env's arrays in `gyro-server simulate`'s layout: row 0 the reset, then T steps."""
    obs, info = env.reset()
    rows = [(obs, np.zeros(env.num_envs, np.float32), np.zeros(env.num_envs, bool),
             np.zeros(env.num_envs, bool), info["first"])]
    for a in actions:
        o, r, term, trunc, info = env.step(a)
        rows.append((o, r, term, trunc, info["first"]))
    return {
        "observations": np.stack([x[0] for x in rows]),
        "rewards": np.stack([x[1] for x in rows]),
        "terminated": np.stack([x[2] for x in rows]),
        "truncated": np.stack([x[3] for x in rows]),
        "first": np.stack([x[4] for x in rows]),
    }


def _assert_same(got, ref, cols=slice(None)):
    obs, rew = ref["observations"][:, cols], ref["rewards"][:, cols]
    assert ref["observations"].dtype == np.float32 and ref["rewards"].dtype == np.float32
    assert got["observations"].shape == obs.shape
    # Exact float32 equality (np.array_equal), not closeness.
    assert np.array_equal(got["observations"], obs)
    assert np.array_equal(got["rewards"][1:], rew[1:])
    for flag in ("terminated", "truncated", "first"):
        assert np.array_equal(got[flag], ref[flag][:, cols].astype(bool)), flag


def test_one_server_equals_batch_env_bit_for_bit(sim_server, simulate):
    n = 8
    actions = _actions(n)
    ref = simulate(SEED, actions, json.dumps(CONFIG))
    assert ref["observations"].shape == (T + 1, n, 9)
    # The run crosses autoresets: truncation at step 20, the new episode's first observation at
    # step 21 (its action ignored), truncation again 20 steps later (41), first at 42.
    assert [int(t) for t in np.flatnonzero(ref["truncated"].all(axis=1))] == [20, 41]
    assert [int(t) for t in np.flatnonzero(ref["first"].all(axis=1))] == [0, 21, 42]
    assert not ref["truncated"][:, :].any(axis=1)[[t for t in range(T + 1) if t not in (20, 41)]].any()
    env = gc.GyroVectorEnv(n, sim_server.address, seed=SEED, env_config=CONFIG)
    try:
        got = _run(env, actions)
    finally:
        env.close()
    _assert_same(got, ref)
    # An episode's first observation has reward 0 on both sides.
    assert (ref["rewards"][21] == 0).all() and (got["rewards"][21] == 0).all()


@pytest.mark.parametrize("n", [8, 7])
def test_two_servers_shard_as_the_learner_does(sim_server, sim_server_b, simulate, n):
    actions = _actions(n)
    env = gc.GyroVectorEnv(
        n, addresses=[sim_server.address, sim_server_b.address], seed=SEED, env_config=CONFIG
    )
    try:
        shards = env.shards
        got = _run(env, actions)
    finally:
        env.close()
    half = n // 2
    assert [(s["address"], s["start"], s["length"]) for s in shards] == [
        (sim_server.address, 0, half),
        (sim_server_b.address, half, n - half),
    ]
    assert shards[0]["seed"] == SEED and shards[1]["seed"] == gc.instance_seed(SEED, 1)
    # Shard 0 holds instances 0..half of BatchEnv(n, seed): the same numbers as one server.
    ref = simulate(SEED, actions, json.dumps(CONFIG))
    _assert_same({k: v[:, :half] for k, v in got.items()}, ref, slice(0, half))
    # Shard 1 is BatchEnv(n - half, instance_seed(seed, 1)).
    ref1 = simulate(gc.instance_seed(SEED, 1), actions[:, half:], json.dumps(CONFIG))
    _assert_same({k: v[:, half:] for k, v in got.items()}, ref1)
    # ... which are other episodes than instances half.. of the one-server batch.
    assert not np.array_equal(got["observations"][0, half:], ref["observations"][0, half:])
