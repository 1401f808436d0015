"""Numba kernels of :class:`safety.limits.JointLimitFilter`: one compiled call per command.

Discrete model, per joint, control period ``dt``: the filter picks the next acceleration
``a'`` (the jerk is ``(a' - a) / dt``); then ``v' = v + a' dt`` and ``q' = q + v' dt``.

Braking policy (``brake_accel``). ``a*(w)`` (``accel_star``, closed form) is the acceleration
that, ramped back to zero at full jerk (``u = J dt`` per tick, the last step shorter),
changes the velocity by exactly ``-w``. Braking takes ``a' = clip(a*(v), a - u, a + u)``
within ``[-A, A]``: the hardest deceleration until the exact ramp fits, then that ramp to
``v = a = 0``. It depends on ``(v, a)`` only, so it is time-consistent: braking from the next
state is the tail of braking from this one. That makes the viable set (braking from the state
stays inside the bounds and the velocity limit) invariant: from a viable state braking is
an admissible step, and the state after it is viable again. Each step picks its acceleration
from the admissible interval, which therefore never is empty.

Velocity limit ``Vs`` (the scaled one): ``a' <= a*(v - Vs)`` is exactly "ramping ``a'`` out at
full jerk does not pass ``Vs``": velocity viability in closed form. When ``v > Vs`` (the scale
was lowered) it is the fastest jerk-limited approach to ``Vs``; a velocity jump never happens.

Position viability, and the target used as a bound in the direction of travel, need where
braking goes: ``brake_extent`` simulates the policy, jumping over the constant-deceleration
phase in closed form, so a simulation costs tens of cheap iterations.

Two states per joint. The finite differences of the emitted positions (``v_fd, a_fd``: what a
checker computes) judge the pass-through, bit for bit like a checker. The plan (``v, a``) is
what the simulations propagate, exactly. They differ by the rounding of ``q`` magnified by
``1/dt`` and ``1/dt^2``; planning on the finite differences instead would let that
magnification (up to ~1e-10 rad in the stop point for slow jerk limits) make a plan verified
one tick look unviable the next. The filter plans with A and J a hair below the limits so the
finite differences of what it emits still keep them (see ``safety.limits``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "P_LO", "P_HI", "P_V", "P_A", "P_U", "P_GA", "P_TOL_LO", "P_TOL_HI", "P_J", "P_A_CHECK", "N_PARAMS",
    "S_Q", "S_V_FD", "S_A_FD", "S_V", "S_A", "N_STATE",
    "MODE_TRACK", "MODE_STOP",
    "R_POSITION", "R_VELOCITY", "R_ACCELERATION", "R_JERK", "R_NON_FINITE", "R_SETTLING",
    "accel_star", "brake_accel", "brake_extent", "limit_filter_step", "lookahead_rest", "state_viable",
]  # fmt: skip

# Rows of the (N_PARAMS, n) parameter array.
P_LO = 0  # lower position bound (limit + margin) [rad]
P_HI = 1  # upper position bound (limit - margin) [rad]
P_V = 2  # velocity limit [rad/s]
P_A = 3  # planning acceleration limit [rad/s^2] (a hair below P_A_CHECK)
P_U = 4  # planning acceleration change per tick at full jerk, J_plan dt [rad/s^2]
P_GA = 5  # velocity change of the full-jerk ramp from -A back to 0, g(0, -A) (< 0) [rad/s]
P_TOL_LO = 6  # pass-through tolerance on the lower bound [rad]
P_TOL_HI = 7  # pass-through tolerance on the upper bound [rad]
P_J = 8  # jerk limit [rad/s^3]
P_A_CHECK = 9  # acceleration limit [rad/s^2]
N_PARAMS = 10

# Rows of the (N_STATE, n) state array.
S_Q = 0  # last emitted position [rad]
S_V_FD = 1  # its finite-difference velocity [rad/s]
S_A_FD = 2  # its finite-difference acceleration [rad/s^2]
S_V = 3  # planned velocity [rad/s]
S_A = 4  # planned acceleration [rad/s^2]
N_STATE = 5

MODE_TRACK = 0
MODE_STOP = 1

# Same bits as safety.limits.FilterReason (here so that the kernel needs no Python enum).
R_POSITION = 1
R_VELOCITY = 2
R_ACCELERATION = 4
R_JERK = 8
R_NON_FINITE = 16
R_SETTLING = 32

_ROOT_ITERATIONS = 60  # root-finding iterations at most, each one braking simulation


@njit(cache=True, inline="always")
def _ramp_sum(a: float, u: float) -> float:
    """Sum of the accelerations after ``a`` on the full-jerk ramp from ``a`` to 0 [rad/s^2].

    The ramp is ``a - u, a - 2u, ...`` (for ``a > 0``) down to 0, the last step clamped; with
    ``K = ceil(|a| / u)`` it has ``K - 1`` non-zero terms. Times ``dt`` it is the velocity the
    ramp still adds after this tick.
    """
    if a > 0.0:
        k = math.ceil(a / u)
        return (k - 1.0) * a - u * k * (k - 1.0) * 0.5
    if a < 0.0:
        k = math.ceil(-a / u)
        return (k - 1.0) * a + u * k * (k - 1.0) * 0.5
    return 0.0


@njit(cache=True, inline="always")
def _g(w: float, a: float, u: float, dt: float) -> float:
    """Velocity left after taking ``a`` now and ramping it out: ``w + dt (a + ramp)``.

    Continuous and strictly increasing in ``a`` (slope >= dt).
    """
    return w + dt * (a + _ramp_sum(a, u))


@njit(cache=True)
def accel_star(w: float, u: float, dt: float) -> float:
    """The acceleration ``a`` with ``_g(w, a) == 0``: take it now, ramp it out, ``w`` is gone.

    Closed form: with ``c = |w| / (u dt)`` and ``K`` the integer with
    ``K (K - 1) / 2 < c <= K (K + 1) / 2``, ``|a| = u (c / K + (K - 1) / 2)``, opposite in sign
    to ``w``.
    """
    if w == 0.0:
        return 0.0
    c = abs(w) / (u * dt)
    k = max(1.0, math.ceil((math.sqrt(1.0 + 8.0 * c) - 1.0) * 0.5))
    while k * (k + 1.0) * 0.5 < c:
        k += 1.0
    while k > 1.0 and k * (k - 1.0) * 0.5 >= c:
        k -= 1.0
    x = u * (c / k + (k - 1.0) * 0.5)
    return -x if w > 0.0 else x


@njit(cache=True, inline="always")
def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else (hi if x > hi else x)


@njit(cache=True, inline="always")
def brake_accel(v: float, a: float, a_max: float, u: float, dt: float) -> float:
    """The braking policy's next acceleration from ``(v, a)`` [rad/s^2] (see the module doc)."""
    return _clip(accel_star(v, u, dt), max(a - u, -a_max), min(a + u, a_max))


