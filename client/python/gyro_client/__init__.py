"""gyro_client: Python client of the gyroscope simulator and learner services (gRPC).

- :class:`GyroVectorEnv` / :class:`GyroEnv`: Gymnasium 1.x environments over ``gyro-server sim``
  (one pipelined Session stream per server; autoreset ``AutoresetMode.NEXT_STEP``), registered
  as ``gyro/Gyroscope-v0`` for ``gymnasium.make`` and ``gymnasium.make_vec`` on import.
- :class:`Learner`: runs, WatchRun, Act, PushTransitions and ExportPolicy on ``gyro-server
  learner``.
- :class:`GyroError` and its per-status subclasses (:class:`InvalidArgument`,
  :class:`NotFound`, :class:`Unavailable`, ...): every server error, with ``.code`` and
  ``.message``.

The gRPC stubs (``gyro_client._proto``) are generated from the repository's proto/ by
``client/python/generate_stubs.sh``. See client/python/README.md.
"""

import gymnasium as _gym

from .env import (
    RANDOMIZATION_PRESETS,
    GyroEnv,
    GyroVectorEnv,
    default_sim_address,
    instance_seed,
    shard_layout,
)
from .errors import *  # noqa: F401,F403  (the exception classes)
from .errors import GyroError, __all__ as _errors_all
from .learner import Learner, default_learner_address, transitions_from_step

__version__ = "0.1.0"

ENV_ID = "gyro/Gyroscope-v0"

__all__ = [
    "GyroVectorEnv",
    "GyroEnv",
    "Learner",
    "GyroError",
    "transitions_from_step",
    "instance_seed",
    "shard_layout",
    "default_sim_address",
    "default_learner_address",
    "RANDOMIZATION_PRESETS",
    "ENV_ID",
] + [n for n in _errors_all if n not in ("GyroError",)]

if ENV_ID not in _gym.registry:
    # No max_episode_steps: episodes are truncated by the server (EnvConfig.episode_steps).
    _gym.register(
        id=ENV_ID,
        entry_point="gyro_client.env:GyroEnv",
        vector_entry_point="gyro_client.env:GyroVectorEnv",
        nondeterministic=False,
    )
