"""Typed configuration of a robot (``config/robots/*.yaml``) and of the service (``config/service.yaml``).

:func:`load_service_config` is the one entry point at start-up: it validates the service file,
the robot file it names, and the robot file against the robot's description (joint names, limits
inside the model's range, mounts), all before any hardware is touched. Every problem surfaces
as one :class:`drivers.ConfigError` naming the file, line, key path and expectation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, ValidationInfo, field_validator, model_validator

from drivers import ArmSpec, ConfigError, ConfigModel, GripperSpec, JointLimits, ModelError
from drivers.description import DESCRIPTIONS, ArmMount, RobotDescription
from safety import SafetyConfig
from safety.geometry import AllowedContactError, build_arm_capsules, check_allowed_contacts

from .config_loader import config_error, read_yaml, validate_model
from .ik import IKConfig
from .pose_filter import PoseFilterConfig
from .recorder import RecorderConfig
from .ros_msgs import JoyMapping
from .registry import DRIVERS, driver_config_model
from .task_queue import ROBOT_NAME_RE

__all__ = [
    "ROBOT_KINDS",
    "JointConfig",
    "GripperConfig",
    "ArmConfig",
    "RobotConfig",
    "TeleopConfig",
    "LoopConfig",
    "RealtimeConfig",
    "DevicesMode",
    "VirtualDevicesConfig",
    "ServiceConfig",
    "ZenohConfig",
    "StorageConfig",
    "AssistConfig",
    "LoadedRobot",
    "load_robot_config",
    "load_service_config",
    "safety_log_dir",
]

#: Robot kinds the service knows, and the descriptions each may use (the first is the default).
ROBOT_KINDS: dict[str, tuple[str, ...]] = {
    "piper": ("piper",),
    "realman": ("rm75b",),
    "aloha": ("vx300s",),
}

Vec3 = tuple[float, float, float]


def _finite(values: tuple[float, ...] | list[float], what: str) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{what} must be finite numbers, got {list(values)}")


class JointConfig(ConfigModel):
    """Hardware envelope of one joint."""

    position_rad: tuple[float, float]
    """[min, max] position [rad]."""
    velocity_rad_s: float = Field(gt=0, allow_inf_nan=False)
    acceleration_rad_s2: float = Field(gt=0, allow_inf_nan=False)
    jerk_rad_s3: float = Field(gt=0, allow_inf_nan=False)

    @field_validator("position_rad")
    @classmethod
    def _ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        _finite(value, "position_rad")
        if value[0] > value[1]:
            raise ValueError(f"expected [min, max] with min <= max, got min {value[0]} > max {value[1]}")
        return value


class GripperConfig(ConfigModel):
    """Gripper opening range [m] and speed [m/s]."""

    range_m: tuple[float, float]
    velocity_m_s: float = Field(gt=0, allow_inf_nan=False)
    normalised_m: tuple[float, float] | None = None
    """The openings [m] that a normalised gripper's 0 (closed) and 1 (open) stand for in
    recordings and in a policy's state and actions; default: ``range_m``. Set it to the
    convention of the data a policy was trained on (ALOHA: gym-aloha's)."""

    @field_validator("normalised_m")
    @classmethod
    def _span(cls, value: tuple[float, float] | None) -> tuple[float, float] | None:
        if value is not None:
            _finite(value, "normalised_m")
            if not 0.0 <= value[0] < value[1]:
                raise ValueError(f"expected [closed, open] with 0 <= closed < open, got {list(value)}")
        return value

    @field_validator("range_m")
    @classmethod
    def _ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        _finite(value, "range_m")
        if not 0.0 <= value[0] <= value[1]:
            raise ValueError(f"expected [min, max] with 0 <= min <= max, got {list(value)}")
        return value


class ArmConfig(ConfigModel):
    """One arm of the robot: where it is mounted and what drives it."""

    base_xyz_m: Vec3
    base_rpy_rad: Vec3 = (0.0, 0.0, 0.0)
    driver: str = "mujoco"
    """A name in :data:`controller.registry.DRIVERS`: ``piper`` (CAN), ``realman`` (JSON/TCP),
    ``viperx`` (DYNAMIXEL 2.0), or ``mujoco`` (the in-process simulated arm, no protocol)."""
    bus: dict[str, Any] = {}
    """The driver's transport settings (its config model, e.g. ``PiperConfig``): where the real
    arm is. With ``devices: virtual`` or ``external`` in the service file the endpoint keys
    (channel, host/port, serial port) are replaced by the virtual device's."""

    @field_validator("driver")
    @classmethod
    def _known_driver(cls, value: str) -> str:
        if value not in DRIVERS:
            raise ValueError(f"unknown driver {value!r}; expected one of {', '.join(sorted(DRIVERS))}")
        return value

    @model_validator(mode="after")
    def _finite_mount(self) -> ArmConfig:
        _finite(self.base_xyz_m, "base_xyz_m")
        _finite(self.base_rpy_rad, "base_rpy_rad")
        return self


class RobotConfig(ConfigModel):
    """A robot: its kind, description, rate, arms and joint envelope (``config/robots/*.yaml``)."""

    robot: str
    """Robot kind: one of :data:`ROBOT_KINDS`."""
    description: str | None = None
    """Built-in description; defaults to the kind's."""
    control_rate_hz: float = Field(gt=0, le=1000, allow_inf_nan=False)
    arms: dict[str, ArmConfig]
    joints: dict[str, JointConfig]
    """Envelope per joint (the vendor SDK's limits where tighter than the model's), shared by all arms."""
    gripper: GripperConfig
    home_rad: list[float]
    """Joint configuration the simulated arms start in and ``home`` moves to."""
    ik: IKConfig = IKConfig()
    safety: SafetyConfig = SafetyConfig()

    @field_validator("robot")
    @classmethod
    def _known_robot(cls, value: str) -> str:
        if value not in ROBOT_KINDS:
            raise ValueError(f"unknown robot {value!r}; expected one of {', '.join(sorted(ROBOT_KINDS))}")
        return value

    @field_validator("arms")
    @classmethod
    def _some_arms(cls, value: dict[str, ArmConfig]) -> dict[str, ArmConfig]:
        if not 1 <= len(value) <= 2:
            raise ValueError(f"expected one or two arms, got {len(value)}")
        return value

    @field_validator("description")
    @classmethod
    def _description_fits(cls, value: str | None, info: ValidationInfo) -> str | None:
        robot = info.data.get("robot")
        if value is not None and robot in ROBOT_KINDS and value not in ROBOT_KINDS[robot]:
            raise ValueError(
                f"description {value!r} does not fit robot {robot!r}; expected one of {', '.join(ROBOT_KINDS[robot])}"
            )
        return value

    @field_validator("home_rad")
    @classmethod
    def _finite_home(cls, value: list[float]) -> list[float]:
        _finite(value, "home_rad")
        return value

    @property
    def description_name(self) -> str:
        return self.description or ROBOT_KINDS[self.robot][0]

    @property
    def dt_s(self) -> float:
        return 1.0 / self.control_rate_hz


class TeleopConfig(ConfigModel):
    """Operator input handling."""

    filter: PoseFilterConfig = PoseFilterConfig()
    stale_input_s: float = Field(0.1, gt=0, allow_inf_nan=False)
    """No accepted pose for this long means the operator stream is stale: the arm holds."""
    inbox_size: int = Field(64, ge=1, le=4096)
    """Poses buffered per arm between the receiver and the loop; the oldest is dropped on overflow."""
    motion_scale: float = Field(1.0, gt=0, le=4.0, allow_inf_nan=False)
    """TCP motion per hand motion, about the hand pose at the clutch press (0.5: fine work)."""
    joy: JoyMapping = JoyMapping(trigger_axis=0, deadman_button=0, record_button=1)
    """Which ``Joy`` axis is the gripper trigger and which buttons are deadman and record."""


class RealtimeConfig(ConfigModel):
    """Real-time scheduling of the control loop's thread (:mod:`controller.realtime`), as
    ros2_control's controller manager asks for its update thread."""

    priority: int | None = Field(50, ge=1, le=99)
    """``SCHED_FIFO`` priority of the loop's thread (1-99; ros2_control's default 50, below the
    kernel's interrupt threads on PREEMPT_RT); the threads that carry the arms' feedback to it
    (the drivers' receive threads, an in-process simulation's:
    :func:`controller.realtime.feedback_threads`) run one below it; null: the normal scheduler."""
    required: bool = False
    """Refuse to start when the operating system does not grant all of it (default: a warning,
    and ``status`` reports what the loop runs with)."""
    lock_memory: bool = False
    """``mlockall`` the process, so a page fault never stalls a tick (needs
    ``LimitMEMLOCK=infinity`` unless root)."""
    cpus: list[int] = Field(default_factory=list)
    """CPUs the loop's thread is pinned to (e.g. one isolated with ``isolcpus``); empty: any."""
    process_priority: int | None = Field(None, ge=1, le=98)
    """``SCHED_RR`` priority of every other thread of the service (zenoh's, the task worker's,
    the publishers'), below ``priority - 1`` (the feedback threads'); null: the normal
    scheduler. The loop needs the interpreter lock those threads take: under a CPU load from
    other programs a real-time loop waits behind a preempted lock holder. Off by default: a real-time
    process that computes (a policy's inference) takes its CPUs from everything else."""

    @field_validator("cpus")
    @classmethod
    def _cpus(cls, v: list[int]) -> list[int]:
        if any(c < 0 for c in v) or len(set(v)) != len(v):
            raise ValueError(f"distinct CPU numbers >= 0, got {v}")
        return v

    @model_validator(mode="after")
    def _below_the_loop(self) -> RealtimeConfig:
        if self.process_priority is not None and (self.priority is None or self.process_priority >= self.priority - 1):
            raise ValueError(f"process_priority ({self.process_priority}) below the loop's priority ({self.priority}) "
                             "and its feedback threads' (one below it): the loop and its feedback must preempt "
                             "the service's other threads")  # fmt: skip
        return self


class LoopConfig(ConfigModel):
    """Control-loop bookkeeping and scheduling."""

    statistics_window: int = Field(2000, ge=10, le=1_000_000)
    """Ticks kept for period and compute-time percentiles."""
    stagger_input: bool = False
    """Arms take turns filtering new operator poses (one arm per tick; a pose waits at most
    one tick per extra arm). Bounds the worst tick (both hands' poses arrive together) at the
    cost of up to a period of teleop latency, so it is off by default."""
    realtime: RealtimeConfig = RealtimeConfig()
    """Real-time scheduling of the loop's thread."""


DevicesMode = Literal["virtual", "external", "hardware", "direct"]
"""What the drivers talk to:

* ``hardware``: the endpoints in the robot file (``arms.<arm>.bus``), i.e. the real arms;
* ``virtual``: virtual devices started in this process (:func:`sim.devices.start_virtual_robot`),
  reached through the real drivers and protocols (a python-can ``virtual`` channel, TCP/UDP on
  127.0.0.1, a pseudo-terminal);
* ``external``: the same virtual devices run by ``adaptor sim`` in another process, reached on
  their cross-process endpoints (a vcan or ``canlink`` hub, TCP/UDP, a pty symlink);
* ``direct``: no protocol, the in-process MuJoCo arms behind the ``Arm`` interface (lock-step).
"""


class VirtualDevicesConfig(ConfigModel):
    """The virtual devices: the task scene they simulate, and where ``adaptor sim`` serves them
    for ``devices: external``."""

    base_port: int = Field(47100, ge=1024, le=65000)
    """First 127.0.0.1 port; arm i of the robot uses ``base_port + 10 * i`` and the next few."""
    link_dir: str | None = None
    """Folder of the ViperX pty symlinks (default: the system's temporary folder)."""
    task: Literal["transfer_cube", "insertion"] | None = None
    """An ALOHA simulated task (``sim.aloha_tasks``) whose objects the physics holds, the arms
    starting in its start pose; the service then judges each assisted task by the task's own
    success check (its top reward) instead of waiting for an operator's confirmation. Needs
    the ALOHA robot file and ``devices: virtual`` (the check reads the physics' contacts)."""
    seed: int = Field(0, ge=0)
    """Seed of the task's object poses (gym-aloha's sampler): operator and service see one scene."""


def _loopback_or_explicit(endpoints: list[str], what: str) -> list[str]:
    for e in endpoints:
        proto, _, addr = e.partition("/")
        if not proto or not addr:
            raise ValueError(f"{what} entry {e!r} is not a zenoh endpoint like 'tcp/127.0.0.1:7447'")
    return endpoints


class ZenohConfig(ConfigModel):
    """The service's zenoh session (DESIGN §6). The default is loopback only: a peer with
    multicast and gossip scouting off, listening on 127.0.0.1. Operator and robot on different
    machines: list the other side in ``connect`` (or listen on a LAN address), and put access
    control and TLS in a zenoh JSON5 file named by ``config_file`` (README, "Several machines")."""

    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = ["tcp/127.0.0.1:7447"]
    connect: list[str] = []
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    config_file: str | None = None
    """A full zenoh JSON5 config, loaded first; the keys above then override it. Relative paths
    resolve against the service file."""
    joint_states_decimation: int = Field(1, ge=1, le=1000)
    """Publish ``joint_states`` every n-th control tick."""
    status_period_s: float = Field(0.5, gt=0, le=1.0, allow_inf_nan=False)
    """``status`` is published on every change and at least this often (≥ 1 Hz)."""

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints(cls, v: list[str], info: ValidationInfo) -> list[str]:
        return _loopback_or_explicit(v, info.field_name or "endpoint")


class StorageConfig(ConfigModel):
    """Where recorded intents, episodes and the local task queue live (``~`` expands; relative
    paths resolve against the service file)."""

    data_dir: str = "~/.local/share/adaptor"
    """Holds ``intents.sqlite``, ``episodes/episode_<i>.hdf5`` and, for a local queue, ``tasks.sqlite``."""


class AssistConfig(ConfigModel):
    """Assisted execution of queued tasks."""

    policy: str | None = None
    """Run folder of an in-process trained policy (relative paths resolve against this file), or
    ``replay``: the built-in intent replay baseline (``policies.intent_replay``), which repeats
    the task's recorded intent; ``null``: no assisted execution."""
    remote_policy: str | None = None
    """Name of a zenoh policy server (``adaptor/policy/<name>``) to use instead of ``policy``."""
    queue: Literal["local", "zenoh", "off"] = "local"
    """``local``: the SQLite queue in ``data_dir``; ``zenoh``: a queue served on ``adaptor/fleet/tasks``."""
    lease_s: float = Field(5.0, gt=0, le=600, allow_inf_nan=False)
    heartbeat_s: float = Field(1.0, gt=0, le=60, allow_inf_nan=False)
    replan_steps: int = Field(10, ge=1)
    ensemble_m: float | None = Field(None, ge=0, le=10, allow_inf_nan=False)
    """Temporal ensembling of overlapping chunks (ACT): the action for a time is the mean of
    every chunk's prediction for it, weights ``exp(-m i)`` with i = 0 for the oldest; ``null``:
    off, the newest chunk alone. A sampled (flow-matching) chunk is jerky from action to action
    and jumps where chunks meet; the safety monitor's jerk limit then slows the arm behind the
    policy. Ensembling smooths both."""
    max_task_s: float = Field(60.0, gt=0, allow_inf_nan=False)
    success_hold_s: float = Field(0.5, ge=0, le=60, allow_inf_nan=False)
    """How long [s] a simulated task's success check must pass without a break before the task
    is reported succeeded; the policy keeps running meanwhile. A contact-staged check (ALOHA's)
    first passes mid-hand-over, while the other gripper still holds the cube: stopping there
    leaves the hand-over half done."""


class ServiceConfig(ConfigModel):
    """The service (``config/service.yaml``)."""

    robot_config: str
    """Path of the robot YAML, relative to this file."""
    name: str | None = None
    """This robot's name on zenoh (``adaptor/<name>/…``) and in the task queue; default: the
    robot file's ``robot`` (piper, realman, aloha). Give every robot of a fleet its own: two
    services with one name share their command key, and a query reaches only one of them."""
    devices: DevicesMode = "virtual"
    teleop: TeleopConfig = TeleopConfig()
    loop: LoopConfig = LoopConfig()

    @field_validator("name")
    @classmethod
    def _one_key_chunk(cls, v: str | None) -> str | None:
        if v is not None and not ROBOT_NAME_RE.fullmatch(v):  # the queue's rule for a robot name
            raise ValueError(f"expected 1-64 letters, digits, '_', '-' or '.' (one zenoh key chunk), got {v!r}")
        return v

    virtual: VirtualDevicesConfig = VirtualDevicesConfig()
    zenoh: ZenohConfig = ZenohConfig()
    storage: StorageConfig = StorageConfig()
    recording: RecorderConfig = RecorderConfig()
    assist: AssistConfig = AssistConfig()
    safety_log_dir: str | None = "~/.local/state/adaptor/safety"
    """Where the safety event ring buffer is written when a fault latches (``~`` expands;
    relative paths resolve against this file); ``null`` keeps it in memory only."""


@dataclass(frozen=True)
class LoadedRobot:
    """A validated robot config with its description and per-arm specs."""

    path: Path
    config: RobotConfig
    description: RobotDescription
    arm_specs: dict[str, ArmSpec]
    buses: dict[str, ConfigModel | None]
    """Each arm's validated bus config (its driver's model), ``None`` for the ``mujoco`` driver."""


def load_robot_config(path: str | Path) -> LoadedRobot:
    """Load and validate a robot file, including against its description.

    Raises:
        ConfigError: anything wrong with the file; nothing has touched hardware yet.
    """
    path = Path(path)
    data, root = read_yaml(path)
    config = validate_model(RobotConfig, data, file=path, root=root)
    mounts = {
        name: ArmMount(tuple(arm.base_xyz_m), tuple(arm.base_rpy_rad))  # type: ignore[arg-type]
        for name, arm in config.arms.items()
    }
    try:
        description = RobotDescription.build(config.description_name, mounts)
    except ModelError as err:
        raise config_error(path, root, ("arms",), str(err)) from err
    buses = _validate_buses(config, path, root)
    for arm in config.safety.workspace:
        if arm not in config.arms:
            raise config_error(path, root, ("safety", "workspace", arm), f"no arm {arm!r}; arms are {', '.join(config.arms)}")
    _check_allowed_contacts(config, description, path, root)
    source = DESCRIPTIONS[config.description_name]
    expected = list(source.joints)
    if list(config.joints) != expected:
        missing = [j for j in expected if j not in config.joints]
        unknown = [j for j in config.joints if j not in expected]
        detail = []
        if missing:
            detail.append(f"missing {', '.join(missing)}")
        if unknown:
            detail.append(f"unknown {', '.join(unknown)}")
        if not detail:
            detail.append("joints out of order")
        raise config_error(
            path, root, ("joints",), f"expected exactly the joints {', '.join(expected)} in that order ({'; '.join(detail)})"
        )
    if len(config.home_rad) != len(expected):
        raise config_error(path, root, ("home_rad",), f"expected {len(expected)} values, got {len(config.home_rad)}")
    first_arm = next(iter(description.arms))
    model_range = description.joint_range(first_arm)
    for i, (name, joint) in enumerate(config.joints.items()):
        lo, hi = joint.position_rad
        m_lo, m_hi = model_range[i]
        if lo < m_lo - 1e-9 or hi > m_hi + 1e-9:
            raise config_error(
                path,
                root,
                ("joints", name, "position_rad"),
                f"[{lo}, {hi}] leaves the model's range [{m_lo:.6g}, {m_hi:.6g}]; the envelope must lie inside it",
            )
        if not lo <= config.home_rad[i] <= hi:
            raise config_error(path, root, ("home_rad", i), f"{config.home_rad[i]} is outside {name}'s [{lo}, {hi}]")
    if config.ik.posture_rad is not None and len(config.ik.posture_rad) != len(expected):
        raise config_error(
            path, root, ("ik", "posture_rad"), f"expected {len(expected)} values, got {len(config.ik.posture_rad)}"
        )
    for key in ("position_min_rad", "position_max_rad"):
        own = getattr(config.ik, key)
        if own is None:
            continue
        if len(own) != len(expected):
            raise config_error(path, root, ("ik", key), f"expected {len(expected)} values (null: the joint's limit), got {len(own)}")
        for i, (name, joint) in enumerate(config.joints.items()):
            lo, hi = joint.position_rad
            bound = own[i]
            if bound is None:
                continue
            if not lo <= bound <= hi:
                raise config_error(path, root, ("ik", key, i), f"{bound} is outside {name}'s [{lo}, {hi}]")
            home = config.home_rad[i]
            if (home < bound) if key == "position_min_rad" else (home > bound):
                raise config_error(path, root, ("ik", key, i), f"{bound} excludes {name}'s home_rad {home}")
    joints = list(config.joints.values())
    limits = JointLimits(
        position_min_rad=np.array([j.position_rad[0] for j in joints]),
        position_max_rad=np.array([j.position_rad[1] for j in joints]),
        velocity_max_rad_s=np.array([j.velocity_rad_s for j in joints]),
        acceleration_max_rad_s2=np.array([j.acceleration_rad_s2 for j in joints]),
        jerk_max_rad_s3=np.array([j.jerk_rad_s3 for j in joints]),
    )
    gripper = GripperSpec(config.gripper.range_m[0], config.gripper.range_m[1], config.gripper.velocity_m_s,
                          config.gripper.normalised_m)
    specs = {
        name: ArmSpec(
            name=name,
            joint_names=arm.joint_names,
            limits=limits,
            gripper=gripper,
            tcp_site=arm.tcp_site,
        )
        for name, arm in description.arms.items()
    }
    return LoadedRobot(path=path, config=config, description=description, arm_specs=specs, buses=buses)


def _check_allowed_contacts(config: RobotConfig, description: RobotDescription, path: Path, root: Any) -> None:
    """Every name in ``safety.allowed_contacts`` is one of this robot's capsules (or the table)."""
    if not config.safety.allowed_contacts:
        return
    names = tuple(c.name for a, arm in description.arms.items()
                  for c in build_arm_capsules(a, description.pinocchio_arm(a), arm.root_body, 1.0))  # fmt: skip
    try:
        check_allowed_contacts(names, config.safety.allowed_contacts)
    except AllowedContactError as err:
        key = ("safety", "allowed_contacts", err.index) + (() if err.name_index is None else (err.name_index,))
        raise config_error(path, root, key, err.reason) from None


def _validate_buses(config: RobotConfig, path: Path, root: Any) -> dict[str, ConfigModel | None]:
    """Each arm's driver fits the robot kind and its ``bus`` section fits the driver's model."""
    buses: dict[str, ConfigModel | None] = {}
    for name, arm in config.arms.items():
        entry = DRIVERS[arm.driver]
        if config.robot not in entry.robots:
            raise config_error(
                path, root, ("arms", name, "driver"),
                f"driver {arm.driver!r} cannot drive a {config.robot} arm; expected one of "
                f"{', '.join(d for d, e in sorted(DRIVERS.items()) if config.robot in e.robots)}",
            )  # fmt: skip
        model = driver_config_model(arm.driver)
        if model is None:
            if arm.bus:
                raise config_error(path, root, ("arms", name, "bus"), f"driver {arm.driver!r} takes no bus settings")
            buses[name] = None
        else:
            buses[name] = validate_model(model, arm.bus, file=path, root=root, prefix=("arms", name, "bus"))
    return buses


def load_service_config(path: str | Path) -> tuple[ServiceConfig, LoadedRobot]:
    """Load the service file and the robot file it names (relative paths resolve against it).

    Raises:
        ConfigError: a problem in either file (the message names which).
    """
    path = Path(path)
    data, root = read_yaml(path)
    service = validate_model(ServiceConfig, data, file=path, root=root)
    robot_path = Path(service.robot_config)
    if not robot_path.is_absolute():
        robot_path = path.parent / robot_path
    if not robot_path.exists():
        raise config_error(path, root, ("robot_config",), f"names {robot_path}, which does not exist")
    robot = load_robot_config(robot_path)
    if service.virtual.task is not None and (robot.config.robot != "aloha" or set(robot.arm_specs) != {"left", "right"}):
        raise config_error(path, root, ("virtual", "task"),
                           f"null for this robot: an ALOHA task needs the ALOHA robot (arms left and right); "
                           f"{robot_path} is {robot.config.robot!r} with arms {sorted(robot.arm_specs)}")  # fmt: skip
    return service, robot


def safety_log_dir(service: ServiceConfig, service_path: str | Path | None = None) -> Path | None:
    """The resolved ``safety_log_dir`` (``~`` expanded, relative to the service file)."""
    if service.safety_log_dir is None:
        return None
    path = Path(service.safety_log_dir).expanduser()
    if not path.is_absolute() and service_path is not None:
        path = Path(service_path).parent / path
    return path
