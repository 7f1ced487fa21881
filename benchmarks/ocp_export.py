"""The project's OCP as a portable file that another CasADi version can load: SX graphs, sizes, bounds, parameters.

CasADi's own serialization is not backward compatible (a function saved by 3.8 is refused by 3.6.7: "written in
version 9 but can only read version 1...6"), so each SX function is written as its instruction list: the operation
*names* (``OP_SIN``, ``OP_MUL``, ...; the numbers differ between versions), the work-vector slots they read and
write, the constants, and the sparsity of each input and output. `graph_to_function` rebuilds the same function with
``casadi.SX.unary``/``SX.binary`` in whatever CasADi imports it; the result is exactly the same arithmetic.

This module needs only numpy and casadi (any version with ``Function.instruction_id``, 3.5 or later): the acados
side of `peers.py` runs it in a separate venv with acados' casadi 3.6.7, without importing pulley_verify.

What is exported from a `pulley_verify.ocp.Transcription` (built generically from its functions, so a changed OCP
follows without touching this file):

- ``functions``: the continuous dynamics ``f`` (x, u -> xdot), the RK4 step ``F`` (x, u -> x_next), and every
  function of the transcription's code-generation groups (stage and terminal residuals, windows, inequality rows
  when the transcription has them, and their linearizations), each under its CasADi name;
- ``meta``: N, dt, rk4_steps, nx, nu, the node parameters of the horizon at t = 0, the bounds, the soft-row prices
  (when the transcription has inequality rows), the start state and the hover input;
- ``checks``: seeded random inputs of each function and the project's outputs there (its compiled C functions), so
  the loading side can prove that what it rebuilt evaluates equal.
"""

from __future__ import annotations

import json
from dataclasses import fields, is_dataclass
from pathlib import Path

import casadi as ca
import numpy as np

FORMAT = "pulley-verify-ocp-export/1"


# --- SX graphs ------------------------------------------------------------------------------------------------------
def _op_names() -> dict[int, str]:
    return {getattr(ca, name): name for name in dir(ca) if name.startswith("OP_")}


def _sparsity_to_dict(sparsity: ca.Sparsity) -> dict:
    return {"nrow": sparsity.size1(), "ncol": sparsity.size2(), "colind": list(sparsity.colind()),
            "row": list(sparsity.row())}


def _sparsity_from_dict(data: dict) -> ca.Sparsity:
    return ca.Sparsity(data["nrow"], data["ncol"], data["colind"], data["row"])


def function_to_graph(function: ca.Function) -> dict:
    """The instruction list of an SX function (no calls to other functions), as JSON-ready data."""
    if not function.is_a("SXFunction"):
        raise ValueError(f"{function.name()} is not an SX function (it is a {function.class_name()})")
    names = _op_names()
    ops = []
    for k in range(function.n_instructions()):
        op = names[function.instruction_id(k)]
        if op == "OP_CALL":
            raise ValueError(f"{function.name()} calls another function; expand it first")
        entry = [op, list(function.instruction_input(k)), list(function.instruction_output(k))]
        if op == "OP_CONST":
            entry.append(float(function.instruction_constant(k)))
        ops.append(entry)
    return {
        "name": function.name(), "work": function.sz_w(), "ops": ops,
        "inputs": [{"name": function.name_in(i), "sparsity": _sparsity_to_dict(function.sparsity_in(i))}
                   for i in range(function.n_in())],
        "outputs": [{"name": function.name_out(i), "sparsity": _sparsity_to_dict(function.sparsity_out(i))}
                    for i in range(function.n_out())],
    }


