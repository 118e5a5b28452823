"""Gymnasium environments over the gyroscope simulator service (``gyro.sim.v1.Simulator``).

:class:`GyroVectorEnv` is a ``gymnasium.vector.VectorEnv`` of N instances held by one or more
``gyro-server sim`` servers, each through one pipelined ``Session`` stream; :class:`GyroEnv` is
the single-instance ``gymnasium.Env``. Both are registered as ``gyro/Gyroscope-v0``
(``gymnasium.make`` / ``gymnasium.make_vec``) when :mod:`gyro_client` is imported.

Autoreset: the server's contract (sim.proto's header) is Gymnasium 1.x's
``AutoresetMode.NEXT_STEP``: the step that ends an episode returns its final observation with
``truncations[i] = True``; the next ``step`` ignores instance i's action, resets it and returns
its new first observation with reward 0 and both flags False (``infos["first"][i] = True``).
Episodes are only ever truncated (after ``episode_steps``), never terminated.

Sharding over several servers follows the learner's ``RemoteEnv`` (server/src/remote_env.rs):
the N instances are cut into ``k = min(N, servers)`` contiguous shards ``[j·N/k, (j+1)·N/k)``;
shard j is a batch on server j, seeded with ``seed`` for shard 0 and ``instance_seed(seed, j)``
for shard j > 0. Since a batch instance's episodes depend only on (batch seed, index in the
batch), one server gives exactly the numbers of the Rust in-process ``BatchEnv(N, seed)``; with
several, instances of shard 0 still do, and shard j's are those of ``BatchEnv(len_j,
instance_seed(seed, j))``; the same addresses, N and seed always give the same numbers. Unlike
the learner there is no failover: a server lost mid-step raises
:class:`~gyro_client.Unavailable`, and the next ``reset()`` reconnects.
"""

from __future__ import annotations

import asyncio
import atexit
import json
import os
import secrets
import sys
import weakref
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

import grpc

from . import _wire
from ._channel import Driver, SimSession, normalize_address
from .errors import GyroError, NotFound, error_for

__all__ = [
    "GyroVectorEnv",
    "GyroEnv",
    "instance_seed",
    "shard_layout",
    "default_sim_address",
    "RANDOMIZATION_PRESETS",
]

OBS_DIM = _wire.OBS_DIM
ACT_DIM = _wire.ACT_DIM
#: The EnvConfig ``randomization`` presets (sim/src/config.rs, spec §5).
RANDOMIZATION_PRESETS = ("none", "report", "original-code")
_U64 = (1 << 64) - 1


def default_sim_address() -> str:
    """``$GYRO_SIM``, else ``127.0.0.1:50051`` (``gyro-server sim``'s default)."""
    return os.environ.get("GYRO_SIM") or "127.0.0.1:50051"


def instance_seed(seed: int, index: int) -> int:
    """``gyro_sim::batch::instance_seed``: the seed the learner gives shard ``index`` > 0."""

    def mix(z: int) -> int:
        z = (z + 0x9E3779B97F4A7C15) & _U64
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _U64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _U64
        return z ^ (z >> 31)

    return mix(mix(seed & _U64) ^ ((index * 0xD6E8FEB86659FD93) & _U64))


def shard_layout(num_envs: int, servers: int, seed: int) -> List[Tuple[int, int, int]]:
    """``(start, length, batch seed)`` of every shard, as the learner's RemoteEnv cuts them."""
    k = min(num_envs, servers)
    out = []
    for j in range(k):
        start, end = j * num_envs // k, (j + 1) * num_envs // k
        out.append((start, end - start, seed if j == 0 else instance_seed(seed, j)))
    return out


def _check_seed(seed: Any) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise ValueError(
            f"seed must be an integer in [0, 2**64) (one seed for the whole batch; instance i "
            f"draws from (seed, i)), got {seed!r}"
        )
    seed = int(seed)
    if not 0 <= seed <= _U64:
        raise ValueError(f"seed must be in [0, 2**64), got {seed}")
    return seed


