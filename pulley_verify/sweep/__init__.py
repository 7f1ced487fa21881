"""Scenario sweeps on Dask: sweep files (`spec`), the run of one case (`evaluate`), the results table (`table`),
the Dask runner (`runner`) and the figures and summary (`plots`)."""

from pulley_verify.sweep.spec import Case, SweepSpec, load_sweep, packaged_sweeps, resolve_spec_path

__all__ = ["Case", "SweepSpec", "load_sweep", "packaged_sweeps", "resolve_spec_path"]