@njit(cache=True, inline="always")
def _outward(p: float, run_min: float, run_max: float, lo_b: float, hi_b: float) -> bool:
    """``p`` breaks the bounds: below ``lo_b`` and below the highest position so far, or the
    mirror image. Outside the bounds (after a reset there) a joint may only come back in."""
    return p < min(lo_b, run_max) or p > max(hi_b, run_min)


@njit(cache=True)
def brake_extent(
    q_prev: float, q: float, v: float, a: float, a_max: float, u: float, g_a: float, dt: float, max_steps: int,
    lo_b: float, hi_b: float,
) -> tuple[float, float, float, float, bool, bool]:  # fmt: skip
    """Simulate the braking policy from ``(q, v, a)`` until rest; ``q_prev`` is the sample before.

    Returns ``(q_low, q_high, q_stop, v_peak, converged, inside)``: the lowest and highest
    position on the way (``q`` included) [rad], where it comes to rest [rad], the largest
    ``|v|`` on the way [rad/s], whether it came to rest within ``max_steps`` ticks, and whether
    every position from ``q`` on keeps ``[lo_b, hi_b]`` in the sense of ``_outward``.
    """
    run_min = min(q_prev, q)
    run_max = max(q_prev, q)
    inside = not _outward(q, q_prev, q_prev, lo_b, hi_b)
    q_lo = q
    q_hi = q
    v_peak = abs(v)
    a_dt = a_max * dt
    for _ in range(max_steps):
        if v == 0.0 and a == 0.0:
            return q_lo, q_hi, q, v_peak, True, inside
        # Constant deceleration at -A (+A): jump over all but the last two such ticks. The
        # motion is monotone there, so checking the end point checks every point.
        if a == -a_max and v + g_a >= 0.0:
            m = math.floor((v + g_a) / a_dt) - 1.0
            if m >= 1.0:
                q += dt * (m * v - a_dt * m * (m + 1.0) * 0.5)
                v -= m * a_dt
                inside = inside and not _outward(q, run_min, run_max, lo_b, hi_b)
                q_hi = max(q_hi, q)
                run_max = max(run_max, q)
                continue
        elif a == a_max and g_a - v >= 0.0:
            m = math.floor((g_a - v) / a_dt) - 1.0
            if m >= 1.0:
                q += dt * (m * v + a_dt * m * (m + 1.0) * 0.5)
                v += m * a_dt
                inside = inside and not _outward(q, run_min, run_max, lo_b, hi_b)
                q_lo = min(q_lo, q)
                run_min = min(run_min, q)
                continue
        lo = max(a - u, -a_max)
        hi = min(a + u, a_max)
        exact = False
        if _g(v, lo, u, dt) >= 0.0:
            a = lo
        elif _g(v, hi, u, dt) <= 0.0:
            a = hi
        else:
            a = _clip(accel_star(v, u, dt), lo, hi)
            exact = True
        v += a * dt
        q += v * dt
        inside = inside and not _outward(q, run_min, run_max, lo_b, hi_b)
        q_lo = min(q_lo, q)
        q_hi = max(q_hi, q)
        run_min = min(run_min, q)
        run_max = max(run_max, q)
        v_peak = max(v_peak, abs(v))
        if exact:
            # The rest is the full-jerk ramp of ``a`` to zero, monotone: v reaches 0 with it.
            while a != 0.0:
                a = min(a + u, 0.0) if a < 0.0 else max(a - u, 0.0)
                v += a * dt
                q += v * dt
            inside = inside and not _outward(q, run_min, run_max, lo_b, hi_b)
            return min(q_lo, q), max(q_hi, q), q, v_peak, True, inside
    return q_lo, q_hi, q, v_peak, False, inside


