"""Channels to the gyroscope servers and the simulator's pipelined Session stream.

``open_channel`` turns an address (``host:port``, ``http://host:port`` as the servers print it,
or ``https://…`` for TLS) into a gRPC channel with message limits large enough for the services
(an N-instance StepResponse is 43·N + 64 bytes; GetPolicy carries whole networks).

:class:`SimSession` is one ``gyro.sim.v1.Simulator/Session`` bidirectional stream: requests are
written on the open stream and their replies read in order (the server answers in order), so a
step costs one round trip and no connection or call setup, and the requests to several servers
are in flight together. Requests and replies travel as bytes (:mod:`gyro_client._wire` encodes
the hot path by hand).

The streams use grpc.aio on a private event loop (:class:`Driver`) that the caller's thread runs
for the length of each exchange. That is the cheapest way through gRPC Python measured here: a
sync bidirectional stream (request iterator) hands every request and reply between threads,
about 1.5x the per-step latency at N = 1 (~245 µs against ~160 µs on the 2-core dev box, sync
unary ~180 µs). Where the calling thread already runs an event loop (Jupyter, an async app),
the private loop runs in a helper thread instead. Not thread-safe: one caller at a time.
"""

from __future__ import annotations

import asyncio
import threading
from typing import Any, List, Optional, Sequence, Tuple

import grpc
import grpc.aio

from . import _wire
from ._proto.gyro.sim.v1 import sim_pb2 as pb
from .errors import GyroError, Unavailable, error_for

MAX_MESSAGE_BYTES = 64 << 20

_OPTIONS = [
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    # Notice a peer that vanished without closing the connection (a pulled cable, a frozen
    # host) on an idle stream, instead of blocking on it forever.
    ("grpc.keepalive_time_ms", 30_000),
    ("grpc.keepalive_timeout_ms", 10_000),
]


def normalize_address(address: str) -> Tuple[str, bool]:
    """``(target, tls)`` for an address as the servers print it or as ``host:port``."""
    if not isinstance(address, str) or not address.strip():
        raise ValueError(f"a server address must be a non-empty string, got {address!r}")
    a = address.strip()
    tls = False
    if a.startswith("http://"):
        a = a[len("http://") :]
    elif a.startswith("https://"):
        a, tls = a[len("https://") :], True
    a = a.rstrip("/")
    if "/" in a or not a:
        raise ValueError(f"bad server address {address!r}: expected host:port or http://host:port")
    return a, tls


def open_channel(address: str) -> grpc.Channel:
    target, tls = normalize_address(address)
    if tls:
        return grpc.secure_channel(target, grpc.ssl_channel_credentials(), options=_OPTIONS)
    return grpc.insecure_channel(target, options=_OPTIONS)


def open_aio_channel(address: str) -> "grpc.aio.Channel":
    """As :func:`open_channel`, for grpc.aio; call it inside the loop that will use it."""
    target, tls = normalize_address(address)
    if tls:
        return grpc.aio.secure_channel(target, grpc.ssl_channel_credentials(), options=_OPTIONS)
    return grpc.aio.insecure_channel(target, options=_OPTIONS)


def bearer(token: Optional[str]) -> List[Tuple[str, str]]:
    """The call metadata carrying a token (none without one)."""
    if token is None:
        return []
    if not isinstance(token, str) or not token or any(c in token for c in "\r\n"):
        raise ValueError("a token must be a non-empty string without line breaks")
    return [("authorization", f"Bearer {token}")]


#: gRPC Core's status text for a stream operation that failed locally (no status from the peer).
_LOCAL_CORE_FAILURE = "Internal error from Core"


class Driver:
    """Runs coroutines on a private event loop: in the calling thread while it runs no loop of
    its own (the fast path), else (once and from then on) in a helper thread."""

    def __init__(self):
        self.loop = asyncio.new_event_loop()
        self._thread: Optional[threading.Thread] = None
        self.closed = False

    def run(self, coro):
        if self.closed:
            coro.close()
            raise RuntimeError("the client's event loop is closed")
        if self._thread is None:
            try:
                asyncio.get_running_loop()
            except RuntimeError:
                return self.loop.run_until_complete(coro)
            self._thread = threading.Thread(
                target=self.loop.run_forever, name="gyro-client-loop", daemon=True
            )
            self._thread.start()
        if threading.current_thread() is self._thread:
            coro.close()  # e.g. a garbage-collected env inside the loop: waiting would deadlock
            raise RuntimeError("cannot wait for the client's event loop from inside it")
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        # gRPC's poller thread may still hand this loop completions of the calls just closed;
        # the loop runs a moment longer to take them ("Event loop is closed" errors otherwise).
        settle = 0.005
        if self._thread is not None:
            try:
                asyncio.run_coroutine_threadsafe(asyncio.sleep(settle), self.loop).result(5)
            except Exception:
                pass
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(10)
        else:
            try:
                self.loop.run_until_complete(asyncio.sleep(settle))
            except RuntimeError:
                pass  # another loop runs in this thread now: close without settling
        if not self.loop.is_running():
            self.loop.close()


