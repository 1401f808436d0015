"""Tests for safety.limits: the JointLimitFilter's behaviour, checked on the emitted stream.

Every scenario asserts the backward finite differences of what the filter emitted against the
limits (up to 1e-9 relative + 1e-12 absolute), besides what it is about: exact pass-through of
a Ruckig stream, a step request (no overshoot, near time-optimal), targets and resets outside
the position bounds, speed-scale changes, the stop, non-finite targets, and the error paths.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from ruckig import InputParameter, OutputParameter, Result, Ruckig, Trajectory

from drivers import JointLimits
from safety.limits import FilterReason, FilterResult, JointLimitFilter

REL_TOL = 1e-9
ABS_TOL = 1e-12
PIPER_DT = 0.005


def _limits(n: int, v: float, a: float, j: float, lo: float = -2.6, hi: float = 2.6) -> JointLimits:
    return JointLimits(np.full(n, lo), np.full(n, hi), np.full(n, v), np.full(n, a), np.full(n, j))


PIPER = _limits(6, 3.0, 5.0, 50.0)
REALMAN = _limits(7, 2.9, 6.0, 60.0, -3.1, 3.1)


def _differences(q0, v0, a0, emitted, dt):
    """(v, a, j) of the emitted stream, (k, n), continuing from the reset state."""
    q = np.vstack([q0, emitted])
    v = np.diff(q, axis=0) / dt
    a = np.diff(np.vstack([v0, v]), axis=0) / dt
    j = np.diff(np.vstack([a0, a]), axis=0) / dt
    return v, a, j


def _assert_within_limits(f: JointLimitFilter, q0, emitted, v0=None, a0=None, *, outside_ok=False) -> None:
    """The emitted stream obeys P/V/A/J; ``outside_ok``: a reset outside may stay there, never further out."""
    emitted = np.asarray(emitted)
    n = f.n
    v0 = np.zeros(n) if v0 is None else v0
    a0 = np.zeros(n) if a0 is None else a0
    v, a, j = _differences(np.asarray(q0, dtype=float), v0, a0, emitted, f.dt_s)
    lim = f.limits
    assert np.all(np.isfinite(emitted))
    for name, x, m in (("velocity", v, lim.velocity_max_rad_s), ("acceleration", a, lim.acceleration_max_rad_s2),
                       ("jerk", j, lim.jerk_max_rad_s3)):
        worst = float(np.max(np.abs(x) / (m * (1 + REL_TOL) + ABS_TOL)))
        assert worst <= 1.0, f"{name} reaches {worst} of its limit"
    lo = f.position_min_rad - REL_TOL * np.abs(f.position_min_rad) - ABS_TOL
    hi = f.position_max_rad + REL_TOL * np.abs(f.position_max_rad) + ABS_TOL
    if outside_ok:
        q = np.vstack([q0, emitted])
        hi = np.maximum(hi, np.minimum.accumulate(q[:-1], axis=0) + ABS_TOL)
        lo = np.minimum(lo, np.maximum.accumulate(q[:-1], axis=0) - ABS_TOL)
    assert np.all(emitted <= hi) and np.all(emitted >= lo)


def _ruckig_stream(limits: JointLimits, dt: float, q0: np.ndarray, targets: list[tuple[int, np.ndarray]], ticks: int):
    """Ruckig online trajectory (as controller/smoothing.py runs it), sampled every ``dt``."""
    n = limits.n_joints
    otg = Ruckig(n, dt)
    inp, out = InputParameter(n), OutputParameter(n)
    inp.max_velocity = limits.velocity_max_rad_s.tolist()
    inp.max_acceleration = limits.acceleration_max_rad_s2.tolist()
    inp.max_jerk = limits.jerk_max_rad_s3.tolist()
    inp.current_position = q0.tolist()
    inp.current_velocity = [0.0] * n
    inp.current_acceleration = [0.0] * n
    changes = dict(targets)
    samples = []
    for k in range(ticks):
        if k in changes:
            inp.target_position = changes[k].tolist()
        result = otg.update(inp, out)
        assert result in (Result.Working, Result.Finished)
        out.pass_to_input(inp)
        samples.append(out.new_position)
    return np.array(samples)


def _run(f: JointLimitFilter, targets, speed_scale=1.0) -> tuple[np.ndarray, list[FilterResult]]:
    results = [f.step(t, speed_scale=speed_scale) for t in targets]
    return np.array([r.position_rad for r in results]), results


class TestPassThrough:
    @pytest.mark.parametrize("limits", [PIPER, REALMAN], ids=["piper", "realman"])
    def test_ruckig_stream_is_emitted_bit_for_bit(self, limits: JointLimits) -> None:
        rng = np.random.default_rng(3)
        n = limits.n_joints
        q0 = rng.uniform(-1.0, 1.0, n)
        # New targets mid-motion too (every 0.4 s), as teleoperation gives them.
        targets = [(k, rng.uniform(-2.2, 2.2, n)) for k in range(0, 2400, 80)]
        stream = _ruckig_stream(limits, PIPER_DT, q0, targets, 2400)
        # Sampled at dt, a jerk-limited trajectory's finite differences are averages of v, a, j
        # over the tick: inside the limits (starting at rest, the first differences are too).
        f = JointLimitFilter(limits, PIPER_DT, position_margin_rad=0.05)
        _assert_within_limits(f, q0, stream)
        v, _, _ = _differences(q0, np.zeros(n), np.zeros(n), stream, PIPER_DT)
        f.reset(q0)
        emitted, results = _run(f, stream)
        assert np.array_equal(emitted, stream)
        assert not any(r.limited for r in results)
        assert all(not np.any(r.reasons) for r in results)
        assert np.max(np.abs(v)) > 0.9 * limits.velocity_max_rad_s[0]  # it did go fast

    def test_stream_continues_unchanged_after_reset_from_its_own_state(self) -> None:
        """Re-anchoring on the sent commands' finite-difference state keeps the pass-through exact."""
        rng = np.random.default_rng(4)
        q0 = np.zeros(6)
        stream = _ruckig_stream(PIPER, PIPER_DT, q0, [(0, rng.uniform(-2, 2, 6))], 300)
        f = JointLimitFilter(PIPER, PIPER_DT)
        f.reset(q0)
        _run(f, stream[:120])
        g = JointLimitFilter(PIPER, PIPER_DT)
        g.reset(f.q_rad, f.v_rad_s, f.a_rad_s2)
        emitted, _ = _run(g, stream[120:])
        assert np.array_equal(emitted, stream[120:])

    def test_reset_on_ruckigs_instantaneous_state_mid_motion_is_limited(self) -> None:
        """Ruckig's exact (v, a) are not the finite differences of its samples: anchored on them,
        the raw stream would jerk at ~10 J in its first ticks. The filter limits those (and then
        follows the moving target at a lag); anchor on the sent commands' state instead."""
        q0 = np.zeros(6)
        n = 6
        otg, inp, out = Ruckig(n, PIPER_DT), InputParameter(n), OutputParameter(n)
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [3.0] * n, [5.0] * n, [50.0] * n
        inp.current_position, inp.target_position = q0.tolist(), np.linspace(-2, 2, n).tolist()
        samples = []
        for _ in range(120):
            otg.update(inp, out)
            out.pass_to_input(inp)
            samples.append((np.array(out.new_position), np.array(out.new_velocity), np.array(out.new_acceleration)))
        q_k, v_k, a_k = samples[59]
        stream = np.array([s[0] for s in samples[60:]])
        _, _, j_raw = _differences(q_k, v_k, a_k, stream[:3], PIPER_DT)
        assert np.max(np.abs(j_raw)) > 5 * 50.0
        f = JointLimitFilter(PIPER, PIPER_DT)
        f.reset(q_k, v_k, a_k)
        emitted, results = _run(f, stream)
        assert results[0].limited
        _assert_within_limits(f, q_k, emitted, v_k, a_k)

    def test_tiny_noise_and_holds_pass_unchanged(self) -> None:
        f = JointLimitFilter(PIPER, PIPER_DT)
        q0 = np.linspace(-1, 1, 6)
        f.reset(q0)
        targets = q0 + 1e-8 * np.random.default_rng(5).standard_normal((400, 6))
        targets[200:] = targets[199]
        emitted, results = _run(f, targets)
        assert np.array_equal(emitted, targets)
        _assert_within_limits(f, q0, emitted)


