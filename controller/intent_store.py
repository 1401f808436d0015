"""Recorded intents in SQLite: the raw trajectory, its keyframes and what it was recorded for.

One row per intent (DESIGN §8: "intents and tasks live in SQLite"). Arrays are stored as raw
little-endian blobs (float64, keyframes int64) next to their shape columns: compact, readable
from any language, and nothing is unpickled on the way back. The database runs in WAL mode so a
reader (the task queue, a dashboard) never blocks the recorder's insert, and each insert is one
transaction: a crash leaves either the whole row or none of it.

Invariant kept by :meth:`IntentStore.add`: a row's ``episode_path`` names a file that existed
when the row was added. The recorder writes the HDF5 episode first (atomically) and adds the row
second, so no row ever points at a missing or half-written file.
"""

from __future__ import annotations

import enum
import json
import sqlite3
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.errors import AdaptorError

from .sqlite_wal import enable_wal

__all__ = ["IntentNotFound", "IntentStore", "IntentStoreError", "IntentSummary", "RecordedIntent", "StopReason"]

_SCHEMA_VERSION = 1
_SCHEMA = (
    """
CREATE TABLE IF NOT EXISTS intents (
    id               INTEGER PRIMARY KEY AUTOINCREMENT,
    robot            TEXT    NOT NULL,
    instruction      TEXT    NOT NULL,
    created_s        REAL    NOT NULL,  -- wall clock, Unix time [s]
    dt_s             REAL    NOT NULL,  -- control period [s]
    eta              REAL    NOT NULL,  -- keyframe tolerance [scaled units]
    arms             TEXT    NOT NULL,  -- JSON list, column order
    joint_counts     TEXT    NOT NULL,  -- JSON list, joints per arm
    dimension_types  TEXT    NOT NULL,  -- JSON list, one per joint_traj column
    n_samples        INTEGER NOT NULL,  -- T
    n_dims           INTEGER NOT NULL,  -- D
    n_keyframes      INTEGER NOT NULL,  -- K
    duration_s       REAL    NOT NULL,  -- times_s[-1] - times_s[0]
    times_s          BLOB    NOT NULL,  -- (T,) float64 <f8
    joint_traj       BLOB    NOT NULL,  -- (T, D) float64 <f8
    ee_traj_xyz_wxyz BLOB    NOT NULL,  -- (T, 7 * arms) float64 <f8
    keyframe_indices BLOB    NOT NULL,  -- (K,) int64 <i8
    episode_path     TEXT,              -- the HDF5 episode, or NULL
    stop_reason      TEXT    NOT NULL,
    success          INTEGER,           -- 1, 0, or NULL (unknown)
    notes            TEXT    NOT NULL DEFAULT ''
)""",
    "CREATE INDEX IF NOT EXISTS intents_robot ON intents (robot, id)",
)
_EE_WIDTH = 7  # per arm: position xyz [m] + unit quaternion wxyz


class StopReason(enum.Enum):
    """Why a recording ended (stored as its text value)."""

    OPERATOR = "operator"
    """``stop`` was called while recording."""
    MAX_DURATION = "max_duration"
    """The recording reached ``RecorderConfig.max_duration_s`` and stopped by itself."""
    MAX_IMAGE_BYTES = "max_image_bytes"
    """The camera frames reached ``RecorderConfig.max_image_bytes`` and recording stopped by itself."""


class IntentStoreError(AdaptorError, ValueError):
    """An intent cannot be stored, or a stored row cannot be decoded."""


class IntentNotFound(AdaptorError, LookupError):
    """No intent has the requested id.

    Attributes:
        intent_id: the id asked for.
        path: the database file.
        known: ``(count, lowest id, highest id)`` of the stored intents (ids are ``None`` when empty).
    """

    def __init__(self, intent_id: int, path: str, known: tuple[int, int | None, int | None]) -> None:
        self.intent_id = intent_id
        self.path = path
        self.known = known
        count, lo, hi = known
        have = f"it holds {count} intents, ids {lo}..{hi}" if count else "it holds no intents"
        super().__init__(f"no intent with id {intent_id} in {path}; {have}. List them with IntentStore.list()")


