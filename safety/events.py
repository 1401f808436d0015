"""What the monitor detected and decided: events (a ring buffer), faults (latched), stop categories.

Every intervention is a :class:`SafetyEvent` with the numbers behind it; the ones that stop the
robot also raise a :class:`Fault`, which stays in the status until its cause is gone *and* an
operator resets it (:meth:`FaultBook.reset`). When a fault latches, the event ring buffer is
written to a JSON-lines file, so the seconds before a stop can be read afterwards.
"""

from __future__ import annotations

import enum
import json
import logging
import math
import os
import threading
import time
from collections import Counter, deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

__all__ = ["StopCategory", "SafetyEventKind", "SafetyEvent", "Fault", "FaultBook", "ResetRefused"]

_log = logging.getLogger(__name__)


class StopCategory(enum.IntEnum):
    """The reaction, mildest first (IEC 60204-1 categories as UR uses them)."""

    NONE = 0
    """Reported only; the command may have been limited but motion goes on."""
    HOLD = 1
    """This arm holds where it is until its source resumes (stale policy chunk, stale operator)."""
    PROTECTIVE_STOP = 2
    """Category 2: every arm decelerates within its limits to rest and holds, power kept."""
    ESTOP = 3
    """Category 1: every arm decelerates within its limits to rest, then is disabled."""


class SafetyEventKind(enum.Enum):
    NON_FINITE_COMMAND = "non_finite_command"
    POSITION_LIMIT = "position_limit"
    VELOCITY_LIMIT = "velocity_limit"
    ACCELERATION_LIMIT = "acceleration_limit"
    JERK_LIMIT = "jerk_limit"
    STEP_LIMIT = "step_limit"
    WORKSPACE = "workspace"
    PROXIMITY = "proximity"
    SINGULARITY = "singularity"
    STALE_INPUT = "stale_input"
    STALE_POLICY = "stale_policy"
    STALE_FEEDBACK = "stale_feedback"
    FEEDBACK_LOSS = "feedback_loss"
    FEEDBACK_OUT_OF_RANGE = "feedback_out_of_range"
    LOOP_OVERRUN = "loop_overrun"
    DEVICE_FAULT = "device_fault"
    DRIVER_ERROR = "driver_error"
    ESTOP_REQUEST = "estop_request"
    ENGAGE_RAMP = "engage_ramp"
    ENGAGE_REFUSED = "engage_refused"
    STOPPED = "stopped"
    RESET = "reset"


@dataclass(frozen=True)
class SafetyEvent:
    """One intervention or detection, with the numbers that triggered it.

    Attributes:
        stamp_s: loop time of the event [s].
        arm: arm name ("" for the whole robot).
        kind: what was detected.
        joint: joint index, or -1 when not about one joint.
        value: the offending value (SI units of the quantity).
        limit: the limit it was compared with.
        detail: one line for people.
        category: the reaction.
    """

    stamp_s: float
    arm: str
    kind: SafetyEventKind
    joint: int
    value: float
    limit: float
    detail: str
    category: StopCategory = StopCategory.NONE

    def to_json(self) -> dict[str, object]:
        out = asdict(self)
        out["kind"] = self.kind.value
        out["category"] = self.category.name
        out["value"] = self.value if math.isfinite(self.value) else str(self.value)
        out["limit"] = self.limit if math.isfinite(self.limit) else str(self.limit)
        return out


@dataclass
class Fault:
    """A latched cause of a stop.

    Attributes:
        code: stable identifier of the cause (``stale_feedback:left``, ``piper.motor3.over_temperature``).
        event: the event that raised it (cause, measured value, limit, time).
        active: the cause is still present (re-evaluated every tick); a reset is refused while
            any fault is active.
        count: how many ticks the cause was seen.
    """

    code: str
    event: SafetyEvent
    active: bool = True
    count: int = 1
    last_seen_s: float = field(default=0.0)

    @property
    def category(self) -> StopCategory:
        return self.event.category


class ResetRefused(RuntimeError):
    """A fault reset was asked for while a cause is still present; the message lists them."""


