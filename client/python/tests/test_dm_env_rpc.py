"""dm_env_rpc v1 on `gyro-server sim`, driven by the PyPI package `dm-env-rpc` unchanged.

Only third-party code talks to the server here: `dm_env_rpc.v1.connection` (the package's
stream client), `dm_env_adaptor` (its `dm_env.Environment`), its generated messages, grpcio and
numpy; gyro_client is not imported. The server is our release binary (``$GYRO_BIN``, default
``<repo>/target/release/gyro-server``), started here on a free loopback port.

Checked: the specs, reset → FIRST, 110 steps → LAST at the 110th with discount 1 (a time limit),
reset again and a step after LAST (the next sequence), batched worlds (leading dimension
count), the trajectory equal bit for bit to ``gyro-server simulate`` (the in-process Rust
BatchEnv) when the binary has that command, determinism by seed, every error raised as the
package's DmEnvRpcError with the right code and the server still serving after them, and
Gymnasium's env checker over the adaptor through shimmy's dm_env→Gymnasium conversions.

Run: ``GYRO_BIN=... pytest --noconftest client/python/tests/test_dm_env_rpc.py`` (needs
``pip install dm-env-rpc pytest``; the Gymnasium test also ``shimmy gymnasium``).
"""

from __future__ import annotations

import os
import re
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import dm_env
import grpc
import numpy as np
import pytest
from dm_env_rpc.v1 import connection as dm_connection
from dm_env_rpc.v1 import dm_env_adaptor
from dm_env_rpc.v1 import dm_env_rpc_pb2 as pb
from dm_env_rpc.v1 import error as dm_error
from dm_env_rpc.v1 import tensor_utils

REPO = Path(__file__).resolve().parents[3]
GYRO_BIN = os.environ.get("GYRO_BIN") or str(REPO / "target" / "release" / "gyro-server")
LISTENING = re.compile(r"gyro-server sim listening on http://(\S+)")
EPISODE = 110

# google.rpc.Code values
INVALID_ARGUMENT, NOT_FOUND, RESOURCE_EXHAUSTED, FAILED_PRECONDITION = 3, 5, 8, 9


def _env():
    env = {k: v for k, v in os.environ.items() if not k.startswith("GYRO_")}
    env.setdefault("RUST_LOG", "warn")
    return env


class SimServer:
    """`gyro-server sim --listen 127.0.0.1:0 EXTRA...`; the address is read from its stdout."""

    def __init__(self, *extra: str):
        if not os.access(GYRO_BIN, os.X_OK):
            pytest.fail(f"no gyro-server at {GYRO_BIN}: cargo build --release -p gyro-server")
        self.proc = subprocess.Popen(
            [GYRO_BIN, "sim", "--listen", "127.0.0.1:0", *extra],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=_env(),
            text=True,
        )
        self.lines: list[str] = []
        self.address: str | None = None
        ready = threading.Event()

        def drain():
            # Reads for the whole life of the process so a full pipe never blocks the server.
            for line in self.proc.stdout:
                self.lines.append(line)
                m = LISTENING.search(line)
                if m and self.address is None:
                    self.address = m.group(1)
                    ready.set()
            ready.set()

        threading.Thread(target=drain, daemon=True).start()
        ready.wait(60)
        if self.address is None:
            self.stop()
            pytest.fail("gyro-server sim did not start:\n" + "".join(self.lines))

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def connect(self) -> dm_connection.Connection:
        # The package's own helper: a channel with local credentials (plaintext on loopback).
        return dm_connection.create_secure_channel_and_connect(self.address, timeout=10)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


@pytest.fixture(scope="module")
def dm_server():
    s = SimServer()
    yield s
    s.stop()


def actions_for(t: int, n: int) -> np.ndarray:
    """Deterministic in-bounds actions [n, 2] for step t."""
    i = np.arange(n, dtype=np.float64)
    return np.stack([np.sin(0.3 * t + i), 0.9 * np.cos(0.2 * t + 0.5 * i)], -1).astype(np.float32)


def run_episode(env, n: int, steps: int = EPISODE):
    """reset, then `steps` steps; returns (timesteps, the actions sent [steps, n, 2])."""
    timesteps = [env.reset()]
    sent = []
    for t in range(1, steps + 1):
        a = actions_for(t, n)
        sent.append(a)
        timesteps.append(env.step({"action": a if n > 1 else a[0]}))
    return timesteps, np.stack(sent)


