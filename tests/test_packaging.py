"""A built (non-editable) wheel carries the package data (models/, ocp/) and finds it when installed."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_carries_and_finds_its_data(tmp_path):
    wheel_dir, target = tmp_path / "wheel", tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(wheel_dir), str(ROOT)], check=True, timeout=300)
    (wheel,) = wheel_dir.glob("pulley_verify-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "pulley_verify/_data/models/default.toml" in names
    assert "pulley_verify/_data/models/quadrotor_pulley.urdf" in names
    assert "pulley_verify/_data/ocp/sweeps/smoke.toml" in names and "pulley_verify/sweep/runner.py" in names
    assert not any(name.startswith(("models/", "ocp/")) for name in names)  # no top-level packages
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                   check=True, timeout=300)
    code = ("import pulley_verify, pulley_verify.params as p; print(pulley_verify.__file__); "
            "print(p.load_params().source); from pulley_verify.sweep import load_sweep, resolve_spec_path; "
            "print(load_sweep(resolve_spec_path('smoke')).base)")
    env = {**os.environ, "PYTHONPATH": str(target)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env,
                         check=True, timeout=300).stdout.splitlines()
    assert out[0].startswith(str(target)) and out[1].startswith(str(target / "pulley_verify" / "_data"))
    assert out[2] == str(target / "pulley_verify" / "_data" / "ocp" / "fig4a.toml")  # a sweep finds its base
