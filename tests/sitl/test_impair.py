"""The link impairment model (pure, hand-advanced clock) and its asyncio UDP proxy."""

from __future__ import annotations

import asyncio
import math
import socket
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.errors import ConfigError
from bridge.mavlink.codec import MavlinkCodec, datagram_frames
from sitl import cli
from sitl.impair import ImpairConfig, Impairment, ImpairProxy, from_table, parse_spec
from sitl.impair.model import HEADER_LEN, Counters

N = 20_000


def run(cfg: ImpairConfig, n: int = N, gap_s: float = 0.01, seed: int | str = 1,
        payload: bytes | None = None) -> tuple[Impairment, list[tuple[float, bytes]]]:  # fmt: skip
    """Submit n numbered datagrams every gap_s and collect (time, data) as they come due,
    stepping the clock from due time to due time (no sockets, no sleeps)."""
    imp = Impairment(cfg, seed)
    out: list[tuple[float, bytes]] = []
    for i in range(n):
        now = i * gap_s
        # deliver everything due before this arrival, each at its own time
        while (t := imp.next_due_s()) is not None and t < now:
            out += [(t, d) for d in imp.due(t)]
        imp.submit(payload if payload is not None else i.to_bytes(4, "big"), now)
        out += [(now, d) for d in imp.due(now)]
    while (t := imp.next_due_s()) is not None:
        out += [(t, d) for d in imp.due(t)]
    return imp, out


def binomial_ok(k: int, n: int, p: float, z: float = 5.0) -> bool:
    return abs(k - n * p) <= z * math.sqrt(n * p * (1 - p)) + 1


def index(d: bytes) -> int:
    return int.from_bytes(d, "big")


# -- configuration ----------------------------------------------------------------------


def test_spec_of_the_issue_parses_and_round_trips() -> None:
    spec = "loss=0.2,delay=0.1,jitter=0.05,dup=0.01,reorder=0.02,corrupt=0.001,burst=0.05:0.5"
    c = parse_spec(spec)
    assert (c.loss, c.delay_s, c.jitter_s, c.dup, c.reorder, c.corrupt) == (
        0.2, 0.1, 0.05, 0.01, 0.02, 0.001)  # fmt: skip
    assert (c.burst_p_gb, c.burst_p_bg, c.burst_loss_bad, c.burst_loss_good) == (
        0.05, 0.5, 1.0, 0.0)  # fmt: skip
    assert parse_spec(c.spec()) == c
    assert parse_spec("loss=20%,delay=50ms,jitter=25ms") == ImpairConfig(
        loss=0.2, delay_s=0.05, jitter_s=0.025
    )
    assert parse_spec("") == parse_spec("none") == ImpairConfig()


