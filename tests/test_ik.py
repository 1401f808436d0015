"""Tests for controller.ik and controller.ik_kernels: accuracy while streaming, jump settling,
hard joint limits inside the solver, damping at singularities, the 7-joint posture term, and
the status of each solve."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.ik import DifferentialIK, IKConfig, IKOutput, IKStatus
from controller.ik_kernels import cholesky_solve, damped_step, pose_error

DEG = np.pi / 180.0


def _ik(robots, name: str, **overrides) -> tuple[DifferentialIK, object]:
    loaded = robots[name]
    spec = loaded.arm_specs["left"]
    cfg = loaded.config.ik.model_copy(update=overrides)
    return DifferentialIK(loaded.description.pinocchio_arm("left"), spec.limits, cfg), loaded


def _true_error(ik, q, p, R) -> tuple[float, float]:
    """Exact TCP error at q by forward kinematics (the solver may report a first-order prediction)."""
    T = ik.forward(q)
    return float(np.linalg.norm(T.translation - p)), float(np.linalg.norm(pin.log3(R @ T.rotation.T)))


def _run_to_convergence(ik, p, R, q, dt, out, max_ticks=300, tol_m=1e-4, tol_rad=0.01 * DEG):
    for tick in range(1, max_ticks + 1):
        ik.solve(p, R, q, dt, out)
        q = out.q_rad.copy()
        pos, rot = _true_error(ik, q, p, R)
        if pos <= tol_m and rot <= tol_rad:
            return tick, q
    return None, q


@pytest.mark.parametrize("name", ["piper", "realman", "aloha"])
def test_streamed_target_tracked_to_a_tenth_of_a_millimetre(robots, name):
    """A smooth teleop-like target stream (8 cm/s, 20 deg/s): after it stops, the error is
    <= 0.1 mm and <= 0.01 deg within a few ticks, and while moving it stays sub-millimetre."""
    ik, loaded = _ik(robots, name)
    dt = loaded.config.dt_s
    q = np.array(loaded.config.home_rad)
    T0 = ik.forward(q)
    out = IKOutput(ik.n)
    moving_err = []
    n_move = int(3.0 / dt)
    for k in range(n_move + int(0.5 / dt)):
        s = min(k, n_move) * dt
        offset = 0.04 * np.array([np.sin(2.0 * s), np.sin(1.3 * s), 0.5 * np.sin(1.7 * s)])
        R = pin.exp3(np.array([0.0, 0.0, 0.35 * np.sin(s)])) @ T0.rotation
        ik.solve(T0.translation + offset, R, q, dt, out)
        q = out.q_rad.copy()
        if k < n_move:
            moving_err.append(_true_error(ik, q, T0.translation + offset, R)[0])
    assert max(moving_err[10:]) < 1e-3, f"moving error {max(moving_err[10:]) * 1e3:.3f} mm"
    pos, rot = _true_error(ik, q, T0.translation + offset, R)
    assert pos <= 1e-4 and rot <= 0.01 * DEG
    assert out.status is IKStatus.CONVERGED


@pytest.mark.parametrize("name", ["piper", "realman", "aloha"])
def test_teleop_jump_settles_within_ten_ticks_or_the_velocity_bound(robots, name):
    """Teleop-sized jumps (the anchors' NEAR set: q0 + N(0, 0.05 rad) per joint, a few cm; and
    5 cm Cartesian jumps). Settled = 0.1 mm and 0.01 deg. A solver that respects v_max cannot
    beat ceil(max|dq| / (v_max dt)) ticks (PIPER at 200 Hz: 10 ticks = 50 ms, i.e. ~1 m/s).
    Claim: NEAR jumps settle in <= 10 ticks, or <= 3 ticks past that bound where the limits
    alone need longer; 5 cm jumps settle at the bound in the median and within 5 ticks of it
    for 90 % of jumps (a curved joint path or a limit met on the way costs the rest)."""
    ik, loaded = _ik(robots, name)
    spec = loaded.arm_specs["left"]
    lim = spec.limits
    dt = loaded.config.dt_s
    home = np.array(loaded.config.home_rad)
    rng = np.random.default_rng(11)
    out = IKOutput(ik.n)
    settled = {"near": [], "cartesian": []}
    attempts = {"near": 0, "cartesian": 0}
    while min(len(v) for v in settled.values()) < 40:
        q0 = np.clip(home + rng.normal(0.0, 0.3, ik.n), lim.position_min_rad + 0.3, lim.position_max_rad - 0.3)
        J = pin.computeFrameJacobian(ik._model, ik._model.createData(), q0, ik._fid, pin.LOCAL_WORLD_ALIGNED)
        if np.sqrt(np.linalg.det(J @ J.T)) < 3 * ik.manipulability_threshold:
            continue
        T0 = ik.forward(q0)
        for kind in settled:
            if len(settled[kind]) >= 40:
                continue
            attempts[kind] += 1
            if kind == "near":
                T = ik.forward(q0 + rng.normal(0.0, 0.05, ik.n))
                p, R = T.translation, T.rotation
            else:
                d = rng.normal(size=3)
                p, R = T0.translation + 0.05 * d / np.linalg.norm(d), T0.rotation
            ticks, q = _run_to_convergence(ik, p, R, q0.copy(), dt, out)
            if ticks is None:
                continue  # the local solution runs into a joint limit: not a settling question
            bound = int(np.ceil(np.max(np.abs(q - q0) / (lim.velocity_max_rad_s * dt))))
            settled[kind].append((ticks, bound))
            if kind == "near":
                assert ticks <= max(10, bound + 3), f"near jump: {ticks} ticks, velocity bound {bound}"
    assert len(settled["near"]) / attempts["near"] > 0.95
    assert len(settled["cartesian"]) / attempts["cartesian"] > 0.85
    cart = np.array(settled["cartesian"])
    excess = cart[:, 0] - np.maximum(cart[:, 1], 1)
    assert np.median(excess) <= 1 and np.percentile(excess, 90) <= 5, f"excess ticks {np.sort(excess)}"
    if name == "aloha":  # 50 Hz: 10 ticks = 200 ms, enough for most 5 cm jumps at these speeds
        assert np.mean(cart[:, 0] <= 10) > 0.5


def test_reported_error_is_the_first_order_prediction_or_exact(robots):
    """Default: the error after a step is the linearised residual (within 5 um of the truth for
    streaming-sized steps); with exact_error it is the FK error itself."""
    for exact in (False, True):
        ik, loaded = _ik(robots, "piper", exact_error=exact)
        q = np.array(loaded.config.home_rad)
        T0 = ik.forward(q)
        out = IKOutput(ik.n)
        for k in range(200):
            p = T0.translation + np.array([0.0004 * k, 0.0, 0.0002 * k])
            ik.solve(p, T0.rotation, q, loaded.config.dt_s, out)
            q = out.q_rad.copy()
            pos, rot = _true_error(ik, q, p, T0.rotation)
            if exact:
                assert out.position_error_m == pytest.approx(pos, abs=1e-12)
                assert out.orientation_error_rad == pytest.approx(rot, abs=1e-9)
            else:
                assert abs(out.position_error_m - pos) < 5e-6 and abs(out.orientation_error_rad - rot) < 1e-4


def test_warm_start_from_the_measured_state_converges_in_one_tick(robots):
    """Seeded with the measured configuration of the target, the solve is immediate."""
    ik, loaded = _ik(robots, "piper")
    q = np.array(loaded.config.home_rad)
    T = ik.forward(q)
    out = IKOutput(ik.n)
    assert ik.solve(T.translation, T.rotation, q, loaded.config.dt_s, out) is IKStatus.CONVERGED
    assert out.iterations == 0
    np.testing.assert_array_equal(out.q_rad, q)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31 - 1),
    reach_scale=st.floats(0.0, 2.5),
    name=st.sampled_from(["piper", "realman", "aloha"]),
)
def test_no_solution_ever_leaves_the_joint_limits(robots, seed, reach_scale, name):
    """Random, far, unreachable and limit-straddling targets: every solution stays inside the
    position limits (minus the margin) and every step inside v_max * dt - with no clipping after."""
    ik, loaded = _ik(robots, name)
    lim = loaded.arm_specs["left"].limits
    margin = loaded.config.ik.position_margin_rad
    dt = loaded.config.dt_s
    rng = np.random.default_rng(seed)
    q = rng.uniform(lim.position_min_rad + margin, lim.position_max_rad - margin)
    out = IKOutput(ik.n)
    shoulder = ik.shoulder_position()
    for _ in range(30):
        direction = rng.normal(size=3)
        p = shoulder + reach_scale * ik.reach_m * rng.uniform() * direction / np.linalg.norm(direction)
        R = pin.exp3(rng.normal(size=3))
        q_before = q.copy()
        ik.solve(p, R, q, dt, out)
        q = out.q_rad.copy()
        assert np.all(q >= lim.position_min_rad + margin - 1e-12)
        assert np.all(q <= lim.position_max_rad - margin + 1e-12)
        assert np.all(np.abs(q - q_before) <= lim.velocity_max_rad_s * dt * (1 + 1e-9) + 1e-15)


@pytest.mark.parametrize(("name", "joint", "dq"), [
    ("piper", 2, [0.0, 0.002, 0.004, 0.0, 0.002, 0.0]),
    ("realman", 1, [0.0, 0.004, 0.0, 0.003, 0.0, 0.0, 0.0]),
])
def test_saturated_joint_is_compensated_not_clipped(robots, name, joint, dq):
    """A joint at its limit, a target that would need it beyond: the solver fixes that joint at
    the bound and re-solves with the others. Its pose error is well under what solving without
    the limit and clipping the joint afterwards leaves (the "clipped after" approach)."""
    ik, loaded = _ik(robots, name)
    lim = loaded.arm_specs["left"].limits
    margin = loaded.config.ik.position_margin_rad
    q0 = np.array(loaded.config.home_rad)
    q0[joint] = lim.position_max_rad[joint] - margin
    goal = ik.forward(q0 + np.array(dq))
    out = IKOutput(ik.n)
    ik.solve(goal.translation, goal.rotation, q0, loaded.config.dt_s, out)
    assert out.limited_mask[joint]
    assert out.q_rad[joint] == pytest.approx(q0[joint], abs=1e-12)
    ours = np.hypot(out.position_error_m, out.orientation_error_rad)

    wide = type(lim)(lim.position_min_rad - 10, lim.position_max_rad + 10, lim.velocity_max_rad_s,
                     lim.acceleration_max_rad_s2, lim.jerk_max_rad_s3)
    free = DifferentialIK(loaded.description.pinocchio_arm("left"), wide, loaded.config.ik)
    free.solve(goal.translation, goal.rotation, q0, loaded.config.dt_s, out)
    clipped = out.q_rad.copy()
    clipped[joint] = min(clipped[joint], q0[joint])
    T = ik.forward(clipped)
    theirs = np.hypot(np.linalg.norm(T.translation - goal.translation),
                      np.linalg.norm(pin.log3(goal.rotation @ T.rotation.T)))
    assert ours < 0.5 * theirs, f"constrained {ours:.2e} vs clipped {theirs:.2e}"


def test_damping_bounds_joint_speed_at_a_singularity(robots):
    """PIPER with J5 = 0 (J4 and J6 aligned): a target that asks for motion along the lost
    direction gets a bounded, damped step and the NEAR_SINGULAR status."""
    ik, loaded = _ik(robots, "piper")
    q = np.array([0.0, 1.4, -1.0, 0.0, 0.0, 0.0])
    T = ik.forward(q)
    out = IKOutput(ik.n)
    R = pin.exp3(np.array([0.05, 0.0, 0.0])) @ T.rotation
    status = ik.solve(T.translation, R, q, loaded.config.dt_s, out)
    assert status is IKStatus.NEAR_SINGULAR
    assert out.manipulability < ik.manipulability_threshold
    assert np.all(np.isfinite(out.q_rad))
    assert np.all(np.abs(out.q_rad - q) <= loaded.arm_specs["left"].limits.velocity_max_rad_s * loaded.config.dt_s + 1e-12)


def test_unreachable_target_is_reported(robots):
    ik, loaded = _ik(robots, "piper")
    q = np.array(loaded.config.home_rad)
    out = IKOutput(ik.n)
    far = ik.shoulder_position() + np.array([2.0, 0.0, 0.0])
    statuses = set()
    for _ in range(50):
        statuses.add(ik.solve(far, np.eye(3), q, loaded.config.dt_s, out))
        q = out.q_rad.copy()
    assert IKStatus.UNREACHABLE in statuses
    assert out.status is IKStatus.UNREACHABLE


@pytest.mark.parametrize(("name", "joint", "stretched"), [("piper", 2, -2.756), ("realman", 3, 0.0), ("aloha", 2, 0.172)])
def test_reaching_out_of_range_the_ik_keeps_the_elbow_on_its_side(robots, name, joint, stretched):
    """A target 1 m beyond the reach: without the robot file's own bound on the elbow joint the
    IK stretched the elbow onto its singularity or through it into the mirror elbow (in the
    control loop: all three arms, which then never followed the hand back); with it, the elbow
    stops short, and a target back home is reached again."""
    ik, loaded = _ik(robots, name)
    home = np.array(loaded.config.home_rad)
    T = ik.forward(home)
    out = IKOutput(ik.n)
    q, dt = home.copy(), loaded.config.dt_s
    far = T.translation + np.array([1.0, 0.0, 0.0])
    elbow = []
    for _ in range(400):
        ik.solve(far, T.rotation, q, dt, out)
        q = out.q_rad.copy()
        elbow.append(q[joint])
    assert min(elbow) > stretched + 0.05, f"{name}: elbow joint {joint} at {min(elbow):.3f} rad"
    _, q = _run_to_convergence(ik, T.translation, T.rotation, q, dt, out, max_ticks=2000)
    assert np.linalg.norm(ik.forward(q).translation - T.translation) < 1e-3
    unbounded = ik.config.model_copy(update={"position_min_rad": None})
    free = DifferentialIK(loaded.description.pinocchio_arm("left"), loaded.arm_specs["left"].limits, unbounded)
    q = home.copy()
    for _ in range(400):
        free.solve(far, T.rotation, q, dt, out)
        q = out.q_rad.copy()
    # Unbounded, it stretches the elbow onto the singularity (Realman: stops there) or through it.
    assert q[joint] < stretched + 0.01, f"{name}: the unbounded IK kept the elbow at {q[joint]:.3f}; is the bound still needed?"


def test_the_ik_bounds_must_fit_the_arm(robots):
    loaded = robots["piper"]
    arm, limits = loaded.description.pinocchio_arm("left"), loaded.arm_specs["left"].limits
    with pytest.raises(ValueError, match="ik.position_min_rad has 3 entries, the arm 6 joints"):
        DifferentialIK(arm, limits, IKConfig(position_min_rad=[None, None, -2.7]))
    with pytest.raises(ValueError, match=r"empty range for joint\(s\) \[2\]"):
        DifferentialIK(arm, limits, IKConfig(position_min_rad=[None, None, -0.5, None, None, None],
                                             position_max_rad=[None, None, -0.6, None, None, None]))
    with pytest.raises(Exception, match="finite numbers or null"):
        IKConfig(position_max_rad=[None, float("nan")])


def test_limited_status_during_a_velocity_bound_jump(robots):
    ik, loaded = _ik(robots, "piper")
    q = np.array(loaded.config.home_rad)
    T = ik.forward(q)
    out = IKOutput(ik.n)
    assert ik.solve(T.translation + np.array([0.0, 0.0, 0.05]), T.rotation, q, loaded.config.dt_s, out) is IKStatus.LIMITED
    assert out.limited_mask.any()


def test_redundant_arm_posture_moves_only_in_the_null_space(robots):
    """RM75-B holding a fixed TCP pose with the elbow swung away from the rest posture (a pure
    self-motion): the null-space term brings it back while the TCP stays within 0.1 mm."""
    ik, loaded = _ik(robots, "realman")
    posture = np.array(loaded.config.ik.posture_rad)
    T = ik.forward(posture)
    J = pin.computeFrameJacobian(ik._model, ik._model.createData(), posture, ik._fid, pin.LOCAL_WORLD_ALIGNED)
    null = np.linalg.svd(J)[2][-1]  # the self-motion direction at the posture
    # Move along the self-motion manifold: step along the null space, re-solve the TCP exactly.
    no_posture = DifferentialIK(loaded.description.pinocchio_arm("left"), loaded.arm_specs["left"].limits,
                                loaded.config.ik.model_copy(update={"posture_gain_per_s": 0.0}))
    out = IKOutput(ik.n)
    q = posture.copy()
    for _ in range(30):
        q = q + 0.01 * null
        for _ in range(5):
            no_posture.solve(T.translation, T.rotation, q, 0.02, out)
            q = out.q_rad.copy()
    start = np.linalg.norm(q - posture)
    assert start > 0.2
    dt = loaded.config.dt_s
    max_err = 0.0
    for _ in range(int(2.0 / dt)):
        ik.solve(T.translation, T.rotation, q, dt, out)
        q = out.q_rad.copy()
        max_err = max(max_err, float(np.linalg.norm(ik.forward(q).translation - T.translation)))
    assert np.linalg.norm(q - posture) < 0.1 * start
    assert max_err < 1e-4, f"posture motion disturbed the TCP by {max_err * 1e3:.3f} mm"


def test_posture_off_for_non_redundant_arms(robots):
    ik, loaded = _ik(robots, "piper")
    assert not ik._redundant


def test_config_validation():
    with pytest.raises(Exception):
        IKConfig(max_iterations=0)
    with pytest.raises(Exception):
        IKConfig(damping=-1.0)
    with pytest.raises(Exception):
        IKConfig(posture_rad=[0.0, float("nan")])


def test_kernels_match_numpy_and_pinocchio():
    rng = np.random.default_rng(0)
    for _ in range(50):
        R_t = pin.exp3(rng.normal(size=3) * rng.uniform(0, 3.1))
        R = pin.exp3(rng.normal(size=3) * rng.uniform(0, 3.1))
        p_t, p = rng.normal(size=3), rng.normal(size=3)
        e = np.zeros(6)
        pos, rot = pose_error(p_t, R_t, p, R, e)
        np.testing.assert_allclose(e[:3], p_t - p)
        np.testing.assert_allclose(pin.exp3(e[3:]), R_t @ R.T, atol=1e-9)
        assert pos == pytest.approx(np.linalg.norm(p_t - p)) and rot == pytest.approx(np.linalg.norm(e[3:]))
        A = rng.normal(size=(6, 6))
        A = A @ A.T + np.eye(6)
        b = rng.normal(size=6)
        np.testing.assert_allclose(cholesky_solve(A, b), np.linalg.solve(A, b), rtol=1e-9)
    # Half-turn branch of the rotation error.
    e = np.zeros(6)
    _, rot = pose_error(np.zeros(3), pin.exp3(np.array([0.0, np.pi - 1e-6, 0.0])), np.zeros(3), np.eye(3), e)
    assert rot == pytest.approx(np.pi - 1e-6, abs=1e-6)
    np.testing.assert_allclose(np.abs(e[3:]) / rot, [0, 1, 0], atol=1e-6)


def test_damped_step_without_active_bounds_is_the_dls_solution():
    rng = np.random.default_rng(1)
    J = rng.normal(size=(6, 7))
    e = rng.normal(size=6) * 1e-3
    q = np.zeros(7)
    x = np.zeros(7)
    limited = np.zeros(7, dtype=bool)
    lam = 1e-6
    manip, used = damped_step(J, e, q, q - 10, q + 10, np.zeros(7), lam, 1e-3, 0.0, x, limited)
    np.testing.assert_allclose(x, J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), e), rtol=1e-8)
    assert manip == pytest.approx(np.sqrt(np.linalg.det(J @ J.T + lam * np.eye(6))), rel=1e-9)
    assert used == lam and not limited.any()