def _frozen(value: object, dtype: type, ndim: int, name: str) -> np.ndarray:
    arr = np.array(value, dtype=dtype, copy=True)
    if arr.ndim != ndim:
        raise IntentStoreError(f"RecordedIntent.{name} must have {ndim} dimensions, got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class RecordedIntent:
    """One demonstration as an intent: what the operator did, reduced to keyframes within η.

    Attributes:
        robot: robot name (``"piper"``).
        instruction: the language instruction it was recorded for ("" when none was given).
        arms: arm names, in column order (``("left", "right")``).
        joint_counts: joints per arm, same order (6 for PIPER/ViperX, 7 for RM75).
        dimension_types: (D,) keyframe type of each ``joint_traj`` column (``rotation`` / ``gripper``).
        created_s: when the recording started, wall clock (Unix time) [s].
        dt_s: control period the samples were taken at [s].
        eta: keyframe tolerance the keyframes were extracted with [scaled units, see
            ``policies.keyframes``].
        times_s: (T,) sample times on the control loop's clock [s], strictly increasing.
        joint_traj: (T, D) per arm, its joints [rad] then its gripper (normalised: 0 closed ..
            1 open); D = sum(joint_counts) + len(arms).
        ee_traj_xyz_wxyz: (T, 7 * len(arms)) per arm, TCP position [m] (world) then the unit
            quaternion ``wxyz``.
        keyframe_indices: (K,) int64 sorted sample indices, first and last included.
        episode_path: the ALOHA-layout HDF5 file of the same recording, or ``None``.
        stop_reason: why the recording ended.
        success: whether the demonstration succeeded; ``None`` while unknown.
        notes: free text.
        id: the row id once stored (``None`` before :meth:`IntentStore.add`).
    """

    robot: str
    instruction: str
    arms: tuple[str, ...]
    joint_counts: tuple[int, ...]
    dimension_types: tuple[str, ...]
    created_s: float
    dt_s: float
    eta: float
    times_s: np.ndarray
    joint_traj: np.ndarray
    ee_traj_xyz_wxyz: np.ndarray
    keyframe_indices: np.ndarray
    episode_path: str | None = None
    stop_reason: StopReason = StopReason.OPERATOR
    success: bool | None = None
    notes: str = ""
    id: int | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "arms", tuple(str(a) for a in self.arms))
        object.__setattr__(self, "joint_counts", tuple(int(n) for n in self.joint_counts))
        object.__setattr__(self, "dimension_types", tuple(str(d) for d in self.dimension_types))
        for name in ("times_s", "joint_traj", "ee_traj_xyz_wxyz"):
            ndim = 1 if name == "times_s" else 2
            object.__setattr__(self, name, _frozen(getattr(self, name), np.float64, ndim, name))
        object.__setattr__(self, "keyframe_indices", _frozen(self.keyframe_indices, np.int64, 1, "keyframe_indices"))
        if self.episode_path is not None:
            object.__setattr__(self, "episode_path", str(self.episode_path))
        self._check()

    def _check(self) -> None:
        n = self.times_s.shape[0]
        if len(self.arms) != len(self.joint_counts) or not self.arms:
            raise IntentStoreError(f"RecordedIntent: {len(self.arms)} arms {list(self.arms)} but "
                                   f"{len(self.joint_counts)} joint counts {list(self.joint_counts)}; give one per arm")
        dims = sum(self.joint_counts) + len(self.arms)
        if n < 1:
            raise IntentStoreError("RecordedIntent: expected at least one sample, got none")
        if self.joint_traj.shape != (n, dims):
            raise IntentStoreError(f"RecordedIntent.joint_traj must be (T, D) = ({n}, {dims}) for joint counts "
                                   f"{list(self.joint_counts)} plus a gripper per arm, got {self.joint_traj.shape}")
        if self.ee_traj_xyz_wxyz.shape != (n, _EE_WIDTH * len(self.arms)):
            raise IntentStoreError(f"RecordedIntent.ee_traj_xyz_wxyz must be ({n}, {_EE_WIDTH * len(self.arms)}), "
                                   f"got {self.ee_traj_xyz_wxyz.shape}")
        if len(self.dimension_types) != dims:
            raise IntentStoreError(f"RecordedIntent.dimension_types has {len(self.dimension_types)} entries, "
                                   f"expected one per joint_traj column ({dims})")
        kf = self.keyframe_indices
        if kf.size < 1 or kf[0] != 0 or kf[-1] != n - 1 or np.any(np.diff(kf) <= 0):
            raise IntentStoreError(f"RecordedIntent.keyframe_indices must increase strictly from 0 to T - 1 = "
                                   f"{n - 1}, got {kf.tolist() if kf.size <= 20 else kf}")
        if n > 1 and np.any(np.diff(self.times_s) <= 0):
            raise IntentStoreError("RecordedIntent.times_s must be strictly increasing")
        try:
            object.__setattr__(self, "stop_reason", StopReason(self.stop_reason))
        except ValueError as err:
            valid = [r.value for r in StopReason]
            raise IntentStoreError(f"RecordedIntent.stop_reason {self.stop_reason!r} is not one of {valid}") from err
        if not self.dt_s > 0:
            raise IntentStoreError(f"RecordedIntent.dt_s must be > 0 [s], got {self.dt_s}")

    @property
    def n_samples(self) -> int:
        return int(self.times_s.shape[0])

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1] - self.times_s[0])

    def keyframes(self) -> np.ndarray:
        """(K, D) the keyframe samples of ``joint_traj``."""
        return self.joint_traj[self.keyframe_indices]


