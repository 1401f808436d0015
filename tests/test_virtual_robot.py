"""Full teleop through the real drivers and the virtual devices, for every robot: in this
process (``devices: virtual``) and against ``adaptor sim`` in a second process
(``devices: external``). What is checked is what the simulated arms did: the TCP measured back
through each protocol follows the operator's square."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from controller.config import VirtualDevicesConfig
from controller.demo import run_square_teleop
from controller.robot import build_runtime
from drivers import DriverInitError
from drivers.piper import PiperArm
from drivers.realman import RealmanArm
from drivers.viperx import ViperXArm
from sim.devices import external_endpoint, free_base_port, start_virtual_devices
from sim.operator import OperatorProficiency

ROOT = Path(__file__).resolve().parents[1]
DRIVER_OF = {"piper": PiperArm, "realman": RealmanArm, "aloha": ViperXArm}
# The operator draws a 6 cm square in 3.6 s (the demo's speed, 6.7 cm/s). Bounds [m] on the p95
# distance between the measured TCP and the operator's target (mostly lag: an arm that stayed put
# would be 3-6 cm off) and on the TCP's largest distance from the square. The lag grows when the
# shared host delays ticks (fresh-clone runs saw a 15.2 mm lag, and a 16.1 mm shape error where a
# quiet run gives 3-6 mm), so both bounds leave room while staying under the 3-6 cm of an arm that
# does not follow. The gym-aloha ViperX servos are soft: the same bounds hold for it with devices: direct.
SQUARE_S = 3.6
P95_BOUND_M = {"piper": 0.02, "realman": 0.02, "aloha": 0.035}
DEVIATION_BOUND_M = {"piper": 0.02, "realman": 0.02, "aloha": 0.025}


def _tolerant(loaded):  # noqa: ANN001, ANN202
    """The robot with the fault suite's watchdog bounds (see tests/faults): the shared 2-core CI
    host stalls processes for 50-500 ms now and then, which the product defaults (50 ms, 5
    deadlines) rightly turn into stops that these tracking tests did not ask for."""
    safety = loaded.config.safety.model_copy(update={"feedback_timeout_s": 0.3, "max_missed_deadlines": 200,
                                                     "max_feedback_loss": 0.9})  # fmt: skip
    return type(loaded)(loaded.path, loaded.config.model_copy(update={"safety": safety}), loaded.description,
                        loaded.arm_specs, loaded.buses)  # fmt: skip


def _check(report, robot: str) -> None:
    assert report.robot == robot
    for arm in report.arms:
        assert arm.tracked_ticks > 0.5 * report.loop.rate_hz * SQUARE_S, arm
        assert arm.tracking_p95_m < P95_BOUND_M[robot], arm
        assert arm.square_deviation_max_m < DEVIATION_BOUND_M[robot], arm
        assert arm.filter_rejected == 0 and arm.stale_events == 0
    assert report.safety_events == {}


@pytest.mark.parametrize("robot", sorted(DRIVER_OF))
def test_teleop_through_the_drivers_in_one_process(robots, service, robot):
    report = run_square_teleop(service, _tolerant(robots[robot]), proficiency=OperatorProficiency.expert(),
                               side_m=0.06, square_duration_s=SQUARE_S, seed=3, devices="virtual")  # fmt: skip
    _check(report, robot)


def test_virtual_runtime_uses_the_protocol_drivers_and_their_counters(robots, service):
    runtime = build_runtime(service, robots["piper"], devices="virtual")
    try:
        assert runtime.devices == "virtual"
        assert all(type(arm) is PiperArm for arm in runtime.arms.values())
        runtime.loop.run(duration_s=0.3)
        for name, arm in runtime.arms.items():
            device = runtime.virtual.devices[name]
            assert device.stats.frames_received > 0 and device.stats.frames_rejected == 0  # our frames arrived
            counters = arm.counters
            assert counters.frames_received > 0 and counters.frames_rejected == 0 and counters.send_errors == 0
    finally:
        runtime.close()
    assert not [t for t in threading.enumerate() if t.name.startswith("virtual-piper")]


@pytest.fixture
def sim_process(request, tmp_path) -> Iterator[tuple[str, VirtualDevicesConfig]]:
    robot = request.param
    virtual = VirtualDevicesConfig(base_port=free_base_port(2), link_dir=str(tmp_path))
    cmd = [sys.executable, "-m", "controller.cli", "sim", "--robot", robot, "--base-port", str(virtual.base_port),
           "--link-dir", str(tmp_path), "--seconds", "120"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    deadline = time.monotonic() + 60.0
    try:
        assert proc.stdout is not None
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "ready" in line:
                break
        assert lines and "ready" in lines[-1], "".join(lines)
        yield robot, virtual
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, "".join(lines) + out
        assert "stopped" in out


@pytest.mark.parametrize("sim_process", sorted(DRIVER_OF), indirect=True)
def test_teleop_against_adaptor_sim_in_another_process(robots, service, sim_process):
    robot, virtual = sim_process
    service = service.model_copy(update={"virtual": virtual})
    report = run_square_teleop(service, _tolerant(robots[robot]), proficiency=OperatorProficiency.expert(),
                               side_m=0.06, square_duration_s=SQUARE_S, seed=4, devices="external")  # fmt: skip
    _check(report, robot)


@pytest.mark.parametrize("robot", sorted(DRIVER_OF))
def test_external_without_a_sim_fails_naming_the_endpoint(robots, service, tmp_path, robot):
    virtual = VirtualDevicesConfig(base_port=free_base_port(2), link_dir=str(tmp_path))
    service = service.model_copy(update={"virtual": virtual})
    runtime = None
    with pytest.raises(DriverInitError) as err:
        runtime = build_runtime(service, robots[robot], devices="external")
        runtime.loop.start()  # connect() is where Realman and ViperX find nobody
    if runtime is not None:
        runtime.close()
    endpoint = external_endpoint(robots[robot].config.arms["left"].driver, robot, "left", 0,
                                 base_port=virtual.base_port, link_dir=str(tmp_path))  # fmt: skip
    assert any(str(v) in str(err.value) for k, v in endpoint.items() if k in ("channel", "port")), str(err.value)


def test_start_virtual_robot_refuses_a_driver_without_a_device(robots):
    robot = robots["piper"]
    with pytest.raises(ValueError, match="no virtual device"):
        start_virtual_devices(robot.description, robot.arm_specs, {"left": "piper", "right": "mujoco"})


def test_lock_step_refuses_anything_but_direct(robots, service):
    with pytest.raises(ValueError, match="lock-step"):
        build_runtime(service, robots["piper"], realtime=False, devices="virtual")
