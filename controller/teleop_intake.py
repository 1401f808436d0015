"""Operator poses from the network into the control loop without a thread hand-off.

A subscriber *callback* runs on the transport's receive thread and needs the interpreter to
run. On a loaded robot PC it waits for the interpreter behind the loop and the driver receive
threads: with the PIPER's two arms feeding back 6,000 frames/s, zenoh's put -> callback went
from 0.1 ms (idle) to 0.5 ms median and 3-6 ms p99, and that wait lands whole in the
pose -> command latency. Instead the service declares its pose subscriptions with zenoh's
``RingChannel``, which zenoh's own (native) threads fill without the interpreter, and the
loop drains it at the start of every tick: :class:`PolledInbox`.

A pose drained at a tick was received up to one period earlier, so stamping it "on arrival"
would jitter its stamp by up to a period (30 % of a 60 Hz stream's spacing), and the pose
filter would read that jitter as velocity. The operator's own header stamps have no such
jitter; :class:`OperatorClock` maps them onto the loop's clock (an operator PC's wall clock
has an unknown offset from the robot's monotonic clock).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from .teleop import OperatorInput, PoseInbox

__all__ = ["OperatorClock", "PolledInbox"]


class OperatorClock:
    """Maps a stream's header stamps onto the receiver's clock.

    The offset (receiver clock - sender clock) is estimated as the smallest ``received -
    stamp`` seen: the sample that came through fastest bounds it best, and every mapped stamp
    is then at most its ``received`` time (never in the future). The estimate creeps up by
    ``drift_s_per_s`` so it follows the two clocks' drift (crystal clocks: ~1e-5 s/s) and forgets
    one lucky sample; when a sample maps more than ``resync_s`` before its reception (the
    sender's clock stepped back, an NTP correction) the estimate restarts from it.

    A stamp that is zero or not finite (a sender that does not stamp) maps to its reception
    time, as a stream without stamps must.

    Args:
        drift_s_per_s: upward creep of the offset estimate [s per s of reception time].
        resync_s: a mapped stamp this much older than its reception restarts the estimate [s].
    """

    def __init__(self, drift_s_per_s: float = 1e-3, resync_s: float = 0.25) -> None:
        if not drift_s_per_s >= 0.0 or not resync_s > 0.0:
            raise ValueError(f"drift_s_per_s must be >= 0 and resync_s > 0, got {drift_s_per_s}, {resync_s}")
        self.drift_s_per_s = drift_s_per_s
        self.resync_s = resync_s
        self._offset_s: float | None = None
        self._last_received_s = 0.0
        self.resyncs = 0

    @property
    def offset_s(self) -> float | None:
        """The current estimate of receiver clock - sender clock [s]; ``None`` before a stamp."""
        return self._offset_s

    def to_local(self, stamp_s: float, received_s: float) -> float:
        """The sender's ``stamp_s`` on the receiver's clock, for a sample received at ``received_s``."""
        if not math.isfinite(stamp_s) or stamp_s <= 0.0:
            return received_s
        offset = received_s - stamp_s
        if self._offset_s is None:
            self._offset_s = offset
        else:
            self._offset_s += self.drift_s_per_s * max(0.0, received_s - self._last_received_s)
            if offset < self._offset_s:
                self._offset_s = offset
            elif offset - self._offset_s > self.resync_s:
                self._offset_s = offset
                self.resyncs += 1
        self._last_received_s = received_s
        return stamp_s + self._offset_s


class PolledInbox(PoseInbox):
    """A :class:`PoseInbox` that also pulls from a source each time the loop drains it.

    ``poll`` runs on the loop's thread inside ``drain`` and returns the inputs that arrived
    since the last call (from the transport's own queue); what other threads ``push`` is
    still delivered, after them.
    """

    def __init__(self, size: int, poll: Callable[[], list[OperatorInput]]) -> None:
        super().__init__(size)
        self._poll = poll

    def drain(self) -> list[OperatorInput]:
        polled = self._poll()
        pushed = super().drain()
        if not polled:
            return pushed
        return polled + pushed if pushed else polled
