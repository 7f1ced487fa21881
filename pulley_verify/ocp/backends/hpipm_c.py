"""A ctypes binding of HPIPM's OCP-QP C API (Frison and Diehl), the part this project uses.

The libraries are the ones CasADi's wheel ships in its package folder (``libhpipm.so`` and the ``libblasfeo.so`` it
links to, found through its ``$ORIGIN`` run path), loaded by absolute path with ``RTLD_LOCAL``, so nothing reaches
the process environment (CasADi's own HPIPM plugin, which loads the same files, is unaffected).

HPIPM's objects (dimensions, QP, solution, solver arguments and workspace, and those of partial condensing) are C
structs laid out in caller-provided memory: ``*_strsize()`` bytes for the struct and ``*_memsize()`` for what it points
to. `HpipmMemory` allocates both once, as Python-owned buffers kept alive as long as the struct is used; nothing is
allocated per solve. Function signatures are those of HPIPM's headers (``include/hpipm_d_ocp_qp*.h``,
``hpipm_d_part_cond.h``) of the version CasADi 3.8 bundles.
"""

from __future__ import annotations

import ctypes
from ctypes import POINTER, c_double, c_int, c_size_t, c_void_p
from pathlib import Path

#: HPIPM's solver modes (``enum hpipm_mode``, hpipm_common.h).
HPIPM_MODES = {"speed_abs": 0, "speed": 1, "balance": 2, "robust": 3}
#: HPIPM's return flags (``enum hpipm_status``).
HPIPM_STATUS = {0: "Solved", 1: "MaxIterations", 2: "MinStep", 3: "NaN", 4: "InconsistentEquality"}
#: Bytes reserved for the two part-condensing structs, which export no ``*_strsize`` (each holds two or three
#: words: a pointer, an int, a size); generous on purpose.
PART_COND_STRUCT_BYTES = 256

_P = c_void_p  # every struct pointer and every double** / int** table is passed as an address

#: name: (result type, argument types)
_PROTOTYPES = {
    "d_ocp_qp_dim_strsize": (c_size_t, []),
    "d_ocp_qp_dim_memsize": (c_size_t, [c_int]),
    "d_ocp_qp_dim_create": (None, [c_int, _P, _P]),
    "d_ocp_qp_dim_set_all": (None, [_P, _P, _P, _P, _P, _P, _P]),
    "d_ocp_qp_dim_set_nbxe": (None, [c_int, c_int, _P]),
    "d_ocp_qp_strsize": (c_size_t, []),
    "d_ocp_qp_memsize": (c_size_t, [_P]),
    "d_ocp_qp_create": (None, [_P, _P, _P]),
    "d_ocp_qp_set_all_rowmaj": (None, [_P] * 27),
    "d_ocp_qp_set_idxbxe": (None, [c_int, _P, _P]),
    "d_ocp_qp_set_lg_mask": (None, [c_int, _P, _P]),
    "d_ocp_qp_set_lbx": (None, [c_int, _P, _P]),
    "d_ocp_qp_set_ubx": (None, [c_int, _P, _P]),
    "d_ocp_qp_sol_strsize": (c_size_t, []),
    "d_ocp_qp_sol_memsize": (c_size_t, [_P]),
    "d_ocp_qp_sol_create": (None, [_P, _P, _P]),
    "d_ocp_qp_sol_get_all_rowmaj": (None, [_P] * 12),
    "d_ocp_qp_sol_set_all": (None, [_P] * 12),
    "d_ocp_qp_ipm_arg_strsize": (c_size_t, []),
    "d_ocp_qp_ipm_arg_memsize": (c_size_t, [_P]),
    "d_ocp_qp_ipm_arg_create": (None, [_P, _P, _P]),
    "d_ocp_qp_ipm_arg_set_default": (None, [c_int, _P]),
    "d_ocp_qp_ipm_arg_set_iter_max": (None, [POINTER(c_int), _P]),
    "d_ocp_qp_ipm_arg_set_tol_stat": (None, [POINTER(c_double), _P]),
    "d_ocp_qp_ipm_arg_set_tol_eq": (None, [POINTER(c_double), _P]),
    "d_ocp_qp_ipm_arg_set_tol_ineq": (None, [POINTER(c_double), _P]),
    "d_ocp_qp_ipm_arg_set_tol_comp": (None, [POINTER(c_double), _P]),
    "d_ocp_qp_ipm_arg_set_warm_start": (None, [POINTER(c_int), _P]),
    "d_ocp_qp_ipm_arg_set_ric_alg": (None, [POINTER(c_int), _P]),
    "d_ocp_qp_ipm_arg_set_comp_dual_sol_eq": (None, [POINTER(c_int), _P]),
    "d_ocp_qp_ipm_ws_strsize": (c_size_t, []),
    "d_ocp_qp_ipm_ws_memsize": (c_size_t, [_P, _P]),
    "d_ocp_qp_ipm_ws_create": (None, [_P, _P, _P, _P]),
    "d_ocp_qp_ipm_solve": (None, [_P, _P, _P, _P]),
    "d_ocp_qp_ipm_get_status": (None, [_P, POINTER(c_int)]),
    "d_ocp_qp_ipm_get_iter": (None, [_P, POINTER(c_int)]),
    "d_part_cond_qp_compute_block_size": (None, [c_int, c_int, _P]),
    "d_part_cond_qp_compute_dim": (None, [_P, _P, _P]),
    "d_part_cond_qp_arg_memsize": (c_size_t, [c_int]),
    "d_part_cond_qp_arg_create": (None, [c_int, _P, _P]),
    "d_part_cond_qp_arg_set_default": (None, [_P]),
    "d_part_cond_qp_arg_set_comp_dual_sol_eq": (None, [c_int, _P]),
    "d_part_cond_qp_arg_set_comp_dual_sol_ineq": (None, [c_int, _P]),
    "d_part_cond_qp_ws_memsize": (c_size_t, [_P, _P, _P, _P]),
    "d_part_cond_qp_ws_create": (None, [_P, _P, _P, _P, _P, _P]),
    "d_part_cond_qp_cond": (None, [_P, _P, _P, _P]),
    "d_part_cond_qp_expand_sol": (None, [_P, _P, _P, _P, _P]),
}


