"""Realman JSON protocol, host side: command lines, the TCP line splitter, the pass-through guard.

Pure functions and small value types, no I/O. Every command is one JSON object on one line,
terminated by ``\\r\\n``. The builders reproduce byte for byte what the vendor library
``robotic-arm`` 1.1.6 (``libapi_c.so``) puts on the socket: compact JSON, the library's key
order, and its integer conversion (see :func:`sdk_millis`). ``tests/test_realman_protocol.py``
compares them with lines captured from that library; ``tests/interop`` re-captures them live.

Units on the wire: joint angles in 0.001° (ints), push cycle in 5 ms steps, gripper position
1..1000 (dimensionless).

The pass-through rule (``movej_canfd``; Realman motion docs): with ``follow=true`` the period
must be ≤ 10 ms, and a frame whose joints move more than 10° from the previous frame or faster
than 180°/s is ignored by the controller. :func:`check_passthrough_step` is that rule as a pure
function; the driver applies it with a safety margin *before* sending (it refuses, never clamps,
see ``drivers/realman/driver.py``), and the virtual controller applies it on receipt.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = [
    "PASSTHROUGH_MAX_STEP_DEG",
    "PASSTHROUGH_MAX_SPEED_DEG_S",
    "HIGH_FOLLOW_MAX_PERIOD_S",
    "PASSTHROUGH_MIN_PERIOD_S",
    "PUSH_CYCLE_UNIT_MS",
    "GRIPPER_MIN",
    "GRIPPER_MAX",
    "PUSH_CUSTOM_KEYS",
    "sdk_millis",
    "movej_canfd",
    "movej_follow",
    "set_realtime_push",
    "get_realtime_push",
    "set_gripper_position",
    "gripper_position_from_opening",
    "gripper_opening_from_position",
    "simple_command",
    "set_arm_power",
    "set_arm_emergency_stop",
    "LineSplitter",
    "PeriodEstimator",
    "StepCheck",
    "check_passthrough_step",
]

PASSTHROUGH_MAX_STEP_DEG = 10.0
"""Largest joint change between consecutive ``movej_canfd`` frames the controller executes [°]."""
PASSTHROUGH_MAX_SPEED_DEG_S = 180.0
"""Fastest joint motion the pass-through executes [°/s] (J1-J2 rated speed; J3-J7 are 225)."""
HIGH_FOLLOW_MAX_PERIOD_S = 0.010
"""Longest frame period allowed with ``follow=true`` [s]."""
PASSTHROUGH_MIN_PERIOD_S = 0.002
"""Shortest pass-through period the controller runs (its wired port's 2 ms) [s]: frames closer
together than this are a burst, never a stream's period."""
PUSH_CYCLE_UNIT_MS = 5
"""``set_realtime_push`` ``cycle`` counts in steps of this many milliseconds."""
GRIPPER_MIN, GRIPPER_MAX = 1, 1000
"""Range of ``set_gripper_position`` ``position`` (dimensionless opening)."""

PUSH_CUSTOM_KEYS = (
    "joint_speed",
    "lift_state",
    "expand_state",
    "arm_current_status",
    "aloha_state",
    "hand",
    "rm_plus_base",
    "rm_plus_state",
)
"""Optional push items of ``set_realtime_push``'s ``custom`` object, in the vendor library's order."""

_INT32_MAX = 2**31 - 1
_MAX_JOINTS = 7  # the vendor library's joint arrays hold 7 values


def sdk_millis(values_deg: Sequence[float]) -> list[int]:
    """Degrees -> integer 0.001° exactly as the vendor library converts them.

    The library stores each angle as a C ``float`` and then truncates ``(double)f * 1000``
    toward zero (0.7° -> 699, 0.0015° -> 1, -1.0005° -> -1000; found by fitting 420 captured
    values, zero mismatches). The truncation costs up to 0.001° of accuracy; matching it keeps
    our frames identical to the reference client's.

    Raises:
        ValueError: a value is not finite or does not fit the wire's 32-bit integers.
    """
    out = []
    for f in array("f", values_deg).tolist():
        if not math.isfinite(f) or abs(f) * 1000.0 > _INT32_MAX:
            raise ValueError(f"angle {f!r}° is not finite or outside ±{_INT32_MAX / 1000:.0f}°")
        out.append(int(f * 1000.0))
    return out


def _bool(value: bool) -> bytes:
    return b"true" if value else b"false"


def _ints(values: Sequence[int]) -> bytes:
    return b",".join(b"%d" % v for v in values)


def _check_joints(joint_deg: Sequence[float]) -> None:
    if not 1 <= len(joint_deg) <= _MAX_JOINTS:
        raise ValueError(f"movej needs 1..{_MAX_JOINTS} joint angles, got {len(joint_deg)}")


def movej_canfd(
    joint_deg: Sequence[float],
    follow: bool,
    expand_deg: float = 0.0,
    trajectory_mode: int = 0,
    radio: int = 0,
) -> bytes:
    """One joint pass-through frame (``rm_movej_canfd``); the controller sends no reply.

    Args:
        joint_deg: (n,) joint targets [°], n = the arm's DoF (6 or 7).
        follow: True = high follow (period must be ≤ 10 ms), False = low follow.
        expand_deg: target of a general expansion axis [°] (0 if none).
        trajectory_mode: high follow only: 0 pass-through, 1 curve fitting, 2 filtering.
        radio: smoothing of modes 1 (0..100) and 2 (0..1000).

    Raises:
        ValueError: wrong joint count, non-finite angle, or mode/radio out of range.
    """
    _check_joints(joint_deg)
    if trajectory_mode not in (0, 1, 2):
        raise ValueError(f"trajectory_mode must be 0, 1 or 2, got {trajectory_mode!r}")
    if not 0 <= radio <= 1000:
        raise ValueError(f"radio must be in 0..1000, got {radio!r}")
    (expand,) = sdk_millis((expand_deg,))
    return b'{"command":"movej_canfd","joint":[%s],"follow":%s,"expand":%d,"trajectory_mode":%d,"radio":%d}\r\n' % (
        _ints(sdk_millis(joint_deg)),
        _bool(follow),
        expand,
        int(trajectory_mode),
        int(radio),
    )


def movej_follow(joint_deg: Sequence[float]) -> bytes:
    """``rm_movej_follow``: the controller plans towards a moving joint target [°]."""
    _check_joints(joint_deg)
    return b'{"command":"movej_follow","joint":[%s]}\r\n' % _ints(sdk_millis(joint_deg))


def set_realtime_push(
    cycle: int, port: int, ip: str, enable: bool = True, custom: dict[str, bool] | None = None
) -> bytes:
    """Configure the UDP state push (``rm_set_realtime_push``).

    Args:
        cycle: push period in 5 ms steps (1 = 5 ms), 1..1000.
        port: UDP port on the host that receives the push.
        ip: host address the controller pushes to (dotted IPv4).
        enable: push on or off.
        custom: optional items (:data:`PUSH_CUSTOM_KEYS`) to switch on (True) or off (False);
            omitted keys are left as they are on the controller. The force-sensor coordinate
            (``force_coordinate``) is not supported: the B (no force sensor) arms reject it.

    Raises:
        ValueError: cycle, port, ip or a custom key out of range.
    """
    if not 1 <= cycle <= 1000:
        raise ValueError(f"push cycle must be 1..1000 (x5 ms), got {cycle!r}")
    if not 1 <= port <= 65535:
        raise ValueError(f"push port must be 1..65535, got {port!r}")
    parts = ip.split(".")
    if len(parts) != 4 or not all(p.isdigit() and int(p) <= 255 for p in parts):
        raise ValueError(f"push ip must be a dotted IPv4 address, got {ip!r}")
    line = b'{"command":"set_realtime_push","enable":%s,"cycle":%d,"port":%d,"ip":"%s"' % (
        _bool(enable),
        cycle,
        port,
        ip.encode("ascii"),
    )
    if custom:
        unknown = sorted(set(custom) - set(PUSH_CUSTOM_KEYS))
        if unknown:
            raise ValueError(f"unknown push items {unknown}; valid: {', '.join(PUSH_CUSTOM_KEYS)}")
        items = [b'"%s":%s' % (k.encode(), _bool(custom[k])) for k in PUSH_CUSTOM_KEYS if k in custom]
        line += b',"custom":{%s}' % b",".join(items)
    return line + b"}\r\n"


def get_realtime_push() -> bytes:
    return b'{"command":"get_realtime_push"}\r\n'


def set_gripper_position(position: int, block: bool = False) -> bytes:
    """Move the gripper to ``position`` (1..1000; 1 = closed, 1000 = fully open).

    With ``block=False`` the controller answers ``{"command":"set_gripper","state":true}`` once
    it accepted the target; with ``block=True`` it also reports arrival later.

    Raises:
        ValueError: position outside 1..1000.
    """
    if not GRIPPER_MIN <= position <= GRIPPER_MAX:
        raise ValueError(f"gripper position must be {GRIPPER_MIN}..{GRIPPER_MAX}, got {position!r}")
    return b'{"command":"set_gripper_position","position":%d,"block":%s}\r\n' % (position, _bool(block))


def gripper_position_from_opening(opening_m: float, min_m: float, max_m: float) -> int:
    """Gripper opening [m] within [min_m, max_m] -> ``set_gripper_position`` units 1..1000 (clamped)."""
    frac = 0.0 if max_m <= min_m else (min(max(opening_m, min_m), max_m) - min_m) / (max_m - min_m)
    return int(round(GRIPPER_MIN + frac * (GRIPPER_MAX - GRIPPER_MIN)))


def gripper_opening_from_position(position: int, min_m: float, max_m: float) -> float:
    """Gripper units (``actpos``, clamped to 1..1000) -> opening [m] within [min_m, max_m]."""
    frac = (min(max(position, GRIPPER_MIN), GRIPPER_MAX) - GRIPPER_MIN) / (GRIPPER_MAX - GRIPPER_MIN)
    return min_m + frac * (max_m - min_m)


_SIMPLE = frozenset(
    {
        "get_arm_software_info",
        "get_current_arm_state",
        "get_arm_power_state",
        "get_gripper_state",
        "get_joint_en_state",
        "get_joint_err_flag",
        "get_controller_state",
        "set_arm_stop",
        "set_arm_slow_stop",
        "clear_system_err",
    }
)


def simple_command(name: str) -> bytes:
    """A command without arguments: ``{"command":"<name>"}``.

    ``set_arm_stop`` is the controller's quick stop ("trajectory emergency stop: joints stop at
    their fastest, the trajectory cannot be resumed"); ``set_arm_slow_stop`` stops along the
    path; ``clear_system_err`` clears the controller's error codes.

    Raises:
        ValueError: ``name`` is not one of the argument-free commands.
    """
    if name not in _SIMPLE:
        raise ValueError(f"{name!r} is not an argument-free command; valid: {', '.join(sorted(_SIMPLE))}")
    return b'{"command":"%s"}\r\n' % name.encode()


def set_arm_power(on: bool) -> bytes:
    """Switch the arm's power (1 = on: joints enable; 0 = off: brakes hold)."""
    return b'{"command":"set_arm_power","arm_power":%d}\r\n' % int(bool(on))


def set_arm_emergency_stop(on: bool) -> bytes:
    """4th-generation controllers' latched emergency stop (1 = stop, 0 = release)."""
    return b'{"command":"set_arm_emergency_stop","emergency_stop":%d}\r\n' % int(bool(on))


class LineSplitter:
    """Cuts a TCP byte stream into lines.

    Lines end with ``\\n``; a ``\\r`` before it is dropped, so ``\\r\\n`` (what Realman sends and
    expects) and bare ``\\n`` both work. Empty lines are skipped. A line longer than
    ``max_line_bytes`` is discarded up to its end and counted in :attr:`overflows`, so a peer
    that never sends a newline costs at most ``max_line_bytes`` of memory.

    Args:
        max_line_bytes: longest line kept [bytes].
    """

    def __init__(self, max_line_bytes: int = 65536) -> None:
        if max_line_bytes < 1:
            raise ValueError("max_line_bytes must be positive")
        self.max_line_bytes = max_line_bytes
        self._buf = b""
        self._discarding = False
        self.overflows = 0

    @property
    def pending_bytes(self) -> int:
        """Bytes held for a line not yet terminated."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[bytes]:
        """Add received bytes; return the complete lines (terminators removed), oldest first."""
        parts = (self._buf + data).split(b"\n")
        rest = parts.pop()
        lines = []
        for part in parts:
            if self._discarding:  # the tail of an overlong line
                self._discarding = False
                continue
            if len(part) > self.max_line_bytes + 1:
                self.overflows += 1
                continue
            if part.endswith(b"\r"):
                part = part[:-1]
            if part and len(part) <= self.max_line_bytes:
                lines.append(part)
            elif part:
                self.overflows += 1
        if len(rest) > self.max_line_bytes:
            if not self._discarding:
                self.overflows += 1
            self._discarding = True
            rest = b""
        self._buf = rest
        return lines

    def reset(self) -> None:
        """Forget a partial line (after a reconnect)."""
        self._buf = b""
        self._discarding = False


class PeriodEstimator:
    """Smoothed period of a stream of events (exponential moving average of the intervals).

    Both ends of the pass-through judge a frame's speed over ``max(interval, period)``: frames
    that arrive in a burst (queued behind a stall and read at once) are not taken for overspeed,
    and a late frame is judged over the time it really took. Intervals shorter than
    ``min_interval_s`` (default: the controller's fastest pass-through period, 2 ms) are such
    bursts: they are returned but not averaged in. A lower threshold let a burst's 1-2 ms
    intervals start the estimate after a gap, and the next frames of the burst, each a normal
    5 ms step, were then judged over ~1 ms and refused as overspeed.

    Args:
        alpha: weight of the newest interval (0..1].
        reset_gap_s: an interval longer than this starts a new stream [s].
        min_interval_s: shorter intervals do not update the average [s].
    """

    def __init__(self, alpha: float = 0.1, reset_gap_s: float = 0.1,
                 min_interval_s: float = PASSTHROUGH_MIN_PERIOD_S) -> None:
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
        self.alpha, self.reset_gap_s, self.min_interval_s = alpha, reset_gap_s, min_interval_s
        self._last_s: float | None = None
        self.period_s: float | None = None
        """Smoothed interval [s], or None before the second event of a stream."""

    def update(self, t_s: float) -> float | None:
        """Record an event at ``t_s`` [s]; return the interval since the previous one (None for
        the first event of a stream)."""
        last, self._last_s = self._last_s, t_s
        if last is None:
            return None
        dt = t_s - last
        if dt > self.reset_gap_s or dt < 0.0:
            self.period_s = None
            return None
        if dt >= self.min_interval_s:
            self.period_s = dt if self.period_s is None else self.period_s + self.alpha * (dt - self.period_s)
        return dt

    def reset(self) -> None:
        self._last_s = None
        self.period_s = None


@dataclass(frozen=True)
class StepCheck:
    """Outcome of :func:`check_passthrough_step`.

    Attributes:
        ok: the frame obeys both limits.
        joint_index: the joint that moves most (the offender when not ok), -1 for no joints.
        step_deg: that joint's change [°].
        speed_deg_s: that joint's change over ``dt_s`` [°/s] (0 when no ``dt_s`` was given).
        limit: ``""`` when ok, else ``"step"`` or ``"speed"``: the rule that failed.
    """

    ok: bool
    joint_index: int
    step_deg: float
    speed_deg_s: float
    limit: str

    @property
    def reason(self) -> str:
        if self.ok:
            return "ok"
        if self.limit == "step":
            return f"joint {self.joint_index} steps {self.step_deg:.3f}° in one frame (limit {PASSTHROUGH_MAX_STEP_DEG:g}°)"
        return f"joint {self.joint_index} moves at {self.speed_deg_s:.1f}°/s (limit {PASSTHROUGH_MAX_SPEED_DEG_S:g}°/s)"


def check_passthrough_step(
    prev_deg: Sequence[float],
    new_deg: Sequence[float],
    dt_s: float | None,
    max_step_deg: float = PASSTHROUGH_MAX_STEP_DEG,
    max_speed_deg_s: float = PASSTHROUGH_MAX_SPEED_DEG_S,
) -> StepCheck:
    """Does the frame ``new_deg`` after ``prev_deg`` obey the pass-through limits?

    Args:
        prev_deg: (n,) previous frame (or the measured position for a stream's first frame) [°].
        new_deg: (n,) the frame to check [°].
        dt_s: the time the step is judged over [s]; None checks the step limit only.
        max_step_deg: step limit [°]. max_speed_deg_s: speed limit [°/s].
    """
    steps = [abs(b - a) for a, b in zip(prev_deg, new_deg, strict=True)]
    if not steps:
        return StepCheck(True, -1, 0.0, 0.0, "")
    step = max(steps)
    j = steps.index(step)
    if not math.isfinite(step):
        return StepCheck(False, j, step, math.inf, "step")
    if dt_s is None:
        speed = 0.0
    elif dt_s > 0.0:
        speed = step / dt_s
    else:
        speed = math.inf if step > 0.0 else 0.0
    if step > max_step_deg:
        return StepCheck(False, j, step, speed, "step")
    if speed > max_speed_deg_s:
        return StepCheck(False, j, step, speed, "speed")
    return StepCheck(True, j, step, speed, "")
