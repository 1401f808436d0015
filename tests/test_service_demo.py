"""The main demo's flow, end to end: ``adaptor sim`` (two virtual PIPERs on CAN) and ``adaptor
serve`` each in its own process, the operator over zenoh on 127.0.0.1: teleop while recording,
an intent stored, a task queued with it, the service running it in ASSIST with the
intent-replay policy, the operator confirming, SIGTERM. What is asserted is what the simulated
arm did (read back from the service's joint_states) and what the service's files hold."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import yaml

from controller.config import load_service_config
from controller.intent_store import IntentStore
from controller import service_demo
from controller.service_demo import ServiceDemoReport, format_service_report, run_service_demo
from controller.task_queue import TaskQueue

REPO = Path(__file__).resolve().parents[1]


def _service_file(tmp_path: Path) -> Path:
    """config/service.yaml and the PIPER file, with the fault rig's loop and feedback bounds: the
    shared 2-core CI host stalls a process for hundreds of ms now and then, which the product
    defaults (50 ms, 5 deadlines) rightly turn into stops this test did not ask for."""
    robot = yaml.safe_load((REPO / "config" / "robots" / "piper.yaml").read_text())
    robot.setdefault("safety", {}).update({"feedback_timeout_s": 0.3, "max_missed_deadlines": 200,
                                           "max_feedback_loss": 0.9})  # fmt: skip
    (tmp_path / "piper.yaml").write_text(yaml.safe_dump(robot))
    service = yaml.safe_load((REPO / "config" / "service.yaml").read_text())
    service["robot_config"] = str(tmp_path / "piper.yaml")
    service["safety_log_dir"] = str(tmp_path / "safety")
    service["name"] = "piper-7"  # keys adaptor/piper-7/..., tasks for piper-7
    path = tmp_path / "service.yaml"
    path.write_text(yaml.safe_dump(service))
    return path


_IMPORT_AUDIT = r"""
import atexit, json, os, sys, threading
if "serve" in sys.argv and os.environ.get("ADAPTOR_TEST_IMPORT_AUDIT"):
    _loop = []
    _late = []
    _start = threading.Thread.start

    def _spy_start(self, *args, **kwargs):
        if self.name.startswith("adaptor-loop-") and not _loop:
            _loop.append(self)
        return _start(self, *args, **kwargs)

    def _hook(event, args):
        if event == "import" and _loop and _loop[0].is_alive() and args[0] not in sys.modules:
            _late.append([args[0], threading.current_thread().name])

    def _dump():
        with open(os.environ["ADAPTOR_TEST_IMPORT_AUDIT"], "w") as f:
            json.dump({"loop_started": bool(_loop), "imports": _late}, f)

    threading.Thread.start = _spy_start
    sys.addaudithook(_hook)
    atexit.register(_dump)
"""
"""``sitecustomize`` for the ``adaptor serve`` process: the modules first imported while its
control loop's thread is alive. An import holds the interpreter for as long as the module takes
to load (torch ~0.2 s, h5py tens of ms), in whichever thread triggers it, and the loop waits
meanwhile: one lazy import in a command or status thread can be a watchdog stop."""


def _audit_imports(tmp_path: Path, monkeypatch) -> Path:  # noqa: ANN001 - pytest's fixture
    """Install :data:`_IMPORT_AUDIT` for the ``adaptor serve`` processes started from now on;
    returns the file the service writes its findings to when it exits."""
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(_IMPORT_AUDIT)
    audit = tmp_path / "imports.json"
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(hook), os.environ.get("PYTHONPATH")])))
    monkeypatch.setenv("ADAPTOR_TEST_IMPORT_AUDIT", str(audit))
    return audit


def test_the_demo_runs_teleop_record_queue_and_assist_through_adaptor_serve(tmp_path, monkeypatch):
    path = _service_file(tmp_path)
    _, robot = load_service_config(path)
    work = tmp_path / "demo"
    audit = _audit_imports(tmp_path, monkeypatch)
    r = run_service_demo(path, robot, side_m=0.06, square_s=4.0, work_dir=work)
    text = format_service_report(r)
    assert r.ok, text + "\n" + r.log_tail
    # Nothing was imported while the loop ran: teleop, recording (keyframes, HDF5), the queue,
    # ASSIST, status and shutdown all use what the service loaded before its loop started.
    late = json.loads(audit.read_text())
    assert late["loop_started"] and late["imports"] == [], late
    # teleop: the TCP traced the square the hand drew. A host stall of tens of ms (the loop's
    # missed deadlines) lets the hand run ahead and the arm cut the next corner: 18-71 missed
    # deadlines gave 13-25 mm at the worst sample but 3.5-9.8 mm p95 (the README demo: 3.2 / 5.2).
    assert r.square_deviation_p95_m < 0.012 and r.square_deviation_max_m < 0.04, text
    assert r.poses_rejected == 0 and r.poses_counted == r.poses_sent
    # record: an intent with keyframes in SQLite, its episode a readable HDF5 file
    with IntentStore(work / "data" / "intents.sqlite") as store:
        intent = store.get(int(r.intent["id"]))
    assert 4 <= len(intent.keyframe_indices) < intent.n_samples
    with h5py.File(r.intent["episode"]) as f:
        assert f["/observations/qpos"].shape == (intent.n_samples, 14)
    # queue + assist: claimed by this robot's service, run once, succeeded on the operator's word
    assert r.mode_trace[:2] == ["idle", "record"] and "assist" in r.mode_trace, r.mode_trace
    with TaskQueue(work / "data" / "tasks.sqlite") as queue:
        task = queue.get(r.task_id)
        attempts = queue.attempt_history(r.task_id)
    assert task.state.value == "succeeded" and task.result["reason"] == "confirmed by the operator"
    assert task.robot == "piper-7" and len(attempts) == 1 and attempts[0].owner.startswith("piper-7@")
    assert task.result["chunks"] >= 10
    # the arm repeated the demonstrated motion (it went round the square, close to the recorded
    # path) and ended where the demonstration ended. ~2 mm p95 on a quiet host; a host stall
    # makes the time-indexed executor skip ahead and cut a corner, so the bound leaves room.
    assert r.replay_extent_m > 0.8 * 0.06, text
    assert r.replay_deviation_p95_m < 0.03 and r.end_error_rad < 0.02, text
    assert np.isfinite(r.loop["rate_hz"]) and r.safety["category"] == "none", text  # (after any reset)
    assert r.exit_code == 0


def test_the_demo_is_not_ok_when_the_arm_never_went_round_the_square():
    """A stop that froze the arm made an earlier demo "succeed": the intent was the arm at rest,
    the task repeated that, the operator confirmed it. The verdict reads the arm's motion."""
    moved = ServiceDemoReport("piper", 0.1, square_extent_m=0.103, intent={"keyframes": 12}, task_state="succeeded",
                              replay_extent_m=0.104, exit_code=0)  # fmt: skip
    assert moved.ok and moved.problems == []
    frozen = ServiceDemoReport("piper", 0.1, square_extent_m=0.002, intent={"keyframes": 4}, task_state="succeeded",
                               replay_extent_m=0.001, exit_code=0)  # fmt: skip
    assert not frozen.ok
    assert "did not go round the square while teleoperated" in frozen.problems[0]
    assert "did not repeat the square in ASSIST" in frozen.problems[1]
    assert "result: FAILED: the arm did not go round" in format_service_report(frozen)


