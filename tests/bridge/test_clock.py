"""bridge.clock.RateClock: the daemon's clock runs at the autopilot's measured rate."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.clock import RateClock


def feed(
    clock: RateClock,
    rate: float,
    wall_from: float,
    wall_to: float,
    hz: float = 10.0,
    stamp0: float = 0.0,
) -> float:
    """Stamps of an autopilot running at ``rate`` between two wall times; the last stamp."""
    w, stamp = wall_from, stamp0
    while w <= wall_to:
        stamp = stamp0 + rate * (w - wall_from)
        clock.observe(stamp, w)
        w += 1.0 / hz
    return stamp


def test_nominal_until_measured_then_the_autopilots_rate() -> None:
    c = RateClock(nominal=5.0)
    assert c.now(0.0) == 0.0
    assert c.now(0.5) == pytest.approx(2.5)  # no stamps yet: 5x
    feed(c, 3.8, 0.5, 3.0)  # the simulator reaches only 3.8x
    assert c.rate == pytest.approx(3.8, rel=1e-6)
    t = c.now(3.0)
    assert c.now(4.0) - t == pytest.approx(3.8, rel=1e-6)


def test_when_stamps_stop_the_clock_runs_on_at_the_last_rate() -> None:
    c = RateClock(nominal=1.0)
    feed(c, 2.0, 0.0, 3.0)
    t = c.now(3.0)
    # A dead autopilot: no stamps for 10 s of wall time; the link timeout must see 20 s.
    assert c.now(13.0) - t == pytest.approx(20.0, rel=1e-6)


def test_a_reboot_restarts_the_measurement() -> None:
    c = RateClock(nominal=1.0)
    feed(c, 1.0, 0.0, 5.0, stamp0=1000.0)
    feed(c, 2.0, 5.0, 8.0, stamp0=0.0)  # stamps from 0 again, now at 2x
    assert c.rate == pytest.approx(2.0, rel=1e-6)


def test_the_rate_is_kept_within_bounds() -> None:
    c = RateClock(nominal=10.0)
    feed(c, 0.0001, 0.0, 3.0, stamp0=5.0)  # a nearly frozen clock
    assert c.rate == pytest.approx(10.0 / 50.0)
    with pytest.raises(ValueError):
        RateClock(nominal=0.0)


@given(st.lists(st.tuples(st.floats(0.001, 2.0), st.floats(0.0, 5.0)), min_size=1, max_size=60))
def test_never_steps_back(steps: list[tuple[float, float]]) -> None:
    """Whatever the stamps (late, repeated, jumping), the reading never decreases."""
    c = RateClock(nominal=2.0)
    wall, stamp, last = 0.0, 0.0, c.now(0.0)
    for dwall, dstamp in steps:
        wall += dwall
        stamp += dstamp - 1.0  # may go back
        c.observe(stamp, wall)
        now = c.now(wall)
        assert now >= last - 1e-9
        last = now