class FaultBook:
    """Latched faults, the event ring buffer and its dump.

    Args:
        history: events kept.
        dump_dir: where the ring buffer is written when a fault latches (``None``: not written).
    """

    def __init__(self, history: int = 1000, dump_dir: str | Path | None = None) -> None:
        self.events: deque[SafetyEvent] = deque(maxlen=history)
        self.counts: Counter[SafetyEventKind] = Counter()
        self.faults: dict[str, Fault] = {}
        self.dump_dir = None if dump_dir is None else Path(dump_dir)
        self.dumps: list[Path] = []
        """Dump files, in the order the faults latched (each is written by a background thread)."""
        self._writers: list[threading.Thread] = []
        self._seen_this_tick: set[str] = set()

    # -- events ------------------------------------------------------------------------------
    def record(self, event: SafetyEvent) -> None:
        self.events.append(event)
        self.counts[event.kind] += 1

    # -- faults ------------------------------------------------------------------------------
    def begin_tick(self) -> None:
        """Start a tick: causes not raised again by its end become inactive."""
        self._seen_this_tick.clear()

    def raise_fault(self, code: str, event: SafetyEvent) -> bool:
        """Raise (or keep raised) the fault ``code``. Returns True when it latched just now."""
        self._seen_this_tick.add(code)
        fault = self.faults.get(code)
        if fault is not None:
            fault.active = True
            fault.count += 1
            fault.last_seen_s = event.stamp_s
            return False
        self.record(event)
        self.faults[code] = Fault(code, event, last_seen_s=event.stamp_s)
        _log.warning("safety: %s -> %s (%s)", code, event.category.name, event.detail)
        self._dump(event)
        return True

    def end_tick(self) -> None:
        for code, fault in self.faults.items():
            if code not in self._seen_this_tick:
                fault.active = False

    @property
    def category(self) -> StopCategory:
        """The strongest reaction any latched fault calls for."""
        return max((f.category for f in self.faults.values()), default=StopCategory.NONE)

    def reset(self, now_s: float) -> list[Fault]:
        """Clear every latched fault whose cause is gone.

        Raises:
            ResetRefused: a cause is still present (nothing is cleared); the message lists each
                with its measured value and limit.
        """
        active = [f for f in self.faults.values() if f.active]
        if active:
            reasons = "; ".join(f"{f.code}: {f.event.detail}" for f in active)
            raise ResetRefused(f"cannot reset while {len(active)} cause(s) persist: {reasons}")
        cleared = list(self.faults.values())
        self.faults.clear()
        self.record(SafetyEvent(now_s, "", SafetyEventKind.RESET, -1, float(len(cleared)), 0.0,
                                f"reset cleared {len(cleared)} fault(s)"))  # fmt: skip
        return cleared

    def _dump(self, event: SafetyEvent) -> None:
        """Hand a copy of the ring buffer to a writer thread: the file (and its fsync) must not
        delay the control tick that is stopping the robot."""
        if self.dump_dir is None:
            return
        stamp = time.strftime("%Y%m%d-%H%M%S")
        path = self.dump_dir / f"safety-{stamp}-{event.kind.value}-{len(self.dumps)}.jsonl"
        self.dumps.append(path)
        lines = [json.dumps(e.to_json()) for e in self.events]
        writer = threading.Thread(target=self._write, args=(path, lines), name="safety-dump", daemon=True)
        self._writers.append(writer)
        writer.start()

    def flush(self, timeout_s: float = 5.0) -> None:
        """Wait until every dump started so far is on disk (tests, shutdown)."""
        for writer in self._writers:
            writer.join(timeout_s)
        self._writers = [w for w in self._writers if w.is_alive()]

    @staticmethod
    def _write(path: Path, lines: list[str]) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            with open(tmp, "w") as f:
                f.write("\n".join(lines) + "\n")
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)  # never a half-written dump
        except OSError as err:  # a full disk must not stop the stop
            _log.error("safety: cannot write the event dump %s: %s", path, err)
