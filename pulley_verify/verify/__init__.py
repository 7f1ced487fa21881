"""Verification of recorded runs in Drake: collisions from geometry (`collisions`), step consistency (`consistency`),
cable tension (`tension`), all three on a run directory (`verify_run`, from `run`), and the divergence of closed
loops flown on different plants (`divergence`, `closed_loop`).

`verify_run` is loaded on first use, so the light `settings` (the CLI's defaults) import without Drake.
"""

from __future__ import annotations

__all__ = ["verify_run"]


def __getattr__(name: str):
    if name == "verify_run":
        from pulley_verify.verify.run import verify_run

        return verify_run
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
