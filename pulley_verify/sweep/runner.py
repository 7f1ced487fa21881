"""Running a sweep on Dask: the cases a results table lacks, on a `LocalCluster` or an existing scheduler.

Rows stream into ``DIR/results.csv`` as results arrive (`pulley_verify.sweep.table`), so an interrupted sweep keeps
every finished case and the next invocation runs only the missing ones. The first Ctrl-C stops after the results
in hand are written (pending tasks cancelled, exit 130); a second one stops at once (the table is still intact).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from pulley_verify.errors import ConfigError
from pulley_verify.interrupt import DeferredInterrupt
from pulley_verify.io import write_bytes, write_text
from pulley_verify.sweep.evaluate import CaseResult, failed_row, run_case
from pulley_verify.sweep.outcomes import OUTCOMES
from pulley_verify.sweep.spec import Case, SweepSpec
from pulley_verify.sweep.table import TABLE_FILE, ResultsTable, read_rows, table_columns

#: Seconds to wait for a scheduler to answer and for its first worker.
CONNECT_TIMEOUT_S = 20.0
WORKER_TIMEOUT_S = 60.0
#: Seconds between checks for results (and for Ctrl-C) while none arrives.
POLL_S = 0.1


@dataclass
class SweepRun:
    """What one invocation did (the table itself is the result)."""

    total: int  #: cases of the sweep
    done_before: int  #: cases the table already had
    ran: int = 0  #: rows written by this invocation
    outcomes: dict[str, int] = field(default_factory=dict)  #: of the rows written by this invocation
    lost: int = 0  #: cases submitted that came back with no row (cancelled: scheduler gone, interrupted)
    interrupted: bool = False
    wall_s: float = 0.0  #: from the first submission to the last result
    workers: int = 0
    address: str = ""
    repaired: bool = False  #: the table had a partial last line or duplicate rows, rewritten
    scheduler_lost: bool = False  #: the connection to the scheduler broke before every result came back

    @property
    def complete(self) -> bool:
        return self.done_before + self.ran == self.total

    @property
    def runs_per_minute(self) -> float | None:
        return 60.0 * self.ran / self.wall_s if self.ran and self.wall_s > 0 else None

    def to_dict(self) -> dict:
        return {"total": self.total, "done_before": self.done_before, "ran": self.ran, "outcomes": self.outcomes,
                "lost": self.lost, "interrupted": self.interrupted, "wall_s": self.wall_s,
                "runs_per_minute": self.runs_per_minute, "workers": self.workers, "address": self.address,
                "repaired_table": self.repaired, "scheduler_lost": self.scheduler_lost}


def _probe() -> str:
    """Runs on every worker before any case: the package must import there."""
    import pulley_verify
    import pulley_verify.mpc  # the closed loop's dependencies: CasADi, the QP solvers

    return pulley_verify.__version__


def connect(scheduler: str | None, scheduler_file: Path | None, workers: int | None, n_tasks: int):
    """(client, cluster or None): an existing scheduler, else a `LocalCluster` of processes with 1 thread each.

    Bad addresses, a scheduler without workers, or workers without this package are `ConfigError`s.
    """
    from dask.distributed import Client, LocalCluster

    if scheduler is not None or scheduler_file is not None:
        key, value = ("--scheduler", scheduler) if scheduler is not None else ("--scheduler-file", str(scheduler_file))
        if workers is not None:
            raise ConfigError("applies to the local cluster only (the scheduler's workers run the cases)",
                              key="--workers", value=workers)
        if scheduler_file is not None and not Path(scheduler_file).is_file():
            raise ConfigError("file not found", key=key, value=value)
        try:
            client = Client(address=scheduler, scheduler_file=None if scheduler_file is None else str(scheduler_file),
                            timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError(f"cannot connect to a Dask scheduler ({type(exc).__name__}: {exc})".replace("\n", " "),
                              key=key, value=value) from None
        cluster = None
    else:
        if workers is not None and workers < 1:
            raise ConfigError("must be >= 1", key="--workers", value=workers)
        n = workers or max(1, min(os.cpu_count() or 1, n_tasks))
        with _workers_ignore_ctrl_c():
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster, set_as_default=False)
        key, value = "--workers", n
    try:
        client.wait_for_workers(1, timeout=WORKER_TIMEOUT_S)
        answers = client.run(_probe, on_error="return")
    except (OSError, TimeoutError) as exc:
        _close(client, cluster)
        raise ConfigError(f"no Dask worker answered within {WORKER_TIMEOUT_S:g} s ({type(exc).__name__})",
                          key=key, value=value) from None
    broken = {w: a for w, a in answers.items() if isinstance(a, BaseException)}
    if broken:
        _close(client, cluster)
        worker, error = next(iter(broken.items()))
        raise ConfigError(f"worker {worker} cannot import pulley_verify ({type(error).__name__}: {error}); install "
                          f"the package on every worker", key=key, value=value)
    return client, cluster


@contextlib.contextmanager
def _quiet_dask_logs():
    """Dask's own log records (tracebacks of a lost connection, ...) held back while a sweep runs: what went wrong
    reaches the user as the sweep's own one-line messages and failed rows."""
    import dask.distributed  # noqa: F401  (creates its loggers and sets their levels)

    names = ["distributed", *(n for n in logging.root.manager.loggerDict if n.startswith("distributed."))]
    loggers = [logging.getLogger(n) for n in names]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels, strict=True):
            logger.setLevel(level)


