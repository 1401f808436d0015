"""Geometric safety checks: capsule clearances between and within arms, the Jacobian's condition
number, and a TCP workspace box. Each one answers "how fast may this arm go on", as a scale in
[0, 1] with the number that decided it, and never stops an arm from moving *away* from trouble.

Collision model
    Every arm is a chain of capsules, one per segment between consecutive joint origins of its
    Pinocchio chain (:meth:`drivers.description.RobotDescription.pinocchio_arm`): root body origin
    -> joint 1 -> ... -> joint n -> TCP. Zero-length segments (coincident joint origins, PIPER J1/J2
    and J4/J5) are skipped. Each capsule rides on the joint at its start, so it is rigid there.
    Checked pairs: every pair between two arms (except two fixed base capsules); pairs of one arm
    at least two capsules apart that do not already touch (clearance < ``slow_distance_m``) at
    the reference configuration; every moving capsule against the table plane ``z = table_z_m``
    (PIPER and Realman stand on it; gym-aloha's table top is at z = 0), except those already
    within ``slow_distance_m`` of it at the reference configuration.

    Radii (one per robot, :data:`DEFAULT_RADIUS_M`) cover the MuJoCo geometry at the home pose
    (largest distance of a geom's vertices from the nearest segment):

    ======== ====== ==================================================================
    robot    radius what it covers / what sticks out
    ======== ====== ==================================================================
    piper    0.040  links 0.026-0.040; gripper box corners 0.045 (5 mm out)
    rm75b    0.050  links 0.030-0.045, gripper box 0.050; the fixed base disc 0.060
    vx300s   0.040  forearm, wrist, gripper body and fingers (p95 0.030-0.040); the
                    upper-arm motor housings (p95 0.072) and the gripper bar ends
                    (p95 0.074) stick out by ~3.5 cm
    ======== ====== ==================================================================

    Pairs dropped because they touch at home (PIPER/Realman home from the robot files): PIPER
    forearm - tool (link3 - link6, 11 mm: only the 91 mm wrist link between them); RM75-B forearm
    - tool (link4 - link7, 44 mm); ViperX base - upper arm, upper arm - lower forearm, upper
    forearm - wrist, lower forearm - gripper (-32 to 34 mm: short links) and the shoulder link
    (fixed height) - table. Folding the tool back onto the forearm is therefore not seen.

    Two paths compute the clearances: a numba kernel (``geometry_kernels.py``: its own forward
    kinematics and an analytic segment-segment distance; the default) and Pinocchio + coal
    (``coal.Capsule`` objects in a ``pinocchio.GeometryModel`` of both arms, ``pin.computeDistances``;
    the reference). The tests check they agree to 1e-9 m. On the 2-vCPU development VM, both
    arms (42 pairs PIPER/RM75-B, 80 ViperX): :meth:`ProximityMonitor.speed_scale` (four
    configurations) ~15 us median / ~45 us p99 with numba, ~95-145 / 185-270 us with coal (its
    ``computeDistances`` is 2-4 us; reading the results back into Python is the rest).

Scale laws (``d``: clearance [m]; ``kappa``: condition number)
    Proximity (MoveIt Servo's exponential, shifted so it reaches 0 at the stop distance)::

        s(d) = 1                                        d >= slow
        s(d) = (exp(-k (slow - d)) - eps) / (1 - eps)   stop < d < slow,  k = ln(1/eps) / (slow - stop), eps = 1e-3
        s(d) = 0, halt                                  d <= stop

    Singularity (MoveIt Servo's linear ramp)::

        s = 1 - (kappa - lower) / (hard - lower),  0 and halt at kappa >= hard

    Both use the value at the *requested* configuration and apply only to motion that makes
    things worse: a pair whose clearance the requested configuration reduces, a condition number
    that grows. Otherwise the scale is 1, so an arm can always back out of a near-collision or a
    singularity. Between arms, the motion of arm ``a`` counts against ``a`` only if moving ``a``
    alone brings the pair closer (then the worse of "``a`` moved" and "both moved" is used): an
    arm retreating from one that pushes in is not held with it.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Literal

import coal
import numpy as np
import pinocchio as pin
from pydantic import Field, model_validator

from drivers import ConfigModel, ModelError
from drivers.description import DESCRIPTIONS, PinocchioArm, RobotDescription

from .geometry_kernels import (
    PAIR_TABLE,
    closest_approach,
    condition_number,
    condition_numbers,
    evaluate_clearances,
    motion_clearances,
    segment_distance,
)

__all__ = [
    "AllowedContactError",
    "ArmChains",
    "DEFAULT_RADIUS_M",
    "DEFAULT_SINGULARITY_THRESHOLDS",
    "LinkCapsule",
    "PairKind",
    "CapsulePair",
    "CapsuleModel",
    "check_allowed_contacts",
    "ProximityConfig",
    "ProximityReport",
    "ProximityMonitor",
    "ScaleReason",
    "ScaleDecision",
    "SingularityMonitor",
    "WorkspaceBox",
    "build_arm_capsules",
    "proximity_scale",
    "segment_distance",
]

DEFAULT_RADIUS_M: dict[str, float] = {"piper": 0.040, "rm75b": 0.050, "vx300s": 0.040}
"""Capsule radius per description [m] (see the module docstring for what each covers)."""

_EPS_AT_STOP = 1e-3  # MoveIt Servo's collision scale at contact: -ln(0.001) / threshold
_DECREASE_TOL_M = 1e-9  # a clearance must drop by more than this to count as "approaching"


# ---------------------------------------------------------------------------------------------
# Decisions
class ScaleReason(enum.Enum):
    """Why a check scaled an arm (MoveIt Servo's status codes, plus the workspace)."""

    NONE = "none"
    DECELERATE_FOR_COLLISION = "decelerate_for_collision"
    HALT_FOR_COLLISION = "halt_for_collision"
    DECELERATE_FOR_SINGULARITY = "decelerate_for_singularity"
    HALT_FOR_SINGULARITY = "halt_for_singularity"
    HALT_FOR_WORKSPACE = "halt_for_workspace"


@dataclass(frozen=True)
class ScaleDecision:
    """One check's verdict on one arm's requested motion.

    Attributes:
        scale: speed factor in [0, 1] to apply to the motion from the current to the next command.
        halt: the motion must not be executed (``scale == 0``).
        reason: what decided.
        value: the deciding quantity: clearance at the requested configuration [m], condition
            number there [-], or distance outside the workspace there [m]. For ``NONE``: the
            arm's smallest current clearance, the next kappa, the next distance outside.
        limit: the threshold ``value`` was compared with: slow / stop distance, lower / hard
            threshold, 0 m for the workspace.
        detail: one line for people ("" when ``reason`` is ``NONE``).
    """

    scale: float
    halt: bool
    reason: ScaleReason
    value: float
    limit: float
    detail: str = ""


def proximity_scale(clearance_m: float, slow_distance_m: float, stop_distance_m: float) -> float:
    """The proximity scale law (module docstring): 1 at ``slow_distance_m``, 0 at ``stop_distance_m``."""
    if clearance_m >= slow_distance_m:
        return 1.0
    if clearance_m <= stop_distance_m:
        return 0.0
    k = math.log(1.0 / _EPS_AT_STOP) / (slow_distance_m - stop_distance_m)
    return (math.exp(-k * (slow_distance_m - clearance_m)) - _EPS_AT_STOP) / (1.0 - _EPS_AT_STOP)


# ---------------------------------------------------------------------------------------------
# Capsules
@dataclass(frozen=True)
class LinkCapsule:
    """A capsule rigidly attached to one joint of an arm's Pinocchio chain.

    Attributes:
        name: the body it stands for (``left/link2``; the arm's root body for the base column).
        arm: arm name.
        joint_id: Pinocchio joint of the arm's own model it rides on (0: the world).
        point_index: the segment runs from chain point ``point_index`` to the next (points: root
            origin, joint origins 1..n, TCP).
        start_m, end_m: (3,) segment ends in that joint's frame [m].
        radius_m: [m].
    """

    name: str
    arm: str
    joint_id: int
    point_index: int
    start_m: np.ndarray
    end_m: np.ndarray
    radius_m: float

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.end_m - self.start_m))