@dataclass(frozen=True)
class IntentSummary:
    """One row of :meth:`IntentStore.list`, without the arrays."""

    id: int
    robot: str
    instruction: str
    created_s: float
    duration_s: float
    n_samples: int
    n_keyframes: int
    episode_path: str | None
    stop_reason: StopReason
    success: bool | None


def _blob(arr: np.ndarray, dtype: str) -> bytes:
    return np.ascontiguousarray(arr, dtype=dtype).tobytes()


def _unblob(data: bytes, dtype: str, shape: tuple[int, ...], column: str, row_id: int) -> np.ndarray:
    expected = int(np.prod(shape)) * np.dtype(dtype).itemsize
    if len(data) != expected:
        raise IntentStoreError(f"intent {row_id}: column {column} holds {len(data)} bytes, expected {expected} "
                               f"for shape {shape} {dtype}; the row is corrupt")  # fmt: skip
    return np.frombuffer(data, dtype=dtype).reshape(shape).astype(dtype[1:], copy=True)


class IntentStore:
    """The SQLite database of recorded intents (one file, WAL journal).

    Safe to share between threads (one connection behind a lock; every call is short). Use as a
    context manager or call :meth:`close` (idempotent).

    Args:
        path: the database file; created with its folder if missing.
        timeout_s: how long a write waits for another process's write lock [s].

    Raises:
        IntentStoreError: the file is not an intent database of a version this code reads.
    """

    def __init__(self, path: str | Path, timeout_s: float = 5.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db: sqlite3.Connection | None = sqlite3.connect(
            self.path, timeout=timeout_s, isolation_level=None, check_same_thread=False
        )
        try:
            enable_wal(self._db, timeout_s)  # another service may be opening the same file
            self._db.execute("PRAGMA synchronous=FULL")  # a committed intent survives power loss
            self._db.execute("BEGIN IMMEDIATE")  # one process at a time creates the schema
            try:
                version = self._db.execute("PRAGMA user_version").fetchone()[0]
                if version not in (0, _SCHEMA_VERSION):
                    raise IntentStoreError(f"{self.path}: intent schema version {version}, this code reads "
                                           f"version {_SCHEMA_VERSION}")  # fmt: skip
                for statement in _SCHEMA:
                    self._db.execute(statement)
                self._db.execute(f"PRAGMA user_version={_SCHEMA_VERSION}")
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        except BaseException:
            self._db.close()
            self._db = None
            raise

    # -- lifecycle -------------------------------------------------------------------------
    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None

    def __enter__(self) -> IntentStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _conn(self) -> sqlite3.Connection:
        if self._db is None:
            raise IntentStoreError(f"the intent store {self.path} is closed; open a new IntentStore")
        return self._db

    # -- writing ---------------------------------------------------------------------------
    def add(self, intent: RecordedIntent) -> int:
        """Store ``intent`` (one transaction) and return its id.

        Raises:
            IntentStoreError: ``intent.episode_path`` is set but no file exists there (rows
                never point at missing files), or the store is closed.
        """
        if intent.episode_path is not None and not Path(intent.episode_path).is_file():
            raise IntentStoreError(f"intent episode_path {intent.episode_path} does not exist; write the episode "
                                   "file before adding its intent (or pass episode_path=None)")  # fmt: skip
        row = (
            intent.robot, intent.instruction, intent.created_s, intent.dt_s, intent.eta,
            json.dumps(list(intent.arms)), json.dumps(list(intent.joint_counts)),
            json.dumps(list(intent.dimension_types)), intent.n_samples, intent.joint_traj.shape[1],
            int(intent.keyframe_indices.size), intent.duration_s,
            _blob(intent.times_s, "<f8"), _blob(intent.joint_traj, "<f8"), _blob(intent.ee_traj_xyz_wxyz, "<f8"),
            _blob(intent.keyframe_indices, "<i8"), intent.episode_path, intent.stop_reason.value,
            None if intent.success is None else int(intent.success), intent.notes,
        )  # fmt: skip
        with self._lock:
            db = self._conn()
            with _transaction(db):
                cur = db.execute(
                    "INSERT INTO intents (robot, instruction, created_s, dt_s, eta, arms, joint_counts, "
                    "dimension_types, n_samples, n_dims, n_keyframes, duration_s, times_s, joint_traj, "
                    "ee_traj_xyz_wxyz, keyframe_indices, episode_path, stop_reason, success, notes) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    row,
                )
                return int(cur.lastrowid)

    def set_outcome(self, intent_id: int, success: bool | None, notes: str | None = None) -> None:
        """Label intent ``intent_id`` after the fact (``None``: unknown); ``notes=None`` keeps the notes.

        Raises:
            IntentNotFound: no such id.
        """
        value = None if success is None else int(success)
        with self._lock:
            db = self._conn()
            with _transaction(db):
                if notes is None:
                    cur = db.execute("UPDATE intents SET success = ? WHERE id = ?", (value, intent_id))
                else:
                    cur = db.execute("UPDATE intents SET success = ?, notes = ? WHERE id = ?",
                                     (value, notes, intent_id))  # fmt: skip
                if cur.rowcount == 0:
                    raise self._not_found(db, intent_id)

    # -- reading ---------------------------------------------------------------------------
    def get(self, intent_id: int) -> RecordedIntent:
        """The stored intent ``intent_id``, arrays included.

        Raises:
            IntentNotFound: no such id (the message gives the ids the store holds).
            IntentStoreError: the row is corrupt (a blob does not match its shape).
        """
        with self._lock:
            db = self._conn()
            r = db.execute(
                "SELECT id, robot, instruction, created_s, dt_s, eta, arms, joint_counts, dimension_types, "
                "n_samples, n_dims, n_keyframes, times_s, joint_traj, ee_traj_xyz_wxyz, keyframe_indices, "
                "episode_path, stop_reason, success, notes FROM intents WHERE id = ?",
                (int(intent_id),),
            ).fetchone()
            if r is None:
                raise self._not_found(db, int(intent_id))
        (rid, robot, instruction, created_s, dt_s, eta, arms, counts, types, n, d, k,
         times, traj, ee, kf, episode, reason, success, notes) = r  # fmt: skip
        arms_t = tuple(json.loads(arms))
        return RecordedIntent(
            robot=robot, instruction=instruction, arms=arms_t, joint_counts=tuple(json.loads(counts)),
            dimension_types=tuple(json.loads(types)), created_s=created_s, dt_s=dt_s, eta=eta,
            times_s=_unblob(times, "<f8", (n,), "times_s", rid),
            joint_traj=_unblob(traj, "<f8", (n, d), "joint_traj", rid),
            ee_traj_xyz_wxyz=_unblob(ee, "<f8", (n, _EE_WIDTH * len(arms_t)), "ee_traj_xyz_wxyz", rid),
            keyframe_indices=_unblob(kf, "<i8", (k,), "keyframe_indices", rid),
            episode_path=episode, stop_reason=reason, success=None if success is None else bool(success),
            notes=notes, id=rid,
        )  # fmt: skip

    def list(self, robot: str | None = None) -> list[IntentSummary]:
        """Summaries of the stored intents (all robots, or ``robot``'s), oldest first."""
        query = ("SELECT id, robot, instruction, created_s, duration_s, n_samples, n_keyframes, episode_path, "
                 "stop_reason, success FROM intents")  # fmt: skip
        args: tuple[object, ...] = ()
        if robot is not None:
            query += " WHERE robot = ?"
            args = (robot,)
        with self._lock:
            rows = self._conn().execute(query + " ORDER BY id", args).fetchall()
        return [IntentSummary(*r[:8], StopReason(r[8]), None if r[9] is None else bool(r[9])) for r in rows]

    def __len__(self) -> int:
        with self._lock:
            return int(self._conn().execute("SELECT COUNT(*) FROM intents").fetchone()[0])

    def _not_found(self, db: sqlite3.Connection, intent_id: int) -> IntentNotFound:
        count, lo, hi = db.execute("SELECT COUNT(*), MIN(id), MAX(id) FROM intents").fetchone()
        return IntentNotFound(intent_id, str(self.path), (int(count), lo, hi))


class _transaction:
    """``BEGIN IMMEDIATE`` ... ``COMMIT``, or ``ROLLBACK`` on any exception (autocommit connection)."""

    def __init__(self, db: sqlite3.Connection) -> None:
        self._db = db

    def __enter__(self) -> sqlite3.Connection:
        self._db.execute("BEGIN IMMEDIATE")
        return self._db

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is None:
            try:
                self._db.execute("COMMIT")
                return
            except BaseException:
                if self._db.in_transaction:  # e.g. SQLITE_BUSY or disk full at commit: undo, then report
                    self._db.execute("ROLLBACK")
                raise
        if self._db.in_transaction:
            self._db.execute("ROLLBACK")

