"""Numba-compiled numeric core of :mod:`controller.pose_filter`: gates, Kalman step, quaternion algebra, fold.

The scalar arithmetic around the filter (the gates, the quaternion products and exp/log maps,
filling ``F``, ``Q`` and ``z``, folding ``δθ`` and ``estimate``'s prediction) was a handful of
tiny numpy calls at ~1-3 µs of overhead apiece, more than the filter itself. The Kalman predict
and update were filterpy's; they are a kernel too (:func:`_kalman_step`, the same equations,
checked against filterpy in ``tests/test_pose_filter.py``) because filterpy's ``np.dot`` calls
release the interpreter lock, a dozen times per sample. In the control tick every release lets
another thread (a driver's receiver, a virtual device) take the interpreter, and the loop then
waits until that thread gives it back: up to the 5 ms switch interval. A compiled kernel keeps
the lock. These kernels do the arithmetic in one compiled call over one buffer of floats,
whose layout is below. They are private to
``pose_filter.py``; the ndarray forms at the end exist so ``tests/test_pose_filter.py`` can
check the quaternion maps against scipy. ``cache=True`` stores the machine code next to this
file, so only the first run on a machine pays the compile time, and the explicit signatures
compile the kernels ``PoseFilter`` calls at import, not at the first sample.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

# Quaternions with a norm outside this range are corrupt, not merely unnormalised.
_QUAT_NORM_MIN = 0.5
_QUAT_NORM_MAX = 2.0

# Below this angle [rad] the rotation-vector maps use their Taylor series, because
# sin(θ/2)/θ and atan2(|v|, w)/|v| are 0/0 at zero.
_SMALL_ANGLE_RAD = 1e-6

# Layout of PoseFilter._buf, float64. Written by PoseFilter.__init__ and _initialise, and by the
# kernels; F, Q and z are also the filter's (views).
_F = 0  # (4, 4) F
_Q = 16  # (4, 4) Q
_Z = 32  # (2, 3) z: [p; δθ]
_P = 38  # (3,) p, a copy of the state's first row
_V = 41  # (3,) v
_OMEGA = 44  # (3,) ω
_Q_REF = 47  # (4,) q_ref, wxyz
_Q_PRED = 51  # (4,) q_pred = q_ref ⊗ exp(ω·dt) of the step under way
_DTHETA_PRED = 55  # (3,) ω·dt, where the predict of that step moves δθ
_Q_MEAS = 58  # (4,) the last sample's unit quaternion
_EST_P = 62  # (3,) estimate()'s position
_EST_Q = 65  # (4,) estimate()'s quaternion
_VAR_ACC = 69  # the config, and its process noises as variances
_VAR_ANG_ACC = 70
_MAX_JUMP_M = 71
_MAX_JUMP_RAD = 72
_MAX_GAP_S = 73
_MAX_EXTRAPOLATION_S = 74
_R_POS = 75  # the measurement noise variances: position, orientation
_R_ROT = 76
_BUF_SIZE = 77

# What _gate decided.
_ACCEPT = 0
_JUMP = 1
_INITIALISE = 2
_REINITIALISE = 3
_NONFINITE = 4
_BAD_QUATERNION = 5
_OUT_OF_ORDER = 6

_NO_STAMP = math.nan  # "no sample accepted yet", for the kernels

_LinAlgError = np.linalg.LinAlgError

_SMALL_ANGLE_SQ = _SMALL_ANGLE_RAD**2

# The kernels the filter calls are compiled for these types when this module is imported (or
# loaded from the cache), not at the first sample. Pose's arrays are read-only; a writable
# array converts.
_VECTOR = types.Array(types.float64, 1, "C", readonly=True)
_BUFFER = types.Array(types.float64, 1, "C")
_MATRIX = types.Array(types.float64, 2, "C")


@njit(cache=True)
def _qmul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    """Hamilton product ``a ⊗ b`` of two wxyz quaternions, as tuples."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


@njit(cache=True)
def _exp(rx: float, ry: float, rz: float) -> tuple[float, float, float, float]:
    """exp map: rotation vector [rad] to a unit wxyz quaternion."""
    theta_sq = rx * rx + ry * ry + rz * rz
    if theta_sq < _SMALL_ANGLE_SQ:
        w = 1.0 - theta_sq / 8.0
        s = 0.5 - theta_sq / 48.0  # sin(θ/2)/θ
    else:
        theta = math.sqrt(theta_sq)
        w = math.cos(0.5 * theta)
        s = math.sin(0.5 * theta) / theta
    return (w, s * rx, s * ry, s * rz)


