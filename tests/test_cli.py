"""The command line as a user runs it: exit codes, one-line errors, JSON outputs."""

from __future__ import annotations

import json
import subprocess
import sys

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
        assert data[pair]["overall"]["max_rel_err"] < 1e-9
        assert data[pair]["overall"]["max_abs_err"] >= 0.0
    assert data["n"] == 40 and data["passed"] is True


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
