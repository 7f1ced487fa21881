"""pulley-verify: modelling, trajectory generation and verification of a quadrotor whose load hangs from a pulley.

Implements Oh, Byun and Lee, "Real-Time Trajectory Generation of a Quadrotor UAV with Load Suspended from a Pulley":
the closed-form model (1)-(6), cross-checked by Drake and Pinocchio, and the tunnel-passing MPC (RTI-SQP; QPs by HPIPM,
Clarabel as the fallback).

The names below are imported on first use (PEP 562), so a command that needs only part of the package (``verify``
needs no OCP) does not pay for importing the rest.
"""

from pulley_verify.lazy import lazy_exports

__version__ = "0.1.0"

#: Public name -> the module that defines it.
_EXPORTS = {
    "ClosedFormModel": "pulley_verify.dynamics", "build_dynamics": "pulley_verify.dynamics",
    "hover_input": "pulley_verify.dynamics", "xdot": "pulley_verify.dynamics",
    "ConfigError": "pulley_verify.errors",
    "plan": "pulley_verify.mpc", "run_mpc": "pulley_verify.mpc",
    "PhysicalParams": "pulley_verify.params", "load_params": "pulley_verify.params",
    "Trajectory": "pulley_verify.run_record",
    "Scenario": "pulley_verify.scenario", "load_scenario": "pulley_verify.scenario",
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
