"""Sweeps on real Dask with real solvers: a scheduler and a worker started as separate processes on loopback, a
local cluster killed midway (SIGINT, SIGKILL) and rerun, and worker exceptions as failed rows."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
CLI = [sys.executable, "-m", "pulley_verify"]

#: 8 cases of about a second each (analytic check), so that a kill lands midway.
LONGER = """
    base = "fig4a.toml"
    check = "analytic"
    keep_runs = "none"
    [overrides]
    duration = 7.0
    [grid]
    "tunnels[0].gap" = [0.45, 0.5, 0.55, 0.6]
    "tunnels[0].length" = [1.5, 2.0]
"""


def _spec(tmp_path: Path, text: str, name: str) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def _rows(out: Path) -> list[dict]:
    with (out / "results.csv").open(encoding="utf-8", newline="") as handle:
        return list(csv.DictReader(handle))


def _row_count(out: Path) -> int:
    path = out / "results.csv"
    return max(0, len(path.read_bytes().split(b"\n")) - 2) if path.exists() else 0


def _stop(process: subprocess.Popen) -> None:
    """End a process started in its own session, and everything it started."""
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=20)


@pytest.fixture
def scheduler(tmp_path):
    """A Dask scheduler and a worker (2 processes of 1 thread), each started as its own process on 127.0.0.1; the
    scheduler's address (read from its scheduler file)."""
    folder = tmp_path / "dask"
    folder.mkdir()
    scheduler_file = folder / "scheduler.json"
    logs = [(folder / "scheduler.log").open("wb"), (folder / "worker.log").open("wb")]
    processes = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                                   "--no-dashboard", "--scheduler-file", str(scheduler_file)],
                                  stdout=logs[0], stderr=subprocess.STDOUT, start_new_session=True)]
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() or not scheduler_file.read_text(encoding="utf-8").strip():
            if time.monotonic() > deadline or processes[0].poll() is not None:
                raise RuntimeError("the scheduler did not start: " + (folder / "scheduler.log").read_text())
            time.sleep(0.1)
        time.sleep(0.2)  # the file is written whole, but give the scheduler a moment to listen
        address = json.loads(scheduler_file.read_text(encoding="utf-8"))["address"]
        processes.append(subprocess.Popen([str(BIN / "dask"), "worker", address, "--nworkers", "2", "--nthreads",
                                           "1", "--no-dashboard", "--local-directory", str(folder)],
                                          stdout=logs[1], stderr=subprocess.STDOUT, start_new_session=True))
        _workers(address, 2)  # both connected before the sweep counts them (a loaded machine starts them slowly)
        yield address
    finally:
        for process in reversed(processes):
            _stop(process)
        for log in logs:
            log.close()


