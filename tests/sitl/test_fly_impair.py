"""`nf-sitl fly --impair-autopilot / --impair-peers`: the plan (pure), the failsafe watch,
and one whole flight through lossy, delayed links (real processes, real UDP)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import pytest
from fly_helpers import nf_sitl, no_process_mentions
from pymavlink.dialects.v20 import common as mavlink2

from bridge.errors import ConfigError
from sitl.fly_impair import LinkImpairment, ModeWatch, impairment_from_args, plan_links
from sitl.impair.config import parse_spec

PX4_OFFBOARD = 6 << 16  # PX4 custom mode: main mode 6 (OFFBOARD) in bits 16..23
PX4_POSCTL = 3 << 16
ARMED = 128 | 1  # MAV_MODE_FLAG_SAFETY_ARMED | CUSTOM_MODE_ENABLED


def test_autopilot_links_get_a_proxy_each_and_the_bridges_move_behind_it() -> None:
    imp = LinkImpairment(autopilot=parse_spec("loss=20%,delay=100ms,jitter=50ms"), seed=7)
    connects = ["udpin:127.0.0.1:30000", "udpin:127.0.0.1:30001"]
    plan = plan_links(
        imp, connects, ["127.0.0.1:31000", "127.0.0.1:31001"], 4.0, range(40000, 40004)
    )
    assert plan.connects == ("udpin:127.0.0.1:40000", "udpin:127.0.0.1:40001")
    assert [(p.listen, p.to) for p in plan.proxies] == [
        (("127.0.0.1", 30000), ("127.0.0.1", 40000)),
        (("127.0.0.1", 30001), ("127.0.0.1", 40001)),
    ]
    px = plan.proxies[0]
    # Simulated durations become wall ones at 4x; the loss does not change.
    assert px.up == px.down and px.up.loss == 0.2
    assert math.isclose(px.up.delay_s, 0.025) and math.isclose(px.up.jitter_s, 0.0125)
    assert px.seed == "7/autopilot0" and plan.proxies[1].seed == "7/autopilot1"
    assert plan.peer_args == ((), ())


def test_peer_network_gets_a_proxy_in_front_of_every_bridge() -> None:
    imp = LinkImpairment(peers=parse_spec("loss=5%"))
    listens = ["127.0.0.1:31000", "127.0.0.1:31001", "127.0.0.1:31002"]
    plan = plan_links(imp, ["udpin:127.0.0.1:1"] * 3, listens, 2.0, range(40000, 40006))
    assert plan.connects == ("udpin:127.0.0.1:1",) * 3  # the autopilot links untouched
    assert [(p.listen[1], p.to[1]) for p in plan.proxies] == [
        (40003, 31000),
        (40004, 31001),
        (40005, 31002),
    ]
    assert all(p.down.is_identity and p.up.loss == 0.05 for p in plan.proxies)
    # Each bridge sends to the others' proxies, never to itself.
    assert plan.peer_args[1] == ("--peer", "127.0.0.1:40003", "--peer", "127.0.0.1:40005")


def test_a_tcp_autopilot_link_cannot_be_impaired() -> None:
    imp = LinkImpairment(autopilot=parse_spec("loss=1%"))
    with pytest.raises(ConfigError, match="--impair-autopilot"):
        plan_links(imp, ["tcp:127.0.0.1:5760"], ["127.0.0.1:31000"], 1.0, range(40000, 40002))


def test_options_none_is_no_proxy_and_a_bad_spec_names_the_flag() -> None:
    ns = argparse.Namespace(impair_autopilot="none", impair_peers=None, impair_seed=None)
    imp = impairment_from_args(ns, default_seed=3)
    assert not imp.any and imp.seed == 3
    bad = argparse.Namespace(impair_autopilot=None, impair_peers="loss=2", impair_seed=None)
    with pytest.raises(ConfigError, match="--impair-peers loss"):
        impairment_from_args(bad, default_seed=0)


def _heartbeat(sysid: int, custom_mode: int, base_mode: int) -> mavlink2.MAVLink_message:
    mav = mavlink2.MAVLink(None, sysid, 1)
    msg = mavlink2.MAVLink_heartbeat_message(2, 12, base_mode, custom_mode, 4, 3)  # PX4
    return mav.decode(bytearray(msg.pack(mav)))


def test_mode_watch_counts_leaving_offboard_until_frozen() -> None:
    w = ModeWatch()
    w.on_message(_heartbeat(2, PX4_POSCTL, ARMED))  # never in OFFBOARD: not a failsafe
    w.on_message(_heartbeat(1, PX4_OFFBOARD, ARMED))
    w.on_message(_heartbeat(1, PX4_OFFBOARD, ARMED))
    w.on_message(_heartbeat(1, PX4_POSCTL, ARMED))
    assert w.events == ["vehicle 1: OFFBOARD -> POSCTL"]
    w.on_message(_heartbeat(2, PX4_OFFBOARD, ARMED))
    w.freeze()  # the harness stopped the flight: the end action's mode change is not one
    w.on_message(_heartbeat(2, PX4_POSCTL, ARMED))
    assert w.events == ["vehicle 1: OFFBOARD -> POSCTL"]


@pytest.mark.slow
def test_fly_through_lossy_delayed_links_converges_without_failsafe(tmp_path: Path) -> None:
    """20 % loss and 100 +- 50 ms on every autopilot link both ways and on the peer
    network, at real time: the team still converges, no autopilot leaves OFFBOARD, no
    bridge declares link loss (before: each did within minutes, judging the link by 1 Hz
    heartbeats alone). Real time, not 2x with strict watchdogs: there a CPU stall of
    0.5 s wall trips PX4's 1 s COM_OF_LOSS_T (seen once in 50 flights at load 16)."""
    out = tmp_path / "flight.mcap"
    spec = "loss=20%,delay=100ms,jitter=50ms"
    p = nf_sitl(
        "fly", "--vehicles", "3", "--speed", "1", "--duration", "150", "--json",
        "--impair-autopilot", spec, "--impair-peers", spec, "--impair-seed", "1",
        "--out", str(out), timeout=240,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads(p.stdout)
    assert s["success"] is True and s["collisions"] == 0
    assert s["failsafes"] == []
    assert not [e for e in s["bridge_safety_events"] if "link_lost" in e]
    links = s["link_impairment"]
    assert links["seed"] == 1
    ap, peers = links["autopilot"], links["peers"]
    assert ap["proxies"] == 3 and peers["proxies"] == 3
    assert ap["wall_spec"] == "loss=0.2,delay=0.1,jitter=0.05"
    for name, c in (("autopilot up", ap["up"]), ("autopilot down", ap["down"]),
                    ("peers", peers["up"])):  # fmt: skip
        n = c["received"]
        assert n > 1000, name
        # Binomial: the lost share within 5 standard deviations of 20 %.
        assert abs(c["dropped"] - 0.2 * n) <= 5 * math.sqrt(n * 0.2 * 0.8), (name, c)
        assert c["delivered"] <= n - c["dropped"], (name, c)  # the rest was in flight
    assert peers["down"]["received"] == 0  # peer reports are one-way
    assert no_process_mentions(str(tmp_path))


def test_dry_run_lists_the_proxies_and_the_bridges_send_to_them(tmp_path: Path) -> None:
    p = nf_sitl(
        "fly", "--vehicles", "2", "--speed", "4", "--dry-run", "--out", str(tmp_path / "x.mcap"),
        "--impair-autopilot", "loss=5%,delay=100ms", "--impair-peers", "loss=5%",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    proxies = [ln for ln in p.stdout.splitlines() if ln.startswith("# autopilot") or
               ln.startswith("# peers")]  # fmt: skip
    assert len(proxies) == 4
    assert "up loss=0.05,delay=0.025" in proxies[0]  # 100 ms simulated at 4x
    bridges = [ln for ln in p.stdout.splitlines() if "nf-bridge" in ln]
    peer_port = proxies[3].split("proxies 127.0.0.1:")[1].split(" ")[0]  # bridge 1's proxy
    assert f"--peer 127.0.0.1:{peer_port}" in bridges[0]
