"""HPIPM called directly through its C API (`hpipm_c`) on the QP's stage blocks: a Riccati-based interior point.

The stage-wise QP (`base`) maps one to one onto HPIPM's OCP QP, with no permutation, no conversion and no
artificial boxes:
- stages k = 0..N with nx = 20 everywhere and nu = 5 (none at N); dx_0 is a variable fixed by an equality box
  (idxbx = all 20 components, lbx = ubx = x0, declared as such through nbxe), so a new measurement changes 20 numbers;
- Q_k, S_k, R_k, q_k, r_k, A_k, B_k, b_k as they are (row-major, ``d_ocp_qp_set_all_rowmaj``, one call per solve);
- the input bounds as idxbu at k < N, the bounded state components as idxbx at k >= 1;
- the soft rows as general constraints (C = Gx, D = Gu) with HPIPM's native slacks: every row is softened
  (idxs), only its upper side is a constraint (the lower side is masked out, ``lg_mask = 0``), and the slack is priced
  Zu = l2, zu = l1 (the lower side's slack gets the same prices, so it stays at zero).
Row screening (``screen_rows``, on by default): a soft row that cannot become active in this QP is left out of
HPIPM's problem. A row is kept when g + SCREEN_REACH_FACTOR |G| |dz_prev| >= 0, |dz_prev| the largest step per
component of the previous QP (all rows are kept at the first solve). The kept rows of each stage are packed first
(`_pack`), so stage k of HPIPM's problem has exactly as many general constraints and slacks as it has kept rows: the
interior point does no work for the others (with every row masked instead, which HPIPM also allows, its iterations
cost as much as with every row imposed: 1.6 against 0.7 ms per QP on fig4a after its tunnel, where no row is in
reach). One HPIPM problem exists per layout (rows per stage); the last `LAYOUT_CACHE_SIZE` layouts' problems are
kept, and a new layout costs a new set of structs (about 0.13 ms at N = 40). After the solve every row left out is
checked at the step, g + G dz <= 0; the rows found violated are put back and the QP solved again (then all rows if that
happens `SCREEN_ROUNDS` times). The answer is the full QP's: a step that meets every row left out strictly is, with
their multipliers and slacks zero, a KKT point of the full QP (to the QP's tolerance: with fewer inequalities HPIPM
stops nearer its tolerance instead of over-solving, so RTI iterates converge to the QP's accuracy, not further). The
lower sides of the soft rows are not constraints (``lg_mask = 0``); their slacks are unpriced and unbounded
(``lls_mask = 0``, zl = 0), so they are exactly 0 and add no inequality to the interior point.

Row scaling: HPIPM sees each soft row multiplied by s = max(l1 / `ROW_PRICE`, 1) (C, D and the bound; the slack's
prices l1 / s and l2 / s^2), the same QP in other units; slacks are divided and multipliers multiplied by s on the
way back. Its cold start and step lengths depend on the units: with the prices as they are (up to 1000 per m), the
first iterations take short steps while the slacks' stationarity residual (of the order of l1) comes down.
Optionally the QP is partially condensed (``d_part_cond_qp``) to ``n_blocks`` stages before the interior point, and the
solution expanded back; multipliers included.

The advanced-step feedback (`solve_prepared`, then `sensitivity_feedback`): the QP solved at the predicted state,
its KKT system refactorized at the solution (`_factorize_final_iterate`), then, for the measured dx_0, one forward
sensitivity solve (``d_ocp_qp_ipm_sens_frw``, the seed on stage 0's lbx and ubx) added to that solution, accepted
when it is a solution of the QP with the new dx_0 (`_consistent`: the active set did not change), else None and the
QP is solved (`solve_loaded`). Not with partial condensing (the sensitivity would be the condensed QP's).

Every struct of a layout is created once in preallocated memory; a solve writes the pointer tables of the data it is
given (one vectorized numpy assignment per field; the kept rows packed into fixed arrays), calls HPIPM, reads the
solution into fixed buffers with ``d_ocp_qp_sol_get_all_rowmaj`` and scatters the rows' fields back to their rows.

HPIPM's multipliers already have the backends' convention (`base`, checked against the cvxpy reference): ``pi_k``
is that of the row A_k x_k + B_k u_k + b_k - x_{k+1} = 0, ``lam_lb``, ``lam_ub`` (>= 0) those of the lower and upper
bounds, ``lam_ug`` those of the soft rows.
"""

from __future__ import annotations

import ctypes
import time
from collections import OrderedDict

import numpy as np

from pulley_verify.ocp.backends.base import (
    SCREEN_ROUNDS,
    QpResult,
    QpStructure,
    StageQp,
    StagewiseSolution,
    failed_solution,
    row_values,
    rows_in_reach,
    step_reach,
)
from pulley_verify.ocp.backends.hpipm_c import (
    HPIPM_MODES,
    HPIPM_STATUS,
    PART_COND_STRUCT_BYTES,
    HpipmLibrary,
    HpipmMemory,
)
from pulley_verify.ocp.backends.optimized import select_library

