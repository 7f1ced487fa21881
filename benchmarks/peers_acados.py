"""The acados side of `peers.py`: runs in the separate acados venv (acados' casadi 3.6.7), never in the project's.

    ACADOS_SOURCE_DIR=... LD_LIBRARY_PATH=.../lib acados-venv/bin/python benchmarks/peers_acados.py EXPORT.json CACHE

It rebuilds the project's OCP from the export (`ocp_export`, checked against the project's values on load), builds
one acados solver per (integrator, QP solver) pair (cached in CACHE by a hash of the export and the options), and
then serves MPC steps to `peers.py` over a line protocol: one JSON request per line on stdin, one JSON reply per
line on the original stdout (acados' build output goes to stderr). The project process flies the closed loop (its
own plant and sensor); each reply carries the input u_0, the planned horizon and this process's timings of the step.

Requests: ``{"cmd": "build", "configs": [{"name", "integrator", "qp_solver", "cond_N", "two_phase"}, ...]}``,
``{"cmd": "reset", "config": NAME}``,
``{"cmd": "start", "xs": [[...]], "us": [[...]]}`` (first iterate),
``{"cmd": "step", "x": [...], "ps": [[...]] or null (= the same as before)}``, ``{"cmd": "quit"}``.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
import sys
import time
from ctypes import CDLL, c_char_p, c_int, c_void_p
from pathlib import Path

import casadi as ca
import numpy as np
from ocp_export import OcpFunctions, call_by_name, check_errors, load_export

#: acados' statistics read after each solve (those this version has; CPU seconds)
TIMERS = ("time_tot", "time_lin", "time_sim", "time_qp", "time_qp_solver_call", "time_reg")
#: the lower bound of the soft rows (one-sided, g <= 0). acados 0.2 has no masks for absent bounds, so it is a real
#: constraint for HPIPM: at acados' own ACADOS_NEG_INFTY (-1e9) HPIPM stopped at its iteration limit in every QP of
#: fig4a with rows; at -1e4 (rows are in m or N) it took 7-16 iterations to the same solution
NO_LOWER = -1e4


class ExportedOcp:
    """The project's OCP rebuilt from the export: functions by role, sizes, bounds, parameters."""

    def __init__(self, path: str) -> None:
        self.meta, self.functions, checks = load_export(path)
        self.check_errors = check_errors(self.functions, checks)
        m = self.meta
        self.N, self.dt, self.nx, self.nu = m["N"], m["dt"], m["nx"], m["nu"]
        self.ocp = OcpFunctions(self.functions, len(m["node_parameters"]))
        self.ng, self.n_w = self.ocp.ng, self.ocp.n_w
        window = self.ocp.window
        self.window_map = window.map(self.N + 1) if window is not None and self.ocp.window_inputs else None

    def windows(self, xs: np.ndarray, ps: np.ndarray) -> np.ndarray:
        """(n_w, N + 1) windows at the node states ``xs`` (N + 1, nx), frozen for the linearization."""
        if self.window_map is None:
            return np.zeros((0, self.N + 1))
        return np.asarray(self.window_map(xs.T, ps)).reshape(self.n_w, self.N + 1)

    def digest(self) -> str:
        body = json.dumps({"meta": self.meta, "functions": {n: str(f) + f.serialize() for n, f in
                                                           self.functions.items()}}, sort_keys=True)
        return hashlib.sha256(body.encode()).hexdigest()[:16]