def graph_to_function(graph: dict) -> ca.Function:
    """Rebuild the SX function of `function_to_graph` with the CasADi that imports this module."""
    inputs = [ca.SX.sym(entry["name"], _sparsity_from_dict(entry["sparsity"])) for entry in graph["inputs"]]
    input_nz = [x.nonzeros() for x in inputs]
    output_nz = [[ca.SX(0)] * _sparsity_from_dict(entry["sparsity"]).nnz() for entry in graph["outputs"]]
    work: list = [None] * max(graph["work"], 1)
    for entry in graph["ops"]:
        op, args, outs = entry[0], entry[1], entry[2]
        if op == "OP_INPUT":
            work[outs[0]] = input_nz[args[0]][args[1]]
        elif op == "OP_OUTPUT":
            output_nz[outs[0]][outs[1]] = work[args[0]]
        elif op == "OP_CONST":
            work[outs[0]] = ca.SX(entry[3])
        elif op == "OP_PARAMETER":
            raise ValueError(f"{graph['name']} has free parameters")
        elif len(args) == 1:
            work[outs[0]] = ca.SX.unary(getattr(ca, op), work[args[0]])
        else:
            work[outs[0]] = ca.SX.binary(getattr(ca, op), work[args[0]], work[args[1]])
    outputs = []
    for entry, nonzeros in zip(graph["outputs"], output_nz, strict=True):
        sparsity = _sparsity_from_dict(entry["sparsity"])
        outputs.append(ca.SX(sparsity, ca.vertcat(*nonzeros)) if nonzeros else ca.SX(sparsity))
    return ca.Function(graph["name"], inputs, outputs, [e["name"] for e in graph["inputs"]],
                       [e["name"] for e in graph["outputs"]])


def function_by_io(functions: dict, first_output: str, with_u: bool | None = None):
    """The function whose first output is named ``first_output`` (and which takes ``u`` or not) with the fewest
    outputs (the value, not its linearization), or None."""
    found = [f for f in functions.values() if f.n_out() and f.name_out(0) == first_output
             and (with_u is None or ("u" in [f.name_in(i) for i in range(f.n_in())]) == with_u)]
    return min(found, key=lambda f: f.n_out()) if found else None


def call_by_name(function, values: dict):
    """Output 0 of ``function`` called with the values named like its inputs."""
    missing = [function.name_in(i) for i in range(function.n_in()) if function.name_in(i) not in values]
    if missing:
        raise ValueError(f"{function.name()} takes inputs {missing} that the peer benchmark does not know")
    result = function(*[values[function.name_in(i)] for i in range(function.n_in())])
    return result[0] if isinstance(result, (list, tuple)) else result


#: inputs of the residual and row functions derived from the frozen windows ws (n_w, N + 1) of the iterate, and how
#: (the transcription's documented convention: w at the node, w_mid the larger of the node's and the next one's)
WINDOW_INPUTS = ("w", "w_mid")


def window_inputs(functions: dict) -> list[str]:
    """The window-derived input names the OCP's residual and row functions take, in `WINDOW_INPUTS` order."""
    used = set()
    for function in functions.values():
        used.update(function.name_in(i) for i in range(function.n_in()))
    unknown = used - {"x", "u", "p", *WINDOW_INPUTS}
    if unknown:
        raise ValueError(f"the OCP's functions take inputs {sorted(unknown)} that the peer benchmark does not know")
    return [name for name in WINDOW_INPUTS if name in used]


def window_values(name: str, ws: np.ndarray) -> np.ndarray:
    """The values (n_w, N + 1) of the window-derived input ``name`` from the node windows ``ws`` (n_w, N + 1)."""
    if name == "w":
        return ws
    if name == "w_mid":
        return np.concatenate([np.maximum(ws[:, :-1], ws[:, 1:]), ws[:, -1:]], axis=1)
    raise ValueError(f"unknown window input {name!r}")


