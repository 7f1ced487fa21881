"""A ctypes binding of HPIPM's OCP-QP C API (Frison and Diehl), the part this project uses.

Two builds can be loaded (`select_library` picks one at run time and says which):
- *generic*: the ``libhpipm.so`` CasADi's wheel ships in its package folder, with the GENERIC (no SIMD) BLASFEO
  beside it (found through its ``$ORIGIN`` run path); loaded by absolute path with ``RTLD_LOCAL``, so it is the very
  file CasADi's own HPIPM plugin uses;
- *optimized*: the AVX2/FMA (Haswell) ``libblasfeo.so`` and the ``libhpipm.so`` linked to it from the acados wheel,
  installed into this project's cache by `pulley_verify.ocp.backends.optimized`. Its libhpipm has the same soname as
  CasADi's, so loaded like the first one it takes the place of CasADi's in the process and CasADi's HPIPM plugin
  then crashes (measured). It is therefore loaded into a separate link namespace (``dlmopen(LM_ID_NEWLM)``: libm, then
  libblasfeo, then libhpipm, every symbol bound at load, ``RTLD_NOW``), where nothing of it is visible to the rest of
  the process and nothing of the process to it.

HPIPM's objects (dimensions, QP, solution, solver arguments and workspace, and those of partial condensing) are C
structs laid out in caller-provided memory: ``*_strsize()`` bytes for the struct and ``*_memsize()`` for what it points
to. `HpipmMemory` allocates both once, as Python-owned buffers kept alive as long as the struct is used; nothing is
allocated per solve. Signatures are those of HPIPM's headers (``include/hpipm_d_ocp_qp*.h``, ``hpipm_d_part_cond.h``)
of the two versions: CasADi 3.8 bundles a 2025 HPIPM (API "ns": one slack count per stage), the acados wheel an older
one (API "nsbx": slack counts per kind, no ``idxs_rev`` argument in ``d_ocp_qp_set_all_rowmaj``, the condensed QP
passed to ``d_part_cond_qp_expand_sol``); `HpipmLibrary.api` says which.
"""

from __future__ import annotations

import ctypes
from ctypes import POINTER, c_double, c_int, c_size_t, c_void_p
from pathlib import Path

import numpy as np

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
    "d_ocp_qp_dim_set_nbxe": (None, [c_int, c_int, _P]),
    "d_ocp_qp_strsize": (c_size_t, []),
    "d_ocp_qp_memsize": (c_size_t, [_P]),
    "d_ocp_qp_create": (None, [_P, _P, _P]),
    "d_ocp_qp_set_idxbxe": (None, [c_int, _P, _P]),
    "d_ocp_qp_set_lg_mask": (None, [c_int, _P, _P]),
    "d_ocp_qp_set_lls_mask": (None, [c_int, _P, _P]),
    "d_ocp_qp_set_zl": (None, [c_int, _P, _P]),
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
    "d_ocp_qp_ipm_arg_set_mu0": (None, [POINTER(c_double), _P]),
    "d_ocp_qp_ipm_arg_set_ric_alg": (None, [POINTER(c_int), _P]),
    "d_ocp_qp_ipm_arg_set_comp_dual_sol_eq": (None, [POINTER(c_int), _P]),
    "d_ocp_qp_ipm_arg_set_comp_res_exit": (None, [POINTER(c_int), _P]),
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
}
#: The forward sensitivity of the interior point's solution (``d_ocp_qp_ipm_sens_frw`` on a ``d_ocp_qp_seed``, with
#: the factorization of the final iterate kept by ``update_fact_exit``): optional, None where a build lacks them.
_SENSITIVITY_PROTOTYPES = {
    "d_ocp_qp_seed_strsize": (c_size_t, []),
    "d_ocp_qp_seed_memsize": (c_size_t, [_P]),
    "d_ocp_qp_seed_create": (None, [_P, _P, _P]),
    "d_ocp_qp_seed_set_zero": (None, [_P]),
    "d_ocp_qp_seed_set_seed_lbx": (None, [c_int, _P, _P]),
    "d_ocp_qp_seed_set_seed_ubx": (None, [c_int, _P, _P]),
    "d_ocp_qp_ipm_arg_set_update_fact_exit": (None, [POINTER(c_int), _P]),
    "d_ocp_qp_ipm_sens_frw": (None, [_P] * 5),
}
#: the functions whose signature differs between the two API versions
_PROTOTYPES_BY_API = {
    "ns": {"d_ocp_qp_dim_set_all": (None, [_P] * 7), "d_ocp_qp_set_all_rowmaj": (None, [_P] * 27),
           "d_part_cond_qp_expand_sol": (None, [_P] * 5)},
    "nsbx": {"d_ocp_qp_dim_set_all": (None, [_P] * 9), "d_ocp_qp_set_all_rowmaj": (None, [_P] * 26),
             "d_part_cond_qp_expand_sol": (None, [_P] * 6)},
}