@pytest.mark.parametrize(
    ("spec", "field", "words"),
    [
        ("loss=1.5", "--up loss", "outside [0, 1]"),
        ("delay=-0.1", "--up delay", "negative"),
        ("jitter=abc", "--up jitter", "not a duration"),
        ("burst=0.1", "--up burst", "P_GB:P_BG"),
        ("burst=0.1:0", "--up burst", "never end"),
        ("dist=cauchy", "--up dist", "uniform, normal"),
        ("lose=0.1", "--up lose", "known keys"),
        ("loss=0.1,loss=0.2", "--up loss", "twice"),
        ("loss", "--up", "KEY=VALUE"),
    ],
)
def test_bad_spec_names_field_value_and_fix(spec: str, field: str, words: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_spec(spec, "--up")
    assert err.value.field == field and words in str(err.value), str(err.value)


def test_toml_table() -> None:
    doc = tomllib.loads("[up]\nloss = 0.2\ndelay_s = 1\nburst_p_gb = 0.05\nburst_p_bg = 0.5\n")
    assert from_table(doc["up"]) == ImpairConfig(
        loss=0.2, delay_s=1.0, burst_p_gb=0.05, burst_p_bg=0.5
    )
    with pytest.raises(ConfigError, match=r"\[impair.up\] delay=0.1: unknown key"):
        from_table({"delay": 0.1}, "[impair.up]")
    with pytest.raises(ConfigError, match=r"\[impair.up\] loss='x': not a probability"):
        from_table({"loss": "x"}, "[impair.up]")


# -- the pure model ---------------------------------------------------------------------


def test_zero_impairment_is_the_identity_in_order() -> None:
    imp, out = run(ImpairConfig(), n=1000)
    assert [d for _, d in out] == [i.to_bytes(4, "big") for i in range(1000)]
    assert all(t == index(d) * 0.01 for t, d in out)  # delivered the instant it arrived
    c = imp.counters
    assert (c.received, c.delivered, c.dropped, c.duplicated, c.reordered, c.corrupted) == (
        1000, 1000, 0, 0, 0, 0)  # fmt: skip


@pytest.mark.parametrize("p", [0.05, 0.2, 0.4])
def test_random_loss_rate_within_binomial_bound(p: float) -> None:
    imp, out = run(ImpairConfig(loss=p))
    lost = N - len(out)
    assert lost == imp.counters.dropped
    assert binomial_ok(lost, N, p), (lost, N * p)
    assert [index(d) for _, d in out] == sorted(index(d) for _, d in out)  # order kept


def test_burst_lengths_follow_gilbert_elliott() -> None:
    p_gb, p_bg = 0.02, 0.25
    imp, out = run(ImpairConfig(burst_p_gb=p_gb, burst_p_bg=p_bg), n=100_000)
    got = {index(d) for _, d in out}
    lost = [i not in got for i in range(100_000)]
    bursts, run_len = [], 0
    for x in lost:
        if x:
            run_len += 1
        elif run_len:
            bursts.append(run_len)
            run_len = 0
    mean = sum(bursts) / len(bursts)
    # geometric with mean 1/p_bg = 4, sd sqrt(1-p)/p = 3.46; over ~1900 bursts
    sem = math.sqrt(1 - p_bg) / p_bg / math.sqrt(len(bursts))
    assert abs(mean - 1 / p_bg) < 5 * sem, (mean, len(bursts))
    share = sum(lost) / len(lost)
    assert abs(share - p_gb / (p_gb + p_bg)) < 0.015, share  # 0.0741 in the long run
    assert imp.counters.dropped == imp.counters.dropped_burst == sum(lost)


@pytest.mark.parametrize("dist", ["uniform", "normal"])
def test_delay_never_negative_and_within_bounds(dist: str) -> None:
    base, jit = 0.02, 0.05  # jitter > delay: the clip at 0 is exercised
    imp, out = run(ImpairConfig(delay_s=base, jitter_s=jit, jitter_dist=dist), n=5000)
    assert len(out) == 5000
    delays = [t - index(d) * 0.01 for t, d in out]
    reach = jit if dist == "uniform" else 3 * jit
    assert min(delays) >= 0.0 and max(delays) <= base + reach + 1e-9
    assert sum(1 for x in delays if x == 0.0) > 0  # the clip happened
    mid = [x for x in delays if x > 0]
    assert max(mid) > base + 0.5 * jit  # the spread is really there
    assert imp.counters.reordered > 0  # jitter of 50 ms over 10 ms gaps overtakes


def test_plain_delay_shifts_every_datagram_by_it() -> None:
    _, out = run(ImpairConfig(delay_s=0.1), n=500)
    assert [index(d) for _, d in out] == list(range(500))
    assert all(abs(t - index(d) * 0.01 - 0.1) < 1e-9 for t, d in out)


def test_duplication_count() -> None:
    imp, out = run(ImpairConfig(dup=0.1))
    dups = len(out) - N
    assert dups == imp.counters.duplicated and binomial_ok(dups, N, 0.1)
    seen: dict[int, int] = {}
    for _, d in out:
        seen[index(d)] = seen.get(index(d), 0) + 1
    assert set(seen.values()) <= {1, 2} and sum(v == 2 for v in seen.values()) == dups


def test_explicit_reorder_swaps_with_the_next() -> None:
    imp, out = run(ImpairConfig(reorder=0.05))
    order = [index(d) for _, d in out]
    assert sorted(order) == list(range(N))  # nothing lost or added
    swaps = [i for i in range(N - 1) if order[i] == order[i + 1] + 1]
    assert len(swaps) == imp.counters.reordered > 0
    assert binomial_ok(len(swaps), N, 0.05 * 0.95, z=6)  # not while another is held
    # every inversion is a swap of neighbours: held back by exactly one
    assert all(abs(order[i] - i) <= 1 for i in range(N))


def test_held_datagram_leaves_at_reorder_max_on_a_quiet_link() -> None:
    imp = Impairment(ImpairConfig(reorder=1.0, reorder_max_s=0.3), seed=0)
    imp.submit(b"only", 10.0)
    assert imp.due(10.0) == [] and imp.next_due_s() == pytest.approx(10.3)
    assert imp.due(10.29) == [] and imp.due(10.3) == [b"only"]
    assert imp.pending() == 0 and imp.counters.reordered == 0  # nothing overtook it


def mavlink_datagram(codec: MavlinkCodec, n_frames: int) -> bytes:
    msgs = [codec.mav.heartbeat_encode(2, 12, 0, 0, 4) for _ in range(n_frames // 2)]
    msgs += [codec.mav.global_position_int_encode(1, 2, 3, 4, 5, 6, 7, 8, 9)
             for _ in range(n_frames - n_frames // 2)]  # fmt: skip
    return b"".join(codec.encode(m) for m in msgs)


@pytest.mark.parametrize("mode", ["bit", "byte"])
@pytest.mark.parametrize("where", ["any", "payload"])
def test_corruption_changes_exactly_one_allowed_byte(mode: str, where: str) -> None:
    data = mavlink_datagram(MavlinkCodec(1, 1), 3)
    frames = datagram_frames(data)
    assert frames is not None
    header_bytes: set[int] = set()
    start = 0
    for f in frames:
        header_bytes |= set(range(start, start + HEADER_LEN[f[0]]))
        start += len(f)
    cfg = ImpairConfig(corrupt=1.0, corrupt_mode=mode, corrupt_where=where)
    imp, out = run(cfg, n=2000, payload=data)
    assert imp.counters.corrupted == 2000 == len(out)
    hit: set[int] = set()
    for _, d in out:
        diff = [i for i in range(len(data)) if d[i] != data[i]]
        assert len(d) == len(data) and len(diff) == 1
        if mode == "bit":
            assert bin(d[diff[0]] ^ data[diff[0]]).count("1") == 1
        hit.add(diff[0])
    if where == "payload":
        assert not hit & header_bytes
        assert hit == set(range(len(data))) - header_bytes  # every allowed byte reachable
    else:
        assert hit == set(range(len(data)))


def test_counters_balance_under_everything() -> None:
    cfg = parse_spec("loss=0.2,delay=0.1,jitter=0.05,dup=0.01,reorder=0.02,corrupt=0.001,"
                     "burst=0.05:0.5")  # fmt: skip
    imp, out = run(cfg)
    c = imp.counters
    assert imp.pending() == 0
    assert c.delivered == len(out) == c.received - c.dropped + c.duplicated
    assert 0 < c.dropped_burst < c.dropped and c.reordered > 0 and c.corrupted > 0


def test_same_seed_same_fate_other_seed_other() -> None:
    cfg = parse_spec("loss=0.2,delay=0.1,jitter=0.05,dup=0.05,reorder=0.05,corrupt=0.05")
    _, a = run(cfg, n=3000, seed=7)
    _, b = run(cfg, n=3000, seed=7)
    _, c = run(cfg, n=3000, seed=8)
    assert a == b and a != c


def test_decisions_do_not_depend_on_other_knobs() -> None:
    # every datagram draws the same random numbers: adding dup does not move the losses
    _, a = run(ImpairConfig(loss=0.3), n=3000, seed=3)
    _, b = run(ImpairConfig(loss=0.3, dup=0.5, delay_s=0.2), n=3000, seed=3)
    assert {index(d) for _, d in a} == {index(d) for _, d in b}


@settings(max_examples=60, deadline=None)
@given(
    loss=st.floats(0, 1), dup=st.floats(0, 1), reorder=st.floats(0, 1),
    delay=st.floats(0, 0.5), jitter=st.floats(0, 0.5), seed=st.integers(0, 2**32),
    gaps=st.lists(st.floats(0, 0.2), min_size=1, max_size=200),
)  # fmt: skip
def test_properties_any_config(
    loss: float, dup: float, reorder: float, delay: float, jitter: float, seed: int,
    gaps: list[float],
) -> None:  # fmt: skip
    """Whatever the settings and arrival times: nothing is delivered before it arrived or
    later than its delay bound (+ the hold), nothing is invented, the counters balance."""
    cfg = ImpairConfig(loss=loss, dup=dup, reorder=reorder, delay_s=delay, jitter_s=jitter)
    imp = Impairment(cfg, seed)
    now, arrived, got = 0.0, {}, []
    for i, gap in enumerate(gaps):
        now += gap
        while (t := imp.next_due_s()) is not None and t <= now:
            got += [(t, d) for d in imp.due(t)]
        arrived[i] = now
        imp.submit(i.to_bytes(4, "big"), now)
    while (t := imp.next_due_s()) is not None:
        got += [(t, d) for d in imp.due(t)]
    latest = delay + jitter + cfg.reorder_max_s + 1e-9
    for t, d in got:
        assert 0.0 <= t - arrived[index(d)] <= latest
    c = imp.counters
    assert c.received == len(gaps) and c.delivered == len(got)
    assert c.delivered == c.received - c.dropped + c.duplicated


# -- the asyncio proxy over real UDP ----------------------------------------------------


class Endpoint(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.got: list[bytes] = []
        self.addrs: set[tuple[str, int]] = set()
        self.event = asyncio.Event()

    def datagram_received(self, data: bytes, addr: tuple[str | bytes, int]) -> None:
        self.got.append(data)
        self.addrs.add((str(addr[0]), int(addr[1])))
        self.event.set()


async def wait_until(cond, timeout_s: float, what: str) -> None:  # type: ignore[no-untyped-def]
    async def loop() -> None:
        while not cond():
            await asyncio.sleep(0.005)

    try:
        async with asyncio.timeout(timeout_s):
            await loop()
    except TimeoutError:
        raise AssertionError(f"timed out waiting for {what}") from None


async def endpoint() -> tuple[asyncio.DatagramTransport, Endpoint, tuple[str, int]]:
    loop = asyncio.get_running_loop()
    t, p = await loop.create_datagram_endpoint(Endpoint, local_addr=("127.0.0.1", 0))
    return t, p, t.get_extra_info("sockname")[:2]


def drained(c: Counters, n: int, got: list[bytes]) -> bool:
    """All n arrived, everything due went out, and the receiver has all of it."""
    return c.received == n and c.delivered == n - c.dropped + c.duplicated == len(got)


def test_udp_proxy_both_directions_counters_match() -> None:
    async def main() -> None:
        far_t, far, far_addr = await endpoint()
        near_t, near, near_addr = await endpoint()
        up = parse_spec("loss=0.3,delay=5ms,jitter=3ms,dup=0.1")
        down = parse_spec("loss=0.1,dup=0.2")
        proxy = await ImpairProxy.bind(("127.0.0.1", 0), near_addr, up, down, seed=5)
        stop = asyncio.Event()
        serving = asyncio.create_task(proxy.serve(stop))
        try:
            n = 400
            cu = proxy.counters["up"]
            for i in range(n):
                far_t.sendto(b"u" + i.to_bytes(4, "big"), proxy.listen_addr)
                if i % 20 == 19:  # socket buffers are finite: let the proxy catch up
                    await wait_until(lambda i=i: cu.received == i + 1, 5, "up batch")
            await wait_until(lambda: drained(cu, n, near.got), 10, "up drained")
            assert {a[1] for a in near.addrs} == {proxy.upstream_addr[1]}  # U: 0.0.0.0
            assert proxy.far_side == far_addr
            cd = proxy.counters["down"]
            for i in range(n):
                near_t.sendto(b"d" + i.to_bytes(4, "big"), proxy.upstream_addr)
                if i % 20 == 19:
                    await wait_until(lambda i=i: cd.received == i + 1, 5, "down batch")
            await wait_until(lambda: drained(cd, n, far.got), 10, "down drained")
            assert far.addrs == {proxy.listen_addr}  # replies come from where it sent
            assert binomial_ok(cu.dropped, n, 0.3) and binomial_ok(cd.dropped, n, 0.1)
            assert cu.duplicated > 0 and cd.duplicated > 0
            assert {d[:1] for d in near.got} == {b"u"} and {d[:1] for d in far.got} == {b"d"}
            # a third socket's datagrams to the upstream port are refused, not forwarded
            other_t, _, _ = await endpoint()
            other_t.sendto(b"x", proxy.upstream_addr)
            await wait_until(lambda: proxy.foreign == 1, 5, "foreign counted")
            other_t.close()
            assert cd.received == n
        finally:
            stop.set()
            await serving
            proxy.close()
            far_t.close()
            near_t.close()
        assert serving.done() and not serving.cancelled()

    asyncio.run(main())


def test_udp_proxy_identity_keeps_order_and_content() -> None:
    async def main() -> None:
        far_t, far, _ = await endpoint()
        near_t, near, near_addr = await endpoint()
        proxy = await ImpairProxy.bind(("127.0.0.1", 0), near_addr, ImpairConfig(),
                                       ImpairConfig())  # fmt: skip
        stop = asyncio.Event()
        serving = asyncio.create_task(proxy.serve(stop))
        try:
            sent = [bytes([i % 256]) * (1 + i % 300) for i in range(200)]
            for i, d in enumerate(sent):
                far_t.sendto(d, proxy.listen_addr)
                if i % 20 == 19:
                    await wait_until(lambda i=i: len(near.got) == i + 1, 5, "batch")
            await wait_until(lambda: len(near.got) == len(sent), 10, "all datagrams")
            assert near.got == sent
        finally:
            stop.set()
            await serving
            proxy.close()
            far_t.close()
            near_t.close()
        assert far.got == []

    asyncio.run(main())


def test_down_before_far_side_is_unroutable() -> None:
    async def main() -> None:
        near_t, _, near_addr = await endpoint()
        proxy = await ImpairProxy.bind(("127.0.0.1", 0), near_addr, ImpairConfig(),
                                       ImpairConfig())  # fmt: skip
        stop = asyncio.Event()
        serving = asyncio.create_task(proxy.serve(stop))
        try:
            near_t.sendto(b"early", proxy.upstream_addr)
            await wait_until(lambda: proxy.unroutable == 1, 5, "unroutable counted")
            assert proxy.counters["down"].received == 0
        finally:
            stop.set()
            await serving
            proxy.close()
            near_t.close()

    asyncio.run(main())


def test_bind_error_is_clear() -> None:
    async def main() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
            with pytest.raises(Exception, match=f"cannot bind 127.0.0.1:{port}"):
                await ImpairProxy.bind(("127.0.0.1", port), ("127.0.0.1", 9), ImpairConfig(),
                                       ImpairConfig())  # fmt: skip

    asyncio.run(main())


# -- the command line -------------------------------------------------------------------


def test_cli_bad_spec_is_one_clear_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    from sitl.cli import main

    code = main(["impair", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:9", "--up", "loss=2"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert err == ("nf-sitl impair: error: --up loss=2.0: outside [0, 1] "
                   "(give a probability, e.g. 0.05 or 5%)")  # fmt: skip
    assert main(["impair", "--listen", "nowhere", "--to", "127.0.0.1:9"]) == 2
    assert "--listen='nowhere': expected HOST:PORT" in capsys.readouterr().err


def test_cli_toml_config(tmp_path: Path) -> None:
    from sitl.impair.cli import load_config

    path = tmp_path / "impair.toml"
    path.write_text('[impair]\nseed = 4\n[impair.up]\nloss = 0.2\ndelay_s = 0.05\n'
                    '[impair.down]\njitter_dist = "normal"\njitter_s = 0.01\n')  # fmt: skip
    up, down, seed = load_config(path)
    assert up == ImpairConfig(loss=0.2, delay_s=0.05) and seed == 4
    assert down == ImpairConfig(jitter_dist="normal", jitter_s=0.01)
    path.write_text("[impair]\nsede = 4\n")
    with pytest.raises(ConfigError, match=r"\[impair\] sede=4: unknown key"):
        load_config(path)


def test_the_proxy_command_loads_none_of_the_harness() -> None:
    """`nf-sitl impair` imports its own modules only: with the harness's numpy, scipy and
    matplotlib it took over 10 s of wall time to start on a loaded machine (2.5 s of CPU),
    and a test waiting 10 s for the proxy gave up."""
    heavy = ["numpy", "scipy", "matplotlib", "mcap", "sitl.fly", "sitl.sweep"]
    code = (
        "import sys; from sitl import cli; p = cli.build_parser(only='impair'); "
        "p.parse_args(['impair', '--listen', '127.0.0.1:1', '--to', '127.0.0.1:2']); "
        f"print([m for m in {heavy!r} if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
    # and the whole parser, as the tests build it, still has every command's flags
    args = cli.build_parser().parse_args(["sweep", "--vehicles", "3"])
    assert args.func.__module__ == "sitl.sweep"
