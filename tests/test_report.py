"""`pulley-verify report`: the files it promises, offline pages, and (headless Chromium) pages that render.

Chromium (Debian's `chromium`) is installed by `.ci/run`; on a machine without it the rendering test is skipped,
except under CI (``CI`` set), where its absence is a failure.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from pulley_verify.cli import main
from pulley_verify.report.results import render_results
from pulley_verify.resources import data_dir

TESTS = Path(__file__).resolve().parent / "scenarios"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
FETCHED = re.compile(r"""(?:src|href)\s*=\s*["']?\s*(?:https?:)?//|url\(\s*["']?\s*(?:https?:)?//|https://""")


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    code = main(["report", "--out", str(out), "--no-bench", "--quiet", "--plants", "drake-hifi", "--scenarios",
                 str(data_dir("ocp") / "fig4a.toml"), str(data_dir("ocp") / "fig5a.toml"),
                 str(TESTS / "moving_tunnel.toml")])
    assert code == 0
    return out


def test_the_report_writes_its_pages_figures_replays_and_runs(report_dir):
    data = json.loads((report_dir / "report.json").read_text())
    assert set(data["scenarios"]) == {"fig4a", "fig5a", "moving_tunnel"} and not data["interrupted"]
    for name, entry in data["scenarios"].items():
        assert (report_dir / f"{name}.png").stat().st_size > 20_000
        assert (report_dir / f"{name}_replay.html").stat().st_size > 1_000_000
        assert (report_dir / "runs" / name / "trajectory.npz").exists()
        assert entry["summary"]["reached"] and entry["summary"]["collision_free"]
        assert entry["verify"]["passed"] and entry["verify"]["max_step_defect"] < 1e-8
        assert (report_dir / "runs" / name / "verify.json").exists()
        hifi = entry["plants"]["drake-hifi"]  # the paper's (5) on the exact plant: a measured mismatch
        assert hifi["verify"]["collision_free"] and hifi["divergence_from_closed_form"]["max_load_position_m"] > 0.01
        assert (report_dir / hifi["run_dir"] / "trajectory.npz").exists()
    assert (report_dir / "fig4_overview.png").exists() and (report_dir / "fig5_overview.png").exists()
    assert data["model_consistency"]["max_rel_err"] < 1e-9
    index = (report_dir / "index.html").read_text()
    for name in data["scenarios"]:
        assert f'href="{name}_replay.html"' in index and f'src="{name}.png"' in index
    assert "Verification in Drake" in index and "drake-hifi" in index
    results = (report_dir / "RESULTS.md").read_text(encoding="utf-8")
    assert results == render_results(data) and "| fig5a | pass |" in results


def test_the_report_flies_the_mismatched_plants_with_and_without_the_estimator(report_dir):
    """fig4a (of the default mismatch scenarios) on the hifi plant (paper's and exact model) and with a load 0.6x and
    1.4x: with the estimator every run reaches the goal and passes verify, and finds the load; without it the hifi
    plant settles short with the paper's model, and not with the exact one."""
    data = json.loads((report_dir / "report.json").read_text())
    rows = {(row["label"], row["estimator"]): row for row in data["mismatch"]}
    assert {row["scenario"] for row in data["mismatch"]} == {"fig4a"} and len(rows) == 8
    assert rows[("drake-hifi, exact model", True)]["dynamics"] == "exact"
    assert rows[("drake-hifi, exact model", False)]["final_error_m"] < 0.02
    for (label, estimator), row in rows.items():
        assert "error" not in row and (report_dir / row["run_dir"] / "verify.json").exists()
        if estimator:
            assert row["reached"] and row["final_error_m"] < 0.02 and row["verify"]["passed"], label
    assert rows[("drake, load 0.6x", True)]["estimated_load_mass_factor"] == pytest.approx(0.6, rel=0.03)
    assert rows[("drake, load 1.4x", True)]["estimated_load_mass_factor"] == pytest.approx(1.4, rel=0.03)
    assert rows[("drake-hifi", False)]["final_error_m"] > 0.1
    assert "Mismatched plants, with and without the estimator" in (report_dir / "index.html").read_text()
    assert "## Mismatched plants" in (report_dir / "RESULTS.md").read_text(encoding="utf-8")


def test_no_page_references_a_network_resource(report_dir):
    for page in [report_dir / "index.html", *report_dir.glob("*_replay.html")]:
        match = FETCHED.search(page.read_text())
        assert match is None, f"{page.name} references the network: {match.group(0)!r}"


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


def _screenshot(page: Path, png: Path, size: str, profile: Path) -> np.ndarray:
    browser = _chromium()
    subprocess.run([browser, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={size}",
                    "--virtual-time-budget=6000", f"--screenshot={png}", page.as_uri()],
                   capture_output=True, timeout=180, check=True)
    return mpimg.imread(png)[..., :3]


def test_pages_render_in_headless_chromium(report_dir, tmp_path, tool_required):
    tool_required(_chromium(), "chromium", ".ci/run installs Debian's chromium: apt-get install chromium")
    index = _screenshot(report_dir / "index.html", tmp_path / "index.png", "1280,2400", tmp_path / "profile")
    assert index.std() > 0.05  # text, tables and figures, not a blank page
    # the figures were loaded: the load's orange path colour appears in the page's pixels
    orange = (index[..., 0] > 0.7) & (index[..., 1] > 0.25) & (index[..., 1] < 0.45) & (index[..., 2] < 0.25)
    assert orange.sum() > 200
    replay = _screenshot(report_dir / "fig4a_replay.html", tmp_path / "replay.png", "1280,800", tmp_path / "profile")
    # the 3-D scene is drawn: the quadrotor's blue disc and the load's orange sphere are on screen
    blue = (replay[..., 2] > 0.45) & (replay[..., 0] < 0.25) & (replay[..., 1] < 0.45)
    orange = (replay[..., 0] > 0.6) & (replay[..., 1] < 0.45) & (replay[..., 2] < 0.3)
    assert blue.sum() > 30 and orange.sum() > 5, (blue.sum(), orange.sum())


def test_ctrl_c_during_report_keeps_the_scenarios_done_and_writes_the_index(tmp_path):
    import signal
    import sys
    import time

    out = tmp_path / "report"
    scenarios = [str(data_dir("ocp") / f"{name}.toml") for name in ("fig4a", "fig4b", "fig4c", "fig4d", "fig5a")]
    process = subprocess.Popen([sys.executable, "-m", "pulley_verify", "report", "--out", str(out), "--no-bench",
                                "--plants", "none", "--quiet", "--scenarios", *scenarios],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while not (out / "fig4a_replay.html").exists() and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=240)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 130, err
    data = json.loads((out / "report.json").read_text())
    done = list(data["scenarios"])
    assert data["interrupted"] and 1 <= len(done) < len(scenarios)
    index = (out / "index.html").read_text()
    assert "interrupted" in index
    for name in done:
        assert (out / f"{name}.png").exists() and (out / f"{name}_replay.html").exists()
        assert json.loads((out / "runs" / name / "verify.json").read_text())["passed"]


def test_report_rejects_an_unknown_plant_with_one_line(capsys, tmp_path):
    out = tmp_path / "report"
    code = main(["report", "--out", str(out), "--plants", "drake,gazebo", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "--plants = 'gazebo'" in err, err
    assert not out.exists()
