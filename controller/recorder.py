"""RECORD mode: capture a demonstration at the control rate, then store it as an intent and an episode.

The loop thread calls :meth:`IntentRecorder.record` once per tick; it only copies the tick's
numbers into preallocated numpy buffers (they double when full, so a long recording costs a few
amortised copies, never an allocation per tick) under a lock held for microseconds, and does no
I/O. :meth:`IntentRecorder.stop`, on whichever thread the caller picks, then

1. extracts the intent's keyframes (``policies.keyframes``, η from :class:`RecorderConfig`);
2. writes the episode as ALOHA-layout HDF5 under a temporary name and renames it into place
   (``policies.episodes.write_episode`` for the 14-D ALOHA layout), so a crash never leaves a
   half file under the final name;
3. adds the intent row to the :class:`~controller.intent_store.IntentStore` only once the file
   exists; if that insert fails the file is removed again, so no row points at a missing file
   and no file lacks its row (a hard crash between 2 and 3 can leave a complete file without a
   row, never the reverse).

If ``stop`` fails midway the samples stay in memory (state ``UNSAVED``): call ``stop`` again or
``cancel``. Column layout, per arm in the order given: its joints [rad] then its gripper,
normalised 0 closed .. 1 open over the arm's ``GripperSpec`` range (0 for an arm without a
gripper). Two 6-joint arms give ALOHA's 14 columns; other arms (RM75: 7 joints) give
``sum(joints) + arms`` columns with the same datasets, which ``read_episode`` (14-D only) rejects;
the file's attributes name every column either way.
"""

from __future__ import annotations

import enum
import json
import logging
import math
import os
import re
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import h5py
import numpy as np
import pinocchio as pin
from pydantic import Field

from drivers import ArmSpec, ConfigModel, JointCommand, JointState
from drivers.episode import ALOHA_STATE_DIM, Episode
from drivers.errors import AdaptorError, ConfigError
from policies.episodes import write_episode
from policies.keyframes import DimensionType, KeyframeConfig, extract_keyframes, warm_up

from .intent_store import IntentStore, RecordedIntent, StopReason

if TYPE_CHECKING:
    from .teleop import TeleopChannel

__all__ = ["IntentRecorder", "RecordStatus", "RecorderConfig", "RecorderInputError", "RecorderState",
           "RecorderStateError", "RecordingLayout", "RecordingTap", "tcp_xyz_wxyz"]  # fmt: skip

_log = logging.getLogger(__name__)
TcpPose = tuple[np.ndarray, np.ndarray]
"""(position (3,) [m], unit quaternion wxyz (4,)) of one arm's TCP in the world."""
TickHook = Callable[[float, dict[str, JointState], dict[str, JointCommand]], None]
"""``ControlLoop.on_tick``: ``(now_s, states, commands)``."""


class RecorderConfig(ConfigModel):
    """How intents are recorded and reduced to keyframes."""

    keyframes: KeyframeConfig = KeyframeConfig(eta=2.0)
    """η, per-type scales and the gripper-change rule (``policies.dataset``'s default η). Leave
    ``dimension_types`` unset to derive it from the arms (rotation per joint, gripper per arm)."""
    intent_source: Literal["commanded", "measured"] = "commanded"
    """Which joint trajectory is the intent: the commanded targets (the operator's ξ*, what
    ``policies.dataset`` extracts intents from) or the measured joints."""
    max_duration_s: float = Field(default=300.0, gt=0, allow_inf_nan=False)
    """A recording longer than this stops by itself (status ``LIMIT_REACHED``) [s]."""
    max_image_bytes: int = Field(default=4 * 1024**3, ge=0)
    """Camera frames held in memory; past this the recording stops by itself [bytes]."""
    initial_capacity_s: float = Field(default=60.0, gt=0, allow_inf_nan=False)
    """Recording time preallocated [s] (5.5 MB for two 6-joint arms at 200 Hz); past it the
    buffers double, a copy that costs the loop thread ~1 ms per 8 k samples held, so size it to
    cover the usual demonstration. Buffers are kept for the next recording."""


class RecorderState(enum.Enum):
    IDLE = "idle"
    RECORDING = "recording"
    LIMIT_REACHED = "limit_reached"
    """A limit stopped the recording; samples are kept until :meth:`IntentRecorder.stop` saves them."""
    SAVING = "saving"
    UNSAVED = "unsaved"
    """``stop`` failed; samples are kept: call ``stop`` again or ``cancel``."""