class OcpFunctions:
    """The OCP's functions by role, found by their input and output names (so a changed transcription is followed):
    stage and terminal residuals (first output ``r``, with and without ``u``), windows (``w``), soft inequality rows
    (``g``, stage and terminal; None when the OCP has none), the dynamics ``f`` and the RK4 step ``F``.

    The stage parameter vector of a peer solver is ``[p (n_p); one (n_w) block per window input]``."""

    def __init__(self, functions: dict, n_p: int) -> None:
        self.f, self.F, self.n_p = functions["f"], functions["F"], n_p
        self.stage = function_by_io(functions, "r", with_u=True)
        self.terminal = function_by_io(functions, "r", with_u=False)
        if self.stage is None or self.terminal is None:
            raise ValueError("the OCP has no stage or terminal residual (functions whose first output is 'r')")
        self.window = function_by_io(functions, "w")
        self.rows = function_by_io(functions, "g", with_u=True)
        self.rows_terminal = function_by_io(functions, "g", with_u=False)
        self.n_w = self.window.nnz_out(0) if self.window is not None else 0
        used = {n: f for n, f in (("stage", self.stage), ("terminal", self.terminal), ("rows", self.rows),
                                  ("rows_terminal", self.rows_terminal)) if f is not None}
        self.window_inputs = window_inputs(used)
        self.ng = self.rows.nnz_out(0) if self.rows is not None else 0
        self.n_parameters = n_p + self.n_w * len(self.window_inputs)

    def symbols(self, x, u, parameters) -> dict:
        """Inputs by name from a state, an input and a stage parameter vector (symbolic or numeric)."""
        values = {"x": x, "u": u, "p": parameters[:self.n_p]}
        for i, name in enumerate(self.window_inputs):
            start = self.n_p + i * self.n_w
            values[name] = parameters[start:start + self.n_w]
        return values

    def stage_parameters(self, ps: np.ndarray, ws: np.ndarray) -> np.ndarray:
        """(n_parameters, N + 1): node parameters ``ps`` and the window inputs from the frozen windows ``ws``."""
        return np.vstack([ps, *[window_values(name, ws) for name in self.window_inputs]])


# --- the OCP of a Transcription (project side) ---------------------------------------------------------------------
def _plain(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in fields(value)}
    return value


def without_disturbance(function: ca.Function) -> ca.Function:
    """``function(x, u, d)`` as ``function(x, u)`` with the disturbance d = 0 (the peers have no disturbance input;
    `benchmarks/peers.py` flies with the estimator off); a two-input function is returned as it is."""
    if function.n_in() == 2:
        return function
    x, u = ca.SX.sym("x", function.nnz_in(0)), ca.SX.sym("u", function.nnz_in(1))
    zero = ca.DM.zeros(function.nnz_in(2))
    return ca.Function(function.name(), [x, u], [function(x, u, zero)], ["x", "u"], [function.name_out(0)])


def symbolic_functions(transcription) -> dict[str, ca.Function]:
    """Every SX function of ``transcription`` (built with code generation off, so none is compiled C); the dynamics
    ``f`` and the RK4 step ``F`` with d = 0 (`without_disturbance`)."""
    found = {"f": without_disturbance(transcription.f), "F": without_disturbance(transcription.F)}
    for group in transcription.codegen:
        for name, function in group.functions.items():
            found[name] = function
    return found


def soft_row_prices(transcription) -> dict | None:
    """The `SoftRowWeights` the transcription holds, if any (the prices of its inequality rows' slacks)."""
    for value in vars(transcription).values():
        if type(value).__name__ == "SoftRowWeights":
            return {"l1": np.asarray(value.l1).tolist(), "l2": np.asarray(value.l2).tolist()}
    return None


