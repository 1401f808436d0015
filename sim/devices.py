"""One entry point that starts a robot's virtual devices from its config: :func:`start_virtual_robot`
(:func:`start_virtual_devices` is the same from the parts, for a hand-made robot).

Each arm gets its MuJoCo arm (one shared physics, on wall time) and the virtual device that
speaks its driver's protocol; the controller then reaches the devices through its real drivers,
only with other endpoints than the robot file's:

=========  ==============================  ==============================================
driver     in this process                 from another process (``cross_process=True``)
=========  ==============================  ==============================================
piper      python-can ``virtual`` channel  Linux ``vcan<i>`` when one is up, else a
                                           ``canlink`` hub on 127.0.0.1 (sim/can_link.py)
realman    JSON/TCP server on 127.0.0.1,   the same on a fixed port from ``base_port``
           any free port; UDP push to
           127.0.0.1
viperx     pseudo-terminal                 the pty, behind a fixed symlink in ``link_dir``
=========  ==============================  ==============================================

:func:`external_endpoint` computes the cross-process endpoints from the same inputs, so a
controller in another process finds the devices without talking to this one. The endpoint is
a dict of bus-config keys that replace the robot file's ones (never the timeouts or limits).
"""

from __future__ import annotations

import itertools
import logging
import os
import random
import socket
import tempfile
from dataclasses import dataclass, field
from collections.abc import Mapping
from typing import Any, Protocol

import can
import mujoco
import numpy as np

from drivers import ArmSpec, ConfigModel
from drivers.description import RobotDescription

from .aloha_tasks import AlohaTask, make_task
from .mujoco_arm import MujocoArm
from .mujoco_sim import MujocoSim

__all__ = ["VIRTUAL_DRIVERS", "RobotSetup", "VirtualRobot", "external_endpoint", "start_virtual_devices",
           "start_virtual_robot"]

_log = logging.getLogger(__name__)

VIRTUAL_DRIVERS = ("piper", "realman", "viperx")
"""Drivers that have a virtual device."""

_PORTS_PER_ARM = 10
_instance = itertools.count()


class _Device(Protocol):
    def start(self) -> None: ...
    def stop(self) -> None: ...


class _ArmSetup(Protocol):
    driver: str


class _RobotFile(Protocol):
    robot: str
    arms: Mapping[str, _ArmSetup]
    home_rad: list[float]


class RobotSetup(Protocol):
    """What :func:`start_virtual_robot` reads of a loaded robot config
    (``controller.config.LoadedRobot`` has this shape; ``sim`` never imports ``controller``)."""

    description: RobotDescription
    arm_specs: dict[str, ArmSpec]
    buses: Mapping[str, ConfigModel | None]

    @property
    def config(self) -> _RobotFile: ...


def _vcan(index: int) -> str | None:
    """``vcan<index>`` when such a Linux virtual CAN interface exists and is up."""
    name = f"vcan{index}"
    try:
        with open(f"/sys/class/net/{name}/operstate") as f:
            state = f.read().strip()
    except OSError:
        return None
    return name if state in ("up", "unknown") else None


def _link_path(robot_name: str, arm: str, link_dir: str | None) -> str:
    return os.path.join(link_dir or tempfile.gettempdir(), f"adaptor-{robot_name}-{arm}.tty")


def free_base_port(n_arms: int, *, tries: int = 50) -> int:
    """A ``base_port`` whose :func:`external_endpoint` ports for ``n_arms`` arms (``base +
    10 i`` and the next) can all be bound on 127.0.0.1 now; drawn at random from 20000-59990
    so that two runs on one machine rarely try the same one.

    Raises:
        OSError: no such range found in ``tries`` draws.
    """
    rng = random.Random()
    for _ in range(tries):
        base = 10 * rng.randrange(2000, 6000)
        try:
            for i in range(n_arms):
                for k in (0, 1):
                    with socket.socket() as s:
                        s.bind(("127.0.0.1", base + _PORTS_PER_ARM * i + k))
        except OSError:
            continue
        return base
    raise OSError(f"no free range of 127.0.0.1 ports for {n_arms} virtual arms in {tries} draws")


