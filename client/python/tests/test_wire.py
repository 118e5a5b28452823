"""The hand-written hot path (gyro_client/_wire.py) against the generated protobuf classes:
encoded Step requests are byte-identical to SerializeToString, and decoded replies equal what
protobuf parses, for packed, unpacked and re-ordered encodings. No server needed."""

import numpy as np
import pytest

from gyro_client import _wire
from gyro_client._proto.gyro.sim.v1 import sim_pb2 as pb


@pytest.mark.parametrize("seq,batch_id,n", [(1, 1, 1), (0, 0, 3), (300, 2**40 + 7, 64), (2**63, 5, 4096)])
def test_step_request_bytes_equal_protobuf(seq, batch_id, n):
    rng = np.random.default_rng(n)
    a = rng.uniform(-2, 2, size=(n, 2)).astype("<f4")
    a[0, 0] = -0.0  # signed zero must survive
    ours = _wire.encode_step(seq, batch_id, a)
    theirs = pb.SessionRequest(
        sequence=seq, step=pb.StepRequest(batch_id=batch_id, actions=a.reshape(-1).tolist())
    ).SerializeToString()
    assert ours == theirs
    back = pb.SessionRequest.FromString(ours)
    assert back.sequence == seq and back.step.batch_id == batch_id
    assert np.array_equal(np.array(back.step.actions, np.float32), a.reshape(-1))


def _reply(n, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal(n * 9).astype(np.float32)
    rew = rng.standard_normal(n).astype(np.float32)
    flags = [bytes(rng.integers(0, 2, n, dtype=np.uint8)) for _ in range(3)]
    return pb.SessionResponse(
        sequence=seed + 1,
        step=pb.StepResponse(
            observations=obs.tolist(),
            rewards=rew.tolist(),
            terminated=flags[0],
            truncated=flags[1],
            first=flags[2],
        ),
    )


def _same(res, msg):
    assert np.array_equal(res.observations, np.array(msg.step.observations, np.float32))
    assert np.array_equal(res.rewards, np.array(msg.step.rewards, np.float32))
    assert bytes(res.terminated) == msg.step.terminated
    assert bytes(res.truncated) == msg.step.truncated
    assert bytes(res.first) == msg.step.first


@pytest.mark.parametrize("n", [1, 7, 4096])
def test_step_reply_fast_path_equals_protobuf(n):
    msg = _reply(n, n)
    seq, kind, res = _wire.decode_response(msg.SerializeToString())
    assert (seq, kind) == (msg.sequence, "step")
    _same(res, msg)


def test_unpacked_and_unknown_fields_fall_back_to_protobuf():
    msg = _reply(3, 1)
    step = msg.step
    # Unpacked floats (each value its own tag, wire type 5), which parsers must accept.
    body = b""
    for v in step.observations:
        body += b"\x0d" + np.float32(v).tobytes()
    for v in step.rewards:
        body += b"\x15" + np.float32(v).tobytes()
    for f, data in ((3, step.terminated), (4, step.truncated), (5, step.first)):
        body += bytes([f << 3 | 2]) + _wire.varint(len(data)) + data
    raw = b"\x08" + _wire.varint(msg.sequence) + b"\x1a" + _wire.varint(len(body)) + body
    seq, kind, res = _wire.decode_response(raw)
    assert (seq, kind) == (msg.sequence, "step")
    _same(res, msg)
    # An unknown field inside the step reply is skipped.
    body2 = step.SerializeToString() + b"\x50\x01"  # field 10, varint 1
    raw2 = b"\x08\x02\x1a" + _wire.varint(len(body2)) + body2
    _, kind, res = _wire.decode_response(raw2)
    assert kind == "step"
    _same(res, msg)


def test_other_replies_parse_with_protobuf():
    err = pb.SessionResponse(sequence=9, error=pb.Error(code=3, message="bad actions"))
    seq, kind, value = _wire.decode_response(err.SerializeToString())
    assert (seq, kind, value.code, value.message) == (9, "error", 3, "bad actions")
    created = pb.SessionResponse(
        sequence=2, created=pb.CreateBatchResponse(batch_id=4, specs=pb.Specs(count=3))
    )
    seq, kind, value = _wire.decode_response(created.SerializeToString())
    assert (seq, kind, value.batch_id, value.specs.count) == (2, "created", 4, 3)
    assert _wire.decode_response(pb.SessionResponse(sequence=5).SerializeToString()) == (5, None, None)
