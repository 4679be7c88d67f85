"""``nf-sitl impair``: an impairing UDP proxy between two endpoints.

Put it where a datagram stream already goes, and send the far end elsewhere:

  vehicle link (mock vehicle 0 sends to 14540; its bridge now listens on 14600):
    nf-sitl impair --listen 127.0.0.1:14540 --to 127.0.0.1:14600 \\
        --up loss=0.2,delay=50ms,jitter=25ms --down loss=0.2,delay=50ms,jitter=25ms
    nf-bridge --connect udpin:127.0.0.1:14600 ...

  peer link (bridge 1 listens on 15601; the others are told --peer 127.0.0.1:15701):
    nf-sitl impair --listen 127.0.0.1:15701 --to 127.0.0.1:15601 --up loss=0.2,delay=0.1

"up" is listen -> to; "down" is to -> the far side, which is the source of the first
datagram on --listen (as with udpin). Spec grammar: docs/sitl.md, "Link impairment".
Counters go to stderr every --stats-every seconds and once more on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
import tomllib
from pathlib import Path

from bridge.errors import ConfigError
from sitl.impair.config import ImpairConfig, from_table, parse_spec
from sitl.impair.proxy import ImpairProxy


def host_port(flag: str, text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(flag, text, "expected HOST:PORT", "e.g. 127.0.0.1:14540")
    return host, int(port)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen",
        required=True,
        metavar="HOST:PORT",
        help="where the far side sends (port 0: OS-assigned, printed at start)",
    )
    p.add_argument("--to", required=True, metavar="HOST:PORT", help="where to forward")
    p.add_argument(
        "--up",
        default="",
        metavar="SPEC",
        help="impairment listen -> to, e.g. loss=0.2,delay=0.1,jitter=0.05",
    )
    p.add_argument(
        "--down", default="", metavar="SPEC", help="impairment to -> far side (same grammar)"
    )
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE.toml",
        help="[impair.up] / [impair.down] tables (field names) and [impair] seed; "
        "--up/--down given as well win",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="random seed (default: drawn and printed, so a run can be repeated)",
    )
    p.add_argument("--stats-every", type=float, default=0.0, metavar="S",
                   help="print the counters every S seconds (0: only at the end)")  # fmt: skip


def load_config(path: Path) -> tuple[ImpairConfig, ImpairConfig, int | None]:
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError("--config", str(path), f"cannot read: {exc}") from None
    table = doc.get("impair", {})
    up = from_table(table.get("up", {}), "[impair.up]")
    down = from_table(table.get("down", {}), "[impair.down]")
    for key in table:
        if key not in ("up", "down", "seed"):
            raise ConfigError(f"[impair] {key}", table[key], "unknown key", "up, down or seed")
    seed = table.get("seed")
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
        raise ConfigError("[impair] seed", seed, "not an integer", "e.g. seed = 1")
    return up, down, seed


def run(args: argparse.Namespace) -> int:
    listen = host_port("--listen", args.listen)
    to = host_port("--to", args.to)
    up, down, seed = ImpairConfig(), ImpairConfig(), None
    if args.config is not None:
        up, down, seed = load_config(args.config)
    if args.up:
        up = parse_spec(args.up, "--up")
    if args.down:
        down = parse_spec(args.down, "--down")
    if args.seed is not None:
        seed = args.seed
    if seed is None:
        seed = int.from_bytes(os.urandom(4), "little")
    if args.stats_every < 0:
        raise ConfigError("--stats-every", args.stats_every, "negative", "give S >= 0")
    return asyncio.run(_serve(listen, to, up, down, seed, args.stats_every))


def _say(text: str) -> None:
    print(f"nf-sitl impair: {text}", file=sys.stderr, flush=True)


async def _stats(proxy: ImpairProxy, every_s: float, stop: asyncio.Event) -> None:
    while not stop.is_set():
        try:
            async with asyncio.timeout(every_s):
                await stop.wait()
        except TimeoutError:
            _say(proxy.stats_line())


async def _serve(
    listen: tuple[str, int],
    to: tuple[str, int],
    up: ImpairConfig,
    down: ImpairConfig,
    seed: int,
    stats_every_s: float,
) -> int:
    proxy = await ImpairProxy.bind(listen, to, up, down, seed)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    la, ua = proxy.listen_addr, proxy.upstream_addr
    _say(f"listening on {la[0]}:{la[1]} -> {proxy.to[0]}:{proxy.to[1]} (from {ua[0]}:{ua[1]}); "
         f"seed {seed}; up {up.spec()}; down {down.spec()}")  # fmt: skip
    try:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(proxy.serve(stop), name="impair-serve")
            if stats_every_s > 0:
                tg.create_task(_stats(proxy, stats_every_s, stop), name="impair-stats")
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        proxy.close()
        _say("final " + proxy.stats_line())
    return 0