def build_ocp(problem: ExportedOcp, integrator: str, qp_solver: str, cond_N: int, directory: Path):
    """The acados OCP of the exported problem (AcadosOcp), with the given integrator and QP solver."""
    from acados.acados_template import AcadosModel, AcadosOcp

    m, N, nx, nu, fns = problem.meta, problem.N, problem.nx, problem.nu, problem.ocp
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    p = ca.SX.sym("p", fns.n_parameters)
    values = fns.symbols(x, u, p)
    model = AcadosModel()
    model.name = f"pulley_{integrator.lower()}_{qp_solver.split('_')[0].lower()}_{cond_N}"  # unique per solver
    model.x, model.u, model.p = x, u, p
    if integrator == "DISCRETE":
        model.disc_dyn_expr = fns.F(x, u)
    else:
        xdot = ca.SX.sym("xdot", nx)
        model.xdot = xdot
        model.f_expl_expr = fns.f(x, u)
        model.f_impl_expr = xdot - model.f_expl_expr
    model.cost_y_expr = call_by_name(fns.stage, values)
    model.cost_y_expr_e = call_by_name(fns.terminal, values)
    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = N
    ocp.code_export_directory = str(directory / "c_generated_code")
    nr, nr_e = fns.stage.nnz_out(0), fns.terminal.nnz_out(0)
    # acados scales each stage cost by its time step (not the terminal one): W = I / dt gives 1/2 |r|^2
    ocp.cost.cost_type, ocp.cost.cost_type_e = "NONLINEAR_LS", "NONLINEAR_LS"
    ocp.cost.W, ocp.cost.yref = np.eye(nr) / problem.dt, np.zeros(nr)
    ocp.cost.W_e, ocp.cost.yref_e = np.eye(nr_e), np.zeros(nr_e)
    b = m["bounds"]
    c = ocp.constraints
    c.x0 = np.asarray(m["x_start"])
    c.idxbu, c.lbu, c.ubu = np.arange(nu), np.asarray(b["u_low"]), np.asarray(b["u_high"])
    c.idxbx, c.lbx, c.ubx = np.asarray(b["x_index"]), np.asarray(b["x_low"]), np.asarray(b["x_high"])
    c.idxbx_e, c.lbx_e, c.ubx_e = c.idxbx, c.lbx, c.ubx
    if problem.ng:
        # soft inequality rows g <= 0 with a slack each, l1 + l2 exact penalty (scaled by dt at the stages)
        prices = m["soft_rows"]
        l1, l2 = np.asarray(prices["l1"]), np.asarray(prices["l2"])
        ng = problem.ng
        model.con_h_expr = call_by_name(fns.rows, values)
        c.lh, c.uh, c.idxsh = np.full(ng, NO_LOWER), np.zeros(ng), np.arange(ng)
        ocp.cost.zl, ocp.cost.zu = l1 / problem.dt, l1 / problem.dt
        ocp.cost.Zl, ocp.cost.Zu = l2 / problem.dt, l2 / problem.dt
        if fns.rows_terminal is not None:
            model.con_h_expr_e = call_by_name(fns.rows_terminal, values)
        else:  # the stage rows without input (Gu[N] = 0)
            model.con_h_expr_e = ca.substitute(model.con_h_expr, u, ca.DM.zeros(nu))
        ng_e = model.con_h_expr_e.numel()
        c.lh_e, c.uh_e, c.idxsh_e = np.full(ng_e, NO_LOWER), np.zeros(ng_e), np.arange(ng_e)
        ocp.cost.zl_e, ocp.cost.zu_e = l1[:ng_e], l1[:ng_e]
        ocp.cost.Zl_e, ocp.cost.Zu_e = l2[:ng_e], l2[:ng_e]
    ocp.parameter_values = np.zeros(fns.n_parameters)
    o = ocp.solver_options
    o.tf = N * problem.dt
    o.nlp_solver_type = "SQP_RTI"
    o.hessian_approx = "GAUSS_NEWTON"
    o.integrator_type = integrator
    if integrator == "ERK":
        o.sim_method_num_stages, o.sim_method_num_steps = 4, m["rk4_steps"]  # classic RK4, as the project's
    o.qp_solver = qp_solver
    if qp_solver.startswith("PARTIAL_CONDENSING"):
        o.qp_solver_cond_N = cond_N
    o.qp_solver_iter_max = m.get("qp_max_iter", 100)
    tolerance = m.get("qp_tolerance", 1e-7)
    o.qp_tol_stat = o.qp_tol_eq = o.qp_tol_ineq = o.qp_tol_comp = tolerance
    o.print_level = 0
    o.ext_fun_compile_flags = "-O3"
    return ocp


class DirectAccess:
    """Per-stage sets and gets of the iterate and parameters through acados' C functions (``ocp_nlp_out_set``,
    ``ocp_nlp_out_get``, ``<model>_acados_update_params``) with their argument types bound once, on rows of
    preallocated arrays: what acados_template's ``set``/``get`` call, without their per-call checks, dimension
    queries and allocations."""

    def __init__(self, solver) -> None:
        # a wrapper of its own: acados_template rebinds the argument types of its wrapper's functions on each call
        lib = CDLL(solver.shared_lib._name)
        self.out_set, self.out_get = lib.ocp_nlp_out_set, lib.ocp_nlp_out_get
        for function in (self.out_set, self.out_get):
            function.argtypes = [c_void_p, c_void_p, c_void_p, c_int, c_char_p, c_void_p]
        self.update_params = getattr(lib, f"{solver.model_name}_acados_update_params")
        self.update_params.argtypes = [c_void_p, c_int, c_void_p, c_int]
        self.update_params.restype = c_int
        self.handles = (solver.nlp_config, solver.nlp_dims, solver.nlp_out)
        self.capsule = solver.capsule

    def set_rows(self, field: bytes, rows: np.ndarray) -> None:
        rows = np.ascontiguousarray(rows, dtype=np.float64)
        base, stride = rows.ctypes.data, rows.strides[0]
        for k in range(rows.shape[0]):
            self.out_set(*self.handles, k, field, base + k * stride)

    def get_rows(self, field: bytes, out: np.ndarray) -> np.ndarray:
        base, stride = out.ctypes.data, out.strides[0]
        for k in range(out.shape[0]):
            self.out_get(*self.handles, k, field, base + k * stride)
        return out

    def set_parameters(self, stage: int, values: np.ndarray) -> None:
        values = np.ascontiguousarray(values, dtype=np.float64)
        if self.update_params(self.capsule, stage, values.ctypes.data, values.size) != 0:
            raise RuntimeError(f"acados refused the parameters of stage {stage}")


