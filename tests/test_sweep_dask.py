"""Sweeps on real Dask with real solvers: a scheduler and a worker started as separate processes on loopback, a
local cluster killed midway (SIGINT, SIGKILL) and rerun, and worker exceptions as failed rows."""

from __future__ import annotations

import csv
import json
import os
import signal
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
