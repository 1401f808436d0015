"""One operator, two robot services, one durable queue: each service is its own ``adaptor
serve`` process driving its PIPER on virtual CAN devices with an in-process policy; the operator
queues tasks into the shared SQLite file. ``kill -9`` of the service running a task re-leases
the task to the other, and the database shows that no task was lost or ran twice at once."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from controller.task_queue import TaskQueue
from policies.train import TrainConfig, train
from tests.test_training import TINY, _config, _episodes

REPO = Path(__file__).resolve().parents[1]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def policy_run(tmp_path_factory):
    """A small policy for 14-D bimanual actions (its output only has to be finite and safe)."""
    out = tmp_path_factory.mktemp("policy") / "run"
    return train(_episodes(2), out, model_config=TINY, dataset_config=_config(),
                 config=TrainConfig(steps=2, batch_size=4, warmup_steps=1), progress=False)  # fmt: skip


def _service_file(tmp_path: Path, name: str, policy: Path, data: Path) -> Path:
    cfg = yaml.safe_load((REPO / "config" / "service.yaml").read_text())
    robot = yaml.safe_load((REPO / "config" / "robots" / "piper.yaml").read_text())
    # Two 200 Hz services and the test share a 2-core host: the fault-suite bounds (tests/faults)
    # instead of the product's 50 ms / 5 deadlines / 50 % feedback loss, or host stalls become
    # stops nobody injected (a fresh-clone run saw feedback_loss:right fail the second task).
    robot["safety"].update({"feedback_timeout_s": 0.1, "max_missed_deadlines": 60, "max_feedback_loss": 0.9})
    (tmp_path / f"robot-{name}.yaml").write_text(yaml.safe_dump(robot))
    cfg["robot_config"] = str(tmp_path / f"robot-{name}.yaml")
    cfg["zenoh"] = {"listen": [f"tcp/127.0.0.1:{_port()}"]}
    cfg["virtual"] = {"base_port": _port()}
    cfg["storage"] = {"data_dir": str(data)}
    cfg["assist"] = {"policy": str(policy), "queue": "local", "lease_s": 2.0, "heartbeat_s": 0.25, "max_task_s": 4.0,
                     "replan_steps": 4}
    cfg["safety_log_dir"] = str(tmp_path / f"safety-{name}")
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _serve(config: Path, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "controller.cli", "serve", "--config", str(config), "--seconds", "60"],
                            cwd=REPO, stdout=log.open("w"), stderr=subprocess.STDOUT)  # fmt: skip


def _wait(cond, timeout_s: float, what: str) -> None:  # noqa: ANN001
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what() if callable(what) else what}")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["kill-9", "sigterm"])
def test_two_services_share_one_queue_and_a_killed_one_loses_its_task_to_the_other(tmp_path, policy_run, sig):
    """SIGKILL: a crash. SIGTERM: a clean stop (an update, a reboot), which brings the arms to
    rest and leaves the running task's lease to lapse instead of failing the task."""
    data = tmp_path / "data"
    data.mkdir()
    queue = TaskQueue(data / "tasks.sqlite")
    intent = {"trajectory": np.zeros((5, 14)).tolist(), "times_s": [0.0, 0.02, 0.04, 0.06, 0.08]}
    procs = {n: _serve(_service_file(tmp_path, n, policy_run, data), tmp_path / f"{n}.log") for n in ("a", "b")}
    try:
        first = queue.add("piper", "hold still", intent)
        _wait(lambda: queue.get(first.id).state.value == "running", 60.0, "a service to start the task")
        holder = queue.get(first.id).owner
        victim = next(n for n, p in procs.items() if holder.endswith(f"@{p.pid}"))
        os.kill(procs[victim].pid, sig)
        procs[victim].wait(timeout=45)
        _wait(lambda: queue.get(first.id).done, 60.0, "the other service to take over and end the task")
        second = queue.add("piper", "hold still again", intent)
        _wait(lambda: queue.get(second.id).done, 60.0,
              lambda: f"the surviving service to run a second task: {queue.list()} {queue.attempt_history()}")
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
    logs = {n: (tmp_path / f"{n}.log").read_text() for n in procs}
    survivor = next(n for n in procs if n != victim)
    assert procs[survivor].returncode == 0, logs[survivor]
    if sig == signal.SIGTERM:
        assert procs[victim].returncode == 0 and "stopped (arms at rest and disabled" in logs[victim], logs[victim]
    history = queue.attempt_history(first.id)
    assert history[0].owner == holder and history[0].outcome == "lease_expired", history
    # Then the survivor, usually once. A host stall longer than the lease (lease_s) loses its
    # lease too, as it should, and it claims the task again: every later attempt is its own,
    # each begins after the one before ended (never held twice at once), and only the last
    # ends other than by a lapsed lease.
    survivor_owner = history[1].owner
    assert survivor_owner != holder and all(a.owner == survivor_owner for a in history[1:]), history
    assert all(b.claimed_s >= a.ended_s for a, b in zip(history, history[1:])), history
    assert all(a.outcome == "lease_expired" for a in history[:-1]), history
    task = queue.get(first.id)
    if history[-1].outcome != "lease_expired":
        assert task.result["robot"] == "piper" and task.result["chunks"] > 0, task.result  # the policy drove it
    again = queue.attempt_history(second.id)
    assert again and all(a.owner == survivor_owner for a in again), again  # the survivor carries on
    assert {t.state.value for t in queue.list()} <= {"succeeded", "failed"}  # nothing lost or left running