def external_endpoint(
    driver: str, robot_name: str, arm: str, index: int, *, base_port: int = 47100, link_dir: str | None = None
) -> dict[str, Any]:
    """Bus-config keys that reach arm ``index``'s device served by another process.

    Raises:
        ValueError: ``driver`` has no virtual device.
    """
    port = base_port + _PORTS_PER_ARM * index
    if driver == "piper":
        vcan = _vcan(index)
        if vcan is not None:
            return {"interface": "socketcan", "channel": vcan}
        return {"interface": "canlink", "channel": f"127.0.0.1:{port}"}
    if driver == "realman":
        return {"host": "127.0.0.1", "port": port + 1, "udp_bind_host": "127.0.0.1", "push_ip": None, "udp_port": 0}
    if driver == "viperx":
        return {"port": _link_path(robot_name, arm, link_dir)}
    raise ValueError(f"driver {driver!r} has no virtual device; expected one of {', '.join(VIRTUAL_DRIVERS)}")


@dataclass
class VirtualRobot:
    """Running virtual devices of one robot. :meth:`stop` ends them (idempotent).

    Attributes:
        sim: the physics (on wall time) every device's arm lives in.
        devices: arm name -> virtual device (``VirtualPiper``, ``VirtualRealman``, ``VirtualViperX``).
        endpoints: arm name -> bus-config keys a driver needs to reach that device.
        task: the ALOHA task whose objects the physics holds, if any.
    """

    sim: MujocoSim
    devices: dict[str, Any]
    endpoints: dict[str, dict[str, Any]]
    task: AlohaTask | None = None
    _closers: list[Any] = field(default_factory=list)
    _stopped: bool = False

    def task_succeeded(self) -> bool:
        """Whether the task's success check passes in the physics now (False without a task)."""
        if self.task is None:
            return False
        with self.sim.lock:
            return self.task.success(self.sim)

    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        for closer in reversed(self._closers):
            try:
                closer()
            except Exception:  # noqa: BLE001 - stop everything even if one part fails
                _log.exception("stopping a virtual device failed")
        self.sim.stop()

    def __enter__(self) -> VirtualRobot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_virtual_robot(
    robot: RobotSetup, *, cross_process: bool = False, base_port: int = 47100, link_dir: str | None = None,
    task: str | None = None, seed: int = 0,
) -> VirtualRobot:  # fmt: skip
    """Start the virtual devices of a loaded robot config (its arms' drivers, home and buses).

    ``cross_process``, ``base_port``, ``link_dir``, ``task``, ``seed``: see :func:`start_virtual_devices`.
    """
    cfg = robot.config
    return start_virtual_devices(
        robot.description, robot.arm_specs, {name: arm.driver for name, arm in cfg.arms.items()},
        home_rad=cfg.home_rad, buses=robot.buses, robot_name=cfg.robot, cross_process=cross_process,
        base_port=base_port, link_dir=link_dir, task=task, seed=seed,
    )  # fmt: skip


def start_virtual_devices(
    description: RobotDescription,
    arm_specs: dict[str, ArmSpec],
    drivers: Mapping[str, str],
    *,
    home_rad: np.ndarray | list[float] | None = None,
    buses: Mapping[str, ConfigModel | None] | None = None,
    robot_name: str = "robot",
    cross_process: bool = False,
    base_port: int = 47100,
    link_dir: str | None = None,
    task: str | None = None,
    seed: int = 0,
) -> VirtualRobot:
    """Build the physics and one virtual device per arm, start them, and return the handle.

    Args:
        description: the robot's description (the MuJoCo model of all arms).
        arm_specs: arm name -> spec (limits the devices enforce as the firmware would).
        drivers: arm name -> driver name (one of :data:`VIRTUAL_DRIVERS`).
        home_rad: joint configuration every arm starts in.
        buses: arm name -> the robot file's bus config; the ViperX device takes its servo ids,
            mounting and gripper map from it (the other devices need nothing from it).
        robot_name: names the virtual channels and pty links.
        cross_process: serve on the :func:`external_endpoint` endpoints, for a controller in
            another process.
        base_port, link_dir: see :func:`external_endpoint`.
        task: an ALOHA task (``sim.aloha_tasks``) to add to the scene: its objects at poses drawn
            with gym-aloha's sampler from ``seed``, the arms in the task's start pose (instead
            of ``home_rad``), as an episode of that task starts.

    Raises:
        ValueError: an arm's driver has no virtual device.
        KeyError: an unknown task.
        OSError: a port or link is taken (another ``adaptor sim`` may be running).
    """
    for name in arm_specs:
        if drivers.get(name) not in VIRTUAL_DRIVERS:
            raise ValueError(
                f"arm {name!r}: driver {drivers.get(name)!r} has no virtual device; "
                f"expected one of {', '.join(VIRTUAL_DRIVERS)}"
            )
    scene = make_task(task) if task is not None else None
    sim = MujocoSim(description, None if home_rad is None else np.asarray(home_rad, dtype=np.float64),
                    extend=scene.extend if scene is not None else None)  # fmt: skip
    if scene is not None:
        scene.reset(sim, np.random.RandomState(seed))
    robot = VirtualRobot(sim=sim, devices={}, endpoints={}, task=scene)
    tag = f"{robot_name}-{os.getpid()}-{next(_instance)}"
    try:
        for index, (name, spec) in enumerate(arm_specs.items()):
            backend = MujocoArm(spec, sim, description.arms[name])
            robot._closers.append(backend.close)  # closed last (closers run in reverse): after its device
            bus_config = (buses or {}).get(name)
            device, endpoint = _start_device(
                drivers[name], backend, sim, description, name, index, bus_config, robot,
                tag=tag, robot_name=robot_name, cross_process=cross_process, base_port=base_port, link_dir=link_dir,
            )  # fmt: skip
            robot.devices[name] = device
            robot.endpoints[name] = endpoint
        sim.start_realtime()
    except BaseException:
        robot.stop()
        raise
    return robot


