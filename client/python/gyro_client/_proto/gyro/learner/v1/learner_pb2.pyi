from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class RunStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    RUN_STATUS_UNSPECIFIED: _ClassVar[RunStatus]
    RUN_STATUS_QUEUED: _ClassVar[RunStatus]
    RUN_STATUS_RUNNING: _ClassVar[RunStatus]
    RUN_STATUS_FINISHED: _ClassVar[RunStatus]
    RUN_STATUS_FAILED: _ClassVar[RunStatus]
    RUN_STATUS_STOPPED: _ClassVar[RunStatus]
RUN_STATUS_UNSPECIFIED: RunStatus
RUN_STATUS_QUEUED: RunStatus
RUN_STATUS_RUNNING: RunStatus
RUN_STATUS_FINISHED: RunStatus
RUN_STATUS_FAILED: RunStatus
RUN_STATUS_STOPPED: RunStatus

class RunSpec(_message.Message):
    __slots__ = ("algo", "dataset", "offline_steps", "online_steps", "seed", "settings", "env_json")
    class SettingsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    ALGO_FIELD_NUMBER: _ClassVar[int]
    DATASET_FIELD_NUMBER: _ClassVar[int]
    OFFLINE_STEPS_FIELD_NUMBER: _ClassVar[int]
    ONLINE_STEPS_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    SETTINGS_FIELD_NUMBER: _ClassVar[int]
    ENV_JSON_FIELD_NUMBER: _ClassVar[int]
    algo: str
    dataset: str
    offline_steps: int
    online_steps: int
    seed: int
    settings: _containers.ScalarMap[str, str]
    env_json: str
    def __init__(self, algo: _Optional[str] = ..., dataset: _Optional[str] = ..., offline_steps: _Optional[int] = ..., online_steps: _Optional[int] = ..., seed: _Optional[int] = ..., settings: _Optional[_Mapping[str, str]] = ..., env_json: _Optional[str] = ...) -> None: ...

class Run(_message.Message):
    __slots__ = ("id", "spec", "status", "created_unix_ms", "updated_unix_ms", "error", "step", "total_steps", "last_seq", "resumes", "stop_requested", "final_success_rate", "actors", "sims", "sims_waiting", "sweep_id", "sweep_index", "external", "worker")
    ID_FIELD_NUMBER: _ClassVar[int]
    SPEC_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    CREATED_UNIX_MS_FIELD_NUMBER: _ClassVar[int]
    UPDATED_UNIX_MS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    TOTAL_STEPS_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQ_FIELD_NUMBER: _ClassVar[int]
    RESUMES_FIELD_NUMBER: _ClassVar[int]
    STOP_REQUESTED_FIELD_NUMBER: _ClassVar[int]
    FINAL_SUCCESS_RATE_FIELD_NUMBER: _ClassVar[int]
    ACTORS_FIELD_NUMBER: _ClassVar[int]
    SIMS_FIELD_NUMBER: _ClassVar[int]
    SIMS_WAITING_FIELD_NUMBER: _ClassVar[int]
    SWEEP_ID_FIELD_NUMBER: _ClassVar[int]
    SWEEP_INDEX_FIELD_NUMBER: _ClassVar[int]
    EXTERNAL_FIELD_NUMBER: _ClassVar[int]
    WORKER_FIELD_NUMBER: _ClassVar[int]
    id: str
    spec: RunSpec
    status: RunStatus
    created_unix_ms: int
    updated_unix_ms: int
    error: str
    step: int
    total_steps: int
    last_seq: int
    resumes: int
    stop_requested: bool
    final_success_rate: float
    actors: ActorStatus
    sims: _containers.RepeatedCompositeFieldContainer[SimServer]
    sims_waiting: bool
    sweep_id: str
    sweep_index: int
    external: bool
    worker: str
    def __init__(self, id: _Optional[str] = ..., spec: _Optional[_Union[RunSpec, _Mapping]] = ..., status: _Optional[_Union[RunStatus, str]] = ..., created_unix_ms: _Optional[int] = ..., updated_unix_ms: _Optional[int] = ..., error: _Optional[str] = ..., step: _Optional[int] = ..., total_steps: _Optional[int] = ..., last_seq: _Optional[int] = ..., resumes: _Optional[int] = ..., stop_requested: _Optional[bool] = ..., final_success_rate: _Optional[float] = ..., actors: _Optional[_Union[ActorStatus, _Mapping]] = ..., sims: _Optional[_Iterable[_Union[SimServer, _Mapping]]] = ..., sims_waiting: _Optional[bool] = ..., sweep_id: _Optional[str] = ..., sweep_index: _Optional[int] = ..., external: _Optional[bool] = ..., worker: _Optional[str] = ...) -> None: ...

