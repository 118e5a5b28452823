"""gyro_client.Learner against a real `gyro-server learner` (with a token): a Python remote actor
(Act → GyroVectorEnv.step → PushTransitions) feeds an `actors=remote` run to FINISHED; runs are
started, watched, listed, stopped and exported; bad input (shapes, NaN, unknown runs, missing or
wrong token, bad specs) raises clear exceptions, the server's with its code and message, and the
server keeps serving."""

import json
import time

import grpc
import numpy as np
import pytest

import gyro_client as gc

from conftest import TOKEN


def _spec(online_steps, **settings):
    base = {
        "hidden": "16x2",
        "batch_size": 16,
        "eval_trials": 2,
        "final_eval_trials": 2,
        "eval_every": 0,
        "checkpoint_every": 0,
        "log_every": 5,
    }
    base.update(settings)
    return {"algo": "bc", "offline_steps": 0, "online_steps": online_steps, "seed": 3, "settings": base}


def _wait_status(learner, run_id, statuses, secs=30):
    deadline = time.monotonic() + secs
    while True:
        run = learner.get_run(run_id)
        if run["status_name"] in statuses:
            return run
        assert time.monotonic() < deadline, f"run never got to {statuses}: {run}"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def learner(learner_server):
    c = gc.Learner(learner_server.address, token=TOKEN)
    yield c
    c.close()


def test_a_python_remote_actor_feeds_a_run_to_finished(learner, sim_server):
    # 40 steps of 8 transitions: 320 transitions, one update per 8 received.
    run = learner.start_run(_spec(40, actors="remote", num_envs=8))
    assert run["id"].startswith("run-") and run["spec"]["settings"]["actors"] == "remote"
    run = _wait_status(learner, run["id"], ("running",))
    assert run["actors"]["mode"] == "remote"
    run_id = run["id"]

    env = gc.GyroVectorEnv(8, sim_server.address, seed=11)
    stats = {"steps": 0, "sent": 0, "ended": False, "versions": []}

    def experience():
        obs, _ = env.reset()
        for _ in range(500):
            try:
                actions, info = learner.act_detailed(run_id, obs, checkpoint="live", explore=True)
            except gc.FailedPrecondition:
                stats["ended"] = True  # the run has its budget and ended
                return
            stats["versions"].append(info["policy_version"])
            next_obs, rewards, terms, truncs, infos = env.step(actions)
            batch = gc.transitions_from_step(
                obs, actions, rewards, next_obs, terms, truncs, infos["first"]
            )
            obs = next_obs
            stats["steps"] += 1
            if len(batch["rewards"]):
                stats["sent"] += len(batch["rewards"])
                yield batch

    try:
        reply = learner.push_transitions(run_id, experience())
    finally:
        env.close()
    assert stats["ended"], stats
    assert stats["steps"] < 500 and reply["accepted"] >= 320, (stats, reply)
    # Batches that reach the run after it ended are rejected in-band.
    assert reply["rejected"] <= 16 and reply["accepted"] + reply["rejected"] == stats["sent"]
    assert stats["versions"][-1] > 0  # the live policy was updated as transitions arrived

    done = learner.wait_run(run_id, timeout=60)
    assert done["status_name"] == "finished", done
    assert done["total_steps"] == 40 and 39 <= done["step"] <= 40
    assert 0.0 <= done["final_success_rate"] <= 1.0
    events = [e["event"] for e in learner.watch_run(run_id, follow=False, keys=["actors/transitions"]) if "event" in e]
    assert events and events[-1]["value"] >= 320 and isinstance(events[-1]["seq"], int)
    # The finished run's checkpoint acts and exports.
    acts = learner.act(run_id, np.zeros((3, 9), np.float32), checkpoint="latest")
    assert acts.shape == (3, 2) and acts.dtype == np.float32 and np.isfinite(acts).all()
    exported = learner.export_policy(run_id)
    assert exported["format"] == "onnx" and exported["file_name"].endswith(".onnx")
    assert len(exported["model"]) > 100 and exported["algo"] == "bc"
    with pytest.raises(gc.InvalidArgument, match="explore"):
        learner.act(run_id, np.zeros((1, 9)), checkpoint="latest", explore=True)
    # Act with the live policy and PushTransitions on a finished run: FAILED_PRECONDITION.
    with pytest.raises(gc.FailedPrecondition):
        learner.act(run_id, np.zeros((1, 9)), checkpoint="live")
    with pytest.raises(gc.FailedPrecondition):
        learner.push_transitions(run_id, [_batch(2)])


