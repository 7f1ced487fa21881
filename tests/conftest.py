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


def _random_state(rng):
    """A state near a hanging pose with every component perturbed (p a unit vector, L > 0.15 m)."""
    import numpy as np

    from pulley_verify import state as S

    x = S.hanging_state(rng.uniform([-1, -1, 0.5], [7, 1, 2]), rng.uniform(0.2, 1.4))
    x += 0.3 * rng.standard_normal(S.NX)
    x[S.P] /= np.linalg.norm(x[S.P])
    x[S.L] = abs(x[S.L]) + 0.15
    return x


@pytest.fixture(scope="session")
def random_state():
    """``random_state(rng)``: a seeded random state (20,) for the twin tests."""
    return _random_state