class TestStepRequest:
    def test_one_radian_step_settles_near_time_optimal_without_overshoot(self) -> None:
        f = JointLimitFilter(PIPER, PIPER_DT)
        f.reset(np.zeros(6))
        goal = np.array([1.0, -1.0, 0.5, 2.0, 0.01, -0.001])
        emitted, results = _run(f, np.tile(goal, (600, 1)))
        _assert_within_limits(f, np.zeros(6), emitted)
        assert results[0].limited and results[0].reason(0) & FilterReason.JERK
        # Never past the target: the target is a bound in the direction of travel (measured: 0).
        overshoot = np.max((emitted - goal) * np.sign(goal), axis=0)
        assert np.all(overshoot <= 1e-9), overshoot
        for j in range(6):
            inp = InputParameter(1)
            inp.current_position, inp.target_position = [0.0], [float(goal[j])]
            inp.max_velocity, inp.max_acceleration, inp.max_jerk = [3.0], [5.0], [50.0]
            traj = Trajectory(1)
            Ruckig(1).calculate(inp, traj)
            optimal_ticks = traj.duration / PIPER_DT
            far = np.flatnonzero(np.abs(emitted[:, j] - goal[j]) > 1e-4)
            settle_ticks = far[-1] + 1 if far.size else 0
            assert settle_ticks <= 1.5 * optimal_ticks + 2, (j, settle_ticks, optimal_ticks)
        # And it ends exactly on the target, at rest (the last micro-step is a pass-through).
        assert np.array_equal(emitted[-1], goal) and f.at_rest(0.0)
        assert not results[-1].limited


