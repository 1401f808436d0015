"""The operator-pose intake: header stamps mapped onto the loop clock, and the polled inbox."""

from __future__ import annotations

import numpy as np
import pytest

from controller.teleop import OperatorInput
from controller.teleop_intake import OperatorClock, PolledInbox
from drivers import Pose


def _stream(n: int, period_s: float, offset_s: float, latency_s: np.ndarray, start_s: float = 100.0):
    """(stamps on the sender's clock, reception times on ours) of a stream with these latencies."""
    stamps = start_s + period_s * np.arange(n)
    return stamps, stamps + offset_s + latency_s


def test_stamps_keep_the_senders_spacing_and_never_lie_in_the_future():
    rng = np.random.default_rng(3)
    latency = 0.0004 + rng.exponential(0.002, 600)  # a floor, then a long tail (a loaded receiver)
    latency[::37] = 0.0004  # some samples come through at the floor
    stamps, received = _stream(600, 1 / 60, offset_s=-1.7e9, latency_s=latency)
    clock = OperatorClock()
    mapped = np.array([clock.to_local(s, r) for s, r in zip(stamps, received)])
    assert np.all(mapped <= received + 1e-9)
    after = mapped[37:]  # once a floor sample has been seen
    # Mapped = the sender's stamp + (offset + floor latency), up to the small upward creep:
    # receipt jitter (2 ms mean here) no longer reaches the stamps.
    assert np.max(np.abs(after - (stamps[37:] - 1.7e9 + 0.0004))) < 1e-3
    assert np.std(np.diff(after) - 1 / 60) < 1e-4 < np.std(np.diff(received) - 1 / 60)


def test_a_sender_clock_that_steps_back_is_followed_after_one_sample():
    clock = OperatorClock(resync_s=0.25)
    for k in range(10):
        clock.to_local(10.0 + k * 0.01, 500.0 + k * 0.01 + 0.001)
    # The sender's clock steps back 5 s (an NTP correction): its stamps would map 5 s into the past.
    mapped = clock.to_local(5.1, 500.101)
    assert mapped == pytest.approx(500.101) and clock.resyncs == 1
    assert clock.to_local(5.11, 500.1115) == pytest.approx(500.111)  # and it keeps the new offset


def test_the_estimate_follows_a_drifting_sender_clock():
    # The sender's clock runs 100 ppm slow; 60 Hz for 60 s; constant 1 ms latency.
    n = 3600
    true_t = np.arange(n) / 60
    stamps = 1000.0 + true_t * (1 - 1e-4)
    received = 20.0 + true_t + 0.001
    clock = OperatorClock(drift_s_per_s=1e-3)
    mapped = np.array([clock.to_local(s, r) for s, r in zip(stamps, received)])
    assert np.max(received - mapped) < 0.001 + 1e-3 / 60  # never further off than one period's creep
    assert np.all(mapped <= received + 1e-9)


def test_unstamped_samples_take_their_reception_time():
    clock = OperatorClock()
    assert clock.to_local(0.0, 12.5) == 12.5
    assert clock.to_local(float("nan"), 12.6) == 12.6
    assert clock.offset_s is None
    with pytest.raises(ValueError, match="resync_s"):
        OperatorClock(resync_s=0.0)


def test_the_polled_inbox_delivers_the_polled_inputs_then_the_pushed_ones():
    queue = [[OperatorInput(Pose([0.1, 0, 0], [1, 0, 0, 0], 1.0))], []]
    calls = []

    def poll() -> list[OperatorInput]:
        calls.append(1)
        return queue.pop(0) if queue else []

    inbox = PolledInbox(4, poll)
    inbox.push(OperatorInput(Pose([0.2, 0, 0], [1, 0, 0, 0], 2.0)))
    first = inbox.drain()
    assert [i.pose.position_m[0] for i in first] == [0.1, 0.2]
    assert inbox.drain() == [] and len(calls) == 2