class Controller:
    """One acados solver flying as RTI: embed the measurement, solve, take u_0, shift the iterate."""

    def __init__(self, problem: ExportedOcp, solver, two_phase: bool = False, direct: bool = False) -> None:
        self.problem, self.solver, self.two_phase = problem, solver, two_phase
        self.direct = DirectAccess(solver) if direct else None
        self.ps = np.asarray(problem.meta["node_parameters"], dtype=float)
        self.xs = self.us = self.parameters = None
        self.prepared = False

    def reset(self) -> None:
        """Forget the iterate (the next step starts from the measurement and the hover input)."""
        self.solver.reset()
        # both phases in one solve (a two-phase controller sharing this solver leaves rti_phase at 1)
        self.solver.options_set("rti_phase", 0)
        self.xs = self.us = self.parameters = None
        self.prepared = False

    def _set_iterate_and_parameters(self) -> None:
        s, N = self.solver, self.problem.N
        ws = self.problem.windows(self.xs, self.ps)
        parameters = self.problem.ocp.stage_parameters(self.ps, ws)
        changed = np.ones(N + 1, dtype=bool) if self.parameters is None else \
            np.any(parameters != self.parameters, axis=0)
        self.parameters = parameters
        if self.direct is not None:
            columns = np.ascontiguousarray(parameters.T)
            for k in np.flatnonzero(changed):
                self.direct.set_parameters(int(k), columns[k])
            self.direct.set_rows(b"x", self.xs)
            self.direct.set_rows(b"u", self.us)
            return
        for k in range(N + 1):
            if changed[k]:  # only the stages whose parameters (mostly the frozen windows) changed
                s.set(k, "p", parameters[:, k])
            s.set(k, "x", self.xs[k])
        for k in range(N):
            s.set(k, "u", self.us[k])

    def _shift(self) -> tuple[np.ndarray, np.ndarray]:
        """The solution, and the iterate shifted by one interval (last node repeated), set as the next guess."""
        s, N = self.solver, self.problem.N
        if self.direct is not None:
            xs = self.direct.get_rows(b"x", np.empty((N + 1, self.problem.nx)))
            us = self.direct.get_rows(b"u", np.empty((N, self.problem.nu)))
        else:
            xs = np.array([s.get(k, "x") for k in range(N + 1)])
            us = np.array([s.get(k, "u") for k in range(N)])
        self.xs, self.us = np.vstack([xs[1:], xs[-1:]]), np.vstack([us[1:], us[-1:]])
        return xs, us

    def _stats(self) -> dict:
        out = {}
        for name in TIMERS:
            try:
                out[name] = float(np.ravel(self.solver.get_stats(name))[0])
            except Exception:  # acados raises Exception for a timer this version does not have
                continue
        out["qp_iter"] = int(np.sum(self.solver.get_stats("qp_iter")))
        return out

    def step(self, x_hat: np.ndarray, ps: np.ndarray | None) -> dict:
        if ps is not None:
            self.ps = ps
        s, N = self.solver, self.problem.N
        if self.two_phase:
            return self._two_phase_step(x_hat)
        start = time.perf_counter()
        if self.xs is None:
            self.xs, self.us = np.tile(x_hat, (N + 1, 1)), np.tile(self.problem.meta["u_des"], (N, 1))
        self.xs[0] = x_hat
        self._set_iterate_and_parameters()
        s.set(0, "lbx", x_hat)
        s.set(0, "ubx", x_hat)
        status = s.solve()
        u0 = s.get(0, "u")
        feedback = time.perf_counter() - start
        xs, _ = self._shift()
        total = time.perf_counter() - start
        stats = self._stats()  # read after the clock stops: not part of the step
        return {"u": u0.tolist(), "xs": xs.tolist(), "status": int(status), "total": total, "feedback": feedback,
                "acados": stats}

    def _two_phase_step(self, x_hat: np.ndarray) -> dict:
        """Feedback (embed x_hat, rti_phase 2, u_0), then shift and prepare the next step (rti_phase 1)."""
        s, N = self.solver, self.problem.N
        start = time.perf_counter()
        if not self.prepared:  # first step: prepare at the measurement
            if self.xs is None:
                self.xs, self.us = np.tile(x_hat, (N + 1, 1)), np.tile(self.problem.meta["u_des"], (N, 1))
            self.xs[0] = x_hat
            self._set_iterate_and_parameters()
            s.options_set("rti_phase", 1)
            s.solve()
        feedback_start = time.perf_counter()
        s.set(0, "lbx", x_hat)
        s.set(0, "ubx", x_hat)
        s.options_set("rti_phase", 2)
        status = s.solve()
        u0 = s.get(0, "u")
        feedback = time.perf_counter() - feedback_start
        reading = time.perf_counter()
        feedback_stats = self._stats()  # read now (the preparation overwrites them); not part of the step
        reading = time.perf_counter() - reading
        xs, _ = self._shift()
        self._set_iterate_and_parameters()  # windows at the predicted next state (no measurement yet)
        s.options_set("rti_phase", 1)
        s.solve()
        self.prepared = True
        total = time.perf_counter() - start - reading
        preparation_stats = self._stats()
        return {"u": u0.tolist(), "xs": xs.tolist(), "status": int(status), "total": total, "feedback": feedback,
                "acados": {**{"feedback_" + k: v for k, v in feedback_stats.items()},
                           **{"preparation_" + k: v for k, v in preparation_stats.items()}}}


