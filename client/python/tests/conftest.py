"""Fixtures of the gyro_client tests: real `gyro-server` processes on loopback.

The binary is ``$GYRO_BIN``, default ``<repo>/target/release/gyro-server`` (build it with
``cargo build --release -p gyro-server``). Servers listen on port 0; the tests read the address
each one prints (`gyro-server sim listening on http://ADDR`, `learner grpc listening on
http://ADDR`). Session-scoped: ``sim_server``, ``sim_server_b`` (a second one, for sharding),
``learner_server`` (with the token ``TOKEN``, its data in a temp dir). ``spawn_sim`` starts an
extra sim server a test may kill. ``simulate`` runs ``gyro-server simulate`` (the in-process
Rust BatchEnv) and loads its arrays. The servers get an environment without GYRO_* variables, so
a developer's settings do not leak into them.
"""

from __future__ import annotations

import os
import re
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[3]
GYRO_BIN = os.environ.get("GYRO_BIN") or str(REPO / "target" / "release" / "gyro-server")
TOKEN = "py-s3cret"


def _clean_env() -> Dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GYRO_")}
    env.setdefault("RUST_LOG", "warn")
    return env


class Server:
    """A `gyro-server` child process and the addresses it printed."""

    def __init__(self, args: List[str], patterns: Dict[str, str], timeout: float = 60.0):
        if not os.access(GYRO_BIN, os.X_OK):
            pytest.fail(
                f"no gyro-server binary at {GYRO_BIN}: build it (cargo build --release -p "
                "gyro-server) or set GYRO_BIN"
            )
        self.args = args
        self.proc = subprocess.Popen(
            [GYRO_BIN, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=_clean_env(),
            text=True,
        )
        self.output: List[str] = []
        self.addresses: Dict[str, str] = {}
        found = threading.Event()
        compiled = {k: re.compile(p) for k, p in patterns.items()}

        def drain():
            # Reads every line for the whole life of the process, so a chatty server never
            # blocks on a full pipe.
            assert self.proc.stdout is not None
            for line in self.proc.stdout:
                self.output.append(line)
                for key, rx in compiled.items():
                    m = rx.search(line)
                    if m and key not in self.addresses:
                        self.addresses[key] = m.group(1)
                if len(self.addresses) == len(compiled):
                    found.set()
            found.set()

        self._drain = threading.Thread(target=drain, daemon=True)
        self._drain.start()
        deadline = time.monotonic() + timeout
        while not found.wait(0.05):
            if time.monotonic() > deadline:
                break
        if len(self.addresses) != len(compiled):
            self.stop()
            pytest.fail(f"gyro-server {' '.join(args)} did not start:\n{''.join(self.output)}")

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL: the process vanishes without closing anything."""
        if self.alive:
            self.proc.kill()
        self.proc.wait(10)
        self._close_pipe()

    def stop(self) -> None:
        if self.alive:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._close_pipe()

    def _close_pipe(self) -> None:
        # The drain thread ends at the pipe's EOF once the process is gone.
        self._drain.join(5)
        if self.proc.stdout is not None and not self._drain.is_alive():
            self.proc.stdout.close()


def start_sim(*extra: str) -> Server:
    s = Server(
        ["sim", "--listen", "127.0.0.1:0", *extra],
        {"grpc": r"gyro-server sim listening on http://(\S+)"},
    )
    s.address = s.addresses["grpc"]
    return s


@pytest.fixture(scope="session")
def sim_server():
    s = start_sim()
    yield s
    s.stop()


@pytest.fixture(scope="session")
def sim_server_b():
    s = start_sim()
    yield s
    s.stop()


@pytest.fixture
def spawn_sim():
    """Starts extra sim servers for one test (stopped after it, if still alive)."""
    started: List[Server] = []

    def spawn(*extra: str) -> Server:
        s = start_sim(*extra)
        started.append(s)
        return s

    yield spawn
    for s in started:
        s.stop()


@pytest.fixture(scope="session")
def learner_server(tmp_path_factory):
    data = tmp_path_factory.mktemp("learner-data")
    s = Server(
        [
            "learner",
            "--listen",
            "127.0.0.1:0",
            "--http",
            "127.0.0.1:0",
            "--data",
            str(data),
            "--token",
            TOKEN,
            "--max-runs",
            "4",
        ],
        {
            "grpc": r"learner grpc listening on http://(\S+)",
            "http": r"learner http listening on http://(\S+)",
        },
    )
    s.address = s.addresses["grpc"]
    s.token = TOKEN
    yield s
    s.stop()


@pytest.fixture(scope="session")
def simulate():
    """``simulate(seed, actions [T, N, 2], env_config=None)`` → dict of the arrays
    ``gyro-server simulate`` writes (observations [T+1, N, 9], rewards, terminated, truncated,
    first [T+1, N]); row 0 is the reset."""

    def run(seed: int, actions: np.ndarray, env_config: Optional[str] = None):
        # The batch size N is the actions' second dimension.
        actions = np.ascontiguousarray(actions, dtype=np.float32)
        assert actions.ndim == 3 and actions.shape[2] == 2, actions.shape
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "actions.npy"
            np.save(path, actions)
            out = Path(d) / "out"
            cmd = [
                GYRO_BIN,
                "simulate",
                "--seed",
                str(seed),
                "--actions",
                str(path),
                "-o",
                str(out),
            ]
            if env_config:
                cmd += ["--env-config", env_config]
            r = subprocess.run(cmd, capture_output=True, text=True, env=_clean_env(), timeout=120)
            assert r.returncode == 0, f"{' '.join(cmd)} failed:\n{r.stdout}\n{r.stderr}"
            return {
                k: np.load(out / f"{k}.npy")
                for k in ("observations", "rewards", "terminated", "truncated", "first")
            }

    return run