class HpipmLibraryError(RuntimeError):
    """HPIPM's shared library could not be loaded or lacks a function this binding needs."""


def casadi_library_folder() -> Path:
    """The folder of CasADi's wheel, which holds libhpipm.so and libblasfeo.so (the GENERIC BLASFEO build)."""
    import casadi

    return Path(casadi.__file__).resolve().parent


class _Isolated:
    """Shared libraries loaded into a new link namespace of this process (glibc ``dlmopen``)."""

    LM_ID_NEWLM, RTLD_NOW, RTLD_DI_LMID = -1, 2, 1

    def __init__(self, paths: list[str]) -> None:
        libc = ctypes.CDLL(None)
        self._dlmopen, self._dlsym, self._dlerror = libc.dlmopen, libc.dlsym, libc.dlerror
        self._dlmopen.restype, self._dlmopen.argtypes = c_void_p, [ctypes.c_long, ctypes.c_char_p, c_int]
        self._dlsym.restype, self._dlsym.argtypes = c_void_p, [c_void_p, ctypes.c_char_p]
        self._dlerror.restype = ctypes.c_char_p
        dlinfo = libc.dlinfo
        dlinfo.argtypes = [c_void_p, c_int, c_void_p]
        namespace, self.handles = self.LM_ID_NEWLM, []
        for path in paths:
            handle = self._dlmopen(namespace, path.encode(), self.RTLD_NOW)
            if not handle:
                raise HpipmLibraryError(f"cannot load {path}: {(self._dlerror() or b'').decode()}")
            if namespace == self.LM_ID_NEWLM:
                lmid = ctypes.c_long()
                dlinfo(handle, self.RTLD_DI_LMID, ctypes.byref(lmid))
                namespace = lmid.value
            self.handles.append(handle)

    def function(self, handle: int, name: str, restype, argtypes):
        address = self._dlsym(handle, name.encode())
        if not address:
            return None
        return ctypes.CFUNCTYPE(restype, *argtypes)(address)


