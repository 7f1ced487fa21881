"""Figures of a sweep (Matplotlib, Agg, written atomically): the feasibility map, success rate against mismatch,
noise and the other axes, and the distribution of solve times; plus `write_report`, which writes them with the
summary (``summary.json``, ``summary.md``)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from pulley_verify.io import write_bytes, write_json, write_text
from pulley_verify.run_record import SUMMARY_FILE
from pulley_verify.sweep.outcomes import COLORS, LABELS, OUTCOMES
from pulley_verify.sweep.spec import Case, SweepSpec
from pulley_verify.sweep.summary import (
    FEASIBLE_MARGIN,
    MAX_LEVELS,
    axis_groups,
    current_rows,
    gap_margin,
    markdown,
    summarize_sweep,
)
from pulley_verify.sweep.table import TABLE_FILE, read_rows

MISSING_COLOR = "#ffffff"
DETOUR_COLOR = "#82c99b"  #: passed, but around or over the tunnel rather than between its plates
BESIDE_COLOR = "#b8e0c4"  #: passed through every tunnel in the way, beside one off the start-goal line
#: Bars per panel at most (binned axes have `MAX_LEVELS`).
MAX_BARS = MAX_LEVELS
#: Panels side by side in a success figure; more keys wrap onto further rows.
PANELS_PER_ROW = 4
#: Axes of the first tunnel that the feasibility map already shows.
MAP_KEYS = ("tunnels[0].gap", "tunnels[0].length", "tunnels[0].z", "tunnels[0].x")


def _figure(*args, **kwargs):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    return plt, *plt.subplots(*args, **kwargs)


def _save(plt, fig, path: Path) -> Path:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return write_bytes(path, buffer.getvalue())


def feasibility_figure(fmap: dict, path: Path, title: str) -> Path:
    """Gap height (rows) x tunnel length (columns), each cell coloured by its (majority) outcome."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    gaps, lengths, cells = fmap["gap_m"], fmap["length_m"], fmap["cells"]
    def code(cell: dict) -> int:
        if cell["outcome"] is None:
            return len(OUTCOMES)
        if cell["outcome"] == "passed" and cell["detours"] == cell["passed"]:
            return len(OUTCOMES) + 1
        return OUTCOMES.index(cell["outcome"])

    codes = np.array([[code(c) for c in row] for row in cells])
    plt, fig, ax = _figure(figsize=(1.2 * len(lengths) + 2.5, 0.7 * len(gaps) + 1.8))
    cmap = ListedColormap([COLORS[o] for o in OUTCOMES] + [MISSING_COLOR, DETOUR_COLOR])
    ax.imshow(codes, cmap=cmap, vmin=-0.5, vmax=len(OUTCOMES) + 1.5, origin="lower", aspect="auto")
    for i, row in enumerate(cells):
        for j, cell in enumerate(row):
            if cell["outcome"] is None:
                text = "" if cell["cases"] == 0 else "missing"
            elif cell["n"] > 1:
                text = f"{cell['passed']}/{cell['n']}"
                if cell["min_clearance_m"] is not None:
                    text += f"\n{cell['min_clearance_m'] * 100:.1f} cm"
            elif cell["min_clearance_m"] is not None and cell["outcome"] != "failed":
                text = f"{cell['min_clearance_m'] * 100:.1f} cm" + ("\ndetour" if cell["detours"] else "")
            else:
                text = LABELS[cell["outcome"]]
            ax.text(j, i, text, ha="center", va="center", fontsize=8, color="black" if text == "missing" else "white")
    ax.set_xticks(np.arange(len(lengths) + 1) - 0.5, minor=True)
    ax.set_yticks(np.arange(len(gaps) + 1) - 0.5, minor=True)
    ax.grid(which="minor", color="white", lw=2)
    ax.tick_params(which="minor", length=0)
    ax.set_xticks(range(len(lengths)), [f"{v:g}" for v in lengths])
    ax.set_yticks(range(len(gaps)), [f"{v:g}" for v in gaps])
    ax.set_xlabel("tunnel length (m)")
    ax.set_ylabel("gap height (m)")
    ax.set_title(title, fontsize=10)
    handles = [Patch(color=COLORS[o], label=o.replace("_", " ")) for o in OUTCOMES]
    handles.insert(1, Patch(color=DETOUR_COLOR, label="passed by a detour\n(around or over)"))
    ax.legend(handles=handles, loc="upper left",
              bbox_to_anchor=(1.01, 1.0), fontsize=8, title="cell: min clearance\nor passed/cases", title_fontsize=7)
    return _save(plt, fig, path)


