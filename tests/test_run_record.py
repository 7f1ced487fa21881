"""The run directory (`pulley_verify.run_record`): the typed records round-trip through JSON; files written before the
schema existed (the committed reports/runs/, a run directory without ``"schema"``) load; an unknown schema fails
with one line naming it, and the CLI exits 2."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pulley_verify.errors import ConfigError
from pulley_verify.mpc import plan
from pulley_verify.resources import data_dir
from pulley_verify.run_record import (
    SCHEMA,
    SUMMARY_FILE,
    TRAJECTORY_FILE,
    VERIFY_FILE,
    RunSummary,
    VerificationReport,
    load_run,
    read_verification,
)
from pulley_verify.scenario import load_scenario
from pulley_verify.verify.run import verify_run

#: run directories as `plan` and `verify` wrote them before the schema (version 1): the report's runs of round 1
REPORTS = Path(__file__).resolve().parent / "data" / "schema1"


@pytest.fixture(scope="module")
def short_run(tmp_path_factory, params):
    scenario = load_scenario(data_dir("ocp") / "fig4a.toml").replace(duration=1.2)
    out = tmp_path_factory.mktemp("record") / "fig4a"
    traj, summary = plan(scenario, out, params)
    return out, traj, summary


@pytest.mark.parametrize("name", ["fig4a", "fig4c_drake-hifi"])
def test_files_written_before_the_schema_read_as_records_with_the_same_keys(name):
    """tests/data/schema1/ was written by `plan` and `verify` before the schema (version 1): every key reads into the
    typed records, and writing them back gives the same JSON."""
    summary = json.loads((REPORTS / name / SUMMARY_FILE).read_text())
    verification = json.loads((REPORTS / name / VERIFY_FILE).read_text())
    assert "schema" not in summary and "schema" not in verification
    assert RunSummary.from_json(summary).to_json() == summary
    record = read_verification(REPORTS / name)
    assert isinstance(record, VerificationReport) and record.to_json() == verification
    assert list(record.to_json()) == list(verification)  # the key order too


def test_a_run_directory_round_trips_and_records_its_schema(short_run):
    out, traj, summary = short_run
    data = json.loads((out / SUMMARY_FILE).read_text())
    assert data["schema"] == SCHEMA
    run = load_run(out)
    assert run.schema == SCHEMA and run.summary.to_json() == summary.to_json()
    np.testing.assert_array_equal(run.trajectory.x_fine, traj.x_fine)
    assert run.trajectory.fault_messages == traj.fault_messages and run.trajectory.status == traj.status


@pytest.mark.parametrize("key", ["plate_backoff", "disturbance_estimate", "u_before"])
def test_an_optional_array_of_the_wrong_shape_is_named(short_run, tmp_path, key):
    """An optional array of trajectory.npz (the back-off, the disturbance estimate, the input held before u[0]) of
    the wrong shape fails `load_run` with an error naming the file, the key and the shape found."""
    out, _, _ = short_run
    broken = tmp_path / "broken"
    broken.mkdir()
    for path in out.iterdir():
        if path.is_file():
            (broken / path.name).write_bytes(path.read_bytes())
    with np.load(out / TRAJECTORY_FILE, allow_pickle=False) as npz:
        arrays = dict(npz)
    assert key in arrays
    arrays[key] = np.zeros((3, 4))
    np.savez(broken / TRAJECTORY_FILE, **arrays)
    with pytest.raises(ConfigError, match=rf"{key} = \[3, 4\]: must be a finite array of shape"):
        load_run(broken)


def copy_with_summary(run: Path, destination: Path, change) -> Path:
    """A copy of a run directory whose summary.json is ``change(data)``."""
    destination.mkdir()
    for path in run.iterdir():
        (destination / path.name).write_bytes(path.read_bytes())
    data = json.loads((destination / SUMMARY_FILE).read_text())
    (destination / SUMMARY_FILE).write_text(json.dumps(change(data)))
    return destination


def test_a_run_directory_without_a_schema_loads_as_version_1(short_run, tmp_path):
    out, _, summary = short_run
    old = copy_with_summary(out, tmp_path / "old", lambda data: {k: v for k, v in data.items() if k != "schema"})
    run = load_run(old)
    assert run.schema == 1 and run.summary.to_json() == summary.to_json()
    assert verify_run(old).passed


def test_an_unknown_schema_fails_with_one_line_naming_it(short_run, tmp_path):
    out, _, _ = short_run
    future = copy_with_summary(out, tmp_path / "future", lambda data: {**data, "schema": 99})
    with pytest.raises(ConfigError, match="schema = 99: run-directory schema 99 is not one this pulley-verify reads"):
        load_run(future)
    result = subprocess.run([sys.executable, "-m", "pulley_verify", "verify", str(future), "--quiet"],
                            capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1
    assert "schema 99" in result.stderr and str(future / SUMMARY_FILE) in result.stderr


def test_a_missing_required_key_is_named(short_run, tmp_path):
    out, _, _ = short_run
    data = json.loads((out / SUMMARY_FILE).read_text())
    del data["final_error_m"]
    with pytest.raises(ConfigError, match="final_error_m: required key is missing"):
        RunSummary.from_json(data, out / SUMMARY_FILE)
    data = {**json.loads((out / SUMMARY_FILE).read_text()), "cable_length_range_m": [0.4, 0.9, 1.0]}
    with pytest.raises(ConfigError, match=r"cable_length_range_m = \[0.4, 0.9, 1.0\]: must be a list of 2 entries"):
        RunSummary.from_json(data, out / SUMMARY_FILE)
    assert (out / TRAJECTORY_FILE).is_file()


def test_the_fine_sample_at_each_recorded_time_is_the_recorded_state(short_run, tmp_path, params):
    """The plant goes on from the renormalized state x_{k+1} (p back on the unit sphere), so that is the fine sample
    at t_{k+1}, bit for bit, and `verify` reads every run `plan` writes. (Round 2's campaign case 171, a violent run
    ended by solver faults, drifted 3.6e-7 in omega between the two and `verify` refused it.)"""
    out, traj, _ = short_run
    substeps = (len(traj.t_fine) - 1) // len(traj.u)
    np.testing.assert_array_equal(traj.x_fine[::substeps], traj.x)
    assert load_run(out).substeps == substeps
    # a coarse plant step drifts p off the unit sphere by about 1e-7 per interval: still read, still identical
    scenario = load_scenario(data_dir("ocp") / "fig4a.toml").replace(duration=0.6)
    coarse = scenario.replace(plant=dataclasses.replace(scenario.plant, step=0.02))
    traj, _ = plan(coarse, tmp_path / "coarse", params)
    np.testing.assert_array_equal(traj.x_fine[::3], traj.x)
    assert load_run(tmp_path / "coarse").substeps == 3


@pytest.mark.parametrize(("damage", "message"), [("truncated", "File is not a zip file"),
                                                 ("empty", "No data left in file"),
                                                 ("flipped", "")])  # CRC or header, by where the byte is
def test_a_damaged_trajectory_file_is_named_not_a_traceback(short_run, tmp_path, damage, message):
    """A truncated, empty or bit-flipped trajectory.npz fails `load_run` with a ConfigError naming the file (so
    `verify` exits 2 with one line, not 1 as for a failed check)."""
    out, _, _ = short_run
    broken = tmp_path / damage
    broken.mkdir()
    for path in out.iterdir():
        if path.is_file():
            (broken / path.name).write_bytes(path.read_bytes())
    data = bytearray((out / TRAJECTORY_FILE).read_bytes())
    if damage == "truncated":
        data = data[:100]
    elif damage == "empty":
        data = bytearray()
    else:
        data[len(data) // 2] ^= 0xFF
    (broken / TRAJECTORY_FILE).write_bytes(bytes(data))
    with pytest.raises(ConfigError, match=rf"{TRAJECTORY_FILE}: cannot be read as .npz: .*{message}"):
        load_run(broken)