def test_a_session_through_dm_env_adaptor(dm_server):
    t0 = time.perf_counter()
    conn = dm_server.connect()
    env, world = dm_env_adaptor.create_and_join_world(
        conn, create_world_settings={"seed": 42}, join_world_settings={}
    )
    assert world.startswith("world-")
    # Specs: one gyroscope has the plain shapes.
    a_spec = env.action_spec()["action"]
    assert isinstance(a_spec, dm_env.specs.BoundedArray)
    assert a_spec.shape == (2,) and a_spec.dtype == np.float32
    assert np.all(a_spec.minimum == -1) and np.all(a_spec.maximum == 1)
    o_spec = env.observation_spec()
    assert set(o_spec) == {"observation"}  # reward is routed to TimeStep.reward
    assert o_spec["observation"].shape == (9,) and o_spec["observation"].dtype == np.float32
    assert env.reward_spec().shape == () and env.reward_spec().dtype == np.float32

    timesteps, _ = run_episode(env, 1)
    first, steps = timesteps[0], timesteps[1:]
    assert first.step_type == dm_env.StepType.FIRST
    assert first.reward is None and first.discount is None
    assert first.observation["observation"].shape == (9,)
    assert [ts.step_type for ts in steps[:-1]] == [dm_env.StepType.MID] * (EPISODE - 1)
    last = steps[-1]
    assert last.step_type == dm_env.StepType.LAST
    # The episode is truncated by its time limit, not terminated: discount 1.
    assert last.discount == 1.0
    assert all(ts.discount == 1.0 for ts in steps)
    assert all(np.isfinite(ts.reward) and ts.reward.dtype == np.float32 for ts in steps)
    assert np.all(np.abs(last.observation["observation"][:2]) <= 1.0)

    # After LAST, reset() starts the next sequence ...
    again = env.reset()
    assert again.step_type == dm_env.StepType.FIRST
    assert not np.array_equal(again.observation["observation"], first.observation["observation"])
    for t in range(1, EPISODE + 1):
        ts = env.step({"action": actions_for(t, 1)[0]})
    assert ts.step_type == dm_env.StepType.LAST
    # ... and so does a plain step after LAST (its action is ignored: dm_env_rpc's rule).
    nxt = env.step({"action": np.zeros(2, np.float32)})
    assert nxt.step_type == dm_env.StepType.FIRST
    assert env.step({"action": np.zeros(2, np.float32)}).step_type == dm_env.StepType.MID

    env.close()  # LeaveWorld
    conn.send(pb.DestroyWorldRequest(world_name=world))
    conn.close()
    wall = time.perf_counter() - t0
    steps = 3 * EPISODE + 3
    print(f"\ndm_env_rpc session (create, join, 3 sequences, {steps} steps): {wall:.3f} s")


def test_batched_world_has_a_leading_count_dimension(dm_server):
    conn = dm_server.connect()
    n = 4
    env, world = dm_env_adaptor.create_and_join_world(
        conn,
        create_world_settings={"seed": 3, "count": n, "env_config_json": '{"episode_steps": 5}'},
        join_world_settings={},
    )
    assert env.action_spec()["action"].shape == (n, 2)
    assert env.observation_spec()["observation"].shape == (n, 9)
    assert env.reward_spec().shape == (n,)
    timesteps, _ = run_episode(env, n, steps=5)
    assert timesteps[0].observation["observation"].shape == (n, 9)
    assert [ts.step_type for ts in timesteps] == [dm_env.StepType.FIRST] + [
        dm_env.StepType.MID
    ] * 4 + [dm_env.StepType.LAST]
    assert timesteps[-1].reward.shape == (n,)
    # Instances differ (each has its own seed stream).
    obs = timesteps[0].observation["observation"]
    assert len({tuple(row) for row in obs}) == n
    env.close()
    conn.close()


def _has_simulate() -> bool:
    r = subprocess.run([GYRO_BIN, "simulate", "--help"], capture_output=True, env=_env())
    return r.returncode == 0