class ActorStatus(_message.Message):
    __slots__ = ("mode", "act_requests", "act_rows", "transitions_accepted", "transitions_rejected", "open_streams", "last_push_unix_ms")
    MODE_FIELD_NUMBER: _ClassVar[int]
    ACT_REQUESTS_FIELD_NUMBER: _ClassVar[int]
    ACT_ROWS_FIELD_NUMBER: _ClassVar[int]
    TRANSITIONS_ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    TRANSITIONS_REJECTED_FIELD_NUMBER: _ClassVar[int]
    OPEN_STREAMS_FIELD_NUMBER: _ClassVar[int]
    LAST_PUSH_UNIX_MS_FIELD_NUMBER: _ClassVar[int]
    mode: str
    act_requests: int
    act_rows: int
    transitions_accepted: int
    transitions_rejected: int
    open_streams: int
    last_push_unix_ms: int
    def __init__(self, mode: _Optional[str] = ..., act_requests: _Optional[int] = ..., act_rows: _Optional[int] = ..., transitions_accepted: _Optional[int] = ..., transitions_rejected: _Optional[int] = ..., open_streams: _Optional[int] = ..., last_push_unix_ms: _Optional[int] = ...) -> None: ...

class SimServer(_message.Message):
    __slots__ = ("url", "state", "failures", "shards")
    URL_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    FAILURES_FIELD_NUMBER: _ClassVar[int]
    SHARDS_FIELD_NUMBER: _ClassVar[int]
    url: str
    state: str
    failures: int
    shards: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, url: _Optional[str] = ..., state: _Optional[str] = ..., failures: _Optional[int] = ..., shards: _Optional[_Iterable[int]] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("run_id", "observations", "explore", "checkpoint")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    EXPLORE_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    observations: _containers.RepeatedScalarFieldContainer[float]
    explore: bool
    checkpoint: str
    def __init__(self, run_id: _Optional[str] = ..., observations: _Optional[_Iterable[float]] = ..., explore: _Optional[bool] = ..., checkpoint: _Optional[str] = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("run_id", "actions", "policy_version", "checkpoint", "success_rate")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_RATE_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    actions: _containers.RepeatedScalarFieldContainer[float]
    policy_version: int
    checkpoint: str
    success_rate: float
    def __init__(self, run_id: _Optional[str] = ..., actions: _Optional[_Iterable[float]] = ..., policy_version: _Optional[int] = ..., checkpoint: _Optional[str] = ..., success_rate: _Optional[float] = ...) -> None: ...

class ExportPolicyRequest(_message.Message):
    __slots__ = ("run_id", "checkpoint", "format")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    checkpoint: str
    format: str
    def __init__(self, run_id: _Optional[str] = ..., checkpoint: _Optional[str] = ..., format: _Optional[str] = ...) -> None: ...

class ExportPolicyResponse(_message.Message):
    __slots__ = ("model", "format", "checkpoint", "updates", "algo", "metadata_json", "file_name")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    UPDATES_FIELD_NUMBER: _ClassVar[int]
    ALGO_FIELD_NUMBER: _ClassVar[int]
    METADATA_JSON_FIELD_NUMBER: _ClassVar[int]
    FILE_NAME_FIELD_NUMBER: _ClassVar[int]
    model: bytes
    format: str
    checkpoint: str
    updates: int
    algo: str
    metadata_json: str
    file_name: str
    def __init__(self, model: _Optional[bytes] = ..., format: _Optional[str] = ..., checkpoint: _Optional[str] = ..., updates: _Optional[int] = ..., algo: _Optional[str] = ..., metadata_json: _Optional[str] = ..., file_name: _Optional[str] = ...) -> None: ...

class TransitionBatch(_message.Message):
    __slots__ = ("run_id", "observations", "actions", "rewards", "next_observations", "terminals", "truncations")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    NEXT_OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    TERMINALS_FIELD_NUMBER: _ClassVar[int]
    TRUNCATIONS_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    observations: _containers.RepeatedScalarFieldContainer[float]
    actions: _containers.RepeatedScalarFieldContainer[float]
    rewards: _containers.RepeatedScalarFieldContainer[float]
    next_observations: _containers.RepeatedScalarFieldContainer[float]
    terminals: bytes
    truncations: bytes
    def __init__(self, run_id: _Optional[str] = ..., observations: _Optional[_Iterable[float]] = ..., actions: _Optional[_Iterable[float]] = ..., rewards: _Optional[_Iterable[float]] = ..., next_observations: _Optional[_Iterable[float]] = ..., terminals: _Optional[bytes] = ..., truncations: _Optional[bytes] = ...) -> None: ...

class PushTransitionsResponse(_message.Message):
    __slots__ = ("accepted", "rejected", "accepted_batches", "rejected_batches", "errors")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    ACCEPTED_BATCHES_FIELD_NUMBER: _ClassVar[int]
    REJECTED_BATCHES_FIELD_NUMBER: _ClassVar[int]
    ERRORS_FIELD_NUMBER: _ClassVar[int]
    accepted: int
    rejected: int
    accepted_batches: int
    rejected_batches: int
    errors: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, accepted: _Optional[int] = ..., rejected: _Optional[int] = ..., accepted_batches: _Optional[int] = ..., rejected_batches: _Optional[int] = ..., errors: _Optional[_Iterable[str]] = ...) -> None: ...

