"""Verification of recorded runs in Drake: collisions from geometry (`collisions`), step consistency (`consistency`),
cable tension (`tension`), all three on a run directory (`run.verify_run`), and the divergence of closed loops flown
on different plants (`divergence`, `closed_loop`). Import the modules themselves: this package imports nothing, so
its light `settings` load without Drake."""
