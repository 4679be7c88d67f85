"""Two bridges hearing the same reports in different orders and with different delays
agree bit for bit; late and duplicate reports are counted and dropped."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.estimation import ConstantVelocity, from_prior, fuse
from bridge.estimation.exchange import RangeExchange, RangeReport
from bridge.estimation.ranging import slant_range_m
from bridge.guidance import MissionConfig

CFG = MissionConfig()
MODEL = ConstantVelocity(1e-3)


def reports(steps: int = 20) -> list[RangeReport]:
    rng = np.random.default_rng(3)
    out = []
    for k in range(steps):
        t = 0.1 * k
        truth = np.array([1.0 + 0.5 * t, -2.0])
        for sysid in (1, 2, 3):
            ang = 2.1 * sysid + 0.02 * k
            ned = np.array([50 * np.cos(ang), 50 * np.sin(ang), -20.0])
            z = float(slant_range_m(ned[None], truth)[0]) + rng.normal(0, 1.5)
            out.append(RangeReport(sysid, t, (ned[0], ned[1], ned[2]), z, 2.25))
    return out


def run_bridge(arrivals: list[tuple[float, RangeReport]], lag_s: float) -> np.ndarray:
    """A bridge: reports arrive at the given times; it releases and fuses every 0.1 s."""
    ex = RangeExchange(lag_s)
    est = from_prior(np.zeros(2), 30.0, 0.0, MODEL)
    arrivals = sorted(arrivals, key=lambda a: a[0])
    i = 0
    for k in range(40):
        now = 0.1 * k
        while i < len(arrivals) and arrivals[i][0] <= now:
            ex.add(arrivals[i][1])
            i += 1
        est = fuse(est, ex.release(now), MODEL, CFG)
    assert ex.late == 0
    return np.concatenate([est.mean, est.cov.ravel()])


@settings(max_examples=25, deadline=None)
@given(st.randoms(use_true_random=False), st.floats(0.0, 0.25), st.floats(0.0, 0.25))
def test_bridges_with_different_delays_and_orders_agree_exactly(
    rnd: object, jitter_a: float, jitter_b: float
) -> None:
    reps = reports()
    a = [(r.t_s + rnd.uniform(0, jitter_a), r) for r in reps]  # type: ignore[attr-defined]
    b = [(r.t_s + rnd.uniform(0, jitter_b), r) for r in reversed(reps)]  # type: ignore[attr-defined]
    np.testing.assert_array_equal(run_bridge(a, 0.3), run_bridge(b, 0.3))


def test_late_and_duplicate_reports_are_dropped_and_counted() -> None:
    ex = RangeExchange(0.2)
    r = reports(3)  # three sysids at t = 0, 0.1, 0.2
    assert ex.add(r[0]) and not ex.add(r[0])
    assert ex.duplicates == 1
    assert ex.release(0.25).t_s.tolist() == [0.0]
    # sysid 2's report of t = 0 arrives after t = 0 was fused: too late.
    assert not ex.add(r[1]) and ex.late == 1
    assert ex.add(r[4])  # sysid 2 at t = 0.1
    assert ex.release(0.25).t_s.size == 0
    assert ex.release(0.35).t_s.tolist() == [0.1]