class StartRunRequest(_message.Message):
    __slots__ = ("spec",)
    SPEC_FIELD_NUMBER: _ClassVar[int]
    spec: RunSpec
    def __init__(self, spec: _Optional[_Union[RunSpec, _Mapping]] = ...) -> None: ...

class StopRunRequest(_message.Message):
    __slots__ = ("id",)
    ID_FIELD_NUMBER: _ClassVar[int]
    id: str
    def __init__(self, id: _Optional[str] = ...) -> None: ...

class GetRunRequest(_message.Message):
    __slots__ = ("id",)
    ID_FIELD_NUMBER: _ClassVar[int]
    id: str
    def __init__(self, id: _Optional[str] = ...) -> None: ...

class ListRunsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListRunsResponse(_message.Message):
    __slots__ = ("runs",)
    RUNS_FIELD_NUMBER: _ClassVar[int]
    runs: _containers.RepeatedCompositeFieldContainer[Run]
    def __init__(self, runs: _Optional[_Iterable[_Union[Run, _Mapping]]] = ...) -> None: ...

class WatchRunRequest(_message.Message):
    __slots__ = ("id", "after_seq", "follow", "keys")
    ID_FIELD_NUMBER: _ClassVar[int]
    AFTER_SEQ_FIELD_NUMBER: _ClassVar[int]
    FOLLOW_FIELD_NUMBER: _ClassVar[int]
    KEYS_FIELD_NUMBER: _ClassVar[int]
    id: str
    after_seq: int
    follow: bool
    keys: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, id: _Optional[str] = ..., after_seq: _Optional[int] = ..., follow: _Optional[bool] = ..., keys: _Optional[_Iterable[str]] = ...) -> None: ...

