"""Tests for ``controller/pose_filter.py``: the Kalman filter over VR hand-controller poses."""

from __future__ import annotations

import math

import numpy as np
import pydantic
import pytest
from filterpy.kalman import KalmanFilter
from scipy.spatial.transform import Rotation

import controller.pose_filter as pose_filter_module
import controller.pose_filter_kernels as kernels_module
from controller.pose_filter import (
    FilterStatus,
    FilterUpdate,
    PoseFilter,
    PoseFilterConfig,
    PoseFilterCounters,
)
from drivers.types import Pose

RATE_HZ = 72.0
DT_S = 1.0 / RATE_HZ
IDENTITY_WXYZ = np.array([1.0, 0.0, 0.0, 0.0])


# ------------------------------------------------------------------------------- helpers


def _quat_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Reference exp map (scipy), returned as wxyz."""
    x, y, z, w = Rotation.from_rotvec(rotvec).as_quat()
    return np.array([w, x, y, z])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Reference Hamilton product (scipy), wxyz in and out."""
    ra = Rotation.from_quat([a[1], a[2], a[3], a[0]])
    rb = Rotation.from_quat([b[1], b[2], b[3], b[0]])
    x, y, z, w = (ra * rb).as_quat()
    return np.array([w, x, y, z])


def _angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Rotation angle [rad] between two unit wxyz quaternions, sign-insensitive.

    Uses atan2 on the relative rotation a⁻¹ ⊗ b, not acos of the dot product, which loses half
    its digits near zero.
    """
    w = float(np.dot(a, b))
    v = a[0] * b[1:] - b[0] * a[1:] - np.cross(a[1:], b[1:])
    return 2.0 * math.atan2(float(np.linalg.norm(v)), abs(w))


def _linear_stream(n: int, velocity_m_s: np.ndarray, t0_s: float = 0.0) -> list[Pose]:
    """Noise-free samples at RATE_HZ of a point moving at constant velocity, fixed orientation."""
    return [
        Pose(velocity_m_s * (k * DT_S), IDENTITY_WXYZ, t0_s + k * DT_S) for k in range(n)
    ]


def _feed(f: PoseFilter, poses: list[Pose]) -> list[FilterUpdate]:
    return [f.update(p) for p in poses]


def _assert_pose_equal(a: Pose | None, b: Pose | None) -> None:
    assert a is not None and b is not None
    np.testing.assert_array_equal(a.position_m, b.position_m)
    np.testing.assert_array_equal(a.quat_wxyz, b.quat_wxyz)
    assert a.stamp_s == b.stamp_s


def _rotating_stream(
    rng: np.random.Generator,
    n: int,
    rate_rad_s: float,
    axis: np.ndarray,
    noise_rad: float,
    jitter_s: float,
) -> tuple[np.ndarray, list[Pose], list[np.ndarray]]:
    """Samples of a body spinning at constant angular velocity; returns stamps, poses, truth."""
    axis = axis / np.linalg.norm(axis)
    q0 = _quat_from_rotvec(np.array([0.3, -0.2, 0.1]))
    stamps = np.arange(n) * DT_S + rng.uniform(-jitter_s, jitter_s, n)
    poses, truth = [], []
    for t in stamps:
        q_true = _quat_mul(q0, _quat_from_rotvec(axis * rate_rad_s * t))
        q_meas = _quat_mul(q_true, _quat_from_rotvec(rng.normal(0.0, noise_rad, 3)))
        position = np.array([0.1, 0.2, 0.3]) + 0.02 * np.array([math.sin(t), math.cos(t), t])
        poses.append(Pose(position, q_meas, t))
        truth.append(q_true)
    return stamps, poses, truth


# ------------------------------------------------------------------------------- API


def test_all_names_exist() -> None:
    for name in pose_filter_module.__all__:
        assert hasattr(pose_filter_module, name), name


def test_fresh_filter_has_no_estimate() -> None:
    f = PoseFilter()
    assert f.estimate(0.0) is None
    assert f.last_accepted_stamp_s is None
    assert f.velocity_m_s is None
    assert f.angular_velocity_rad_s is None
    assert f.counters == PoseFilterCounters()


def test_first_sample_initialises_at_the_sample() -> None:
    f = PoseFilter()
    q = _quat_from_rotvec(np.array([0.1, 0.2, -0.3]))
    result = f.update(Pose([0.1, 0.2, 0.3], q, 5.0))
    assert result.status is FilterStatus.INITIALISED
    assert result.accepted
    est = f.estimate(5.0)
    assert est is not None
    np.testing.assert_allclose(est.position_m, [0.1, 0.2, 0.3], atol=1e-12)
    assert _angle_between(est.quat_wxyz, q) < 1e-9
    assert f.last_accepted_stamp_s == 5.0
    assert f.counters == PoseFilterCounters(accepted=1)


def test_rejects_non_filter_config() -> None:
    with pytest.raises(TypeError, match="PoseFilterConfig"):
        PoseFilter(config={"max_jump_m": 0.1})  # type: ignore[arg-type]


def test_estimate_rejects_nonfinite_time() -> None:
    f = PoseFilter()
    f.update(Pose([0, 0, 0], IDENTITY_WXYZ, 0.0))
    with pytest.raises(ValueError, match="finite"):
        f.estimate(float("nan"))


# ------------------------------------------------------------------------------- non-finite input

NAN = float("nan")
INF = float("inf")


@pytest.mark.parametrize(
    ("position", "quat", "stamp_offset_s"),
    [
        pytest.param([NAN, 0.0, 0.0], IDENTITY_WXYZ, DT_S, id="position-nan"),
        pytest.param([0.0, INF, 0.0], IDENTITY_WXYZ, DT_S, id="position-inf"),
        pytest.param([0.0, 0.0, -INF], IDENTITY_WXYZ, DT_S, id="position-neg-inf"),
        pytest.param([0.0, 0.0, 0.0], [1.0, NAN, 0.0, 0.0], DT_S, id="quat-nan"),
        pytest.param([0.0, 0.0, 0.0], [INF, 0.0, 0.0, 0.0], DT_S, id="quat-inf"),
        pytest.param([0.0, 0.0, 0.0], IDENTITY_WXYZ, NAN, id="stamp-nan"),
        pytest.param([0.0, 0.0, 0.0], IDENTITY_WXYZ, INF, id="stamp-inf"),
    ],
)
def test_nonfinite_sample_is_rejected_and_changes_nothing(
    position: list[float], quat: np.ndarray, stamp_offset_s: float
) -> None:
    f = PoseFilter()
    stream = _linear_stream(30, np.array([0.3, 0.0, -0.1]))
    _feed(f, stream[:20])
    last = stream[19].stamp_s
    probe_times = (last, last + 0.02, last + 1.0)
    before = [f.estimate(t) for t in probe_times]
    velocity_before = f.velocity_m_s

    result = f.update(Pose(position, quat, last + stamp_offset_s))

    assert result.status is FilterStatus.REJECTED_NONFINITE
    assert not result.accepted
    assert f.counters == PoseFilterCounters(accepted=20, rejected_nonfinite=1)
    assert f.last_accepted_stamp_s == last
    for t, b in zip(probe_times, before):
        _assert_pose_equal(f.estimate(t), b)
    np.testing.assert_array_equal(f.velocity_m_s, velocity_before)
    # The stream carries on as if the bad sample never came.
    assert all(r.status is FilterStatus.ACCEPTED for r in _feed(f, stream[20:]))


def test_nonfinite_first_sample_does_not_initialise() -> None:
    f = PoseFilter()
    assert f.update(Pose([NAN, 0, 0], IDENTITY_WXYZ, 0.0)).status is FilterStatus.REJECTED_NONFINITE
    assert f.estimate(0.0) is None
    assert f.update(Pose([0, 0, 0], IDENTITY_WXYZ, 0.1)).status is FilterStatus.INITIALISED


# ------------------------------------------------------------------------------- quaternion norm


def test_unnormalised_quaternion_is_normalised_and_accepted() -> None:
    f = PoseFilter()
    q = _quat_from_rotvec(np.array([0.0, 0.0, 0.4]))
    assert f.update(Pose([0, 0, 0], 0.9 * q, 0.0)).status is FilterStatus.INITIALISED
    result = f.update(Pose([0, 0, 0], 0.9 * q, DT_S))
    assert result.status is FilterStatus.ACCEPTED
    assert result.jump_rad is not None and result.jump_rad < 1e-9
    est = f.estimate(DT_S)
    assert est is not None
    assert np.linalg.norm(est.quat_wxyz) == pytest.approx(1.0, abs=1e-12)
    assert _angle_between(est.quat_wxyz, q) < 1e-9


@pytest.mark.parametrize("scale", [0.1, 0.49, 2.01, 10.0, 0.0])
def test_badly_scaled_quaternion_is_rejected(scale: float) -> None:
    f = PoseFilter()
    f.update(Pose([0, 0, 0], IDENTITY_WXYZ, 0.0))
    before = f.estimate(0.01)
    result = f.update(Pose([0, 0, 0], scale * IDENTITY_WXYZ, DT_S))
    assert result.status is FilterStatus.REJECTED_BAD_QUATERNION
    assert f.counters.rejected_bad_quaternion == 1
    assert f.counters.accepted == 1
    _assert_pose_equal(f.estimate(0.01), before)


def test_badly_scaled_first_quaternion_does_not_initialise() -> None:
    f = PoseFilter()
    result = f.update(Pose([0, 0, 0], 0.1 * IDENTITY_WXYZ, 0.0))
    assert result.status is FilterStatus.REJECTED_BAD_QUATERNION
    assert f.estimate(0.0) is None


# ------------------------------------------------------------------------------- teleports


def test_position_teleport_is_rejected_and_not_passed_on() -> None:
    f = PoseFilter()
    velocity = np.array([0.4, 0.0, 0.0])
    stream = _linear_stream(80, velocity)
    k_bad = 40
    bad = stream[k_bad]
    stream[k_bad] = Pose(bad.position_m + [0.0, 0.3, 0.0], bad.quat_wxyz, bad.stamp_s)

    for k, pose in enumerate(stream):
        result = f.update(pose)
        if k == k_bad:
            assert result.status is FilterStatus.REJECTED_JUMP
            assert result.jump_m == pytest.approx(0.3, abs=0.005)
        else:
            assert result.accepted, k
        # Whatever happened, the estimate stays on the smooth path.
        est = f.estimate(pose.stamp_s)
        assert est is not None
        if k > 5:
            assert np.linalg.norm(est.position_m - velocity * pose.stamp_s) < 0.002, k
    assert f.counters == PoseFilterCounters(accepted=79, rejected_jump=1)


def test_orientation_teleport_is_rejected_and_not_passed_on() -> None:
    f = PoseFilter()
    q_bad = _quat_from_rotvec(np.array([0.0, 0.0, math.pi / 2]))
    stream = _linear_stream(80, np.array([0.0, 0.1, 0.0]))
    k_bad = 40
    bad = stream[k_bad]
    stream[k_bad] = Pose(bad.position_m, q_bad, bad.stamp_s)

    for k, pose in enumerate(stream):
        result = f.update(pose)
        if k == k_bad:
            assert result.status is FilterStatus.REJECTED_JUMP
            assert result.jump_rad == pytest.approx(math.pi / 2, abs=0.01)
        else:
            assert result.accepted, k
        est = f.estimate(pose.stamp_s)
        assert est is not None
        assert _angle_between(est.quat_wxyz, IDENTITY_WXYZ) < 1e-3, k
    assert f.counters == PoseFilterCounters(accepted=79, rejected_jump=1)


def test_jump_is_measured_from_the_prediction_not_the_last_sample() -> None:
    """A fast hand moves far between samples; the gate must allow for its velocity."""
    f = PoseFilter()
    velocity = np.array([1.5, 0.0, 0.0])  # 21 mm per sample at 72 Hz
    stream = _linear_stream(41, velocity)
    assert all(r.accepted for r in _feed(f, stream[:40]))
    on_track = f.update(stream[40])
    assert on_track.status is FilterStatus.ACCEPTED
    assert on_track.jump_m is not None and on_track.jump_m < 1e-3
    # A hand that stopped dead is ~21 mm from the prediction, though 0 mm from the last sample.
    g = PoseFilter()
    _feed(g, stream[:40])
    stopped = g.update(Pose(stream[39].position_m, IDENTITY_WXYZ, stream[40].stamp_s))
    assert stopped.jump_m == pytest.approx(float(np.linalg.norm(velocity)) * DT_S, rel=0.05)


# ------------------------------------------------------------------------------- sign flips


def test_sign_flips_give_identical_estimates() -> None:
    rng = np.random.default_rng(1234)
    stamps, poses, _ = _rotating_stream(
        rng, 200, rate_rad_s=2.0, axis=np.array([0.2, 1.0, -0.5]), noise_rad=0.005, jitter_s=0.003
    )
    flipped = [
        Pose(p.position_m, -p.quat_wxyz if k % 2 == 0 else p.quat_wxyz, p.stamp_s)
        for k, p in enumerate(poses)
    ]
    f_plain, f_flip = PoseFilter(), PoseFilter()
    for k, (a, b) in enumerate(zip(poses, flipped)):
        ra, rb = f_plain.update(a), f_flip.update(b)
        assert ra.status is rb.status
        assert rb.accepted, k
        if rb.jump_rad is not None:
            assert rb.jump_rad < 0.1  # a flip is not a 360° jump
        for t in (stamps[k], stamps[k] + 0.03):
            ea, eb = f_plain.estimate(t), f_flip.estimate(t)
            assert ea is not None and eb is not None
            np.testing.assert_allclose(eb.position_m, ea.position_m, rtol=0, atol=1e-9)
            np.testing.assert_allclose(eb.quat_wxyz, ea.quat_wxyz, rtol=0, atol=1e-9)
    counters = f_flip.counters
    assert counters.accepted == len(poses)
    assert counters == f_plain.counters
    # The stream turned 2 rad/s for ~2.8 s, through w < 0: the estimate stays continuous.
    np.testing.assert_allclose(f_flip.angular_velocity_rad_s, f_plain.angular_velocity_rad_s, atol=1e-9)


# ------------------------------------------------------------------------------- tracking quality


def test_constant_velocity_has_small_error_and_no_lag() -> None:
    rng = np.random.default_rng(7)
    n = int(2.0 * RATE_HZ)
    direction = np.array([0.6, 0.8, 0.0])
    velocity = 0.5 * direction
    p0 = np.array([0.2, -0.1, 0.9])
    stamps = np.arange(n) * DT_S + rng.uniform(-0.003, 0.003, n)
    f = PoseFilter()
    errors, velocities = [], []
    for t in stamps:
        truth = p0 + velocity * t
        assert f.update(Pose(truth + rng.normal(0.0, 0.001, 3), IDENTITY_WXYZ, t)).accepted
        est = f.estimate(t)
        assert est is not None
        if t > 0.5:
            errors.append(est.position_m - truth)
            velocities.append(f.velocity_m_s)
    errors_m = np.array(errors)
    mean_error_m = float(np.mean(np.linalg.norm(errors_m, axis=1)))
    along_track_bias_m = float(np.mean(errors_m @ direction))
    assert mean_error_m < 0.002, mean_error_m
    assert abs(along_track_bias_m) < 0.001, along_track_bias_m
    # With hands' high process noise the velocity is noisy (~0.1 m/s per sample), but unbiased.
    np.testing.assert_allclose(np.mean(velocities, axis=0), velocity, atol=0.02)


def test_uses_measured_dt_not_a_nominal_rate() -> None:
    """Noise-free constant velocity with intervals of 5–25 ms: exact only if dt comes from stamps."""
    rng = np.random.default_rng(21)
    velocity = np.array([0.5, -0.3, 0.2])
    stamps = np.cumsum(rng.uniform(0.005, 0.025, 150))
    f = PoseFilter()
    for k, t in enumerate(stamps):
        assert f.update(Pose(velocity * t, IDENTITY_WXYZ, t)).accepted
        if t > 0.5:
            est = f.estimate(t)
            assert est is not None
            assert np.linalg.norm(est.position_m - velocity * t) < 1e-4, k
            np.testing.assert_allclose(f.velocity_m_s, velocity, atol=0.01)


def test_sinusoid_rms_error() -> None:
    rng = np.random.default_rng(11)
    n = int(3.0 * RATE_HZ)
    amplitude_m, freq_hz = 0.05, 1.0
    stamps = np.arange(n) * DT_S + rng.uniform(-0.003, 0.003, n)
    f = PoseFilter()
    sq_errors = []
    for t in stamps:
        truth = np.array([amplitude_m * math.sin(2 * math.pi * freq_hz * t), 0.0, 0.3])
        assert f.update(Pose(truth + rng.normal(0.0, 0.001, 3), IDENTITY_WXYZ, t)).accepted
        est = f.estimate(t)
        assert est is not None
        if t > 0.5:
            sq_errors.append(float(np.sum((est.position_m - truth) ** 2)))
    rms_m = math.sqrt(float(np.mean(sq_errors)))
    assert rms_m < 0.005, rms_m


def test_constant_angular_velocity_is_tracked() -> None:
    rng = np.random.default_rng(3)
    axis = np.array([1.0, -2.0, 0.5])
    stamps, poses, truth = _rotating_stream(
        rng, int(2.0 * RATE_HZ), rate_rad_s=1.0, axis=axis, noise_rad=0.005, jitter_s=0.003
    )
    f = PoseFilter()
    errors_rad, rates_rad_s = [], []
    for t, pose, q_true in zip(stamps, poses, truth):
        assert f.update(pose).accepted
        est = f.estimate(t)
        assert est is not None
        if t > 0.5:
            errors_rad.append(_angle_between(est.quat_wxyz, q_true))
            rates_rad_s.append(f.angular_velocity_rad_s)
    assert max(errors_rad) < 0.02, max(errors_rad)
    # Body-frame rate (the spin is applied on the right of q0); noisy per sample, unbiased.
    np.testing.assert_allclose(np.mean(rates_rad_s, axis=0), axis / np.linalg.norm(axis), atol=0.05)


# ------------------------------------------------------------------------------- time handling


def test_out_of_order_and_duplicate_stamps_are_rejected() -> None:
    f = PoseFilter()
    stream = _linear_stream(20, np.array([0.2, 0.0, 0.0]))
    _feed(f, stream)
    last = stream[-1]
    before = f.estimate(last.stamp_s + 0.01)
    duplicate = f.update(Pose(last.position_m, last.quat_wxyz, last.stamp_s))
    older = f.update(Pose(stream[10].position_m, IDENTITY_WXYZ, stream[10].stamp_s))
    assert duplicate.status is FilterStatus.REJECTED_OUT_OF_ORDER
    assert older.status is FilterStatus.REJECTED_OUT_OF_ORDER
    assert f.counters == PoseFilterCounters(accepted=20, rejected_out_of_order=2)
    assert f.last_accepted_stamp_s == last.stamp_s
    _assert_pose_equal(f.estimate(last.stamp_s + 0.01), before)


def test_estimate_extrapolates_at_most_max_extrapolation() -> None:
    config = PoseFilterConfig(max_extrapolation_s=0.05)
    f = PoseFilter(config)
    velocity = np.array([0.5, -0.2, 0.1])
    stream = _linear_stream(60, velocity)
    _feed(f, stream)
    last = stream[-1].stamp_s
    at_limit = f.estimate(last + config.max_extrapolation_s)
    at_last = f.estimate(last)
    assert at_limit is not None and at_last is not None
    # It does extrapolate up to the limit...
    np.testing.assert_allclose(
        at_limit.position_m - at_last.position_m, velocity * config.max_extrapolation_s, atol=1e-4
    )
    # ...and no further, nor before the last sample.
    _assert_pose_equal(f.estimate(last + 1.0), at_limit)
    _assert_pose_equal(f.estimate(last - 0.5), at_last)
    assert at_limit.stamp_s == pytest.approx(last + config.max_extrapolation_s)


def test_estimate_does_not_change_the_state() -> None:
    rng = np.random.default_rng(5)
    _, poses, _ = _rotating_stream(
        rng, 60, rate_rad_s=1.5, axis=np.array([0.0, 0.0, 1.0]), noise_rad=0.005, jitter_s=0.003
    )
    quiet, probed = PoseFilter(), PoseFilter()
    for pose in poses:
        quiet.update(pose)
        probed.update(pose)
        for dt in (-0.1, 0.0, 0.004, 0.05, 2.0):
            probed.estimate(pose.stamp_s + dt)
    _assert_pose_equal(probed.estimate(poses[-1].stamp_s + 0.01), quiet.estimate(poses[-1].stamp_s + 0.01))


def test_gap_longer_than_max_gap_reinitialises() -> None:
    config = PoseFilterConfig(max_gap_s=0.5)
    f = PoseFilter(config)
    stream = _linear_stream(30, np.array([0.3, 0.0, 0.0]))
    _feed(f, stream)
    last = stream[-1].stamp_s
    far = np.array([1.0, 1.0, 1.0])
    q_far = _quat_from_rotvec(np.array([0.0, 2.0, 0.0]))
    # Within the gap, the same sample is a teleport...
    assert f.update(Pose(far, q_far, last + 0.4)).status is FilterStatus.REJECTED_JUMP
    # ...after it, it is the new truth.
    result = f.update(Pose(far, q_far, last + 0.6))
    assert result.status is FilterStatus.INITIALISED
    assert f.counters == PoseFilterCounters(accepted=31, rejected_jump=1, reinitialised=1)
    assert f.last_accepted_stamp_s == last + 0.6
    est = f.estimate(last + 0.6)
    assert est is not None
    np.testing.assert_allclose(est.position_m, far, atol=1e-12)
    assert _angle_between(est.quat_wxyz, q_far) < 1e-9
    np.testing.assert_array_equal(f.velocity_m_s, np.zeros(3))
    # And it tracks from there.
    assert f.update(Pose(far, q_far, last + 0.6 + DT_S)).status is FilterStatus.ACCEPTED


# ------------------------------------------------------------------------------- reset


def test_reset_forgets_state_but_keeps_counters() -> None:
    f = PoseFilter()
    _feed(f, _linear_stream(10, np.array([0.1, 0.0, 0.0])))
    f.update(Pose([NAN, 0, 0], IDENTITY_WXYZ, 1.0))
    f.reset()
    assert f.estimate(1.0) is None
    assert f.last_accepted_stamp_s is None
    assert f.counters == PoseFilterCounters(accepted=10, rejected_nonfinite=1)
    # Even an earlier stamp initialises after a reset, and it is not a re-initialisation.
    assert f.update(Pose([5, 5, 5], IDENTITY_WXYZ, 0.0)).status is FilterStatus.INITIALISED
    assert f.counters.reinitialised == 0
    f.reset(counters=True)
    assert f.counters == PoseFilterCounters()
    assert f.estimate(0.0) is None


# ------------------------------------------------------------------------------- config


def test_default_config_values() -> None:
    c = PoseFilterConfig()
    assert (c.position_noise_m, c.orientation_noise_rad) == (0.001, 0.005)
    assert (c.position_process_noise_m_s2, c.orientation_process_noise_rad_s2) == (20.0, 40.0)
    assert (c.max_jump_m, c.max_jump_rad) == (0.08, 0.6)
    assert (c.max_extrapolation_s, c.max_gap_s) == (0.05, 0.5)


@pytest.mark.parametrize("field", sorted(PoseFilterConfig.model_fields))
@pytest.mark.parametrize("value", [-1.0, 0.0, -1, float("nan"), float("inf")])
def test_config_rejects_non_positive_or_nonfinite(field: str, value: float) -> None:
    with pytest.raises(pydantic.ValidationError):
        PoseFilterConfig(**{field: value})


def test_config_rejects_negative_max_jump() -> None:
    with pytest.raises(pydantic.ValidationError, match="max_jump_m"):
        PoseFilterConfig(max_jump_m=-1)


def test_config_rejects_unknown_field_and_strings() -> None:
    with pytest.raises(pydantic.ValidationError, match="max_jump_mm"):
        PoseFilterConfig(max_jump_mm=0.1)  # type: ignore[call-arg]
    with pytest.raises(pydantic.ValidationError):
        PoseFilterConfig(max_gap_s="0.5")  # type: ignore[arg-type]


def test_config_accepts_int_for_float() -> None:
    assert PoseFilterConfig(max_gap_s=1).max_gap_s == 1.0


# ------------------------------------------------------------------------------- equivalence


class _ReferencePoseFilter:
    """The textbook form of the filter, written for clarity, not speed: two independent 6-state
    filterpy filters (position ``[p, v]`` and orientation ``[δθ, ω]``) with the plain
    ``predict()``/``update(z)`` calls, scipy for the rotations, and the same gates. It is the
    structure ``controller/pose_filter.py`` had before it was restructured for speed, and the
    oracle the optimised filter must agree with."""

    def __init__(self, config: PoseFilterConfig) -> None:
        self.c = config
        self.kf_pos = self._make(config.position_noise_m)
        self.kf_rot = self._make(config.orientation_noise_rad)
        self.p0_pos = np.diag([config.position_noise_m**2] * 3 + [1.0] * 3)
        self.p0_rot = np.diag([config.orientation_noise_rad**2] * 3 + [9.0] * 3)
        self.q_ref = Rotation.identity()
        self.last: float | None = None

    @staticmethod
    def _make(noise: float) -> KalmanFilter:
        kf = KalmanFilter(dim_x=6, dim_z=3)
        kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        kf.R = np.eye(3) * noise**2
        return kf

    @staticmethod
    def _cv(dt: float, var: float) -> tuple[np.ndarray, np.ndarray]:
        f = np.eye(6)
        f[:3, 3:] = np.eye(3) * dt
        g = np.array([[0.25 * dt**4, 0.5 * dt**3], [0.5 * dt**3, dt**2]]) * var
        return f, np.kron(g, np.eye(3))

    def _init(self, pose: Pose, rot: Rotation) -> None:
        self.kf_pos.x = np.r_[pose.position_m, np.zeros(3)].reshape(6, 1)
        self.kf_pos.P = self.p0_pos.copy()
        self.kf_rot.x = np.zeros((6, 1))
        self.kf_rot.P = self.p0_rot.copy()
        self.q_ref = rot
        self.last = pose.stamp_s

    def update(self, pose: Pose) -> tuple[FilterStatus, float | None, float | None]:
        values = np.r_[pose.position_m, pose.quat_wxyz, pose.stamp_s]
        if not np.all(np.isfinite(values)):
            return FilterStatus.REJECTED_NONFINITE, None, None
        if not 0.5 <= np.linalg.norm(pose.quat_wxyz) <= 2.0:
            return FilterStatus.REJECTED_BAD_QUATERNION, None, None
        w, x, y, z = pose.quat_wxyz
        rot = Rotation.from_quat([x, y, z, w])  # normalises
        if self.last is None or pose.stamp_s - self.last > self.c.max_gap_s:
            self._init(pose, rot)
            return FilterStatus.INITIALISED, None, None
        dt = pose.stamp_s - self.last
        if dt <= 0.0:
            return FilterStatus.REJECTED_OUT_OF_ORDER, None, None
        p_pred = self.kf_pos.x[:3, 0] + self.kf_pos.x[3:, 0] * dt
        q_pred = self.q_ref * Rotation.from_rotvec(self.kf_rot.x[3:, 0] * dt)
        jump_m = float(np.linalg.norm(pose.position_m - p_pred))
        jump_rad = float((q_pred.inv() * rot).magnitude())
        if jump_m > self.c.max_jump_m or jump_rad > self.c.max_jump_rad:
            return FilterStatus.REJECTED_JUMP, jump_m, jump_rad
        var_acc = self.c.position_process_noise_m_s2**2
        var_ang = self.c.orientation_process_noise_rad_s2**2
        self.kf_pos.F, self.kf_pos.Q = self._cv(dt, var_acc)
        self.kf_pos.predict()
        self.kf_pos.update(pose.position_m)
        self.kf_rot.F, self.kf_rot.Q = self._cv(dt, var_ang)
        self.kf_rot.predict()
        self.q_ref = self.q_ref * Rotation.from_rotvec(self.kf_rot.x[:3, 0])
        self.kf_rot.x[:3, 0] = 0.0
        self.kf_rot.update((self.q_ref.inv() * rot).as_rotvec())
        self.q_ref = self.q_ref * Rotation.from_rotvec(self.kf_rot.x[:3, 0])
        self.kf_rot.x[:3, 0] = 0.0
        self.last = pose.stamp_s
        return FilterStatus.ACCEPTED, jump_m, jump_rad

    def estimate(self, now_s: float) -> tuple[np.ndarray, np.ndarray, float] | None:
        if self.last is None:
            return None
        t = min(max(now_s, self.last), self.last + self.c.max_extrapolation_s)
        dt = t - self.last
        xp, xr = self.kf_pos.x[:, 0], self.kf_rot.x[:, 0]
        x, y, z, w = (self.q_ref * Rotation.from_rotvec(xr[3:] * dt)).as_quat()
        return xp[:3] + xp[3:] * dt, np.array([w, x, y, z]), t


def _messy_stream(seed: int, n: int = 260) -> list[Pose]:
    """A hand moving and turning at up to ~2 rad/s, with every kind of garbage mixed in.

    Jittered stamps, millimetre noise, a sign flip on every third quaternion, unnormalised
    quaternions, a position and an orientation teleport, a NaN, a duplicate and an older stamp,
    a quaternion of norm 3, and a gap longer than ``max_gap_s`` that re-initialises.
    """
    rng = np.random.default_rng(seed)
    axis = np.array([0.3, -1.0, 0.6]) / np.linalg.norm([0.3, -1.0, 0.6])
    q0 = Rotation.from_rotvec([0.4, 0.1, -0.7])
    poses: list[Pose] = []
    t = 0.0
    for k in range(n):
        t += DT_S + rng.uniform(-0.003, 0.003)
        if k == 150:
            t += 0.6  # longer than max_gap_s
        rate = 2.0 * math.sin(0.8 * t)
        noise = Rotation.from_rotvec(rng.normal(0.0, 0.004, 3))
        rot = q0 * Rotation.from_rotvec(axis * rate * t) * noise
        x, y, z, w = rot.as_quat()
        quat = np.array([w, x, y, z]) * (-1.0 if k % 3 == 0 else 1.0) * (1.3 if k % 7 == 0 else 1.0)
        position = np.array([0.3 * math.sin(1.3 * t), 0.1 * math.cos(t), 0.9 + 0.2 * t])
        position = position + rng.normal(0.0, 0.001, 3)
        stamp = t
        if k == 50:
            position = position + [0.0, 0.3, 0.0]
        elif k == 80:
            quat = np.array([0.0, 0.0, 0.0, 1.0])  # 180° away
        elif k == 100:
            position = np.array([0.0, NAN, 0.0])
        elif k == 120:
            stamp = poses[-1].stamp_s  # duplicate
        elif k == 121:
            stamp = poses[-5].stamp_s  # older
        elif k == 170:
            quat = quat * 3.0
        poses.append(Pose(position, quat, stamp))
    return poses


@pytest.mark.parametrize(
    "config",
    [
        PoseFilterConfig(),
        PoseFilterConfig(
            position_noise_m=0.004,
            orientation_noise_rad=0.02,
            position_process_noise_m_s2=3.0,
            orientation_process_noise_rad_s2=150.0,
            max_jump_m=0.15,
            max_jump_rad=1.0,
            max_extrapolation_s=0.1,
            max_gap_s=0.3,
        ),
    ],
    ids=["default", "other"],
)
def test_agrees_with_the_textbook_reference_filter(config: PoseFilterConfig) -> None:
    """The optimised filter gives the textbook filter's estimates, to 1e-9, on a messy stream."""
    for seed in (0, 1):
        poses = _messy_stream(seed)
        f, ref = PoseFilter(config), _ReferencePoseFilter(config)
        statuses = set()
        for k, pose in enumerate(poses):
            result = f.update(pose)
            status, jump_m, jump_rad = ref.update(pose)
            statuses.add(status)
            assert result.status is status, (seed, k)
            for got, want in ((result.jump_m, jump_m), (result.jump_rad, jump_rad)):
                if want is None:
                    assert got is None, (seed, k)
                else:
                    assert got == pytest.approx(want, rel=0, abs=1e-9), (seed, k)
            for dt in (-0.01, 0.0, 0.007, 0.03, 0.2):
                est, want_est = f.estimate(pose.stamp_s + dt), ref.estimate(pose.stamp_s + dt)
                assert est is not None and want_est is not None
                np.testing.assert_allclose(est.position_m, want_est[0], rtol=0, atol=1e-9)
                assert _angle_between(est.quat_wxyz, want_est[1]) < 1e-9, (seed, k)
                assert est.stamp_s == want_est[2]
            np.testing.assert_allclose(f.velocity_m_s, ref.kf_pos.x[3:, 0], rtol=0, atol=1e-9)
            np.testing.assert_allclose(
                f.angular_velocity_rad_s, ref.kf_rot.x[3:, 0], rtol=0, atol=1e-9
            )
        assert statuses == set(FilterStatus), seed