@njit(cache=True, inline="always")
def _next_q(q: float, v: float, a_next: float, dt: float) -> float:
    """The emitted position for acceleration ``a_next``; every caller computes it this way."""
    return q + dt * (v + dt * a_next)


@njit(cache=True)
def _admissible(
    q: float, v: float, a_next: float, stop_hi: float, lo_b: float, hi_b: float, v_max: float, a_max: float,
    u: float, g_a: float, dt: float, max_steps: int,
) -> tuple[bool, float]:  # fmt: skip
    """Whether, after ``a_next``, braking keeps the bounds and ``v_max`` and stays at or below
    ``stop_hi`` (the target as a bound). Returns ``(admissible, q_high - stop_hi)``, the second
    being the root-finding residual."""
    q1 = _next_q(q, v, a_next, dt)
    _, q_hi, _, v_peak, done, inside = brake_extent(
        q, q1, v + dt * a_next, a_next, a_max, u, g_a, dt, max_steps, lo_b, hi_b
    )
    return done and inside and q_hi <= stop_hi and v_peak <= v_max, q_hi - stop_hi


@njit(cache=True)
def _largest_admissible(
    q: float, v: float, a_ok: float, a_bad: float, r_ok: float, r_bad: float, stop_hi: float, lo_b: float,
    hi_b: float, v_max: float, a_max: float, u: float, g_a: float, dt: float, max_steps: int,
) -> float:  # fmt: skip
    """Largest acceleration in ``[a_ok, a_bad]`` that is admissible (``a_ok`` is, ``a_bad`` not).

    Illinois (modified regula falsi) on the residual ``q_high - stop_hi``, monotone and
    piecewise smooth in the acceleration; a bisection step every fourth iteration, and from an
    iterate refused for another reason on. The result is an iterate *checked* admissible, so
    it is safe even where monotonicity fails by round-off.
    """
    tol_a = 1e-9 * u
    side = 0
    for it in range(_ROOT_ITERATIONS):
        width = a_bad - a_ok
        if width <= tol_a or -r_ok <= 1e-13:
            break
        if r_bad > 0.0 and r_ok < 0.0 and it % 4 != 3:
            a = _clip(a_ok + width * (-r_ok) / (r_bad - r_ok), a_ok + 0.001 * width, a_bad - 0.001 * width)
        else:
            a = a_ok + 0.5 * width
        ok, r = _admissible(q, v, a, stop_hi, lo_b, hi_b, v_max, a_max, u, g_a, dt, max_steps)
        if ok:
            a_ok, r_ok = a, r
            if side == -1:
                r_bad *= 0.5
            side = -1
        else:
            a_bad = a
            r_bad = r if r > 0.0 else -1.0
            if side == 1:
                r_ok *= 0.5
            side = 1
    return a_ok