def test_the_smoke_sweep_on_a_separate_scheduler_writes_one_row_per_case_and_a_rerun_computes_nothing(
        tmp_path, scheduler):
    from pulley_verify.sweep.spec import load_sweep, resolve_spec_path

    assert scheduler.startswith("tcp://127.0.0.1:")
    spec, out = resolve_spec_path("smoke"), tmp_path / "out"
    cases = load_sweep(spec).cases()
    first = subprocess.run([*CLI, "sweep", "smoke", "--out", str(out), "--scheduler", scheduler, "--quiet"],
                           capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr
    assert f"ran {len(cases)} case(s) now, 0 done before" in first.stdout and "2 worker(s)" in first.stdout
    rows = _rows(out)
    assert {r["case_id"] for r in rows} == {c.case_id for c in cases}
    assert len(rows) == len(cases) >= 8
    assert {r["check"] for r in rows} == {"verify"} and all(r["outcome"] for r in rows)
    assert all(r["min_clearance_m"] and r["min_tension_N"] and r["max_step_defect"] for r in rows)
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["rows"] == summary["cases"] == len(cases) and summary["missing"] == 0
    assert summary["invocation"]["ran"] == len(cases) and summary["invocation"]["address"] == scheduler
    for figure in ("feasibility.png", "success_vs_mismatch.png", "success_vs_noise.png", "solve_times.png"):
        assert (out / figure).read_bytes().startswith(b"\x89PNG")
    assert "| gap \\ length |" in (out / "summary.md").read_text(encoding="utf-8")
    # a kept run (every case that did not pass) is a run directory that `verify` reads (no runs/: every case passed)
    kept = {p.name for p in (out / "runs").iterdir()} if (out / "runs").is_dir() else set()
    assert kept == {r["case_id"] for r in rows if r["outcome"] != "passed"}
    if kept:
        run_dir = out / "runs" / sorted(kept)[0]
        assert {p.name for p in run_dir.iterdir()} >= {"scenario.toml", "trajectory.npz", "summary.json",
                                                       "verify.json"}
        verify = subprocess.run([*CLI, "verify", str(run_dir), "--quiet", "--json", str(tmp_path / "v.json")],
                                capture_output=True, text=True, timeout=300)
        assert verify.returncode in (0, 1), verify.stderr
    table = (out / "results.csv").read_bytes()
    # the second invocation finds every case in the table: nothing submitted, no cluster needed
    again = subprocess.run([*CLI, "sweep", "smoke", "--out", str(out), "--scheduler", "tcp://127.0.0.1:1",
                            "--quiet"], capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"ran 0 case(s) now, {len(cases)} done before" in again.stdout
    assert (out / "results.csv").read_bytes() == table
    assert json.loads((out / "summary.json").read_text(encoding="utf-8"))["invocation"]["ran"] == 0


def _start(spec: Path, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([*CLI, "sweep", str(spec), "--out", str(out), "--quiet", *extra], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_for_rows(process: subprocess.Popen, out: Path, at_least: int, timeout: float = 180.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        count = _row_count(out)
        if count >= at_least:
            return count
        if process.poll() is not None:
            raise AssertionError(f"the sweep ended early: {process.communicate()}")
        time.sleep(0.02)
    raise AssertionError(f"no {at_least} row(s) after {timeout} s")


def test_killing_a_sweep_midway_and_rerunning_it_gives_exactly_one_row_per_case(tmp_path):
    spec, out = _spec(tmp_path, LONGER, "longer"), tmp_path / "out"
    # Ctrl-C in a terminal: SIGINT to the whole process group; the sweep stops cleanly with exit 130
    process = _start(spec, out, "--workers", "1")
    _wait_for_rows(process, out, 1)
    os.killpg(process.pid, signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    after_interrupt = _rows(out)
    assert 1 <= len(after_interrupt) < 8
    assert json.loads((out / "summary.json").read_text(encoding="utf-8"))["invocation"]["interrupted"]
    # SIGKILL of the sweep and its workers, in the middle of the second invocation
    process = _start(spec, out, "--workers", "1")
    _wait_for_rows(process, out, len(after_interrupt) + 1)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait(timeout=60)
    after_kill = _rows(out)
    assert len(after_kill) < 8, "the sweep finished before it was killed"
    assert [r["case_id"] for r in after_kill[:len(after_interrupt)]] == [r["case_id"] for r in after_interrupt]
    # the third invocation runs only what is missing
    final = subprocess.run([*CLI, "sweep", str(spec), "--out", str(out), "--quiet", "--workers", "2"],
                           capture_output=True, text=True, timeout=300)
    assert final.returncode == 0, final.stderr
    assert f"ran {8 - len(after_kill)} case(s) now, {len(after_kill)} done before" in final.stdout
    rows = _rows(out)
    ids = [r["case_id"] for r in rows]
    assert len(rows) == 8 == len(set(ids))
    from pulley_verify.sweep.spec import load_sweep

    assert set(ids) == {c.case_id for c in load_sweep(spec).cases()}
    assert {(r["tunnels[0].gap"], r["tunnels[0].length"]) for r in rows} == {
        (g, length) for g in ("0.45", "0.5", "0.55", "0.6") for length in ("1.5", "2.0")}


def test_a_worker_exception_is_a_failed_row_and_retry_failed_runs_it_again(tmp_path, monkeypatch, capsys):
    from pulley_verify.cli import main

    spec = _spec(tmp_path, """
        base = "fig4a.toml"
        check = "analytic"
        [overrides]
        duration = 1.2
        "solver.codegen" = "always"
        [grid]
        "tunnels[0].gap" = [0.45, 0.6]
    """, "failing")
    out = tmp_path / "out"
    # the workers inherit a C compiler that fails and an empty cache: building each case's solver raises
    monkeypatch.setenv("CC", "/bin/false")
    monkeypatch.setenv("PULLEY_VERIFY_CACHE", str(tmp_path / "cache"))
    assert main(["sweep", str(spec), "--out", str(out), "--quiet", "--workers", "1"]) == 0
    rows = _rows(out)
    assert len(rows) == 2 and {r["outcome"] for r in rows} == {"failed"}
    assert all(r["reason"].startswith("CodegenError: false failed") for r in rows), rows[0]["reason"]
    assert not (out / "runs").exists()  # no run directory: no run started
    monkeypatch.delenv("CC")
    assert main(["sweep", str(spec), "--out", str(out), "--quiet", "--workers", "1"]) == 0
    assert "ran 0 case(s)" in capsys.readouterr().out  # a failed row is a result: not rerun by default
    assert main(["sweep", str(spec), "--out", str(out), "--quiet", "--workers", "1", "--retry-failed"]) == 0
    rows = _rows(out)
    assert len(rows) == 2 and "failed" not in {r["outcome"] for r in rows}


# --- fault paths: a worker killed mid-case, a worker without the package, the scheduler lost ----------------------

#: 6 short cases (analytic check), a few seconds each.
SHORT = """
    base = "fig4a.toml"
    check = "analytic"
    keep_runs = "none"
    [overrides]
    duration = 3.0
    [grid]
    "tunnels[0].gap" = [0.45, 0.5, 0.55, 0.6, 0.65, 0.7]
"""


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class Cluster:
    """Dask processes started by a test on 127.0.0.1, each in its own session, all stopped at the end."""

    def __init__(self, folder: Path) -> None:
        self.folder, self.processes, self.logs = folder, [], []
        folder.mkdir(exist_ok=True)

    def _popen(self, name: str, command: list[str], env: dict | None = None, cwd: Path | None = None
               ) -> subprocess.Popen:
        log = (self.folder / f"{name}.log").open("ab")
        self.logs.append(log)
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, env=env,
                                   cwd=cwd)
        self.processes.append(process)
        return process

    def scheduler(self, port: int) -> tuple[subprocess.Popen, str]:
        """A scheduler on ``port``; returns it and its address once its scheduler file is written."""
        scheduler_file = self.folder / f"scheduler-{port}.json"
        scheduler_file.unlink(missing_ok=True)
        process = self._popen("scheduler", [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port",
                                            str(port), "--no-dashboard", "--scheduler-file", str(scheduler_file)])
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() or not scheduler_file.read_text(encoding="utf-8").strip():
            if time.monotonic() > deadline or process.poll() is not None:
                raise RuntimeError("the scheduler did not start: " + (self.folder / "scheduler.log").read_text())
            time.sleep(0.05)
        return process, json.loads(scheduler_file.read_text(encoding="utf-8"))["address"]

    def worker(self, address: str, name: str, *, python: list[str] | None = None, env: dict | None = None,
               nanny: bool = True, cwd: Path | None = None) -> subprocess.Popen:
        """One worker process of 1 thread (under a nanny that restarts it, unless ``nanny`` is False)."""
        command = [*(python or [sys.executable]), "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                   "--name", name, "--no-dashboard", "--local-directory", str(self.folder)]
        return self._popen(f"worker-{name}", [*command, "--nanny" if nanny else "--no-nanny"], env, cwd)

    def close(self) -> None:
        for process in reversed(self.processes):
            _stop(process)
        for log in self.logs:
            log.close()


@pytest.fixture
def cluster(tmp_path):
    processes = Cluster(tmp_path / "dask")
    yield processes
    processes.close()


def _workers(address: str, count: int) -> dict[str, dict]:
    """Wait until ``count`` workers are connected to the scheduler at ``address``; address -> name and pid."""
    from dask.distributed import Client

    with Client(address, timeout="30s", set_as_default=False) as client:
        client.wait_for_workers(count, timeout=120)
        info = client.scheduler_info(n_workers=-1)["workers"]
        return {worker: {"name": str(data["name"]), "pid": data.get("pid")} for worker, data in info.items()}


def _worker_pids(address: str) -> dict[str, int]:
    """Worker address -> the process id that runs its tasks (asked of each worker)."""
    from dask.distributed import Client

    with Client(address, timeout="30s", set_as_default=False) as client:
        return client.run(os.getpid)


def _check_complete(out: Path, spec: Path) -> list[dict]:
    """Every case of ``spec`` has exactly one row in the table."""
    from pulley_verify.sweep.spec import load_sweep

    rows = _rows(out)
    ids = [r["case_id"] for r in rows]
    assert len(ids) == len(set(ids)), "a row is doubled"
    assert set(ids) == {c.case_id for c in load_sweep(spec).cases()}, "a row is lost"
    return rows


def test_a_worker_killed_mid_case_loses_and_doubles_no_row(tmp_path, cluster):
    spec, out = _spec(tmp_path, SHORT, "short"), tmp_path / "out"
    _, address = cluster.scheduler(_free_port())
    cluster.worker(address, "a")
    cluster.worker(address, "b")
    _workers(address, 2)
    pids = _worker_pids(address)
    process = _start(spec, out, "--scheduler", address)
    _wait_for_rows(process, out, 1)
    # The worker that wrote the first row has just begun its next case (four are not started yet), which lasts a
    # whole case; the other worker may finish its first case at any moment, so killing it would race.
    first = _rows(out)
    victim = int(first[0]["worker"].rsplit(":", 1)[1])
    assert victim in pids.values(), (victim, pids)
    done_by_victim = {r["case_id"] for r in first if r["worker"].endswith(f":{victim}")}
    os.kill(victim, signal.SIGKILL)  # the process running the case, not its nanny (which starts a new one)
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 0, stderr
    rows = _check_complete(out, spec)
    # it finished nothing after it was killed
    assert {r["case_id"] for r in rows if r["worker"].endswith(f":{victim}")} == done_by_victim
    # the killed case was run again by another worker (or, after repeated deaths, recorded failed by name)
    rerun = [r for r in rows if r["outcome"] == "failed"]
    assert all("KilledWorker" in r["reason"] for r in rerun), rerun
    assert "ran 6 case(s) now, 0 done before" in stdout


def test_a_worker_that_cannot_import_the_package_is_named_with_exit_2(tmp_path, cluster):
    import sysconfig

    spec, out = _spec(tmp_path, SHORT, "short"), tmp_path / "out"
    _, address = cluster.scheduler(_free_port())
    cluster.worker(address, "good")
    # a Python with dask but without pulley_verify: no site processing (so no editable install), the environment's
    # packages on its path as plain folders, started outside the checkout (`-m` puts the working directory first)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = sysconfig.get_paths()["purelib"]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    cluster.worker(address, "broken", python=[sys.executable, "-S"], env=env, nanny=False, cwd=elsewhere)
    workers = _workers(address, 2)
    (broken,) = [w for w, data in workers.items() if data["name"] == "broken"]
    result = subprocess.run([*CLI, "sweep", str(spec), "--out", str(out), "--scheduler", address, "--quiet"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 2, result.stderr
    err = result.stderr.strip().splitlines()
    assert len(err) == 2 and err[0].startswith("sweep short: 6 cases"), err  # the sweep's first line, then one
    assert err[1].startswith("pulley-verify: error: ") and f"worker {broken} cannot import pulley_verify" in err[1]
    assert "install the package on every worker" in err[1] and "Traceback" not in result.stderr
    assert not out.exists()


def test_the_scheduler_lost_mid_sweep_is_exit_1_and_the_same_command_completes_the_table(tmp_path, cluster):
    spec, out = _spec(tmp_path, SHORT, "short"), tmp_path / "out"
    port = _free_port()
    scheduler, address = cluster.scheduler(port)
    cluster.worker(address, "a")
    _workers(address, 1)
    command = [*CLI, "sweep", str(spec), "--out", str(out), "--scheduler", address, "--quiet"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True)
    _wait_for_rows(process, out, 1)
    os.killpg(scheduler.pid, signal.SIGKILL)
    _, stderr = process.communicate(timeout=300)
    assert process.returncode == 1, stderr
    assert "came back without a result (the Dask scheduler at" in stderr, stderr
    assert "rerun the same command to complete the table" in stderr, stderr
    assert "Traceback" not in stderr and len(stderr.strip().splitlines()) == 2, stderr
    first = _rows(out)
    assert 1 <= len(first) < 6 and len({r["case_id"] for r in first}) == len(first)
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["missing"] == 6 - len(first) and summary["invocation"]["lost"] >= 1
    # the scheduler back at the same address: the same command runs only what is missing
    cluster.scheduler(port)
    cluster.worker(address, "b")
    _workers(address, 1)
    again = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"ran {6 - len(first)} case(s) now, {len(first)} done before" in again.stdout
    rows = _check_complete(out, spec)
    assert [r["case_id"] for r in rows[:len(first)]] == [r["case_id"] for r in first]