#: The measured best configuration on fig4a at N = 40 (docs/qp-backends.md): mode, partial-condensing blocks (0: none).
#: "speed_abs" is 10-20 % faster per QP but exits on complementarity alone and then differs from the reference QP by
#: 1e-5 (relative) even at tight tolerances; partial condensing and warm start were slower with CasADi's BLASFEO.
DEFAULT_MODE = "speed"
DEFAULT_BLOCKS = 0
#: A soft row whose slack's linear price is above this is scaled so that its price is this (module docstring).
#: Measured on the QPs of fig4a and fig4d closed loops (docs/qp-backends.md): prices 10 to 100 cut the interior
#: point's iterations in front of the tunnels by a fifth to a third and solve every QP; 300 and above (the extended
#: mode's rows in m and N are priced 1000 and 100) leave some QPs at MaxIterations. Scaling a row by s also loosens
#: the tolerance in the row's own units by up to s: at 30 (s = 33 for the geometry rows) fig4d's closed loop came
#: 1 mm nearer the plate than unscaled (0.94 against 1.06 cm), at 100 (s = 10) within 0.2 mm (1.04 cm).
ROW_PRICE = 100.0

#: HPIPM problems kept for reuse (by their rows per stage), the least recently used dropped first.
LAYOUT_CACHE_SIZE = 16
#: The fields of HPIPM's solution with one entry per soft row of a stage that are read: the upper slack, the multipliers
#: of the row's upper side and of the slack's bound (the lower sides are masked out: their fields are not read).
_ROW_FIELDS = ("us", "lam_ug", "lam_us")
_LOWER_SIDE_FIELDS = ("ls", "lam_lg", "lam_ls")


def _int_array(values) -> np.ndarray:
    return np.ascontiguousarray(values, dtype=np.int32)


class _PointerTable:
    """A C array of N + 1 pointers (``double **`` or ``int **``), refilled from arrays by stage."""

    def __init__(self, n: int) -> None:
        self.values = np.zeros(n, dtype=np.uint64)
        self.address = self.values.ctypes.data

    def point(self, array: np.ndarray, stages: slice = slice(None), first: int | None = None) -> None:
        """Stage k of ``stages`` points at ``array[k - first]`` (C-contiguous, one row per stage)."""
        start = stages.start or 0
        stop = stages.stop if stages.stop is not None else self.values.size
        first = start if first is None else first
        base = array.ctypes.data + (start - first) * array.strides[0]
        self.values[start:stop] = base + array.strides[0] * np.arange(stop - start, dtype=np.uint64)

    def fill(self, address: int, stages: slice = slice(None)) -> None:
        self.values[stages] = address