class RecordStatus(enum.Enum):
    """Outcome of one :meth:`IntentRecorder.record` call."""

    RECORDED = "recorded"
    NOT_RECORDING = "not_recording"
    """No recording is running (idle, saving): nothing was kept."""
    LIMIT_REACHED = "limit_reached"
    """A limit (see :class:`RecorderConfig`) has stopped the recording: this sample was not kept."""


class RecorderStateError(AdaptorError, RuntimeError):
    """A recorder call is not allowed in its current state (the message says what to call first)."""


class RecorderInputError(AdaptorError, ValueError):
    """A tick handed to :meth:`IntentRecorder.record` is malformed; nothing of it was kept.

    Attributes:
        quantity: what was wrong (``"states"``, ``"position_rad"``, ``"now_s"``, ...).
        arm: the arm concerned, or ``None``.
    """

    def __init__(self, quantity: str, message: str, arm: str | None = None) -> None:
        self.quantity = quantity
        self.arm = arm
        super().__init__(f"{quantity}{f' of arm {arm!r}' if arm else ''}: {message}; the tick was not recorded")


@dataclass(frozen=True)
class RecordingLayout:
    """Column layout of a recording: per arm its joints, then its gripper."""

    arms: tuple[str, ...]
    joint_counts: tuple[int, ...]
    column_names: tuple[str, ...]
    gripper_ranges_m: tuple[tuple[float, float] | None, ...]
    offsets: tuple[int, ...]
    """First column of each arm."""

    @classmethod
    def from_specs(cls, arm_specs: Mapping[str, ArmSpec], arms: Sequence[str] | None = None) -> RecordingLayout:
        """Layout of ``arms`` (default: ``arm_specs``' order).

        Raises:
            ValueError: an arm is not in ``arm_specs`` (the message lists those that are).
        """
        order = tuple(arm_specs if arms is None else arms)
        unknown = [a for a in order if a not in arm_specs]
        if unknown or not order or len(set(order)) != len(order):
            raise ValueError(f"arms {list(order)} must be distinct names from {list(arm_specs)}")
        specs = [arm_specs[a] for a in order]
        names: list[str] = []
        offsets: list[int] = []
        for arm, spec in zip(order, specs, strict=True):
            offsets.append(len(names))
            names += [*spec.joint_names, f"{arm}/gripper"]
        ranges = tuple(None if s.gripper is None else s.gripper.normalised_range_m for s in specs)
        return cls(order, tuple(s.n_joints for s in specs), tuple(names), ranges, tuple(offsets))

    @property
    def dims(self) -> int:
        return len(self.column_names)

    def dimension_types(self) -> tuple[DimensionType, ...]:
        return tuple(t for n in self.joint_counts for t in (("rotation",) * n + ("gripper",)))

    def normalised_gripper(self, arm_index: int, opening_m: float) -> float:
        """Opening [m] -> 0 (closed) .. 1 (open) over the arm's range; 0 without a gripper."""
        rng = self.gripper_ranges_m[arm_index]
        if rng is None or rng[1] <= rng[0]:
            return 0.0
        return (opening_m - rng[0]) / (rng[1] - rng[0])


class _Buffers:
    """Preallocated per-tick arrays, doubling when full; images as a list of frame copies (a
    doubling copy of gigabytes of frames would stall the loop)."""

    def __init__(self, capacity: int, dims: int, n_arms: int) -> None:
        self.n = 0
        self.times_s = np.empty(capacity)  # (N,)
        self.qpos = np.empty((capacity, dims))  # (N, D)
        self.qvel = np.empty((capacity, dims))  # (N, D)
        self.action = np.empty((capacity, dims))  # (N, D)
        self.ee = np.empty((capacity, 7 * n_arms))  # (N, 7 A)
        self.images: dict[str, list[np.ndarray]] = {}
        self.image_bytes = 0

    def reserve_next(self) -> None:
        if self.n < self.times_s.shape[0]:
            return
        cap = 2 * self.times_s.shape[0]
        for name in ("times_s", "qpos", "qvel", "action", "ee"):
            old = getattr(self, name)
            new = np.empty((cap, *old.shape[1:]))
            new[: self.n] = old[: self.n]
            setattr(self, name, new)


