"""A client of the learner service (``gyro.learner.v1.Learner``, ``gyro-server learner``).

:class:`Learner` starts, stops, lists and watches training runs, asks a run's policy for actions
(``Act``, central inference), streams experience into a remote-actor run (``PushTransitions``) and
exports policies. Runs come back as plain dicts (the ``Run`` message's fields, enums as names
such as ``"RUN_STATUS_RUNNING"``, plus ``"status_name"``: ``"running"``). The token, when the
server has one, travels as ``authorization: Bearer TOKEN`` metadata; server errors raise
:class:`~gyro_client.GyroError` subclasses with the status code and the server's message.

:func:`transitions_from_step` turns one GyroVectorEnv step into the transitions a remote actor
pushes: the rows whose reply is an episode's first observation (the autoreset step, whose action
was ignored) are no transitions and are left out, as ``gyroctl actor`` does.
"""

from __future__ import annotations

import json
import os
from typing import Any, Dict, Iterable, Iterator, List, Mapping, Optional, Union

import grpc
import numpy as np
from ._channel import bearer, open_channel
from ._proto.gyro.learner.v1 import learner_pb2 as pb
from ._proto.gyro.learner.v1 import learner_pb2_grpc as pb_grpc
from .errors import from_rpc_error

__all__ = ["Learner", "transitions_from_step", "default_learner_address"]

OBS_DIM = 9
ACT_DIM = 2
MAX_ACT_ROWS = 16384
MAX_PUSH_ROWS = 65536
_SPEC_KEYS = {
    "algo",
    "dataset",
    "offline_steps",
    "online_steps",
    "seed",
    "settings",
    "env_json",
    "env",
}


def default_learner_address() -> str:
    """``$GYRO_LEARNER``, else ``127.0.0.1:50052`` (``gyro-server learner``'s default)."""
    return os.environ.get("GYRO_LEARNER") or "127.0.0.1:50052"


def _message_dict(msg) -> Dict[str, Any]:
    """A message as a dict of Python values: every field (unset optional ones and messages as
    None), 64-bit integers as ints, enums by name, maps as dicts, bytes as bytes."""
    out: Dict[str, Any] = {}
    for f in msg.DESCRIPTOR.fields:
        v = getattr(msg, f.name)
        mt = f.message_type
        if mt is not None and mt.GetOptions().map_entry:
            vf = mt.fields_by_name["value"]
            out[f.name] = {k: (_message_dict(x) if vf.message_type else x) for k, x in v.items()}
        elif f.is_repeated:
            out[f.name] = [_message_dict(x) if mt else _scalar(f, x) for x in v]
        elif mt is not None:
            out[f.name] = _message_dict(v) if msg.HasField(f.name) else None
        elif f.has_presence and not msg.HasField(f.name):
            out[f.name] = None
        else:
            out[f.name] = _scalar(f, v)
    return out


def _scalar(field, v):
    if field.enum_type is not None:
        ev = field.enum_type.values_by_number.get(v)
        return ev.name if ev is not None else v
    return v


def _run_dict(run: "pb.Run") -> Dict[str, Any]:
    d = _message_dict(run)
    d["status_name"] = pb.RunStatus.Name(run.status).replace("RUN_STATUS_", "").lower()
    spec = d.get("spec")
    if isinstance(spec, dict) and spec.get("env_json"):
        try:
            spec["env"] = json.loads(spec["env_json"])
        except ValueError:
            pass
    return d


