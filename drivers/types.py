"""Values that cross package boundaries: poses, joint states and commands, arm specifications.

All are frozen dataclasses. ``frozen`` does not freeze an ndarray, so every array is copied on
construction and marked read-only: a consumer can keep a reference without a producer changing
it underneath.
"""

from __future__ import annotations

import enum

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Pose", "JointLimits", "GripperSpec", "ArmSpec", "JointState", "JointCommand", "FaultSeverity", "DeviceFault"]


def _frozen_array(value: object, shape: tuple[int, ...], name: str) -> np.ndarray:
    """Copy ``value`` into a read-only float64 array of ``shape`` or raise ValueError."""
    if type(value) is np.ndarray and value.dtype == np.float64:
        arr = value.copy()  # the common case in the control loop; ~10x cheaper than np.array
    else:
        arr = np.array(value, dtype=np.float64, copy=True)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Pose:
    """A timestamped rigid-body pose.

    Attributes:
        position_m: (3,) position [m].
        quat_wxyz: (4,) unit quaternion, scalar first (MuJoCo's convention).
        stamp_s: time the pose was measured [s], on the producer's monotonic clock.
    """

    position_m: np.ndarray
    quat_wxyz: np.ndarray
    stamp_s: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_m", _frozen_array(self.position_m, (3,), "position_m"))
        object.__setattr__(self, "quat_wxyz", _frozen_array(self.quat_wxyz, (4,), "quat_wxyz"))
        object.__setattr__(self, "stamp_s", float(self.stamp_s))

    def rotation_matrix(self) -> np.ndarray:
        """(3, 3) rotation matrix of ``quat_wxyz`` (normalised first)."""
        w, x, y, z = self.quat_wxyz / np.linalg.norm(self.quat_wxyz)
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits of one arm, all (n,) arrays in SI units."""

    position_min_rad: np.ndarray
    position_max_rad: np.ndarray
    velocity_max_rad_s: np.ndarray
    acceleration_max_rad_s2: np.ndarray
    jerk_max_rad_s3: np.ndarray

    def __post_init__(self) -> None:
        n = np.asarray(self.position_min_rad).shape[0]
        for name in (
            "position_min_rad",
            "position_max_rad",
            "velocity_max_rad_s",
            "acceleration_max_rad_s2",
            "jerk_max_rad_s3",
        ):
            object.__setattr__(self, name, _frozen_array(getattr(self, name), (n,), name))
        if np.any(self.position_min_rad > self.position_max_rad):
            raise ValueError("position_min_rad must not exceed position_max_rad")
        for name in ("velocity_max_rad_s", "acceleration_max_rad_s2", "jerk_max_rad_s3"):
            if np.any(getattr(self, name) <= 0.0):
                raise ValueError(f"{name} must be positive")

    @property
    def n_joints(self) -> int:
        return int(self.position_min_rad.shape[0])


@dataclass(frozen=True)
class GripperSpec:
    """Gripper opening range and speed. ``min_m``/``max_m`` in [m], ``velocity_max_m_s`` in [m/s].

    ``normalised_m``: the openings [m] that 0 (closed) and 1 (open) stand for where a gripper
    is a normalised number (recordings, a policy's state and actions); default ``(min_m,
    max_m)``. A dataset convention need not be the hardware's range: ALOHA's (gym-aloha, ACT)
    maps 0..1 onto a span a little wider than the fingers travel.
    """

    min_m: float
    max_m: float
    velocity_max_m_s: float
    normalised_m: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not self.min_m <= self.max_m:
            raise ValueError("gripper min_m must not exceed max_m")
        if self.normalised_m is not None and not self.normalised_m[0] < self.normalised_m[1]:
            raise ValueError(f"gripper normalised_m must be (closed, open) with closed < open, got {self.normalised_m}")

    def clamp(self, opening_m: float) -> float:
        return float(min(max(opening_m, self.min_m), self.max_m))

    @property
    def normalised_range_m(self) -> tuple[float, float]:
        """The (closed, open) openings [m] of normalised 0 and 1."""
        return self.normalised_m if self.normalised_m is not None else (self.min_m, self.max_m)


@dataclass(frozen=True)
class ArmSpec:
    """What the rest of the system needs to know about one arm.

    Attributes:
        name: arm name within its robot (``"left"``).
        joint_names: names of the arm joints in the robot description, in command order.
        limits: the hardware envelope used by IK, smoothing and safety.
        gripper: gripper range, or ``None`` for an arm without one.
        tcp_site: name of the tool-centre-point site in the robot description.
    """

    name: str
    joint_names: tuple[str, ...]
    limits: JointLimits
    gripper: GripperSpec | None
    tcp_site: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        if len(self.joint_names) != self.limits.n_joints:
            raise ValueError(
                f"arm {self.name!r}: {len(self.joint_names)} joint names but "
                f"{self.limits.n_joints} joint limits"
            )

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)


@dataclass(frozen=True)
class JointState:
    """Measured state of one arm.

    Attributes:
        stamp_s: when the state was measured [s] (monotonic clock of the reader).
        position_rad: (n,) joint positions.
        velocity_rad_s: (n,) joint velocities.
        effort_nm: (n,) joint torques [N·m]; zeros where the device reports none.
        gripper_position_m: gripper opening [m] (0 when there is no gripper).
        enabled: whether the arm reports its motors enabled.
        updates: complete feedback updates the driver has received since it connected; -1
            when it does not count them. The safety monitor's feedback-loss check counts with
            it: a loop tick sees only the newest state, not how many arrived since the last.
    """

    stamp_s: float
    position_rad: np.ndarray
    velocity_rad_s: np.ndarray
    effort_nm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gripper_position_m: float = 0.0
    enabled: bool = False
    updates: int = -1

    def __post_init__(self) -> None:
        n = np.asarray(self.position_rad).shape[0]
        object.__setattr__(self, "position_rad", _frozen_array(self.position_rad, (n,), "position_rad"))
        object.__setattr__(
            self, "velocity_rad_s", _frozen_array(self.velocity_rad_s, (n,), "velocity_rad_s")
        )
        effort = np.zeros(n) if np.asarray(self.effort_nm).size == 0 else self.effort_nm
        object.__setattr__(self, "effort_nm", _frozen_array(effort, (n,), "effort_nm"))
        object.__setattr__(self, "stamp_s", float(self.stamp_s))
        object.__setattr__(self, "gripper_position_m", float(self.gripper_position_m))


@dataclass(frozen=True)
class JointCommand:
    """A position command for one arm, with velocity feed-forward.

    Attributes:
        stamp_s: when the command was computed [s].
        position_rad: (n,) joint position targets.
        velocity_rad_s: (n,) joint velocity feed-forward (zeros if unused).
        gripper_position_m: gripper opening target [m], or ``None`` to leave the gripper alone.
    """

    stamp_s: float
    position_rad: np.ndarray
    velocity_rad_s: np.ndarray
    gripper_position_m: float | None = None

    def __post_init__(self) -> None:
        n = np.asarray(self.position_rad).shape[0]
        object.__setattr__(self, "position_rad", _frozen_array(self.position_rad, (n,), "position_rad"))
        object.__setattr__(
            self, "velocity_rad_s", _frozen_array(self.velocity_rad_s, (n,), "velocity_rad_s")
        )
        object.__setattr__(self, "stamp_s", float(self.stamp_s))
        if self.gripper_position_m is not None:
            object.__setattr__(self, "gripper_position_m", float(self.gripper_position_m))

    def is_finite(self) -> bool:
        """True when every number in the command is finite.

        A sum is NaN or infinite as soon as one term is (or, conservatively, if finite terms
        overflow past 1e308, which no joint command does); summing Python floats is several
        times cheaper than ``np.isfinite(...).all()`` on arrays this small.
        """
        total = sum(self.position_rad.tolist()) + sum(self.velocity_rad_s.tolist())
        if self.gripper_position_m is not None:
            total += self.gripper_position_m
        return math.isfinite(total)


class FaultSeverity(enum.Enum):
    """How bad a device-reported problem is; the safety monitor maps it onto a stop category.

    * ``WARNING``: worth reporting, motion may go on (a temperature approaching its limit);
    * ``PROTECTIVE``: the device refuses or cannot follow commands but is healthy (a target
      beyond its limits, an arm in a mode we did not set): controlled stop, power kept;
    * ``EMERGENCY``: the device or a joint is failing (over-temperature, over-current,
      collision, encoder or communication error, the arm's own e-stop): stop and disable.
    """

    WARNING = "warning"
    PROTECTIVE = "protective"
    EMERGENCY = "emergency"


@dataclass(frozen=True)
class DeviceFault:
    """One problem the device reports about itself.

    Attributes:
        code: a stable identifier (``"piper.motor3.over_temperature"``, ``"realman.0x1003"``,
            ``"viperx.shoulder.overheating"``), for matching and counting.
        detail: one line for people, with the measured value where the device gives one.
        severity: see :class:`FaultSeverity`.
        joint: joint index it concerns, or -1 for the whole arm.
    """

    code: str
    detail: str
    severity: FaultSeverity
    joint: int = -1