# Estimates 10 ms after samples of _messy_stream(0), as the implementation with two 6-state
# filters (before this one) gave them: (sample index, position, wxyz quaternion).
_RECORDED_ESTIMATES = [
    (
        36,
        [0.19891927011667737, 0.08489239812170059, 1.0104524846449514],
        [0.9300457910468929, 0.18554097060000027, -0.17655836142238707, -0.26347014972594274],
    ),
    (
        73,
        [0.2976610094229879, 0.04488039621317187, 1.1204257508397484],
        [0.7416346813908828, 0.11100895508066189, -0.6611637548109297, -0.022748638958319425],
    ),
    (
        110,
        [0.26259515116148563, -0.005799122402642859, 1.2200546271609716],
        [0.20676502250287193, -0.02265113478967205, -0.9415150562970679, 0.2651123352996917],
    ),
    (
        147,
        [0.12586236897035968, -0.050032573594884035, 1.3146037525113319],
        [-0.2986671794270246, -0.11823401411129417, -0.8517145218220348, 0.41400604724774037],
    ),
    (
        184,
        [-0.254192062204213, -0.09540183282800939, 1.5420132882032491],
        [0.010301656187330498, 0.06730620506690525, 0.9369047126765089, -0.34288964697674706],
    ),
    (
        221,
        [-0.29842302219201794, -0.08257380728603599, 1.6450024189133277],
        [-0.847273275728134, -0.14607879361443626, 0.49671350825693034, 0.11859457410927754],
    ),
    (
        258,
        [-0.2052417879633831, -0.045732449587937166, 1.7472173526583503],
        [-0.32767511464520394, -0.12718900748811288, -0.8398821818809664, 0.41358178897928777],
    ),
]


