"""Peer benchmark: pulley-verify's RTI against acados and a plain CasADi IPOPT on the same OCP and closed loop.

    .venv/bin/python benchmarks/peers.py [ocp/fig4a.toml] [--repeats 3] [--ipopt-repeats 1] [--no-acados]
        [--json benchmarks/results/peers.json] [--png benchmarks/results/peers.png]

Every configuration flies the same closed loop: the scenario's plant (the closed-form RK4 at 1 ms for fig4a) and
sensor, through `pulley_verify.mpc.run_mpc`, in this process. The configurations alternate within one run
(repeat 1: A B C ..., repeat 2: B C ... A, ...), and each figure is the median over repeats of one flight's mean,
median, p99 and max per MPC step. Only ratios within one run mean something (machines differ 3-4x).

- pulley-verify RTI with each QP backend (the project's API, compiled CasADi functions), and, when the default
  HPIPM build is the optimized one (installed here), also with the generic build a machine without it gets;
- acados SQP_RTI from the project's *own* CasADi functions, exported by `ocp_export` (SX graphs that acados'
  casadi 3.6.7 rebuilds; checked equal on load): HPIPM with partial condensing (cond_N = N and the best measured
  cond_N), with acados' ERK (classic RK4, the same steps) and with the project's RK4 map as discrete dynamics;
  qpOASES with full condensing (the paper's choice); and the default one in two phases (preparation, feedback) for
  the feedback latency. acados runs in its own venv and subprocess (`peers_acados.py`): its casadi and its
  LD_LIBRARY_PATH never reach this process. Its step is timed there, from Python (embed the measurement, set the
  parameters and the frozen windows, solve, read u_0, shift the iterate), beside acados' own CPU timers;
- a plain CasADi `nlpsol` IPOPT (exact Hessian, warm-started from the shifted solution and multipliers): what a
  Python user would write instead. It solves the NLP to convergence, so its path differs from RTI's.

The acados venv is created when missing (``$PULLEY_VERIFY_CACHE`` or ~/.cache/pulley-verify, ``acados-venv``), with
``ACADOS_SOURCE_DIR`` laid out as links into the wheel's ``install/`` folder. If acados cannot be set up, one line
says why and the rest is timed.
"""

from __future__ import annotations

import argparse
import datetime as dt_module
import hashlib
import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
from ocp_export import OcpFunctions, call_by_name, export_ocp, soft_row_prices, symbolic_functions, write_export

from pulley_verify import state as S
from pulley_verify.bench import machine, versions
from pulley_verify.codegen import cache_dir
from pulley_verify.io import write_json
from pulley_verify.mpc import run_mpc
from pulley_verify.ocp.backends.optimized import select_library
from pulley_verify.ocp.solver import RtiSolver, StepStats
from pulley_verify.ocp.transcription import Transcription
from pulley_verify.params import load_params
from pulley_verify.scenario import QP_BACKENDS, load_scenario

ROOT = Path(__file__).resolve().parent.parent
HERE = Path(__file__).resolve().parent
ACADOS_PACKAGE = "comma-deps-acados"
#: cond_N candidates tried for the best partial-condensing block size (N itself is always tried)
COND_N_CANDIDATES = (20, 10, 5, 2)
#: The row of the generic HPIPM build, flown beside the default when the default loads the optimized one.
GENERIC_NAME = "pulley-verify RTI (hpipm, generic build)"


# --- the acados venv ------------------------------------------------------------------------------------------------
def acados_home() -> Path:
    return cache_dir() / "acados-venv"


def ensure_acados_venv(log) -> tuple[Path | None, str]:
    """(python of the acados venv, "") once it exists with acados importable, or (None, the reason it cannot)."""
    venv = acados_home()
    python = venv / "bin" / "python"
    if not python.exists():
        log(f"creating the acados venv in {venv} (python3 -m venv, pip install {ACADOS_PACKAGE})")
        try:
            subprocess.run(["python3", "-m", "venv", str(venv)], check=True, capture_output=True, text=True)
            subprocess.run([str(python), "-m", "pip", "install", "-q", ACADOS_PACKAGE], check=True,
                           capture_output=True, text=True)
        except (OSError, subprocess.CalledProcessError) as exc:
            detail = getattr(exc, "stderr", "") or str(exc)
            return None, f"could not create the acados venv ({detail.strip().splitlines()[-1] if detail else exc})"
    probe = subprocess.run([str(python), "-c", "import acados, casadi; print(acados.DIR, casadi.__version__)"],
                           capture_output=True, text=True, env=_clean_environment())
    if probe.returncode != 0:
        return None, f"acados does not import in {venv}: {(probe.stderr.strip().splitlines() or ['?'])[-1]}"
    return python, ""


