"""The command line as a user runs it: exit codes, one-line errors, JSON outputs."""

from __future__ import annotations

import json
import subprocess
import sys

from pulley_verify.consistency import MODEL_TOLERANCE
from pulley_verify.params import default_params_path


def run_cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pulley_verify", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600, check=False)


def test_check_model_writes_json_and_passes(tmp_path):
    out = tmp_path / "check.json"
    result = run_cli("check-model", "--n", "40", "--seed", "3", "--json", str(out))
    assert result.returncode == 0, result.stderr
    assert "PASS" in result.stdout
    data = json.loads(out.read_text())
    for pair in ("closed_form_vs_drake", "closed_form_vs_pinocchio", "drake_vs_pinocchio"):
        assert set(data[pair]) == {"x_L", "p", "Phi", "v_L", "omega", "Omega", "L", "Ldot", "overall"}
        assert data[pair]["overall"]["max_rel_err"] < MODEL_TOLERANCE
        assert data[pair]["overall"]["max_abs_err"] >= 0.0
    assert data["n"] == 40 and data["passed"] is True and data["tolerance"] == MODEL_TOLERANCE


def test_bad_parameter_file_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(default_params_path().read_text().replace("mass = 0.5 ", "mass = -0.5 "), encoding="utf-8")
    result = run_cli("check-model", "--n", "5", "--params", str(bad))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "load.mass = -0.5" in lines[0] and str(bad) in lines[0]
    assert "Traceback" not in result.stderr
    result = run_cli("check-model", "--n", "0")
    assert result.returncode == 2 and "--n = 0" in result.stderr


def test_bench_times_rti_per_backend_and_the_full_sqp(tmp_path):
    from pathlib import Path

    scenario = tmp_path / "short.toml"
    scenario.write_text((Path(__file__).parent / "scenarios" / "free_flight.toml").read_text().replace(
        "duration = 10.0", "duration = 2.0"), encoding="utf-8")
    out = tmp_path / "bench.json"
    result = run_cli("bench", str(scenario), "--N", "10", "--dt", "0.1", "--json", str(out), "--quiet")
    assert result.returncode == 0, result.stderr
    assert "rti (clarabel)" in result.stdout and "rti (hpipm)" in result.stdout and "full_sqp" in result.stdout
    data = json.loads(out.read_text())
    assert data["N"] == 10 and data["dt"] == 0.1 and data["default_qp_backend"] == "hpipm"
    for run in (data["rti"], data["full_sqp"], *data["rti_by_backend"].values()):
        assert run["steps"] == 20
        assert 0 < run["median_ms"] <= run["p99_ms"] <= run["max_ms"]
        assert run["linearize_ms"] > 0 and run["qp_ms"] > 0 and run["build_s"] > 0
    assert data["rti"]["sqp_iterations_max"] == 1 and data["full_sqp"]["sqp_iterations_mean"] > 1
    assert "full_sqp_over_rti_mean" in data  # the ratio itself is measured by benchmarks/targets.py, not asserted
    assert data["peak_memory_mb"] > 0 and data["machine"]["cores"] >= 1 and data["versions"]["casadi"]
    assert data["paper_table_3"]["rti"]["mean_ms"] == 18.30


def test_bench_rejects_bad_options_with_one_line(tmp_path):
    from pathlib import Path

    scenario = Path(__file__).parent / "scenarios" / "free_flight.toml"
    for args, needle in ((("--N", "1"), "--N = 1"), (("--dt", "-0.1"), "--dt = -0.1"),
                         (("--backends", "clarabel,osqp"), "--backends = 'osqp'")):
        result = run_cli("bench", str(scenario), *args)
        assert result.returncode == 2, result.stderr
        assert needle in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_verify_says_when_its_params_are_not_those_the_run_was_planned_with():
    """`verify --params` with another vehicle's file: a one-line notice naming the parameters that differ; none with
    the run's own parameters (a committed run of reports/runs, planned with models/default.toml)."""
    from pathlib import Path

    from pulley_verify.cli import params_notice
    from pulley_verify.params import load_params

    run = Path(__file__).resolve().parents[1] / "reports" / "runs" / "fig4a"
    params = load_params()
    assert params_notice(run, params) is None
    notice = params_notice(run, params.replace(m_L=1.2, r=0.04))
    assert notice.startswith(f"note: judging {run} with ") and "whose m_L, r differ from the parameters" in notice