def _config_json(env_config: Union[None, str, Dict[str, Any]], randomization: Optional[str]) -> str:
    """The env_config_json a CreateBatch carries ("" for the defaults)."""
    if env_config is None:
        cfg: Dict[str, Any] = {}
    elif isinstance(env_config, str):
        try:
            cfg = json.loads(env_config) if env_config.strip() else {}
        except json.JSONDecodeError as e:
            raise ValueError(f"env_config is not valid JSON: {e}") from None
        if not isinstance(cfg, dict):
            raise ValueError("env_config must be a JSON object (the fields of gyro_sim's EnvConfig)")
    elif isinstance(env_config, dict):
        cfg = dict(env_config)
    else:
        raise ValueError(
            f"env_config must be a dict, a JSON string or None, got {type(env_config).__name__}"
        )
    if randomization is not None:
        if randomization not in RANDOMIZATION_PRESETS:
            raise ValueError(
                f"unknown randomization preset {randomization!r}; known: "
                + ", ".join(RANDOMIZATION_PRESETS)
            )
        if "randomization" in cfg and cfg["randomization"] != randomization:
            raise ValueError(
                f"randomization={randomization!r} contradicts env_config's "
                f"randomization={cfg['randomization']!r}"
            )
        cfg["randomization"] = randomization
    if not cfg:
        return ""
    try:
        return json.dumps(cfg, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"env_config cannot be encoded as JSON: {e}") from None


# Envs not yet closed: closed at exit, while the interpreter can still run their event loops
# (at finalization a helper thread's loop can no longer run, and a wait on it would hang).
_LIVE: "weakref.WeakSet[GyroVectorEnv]" = weakref.WeakSet()


@atexit.register
def _close_live_envs() -> None:
    for env in list(_LIVE):
        try:
            env.close()
        except Exception:
            pass


class _Shard:
    __slots__ = ("start", "length", "seed", "session", "batch_id")

    def __init__(self, start: int, length: int, seed: int, session: SimSession):
        self.start, self.length, self.seed, self.session = start, length, seed, session
        self.batch_id: Optional[int] = None


