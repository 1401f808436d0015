"""Intent keyframe extraction (paper §IV-B): the fewest samples whose interpolation stays within η.

Given a trajectory ``traj`` (T, D) sampled at ``times`` (T,), :func:`extract_keyframes` returns
the smallest set of sample indices ``W`` (first and last sample included) such that the
piecewise-linear interpolation through ``traj[W]`` stays within ``eta`` of *every* sample, with
these keyframes always kept (forced):

* the first and the last sample;
* both sides of every gripper change: sample ``k`` and ``k - 1`` whenever some gripper
  dimension satisfies ``|traj[k, g] - traj[k - 1, g]| > gripper_change_threshold`` (raw
  gripper units). A gripper that closes slowly, by less than the threshold per sample, forces
  nothing; its motion is then kept by the η bound like any other dimension.

Error of one sample (what "within η" means). Each dimension is divided by the scale of its
type (``position_scale_m``, ``rotation_scale_rad``, ``gripper_scale``: the raw amount that
counts as one unit of η), and the error is the **max over dimensions** of the scaled
``|sample - interpolation|``. The paper leaves the point distance ``ℓ`` open; the max-norm
makes η a per-dimension tolerance (``eta * position_scale_m`` metres on every position axis,
``eta * rotation_scale_rad`` on every angle), which is what a tolerance in mixed units can mean.

Interpolation is linear in time when ``times`` is given, in sample index otherwise: sample
``k`` between keyframes ``i < k < j`` is compared with the interpolation *at its own time*
(synchronous error), so :func:`reconstruct` reproduces every sample within η. **Departure from
the paper:** §IV-B measures the directed Hausdorff distance from each sample to the whole
continuous polyline (the nearest point anywhere on it, at any time). That distance is never
larger than the synchronous error (the interpolated point is one point of the polyline), so
our keyframes always satisfy the paper's constraint ``L(ξ̂, ξ) <= η``; but the paper's
minimum, under its looser error, can be smaller than ours (when a trajectory dwells, doubles
back or changes speed along a line). The synchronous form keeps timing, which the policy's
keyframe tokens and the reconstruction need, and it is the standard per-segment (Imai–Iri /
AWE) formulation.

Exactness. A segment ``(i, j)`` is valid iff every sample strictly between ``i`` and ``j`` is
within η of the interpolation from ``i`` to ``j``; the minimum is the shortest path from the
first to the last sample in the DAG of valid segments that jump over no forced keyframe. The
numba kernel (:mod:`policies.keyframes_kernels`) scans each ``i`` forward keeping, per
dimension, the interval of slopes that all samples so far accept; it stops only when an
interval is empty, which provably rules out every later ``j`` (validity itself is not monotone
in ``j``, so stopping at the first invalid ``j`` would not be exact). Cost ``O(T · reach · D)``,
``O(T^2 D)`` at worst; the tests compare it with exhaustive search over keyframe subsets and
with a direct O(T^3) DP.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from drivers.config import ConfigModel
from drivers.errors import AdaptorError

from . import keyframes_kernels as _k

__all__ = [
    "BIMANUAL_JOINT_TYPES",
    "DimensionType",
    "InvalidTrajectory",
    "KeyframeConfig",
    "extract_keyframes",
    "forced_keyframes",
    "reconstruct",
    "reconstruction_error",
    "warm_up",
]

DimensionType = Literal["position", "rotation", "gripper"]
"""Type of one trajectory dimension: ``position`` [m], ``rotation`` [rad] (joint angles too),
``gripper`` (the gripper's own unit, e.g. opening [m])."""

BIMANUAL_JOINT_TYPES: tuple[DimensionType, ...] = (("rotation",) * 6 + ("gripper",)) * 2
"""ALOHA-style 14-D joint layout: per arm (left, then right) six joint angles and the gripper."""


class InvalidTrajectory(AdaptorError, ValueError):
    """A trajectory, its times or a keyframe list cannot be used.

    Attributes:
        quantity: what was checked (``"traj"``, ``"times"``, ``"keyframes"``).
        index: the first offending index (row or (row, column)), or ``None``.
    """

    def __init__(self, quantity: str, message: str, index: int | tuple[int, int] | None = None) -> None:
        self.quantity = quantity
        self.index = index
        super().__init__(f"{quantity}: {message}")


class KeyframeConfig(ConfigModel):
    """Tolerance, per-type scales and gripper-change rule of :func:`extract_keyframes`."""

    eta: float = Field(default=1.0, ge=0, allow_inf_nan=False)
    """Tolerance in scaled units: the largest allowed max-over-dimensions scaled error."""
    dimension_types: tuple[DimensionType, ...] = Field(default=BIMANUAL_JOINT_TYPES, min_length=1)
    """Type of each dimension, in column order (D,). The default is :data:`BIMANUAL_JOINT_TYPES`."""
    position_scale_m: float = Field(default=0.005, gt=0, allow_inf_nan=False)
    """One unit of η on a ``position`` dimension [m]."""
    rotation_scale_rad: float = Field(default=0.01, gt=0, allow_inf_nan=False)
    """One unit of η on a ``rotation`` dimension [rad]."""
    gripper_scale: float = Field(default=0.005, gt=0, allow_inf_nan=False)
    """One unit of η on a ``gripper`` dimension [gripper unit]."""
    gripper_change_threshold: float = Field(default=0.01, gt=0, allow_inf_nan=False)
    """A step between consecutive samples larger than this on a gripper dimension is a change,
    and forces both samples as keyframes [gripper unit, raw, not scaled]."""

    @property
    def dims(self) -> int:
        """Number of dimensions D the config describes."""
        return len(self.dimension_types)

    def scales(self) -> np.ndarray:
        """(D,) raw amount per unit of η of each dimension, from its type."""
        per_type = {"position": self.position_scale_m, "rotation": self.rotation_scale_rad,
                    "gripper": self.gripper_scale}  # fmt: skip
        return np.array([per_type[kind] for kind in self.dimension_types])

    def gripper_dims(self) -> np.ndarray:
        """(G,) int64 column indices of the ``gripper`` dimensions."""
        return np.array([d for d, kind in enumerate(self.dimension_types) if kind == "gripper"], dtype=np.int64)


def _check_traj(traj: np.ndarray, dims: int | None) -> np.ndarray:
    arr = np.asarray(traj)
    if arr.ndim != 2 or arr.shape[0] < 1:
        raise InvalidTrajectory("traj", f"expected a (T, D) array with T >= 1, got shape {arr.shape}")
    if dims is not None and arr.shape[1] != dims:
        raise InvalidTrajectory("traj", f"has {arr.shape[1]} dimensions but config.dimension_types gives {dims}; "
                                "give one type per column")  # fmt: skip
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise InvalidTrajectory("traj", f"expected real numbers, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    bad = ~np.isfinite(arr)
    if bad.any():
        row, col = (int(v) for v in np.argwhere(bad)[0])
        raise InvalidTrajectory("traj", f"non-finite value {arr[row, col]} at sample {row}, dimension {col} "
                                f"({int(bad.sum())} in all); drop or fill them first", (row, col))  # fmt: skip
    return arr


def _check_times(times: np.ndarray | None, n: int) -> np.ndarray:
    if times is None:
        return np.arange(n, dtype=np.float64)
    t = np.asarray(times)
    if t.shape != (n,):
        raise InvalidTrajectory("times", f"expected shape ({n},) to match traj, got {t.shape}")
    t = np.ascontiguousarray(t, dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise InvalidTrajectory("times", f"non-finite value {t[bad[0]]} at sample {bad[0]}", int(bad[0]))
    steps = np.flatnonzero(np.diff(t) <= 0)
    if steps.size:
        k = int(steps[0]) + 1
        raise InvalidTrajectory("times", f"must be strictly increasing; t[{k}] = {t[k]} <= t[{k - 1}] = {t[k - 1]}", k)
    return t


def forced_keyframes(traj: np.ndarray, config: KeyframeConfig) -> np.ndarray:
    """Indices (F,) int64, sorted, that every solution keeps: first, last, both sides of each gripper change.

    Raises:
        InvalidTrajectory: ``traj`` is not (T, D) with D = ``config.dims``, or holds NaN/inf.
    """
    x = _check_traj(traj, config.dims)
    return _forced(x, config)


def _forced(x: np.ndarray, config: KeyframeConfig) -> np.ndarray:
    n = x.shape[0]
    forced = np.zeros(n, dtype=bool)
    forced[0] = forced[-1] = True
    grip = config.gripper_dims()
    if grip.size and n > 1:
        change = (np.abs(np.diff(x[:, grip], axis=0)) > config.gripper_change_threshold).any(axis=1)  # (T-1,)
        forced[1:] |= change
        forced[:-1] |= change
    return np.flatnonzero(forced).astype(np.int64)


def extract_keyframes(traj: np.ndarray, config: KeyframeConfig, times: np.ndarray | None = None) -> np.ndarray:
    """Fewest keyframes whose interpolation is within ``config.eta`` of every sample.

    Args:
        traj: (T, D) samples, raw units per ``config.dimension_types`` ([m], [rad], gripper unit).
        config: tolerance, per-type scales and gripper-change rule.
        times: (T,) strictly increasing sample times [s]; ``None`` interpolates in sample index.

    Returns:
        (K,) int64 sorted sample indices, ``K >= min(T, 2)``, including ``0``, ``T - 1`` and
        every index of :func:`forced_keyframes`. Among equally small sets the kernel's tie-break
        (earliest predecessor, from the end backwards) picks one, deterministically.

    Raises:
        InvalidTrajectory: (a ``ValueError``) ``traj`` is not (T, D) with D = ``config.dims``,
            holds NaN/inf, or ``times`` has the wrong shape, is non-finite or not increasing.
    """
    x = _check_traj(traj, config.dims)
    t = _check_times(times, x.shape[0])
    n = x.shape[0]
    if n == 1:
        return np.zeros(1, dtype=np.int64)
    forced = _forced(x, config)
    next_forced = forced[np.searchsorted(forced, np.arange(n), side="right").clip(max=forced.size - 1)]
    with np.errstate(over="ignore"):
        scaled = np.ascontiguousarray(x / config.scales())
    if not np.isfinite(scaled).all():
        raise InvalidTrajectory("traj", f"overflows when divided by the per-type scales {config.scales().tolist()}; "
                                "use larger scales or smaller units")  # fmt: skip
    return _k.min_keyframes(scaled, t, float(config.eta), next_forced.astype(np.int64))


def warm_up(config: KeyframeConfig | None = None) -> None:
    """Compile, or load from numba's cache, the keyframe kernels now, for the argument types
    :func:`extract_keyframes` and the intent tokenizer pass them.

    A first call compiles them, which holds the interpreter lock in long stretches. The service
    saves a recording beside its running control loop, and on a fresh checkout that first save
    cost the loop 7 deadlines in a row (a ``loop_overrun`` protective stop in the first ``make
    demo``). The service calls this before it starts its devices, and
    :class:`controller.recorder.IntentRecorder` when it is built (the kernels' argument types do
    not depend on the config; the default is used when none is given).
    """
    config = config or KeyframeConfig()
    n = 4
    ramp = np.linspace(0.0, 1.0, n)[:, None] * np.ones((1, config.dims))
    extract_keyframes(ramp, config, np.arange(n, dtype=np.float64))
    _k.drop_flattest(np.ascontiguousarray(ramp, dtype=np.float64), 2)


def _check_keyframes(keyframes: np.ndarray, n: int) -> np.ndarray:
    kf = np.asarray(keyframes)
    if kf.ndim != 1 or kf.size < 1 or not np.issubdtype(kf.dtype, np.integer):
        raise InvalidTrajectory("keyframes", f"expected a non-empty (K,) integer array, got shape {kf.shape}, "
                                f"dtype {kf.dtype}")  # fmt: skip
    kf = kf.astype(np.int64)
    if kf[0] != 0 or kf[-1] != n - 1 or (kf.size > 1 and np.any(np.diff(kf) <= 0)):
        raise InvalidTrajectory("keyframes", f"must be strictly increasing from 0 to T - 1 = {n - 1}, "
                                f"got {kf.tolist() if kf.size <= 20 else kf}")  # fmt: skip
    return kf


def reconstruct(traj: np.ndarray, keyframes: np.ndarray, times: np.ndarray | None = None) -> np.ndarray:
    """Piecewise-linear interpolation (T, D) of ``traj`` through ``traj[keyframes]``.

    Linear in ``times`` [s] if given, else in sample index; equal to ``traj`` at the keyframes.

    Raises:
        InvalidTrajectory: bad ``traj`` or ``times`` (as in :func:`extract_keyframes`), or
            ``keyframes`` not strictly increasing from ``0`` to ``T - 1``.
    """
    x = _check_traj(traj, None)
    n = x.shape[0]
    t = _check_times(times, n)
    kf = _check_keyframes(keyframes, n)
    if kf.size == 1:
        return x.copy()
    seg = np.searchsorted(kf, np.arange(n), side="right").clip(1, kf.size - 1) - 1  # (T,) segment of each sample
    i, j = kf[seg], kf[seg + 1]
    w = (t - t[i]) / (t[j] - t[i])
    out = x[i] + w[:, None] * (x[j] - x[i])
    out[kf] = x[kf]
    return out


def reconstruction_error(
    traj: np.ndarray, keyframes: np.ndarray, config: KeyframeConfig, times: np.ndarray | None = None
) -> float:
    """Largest scaled error over samples and dimensions of :func:`reconstruct` (compare with ``config.eta``).

    Raises:
        InvalidTrajectory: as :func:`reconstruct`, or D differs from ``config.dims``.
    """
    x = _check_traj(traj, config.dims)
    err = np.abs(reconstruct(x, keyframes, times) - x) / config.scales()
    return float(err.max())