def _spec_message(spec: Union[str, Mapping[str, Any], "pb.RunSpec"]) -> "pb.RunSpec":
    if isinstance(spec, pb.RunSpec):
        return spec
    if isinstance(spec, (str, bytes)):
        try:
            spec = json.loads(spec)
        except ValueError as e:
            raise ValueError(f"the run spec is not valid JSON: {e}") from None
    if not isinstance(spec, Mapping):
        raise ValueError("a run spec is a dict (or its JSON): algo, dataset, offline_steps, …")
    unknown = set(spec) - _SPEC_KEYS
    if unknown:
        raise ValueError(f"unknown run spec fields {sorted(unknown)}; known: {sorted(_SPEC_KEYS)}")
    if "env" in spec and "env_json" in spec:
        raise ValueError("give env (a dict) or env_json (its JSON), not both")
    algo = spec.get("algo")
    if not isinstance(algo, str) or not algo:
        raise ValueError("a run spec needs `algo` (e.g. 'sac', 'bc', 'trqam')")
    msg = pb.RunSpec(algo=algo, dataset=str(spec.get("dataset") or ""))
    for key in ("offline_steps", "online_steps", "seed"):
        v = spec.get(key)
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{key} must be a non-negative integer, got {v!r}")
        setattr(msg, key, int(v))
    settings = spec.get("settings") or {}
    if not isinstance(settings, Mapping):
        raise ValueError("settings must be a dict of KEY: VALUE")
    for k, v in settings.items():
        if isinstance(v, bool):
            v = "true" if v else "false"
        msg.settings[str(k)] = str(v)
    env = spec.get("env", spec.get("env_json"))
    if isinstance(env, Mapping):
        env = json.dumps(dict(env))
    if env is not None and not isinstance(env, str):
        raise ValueError("env_json must be a JSON string (or give env as a dict)")
    msg.env_json = env or ""
    return msg


def _observations(observations, what: str = "observations") -> np.ndarray:
    try:
        obs = np.asarray(observations)
    except Exception as e:
        raise ValueError(f"{what} must be an array of shape [N, 9]: {e}") from None
    if obs.ndim == 1 and obs.shape[0] == OBS_DIM:
        obs = obs.reshape(1, OBS_DIM)
    if obs.ndim != 2 or obs.shape[1] != OBS_DIM:
        raise ValueError(f"{what} must have shape [N, {OBS_DIM}], got {obs.shape}")
    if not (np.issubdtype(obs.dtype, np.floating) or np.issubdtype(obs.dtype, np.integer)):
        raise ValueError(f"{what} must be numbers, got dtype {obs.dtype}")
    obs = np.ascontiguousarray(obs, dtype=np.float32)
    bad = ~np.isfinite(obs)
    if bad.any():
        i, k = np.argwhere(bad)[0]
        raise ValueError(f"{what} must be finite float32 values: [{i}, {k}] = {obs[i, k]}")
    return obs


def transitions_from_step(
    observations,
    actions,
    rewards,
    next_observations,
    terminations,
    truncations,
    first,
) -> Dict[str, np.ndarray]:
    """The real transitions of one vector-env step, as a push batch (a dict of columns).

    ``observations`` are those the ``actions`` were chosen from; ``rewards``, ``next_observations``,
    flags and ``first`` are what ``GyroVectorEnv.step`` returned (``first = infos["first"]``).
    Rows with ``first`` set are dropped: their action was ignored by the autoreset.
    """
    keep = ~np.asarray(first, dtype=bool)
    return {
        "observations": np.asarray(observations, np.float32)[keep],
        "actions": np.asarray(actions, np.float32)[keep],
        "rewards": np.asarray(rewards, np.float32)[keep],
        "next_observations": np.asarray(next_observations, np.float32)[keep],
        "terminals": np.asarray(terminations, bool)[keep],
        "truncations": np.asarray(truncations, bool)[keep],
    }


_BATCH_COLUMNS = ("observations", "actions", "rewards", "next_observations", "terminals", "truncations")