def check_points(functions: dict[str, ca.Function], transcription, seed: int = 0, count: int = 3) -> dict:
    """Seeded random inputs near the start state (x, u, p, w by input name) for each function."""
    rng = np.random.default_rng(seed)
    x0, u_des = _start_state(transcription), transcription.u_des()
    ps = np.asarray(transcription.node_parameters(0.0))
    points = {}
    for name, function in functions.items():
        samples = []
        for _ in range(count):
            args = []
            for i in range(function.n_in()):
                size, label = function.nnz_in(i), function.name_in(i)
                if label == "x" and size == x0.size:
                    value = x0 + 0.1 * rng.standard_normal(size)
                elif label == "u" and size == u_des.size:
                    value = u_des + rng.standard_normal(size)
                elif label == "p" and size == ps.shape[0]:
                    value = ps[:, rng.integers(ps.shape[1])]
                else:  # windows are in [0, 1]; other inputs are drawn the same way
                    value = rng.uniform(0.0, 1.0, size)
                args.append(np.asarray(value, dtype=float))
            samples.append(args)
        points[name] = samples
    return points


def _start_state(transcription) -> np.ndarray:
    from pulley_verify.state import hanging_state

    sc = transcription.scenario
    return hanging_state(sc.start_load_position, sc.start_cable_length)


def export_ocp(transcription, reference=None, seed: int = 0) -> dict:
    """The OCP of ``transcription`` (built with ``codegen = "never"``) as JSON-ready data.

    ``reference``: the transcription the project flies (compiled C); the check values are its outputs, so the export
    is checked against what actually runs. Defaults to ``transcription`` itself.
    """
    functions = symbolic_functions(transcription)
    reference_functions = {"f": without_disturbance((reference or transcription).f),
                           "F": without_disturbance((reference or transcription).F)}
    for group in (reference or transcription).codegen:
        reference_functions.update(group.functions)
    points = check_points(functions, transcription, seed)
    checks = {}
    for name, samples in points.items():
        evaluate = reference_functions[name]
        checks[name] = [{"inputs": [a.tolist() for a in args],
                         "outputs": [np.asarray(ca.DM(v).full()).ravel(order="F").tolist()
                                     for v in _as_list(evaluate(*args))]} for args in samples]
    b = transcription.bounds
    sc = transcription.scenario
    meta = {
        "scenario": sc.name, "N": transcription.N, "dt": transcription.dt, "rk4_steps": sc.horizon.rk4_steps,
        "nx": transcription.f.nnz_in(0), "nu": transcription.f.nnz_in(1), "nr": transcription.nr,
        "node_parameters": np.asarray(transcription.node_parameters(0.0)).tolist(),
        "bounds": _plain(b), "soft_rows": soft_row_prices(transcription),
        "x_start": _start_state(transcription).tolist(), "u_des": transcription.u_des().tolist(),
        "qp_tolerance": sc.solver.qp_tolerance, "qp_max_iter": sc.solver.qp_max_iter,
        "casadi": ca.__version__,
    }
    return {"format": FORMAT, "meta": meta, "functions": {n: function_to_graph(f) for n, f in functions.items()},
            "checks": checks}


def _as_list(value) -> list:
    return list(value) if isinstance(value, (list, tuple)) else [value]


def write_export(data: dict, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


# --- loading (any side) ---------------------------------------------------------------------------------------------
def load_export(path: str | Path) -> tuple[dict, dict[str, ca.Function], dict]:
    """(meta, rebuilt functions by name, checks) of an exported OCP."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    if data.get("format") != FORMAT:
        raise ValueError(f"{path}: not an OCP export of format {FORMAT} (format {data.get('format')!r})")
    functions = {name: graph_to_function(graph) for name, graph in data["functions"].items()}
    return data["meta"], functions, data["checks"]


def check_errors(functions: dict[str, ca.Function], checks: dict) -> dict[str, float]:
    """Max |rebuilt - project| over the stored check points, per function (absolute, in the outputs' units)."""
    errors = {}
    for name, samples in checks.items():
        worst = 0.0
        for sample in samples:
            values = _as_list(functions[name](*[np.asarray(a) for a in sample["inputs"]]))
            for value, expected in zip(values, sample["outputs"], strict=True):
                got = np.asarray(ca.DM(value).full()).ravel(order="F")
                worst = max(worst, float(np.max(np.abs(got - np.asarray(expected)), initial=0.0)))
        errors[name] = worst
    return errors
