"""Multibody implementations of the quadrotor-pulley system (Drake and Pinocchio), built from the URDF.

Both map between the paper's 20-state (see `pulley_verify.state`) and their own generalized coordinates, and compute
the paper's state derivative with their own rigid-body algorithms and kinematics, so they check (1)-(6)
independently. The names below are imported on first use (PEP 562): Drake's geometry alone (`scene`) does not load
Pinocchio or Drake's multibody parser.
"""

from pulley_verify.lazy import lazy_exports

_EXPORTS = {
    "DrakeModel": "pulley_verify.multibody.drake_model",
    "PinocchioModel": "pulley_verify.multibody.pinocchio_model",
    "cable_angle_rates": "pulley_verify.multibody.cable_joint",
    "cable_angles": "pulley_verify.multibody.cable_joint",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