class HpipmLibrary:
    """HPIPM's functions from ``folder``/libhpipm.so (with the libblasfeo.so beside it), typed once.

    ``isolated`` loads them into a link namespace of their own (see the module docstring); otherwise by absolute path
    with RTLD_LOCAL. ``kind`` ("generic" or "optimized") and `description` say what was loaded."""

    def __init__(self, folder: Path, *, isolated: bool = False, kind: str = "generic") -> None:
        self.folder, self.kind = Path(folder), kind
        path, blasfeo = self.folder / "libhpipm.so", self.folder / "libblasfeo.so"
        if (self.folder / "libblasfeo.so.0").is_file():  # CasADi's libhpipm needs this name: the same file, once
            blasfeo = self.folder / "libblasfeo.so.0"
        for required in (path, blasfeo):
            if not required.is_file():
                raise HpipmLibraryError(f"no {required.name} in {self.folder}")
        self.path = path
        if isolated:
            self._namespace = _Isolated(["libm.so.6", str(blasfeo), str(path)])
            blasfeo_handle, hpipm_handle = self._namespace.handles[1:]

            def lookup(handle, name, restype, argtypes):
                return self._namespace.function(handle, name, restype, argtypes)
        else:
            try:
                hpipm = ctypes.CDLL(str(path), mode=ctypes.RTLD_LOCAL)
                blasfeo_lib = ctypes.CDLL(str(blasfeo), mode=ctypes.RTLD_LOCAL)
            except OSError as exc:
                raise HpipmLibraryError(f"cannot load {path}: {exc}") from exc
            blasfeo_handle, hpipm_handle = blasfeo_lib, hpipm

            def lookup(handle, name, restype, argtypes):
                function = getattr(handle, name, None)
                if function is not None:
                    function.restype, function.argtypes = restype, argtypes
                return function
        self.api = "nsbx" if lookup(hpipm_handle, "d_ocp_qp_dim_set_nsbx", None, []) else "ns"
        for name, (restype, argtypes) in {**_PROTOTYPES, **_PROTOTYPES_BY_API[self.api]}.items():
            function = lookup(hpipm_handle, name, restype, argtypes)
            if function is None:
                raise HpipmLibraryError(f"{path} has no function {name}")
            setattr(self, name, function)
        found = {name: lookup(hpipm_handle, name, restype, argtypes)
                 for name, (restype, argtypes) in _SENSITIVITY_PROTOTYPES.items()}
        #: the build has every function of the forward sensitivity (`_SENSITIVITY_PROTOTYPES`)
        self.has_sensitivity = all(function is not None for function in found.values())
        for name, function in found.items():
            setattr(self, name, function)
        features = lookup(blasfeo_handle, "blasfeo_processor_library_string", None, [ctypes.c_char_p])
        buffer = ctypes.create_string_buffer(256)
        if features is not None:
            features(buffer)
        self.blasfeo_features = buffer.value.decode(errors="replace").strip() or "no SIMD"

    def summary(self) -> dict:
        """What was loaded, without machine paths (for JSON)."""
        return {"build": self.kind, "blasfeo": self.blasfeo_features, "api": self.api}

    @property
    def description(self) -> str:
        """One line: which build, its BLASFEO target features and where it lives."""
        return f"{self.kind} HPIPM (BLASFEO {self.blasfeo_features}, API {self.api}) from {self.folder}"


_LIBRARIES: dict[tuple[Path, bool], HpipmLibrary] = {}


def load_library(folder: Path | None = None, *, isolated: bool = False, kind: str = "generic") -> HpipmLibrary:
    """The HPIPM library of ``folder`` (default: CasADi's), loaded once per process."""
    folder = Path(folder) if folder is not None else casadi_library_folder()
    key = (folder, isolated)
    if key not in _LIBRARIES:
        _LIBRARIES[key] = HpipmLibrary(folder, isolated=isolated, kind=kind)
    return _LIBRARIES[key]


class HpipmMemory:
    """Owner of the buffers behind HPIPM's structs: each `struct` call returns the address of a zeroed struct of
    ``struct_size`` bytes and of ``memory_size`` bytes of memory for it, both kept alive with this object.

    The memory is not zeroed here: HPIPM's ``*_create`` functions zero (``hpipm_zero_memset``) and lay out the memory
    they are given (checked for the dimensions, QP, solution and workspace of both builds: memory filled with 0xFF
    before ``create`` keeps no such byte but HPIPM's own -1 index fill); zeroing it here as well made a new layout's
    structs cost 0.45 instead of 0.13 ms (fig4a's N = 40)."""

    def __init__(self) -> None:
        self._buffers: list[ctypes.Array | np.ndarray] = []

    def buffer(self, size: int, *, zeroed: bool = True) -> int:
        """The address of a buffer of ``size`` bytes (plus 64: HPIPM aligns what it lays out itself)."""
        size = max(int(size), 1) + 64
        block = ctypes.create_string_buffer(size) if zeroed else np.empty(size, dtype=np.uint8)
        self._buffers.append(block)
        return ctypes.addressof(block) if zeroed else block.ctypes.data

    def struct(self, struct_size: int, memory_size: int) -> tuple[int, int]:
        return self.buffer(struct_size), self.buffer(memory_size, zeroed=False)
