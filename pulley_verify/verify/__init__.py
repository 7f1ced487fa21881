"""Verification of recorded runs in Drake: collisions from geometry, step consistency (model mismatch), cable
tension, and the divergence of closed loops flown on different plants."""

from pulley_verify.verify.run import verify_run

__all__ = ["verify_run"]