def build_arm_capsules(
    arm: str, pin_arm: PinocchioArm, root_body: str, radius_m: float, min_length_m: float = 1e-6
) -> tuple[LinkCapsule, ...]:
    """Capsules along one arm: root origin -> joint origins -> TCP, zero-length segments skipped."""
    model = pin_arm.model
    n = model.nq
    body_of_joint = {0: root_body}
    for frame in model.frames:
        if frame.type == pin.FrameType.BODY and frame.parentJoint not in body_of_joint:
            body_of_joint[frame.parentJoint] = frame.name
    capsules = []
    for s in range(n + 1):
        if s == 0:
            start, end = pin_arm.base_placement.translation, model.jointPlacements[1].translation
        elif s < n:
            start, end = np.zeros(3), model.jointPlacements[s + 1].translation
        else:
            start, end = np.zeros(3), model.frames[pin_arm.tcp_frame_id].placement.translation
        if np.linalg.norm(end - start) < min_length_m:
            continue
        a, b = np.array(start, dtype=float), np.array(end, dtype=float)
        a.flags.writeable = b.flags.writeable = False
        name = body_of_joint.get(s, model.names[s])
        capsules.append(LinkCapsule(name, arm, s, s, a, b, float(radius_m)))
    return tuple(capsules)


class PairKind(enum.Enum):
    INTER_ARM = "inter_arm"
    SELF = "self"
    TABLE = "table"


@dataclass(frozen=True)
class CapsulePair:
    """Two capsules (indices into :attr:`CapsuleModel.capsules`) or one and the table (``j == -1``)."""

    i: int
    j: int
    kind: PairKind


class ArmChains:
    """The arms' kinematics as arrays for the kernels (layout in ``geometry_kernels.py``)."""

    def __init__(self, arms: dict[str, PinocchioArm]) -> None:
        self.names = tuple(arms)
        self.n_joints = np.array([a.model.nq for a in arms.values()], dtype=np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.n_joints)[:-1]]).astype(np.int64)
        self.n_max = int(self.n_joints.max())
        for name, a in arms.items():
            m = a.model
            if any(m.parents[j] != j - 1 or m.joints[j].shortname() != "JointModelRZ" for j in range(1, m.njoints)):
                raise ModelError(f"arm {name!r}: the geometry kernels need a chain of z-revolute joints")
        self.placements = np.stack(
            [a.model.jointPlacements[j].homogeneous for a in arms.values() for j in range(1, a.model.njoints)]
        )
        self.tcp = np.stack([a.model.frames[a.tcp_frame_id].placement.homogeneous for a in arms.values()])
        self.base_xyz = np.stack([a.base_placement.translation for a in arms.values()])
        self.transforms = np.zeros((self.n_max + 1, 4, 4))


class AllowedContactError(ModelError):
    """An allowed contact that names no capsule of the robot, or pairs one with itself.

    ``index``: the pair's place in the list; ``name_index``: the bad name's place in the pair
    (``None`` when the pair as a whole is wrong); ``reason``: what is wrong, without the place.
    """

    def __init__(self, index: int, name_index: int | None, reason: str) -> None:
        where = f"allowed_contacts[{index}]" + ("" if name_index is None else f"[{name_index}]")
        super().__init__(f"{where}: {reason}")
        self.index, self.name_index, self.reason = index, name_index, reason


