"""The optimal control problem: transcription, the Gauss-Newton QP, the RTI and full SQP solvers."""

from pulley_verify.ocp.solver import FullSqpSolver, Iterate, RtiSolver, StepStats
from pulley_verify.ocp.transcription import Transcription

__all__ = ["FullSqpSolver", "Iterate", "RtiSolver", "StepStats", "Transcription"]