class HpipmLibraryError(RuntimeError):
    """HPIPM's shared library could not be loaded or lacks a function this binding needs."""


def casadi_library_folder() -> Path:
    """The folder of CasADi's wheel, which holds libhpipm.so and libblasfeo.so (the GENERIC BLASFEO build)."""
    import casadi

    return Path(casadi.__file__).resolve().parent


class HpipmLibrary:
    """HPIPM's functions from ``folder``/libhpipm.so (with the libblasfeo.so beside it), typed once."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        path = self.folder / "libhpipm.so"
        if not path.is_file():
            raise HpipmLibraryError(f"no libhpipm.so in {self.folder}")
        try:
            self._lib = ctypes.CDLL(str(path), mode=ctypes.RTLD_LOCAL)
        except OSError as exc:
            raise HpipmLibraryError(f"cannot load {path}: {exc}") from exc
        self.path = path
        for name, (restype, argtypes) in _PROTOTYPES.items():
            try:
                function = getattr(self._lib, name)
            except AttributeError as exc:
                raise HpipmLibraryError(f"{path} has no function {name}") from exc
            function.restype, function.argtypes = restype, argtypes
            setattr(self, name, function)


_LIBRARIES: dict[Path, HpipmLibrary] = {}


def load_library(folder: Path | None = None) -> HpipmLibrary:
    """The HPIPM library of ``folder`` (default: CasADi's), loaded once per process."""
    folder = Path(folder) if folder is not None else casadi_library_folder()
    if folder not in _LIBRARIES:
        _LIBRARIES[folder] = HpipmLibrary(folder)
    return _LIBRARIES[folder]


class HpipmMemory:
    """Owner of the buffers behind HPIPM's structs: each `struct` call returns the address of a zeroed struct of
    ``struct_size`` bytes and of ``memory_size`` bytes of memory for it, both kept alive with this object."""

    def __init__(self) -> None:
        self._buffers: list[ctypes.Array] = []

    def buffer(self, size: int) -> int:
        block = ctypes.create_string_buffer(max(int(size), 1) + 64)  # 64: HPIPM aligns what it lays out itself
        self._buffers.append(block)
        return ctypes.addressof(block)

    def struct(self, struct_size: int, memory_size: int) -> tuple[int, int]:
        return self.buffer(struct_size), self.buffer(memory_size)
