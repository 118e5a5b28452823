"""The hot path of the simulator's Session stream, encoded and decoded by hand.

A Step request and its reply are what a vector env exchanges on every step; building them as
protobuf messages costs a Python float object per value (8192 of them for 4096 instances), so
the step request is encoded directly from the actions' float32 bytes and a step reply's packed
arrays are read with ``numpy.frombuffer``. The wire format is protobuf's (see
proto/proto/gyro/sim/v1/sim.proto): the bytes are identical to what ``SerializeToString`` gives
for the same message (tests/test_wire.py checks both ways). Anything else in a reply (a created
batch, an error, an encoding this fast path does not expect such as unpacked floats) is parsed by
the generated protobuf classes.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

import numpy as np

from ._proto.gyro.sim.v1 import sim_pb2 as pb

OBS_DIM = 9
ACT_DIM = 2


def varint(n: int) -> bytes:
    """Protobuf base-128 varint of a non-negative integer below 2**64."""
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _read_varint(buf, pos: int) -> Tuple[int, int]:
    result = 0
    shift = 0
    while True:
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
        if shift >= 64:
            raise ValueError("varint too long")


def encode_step(sequence: int, batch_id: int, actions: np.ndarray) -> bytes:
    """A serialized ``SessionRequest{sequence, step: StepRequest{batch_id, actions}}``.

    ``actions`` must be a C-contiguous little-endian float32 array; zero scalars are left out as
    protobuf does, so the bytes equal ``SerializeToString()``'s.
    """
    data = actions.tobytes()
    inner = b""
    if batch_id:
        inner += b"\x08" + varint(batch_id)
    if data:
        inner += b"\x12" + varint(len(data)) + data
    head = b"\x08" + varint(sequence) if sequence else b""
    return head + b"\x22" + varint(len(inner)) + inner


class StepResult(NamedTuple):
    """One StepResponse as arrays: observations float32 [n, 9], rewards float32 [n], and the
    terminated / truncated / first flags as uint8 [n] (read-only views of the reply's bytes)."""

    observations: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    first: np.ndarray


_F32 = np.dtype("<f4")
_EMPTY_F32 = np.zeros(0, _F32)
_EMPTY_U8 = np.zeros(0, np.uint8)


def _decode_step(buf: memoryview) -> Optional[StepResult]:
    """Decodes a StepResponse's bytes; None when it uses an encoding the fast path skips."""
    arrays = [_EMPTY_F32, _EMPTY_F32, _EMPTY_U8, _EMPTY_U8, _EMPTY_U8]
    pos, end = 0, len(buf)
    while pos < end:
        tag, pos = _read_varint(buf, pos)
        field, wire = tag >> 3, tag & 7
        if wire == 2:
            length, pos = _read_varint(buf, pos)
            if pos + length > end:
                return None
            if field in (1, 2):
                if length % 4:
                    return None
                arrays[field - 1] = np.frombuffer(buf, _F32, length // 4, pos)
            elif field in (3, 4, 5):
                arrays[field - 1] = np.frombuffer(buf, np.uint8, length, pos)
            pos += length
        elif field in (1, 2, 3, 4, 5):
            return None  # e.g. unpacked floats (wire type 5): let protobuf handle it
        elif wire == 0:
            _, pos = _read_varint(buf, pos)
        elif wire == 1:
            pos += 8
        elif wire == 5:
            pos += 4
        else:
            return None
    if pos != end:
        return None
    return StepResult(*arrays)


def step_result_from_message(msg: "pb.StepResponse") -> StepResult:
    """A StepResponse message as a :class:`StepResult` (the slow, general path)."""
    return StepResult(
        np.array(msg.observations, dtype=np.float32),
        np.array(msg.rewards, dtype=np.float32),
        np.frombuffer(msg.terminated, np.uint8),
        np.frombuffer(msg.truncated, np.uint8),
        np.frombuffer(msg.first, np.uint8),
    )


def decode_response(raw: bytes):
    """Decodes a serialized SessionResponse into ``(sequence, kind, value)``.

    ``kind`` is ``"step"`` (value: :class:`StepResult`), ``"created"``
    (``CreateBatchResponse``), ``"closed"``, ``"error"`` (``pb.Error``) or ``None`` (no response
    set). Step replies take the fast path; everything else is parsed by protobuf.
    """
    buf = memoryview(raw)
    pos, end = 0, len(buf)
    seq = 0
    step = None
    fast = True
    try:
        while pos < end:
            tag, pos = _read_varint(buf, pos)
            field, wire = tag >> 3, tag & 7
            if field == 1 and wire == 0:
                seq, pos = _read_varint(buf, pos)
            elif field == 3 and wire == 2 and step is None:
                length, pos = _read_varint(buf, pos)
                if pos + length > end:
                    fast = False
                    break
                step = _decode_step(buf[pos : pos + length])
                if step is None:
                    fast = False
                    break
                pos += length
            else:
                fast = False
                break
    except (IndexError, ValueError):
        fast = False
    if fast and step is not None:
        return seq, "step", step
    msg = pb.SessionResponse.FromString(raw)
    kind = msg.WhichOneof("response")
    if kind == "step":
        return msg.sequence, "step", step_result_from_message(msg.step)
    if kind is None:
        return msg.sequence, None, None
    return msg.sequence, kind, getattr(msg, kind)
