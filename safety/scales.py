"""The monitor's speed-scale checks, built for one robot: singularity, proximity, workspace.

Each adapts one check of :mod:`safety.geometry` to :class:`safety.monitor.ScaleProvider`:
given every arm's current and requested command it returns, per arm, the speed factor and the
numbers behind it. :func:`build_scale_providers` makes the set a robot's config asks for.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import pinocchio as pin

from drivers.description import PinocchioArm, RobotDescription

from .config import SafetyConfig
from .events import SafetyEventKind
from .geometry import ProximityConfig, ProximityMonitor, ScaleDecision, SingularityMonitor, WorkspaceBox

__all__ = ["ProximityScale", "SingularityScale", "WorkspaceScale", "build_scale_providers"]

Scales = dict[str, tuple[float, SafetyEventKind, float, float, str]]


def _writable(q_by_arm: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Fresh float64 copies: commands hold read-only arrays, which numba treats as another
    argument type and would compile anew inside a control tick."""
    return {arm: np.array(q, dtype=np.float64) for arm, q in q_by_arm.items()}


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
        q_now, q_next = _writable(q_now), _writable(q_next)
        return _out({arm: self.monitor.speed_scale(arm, q_now[arm], q) for arm, q in q_next.items()},
                    SafetyEventKind.SINGULARITY)  # fmt: skip


class ProximityScale:
    """Slows motion that closes a gap between the arms (or within one, or to the table)."""

    def __init__(self, monitor: ProximityMonitor) -> None:
        self.monitor = monitor

    def scales(self, q_now: Mapping[str, np.ndarray], q_next: Mapping[str, np.ndarray]) -> Scales:
        # Arms that hold (no request) stay where they are.
        q_now = _writable(q_now)
        nxt = _writable({arm: q_next.get(arm, q) for arm, q in q_now.items()})
        decisions = self.monitor.speed_scale(q_now, nxt)
        return _out({arm: d for arm, d in decisions.items() if arm in q_next}, SafetyEventKind.PROXIMITY)


class WorkspaceScale:
    """Halts a TCP about to leave (or go further out of) its arm's box: its rest point, this
    tick's step, or (near a wall) a point on the way braking from the step takes."""

    uses_step = True
    """:meth:`scales` also gets each arm's configuration after this tick's step (``q_step``)
    and the braking path from there (``braking_path``)."""

    def __init__(self, description: RobotDescription, boxes: Mapping[str, WorkspaceBox]) -> None:
        self.boxes = dict(boxes)
        self._arms = {arm: description.pinocchio_arm(arm) for arm in self.boxes}
        self._data = {arm: p.model.createData() for arm, p in self._arms.items()}
        self._reach_m = {arm: _reach_bound_m(p) for arm, p in self._arms.items()}

    def _tcp(self, arm: str, q: np.ndarray) -> np.ndarray:
        p, data = self._arms[arm], self._data[arm]
        pin.forwardKinematics(p.model, data, q)
        return pin.updateFramePlacement(p.model, data, p.tcp_frame_id).translation.copy()

    def scales(self, q_now: Mapping[str, np.ndarray], q_next: Mapping[str, np.ndarray],
               q_step: Mapping[str, np.ndarray] | None = None,
               braking_path: Callable[[str], np.ndarray] | None = None) -> Scales:  # fmt: skip
        out = {}
        for arm, box in self.boxes.items():
            if arm not in q_next:
                continue
            p_now, p_next = self._tcp(arm, q_now[arm]), self._tcp(arm, q_next[arm])
            decision = box.decide(p_now, p_next, None if q_step is None else self._tcp(arm, q_step[arm]))
            # Each joint stops at its own time, so the TCP's path to the rest point can bulge
            # past both ends (3 mm past a PIPER's wall). A joint turning by dq moves the TCP at
            # most reach * dq: only closer to a wall than the reach bound times the joints'
            # travel to rest (with a margin: the lookahead's rest is the closed form, the path
            # the filter's own braking) is the path sampled (up to six forward kinematics).
            if (not decision.halt and braking_path is not None
                    and box.inside_margin_m(p_now) <= self._reach_m[arm] * _travel_rad(q_now[arm], q_next[arm])
                    + _PATH_MARGIN_M):
                path = braking_path(arm)
                if len(path):  # empty: the step leaves the arm at rest
                    decision = box.decide(p_now, p_next, np.array([self._tcp(arm, q) for q in path]))
            out[arm] = decision
        return _out(out, SafetyEventKind.WORKSPACE)


_PATH_MARGIN_M = 0.01
"""Added to the bound on how far the TCP can go before the braking path is sampled [m]."""


def _travel_rad(q_now: np.ndarray, q_rest: np.ndarray) -> float:
    """The joints' travel to the rest point [rad], with half again as margin (a joint still
    accelerating against its motion can turn back before it rests)."""
    return 1.5 * float(np.abs(q_rest - q_now).sum())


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