class GyroVectorEnv(VectorEnv):
    """N gyroscope instances on one or more ``gyro-server sim`` servers, as a Gymnasium 1.x
    ``VectorEnv`` with ``AutoresetMode.NEXT_STEP`` (see the module docs).

    Args:
        num_envs: instances, ≥ 1 (the server's per-batch limit applies per shard).
        address: one server (``host:port`` or ``http://host:port``); default ``$GYRO_SIM`` or
            ``127.0.0.1:50051``.
        addresses: several servers instead of ``address``; instances are sharded across them.
        seed: batch seed (instance i's episodes depend only on (seed, i)); None draws one.
        env_config: fields of gyro_sim's ``EnvConfig`` (dict or JSON), e.g.
            ``{"episode_steps": 20, "friction": "table3"}``; None: the defaults.
        randomization: the EnvConfig's domain-randomization preset (``none``, ``report``,
            ``original-code``), merged into ``env_config``.
        max_episode_steps: shorthand for ``env_config["episode_steps"]`` (what
            ``gymnasium.make_vec`` passes when asked for a time limit).
        token: sent as ``authorization: Bearer TOKEN`` (for a server behind an authenticating
            proxy; ``gyro-server sim`` itself needs none).
        timeout: seconds one reset or step may wait for its replies (None: no limit; a server
            that died is noticed at once anyway, a frozen one only by this). Past it the call
            raises :class:`~gyro_client.DeadlineExceeded` and the streams are dropped (the next
            ``reset()`` opens new ones).

    ``reset(seed=s)`` recreates the batches with seed s; ``reset(options={"env_config": {...},
    "randomization": ...})`` recreates them with another config (the same seed unless one is
    given); a plain ``reset()`` starts new episodes in every instance. ``step(actions)`` takes a
    float32-compatible [N, 2] array of finite values (the server clips them to [−1, 1] with
    ``saturate_actions``, the default) and returns ``(obs [N, 9] float32, rewards [N] float32,
    terminations [N] bool, truncations [N] bool, infos)`` with ``infos["first"]`` the instances
    that started a new episode (and its mask ``infos["_first"]``).

    Server errors raise :class:`~gyro_client.GyroError` subclasses; a rejected step has no
    effect. Not thread-safe.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        address: Optional[str] = None,
        *,
        addresses: Optional[Sequence[str]] = None,
        seed: Optional[int] = None,
        env_config: Union[None, str, Dict[str, Any]] = None,
        randomization: Optional[str] = None,
        max_episode_steps: Optional[int] = None,
        token: Optional[str] = None,
        timeout: Optional[float] = None,
        render_mode: Optional[str] = None,
    ):
        self._shards: List[_Shard] = []
        self.closed = False
        if render_mode is not None:
            raise ValueError("GyroVectorEnv renders nothing: render_mode must be None")
        if isinstance(num_envs, (bool, np.bool_)) or not isinstance(num_envs, (int, np.integer)):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be ≥ 1, got {num_envs}")
        if address is not None and addresses is not None:
            raise ValueError("give either address or addresses, not both")
        if addresses is None:
            addrs = [address if address is not None else default_sim_address()]
        else:
            if isinstance(addresses, str):
                raise ValueError("addresses must be a list of addresses (use address= for one)")
            addrs = list(addresses)
            if not addrs:
                raise ValueError("addresses must name at least one server")
        for a in addrs:
            normalize_address(a)  # a malformed one is a ValueError here, not a failed call
        if max_episode_steps is not None:
            cfg = json.loads(_config_json(env_config, None) or "{}")
            if "episode_steps" in cfg and cfg["episode_steps"] != max_episode_steps:
                raise ValueError(
                    f"max_episode_steps={max_episode_steps} contradicts env_config's "
                    f"episode_steps={cfg['episode_steps']}"
                )
            cfg["episode_steps"] = max_episode_steps
            env_config = cfg
        if timeout is not None and not (isinstance(timeout, (int, float)) and timeout > 0):
            raise ValueError(f"timeout must be a positive number of seconds or None, got {timeout!r}")
        self._timeout = timeout
        self.num_envs = int(num_envs)
        self.addresses = addrs
        self._token = token
        self._config = _config_json(env_config, randomization)
        self._seed = _check_seed(seed) if seed is not None else secrets.randbits(64)
        # Batches exist but were never reset: a reset(seed=same) need not recreate them.
        self._fresh = False
        # Steps need a reset first (after creation, a failure or a config change).
        self._needs_reset = True
        self._driver = Driver()
        _LIVE.add(self)
        self._open_sessions()
        try:
            specs = self._create_batches()
        except BaseException:
            self.close()
            raise
        self._set_spaces(specs)
        self.render_mode = None

    # -- batches -------------------------------------------------------------------------

    def _open_sessions(self) -> None:
        layout = shard_layout(self.num_envs, len(self.addresses), self._seed)
        if not self._shards:
            self._shards = [
                _Shard(start, length, seed, SimSession(self.addresses[j], self._token))
                for j, (start, length, seed) in enumerate(layout)
            ]
            return
        for shard, (_, _, seed) in zip(self._shards, layout):
            shard.seed = seed
            if not shard.session.alive:
                # A lost server: a new stream (its old batches went with the old one).
                self._driver.run(shard.session.close())
                shard.session = SimSession(shard.session.address, self._token)
                shard.batch_id = None

    def _exchange(self, requests: List[List[Tuple[int, bytes, str]]]) -> List[List[Any]]:
        """Every shard's requests in flight together; the replies (or errors) per shard."""

        async def all_shards():
            return await asyncio.gather(
                *(s.session.exchange(r) for s, r in zip(self._shards, requests))
            )

        if self._timeout is None:
            return self._driver.run(all_shards())

        async def bounded():
            try:
                return await asyncio.wait_for(all_shards(), self._timeout)
            except asyncio.TimeoutError:
                # Replies may still come: the streams cannot be trusted to stay in order.
                late = error_for(
                    grpc.StatusCode.DEADLINE_EXCEEDED,
                    f"no reply within {self._timeout} s",
                    "sim " + ", ".join(s.session.address for s in self._shards),
                )
                for s in self._shards:
                    s.session._fail(late)
                return [[late] * len(r) for r in requests]

        return self._driver.run(bounded())

    def _create_batches(self):
        """(Re)creates every shard's batch with the current seed and config; returns specs."""
        requests, closing = [], []
        for shard in self._shards:
            reqs = []
            closing.append(shard.batch_id is not None)
            if shard.batch_id is not None:
                reqs.append(shard.session.close_request(shard.batch_id))
            reqs.append(shard.session.create_request(shard.length, shard.seed, self._config))
            requests.append(reqs)
            shard.batch_id = None
        self._needs_reset = True
        self._fresh = False
        replies = self._exchange(requests)
        errors: List[GyroError] = []
        specs = []
        for shard, was_closing, reps in zip(self._shards, closing, replies):
            if was_closing:
                # A batch already gone (NotFound) is what closing wanted anyway.
                closed = reps[0]
                if isinstance(closed, GyroError) and not isinstance(closed, NotFound):
                    errors.append(closed)
            created = reps[-1]
            if isinstance(created, GyroError):
                errors.append(created)
                continue
            kind, value = created
            if kind != "created":
                errors.append(
                    error_for(
                        grpc.StatusCode.INTERNAL,
                        f"CreateBatch answered with {kind!r}",
                        f"sim {shard.session.address}",
                    )
                )
                continue
            shard.batch_id = value.batch_id
            specs.append(value.specs)
        if errors:
            raise errors[0]
        for shard, sp in zip(self._shards, specs):
            self._check_specs(sp, shard)
        self._fresh = True
        return specs[0]

    def _check_specs(self, s, shard: _Shard) -> None:
        where = f"sim {shard.session.address}"
        if s.count != shard.length or s.observation_dim != OBS_DIM or s.action_dim != ACT_DIM:
            raise error_for(
                grpc.StatusCode.INTERNAL,
                f"unexpected specs: count {s.count} (asked {shard.length}), observation_dim "
                f"{s.observation_dim}, action_dim {s.action_dim} (this client speaks 9 and 2)",
                where,
            )
        lens = (len(s.observation_low), len(s.observation_high), len(s.action_low), len(s.action_high))
        if lens != (OBS_DIM, OBS_DIM, ACT_DIM, ACT_DIM):
            raise error_for(grpc.StatusCode.INTERNAL, f"specs bounds of lengths {lens}", where)

    def _set_spaces(self, s) -> None:
        self.specs = s
        self.episode_steps = int(s.episode_steps)
        self.control_period_s = float(s.control_period_s)
        self.single_observation_space = spaces.Box(
            low=np.array(s.observation_low, dtype=np.float32),
            high=np.array(s.observation_high, dtype=np.float32),
            dtype=np.float32,
        )
        self.single_action_space = spaces.Box(
            low=np.array(s.action_low, dtype=np.float32),
            high=np.array(s.action_high, dtype=np.float32),
            dtype=np.float32,
        )
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    @property
    def seed(self) -> int:
        """The batch seed in use (shard 0's; see :attr:`shards`)."""
        return self._seed

    @property
    def env_config_json(self) -> str:
        """The env_config_json the batches were created with ("" for the defaults)."""
        return self._config

    @property
    def shards(self) -> List[Dict[str, Any]]:
        """Where the instances live: ``{"address", "start", "length", "seed", "batch_id"}``."""
        return [
            {
                "address": s.session.address,
                "start": s.start,
                "length": s.length,
                "seed": s.seed,
                "batch_id": s.batch_id,
            }
            for s in self._shards
        ]

    # -- the Gymnasium API ---------------------------------------------------------------

    def reset(
        self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None
    ) -> Tuple[np.ndarray, Dict[str, Any]]:
        self._check_open()
        if seed is not None:
            seed = _check_seed(seed)
        config = self._config
        if options:
            if not isinstance(options, dict):
                raise ValueError(f"options must be a dict, got {type(options).__name__}")
            unknown = set(options) - {"env_config", "randomization"}
            if unknown:
                raise ValueError(
                    f"unknown reset options {sorted(unknown)}; known: env_config, randomization"
                )
            if "env_config" in options or "randomization" in options:
                config = _config_json(options.get("env_config"), options.get("randomization"))
        super().reset(seed=seed)
        broken = any(not s.session.alive or s.batch_id is None for s in self._shards)
        recreate = broken or config != self._config
        if seed is not None and (seed != self._seed or not self._fresh):
            recreate = True
        if seed is not None:
            self._seed = seed
        if recreate:
            self._config = config
            self._open_sessions()
            specs = self._create_batches()
            self._set_spaces_if_compatible(specs)
        out = self._gather("Reset", [[s.session.reset_request(s.batch_id)] for s in self._shards])
        self._fresh = False
        self._needs_reset = False
        obs = out.observations
        return obs, {"first": out.first.astype(bool), "_first": np.ones(self.num_envs, bool)}

    def _set_spaces_if_compatible(self, s) -> None:
        if (
            list(s.observation_low) != list(self.specs.observation_low)
            or list(s.observation_high) != list(self.specs.observation_high)
            or list(s.action_low) != list(self.specs.action_low)
            or list(s.action_high) != list(self.specs.action_high)
        ):
            # Gymnasium's spaces are fixed for an env's life; new bounds mean a new env.
            raise ValueError(
                "the new env_config changes the observation or action bounds; make a new "
                "GyroVectorEnv for it"
            )
        self.specs = s
        self.episode_steps = int(s.episode_steps)

    def step(self, actions) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Dict[str, Any]]:
        self._check_open()
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (after creation, a failure or close)")
        a = self._check_actions(actions)
        out = self._gather(
            "Step",
            [
                [s.session.step_request(s.batch_id, a[s.start : s.start + s.length])]
                for s in self._shards
            ],
        )
        return (
            out.observations,
            out.rewards,
            out.terminated.astype(bool),
            out.truncated.astype(bool),
            {"first": out.first.astype(bool), "_first": np.ones(self.num_envs, bool)},
        )

    def _check_actions(self, actions) -> np.ndarray:
        try:
            a = np.asarray(actions)
        except Exception as e:
            raise ValueError(f"actions must be an array of shape ({self.num_envs}, 2): {e}") from None
        if a.shape != (self.num_envs, ACT_DIM):
            raise ValueError(
                f"actions must have shape ({self.num_envs}, {ACT_DIM}) (num_envs, action_dim), "
                f"got {a.shape}"
            )
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"actions must be numbers, got dtype {a.dtype}")
        with np.errstate(over="ignore", invalid="ignore"):
            # Values beyond float32's range become inf, which the check below reports.
            a = np.ascontiguousarray(a, dtype="<f4")
        bad = ~np.isfinite(a)
        if bad.any():
            i, k = np.argwhere(bad)[0]
            raise ValueError(
                f"actions must be finite float32 values: actions[{i}, {k}] = {a[i, k]} "
                f"(from {np.asarray(actions)[i, k]!r}); {int(bad.sum())} non-finite in all"
            )
        return a

    def _gather(self, what: str, requests) -> _wire.StepResult:
        """Sends one Reset or Step per shard; their replies as one N-instance result."""
        results = [r[0] for r in self._exchange(requests)]
        failed = [r for r in results if isinstance(r, GyroError)]
        if failed:
            # A request that fails has no effect on its shard; if others took theirs, the
            # shards are out of step and only a reset brings them together again.
            if len(failed) < len(results) or any(not s.session.alive for s in self._shards):
                self._needs_reset = True
            raise failed[0]
        parts = []
        for shard, (kind, res) in zip(self._shards, results):
            n = shard.length
            if (
                kind != "step"
                or res.observations.size != n * OBS_DIM
                or res.rewards.size != n
                or res.terminated.size != n
                or res.truncated.size != n
                or res.first.size != n
            ):
                self._needs_reset = True
                raise error_for(
                    grpc.StatusCode.INTERNAL,
                    f"a malformed {what} reply for {n} instances",
                    f"sim {shard.session.address}",
                )
            parts.append(res)
        if len(parts) == 1:
            p = parts[0]
            # Copies: the replies' buffers are read-only and users may write into what they get.
            return _wire.StepResult(
                p.observations.reshape(self.num_envs, OBS_DIM).astype(np.float32),
                p.rewards.astype(np.float32),
                p.terminated.copy(),
                p.truncated.copy(),
                p.first.copy(),
            )
        return _wire.StepResult(
            np.concatenate([p.observations for p in parts])
            .reshape(self.num_envs, OBS_DIM)
            .astype(np.float32, copy=False),
            np.concatenate([p.rewards for p in parts]).astype(np.float32, copy=False),
            np.concatenate([p.terminated for p in parts]),
            np.concatenate([p.truncated for p in parts]),
            np.concatenate([p.first for p in parts]),
        )

    def _check_open(self) -> None:
        if self.closed:
            raise RuntimeError("the environment is closed")

    def close_extras(self, **kwargs: Any) -> None:
        driver = getattr(self, "_driver", None)
        if driver is None:
            return
        try:
            if not driver.closed:

                async def close_all():
                    await asyncio.gather(*(s.session.close() for s in self._shards))

                driver.run(close_all())
        finally:
            driver.close()
            self._needs_reset = True

    def close(self, **kwargs: Any) -> None:
        """Ends the Session streams; the servers free the batches."""
        if getattr(self, "closed", False):
            return
        self.close_extras(**kwargs)
        self.closed = True

    def __del__(self):
        if sys.is_finalizing():
            return  # the process is going away and takes the connections with it
        try:
            self.close()
        except Exception:
            pass

    def __repr__(self) -> str:
        where = ", ".join(self.addresses)
        return f"GyroVectorEnv(num_envs={self.num_envs}, seed={self._seed}, servers=[{where}])"


