"""Multibody implementations of the quadrotor-pulley system (Drake and Pinocchio), built from the URDF.

Both map between the paper's 20-state (see `pulley_verify.state`) and their own generalized coordinates, and compute
the paper's state derivative with their own rigid-body algorithms and kinematics, so they check (1)-(6)
independently.
"""

from pulley_verify.multibody.cable_joint import cable_angle_rates, cable_angles
from pulley_verify.multibody.drake_model import DrakeModel
from pulley_verify.multibody.pinocchio_model import PinocchioModel

__all__ = ["DrakeModel", "PinocchioModel", "cable_angle_rates", "cable_angles"]
