"""docs/bridge.md's table of bad configurations is what the commands really print.

Each row's command runs as a process from the repository's root; it must exit 2 and end
its stderr with the row's message, and print nothing else but argparse's usage lines.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
ROW = re.compile(r"^\| (?P<what>[^|]+) \| `(?P<cmd>[^`]+)` \| `(?P<msg>.+)` \|$")


def _rows() -> list[tuple[str, str, str]]:
    text = (ROOT / "docs" / "bridge.md").read_text()
    block = text.split("<!-- BAD-CONFIG:BEGIN -->", 1)[1].split("<!-- BAD-CONFIG:END -->", 1)[0]
    rows = [m.groups() for line in block.splitlines() if (m := ROW.match(line))]
    assert len(rows) >= 20, "the table lost its rows"
    return [(w.strip(), c, msg) for w, c, msg in rows]


@pytest.mark.parametrize(("what", "cmd", "message"), _rows(), ids=[r[0] for r in _rows()])
def test_the_documented_message_is_printed(what: str, cmd: str, message: str) -> None:
    argv = shlex.split(cmd)
    argv[0] = str(BIN / argv[0])
    if argv[1:2] == ["fly"]:
        argv += ["--dry-run", "--out", "/nonexistent-dir/never-written.mcap"]
    p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, (what, p.returncode, p.stderr[-2000:])
    lines = p.stderr.strip().splitlines()
    assert lines[-1] == message, what
    assert len(lines) == 1 or lines[0].startswith("usage:"), p.stderr
