"""Differential inverse kinematics per arm, on Pinocchio, with hard joint limits inside the solver.

Each call to :meth:`DifferentialIK.solve` takes one control tick's worth of Gauss-Newton steps
toward a 6-D TCP target. A step solves the damped least-squares problem

    min_x  |J x - e|^2_W + lambda |x - x_post|^2      subject to  lo <= x <= hi

where ``e`` stacks the position error [m] and the orientation error (rotation vector, [rad]),
``J`` is the TCP Jacobian in the world-aligned frame, ``W`` weights orientation against
position, and the box ``[lo, hi]`` is the intersection of the joint position limits (shrunk by
a margin) and the velocity limits over the tick (``|q - q_ref| <= v_max dt``). The box is
enforced by an active-set clamping loop (Baerlocher & Boulic; the SNS idea of Flacco et al.):
the most violating joint is fixed at its bound and the task is re-solved with the remaining
joints, so a saturated joint is compensated by the others rather than clipped after the fact.

Damping is adaptive: ``lambda`` grows as the manipulability ``sqrt(det(J J^T))`` drops below a
threshold (Nakamura & Hanafusa), which bounds joint speed near singularities. For arms with more
joints than task dimensions, ``x_post`` pulls toward a rest posture; because the damping is
centred on it, that pull acts only in the task's null space and costs no tracking accuracy.

Why not a QP library: in Python the cost of IK is dominated by assembling the QP, not solving it
(see ``references/anchors.md`` §1.1: mink 81 µs, pink 69 µs, Pinocchio DLS 14 µs per step); a
box-constrained least-squares problem of 6-7 variables needs no general solver. The arithmetic
around Pinocchio runs in one numba-compiled kernel (``ik_kernels.py``): as plain numpy it cost
~20 small calls of 1-3 µs each per step.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from pydantic import Field, field_validator, model_validator

from drivers import ConfigModel, JointLimits
from drivers.description import PinocchioArm

from .ik_kernels import (
    P_DEADBAND,
    P_LAM0,
    P_LAM_SINGULAR,
    P_MANIP_THRESHOLD,
    P_POSTURE_GAIN_DT,
    P_TOL_P,
    P_TOL_R,
    P_W_ROT,
    box_bounds,
    gauss_newton_iteration,
    pose_error,
)

__all__ = ["IKConfig", "IKStatus", "IKOutput", "DifferentialIK"]

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_POSTURE_DEADBAND_RAD = 1e-7
"""Per-tick posture steps below this are not worth a solve."""


class IKConfig(ConfigModel):
    """IK tuning for one robot (``ik:`` in the robot YAML)."""

    position_tolerance_m: float = Field(2e-5, gt=0)
    """Below this position error (and the orientation tolerance) a solve reports CONVERGED."""
    orientation_tolerance_rad: float = Field(5e-5, gt=0)
    orientation_weight: float = Field(1.0, gt=0)
    """Weight of 1 rad of orientation error against 1 m of position error."""
    max_iterations: int = Field(1, ge=1, le=50)
    """Gauss-Newton steps per tick; the first is usually enough while streaming."""
    damping: float = Field(1e-8, gt=0)
    """Baseline Levenberg-Marquardt damping (keeps the step defined at exact singularities)."""
    singular_damping: float = Field(2e-5, gt=0)
    """Damping added at zero manipulability; ramps in quadratically below the threshold."""
    near_singular_ratio: float = Field(0.03, gt=0, lt=1)
    """Manipulability threshold as a fraction of the arm's median over its joint box."""
    position_margin_rad: float = Field(0.02, ge=0)
    """The IK keeps this far inside the configured position limits."""
    position_min_rad: list[float | None] | None = None
    """The IK's own lower joint bounds where they must be tighter than the arm's (one entry per
    joint, ``null``: the arm's limit), e.g. to keep an elbow on one side of its stretched
    singularity. An IK that reached through the PIPER's (J3 = -2.756 rad) for a target out of
    range bent the elbow the other way, to J3's limit, and could not come back: the arm stayed
    at its workspace wall while the hand returned home."""
    position_max_rad: list[float | None] | None = None
    """Upper bounds, as ``position_min_rad``."""
    posture_gain_per_s: float = Field(2.0, ge=0)
    """Null-space pull toward ``posture_rad`` for redundant arms [1/s]."""
    posture_rad: list[float] | None = None
    """Rest posture of a redundant arm; defaults to the middle of the joint box."""
    exact_error: bool = False
    """Report the error after the step from a fresh FK (exact; ~5 us more per solve) instead of
    the linearised residual, which is off by second-order terms in the step: ~1 um while
    streaming at 8 cm/s, up to ~0.1 mm during velocity-limited jumps."""
    stall_ratio: float = Field(0.9, gt=0, lt=1)
    """A step that leaves more than this fraction of the error, unlimited, means unreachable."""

    @model_validator(mode="after")
    def _check(self) -> IKConfig:
        if self.posture_rad is not None and not all(np.isfinite(self.posture_rad)):
            raise ValueError("posture_rad must be finite")
        return self

    @field_validator("position_min_rad", "position_max_rad")
    @classmethod
    def _finite_or_null(cls, values: list[float | None] | None) -> list[float | None] | None:
        if values is not None and not all(v is None or math.isfinite(v) for v in values):
            raise ValueError(f"entries must be finite numbers or null, got {values}")
        return values


