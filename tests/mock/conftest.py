"""Fixtures for the mock-autopilot tests (helpers in mock_helpers.py)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
from mock_helpers import Client, MockProcess


@pytest.fixture
def mock_process() -> Iterator[Callable[..., MockProcess]]:
    started: list[MockProcess] = []

    def start(*args: str) -> MockProcess:
        mp = MockProcess(list(args))
        started.append(mp)
        return mp

    yield start
    for mp in started:
        mp.stop()
        if mp.proc.stdout:
            mp.proc.stdout.close()
        if mp.proc.stderr:
            mp.proc.stderr.close()


@pytest.fixture
def client_factory() -> Iterator[Callable[..., Client]]:
    made: list[Client] = []

    def make(port: int, **kw: Any) -> Client:
        c = Client(port, **kw)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()