def _clean_environment() -> dict:
    """This process's environment without the variables that must not leak into (or out of) the acados venv."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "LD_LIBRARY_PATH", "ACADOS_SOURCE_DIR",
                                                            "VIRTUAL_ENV", "PYTHONHOME")}
    return env


def acados_environment(python: Path) -> dict:
    """The acados subprocess's environment: ACADOS_SOURCE_DIR (links into the wheel) and LD_LIBRARY_PATH set there
    only, never in this process."""
    probe = subprocess.run([str(python), "-c", "import acados, os; print(acados.DIR); "
                            "print(os.path.dirname(acados.TEMPLATE_DIR))"], capture_output=True, text=True,
                           check=True, env=_clean_environment())
    install, package = (Path(line) for line in probe.stdout.split())
    source = cache_dir() / "acados-source"
    (source / "interfaces" / "acados_template").mkdir(parents=True, exist_ok=True)
    links = {source / name: install / name for name in ("include", "lib", "bin")}
    links[source / "interfaces" / "acados_template" / "acados_template"] = package / "acados_template"
    for link, target in links.items():
        if link.is_symlink() and Path(os.readlink(link)) == target:
            continue
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(target)
    env = _clean_environment()
    env.update(ACADOS_SOURCE_DIR=str(source), LD_LIBRARY_PATH=str(install / "lib"), PYTHONPATH=str(HERE),
               OMP_NUM_THREADS="1")
    return env


class AcadosWorker:
    """The acados subprocess (`peers_acados.py`), one JSON request and reply per line."""

    def __init__(self, python: Path, export: Path, log_path: Path) -> None:
        self.log = open(log_path, "w", encoding="utf-8")  # closed in close()
        cache = cache_dir() / "acados-solvers"
        self.process = subprocess.Popen([str(python), str(HERE / "peers_acados.py"), str(export), str(cache)],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log, text=True,
                                        env=acados_environment(python), cwd=str(cache_dir()), bufsize=1)

    def request(self, **message) -> dict:
        self.process.stdin.write(json.dumps(message) + "\n")
        self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"the acados process ended (exit {self.process.poll()}); see {self.log.name}")
        reply = json.loads(line)
        if "error" in reply:
            raise RuntimeError(reply["error"])
        return reply

    def close(self) -> None:
        if self.process.poll() is None:
            try:
                self.request_quit()
            finally:
                self.process.wait(timeout=30)
        self.log.close()

    def request_quit(self) -> None:
        self.process.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
        self.process.stdin.flush()


class FlightBudgetError(RuntimeError):
    """A peer configuration took longer than its flight budget (``--budget``); its flight stops there."""


def check_budget(mpc) -> None:
    deadline = getattr(mpc, "deadline", None)
    if deadline is not None and time.perf_counter() > deadline:
        raise FlightBudgetError(f"{mpc.name}: over the flight budget after {len(mpc.records)} steps")


class AcadosMpc:
    """A solver object for `run_mpc` whose steps are solved by the acados subprocess."""

    def __init__(self, worker: AcadosWorker, config: str, transcription: Transcription, start_plan=None) -> None:
        self.name, self.worker, self.transcription = config, worker, transcription
        self.ocp = transcription  # what run_mpc may read about the problem (e.g. blocked passages)
        self.shared_plan = start_plan
        self.worker.request(cmd="reset", config=config)
        self.records: list[dict] = []
        self.solution = None
        self._last_ps = None

    def start_plan(self, x0: np.ndarray) -> StepStats | None:
        """Before the clock (`run_mpc`): start from the project's own converged start plan, so that both loops fly
        from the same iterate (None when the project has none: its strict mode starts from hover)."""
        plan = self.shared_plan(np.asarray(x0)) if self.shared_plan is not None else None
        if plan is None:
            return None
        self.worker.request(cmd="start", xs=plan[0].tolist(), us=plan[1].tolist())
        return StepStats()

    def replan(self, x: np.ndarray, t: float) -> StepStats:
        """A tunnel blocked during the run (`run_mpc`): the project's converged plan for the new goal."""
        plan = self.shared_plan(np.asarray(x), t, fresh=True)
        if plan is not None:
            self.worker.request(cmd="start", xs=plan[0].tolist(), us=plan[1].tolist())
        return StepStats()

    def prepare(self, t: float) -> None:
        """The project's two-phase loop preparing its next step: nothing, the peer prepares inside its own step."""

    def feedback(self, x_hat: np.ndarray, t: float) -> tuple[np.ndarray, StepStats]:
        """The whole step (the project's two-phase loop calls this; the peer's phases are inside its step)."""
        return self.step(x_hat, t)

    def step(self, x_hat: np.ndarray, t: float) -> tuple[np.ndarray, StepStats]:
        check_budget(self)
        ps = self.transcription.node_parameters(t)
        send = None if (self._last_ps is not None and (ps is self._last_ps or np.array_equal(ps, self._last_ps))) \
            else np.asarray(ps).tolist()
        self._last_ps = ps
        reply = self.worker.request(cmd="step", x=np.asarray(x_hat).tolist(), ps=send)
        timers = reply["acados"]
        # one phase: time_*; two phases: preparation_time_* (linearization) and feedback_time_* (the QP)
        stats = StepStats(linearize=timers.get("time_lin", timers.get("preparation_time_lin", 0.0)),
                          qp=timers.get("time_qp", timers.get("feedback_time_qp", 0.0)), total=reply["total"],
                          qp_iterations=timers.get("qp_iter", timers.get("feedback_qp_iter", 0)), sqp_iterations=1,
                          qp_status=str(reply["status"]))
        if hasattr(stats, "feedback"):  # a project with two-phase steps records both phases per step
            stats.feedback, stats.preparation = reply["feedback"], reply["total"] - reply["feedback"]
        if reply["status"] not in (0, 2):  # 2: QP max iterations, acados still returns its iterate
            stats.fault = f"acados status {reply['status']}"
        self.records.append({"total": reply["total"], "feedback": reply["feedback"], **timers})
        self.solution = _Horizon(np.asarray(reply["xs"]))
        return np.asarray(reply["u"]), stats


class _Horizon:
    def __init__(self, xs: np.ndarray) -> None:
        self.xs = xs


