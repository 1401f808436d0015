"""Kalman filtering of one stream of VR hand-controller poses.

A headset reports each hand at 60–90 Hz with jittery timestamps, millimetre noise, and the
occasional garbage sample: a NaN, a non-unit quaternion, a stale or repeated packet, or a
tracking glitch that teleports the hand. :class:`PoseFilter` smooths the stream, rejects the
garbage, and predicts the pose a little way ahead so that the controller can run at its own
rate. Use one instance per hand.

Position is a textbook constant-velocity Kalman filter over ``[p, v]``. ``F`` and ``Q`` are
rebuilt from the dt between pose timestamps, not from a nominal rate, so jittered samples are
weighted correctly. ``Q`` is the discrete white-noise-acceleration model: the acceleration is
held constant over each interval, with standard deviation ``position_process_noise_m_s2``.

Orientation uses a *multiplicative* (error-state) filter, for two reasons:

* Unit quaternions are not a vector space. Adding a Kalman correction to a quaternion, or
  averaging quaternions component by component, leaves the unit sphere, and the error is not
  a rotation. Instead the filter keeps a reference quaternion ``q_ref`` outside the Kalman
  state and estimates only a small rotation vector ``δθ`` (a vector space, locally) plus the
  body-frame angular velocity ``ω``, with the same constant-velocity model as position. The
  pose is ``q_ref ⊗ exp(δθ)``. After every step, ``δθ`` is folded into ``q_ref`` and zeroed,
  so it stays small and the linearisation stays good. The covariance is kept as it is. (The
  predict moves ``δθ`` from 0 to ``ω·dt``; rather than fold that before the update, the
  residual is taken against ``q_pred = q_ref ⊗ exp(ω·dt)`` and both are folded after it,
  which is the same thing.)
* The double cover. ``q`` and ``−q`` are the same rotation, and headsets do flip the sign
  from one sample to the next. Read as a 4-vector, a sign flip is a jump of length 2 (a
  "360°" rotation). Each measurement is therefore negated if needed so that
  ``dot(q_pred, q_meas) ≥ 0`` before the residual ``log(q_pred⁻¹ ⊗ q_meas)`` is formed. A
  flipped stream gives the same estimates as an unflipped one.

Gates, applied in this order; a rejected sample changes nothing (not even a predict), and
each kind is counted:

1. Non-finite values anywhere in position, quaternion or stamp are rejected before any
   arithmetic touches the state.
2. A quaternion whose norm lies outside [0.5, 2] is rejected as corrupt. One inside is
   normalised and used.
3. A stamp at or before the last accepted stamp is rejected (out of order or duplicated).
4. If more than ``max_gap_s`` has passed since the last accepted sample, the prediction means
   nothing any more, so the sample re-initialises the filter instead of being gated. This is
   also how the filter recovers when the hand really did move while tracking was lost:
   after ``max_gap_s`` of rejections, the next sample is taken as the new truth.
5. Otherwise the sample is compared with the filter's *prediction* at its stamp. If it is
   more than ``max_jump_m`` or ``max_jump_rad`` away, it is rejected as a teleport.

:meth:`PoseFilter.estimate` predicts without touching the state. It extrapolates at most
``max_extrapolation_s`` past the last accepted sample, so a stalled stream holds the pose
instead of sending the hand off along its last velocity.

Implementation, shaped by where it runs: two filters, one per hand, inside a 200 Hz control
tick that also runs IK and trajectory generation, on a small CPU where every numpy call on a
tiny array costs 1–3 µs of overhead.

* The position and orientation filters are **one** Kalman filter. The model is the same on
  every axis (scalar noise parameters) and the axes never couple, so the 12-state filter over
  ``[p, v, δθ, ω]`` with its 6-D measurement ``[p, δθ]`` has a covariance that is the
  Kronecker product of a 4x4 covariance with I₃, for ever. The filter therefore holds the 4x4
  covariance of ``[p, v, δθ, ω]`` per axis and a (4, 3) state, one column per axis x, y, z;
  its measurement is (2, 3). The predict and update are filterpy's equations (``x = F·x``,
  ``P = F·P·Fᵀ + Q``; gain, state and Joseph-form covariance update) run on that matrix state
  in one compiled kernel, ``_kalman_step``. filterpy itself ran them until its ``np.dot``
  calls were found to release the interpreter lock a dozen times per sample, each a chance
  for another thread to hold the control loop up (``pose_filter_kernels.py``); the tests
  check the kernel against filterpy.
* ``F``, ``Q`` and ``z`` are built once, and only their dt- and sample-dependent entries are
  rewritten in place.
* The scalar arithmetic around the filter (the gates, the quaternion algebra, filling ``F``,
  ``Q`` and ``z``, folding ``δθ``, and ``estimate``'s prediction, which is done analytically
  from the state: ``p + v·dt``, ``q_ref ⊗ exp(ω·dt)``) runs in numba-compiled kernels over
  one buffer of floats, as ``ik_kernels.py`` does for the IK: in CPython it cost more than the
  filter itself. They live in ``pose_filter_kernels.py``, with the buffer layout.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from drivers.config import ConfigModel
from drivers.types import Pose

from .pose_filter_kernels import (
    _ACCEPT,
    _BAD_QUATERNION,
    _BUF_SIZE,
    _EST_P,
    _EST_Q,
    _F,
    _INITIALISE,
    _JUMP,
    _MAX_EXTRAPOLATION_S,
    _MAX_GAP_S,
    _MAX_JUMP_M,
    _MAX_JUMP_RAD,
    _NO_STAMP,
    _NONFINITE,
    _OMEGA,
    _P,
    _Q,
    _Q_MEAS,
    _Q_REF,
    _REINITIALISE,
    _V,
    _VAR_ACC,
    _VAR_ANG_ACC,
    _fold,
    _gate,
    _R_POS,
    _R_ROT,
    _kalman_step,
    _predict_pose,
    _quat_canonical,
)

__all__ = [
    "PoseFilterConfig",
    "FilterStatus",
    "FilterUpdate",
    "PoseFilterCounters",
    "PoseFilter",
]

# The prior on velocity after an (re-)initialisation. A single pose says nothing about
# velocity, so these are wide: a fast hand moves at about 1–2 m/s and turns at several rad/s.
_INITIAL_VELOCITY_STD_M_S = 1.0
_INITIAL_ANGULAR_VELOCITY_STD_RAD_S = 3.0


class PoseFilterConfig(ConfigModel):
    """Noise model and gates of :class:`PoseFilter`. All values must be positive and finite.

    Attributes:
        position_noise_m: standard deviation of the measured position, per axis [m].
        orientation_noise_rad: standard deviation of the measured orientation, per axis [rad].
        position_process_noise_m_s2: standard deviation of the (piecewise constant) hand
            acceleration the constant-velocity model allows [m/s²]. High, because hands
            accelerate hard; lower values smooth more and lag more.
        orientation_process_noise_rad_s2: the same for angular acceleration [rad/s²].
        max_jump_m: a sample further than this from the predicted position is rejected [m].
        max_jump_rad: a sample rotated further than this from the predicted orientation is
            rejected [rad].
        max_extrapolation_s: how far past the last accepted sample ``estimate`` may predict [s].
        max_gap_s: after a gap longer than this since the last accepted sample, the next valid
            sample re-initialises the filter instead of being gated [s].
    """

    position_noise_m: float = Field(default=0.001, gt=0.0, allow_inf_nan=False)
    orientation_noise_rad: float = Field(default=0.005, gt=0.0, allow_inf_nan=False)
    position_process_noise_m_s2: float = Field(default=20.0, gt=0.0, allow_inf_nan=False)
    orientation_process_noise_rad_s2: float = Field(default=40.0, gt=0.0, allow_inf_nan=False)
    max_jump_m: float = Field(default=0.08, gt=0.0, allow_inf_nan=False)
    max_jump_rad: float = Field(default=0.6, gt=0.0, allow_inf_nan=False)
    max_extrapolation_s: float = Field(default=0.05, gt=0.0, allow_inf_nan=False)
    max_gap_s: float = Field(default=0.5, gt=0.0, allow_inf_nan=False)


class FilterStatus(enum.Enum):
    """What :meth:`PoseFilter.update` did with one sample."""

    INITIALISED = "initialised"
    """The sample (re-)initialised the filter: the first one, the first after ``reset``, or
    the first after a gap longer than ``max_gap_s``. The estimate may jump."""
    ACCEPTED = "accepted"
    REJECTED_NONFINITE = "rejected_nonfinite"
    REJECTED_BAD_QUATERNION = "rejected_bad_quaternion"
    REJECTED_OUT_OF_ORDER = "rejected_out_of_order"
    REJECTED_JUMP = "rejected_jump"


@dataclass(frozen=True)
class FilterUpdate:
    """Result of :meth:`PoseFilter.update`.

    Attributes:
        status: what was done with the sample.
        jump_m: distance of the sample from the predicted position [m]; ``None`` where no
            prediction was compared (initialisation and the earlier rejections).
        jump_rad: rotation angle between the sample and the predicted orientation [rad];
            ``None`` likewise.
    """

    status: FilterStatus
    jump_m: float | None = None
    jump_rad: float | None = None

    @property
    def accepted(self) -> bool:
        """True when the sample went into the state (accepted or initialised)."""
        return self.status in (FilterStatus.ACCEPTED, FilterStatus.INITIALISED)


@dataclass(frozen=True)
class PoseFilterCounters:
    """Running counts of what :meth:`PoseFilter.update` did.

    Attributes:
        accepted: samples that went into the state, initialisations included.
        rejected_nonfinite: samples with NaN or Inf anywhere.
        rejected_bad_quaternion: samples whose quaternion norm was outside [0.5, 2].
        rejected_out_of_order: samples stamped at or before the last accepted one.
        rejected_jump: samples too far from the prediction.
        reinitialised: initialisations caused by a gap longer than ``max_gap_s`` (not the first
            sample, nor the first after ``reset``).
    """

    accepted: int = 0
    rejected_nonfinite: int = 0
    rejected_bad_quaternion: int = 0
    rejected_out_of_order: int = 0
    rejected_jump: int = 0
    reinitialised: int = 0


# Results that carry no numbers are shared, so rejecting garbage allocates nothing.
_RESULT_INITIALISED = FilterUpdate(FilterStatus.INITIALISED)
_RESULT_NONFINITE = FilterUpdate(FilterStatus.REJECTED_NONFINITE)
_RESULT_BAD_QUATERNION = FilterUpdate(FilterStatus.REJECTED_BAD_QUATERNION)
_RESULT_OUT_OF_ORDER = FilterUpdate(FilterStatus.REJECTED_OUT_OF_ORDER)
# (An enum member costs a lookup that a module constant does not.)
_ACCEPTED = FilterStatus.ACCEPTED
_REJECTED_JUMP = FilterStatus.REJECTED_JUMP


# ------------------------------------------------------------------------------- the filter


class PoseFilter:
    """Filters one stream of hand poses; see the module docstring for the model and gates.

    Args:
        config: noise model and gates; the defaults when ``None``.

    Raises:
        TypeError: ``config`` is not a :class:`PoseFilterConfig`.
    """

    def __init__(self, config: PoseFilterConfig | None = None) -> None:
        if config is None:
            config = PoseFilterConfig()
        if not isinstance(config, PoseFilterConfig):
            raise TypeError(f"config must be a PoseFilterConfig, got {type(config).__name__}")
        self._config = config

        # Everything the kernels read or write, in one array (layout in pose_filter_kernels.py).
        buf = np.zeros(_BUF_SIZE)
        buf[_VAR_ACC] = config.position_process_noise_m_s2**2
        buf[_VAR_ANG_ACC] = config.orientation_process_noise_rad_s2**2
        buf[_MAX_JUMP_M] = config.max_jump_m
        buf[_MAX_JUMP_RAD] = config.max_jump_rad
        buf[_MAX_GAP_S] = config.max_gap_s
        buf[_MAX_EXTRAPOLATION_S] = config.max_extrapolation_s
        buf[_Q_REF] = 1.0
        self._buf = buf

        # One filter for position and orientation: the state's rows are [p, v, δθ, ω] and its
        # columns the axes x, y, z; the measurement's rows are [p, δθ].
        self._x = np.zeros((4, 3))
        self._p0 = np.diag(
            [
                config.position_noise_m**2,
                _INITIAL_VELOCITY_STD_M_S**2,
                config.orientation_noise_rad**2,
                _INITIAL_ANGULAR_VELOCITY_STD_RAD_S**2,
            ]
        )
        self._cov = self._p0.copy()
        buf[_R_POS] = config.position_noise_m**2
        buf[_R_ROT] = config.orientation_noise_rad**2
        # F starts as the identity and Q as zeros; _gate writes their dt-dependent entries.
        buf[_F : _F + 16].reshape(4, 4)[...] = np.eye(4)
        # estimate() writes its result here, and Pose copies it.
        self._est_position = buf[_EST_P : _EST_P + 3]
        self._est_quat = buf[_EST_Q : _EST_Q + 4]

        self._last_stamp_s: float | None = None
        self._zero_counters()

    def _zero_counters(self) -> None:
        self._n_accepted = 0
        self._n_nonfinite = 0
        self._n_bad_quat = 0
        self._n_out_of_order = 0
        self._n_jump = 0
        self._n_reinit = 0

    # ----------------------------------------------------------------------------- queries

    @property
    def config(self) -> PoseFilterConfig:
        return self._config

    @property
    def last_accepted_stamp_s(self) -> float | None:
        """Stamp of the last accepted sample [s]; ``None`` before the first."""
        return self._last_stamp_s

    @property
    def counters(self) -> PoseFilterCounters:
        """What ``update`` has done so far (survives ``reset`` unless asked otherwise)."""
        return PoseFilterCounters(
            accepted=self._n_accepted,
            rejected_nonfinite=self._n_nonfinite,
            rejected_bad_quaternion=self._n_bad_quat,
            rejected_out_of_order=self._n_out_of_order,
            rejected_jump=self._n_jump,
            reinitialised=self._n_reinit,
        )

    @property
    def velocity_m_s(self) -> np.ndarray | None:
        """(3,) filtered linear velocity [m/s] in the pose's frame; ``None`` before the first sample."""
        if self._last_stamp_s is None:
            return None
        return _read_only(self._buf[_V : _V + 3])

    @property
    def angular_velocity_rad_s(self) -> np.ndarray | None:
        """(3,) filtered angular velocity [rad/s] in the *body* frame; ``None`` before the first."""
        if self._last_stamp_s is None:
            return None
        return _read_only(self._buf[_OMEGA : _OMEGA + 3])

    def estimate(self, now_s: float) -> Pose | None:
        """The filtered pose predicted to ``now_s``, without changing the filter.

        The prediction time is clamped to [last accepted stamp, last accepted stamp +
        ``max_extrapolation_s``]: the filter will not guess further ahead than that, nor
        rewind. The returned pose's ``stamp_s`` is the clamped time, the time it is valid for.

        Args:
            now_s: the time to predict to [s], on the clock of the pose stamps.

        Returns:
            The pose, or ``None`` before the first accepted sample (and after ``reset``).

        Raises:
            ValueError: ``now_s`` is not finite.
        """
        if not math.isfinite(now_s):
            raise ValueError(f"now_s must be finite, got {now_s}")
        last = self._last_stamp_s
        if last is None:
            return None
        t_s = _predict_pose(self._buf, float(now_s), last)
        return Pose(self._est_position, self._est_quat, t_s)  # Pose copies both arrays

    def estimate_arrays(self, now_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Like :meth:`estimate`, into the filter's own buffers: (position (3,), quat_wxyz (4,)).

        For the control loop, which reads them immediately: no allocation. The arrays are
        overwritten by the next ``estimate``/``estimate_arrays`` call; copy to keep them.
        Returns ``None`` before the first accepted sample. ``now_s`` must be finite.
        """
        last = self._last_stamp_s
        if last is None:
            return None
        _predict_pose(self._buf, now_s, last)
        return self._est_position, self._est_quat

    # ----------------------------------------------------------------------------- commands

    def reset(self, *, counters: bool = False) -> None:
        """Forget the state; the next valid sample initialises the filter.

        Args:
            counters: also zero the counters (they survive a reset otherwise, because they
                describe the stream, not the state).
        """
        self._last_stamp_s = None
        if counters:
            self._zero_counters()

    def update(self, pose: Pose) -> FilterUpdate:
        """Take one measured pose: gate it and, if it passes, fold it into the state.

        A rejected sample changes nothing but its counter.

        Args:
            pose: the measured pose; ``stamp_s`` is the time it was measured [s].

        Returns:
            What was done, with the distance from the prediction where it was computed.
        """
        last = self._last_stamp_s
        if last is None:
            last = _NO_STAMP
        outcome, jump_m, jump_rad = _gate(
            pose.position_m, pose.quat_wxyz, pose.stamp_s, last, self._buf
        )
        if outcome == _ACCEPT:
            _kalman_step(self._x, self._cov, self._buf)  # F, Q and z were set by _gate
            _fold(self._x, self._buf)
            self._last_stamp_s = pose.stamp_s
            self._n_accepted += 1
            return FilterUpdate(_ACCEPTED, jump_m, jump_rad)
        if outcome == _JUMP:
            self._n_jump += 1
            return FilterUpdate(_REJECTED_JUMP, jump_m, jump_rad)
        if outcome == _INITIALISE or outcome == _REINITIALISE:
            self._initialise(pose)
            if outcome == _REINITIALISE:
                self._n_reinit += 1
            return _RESULT_INITIALISED
        if outcome == _NONFINITE:
            self._n_nonfinite += 1
            return _RESULT_NONFINITE
        if outcome == _BAD_QUATERNION:
            self._n_bad_quat += 1
            return _RESULT_BAD_QUATERNION
        self._n_out_of_order += 1
        return _RESULT_OUT_OF_ORDER

    # ----------------------------------------------------------------------------- internals

    def _initialise(self, pose: Pose) -> None:
        """Restart the filter at one sample, at rest, with the wide velocity prior.

        The unit quaternion of the sample is in the buffer, where _gate left it.
        """
        self._x[...] = 0.0
        self._x[0] = pose.position_m
        self._cov[...] = self._p0
        buf = self._buf
        buf[_P : _P + 3] = pose.position_m
        buf[_V : _V + 3] = 0.0
        buf[_OMEGA : _OMEGA + 3] = 0.0
        buf[_Q_REF : _Q_REF + 4] = _quat_canonical(buf[_Q_MEAS : _Q_MEAS + 4].tolist())
        self._last_stamp_s = pose.stamp_s
        self._n_accepted += 1



# ------------------------------------------------------------------------------- helpers


def _read_only(values: np.ndarray) -> np.ndarray:
    out = np.array(values, dtype=np.float64)
    out.setflags(write=False)
    return out
