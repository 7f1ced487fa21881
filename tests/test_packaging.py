"""A built (non-editable) wheel carries the package data (models/, ocp/) and finds it when installed."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

from pulley_verify.resources import data_dir, portable_path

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


#: Roots of machine-specific absolute paths that no committed result may hold.
MACHINE_PATH = re.compile(r"(?<![\w.])(?:/work/|/home/|/tmp/|/root/|[A-Za-z]:\\)")


def _committed_results() -> list[Path]:
    listed = subprocess.run(["git", "ls-files", "reports", "benchmarks/results"], capture_output=True, text=True,
                            cwd=ROOT, check=False).stdout.split()
    if listed:
        return [ROOT / name for name in listed]
    return [p for folder in ("reports", "benchmarks/results") for p in (ROOT / folder).rglob("*") if p.is_file()]


def test_committed_results_name_no_machine_path():
    """reports/ and benchmarks/results/ read the same on every machine: inputs named relative to the repository
    (or as packaged data), libraries by file name."""
    files = _committed_results()
    assert any(p.name == "report.json" for p in files) and any(p.suffix == ".json" for p in files)
    offenders = []
    for path in files:
        if path.suffix in {".png", ".npz"}:
            continue
        for number, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if MACHINE_PATH.search(line):
                offenders.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:120]}")
    assert not offenders, "\n".join(offenders)


def test_portable_paths_name_packaged_data_and_checkout_files():
    assert portable_path(data_dir("ocp") / "fig4a.toml") == "ocp/fig4a.toml"
    assert portable_path(data_dir("models") / "default.toml") == "models/default.toml"
    assert portable_path("<python>") == "<python>"
    assert portable_path("/elsewhere/mine.toml") == "/elsewhere/mine.toml"  # a user's own file, as given
