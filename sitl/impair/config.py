"""Impairment settings for one direction of a link: a frozen dataclass, validated on
construction, built from a compact spec string (``--up``/``--down``) or a TOML table.

Spec grammar (whitespace around items is ignored; an empty spec or ``none`` is no
impairment)::

    spec     := "" | "none" | item ("," item)*
    item     := key "=" value
    prob     := FLOAT in [0, 1] | FLOAT "%"          e.g. 0.2 or 20%
    duration := FLOAT ["s" | "ms"]                   seconds unless "ms"; e.g. 0.05 or 50ms

    loss=prob            independent random loss per datagram
    burst=P_GB:P_BG[:LOSS_BAD[:LOSS_GOOD]]
                         Gilbert-Elliott bursts: per datagram the state goes good->bad
                         with P_GB and bad->good with P_BG; a datagram is lost with
                         LOSS_BAD (default 1) in the bad state, LOSS_GOOD (default 0) in
                         the good one. Mean burst length 1/P_BG datagrams, long-run share
                         of datagrams in the bad state P_GB / (P_GB + P_BG).
    delay=duration       base one-way delay
    jitter=duration      delay spread: uniform on [delay - jitter, delay + jitter], or with
    dist=uniform|normal  normal, N(delay, jitter) clipped to +-3 jitter; never below 0
    dup=prob             send a second copy (with its own delay draw)
    reorder=prob         hold a datagram back until the next one has gone out (an explicit
    reorder_max=duration swap); released after reorder_max (default 0.5 s) if none comes
    corrupt=prob         corrupt one byte of the datagram
    corrupt_mode=bit|byte  flip one random bit (default), or set one byte to another value
    corrupt_where=any|payload  any byte (default), or only outside the MAVLink headers
                         (payload, CRC, signature); a datagram that is not whole MAVLink
                         frames is corrupted anywhere

Example: ``loss=0.2,delay=0.1,jitter=0.05,dup=0.01,reorder=0.02,corrupt=0.001,burst=0.05:0.5``.

The TOML table uses the dataclass field names (``loss``, ``delay_s``, ``burst_p_gb`` ...).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from bridge.errors import ConfigError

JITTER_DISTS = ("uniform", "normal")
CORRUPT_MODES = ("bit", "byte")
CORRUPT_WHERE = ("any", "payload")


@dataclass(frozen=True)
class ImpairConfig:
    """One direction's impairment. Probabilities are per datagram, durations in seconds."""

    loss: float = 0.0
    burst_p_gb: float = 0.0  # 0: no bursts (the chain never leaves the good state)
    burst_p_bg: float = 1.0
    burst_loss_bad: float = 1.0
    burst_loss_good: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    jitter_dist: str = "uniform"
    dup: float = 0.0
    reorder: float = 0.0
    reorder_max_s: float = 0.5
    corrupt: float = 0.0
    corrupt_mode: str = "bit"
    corrupt_where: str = "any"

    def __post_init__(self) -> None:
        for name in ("loss", "burst_p_gb", "burst_loss_bad", "burst_loss_good", "dup",
                     "reorder", "corrupt"):  # fmt: skip
            _check_prob(name, getattr(self, name))
        _check_prob("burst_p_bg", self.burst_p_bg)
        if self.burst_p_gb > 0 and self.burst_p_bg == 0:
            raise ConfigError("burst_p_bg", 0.0, "the bad state would never end", "give P_BG > 0")
        for name in ("delay_s", "jitter_s", "reorder_max_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ConfigError(name, v, "not a finite number of seconds", "e.g. 0.05")
            if v < 0:
                raise ConfigError(name, v, "negative", "give a duration >= 0")
        _check_choice("jitter_dist", self.jitter_dist, JITTER_DISTS)
        _check_choice("corrupt_mode", self.corrupt_mode, CORRUPT_MODES)
        _check_choice("corrupt_where", self.corrupt_where, CORRUPT_WHERE)

    @property
    def is_identity(self) -> bool:
        return self == ImpairConfig()

    def spec(self) -> str:
        """This configuration in the spec grammar (``parse_spec(c.spec()) == c``)."""
        d = ImpairConfig()
        out = []
        for key, name in SPEC_KEYS.items():
            v = getattr(self, name)
            if v != getattr(d, name):
                out.append(f"{key}={v!r}" if isinstance(v, float) else f"{key}={v}")
        if self.burst_p_gb > 0:
            out.append(
                f"burst={self.burst_p_gb!r}:{self.burst_p_bg!r}:"
                f"{self.burst_loss_bad!r}:{self.burst_loss_good!r}"
            )
        return ",".join(out) or "none"


def _check_prob(name: str, v: Any) -> None:
    if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
        raise ConfigError(name, v, "not a probability", "give a number in [0, 1], e.g. 0.05")
    if not 0.0 <= v <= 1.0:
        raise ConfigError(name, v, "outside [0, 1]", "give a probability, e.g. 0.05 or 5%")


def _check_choice(name: str, v: Any, choices: tuple[str, ...]) -> None:
    if v not in choices:
        raise ConfigError(name, v, "unknown choice", "one of " + ", ".join(choices))


# spec key -> field (burst is special: four fields in one value)
SPEC_KEYS = {
    "loss": "loss",
    "delay": "delay_s",
    "jitter": "jitter_s",
    "dist": "jitter_dist",
    "dup": "dup",
    "reorder": "reorder",
    "reorder_max": "reorder_max_s",
    "corrupt": "corrupt",
    "corrupt_mode": "corrupt_mode",
    "corrupt_where": "corrupt_where",
}
_FLOAT_FIELDS = {f.name for f in fields(ImpairConfig) if f.type in ("float", float)}
_PROB_KEYS = {"loss", "dup", "reorder", "corrupt"}
_DURATION_KEYS = {"delay", "jitter", "reorder_max"}


def _prob(where: str, text: str) -> float:
    t = text.strip()
    try:
        return float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    except ValueError:
        raise ConfigError(where, text, "not a probability", "e.g. 0.2 or 20%") from None


def _duration(where: str, text: str) -> float:
    t = text.strip().lower()
    scale = 1.0
    if t.endswith("ms"):
        t, scale = t[:-2], 1e-3
    elif t.endswith("s"):
        t = t[:-1]
    try:
        return float(t) * scale
    except ValueError:
        raise ConfigError(
            where, text, "not a duration", "seconds, e.g. 0.05, 0.05s or 50ms"
        ) from None


def parse_spec(spec: str, where: str = "spec") -> ImpairConfig:
    """An :class:`ImpairConfig` from the grammar in this module's docstring.

    ``where`` prefixes the field in errors (e.g. ``--up``), so the message names the flag.
    """
    text = spec.strip()
    if text.lower() in ("", "none"):
        return ImpairConfig()
    values: dict[str, Any] = {}
    seen: set[str] = set()
    for item in text.split(","):
        key, sep, value = item.strip().partition("=")
        key = key.strip().lower()
        field = f"{where} {key}"
        if not sep:
            raise ConfigError(where, item, "expected KEY=VALUE", "e.g. loss=0.2,delay=50ms")
        if key in seen:
            raise ConfigError(field, value, "given twice", "give each key once")
        seen.add(key)
        if key == "burst":
            parts = value.split(":")
            if not 2 <= len(parts) <= 4:
                raise ConfigError(field, value, "expected P_GB:P_BG[:LOSS_BAD[:LOSS_GOOD]]",
                                  "e.g. burst=0.05:0.5")  # fmt: skip
            names = ("burst_p_gb", "burst_p_bg", "burst_loss_bad", "burst_loss_good")
            for name, part in zip(names, parts, strict=False):
                values[name] = _prob(field, part)
        elif key in _PROB_KEYS:
            values[SPEC_KEYS[key]] = _prob(field, value)
        elif key in _DURATION_KEYS:
            values[SPEC_KEYS[key]] = _duration(field, value)
        elif key in SPEC_KEYS:
            values[SPEC_KEYS[key]] = value.strip().lower()
        else:
            keys = ", ".join([*SPEC_KEYS, "burst"])
            raise ConfigError(field, value, "unknown key", f"known keys: {keys}")
    as_written = {v: k for k, v in SPEC_KEYS.items()}
    as_written.update((f, "burst") for f in ("burst_p_gb", "burst_p_bg", "burst_loss_bad",
                                        "burst_loss_good"))  # fmt: skip
    return _build(values, where, as_written)


def from_table(table: Mapping[str, Any], where: str = "[impair]") -> ImpairConfig:
    """An :class:`ImpairConfig` from a TOML table keyed by the dataclass field names."""
    known = {f.name for f in fields(ImpairConfig)}
    for key in table:
        if key not in known:
            raise ConfigError(f"{where} {key}", table[key], "unknown key",
                              "known keys: " + ", ".join(sorted(known)))  # fmt: skip
    values = {k: float(v) if k in _FLOAT_FIELDS and isinstance(v, int) and not isinstance(v, bool)
              else v for k, v in table.items()}  # fmt: skip
    return _build(values, where)


def _build(
    values: dict[str, Any], where: str, names: Mapping[str, str] | None = None
) -> ImpairConfig:
    """Construct, naming a bad field as the user wrote it (``names``: field -> key)."""
    try:
        return ImpairConfig(**values)
    except ConfigError as exc:
        key = (names or {}).get(exc.field, exc.field)
        raise ConfigError(f"{where} {key}", exc.value, exc.problem, exc.fix) from None
