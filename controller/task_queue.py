"""The operator's durable task queue: one SQLite file (WAL mode) that many robot services share.

Why SQLite and leases: a robot service can crash, lose power or be cut off at any moment, and
the operator's queue must neither lose the task nor let two robots run it at once. Each transition
is one ``BEGIN IMMEDIATE`` transaction (the write lock is taken before anything is read), so
concurrent claimers in other threads or processes are serialised by SQLite itself. A claim grants
a *lease* of ``lease_s`` seconds; the owner renews it with :meth:`TaskQueue.heartbeat`. An owner
that stops heartbeating loses the task once the lease has expired (strictly: a lapsed lease is
never revived, even if nobody has claimed the task yet), and the next sweep re-queues it, or fails
it once ``max_attempts`` claims have been used.

Lifecycle: ``queued -> claimed -> running -> succeeded | failed | cancelled``; ``claimed`` and
``running`` go back to ``queued`` when a lease lapses. Times are wall clock (``time.time()``) of the
process that runs the transition, which for a fleet is the :class:`~controller.fleet.TaskQueueServer`
host: lease arithmetic never mixes two machines' clocks.

Tables: ``tasks`` (current state), ``attempts`` (one row per claim: owner, claimed/ended times,
outcome; a partial unique index allows at most one open attempt per task) and ``events`` (an
append-only log that ``adaptor queue watch`` and the fleet server's publications read).
"""

from __future__ import annotations

import builtins
import json
import math
import re
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Protocol

from drivers.errors import AdaptorError

from .sqlite_wal import enable_wal

__all__ = [
    "Attempt",
    "EventKind",
    "Heartbeat",
    "InvalidTaskRequest",
    "LeaseLost",
    "Task",
    "TaskEvent",
    "TaskNotFound",
    "TaskQueue",
    "TaskQueueAPI",
    "TaskQueueError",
    "TaskState",
    "TaskStateError",
    "validate_robot_name",
]

SCHEMA_VERSION = 1
ANY_ROBOT = "*"
ROBOT_NAME_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")  # one zenoh key chunk: adaptor/fleet/robots/<robot>


class TaskState(StrEnum):
    QUEUED = "queued"
    CLAIMED = "claimed"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


ACTIVE_STATES = (TaskState.CLAIMED, TaskState.RUNNING)
TERMINAL_STATES = (TaskState.SUCCEEDED, TaskState.FAILED, TaskState.CANCELLED)


class EventKind(StrEnum):
    ADDED = "added"
    CLAIMED = "claimed"
    STARTED = "started"
    CANCEL_REQUESTED = "cancel_requested"
    LEASE_EXPIRED = "lease_expired"
    FINISHED = "finished"  # succeeded, failed or cancelled: see the event's state


# --- errors -------------------------------------------------------------------------------------


class TaskQueueError(AdaptorError):
    """Base of the queue's errors. ``details()`` / ``from_details`` carry one across zenoh."""

    def details(self) -> dict[str, Any]:
        return {"message": str(self)}

    @classmethod
    def from_details(cls, details: dict[str, Any]) -> TaskQueueError:
        return cls(details["message"])


class InvalidTaskRequest(TaskQueueError, ValueError):
    """An argument has the wrong type or is out of range (the message says what was expected)."""


class TaskNotFound(TaskQueueError, LookupError):
    """No task has this id."""

    def __init__(self, task_id: int) -> None:
        self.task_id = task_id
        super().__init__(f"no task with id {task_id} (see `adaptor queue list`)")

    def details(self) -> dict[str, Any]:
        return {"task_id": self.task_id}

    @classmethod
    def from_details(cls, details: dict[str, Any]) -> TaskNotFound:
        return cls(details["task_id"])


class LeaseLost(TaskQueueError, RuntimeError):
    """The caller does not (or no longer) hold the task's lease: it must stop working on it."""

    def __init__(self, task_id: int, owner: str, state: str, holder: str | None) -> None:
        self.task_id, self.owner, self.state, self.holder = task_id, owner, state, holder
        held_by = f"held by {holder!r}" if holder else "held by nobody"
        super().__init__(
            f"task {task_id}: {owner!r} does not hold the lease (task is {state}, {held_by}); "
            f"stop working on it. A lease lapses lease_s after the last heartbeat: heartbeat "
            f"several times per lease_s"
        )

    def details(self) -> dict[str, Any]:
        return {"task_id": self.task_id, "owner": self.owner, "state": self.state, "holder": self.holder}

    @classmethod
    def from_details(cls, details: dict[str, Any]) -> LeaseLost:
        return cls(details["task_id"], details["owner"], details["state"], details["holder"])


