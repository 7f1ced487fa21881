"""The peer benchmark's OCP export (benchmarks/ocp_export.py) is the project's OCP.

acados runs in its own venv with casadi 3.6.7, which cannot read casadi 3.8's serialized functions, so the OCP
travels as SX instruction lists. Here, on the project side, the rebuilt functions must evaluate equal to the
project's compiled ones at seeded random points (residuals, dynamics, windows, linearizations, soft rows when the
transcription has them), the sizes, bounds and parameters must be the transcription's, and a corrupted export must
be caught by the check that the acados side runs on load.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from benchmarks.ocp_export import (
    OcpFunctions,
    check_errors,
    export_ocp,
    function_by_io,
    function_to_graph,
    graph_to_function,
    load_export,
    window_values,
    without_disturbance,
    write_export,
)
from pulley_verify import state as S
from pulley_verify.ocp.transcription import Transcription
from pulley_verify.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = [ROOT / "ocp" / "fig4a.toml", ROOT / "tests" / "scenarios" / "two_tunnels.toml",
             ROOT / "tests" / "scenarios" / "free_flight.toml"]


def transcriptions(params, path):
    scenario = load_scenario(path)
    reference = Transcription(params, scenario)
    symbolic = Transcription(params, scenario.replace(solver=replace(scenario.solver, codegen="never")))
    return reference, symbolic


@pytest.fixture(scope="module", params=SCENARIOS, ids=lambda p: p.stem)
def exported(request, params, tmp_path_factory):
    reference, symbolic = transcriptions(params, request.param)
    path = write_export(export_ocp(symbolic, reference), tmp_path_factory.mktemp("export") / "ocp.json")
    return reference, path


def project_functions(transcription):
    """The compiled functions the project flies; f and F at d = 0, as the peers take them."""
    functions = {"f": without_disturbance(transcription.f), "F": without_disturbance(transcription.F)}
    for group in transcription.codegen:
        functions.update(group.functions)
    return functions


def random_inputs(function, rng, transcription):
    x0 = S.hanging_state(transcription.scenario.start_load_position, transcription.scenario.start_cable_length)
    ps = np.asarray(transcription.node_parameters(0.0))
    args = []
    for i in range(function.n_in()):
        name, size = function.name_in(i), function.nnz_in(i)
        if name == "x":
            args.append(x0 + 0.3 * rng.standard_normal(size))
        elif name == "u":
            args.append(transcription.u_des() + 2.0 * rng.standard_normal(size))
        elif name == "p":
            args.append(ps[:, rng.integers(ps.shape[1])] + 0.05 * rng.standard_normal(size))
        else:
            args.append(rng.uniform(0.0, 1.0, size))
    return args


def dense(value):
    return np.asarray(ca.DM(value).full())


def test_rebuilt_functions_equal_the_projects_at_random_points(exported):
    reference, path = exported
    _, functions, _ = load_export(path)
    ours = project_functions(reference)
    assert set(functions) == set(ours)
    rng = np.random.default_rng(7)
    for name, original in ours.items():
        rebuilt = functions[name]
        assert rebuilt.name_in() == original.name_in() and rebuilt.name_out() == original.name_out()
        for _ in range(5):
            args = random_inputs(original, rng, reference)
            for got, want in zip(rebuilt.call(args), original.call(args), strict=True):
                np.testing.assert_allclose(dense(got), dense(want), rtol=1e-12, atol=1e-12, err_msg=name)


def test_stored_checks_pass_and_the_ocp_pieces_are_found(exported):
    reference, path = exported
    meta, functions, checks = load_export(path)
    errors = check_errors(functions, checks)
    assert set(errors) == set(functions)
    assert max(errors.values()) <= 1e-12
    assert function_by_io(functions, "r", with_u=True).name() == "stage_residual"
    assert function_by_io(functions, "r", with_u=False).name() == "terminal_residual"
    assert function_by_io(functions, "w").name() == "window"
    assert meta["N"] == reference.N and meta["dt"] == reference.dt and meta["nr"] == reference.nr
    np.testing.assert_array_equal(np.asarray(meta["node_parameters"]), reference.node_parameters(0.0))
    for field in ("u_low", "u_high", "x_index", "x_low", "x_high"):
        np.testing.assert_array_equal(np.asarray(meta["bounds"][field]), getattr(reference.bounds, field))
    np.testing.assert_array_equal(np.asarray(meta["u_des"]), reference.u_des())


def test_stage_parameters_carry_the_windows_the_functions_take(exported):
    reference, path = exported
    meta, functions, _ = load_export(path)
    ocp = OcpFunctions(functions, len(meta["node_parameters"]))
    rng = np.random.default_rng(11)
    xs = S.hanging_state(reference.scenario.start_load_position, reference.scenario.start_cable_length) \
        + 0.05 * rng.standard_normal((reference.N + 1, S.NX))
    ps = reference.node_parameters(0.0)
    ws = reference.windows(xs, ps)
    stage = ocp.stage_parameters(ps, ws)
    assert stage.shape == (ocp.n_parameters, reference.N + 1)
    k = 3
    values = ocp.symbols(xs[k], reference.u_des(), stage[:, k])
    np.testing.assert_array_equal(values["p"], ps[:, k])
    if "w" in ocp.window_inputs:
        np.testing.assert_array_equal(values["w"], ws[:, k])
    if "w_mid" in ocp.window_inputs:
        np.testing.assert_array_equal(values["w_mid"], np.maximum(ws[:, k], ws[:, k + 1]))
    np.testing.assert_array_equal(window_values("w_mid", np.array([[0.0, 1.0, 0.5]])), [[1.0, 1.0, 0.5]])


def test_soft_rows_are_exported_when_the_transcription_has_them(exported):
    reference, path = exported
    meta, functions, _ = load_export(path)
    rows = function_by_io(functions, "g", with_u=True)
    prices = [v for v in vars(reference).values() if type(v).__name__ == "SoftRowWeights"]
    if rows is None:  # this transcription has no inequality rows: then it holds no prices either
        assert meta["soft_rows"] is None or len(meta["soft_rows"]["l1"]) == 0
        assert not prices or prices[0].ng == 0
    else:
        assert meta["soft_rows"] is not None and len(meta["soft_rows"]["l1"]) == rows.nnz_out(0)


def test_a_corrupted_export_fails_its_check(exported, tmp_path):
    _, path = exported
    data = json.loads(Path(path).read_text())
    graph = data["functions"]["stage_residual"]
    constant = next(op for op in graph["ops"] if op[0] == "OP_CONST" and op[3] not in (0.0, 1.0))
    constant[3] *= 1.001
    broken = write_export(data, tmp_path / "broken.json")
    _, functions, checks = load_export(broken)
    assert check_errors(functions, checks)["stage_residual"] > 1e-9


def test_graph_round_trip_of_every_operation_kind():
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2)
    expressions = ca.vertcat(ca.sin(x[0]) * y[1], ca.if_else(x[1] > 0.2, ca.exp(x[2]), ca.log1p(y[0] ** 2)),
                             ca.fmax(x[0], y[0]) / (1 + ca.sqrt(x[1] ** 2 + 1)), ca.atan2(x[2], y[1]),
                             ca.tanh(-x[0]) + ca.fabs(y[0]) ** 3, ca.power(y[1] ** 2 + 1, 0.5))
    original = ca.Function("mixed", [x, y], [expressions, ca.jacobian(expressions, x)], ["x", "y"], ["e", "J"])
    rebuilt = graph_to_function(json.loads(json.dumps(function_to_graph(original))))
    rng = np.random.default_rng(3)
    for _ in range(20):
        args = [rng.standard_normal(3), rng.standard_normal(2)]
        for got, want in zip(rebuilt.call(args), original.call(args), strict=True):
            np.testing.assert_allclose(dense(got), dense(want), rtol=1e-14, atol=1e-14)


def test_only_sx_functions_without_calls_are_exported():
    x = ca.MX.sym("x", 2)
    with pytest.raises(ValueError, match="not an SX function"):
        function_to_graph(ca.Function("mx", [x], [ca.sin(x)]))