def classes_figure(classes: dict, cases: list[Case], rows: list[dict], path: Path, title: str) -> Path:
    """Left: outcome fractions of the geometrically feasible and infeasible cases (passed split into through every
    tunnel, beside a tunnel off the start-goal line, and by a detour around or over a tunnel in the way), with the
    two pass-through rates; right: each case's outcome against its smallest gap minus the system's smallest vertical
    extent."""
    from matplotlib.patches import Patch

    plt, fig, (left, right) = _figure(1, 2, figsize=(11.0, 3.8), gridspec_kw={"width_ratios": [1, 2.2]})
    by_id = {row["case_id"]: row for row in rows}
    names = ("feasible", "infeasible")
    for i, name in enumerate(names):
        c = classes[name]
        n = max(c["rows"], 1)
        bottom = 0.0
        in_the_way = c.get("passed_through_in_the_way", c["passed_through"])
        shares = [("through", c["passed_through"], COLORS["passed"]),
                  ("beside", in_the_way - c["passed_through"], BESIDE_COLOR),
                  ("detour", c["outcomes"]["passed"] - in_the_way, DETOUR_COLOR)]
        shares += [(o, c["outcomes"][o], COLORS[o]) for o in OUTCOMES[1:]]
        for _, count, color in shares:
            left.bar(i, count / n, bottom=bottom, color=color, width=0.7)
            bottom += count / n
        rate = "" if c["pass_through_rate"] is None else f"\nthrough {c['pass_through_rate']:.1%}"
        if c.get("pass_through_in_the_way_rate") is not None:
            rate += f"\nthose in the way {c['pass_through_in_the_way_rate']:.1%}"
        left.text(i, 1.02, f"n={c['rows']}{rate}", ha="center", va="bottom", fontsize=8)
    left.set_xticks(range(2), names)
    left.set_ylim(0.0, 1.32)
    left.set_ylabel("fraction of cases")
    xs, ys, colors = [], [], []
    rng = np.random.default_rng(0)  # jitter only
    for case in cases:
        row, margin = by_id.get(case.case_id), gap_margin(case)
        if row is None or margin is None:
            continue
        outcome = row["outcome"]
        passed = outcome == "passed"
        beside = passed and row.get("through_tunnels") is not True and row.get("through_tunnels_in_the_way") is True
        detour = passed and row.get("through_tunnels") is not True and not beside
        xs.append(margin * 100)
        ys.append(OUTCOMES.index(outcome) + (0.3 if detour or beside else 0.0) + rng.uniform(-0.12, 0.12))
        colors.append(DETOUR_COLOR if detour else BESIDE_COLOR if beside else COLORS[outcome])
    right.scatter(xs, ys, c=colors, s=14, edgecolors="black", linewidths=0.3)
    right.axvline(FEASIBLE_MARGIN * 100, color="black", ls="--", lw=1)
    right.text(FEASIBLE_MARGIN * 100, len(OUTCOMES) - 0.4, " feasible ->", fontsize=8, va="center")
    right.set_yticks(range(len(OUTCOMES)), [o.replace("_", " ") for o in OUTCOMES], fontsize=8)
    right.set_ylim(-0.6, len(OUTCOMES) - 0.2)
    right.set_xlabel("smallest gap - smallest vertical extent of the system (cm)")
    handles = [Patch(color=COLORS["passed"], label="passed through"),
               Patch(color=BESIDE_COLOR, label="passed beside a tunnel\noff the start-goal line"),
               Patch(color=DETOUR_COLOR, label="passed by a detour")]
    handles += [Patch(color=COLORS[o], label=o.replace("_", " ")) for o in OUTCOMES[1:]]
    right.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.suptitle(title, fontsize=10)
    return _save(plt, fig, path)


