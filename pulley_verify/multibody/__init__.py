"""Multibody implementations of the quadrotor-pulley system (Drake and Pinocchio), built from the URDF.

Both map between the paper's 20-state (see `pulley_verify.state`) and their own generalized coordinates, and compute
the paper's state derivative with their own rigid-body algorithms and kinematics, so they check (1)-(6)
independently. The names below are imported on first use (PEP 562): Drake's geometry alone (`scene`) does not load
Pinocchio or Drake's multibody parser.
"""

import importlib

_EXPORTS = {
    "DrakeModel": "pulley_verify.multibody.drake_model",
    "PinocchioModel": "pulley_verify.multibody.pinocchio_model",
    "cable_angle_rates": "pulley_verify.multibody.cable_joint",
    "cable_angles": "pulley_verify.multibody.cable_joint",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'pulley_verify.multibody' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