@njit(cache=True)
def _track_up(
    q: float, v: float, stop_hi: float, lo_b: float, hi_b: float, a_hi: float, a_brake: float, brake_ok: bool,
    brake_high: float, v_max: float, a_max: float, u: float, g_a: float, dt: float, max_steps: int,
) -> float:  # fmt: skip
    """Next acceleration towards a target at or above where braking stops.

    The target is an upper bound: the largest ``a'`` in ``[a_brake, a_hi]`` after which
    braking stays at or below ``stop_hi`` (and viable). ``brake_ok`` and ``brake_high`` are what
    braking (``a_brake``) gives.
    """
    ok, r_hi = _admissible(q, v, a_hi, stop_hi, lo_b, hi_b, v_max, a_max, u, g_a, dt, max_steps)
    if ok:
        return a_hi
    if brake_ok and brake_high <= stop_hi:
        return _largest_admissible(
            q, v, a_brake, a_hi, brake_high - stop_hi, r_hi, stop_hi, lo_b, hi_b, v_max, a_max, u, g_a, dt, max_steps
        )
    return a_brake  # braking reaches the target already (to round-off), or nothing is viable


@njit(cache=True)
def _joint_step(
    state: np.ndarray, params: np.ndarray, j: int, target: float, dt: float, speed_scale: float, tol: float,
    max_steps: int, held: bool,
) -> tuple[float, float, float, int]:  # fmt: skip
    """One joint, one tick: ``(emitted position, planned v, planned a, reason bits)``.

    ``held``: the request equals the previous one (the upstream holds a target).
    """
    q, v_fd, a_fd, v, a = state[S_Q, j], state[S_V_FD, j], state[S_A_FD, j], state[S_V, j], state[S_A, j]
    lo, hi, v_lim, a_max, u = params[P_LO, j], params[P_HI, j], params[P_V, j], params[P_A, j], params[P_U, j]
    g_a = params[P_GA, j]
    v_scaled = speed_scale * v_lim
    v_hard = v_lim * (1.0 + tol)
    # Viability keeps the bounds widened by the pass-through tolerance (what the guarantee
    # promises), so that a sample accepted within tolerance is still viable the next tick.
    lo_b = lo - params[P_TOL_LO, j]
    hi_b = hi + params[P_TOL_HI, j]

    # ---- pass-through: is the request itself an admissible next sample? ---------------------
    v_t = (target - q) / dt
    a_t = (v_t - v_fd) / dt
    j_t = (a_t - a_fd) / dt
    reasons = 0
    if abs(j_t) > params[P_J, j] * (1.0 + tol):
        reasons |= R_JERK
    if abs(a_t) > params[P_A_CHECK, j] * (1.0 + tol):
        reasons |= R_ACCELERATION
    v_pass = v_scaled * (1.0 + tol)
    ramp = dt * _ramp_sum(a_t, u)
    if v_t + max(ramp, 0.0) > v_pass or v_t + min(ramp, 0.0) < -v_pass:
        reasons |= R_VELOCITY
    # Outside the bounds only a move back in passes (a hold there is tracked to the bound).
    if (target < lo_b and target <= q) or (target > hi_b and target >= q):
        reasons |= R_POSITION
    if reasons == 0:
        q_lo, q_hi, _, v_peak, done, inside = brake_extent(q, target, v_t, a_t, a_max, u, g_a, dt, max_steps, lo_b, hi_b)
        if not (done and inside and v_peak <= v_hard):
            reasons |= R_POSITION
        elif held and q != target:
            # Still approaching a held target: reaching it now must not carry past it.
            tol_t = tol * max(1.0, abs(target))
            if (q < target and q_hi > target + tol_t) or (q > target and q_lo < target - tol_t):
                reasons |= R_SETTLING
        if reasons == 0:
            return target, v_t, a_t, 0

    # ---- tracking ----------------------------------------------------------------------------
    lo_a = max(a - u, -a_max)  # jerk and acceleration limits
    hi_a = min(a + u, a_max)
    a_brake = _clip(accel_star(v, u, dt), lo_a, hi_a)
    if v_scaled <= 0.0:
        q_new, v_new, a_new = _brake_or_hold(q, v, a, a_brake, u, dt)
        return q_new, v_new, a_new, reasons
    # Velocity viability with the scaled limit (braking always satisfies it).
    a_hi = max(_clip(accel_star(v - v_scaled, u, dt), lo_a, hi_a), a_brake)
    a_lo = min(_clip(accel_star(v + v_scaled, u, dt), lo_a, hi_a), a_brake)
    goal = min(max(target, lo), hi)
    b_lo, b_hi, b_stop, b_peak, b_done, b_inside = brake_extent(
        q, _next_q(q, v, a_brake, dt), v + dt * a_brake, a_brake, a_max, u, g_a, dt, max_steps, lo_b, hi_b
    )
    brake_ok = b_done and b_inside and b_peak <= v_hard
    # Aim a hair short of the goal so that round-off between the braking simulation and the
    # emitted stream never puts the planned stop past it; the pass-through snaps the last bit.
    short = 1e-12 * max(1.0, abs(goal))
    if b_stop <= goal and q <= goal:
        a_next = _track_up(
            q, v, goal - short, lo_b, hi_b, a_hi, a_brake, brake_ok, b_hi, v_hard, a_max, u, g_a, dt, max_steps
        )
    elif b_stop >= goal and q >= goal:  # the mirror image: negate q, v, a; swap the bounds
        a_next = -_track_up(
            -q, -v, -(goal + short), -hi_b, -lo_b, -a_lo, -a_brake, brake_ok, -b_lo, v_hard, a_max, u, g_a, dt,
            max_steps,
        )
    else:
        a_next = a_brake  # passing the target whatever we do: brake, the fastest way to rest
    return _next_q(q, v, a_next, dt), v + dt * a_next, a_next, reasons