class _HpipmProblem:
    """HPIPM's structs for one row layout: ``rows[k]`` soft rows at stage k (the imposed ones, packed first), each a
    general constraint with its own slack. Dimensions, QP, solution, solver arguments and workspace (and the
    sensitivity's seed and solution, and partial condensing's structs), created once in this object's memory."""

    def __init__(self, backend: HpipmBackend, rows: np.ndarray) -> None:
        lib, st = backend.lib, backend.structure
        N, nx = st.N, st.nx
        self.lib, self.rows = lib, _int_array(rows)
        self._memory = memory = HpipmMemory()
        dims = backend._dims
        self.dim = self._dim(N)
        sizes = [dims[k].ctypes.data for k in ("nx", "nu", "nbx", "nbu")] + [self.rows.ctypes.data]
        if lib.api == "ns":
            lib.d_ocp_qp_dim_set_all(*sizes, self.rows.ctypes.data, self.dim)
        else:  # slacks counted per kind: none on boxes, all rows on general constraints
            no_slacks = backend._no_slacks.ctypes.data
            lib.d_ocp_qp_dim_set_all(*sizes, no_slacks, no_slacks, self.rows.ctypes.data, self.dim)
        lib.d_ocp_qp_dim_set_nbxe(0, nx, self.dim)
        self.qp, self.sol = self._qp(self.dim), self._sol(self.dim)
        self.n_blocks = backend.n_blocks
        if self.n_blocks:
            self._create_condensing(self.n_blocks)
            solver_dim, self.solver_qp, self.solver_sol = self.dim2, self.qp2, self.sol2
        else:
            solver_dim, self.solver_qp, self.solver_sol = self.dim, self.qp, self.sol
        self.arg = self._arg(solver_dim, backend)
        ws_struct, ws_memory = memory.struct(lib.d_ocp_qp_ipm_ws_strsize(),
                                             lib.d_ocp_qp_ipm_ws_memsize(solver_dim, self.arg))
        lib.d_ocp_qp_ipm_ws_create(solver_dim, self.arg, ws_struct, ws_memory)
        self.ws = ws_struct
        if backend.has_sensitivity:
            self.seed, seed_memory = memory.struct(lib.d_ocp_qp_seed_strsize(), lib.d_ocp_qp_seed_memsize(self.dim))
            lib.d_ocp_qp_seed_create(self.dim, self.seed, seed_memory)
            lib.d_ocp_qp_seed_set_zero(self.seed)
            lib.d_ocp_qp_ipm_arg_set_update_fact_exit(ctypes.byref(ctypes.c_int(1)), self.arg)
            self.sens = self._sol(self.dim)
        self.data_set = False  #: masks and equality indices are set after the first data (they survive set_all)

    def _dim(self, n: int) -> int:
        struct, memory = self._memory.struct(self.lib.d_ocp_qp_dim_strsize(), self.lib.d_ocp_qp_dim_memsize(n))
        self.lib.d_ocp_qp_dim_create(n, struct, memory)
        return struct

    def _qp(self, dim: int) -> int:
        struct, memory = self._memory.struct(self.lib.d_ocp_qp_strsize(), self.lib.d_ocp_qp_memsize(dim))
        self.lib.d_ocp_qp_create(dim, struct, memory)
        return struct

    def _sol(self, dim: int) -> int:
        struct, memory = self._memory.struct(self.lib.d_ocp_qp_sol_strsize(), self.lib.d_ocp_qp_sol_memsize(dim))
        self.lib.d_ocp_qp_sol_create(dim, struct, memory)
        return struct

    def _arg(self, dim: int, backend: HpipmBackend) -> int:
        lib = self.lib
        struct, memory = self._memory.struct(lib.d_ocp_qp_ipm_arg_strsize(), lib.d_ocp_qp_ipm_arg_memsize(dim))
        lib.d_ocp_qp_ipm_arg_create(dim, struct, memory)
        lib.d_ocp_qp_ipm_arg_set_default(HPIPM_MODES[backend.mode], struct)
        lib.d_ocp_qp_ipm_arg_set_iter_max(ctypes.byref(ctypes.c_int(backend.max_iter)), struct)
        for setter in (lib.d_ocp_qp_ipm_arg_set_tol_stat, lib.d_ocp_qp_ipm_arg_set_tol_eq,
                       lib.d_ocp_qp_ipm_arg_set_tol_ineq, lib.d_ocp_qp_ipm_arg_set_tol_comp):
            setter(ctypes.byref(ctypes.c_double(backend.tolerance)), struct)
        lib.d_ocp_qp_ipm_arg_set_warm_start(ctypes.byref(ctypes.c_int(1 if backend.warm_start else 0)), struct)
        if backend.mu0 is not None:
            lib.d_ocp_qp_ipm_arg_set_mu0(ctypes.byref(ctypes.c_double(backend.mu0)), struct)
        # the multipliers of the shooting gaps (speed_abs skips them otherwise)
        lib.d_ocp_qp_ipm_arg_set_comp_dual_sol_eq(ctypes.byref(ctypes.c_int(1)), struct)
        return struct

    def _create_condensing(self, n_blocks: int) -> None:
        lib, N = self.lib, self.rows.size - 1
        self.block_size = _int_array(np.zeros(n_blocks + 1))
        lib.d_part_cond_qp_compute_block_size(N, n_blocks, self.block_size.ctypes.data)
        self.dim2 = self._dim(n_blocks)
        lib.d_part_cond_qp_compute_dim(self.dim, self.block_size.ctypes.data, self.dim2)
        arg = self._memory.buffer(PART_COND_STRUCT_BYTES)
        lib.d_part_cond_qp_arg_create(n_blocks, arg, self._memory.buffer(lib.d_part_cond_qp_arg_memsize(n_blocks)))
        lib.d_part_cond_qp_arg_set_default(arg)
        lib.d_part_cond_qp_arg_set_comp_dual_sol_eq(1, arg)
        lib.d_part_cond_qp_arg_set_comp_dual_sol_ineq(1, arg)
        ws = self._memory.buffer(PART_COND_STRUCT_BYTES)
        size = lib.d_part_cond_qp_ws_memsize(self.dim, self.block_size.ctypes.data, self.dim2, arg)
        lib.d_part_cond_qp_ws_create(self.dim, self.block_size.ctypes.data, self.dim2, arg, ws,
                                     self._memory.buffer(size))
        self.cond_arg, self.cond_ws = arg, ws
        self.qp2, self.sol2 = self._qp(self.dim2), self._sol(self.dim2)

    def set_data(self, arguments: list[int], idxbx0: np.ndarray, masks: np.ndarray) -> None:
        """Every number of the QP from the pointer tables ``arguments`` (``d_ocp_qp_set_all_rowmaj``); on first use,
        the masks of the rows' lower sides and of their slacks' lower bounds (``masks``: zeros) and stage 0's
        equality indices ``idxbx0`` (masks and indices survive ``set_all``)."""
        lib = self.lib
        lib.d_ocp_qp_set_all_rowmaj(*arguments, self.qp)
        if not self.data_set:
            for k in np.flatnonzero(self.rows):
                lib.d_ocp_qp_set_lg_mask(int(k), masks.ctypes.data, self.qp)
                lib.d_ocp_qp_set_lls_mask(int(k), masks.ctypes.data, self.qp)
            lib.d_ocp_qp_set_idxbxe(0, idxbx0.ctypes.data, self.qp)
            self.data_set = True


