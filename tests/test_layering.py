"""The import graph of `pulley_verify`: data flows one way, models -> dynamics -> OCP -> closed loop -> run record ->
verify -> report and sweep -> CLI. Every module is parsed with `ast` (imports inside functions count too) and mapped to
a layer; no module may import one of a higher layer, and no modules may import each other in a cycle.

The layers, lowest first (a module may import its own layer and any lower one):

0. base: the data every part shares and its plumbing. ``state`` (the state layout), ``config`` (strict TOML),
   ``params``, ``scenario`` (validated inputs), ``errors``, ``io`` (atomic writes), ``resources`` (data folders,
   portable paths), ``interrupt`` (deferred Ctrl-C), ``run_record`` (the run directory: the contract between plan,
   verify, report and sweep, so it sits below all of them), ``codegen`` (CasADi functions compiled to C; it imports
   nothing of the package, and the scenario names its modes), ``names`` (the registry of QP backend names that the
   scenario validates and the CLI offers), ``lazy`` (a package's names imported on first use).
1. models: the physics and the geometry. ``dynamics`` (1)-(6), ``obstacles`` (13)-(15), ``geometry`` (exact
   clearances), ``robot_description`` (the URDF), ``multibody`` (Drake and Pinocchio models, Drake plants and scene),
   ``consistency`` (the three model implementations compared), ``tension`` (the cable tension of a recorded run,
   shared by plan's summary and verify).
2. ocp: ``ocp`` (transcription, linearization, QP and its backends, RTI and full SQP).
3. closed loop: ``mpc`` (the loop and its summary), ``plant`` (the plants it flies), ``sensor`` (what it measures),
   ``estimator`` (the offset-free MPC's EKF and delay compensation), ``mpc_diagram`` (the same loop as one Drake
   Diagram), and the package's own ``__init__``: its face, which hands on
   the library's main names (base to closed loop) and the version (a sweep's worker probe reads it).
4. verify: ``verify`` (collisions, step replay, tension, divergence, and closed loops against the closed-form run).
5. results: ``report``, ``sweep``, ``bench``.
6. command line: ``cli``, ``__main__``.

An import names the module it imports (``from pulley_verify import state`` is ``pulley_verify.state``); the parent
packages that Python runs first are not edges (a package's ``__init__`` is mapped to its package's layer).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = "pulley_verify"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE

#: Layer of each module or package (the longest matching prefix decides), lowest first.
LAYERS = {
    "pulley_verify.state": 0, "pulley_verify.config": 0, "pulley_verify.params": 0, "pulley_verify.scenario": 0,
    "pulley_verify.errors": 0, "pulley_verify.io": 0, "pulley_verify.resources": 0, "pulley_verify.interrupt": 0,
    "pulley_verify.run_record": 0, "pulley_verify.codegen": 0, "pulley_verify.names": 0, "pulley_verify.lazy": 0,
    "pulley_verify.dynamics": 1, "pulley_verify.obstacles": 1, "pulley_verify.geometry": 1, "pulley_verify.tension": 1,
    "pulley_verify.robot_description": 1, "pulley_verify.multibody": 1, "pulley_verify.consistency": 1,
    "pulley_verify.ocp": 2,
    "pulley_verify.mpc": 3, "pulley_verify.plant": 3, "pulley_verify.sensor": 3, "pulley_verify.mpc_diagram": 3,
    "pulley_verify.estimator": 3,
    "pulley_verify": 3,
    "pulley_verify.verify": 4,
    "pulley_verify.report": 5, "pulley_verify.sweep": 5, "pulley_verify.bench": 5,
    "pulley_verify.cli": 6, "pulley_verify.__main__": 6,
}
LAYER_NAMES = ("base", "models", "ocp", "closed loop", "verify", "results", "command line")
#: Cycles that exist today and are being removed on another branch: each must still be a cycle (delete its entry
#: when it is gone). None left: the QP backends sit behind one interface (ocp/backends).
KNOWN_CYCLES: set[frozenset[str]] = set()


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(path): path for path in sorted(ROOT.rglob("*.py"))}


def imports_of(name: str, source: str, known: set[str], *, is_package: bool = False) -> set[str]:
    """The package's modules that module ``name`` (its ``source``) imports anywhere: at module level or inside
    functions, absolutely or relatively."""
    package = name if is_package else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(source, filename=name)):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names]
        else:
            continue
        found |= {target for target in targets if target in known and target != name}
    return found


def layer_of(name: str) -> int:
    best = max((prefix for prefix in LAYERS if name == prefix or (prefix != PACKAGE and name.startswith(prefix + "."))),
               key=len, default=None)  # the package's own __init__ is mapped by itself, not as a prefix
    if best is None:
        raise KeyError(name)
    return LAYERS[best]


def graph() -> dict[str, set[str]]:
    found = modules()
    return {name: imports_of(name, path.read_text(encoding="utf-8"), set(found), is_package=path.name == "__init__.py")
            for name, path in found.items()}


def cycles(edges: dict[str, set[str]]) -> list[frozenset[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(frozenset(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_every_module_has_a_layer():
    unmapped = []
    for name in modules():
        try:
            layer_of(name)
        except KeyError:
            unmapped.append(name)
    assert not unmapped, f"give these modules a layer in LAYERS (and the docstring): {unmapped}"


def test_no_module_imports_a_higher_layer():
    upward = [f"{name} ({LAYER_NAMES[layer_of(name)]}) imports {target} ({LAYER_NAMES[layer_of(target)]})"
              for name, targets in graph().items() for target in sorted(targets) if layer_of(target) > layer_of(name)]
    assert not upward, "\n".join(upward)


def test_no_import_cycles():
    found = set(cycles(graph()))
    assert found <= KNOWN_CYCLES, f"import cycles: {[sorted(c) for c in found - KNOWN_CYCLES]}"
    gone = KNOWN_CYCLES - found
    assert not gone, f"no longer cycles, delete them from KNOWN_CYCLES: {[sorted(c) for c in gone]}"


def test_the_graph_reader_sees_function_level_and_relative_imports():
    """The checks above can fail: an import inside a function, and a relative one, are edges; a cycle is found."""
    source = "def f():\n    from pulley_verify import cli\n    from .sweep import runner\n    import numpy\n"
    known = {"pulley_verify.cli", "pulley_verify.sweep", "pulley_verify.sweep.runner", "pulley_verify.probe"}
    assert imports_of("pulley_verify.probe", source, known) == {"pulley_verify.cli", "pulley_verify.sweep.runner"}
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [frozenset({"a", "b", "c"})]
