"""Composition root: build a robot's arms, teleop channels, safety monitor and loop from config.

Drivers are looked up by name in :data:`controller.registry.DRIVERS`. What the drivers talk to
is the service's ``devices`` mode (:data:`controller.config.DevicesMode`): the real arms, virtual
devices in this process or in an ``adaptor sim`` process, or, with no protocol at all, the
in-process MuJoCo arms.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers import Arm, ConfigModel
from safety import SafetyMonitor
from safety.scales import build_scale_providers
from sim.devices import VirtualRobot, external_endpoint, start_virtual_robot
from sim.mujoco_arm import MujocoArm
from sim.mujoco_sim import MujocoSim

from .config import DevicesMode, LoadedRobot, ServiceConfig, safety_log_dir
from .ik import DifferentialIK
from .loop import Clock, ControlLoop, MonotonicClock, SteppedClock
from .realtime import feedback_threads
from .registry import DRIVERS, driver_class
from .teleop import TeleopChannel

__all__ = ["DRIVERS", "RobotRuntime", "build_runtime", "driver_class", "open_arms"]


@dataclass
class RobotRuntime:
    """Everything that runs one robot."""

    robot: LoadedRobot
    sim: MujocoSim | None
    """The physics: the in-process arms' (``direct``) or the virtual devices' (``virtual``)."""
    arms: dict[str, Arm]
    channels: dict[str, TeleopChannel]
    monitor: SafetyMonitor
    loop: ControlLoop
    devices: DevicesMode = "direct"
    virtual: VirtualRobot | None = None
    simulation_priority: int = 0
    """``SCHED_FIFO`` priority the simulation's threads got (:func:`controller.realtime.feedback_threads`)."""

    def close(self) -> None:
        self.loop.release()
        for arm in self.arms.values():
            arm.close()
        if self.virtual is not None:
            self.virtual.stop()
        if self.sim is not None:
            self.sim.stop()


def _with_endpoint(config: ConfigModel | None, endpoint: dict[str, Any]) -> ConfigModel:
    """The robot file's bus config with the endpoint keys replaced (re-validated)."""
    if config is None:  # pragma: no cover - load_robot_config gives every protocol driver a config
        raise ValueError("a protocol driver needs its bus config")
    return type(config).model_validate({**config.model_dump(), **endpoint})


def open_arms(
    service: ServiceConfig, robot: LoadedRobot, devices: DevicesMode
) -> tuple[dict[str, Arm], MujocoSim | None, VirtualRobot | None, int]:
    """The robot's arms for ``devices`` (not connected yet), with the physics behind them, if
    any, and the real-time priority the virtual devices' threads got (0: none).

    ``direct`` (and any arm whose driver is ``mujoco``) uses in-process MuJoCo arms whose
    physics the caller steps or starts; ``virtual`` starts the virtual devices on wall time, one
    below the loop's real-time priority (:func:`controller.realtime.feedback_threads`).
    """
    cfg = robot.config
    drivers = {name: arm.driver for name, arm in cfg.arms.items()}
    task = service.virtual.task
    if task is not None and devices != "virtual":
        raise ValueError(f"virtual.task {task!r} needs devices: virtual (the service reads the scene's contacts "
                         f"to judge its tasks), got devices {devices!r}")  # fmt: skip
    if devices == "direct" or all(d == "mujoco" for d in drivers.values()):
        sim = MujocoSim(robot.description, np.asarray(cfg.home_rad))
        arms: dict[str, Arm] = {
            name: MujocoArm(spec, sim, robot.description.arms[name]) for name, spec in robot.arm_specs.items()
        }
        return arms, sim, None, 0
    if any(d == "mujoco" for d in drivers.values()):
        raise ValueError(f"{robot.path}: mixing the mujoco driver with protocol drivers needs devices: direct")
    virtual: VirtualRobot | None = None
    priority = 0
    endpoints: dict[str, dict[str, Any]] = {name: {} for name in drivers}
    if devices == "virtual":
        with feedback_threads(service.loop.realtime) as priority:
            virtual = start_virtual_robot(robot, task=task, seed=service.virtual.seed)
        endpoints = virtual.endpoints
    elif devices == "external":
        endpoints = {
            name: external_endpoint(driver, cfg.robot, name, i, base_port=service.virtual.base_port,
                                    link_dir=service.virtual.link_dir)
            for i, (name, driver) in enumerate(drivers.items())
        }  # fmt: skip
    arms = {}
    try:
        for name, spec in robot.arm_specs.items():
            bus = _with_endpoint(robot.buses[name], endpoints[name])
            arms[name] = driver_class(drivers[name]).from_config(spec, bus)  # type: ignore[attr-defined]
    except BaseException:
        for arm in arms.values():
            arm.close()
        if virtual is not None:
            virtual.stop()
        raise
    return arms, (virtual.sim if virtual is not None else None), virtual, priority


def build_runtime(
    service: ServiceConfig, robot: LoadedRobot, *, realtime: bool = True, devices: DevicesMode | None = None
) -> RobotRuntime:
    """Build the arms, the teleop channels, the safety monitor and the loop.

    Args:
        service: service settings (devices mode, teleop filter, stale timeout, loop statistics).
        robot: the validated robot.
        realtime: run on a monotonic clock (physics, if any, on wall time); ``False`` steps the
            in-process physics from the loop's clock (lock-step, faster than real time), which
            needs ``devices: direct`` (virtual devices and hardware keep their own time).
        devices: overrides ``service.devices``; with ``realtime=False`` it defaults to ``direct``.

    Raises:
        ValueError: lock-step with anything but ``direct``.
    """
    cfg = robot.config
    dt = cfg.dt_s
    mode: DevicesMode = devices or (service.devices if realtime else "direct")
    if not realtime and mode != "direct":
        raise ValueError(f"lock-step (realtime=False) drives the in-process arms only; got devices {mode!r}")
    # The pipeline first, the devices after: building it compiles (or loads from numba's
    # cache) every kernel the tick calls, holding the interpreter lock for up to seconds on a
    # fresh checkout. With the virtual devices already running, that starved their threads and
    # the receivers, and the loop's first tick could find the feedback stale.
    channels = {
        name: TeleopChannel(
            spec,
            DifferentialIK(robot.description.pinocchio_arm(name), spec.limits, cfg.ik),
            dt,
            filter_config=service.teleop.filter,
            stale_input_s=service.teleop.stale_input_s,
            inbox_size=service.teleop.inbox_size,
        )
        for name, spec in robot.arm_specs.items()
    }
    providers = build_scale_providers(robot.description, cfg.safety, np.asarray(cfg.home_rad))
    monitor = SafetyMonitor(robot.arm_specs, dt, cfg.safety, scale_providers=providers,
                            dump_dir=safety_log_dir(service))
    arms, sim, virtual, sim_priority = open_arms(service, robot, mode)
    clock: Clock
    if sim is not None and not realtime:
        clock = SteppedClock(sim)
    else:
        clock = MonotonicClock()
        if sim is not None and virtual is None:
            with feedback_threads(service.loop.realtime) as sim_priority:
                sim.start_realtime()
    loop = ControlLoop(arms, channels, monitor, cfg.control_rate_hz, clock, service.loop.statistics_window,
                       stagger_input=service.loop.stagger_input)
    return RobotRuntime(robot=robot, sim=sim, arms=arms, channels=channels, monitor=monitor, loop=loop,
                        devices="direct" if all(isinstance(a, MujocoArm) for a in arms.values()) else mode,
                        virtual=virtual, simulation_priority=sim_priority)