def test_a_demonstration_cut_short_by_a_stop_is_cancelled_and_done_again(tmp_path, monkeypatch):
    """The operator e-stops the robot 1 s into the first demonstration: the demo cancels that
    recording (nothing stored), resets, enables and demonstrates again; the flow then goes on
    with the second recording as the task's intent."""
    path = _service_file(tmp_path)
    _, robot = load_service_config(path)
    calls = []
    record = service_demo._teleop_and_record

    def first_one_stopped(op, report, *args, **kwargs):  # noqa: ANN001, ANN202
        calls.append(kwargs.get("keep_if_stopped"))
        if len(calls) == 1:
            threading.Timer(1.0, lambda: op.ask({"cmd": "estop", "reason": "test: the operator's e-stop"})).start()
        return record(op, report, *args, **kwargs)

    monkeypatch.setattr(service_demo, "_teleop_and_record", first_one_stopped)
    work = tmp_path / "demo"
    audit = _audit_imports(tmp_path, monkeypatch)
    r = run_service_demo(path, robot, side_m=0.06, square_s=4.0, work_dir=work)
    text = format_service_report(r)
    assert calls == [False, True] and r.recordings == 2, text
    assert "estop" in r.mode_trace and any("estop" in reset.lower() for reset in r.resets), text
    assert r.ok, text + "\n" + r.log_tail
    with IntentStore(work / "data" / "intents.sqlite") as store:
        assert [i.id for i in store.list()] == [int(r.intent["id"])]  # the cut one was cancelled, not stored
    assert "(twice: a stop cut the first short)" in text
    late = json.loads(audit.read_text())  # the e-stop, the reset and the cancelled recording import nothing either
    assert late["loop_started"] and late["imports"] == [], late


def test_a_stop_just_before_the_recording_is_reset_and_the_demo_goes_on(tmp_path, monkeypatch):
    """A stop that latches between the demo's reset and its ``record start`` (a cold-cache
    ``make demo`` once stalled into a protective stop 1 s after start-up, and the demo died on
    the refused start): the operator resets it and starts the recording again."""
    path = _service_file(tmp_path)
    _, robot = load_service_config(path)
    replies = []
    record = service_demo._teleop_and_record

    def stopped_first(op, report, *args, **kwargs):  # noqa: ANN001, ANN202
        if not replies:
            replies.append(op.ask({"cmd": "estop", "reason": "test: a stop right before the recording"}))
            # The loop latches the stop at its next tick: a record start before that would be
            # accepted, and the stop would then cut the recording (the other test's case).
            end = time.monotonic() + 5.0
            while op.ask({"cmd": "status"})["status"]["mode"] != "estop" and time.monotonic() < end:
                time.sleep(0.01)
        return record(op, report, *args, **kwargs)

    monkeypatch.setattr(service_demo, "_teleop_and_record", stopped_first)
    r = run_service_demo(path, robot, side_m=0.06, square_s=4.0, work_dir=tmp_path / "demo")
    text = format_service_report(r)
    assert replies and replies[0].get("ok"), replies
    assert any("estop" in reset.lower() for reset in r.resets), text
    assert r.ok and r.task_state == "succeeded", text + "\n" + r.log_tail
    # the demonstration after the reset is a whole one: the hand starts with the recording
    assert r.recordings == 1 and r.square_deviation_p95_m < 0.012 and r.square_extent_m > 0.8 * 0.06, text
