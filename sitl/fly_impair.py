"""``nf-sitl fly --impair-autopilot SPEC --impair-peers SPEC``: the flight's links through
the impairing proxy (``sitl.impair``), planned here, run inside the harness.

- Autopilot links: one proxy per vehicle. It takes the port the autopilot sends to (the
  bridge's usual ``udpin`` port); the bridge listens on a fresh port behind it. The spec
  applies both ways (``up``: autopilot -> bridge, ``down``: bridge -> autopilot).
- Peer network: one proxy per receiving bridge. The other bridges are given
  ``--peer`` the proxy's address instead of the bridge's; peer reports are one-way, so
  only ``up`` carries the spec. Every report from every sender crosses one proxy, on
  its own random draws.

Specs use the grammar of ``nf-sitl impair`` (docs/sitl.md, "Link impairment") with the
durations in *simulated* seconds: the proxy runs on the wall clock, so ``delay``,
``jitter`` and ``reorder_max`` are divided by the speed factor here. Each proxy's seed
is ``"{seed}/{name}"`` (``name``: ``autopilot3``, ``peers0``), so a flight's draws
repeat with its seed.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from bridge.errors import ConfigError
from bridge.mavlink.autopilots import autopilot_for_heartbeat, is_armed
from bridge.mavlink.link import parse_url
from sitl.impair.config import ImpairConfig, parse_spec
from sitl.impair.proxy import ImpairProxy

Addr = tuple[str, int]
HOST = "127.0.0.1"


@dataclass(frozen=True)
class LinkImpairment:
    """What ``--impair-autopilot`` / ``--impair-peers`` asked for, in simulated seconds;
    None: that network is not impaired."""

    autopilot: ImpairConfig | None = None
    peers: ImpairConfig | None = None
    seed: int = 0

    @property
    def any(self) -> bool:
        return self.autopilot is not None or self.peers is not None


def impairment_from_args(args: Any, default_seed: int) -> LinkImpairment:
    """The flight's impairment options (an empty spec or ``none`` is no proxy)."""

    def spec(flag: str, text: str | None) -> ImpairConfig | None:
        if text is None:
            return None
        cfg = parse_spec(text, flag)
        return None if cfg.is_identity else cfg

    seed = getattr(args, "impair_seed", None)
    return LinkImpairment(
        autopilot=spec("--impair-autopilot", getattr(args, "impair_autopilot", None)),
        peers=spec("--impair-peers", getattr(args, "impair_peers", None)),
        seed=default_seed if seed is None else int(seed),
    )


def to_wall(cfg: ImpairConfig, speed: float) -> ImpairConfig:
    """``cfg`` with its durations turned from simulated into wall seconds at ``speed``."""
    return replace(
        cfg,
        delay_s=cfg.delay_s / speed,
        jitter_s=cfg.jitter_s / speed,
        reorder_max_s=cfg.reorder_max_s / speed,
    )


@dataclass(frozen=True)
class ProxySpec:
    """One proxy of the flight; ``up``/``down`` already in wall seconds."""

    name: str
    network: str  # "autopilot" | "peers"
    listen: Addr
    to: Addr
    up: ImpairConfig
    down: ImpairConfig
    seed: str


@dataclass(frozen=True)
class LinkPlan:
    """The bridges' addresses behind the proxies, and the proxies."""

    connects: tuple[str, ...]  # each bridge's autopilot URL
    peer_args: tuple[tuple[str, ...], ...]  # extra bridge arguments (``--peer`` ...)
    proxies: tuple[ProxySpec, ...]