@njit(cache=True, inline="always")
def _brake_or_hold(q: float, v: float, a: float, a_brake: float, u: float, dt: float) -> tuple[float, float, float]:
    """Braking ``(q, v, a)`` after one tick, or an exact hold once the residual motion is round-off.

    The hold's jump (``v -> 0``, ``a -> -v/dt``) is far inside the limits at these thresholds;
    the plan takes the same jump, so that it stays the finite differences' twin.
    """
    if abs(v) <= 1e-3 * u * dt and abs(a) <= 1e-3 * u:
        return q, 0.0, -v / dt
    return _next_q(q, v, a_brake, dt), v + dt * a_brake, a_brake


@njit(cache=True)
def limit_filter_step(
    state: np.ndarray, target: np.ndarray, params: np.ndarray, dt_s: float, speed_scale: float, tol: float,
    max_steps: int, mode: int, prev_target: np.ndarray, reasons: np.ndarray,
) -> bool:  # fmt: skip
    """Filter one command for all joints; returns whether any joint's request was changed.

    Args:
        state: (N_STATE, n) rows ``S_*``; updated in place to the emitted sample.
        target: (n,) requested positions [rad] (ignored in ``MODE_STOP``).
        params: (N_PARAMS, n) per-joint parameters, rows ``P_*``.
        dt_s: control period [s].
        speed_scale: factor in [0, 1] on the velocity limit for this tick.
        tol: relative tolerance of the pass-through checks.
        max_steps: braking simulations give up (the state counts as not viable) after this.
        mode: ``MODE_TRACK`` (follow ``target``) or ``MODE_STOP`` (brake to rest, then hold).
        prev_target: (n,) the previous request (NaN for none); updated in place.
        reasons: (n,) int output, ``R_*`` bits per joint.
    """
    n = state.shape[1]
    stop = mode == MODE_STOP
    if not stop:
        for j in range(n):
            if not math.isfinite(target[j]):
                stop = True  # a non-finite value anywhere: the whole command is a hold
    limited = stop and mode != MODE_STOP
    for j in range(n):
        q = state[S_Q, j]
        if stop:
            v, a, u = state[S_V, j], state[S_A, j], params[P_U, j]
            q_new, v_plan, a_plan = _brake_or_hold(q, v, a, brake_accel(v, a, params[P_A, j], u, dt_s), u, dt_s)
            reasons[j] = 0 if mode == MODE_STOP else R_NON_FINITE
            prev_target[j] = np.nan
        else:
            held = target[j] == prev_target[j]
            q_new, v_plan, a_plan, reasons[j] = _joint_step(state, params, j, target[j], dt_s, speed_scale, tol,
                                                            max_steps, held)  # fmt: skip
            limited = limited or abs(q_new - target[j]) > 1e-12
            prev_target[j] = target[j]
        v_new = (q_new - q) / dt_s
        state[S_A_FD, j] = (v_new - state[S_V_FD, j]) / dt_s
        state[S_V_FD, j] = v_new
        state[S_Q, j] = q_new
        state[S_V, j] = v_plan
        state[S_A, j] = a_plan
    return limited