def success_figure(summary: dict, keys: list[str], path: Path, title: str) -> Path:
    """Outcomes against each of ``keys``, one panel each: stacked fractions per value (or bin), case counts on top."""
    columns = min(len(keys), PANELS_PER_ROW)
    lines = -(-len(keys) // columns)
    plt, fig, axes = _figure(lines, columns, figsize=(max(4.2, 0.55 * MAX_BARS) * columns, 3.4 * lines),
                             squeeze=False)
    for ax in axes.ravel()[len(keys):]:
        ax.set_visible(False)
    for ax, key in zip(axes.ravel(), keys, strict=False):
        levels = summary["by_axis"][key]
        x = np.arange(len(levels))
        bottom = np.zeros(len(levels))
        for outcome in OUTCOMES:
            share = np.array([lv[outcome] / lv["n"] if lv["n"] else 0.0 for lv in levels])
            ax.bar(x, share, bottom=bottom, color=COLORS[outcome], width=0.8, label=outcome.replace("_", " "))
            bottom += share
        for xi, lv in zip(x, levels, strict=True):
            ax.text(xi, 1.02, f"n={lv['n']}", ha="center", va="bottom", fontsize=7)
        labels = [f"{lv['low']:.3g}-{lv['high']:.3g}" if "low" in lv else
                  (f"{lv['value']:g}" if isinstance(lv["value"], float) else str(lv["value"])) for lv in levels]
        ax.set_xticks(x, labels, rotation=30 if any("-" in t or len(t) > 5 for t in labels) else 0, fontsize=7,
                      ha="right" if any("-" in t for t in labels) else "center")
        ax.set_ylim(0.0, 1.12)
        ax.set_xlabel(key)
        ax.set_ylabel("fraction of cases")
    axes[0][-1].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.97))
    fig.suptitle(title, fontsize=10)
    return _save(plt, fig, path)


def solve_time_figure(rows: list[dict], path: Path, dt_s: float, title: str) -> Path | None:
    """Histograms of the per-case median, p95 and max solve time of an MPC step (ms), with the interval dt."""
    columns = {name: np.array([r[f"solve_ms_{name}"] for r in rows if isinstance(r.get(f"solve_ms_{name}"), float)])
               for name in ("median", "p95", "max")}
    if not len(columns["median"]):
        return None
    plt, fig, ax = _figure(figsize=(6.0, 3.4))
    every = np.concatenate(list(columns.values()))
    low, high = max(every.min(), 1e-3), max(every.max(), dt_s * 1e3)
    bins = np.geomspace(low * 0.9, high * 1.1, 30)
    for name, color in (("median", "#2e86c1"), ("p95", "#e67e22"), ("max", "#c0392b")):
        ax.hist(columns[name], bins=bins, alpha=0.55, color=color, label=f"per-case {name}")
    ax.axvline(dt_s * 1e3, color="black", ls="--", lw=1, label=f"dt = {dt_s * 1e3:g} ms")
    ax.set_xscale("log")
    ax.set_xlabel("solve time of an MPC step (ms)")
    ax.set_ylabel("cases")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    return _save(plt, fig, path)


def write_report(out: str | Path, spec: SweepSpec, cases: list[Case], invocation: dict | None = None) -> dict:
    """Read ``out/results.csv`` and write summary.json, summary.md and the figures; returns the summary."""
    out = Path(out)
    all_rows = read_rows(out / TABLE_FILE)
    rows = current_rows(cases, all_rows)
    summary = summarize_sweep(spec, cases, rows)
    summary["stale_rows"] = len(all_rows) - len(rows)
    figures = []
    title = f"{spec.name}: {summary['rows']} of {summary['cases']} cases"
    if summary["feasibility"]:
        figures.append(feasibility_figure(summary["feasibility"], out / "feasibility.png",
                                          f"{spec.name}: outcome by gap height and tunnel length"))
    if summary["geometric_classes"] and rows:
        figures.append(classes_figure(summary["geometric_classes"], cases, rows, out / "feasible_classes.png",
                                      f"{title}: geometrically feasible and infeasible"))
    groups = axis_groups(spec.axes)
    shown_in_map = set(MAP_KEYS) if summary["feasibility"] else set()
    for group, name, what in (("mismatch", "success_vs_mismatch.png", "plant / model parameters"),
                              ("noise", "success_vs_noise.png", "measurement noise and delay"),
                              ("other", "success_vs_other.png", "other parameters")):
        keys = [k for k in groups[group] if k not in shown_in_map]
        if keys and rows:
            figures.append(success_figure(summary, keys, out / name, f"{title}: success against {what}"))
    solve = solve_time_figure(rows, out / "solve_times.png", cases[0].scenario.horizon.dt,
                              f"{title}: solve time per MPC step")
    if solve is not None:
        figures.append(solve)
    summary["figures"] = [p.name for p in figures]
    if invocation is not None:
        summary["invocation"] = invocation
    write_json(out / SUMMARY_FILE, summary)  # the sweep folder names its summary as a run directory does
    write_text(out / "summary.md", markdown(summary))
    return summary