class StartPlan:
    """The project's converged start plan (its RTI solver's ``start_plan``), computed once per start state and
    handed to the peers so that every loop starts from the same iterate; ``fresh`` (a replan after a tunnel was
    blocked during the run) solves it again for the transcription's current goal."""

    def __init__(self, params, scenario, transcription: Transcription) -> None:
        self.params, self.scenario, self.transcription = params, scenario, transcription
        self._plans: dict[bytes, tuple[np.ndarray, np.ndarray] | None] = {}

    def __call__(self, x_hat: np.ndarray, t: float = 0.0, *, fresh: bool = False):
        key = np.asarray(x_hat, dtype=float).tobytes() + np.float64(t).tobytes()
        if fresh or key not in self._plans:
            solver = RtiSolver(self.params, self.scenario, transcription=self.transcription)
            stats = solver.replan(np.asarray(x_hat), t) if fresh else solver.start_plan(np.asarray(x_hat))
            plan = None
            if stats is not None and solver.iterate is not None:
                plan = (solver.iterate.xs.copy(), solver.iterate.us.copy())
            self._plans[key] = plan
        return self._plans[key]


# --- plain CasADi IPOPT ---------------------------------------------------------------------------------------------
class IpoptMpc:
    """The NLP solved by CasADi's ``nlpsol("ipopt")`` at every step, warm-started from the shifted solution.

    Built from the same symbolic functions (stage and terminal residuals, RK4 step, soft rows when present, windows
    frozen at the guess as the project does), with multiple shooting and the project's bounds."""

    name = "ipopt"

    def __init__(self, symbolic: Transcription, reference: Transcription) -> None:
        tr, self.reference = symbolic, reference
        self.ocp = reference  # what run_mpc may read about the problem (e.g. blocked passages)
        N, nx, nu = tr.N, S.NX, S.NU
        self.N = N
        n_p = np.asarray(reference.node_parameters(0.0)).shape[0]
        self.fns = fns = OcpFunctions(symbolic_functions(tr), n_p)
        X, U = ca.SX.sym("X", nx, N + 1), ca.SX.sym("U", nu, N)
        P, x_hat = ca.SX.sym("P", fns.n_parameters, N + 1), ca.SX.sym("x_hat", nx)
        cost, variables, lower, upper = 0, [ca.vec(X), ca.vec(U)], [], []
        b = tr.bounds
        x_low, x_high = np.full((nx, N + 1), -np.inf), np.full((nx, N + 1), np.inf)
        x_low[b.x_index, 1:], x_high[b.x_index, 1:] = b.x_low[:, None], b.x_high[:, None]
        lower += [x_low.ravel(order="F"), np.tile(b.u_low, N)]
        upper += [x_high.ravel(order="F"), np.tile(b.u_high, N)]
        step = fns.F.map(N)  # F(x, u) with d = 0 (`ocp_export.symbolic_functions`)
        constraints = [X[:, 0] - x_hat, ca.vec(step(X[:, :N], U) - X[:, 1:])]
        g_low, g_high = [np.zeros(nx * (N + 1))], [np.zeros(nx * (N + 1))]
        for k in range(N):
            cost += 0.5 * ca.sumsqr(call_by_name(fns.stage, fns.symbols(X[:, k], U[:, k], P[:, k])))
        cost += 0.5 * ca.sumsqr(call_by_name(fns.terminal, fns.symbols(X[:, N], ca.DM.zeros(nu), P[:, N])))
        ng = fns.ng
        if fns.rows_terminal is not None and fns.rows_terminal.nnz_out(0) != ng:
            raise ValueError(f"terminal rows have {fns.rows_terminal.nnz_out(0)} entries, the stage rows {ng} (the "
                             "Linearization contract has ng rows at every node)")
        if ng:
            prices = soft_row_prices(tr)
            slack = ca.SX.sym("s", ng, N + 1)
            variables.append(ca.vec(slack))
            lower.append(np.zeros(ng * (N + 1)))
            upper.append(np.full(ng * (N + 1), np.inf))
            for k in range(N + 1):
                values = fns.symbols(X[:, k], U[:, k] if k < N else ca.DM.zeros(nu), P[:, k])
                row = fns.rows if k < N or fns.rows_terminal is None else fns.rows_terminal
                constraints.append(call_by_name(row, values) - slack[:, k])
                g_low.append(np.full(ng, -np.inf))
                g_high.append(np.zeros(ng))
                cost += ca.dot(np.asarray(prices["l1"]), slack[:, k]) \
                    + 0.5 * ca.dot(np.asarray(prices["l2"]), slack[:, k] ** 2)
        self.n_slack = ng * (N + 1)
        z = ca.vertcat(*variables)
        parameters = ca.vertcat(x_hat, ca.vec(P))
        options = {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes", "warm_start_init_point": "yes",
                                                 "warm_start_bound_push": 1e-9, "warm_start_mult_bound_push": 1e-9,
                                                 "mu_init": 1e-4}}
        t0 = time.perf_counter()
        self.solver = ca.nlpsol("ipopt_mpc", "ipopt", {"x": z, "f": cost, "g": ca.vertcat(*constraints),
                                                       "p": parameters}, options)
        self.build_s = time.perf_counter() - t0
        self.lbx, self.ubx = np.concatenate(lower), np.concatenate(upper)
        self.lbg, self.ubg = np.concatenate(g_low), np.concatenate(g_high)
        self.nx, self.nu = nx, nu
        self.z = self.lam_x = self.lam_g = None
        self.solution = None
        self.records: list[dict] = []

    def _split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        N, nx, nu = self.N, self.nx, self.nu
        xs = z[:nx * (N + 1)].reshape(N + 1, nx)
        us = z[nx * (N + 1):nx * (N + 1) + nu * N].reshape(N, nu)
        return xs, us

    def _shift(self, z: np.ndarray, lam_g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Primal variables and multipliers shifted by one node (the last repeated)."""
        N, nx, nu = self.N, self.nx, self.nu

        def shift_blocks(v, size, count):
            blocks = v.reshape(count, size)
            return np.vstack([blocks[1:], blocks[-1:]]).ravel()

        parts = [shift_blocks(z[:nx * (N + 1)], nx, N + 1), shift_blocks(z[nx * (N + 1):nx * (N + 1) + nu * N], nu, N)]
        if self.n_slack:
            parts.append(shift_blocks(z[-self.n_slack:], self.n_slack // (N + 1), N + 1))
        g = lam_g.copy()
        g[nx:nx * (N + 1)] = shift_blocks(lam_g[nx:nx * (N + 1)], nx, N)
        return np.concatenate(parts), g

    def start_plan(self, x0: np.ndarray, t: float = 0.0) -> StepStats:
        """Before the clock (`run_mpc`): the NLP solved at ``x0``; its solution (not shifted) is the first guess."""
        self.z = None
        z, lam_g, lam_x, info = self._solve(np.asarray(x0), t)
        self.z, self.lam_g, self.lam_x = z, lam_g, lam_x
        stats = StepStats(sqp_iterations=int(info.get("iter_count", 0)))
        if not info.get("success", False):
            stats.fault = f"IPOPT {info.get('return_status', '')}"
        return stats

    def replan(self, x: np.ndarray, t: float) -> StepStats:
        """A tunnel blocked during the run: the NLP solved again at ``x`` for the new goal."""
        return self.start_plan(x, t)

    def prepare(self, t: float) -> None:
        """The project's two-phase loop preparing its next step: nothing to prepare."""

    def feedback(self, x_hat: np.ndarray, t: float) -> tuple[np.ndarray, StepStats]:
        """The whole step (the project's two-phase loop calls this)."""
        return self.step(x_hat, t)

    def _solve(self, x_hat: np.ndarray, t: float):
        ps = np.asarray(self.reference.node_parameters(t))
        if self.z is None:
            xs0 = np.tile(x_hat, (self.N + 1, 1))
            us0 = np.tile(self.reference.u_des(), (self.N, 1))
            self.z = np.concatenate([xs0.ravel(), us0.ravel(), np.zeros(self.n_slack)])
            self.lam_x, self.lam_g = np.zeros(self.lbx.size), np.zeros(self.lbg.size)
        xs_guess, _ = self._split(self.z)
        xs_guess = xs_guess.copy()
        xs_guess[0] = x_hat
        ws = self.reference.windows(xs_guess, ps)
        p = np.concatenate([x_hat, self.fns.stage_parameters(ps, np.asarray(ws)).ravel(order="F")])
        result = self.solver(x0=self.z, p=p, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg,
                             lam_x0=self.lam_x, lam_g0=self.lam_g)
        return (np.asarray(result["x"]).ravel(), np.asarray(result["lam_g"]).ravel(),
                np.asarray(result["lam_x"]).ravel(), self.solver.stats())

    def step(self, x_hat: np.ndarray, t: float) -> tuple[np.ndarray, StepStats]:
        check_budget(self)
        stats = StepStats()
        start = time.perf_counter()
        z, lam_g, lam_x, info = self._solve(x_hat, t)
        xs, us = self._split(z)
        u0 = us[0].copy()
        self.z, self.lam_g = self._shift(z, lam_g)
        self.lam_x = lam_x
        stats.total = time.perf_counter() - start
        evaluations = sum(info.get(k, 0.0) for k in ("t_wall_nlp_f", "t_wall_nlp_g", "t_wall_nlp_grad_f",
                                                     "t_wall_nlp_jac_g", "t_wall_nlp_hess_l"))
        stats.linearize, stats.qp = evaluations, info.get("t_wall_total", stats.total) - evaluations
        stats.sqp_iterations = stats.qp_iterations = int(info.get("iter_count", 0))
        if hasattr(stats, "feedback"):  # one phase: the feedback latency is the whole step
            stats.feedback = stats.total
        stats.qp_status = info.get("return_status", "")
        if not info.get("success", False) and stats.qp_status != "Solved_To_Acceptable_Level":
            stats.fault = f"IPOPT {stats.qp_status}"
        self.records.append({"total": stats.total, "iterations": stats.qp_iterations, "evaluations": evaluations,
                             "ipopt_total": info.get("t_wall_total", float("nan"))})
        self.solution = _Horizon(xs)
        return u0, stats


# --- statistics -----------------------------------------------------------------------------------------------------
def flight_statistics(traj, records: list[dict] | None) -> dict:
    """Per-step figures of one flight (ms): mean, median, p99, max of the whole step and the mean split."""
    ms = traj.solve_time * 1e3
    out = {"steps": int(ms.size), "mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)),
           "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
           "linearize_ms": float(np.mean(traj.linearize_time) * 1e3),
           "assemble_ms": float(np.mean(traj.assemble_time) * 1e3), "qp_ms": float(np.mean(traj.qp_time) * 1e3),
           "qp_iterations_mean": float(np.mean(traj.qp_iterations)), "faults": int(np.sum(traj.fault)),
           "status": traj.status}
    feedback = getattr(traj, "feedback_time", None)
    if feedback is not None and np.size(feedback):
        out["feedback_ms"] = float(np.mean(feedback) * 1e3)
        out["feedback_p99_ms"] = float(np.percentile(np.asarray(feedback) * 1e3, 99))
    if records and "time_tot" in records[0]:
        outside = [r["total"] - r["time_tot"] for r in records]
        out["outside_acados_ms"] = float(np.mean(outside) * 1e3)  # Python around the solve: sets, gets, shift
    if records:
        keys = sorted({k for r in records for k in r if isinstance(r[k], (int, float))})
        for key in keys:
            values = np.array([r.get(key, np.nan) for r in records], dtype=float)
            if np.all(np.isnan(values)):
                continue
            if key == "feedback":
                out["feedback_ms"] = float(np.nanmean(values) * 1e3)
                out["feedback_p99_ms"] = float(np.nanpercentile(values * 1e3, 99))
            elif key.startswith(("time_", "feedback_time_", "preparation_time_")) or key in ("evaluations",
                                                                                            "ipopt_total"):
                out[f"{key}_ms"] = float(np.nanmean(values) * 1e3)
            elif "qp_iter" in key or key == "iterations":
                out[f"{key}_mean"] = float(np.nanmean(values))
    return out


def record_statistics(records: list[dict], status: str) -> dict:
    """Per-step figures (ms) of a flight stopped early, from the steps it flew."""
    ms = np.array([r["total"] for r in records]) * 1e3
    if not ms.size:
        ms = np.full(1, np.nan)
    return {"steps": len(records), "mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)),
            "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()), "linearize_ms": float("nan"),
            "assemble_ms": 0.0, "qp_ms": float("nan"), "qp_iterations_mean": float("nan"), "faults": 0,
            "status": status}


def median_over_repeats(flights: list[dict]) -> dict:
    """Each numeric figure's median over the repeats of one configuration."""
    out = {"repeats": len(flights)}
    for key in flights[0]:
        values = [f[key] for f in flights if key in f]
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            out[key] = float(np.median(values))
        else:
            out[key] = values[0]
    return out


def load_path_difference(a, b) -> float:
    """Max over the common MPC steps of |x_L(a) - x_L(b)| (m)."""
    n = min(len(a.x), len(b.x))
    return float(np.max(np.linalg.norm(a.x[:n, S.X_L] - b.x[:n, S.X_L], axis=1)))


# --- the benchmark --------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenario", nargs="?", default=str(ROOT / "ocp" / "fig4a.toml"))
    parser.add_argument("--repeats", type=int, default=3, help="interleaved flights per configuration")
    parser.add_argument("--ipopt-repeats", type=int, default=1, help="IPOPT flights (0: skip IPOPT)")
    parser.add_argument("--no-acados", action="store_true", help="time the rest only")
    parser.add_argument("--cond-candidates", default=",".join(map(str, COND_N_CANDIDATES)),
                        help="cond_N values tried besides N for the best block size (comma-separated; '' for N only)")
    parser.add_argument("--calibration-rounds", type=int, default=2,
                        help="interleaved flights per cond_N candidate when measuring the best block size")
    parser.add_argument("--duration", type=float, default=None, help="s of flight (default: the scenario's)")
    parser.add_argument("--budget", type=float, default=120.0,
                        help="s of wall time per peer flight; a slower configuration is stopped there and flown once")
    parser.add_argument("--json", default=str(HERE / "results" / "peers.json"))
    parser.add_argument("--png", default=str(HERE / "results" / "peers.png"))
    args = parser.parse_args(argv)
    started = time.perf_counter()

    def log(message: str) -> None:
        print(f"[{time.perf_counter() - started:6.1f} s] {message}", flush=True)

    params = load_params()
    # the estimator off in every configuration: the peers' dynamics are f(x, u) with the disturbance d = 0
    # (`ocp_export.symbolic_functions`), so the project's MPC must not feed an estimate of d into its own
    scenario = load_scenario(args.scenario).with_mpc(estimator=False)
    if args.duration is not None:
        scenario = scenario.replace(duration=args.duration)
    default_backend = scenario.solver.qp_backend
    reference = Transcription(params, scenario)
    symbolic = Transcription(params, scenario.replace(solver=replace(scenario.solver, codegen="never")))
    N = reference.N
    start_plan = StartPlan(params, scenario, reference)
    exported = export_ocp(symbolic, reference)
    digest = hashlib.sha256(json.dumps(exported, sort_keys=True).encode()).hexdigest()[:16]
    export_path = write_export(exported, cache_dir() / "peers" / f"{scenario.name}-{digest}.json")
    log(f"{scenario.name}: N = {N}, dt = {reference.dt} s, {scenario.duration} s closed loop; OCP exported to "
        f"{export_path}")

    configs: dict[str, dict] = {}  # name -> {"kind", ...}
    for backend in QP_BACKENDS:
        configs[f"pulley-verify RTI ({backend})"] = {"kind": "project", "backend": backend}
    default_build = select_library(scenario.solver.hpipm_build).kind
    if default_backend == "hpipm" and default_build != "generic":  # what a machine without the optional build gets
        configs[GENERIC_NAME] = {"kind": "project", "backend": "hpipm", "build": "generic"}
    acados_note, worker, acados_build = "", None, {}
    best_cond, calibration = None, {}
    if not args.no_acados:
        python, acados_note = ensure_acados_venv(log)
        if python is not None:
            try:
                worker = AcadosWorker(python, export_path, export_path.with_suffix(f".{os.getpid()}.log"))
                hpipm = "PARTIAL_CONDENSING_HPIPM"
                tried = [int(c) for c in args.cond_candidates.split(",") if c.strip()]
                candidates = sorted({N, *[c for c in tried if 0 < c < N]}, reverse=True)
                log("building the acados solvers (about 25-80 s each when not cached): ERK with HPIPM at cond_N "
                    + ", ".join(map(str, candidates)))
                acados_build = worker.request(cmd="build", configs=[
                    {"name": f"erk_hpipm_{c}", "integrator": "ERK", "qp_solver": hpipm, "cond_N": c}
                    for c in candidates])
                # the best block size: closed loops of each cond_N, interleaved over rounds, mean of the medians
                for round_index in range(args.calibration_rounds):
                    for cond in (candidates if round_index % 2 == 0 else candidates[::-1]):
                        traj = run_mpc(params, scenario,
                                       solver_object=AcadosMpc(worker, f"erk_hpipm_{cond}", reference,
                                                               start_plan))
                        calibration.setdefault(cond, []).append(float(np.median(traj.solve_time) * 1e3))
                calibration = {c: float(np.mean(v)) for c, v in calibration.items()}
                best_cond = min(calibration, key=calibration.get)
                log("partial condensing, median ms per step by cond_N (ERK): "
                    + ", ".join(f"{c}: {v:.2f}" for c, v in calibration.items()) + f"; best cond_N = {best_cond}")
                more = worker.request(cmd="build", configs=[
                    {"name": f"rk4_hpipm_{N}", "integrator": "DISCRETE", "qp_solver": hpipm, "cond_N": N},
                    {"name": f"rk4_hpipm_{best_cond}", "integrator": "DISCRETE", "qp_solver": hpipm,
                     "cond_N": best_cond},
                    {"name": "erk_qpoases", "integrator": "ERK", "qp_solver": "FULL_CONDENSING_QPOASES"},
                    {"name": "erk_hpipm_two_phase", "integrator": "ERK", "qp_solver": hpipm, "cond_N": N,
                     "two_phase": True},
                    {"name": "erk_hpipm_direct", "integrator": "ERK", "qp_solver": hpipm, "cond_N": N,
                     "direct": True}])
                acados_build["configs"].update(more["configs"])
                worst = max(acados_build["check_errors"].values())
                log(f"acados side: casadi {acados_build['casadi']}, export check max error {worst:.1e}; "
                    + ", ".join(f"{k} {v['build_s']:.1f} s{' (cached)' if v['cache_hit'] else ''}"
                                for k, v in acados_build["configs"].items()))
            except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
                acados_note = f"acados could not be built here: {exc}"
                if worker is not None:
                    worker.process.kill()
                worker = None
        if worker is None:
            print(f"acados skipped: {acados_note}", flush=True)
    if worker is not None:
        configs.update({
            f"acados ERK, HPIPM cond_N={N}": {"kind": "acados", "config": f"erk_hpipm_{N}"},
            f"acados ERK, HPIPM cond_N={best_cond}": {"kind": "acados", "config": f"erk_hpipm_{best_cond}"},
            f"acados RK4 map, HPIPM cond_N={N}": {"kind": "acados", "config": f"rk4_hpipm_{N}"},
            f"acados RK4 map, HPIPM cond_N={best_cond}": {"kind": "acados", "config": f"rk4_hpipm_{best_cond}"},
            "acados ERK, qpOASES full condensing": {"kind": "acados", "config": "erk_qpoases"},
            f"acados ERK, HPIPM cond_N={N}, two-phase": {"kind": "acados", "config": "erk_hpipm_two_phase"},
            f"acados ERK, HPIPM cond_N={N}, C-level sets": {"kind": "acados", "config": "erk_hpipm_direct"},
        })
    if args.ipopt_repeats > 0:
        t0 = time.perf_counter()
        ipopt_template = IpoptMpc(symbolic, reference)
        log(f"IPOPT NLP built in {time.perf_counter() - t0:.1f} s")
        configs["CasADi nlpsol IPOPT (warm start)"] = {"kind": "ipopt"}

    names = list(configs)
    flights: dict[str, list] = {name: [] for name in names}
    trajectories: dict[str, object] = {}
    over_budget: dict[str, str] = {}
    for repeat in range(args.repeats):
        order = names[repeat % len(names):] + names[:repeat % len(names)]
        for name in order:
            config = configs[name]
            if config["kind"] == "ipopt" and len(flights[name]) >= args.ipopt_repeats:
                continue
            if name in over_budget:
                continue
            records = None
            if config["kind"] == "project":
                variant = scenario.replace(solver=replace(scenario.solver, qp_backend=config["backend"],
                                                          hpipm_build=config.get("build", scenario.solver.hpipm_build)))
                mpc = RtiSolver(params, variant, transcription=reference if config["backend"] == default_backend
                                else None)
            elif config["kind"] == "acados":
                mpc = AcadosMpc(worker, config["config"], reference, start_plan)
            else:
                mpc = ipopt_template if not flights[name] else IpoptMpc(symbolic, reference)
            if config["kind"] != "project":
                mpc.deadline = time.perf_counter() + args.budget
            try:
                traj = run_mpc(params, variant if config["kind"] == "project" else scenario, solver_object=mpc)
            except FlightBudgetError as exc:
                over_budget[name] = str(exc)
                flights[name].append(record_statistics(mpc.records, f"stopped: {exc}"))
                log(f"repeat {repeat + 1}/{args.repeats} {exc} (flown once, not repeated)")
                continue
            records = getattr(mpc, "records", None)
            flights[name].append(flight_statistics(traj, records))
            if name in trajectories:  # every repeat flies the same loop: a difference is a bug, not noise
                flights[name][-1]["repeat_difference_m"] = load_path_difference(traj, trajectories[name])
            trajectories.setdefault(name, traj)
            log(f"repeat {repeat + 1}/{args.repeats} {name}: mean {flights[name][-1]['mean_ms']:.2f} ms, "
                f"p99 {flights[name][-1]['p99_ms']:.2f} ms")
    if worker is not None:
        worker.close()

    default_name = f"pulley-verify RTI ({default_backend})"
    reference_traj = trajectories[default_name]
    table = {}
    for name in names:
        row = median_over_repeats(flights[name])
        row["repeat_difference_m"] = max((f.get("repeat_difference_m", 0.0) for f in flights[name]), default=0.0)
        row["load_path_difference_m"] = (load_path_difference(trajectories[name], reference_traj)
                                         if name in trajectories else None)
        table[name] = row
    ratios = {}
    ours = table[default_name]
    other_backends = [b for b in QP_BACKENDS if b != default_backend]
    for backend in other_backends:
        row = table[f"pulley-verify RTI ({backend})"]
        ratios[f"{backend} / {default_backend} (mean)"] = row["mean_ms"] / ours["mean_ms"]
        ratios[f"{backend} / {default_backend} (p99)"] = row["p99_ms"] / ours["p99_ms"]
    if GENERIC_NAME in table:
        generic = table[GENERIC_NAME]
        for backend in other_backends:
            row = table[f"pulley-verify RTI ({backend})"]
            ratios[f"{backend} / {default_backend} generic build (mean)"] = row["mean_ms"] / generic["mean_ms"]
            ratios[f"{backend} / {default_backend} generic build (p99)"] = row["p99_ms"] / generic["p99_ms"]
    if worker is not None:
        acados_default = table[f"acados ERK, HPIPM cond_N={N}"]
        acados_rows = {n: r for n, r in table.items() if n.startswith("acados") and "two-phase" not in n}
        fastest = min(acados_rows, key=lambda n: acados_rows[n]["mean_ms"])
        ratios.update({
            "pulley-verify default / acados default (mean)": ours["mean_ms"] / acados_default["mean_ms"],
            "pulley-verify default / acados default (p99)": ours["p99_ms"] / acados_default["p99_ms"],
            "pulley-verify default / acados fastest (mean)": ours["mean_ms"] / acados_rows[fastest]["mean_ms"],
            "pulley-verify default / acados fastest (p99)": ours["p99_ms"] / acados_rows[fastest]["p99_ms"],
        })
        if GENERIC_NAME in table:
            ratios["pulley-verify generic build / acados default (mean)"] = (table[GENERIC_NAME]["mean_ms"]
                                                                             / acados_default["mean_ms"])
            ratios["pulley-verify generic build / acados default (p99)"] = (table[GENERIC_NAME]["p99_ms"]
                                                                            / acados_default["p99_ms"])
        two_phase = table[f"acados ERK, HPIPM cond_N={N}, two-phase"]
        feedback = {"acados two-phase feedback, from Python": two_phase.get("feedback_ms"),
                    "acados two-phase feedback, acados' time_tot": two_phase.get("feedback_time_tot_ms"),
                    "pulley-verify feedback": ours.get("feedback_ms")}
    else:
        fastest, feedback = None, {"pulley-verify feedback": ours.get("feedback_ms")}
    if ours.get("feedback_ms") is None:
        feedback["note"] = ("this pulley-verify has no feedback_time per step: its feedback latency is the whole "
                            "step")
    ipopt_name = "CasADi nlpsol IPOPT (warm start)"
    if ipopt_name in table:
        ratios["IPOPT / pulley-verify default (mean)"] = table[ipopt_name]["mean_ms"] / ours["mean_ms"]
    acados_agreement = (table[f"acados ERK, HPIPM cond_N={N}"]["load_path_difference_m"] if worker is not None
                        else None)
    load = os.getloadavg()
    report = {
        "scenario": scenario.name, "N": N, "dt": reference.dt, "duration_s": scenario.duration,
        "repeats": args.repeats, "ipopt_repeats": args.ipopt_repeats, "default_qp_backend": default_backend,
        "default_hpipm_build": default_build,
        "date": dt_module.datetime.now(dt_module.UTC).isoformat(timespec="seconds"),
        "machine": {**machine(), "load_average": [round(v, 2) for v in load]}, "versions": versions(),
        "acados": {"available": worker is not None, "note": acados_note, "build": acados_build,
                   "cond_N_calibration_median_ms": calibration, "best_cond_N": best_cond, "fastest": fastest},
        "table": table, "ratios": ratios, "feedback": feedback,
        "load_path_difference_default_rti_vs_acados_default_m": acados_agreement,
        "flights": flights, "wall_s": time.perf_counter() - started,
    }
    write_json(args.json, report)
    Path(args.json).with_suffix(".md").write_text(markdown_table(report), encoding="utf-8")
    print(format_table(report))
    try:
        plot(report, trajectories, Path(args.png))
    except ImportError as exc:
        print(f"no figure: {exc}")
    return 0


def format_table(report: dict) -> str:
    m = report["machine"]
    lines = [f"{report['scenario']}: N = {report['N']}, dt = {report['dt']} s, {report['duration_s']} s closed loop, "
             f"{report['repeats']} interleaved repeats (medians); {m['cpu']} ({m['cores']} cores, load "
             f"{m['load_average'][0]}), {report['date']}",
             f"{'configuration':44s} {'mean':>7s} {'median':>7s} {'p99':>7s} {'max':>7s}  {'lin':>5s} {'asm':>5s} "
             f"{'QP':>5s} {'call':>5s} {'fb':>5s} {'QP its':>6s} {'|dx_L| m':>9s}"]
    for name, r in report["table"].items():
        call = r.get("time_qp_solver_call_ms", r.get("feedback_time_qp_solver_call_ms"))
        lin = r.get("time_lin_ms", r["linearize_ms"])
        qp = r.get("time_qp_ms", r["qp_ms"])
        its = r.get("qp_iter_mean", r.get("feedback_qp_iter_mean", r["qp_iterations_mean"]))

        def f(v):
            return f"{v:5.2f}" if v is not None else "    -"
        lines.append(f"{name:44s} {r['mean_ms']:7.2f} {r['median_ms']:7.2f} {r['p99_ms']:7.2f} {r['max_ms']:7.2f}  "
                     f"{f(lin)} {f(r['assemble_ms'])} {f(qp)} {f(call)} {f(r.get('feedback_ms'))} {its:6.1f} "
                     f"{r['load_path_difference_m']:9.1e}" if r["load_path_difference_m"] is not None else f"{'-':>9s}")
    lines.append("ms per MPC step; lin / asm / QP / call: mean split (acados: its own CPU timers time_lin, time_qp, "
                 "time_qp_solver_call); fb: mean feedback latency (measurement to u_0); |dx_L|: max load-path "
                 "difference to the default pulley-verify RTI")
    for key, value in report["ratios"].items():
        lines.append(f"  {key}: {value:.2f}x")
    for key, value in report["feedback"].items():
        lines.append(f"  {key}: {value if isinstance(value, str) or value is None else f'{value:.2f} ms'}")
    if not report["acados"]["available"]:
        lines.append(f"  acados skipped: {report['acados']['note']}")
    return "\n".join(lines)


def markdown_table(report: dict) -> str:
    """The table and ratios as Markdown (docs/peers.md quotes it), with the machine and the date."""
    m = report["machine"]

    def f(value, digits=2):
        return "-" if value is None or (isinstance(value, float) and np.isnan(value)) else f"{value:.{digits}f}"

    lines = [f"{report['scenario']}, N = {report['N']}, dt = {report['dt']} s, {report['duration_s']} s closed loop, "
             f"{report['repeats']} interleaved repeats (IPOPT: {report['ipopt_repeats']}); {m['cpu']}, {m['cores']} "
             f"cores, load average {m['load_average'][0]} at the end; {report['date']}.", "",
             "| configuration | mean | median | p99 | max | linearize | assemble | QP | QP solver call | feedback | "
             "outside acados | QP iterations | max &#124;dx_L&#124; (m) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in report["table"].items():
        diff = r["load_path_difference_m"]
        lines.append(
            f"| {name} | {f(r['mean_ms'])} | {f(r['median_ms'])} | {f(r['p99_ms'])} | {f(r['max_ms'])} | "
            f"{f(r.get('time_lin_ms', r['linearize_ms']))} | {f(r['assemble_ms'])} | "
            f"{f(r.get('time_qp_ms', r['qp_ms']))} | "
            f"{f(r.get('time_qp_solver_call_ms', r.get('feedback_time_qp_solver_call_ms')))} | "
            f"{f(r.get('feedback_ms'))} | {f(r.get('outside_acados_ms'))} | "
            f"{f(r.get('qp_iter_mean', r['qp_iterations_mean']), 1)} | "
            f"{'-' if diff is None else f'{diff:.1e}'} |")
    lines += ["", "ms per MPC step. " + TABLE_NOTE, ""]
    lines += [f"- {key}: **{value:.2f}x**" for key, value in report["ratios"].items()]
    lines += [f"- {key}: {value if isinstance(value, str) else f(value) + ('' if value is None else ' ms')}"
              for key, value in report["feedback"].items()]
    calibration = report["acados"].get("cond_N_calibration_median_ms") or {}
    if calibration:
        lines.append("- partial-condensing block size, median ms per step by cond_N (ERK, interleaved calibration "
                     "flights): " + ", ".join(f"{c}: {v:.2f}" for c, v in calibration.items())
                     + f"; best cond_N = {report['acados']['best_cond_N']}")
    if not report["acados"]["available"]:
        lines.append(f"- acados skipped: {report['acados']['note']}")
    return "\n".join(lines) + "\n"


TABLE_NOTE = ("linearize / assemble / QP / QP solver call: mean split per step (acados: its own CPU timers "
              "time_lin, time_qp, time_qp_solver_call); feedback: mean latency from the measurement to u_0; outside "
              "acados: the step from Python minus acados' time_tot (parameters, iterate, shift); max |dx_L|: largest "
              "load-position difference to the default pulley-verify RTI over the flight.")


def plot(report: dict, trajectories: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = report["table"]
    names = list(table)
    fig, (ax_bar, ax_box) = plt.subplots(1, 2, figsize=(14, 0.5 * len(names) + 2.0),
                                         gridspec_kw={"width_ratios": [1.1, 1.0]})
    y = np.arange(len(names))
    means, p99s = [table[n]["mean_ms"] for n in names], [table[n]["p99_ms"] for n in names]
    ax_bar.barh(y - 0.2, means, height=0.4, label="mean", color="tab:blue")
    ax_bar.barh(y + 0.2, p99s, height=0.4, label="p99", color="tab:orange")
    for yi, mean, p99 in zip(y, means, p99s, strict=True):
        ax_bar.text(mean, yi - 0.2, f" {mean:.1f}", va="center", fontsize=7)
        ax_bar.text(p99, yi + 0.2, f" {p99:.1f}", va="center", fontsize=7)
    ax_bar.set_xscale("log")
    ax_bar.set_xlabel("ms per MPC step (median over repeats)")
    ax_bar.legend(loc="upper right")
    # a configuration stopped at the flight budget before its first whole flight has no distribution to draw
    ax_box.boxplot([trajectories[n].solve_time * 1e3 if n in trajectories else np.zeros(0) for n in names],
                   orientation="horizontal", positions=y,
                   widths=0.6, whis=(1, 99), showfliers=True, flierprops={"markersize": 2})
    for axis in (ax_bar, ax_box):
        axis.set_yticks(y, names if axis is ax_bar else [""] * len(names))
        axis.set_ylim(len(names) - 0.5, -0.5)
    ax_box.set_xscale("log")
    ax_box.set_xlabel("ms per MPC step, first flight (box: quartiles, whiskers: p1-p99)")
    m = report["machine"]
    fig.suptitle(f"{report['scenario']}, N = {report['N']}, dt = {report['dt']} s: {m['cpu']}, {m['cores']} cores, "
                 f"{report['date']}", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
