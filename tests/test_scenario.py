"""Scenario files: defaults filled from ocp/defaults.toml, validation with one-line errors, a faithful copy."""

from __future__ import annotations

import pytest

from pulley_verify.errors import ConfigError
from pulley_verify.resources import data_dir
from pulley_verify.scenario import load_scenario, paper_scenarios

BASE = """duration = 10.0
[start]
load_position = [0.0, 0.0, 1.0]
cable_length = 1.0
[goal]
load_position = [6.0, 0.0, 1.0]
cable_length = 1.0
[[tunnels]]
x = [2.0, 4.0]
y = [-0.5, 0.5]
z = [1.2, 1.8]
"""


def write(tmp_path, text: str):
    path = tmp_path / "case.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_paper_scenarios_load_with_defaults():
    names = [p.stem for p in paper_scenarios()]
    assert names == ["fig4a", "fig4b", "fig4c", "fig4d", "fig5a", "fig5b", "fig5c"]
    gaps = [load_scenario(p).tunnels[0].gap for p in paper_scenarios()[:4]]
    assert gaps == sorted(gaps, reverse=True) and gaps[0] == pytest.approx(0.6)
    lengths = [load_scenario(p).tunnels[0].length for p in paper_scenarios()[4:]]
    assert lengths == sorted(lengths) and len(set(lengths)) == 3
    s = load_scenario(data_dir("ocp") / "fig4a.toml")
    assert s.potential.alpha == 8 and s.potential.beta == 1.6 and s.potential.gamma == 50.0
    assert s.horizon.N * s.horizon.dt == pytest.approx(2.4)


def test_written_copy_loads_back_identically(tmp_path):
    s = load_scenario(write(tmp_path, BASE))
    copy = tmp_path / "copy.toml"
    copy.write_text(s.to_toml(), encoding="utf-8")
    assert load_scenario(copy).to_dict() == s.to_dict()


@pytest.mark.parametrize(("old", "new", "fragment"), [
    ("duration = 10.0", "duration = -1.0", "duration = -1.0: must be > 0"),
    ("duration = 10.0", "duraton = 10.0", "did you mean 'duration'"),
    ("x = [2.0, 4.0]", "x = [4.0, 2.0]", "tunnels[0].x = [4.0, 2.0]: must be an increasing interval"),
    ("z = [1.2, 1.8]", "z = [1.8, 1.2]", "tunnels[0].z"),
    ("load_position = [6.0, 0.0, 1.0]", "load_position = [6.0, 0.0]", "goal.load_position"),
    ("load_position = [6.0, 0.0, 1.0]", "load_position = [6.0, nan, 1.0]", "must be finite"),
    ("cable_length = 1.0\n[goal]", "cable_length = 3.0\n[goal]", "start.cable_length = 3.0: outside the cable"),
    ("duration = 10.0", "duration = 10.0\n[potential]\nalpha = 7", "potential.alpha = 7: must be an even integer"),
    ("duration = 10.0", "duration = 10.0\n[horizon]\nN = 0", "horizon.N = 0: must be >= 2"),
    ("duration = 10.0", 'duration = "long"', "expected a number"),
    ("duration = 10.0", "duration = 10.0\n[cost]\nmode = \"paper\"", "must be one of extended, strict"),
    ("duration = 10.0", "duration = 10.0\n[weights]\nobstacel = 3.0", "did you mean 'obstacle'"),
    ("duration = 10.0", "duration = 10.0\n[constraints]\nbackoff_sigmas = -1.0", "constraints.backoff_sigmas = -1.0"),
    ("duration = 10.0", "duration = 10.0\n[estimator]\nupdate_iterations = 0", "estimator.update_iterations = 0"),
])
def test_bad_scenarios_name_file_key_and_value(tmp_path, old, new, fragment):
    path = write(tmp_path, BASE.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    assert fragment in str(info.value) and str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_required_keys(tmp_path):
    with pytest.raises(ConfigError, match="tunnels: required key is missing"):
        load_scenario(write(tmp_path, BASE.split("[[tunnels]]")[0]))
    with pytest.raises(ConfigError, match="goal: required key is missing"):
        load_scenario(write(tmp_path, BASE.replace("[goal]", "[goals]")))


def test_plant_section_names_a_drake_plant_and_the_mismatch(tmp_path):
    s = load_scenario(write(tmp_path, BASE + '\n[plant]\nmodel = "drake-hifi"\nload_mass_factor = 1.2\n'))
    assert s.plant.model == "drake-hifi" and s.plant.load_mass_factor == 1.2 and s.plant.pulley_inertia_factor == 1.0
    for text, fragment in (('model = "mujoco"', "must be one of closed_form, drake, drake-hifi"),
                           ("pulley_inertia_factor = 0.0", "plant.pulley_inertia_factor = 0.0: must be > 0"),
                           ('model = "drake"\nlock_pulley = true', "plant.model = 'drake': a locked pulley")):
        path = write(tmp_path, BASE + "\n[plant]\n" + text + "\n")
        with pytest.raises(ConfigError) as info:
            load_scenario(path)
        assert fragment in str(info.value) and str(path) in str(info.value)