class SimSession:
    """One pipelined Session stream to a sim server (see the module docs); create and use it
    inside its :class:`Driver`'s loop.

    :meth:`exchange` writes requests and reads their replies; an in-band error comes back as a
    :class:`~gyro_client.GyroError` in its place (the stream stays usable), and a failure of the
    stream itself as :class:`~gyro_client.Unavailable` (or the call's status) for every reply
    still due, after which :attr:`alive` is False.
    """

    def __init__(self, address: str, token: Optional[str] = None):
        self.address = address
        self._token = token
        self._seq = 0
        self.alive = True
        self.failure: Optional[GyroError] = None
        self._channel = None
        self._call = None

    def _open(self) -> None:
        self._channel = open_aio_channel(self.address)
        method = self._channel.stream_stream(
            "/gyro.sim.v1.Simulator/Session",
            request_serializer=None,
            response_deserializer=None,
        )
        self._call = method(metadata=bearer(self._token) or None)

    def next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def create_request(self, count: int, seed: int, config_json: str) -> Tuple[int, bytes, str]:
        seq = self.next_seq()
        req = pb.SessionRequest(
            sequence=seq,
            create=pb.CreateBatchRequest(count=count, seed=seed, env_config_json=config_json),
        )
        return seq, req.SerializeToString(), "CreateBatch"

    def reset_request(self, batch_id: int) -> Tuple[int, bytes, str]:
        seq = self.next_seq()
        req = pb.SessionRequest(sequence=seq, reset=pb.ResetRequest(batch_id=batch_id))
        return seq, req.SerializeToString(), "Reset"

    def close_request(self, batch_id: int) -> Tuple[int, bytes, str]:
        seq = self.next_seq()
        req = pb.SessionRequest(sequence=seq, close=pb.CloseBatchRequest(batch_id=batch_id))
        return seq, req.SerializeToString(), "CloseBatch"

    def step_request(self, batch_id: int, actions) -> Tuple[int, bytes, str]:
        seq = self.next_seq()
        return seq, _wire.encode_step(seq, batch_id, actions), "Step"

    def _dead(self, context: str) -> GyroError:
        if self.failure is not None:
            return self.failure
        return Unavailable(grpc.StatusCode.UNAVAILABLE, "the session stream is closed", context)

    async def exchange(self, requests: Sequence[Tuple[int, bytes, str]]) -> List[Any]:
        """Writes every request, then reads one reply each: ``(kind, value)`` or the
        GyroError that stands for it. Never raises."""
        out: List[Any] = []
        if self.alive and self._call is None:
            try:
                self._open()
            except Exception as e:  # e.g. a malformed TLS setup
                self._fail(error_for(grpc.StatusCode.UNAVAILABLE, str(e), f"sim {self.address}"))
        if not self.alive:
            return [self._dead(f"sim {self.address} {w}") for _, _, w in requests]
        try:
            for _, raw, _ in requests:
                await self._call.write(raw)
        except grpc.RpcError as e:
            self._fail(await self._call_status(e, f"sim {self.address} {requests[0][2]}"))
        except Exception as e:  # the call was already finished (asyncio.InvalidStateError)
            self._fail(await self._call_status(e, f"sim {self.address} {requests[0][2]}"))
        for expected, _, what in requests:
            context = f"sim {self.address} {what}"
            if not self.alive:
                out.append(self._dead(context))
                continue
            try:
                raw = await self._call.read()
            except grpc.RpcError as e:
                self._fail(await self._call_status(e, context))
                out.append(self.failure)
                continue
            if raw is grpc.aio.EOF:
                status = await self._call.code()
                details = await self._call.details()
                self._fail(
                    error_for(
                        status if status != grpc.StatusCode.OK else grpc.StatusCode.UNAVAILABLE,
                        details or "the server ended the session stream",
                        context,
                    )
                )
                out.append(self.failure)
                continue
            try:
                seq, kind, value = _wire.decode_response(raw)
            except Exception as e:  # a reply protobuf cannot parse: the stream is unusable
                self._fail(
                    error_for(grpc.StatusCode.INTERNAL, f"undecodable reply: {e}", context)
                )
                out.append(self.failure)
                continue
            if seq != expected:
                self._fail(
                    error_for(
                        grpc.StatusCode.INTERNAL,
                        f"reply out of order: sequence {seq}, expected {expected}",
                        context,
                    )
                )
                out.append(self.failure)
            elif kind == "error":
                out.append(error_for(value.code, value.message, context))
            else:
                out.append((kind, value))
        return out

    async def _call_status(self, exc: BaseException, context: str) -> GyroError:
        """The error for a failed write or read: the call's final status where it has one (a
        write to a stream whose peer vanished fails with a generic INTERNAL "Internal error from
        Core"; the call's status then says UNAVAILABLE and why)."""
        code, details = None, None
        try:
            code = await asyncio.wait_for(self._call.code(), 5)
            details = await asyncio.wait_for(self._call.details(), 5)
        except Exception:
            pass
        if (code is None or code == grpc.StatusCode.OK) and isinstance(exc, grpc.RpcError):
            code, details = exc.code(), exc.details()
        if code is None or code == grpc.StatusCode.OK:
            return Unavailable(grpc.StatusCode.UNAVAILABLE, f"the stream ended: {exc}", context)
        if code == grpc.StatusCode.INTERNAL and _LOCAL_CORE_FAILURE in (details or ""):
            # Not the server's status: gRPC's own when a write meets a connection that just
            # broke (the server process died between two steps).
            return Unavailable(
                grpc.StatusCode.UNAVAILABLE,
                f"the connection to the server broke ({details})",
                context,
            )
        return error_for(code, details or "", context)

    def _fail(self, err: GyroError) -> None:
        self.alive = False
        self.failure = err
        if self._call is not None:
            self._call.cancel()

    async def close(self) -> None:
        """Ends the stream (the server closes the batches it created) and the channel."""
        self.alive = False
        if self.failure is None:
            self.failure = Unavailable(
                grpc.StatusCode.UNAVAILABLE, "the session was closed", f"sim {self.address}"
            )
        try:
            if self._call is not None and not self._call.done():
                await self._call.done_writing()
        except Exception:
            pass
        if self._channel is not None:
            try:
                await self._channel.close(grace=None)
            except Exception:
                pass
