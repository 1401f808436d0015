"""The monitor's speed-scale checks, built for one robot: singularity, proximity, workspace.

Each adapts one check of :mod:`safety.geometry` to :class:`safety.monitor.ScaleProvider`:
given every arm's current and requested command it returns, per arm, the speed factor and the
numbers behind it. :func:`build_scale_providers` makes the set a robot's config asks for.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from drivers.description import PinocchioArm, RobotDescription

from .config import SafetyConfig
from .events import SafetyEventKind
from .geometry import (
    ArmChains,
    ProximityConfig,
    ProximityMonitor,
    ScaleDecision,
    ScaleReason,
    SingularityMonitor,
    WorkspaceBox,
)
from .geometry_kernels import workspace_path_points, workspace_points

__all__ = ["ProximityScale", "SingularityScale", "WorkspaceScale", "build_scale_providers"]

Scales = dict[str, tuple[float, SafetyEventKind, float, float, str]]


def _out(decisions: Mapping[str, ScaleDecision], kind: SafetyEventKind) -> Scales:
    return {arm: (d.scale, kind, d.value, d.limit, d.detail) for arm, d in decisions.items()}


class SingularityScale:
    """Slows an arm approaching a singular configuration, halts it at the hard threshold.

    Near a singularity the IK asks for ever larger joint speeds for a small TCP motion, which
    is what the band guards against (MoveIt Servo's singularity check). A joint-space
    trajectory (an assisted policy's targets) has no Jacobian to invert: its joints can move
    through the singular configuration within their limits, as a joint trajectory controller
    moves them. ``cartesian_only`` (``safety.singularity_joint_space: false``) leaves such arms
    alone.
    """

    def __init__(self, monitor: SingularityMonitor, cartesian_only: bool = False) -> None:
        self.monitor = monitor
        self.cartesian_only = cartesian_only

    def scales(self, q_now: Mapping[str, np.ndarray], q_next: Mapping[str, np.ndarray]) -> Scales:
        # speed_scale copies each configuration into its own scratch: read-only arrays are fine.
        return _out({arm: self.monitor.speed_scale(arm, q_now[arm], q) for arm, q in q_next.items()},
                    SafetyEventKind.SINGULARITY)  # fmt: skip


class ProximityScale:
    """Slows motion that closes a gap between the arms (or within one, or to the table)."""

    def __init__(self, monitor: ProximityMonitor) -> None:
        self.monitor = monitor

    def scales(self, q_now: Mapping[str, np.ndarray], q_next: Mapping[str, np.ndarray]) -> Scales:
        # Arms that hold (no request) stay where they are. (CapsuleModel.pack, and stack on the
        # coal backend, copy every configuration into float64 arrays: read-only arrays are fine.)
        nxt = {arm: q_next.get(arm, q) for arm, q in q_now.items()}
        decisions = self.monitor.speed_scale(q_now, nxt)
        return _out({arm: d for arm, d in decisions.items() if arm in q_next}, SafetyEventKind.PROXIMITY)


class WorkspaceScale:
    """Halts a TCP about to leave (or go further out of) its arm's box: its rest point, this
    tick's step, or (near a wall) a point on the way braking from the step takes.

    The TCP positions and their distances from the box come from one compiled call per arm
    (:func:`safety.geometry_kernels.workspace_points`), and :meth:`WorkspaceBox.decide` runs only
    when one of them leaves: with Pinocchio's forward kinematics and the box's Python arithmetic
    per point, this check was ~8 us warm and ~130 us with cold caches (every tick of a busy host).
    """

    uses_step = True
    """:meth:`scales` also gets each arm's configuration after this tick's step (``q_step``)
    and the braking path from there (``braking_path``)."""

    def __init__(self, description: RobotDescription, boxes: Mapping[str, WorkspaceBox]) -> None:
        self.boxes = dict(boxes)
        arms = {arm: description.pinocchio_arm(arm) for arm in self.boxes}
        self._reach_m = {arm: _reach_bound_m(p) for arm, p in arms.items()}
        self._chains = ArmChains(arms)
        ch = self._chains
        self._index = {arm: i for i, arm in enumerate(ch.names)}
        self._tcp_xyz = np.zeros((3, 3))
        self._outside = np.zeros(3)
        self._path_xyz = np.zeros((_MAX_PATH_ROWS, 3))
        self._path_outside = np.zeros(_MAX_PATH_ROWS)
        for arm, i in self._index.items():  # load the kernels now, not in the first tick
            q = np.zeros(int(ch.n_joints[i]))
            self._points(arm, q, q, q)
            self._path(arm, np.zeros((1, q.shape[0])))

    def _points(self, arm: str, q_now: np.ndarray, q_next: np.ndarray, q_step: np.ndarray) -> tuple[float, float]:
        # The configurations go to the kernel as they are, as the monitor makes them: writable
        # float64 arrays, the type the constructor loaded. Another type (a read-only array, an
        # int array) works too, but compiles a specialisation of its own at its first call.
        ch, i, box = self._chains, self._index[arm], self.boxes[arm]
        return workspace_points(ch.placements, ch.offsets[i], ch.n_joints[i], ch.tcp[i], q_now, q_next, q_step,
                                box.min_xyz_m, box.max_xyz_m, ch.transforms, self._tcp_xyz, self._outside)  # fmt: skip

    def _path(self, arm: str, q_rows: np.ndarray) -> int:
        ch, i, box = self._chains, self._index[arm], self.boxes[arm]
        k = q_rows.shape[0]
        if k > self._path_outside.shape[0]:
            self._path_xyz, self._path_outside = np.zeros((k, 3)), np.zeros(k)
        workspace_path_points(ch.placements, ch.offsets[i], ch.n_joints[i], ch.tcp[i], q_rows, box.min_xyz_m,
                              box.max_xyz_m, ch.transforms, self._path_xyz, self._path_outside)  # fmt: skip
        return k

    def scales(self, q_now: Mapping[str, np.ndarray], q_next: Mapping[str, np.ndarray],
               q_step: Mapping[str, np.ndarray] | None = None,
               braking_path: Callable[[str], np.ndarray] | None = None) -> Scales:  # fmt: skip
        out = {}
        for arm, box in self.boxes.items():
            if arm not in q_next:
                continue
            step = q_next[arm] if q_step is None else q_step[arm]  # no step given: the rest point's test
            margin_m, travel_rad = self._points(arm, q_now[arm], q_next[arm], step)
            out_now, out_next, out_step = self._outside.tolist()
            if not _stays(out_now, (out_next, out_step)):
                xyz = self._tcp_xyz
                out[arm] = box.decide(xyz[0].copy(), xyz[1].copy(), None if q_step is None else xyz[2].copy())
                continue
            # Each joint stops at its own time, so the TCP's path to the rest point can bulge
            # past both ends (3 mm past a PIPER's wall). A joint turning by dq moves the TCP at
            # most reach * dq: only closer to a wall than the reach bound times the joints'
            # travel to rest (with half again as margin: a joint still accelerating against its
            # motion can turn back before it rests; and the lookahead's rest is the closed
            # form, the path the filter's own braking) is the path sampled.
            if braking_path is not None and margin_m <= self._reach_m[arm] * 1.5 * travel_rad + _PATH_MARGIN_M:
                path = braking_path(arm)
                if len(path):  # empty: the step leaves the arm at rest
                    k = self._path(arm, path)
                    if not _stays(out_now, self._path_outside[:k].tolist()):
                        xyz = self._tcp_xyz
                        out[arm] = box.decide(xyz[0].copy(), xyz[1].copy(), self._path_xyz[:k].copy())
                        continue
            out[arm] = ScaleDecision(1.0, False, ScaleReason.NONE, out_next, 0.0)  # what decide returns then
        return _out(out, SafetyEventKind.WORKSPACE)


def _stays(out_now_m: float, outs_m: Sequence[float]) -> bool:
    """Whether :meth:`WorkspaceBox.decide` lets these points pass: every distance outside the
    box is finite and none leaves (:meth:`WorkspaceBox.leaves`) [m]."""
    if not math.isfinite(out_now_m):
        return False
    for out_m in outs_m:
        if not math.isfinite(out_m) or WorkspaceBox.leaves(out_now_m, out_m):
            return False
    return True


_MAX_PATH_ROWS = 8
"""Rows of the braking-path buffers to start with (the monitor samples six; more grow them)."""

_PATH_MARGIN_M = 0.01
"""Added to the bound on how far the TCP can go before the braking path is sampled [m]."""


def _reach_bound_m(arm: PinocchioArm) -> float:
    """An upper bound on any joint axis's distance to the TCP [m]: the sum of the link lengths
    and the TCP's offset, so a joint turning by ``dq`` moves the TCP at most ``bound * dq``."""
    model = arm.model
    links = sum(float(np.linalg.norm(model.jointPlacements[j].translation)) for j in range(1, model.njoints))
    return links + float(np.linalg.norm(model.frames[arm.tcp_frame_id].placement.translation))


def build_scale_providers(
    description: RobotDescription, config: SafetyConfig, home_rad: np.ndarray | None = None
) -> tuple[SingularityScale | ProximityScale | WorkspaceScale, ...]:
    """The checks ``config`` asks for on this robot (thresholds default to the robot's own)."""
    providers: list[SingularityScale | ProximityScale | WorkspaceScale] = [
        SingularityScale(SingularityMonitor(description, config.singularity_lower, config.singularity_hard),
                         cartesian_only=not config.singularity_joint_space),
        ProximityScale(ProximityMonitor(
            description, ProximityConfig(slow_distance_m=config.slow_distance_m, stop_distance_m=config.stop_distance_m,
                                         table_z_m=config.table_z_m, allowed_contacts=config.allowed_contacts),
            config.capsule_radius_m, home_rad=home_rad)),
    ]  # fmt: skip
    if config.workspace:
        boxes = {arm: WorkspaceBox(w.min_xyz_m, w.max_xyz_m) for arm, w in config.workspace.items()}
        providers.append(WorkspaceScale(description, boxes))
    return tuple(providers)
