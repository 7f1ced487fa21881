"""Verification of recorded runs in Drake: collisions from geometry, step consistency (model mismatch), cable
tension, and the divergence of closed loops flown on different plants."""

from pulley_verify.verify.run import verify_run
from pulley_verify.verify.run_dir import Recorded, Run, load_run, save_run

__all__ = ["Recorded", "Run", "load_run", "save_run", "verify_run"]