class TestPositionBounds:
    def test_target_outside_stops_at_the_margin_bound(self) -> None:
        f = JointLimitFilter(PIPER, PIPER_DT, position_margin_rad=0.1)
        hi, lo = f.position_max_rad, f.position_min_rad
        assert hi[0] == pytest.approx(2.5) and lo[0] == pytest.approx(-2.5)
        f.reset(np.zeros(6))
        targets = np.tile(np.array([10.0, -10.0, 2.55, -2.51, 1e6, -1e6]), (800, 1))
        emitted, results = _run(f, targets)
        _assert_within_limits(f, np.zeros(6), emitted)
        bound = np.where(targets[0] > 0, hi, lo)
        assert np.all(np.abs(emitted[-1] - bound) <= 1e-9)
        assert f.at_rest(1e-9)
        assert all(r.reason(0) & FilterReason.POSITION for r in results)

    def test_jump_near_the_bound_at_full_speed_brakes_inside(self) -> None:
        f = JointLimitFilter(PIPER, PIPER_DT)
        f.reset(np.full(6, -2.0))
        emitted, _ = _run(f, np.tile(np.full(6, 10.0), (800, 1)))  # full speed at the bound
        _assert_within_limits(f, np.full(6, -2.0), emitted)
        v, _, _ = _differences(np.full(6, -2.0), np.zeros(6), np.zeros(6), emitted, PIPER_DT)
        assert np.max(v) == pytest.approx(3.0)
        assert np.max(emitted) <= 2.6 and emitted[-1, 0] == pytest.approx(2.6, abs=1e-9)

    @pytest.mark.parametrize("side", [1.0, -1.0])
    def test_reset_outside_moves_back_inside_never_further_out(self, side: float) -> None:
        f = JointLimitFilter(PIPER, PIPER_DT, position_margin_rad=0.05)
        bound = f.position_max_rad if side > 0 else f.position_min_rad
        q0 = bound + side * np.array([0.3, 0.3, 0.3, 1e-6, 0.0, 2.0])
        f.reset(q0)
        # Requests: where it is, further out, and back in; all must end on the bound or inside.
        targets = np.tile(q0 + side * np.array([0.0, 1.0, -5.0, 0.0, 1.0, 0.0]), (500, 1))
        emitted, _ = _run(f, targets)
        _assert_within_limits(f, q0, emitted, outside_ok=True)
        outward = np.diff(np.vstack([q0, emitted]), axis=0) * side
        assert np.all(outward <= 0.0)  # monotone back in
        inside = np.where(side > 0, emitted[-1] <= bound + 1e-9, emitted[-1] >= bound - 1e-9)
        assert np.all(inside)
        assert np.abs(emitted[-1, 0] - bound[0]) <= 1e-9  # held at the bound it was asked beyond

    def test_viable_reports_states_that_cannot_be_rescued(self) -> None:
        f = JointLimitFilter(PIPER, PIPER_DT)
        f.reset(np.full(6, 2.6), np.full(6, 3.0))  # at the bound, full speed outward
        assert not np.any(f.viable())
        f.reset(np.zeros(6), np.full(6, 2.9), np.full(6, 5.0))  # will overshoot V while ramping out
        assert not np.any(f.viable())
        f.reset(np.full(6, 2.6))
        assert np.all(f.viable())
        f.reset(np.full(6, 9.0))  # outside at rest: viable, it may come back
        assert np.all(f.viable())


