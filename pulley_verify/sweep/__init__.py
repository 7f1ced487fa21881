"""Scenario sweeps on Dask: sweep files (`spec`), the run of one case (`evaluate`), the results table (`table`),
the Dask runner (`runner`), the numbers (`summary`) and the figures (`plots`)."""

from pulley_verify.sweep.plots import write_report
from pulley_verify.sweep.runner import SweepRun, run_sweep
from pulley_verify.sweep.spec import Case, SweepSpec, load_sweep, packaged_sweeps, resolve_spec_path
from pulley_verify.sweep.table import read_rows

__all__ = ["Case", "SweepRun", "SweepSpec", "load_sweep", "packaged_sweeps", "read_rows", "resolve_spec_path",
           "run_sweep", "write_report"]
