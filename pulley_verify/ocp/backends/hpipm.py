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
Row screening (``screen_rows``, on by default): a soft row that cannot become active in this QP is masked out of the
interior point (HPIPM's per-constraint masks on the row's upper side and its slack's bound, with the slack's linear
price zeroed, so the slack is exactly 0): nothing structural changes, only 0/1 masks and numbers. A row is kept when
g + SCREEN_REACH_FACTOR |G| |dz_prev| >= 0, |dz_prev| the largest step per component of the previous QP (all rows are
kept at the first solve). After the solve every masked row is checked at the step, g + G dz <= 0; the rows found
violated are unmasked and the QP solved again (then all rows if that happens `SCREEN_ROUNDS` times). The answer is
the full QP's: a step that meets every masked row strictly is, with their multipliers and slacks zero, a KKT point
of the full QP (to the QP's tolerance: with fewer inequalities HPIPM stops nearer its tolerance instead of
over-solving, so RTI iterates converge to the QP's accuracy, not further). The lower sides of the soft rows are
not constraints (``lg_mask = 0``); their slacks are unpriced and unbounded (``lls_mask = 0``, zl = 0), so they are
exactly 0 and add no inequality to the interior point.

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

Every struct is created once in preallocated memory; a solve writes the pointer tables of the data it is given (one
vectorized numpy assignment per field), calls HPIPM, and reads the solution into fixed buffers with
``d_ocp_qp_sol_get_all_rowmaj``.

HPIPM's multipliers already have the backends' convention (`base`, checked against the cvxpy reference): ``pi_k``
is that of the row A_k x_k + B_k u_k + b_k - x_{k+1} = 0, ``lam_lb``, ``lam_ub`` (>= 0) those of the lower and upper
bounds, ``lam_ug`` those of the soft rows.
"""

from __future__ import annotations

import ctypes
import time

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


class HpipmBackend:
    """HPIPM on the stage-wise QP of a `QpStructure`; ``mode`` one of `HPIPM_MODES`, ``n_blocks`` the stages after
    partial condensing (0: none), ``warm_start`` reuses the previous solution as the starting point, ``screen_rows``
    masks the soft rows that cannot become active (module docstring), ``mu0`` HPIPM's initial barrier parameter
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
        self.mu0 = mu0
        self.lib = lib = library or select_library(build)
        self._memory = HpipmMemory()
        st = structure
        N, nx, nu, ng, nxb = st.N, st.nx, st.nu, st.ng, st.nxb
        self._dims = {
            "nx": _int_array([nx] * (N + 1)), "nu": _int_array([nu] * N + [0]),
            "nbx": _int_array([nx] + [nxb] * N), "nbu": _int_array([nu] * N + [0]),
            "ng": _int_array([ng] * (N + 1)), "ns": _int_array([ng] * (N + 1)),
        }
        self.dim = self._create_dim(N)
        sizes = [self._dims[k].ctypes.data for k in ("nx", "nu", "nbx", "nbu", "ng")]
        if lib.api == "ns":
            lib.d_ocp_qp_dim_set_all(*sizes, self._dims["ns"].ctypes.data, self.dim)
        else:  # slacks counted per kind: none on boxes, all rows on general constraints
            self._no_slacks = _int_array(np.zeros(N + 1))
            lib.d_ocp_qp_dim_set_all(*sizes, self._no_slacks.ctypes.data, self._no_slacks.ctypes.data,
                                     self._dims["ns"].ctypes.data, self.dim)
        lib.d_ocp_qp_dim_set_nbxe(0, nx, self.dim)
        self.qp = self._create_qp(self.dim)
        self.sol = self._create_sol(self.dim)
        self._constant_data()
        if n_blocks:
            self._create_condensing(n_blocks)
            solver_dim, solver_qp, solver_sol = self.dim2, self.qp2, self.sol2
        else:
            solver_dim, solver_qp, solver_sol = self.dim, self.qp, self.sol
        self._solver_qp, self._solver_sol = solver_qp, solver_sol
        self.arg = self._create_arg(solver_dim, tolerance, max_iter)
        ws_struct, ws_memory = self._memory.struct(lib.d_ocp_qp_ipm_ws_strsize(),
                                                   lib.d_ocp_qp_ipm_ws_memsize(solver_dim, self.arg))
        lib.d_ocp_qp_ipm_ws_create(solver_dim, self.arg, ws_struct, ws_memory)
        self.ws = ws_struct
        self._status, self._iterations = ctypes.c_int(0), ctypes.c_int(0)
        self.tolerance, self.max_iter = tolerance, max_iter
        #: the feedback by one sensitivity solve (`sensitivity_feedback`): HPIPM's forward sensitivity on the QP as
        #: HPIPM solves it, so not with partial condensing
        self.has_sensitivity = lib.has_sensitivity and n_blocks == 0
        self._prepared = False
        if self.has_sensitivity:
            self._create_sensitivity()

    # --- set-up ------------------------------------------------------------------------------------------------
    def _create_dim(self, n: int) -> int:
        struct, memory = self._memory.struct(self.lib.d_ocp_qp_dim_strsize(), self.lib.d_ocp_qp_dim_memsize(n))
        self.lib.d_ocp_qp_dim_create(n, struct, memory)
        return struct

    def _create_qp(self, dim: int) -> int:
        struct, memory = self._memory.struct(self.lib.d_ocp_qp_strsize(), self.lib.d_ocp_qp_memsize(dim))
        self.lib.d_ocp_qp_create(dim, struct, memory)
        return struct

    def _create_sol(self, dim: int) -> int:
        struct, memory = self._memory.struct(self.lib.d_ocp_qp_sol_strsize(), self.lib.d_ocp_qp_sol_memsize(dim))
        self.lib.d_ocp_qp_sol_create(dim, struct, memory)
        return struct

    def _create_arg(self, dim: int, tolerance: float, max_iter: int) -> int:
        lib = self.lib
        struct, memory = self._memory.struct(lib.d_ocp_qp_ipm_arg_strsize(), lib.d_ocp_qp_ipm_arg_memsize(dim))
        lib.d_ocp_qp_ipm_arg_create(dim, struct, memory)
        lib.d_ocp_qp_ipm_arg_set_default(HPIPM_MODES[self.mode], struct)
        lib.d_ocp_qp_ipm_arg_set_iter_max(ctypes.byref(ctypes.c_int(max_iter)), struct)
        for setter in (lib.d_ocp_qp_ipm_arg_set_tol_stat, lib.d_ocp_qp_ipm_arg_set_tol_eq,
                       lib.d_ocp_qp_ipm_arg_set_tol_ineq, lib.d_ocp_qp_ipm_arg_set_tol_comp):
            setter(ctypes.byref(ctypes.c_double(tolerance)), struct)
        lib.d_ocp_qp_ipm_arg_set_warm_start(ctypes.byref(ctypes.c_int(1 if self.warm_start else 0)), struct)
        if self.mu0 is not None:
            lib.d_ocp_qp_ipm_arg_set_mu0(ctypes.byref(ctypes.c_double(self.mu0)), struct)
        # the multipliers of the shooting gaps (speed_abs skips them otherwise)
        lib.d_ocp_qp_ipm_arg_set_comp_dual_sol_eq(ctypes.byref(ctypes.c_int(1)), struct)
        return struct

    def _create_sensitivity(self) -> None:
        """The seed (only stage 0's state bounds ever nonzero), the sensitivity's solution struct and its buffers;
        ``update_fact_exit`` on, which `_factorize_final_iterate` needs to refactorize on exit."""
        lib = self.lib
        self.seed, seed_memory = self._memory.struct(lib.d_ocp_qp_seed_strsize(), lib.d_ocp_qp_seed_memsize(self.dim))
        lib.d_ocp_qp_seed_create(self.dim, self.seed, seed_memory)
        lib.d_ocp_qp_seed_set_zero(self.seed)
        lib.d_ocp_qp_ipm_arg_set_update_fact_exit(ctypes.byref(ctypes.c_int(1)), self.arg)
        self.sens = self._create_sol(self.dim)
        self._seed_x0 = np.zeros(self.structure.nx)
        self._sens_out, self._sens_arguments = self._solution_buffers()
        self._prepared_out = {name: array.copy() for name, array in self._out.items()}

    def _create_condensing(self, n_blocks: int) -> None:
        lib, N = self.lib, self.structure.N
        self.block_size = _int_array(np.zeros(n_blocks + 1))
        lib.d_part_cond_qp_compute_block_size(N, n_blocks, self.block_size.ctypes.data)
        self.dim2 = self._create_dim(n_blocks)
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
        self.qp2 = self._create_qp(self.dim2)
        self.sol2 = self._create_sol(self.dim2)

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
        self._l1 = np.ascontiguousarray(np.tile(st.soft.l1 / self.row_scale, (N + 1, 1)))
        self._l2 = np.ascontiguousarray(np.tile(st.soft.l2 / self.row_scale ** 2, (N + 1, 1)))
        self._scaled_gx = np.zeros((N + 1, ng, nx))
        self._scaled_gu = np.zeros((N, ng, nu))
        self._zeros = np.zeros((N + 1, max(ng, 1)))
        self._minus_g = np.zeros((N + 1, ng))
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
        self._zu = self._l1.copy()  # the upper slacks' linear price, zeroed on masked rows
        self._imposed = np.ones((N + 1, ng))  # 1: the row's upper side is a constraint of the interior point
        self._mask_set = np.ones((N + 1, ng))  # the masks HPIPM holds now
        self._step_reach: tuple[np.ndarray, np.ndarray] | None = None  # |dx|, |du| per component, last solve
        self._loaded_data: StageQp | None = None
        self.screened_resolves = 0  #: solves repeated because a masked row was violated (see the module docstring)
        for name, array in (("Zl", self._l2), ("Zu", self._l2), ("zl", self._zeros), ("zu", self._zu),
                            ("ls", self._zeros), ("us", self._zeros), ("lg", self._minus_g), ("ug", self._minus_g)):
            t[name].point(array)
        idxs_rev = [None] if self.lib.api == "ns" else []  # absent from the older API
        self._arguments = ([t[name].address for name in names[:23]] + idxs_rev
                           + [t[name].address for name in ("ls", "us")])
        # the solution, read into fixed buffers
        self._nb_max = int(nb.max())
        self._buffer_tables: list[_PointerTable] = []
        self._out, self._out_arguments = self._solution_buffers()
        self._masks = np.zeros(max(ng, 1))  # lower sides of the soft rows: not constraints
        self._x0 = np.zeros(nx)
        self._data_set = False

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
        t["lbx"].fill(data.x0.ctypes.data, slice(0, 1))
        t["ubx"].fill(data.x0.ctypes.data, slice(0, 1))
        scale = self.row_scale
        np.multiply(data.Gx, scale[None, :, None], out=self._scaled_gx)
        np.multiply(data.Gu, scale[None, :, None], out=self._scaled_gu)
        t["C"].point(self._scaled_gx)
        t["D"].point(self._scaled_gu, slice(0, N))
        np.multiply(data.g, -scale, out=self._minus_g)
        if self.screen_rows:
            self._screen(data)
        self.lib.d_ocp_qp_set_all_rowmaj(*self._arguments, self.qp)
        if not self._data_set:  # masks and equality indices survive set_all: set once
            lib = self.lib
            for k in range(N + 1):
                if self.structure.ng:
                    lib.d_ocp_qp_set_lg_mask(k, self._masks.ctypes.data, self.qp)
                    lib.d_ocp_qp_set_lls_mask(k, self._masks.ctypes.data, self.qp)
            lib.d_ocp_qp_set_idxbxe(0, self._idxbx[0].ctypes.data, self.qp)
            self._data_set = True
        if self.screen_rows:
            self._apply_masks(set_prices=False)

    # --- row screening (module docstring) ----------------------------------------------------------------------
    @property
    def masked_rows(self) -> int:
        """Soft rows masked out of the last solve (0 without screening)."""
        return int(np.sum(self._imposed == 0.0)) if self.screen_rows else 0

    def _screen(self, data: StageQp) -> None:
        """Choose the imposed rows of ``data`` from the previous step's reach; price the masked rows' slacks at 0."""
        np.copyto(self._imposed, rows_in_reach(data, self._step_reach))
        np.multiply(self._l1, self._imposed, out=self._zu)

    def _apply_masks(self, *, set_prices: bool) -> None:
        """Hand HPIPM the masks of the stages whose imposed rows changed (and their slack prices if ``set_prices``:
        after a load, `_screen` already priced them)."""
        lib = self.lib
        for k in np.flatnonzero(np.any(self._imposed != self._mask_set, axis=1)):
            row = self._imposed[k]
            lib.d_ocp_qp_set_ug_mask(int(k), row.ctypes.data, self.qp)
            lib.d_ocp_qp_set_lus_mask(int(k), row.ctypes.data, self.qp)
            if set_prices:
                lib.d_ocp_qp_set_zu(int(k), self._zu[k].ctypes.data, self.qp)
            self._mask_set[k] = row

    def _violated_masked_rows(self, data: StageQp) -> np.ndarray:
        """Boolean (N + 1, ng): masked rows that the current solution violates, g + Gx dx + Gu du > 0."""
        return (self._imposed == 0.0) & (self._row_values(self._out, data) > 0.0)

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
        self.lib.d_ocp_qp_set_lbx(0, self._x0.ctypes.data, self.qp)
        self.lib.d_ocp_qp_set_ubx(0, self._x0.ctypes.data, self.qp)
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
        lib = self.lib
        lib.d_ocp_qp_ipm_arg_set_iter_max(ctypes.byref(ctypes.c_int(0)), self.arg)
        lib.d_ocp_qp_ipm_arg_set_warm_start(ctypes.byref(ctypes.c_int(3)), self.arg)
        lib.d_ocp_qp_ipm_solve(self._solver_qp, self._solver_sol, self.arg, self.ws)
        lib.d_ocp_qp_ipm_arg_set_iter_max(ctypes.byref(ctypes.c_int(self.max_iter)), self.arg)
        lib.d_ocp_qp_ipm_arg_set_warm_start(ctypes.byref(ctypes.c_int(1 if self.warm_start else 0)), self.arg)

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
        lib = self.lib
        np.subtract(x0, self._loaded_data.x0, out=self._seed_x0)
        lib.d_ocp_qp_seed_set_seed_lbx(0, self._seed_x0.ctypes.data, self.seed)
        lib.d_ocp_qp_seed_set_seed_ubx(0, self._seed_x0.ctypes.data, self.seed)
        lib.d_ocp_qp_ipm_sens_frw(self.qp, self.seed, self.sens, self.arg, self.ws)
        lib.d_ocp_qp_sol_get_all_rowmaj(self.sens, *self._sens_arguments)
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
        (HPIPM's exit bounds the largest product of the final iterate by it), and every row masked by the screening
        stays met (as `_solve` checks)."""
        if not all(np.all(np.isfinite(array)) for array in self._out.values()):
            return False
        value = self._row_values(self._out, self._loaded_data)
        slacks, multipliers = self._inequalities(self._out, self._loaded_data, value)
        tol = self.tolerance
        if np.min(slacks, initial=0.0) < -tol or np.min(multipliers, initial=0.0) < -tol:
            return False
        if np.max(slacks * multipliers, initial=0.0) > tol:
            return False
        return not (self.screen_rows and np.any((self._imposed == 0.0) & (value > 0.0)))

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
            imposed = self._imposed == 1.0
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
                self._imposed[violated if round_ < SCREEN_ROUNDS else slice(None)] = 1.0
                np.multiply(self._l1, self._imposed, out=self._zu)
                self._apply_masks(set_prices=True)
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
        """One HPIPM solve of the QP as loaded and masked, its solution read into the buffers: (status, iterations)."""
        lib = self.lib
        if self.n_blocks:
            lib.d_part_cond_qp_cond(self.qp, self.qp2, self.cond_arg, self.cond_ws)
        lib.d_ocp_qp_ipm_solve(self._solver_qp, self._solver_sol, self.arg, self.ws)
        if self.n_blocks:
            condensed = (self.qp2,) if lib.api == "nsbx" else ()  # the older API also takes the condensed QP
            lib.d_part_cond_qp_expand_sol(self.qp, *condensed, self.sol2, self.sol, self.cond_arg, self.cond_ws)
        lib.d_ocp_qp_ipm_get_status(self.ws, ctypes.byref(self._status))
        lib.d_ocp_qp_ipm_get_iter(self.ws, ctypes.byref(self._iterations))
        lib.d_ocp_qp_sol_get_all_rowmaj(self.sol, *self._out_arguments)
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
