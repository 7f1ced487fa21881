"""Names of the interchangeable parts that a scenario file, the CLI and a sweep choose among: one registry each.

This module sits at the bottom of the package (it imports nothing), so that `scenario` can validate a choice and the
layers above can offer the same choices, while the implementations live where they belong (the QP backends in
`pulley_verify.ocp.backends`, which checks that it implements exactly these names).
"""

from __future__ import annotations

#: QP solvers of the SQP iterations: HPIPM through its C API (Riccati interior point, the default) and Clarabel
#: (sparse interior point on the whole KKT system).
QP_BACKENDS = ("hpipm", "clarabel")
#: HPIPM libraries of the "hpipm" backend (``[solver] hpipm_build``): CasADi's generic build, the optional
#: optimized one (CasADi's HPIPM on an AVX2/FMA BLASFEO; docs/qp-backends.md), or "auto" (the default: the optimized
#: build where it is installed and the CPU has AVX2 and FMA, else the generic one).
HPIPM_BUILDS = ("generic", "optimized", "auto")
