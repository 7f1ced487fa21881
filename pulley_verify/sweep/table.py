"""The results table of a sweep, ``DIR/results.csv``: one row per case, appended and fsynced as results arrive.

Each row is one line written by one ``write`` call on a file opened for appending, then fsynced, so a sweep that is
killed loses at most the row being written; opening the table repairs what a kill can leave (a partial last line)
and drops duplicated case ids (never written by this module, but a hand-edited table may have them), by an atomic
rewrite. A lock file keeps two sweeps from writing to one table at once.
"""

from __future__ import annotations

import csv
import fcntl
import io
import json
import math
import os
from pathlib import Path
from typing import Any

from pulley_verify.errors import ConfigError
from pulley_verify.io import write_text

TABLE_FILE = "results.csv"
LOCK_FILE = ".sweep.lock"
#: Columns after the case's own parameters.
RESULT_COLUMNS = ("outcome", "reason", "reached", "collision_free", "min_clearance_m", "min_clearance_analytic_m",
                  "closest_body", "through_tunnels", "through_tunnels_in_the_way", "final_error_m", "status", "steps",
                  "faults", "qp_fallbacks",
                  "cable_length_min_m", "max_tilt_rad", "solve_ms_mean", "solve_ms_median", "solve_ms_p95",
                  "solve_ms_max", "over_budget_steps", "check", "verify_passed", "verify_failures", "max_step_defect",
                  "step_consistent", "min_tension_N", "taut", "run_s", "worker", "finished_utc")


#: Columns always read as text: a case id of 16 hex digits may look like a number ("1859189078220765", "12e4...").
TEXT_COLUMNS = ("case_id", "outcome", "reason", "closest_body", "status", "check", "verify_failures", "worker",
                "finished_utc")


def table_columns(axes: list[str]) -> list[str]:
    """The header of a sweep over ``axes``: case id and index, the axes, the seed, then `RESULT_COLUMNS`."""
    return ["case_id", "case", *axes, "seed", *RESULT_COLUMNS]


def format_cell(value: Any) -> str:
    """A value as a CSV cell: "" for None, true/false, shortest round-trip floats, JSON for lists, text on one
    line."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    if isinstance(value, list | tuple | dict):
        return json.dumps(value)
    return " ".join(str(value).splitlines())  # a row is one line of the file


def parse_cell(text: str) -> Any:
    """Inverse of `format_cell` (numbers, booleans, JSON lists; anything else stays a string; "" is None)."""
    if text == "":
        return None
    if text in ("true", "false"):
        return text == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    if text[0] in "[{":
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            return text
    return text


def read_rows(path: str | Path) -> list[dict[str, Any]]:
    """The complete rows of a results table, cells parsed (`TEXT_COLUMNS` kept as text; a partial last line and
    malformed rows skipped)."""
    header, rows, _ = _read(Path(path))
    return [{k: (v if k in TEXT_COLUMNS else parse_cell(v)) for k, v in zip(header, row, strict=True)}
            for row in rows]


def _read(path: Path) -> tuple[list[str], list[list[str]], bool]:
    """(header, rows, needs_rewrite): complete, well-formed rows with the first of each case id."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return [], [], False
    text = raw.decode("utf-8", errors="replace")
    complete, _, tail = text.rpartition("\n")
    dirty = bool(tail)  # a line without its newline: the write a kill interrupted
    lines = complete.split("\n") if complete else []
    if not lines:
        return [], [], dirty
    header = next(csv.reader([lines[0]]))
    rows, seen = [], set()
    for line in lines[1:]:
        fields = next(csv.reader([line]), [])
        if len(fields) != len(header) or not fields[0] or fields[0] in seen:
            dirty = True
            continue
        seen.add(fields[0])
        rows.append(fields)
    return header, rows, dirty


def _line(values: list[str]) -> str:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerow(values)
    return buffer.getvalue()


class ResultsTable:
    """``with ResultsTable(folder, columns) as table: table.append(row)``; ``table.ids`` holds the cases done."""

    def __init__(self, folder: str | Path, columns: list[str]) -> None:
        self.folder = Path(folder)
        self.path = self.folder / TABLE_FILE
        self.requested_columns = list(columns)
        self.columns: list[str] = list(columns)
        self.ids: set[str] = set()
        self.repaired = False
        self._fd: int | None = None
        self._lock: int | None = None

    def __enter__(self) -> ResultsTable:
        self.folder.mkdir(parents=True, exist_ok=True)
        self._lock = os.open(self.folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._lock)
            self._lock = None
            raise ConfigError("another sweep is writing to this folder", key="--out", value=str(self.folder)) from None
        header, rows, dirty = _read(self.path)
        self.columns = self.requested_columns + [c for c in header if c not in self.requested_columns]
        if dirty or header != self.columns:
            self._rewrite(header, rows)
            self.repaired = dirty
        self.ids = {row[0] for row in rows}
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if self._lock is not None:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            os.close(self._lock)
            self._lock = None

    def _rewrite(self, header: list[str], rows: list[list[str]]) -> None:
        """Atomic rewrite with `columns` (cells moved by name; new columns empty)."""
        index = {name: i for i, name in enumerate(header)}
        body = [[row[index[c]] if c in index else "" for c in self.columns] for row in rows]
        write_text(self.path, "".join(_line(values) for values in [self.columns, *body]))

    def append(self, row: dict[str, Any]) -> None:
        """Write one case's row (one line, one write, fsynced); a case id already in the table is an error."""
        case_id = row["case_id"]
        if case_id in self.ids:
            raise ValueError(f"case {case_id} is already in {self.path}")
        unknown = set(row) - set(self.columns)
        if unknown:
            raise ValueError(f"row has columns not in the table: {sorted(unknown)}")
        data = _line([format_cell(row.get(c)) for c in self.columns]).encode("utf-8")
        written = os.write(self._fd, data)
        if written != len(data):  # a short write to a regular file: the disk is full
            raise OSError(f"short write to {self.path} ({written} of {len(data)} bytes)")
        os.fsync(self._fd)
        self.ids.add(case_id)

    def drop(self, case_ids: set[str]) -> int:
        """Remove the rows of ``case_ids`` (atomic rewrite); returns how many were removed."""
        header, rows, _ = _read(self.path)
        kept = [row for row in rows if row[0] not in case_ids]
        removed = len(rows) - len(kept)
        if removed:
            os.close(self._fd)
            self._rewrite(header, kept)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
            self.ids -= case_ids
        return removed
