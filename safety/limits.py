"""The last-gate command filter: every emitted joint position stream obeys P/V/A/J limits.

The safety monitor passes each tick's requested joint positions through a
:class:`JointLimitFilter`; what it emits goes to the bus. The guarantee is on the emitted
samples themselves: with ``v_k = (q_k - q_{k-1}) / dt``, ``a_k = (v_k - v_{k-1}) / dt`` and
``j_k = (a_k - a_{k-1}) / dt`` (the backward finite differences a checker, or the drive's own
trajectory monitor, would compute), every ``q_k`` is inside the position bounds and every
``|v_k|, |a_k|, |j_k|`` inside the limits, for any request sequence, from the state given to
:meth:`JointLimitFilter.reset` onwards (provided that state is viable, see
:meth:`JointLimitFilter.viable`; a state at rest always is).

How: each joint picks its next jerk from the set that keeps the state *viable* (braking from
it, jerk-limited and in the same discrete time, reaches rest inside the position bounds
without passing the velocity limit). That set is never empty because braking is time-consistent
(see :mod:`safety.limits_kernels`). A request that is itself an admissible next sample is
emitted bit for bit (the normal case behind a Ruckig smoother); otherwise the joint moves
towards it as fast as the limits allow, treating the target as a position bound in the
direction of travel, so it does not overshoot.

Tolerance: the pass-through checks allow a relative ``1e-9`` (and ``0.5e-12`` rad on positions)
so that round-off in a valid upstream stream is not an intervention; the emitted stream obeys
the limits up to that tolerance (a checker should allow ``1e-9`` relative plus ``1e-12``
absolute). Where the filter chooses, it plans with A and J a hair below the limits, so that the
finite differences of its rounded output keep them: their third difference magnifies the
rounding of ``q`` by ``1/dt^3``; the margin is 4 ulp of ``2 max|bound| + 1`` rad over ``dt^3``
(PIPER at 5 ms: 2.8e-8 rad/s^3, 6e-10 of J), enough for positions up to that size.

What it does not do: synchronise joints (each is limited on its own, so a limited move leaves
the joint-space path), or rescue a non-viable reset state (see :meth:`JointLimitFilter.viable`).
Near a target it ends exactly on it once the remaining step is a pass-through; a target outside
the bounds is approached to ``1e-12 max(1, |bound|)`` rad inside the bound and held there.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from drivers import JointLimits

from . import limits_kernels as _k

__all__ = ["FilterReason", "FilterResult", "JointLimitFilter", "PASS_THROUGH_TOLERANCE"]

#: Relative tolerance of the pass-through checks (and of the guarantee on the emitted stream).
PASS_THROUGH_TOLERANCE = 1e-9
#: Absolute part of the position tolerance [rad] (below a checker's 1e-12 so round-off fits).
_POSITION_TOLERANCE_ABS_RAD = 0.5e-12


class FilterReason(enum.IntFlag):
    """Why a joint's request was changed (bits; several may be set)."""

    NONE = 0
    POSITION = _k.R_POSITION  # outside the bounds, or could not stop inside them from there
    VELOCITY = _k.R_VELOCITY  # faster than the (scaled) velocity limit allows, now or while ramping out
    ACCELERATION = _k.R_ACCELERATION
    JERK = _k.R_JERK
    NON_FINITE = _k.R_NON_FINITE  # the command held a NaN/Inf: every joint brakes to a hold
    SETTLING = _k.R_SETTLING  # approaching a held target: reaching it now would carry past it


@dataclass(frozen=True)
class FilterResult:
    """What the filter emitted this tick.

    Attributes:
        position_rad: (n,) emitted position ``q_k``.
        velocity_rad_s: (n,) ``v_k``, the finite difference of the emitted positions.
        acceleration_rad_s2: (n,) ``a_k``, the finite difference of ``v``.
        limited: the emitted position differs from the requested one (beyond 1e-12 rad) in
            some joint. False for :meth:`JointLimitFilter.stop_step`, which requests nothing.
        reasons: (n,) int ``FilterReason`` bits per joint.
    """

    position_rad: np.ndarray
    velocity_rad_s: np.ndarray
    acceleration_rad_s2: np.ndarray
    limited: bool
    reasons: np.ndarray

    def __post_init__(self) -> None:
        n = self.position_rad.shape
        for name in ("velocity_rad_s", "acceleration_rad_s2", "reasons"):
            if getattr(self, name).shape != n:
                raise ValueError(f"FilterResult.{name} must have shape {n}, got {getattr(self, name).shape}")

    def reason(self, joint: int) -> FilterReason:
        """The reasons of one joint as a flag."""
        return FilterReason(int(self.reasons[joint]))