@contextlib.contextmanager
def _workers_ignore_ctrl_c():
    """SIGINT ignored while local workers are spawned, so they inherit that: a Ctrl-C in the terminal (sent to the
    whole process group) reaches only this process, which stops the sweep cleanly, not the workers mid-case."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _close(client, cluster) -> None:
    client.close()
    if cluster is not None:
        cluster.close()


def write_case_run(folder: Path, result: CaseResult) -> None:
    """A kept run's files (scenario.toml, trajectory.npz, summary.json, verify.json) as a run directory, each
    written atomically; `pulley-verify verify` reads it as it reads `plan --out`."""
    for name, data in result.files.items():
        write_bytes(folder / name, data)


def run_sweep(spec: SweepSpec, out: str | Path, *, scheduler: str | None = None, scheduler_file: Path | None = None,
              workers: int | None = None, progress: bool = True, retry_failed: bool = False,
              keep_runs: str | None = None, cases: list[Case] | None = None) -> SweepRun:
    """Run every case of ``spec`` that ``out/results.csv`` lacks; returns what this invocation did.

    All cases are built and validated first, and the scheduler is reached, before anything is written.
    """
    out = Path(out)
    cases = spec.cases() if cases is None else cases
    keep = keep_runs or spec.keep_runs
    before = {row["case_id"]: row for row in read_rows(out / TABLE_FILE)}
    retry = {c.case_id for c in cases if retry_failed and before.get(c.case_id, {}).get("outcome") == "failed"}
    todo = [c for c in cases if c.case_id not in before or c.case_id in retry]
    if not todo:
        run = SweepRun(total=len(cases), done_before=len(cases))
        with ResultsTable(out, table_columns(spec.axes)) as table:
            write_text(out / "sweep.toml", spec.source.read_text(encoding="utf-8"))
            run.repaired = table.repaired
        return run
    with _quiet_dask_logs():
        client, cluster = connect(scheduler, scheduler_file, workers, len(todo))
        try:
            with ResultsTable(out, table_columns(spec.axes)) as table:
                write_text(out / "sweep.toml", spec.source.read_text(encoding="utf-8"))
                table.drop(retry)
                todo = [c for c in cases if c.case_id not in table.ids]  # under the lock: exactly what is missing
                run = SweepRun(total=len(cases), done_before=len(cases) - len(todo), repaired=table.repaired,
                               workers=len(client.scheduler_info(n_workers=-1)["workers"]),
                               address=client.scheduler.address)
                _execute(client, todo, table, out, keep, run, progress, spec.name)
        finally:
            _close(client, cluster)
    return run


def _execute(client, todo: list[Case], table: ResultsTable, out: Path, keep: str, run: SweepRun, progress: bool,
             name: str) -> None:
    from dask.distributed import as_completed
    from distributed import KilledWorker

    counts = dict.fromkeys(OUTCOMES, 0)
    started = time.perf_counter()
    by_key = {}
    # earlier cases first: Dask runs higher priorities first
    futures = [client.submit(run_case, case, keep, pure=False, priority=len(todo) - i) for i, case in enumerate(todo)]
    for future, case in zip(futures, todo, strict=True):
        by_key[future.key] = (future, case)
    pending = as_completed(futures, loop=client.loop)
    del futures
    bar = tqdm(total=run.total, initial=run.done_before, desc=name, unit="case", disable=not progress,
               dynamic_ncols=True)
    with DeferredInterrupt() as interrupt:
        while not pending.is_empty():
            batch = pending.next_batch(block=False)
            if not batch:
                if interrupt.requested:
                    break
                time.sleep(POLL_S)
                continue
            for future in batch:
                _, case = by_key.pop(future.key)
                row, result = None, None
                if future.status == "finished":
                    result = future.result()
                    row = result.row
                elif future.status == "error" and not interrupt.requested:
                    error = future.exception()
                    what = "its worker died (KilledWorker)" if isinstance(error, KilledWorker) else "the task failed"
                    row = failed_row(case, f"{what}: {type(error).__name__}: {error}")
                future.release()
                if row is None:
                    run.lost += 1
                    continue
                table.append(row)
                if result is not None and result.files:
                    write_case_run(out / "runs" / case.case_id, result)
                run.ran += 1
                counts[row["outcome"]] += 1
                bar.set_postfix({k: v for k, v in counts.items() if v}, refresh=False)
                bar.update(1)
            run.wall_s = time.perf_counter() - started
            if interrupt.requested:
                break
        if interrupt.requested:
            run.interrupted = True
            run.lost += len(by_key)
            client.cancel([f for f, _ in by_key.values()])
    run.scheduler_lost = run.lost > 0 and not interrupt.requested and client.status != "running"
    bar.close()
    run.outcomes = {k: v for k, v in counts.items() if v}