class GyroEnv(gym.Env):
    """One gyroscope instance as a ``gymnasium.Env`` (a batch of one on a sim server).

    ``reset(seed=s)`` recreates the batch with seed s (the instance is instance 0 of
    ``BatchEnv(N, s)``); ``reset()`` after an episode ended starts the next one of the same
    stream (the server's autoreset step), and mid-episode starts a new episode. ``step`` after
    the episode ended, without a reset, raises RuntimeError. Arguments as for
    :class:`GyroVectorEnv`.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        address: Optional[str] = None,
        *,
        seed: Optional[int] = None,
        env_config: Union[None, str, Dict[str, Any]] = None,
        randomization: Optional[str] = None,
        max_episode_steps: Optional[int] = None,
        token: Optional[str] = None,
        timeout: Optional[float] = None,
        render_mode: Optional[str] = None,
    ):
        if render_mode is not None:
            raise ValueError("GyroEnv renders nothing: render_mode must be None")
        self._vec = GyroVectorEnv(
            1,
            address,
            seed=seed,
            env_config=env_config,
            randomization=randomization,
            max_episode_steps=max_episode_steps,
            token=token,
            timeout=timeout,
        )
        self.observation_space = self._vec.single_observation_space
        self.action_space = self._vec.single_action_space
        self.render_mode = None
        # Where the instance stands: "new" (never reset), "running", "ended".
        self._state = "new"

    @property
    def vector_env(self) -> GyroVectorEnv:
        """The one-instance GyroVectorEnv underneath."""
        return self._vec

    def reset(
        self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None
    ) -> Tuple[np.ndarray, Dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None or options or self._state != "ended":
            obs, _ = self._vec.reset(seed=seed, options=options)
        else:
            # The episode ended: the server resets the instance on the next step, ignoring its
            # action, so the next episode of the same stream starts here.
            obs, _, _, _, info = self._vec.step(np.zeros((1, ACT_DIM), np.float32))
            if not info["first"][0]:
                self._state = "new"
                raise error_for(
                    grpc.StatusCode.INTERNAL,
                    "the server did not start a new episode after the episode's end",
                    "GyroEnv.reset",
                )
        self._state = "running"
        return obs[0], {}

    def step(self, action) -> Tuple[np.ndarray, float, bool, bool, Dict[str, Any]]:
        if self._state == "ended":
            raise RuntimeError("the episode ended: call reset() before step()")
        if self._state == "new":
            raise RuntimeError("call reset() before step()")
        try:
            a = np.asarray(action)
        except Exception as e:
            raise ValueError(f"action must be an array of shape (2,): {e}") from None
        if a.shape != (ACT_DIM,):
            raise ValueError(f"action must have shape ({ACT_DIM},), got {a.shape}")
        obs, rew, term, trunc, _ = self._vec.step(a.reshape(1, ACT_DIM))
        terminated, truncated = bool(term[0]), bool(trunc[0])
        if terminated or truncated:
            self._state = "ended"
        return obs[0], float(rew[0]), terminated, truncated, {}

    def close(self) -> None:
        self._vec.close()
        super().close()