class TestSpeedScale:
    def test_lower_scale_decelerates_smoothly_then_zero_holds_then_resumes(self) -> None:
        limits = _limits(6, 3.0, 5.0, 50.0, -50.0, 50.0)
        f = JointLimitFilter(limits, PIPER_DT)
        q0 = np.full(6, -40.0)
        f.reset(q0)
        far = np.full(6, 40.0)
        out = []
        for _ in range(300):
            out.append(f.step(far).position_rad)
        assert f.v_rad_s[0] == pytest.approx(3.0)
        scale = 0.3
        for _ in range(300):
            out.append(f.step(far, speed_scale=scale).position_rad)
        emitted = np.array(out)
        v, a, j = _differences(q0, np.zeros(6), np.zeros(6), emitted, PIPER_DT)
        # Theoretical: ramp A in (A/J), decelerate (V - sV)/A, ramp out (A/J).
        decel_ticks = math.ceil((2.1 / 5.0 + 2 * 5.0 / 50.0) / PIPER_DT)
        assert np.all(np.diff(v[300:, 0]) <= 1e-9)  # monotone deceleration (to round-off), no jump
        assert np.all(np.abs(v[300 + decel_ticks + 2:, 0] - 0.9) <= 1e-9)
        assert np.all(np.abs(v[300:300 + decel_ticks - 25, 0] - 0.9) > 1e-3)  # it took its time
        for _ in range(300):
            out.append(f.step(far, speed_scale=0.0).position_rad)
        assert f.at_rest(0.0)
        rest = np.array(out[-100:])
        assert np.all(rest == rest[0])
        for _ in range(100):
            out.append(f.step(far, speed_scale=1.0).position_rad)
        assert f.v_rad_s[0] > 1.0
        _assert_within_limits(f, q0, out)


class TestStop:
    @pytest.mark.parametrize(
        "v_max, a_max, j_max, dt", [(3.0, 5.0, 50.0, 0.005), (2.9, 6.0, 60.0, 0.005), (4.5, 10.0, 100.0, 0.02)]
    )
    def test_stop_from_full_speed_takes_the_jerk_limited_time_and_distance(self, v_max, a_max, j_max, dt) -> None:
        limits = _limits(1, v_max, a_max, j_max, -50.0, 50.0)
        f = JointLimitFilter(limits, dt)
        f.reset([-45.0])
        out = [f.step([45.0]).position_rad for _ in range(int(2.0 / dt))]
        assert f.v_rad_s[0] == pytest.approx(v_max) and f.a_rad_s2[0] == pytest.approx(0.0, abs=1e-9)
        q_start = f.q_rad[0]
        ticks = 0
        while not f.at_rest(0.0):
            out.append(f.stop_step().position_rad)
            ticks += 1
            assert ticks < 10_000
        # Continuous jerk-limited stop from (V, 0): t = V/A + A/J, d = V^2/(2A) + V A/(2J). In
        # discrete time (v_k the average over the tick) the stop is up to one tick of V shorter.
        t_stop = v_max / a_max + a_max / j_max
        d_stop = v_max**2 / (2 * a_max) + v_max * a_max / (2 * j_max)
        assert ticks <= math.ceil(t_stop / dt) + 3
        distance = f.q_rad[0] - q_start
        assert d_stop - 1.05 * v_max * dt <= distance <= d_stop
        # Then a hold: the same position, v = a = 0 exactly.
        hold = [f.stop_step() for _ in range(20)]
        assert all(r.position_rad[0] == f.q_rad[0] for r in hold)
        assert all(r.velocity_rad_s[0] == 0.0 and r.acceleration_rad_s2[0] == 0.0 for r in hold)
        assert not any(r.limited for r in hold)
        _assert_within_limits(f, [-45.0], np.array(out + [r.position_rad for r in hold]))

    def test_stop_at_rest_holds_exactly(self) -> None:
        f = JointLimitFilter(PIPER, PIPER_DT)
        q0 = np.linspace(-1, 1, 6)
        f.reset(q0)
        assert all(np.array_equal(f.stop_step().position_rad, q0) for _ in range(5))


class TestNonFinite:
    def test_non_finite_target_brakes_to_a_hold_and_resumes(self) -> None:
        f = JointLimitFilter(PIPER, PIPER_DT)
        q0 = np.zeros(6)
        f.reset(q0)
        out = [f.step(np.full(6, 2.0)).position_rad for _ in range(60)]
        assert f.v_rad_s[0] > 1.0
        bad = np.full(6, 2.0)
        bad[2] = np.nan
        results = []
        for k in range(200):
            bad[3] = np.inf if k % 2 else 1.0
            results.append(f.step(bad))
        assert all(r.limited and np.all(r.reasons == FilterReason.NON_FINITE) for r in results)
        assert all(np.all(np.isfinite(r.position_rad)) for r in results)
        assert f.at_rest(0.0)
        assert np.array_equal(results[-1].position_rad, results[-2].position_rad)
        out += [r.position_rad for r in results]
        out += [f.step(np.full(6, 0.5)).position_rad for _ in range(400)]
        assert np.array_equal(out[-1], np.full(6, 0.5))
        _assert_within_limits(f, q0, out)