class MetricEvent(_message.Message):
    __slots__ = ("seq", "key", "value", "step", "time")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    KEY_FIELD_NUMBER: _ClassVar[int]
    VALUE_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    TIME_FIELD_NUMBER: _ClassVar[int]
    seq: int
    key: str
    value: float
    step: int
    time: float
    def __init__(self, seq: _Optional[int] = ..., key: _Optional[str] = ..., value: _Optional[float] = ..., step: _Optional[int] = ..., time: _Optional[float] = ...) -> None: ...

class WatchRunResponse(_message.Message):
    __slots__ = ("event", "run")
    EVENT_FIELD_NUMBER: _ClassVar[int]
    RUN_FIELD_NUMBER: _ClassVar[int]
    event: MetricEvent
    run: Run
    def __init__(self, event: _Optional[_Union[MetricEvent, _Mapping]] = ..., run: _Optional[_Union[Run, _Mapping]] = ...) -> None: ...

class GetPolicyRequest(_message.Message):
    __slots__ = ("id", "if_newer_than")
    ID_FIELD_NUMBER: _ClassVar[int]
    IF_NEWER_THAN_FIELD_NUMBER: _ClassVar[int]
    id: str
    if_newer_than: int
    def __init__(self, id: _Optional[str] = ..., if_newer_than: _Optional[int] = ...) -> None: ...

class PolicyFile(_message.Message):
    __slots__ = ("name", "content")
    NAME_FIELD_NUMBER: _ClassVar[int]
    CONTENT_FIELD_NUMBER: _ClassVar[int]
    name: str
    content: bytes
    def __init__(self, name: _Optional[str] = ..., content: _Optional[bytes] = ...) -> None: ...

class Policy(_message.Message):
    __slots__ = ("run_id", "algo", "algo_config_json", "version", "files", "unchanged")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    ALGO_FIELD_NUMBER: _ClassVar[int]
    ALGO_CONFIG_JSON_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    FILES_FIELD_NUMBER: _ClassVar[int]
    UNCHANGED_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    algo: str
    algo_config_json: str
    version: int
    files: _containers.RepeatedCompositeFieldContainer[PolicyFile]
    unchanged: bool
    def __init__(self, run_id: _Optional[str] = ..., algo: _Optional[str] = ..., algo_config_json: _Optional[str] = ..., version: _Optional[int] = ..., files: _Optional[_Iterable[_Union[PolicyFile, _Mapping]]] = ..., unchanged: _Optional[bool] = ...) -> None: ...

class StartSweepRequest(_message.Message):
    __slots__ = ("spec_json",)
    SPEC_JSON_FIELD_NUMBER: _ClassVar[int]
    spec_json: str
    def __init__(self, spec_json: _Optional[str] = ...) -> None: ...

class GetSweepRequest(_message.Message):
    __slots__ = ("id",)
    ID_FIELD_NUMBER: _ClassVar[int]
    id: str
    def __init__(self, id: _Optional[str] = ...) -> None: ...

class ListSweepsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListSweepsResponse(_message.Message):
    __slots__ = ("sweeps",)
    SWEEPS_FIELD_NUMBER: _ClassVar[int]
    sweeps: _containers.RepeatedCompositeFieldContainer[Sweep]
    def __init__(self, sweeps: _Optional[_Iterable[_Union[Sweep, _Mapping]]] = ...) -> None: ...

class StopSweepRequest(_message.Message):
    __slots__ = ("id",)
    ID_FIELD_NUMBER: _ClassVar[int]
    id: str
    def __init__(self, id: _Optional[str] = ...) -> None: ...

class SweepCounts(_message.Message):
    __slots__ = ("queued", "running", "finished", "failed", "stopped")
    QUEUED_FIELD_NUMBER: _ClassVar[int]
    RUNNING_FIELD_NUMBER: _ClassVar[int]
    FINISHED_FIELD_NUMBER: _ClassVar[int]
    FAILED_FIELD_NUMBER: _ClassVar[int]
    STOPPED_FIELD_NUMBER: _ClassVar[int]
    queued: int
    running: int
    finished: int
    failed: int
    stopped: int
    def __init__(self, queued: _Optional[int] = ..., running: _Optional[int] = ..., finished: _Optional[int] = ..., failed: _Optional[int] = ..., stopped: _Optional[int] = ...) -> None: ...