def _batch(n, **override):
    b = {
        "observations": np.full((n, 9), 0.1, np.float32),
        "actions": np.full((n, 2), 0.2, np.float32),
        "rewards": np.full(n, -0.5, np.float32),
        "next_observations": np.full((n, 9), 0.1, np.float32),
        "terminals": np.zeros(n, bool),
        "truncations": np.zeros(n, bool),
    }
    b.update(override)
    return b


def test_bad_input_raises_clear_errors_and_the_server_keeps_serving(learner, learner_server):
    run = learner.start_run(_spec(1_000_000, actors="remote"))
    run_id = _wait_status(learner, run["id"], ("running",))["id"]
    try:
        ok = learner.act(run_id, np.zeros((3, 9)), explore=True)
        assert ok.shape == (3, 2) and np.isfinite(ok).all()
        assert learner.act(run_id, np.zeros(9)).shape == (1, 2)

        # Act: the client's checks ...
        nan = np.zeros((2, 9))
        nan[1, 4] = np.nan
        for obs, match in [
            (np.zeros((2, 10)), r"shape \[N, 9\].*\(2, 10\)"),
            (np.zeros((0, 9)), "1..=16384"),
            (np.zeros((16_385, 9)), "1..=16384"),
            (nan, r"finite.*\[1, 4\] = nan"),
            (np.zeros((2, 9, 1)), "shape"),
        ]:
            with pytest.raises(ValueError, match=match):
                learner.act(run_id, obs)
        with pytest.raises(ValueError, match="checkpoint"):
            learner.act(run_id, np.zeros((1, 9)), checkpoint="bestest")
        # ... and the server's, with its code and message.
        with pytest.raises(gc.NotFound) as e:
            learner.act("run-999", np.zeros((1, 9)))
        assert e.value.code == grpc.StatusCode.NOT_FOUND and "run-999" in e.value.message
        with pytest.raises(gc.InvalidArgument) as e:
            learner.act("", np.zeros((1, 9)))
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT

        # PushTransitions: the token, the run, then the batches.
        for token in (None, "wrong"):
            c = gc.Learner(learner_server.address, token=token)
            with pytest.raises(gc.Unauthenticated) as e:
                c.push_transitions(run_id, [_batch(2)])
            assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
            with pytest.raises(gc.Unauthenticated):
                c.start_run(_spec(10))
            assert c.get_run(run_id)["id"] == run_id  # reading needs no token
            c.close()
        with pytest.raises(gc.NotFound):
            learner.push_transitions("run-999", [_batch(2)])
        with pytest.raises(ValueError, match=r"batch 1: actions must have shape \(3, 2\)"):
            learner.push_transitions(run_id, [_batch(3), _batch(3, actions=np.zeros((3, 3)))])
        with pytest.raises(ValueError, match="batch 0: rewards must be finite"):
            learner.push_transitions(run_id, [_batch(2, rewards=np.array([0.0, np.inf]))])
        # Unchecked, the server rejects the bad batch in-band and takes the good ones.
        reply = learner.push_transitions(
            run_id,
            [_batch(4), _batch(2, terminals=np.array([0, 2])), _batch(5)],
            validate=False,
        )
        assert (reply["accepted"], reply["rejected"]) == (9, 2), reply
        assert reply["rejected_batches"] == 1 and reply["errors"][0].startswith("batch 1")

        # Runs: bad specs, unknown ids.
        with pytest.raises(gc.InvalidArgument) as e:
            learner.start_run({"algo": "no-such-algo"})
        assert "no-such-algo" in e.value.message
        with pytest.raises(gc.InvalidArgument):
            learner.start_run(_spec(10, no_such_setting=1))
        with pytest.raises(ValueError, match="unknown run spec fields"):
            learner.start_run({"algo": "bc", "onlin_steps": 3})
        with pytest.raises(ValueError, match="JSON"):
            learner.start_run("{not json")
        with pytest.raises(gc.NotFound):
            learner.get_run("run-999")
        with pytest.raises(gc.NotFound):
            list(learner.watch_run("run-999", follow=False))
        assert any(r["id"] == run_id for r in learner.list_runs())
    finally:
        stopped = learner.stop_run(run_id)
    assert stopped["status_name"] in ("stopped", "running")
    assert _wait_status(learner, run_id, ("stopped",))["status_name"] == "stopped"
    # Still serving after all of it; JSON specs work too.
    again = learner.start_run(json.dumps(_spec(1_000_000, actors="remote")))
    assert again["id"] != run_id and again["spec"]["online_steps"] == 1_000_000
    learner.stop_run(again["id"])
