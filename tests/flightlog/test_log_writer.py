"""Writer: read back with the mcap library's own reader (contract topics, fields, schemas)."""

from __future__ import annotations

import io
import json

import pytest
from mcap.reader import make_reader

from bridge.flightlog import FlightLogWriter, TopicTypeError
from bridge.flightlog import schemas as sch

START_NS = 1_700_000_000_000_000_000
MISSION = {"n": 2, "radius_m": 50.0, "collision_radius_m": 5.0, "max_speed_m_s": 5.0}


class _Step:
    vel_ne_m_s = (1.0, -2.0)
    phi = 0.25
    grad_phi = (0.1, 0.2)
    n_team = 2
    spacing_chord_m = 70.7
    goal_distance_m = 12.0


def _flight(buf: io.BytesIO) -> None:
    with FlightLogWriter(buf, MISSION, START_NS, chunk_duration_s=0.5) as log:
        for k in range(40):
            t = 0.1 * k
            for sysid in (1, 2):
                log.vehicle_state(
                    sysid,
                    t,
                    north_m=k,
                    east_m=-k,
                    down_m=-20.0,
                    vn_m_s=1.0,
                    lat_deg=47.0,
                    lon_deg=8.0,
                    alt_m=520.0,
                    mode="OFFBOARD",
                    armed=True,
                )
                log.setpoint(sysid, t, vn_m_s=1.0, ve_m_s=0.5)
                log.guidance(
                    sysid,
                    t,
                    own_ne_m=(k, -k),
                    neighbours_ne_m=[(0.0, 1.0)],
                    target_ne_m=(0.0, 0.0),
                    step=_Step(),
                    neighbour_ids=[3 - sysid],
                )
                log.mavlink(sysid, t, "in", bytes([0xFE, 9, k % 256, sysid, 1, 0]) + b"\0" * 11)
                log.range(
                    t, sysid, range_m=50.0, variance_m2=1.0, north_m=k, east_m=-k, down_m=-20.0
                )
                log.target_estimate(
                    t,
                    sysid,
                    north_m=3.0,
                    east_m=4.0,
                    vn_m_s=0.0,
                    ve_m_s=0.0,
                    cov_ne_m2=[[2.0, 0.5], [0.5, 1.0]],
                    lat_deg=47.0,
                    lon_deg=8.0,
                )
            log.target(t, 3.0, 4.0, 50.0, lat_deg=47.0, lon_deg=8.0, vn_m_s=0.1)
        log.event(1.0, "warning", 1, "failsafe")
        log.event(2.0, "info", None, "peer 2 joined")


def test_contract_topics_fields_and_schemas() -> None:
    buf = io.BytesIO()
    _flight(buf)
    buf.seek(0)
    reader = make_reader(buf)
    summary = reader.get_summary()
    assert summary is not None
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert topics["/vehicle/1/state"] == "nf.VehicleState"
    assert topics["/vehicle/2/state"] == "nf.VehicleState"
    assert topics["/target/state"] == "nf.TargetState"
    assert topics["/vehicle/1/fix"] == "foxglove.LocationFix"
    assert topics["/target/scene"] == "foxglove.SceneUpdate"
    assert topics["/events"] == "foxglove.Log"
    # one channel per topic, one schema record per type
    assert len(topics) == len(summary.channels)
    names = [s.name for s in summary.schemas.values()]
    assert len(names) == len(set(names))
    for s in summary.schemas.values():
        assert s.encoding == "jsonschema"
        assert json.loads(s.data)["title"] == s.name
    last: dict[str, int] = {}
    seen: dict[str, dict] = {}
    for _schema, channel, msg in reader.iter_messages(log_time_order=False):
        assert channel.message_encoding == "json"
        assert msg.log_time >= last.get(channel.topic, 0)
        last[channel.topic] = msg.log_time
        seen.setdefault(channel.topic, json.loads(msg.data))
    for field in ("north_m", "east_m", "down_m", "vn_m_s", "lat_deg", "mode"):
        assert field in seen["/vehicle/1/state"]
    assert {"north_m", "east_m"} <= set(seen["/target/state"])
    assert seen["/vehicle/1/mavlink"]["direction"] == "in"
    assert seen["/vehicle/1/guidance"]["neighbours_ne_m"] == [[0.0, 1.0]]
    meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta["mission"]["radius_m"] == "50.0"
    assert json.loads(meta["mission"]["mission_json"])["start_unix_ns"] == START_NS
    # log_time = start + sim time
    assert summary.statistics is not None
    assert summary.statistics.message_start_time == START_NS
    assert summary.statistics.message_end_time == START_NS + round(3.9e9)
    assert summary.statistics.chunk_count >= 7  # 0.5 s chunks over 3.9 s


