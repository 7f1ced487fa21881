"""Shared fixtures: the default parameters and the three model implementations, built once per session."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


def require_tool(found, what: str, how: str):
    """``found`` when a tool is there; else skip, except under CI (``CI`` set, as .ci/run does), where the tool is
    provided and its absence is a failure, never a silent skip."""
    if found:
        return found
    if os.environ.get("CI"):
        pytest.fail(f"CI must provide {what} ({how})")
    pytest.skip(f"{what} is not installed on this machine ({how})")


@pytest.fixture(scope="session")
def tool_required():
    """`require_tool`, for a test that finds its tool itself."""
    return require_tool


@pytest.fixture(scope="session")
def c_compiler():
    """The C compiler codegen uses; the compiled-code tests fail without it under CI."""
    from pulley_verify import codegen

    return require_tool(codegen.find_compiler(), "a C compiler", "$CC, cc or gcc on PATH")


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
