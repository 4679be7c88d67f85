"""BootClock: the autopilot's time from delayed stamps, never stepping back."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.boottime import BootClock


def test_delayed_stamps_do_not_pull_the_time_back() -> None:
    clock = BootClock()
    assert clock.time_s(0.0) is None and not clock.synced
    # The autopilot's clock reads 100 s when ours reads 0; messages every 0.1 s.
    clock.observe(100_000, 0.01)  # 10 ms in transit
    assert clock.time_s(0.01) == pytest.approx(100.0)
    before = clock.time_s(0.5)
    assert before is not None
    clock.observe(100_100, 0.9)  # sent at 0.1, delayed 0.8 s (a stall at --speed 10)
    after = clock.time_s(0.9)
    assert after is not None and after >= before  # re-anchoring would say 100.1
    assert after == pytest.approx(100.9 - 0.01 - 0.01 * 0.89, abs=1e-9)
    clock.observe(101_000, 1.002)  # a quick one: 2 ms late, the best bound so far
    assert clock.time_s(1.002) == pytest.approx(101.0, abs=1e-9)  # true: 101.002


def test_a_reboot_restarts_the_clock() -> None:
    clock = BootClock()
    clock.observe(600_000, 0.0)
    assert not clock.observe(600_100, 0.1)
    assert clock.observe(1_000, 0.2)  # the autopilot came back with a fresh clock
    assert clock.time_s(0.2) == pytest.approx(1.0)


def test_a_burst_of_late_messages_is_not_a_reboot() -> None:
    """Our process stalled 8 s (simulated): the queued messages arrive late, all at once."""
    clock = BootClock()
    for k in range(10):
        clock.observe(100_000 + 100 * k, 0.1 * k)
    for k in range(10, 90):  # sent during the stall, all read at 8.9 s
        assert not clock.observe(100_000 + 100 * k, 8.9)
    t = clock.time_s(8.9)
    assert t is not None and t > 108.8  # still extrapolated from the good bound


def test_a_slower_autopilot_clock_is_followed_without_stepping_back() -> None:
    clock = BootClock()
    rate = 0.995  # its clock runs 0.5 % slow: within the 1 % slew
    ts = np.arange(0.0, 600.0, 0.1)
    out = []
    for t in ts:
        clock.observe(round(1000 * rate * t), float(t))
        out.append(clock.time_s(float(t)))
    assert np.all(np.diff(out) > 0)
    assert abs(out[-1] - rate * ts[-1]) < 0.05  # tracks it (to the ms rounding and slew)


@given(
    delays=st.lists(st.floats(0.0, 0.9), min_size=2, max_size=200),
    queries=st.lists(st.floats(0.0, 0.099), min_size=1, max_size=5),
)
def test_never_steps_back_and_never_runs_ahead(delays: list[float], queries: list[float]) -> None:
    """Clocks at the same rate, messages every 0.1 s with any delay under 0.9 s, taken in
    the order they arrive."""
    clock = BootClock()
    last = -np.inf
    now = 0.0  # our clock, only ever moving forward
    for k, d in enumerate(delays):
        sent = 50.0 + 0.1 * k
        now = max(now, 0.1 * k + d)
        clock.observe(round(1000 * sent), now)
        base = now
        for q in sorted(queries):
            now = max(now, base + q)
            t = clock.time_s(now)
            assert t is not None
            assert t >= last - 1e-12
            assert t <= 50.0 + now + 1e-3  # never ahead of the true time (+ ms rounding)
            last = t


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="slew"):
        BootClock(slew=1.0)
    with pytest.raises(ValueError, match="reset_s"):
        BootClock(reset_s=0.0)
