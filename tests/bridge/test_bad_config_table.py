"""docs/bridge.md's table of bad configurations is what the commands really print.

Each row's command runs through its entry point (``bridge.cli.main``, ``sitl.cli.main``)
in this process, from the repository's root, as the console script would run it: it must
exit 2 and end stderr with the row's message, printing nothing else but argparse's usage
lines. (In-process, not 28 interpreter start-ups: those, beside a flight test on the
other worker, starved it of CPU.)
"""

from __future__ import annotations

import re
import shlex
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest

from bridge import cli as bridge_cli
from sitl import cli as sitl_cli

ROOT = Path(__file__).resolve().parents[2]
ROW = re.compile(r"^\| (?P<what>[^|]+) \| `(?P<cmd>[^`]+)` \| `(?P<msg>.+)` \|$")
MAINS: dict[str, Callable[[Sequence[str] | None], int]] = {
    "nf-bridge": bridge_cli.main,
    "nf-sitl": sitl_cli.main,
}


def _rows() -> list[tuple[str, str, str]]:
    text = (ROOT / "docs" / "bridge.md").read_text()
    block = text.split("<!-- BAD-CONFIG:BEGIN -->", 1)[1].split("<!-- BAD-CONFIG:END -->", 1)[0]
    rows = [m.groups() for line in block.splitlines() if (m := ROW.match(line))]
    assert len(rows) >= 20, "the table lost its rows"
    return [(w.strip(), c, msg) for w, c, msg in rows]


@pytest.mark.parametrize(("what", "cmd", "message"), _rows(), ids=[r[0] for r in _rows()])
def test_the_documented_message_is_printed(
    what: str,
    cmd: str,
    message: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(ROOT)
    program, *argv = shlex.split(cmd)
    if argv[:1] == ["fly"]:
        argv += ["--dry-run", "--out", "/nonexistent-dir/never-written.mcap"]
    monkeypatch.setattr("sys.argv", [program, *argv])  # argparse names the program from it
    try:
        code = MAINS[program](argv)
    except SystemExit as exc:  # argparse's own errors
        code = int(exc.code or 0)
    err = capsys.readouterr().err
    assert code == 2, (what, code, err[-2000:])
    lines = err.strip().splitlines()
    assert lines[-1] == message, what
    assert len(lines) == 1 or lines[0].startswith("usage:"), err
