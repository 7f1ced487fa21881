"""QP backends behind one interface (`base.QpBackend`): each takes a `base.QpStructure` once and solves
`base.StageQp`s of it. The registry below maps the names of `pulley_verify.names.QP_BACKENDS` to implementations."""

from __future__ import annotations

from pulley_verify.names import QP_BACKENDS
from pulley_verify.ocp.backends.base import QpBackend, QpResult, QpStructure, StageQp, StagewiseSolution
from pulley_verify.ocp.backends.clarabel import ClarabelBackend
from pulley_verify.ocp.backends.hpipm import HpipmBackend

#: name -> backend class
BACKENDS: dict[str, type] = {"hpipm": HpipmBackend, "clarabel": ClarabelBackend}

if tuple(BACKENDS) != QP_BACKENDS:  # the registry of names and the implementations are one list
    raise ImportError(f"QP backends implemented {tuple(BACKENDS)} differ from pulley_verify.names {QP_BACKENDS}")


def make_backend(name: str, structure: QpStructure, *, tolerance: float = 1e-7, max_iter: int = 100,
                 **options) -> QpBackend:
    """The QP backend called ``name`` for ``structure`` (see `QP_BACKENDS`); ``options`` go to its constructor."""
    if name not in BACKENDS:
        raise ValueError(f"unknown QP backend {name!r}; choose one of {', '.join(QP_BACKENDS)}")
    return BACKENDS[name](structure, tolerance=tolerance, max_iter=max_iter, **options)


__all__ = ["BACKENDS", "QP_BACKENDS", "QpBackend", "QpResult", "QpStructure", "StageQp", "StagewiseSolution",
           "make_backend"]
