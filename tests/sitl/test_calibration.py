"""The mock's presets against the committed firmware traces (no firmware needed), and the
recording tool against the real firmware (``realsitl``)."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import pytest

from mock_autopilot.dynamics import PRESETS
from sitl import calibration as cal
from sitl.firmware import PX4_FAULT


@pytest.mark.parametrize("name", list(cal.TRACES))
def test_every_committed_firmware_flight_is_there_and_complete(name: str) -> None:
    flights = cal.firmware_traces(name)
    assert len(flights) == len(cal.TRACES[name])
    for tr in flights:
        assert [s["name"] for s in tr.segments] == ["hover", "step_up", "turn", "step_down"]
        assert tr.sim == {"px4-sih": "px4", "arducopter-sitl": "ardupilot"}[name]
        gaps = np.diff(tr.t_s)
        assert gaps.min() > 0 and gaps.max() < 0.5, "a hole in the record"
        assert tr.t_s[-1] - tr.t_s[0] > 59.0


@pytest.mark.parametrize("name", list(cal.TRACES))
def test_preset_within_15_percent_rms_of_each_firmware_flight(name: str) -> None:
    for tr in cal.firmware_traces(name):
        err = cal.errors(tr, cal.replay(PRESETS[name], tr))
        assert set(err) == set(cal.MANOEUVRES)
        for manoeuvre, e in err.items():
            assert e < cal.ACCEPT, f"{name} {manoeuvre}: {100 * e:.1f} % of the step"


@pytest.mark.parametrize("name", list(cal.TRACES))
def test_the_integrator_would_fail_the_same_bound(name: str) -> None:
    # The acceptance check can tell models apart: the paper's q' = u is far off.
    tr = cal.firmware_traces(name)[0]
    err = cal.errors(tr, cal.replay(PRESETS["integrator"], tr))
    assert min(err.values()) > cal.ACCEPT


@pytest.mark.parametrize("name", list(cal.TRACES))
def test_the_mock_flown_over_mavlink_matches_the_firmware(name: str) -> None:
    # Recorded with `nf-sitl calibrate --sim mock --dynamics NAME`: the whole mock
    # process, commands and reports over MAVLink, not only its physics.
    mock = cal.load(cal.CAL_DIR / f"mock-{name}.json")
    assert mock.sim == "mock" and mock.dynamics == name
    real = cal.firmware_traces(name)[0]
    for manoeuvre, e in cal.errors(real, cal.resample(mock, real)).items():
        assert e < cal.ACCEPT, f"mock {name} {manoeuvre}: {100 * e:.1f} %"


def test_px4_traces_show_the_measured_reference_facts() -> None:
    # ../shared/design/system.md: 0 -> 3 m/s reaches 1.85 m/s after 1 s, 2.13 after 2 s,
    # 2.39 after 5 s; 3 -> 0 leaves 0.62 after 1 s and 0.36 after 2 s (there from a
    # steady 3 m/s; here from the turn's 2.7 m/s). Our flights read 2.45 to 2.70 at 5 s.
    for tr in cal.firmware_traces("px4-sih"):
        up = cal.speed_after(tr, tr.vel_ne_m_s, "step_up", 0)  # at 0.5, 1, 2, 5, 10 s
        assert up[1] == pytest.approx(1.85, abs=0.2)
        assert up[2] == pytest.approx(2.13, abs=0.2)
        assert up[3] == pytest.approx(2.39, abs=0.35)
        down = cal.speed_after(tr, tr.vel_ne_m_s, "step_down", 1)
        assert 0.3 < down[1] < 1.2 and 0.2 < down[2] < 0.8


def test_hover_noise_of_the_presets_matches_the_firmware() -> None:
    # Over the same windows (25 s, and 175 s in the long hover), averaged over flights.
    px4 = cal.firmware_traces("px4-sih")
    real = float(np.mean([cal.trace_hover_noise(tr)["std_m"] for tr in px4]))
    model = float(np.mean([cal.model_hover_std(PRESETS["px4-sih"], tr, 20) for tr in px4]))
    assert model == pytest.approx(real, rel=0.25)
    assert real > 0.5, "PX4 SIH's reported position wanders by metres at hover"
    ardu = cal.firmware_traces("arducopter-sitl")
    assert max(cal.trace_hover_noise(tr)["std_m"] for tr in ardu) < 0.05
    assert cal.model_hover_std(PRESETS["arducopter-sitl"], ardu[0], instances=5) < 0.05


def test_report_table_and_figure(tmp_path: pytest.TempPathFactory) -> None:
    rows = cal.report_rows()
    assert {(r["preset"], r["manoeuvre"]) for r in rows} == {
        (p, m) for p in cal.TRACES for m in cal.MANOEUVRES
    }
    table = cal.markdown_table(rows)
    assert table.count("\n") == len(rows) + 1 and "px4-sih | turn" in table
    out = tmp_path / "calibration.png"  # type: ignore[operator]
    cal.figure(out)
    assert out.stat().st_size > 20_000


SHORT = (("hover", 4.0, (0.0, 0.0)), ("step_up", 6.0, (3.0, 0.0)),
         ("turn", 6.0, (0.0, 3.0)), ("step_down", 6.0, (0.0, 0.0)))  # fmt: skip


def _short_trace(trace: Any) -> cal.Trace:
    """A just-recorded ``sitl.calibrate.Trace`` as the analysis reads a file."""
    s = trace.samples
    return cal.Trace(
        sim=trace.sim,
        dynamics=trace.dynamics,
        segments=tuple(trace.segments),
        t_s=np.asarray(s["t_s"]),
        pos_ne_m=np.column_stack([s["north_m"], s["east_m"]]),
        vel_ne_m_s=np.column_stack([s["vn_m_s"], s["ve_m_s"]]),
    )


def _build(env: str) -> str:
    value = os.environ.get(env)
    if not value:
        pytest.skip(f"{env} is not set (a real firmware build: ../shared/sitl/README.md)")
    return value


@pytest.mark.realsitl
@pytest.mark.slow
@pytest.mark.xdist_group("realsitl")  # one real flight at a time (test_fly_realsitl.py)
@pytest.mark.timeout(300)
# Up to twice more if, and only if, PX4 had its own fault (sitl.calibrate.recording_fault).
@pytest.mark.flaky(reruns=2, only_rerun=[PX4_FAULT])
@pytest.mark.parametrize(
    ("sim", "env", "preset", "speed"),
    [
        ("px4", "NF_PX4_SITL", "px4-sih", 6.0),
        ("ardupilot", "NF_ARDUPILOT_SITL", "arducopter-sitl", 20.0),
    ],
)
def test_recording_real_firmware_gives_a_trace_its_preset_matches(
    sim: str, env: str, preset: str, speed: float
) -> None:
    from sitl.calibrate import free_instance, record

    _build(env)
    # A shorter flight than the committed ones, faster than real time: the same
    # manoeuvres, 6 s each. Instances from 9 up: clear of the 0..6 other tests use.
    instance = free_instance(sim, first=9)
    tr = _short_trace(
        record(sim, sim, instance=instance, speed=speed, schedule=SHORT, settle_s=4.0)
    )
    for manoeuvre, e in cal.errors(tr, cal.replay(PRESETS[preset], tr)).items():
        assert e < cal.ACCEPT, f"{sim} {manoeuvre}: {100 * e:.1f} %"


@pytest.mark.slow
@pytest.mark.parametrize(("preset", "speed"), [("px4-sih", 8.0), ("arducopter-sitl", 8.0)])
def test_recording_the_mock_process_gives_its_preset_back(preset: str, speed: float) -> None:
    # The recording tool end to end against the mock-autopilot process (PX4 OFFBOARD or
    # ArduPilot GUIDED procedure, chosen by the HEARTBEAT), faster than real time.
    from sitl.calibrate import record

    trace = _short_trace(record("mock", preset, speed=speed, schedule=SHORT, settle_s=2.0))
    assert trace.sim == "mock" and trace.dynamics == preset
    for manoeuvre, e in cal.errors(trace, cal.replay(PRESETS[preset], trace)).items():
        assert e < 0.05, f"mock {preset} {manoeuvre}: {100 * e:.1f} %"
    # ... and it is not the integrator the old mock was.
    assert max(cal.errors(trace, cal.replay(PRESETS["integrator"], trace)).values()) > 0.15