def check_allowed_contacts(
    capsule_names: tuple[str, ...], contacts: tuple[tuple[str, str], ...] | list[tuple[str, str]]
) -> set[frozenset[str]]:
    """The allowed contacts as unordered name pairs, each name one of ``capsule_names`` or
    ``"table"``.

    Raises:
        AllowedContactError: a name that is no capsule, or a capsule paired with itself.
    """
    known = {*capsule_names, "table"}
    out = set()
    for k, (a, b) in enumerate(contacts):
        for i, name in enumerate((a, b)):
            if name not in known:
                raise AllowedContactError(k, i, f"no capsule {name!r}; this robot's are {', '.join(capsule_names)} "
                                                "and 'table'")  # fmt: skip
        if a == b:
            raise AllowedContactError(k, None, f"{a!r} paired with itself")
        out.add(frozenset((a, b)))
    return out


class CapsuleModel:
    """Both arms' capsules, the checked pairs, and the two ways of computing their clearances.

    Args:
        description: the robot.
        radius_m: capsule radius [m] for every link.
        reference_q_by_arm: configuration (the home pose) at which self and table pairs that
            already touch are dropped; default: zeros clipped into the joint ranges.
        exclude_below_m: "already touch" means a clearance below this [m].
        table_z_m: height of the table plane [m]; ``None``: no table pairs.
        allowed_contacts: pairs of capsule names (:attr:`capsule_names`; ``"table"`` for the
            table) that are not checked at all: contact there is part of the work (ALOHA's
            hand-over brings the two grippers together, its grasps bring a gripper onto the
            table). MoveIt's allowed collision matrix / the SRDF's ``disable_collisions``.

    Raises:
        AllowedContactError: an allowed contact names a capsule this robot does not have.
    """

    def __init__(
        self,
        description: RobotDescription,
        radius_m: float,
        reference_q_by_arm: dict[str, np.ndarray] | None = None,
        exclude_below_m: float = 0.05,
        table_z_m: float | None = 0.0,
        allowed_contacts: tuple[tuple[str, str], ...] | list[tuple[str, str]] = (),
    ) -> None:
        self.description = description
        self.arm_names = tuple(description.arms)
        self.pin_arms = {a: description.pinocchio_arm(a) for a in self.arm_names}
        self.chains = ArmChains(self.pin_arms)
        self.table_z_m = table_z_m
        self.capsules: tuple[LinkCapsule, ...] = tuple(
            c
            for a in self.arm_names
            for c in build_arm_capsules(a, self.pin_arms[a], description.arms[a].root_body, radius_m)
        )
        arm_index = {a: k for k, a in enumerate(self.arm_names)}
        self._cap_arm = np.array([arm_index[c.arm] for c in self.capsules], dtype=np.int64)
        self._cap_start = np.array([c.point_index for c in self.capsules], dtype=np.int64)
        self._radius = np.array([c.radius_m for c in self.capsules])
        self.reference_q_by_arm = self._reference(reference_q_by_arm)
        allowed = check_allowed_contacts(self.capsule_names, allowed_contacts)
        pairs = self._candidate_pairs()
        candidates = [p for p in pairs if frozenset(self.pair_key(p)) not in allowed]
        #: the pairs :paramref:`allowed_contacts` took out of the check
        self.allowed_pairs = tuple(p for p in pairs if frozenset(self.pair_key(p)) in allowed)
        self._set_pairs(candidates)
        at_reference = self.clearances(self.reference_q_by_arm)
        keep = [p.kind is PairKind.INTER_ARM or d >= exclude_below_m for p, d in zip(candidates, at_reference)]
        self.excluded_pairs = tuple(p for p, k in zip(candidates, keep) if not k)
        self._set_pairs([p for p, k in zip(candidates, keep) if k])
        self._coal: tuple | None = None

    # -- set-up ---------------------------------------------------------------------------
    def _reference(self, q_by_arm: dict[str, np.ndarray] | None) -> dict[str, np.ndarray]:
        if q_by_arm is None:
            q_by_arm = {a: np.clip(np.zeros(p.model.nq), p.model.lowerPositionLimit, p.model.upperPositionLimit)
                        for a, p in self.pin_arms.items()}
        return {a: self._check_q(a, q_by_arm[a]) for a in self.arm_names}

    @property
    def capsule_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.capsules)

    def pair_key(self, p: CapsulePair) -> tuple[str, str]:
        return self.capsules[p.i].name, "table" if p.j == PAIR_TABLE else self.capsules[p.j].name

    def _candidate_pairs(self) -> list[CapsulePair]:
        pairs = []
        caps = self.capsules
        for i, ci in enumerate(caps):
            for j in range(i + 1, len(caps)):
                cj = caps[j]
                if ci.arm != cj.arm:
                    if ci.joint_id != 0 or cj.joint_id != 0:  # two fixed bases never move
                        pairs.append(CapsulePair(i, j, PairKind.INTER_ARM))
                elif j - i >= 2:  # neighbours share a joint origin: always touching
                    pairs.append(CapsulePair(i, j, PairKind.SELF))
            if self.table_z_m is not None and ci.joint_id != 0:
                pairs.append(CapsulePair(i, PAIR_TABLE, PairKind.TABLE))
        return pairs

    def _set_pairs(self, pairs: list[CapsulePair]) -> None:
        self.pairs: tuple[CapsulePair, ...] = tuple(pairs)
        self._pair_i = np.array([p.i for p in pairs], dtype=np.int64)
        self._pair_j = np.array([p.j for p in pairs], dtype=np.int64)
        #: (p,) arm index of each pair's first capsule, and of its second (-1: the table)
        self.pair_arm_a = self._cap_arm[self._pair_i]
        self.pair_arm_b = np.where(self._pair_j == PAIR_TABLE, -1, self._cap_arm[np.maximum(self._pair_j, 0)])
        #: (A, p) whether arm a is part of pair k
        self.pair_arms = np.stack([(self.pair_arm_a == a) | (self.pair_arm_b == a) for a in range(len(self.arm_names))])
        self._coal = None

    def _check_q(self, arm: str, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        n = self.pin_arms[arm].model.nq
        if q.shape != (n,):
            raise ValueError(f"arm {arm!r}: expected {n} joint positions, got shape {q.shape}")
        return q

    def pair_names(self, k: int) -> tuple[str, str]:
        return self.pair_key(self.pairs[k])

    # -- numba path -----------------------------------------------------------------------
    def stack(self, *q_sets: dict[str, np.ndarray]) -> np.ndarray:
        """(K, A, n_max) array of configurations, for :meth:`clearances_many`."""
        out = np.zeros((len(q_sets), len(self.arm_names), self.chains.n_max))
        for k, q_by_arm in enumerate(q_sets):
            self.pack(q_by_arm, out[k])
        return out

    def pack(self, q_by_arm: dict[str, np.ndarray], out: np.ndarray) -> None:
        """Write each arm's configuration into its row of ``out`` (A, n_max) [rad]."""
        for a, name in enumerate(self.arm_names):
            q = self._check_q(name, q_by_arm[name])
            out[a, : q.shape[0]] = q

    def motion_clearances(self, q_now: np.ndarray, q_next: np.ndarray, tol_m: float, q_sets: np.ndarray,
                          points: np.ndarray, clearances: np.ndarray, tcp_xyz: np.ndarray, value: np.ndarray,
                          pair: np.ndarray, current: np.ndarray) -> bool:  # fmt: skip
        """:func:`safety.geometry_kernels.motion_clearances` on this model (``q_now``, ``q_next``
        (A, n_max) from :meth:`pack`; the rest its scratch and outputs)."""
        ch = self.chains
        return motion_clearances(
            ch.placements, ch.offsets, ch.n_joints, ch.tcp, ch.base_xyz, q_now, q_next, self._cap_arm, self._cap_start,
            self._radius, self._pair_i, self._pair_j, self.pair_arm_a, self.pair_arm_b,
            0.0 if self.table_z_m is None else self.table_z_m, tol_m, ch.transforms, points, q_sets, clearances,
            tcp_xyz, value, pair, current,
        )  # fmt: skip

    def clearances_many(self, q_sets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clearances (K, p) [m] and TCP positions (K, A, 3) [m] of K stacked configurations."""
        ch = self.chains
        k = q_sets.shape[0]
        out = np.empty((k, len(self.pairs)))
        tcp = np.empty((k, len(self.arm_names), 3))
        points = np.empty((len(self.arm_names), ch.n_max + 2, 3))
        evaluate_clearances(
            ch.placements, ch.offsets, ch.n_joints, ch.tcp, ch.base_xyz, q_sets, self._cap_arm,
            self._cap_start, self._radius, self._pair_i, self._pair_j,
            0.0 if self.table_z_m is None else self.table_z_m, ch.transforms, points, out, tcp,
        )
        return out, tcp

    def clearances(self, q_by_arm: dict[str, np.ndarray]) -> np.ndarray:
        """(p,) clearance of every pair [m] (numba path); negative = penetration depth."""
        return self.clearances_many(self.stack(q_by_arm))[0][0]

    # -- Pinocchio + coal path (reference) ----------------------------------------------------
    def coal_clearances(self, q_by_arm: dict[str, np.ndarray]) -> np.ndarray:
        """(p,) clearance of every pair [m] from ``pin.computeDistances`` on ``coal.Capsule`` objects."""
        if self._coal is None:
            self._coal = self._build_coal()
        model, data, geom_model, geom_data = self._coal
        q = np.concatenate([self._check_q(a, q_by_arm[a]) for a in self.arm_names])
        pin.computeDistances(model, data, geom_model, geom_data, q)
        return np.fromiter((r.min_distance for r in geom_data.distanceResults), float, len(self.pairs))

    def coal_model(self) -> tuple[pin.Model, pin.GeometryModel]:
        """The combined Pinocchio model of all arms and its capsule GeometryModel (pairs included)."""
        if self._coal is None:
            self._coal = self._build_coal()
        return self._coal[0], self._coal[2]

    def _build_coal(self) -> tuple[pin.Model, pin.Data, pin.GeometryModel, pin.GeometryData]:
        model = self.pin_arms[self.arm_names[0]].model
        for name in self.arm_names[1:]:
            model = pin.appendModel(model, self.pin_arms[name].model, 0, pin.SE3.Identity())
        geom = pin.GeometryModel()
        for c in self.capsules:
            joint = 0 if c.joint_id == 0 else model.getJointId(self.pin_arms[c.arm].model.names[c.joint_id])
            axis = c.end_m - c.start_m
            rotation = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), axis / np.linalg.norm(axis))
            placement = pin.SE3(rotation.matrix(), 0.5 * (c.start_m + c.end_m))
            geom.addGeometryObject(pin.GeometryObject(c.name, joint, placement, coal.Capsule(c.radius_m, c.length_m)))
        if self.table_z_m is not None:
            table = coal.Halfspace(np.array([0.0, 0.0, 1.0]), float(self.table_z_m))
            table_id = geom.addGeometryObject(pin.GeometryObject("table", 0, pin.SE3.Identity(), table))
        for p in self.pairs:
            geom.addCollisionPair(pin.CollisionPair(p.i, table_id if p.j == PAIR_TABLE else p.j))
        return model, model.createData(), geom, pin.GeometryData(geom)


# ---------------------------------------------------------------------------------------------
# Proximity
class ProximityConfig(ConfigModel):
    """Capsule clearance thresholds.

    Attributes:
        slow_distance_m: below this clearance an approaching motion is slowed [m]; self and
            table pairs closer than this at the reference (home) pose are not checked.
        stop_distance_m: at or below this clearance an approaching motion is halted [m].
        radius_m: capsule radius per description name (``piper``, ``rm75b``, ``vx300s``) [m],
            overriding :data:`DEFAULT_RADIUS_M`.
        table_z_m: height of the table plane in the world [m]; ``None``: no table check.
        allowed_contacts: capsule pairs that are not checked (see :class:`CapsuleModel`).
    """

    slow_distance_m: float = Field(0.05, gt=0, allow_inf_nan=False)
    stop_distance_m: float = Field(0.01, ge=0, allow_inf_nan=False)
    radius_m: dict[str, float] | None = None
    table_z_m: float | None = Field(0.0, allow_inf_nan=False)
    allowed_contacts: tuple[tuple[str, str], ...] = ()

    @model_validator(mode="after")
    def _check(self) -> ProximityConfig:
        if self.stop_distance_m >= self.slow_distance_m:
            raise ValueError(
                f"expected stop_distance_m < slow_distance_m, got {self.stop_distance_m} >= {self.slow_distance_m}"
            )
        for name, r in (self.radius_m or {}).items():
            if name not in DESCRIPTIONS:
                raise ValueError(f"radius_m: unknown description {name!r}; known: {', '.join(sorted(DESCRIPTIONS))}")
            if not (math.isfinite(r) and r > 0):
                raise ValueError(f"radius_m[{name!r}] = {r}: expected a finite value > 0 [m]")
        return self


@dataclass(frozen=True)
class ProximityReport:
    """Clearances at one configuration of all arms.

    Attributes:
        min_clearance_m: smallest clearance of any checked pair [m] (negative: penetration).
        closest_pair: the names of that pair's capsules (``"table"`` for the table).
        closest_kind: between arms, within one arm, or against the table.
        inter_arm_clearance_m: smallest clearance between two arms [m] (``inf`` for one arm).
        clearance_by_arm_m: per arm, the smallest clearance of a pair it is part of [m].
        tcp_position_m: per arm, (3,) TCP position in the world [m].
        pair_clearance_m: (p,) clearance of every pair of :attr:`CapsuleModel.pairs` [m], read-only.
    """

    min_clearance_m: float
    closest_pair: tuple[str, str]
    closest_kind: PairKind
    inter_arm_clearance_m: float
    clearance_by_arm_m: dict[str, float]
    tcp_position_m: dict[str, np.ndarray]
    pair_clearance_m: np.ndarray


class ProximityMonitor:
    """Capsule clearances between and within the arms of one robot, and the speed scale they allow.

    Args:
        description: the robot.
        config: thresholds, radii, table.
        radius_m: one radius for every capsule [m], overriding the config and the defaults.
        home_rad: the reference configuration at which touching self/table pairs are dropped:
            one (n,) array for every arm or one per arm [rad]; default zeros clipped into range.
        backend: ``"numba"`` (default) or ``"coal"`` (Pinocchio + coal, the reference; slower).

    Raises:
        ModelError: no radius is known for this description.
    """

    def __init__(
        self,
        description: RobotDescription,
        config: ProximityConfig | None = None,
        radius_m: float | None = None,
        *,
        home_rad: np.ndarray | dict[str, np.ndarray] | None = None,
        backend: Literal["numba", "coal"] = "numba",
    ) -> None:
        self.config = config or ProximityConfig()
        radius = radius_m
        if radius is None:
            radius = {**DEFAULT_RADIUS_M, **(self.config.radius_m or {})}.get(description.name)
        if radius is None or not radius > 0:
            raise ModelError(
                f"no capsule radius for description {description.name!r}; pass radius_m or set "
                f"radius_m[{description.name!r}] in the config (defaults exist for {sorted(DEFAULT_RADIUS_M)})"
            )
        if backend not in ("numba", "coal"):
            raise ValueError(f"backend {backend!r}: expected 'numba' or 'coal'")
        if home_rad is not None and not isinstance(home_rad, dict):
            home_rad = {a: np.asarray(home_rad, dtype=float) for a in description.arms}
        self.radius_m = float(radius)
        self.backend = backend
        self.model = CapsuleModel(
            description, self.radius_m, home_rad, self.config.slow_distance_m, self.config.table_z_m,
            self.config.allowed_contacts,
        )
        m = self.model
        self.arm_names = m.arm_names
        self._n_arms = len(self.arm_names)
        self._arm_pairs = [np.flatnonzero(m.pair_arms[a]) for a in range(self._n_arms)]
        self._inter = np.flatnonzero([p.kind is PairKind.INTER_ARM for p in m.pairs])
        self._value = np.empty(self._n_arms)
        self._pair = np.empty(self._n_arms, dtype=np.int64)
        self._current = np.empty(self._n_arms)
        n_sets = self._n_arms + 2 if self._n_arms > 1 else 2
        n_max = m.chains.n_max
        self._q_now = np.zeros((self._n_arms, n_max))
        self._q_next = np.zeros((self._n_arms, n_max))
        self._q_sets = np.zeros((n_sets, self._n_arms, n_max))
        self._rows = np.empty((n_sets, len(m.pairs)))
        self._tcp_rows = np.empty((n_sets, self._n_arms, 3))
        self._points = np.empty((self._n_arms, n_max + 2, 3))
        q0 = m.reference_q_by_arm
        self.speed_scale(q0, q0)  # loads the compiled kernels now, not in the first tick

    # -- clearances -------------------------------------------------------------------------
    def _clearances(self, q_sets: list[dict[str, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
        if self.backend == "numba":
            return self.model.clearances_many(self.model.stack(*q_sets))
        rows = np.stack([self.model.coal_clearances(q) for q in q_sets])
        _, tcp = self.model.clearances_many(self.model.stack(*q_sets))
        return rows, tcp

    def _approach_numba(self, q_now_by_arm: dict[str, np.ndarray], q_next_by_arm: dict[str, np.ndarray]) -> bool:
        """:func:`motion_clearances` on these configurations: fills the clearance rows and the
        per-arm approach; False when a clearance is not finite."""
        m = self.model
        m.pack(q_now_by_arm, self._q_now)
        m.pack(q_next_by_arm, self._q_next)
        return m.motion_clearances(self._q_now, self._q_next, _DECREASE_TOL_M, self._q_sets, self._points, self._rows,
                                   self._tcp_rows, self._value, self._pair, self._current)  # fmt: skip

    def distances(self, q_by_arm: dict[str, np.ndarray]) -> ProximityReport:
        """Clearances at ``q_by_arm`` (arm -> (n,) [rad])."""
        rows, tcp = self._clearances([q_by_arm])
        c = rows[0]
        c.flags.writeable = False
        k = int(np.argmin(c))
        return ProximityReport(
            min_clearance_m=float(c[k]),
            closest_pair=self.model.pair_names(k),
            closest_kind=self.model.pairs[k].kind,
            inter_arm_clearance_m=float(c[self._inter].min()) if self._inter.size else math.inf,
            clearance_by_arm_m={
                a: float(c[idx].min()) if idx.size else math.inf for a, idx in zip(self.arm_names, self._arm_pairs)
            },
            tcp_position_m={a: tcp[0, i].copy() for i, a in enumerate(self.arm_names)},
            pair_clearance_m=c,
        )

    def speed_scale(
        self, q_now_by_arm: dict[str, np.ndarray], q_next_by_arm: dict[str, np.ndarray]
    ) -> dict[str, ScaleDecision]:
        """Per arm, the scale its motion from ``q_now`` to ``q_next`` may run at ([rad] per arm).

        A pair counts against arm ``a`` only if moving ``a`` alone (or, between two arms, moving
        both) brings it closer; the smallest such next clearance ``d`` gives the scale
        (:func:`proximity_scale`), and ``d <= stop_distance_m`` halts. Moving away is never slowed.
        """
        cfg = self.config
        if self.backend == "numba":  # the sets, their clearances and the approach in one compiled call
            rows = self._rows
            finite = self._approach_numba(q_now_by_arm, q_next_by_arm)
        else:
            sets = [q_now_by_arm]
            for a in self.arm_names:
                sets.append({**q_now_by_arm, a: q_next_by_arm[a]})
            if self._n_arms > 1:
                sets.append(q_next_by_arm)
            rows, _ = self._clearances(sets)
            finite = bool(np.isfinite(rows).all())
            if finite:
                closest_approach(rows, self.model.pair_arm_a, self.model.pair_arm_b, self._n_arms, _DECREASE_TOL_M,
                                 self._value, self._pair, self._current)  # fmt: skip
        if not finite:
            return {a: ScaleDecision(0.0, True, ScaleReason.HALT_FOR_COLLISION, math.nan, cfg.stop_distance_m,
                                     f"{a}: non-finite joint positions, clearance unknown") for a in self.arm_names}
        out = {}
        for i, a in enumerate(self.arm_names):
            d = float(self._value[i])
            if self._pair[i] < 0 or d >= cfg.slow_distance_m:
                out[a] = ScaleDecision(1.0, False, ScaleReason.NONE, float(self._current[i]), cfg.slow_distance_m)
                continue
            scale = proximity_scale(d, cfg.slow_distance_m, cfg.stop_distance_m)
            halt = d <= cfg.stop_distance_m
            k = int(self._pair[i])
            n1, n2 = self.model.pair_names(k)
            reason = ScaleReason.HALT_FOR_COLLISION if halt else ScaleReason.DECELERATE_FOR_COLLISION
            out[a] = ScaleDecision(
                scale, halt, reason, d, cfg.stop_distance_m if halt else cfg.slow_distance_m,
                f"{a}: {self.model.pairs[k].kind.value} clearance {n1} - {n2} would drop from "
                f"{rows[0, k] * 1e3:.1f} mm to {d * 1e3:.1f} mm (slow {cfg.slow_distance_m * 1e3:.0f} mm, "
                f"stop {cfg.stop_distance_m * 1e3:.0f} mm): scale {scale:.3f}",
            )
        return out


# ---------------------------------------------------------------------------------------------
# Singularity
DEFAULT_SINGULARITY_THRESHOLDS: dict[str, tuple[float, float]] = {
    "piper": (40.0, 100.0),
    "rm75b": (40.0, 100.0),
    "vx300s": (100.0, 250.0),
}
"""(lower, hard) condition-number thresholds per description (calibration in the class docstring)."""


class SingularityMonitor:
    """Condition number of each arm's TCP Jacobian, and the speed scale it allows.

    ``kappa`` is sigma_max / sigma_min of ``[J_v; L J_w]`` (6 x n, LOCAL_WORLD_ALIGNED at the
    TCP; for seven joints, over the six non-zero singular values). The raw Jacobian mixes m/rad
    and rad/rad, so its kappa depends on the unit of length (MoveIt Servo's 17 / 30 would halt
    the PIPER at home, raw kappa 28, and the ViperX, 109). Scaling the angular rows by a
    characteristic length ``L`` weighs a rotation like the speed of a point ``L`` away. The
    default ``L`` is half the chain length from the second joint to the TCP (0.381 m PIPER,
    0.368 m RM75-B, 0.388 m ViperX), close to the ``L`` that minimises kappa at home (0.41,
    0.37, 0.28), so kappa is near its best there and grows only where a direction is lost.

    Calibration (default ``L``; "square": the demo's 10 cm square in the world x-z plane from
    the home TCP at fixed orientation, exact and with 1 cm noise on the targets; "random":
    home + N(0, 0.1 rad) per joint, 1000 samples)::

                home  square max   random p50/p99  wrist: q -> kappa               elbow stretched: q -> kappa
        PIPER   19.8  19.8 / 23.8  19.9 / 56       J5 0.2 -> 41, 0.1 -> 84         J3 -2.46 -> 45, -2.66 -> 100
        RM75-B   8.8  14.9 / 18.4   8.8 / 12       J6 0.2 -> 51, 0.1 -> 103        J4 0.3 -> 43, 0.1 -> 126
        ViperX  59.6  crosses inf  63 / 277        wrist_angle -0.2 -> 88, -0.1 -> 173   elbow 0.37 -> 106, 0.27 -> 181

    (kappa -> inf at J5 = 0, J3 = -2.756, J6 = 0, J4 = 0, wrist_angle = 0, elbow = 0.172.)

    Defaults (:data:`DEFAULT_SINGULARITY_THRESHOLDS`): PIPER and RM75-B lower 40 / hard 100 (slow
    from ~0.2 rad, halt ~0.09 rad before the wrist singularity; the square stays below 24);
    ViperX 100 / 250 (slow from ~0.17 rad, halt ~0.07 rad before wrist_angle = 0). From
    gym-aloha's START_ARM_POSE (wrist_angle -0.3) the demo square crossed wrist_angle = 0 (a
    planar motion through the wrist singularity, kappa -> inf) and was halted; the robot file's
    home bends the wrist to -0.6 rad, and the square stays above |wrist_angle| 0.2.

    Args:
        arms: the robot (its arms' Pinocchio chains), or arm name -> Pinocchio arm.
        lower: kappa above which an approaching motion is slowed (default per description).
        hard: kappa at which it is halted.
        length_m: ``L`` [m], one for all arms; default per arm as above.

    Raises:
        ValueError: thresholds not ordered, or none given and none known for these arms.
        ModelError: an arm is not a chain of z-revolute joints.

    Not thread-safe (scratch buffers are shared between calls).
    """

    def __init__(
        self,
        arms: RobotDescription | dict[str, PinocchioArm],
        lower: float | None = None,
        hard: float | None = None,
        length_m: float | None = None,
    ) -> None:
        if isinstance(arms, RobotDescription):
            defaults = DEFAULT_SINGULARITY_THRESHOLDS.get(arms.name)
            arms = {a: arms.pinocchio_arm(a) for a in arms.arms}
        else:
            defaults = None
        if (lower is None or hard is None) and defaults is None:
            raise ValueError("no default singularity thresholds for these arms: pass lower and hard")
        self.lower = float(defaults[0] if lower is None else lower)
        self.hard = float(defaults[1] if hard is None else hard)
        if not 1.0 <= self.lower < self.hard:
            raise ValueError(f"expected 1 <= lower < hard, got lower {self.lower}, hard {self.hard}")
        self.arm_names = tuple(arms)
        self.chains = ArmChains(arms)
        self.length_m = {a: float(length_m) if length_m is not None else 0.5 * _reach_m(p) for a, p in arms.items()}
        n_max = self.chains.n_max
        self._q = np.zeros(n_max)
        self._q_next = np.zeros(n_max)
        self._jacobian = np.zeros((6, n_max))
        self._gram = np.zeros((6, 6))
        self._eig = np.zeros(6)
        self._index = {a: i for i, a in enumerate(self.arm_names)}
        for a, p in arms.items():  # load the kernels now, not in the first tick
            mid = 0.5 * (p.model.lowerPositionLimit + p.model.upperPositionLimit)
            self.measure(a, mid)
            self.speed_scale(a, mid, mid)

    def measure(self, arm: str, q: np.ndarray) -> float:
        """kappa at ``q`` (n,) [rad] (``inf`` at an exact singularity)."""
        i = self._index[arm]
        ch = self.chains
        n = int(ch.n_joints[i])
        self._q[:n] = q
        return float(condition_number(ch.placements, ch.offsets[i], n, ch.tcp[i], self._q[:n], self.length_m[arm],
                                      ch.transforms, self._jacobian[:, :n], self._gram, self._eig))

    def speed_scale(self, arm: str, q_now: np.ndarray, q_next: np.ndarray) -> ScaleDecision:
        """Scale for the motion ``q_now`` -> ``q_next`` [rad]: 1 unless kappa grows; then
        ``1 - (kappa_next - lower) / (hard - lower)``, and halt at ``kappa_next >= hard``."""
        i = self._index[arm]
        ch = self.chains
        n = int(ch.n_joints[i])
        self._q[:n] = q_now  # copies: the kernel gets one array type, whatever the caller's
        self._q_next[:n] = q_next
        k_now, k_next = condition_numbers(ch.placements, ch.offsets[i], n, ch.tcp[i], self._q[:n], self._q_next[:n],
                                          self.length_m[arm], ch.transforms, self._jacobian[:, :n], self._gram,
                                          self._eig)  # fmt: skip
        if math.isnan(k_next) or math.isnan(k_now):
            return ScaleDecision(0.0, True, ScaleReason.HALT_FOR_SINGULARITY, math.nan, self.hard,
                                 f"{arm}: non-finite joint positions, condition number unknown")
        if not k_next > k_now or k_next <= self.lower:
            return ScaleDecision(1.0, False, ScaleReason.NONE, k_next, self.lower)
        halt = k_next >= self.hard
        scale = 0.0 if halt else 1.0 - (k_next - self.lower) / (self.hard - self.lower)
        reason = ScaleReason.HALT_FOR_SINGULARITY if halt else ScaleReason.DECELERATE_FOR_SINGULARITY
        return ScaleDecision(
            scale, halt, reason, k_next, self.hard if halt else self.lower,
            f"{arm}: Jacobian condition number would rise from {k_now:.1f} to {k_next:.1f} "
            f"(lower {self.lower:.0f}, hard {self.hard:.0f}): scale {scale:.3f}",
        )

    def speed_scales(
        self, q_now_by_arm: dict[str, np.ndarray], q_next_by_arm: dict[str, np.ndarray]
    ) -> dict[str, ScaleDecision]:
        """:meth:`speed_scale` for every arm in ``q_next_by_arm``."""
        return {a: self.speed_scale(a, q_now_by_arm[a], q_next_by_arm[a]) for a in q_next_by_arm}


def _reach_m(arm: PinocchioArm) -> float:
    """Chain length from the second joint's origin to the TCP [m] (the first joint's if only one)."""
    model = arm.model
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.zeros(model.nq))
    first = 2 if model.nq >= 2 else 1
    points = [data.oMi[j].translation for j in range(first, model.njoints)] + [data.oMf[arm.tcp_frame_id].translation]
    return float(sum(np.linalg.norm(b - a) for a, b in zip(points[:-1], points[1:])))


# ---------------------------------------------------------------------------------------------
# Workspace
class WorkspaceBox:
    """An axis-aligned box the TCP must stay in, in the robot's world frame.

    Args:
        min_xyz_m, max_xyz_m: (3,) corners [m], ``min < max`` on every axis.

    Raises:
        ValueError: corners not finite or not ordered.
    """

    def __init__(self, min_xyz_m: np.ndarray | tuple[float, ...], max_xyz_m: np.ndarray | tuple[float, ...]) -> None:
        lo = np.array(min_xyz_m, dtype=float)
        hi = np.array(max_xyz_m, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError(f"workspace corners must be finite (3,) vectors, got {lo.tolist()}, {hi.tolist()}")
        if not (lo < hi).all():
            raise ValueError(f"expected min < max on every axis, got min {lo.tolist()} max {hi.tolist()}")
        lo.flags.writeable = hi.flags.writeable = False
        self.min_xyz_m = lo
        self.max_xyz_m = hi
        self._bounds = tuple(zip(lo.tolist(), hi.tolist()))

    def outside_m(self, p: np.ndarray) -> float:
        """Distance of ``p`` (3,) [m] from the box (0 inside)."""
        total = 0.0
        for (lo, hi), v in zip(self._bounds, (float(p[0]), float(p[1]), float(p[2]))):
            if not math.isfinite(v):
                return math.nan
            e = max(lo - v, v - hi, 0.0)
            total += e * e
        return math.sqrt(total)

    def inside_margin_m(self, p: np.ndarray) -> float:
        """Distance of ``p`` (3,) [m] from the nearest face, inside (0 on or outside the box)."""
        margin = math.inf
        for (lo, hi), v in zip(self._bounds, (float(p[0]), float(p[1]), float(p[2]))):
            margin = min(margin, v - lo, hi - v)
        return max(margin, 0.0) if math.isfinite(margin) else 0.0

    def contains(self, p: np.ndarray) -> bool:
        """``p`` (3,) [m] inside or on the box."""
        return self.outside_m(p) == 0.0

    @staticmethod
    def leaves(out_now_m: float, out_m: float) -> bool:
        """Whether a point ``out_m`` outside the box is out, and further out than the TCP now
        (``out_now_m``) [m]: what :meth:`decide` halts. Moving back towards the box is allowed."""
        return out_m > 0.0 and out_m > out_now_m + _DECREASE_TOL_M

    def decide(self, p_now: np.ndarray, p_next: np.ndarray, p_step: np.ndarray | None = None) -> ScaleDecision:
        """Halt when the next TCP ``p_next`` is outside and further out than ``p_now`` ([m]);
        moving within the box or back towards it is allowed.

        ``p_step`` is the TCP after this tick's step, before braking (``p_next`` is where the
        arm would come to rest), (3,); or (k, 3): that, then points along the path braking
        from there takes. Where any of them is outside and further out than ``p_now``, it is
        halted too. Each joint brakes on its own and stops at its own time, so the TCP's path
        to the rest point can rise before it falls. Judging the rest point alone let a hand
        held 9 cm beyond the PIPER's wall walk the commanded TCP out a few hundredths of a
        millimetre per tick, 4-10 mm in all (lock-step, hand at 15 cm/s); with the step, the
        braking still carried it 0.7-2.9 mm past (8-25 cm/s), and with the path 0.1-0.3 mm.
        """
        out_now = self.outside_m(p_now)
        out_next = self.outside_m(p_next)
        out_step = 0.0
        if p_step is not None:  # the step, or the step and then points along the braking path
            steps = np.atleast_2d(p_step)
            outs = [self.outside_m(row) for row in steps]
            worst = int(np.argmax(outs))  # a NaN is the first maximum: the non-finite halt below
            out_step, p_step = outs[worst], steps[worst]
        if not (math.isfinite(out_now) and math.isfinite(out_next) and math.isfinite(out_step)):
            return ScaleDecision(0.0, True, ScaleReason.HALT_FOR_WORKSPACE, math.nan, 0.0, "non-finite TCP position")
        for out, p, what in ((out_next, p_next, "would leave the workspace"), (out_step, p_step, "would step or brake out of the workspace")):
            if self.leaves(out_now, out):
                return ScaleDecision(
                    0.0, True, ScaleReason.HALT_FOR_WORKSPACE, out, 0.0,
                    f"TCP {what} by {out * 1e3:.2f} mm (now {out_now * 1e3:.2f} mm out) "
                    f"at {np.round(p, 4).tolist()}; box {self.min_xyz_m.tolist()} .. {self.max_xyz_m.tolist()}",
                )
        return ScaleDecision(1.0, False, ScaleReason.NONE, out_next, 0.0)
