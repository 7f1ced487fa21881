"""Physical parameters: the packaged default set, validation with clear errors, the URDF as generated data."""

from __future__ import annotations

import numpy as np
import pytest

from pulley_verify.errors import ConfigError
from pulley_verify.params import PhysicalParams, default_params_path, load_params
from pulley_verify.robot_description import default_urdf_path, urdf_text


def test_default_parameters_are_physical(params):
    assert params.m_Q == pytest.approx(1.5) and params.m_L == pytest.approx(0.5)
    moments = np.linalg.eigvalsh(params.I_Q)
    assert moments[0] > 0 and moments[0] + moments[1] >= moments[2]
    assert np.linalg.norm(params.e_p) == pytest.approx(1.0)
    assert 0.005 <= params.r <= 0.1 and 0 < params.I_p < 1e-3


def test_committed_urdf_is_generated_from_the_default_toml(params):
    assert default_urdf_path().read_text(encoding="utf-8") == urdf_text(params)


def _edit(tmp_path, old: str, new: str):
    text = default_params_path().read_text(encoding="utf-8")
    assert old in text
    path = tmp_path / "params.toml"
    path.write_text(text.replace(old, new, 1), encoding="utf-8")
    return path


@pytest.mark.parametrize(("old", "new", "fragment"), [
    ("mass = 1.5 ", "mass = -1.5 ", "quadrotor.mass = -1.5: must be > 0"),
    ("mass = 0.5 ", "mass = 0.0 ", "load.mass = 0.0: must be > 0"),
    ("radius = 0.02 ", "radius = -0.02 ", "pulley.radius = -0.02: must be > 0"),
    ("inertia = 2.0e-5", "inertia = nan", "pulley.inertia = nan: must be finite"),
    ("[0.0, 0.0, 0.0226]]", "[0.0, 0.0, 0.05]]", "triangle inequality"),
    ("[0.0, 0.0, 0.0226]]", "[0.0, 0.0, -0.0226]]", "positive definite"),
    ("[0.0, 0.0119, 0.0],", "[0.001, 0.0119, 0.0],", "must be symmetric"),
    ("shaft_axis = [0.0, 1.0, 0.0]", "shaft_axis = [0.0, 2.0, 0.0]", "must be a unit vector"),
    ("shaft_axis = [0.0, 1.0, 0.0]", "shaft_axis = [0.0, 1.0]", "expected a list of 3 numbers"),
    ("gravity = 9.81", "gravty = 9.81", "did you mean 'gravity'"),
    ("mass = 1.5 ", 'mass = "heavy" ', "expected a number"),
])
def test_bad_parameters_name_the_key_and_value(tmp_path, old, new, fragment):
    path = _edit(tmp_path, old, new)
    with pytest.raises(ConfigError) as info:
        load_params(path)
    assert fragment in str(info.value)
    assert str(path) in str(info.value)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_params(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[quadrotor\nmass = 1", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_params(bad)
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b"# \xe9\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_params(latin)


def test_direct_construction_is_validated(params):
    with pytest.raises(ValueError, match="m_L"):
        params.replace(m_L=-1.0)
    with pytest.raises(ValueError, match="triangle"):
        PhysicalParams(m_Q=1, m_L=1, I_Q=np.diag([1.0, 1.0, 3.0]), I_p=1e-5, r=0.02, e_p=np.array([0, 1.0, 0]))
    assert not params.I_Q.flags.writeable
