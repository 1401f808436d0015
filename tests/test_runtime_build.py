"""Building the runtime: every compiled kernel the control tick calls is ready before the devices start.

numba compiles a kernel at its first call (or loads it from its cache, ~10-100 ms apiece), and
holds the interpreter lock while it does. ``build_runtime`` warms the kernels up as it builds
the teleop channels and the safety monitor; if that happened after the virtual devices had
started, their threads and the drivers' receivers starved meanwhile, and the loop's first tick
could find the feedback stale (a fresh clone's first fault test latched ``stale_feedback`` at
108 ms this way). The check runs in a fresh interpreter, where no kernel is loaded yet: it
records which kernels are loaded when ``start_virtual_robot`` is called, then runs the loop
with the left arm tracking a moving hand, and requires that nothing was loaded after that.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

_CHILD = r"""
import json, sys, tempfile, threading, time
import numpy as np
from numba.core.registry import CPUDispatcher
import controller.robot as robot_module
from controller.config import load_service_config
from controller.teleop import OperatorInput
from drivers import Pose
from scipy.spatial.transform import Rotation


def loaded():
    names = set()
    for name, module in list(sys.modules.items()):
        if name.split(".")[0] in ("controller", "safety", "drivers", "sim", "policies") and name.endswith("_kernels"):
            for attr, value in vars(module).items():
                if isinstance(value, CPUDispatcher) and value.overloads:
                    names.add(f"{name}.{attr}")
    return names


at_start = {}
start = robot_module.start_virtual_robot


def spy(*args, **kwargs):
    at_start["kernels"] = loaded()
    return start(*args, **kwargs)


robot_module.start_virtual_robot = spy
service, robot = load_service_config("config/service.yaml")
# A host stall must not stop the arm here (this test is about loading, not the watchdogs).
safety = robot.config.safety.model_copy(update={"feedback_timeout_s": 0.5, "max_missed_deadlines": 1000})
robot = type(robot)(robot.path, robot.config.model_copy(update={"safety": safety}), robot.description,
                    robot.arm_specs, robot.buses)
tmp = tempfile.mkdtemp()
service = service.model_copy(update={"safety_log_dir": tmp})
rt = robot_module.build_runtime(service, robot, devices="virtual")
loop = rt.loop
try:
    loop.start()
    stop = threading.Event()
    thread = threading.Thread(target=loop.run, kwargs={"stop": stop}, daemon=True)
    thread.start()
    loop.engage("left")
    channel = rt.channels["left"]
    tcp = channel.ik.forward(channel.q_target)
    x, y, z, w = Rotation.from_matrix(tcp.rotation).as_quat()
    quat = np.array([w, x, y, z])
    t0 = time.perf_counter()
    while (t := time.perf_counter() - t0) < 1.0:
        p = tcp.translation + np.array([0.0, 0.0, 0.05 * t])
        channel.inbox.push(OperatorInput(Pose(p, quat, time.perf_counter()), 0.5))
        time.sleep(1 / 72)
    stop.set()
    thread.join(timeout=5.0)
    tracked = channel.ik_status_counts
finally:
    rt.close()
print(json.dumps({"at_start": sorted(at_start.get("kernels", [])), "after": sorted(loaded()),
                  "ik_steps": int(sum(tracked.values())), "events": [e.kind.value for e in loop.monitor.events]}))
"""


def test_every_kernel_the_tick_calls_is_loaded_before_the_devices_start() -> None:
    out = subprocess.run([sys.executable, "-c", _CHILD], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["ik_steps"] > 20, report  # the left arm tracked: the teleop kernels ran in the tick
    assert report["at_start"], "no kernel was loaded when the devices started: the spy saw nothing"
    late = sorted(set(report["after"]) - set(report["at_start"]))
    assert not late, f"loaded after the devices had started: {late}"


_KEYFRAMES_CHILD = r"""
import json
import numpy as np
from policies import keyframes_kernels as k
from policies.keyframes import KeyframeConfig, extract_keyframes, warm_up
from policies.intent_tokens import _reduce


def counts():
    return {name: len(getattr(k, name).overloads) for name in ("min_keyframes", "drop_flattest")}


fresh = counts()
warm_up()
warmed = counts()
# What the recorder's save does (a copied float64 trajectory and its times), and the intent
# tokenizer's reduction of a long keyframe list.
rng = np.random.default_rng(3)
traj = np.cumsum(rng.normal(size=(400, 14)), axis=0) * 0.01
extract_keyframes(traj.copy(), KeyframeConfig(eta=0.02), np.arange(400) * 0.005)
_reduce(traj[:40], 8)
print(json.dumps({"fresh": fresh, "warmed": warmed, "used": counts()}))
"""


def test_the_keyframe_kernels_are_loaded_before_a_recording_is_saved() -> None:
    """The service saves a recording beside its running loop; on a fresh checkout the first
    save compiled the keyframe kernels there and cost the loop 7 deadlines in a row (a
    protective stop in the first ``make demo``). ``keyframes.warm_up`` (called by the service
    before its devices start, and by the recorder) must load them for the very argument types
    a save and the intent tokenizer use: using them afterwards adds no compiled version."""
    out = subprocess.run([sys.executable, "-c", _KEYFRAMES_CHILD], cwd=REPO, capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["fresh"] == {"min_keyframes": 0, "drop_flattest": 0}, report
    assert all(n >= 1 for n in report["warmed"].values()), report
    assert report["used"] == report["warmed"], report