def _per_joint(value: float | np.ndarray, n: int, name: str) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)).copy()
    if not np.all(np.isfinite(arr)) or np.any(arr < 0.0):
        raise ValueError(f"{name} must be finite and >= 0 per joint, got {arr.tolist()}")
    return arr


class JointLimitFilter:
    """Per-joint position/velocity/acceleration/jerk limiter of one arm's command stream.

    Args:
        limits: the arm's limits (``n`` joints).
        dt_s: control period [s]; the finite differences are taken over it.
        position_margin_rad: kept from both position limits [rad], scalar or (n,); the bounds
            are ``[position_min + margin, position_max - margin]``.

    Raises:
        ValueError: ``dt_s`` not positive and finite, a negative or non-finite margin, or a
            margin that leaves no room between the bounds (the message names the joint).
    """

    def __init__(self, limits: JointLimits, dt_s: float, *, position_margin_rad: float | np.ndarray = 0.0) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be positive and finite, got {dt_s}")
        n = limits.n_joints
        self.n = n
        self.limits = limits
        self.dt_s = float(dt_s)
        margin = _per_joint(position_margin_rad, n, "position_margin_rad")
        lo = limits.position_min_rad + margin
        hi = limits.position_max_rad - margin
        bad = np.flatnonzero(lo > hi)
        if bad.size:
            j = int(bad[0])
            raise ValueError(
                f"position_margin_rad {margin[j]} leaves no room on joint {j}: limits "
                f"[{limits.position_min_rad[j]}, {limits.position_max_rad[j]}] rad; use at most "
                f"{0.5 * (limits.position_max_rad[j] - limits.position_min_rad[j])}"
            )
        # Plan with A and J a hair below the limits: the plan is exact, the emitted positions are
        # rounded to ulp(q), and their third difference magnifies that by 1/dt^3 (see above).
        scale_rad = 2.0 * np.maximum(np.abs(lo), np.abs(hi)) + 1.0
        ulp_rad = np.spacing(scale_rad)
        j_max = limits.jerk_max_rad_s3
        j_plan = np.maximum(j_max - 4.0 * ulp_rad / self.dt_s**3, 0.5 * j_max)
        a_plan = np.maximum(limits.acceleration_max_rad_s2 - 2.0 * ulp_rad / self.dt_s**2,
                            0.5 * limits.acceleration_max_rad_s2)
        u = j_plan * self.dt_s
        params = np.empty((_k.N_PARAMS, n))
        params[_k.P_LO] = lo
        params[_k.P_HI] = hi
        params[_k.P_V] = limits.velocity_max_rad_s
        params[_k.P_A] = a_plan
        params[_k.P_A_CHECK] = limits.acceleration_max_rad_s2
        params[_k.P_J] = j_max
        params[_k.P_U] = u
        k_a = np.ceil(a_plan / u)
        params[_k.P_GA] = self.dt_s * (-a_plan * k_a + u * k_a * (k_a - 1.0) * 0.5)
        params[_k.P_TOL_LO] = PASS_THROUGH_TOLERANCE * np.abs(lo) + _POSITION_TOLERANCE_ABS_RAD
        params[_k.P_TOL_HI] = PASS_THROUGH_TOLERANCE * np.abs(hi) + _POSITION_TOLERANCE_ABS_RAD
        self._params = params
        self.position_min_rad = lo.copy()  # the bounds in force (margins applied)
        self.position_max_rad = hi.copy()
        for arr in (self.position_min_rad, self.position_max_rad):
            arr.setflags(write=False)
        # A braking simulation ends within: ramp to -A (2A/u), the ramp back (A/u), a few ticks
        # around the jumped constant phase, and once more after a reversal. Beyond it: not viable.
        self._max_steps = int(8 * np.max(np.ceil(a_plan / u)) + 64)
        # q, v, a of the emitted stream (finite differences), then the planned v, a the braking
        # simulations propagate (the same up to round-off; see the limits_kernels docstring).
        self._state = np.zeros((_k.N_STATE, n))
        self._target = np.zeros(n)
        self._prev_target = np.full(n, np.nan)
        self._reasons = np.zeros(n, dtype=np.int64)
        self._viable = np.zeros(n, dtype=np.bool_)
        self._ready = False
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile/load the kernels now, with the real argument types, not in the first tick."""
        state = np.zeros((_k.N_STATE, self.n))
        state[_k.S_Q] = 0.5 * (self.position_min_rad + self.position_max_rad)
        for mode in (_k.MODE_TRACK, _k.MODE_STOP):
            _k.limit_filter_step(
                state, state[_k.S_Q].copy(), self._params, self.dt_s, 1.0, PASS_THROUGH_TOLERANCE,
                self._max_steps, mode, np.full(self.n, np.nan), self._reasons,
            )
        _k.state_viable(state, self._params, self.dt_s, PASS_THROUGH_TOLERANCE, self._max_steps, self._viable)
        # Called only near a workspace wall: compiled in a fresh checkout's first tick there, it
        # stalled the loop 5 s into a loop_overrun stop.
        rest = np.zeros(self.n)
        self.braking_path(state[_k.S_Q].copy(), rest, rest.copy(), np.empty((2, self.n)))

    # -- state ---------------------------------------------------------------------------------
    def reset(
        self,
        q_rad: np.ndarray,
        v_rad_s: np.ndarray | None = None,
        a_rad_s2: np.ndarray | None = None,
    ) -> None:
        """Set the state the emitted stream continues from (default at rest).

        Use the last command actually sent (with its finite-difference velocity and
        acceleration) to continue a stream, or the measured position at rest on connect or
        enable. A position outside the bounds is allowed: the filter then only moves back in.
        ``v``/``a`` beyond the limits are clipped to them (measured values can be), and the
        stream continues from the clipped state.

        Args:
            q_rad: (n,) positions [rad].
            v_rad_s: (n,) velocities [rad/s]; zeros if omitted.
            a_rad_s2: (n,) accelerations [rad/s^2]; zeros if omitted.

        Raises:
            ValueError: wrong shape or a non-finite value.
        """
        rows = ((_k.S_Q, q_rad, "q_rad"), (_k.S_V_FD, v_rad_s, "v_rad_s"), (_k.S_A_FD, a_rad_s2, "a_rad_s2"))
        for row, value, name in rows:
            if value is None:
                self._state[row] = 0.0
                continue
            arr = np.asarray(value, dtype=np.float64)
            if arr.shape != (self.n,):
                raise ValueError(f"{name} must have shape ({self.n},), got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} must be finite, got {arr.tolist()}")
            self._state[row] = arr
        v_max = self.limits.velocity_max_rad_s
        a_max = self.limits.acceleration_max_rad_s2
        np.clip(self._state[_k.S_V_FD], -v_max, v_max, out=self._state[_k.S_V_FD])
        np.clip(self._state[_k.S_A_FD], -a_max, a_max, out=self._state[_k.S_A_FD])
        self._state[_k.S_V] = self._state[_k.S_V_FD]
        self._state[_k.S_A] = self._state[_k.S_A_FD]
        self._prev_target[:] = np.nan
        self._ready = True

    @property
    def ready(self) -> bool:
        """False until :meth:`reset` has set the state."""
        return self._ready

    @property
    def q_rad(self) -> np.ndarray:
        """(n,) last emitted position (a copy) [rad]."""
        return self._state[_k.S_Q].copy()

    @property
    def v_rad_s(self) -> np.ndarray:
        """(n,) last finite-difference velocity (a copy) [rad/s]."""
        return self._state[_k.S_V_FD].copy()

    @property
    def a_rad_s2(self) -> np.ndarray:
        """(n,) last finite-difference acceleration (a copy) [rad/s^2]."""
        return self._state[_k.S_A_FD].copy()

    def continuation(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, v, a): the state a planner should continue the emitted stream from, at its last
        sample [rad, rad/s, rad/s^2].

        The backward differences date from half a step (``v``) and a step (``a``) before the
        last sample. A planner restarted from them as if they were the state at that sample
        (Ruckig after the monitor changed a command) produced a next sample whose third
        difference jumps by ``a / (2 dt)``: over the jerk limit from ~0.6 rad/s^2 on at 5 ms,
        so it was limited again, restarted again, and the arm crept (a Realman, 30 cm from the
        hand, for good). Half a step of ``a`` on ``v`` puts the velocity at the sample (kept
        within the velocity limit).
        """
        st = self._state
        v_max = self.limits.velocity_max_rad_s
        v = np.clip(st[_k.S_V_FD] + 0.5 * self.dt_s * st[_k.S_A_FD], -v_max, v_max)
        return st[_k.S_Q].copy(), v, st[_k.S_A_FD].copy()

    def at_rest(self, tol_rad_s: float = 1e-6) -> bool:
        """Every joint has ``|v| <= tol`` and ``|a| dt <= tol`` (no velocity change pending)."""
        v = self._state[_k.S_V_FD]
        a = self._state[_k.S_A_FD]
        return bool(np.all(np.abs(v) <= tol_rad_s) and np.all(np.abs(a) * self.dt_s <= tol_rad_s))

    def viable(self) -> np.ndarray:
        """(n,) bool: braking from the current state stays within the bounds and limits.

        Always true for a state the filter produced from a viable one, and for any state at
        rest. A reset to a state that is not (moving fast at a bound, ``v`` near the limit with
        ``a`` pushing on) cannot be rescued within the limits: the filter then brakes as hard as
        they allow, and the violation it cannot avoid shows in the emitted stream.
        """
        _k.state_viable(self._state, self._params, self.dt_s, PASS_THROUGH_TOLERANCE, self._max_steps, self._viable)
        return self._viable.copy()

    # -- the tick --------------------------------------------------------------------------------
    def braking_path(self, q_rad: np.ndarray, v_rad_s: np.ndarray, a_rad_s2: np.ndarray, out: np.ndarray) -> int:
        """The configurations this filter's braking would pass through from ``(q, v, a)``, one
        row per tick into ``out`` (rows, n), until every joint rests or the rows run out; the
        number of rows written (:func:`safety.limits_kernels.braking_path`)."""
        return _k.braking_path(q_rad, v_rad_s, a_rad_s2, self._params, self.dt_s, out)

    def step(self, q_target_rad: np.ndarray, *, speed_scale: float = 1.0) -> FilterResult:
        """Filter one requested position command.

        Each joint: if the request is an admissible next sample (within J, A, the velocity
        limit times ``speed_scale`` including the velocity the acceleration will still add, and
        viable for the position bounds) it is emitted unchanged; otherwise the joint moves
        towards it (clamped into the bounds) as fast as allowed without passing it. A
        non-finite value anywhere makes the whole command a hold: every joint brakes to rest
        (reason ``NON_FINITE``).

        ``speed_scale`` lowers the velocity limit for pass-through and tracking alike; above the
        scaled limit the joint decelerates within A and J (never a velocity jump), at 0 it comes
        to rest as fast as allowed and holds.

        Args:
            q_target_rad: (n,) requested positions [rad].
            speed_scale: factor on the velocity limit, in [0, 1].

        Raises:
            RuntimeError: before :meth:`reset`.
            ValueError: wrong shape, or ``speed_scale`` outside [0, 1] (NaN included).
        """
        if not self._ready:
            raise RuntimeError("JointLimitFilter has no state yet. Call .reset(q_rad) first.")
        if not 0.0 <= speed_scale <= 1.0:
            raise ValueError(f"speed_scale must be in [0, 1], got {speed_scale}")
        if np.shape(q_target_rad) != (self.n,):
            raise ValueError(f"q_target_rad must have shape ({self.n},), got {np.shape(q_target_rad)}")
        target = self._target
        target[:] = q_target_rad
        limited = _k.limit_filter_step(
            self._state, target, self._params, self.dt_s, float(speed_scale), PASS_THROUGH_TOLERANCE,
            self._max_steps, _k.MODE_TRACK, self._prev_target, self._reasons,
        )
        return self._result(bool(limited))

    def stop_step(self) -> FilterResult:
        """Brake to rest as fast as the limits allow, then hold (protective / emergency stop).

        Jerk-limited fastest deceleration (category 1/2 controlled stop); once at rest it emits
        the same position every tick (``v = a = 0``). Position bounds are not consulted: the
        state is viable, so braking stays inside them.

        Raises:
            RuntimeError: before :meth:`reset`.
        """
        if not self._ready:
            raise RuntimeError("JointLimitFilter has no state yet. Call .reset(q_rad) first.")
        _k.limit_filter_step(
            self._state, self._target, self._params, self.dt_s, 0.0, PASS_THROUGH_TOLERANCE,
            self._max_steps, _k.MODE_STOP, self._prev_target, self._reasons,
        )
        return self._result(False)

    def _result(self, limited: bool) -> FilterResult:
        state = self._state.copy()
        state.setflags(write=False)
        reasons = self._reasons.copy()
        reasons.setflags(write=False)
        return FilterResult(state[_k.S_Q], state[_k.S_V_FD], state[_k.S_A_FD], limited, reasons)