def test_matches_the_recorded_output_of_the_previous_implementation() -> None:
    """Same estimates, quaternion sign included, as the two-filter implementation recorded."""
    poses = _messy_stream(0)
    recorded = {k: (p, q) for k, p, q in _RECORDED_ESTIMATES}
    f = PoseFilter()
    for k, pose in enumerate(poses):
        f.update(pose)
        if k in recorded:
            est = f.estimate(pose.stamp_s + 0.01)
            assert est is not None
            np.testing.assert_allclose(est.position_m, recorded[k][0], rtol=0, atol=1e-9)
            np.testing.assert_allclose(est.quat_wxyz, recorded[k][1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        f.velocity_m_s,
        [0.1334149956670198, 0.13369641842323024, 0.20971226141195723],
        rtol=0,
        atol=1e-9,
    )
    np.testing.assert_allclose(
        f.angular_velocity_rad_s,
        [-1.3375631369897425, 5.942405222036483, -4.066739210290704],
        rtol=0,
        atol=1e-9,
    )
    assert f.counters == PoseFilterCounters(
        accepted=254,
        rejected_nonfinite=1,
        rejected_bad_quaternion=1,
        rejected_out_of_order=2,
        rejected_jump=2,
        reinitialised=1,
    )


def test_kernels_are_compiled_once_for_the_types_they_get() -> None:
    """No sample or query makes numba compile a kernel in the control loop."""
    f = PoseFilter()
    for pose in _messy_stream(1, n=160):
        f.update(pose)
        f.estimate(pose.stamp_s + 0.004)
    writable = Pose([0.0, 0.0, 0.0], IDENTITY_WXYZ, 1e3)
    writable.position_m.setflags(write=True)  # Pose's arrays are read-only, but a copy may not be
    f.update(writable)
    m = kernels_module
    for kernel in (m._gate, m._fold, m._predict_pose, m._kalman_step):
        assert len(kernel.signatures) == 1, kernel

# ------------------------------------------------------------------------------- quaternion helpers


def test_quaternion_helpers_match_scipy() -> None:
    rng = np.random.default_rng(99)
    for _ in range(200):
        a = _quat_from_rotvec(rng.normal(0.0, 1.5, 3))
        b = _quat_from_rotvec(rng.normal(0.0, 1.5, 3))
        assert _angle_between(kernels_module._quat_multiply(a, b), _quat_mul(a, b)) < 1e-9
        r = rng.normal(0.0, 1.0, 3)
        assert _angle_between(kernels_module._quat_from_rotvec(r), _quat_from_rotvec(r)) < 1e-9
        # log(exp(r)) == r for |r| < π; log of −q is the same rotation vector.
        r = r / np.linalg.norm(r) * rng.uniform(0.0, 3.1)
        q = kernels_module._quat_from_rotvec(r)
        np.testing.assert_allclose(kernels_module._rotvec_from_quat(q), r, atol=1e-9)
        np.testing.assert_allclose(kernels_module._rotvec_from_quat(-q), r, atol=1e-9)
        conj = kernels_module._quat_conjugate(q)
        np.testing.assert_allclose(kernels_module._quat_multiply(q, conj), IDENTITY_WXYZ, atol=1e-12)


@pytest.mark.parametrize("angle_rad", [0.0, 1e-12, 1e-8, 9e-7, 1.1e-6, 1e-4])
def test_rotvec_maps_are_accurate_at_small_angles(angle_rad: float) -> None:
    r = np.array([0.6, -0.8, 0.0]) * angle_rad
    q = kernels_module._quat_from_rotvec(r)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(q, _quat_from_rotvec(r), rtol=0, atol=1e-15)
    np.testing.assert_allclose(kernels_module._rotvec_from_quat(q), r, rtol=1e-9, atol=1e-20)


def _random_step_buffer(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A (4, 3) state, a (4, 4) SPD covariance and a buffer with F, Q, z and R for one step."""
    buf = np.zeros(kernels_module._BUF_SIZE)
    dt = rng.uniform(0.002, 0.05)
    F = np.eye(4)
    F[0, 1] = F[2, 3] = dt
    a = rng.normal(0.0, 1.0, (4, 4))
    Q = a @ a.T * 1e-4
    buf[kernels_module._F : kernels_module._F + 16] = F.ravel()
    buf[kernels_module._Q : kernels_module._Q + 16] = Q.ravel()
    buf[kernels_module._Z : kernels_module._Z + 6] = rng.normal(0.0, 0.1, 6)
    buf[kernels_module._R_POS] = rng.uniform(1e-7, 1e-4)
    buf[kernels_module._R_ROT] = rng.uniform(1e-6, 1e-3)
    b = rng.normal(0.0, 1.0, (4, 4))
    return rng.normal(0.0, 0.1, (4, 3)), b @ b.T + 1e-3 * np.eye(4), buf


def test_the_kalman_step_kernel_is_filterpys_predict_and_update() -> None:
    """``_kalman_step`` against filterpy's ``predict()`` + ``update(z, H=H)`` on the same
    matrix state (filterpy takes a (4, 3) state and a (2, 3) measurement as they are)."""
    rng = np.random.default_rng(23)
    H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    for _ in range(200):
        x, P, buf = _random_step_buffer(rng)
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x, kf.P, kf.H = x.copy(), P.copy(), H
        kf.F = buf[kernels_module._F : kernels_module._F + 16].reshape(4, 4).copy()
        kf.Q = buf[kernels_module._Q : kernels_module._Q + 16].reshape(4, 4).copy()
        kf.R = np.diag([buf[kernels_module._R_POS], buf[kernels_module._R_ROT]])
        kf.predict()
        kf.update(buf[kernels_module._Z : kernels_module._Z + 6].reshape(2, 3).copy(), H=H)
        kernels_module._kalman_step(x, P, buf)
        np.testing.assert_allclose(x, kf.x, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(P, kf.P, rtol=1e-9, atol=1e-16)
        np.testing.assert_allclose(P, P.T, rtol=1e-14, atol=1e-15)  # symmetric to rounding


def test_a_singular_innovation_covariance_raises() -> None:
    x, P, buf = _random_step_buffer(np.random.default_rng(5))
    P[...] = 0.0
    buf[kernels_module._Q : kernels_module._Q + 16] = 0.0
    buf[kernels_module._R_POS] = 0.0
    with pytest.raises(np.linalg.LinAlgError):
        kernels_module._kalman_step(x, P, buf)


def test_an_update_keeps_the_interpreter_lock() -> None:
    """The control loop updates the filter inside its tick; a call that releases the GIL lets
    another thread (a driver's receiver, a virtual device) take the interpreter, and the loop
    waits until it is handed back. With a switch interval of 10 s no thread can take the lock
    from this one: a thread that yields at once (``sleep(0)``) runs only where this one releases
    it. It must not run during a stream of filter updates; the probe (``np.dot``, which releases
    it) shows that it would."""
    import sys
    import threading
    import time

    ran = 0
    stop = threading.Event()

    def yielder() -> None:
        nonlocal ran
        while not stop.is_set():
            ran += 1
            time.sleep(0)

    f = PoseFilter()
    poses = [Pose(np.array([0.3, 0.0, 0.3 + 1e-4 * k]), IDENTITY_WXYZ, 1.0 + k * DT_S) for k in range(300)]
    f.update(poses[0])
    f.update(poses[1])  # compiled and cached before the measurement
    old = sys.getswitchinterval()
    thread = threading.Thread(target=yielder, daemon=True)
    try:
        sys.setswitchinterval(10.0)
        thread.start()
        while ran == 0:
            time.sleep(0.001)
        before = ran
        for pose in poses[2:]:
            assert f.update(pose).status is FilterStatus.ACCEPTED
        during_updates = ran - before
        a = np.eye(4)
        before = ran
        for _ in range(300):
            np.dot(a, a)
        during_probe = ran - before
    finally:
        stop.set()
        sys.setswitchinterval(old)
        thread.join(timeout=5.0)
    assert during_probe > 0, "the probe did not release the GIL: the test cannot see a release"
    assert during_updates == 0