def plan_links(
    imp: LinkImpairment,
    connects: Sequence[str],
    peer_listens: Sequence[str],
    speed: float,
    free_ports: Sequence[int],
) -> LinkPlan:
    """Pure: put a proxy on every impaired link. ``connects``: the bridges' autopilot URLs
    as planned (``udpin:HOST:PORT``, where the autopilot sends); ``peer_listens``: each
    bridge's ``HOST:PORT`` peer socket; ``free_ports``: at least ``2 n`` free UDP ports
    on loopback, taken in order (the bridges' new autopilot ports, then the peer
    proxies' ports)."""
    n = len(connects)
    ports = list(free_ports)
    if len(ports) < 2 * n:
        raise ValueError(f"plan_links needs {2 * n} free ports, got {len(ports)}")
    new_connects = list(connects)
    proxies: list[ProxySpec] = []
    if imp.autopilot is not None:
        wall = to_wall(imp.autopilot, speed)
        for i, url in enumerate(connects):
            link = parse_url(url)
            if link.kind != "udpin":
                raise ConfigError(
                    "--impair-autopilot",
                    url,
                    "the proxy sits on UDP links the autopilot sends to (udpin) only",
                    "fly the mock or PX4 SITL, or drop --impair-autopilot",
                )
            bridge_port = ports[i]
            new_connects[i] = f"udpin:{HOST}:{bridge_port}"
            proxies.append(
                ProxySpec(
                    f"autopilot{i}",
                    "autopilot",
                    (link.host, link.port),
                    (HOST, bridge_port),
                    wall,
                    wall,
                    f"{imp.seed}/autopilot{i}",
                )
            )
    peer_args: list[tuple[str, ...]] = [() for _ in range(n)]
    if imp.peers is not None:
        wall = to_wall(imp.peers, speed)
        fronts = ports[n : 2 * n]
        for i, listen in enumerate(peer_listens):
            host, _, port = listen.rpartition(":")
            proxies.append(
                ProxySpec(
                    f"peers{i}",
                    "peers",
                    (HOST, fronts[i]),
                    (host, int(port)),
                    wall,
                    ImpairConfig(),
                    f"{imp.seed}/peers{i}",
                )
            )
        for i in range(n):
            peer_args[i] = tuple(
                a for j in range(n) if j != i for a in ("--peer", f"{HOST}:{fronts[j]}")
            )
    return LinkPlan(tuple(new_connects), tuple(peer_args), tuple(proxies))


class Proxies:
    """The running proxies of one flight: ``async with Proxies(specs):`` binds and
    serves them; :meth:`summary` gives their counters per network."""

    def __init__(self, specs: Sequence[ProxySpec]) -> None:
        self.specs = tuple(specs)
        self.running: list[tuple[ProxySpec, ImpairProxy]] = []
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []

    async def __aenter__(self) -> Proxies:
        try:
            for spec in self.specs:
                proxy = await ImpairProxy.bind(spec.listen, spec.to, spec.up, spec.down, spec.seed)
                self.running.append((spec, proxy))
                self._tasks.append(asyncio.create_task(proxy.serve(self._stop), name=spec.name))
        except BaseException:
            await self.__aexit__(None, None, None)
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._stop.set()
        for t in self._tasks:
            with contextlib.suppress(Exception):
                async with asyncio.timeout(2.0):
                    await t
            t.cancel()
        for _, proxy in self.running:
            proxy.close()

    def summary(self, imp: LinkImpairment) -> dict[str, Any]:
        """Per impaired network: the spec (simulated s), the wall one, and the summed
        counters of its proxies per direction."""
        out: dict[str, Any] = {"seed": imp.seed}
        for network, cfg in (("autopilot", imp.autopilot), ("peers", imp.peers)):
            if cfg is None:
                continue
            mine = [(s, p) for s, p in self.running if s.network == network]
            dirs: dict[str, dict[str, int]] = {}
            for _, p in mine:
                for name, c in p.counters.items():
                    total = dirs.setdefault(name, {})
                    for k, v in c.as_dict().items():
                        total[k] = total.get(k, 0) + v
            out[network] = {
                "spec": cfg.spec(),
                "wall_spec": mine[0][0].up.spec() if mine else None,
                "proxies": len(mine),
                **dirs,
                "unroutable": sum(p.unroutable for _, p in mine),
            }
        return out


@dataclass
class ModeWatch:
    """Failsafes seen on the harness's (unimpaired) GCS stream: a vehicle that was in
    its autopilot's offboard mode (OFFBOARD / GUIDED) and then shows another mode, or
    disarmed, before the harness stops the flight. ``freeze()`` ends the watch (the end
    action's mode change is not a failsafe)."""

    events: list[str] = field(default_factory=list)
    _in_offboard: set[int] = field(default_factory=set)
    _frozen: bool = False

    def on_message(self, msg: Any, time_s: float | None = None) -> None:
        if self._frozen or msg.get_type() != "HEARTBEAT" or msg.get_srcComponent() != 1:
            return
        ap = autopilot_for_heartbeat(msg.autopilot)
        if ap is None:
            return
        sysid = msg.get_srcSystem()
        mode = ap.heartbeat_mode(msg)
        armed = is_armed(int(msg.base_mode))
        if mode == ap.offboard_mode and armed:
            self._in_offboard.add(sysid)
        elif sysid in self._in_offboard:
            self._in_offboard.discard(sysid)
            self.events.append(
                f"vehicle {sysid}: {ap.offboard_mode} -> {mode}{'' if armed else ' (disarmed)'}"
            )

    def freeze(self) -> None:
        self._frozen = True
