"""`nf-sitl sweep --workers K` and `--scheduler ADDRESS`: the serial run's records, bit for bit."""

from __future__ import annotations

import io
import socket
import sys
from collections.abc import Iterator

import pytest

from bridge.errors import ConfigError
from bridge.guidance import MissionConfig
from sitl import cli, parallel, sweep
from sitl.batch import simulate
from sitl.ports import free_udp_ports, port_free

# Four seeds (every batch splits, and --chunk 1 gives one task a seed) and 30 s: enough
# for records that differ from run to run in every float; the test sweeps eight times,
# which at 6 seeds and 60 s took over its 120 s under a loaded CI machine.
SEEDS = 4
SMALL = ["--vehicles", "3,5", "--seeds", f"0:{SEEDS}", "--duration", "30"]

# One Dask cluster for the module, on one xdist worker.
pytestmark = pytest.mark.xdist_group("sweep-parallel")


def run_sweep(*argv: str) -> str:
    args = cli.build_parser().parse_args(["sweep", *argv])
    out = io.StringIO()
    assert sweep.run(args, out=out) == 0
    return out.getvalue()


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    distributed = pytest.importorskip("dask.distributed")
    # The scheduler's HTTP server binds its dashboard address even with the dashboard
    # off (None means the default, port 8787): two suites at once met there. Port 0
    # lets the OS choose.
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0"
    ) as cluster:
        yield cluster.scheduler_address


def test_a_run_does_not_depend_on_its_batch_mates() -> None:
    cfg = MissionConfig()
    whole = simulate("nf", 3, range(4), cfg, 20.0, dynamics="px4-sih")
    apart = [simulate("nf", 3, [s], cfg, 20.0, dynamics="px4-sih") for s in (2, 0, 3, 1)]
    by_seed = {r["seed"]: r for res in apart for r in res.records()}
    assert whole.records() == [by_seed[s] for s in range(4)]


def test_plan_splits_every_batch_in_seed_order_and_never_splits_when_told() -> None:
    tasks = parallel.plan(["nf", "fim"], [3, 5], list(range(7)), chunks=3)
    assert [(t.batch, t.part) for t in tasks][:3] == [(0, 0), (0, 1), (0, 2)]
    assert [t.seeds for t in tasks if t.batch == 3] == [(0, 1), (2, 3, 4), (5, 6)]
    assert [(t.method, t.n) for t in tasks[::3]] == [("nf", 3), ("nf", 5), ("fim", 3), ("fim", 5)]
    whole = parallel.plan(["nf"], [3], list(range(7)), chunks=3, split=False)
    assert [t.seeds for t in whole] == [tuple(range(7))]


def test_batches_are_cut_only_as_far_as_the_workers_need_and_the_costliest_go_first() -> None:
    assert parallel.chunks_per_batch(1, 1) == 1
    assert parallel.chunks_per_batch(2, 1) == 2  # one batch: one half per worker
    assert parallel.chunks_per_batch(2, 8) == 1  # a table sweep: every batch whole
    assert parallel.chunks_per_batch(8, 3) == 3
    with pytest.raises(ConfigError):
        parallel.chunks_per_batch(0, 3)
    tasks = parallel.plan(["nf", "fim"], [3, 8, 5], list(range(4)), chunks=1)
    order = [(t.method, t.n) for t in parallel.largest_first(tasks)]
    assert order == [("nf", 8), ("fim", 8), ("nf", 5), ("fim", 5), ("nf", 3), ("fim", 3)]


@pytest.mark.parametrize(("dynamics", "methods"), [("integrator", "nf,fim"), ("px4-sih", "nf")])
def test_workers_and_dask_give_the_serial_records(
    dynamics: str, methods: str, scheduler: str
) -> None:
    argv = [*SMALL, "--method", methods, "--dynamics", dynamics, "--json"]
    serial = run_sweep(*argv)
    assert len(serial.splitlines()) == len(methods.split(",")) * 2 * SEEDS
    assert run_sweep(*argv, "--workers", "2") == serial
    assert run_sweep(*argv, "--workers", "2", "--chunk", "1") == serial
    assert run_sweep(*argv, "--scheduler", scheduler) == serial


def test_the_summary_table_is_the_serial_one(scheduler: str) -> None:
    serial = run_sweep(*SMALL, "--dynamics", "px4-sih")
    assert "nf-sitl sweep" in serial
    assert run_sweep(*SMALL, "--dynamics", "px4-sih", "--workers", "2") == serial
    assert run_sweep(*SMALL, "--dynamics", "px4-sih", "--scheduler", scheduler) == serial


@pytest.mark.parametrize(
    "case",
    [["--dynamics", "px4-sih"], ["--target-velocity", "1,0.5", "--target-turn-rate", "3"]],
    ids=["fixed-px4-sih", "turning"],
)
def test_estimate_batches_split_and_give_the_serial_records(
    case: list[str], scheduler: str
) -> None:
    # Each run's target filter is its own (bridge.estimation.team_filter), so a batch
    # split a seed a task gives the serial records and table, bit for bit.
    argv = ["--vehicles", "2,3", "--seeds", "0:3", "--duration", "30", "--estimate", *case]
    serial = run_sweep(*argv, "--json")
    assert '"target_error_m"' in serial
    assert run_sweep(*argv, "--json", "--workers", "2", "--chunk", "1") == serial
    assert run_sweep(*argv, "--json", "--scheduler", scheduler) == serial
    table = run_sweep(*argv)
    assert "pcrlb" in table.lower()
    assert run_sweep(*argv, "--workers", "2", "--chunk", "1") == table


def _free_port() -> int:
    """A TCP port nothing listens on: leased below the ephemeral range (sitl.ports), so
    neither a socket bound to port 0 nor another process of the project takes it."""
    for port in free_udp_ports(8):
        if port_free(port, socket.SOCK_STREAM):
            return port
    raise AssertionError("no free TCP port among 8 leased ones")


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--workers", "0"], "--workers='0': must be >= 1"),
        (["--workers", "two"], "--workers='two': not a whole number"),
        (["--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"], "cannot be combined"),
        (["--chunk", "0"], "--chunk=0: must be >= 1"),
        (["--scheduler", "tcp://127.0.0.1:PORT", "--connect-timeout", "1"], "dask scheduler"),
    ],
)
def test_bad_parallel_options_give_one_line(
    argv: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [a.replace("PORT", str(_free_port())) for a in argv]
    assert cli.main(["sweep", *SMALL, *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith("nf-sitl sweep: error: ")
    assert says.lower() in err.lower()


def test_a_missing_dask_names_the_flag_and_the_extra(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # import fails, as uninstalled
    assert cli.main(["sweep", *SMALL, "--scheduler", "tcp://127.0.0.1:8786"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "--scheduler" in err and "nf-tracking[cluster]" in err


def test_a_peer_that_accepts_and_says_nothing_times_out(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        port = silent.getsockname()[1]
        argv = ["--scheduler", f"tcp://127.0.0.1:{port}", "--connect-timeout", "1"]
        assert cli.main(["sweep", *SMALL, *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "no Dask scheduler answered within 1 s" in err