def _batch_message(batch, run_id: str, validate: bool) -> "pb.TransitionBatch":
    if isinstance(batch, pb.TransitionBatch):
        msg = pb.TransitionBatch()
        msg.CopyFrom(batch)
        msg.run_id = msg.run_id or run_id
        return msg
    if not isinstance(batch, Mapping):
        raise ValueError("a transition batch is a dict of columns or a TransitionBatch message")
    missing = [c for c in _BATCH_COLUMNS if c not in batch]
    unknown = set(batch) - set(_BATCH_COLUMNS)
    if missing or unknown:
        raise ValueError(
            f"a transition batch has the columns {list(_BATCH_COLUMNS)}"
            + (f"; missing {missing}" if missing else "")
            + (f"; unknown {sorted(unknown)}" if unknown else "")
        )
    cols = {c: np.asarray(batch[c]) for c in _BATCH_COLUMNS}
    if validate:
        n = cols["rewards"].reshape(-1).shape[0]
        want = {
            "observations": (n, OBS_DIM),
            "actions": (n, ACT_DIM),
            "rewards": (n,),
            "next_observations": (n, OBS_DIM),
            "terminals": (n,),
            "truncations": (n,),
        }
        for c, shape in want.items():
            if cols[c].shape != shape:
                raise ValueError(f"{c} must have shape {shape} for {n} rewards, got {cols[c].shape}")
        if n > MAX_PUSH_ROWS:
            raise ValueError(f"a transition batch holds at most {MAX_PUSH_ROWS} rows, got {n}")
        for c in ("observations", "actions", "rewards", "next_observations"):
            if not np.isfinite(cols[c].astype(np.float32)).all():
                raise ValueError(f"{c} must be finite float32 values")
        for c in ("terminals", "truncations"):
            v = cols[c]
            if not np.isin(v, (0, 1)).all():
                raise ValueError(f"{c} must be 0/1 (or bool) flags")
    f32 = {c: np.ascontiguousarray(cols[c], np.float32).reshape(-1) for c in _BATCH_COLUMNS[:4]}
    return pb.TransitionBatch(
        run_id=run_id,
        observations=f32["observations"].tolist(),
        actions=f32["actions"].tolist(),
        rewards=f32["rewards"].tolist(),
        next_observations=f32["next_observations"].tolist(),
        terminals=np.asarray(cols["terminals"]).astype(np.uint8).reshape(-1).tobytes(),
        truncations=np.asarray(cols["truncations"]).astype(np.uint8).reshape(-1).tobytes(),
    )