def test_trajectory_equals_the_in_process_rust_batch_env(dm_server):
    """Bit for bit against `gyro-server simulate` (BatchEnv in process) across the episode end:
    its step 111 is the autoreset, which dm_env_rpc's step after LAST must equal."""
    if not _has_simulate():
        pytest.skip("this gyro-server has no `simulate` command (the in-process reference)")
    n, seed = 3, 11
    conn = dm_server.connect()
    env, _ = dm_env_adaptor.create_and_join_world(
        conn, create_world_settings={"seed": seed, "count": n}, join_world_settings={}
    )
    timesteps, sent = run_episode(env, n)
    # One more step: its action is ignored and the next episode's first observation comes back.
    extra = actions_for(999, n)
    timesteps.append(env.step({"action": extra}))
    assert timesteps[-1].step_type == dm_env.StepType.FIRST
    env.close()
    conn.close()
    with tempfile.TemporaryDirectory() as d:
        np.save(Path(d) / "a.npy", np.concatenate([sent, extra[None]]))
        r = subprocess.run(
            # The batch size is the actions' second dimension.
            [GYRO_BIN, "simulate", "--seed", str(seed),
             "--actions", str(Path(d) / "a.npy"), "-o", str(Path(d) / "out")],
            capture_output=True, text=True, env=_env(), timeout=120,
        )
        assert r.returncode == 0, r.stderr
        ref_obs = np.load(Path(d) / "out" / "observations.npy")
        ref_rew = np.load(Path(d) / "out" / "rewards.npy")
        ref_trunc = np.load(Path(d) / "out" / "truncated.npy")
    got_obs = np.stack([ts.observation["observation"] for ts in timesteps])
    assert got_obs.dtype == np.float32 and ref_obs.shape == got_obs.shape
    assert np.array_equal(got_obs.view(np.uint32), ref_obs.astype(np.float32).view(np.uint32))
    got_rew = np.stack([ts.reward for ts in timesteps[1:EPISODE + 1]])
    ref = ref_rew[1:EPISODE + 1].astype(np.float32)
    assert np.array_equal(got_rew.view(np.uint32), ref.view(np.uint32))
    assert ref_trunc[EPISODE].all() and not ref_trunc[:EPISODE].any()


def test_the_same_seed_gives_the_same_episodes(dm_server):
    def episode(seed):
        conn = dm_server.connect()
        env, _ = dm_env_adaptor.create_and_join_world(
            conn, create_world_settings={"seed": seed}, join_world_settings={}
        )
        ts, _ = run_episode(env, 1, steps=20)
        env.close()
        conn.close()
        return np.stack([t.observation["observation"] for t in ts])

    a, b, c = episode(5), episode(5), episode(6)
    assert np.array_equal(a.view(np.uint32), b.view(np.uint32))
    assert not np.array_equal(a, c)


def _code(excinfo) -> int:
    return excinfo.value.code


def test_errors_raise_dm_env_rpc_error_and_the_server_keeps_serving(dm_server):
    conn = dm_server.connect()
    # Before any join.
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        conn.send(pb.StepRequest())
    assert _code(e) == FAILED_PRECONDITION
    # Bad world settings.
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        dm_env_adaptor.create_world(conn, {"sed": 1})
    assert _code(e) == INVALID_ARGUMENT and "sed" in e.value.message
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        dm_env_adaptor.create_world(conn, {"env_config_json": '{"episode_step": 3}'})
    assert _code(e) == INVALID_ARGUMENT and "episode_step" in e.value.message
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        dm_env_adaptor.create_world(conn, {"randomization": "bogus"})
    assert _code(e) == INVALID_ARGUMENT
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        dm_env_adaptor.create_world(conn, {"count": 0})
    assert _code(e) == INVALID_ARGUMENT
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        dm_env_adaptor.create_world(conn, {"count": 10**6})
    assert _code(e) == RESOURCE_EXHAUSTED
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        dm_env_adaptor.join_world(conn, "world-does-not-exist", {})
    assert _code(e) == NOT_FOUND

    env, world = dm_env_adaptor.create_and_join_world(
        conn, create_world_settings={"seed": 8}, join_world_settings={}
    )
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        conn.send(pb.JoinWorldRequest(world_name=world))
    assert _code(e) == FAILED_PRECONDITION
    other = dm_server.connect()
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        other.send(pb.JoinWorldRequest(world_name=world))
    assert _code(e) == FAILED_PRECONDITION and "one join per world" in e.value.message

    good = [env.reset()]
    # A NaN and an out-of-bounds action through the adaptor; a wrong shape and an unknown UID
    # sent raw (the adaptor checks shapes itself before sending).
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        env.step({"action": np.array([np.nan, 0.0], np.float32)})
    assert _code(e) == INVALID_ARGUMENT and "not finite" in e.value.message
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        env.step({"action": np.array([1.5, 0.0], np.float32)})
    assert _code(e) == INVALID_ARGUMENT and "bounds" in e.value.message
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        conn.send(pb.StepRequest(actions={1: tensor_utils.pack_tensor(np.zeros(3, np.float32))}))
    assert _code(e) == INVALID_ARGUMENT and "shape" in e.value.message
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        conn.send(pb.StepRequest(actions={1: tensor_utils.pack_tensor(np.zeros(2, np.float64))}))
    assert _code(e) == INVALID_ARGUMENT and "float32" in e.value.message
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        conn.send(pb.StepRequest(requested_observations=[77]))
    assert _code(e) == INVALID_ARGUMENT
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        conn.send(pb.DestroyWorldRequest(world_name=world))
    assert _code(e) == FAILED_PRECONDITION
    # None of them advanced the world: the same seed without the errors gives the same steps.
    for t in range(1, 6):
        good.append(env.step({"action": actions_for(t, 1)[0]}))
    ref_conn = dm_server.connect()
    ref_env, _ = dm_env_adaptor.create_and_join_world(
        ref_conn, create_world_settings={"seed": 8}, join_world_settings={}
    )
    ref, _ = run_episode(ref_env, 1, steps=5)
    for g, r in zip(good, ref):
        assert np.array_equal(g.observation["observation"], r.observation["observation"])
        assert g.step_type == r.step_type
    env.close()
    conn.send(pb.DestroyWorldRequest(world_name=world))
    with pytest.raises(dm_error.DmEnvRpcError) as e:
        conn.send(pb.DestroyWorldRequest(world_name=world))
    assert _code(e) == NOT_FOUND
    for c in (conn, other, ref_conn):
        c.close()
    # Still serving, to new connections too.
    assert dm_server.alive
    fresh = dm_server.connect()
    env, _ = dm_env_adaptor.create_and_join_world(fresh, {"seed": 1}, {})
    assert env.reset().step_type == dm_env.StepType.FIRST
    env.close()
    fresh.close()