def solver_for(problem: ExportedOcp, integrator: str, qp_solver: str, cond_N: int, cache: Path) -> tuple:
    """A built acados solver (cached on disk by a hash of the export and options) and what building cost."""
    from acados.acados_template import AcadosOcpSolver

    formulation = inspect.getsource(build_ocp) + repr(NO_LOWER)  # a changed formulation is rebuilt
    key = hashlib.sha256(f"{problem.digest()}/{integrator}/{qp_solver}/{cond_N}/{formulation}".encode()
                         ).hexdigest()[:16]
    directory = cache / f"{integrator.lower()}-{qp_solver.lower()}-{cond_N}-{key}"
    directory.mkdir(parents=True, exist_ok=True)
    ocp = build_ocp(problem, integrator, qp_solver, cond_N, directory)
    json_file = str(directory / "acados_ocp.json")
    marker = directory / "built"
    start = time.perf_counter()
    cached = marker.exists()
    cwd = os.getcwd()
    os.chdir(directory)  # acados writes some files into the working directory
    try:
        solver = AcadosOcpSolver(ocp, json_file=json_file, build=not cached, generate=not cached, verbose=False)
    finally:
        os.chdir(cwd)
    marker.write_text("ok\n")
    return solver, {"build_s": time.perf_counter() - start, "cache_hit": cached, "directory": directory.name}


def main() -> int:
    export, cache = sys.argv[1], Path(sys.argv[2])
    protocol = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # everything else written to stdout (compilers, acados) goes to stderr
    problem = ExportedOcp(export)
    solvers, controllers = {}, {}
    active = None
    for line in sys.stdin:
        request = json.loads(line)
        command = request["cmd"]
        if command == "build":
            reply = {"check_errors": problem.check_errors, "ng": problem.ng, "n_w": problem.n_w,
                     "casadi": ca.__version__, "configs": {}}
            for config in request["configs"]:
                # one solver per options: acados 0.2's update_qp_solver_cond_N recreates a solver that solves a
                # different QP (its first input differs from a freshly built one), so it is not used
                key = (config["integrator"], config["qp_solver"], config.get("cond_N", problem.N))
                if key not in solvers:
                    solvers[key] = solver_for(problem, *key, cache)
                solver, info = solvers[key]
                controllers[config["name"]] = (Controller(problem, solver, config.get("two_phase", False),
                                                          config.get("direct", False)), config)
                reply["configs"][config["name"]] = info
        elif command == "reset":
            active = controllers[request["config"]][0]
            active.reset()
            reply = {"ok": True}
        elif command == "start":  # the first iterate: a converged start plan (N + 1, nx), (N, nu)
            active.xs, active.us = np.asarray(request["xs"], dtype=float), np.asarray(request["us"], dtype=float)
            reply = {"ok": True}
        elif command == "step":
            ps = np.asarray(request["ps"], dtype=float) if request.get("ps") is not None else None
            reply = active.step(np.asarray(request["x"], dtype=float), ps)
        elif command == "quit":
            return 0
        else:
            reply = {"error": f"unknown command {command!r}"}
        protocol.write(json.dumps(reply) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