@njit(cache=True)
def state_viable(state: np.ndarray, params: np.ndarray, dt_s: float, tol: float, max_steps: int, out: np.ndarray) -> None:
    """Per joint: does braking from the planned state reach rest within the bounds (or not
    further out) and the velocity limit, and does ramping the acceleration out keep it too?
    Writes booleans into ``out`` (n,)."""
    for j in range(state.shape[1]):
        q, v, a = state[S_Q, j], state[S_V, j], state[S_A, j]
        u, a_max = params[P_U, j], params[P_A, j]
        v_lim = params[P_V, j] * (1.0 + tol)
        lo_b = params[P_LO, j] - params[P_TOL_LO, j]
        hi_b = params[P_HI, j] + params[P_TOL_HI, j]
        _, _, _, v_peak, done, inside = brake_extent(q, q, v, a, a_max, u, params[P_GA, j], dt_s, max_steps, lo_b, hi_b)
        ramp = dt_s * _ramp_sum(a, u)
        v_ok = v + max(ramp, 0.0) <= v_lim and v + min(ramp, 0.0) >= -v_lim and abs(a) <= a_max * (1.0 + tol)
        out[j] = done and inside and v_peak <= v_lim and v_ok


@njit(cache=True)
def lookahead_rest(
    q_now: np.ndarray, q_request: np.ndarray, v: np.ndarray, a: np.ndarray, max_step: np.ndarray,
    a_max: np.ndarray, j_max: np.ndarray, dt_s: float, out: np.ndarray, step_out: np.ndarray,
) -> None:
    """Per joint, where the arm comes to rest if it takes one step towards ``q_request`` and
    then brakes (``SafetyMonitor._lookahead``; all (n,) arrays, rad and s). Written into ``out``;
    the configuration after the step alone into ``step_out``.

    The step is at most ``max_step`` and at most the speed reachable next tick,
    ``(|v| + a_max dt) dt``. Braking from the step's speed ``w``: while still accelerating
    towards the request (``a`` along the step), the acceleration ramps down to 0 first
    (``t1 = a / j``, adding ``a^2 / 2j`` of speed), then ``w1^2 / 2A + w1 A / 2J``."""
    for j in range(q_now.shape[0]):
        reach = min(max_step[j], (abs(v[j]) + a_max[j] * dt_s) * dt_s)
        step = min(max(q_request[j] - q_now[j], -reach), reach)
        step_out[j] = q_now[j] + step
        if step > 0.0:
            direction = 1.0
        elif step < 0.0:
            direction = -1.0
        else:
            out[j] = q_now[j] + step
            continue
        w = abs(step) / dt_s
        acc = max(a[j] * direction, 0.0)
        t1 = acc / j_max[j]
        d1 = w * t1 + 0.5 * acc * t1 * t1 - j_max[j] * t1**3 / 6.0
        w1 = w + acc * acc / (2.0 * j_max[j])
        brake = d1 + w1 * w1 / (2.0 * a_max[j]) + w1 * a_max[j] / (2.0 * j_max[j])
        out[j] = q_now[j] + step + direction * brake


@njit(cache=True)
def braking_path(q: np.ndarray, v: np.ndarray, a: np.ndarray, params: np.ndarray, dt: float, out: np.ndarray) -> int:
    """The braking policy from ``(q, v, a)`` (all (n,), rad, rad/s, rad/s^2), every joint at
    once, tick by tick, as the filter brakes a halted arm: the configuration after each tick is
    written into ``out`` (rows, n) until every joint has come to rest or the rows run out.

    Each joint stops at its own time, so the arm's path to the rest point is not the straight
    line in joint space (nor its tool's path straight): the workspace check samples it.

    Returns:
        the number of rows written.
    """
    n = q.shape[0]
    qq = q.copy()
    vv = v.copy()
    aa = a.copy()
    for k in range(out.shape[0]):
        moving = False
        for j in range(n):
            u = params[P_U, j]
            if vv[j] == 0.0 and aa[j] == 0.0:
                continue
            moving = True
            qq[j], vv[j], aa[j] = _brake_or_hold(qq[j], vv[j], aa[j], brake_accel(vv[j], aa[j], params[P_A, j], u, dt),
                                                 u, dt)
            if vv[j] == 0.0:
                aa[j] = 0.0  # held: at rest from here
        if not moving:
            return k
        out[k, :] = qq
    return out.shape[0]