class IKStatus(enum.Enum):
    """Outcome of one solve, in order of precedence when several apply."""

    CONVERGED = "converged"
    """Within both tolerances."""
    UNREACHABLE = "unreachable"
    """Target beyond the arm's reach, or the step stalled without any joint limit active."""
    NEAR_SINGULAR = "near_singular"
    """Manipulability below the threshold: damping is raised and accuracy traded for speed."""
    LIMITED = "limited"
    """A joint position or velocity bound was active in the last step."""
    WORKING = "working"
    """Making progress; more ticks will close the remaining error."""


@dataclass
class IKOutput:
    """Result of a solve. Preallocate one per arm and pass it to every call (no allocation per tick).

    Attributes:
        q_rad: (n,) solution.
        status: see :class:`IKStatus`.
        position_error_m, orientation_error_rad: error remaining at ``q_rad`` [m], [rad]:
            exact when the solve took no step or ``exact_error`` is set, otherwise the
            first-order prediction (see :attr:`IKConfig.exact_error`).
        manipulability: sqrt(det(J W J^T)) at the last linearisation point.
        iterations: Gauss-Newton steps taken.
        limited_mask: (n,) True where a bound was active in the last step.
    """

    n: int
    q_rad: np.ndarray = field(init=False)
    status: IKStatus = IKStatus.WORKING
    position_error_m: float = float("inf")
    orientation_error_rad: float = float("inf")
    manipulability: float = 0.0
    iterations: int = 0
    limited_mask: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.q_rad = np.zeros(self.n)
        self.limited_mask = np.zeros(self.n, dtype=bool)


def _tighter(arm_rad: np.ndarray, own: list[float | None] | None, pick: np.ufunc, key: str) -> np.ndarray:
    """The arm's bounds, with the IK's own ``own`` entries where they are tighter."""
    out = np.array(arm_rad, dtype=float)
    if own is None:
        return out
    if len(own) != len(out):
        raise ValueError(f"{key} has {len(own)} entries, the arm {len(out)} joints")
    for j, v in enumerate(own):
        if v is not None:
            out[j] = pick(out[j], float(v))
    return out