class HpipmBackend:
    """HPIPM on the stage-wise QP of a `QpStructure`; ``mode`` one of `HPIPM_MODES`, ``n_blocks`` the stages after
    partial condensing (0: none), ``warm_start`` reuses the previous solution as the starting point, ``screen_rows``
    leaves out the soft rows that cannot become active (module docstring), ``mu0`` HPIPM's initial barrier parameter
    (None: the mode's), ``build`` the library (`optimized.select_library`) unless ``library`` is given."""

    name = "hpipm"

    def __init__(self, structure: QpStructure, *, tolerance: float = 1e-7, max_iter: int = 100,
                 mode: str = DEFAULT_MODE, n_blocks: int = DEFAULT_BLOCKS, warm_start: bool = False,
                 screen_rows: bool = True, mu0: float | None = None, build: str = "generic",
                 library: HpipmLibrary | None = None) -> None:
        if mode not in HPIPM_MODES:
            raise ValueError(f"unknown HPIPM mode {mode!r}; choose one of {', '.join(HPIPM_MODES)}")
        if not 0 <= n_blocks <= structure.N:
            raise ValueError(f"partial condensing to {n_blocks} blocks needs 0 <= blocks <= N = {structure.N}")
        self.structure, self.mode, self.n_blocks, self.warm_start = structure, mode, n_blocks, warm_start
        self.screen_rows = screen_rows and structure.ng > 0
        self.mu0, self.tolerance, self.max_iter = mu0, tolerance, max_iter
        self.lib = lib = library or select_library(build)
        st = structure
        N, nx, nu, nxb = st.N, st.nx, st.nu, st.nxb
        self._dims = {"nx": _int_array([nx] * (N + 1)), "nu": _int_array([nu] * N + [0]),
                      "nbx": _int_array([nx] + [nxb] * N), "nbu": _int_array([nu] * N + [0])}
        self._no_slacks = _int_array(np.zeros(N + 1))
        #: the feedback by one sensitivity solve (`sensitivity_feedback`): HPIPM's forward sensitivity on the QP as
        #: HPIPM solves it, so not with partial condensing
        self.has_sensitivity = lib.has_sensitivity and n_blocks == 0
        self._status, self._iterations = ctypes.c_int(0), ctypes.c_int(0)
        self._prepared = False
        self._constant_data()
        self._problems: OrderedDict[bytes, _HpipmProblem] = OrderedDict()
        self._problem = self._problem_for(self._rows)
        if self.has_sensitivity:
            self._seed_x0 = np.zeros(nx)
            self._sens_raw, self._sens_arguments = self._solution_buffers()
            self._sens_out = self._scattered(self._sens_raw)
            self._prepared_out = {name: array.copy() for name, array in self._out.items()}

    # --- set-up ------------------------------------------------------------------------------------------------
    def _constant_data(self) -> None:
        """Index sets, slack prices and bounds on the slacks: the same in every solve; pointer tables for the rest."""
        st = self.structure
        N, nx, nu, ng = st.N, st.nx, st.nu, st.ng
        self._idxbx = [_int_array(np.arange(nx))] + [_int_array(st.x_bounded)] * N
        self._idxbu = _int_array(np.arange(nu))
        nb = self._dims["nbx"] + self._dims["nbu"]
        self._idxs = _int_array(nb[:, None] + np.arange(ng)[None, :])  # (N + 1, ng): the rows, after the boxes
        # each row scaled so that its slack's linear price is ROW_PRICE (rows with l1 = 0 are not scaled)
        self.row_scale = np.maximum(st.soft.l1 / ROW_PRICE, 1.0)
        self._l1 = st.soft.l1 / self.row_scale
        self._l2 = st.soft.l2 / self.row_scale ** 2
        # the imposed rows of each stage, packed first (`_pack`): rows, bounds and prices in HPIPM's units
        width = max(ng, 1)
        self._packed_gx = np.zeros((N + 1, width, nx))
        self._packed_gu = np.zeros((N, width, nu))
        self._packed_minus_g = np.zeros((N + 1, width))
        self._packed_l1 = np.zeros((N + 1, width))
        self._packed_l2 = np.zeros((N + 1, width))
        self._zeros = np.zeros((N + 1, width))
        self._rows = np.full(N + 1, ng, dtype=np.int32)  # imposed rows per stage, in slots 0.._rows[k] - 1
        self._kept: tuple[np.ndarray, np.ndarray, np.ndarray] = (np.zeros(0, int),) * 3  # stage, row, slot
        self._imposed = np.ones((N + 1, ng), dtype=bool)
        self._step_reach: tuple[np.ndarray, np.ndarray] | None = None  # |dx|, |du| per component, last solve
        self._loaded_data: StageQp | None = None
        self.screened_resolves = 0  #: solves repeated because a left-out row was violated (module docstring)
        self._empty = np.zeros(1)
        names = ("A", "B", "b", "Q", "S", "R", "q", "r", "idxbx", "lbx", "ubx", "idxbu", "lbu", "ubu", "C", "D",
                 "lg", "ug", "Zl", "Zu", "zl", "zu", "idxs", "idxs_rev", "ls", "us")
        self._tables = {name: _PointerTable(N + 1) for name in names}
        t = self._tables
        for name in names:
            t[name].fill(self._empty.ctypes.data)  # unused stages (no input at N, ...) point at a harmless word
        t["idxbx"].values[:] = [array.ctypes.data for array in self._idxbx]
        t["idxbu"].fill(self._idxbu.ctypes.data, slice(0, N))
        t["idxs"].point(self._idxs)
        t["C"].point(self._packed_gx)
        t["D"].point(self._packed_gu, slice(0, N))
        self._x0 = np.zeros(nx)  # dx_0 in effect: the loaded one, or the feedback's (`solve_loaded`)
        t["lbx"].fill(self._x0.ctypes.data, slice(0, 1))
        t["ubx"].fill(self._x0.ctypes.data, slice(0, 1))
        for name, array in (("Zl", self._packed_l2), ("Zu", self._packed_l2), ("zl", self._zeros),
                            ("zu", self._packed_l1), ("ls", self._zeros), ("us", self._zeros),
                            ("lg", self._packed_minus_g), ("ug", self._packed_minus_g)):
            t[name].point(array)
        idxs_rev = [None] if self.lib.api == "ns" else []  # absent from the older API
        self._arguments = ([t[name].address for name in names[:23]] + idxs_rev
                           + [t[name].address for name in ("ls", "us")])
        # the solution, read into fixed buffers (the rows' fields as packed) and scattered back to the rows
        self._nb_max = int(nb.max())
        self._buffer_tables: list[_PointerTable] = []
        self._raw, self._out_arguments = self._solution_buffers()
        self._out = self._scattered(self._raw)

    def _solution_buffers(self) -> tuple[dict[str, np.ndarray], list[int]]:
        """Fixed arrays for ``d_ocp_qp_sol_get_all_rowmaj`` by field, and its arguments (their pointer tables)."""
        st = self.structure
        N, nx, nu, ng = st.N, st.nx, st.nu, max(st.ng, 1)
        out = {"u": np.zeros((N + 1, nu)), "x": np.zeros((N + 1, nx)), "ls": np.zeros((N + 1, ng)),
               "us": np.zeros((N + 1, ng)), "pi": np.zeros((N, nx)),
               "lam_lb": np.zeros((N + 1, self._nb_max)), "lam_ub": np.zeros((N + 1, self._nb_max)),
               "lam_lg": np.zeros((N + 1, ng)), "lam_ug": np.zeros((N + 1, ng)),
               "lam_ls": np.zeros((N + 1, ng)), "lam_us": np.zeros((N + 1, ng))}
        tables = []
        for name in ("u", "x", "ls", "us", "pi", "lam_lb", "lam_ub", "lam_lg", "lam_ug", "lam_ls", "lam_us"):
            table = _PointerTable(N + 1)
            table.point(out[name], slice(0, out[name].shape[0]))
            tables.append(table)
        self._buffer_tables.extend(tables)  # HPIPM reads their addresses: kept alive with the backend
        return out, [table.address for table in tables]

    @staticmethod
    def _scattered(raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The solution by row: ``raw``'s stage fields as they are, a copy of each read row field (`_ROW_FIELDS`)
        to scatter into (`_scatter`); the rows' lower-side fields left out."""
        return {name: array.copy() if name in _ROW_FIELDS else array for name, array in raw.items()
                if name in _ROW_FIELDS or name not in _LOWER_SIDE_FIELDS}

    def _problem_for(self, rows: np.ndarray) -> _HpipmProblem:
        """The HPIPM problem of ``rows`` (N + 1,) imposed rows per stage: kept from an earlier solve, or made."""
        key = rows.tobytes()
        problem = self._problems.get(key)
        if problem is None:
            problem = self._problems[key] = _HpipmProblem(self, rows)
            if len(self._problems) > LAYOUT_CACHE_SIZE:
                self._problems.popitem(last=False)
        else:
            self._problems.move_to_end(key)
        return problem

    # --- solve -------------------------------------------------------------------------------------------------
    def _set_data(self, data: StageQp) -> None:
        N = self.structure.N
        t = self._tables
        for name in ("A", "B", "b", "S", "R", "r"):
            t[name].point(getattr(data, name), slice(0, N))
        t["Q"].point(data.Q)
        t["q"].point(data.q)
        t["lbu"].point(data.u_low, slice(0, N))
        t["ubu"].point(data.u_high, slice(0, N))
        t["lbx"].point(data.x_low, slice(1, N + 1), first=1)
        t["ubx"].point(data.x_high, slice(1, N + 1), first=1)
        np.copyto(self._x0, data.x0)
        if self.screen_rows:
            np.copyto(self._imposed, rows_in_reach(data, self._step_reach))
        self._pack(data)

    def _pack(self, data: StageQp) -> None:
        """Lay out the imposed rows of ``data`` (``_imposed``) first at each stage, in row order and HPIPM's units, and
        hand every number to the HPIPM problem of that layout (slots past a stage's imposed rows are not read)."""
        if self.structure.ng:
            stage, row = np.nonzero(self._imposed)  # by stage, then row
            self._rows = np.bincount(stage, minlength=self.structure.N + 1).astype(np.int32)
            first = np.cumsum(self._rows) - self._rows
            slot = np.arange(stage.size) - first[stage]
            self._kept = (stage, row, slot)
            scale = self.row_scale[row]
            self._packed_gx[stage, slot] = data.Gx[stage, row] * scale[:, None]
            inputs = stage < self.structure.N
            self._packed_gu[stage[inputs], slot[inputs]] = data.Gu[stage[inputs], row[inputs]] * scale[inputs, None]
            self._packed_minus_g[stage, slot] = -data.g[stage, row] * scale
            self._packed_l1[stage, slot] = self._l1[row]
            self._packed_l2[stage, slot] = self._l2[row]
        self._problem = self._problem_for(self._rows)
        self._problem.set_data(self._arguments, self._idxbx[0], self._zeros[0])  # lower sides: masked

    def _scatter(self, raw: dict[str, np.ndarray], out: dict[str, np.ndarray]) -> None:
        """The rows' fields of ``raw`` (as packed, `_pack`) into ``out`` by row; rows left out get zeros."""
        if not self.structure.ng:
            return
        stage, row, slot = self._kept
        for name in _ROW_FIELDS:
            target = out[name]
            target.fill(0.0)
            target[stage, row] = raw[name][stage, slot]

    # --- row screening (module docstring) ----------------------------------------------------------------------
    @property
    def rows_per_stage(self) -> np.ndarray:
        """(N + 1,) general constraints per stage of the HPIPM problem of the last solve: the rows it kept."""
        return self._problem.rows.copy()

    @property
    def masked_rows(self) -> int:
        """Soft rows left out of the last solve (0 without screening)."""
        return int(self._imposed.size - np.count_nonzero(self._imposed)) if self.screen_rows else 0

    def _violated_masked_rows(self, data: StageQp) -> np.ndarray:
        """Boolean (N + 1, ng): rows left out that the current solution violates, g + Gx dx + Gu du > 0."""
        return ~self._imposed & (self._row_values(self._out, data) > 0.0)

    def solve(self, data: StageQp) -> QpResult:
        start = time.perf_counter()
        self.load(data)
        return self._solve(start)

    def load(self, data: StageQp) -> None:
        """Copy every number of ``data`` into HPIPM's QP (the preparation phase's share of a solve)."""
        self.structure.check(data)
        self._prepared = False
        self._loaded_data = data = _contiguous(data)
        self._set_data(data)

    def solve_loaded(self, x0: np.ndarray) -> QpResult:
        """Solve the loaded QP with dx_0 fixed to ``x0`` instead: 2 x 20 numbers change (the feedback phase)."""
        start = time.perf_counter()
        if x0.shape != (self.structure.nx,):
            raise ValueError(f"x0 must have shape ({self.structure.nx},), got {x0.shape}")
        np.copyto(self._x0, x0)
        self.lib.d_ocp_qp_set_lbx(0, self._x0.ctypes.data, self._problem.qp)
        self.lib.d_ocp_qp_set_ubx(0, self._x0.ctypes.data, self._problem.qp)
        return self._solve(start)

    # --- the feedback by one sensitivity solve (advanced-step RTI) --------------------------------------------
    def solve_prepared(self) -> QpResult:
        """Solve the loaded QP at its own dx_0 (the preparation phase's, at the predicted state) and keep the
        factorization of the final iterate for `sensitivity_feedback`."""
        result = self._solve(time.perf_counter())
        self._prepared = self.has_sensitivity and result.solved
        if self._prepared:
            self._factorize_final_iterate()
            for name, array in self._out.items():
                np.copyto(self._prepared_out[name], array)
        return result

    def _factorize_final_iterate(self) -> None:
        """Factorize the KKT system at the solution found (for ``d_ocp_qp_ipm_sens_frw``).

        ``update_fact_exit`` does not do it: the HPIPM that CasADi 3.8 bundles (and its master, x_ocp_qp_ipm.c) sets
        its ``updated_fact`` flag after every step, so the factorization kept on exit is that of the iterate before
        the last step (its barrier parameter some ten times larger), and sensitivities from it were off by up to
        half of the change they predict (measured on fig4a's QPs). A hot start from the solution (``warm_start``
        3: the iterate as it is, multipliers and slacks clipped at lam0_min = t0_min = 1e-9) with no iteration
        refactorizes at exactly that point on exit."""
        lib, problem = self.lib, self._problem
        lib.d_ocp_qp_ipm_arg_set_iter_max(ctypes.byref(ctypes.c_int(0)), problem.arg)
        lib.d_ocp_qp_ipm_arg_set_warm_start(ctypes.byref(ctypes.c_int(3)), problem.arg)
        lib.d_ocp_qp_ipm_solve(problem.solver_qp, problem.solver_sol, problem.arg, problem.ws)
        lib.d_ocp_qp_ipm_arg_set_iter_max(ctypes.byref(ctypes.c_int(self.max_iter)), problem.arg)
        lib.d_ocp_qp_ipm_arg_set_warm_start(ctypes.byref(ctypes.c_int(1 if self.warm_start else 0)), problem.arg)

    def sensitivity_feedback(self, x0: np.ndarray) -> QpResult | None:
        """The loaded QP's solution with dx_0 = ``x0``: the prepared solution plus its forward sensitivity along the
        change of dx_0 (one solve with the kept factorization, ``d_ocp_qp_ipm_sens_frw``); None when no prepared
        solution exists or the result is not a solution of the QP (`_consistent`), and the QP must be solved."""
        start = time.perf_counter()
        if not self._prepared:
            return None
        if x0.shape != (self.structure.nx,):
            raise ValueError(f"x0 must have shape ({self.structure.nx},), got {x0.shape}")
        self._prepared = False  # one feedback per preparation
        lib, problem = self.lib, self._problem
        np.subtract(x0, self._loaded_data.x0, out=self._seed_x0)
        lib.d_ocp_qp_seed_set_seed_lbx(0, self._seed_x0.ctypes.data, problem.seed)
        lib.d_ocp_qp_seed_set_seed_ubx(0, self._seed_x0.ctypes.data, problem.seed)
        lib.d_ocp_qp_ipm_sens_frw(problem.qp, problem.seed, problem.sens, problem.arg, problem.ws)
        lib.d_ocp_qp_sol_get_all_rowmaj(problem.sens, *self._sens_arguments)
        self._scatter(self._sens_raw, self._sens_out)
        for name, array in self._out.items():
            np.add(self._prepared_out[name], self._sens_out[name], out=array)
        if not self._consistent():
            return None
        solution = self._solution()
        if self.screen_rows:
            self._step_reach = step_reach(solution.dxs, solution.dus)
        return QpResult(solution=solution, status="Solved", solved=True, iterations=0,
                        solve_time=time.perf_counter() - start)

    def _consistent(self) -> bool:
        """The prepared solution plus its sensitivity (in the output buffers) solves the QP with the new dx_0.

        The sensitivity is the Newton step of the interior point's KKT system at its final iterate, linear in the
        seed: stationarity and the equalities keep the residuals of that iterate (within HPIPM's tolerance), and the
        linearized complementarity is exact up to the product of the steps. So the point is accepted, to HPIPM's own
        exit test, when every imposed inequality and multiplier stays nonnegative to the tolerance (tol_ineq, and the
        stationarity residual a multiplier of -tol adds), its largest complementarity product stays below tol_comp
        (HPIPM's exit bounds the largest product of the final iterate by it), and every row left out by the
        screening stays met (as `_solve` checks)."""
        if not all(np.all(np.isfinite(array)) for array in self._out.values()):
            return False
        value = self._row_values(self._out, self._loaded_data)
        slacks, multipliers = self._inequalities(self._out, self._loaded_data, value)
        tol = self.tolerance
        if np.min(slacks, initial=0.0) < -tol or np.min(multipliers, initial=0.0) < -tol:
            return False
        if np.max(slacks * multipliers, initial=0.0) > tol:
            return False
        return not (self.screen_rows and np.any(~self._imposed & (value > 0.0)))

    def _row_values(self, out: dict[str, np.ndarray], data: StageQp) -> np.ndarray:
        """(N + 1, ng) `row_values` of the soft rows at the solution in ``out`` (unscaled)."""
        return row_values(data, out["x"], out["u"][:-1])

    def _inequalities(self, out: dict[str, np.ndarray], data: StageQp,
                      value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every inequality the interior point imposes, at the solution in ``out`` (``value``: its `_row_values`):
        its slack (>= 0 when met) and multiplier, in HPIPM's (row-scaled) units, flat; dx_0's equality box
        excluded."""
        st = self.structure
        N, nu, ng, nxb, xb = st.N, st.nu, st.ng, st.nxb, st.x_bounded
        u, x, lam_lb, lam_ub = out["u"][:N], out["x"][1:, xb], out["lam_lb"], out["lam_ub"]
        slacks = [u - data.u_low, data.u_high - u, x - data.x_low, data.x_high - x]
        multipliers = [lam_lb[:N, :nu], lam_ub[:N, :nu], lam_lb[1:N, nu:nu + nxb], lam_lb[N, :nxb],
                       lam_ub[1:N, nu:nu + nxb], lam_ub[N, :nxb]]
        if ng:
            imposed = self._imposed
            slack = out["us"][:, :ng]
            slacks += [(slack - self.row_scale * value)[imposed], slack[imposed]]
            multipliers += [out["lam_ug"][:, :ng][imposed], out["lam_us"][:, :ng][imposed]]
        return (np.concatenate([a.ravel() for a in slacks]), np.concatenate([a.ravel() for a in multipliers]))

    def _solve(self, start: float) -> QpResult:
        code, iterations = self._interior_point()
        if self.screen_rows and code == 0:
            data = self._loaded_data
            for round_ in range(SCREEN_ROUNDS + 1):
                violated = self._violated_masked_rows(data)
                if not violated.any():
                    break
                self._imposed[violated if round_ < SCREEN_ROUNDS else slice(None)] = True
                self._pack(data)  # the new layout, at the dx_0 in effect
                self.screened_resolves += 1
                code, more = self._interior_point()
                iterations += more
                if code != 0:
                    break
        elapsed = time.perf_counter() - start
        solution = self._solution()
        if self.screen_rows and code == 0:
            self._step_reach = step_reach(solution.dxs, solution.dus)
        solved = code == 0 and bool(np.all(np.isfinite(solution.dxs)) and np.all(np.isfinite(solution.dus)))
        if code != 0 and not np.all(np.isfinite(solution.dxs)):
            solution = failed_solution(self.structure)
        return QpResult(solution=solution, status=HPIPM_STATUS.get(code, f"Unknown({code})"), solved=solved,
                        iterations=iterations, solve_time=elapsed)

    def _interior_point(self) -> tuple[int, int]:
        """One HPIPM solve of the QP as loaded, its solution read into the buffers: (status, iterations)."""
        lib, problem = self.lib, self._problem
        if self.n_blocks:
            lib.d_part_cond_qp_cond(problem.qp, problem.qp2, problem.cond_arg, problem.cond_ws)
        lib.d_ocp_qp_ipm_solve(problem.solver_qp, problem.solver_sol, problem.arg, problem.ws)
        if self.n_blocks:
            condensed = (problem.qp2,) if lib.api == "nsbx" else ()  # the older API also takes the condensed QP
            lib.d_part_cond_qp_expand_sol(problem.qp, *condensed, problem.sol2, problem.sol, problem.cond_arg,
                                          problem.cond_ws)
        lib.d_ocp_qp_ipm_get_status(problem.ws, ctypes.byref(self._status))
        lib.d_ocp_qp_ipm_get_iter(problem.ws, ctypes.byref(self._iterations))
        lib.d_ocp_qp_sol_get_all_rowmaj(problem.sol, *self._out_arguments)
        self._scatter(self._raw, self._out)
        return self._status.value, self._iterations.value

    def _solution(self) -> StagewiseSolution:
        st, out = self.structure, self._out
        N, nu, ng, nxb = st.N, st.nu, st.ng, st.nxb
        lam_lb, lam_ub = out["lam_lb"], out["lam_ub"]
        # per stage, lam_lb holds [inputs (nbu), states (nbx)]: stage 0 has 5 + 20, stages 1..N-1 5 + nxb, N nxb
        return StagewiseSolution(
            dxs=out["x"].copy(), dus=out["u"][:N].copy(), slacks=out["us"][:, :ng] / self.row_scale,
            dynamics=out["pi"].copy(), u_upper=lam_ub[:N, :nu].copy(), u_lower=lam_lb[:N, :nu].copy(),
            x_upper=np.vstack([lam_ub[1:N, nu:nu + nxb], lam_ub[N:, :nxb]]),
            x_lower=np.vstack([lam_lb[1:N, nu:nu + nxb], lam_lb[N:, :nxb]]),
            rows=out["lam_ug"][:, :ng] * self.row_scale)


def _contiguous(data: StageQp) -> StageQp:
    """``data`` with every array float64 and C-contiguous (a no-op for what `GaussNewtonQp.assemble` returns)."""
    fields = {}
    for name in data.__dataclass_fields__:
        array = getattr(data, name)
        if not (array.dtype == np.float64 and array.flags.c_contiguous):
            fields[name] = np.ascontiguousarray(array, dtype=np.float64)
    if not fields:
        return data
    from dataclasses import replace

    return replace(data, **fields)