class Sweep(_message.Message):
    __slots__ = ("id", "name", "status", "spec_json", "execution", "created_unix_ms", "updated_unix_ms", "total_runs", "counts", "runs", "comparison_json", "comparison_markdown", "stop_requested")
    ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    SPEC_JSON_FIELD_NUMBER: _ClassVar[int]
    EXECUTION_FIELD_NUMBER: _ClassVar[int]
    CREATED_UNIX_MS_FIELD_NUMBER: _ClassVar[int]
    UPDATED_UNIX_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_RUNS_FIELD_NUMBER: _ClassVar[int]
    COUNTS_FIELD_NUMBER: _ClassVar[int]
    RUNS_FIELD_NUMBER: _ClassVar[int]
    COMPARISON_JSON_FIELD_NUMBER: _ClassVar[int]
    COMPARISON_MARKDOWN_FIELD_NUMBER: _ClassVar[int]
    STOP_REQUESTED_FIELD_NUMBER: _ClassVar[int]
    id: str
    name: str
    status: str
    spec_json: str
    execution: str
    created_unix_ms: int
    updated_unix_ms: int
    total_runs: int
    counts: SweepCounts
    runs: _containers.RepeatedCompositeFieldContainer[Run]
    comparison_json: str
    comparison_markdown: str
    stop_requested: bool
    def __init__(self, id: _Optional[str] = ..., name: _Optional[str] = ..., status: _Optional[str] = ..., spec_json: _Optional[str] = ..., execution: _Optional[str] = ..., created_unix_ms: _Optional[int] = ..., updated_unix_ms: _Optional[int] = ..., total_runs: _Optional[int] = ..., counts: _Optional[_Union[SweepCounts, _Mapping]] = ..., runs: _Optional[_Iterable[_Union[Run, _Mapping]]] = ..., comparison_json: _Optional[str] = ..., comparison_markdown: _Optional[str] = ..., stop_requested: _Optional[bool] = ...) -> None: ...

class ClaimSweepRunRequest(_message.Message):
    __slots__ = ("sweep_id", "index", "spec_json", "worker", "resume_step")
    SWEEP_ID_FIELD_NUMBER: _ClassVar[int]
    INDEX_FIELD_NUMBER: _ClassVar[int]
    SPEC_JSON_FIELD_NUMBER: _ClassVar[int]
    WORKER_FIELD_NUMBER: _ClassVar[int]
    RESUME_STEP_FIELD_NUMBER: _ClassVar[int]
    sweep_id: str
    index: int
    spec_json: str
    worker: str
    resume_step: int
    def __init__(self, sweep_id: _Optional[str] = ..., index: _Optional[int] = ..., spec_json: _Optional[str] = ..., worker: _Optional[str] = ..., resume_step: _Optional[int] = ...) -> None: ...

class ReportMetricsRequest(_message.Message):
    __slots__ = ("run_id", "events")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    EVENTS_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    events: _containers.RepeatedCompositeFieldContainer[MetricEvent]
    def __init__(self, run_id: _Optional[str] = ..., events: _Optional[_Iterable[_Union[MetricEvent, _Mapping]]] = ...) -> None: ...

class ReportMetricsResponse(_message.Message):
    __slots__ = ("last_seq",)
    LAST_SEQ_FIELD_NUMBER: _ClassVar[int]
    last_seq: int
    def __init__(self, last_seq: _Optional[int] = ...) -> None: ...

class FinishSweepRunRequest(_message.Message):
    __slots__ = ("run_id", "report_json", "error")
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    REPORT_JSON_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    report_json: str
    error: str
    def __init__(self, run_id: _Optional[str] = ..., report_json: _Optional[str] = ..., error: _Optional[str] = ...) -> None: ...