@njit(cache=True)
def _log(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """log map: unit wxyz quaternion to its rotation vector [rad], angle in [0, π].

    Uses whichever of ``q``/``−q`` has ``w ≥ 0``, i.e. the shorter way round.
    """
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < _SMALL_ANGLE_RAD:
        scale = 2.0 / w * (1.0 - n * n / (3.0 * w * w))  # 2·atan2(n, w)/n
    else:
        scale = 2.0 * math.atan2(n, w) / n
    return (scale * x, scale * y, scale * z)


@njit(
    types.Tuple((types.int64, types.float64, types.float64))(
        _VECTOR, _VECTOR, types.float64, types.float64, _BUFFER
    ),
    cache=True,
)
def _gate(
    position: np.ndarray, quat: np.ndarray, stamp: float, last: float, buf: np.ndarray
) -> tuple[int, float, float]:
    """Gate one sample (gates 1–5 of pose_filter.py) and, if it passes, prepare the step.

    ``last`` is the last accepted stamp, NaN for none. Returns what to do, and the distances
    from the prediction (NaN where none was computed). For ``_ACCEPT`` it has written F, Q
    and z, q_pred and the predict's δθ into ``buf``; for either initialisation, the sample's
    unit quaternion.
    """
    px, py, pz = position[0], position[1], position[2]
    mw, mx, my, mz = quat[0], quat[1], quat[2], quat[3]
    if not (
        math.isfinite(stamp)
        and math.isfinite(px)
        and math.isfinite(py)
        and math.isfinite(pz)
        and math.isfinite(mw)
        and math.isfinite(mx)
        and math.isfinite(my)
        and math.isfinite(mz)
    ):
        return _NONFINITE, math.nan, math.nan
    norm = math.sqrt(mw * mw + mx * mx + my * my + mz * mz)
    if not _QUAT_NORM_MIN <= norm <= _QUAT_NORM_MAX:
        return _BAD_QUATERNION, math.nan, math.nan
    mw, mx, my, mz = mw / norm, mx / norm, my / norm, mz / norm
    buf[_Q_MEAS], buf[_Q_MEAS + 1], buf[_Q_MEAS + 2], buf[_Q_MEAS + 3] = mw, mx, my, mz
    if math.isnan(last):
        return _INITIALISE, math.nan, math.nan
    dt = stamp - last
    if dt <= 0.0:
        return _OUT_OF_ORDER, math.nan, math.nan
    if dt > buf[_MAX_GAP_S]:
        return _REINITIALISE, math.nan, math.nan

    # Gate against the prediction at the sample's stamp, computed without touching the state.
    ex = px - (buf[_P] + buf[_V] * dt)
    ey = py - (buf[_P + 1] + buf[_V + 1] * dt)
    ez = pz - (buf[_P + 2] + buf[_V + 2] * dt)
    jump_m = math.sqrt(ex * ex + ey * ey + ez * ez)
    # δθ is zero here (folded after every step), so the predicted orientation is
    # q_pred = q_ref ⊗ exp(ω·dt), and the predict moves δθ to ω·dt.
    dx, dy, dz = buf[_OMEGA] * dt, buf[_OMEGA + 1] * dt, buf[_OMEGA + 2] * dt
    q_ref = (buf[_Q_REF], buf[_Q_REF + 1], buf[_Q_REF + 2], buf[_Q_REF + 3])
    aw, ax, ay, az = _qmul(q_ref, _exp(dx, dy, dz))
    # r = q_pred⁻¹ ⊗ q_meas, the sample relative to the prediction.
    rw, rx, ry, rz = _qmul((aw, -ax, -ay, -az), (mw, mx, my, mz))
    jump_rad = 2.0 * math.atan2(math.sqrt(rx * rx + ry * ry + rz * rz), abs(rw))
    if jump_m > buf[_MAX_JUMP_M] or jump_rad > buf[_MAX_JUMP_RAD]:
        return _JUMP, jump_m, jump_rad

    # F and Q for this dt: constant velocity, and per block the discrete white-noise
    # acceleration model [[dt⁴/4, dt³/2], [dt³/2, dt²]]·var (F starts as the identity, Q as
    # zeros, and only these entries ever change).
    buf[_F + 1] = buf[_F + 11] = dt  # dp/dv, dδθ/dω
    for offset, var in ((_Q, buf[_VAR_ACC]), (_Q + 10, buf[_VAR_ANG_ACC])):
        buf[offset] = 0.25 * dt**4 * var
        buf[offset + 1] = buf[offset + 4] = 0.5 * dt**3 * var
        buf[offset + 5] = dt**2 * var
    # z: the position, and the rotation residual log(q_pred⁻¹ ⊗ q_meas) (log takes q_meas on
    # q_pred's side of the double cover) measured from where the predict will have moved δθ,
    # ω·dt, so that the filter's residual z - H·x is that log.
    lx, ly, lz = _log(rw, rx, ry, rz)
    buf[_Z], buf[_Z + 1], buf[_Z + 2] = px, py, pz
    buf[_Z + 3], buf[_Z + 4], buf[_Z + 5] = dx + lx, dy + ly, dz + lz
    buf[_Q_PRED], buf[_Q_PRED + 1], buf[_Q_PRED + 2], buf[_Q_PRED + 3] = aw, ax, ay, az
    buf[_DTHETA_PRED], buf[_DTHETA_PRED + 1], buf[_DTHETA_PRED + 2] = dx, dy, dz
    return _ACCEPT, jump_m, jump_rad


@njit(cache=True)
def _product(a: np.ndarray, b: np.ndarray, transpose_b: bool) -> np.ndarray:
    """``a·b`` (``a·bᵀ`` with ``transpose_b``) of small matrices, in loops: numpy's ``dot``
    would release the interpreter lock, and BLAS costs more than the arithmetic at 4x4."""
    n, m = a.shape
    k = b.shape[0] if transpose_b else b.shape[1]
    out = np.zeros((n, k))
    for i in range(n):
        for j in range(k):
            acc = 0.0
            for r in range(m):
                acc += a[i, r] * (b[j, r] if transpose_b else b[r, j])
            out[i, j] = acc
    return out


@njit(types.void(_MATRIX, _MATRIX, _BUFFER), cache=True)
def _kalman_step(x: np.ndarray, P: np.ndarray, buf: np.ndarray) -> None:
    """The predict and update of one accepted sample, in place on the (4, 3) state ``x`` and
    its (4, 4) per-axis covariance ``P``, with F, Q and z from ``buf`` (written by ``_gate``).

    filterpy's equations: ``x = F·x``, ``P = F·P·Fᵀ + Q``; then with ``H`` picking the rows
    p and δθ: ``S = H·P·Hᵀ + R``, ``K = P·Hᵀ·S⁻¹``, ``x += K·(z − H·x)`` and the Joseph form
    ``P = (I − K·H)·P·(I − K·H)ᵀ + K·R·Kᵀ``, which stays symmetric and positive definite.

    Raises:
        np.linalg.LinAlgError: the innovation covariance is singular.
    """
    F = buf[_F : _F + 16].reshape((4, 4))
    Q = buf[_Q : _Q + 16].reshape((4, 4))
    xp = _product(F, x, False)
    Pp = _product(_product(F, P, False), F, True) + Q
    r_pos, r_rot = buf[_R_POS], buf[_R_ROT]
    a, b, c, d = Pp[0, 0] + r_pos, Pp[0, 2], Pp[2, 0], Pp[2, 2] + r_rot
    det = a * d - b * c
    if det == 0.0:
        raise _LinAlgError("singular innovation covariance")
    s00, s01, s10, s11 = d / det, -b / det, -c / det, a / det
    K = np.zeros((4, 2))
    for i in range(4):  # K = P·Hᵀ·S⁻¹, P·Hᵀ being P's columns 0 and 2
        K[i, 0] = Pp[i, 0] * s00 + Pp[i, 2] * s10
        K[i, 1] = Pp[i, 0] * s01 + Pp[i, 2] * s11
    for k in range(3):
        y0 = buf[_Z + k] - xp[0, k]
        y1 = buf[_Z + 3 + k] - xp[2, k]
        for i in range(4):
            x[i, k] = xp[i, k] + K[i, 0] * y0 + K[i, 1] * y1
    A = np.eye(4)  # I − K·H: K's columns go to the state's columns 0 and 2
    for i in range(4):
        A[i, 0] -= K[i, 0]
        A[i, 2] -= K[i, 1]
    P[...] = _product(_product(A, Pp, False), A, True)
    for i in range(4):
        for j in range(4):
            P[i, j] += K[i, 0] * r_pos * K[j, 0] + K[i, 1] * r_rot * K[j, 1]


@njit(types.void(_MATRIX, _BUFFER), cache=True)
def _fold(x: np.ndarray, buf: np.ndarray) -> None:
    """After the update: fold δθ into q_pred, making the new q_ref, and zero it in ``x``.

    The covariance is kept. Also copies p, v and ω out of ``x`` (4, 3) into ``buf``.
    """
    for k in range(3):
        buf[_P + k] = x[0, k]
        buf[_V + k] = x[1, k]
        buf[_OMEGA + k] = x[3, k]
    # δθ relative to q_pred, which is ω·dt along from q_ref
    ex = x[2, 0] - buf[_DTHETA_PRED]
    ey = x[2, 1] - buf[_DTHETA_PRED + 1]
    ez = x[2, 2] - buf[_DTHETA_PRED + 2]
    x[2, 0] = x[2, 1] = x[2, 2] = 0.0
    q_pred = (buf[_Q_PRED], buf[_Q_PRED + 1], buf[_Q_PRED + 2], buf[_Q_PRED + 3])
    qw, qx, qy, qz = _qmul(q_pred, _exp(ex, ey, ez))
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    buf[_Q_REF], buf[_Q_REF + 1], buf[_Q_REF + 2], buf[_Q_REF + 3] = qw / n, qx / n, qy / n, qz / n


@njit(types.float64(_BUFFER, types.float64, types.float64), cache=True)
def _predict_pose(buf: np.ndarray, now: float, last: float) -> float:
    """estimate()'s prediction: p + v·dt and q_ref ⊗ exp(ω·dt) into ``buf``, at the time
    ``now`` clamped to [last, last + max_extrapolation_s], which it returns."""
    t = min(max(now, last), last + buf[_MAX_EXTRAPOLATION_S])
    dt = t - last
    for k in range(3):
        buf[_EST_P + k] = buf[_P + k] + buf[_V + k] * dt
    q_ref = (buf[_Q_REF], buf[_Q_REF + 1], buf[_Q_REF + 2], buf[_Q_REF + 3])
    rotation = _exp(buf[_OMEGA] * dt, buf[_OMEGA + 1] * dt, buf[_OMEGA + 2] * dt)
    qw, qx, qy, qz = _qmul(q_ref, rotation)
    buf[_EST_Q], buf[_EST_Q + 1], buf[_EST_Q + 2], buf[_EST_Q + 3] = qw, qx, qy, qz
    return t


# ------------------------------------------------------------------------------- helpers


def _quat_canonical(q: list[float]) -> tuple[float, ...]:
    """``q`` or ``−q``, whichever has its first non-zero component positive.

    Used where the filter starts over, so that the sign of the first sample of a stream does not
    decide the sign of every estimate after it.
    """
    for value in q:
        if value != 0.0:
            return tuple(q) if value > 0.0 else tuple(-c for c in q)
    return tuple(q)


# ndarray forms of the quaternion kernels.


def _quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of two (4,) wxyz quaternions."""
    return np.array(_qmul(tuple(a.tolist()), tuple(b.tolist())))


def _quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate of a (4,) wxyz quaternion: the inverse rotation when ``q`` is unit."""
    return q * _CONJUGATE_SIGNS


_CONJUGATE_SIGNS = np.array([1.0, -1.0, -1.0, -1.0])


def _quat_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """exp map: (3,) rotation vector [rad] to a (4,) unit wxyz quaternion."""
    return np.array(_exp(*rotvec.tolist()))


def _rotvec_from_quat(q: np.ndarray) -> np.ndarray:
    """log map: (4,) unit wxyz quaternion to its (3,) rotation vector [rad], angle in [0, π]."""
    return np.array(_log(*q.tolist()))