def test_worlds_are_freed_with_their_connection():
    """With room for one batch, a closed connection's world no longer holds it."""
    server = SimServer("--max-batches", "1")
    try:
        a = server.connect()
        dm_env_adaptor.create_world(a, {"seed": 1})
        b = server.connect()
        with pytest.raises(dm_error.DmEnvRpcError) as e:
            dm_env_adaptor.create_world(b, {"seed": 2})
        assert _code(e) == RESOURCE_EXHAUSTED
        a.close()  # closes the channel: the stream ends, its world is destroyed
        deadline = time.monotonic() + 10
        while True:
            try:
                dm_env_adaptor.create_world(b, {"seed": 2})
                break
            except dm_error.DmEnvRpcError as err:
                assert err.code == RESOURCE_EXHAUSTED
                assert time.monotonic() < deadline, "the world outlived its connection"
                time.sleep(0.05)
        b.close()
    finally:
        server.stop()


def test_plain_insecure_channel_works_too(dm_server):
    channel = grpc.insecure_channel(dm_server.address)
    conn = dm_connection.Connection(channel)
    env, _ = dm_env_adaptor.create_and_join_world(conn, {"seed": 2}, {})
    assert env.reset().step_type == dm_env.StepType.FIRST
    env.close()
    channel.close()


def test_gymnasium_env_checker_through_shimmy_conversions(dm_server):
    """Gymnasium over the adaptor. shimmy's DmControlCompatibilityV0 cannot wrap a plain
    dm_env.Environment (it imports dm_control and MuJoCo and asks the env for its physics), so
    this uses shimmy's dm_env→Gymnasium conversions (spaces, step tuples) in a minimal Env."""
    gymnasium = pytest.importorskip("gymnasium")
    shimmy_dm = pytest.importorskip("shimmy.utils.dm_env")
    from gymnasium.utils.env_checker import check_env

    class DmEnvGymnasium(gymnasium.Env):
        """reset(seed=s) reseeds the world (ResetWorld with a `seed` setting), so equal seeds
        give equal episodes, as the checker requires."""

        metadata = {"render_modes": []}

        def __init__(self, conn, env, world):
            self._conn, self._env, self._world = conn, env, world
            space = shimmy_dm.dm_spec2gym_space
            self.observation_space = space(env.observation_spec()["observation"])
            self.action_space = space(env.action_spec()["action"])

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            if seed is not None:
                settings = {"seed": tensor_utils.pack_tensor(np.uint64(seed))}
                self._conn.send(pb.ResetWorldRequest(world_name=self._world, settings=settings))
            obs, _, _, _, info = shimmy_dm.dm_env_step2gym_step(self._env.reset())
            return obs["observation"], info

        def step(self, action):
            ts = self._env.step({"action": np.asarray(action, np.float32)})
            obs, reward, terminated, truncated, info = shimmy_dm.dm_env_step2gym_step(ts)
            return obs["observation"], float(reward), terminated, truncated, info

    conn = dm_server.connect()
    env, world = dm_env_adaptor.create_and_join_world(conn, {"seed": 4}, {})
    genv = DmEnvGymnasium(conn, env, world)
    check_env(genv, skip_render_check=True)
    genv.reset()
    outcomes = [genv.step(genv.action_space.sample())[2:4] for _ in range(EPISODE)]
    assert outcomes[:-1] == [(False, False)] * (EPISODE - 1)
    assert outcomes[-1] == (False, True)  # truncated, not terminated
    env.close()
    conn.close()