def test_refuses_topic_type_change() -> None:
    buf = io.BytesIO()
    log = FlightLogWriter(buf, MISSION, START_NS)
    log.write("/x", sch.TARGET_STATE, 0.0, {"t_s": 0.0})
    with pytest.raises(TopicTypeError) as err:
        log.write("/x", sch.VEHICLE_STATE, 0.1, {"t_s": 0.1})
    assert err.value.topic == "/x"
    log.close()


def test_close_is_idempotent_and_later_writes_are_dropped() -> None:
    buf = io.BytesIO()
    log = FlightLogWriter(buf, MISSION, START_NS)
    log.target(0.0, 1.0, 2.0, 50.0)
    log.close()
    size = len(buf.getvalue())
    log.close()
    log.target(0.1, 1.0, 2.0, 50.0)
    assert log.dropped_after_close == 1
    assert len(buf.getvalue()) == size
    buf.seek(0)
    assert make_reader(buf).get_summary() is not None


def test_time_going_back_is_clamped_per_channel() -> None:
    buf = io.BytesIO()
    with FlightLogWriter(buf, MISSION, START_NS) as log:
        log.target(1.0, 0.0, 0.0, 50.0)
        log.target(0.5, 0.0, 0.0, 50.0)
    assert log.clamped == {"/target/state": 1}
    buf.seek(0)
    times = [m.log_time for _, _, m in make_reader(buf).iter_messages(topics=["/target/state"])]
    assert times == [START_NS + 1_000_000_000] * 2


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_every_compression_reads_back_with_both_readers(compression: str) -> None:
    from bridge.flightlog.reader import read_log

    buf = io.BytesIO()
    with FlightLogWriter(buf, MISSION, START_NS, compression=compression) as log:
        for k in range(30):
            log.vehicle_state(1, 0.1 * k, north_m=float(k), east_m=0.0, down_m=-1.0)
    buf.seek(0)
    topic = "/vehicle/1/state"
    lib = [json.loads(m.data)["north_m"] for _, _, m in make_reader(buf).iter_messages([topic])]
    ours = [m.data["north_m"] for m in read_log(buf.getvalue()).topic(topic)]
    assert lib == ours == [float(k) for k in range(30)]


def test_every_message_validates_against_its_json_schema() -> None:
    """What a JSON-Schema consumer such as Foxglove checks: each message matches the schema
    stored for its channel (required fields, types, enums, vector lengths)."""
    jsonschema = pytest.importorskip("jsonschema")
    full = io.BytesIO()
    _flight(full)
    lone = io.BytesIO()  # a lone vehicle: d_N is infinite and must still validate (null)
    with FlightLogWriter(lone, MISSION, START_NS) as log:
        step = _Step()
        step.spacing_chord_m = float("inf")
        log.guidance(1, 0.0, own_ne_m=(0, 0), neighbours_ne_m=[], target_ne_m=(1, 1), step=step)
    checked: dict[str, int] = {}
    for data in (full.getvalue(), lone.getvalue()):
        for schema, _channel, msg in make_reader(io.BytesIO(data)).iter_messages():
            assert schema is not None
            validator = jsonschema.Draft202012Validator(json.loads(schema.data))
            validator.validate(json.loads(msg.data))
            checked[schema.name] = checked.get(schema.name, 0) + 1
    assert set(checked) == {s.name for s in sch.ALL}
    assert checked["nf.GuidanceStep"] == 81