def _start_device(
    driver: str,
    backend: MujocoArm,
    sim: MujocoSim,
    description: RobotDescription,
    arm: str,
    index: int,
    bus_config: ConfigModel | None,
    robot: VirtualRobot,
    *,
    tag: str,
    robot_name: str,
    cross_process: bool,
    base_port: int,
    link_dir: str | None,
) -> tuple[_Device, dict[str, Any]]:
    external = (
        external_endpoint(driver, robot_name, arm, index, base_port=base_port, link_dir=link_dir) if cross_process else None
    )
    if driver == "piper":
        return _start_piper(backend, arm, robot, tag=tag, external=external)
    if driver == "realman":
        from .virtual_realman import VirtualRealman

        xyz, quat = _base_pose(sim, description.arms[arm].root_body)
        model = "RM75-B" if backend.spec.n_joints == 7 else "RM65-B"
        port = 0 if external is None else int(external["port"])
        device = VirtualRealman(backend, "127.0.0.1", port, model, push_ip="127.0.0.1", base_xyz_m=xyz, base_quat_wxyz=quat)
        device.start()
        robot._closers.append(device.stop)
        endpoint = {"host": "127.0.0.1", "port": device.port, "udp_bind_host": "127.0.0.1", "push_ip": None, "udp_port": 0}
        return device, endpoint
    from drivers.viperx import ViperXConfig

    from .virtual_viperx import VirtualViperX

    config = bus_config if isinstance(bus_config, ViperXConfig) else ViperXConfig()
    link = None if external is None else str(external["port"])
    device = VirtualViperX(backend, config, link_path=link)
    device.start()
    robot._closers.append(device.stop)
    return device, {"port": link or device.port_name}


def _start_piper(
    backend: MujocoArm, arm: str, robot: VirtualRobot, *, tag: str, external: dict[str, Any] | None
) -> tuple[_Device, dict[str, Any]]:
    from .virtual_piper import VirtualPiper

    bus: can.BusABC
    if external is not None and external["interface"] == "socketcan":
        bus = can.Bus(interface="socketcan", channel=external["channel"])
        endpoint = dict(external)
    elif external is not None:
        from .can_link import CanLinkHub

        bus = CanLinkHub(int(str(external["channel"]).rsplit(":", 1)[1]))
        endpoint = dict(external)
    else:
        channel = f"adaptor-{tag}-{arm}"
        bus = can.Bus(interface="virtual", channel=channel)
        endpoint = {"interface": "virtual", "channel": channel}
    device = VirtualPiper(backend, bus, owns_bus=True)
    device.start()
    robot._closers.append(device.stop)
    return device, endpoint


def _base_pose(sim: MujocoSim, root_body: str) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """World position and quaternion (w, x, y, z) of an arm's base body."""
    with sim.lock:
        body = sim.model.body(root_body).id
        mujoco.mj_kinematics(sim.model, sim.data)
        xyz = sim.data.xpos[body].copy()
        quat = sim.data.xquat[body].copy()
    return (float(xyz[0]), float(xyz[1]), float(xyz[2])), (float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3]))