class Learner:
    """A connection to a ``gyro-server learner`` (see the module docs).

    Args:
        address: ``host:port`` or ``http://host:port`` of its gRPC listener; default
            ``$GYRO_LEARNER`` or ``127.0.0.1:50052``.
        token: the server's ``--token``, sent with every call (reading calls and Act need none);
            default ``$GYRO_TOKEN``.
        timeout: seconds a unary call may take (None: no limit). Act may wait up to 60 s for a
            run busy in an evaluation.
    """

    def __init__(
        self,
        address: Optional[str] = None,
        token: Optional[str] = None,
        *,
        timeout: Optional[float] = 120.0,
    ):
        self.address = address if address is not None else default_learner_address()
        if token is None:
            token = os.environ.get("GYRO_TOKEN") or None
        self._metadata = bearer(token) or None
        self._timeout = timeout
        self._channel = open_channel(self.address)
        self._stub = pb_grpc.LearnerStub(self._channel)

    def _call(self, method: str, request, timeout: Optional[float] = None):
        fn = getattr(self._stub, method)
        try:
            return fn(
                request,
                metadata=self._metadata,
                timeout=timeout if timeout is not None else self._timeout,
            )
        except grpc.RpcError as e:
            raise from_rpc_error(e, f"learner {self.address} {method}") from None

    # -- runs ----------------------------------------------------------------------------

    def start_run(self, spec: Union[str, Mapping[str, Any], "pb.RunSpec"]) -> Dict[str, Any]:
        """Starts a run from a spec: a dict (or its JSON) with ``algo``, ``dataset``,
        ``offline_steps``, ``online_steps``, ``seed``, ``settings`` (values may be numbers) and
        ``env`` (a dict of EnvConfig fields) or ``env_json``. Returns the run (defaults filled)."""
        req = pb.StartRunRequest(spec=_spec_message(spec))
        return _run_dict(self._call("StartRun", req))

    def stop_run(self, run_id: str) -> Dict[str, Any]:
        return _run_dict(self._call("StopRun", pb.StopRunRequest(id=run_id)))

    def get_run(self, run_id: str) -> Dict[str, Any]:
        return _run_dict(self._call("GetRun", pb.GetRunRequest(id=run_id)))

    def list_runs(self) -> List[Dict[str, Any]]:
        """Every run, newest first."""
        return [_run_dict(r) for r in self._call("ListRuns", pb.ListRunsRequest()).runs]

    def watch_run(
        self,
        run_id: str,
        *,
        after_seq: int = 0,
        follow: bool = True,
        keys: Optional[Iterable[str]] = None,
        raw: bool = False,
        timeout: Optional[float] = None,
    ) -> Iterator[Any]:
        """Iterates the WatchRun stream: ``{"event": {seq, key, value, step, time}}`` for a metric
        event and ``{"run": {...}}`` for the run's state (first, at every status change, last).
        With ``follow`` it ends after the run ends; without, after the stored events. ``raw``
        yields the ``WatchRunResponse`` messages instead; ``timeout`` bounds the whole stream
        (DeadlineExceeded past it)."""
        req = pb.WatchRunRequest(
            id=run_id, after_seq=after_seq, follow=follow, keys=list(keys or [])
        )
        try:
            stream = self._stub.WatchRun(req, metadata=self._metadata, timeout=timeout)
        except grpc.RpcError as e:
            raise from_rpc_error(e, f"learner {self.address} WatchRun") from None
        try:
            for msg in stream:
                if raw:
                    yield msg
                elif msg.WhichOneof("item") == "event":
                    yield {"event": _message_dict(msg.event)}
                elif msg.WhichOneof("item") == "run":
                    yield {"run": _run_dict(msg.run)}
        except grpc.RpcError as e:
            raise from_rpc_error(e, f"learner {self.address} WatchRun") from None
        finally:
            stream.cancel()

    def wait_run(self, run_id: str, timeout: Optional[float] = None) -> Dict[str, Any]:
        """Follows the run until it ends (FINISHED, FAILED or STOPPED) and returns it."""
        from .errors import DeadlineExceeded

        ended = ("finished", "failed", "stopped")
        try:
            # after_seq beyond any event: only the run's state messages come.
            for item in self.watch_run(run_id, after_seq=2**63, follow=True, timeout=timeout):
                if "run" in item and item["run"]["status_name"] in ended:
                    return item["run"]
        except DeadlineExceeded:
            pass
        run = self.get_run(run_id)
        if run["status_name"] in ended:
            return run
        raise TimeoutError(f"run {run_id} is still {run['status_name']} after {timeout} s")

    # -- acting and experience -----------------------------------------------------------

    def act(
        self,
        run_id: str,
        observations,
        checkpoint: Optional[str] = None,
        *,
        explore: bool = False,
    ) -> np.ndarray:
        """Actions [N, 2] (float32, normalized) of the run's policy for observations [N, 9].

        ``checkpoint``: None/"" (a running run's live policy, else its best checkpoint),
        ``"live"``, ``"best"`` or ``"latest"``; ``explore`` adds the policy's exploration noise
        (live policies only). A single observation of shape [9] gives actions of shape [1, 2].
        """
        return self.act_detailed(run_id, observations, checkpoint, explore=explore)[0]

    def act_detailed(
        self,
        run_id: str,
        observations,
        checkpoint: Optional[str] = None,
        *,
        explore: bool = False,
    ):
        """:meth:`act`, also returning the reply's ``{policy_version, checkpoint,
        success_rate}``."""
        obs = _observations(observations)
        n = obs.shape[0]
        if not 1 <= n <= MAX_ACT_ROWS:
            raise ValueError(f"act takes 1..={MAX_ACT_ROWS} observations, got {n}")
        if checkpoint not in (None, "", "live", "best", "latest"):
            raise ValueError(f"checkpoint must be None, 'live', 'best' or 'latest', got {checkpoint!r}")
        req = pb.ActRequest(
            run_id=run_id,
            observations=obs.reshape(-1).tolist(),
            explore=bool(explore),
            checkpoint=checkpoint or "",
        )
        resp = self._call("Act", req)
        actions = np.array(resp.actions, dtype=np.float32)
        if actions.size != n * ACT_DIM:
            raise ValueError(
                f"the learner returned {actions.size} action values for {n} observations"
            )
        info = {
            "policy_version": resp.policy_version,
            "checkpoint": resp.checkpoint,
            "success_rate": resp.success_rate if resp.HasField("success_rate") else None,
        }
        return actions.reshape(n, ACT_DIM), info

    def push_transitions(
        self,
        run_id: str,
        batches: Iterable[Any],
        *,
        validate: bool = True,
    ) -> Dict[str, Any]:
        """Streams batches of transitions into a run started with ``actors=remote``.

        Each batch is a dict of columns (``observations`` [n, 9], ``actions`` [n, 2],
        ``rewards`` [n], ``next_observations`` [n, 9], ``terminals`` [n], ``truncations`` [n];
        see :func:`transitions_from_step`) or a ``TransitionBatch``. Batches are sent as the
        iterator yields them; the call returns when it is exhausted with the server's counts:
        ``{accepted, rejected, accepted_batches, rejected_batches, errors}`` (a malformed batch
        the server sees is rejected in-band and the stream goes on).

        With ``validate`` (the default) each batch is checked first: a bad one raises ValueError
        after the stream is closed at it (the batches before it were sent and taken). Errors of
        the call itself (no token, unknown run, a run that takes no transitions) raise
        :class:`~gyro_client.GyroError`.
        """
        if not isinstance(run_id, str) or not run_id:
            raise ValueError("push_transitions needs a run id")
        stop: Dict[str, BaseException] = {}

        def requests():
            try:
                for i, b in enumerate(batches):
                    try:
                        msg = _batch_message(b, run_id if i == 0 else "", validate)
                    except ValueError as e:
                        stop["error"] = ValueError(f"transition batch {i}: {e}")
                        return
                    if i == 0:
                        msg.run_id = run_id
                    yield msg
            except Exception as e:  # the caller's iterator failed: end the stream, re-raise it
                stop["error"] = e

        try:
            resp = self._stub.PushTransitions(requests(), metadata=self._metadata)
        except grpc.RpcError as e:
            if "error" in stop:
                raise stop["error"]
            raise from_rpc_error(e, f"learner {self.address} PushTransitions") from None
        if "error" in stop:
            raise stop["error"]
        return _message_dict(resp)

    # -- policies ------------------------------------------------------------------------

    def export_policy(
        self,
        run_id: str,
        checkpoint: str = "",
        format: str = "onnx",
        path: Optional[str] = None,
    ) -> Dict[str, Any]:
        """A checkpoint's policy as a file: ``{model: bytes, format, checkpoint, updates, algo,
        metadata (dict), file_name}``; with ``path`` (a file or a directory) it is also
        written there (``path`` in the result)."""
        resp = self._call(
            "ExportPolicy", pb.ExportPolicyRequest(run_id=run_id, checkpoint=checkpoint, format=format)
        )
        out = {
            "model": resp.model,
            "format": resp.format,
            "checkpoint": resp.checkpoint,
            "updates": resp.updates,
            "algo": resp.algo,
            "metadata": json.loads(resp.metadata_json) if resp.metadata_json else {},
            "file_name": resp.file_name,
        }
        if path is not None:
            target = os.path.join(path, resp.file_name) if os.path.isdir(path) else path
            with open(target, "wb") as f:
                f.write(resp.model)
            out["path"] = target
        return out

    def get_policy(self, run_id: str, if_newer_than: int = 0) -> Dict[str, Any]:
        """The latest checkpoint's files: ``{run_id, algo, algo_config (dict), version,
        files: {name: bytes}, unchanged}``."""
        resp = self._call("GetPolicy", pb.GetPolicyRequest(id=run_id, if_newer_than=if_newer_than))
        return {
            "run_id": resp.run_id,
            "algo": resp.algo,
            "algo_config": json.loads(resp.algo_config_json) if resp.algo_config_json else {},
            "version": resp.version,
            "files": {f.name: f.content for f in resp.files},
            "unchanged": resp.unchanged,
        }

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Learner":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