class TestContract:
    def test_result_is_read_only_and_state_copies(self) -> None:
        f = JointLimitFilter(PIPER, PIPER_DT)
        f.reset(np.zeros(6))
        r = f.step(np.full(6, 0.1))
        with pytest.raises(ValueError):
            r.position_rad[0] = 1.0
        q = f.q_rad
        q[0] = 5.0
        assert f.q_rad[0] != 5.0
        assert np.array_equal(r.position_rad, f.q_rad) and np.array_equal(r.velocity_rad_s, f.v_rad_s)
        assert np.array_equal(r.acceleration_rad_s2, f.a_rad_s2)
        assert isinstance(r.reason(0), FilterReason)

    def test_reset_clips_velocity_and_acceleration_to_the_limits(self) -> None:
        f = JointLimitFilter(PIPER, PIPER_DT)
        f.reset(np.zeros(6), np.full(6, 10.0), np.full(6, -10.0))
        assert np.all(f.v_rad_s == 3.0) and np.all(f.a_rad_s2 == -5.0)

    def test_errors(self) -> None:
        with pytest.raises(ValueError, match="dt_s"):
            JointLimitFilter(PIPER, 0.0)
        with pytest.raises(ValueError, match="dt_s"):
            JointLimitFilter(PIPER, math.nan)
        with pytest.raises(ValueError, match="no room on joint 0"):
            JointLimitFilter(PIPER, PIPER_DT, position_margin_rad=3.0)
        with pytest.raises(ValueError, match="position_margin_rad"):
            JointLimitFilter(PIPER, PIPER_DT, position_margin_rad=-0.1)
        f = JointLimitFilter(PIPER, PIPER_DT, position_margin_rad=np.full(6, 0.01))
        with pytest.raises(RuntimeError, match="reset"):
            f.step(np.zeros(6))
        with pytest.raises(RuntimeError, match="reset"):
            f.stop_step()
        with pytest.raises(ValueError, match="shape"):
            f.reset(np.zeros(5))
        with pytest.raises(ValueError, match="finite"):
            f.reset(np.full(6, np.nan))
        with pytest.raises(ValueError, match="finite"):
            f.reset(np.zeros(6), np.full(6, np.inf))
        f.reset(np.zeros(6))
        with pytest.raises(ValueError, match="shape"):
            f.step(np.zeros(7))
        with pytest.raises(ValueError, match="shape"):
            f.step(0.0)  # a scalar is not broadcast to every joint
        for scale in (-0.1, 1.5, math.nan):
            with pytest.raises(ValueError, match="speed_scale"):
                f.step(np.zeros(6), speed_scale=scale)
        with pytest.raises(ValueError, match="shape"):
            FilterResult(np.zeros(2), np.zeros(3), np.zeros(2), False, np.zeros(2, dtype=np.int64))


def test_the_braking_path_is_the_filters_own_braking():
    """``braking_path`` (what the workspace check samples) from a state is where the filter's
    halted stream (``speed_scale=0``) goes from that state, tick by tick, until every joint
    rests; the joints stop at different times."""
    lim = _limits(3, 3.0, 5.0, 50.0)
    f = JointLimitFilter(lim, 0.005)
    q0, v0, a0 = np.array([0.1, -0.2, 0.3]), np.array([0.6, -0.3, 0.05]), np.array([4.0, -1.0, 0.0])
    out = np.empty((400, 3))
    m = f.braking_path(q0, v0, a0, out)
    f.reset(q0, v0, a0)
    halted = [f.step(np.zeros(3), speed_scale=0.0).position_rad.copy() for _ in range(m + 5)]
    assert 20 < m < 400
    np.testing.assert_allclose(out[:m], halted[:m], atol=1e-12)
    assert np.allclose(halted[m - 1], halted[m + 4])  # at rest at its end
    stopped = [int(np.flatnonzero(np.abs(np.diff(out[:m, j])) > 1e-12).max()) for j in range(3)]
    assert len(set(stopped)) == 3, stopped  # each joint at its own time
