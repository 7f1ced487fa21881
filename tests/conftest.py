"""Shared fixtures: the default parameters and the three model implementations, built once per session."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def params():
    from pulley_verify.params import load_params

    return load_params()


@pytest.fixture(scope="session")
def closed_form(params):
    from pulley_verify.dynamics import ClosedFormModel

    return ClosedFormModel(params)


@pytest.fixture(scope="session")
def drake_model(params):
    from pulley_verify.multibody import DrakeModel

    return DrakeModel(params)


@pytest.fixture(scope="session")
def pinocchio_model(params):
    from pulley_verify.multibody import PinocchioModel

    return PinocchioModel(params)
