"""pulley-verify: modelling, trajectory generation and verification of a quadrotor whose load hangs from a pulley.

Implements Oh, Byun and Lee, "Real-Time Trajectory Generation of a Quadrotor UAV with Load Suspended from a Pulley":
the closed-form model (1)-(6), cross-checked by Drake and Pinocchio, and the tunnel-passing MPC (RTI-SQP; QPs by HPIPM,
Clarabel as the fallback).
"""

from pulley_verify.dynamics import ClosedFormModel, build_dynamics, hover_input, xdot
from pulley_verify.errors import ConfigError
from pulley_verify.mpc import plan, run_mpc
from pulley_verify.params import PhysicalParams, load_params
from pulley_verify.run_record import Trajectory
from pulley_verify.scenario import Scenario, load_scenario

__version__ = "0.1.0"

__all__ = ["ClosedFormModel", "ConfigError", "PhysicalParams", "Scenario", "Trajectory", "build_dynamics",
           "hover_input", "load_params", "load_scenario", "plan", "run_mpc", "xdot"]