class DifferentialIK:
    """IK for one arm.

    Args:
        arm: Pinocchio chain of the arm (from :meth:`RobotDescription.pinocchio_arm`).
        limits: the arm's hardware envelope; position and velocity limits are enforced.
        config: tuning.

    Raises:
        ValueError: limits or posture of the wrong size, or a margin that empties a joint's range.
    """

    def __init__(self, arm: PinocchioArm, limits: JointLimits, config: IKConfig | None = None) -> None:
        self.config = config or IKConfig()
        self._model = arm.model
        self._data = arm.model.createData()
        self._fid = arm.tcp_frame_id
        self.n = arm.model.nq
        if limits.n_joints != self.n:
            raise ValueError(f"limits have {limits.n_joints} joints, the arm model {self.n}")
        margin = self.config.position_margin_rad
        self._q_min = _tighter(limits.position_min_rad, self.config.position_min_rad, np.maximum, "ik.position_min_rad") + margin
        self._q_max = _tighter(limits.position_max_rad, self.config.position_max_rad, np.minimum, "ik.position_max_rad") - margin
        if np.any(self._q_min > self._q_max):
            bad = [int(j) for j in np.flatnonzero(self._q_min > self._q_max)]
            raise ValueError(f"position_margin_rad={margin} and ik.position_min_rad/max_rad leave an empty range "
                             f"for joint(s) {bad}")  # fmt: skip
        self._v_max = limits.velocity_max_rad_s.copy()
        cfg = self.config
        if cfg.posture_rad is not None:
            if len(cfg.posture_rad) != self.n:
                raise ValueError(f"posture_rad has {len(cfg.posture_rad)} values, the arm {self.n} joints")
            self._posture = np.clip(np.asarray(cfg.posture_rad, dtype=float), self._q_min, self._q_max)
        else:
            self._posture = 0.5 * (self._q_min + self._q_max)
        self._redundant = self.n > 6 and cfg.posture_gain_per_s > 0.0
        self._w_rot = cfg.orientation_weight
        self._e = np.empty(6)
        self._q = np.zeros(self.n)
        self._work = np.zeros((4, self.n))  # step, posture step, box lo, box hi
        self._limits = np.vstack([self._q_min, self._q_max, self._v_max])
        self._max_iterations = cfg.max_iterations
        self._exact_error = cfg.exact_error
        self._params_dt = -1.0
        self._params = np.zeros(8)
        self._reach_m, self._shoulder_joint = self._measure_reach()
        self._shoulder_xyz = tuple(self.shoulder_position().tolist())
        self.manipulability_threshold = cfg.near_singular_ratio * self._median_manipulability()
        self._warm_up()

    def _warm_up(self) -> None:
        """One throw-away solve, so numba loads its compiled kernels here, not in the first tick."""
        T = self.forward(self._posture)
        # Both memory layouts a caller may pass (Pinocchio's rotations are column-major).
        for rotation in (T.rotation, np.ascontiguousarray(T.rotation)):
            self.solve(T.translation + 1e-3, rotation, self._posture, 0.01, IKOutput(self.n))

    # -- set-up -------------------------------------------------------------------------------
    def _measure_reach(self) -> tuple[float, int]:
        """Upper bound of the distance from the second joint's origin to the TCP [m].

        The first joint of these arms turns about the vertical through the second joint, so the
        second joint's origin is the centre of the reachable sphere.
        """
        shoulder = 2 if self.n >= 2 else 1
        pin.framesForwardKinematics(self._model, self._data, np.zeros(self.n))
        points = [self._data.oMi[j].translation.copy() for j in range(shoulder, self.n + 1)]
        points.append(self._data.oMf[self._fid].translation.copy())
        reach = sum(float(np.linalg.norm(b - a)) for a, b in zip(points[:-1], points[1:]))
        return reach, shoulder

    def _median_manipulability(self) -> float:
        rng = np.random.default_rng(0)
        values = []
        for _ in range(400):
            q = rng.uniform(self._q_min, self._q_max)
            J = self._jacobian(q)
            values.append(self._manipulability(J @ J.T))
        return float(np.median(values))

    def _jacobian(self, q: np.ndarray) -> np.ndarray:
        J = pin.computeFrameJacobian(self._model, self._data, q, self._fid, _LWA)
        if self._w_rot != 1.0:
            J[3:] *= self._w_rot
        return J

    @staticmethod
    def _manipulability(A: np.ndarray) -> float:
        eig = np.linalg.eigvalsh(A)
        return float(np.sqrt(np.prod(np.clip(eig, 0.0, None))))

    # -- queries -----------------------------------------------------------------------------
    def forward(self, q_rad: np.ndarray) -> pin.SE3:
        """TCP placement in the world at ``q_rad`` (a copy)."""
        pin.framesForwardKinematics(self._model, self._data, np.asarray(q_rad, dtype=float))
        return pin.SE3(self._data.oMf[self._fid])

    @property
    def reach_m(self) -> float:
        return self._reach_m

    def shoulder_position(self) -> np.ndarray:
        """World position of the reach sphere's centre (constant: the first joint moves nothing above it)."""
        pin.forwardKinematics(self._model, self._data, np.zeros(self.n))
        return self._data.oMi[self._shoulder_joint].translation.copy()

    # -- the solve ---------------------------------------------------------------------------
    def solve(
        self,
        target_position_m: np.ndarray,
        target_rotation: np.ndarray,
        q_seed_rad: np.ndarray,
        dt_s: float,
        out: IKOutput,
        q_reference_rad: np.ndarray | None = None,
    ) -> IKStatus:
        """Take up to ``max_iterations`` limited Gauss-Newton steps toward the target.

        Args:
            target_position_m: (3,) TCP position target in the world frame [m].
            target_rotation: (3, 3) TCP orientation target (rotation matrix, world frame).
            q_seed_rad: (n,) linearisation start: the measured state when tracking engages,
                the previous solution afterwards.
            dt_s: control period [s]; with the velocity limits it bounds the step.
            out: preallocated result, overwritten.
            q_reference_rad: (n,) centre of the velocity box (the previous command);
                defaults to ``q_seed_rad``.

        Returns:
            ``out.status``.
        """
        model, data, fid = self._model, self._data, self._fid
        q = self._q
        q[:] = q_seed_rad
        limited = out.limited_mask
        limited[:] = False
        work, e = self._work, self._e
        box_bounds(q if q_reference_rad is None else q_reference_rad, self._limits, dt_s, work)
        params = self._params if dt_s == self._params_dt else self._make_params(dt_s)
        posture = self._posture
        manip = out.manipulability
        err_before = math.inf
        iterations = 0
        pos_err = rot_err = math.inf
        stepped = True
        for _ in range(self._max_iterations):
            J = pin.computeFrameJacobian(model, data, q, fid, _LWA)
            M = pin.updateFramePlacement(model, data, fid)
            pos0, rot0, pos_err, rot_err, m, stepped = gauss_newton_iteration(
                J, target_position_m, target_rotation, M.translation, M.rotation, q, posture, params, work, e, limited
            )
            if iterations == 0:
                err_before = pos0 + rot0
            if not stepped:
                break
            manip = m
            iterations += 1
        if stepped and self._exact_error:
            # Exact error at the solution instead of the first-order prediction (one more FK).
            pin.forwardKinematics(model, data, q)
            M = pin.updateFramePlacement(model, data, fid)
            pos_err, rot_err = pose_error(target_position_m, target_rotation, M.translation, M.rotation, e)
        out.q_rad[:] = q
        out.position_error_m = pos_err
        out.orientation_error_rad = rot_err
        out.manipulability = manip
        out.iterations = iterations
        out.status = self._status(target_position_m, pos_err, rot_err, err_before, manip, iterations, limited)
        return out.status

    def _make_params(self, dt_s: float) -> np.ndarray:
        """Kernel parameters for control period ``dt_s`` (cached: the period rarely changes)."""
        cfg = self.config
        params = np.zeros(8)
        params[P_POSTURE_GAIN_DT] = cfg.posture_gain_per_s * dt_s if self._redundant else 0.0
        params[P_W_ROT] = self._w_rot
        params[P_TOL_P] = cfg.position_tolerance_m
        params[P_TOL_R] = cfg.orientation_tolerance_rad
        params[P_LAM0] = cfg.damping
        params[P_LAM_SINGULAR] = cfg.singular_damping
        params[P_MANIP_THRESHOLD] = self.manipulability_threshold
        params[P_DEADBAND] = _POSTURE_DEADBAND_RAD
        self._params, self._params_dt = params, dt_s
        return params

    def _status(
        self,
        target_position_m: np.ndarray,
        pos_err: float,
        rot_err: float,
        err_before: float,
        manip: float,
        iterations: int,
        limited: np.ndarray,
    ) -> IKStatus:
        cfg = self.config
        if pos_err <= cfg.position_tolerance_m and rot_err <= cfg.orientation_tolerance_rad:
            return IKStatus.CONVERGED
        tx, ty, tz = target_position_m.tolist()
        sx, sy, sz = self._shoulder_xyz
        if math.sqrt((tx - sx) ** 2 + (ty - sy) ** 2 + (tz - sz) ** 2) > self._reach_m:
            return IKStatus.UNREACHABLE
        if iterations and manip < self.manipulability_threshold:
            return IKStatus.NEAR_SINGULAR
        if limited.any():  # only reached when not converged: rare in steady tracking
            return IKStatus.LIMITED
        if iterations and pos_err + rot_err > cfg.stall_ratio * err_before:
            return IKStatus.UNREACHABLE
        return IKStatus.WORKING