def tcp_xyz_wxyz(pose: pin.SE3) -> TcpPose:
    """A pinocchio placement (``TeleopChannel.ik.forward(q)``) as (position (3,) [m], quaternion wxyz (4,))."""
    x, y, z, w = pin.Quaternion(pose.rotation).coeffs()
    return pose.translation.copy(), np.array([w, x, y, z])


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:64] or "teleop"


class IntentRecorder:
    """Records one demonstration at a time (see the module docstring for the life of a recording).

    Args:
        robot: robot name stored with each intent.
        arm_specs: the robot's arms; their order (or ``arms``) is the column order.
        dt_s: control period [s] (the episode's tick).
        store: where intents go.
        episode_dir: folder of the HDF5 episodes (``episode_<start ms>.hdf5``, unique per start).
        config: recording settings.
        arms: column order, a subset of ``arm_specs`` (default: all, in ``arm_specs`` order).
        simulated: the ``sim`` attribute of the episode files (ACT marks simulated data).
        wall_clock: Unix time [s] for ``created_s`` and file names.

    Raises:
        ConfigError: ``config.keyframes.dimension_types`` is set but does not match the arms' columns.
    """

    def __init__(
        self,
        robot: str,
        arm_specs: Mapping[str, ArmSpec],
        dt_s: float,
        store: IntentStore,
        episode_dir: str | Path,
        config: RecorderConfig | None = None,
        *,
        arms: Sequence[str] | None = None,
        simulated: bool = False,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0 [s], got {dt_s}")
        self.robot = robot
        self.layout = RecordingLayout.from_specs(arm_specs, arms)
        self.dt_s = float(dt_s)
        self.store = store
        self.episode_dir = Path(episode_dir)
        self.config = config or RecorderConfig()
        self.simulated = simulated
        self._wall = wall_clock
        self.keyframe_config = self._keyframe_config()
        warm_up(self.keyframe_config)  # not in the first save, beside the running loop
        self._arm_set = frozenset(self.layout.arms)
        self._lock = threading.Lock()
        self._state = RecorderState.IDLE
        capacity = max(2, math.ceil(self.config.initial_capacity_s / self.dt_s))
        self._buf = _Buffers(capacity, self.layout.dims, len(self.layout.arms))
        self._grip_cmd: list[float | None] = [None] * len(self.layout.arms)
        self._instruction = ""
        self._t0_s = 0.0
        self._created_s = 0.0
        self._limit_reason: StopReason | None = None
        self.last_error: BaseException | None = None
        """What made the last ``stop`` fail (state ``UNSAVED``), else ``None``."""

    def _keyframe_config(self) -> KeyframeConfig:
        kf = self.config.keyframes
        derived = self.layout.dimension_types()
        if "dimension_types" in kf.model_fields_set:
            if len(kf.dimension_types) != len(derived):
                raise ConfigError("RecorderConfig", "keyframes.dimension_types",
                                  f"{len(kf.dimension_types)} types given but the arms "
                                  f"{dict(zip(self.layout.arms, self.layout.joint_counts, strict=True))} (joints) "
                                  f"have {len(derived)} columns, joints plus a gripper each; leave it unset "
                                  "to derive them")  # fmt: skip
            return kf
        return KeyframeConfig.model_validate({**kf.model_dump(), "dimension_types": derived})

    # -- state -------------------------------------------------------------------------------
    @property
    def state(self) -> RecorderState:
        return self._state

    @property
    def recording(self) -> bool:
        """True while ticks are being kept."""
        return self._state is RecorderState.RECORDING

    @property
    def n_samples(self) -> int:
        """Samples held now (the running or unsaved recording)."""
        return self._buf.n

    # -- control (any thread) ------------------------------------------------------------------
    def start(self, instruction: str, now_s: float) -> None:
        """Begin recording for ``instruction`` at loop time ``now_s`` [s].

        Raises:
            RecorderStateError: a recording is running, being saved, or held unsaved.
        """
        if not isinstance(instruction, str):
            raise TypeError(f"instruction must be a str, got {type(instruction).__name__}")
        if not math.isfinite(now_s):
            raise ValueError(f"start now_s must be finite [s], got {now_s}")
        with self._lock:
            if self._state is not RecorderState.IDLE:
                raise RecorderStateError(f"cannot start: the recorder is {self._state.value} "
                                         f"({self._buf.n} samples held); call stop() to save them or cancel()")
            self._reset()
            self._instruction = instruction
            self._t0_s = float(now_s)
            self._created_s = float(self._wall())
            self._state = RecorderState.RECORDING

    def cancel(self) -> bool:
        """Drop the running or unsaved recording. Returns whether there was one.

        Raises:
            RecorderStateError: a ``stop`` is saving it right now.
        """
        with self._lock:
            if self._state is RecorderState.SAVING:
                raise RecorderStateError("cannot cancel: stop() is saving the recording now")
            had = self._state is not RecorderState.IDLE
            self._reset()
            return had

    def _reset(self) -> None:
        self._state = RecorderState.IDLE
        self._buf.n = 0
        self._buf.images = {}
        self._buf.image_bytes = 0
        self._grip_cmd = [None] * len(self.layout.arms)
        self._limit_reason = None
        self.last_error = None

    # -- the tick (loop thread) ----------------------------------------------------------------
    def record(
        self,
        now_s: float,
        states: Mapping[str, JointState],
        commands: Mapping[str, JointCommand],
        tcp: Mapping[str, TcpPose],
        images: Mapping[str, np.ndarray] | None = None,
    ) -> RecordStatus:
        """Keep one tick: measured states, the commands sent, each TCP pose, optional camera frames.

        An arm missing from ``commands`` (disabled: the loop sent it nothing) is recorded as
        holding its measured position. A command's ``gripper_position_m = None`` repeats the
        previous gripper command (at first, the measured opening). ``images``: camera name ->
        (H, W, 3) uint8, the same cameras every tick (one missing repeats its last frame).

        Raises:
            RecorderInputError: unknown or missing arm names, wrong joint counts or shapes,
                NaN/inf, or ``now_s`` not after the previous sample. Nothing of the tick is kept;
                earlier samples are untouched.
        """
        with self._lock:
            if self._state is not RecorderState.RECORDING:
                return (RecordStatus.LIMIT_REACHED if self._state is RecorderState.LIMIT_REACHED
                        else RecordStatus.NOT_RECORDING)  # fmt: skip
            if now_s - self._t0_s > self.config.max_duration_s:
                return self._limit(StopReason.MAX_DURATION, f"{self.config.max_duration_s} s")
            buf = self._buf
            k = buf.n
            self._check_tick(now_s, states, commands, tcp, k)
            buf.reserve_next()
            grip_cmd = self._fill(k, states, commands, tcp)
            self._check_finite(k)
            if images is not None or buf.images:
                frames = self._frames(images or {}, k)
                if buf.image_bytes + sum(f.nbytes for f in frames.values()) > self.config.max_image_bytes:
                    return self._limit(StopReason.MAX_IMAGE_BYTES, f"{self.config.max_image_bytes} bytes of frames")
                for cam, frame in frames.items():
                    buf.images.setdefault(cam, []).append(frame)
                    buf.image_bytes += frame.nbytes
            buf.times_s[k] = now_s
            self._grip_cmd = grip_cmd
            buf.n = k + 1
            return RecordStatus.RECORDED

    def _limit(self, reason: StopReason, what: str) -> RecordStatus:
        self._state = RecorderState.LIMIT_REACHED
        self._limit_reason = reason
        _log.warning("recording %r stopped by itself after %d samples: %s reached; stop() saves it",
                     self._instruction, self._buf.n, what)  # fmt: skip
        return RecordStatus.LIMIT_REACHED

    def _check_tick(self, now_s: float, states: Mapping[str, JointState], commands: Mapping[str, JointCommand],
                    tcp: Mapping[str, TcpPose], k: int) -> None:  # fmt: skip
        if not math.isfinite(now_s):
            raise RecorderInputError("now_s", f"must be finite [s], got {now_s}")
        if k and not now_s > self._buf.times_s[k - 1]:
            raise RecorderInputError("now_s", f"{now_s} is not after the previous sample's {self._buf.times_s[k - 1]}")
        expected = sorted(self._arm_set)
        if states.keys() != self._arm_set:
            raise RecorderInputError("states", f"arms {sorted(states)} given, expected exactly {expected}")
        if tcp.keys() != self._arm_set:
            raise RecorderInputError("tcp", f"arms {sorted(tcp)} given, expected exactly {expected}")
        if not commands.keys() <= self._arm_set:
            raise RecorderInputError("commands", f"unknown arms {sorted(set(commands) - self._arm_set)}; "
                                     f"expected some of {expected}")  # fmt: skip

    def _fill(self, k: int, states: Mapping[str, JointState], commands: Mapping[str, JointCommand],
              tcp: Mapping[str, TcpPose]) -> list[float | None]:  # fmt: skip
        """Write row ``k`` (not yet counted) and return the gripper commands it implies."""
        buf, lay = self._buf, self.layout
        grip_cmd = list(self._grip_cmd)
        for i, arm in enumerate(lay.arms):
            a, n = lay.offsets[i], lay.joint_counts[i]
            state = states[arm]
            if state.position_rad.shape[0] != n:
                raise RecorderInputError("position_rad", f"{state.position_rad.shape[0]} joints, expected {n}", arm)
            g = lay.normalised_gripper(i, state.gripper_position_m)
            buf.qpos[k, a : a + n] = state.position_rad
            buf.qpos[k, a + n] = g
            buf.qvel[k, a : a + n] = state.velocity_rad_s
            buf.qvel[k, a + n] = 0.0  # gripper speed: differenced in stop()
            command = commands.get(arm)
            if command is None:
                buf.action[k, a : a + n] = state.position_rad
            else:
                if command.position_rad.shape[0] != n:
                    raise RecorderInputError("command position_rad",
                                             f"{command.position_rad.shape[0]} joints, expected {n}", arm)  # fmt: skip
                buf.action[k, a : a + n] = command.position_rad
                if command.gripper_position_m is not None:
                    grip_cmd[i] = lay.normalised_gripper(i, command.gripper_position_m)
            if grip_cmd[i] is None:
                grip_cmd[i] = g
            buf.action[k, a + n] = grip_cmd[i]
            pose = tcp[arm]
            if len(pose) != 2 or np.shape(pose[0]) != (3,) or np.shape(pose[1]) != (4,):
                raise RecorderInputError("tcp", "expected (position (3,) [m], quaternion wxyz (4,))", arm)
            buf.ee[k, 7 * i : 7 * i + 3] = pose[0]
            buf.ee[k, 7 * i + 3 : 7 * i + 7] = pose[1]
            norm = math.sqrt(float(np.dot(buf.ee[k, 7 * i + 3 : 7 * i + 7], buf.ee[k, 7 * i + 3 : 7 * i + 7])))
            if abs(norm - 1.0) > 1e-3:
                raise RecorderInputError("tcp quaternion", f"norm {norm:.6g}, expected a unit quaternion wxyz", arm)
        return grip_cmd

    def _check_finite(self, k: int) -> None:
        buf = self._buf
        rows = {"position_rad / gripper": buf.qpos[k], "velocity_rad_s": buf.qvel[k],
                "command": buf.action[k], "tcp": buf.ee[k]}  # fmt: skip
        if math.isfinite(sum(float(r.sum()) for r in rows.values())):
            return
        for quantity, row in rows.items():
            bad = np.flatnonzero(~np.isfinite(row))
            if bad.size:
                names = self.layout.column_names if quantity != "tcp" else None
                at = [names[j] for j in bad] if names else [f"{self.layout.arms[j // 7]}[{j % 7}]" for j in bad]
                raise RecorderInputError(quantity, f"non-finite values at {at}: {row[bad].tolist()}")

    def _frames(self, images: Mapping[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
        buf = self._buf
        if buf.images and not images.keys() <= buf.images.keys():
            raise RecorderInputError("images", f"cameras {sorted(images)}; this recording has {sorted(buf.images)}")
        if k and not buf.images and images:
            raise RecorderInputError("images", "cameras must send frames from the first sample on")
        out: dict[str, np.ndarray] = {}
        for cam in buf.images or images:
            frame = images.get(cam)
            if frame is None:
                out[cam] = buf.images[cam][-1]
                continue
            frame = np.asarray(frame)
            shape = buf.images[cam][0].shape if cam in buf.images else None
            if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3 or shape not in (None, frame.shape):
                raise RecorderInputError("images", f"camera {cam!r}: expected (H, W, 3) uint8"
                                         f"{f' of shape {shape}' if shape else ''}, got {frame.shape} {frame.dtype}")
            out[cam] = frame.copy()
        return out

    # -- saving (any thread) -------------------------------------------------------------------
    def stop(self, now_s: float) -> RecordedIntent:
        """Stop (if still recording) and save: keyframes, the HDF5 episode, then the intent row.

        ``now_s`` [s] is the loop time of the stop request (logged with the recording's length).
        Returns the stored intent, its ``id`` set.

        Raises:
            RecorderStateError: nothing was started, a save is in progress, or no sample was
                recorded (the empty recording is dropped).
            Any error of keyframe extraction, the file write or the store: the recorder is then
                ``UNSAVED`` with every sample kept, no row added and no file left behind.
        """
        with self._lock:
            if self._state in (RecorderState.IDLE, RecorderState.SAVING):
                raise RecorderStateError("stop() without a recording: call start(instruction, now_s) first"
                                         if self._state is RecorderState.IDLE else
                                         "stop(): another stop() is saving the recording now")  # fmt: skip
            if self._buf.n == 0:
                self._reset()
                raise RecorderStateError("stop(): no tick was recorded since start(); nothing was stored")
            self._state = RecorderState.SAVING
        reason = self._limit_reason or StopReason.OPERATOR
        _log.info("saving recording %r: %d samples, stopped at %.3f s (%s)", self._instruction, self._buf.n,
                  now_s - self._t0_s, reason.value)  # fmt: skip
        try:
            intent = self._save(reason)
        except BaseException as err:
            with self._lock:
                self._state = RecorderState.UNSAVED
                self.last_error = err
            raise
        with self._lock:
            self._reset()
        return intent

    def _save(self, reason: StopReason) -> RecordedIntent:
        buf, lay, n = self._buf, self.layout, self._buf.n
        times = buf.times_s[:n].copy()
        qpos, qvel, action = buf.qpos[:n].copy(), buf.qvel[:n].copy(), buf.action[:n].copy()
        grip = np.array([a + c for a, c in zip(lay.offsets, lay.joint_counts, strict=True)])
        if n > 1:
            qvel[1:, grip] = np.diff(qpos[:, grip], axis=0) / np.diff(times)[:, None]
        traj = action if self.config.intent_source == "commanded" else qpos
        keys = extract_keyframes(traj, self.keyframe_config, times)
        path = self._episode_path()
        images = {cam: np.stack(frames) for cam, frames in buf.images.items()}
        intent = RecordedIntent(
            robot=self.robot, instruction=self._instruction, arms=lay.arms, joint_counts=lay.joint_counts,
            dimension_types=self.keyframe_config.dimension_types, created_s=self._created_s, dt_s=self.dt_s,
            eta=self.keyframe_config.eta, times_s=times, joint_traj=traj, ee_traj_xyz_wxyz=buf.ee[:n],
            keyframe_indices=keys, episode_path=str(path), stop_reason=reason,
        )  # fmt: skip
        _write_episode_file(path, intent, qpos, qvel, action, images, lay, self.simulated,
                            self.config.intent_source)  # fmt: skip
        try:
            intent_id = self.store.add(intent)
        except BaseException:
            path.unlink(missing_ok=True)  # the row was never added: leave no orphan file either
            raise
        return replace(intent, id=intent_id)

    def _episode_path(self) -> Path:
        stamp = int(self._created_s * 1000)
        while True:
            path = self.episode_dir / f"episode_{stamp}.hdf5"
            if not path.exists():
                return path
            stamp += 1


def _write_episode_file(path: Path, intent: RecordedIntent, qpos: np.ndarray, qvel: np.ndarray, action: np.ndarray,
                        images: dict[str, np.ndarray], layout: RecordingLayout, simulated: bool,
                        intent_source: str) -> None:  # fmt: skip
    """ALOHA-layout episode at ``path``, atomically: staged under a hidden ``.tmp`` name, annotated
    with the layout, fsynced, renamed. Any failure removes the staging file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = path.with_name(f".{path.name}.{os.getpid()}.staging.tmp")
    try:
        if layout.dims == ALOHA_STATE_DIM:
            episode = Episode(qpos=qpos, qvel=qvel, action=action, task=_slug(intent.instruction), seed=-1,
                              success=False, dt_s=intent.dt_s, images=images)  # fmt: skip
            write_episode(staging, episode)
            with h5py.File(staging, "r+") as f:
                _annotate(f, intent, layout, simulated, intent_source)
        else:
            with h5py.File(staging, "w") as f:
                f.attrs.update({"task": _slug(intent.instruction), "seed": -1, "success": False, "dt": intent.dt_s})
                obs = f.create_group("observations")
                obs.create_dataset("qpos", data=qpos)
                obs.create_dataset("qvel", data=qvel)
                cams = obs.create_group("images")
                for cam, frames in images.items():
                    cams.create_dataset(cam, data=frames, chunks=(1, *frames.shape[1:]), compression="gzip",
                                        compression_opts=4)  # fmt: skip
                f.create_dataset("action", data=action)
                _annotate(f, intent, layout, simulated, intent_source)
        with open(staging, "rb+") as raw:
            os.fsync(raw.fileno())
        os.replace(staging, path)
    except BaseException:
        staging.unlink(missing_ok=True)
        raise
    try:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def _annotate(f: h5py.File, intent: RecordedIntent, layout: RecordingLayout, simulated: bool,
              intent_source: str) -> None:  # fmt: skip
    """Our metadata, ignored by ACT readers: the column layout, the instruction, times and TCP poses."""
    f.attrs.update({
        "sim": simulated,
        "robot": intent.robot,
        "instruction": intent.instruction,
        "success_known": False,
        "arms": json.dumps(list(layout.arms)),
        "joint_counts": json.dumps(list(layout.joint_counts)),
        "columns": json.dumps(list(layout.column_names)),
        "layout": "per arm in `arms` order: its joints [rad] (qvel [rad/s], action: targets [rad]), then its "
                  "gripper normalised 0 closed .. 1 open over gripper_range_m (qvel [1/s]; 0 without a gripper)",
        "gripper_range_m": json.dumps(list(layout.gripper_ranges_m)),
        "created_s": intent.created_s,
        "stop_reason": intent.stop_reason.value,
        "intent_source": intent_source,
        "keyframe_eta": intent.eta,
    })  # fmt: skip
    f.create_dataset("times_s", data=intent.times_s)
    f.create_dataset("keyframe_indices", data=intent.keyframe_indices)
    f.create_dataset("ee_xyz_wxyz", data=intent.ee_traj_xyz_wxyz)


class RecordingTap:
    """The control loop's ``on_tick`` hook for a recorder: TCP poses by forward kinematics, then ``record``.

    Does nothing while the recorder is not recording (no kinematics either). A malformed tick
    is counted and logged, never raised: a recording problem must not stop the control loop.

    Args:
        recorder: the recorder to feed.
        channels: the loop's teleop channels (their ``ik.forward`` gives the TCP pose).
        chain: another ``on_tick`` hook to call first (telemetry), or ``None``.
    """

    def __init__(self, recorder: IntentRecorder, channels: Mapping[str, TeleopChannel],
                 chain: TickHook | None = None) -> None:  # fmt: skip
        self.recorder = recorder
        self.channels = channels
        self.chain = chain
        self.rejected = 0
        self.last_status = RecordStatus.NOT_RECORDING

    def __call__(self, now_s: float, states: dict[str, JointState], commands: dict[str, JointCommand]) -> None:
        if self.chain is not None:
            self.chain(now_s, states, commands)
        if not self.recorder.recording:
            self.last_status = RecordStatus.NOT_RECORDING if self.recorder.state is not RecorderState.LIMIT_REACHED \
                else RecordStatus.LIMIT_REACHED  # fmt: skip
            return
        try:
            tcp = {arm: tcp_xyz_wxyz(self.channels[arm].ik.forward(states[arm].position_rad))
                   for arm in self.recorder.layout.arms}  # fmt: skip
            self.last_status = self.recorder.record(now_s, states, commands, tcp)
        except (RecorderInputError, KeyError) as err:
            self.rejected += 1
            if self.rejected == 1 or self.rejected % 100 == 0:
                _log.error("recording tick rejected (%d so far): %s", self.rejected, err)