class TaskStateError(TaskQueueError, RuntimeError):
    """The transition is not allowed from the task's current state."""

    def __init__(self, task_id: int, state: str, action: str, allowed: str) -> None:
        self.task_id, self.state, self.action, self.allowed = task_id, state, action, allowed
        super().__init__(f"task {task_id} is {state}: cannot {action} it (only {allowed} tasks)")

    def details(self) -> dict[str, Any]:
        return {"task_id": self.task_id, "state": self.state, "action": self.action, "allowed": self.allowed}

    @classmethod
    def from_details(cls, details: dict[str, Any]) -> TaskStateError:
        return cls(details["task_id"], details["state"], details["action"], details["allowed"])


# --- records ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    """One task as stored. Times are wall clock [s]; ``attempts`` counts claims made so far."""

    id: int
    robot: str  # the robot service that may run it, or "*" for any
    instruction: str
    intent: dict[str, Any] | int | None  # an intent (JSON object) or an intent id
    state: TaskState
    owner: str | None  # lease holder while claimed or running
    lease_expires_s: float | None
    attempts: int
    max_attempts: int
    cancel_requested: bool
    result: dict[str, Any] | None
    created_s: float
    claimed_s: float | None = None  # latest claim
    started_s: float | None = None  # latest start
    finished_s: float | None = None

    @property
    def done(self) -> bool:
        return self.state in TERMINAL_STATES

    def to_dict(self) -> dict[str, Any]:
        return asdict(self) | {"state": str(self.state)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Task:
        """Inverse of :meth:`to_dict`. Raises KeyError/ValueError/TypeError on a bad shape."""
        return cls(**(dict(data) | {"state": TaskState(data["state"])}))


@dataclass(frozen=True)
class Heartbeat:
    """What a heartbeat found. Truthy only while the owner should keep working.

    ``lease_held`` False: the lease lapsed or was never held; stop at once, do not finish.
    ``cancel_requested`` True: the operator cancelled; wind down and call ``finish(success=False)``
    (the task then ends ``cancelled``). The lease was still renewed.
    """

    task_id: int
    lease_held: bool
    cancel_requested: bool
    lease_expires_s: float | None

    @property
    def should_continue(self) -> bool:
        return self.lease_held and not self.cancel_requested

    def __bool__(self) -> bool:
        return self.should_continue

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class TaskEvent:
    """One entry of the append-only event log; ``seq`` increases by transaction order."""

    seq: int
    task_id: int
    time_s: float
    kind: EventKind
    state: TaskState  # the task's state after the event
    owner: str | None
    detail: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self) | {"kind": str(self.kind), "state": str(self.state)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TaskEvent:
        return cls(**(dict(data) | {"kind": EventKind(data["kind"]), "state": TaskState(data["state"])}))


@dataclass(frozen=True)
class Attempt:
    """One claim of a task. ``ended_s``/``outcome`` are None while the attempt is open."""

    task_id: int
    attempt: int
    owner: str
    claimed_s: float
    started_s: float | None
    lease_expires_s: float  # the lease's last expiry (renewed by heartbeats)
    ended_s: float | None
    outcome: str | None  # succeeded, failed, cancelled, lease_expired

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Attempt:
        return cls(**data)


class TaskQueueAPI(Protocol):
    """What both :class:`TaskQueue` and :class:`controller.fleet.RemoteTaskQueue` offer."""

    def add(self, robot: str, instruction: str, intent: dict[str, Any] | int | None = None,
            max_attempts: int = 3) -> Task: ...
    def get(self, id: int) -> Task: ...
    def list(self, states: Iterable[TaskState | str] | str | None = None, robot: str | None = None) -> list[Task]: ...
    def cancel(self, id: int) -> Task: ...
    def claim(self, owner: str, robot: str, lease_s: float) -> Task | None: ...
    def start(self, id: int, owner: str) -> Task: ...
    def heartbeat(self, id: int, owner: str, lease_s: float) -> Heartbeat: ...
    def finish(self, id: int, owner: str, success: bool, result: dict[str, Any] | None = None) -> Task: ...
    def expire_leases(self) -> list[Task]: ...
    def events_since(self, seq: int = 0, limit: int = 1000) -> list[TaskEvent]: ...
    def last_event_seq(self) -> int: ...
    def attempt_history(self, task_id: int | None = None) -> list[Attempt]: ...
    def close(self) -> None: ...


# --- validation ---------------------------------------------------------------------------------


def _integer(value: Any, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise InvalidTaskRequest(f"{name} must be an integer >= {minimum}, got {value!r}")
    return value


def _seconds(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise InvalidTaskRequest(f"{name} must be a finite number of seconds > 0, got {value!r}")
    return float(value)


def _text(value: Any, name: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise InvalidTaskRequest(f"{name} must be a non-empty string, got {value!r}")
    return value


def validate_robot_name(value: Any, allow_any: bool) -> str:
    """A robot name is one zenoh key chunk (``adaptor/fleet/robots/<robot>``); ``"*"`` if allowed.

    Raises:
        InvalidTaskRequest: anything else.
    """
    if allow_any and value == ANY_ROBOT:
        return value
    if not isinstance(value, str) or not ROBOT_NAME_RE.fullmatch(value):
        extra = ' or "*" for any robot' if allow_any else ' (the claiming robot itself, not "*")'
        raise InvalidTaskRequest(f"robot must be a name of 1-64 letters, digits, '_', '-', '.'{extra}; got {value!r}")
    return value


def _json(value: Any, name: str) -> str:
    try:
        return json.dumps(value, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as err:
        raise InvalidTaskRequest(f"{name} must be JSON-serialisable: {err}") from err


def _states(states: Iterable[TaskState | str] | str | None) -> builtins.list[TaskState] | None:
    if states is None:
        return None
    if isinstance(states, str):
        states = [states]
    try:
        return [TaskState(s) for s in states]
    except (ValueError, TypeError) as err:
        valid = ", ".join(s.value for s in TaskState)
        raise InvalidTaskRequest(f"unknown task state in {states!r}; valid states: {valid}") from err


# --- the queue ----------------------------------------------------------------------------------

_SCHEMA = [
    """CREATE TABLE IF NOT EXISTS tasks (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        robot TEXT NOT NULL,
        instruction TEXT NOT NULL,
        intent TEXT,
        state TEXT NOT NULL CHECK (state IN ('queued','claimed','running','succeeded','failed','cancelled')),
        owner TEXT,
        lease_expires_s REAL,
        attempts INTEGER NOT NULL DEFAULT 0,
        max_attempts INTEGER NOT NULL CHECK (max_attempts >= 1),
        cancel_requested INTEGER NOT NULL DEFAULT 0,
        result TEXT,
        created_s REAL NOT NULL,
        claimed_s REAL,
        started_s REAL,
        finished_s REAL,
        CHECK ((state IN ('claimed','running')) = (owner IS NOT NULL AND lease_expires_s IS NOT NULL))
    )""",
    "CREATE INDEX IF NOT EXISTS tasks_by_state ON tasks (state, robot, id)",
    """CREATE TABLE IF NOT EXISTS attempts (
        task_id INTEGER NOT NULL REFERENCES tasks (id),
        attempt INTEGER NOT NULL,
        owner TEXT NOT NULL,
        claimed_s REAL NOT NULL,
        started_s REAL,
        lease_expires_s REAL NOT NULL,
        ended_s REAL,
        outcome TEXT,
        PRIMARY KEY (task_id, attempt)
    )""",
    # The database itself refuses a second open attempt: never two holders at once.
    "CREATE UNIQUE INDEX IF NOT EXISTS one_open_attempt ON attempts (task_id) WHERE ended_s IS NULL",
    """CREATE TABLE IF NOT EXISTS events (
        seq INTEGER PRIMARY KEY AUTOINCREMENT,
        task_id INTEGER NOT NULL,
        time_s REAL NOT NULL,
        kind TEXT NOT NULL,
        state TEXT NOT NULL,
        owner TEXT,
        detail TEXT NOT NULL
    )""",
]


class TaskQueue:
    """The queue in one SQLite file; safe to share between threads and processes.

    Opening creates the file and its tables if needed (this constructor does I/O: the queue is a
    file handle). Use one instance per process; call :meth:`close` (or use ``with``) when done.

    Args:
        path: the SQLite file.
        busy_timeout_s: how long a transition waits for another writer's lock [s].
        clock: wall-clock source [s]; tests inject a fake one to step time.

    Raises:
        TaskQueueError: the file is not a queue of this schema version, or WAL mode is unavailable.
    """

    def __init__(self, path: str | Path, busy_timeout_s: float = 10.0,
                 clock: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self._clock = clock
        self._lock = threading.RLock()  # one connection, shared by zenoh callback threads
        self._conn: sqlite3.Connection | None = None
        try:
            conn = sqlite3.connect(str(self.path), timeout=busy_timeout_s, isolation_level=None,
                                   check_same_thread=False)
        except sqlite3.Error as err:
            raise TaskQueueError(f"cannot open task queue {self.path}: {err}") from err
        conn.row_factory = sqlite3.Row
        try:
            conn.execute(f"PRAGMA busy_timeout = {int(busy_timeout_s * 1000)}")
            mode = enable_wal(conn, busy_timeout_s)  # another service may be opening the same file
            if str(mode).lower() != "wal":
                raise TaskQueueError(f"{self.path}: SQLite refused WAL mode (got {mode!r}); "
                                     f"put the queue on a local file system")
            conn.execute("PRAGMA synchronous = FULL")  # a committed transition survives power loss
            conn.execute("BEGIN IMMEDIATE")
            try:
                version = conn.execute("PRAGMA user_version").fetchone()[0]
                if version not in (0, SCHEMA_VERSION):
                    raise TaskQueueError(f"{self.path}: task queue schema version {version}; "
                                         f"this code reads version {SCHEMA_VERSION}")
                for statement in _SCHEMA:
                    conn.execute(statement)
                conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                conn.execute("COMMIT")
            except BaseException:
                conn.execute("ROLLBACK")
                raise
        except sqlite3.DatabaseError as err:
            conn.close()
            raise TaskQueueError(f"{self.path} is not a usable task queue: {err}") from err
        except BaseException:
            conn.close()
            raise
        self._conn = conn

    # -- plumbing --

    def _db(self) -> sqlite3.Connection:
        if self._conn is None:
            raise TaskQueueError(f"task queue {self.path} is closed; open a new TaskQueue")
        return self._conn

    @contextmanager
    def _write(self) -> Iterator[tuple[sqlite3.Connection, float]]:
        """One transition: the write lock first, then the clock, so time follows commit order.

        A refusal (:class:`TaskQueueError`) still commits: every transition raises its refusal
        before writing anything but the lease sweep, and that sweep is true whatever follows.
        Any other exception rolls back.
        """
        with self._lock:
            db = self._db()
            try:
                db.execute("BEGIN IMMEDIATE")
            except sqlite3.Error as err:
                raise TaskQueueError(f"task queue {self.path}: no write lock ({err}); another process "
                                     f"held it longer than busy_timeout_s") from err
            try:
                try:
                    yield db, self._clock()
                except TaskQueueError:
                    db.execute("COMMIT")
                    raise
                db.execute("COMMIT")
            except TaskQueueError:
                raise
            except BaseException as err:
                if db.in_transaction:
                    db.execute("ROLLBACK")
                if isinstance(err, sqlite3.Error):
                    raise TaskQueueError(f"task queue {self.path}: {err}") from err
                raise

    @contextmanager
    def _read(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            try:
                yield self._db()
            except sqlite3.Error as err:
                raise TaskQueueError(f"task queue {self.path}: {err}") from err

    def _row(self, db: sqlite3.Connection, task_id: Any) -> sqlite3.Row:
        task_id = _integer(task_id, "id", 1)
        row = db.execute("SELECT * FROM tasks WHERE id = ?", (task_id,)).fetchone()
        if row is None:
            raise TaskNotFound(task_id)
        return row

    @staticmethod
    def _task(row: sqlite3.Row) -> Task:
        return Task(
            id=row["id"], robot=row["robot"], instruction=row["instruction"],
            intent=None if row["intent"] is None else json.loads(row["intent"]),
            state=TaskState(row["state"]), owner=row["owner"], lease_expires_s=row["lease_expires_s"],
            attempts=row["attempts"], max_attempts=row["max_attempts"],
            cancel_requested=bool(row["cancel_requested"]),
            result=None if row["result"] is None else json.loads(row["result"]),
            created_s=row["created_s"], claimed_s=row["claimed_s"], started_s=row["started_s"],
            finished_s=row["finished_s"],
        )  # fmt: skip

    @staticmethod
    def _event(db: sqlite3.Connection, now: float, task_id: int, kind: EventKind, state: TaskState,
               owner: str | None, detail: dict[str, Any] | None = None) -> None:
        db.execute("INSERT INTO events (task_id, time_s, kind, state, owner, detail) VALUES (?, ?, ?, ?, ?, ?)",
                   (task_id, now, str(kind), str(state), owner, json.dumps(detail or {}, sort_keys=True)))

    @staticmethod
    def _end(db: sqlite3.Connection, row: sqlite3.Row, state: TaskState, result: dict[str, Any] | None,
             now: float, outcome: str) -> None:
        """Close the open attempt and release the lease, moving the task to ``state``."""
        db.execute("UPDATE attempts SET ended_s = ?, outcome = ? WHERE task_id = ? AND ended_s IS NULL",
                   (now, outcome, row["id"]))
        db.execute("UPDATE tasks SET state = ?, owner = NULL, lease_expires_s = NULL, result = ?, finished_s = ? "
                   "WHERE id = ?", (str(state), None if result is None else json.dumps(result, sort_keys=True),
                                    None if state is TaskState.QUEUED else now, row["id"]))

    def _expire(self, db: sqlite3.Connection, now: float) -> builtins.list[int]:
        rows = db.execute("SELECT * FROM tasks WHERE state IN ('claimed', 'running') AND lease_expires_s < ?",
                          (now,)).fetchall()
        for row in rows:
            owner, attempt, most = row["owner"], row["attempts"], row["max_attempts"]
            if row["cancel_requested"]:
                state, result = TaskState.CANCELLED, {"cancelled": True, "reason": (
                    f"cancel requested; owner {owner!r} let its lease lapse before acknowledging")}
            elif attempt >= most:
                state, result = TaskState.FAILED, {"error": (
                    f"lease expired on attempt {attempt} of max_attempts {most}: owner {owner!r} stopped "
                    f"heartbeating (crashed or cut off); no attempts left")}
            else:
                state, result = TaskState.QUEUED, None
            self._end(db, row, state, result, now, "lease_expired")
            self._event(db, now, row["id"], EventKind.LEASE_EXPIRED, state, owner,
                        {"attempt": attempt, "lease_expires_s": row["lease_expires_s"]})
        return [row["id"] for row in rows]

    @staticmethod
    def _holds(row: sqlite3.Row, owner: str) -> bool:
        return row["state"] in ACTIVE_STATES and row["owner"] == owner

    # -- operator side --

    def add(self, robot: str, instruction: str, intent: dict[str, Any] | int | None = None,
            max_attempts: int = 3) -> Task:
        """Queue a task for ``robot`` (or ``"*"``: any robot); it may be claimed ``max_attempts`` times."""
        robot = validate_robot_name(robot, allow_any=True)
        instruction = _text(instruction, "instruction")
        if intent is not None and not isinstance(intent, dict) and (
                isinstance(intent, bool) or not isinstance(intent, int) or intent < 0):
            raise InvalidTaskRequest(f"intent must be a JSON object, an intent id (int >= 0) or None, got {intent!r}")
        intent_json = None if intent is None else _json(intent, "intent")
        max_attempts = _integer(max_attempts, "max_attempts", 1)
        with self._write() as (db, now):
            task_id = db.execute(
                "INSERT INTO tasks (robot, instruction, intent, state, max_attempts, created_s) "
                "VALUES (?, ?, ?, ?, ?, ?)",
                (robot, instruction, intent_json, str(TaskState.QUEUED), max_attempts, now)).lastrowid
            self._event(db, now, task_id, EventKind.ADDED, TaskState.QUEUED, None, {"robot": robot})
            return self._task(self._row(db, task_id))

    def get(self, id: int) -> Task:
        """Raises TaskNotFound."""
        with self._read() as db:
            return self._task(self._row(db, id))

    def list(self, states: Iterable[TaskState | str] | str | None = None,
             robot: str | None = None) -> builtins.list[Task]:
        """Tasks in id order, optionally only these states and/or this exact ``robot`` field."""
        wanted = _states(states)
        sql, params = "SELECT * FROM tasks WHERE 1", []
        if wanted is not None:
            sql += f" AND state IN ({', '.join('?' * len(wanted))})"
            params += [str(s) for s in wanted]
        if robot is not None:
            sql += " AND robot = ?"
            params.append(validate_robot_name(robot, allow_any=True))
        with self._read() as db:
            return [self._task(r) for r in db.execute(sql + " ORDER BY id", params).fetchall()]

    def cancel(self, id: int) -> Task:
        """Cancel a queued task at once; ask the holder of a claimed/running one to stop.

        The holder sees ``cancel_requested`` on its next heartbeat. Cancelling a cancelled task is a
        no-op. Raises TaskNotFound, or TaskStateError for a task that already succeeded or failed.
        """
        with self._write() as (db, now):
            self._expire(db, now)
            row = self._row(db, id)
            state = TaskState(row["state"])
            if state is TaskState.QUEUED:
                result = json.dumps({"cancelled": True, "reason": "before it was claimed"})
                db.execute("UPDATE tasks SET state = ?, result = ?, finished_s = ? WHERE id = ?",
                           (str(TaskState.CANCELLED), result, now, row["id"]))
                self._event(db, now, row["id"], EventKind.FINISHED, TaskState.CANCELLED, None)
            elif state in ACTIVE_STATES and not row["cancel_requested"]:
                db.execute("UPDATE tasks SET cancel_requested = 1 WHERE id = ?", (row["id"],))
                self._event(db, now, row["id"], EventKind.CANCEL_REQUESTED, state, row["owner"])
            elif state in (TaskState.SUCCEEDED, TaskState.FAILED):
                raise TaskStateError(row["id"], state, "cancel", "queued, claimed or running")
            return self._task(self._row(db, row["id"]))

    # -- robot side --

    def claim(self, owner: str, robot: str, lease_s: float) -> Task | None:
        """Lease the oldest queued task for ``robot`` or ``"*"`` to ``owner`` for ``lease_s`` [s].

        Lapsed leases are swept first (re-queued, or failed once attempts reach max_attempts), so a
        re-queued task keeps its place at the front. Returns None when nothing is queued.
        """
        owner, lease_s = _text(owner, "owner"), _seconds(lease_s, "lease_s")
        robot = validate_robot_name(robot, allow_any=False)
        with self._write() as (db, now):
            self._expire(db, now)
            row = db.execute("SELECT * FROM tasks WHERE state = 'queued' AND robot IN (?, ?) ORDER BY id LIMIT 1",
                             (robot, ANY_ROBOT)).fetchone()
            if row is None:
                return None
            attempt, lease_expires_s = row["attempts"] + 1, now + lease_s
            db.execute("UPDATE tasks SET state = ?, owner = ?, lease_expires_s = ?, attempts = ?, claimed_s = ?, "
                       "started_s = NULL WHERE id = ?",
                       (str(TaskState.CLAIMED), owner, lease_expires_s, attempt, now, row["id"]))
            db.execute("INSERT INTO attempts (task_id, attempt, owner, claimed_s, lease_expires_s) "
                       "VALUES (?, ?, ?, ?, ?)",
                       (row["id"], attempt, owner, now, lease_expires_s))
            self._event(db, now, row["id"], EventKind.CLAIMED, TaskState.CLAIMED, owner,
                        {"attempt": attempt, "lease_expires_s": lease_expires_s})
            return self._task(self._row(db, row["id"]))

    def start(self, id: int, owner: str) -> Task:
        """Mark a claimed task running (idempotent for its holder). Raises LeaseLost, TaskNotFound."""
        owner = _text(owner, "owner")
        with self._write() as (db, now):
            self._expire(db, now)
            row = self._row(db, id)
            if not self._holds(row, owner):
                raise LeaseLost(row["id"], owner, row["state"], row["owner"])
            if row["state"] == TaskState.CLAIMED:
                db.execute("UPDATE tasks SET state = ?, started_s = ? WHERE id = ?",
                           (str(TaskState.RUNNING), now, row["id"]))
                db.execute("UPDATE attempts SET started_s = ? WHERE task_id = ? AND ended_s IS NULL",
                           (now, row["id"]))
                self._event(db, now, row["id"], EventKind.STARTED, TaskState.RUNNING, owner)
            return self._task(self._row(db, row["id"]))

    def heartbeat(self, id: int, owner: str, lease_s: float) -> Heartbeat:
        """Renew the lease to now + ``lease_s`` [s] if ``owner`` still holds it.

        Returns a :class:`Heartbeat`, falsy when the owner must stop (lease lost, or cancel
        requested). Raises TaskNotFound.
        """
        owner, lease_s = _text(owner, "owner"), _seconds(lease_s, "lease_s")
        with self._write() as (db, now):
            self._expire(db, now)
            row = self._row(db, id)
            if not self._holds(row, owner):
                return Heartbeat(row["id"], False, bool(row["cancel_requested"]), None)
            lease_expires_s = now + lease_s
            db.execute("UPDATE tasks SET lease_expires_s = ? WHERE id = ?", (lease_expires_s, row["id"]))
            db.execute("UPDATE attempts SET lease_expires_s = ? WHERE task_id = ? AND ended_s IS NULL",
                       (lease_expires_s, row["id"]))
            return Heartbeat(row["id"], True, bool(row["cancel_requested"]), lease_expires_s)

    def finish(self, id: int, owner: str, success: bool, result: dict[str, Any] | None = None) -> Task:
        """End the holder's attempt: succeeded, or failed (cancelled if a cancel was requested).

        A failure reported by the owner is final; only a lapsed lease re-queues a task.

        Raises:
            LeaseLost: ``owner`` no longer holds the lease (its result is discarded).
            TaskNotFound, InvalidTaskRequest.
        """
        owner = _text(owner, "owner")
        if not isinstance(success, bool):
            raise InvalidTaskRequest(f"success must be true or false, got {success!r}")
        if result is not None and not isinstance(result, dict):
            raise InvalidTaskRequest(f"result must be a JSON object or None, got {type(result).__name__}")
        _json(result, "result")
        with self._write() as (db, now):
            self._expire(db, now)
            row = self._row(db, id)
            if not self._holds(row, owner):
                raise LeaseLost(row["id"], owner, row["state"], row["owner"])
            if success:
                state = TaskState.SUCCEEDED
            else:
                state = TaskState.CANCELLED if row["cancel_requested"] else TaskState.FAILED
            self._end(db, row, state, result if result is not None else {}, now, str(state))
            self._event(db, now, row["id"], EventKind.FINISHED, state, owner, {"attempt": row["attempts"]})
            return self._task(self._row(db, row["id"]))

    # -- maintenance and history --

    def expire_leases(self) -> builtins.list[Task]:
        """Sweep lapsed leases now (``claim`` does it too); returns the tasks it moved."""
        with self._write() as (db, now):
            return [self._task(self._row(db, i)) for i in self._expire(db, now)]

    def events_since(self, seq: int = 0, limit: int = 1000) -> builtins.list[TaskEvent]:
        """Events with ``seq`` greater than ``seq``, oldest first, at most ``limit``."""
        seq, limit = _integer(seq, "seq", 0), _integer(limit, "limit", 1)
        with self._read() as db:
            rows = db.execute("SELECT * FROM events WHERE seq > ? ORDER BY seq LIMIT ?", (seq, limit)).fetchall()
        return [TaskEvent(r["seq"], r["task_id"], r["time_s"], EventKind(r["kind"]), TaskState(r["state"]),
                          r["owner"], json.loads(r["detail"])) for r in rows]

    def last_event_seq(self) -> int:
        with self._read() as db:
            return int(db.execute("SELECT COALESCE(MAX(seq), 0) FROM events").fetchone()[0])

    def attempt_history(self, task_id: int | None = None) -> builtins.list[Attempt]:
        """Every claim (of one task, or of all), in claim order."""
        with self._read() as db:
            if task_id is None:
                rows = db.execute("SELECT * FROM attempts ORDER BY claimed_s, task_id, attempt").fetchall()
            else:
                rows = db.execute("SELECT * FROM attempts WHERE task_id = ? ORDER BY attempt",
                                  (_integer(task_id, "task_id", 1),)).fetchall()
        return [Attempt(**dict(r)) for r in rows]

    def close(self) -> None:
        """Idempotent."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def __enter__(self) -> TaskQueue:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
