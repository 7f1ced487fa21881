"""The documentation holds: links resolve, each paper equation has one implementing function, RESULTS.md is current.

What counts as a citation of a paper equation (`cited_equations`): in the docstring of a function or method of
`pulley_verify` (nested ones included), a parenthesised number ``(13)``, or a range ``(13)-(15)`` (hyphen or en dash)
that stands for every number from 13 to 15. Module docstrings, class docstrings, comments and other strings do not
count. So a function that uses an equation without implementing it names the implementing function instead ("see
`plate_potential_sym`"), and sizes are written ``u[5]`` or ``(5,)``, never ``(5)``.
"""

from __future__ import annotations

import ast
import json
import re
import unicodedata
from collections import defaultdict
from pathlib import Path

import pytest

from pulley_verify.report.results import RESULTS_FILE, render_results

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "pulley_verify"
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "reports" / RESULTS_FILE]
#: The paper's numbered equations that the code implements: the model (1)-(6), the cost (12)-(15), the bound (16).
PAPER_EQUATIONS = (*range(1, 7), *range(12, 17))

FENCE = re.compile(r"^```.*?^```", re.S | re.M)
INLINE_CODE = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$", re.M)
CITATION = re.compile(r"\((\d+)\)(?:\s*[-\u2013]\s*\((\d+)\))?")
MACHINE_PATH = re.compile(r"(?<![\w.~])/(?:work|home|root|tmp|Users|mnt|opt)/")


def _prose(text: str) -> str:
    """Markdown without fenced code blocks (their lines are neither headings nor links)."""
    return FENCE.sub("", text)


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: its text without Markdown, lower case, punctuation dropped, spaces to -."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link keeps its text
    text = text.replace("`", "").replace("*", "")
    text = text.strip().lower()
    text = "".join(ch for ch in text if ch in " -_" or unicodedata.category(ch)[0] in "LN")
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """Every heading anchor of a Markdown page, with GitHub's -1, -2 suffixes for repeated headings."""
    seen: dict[str, int] = defaultdict(int)
    out = set()
    for match in HEADING.finditer(_prose(page.read_text(encoding="utf-8"))):
        slug = github_slug(match.group(2))
        out.add(slug if seen[slug] == 0 else f"{slug}-{seen[slug]}")
        seen[slug] += 1
    return out


def relative_links(page: Path) -> list[str]:
    """Targets of the page's Markdown links and images that point inside the repository."""
    text = INLINE_CODE.sub("", _prose(page.read_text(encoding="utf-8")))
    return [target for target in LINK.findall(text) if not re.match(r"[a-z][a-z0-9+.-]*:", target)]


def test_slugs_follow_github():
    assert github_slug("The paper's cost: `mode = \"strict\"`") == "the-papers-cost-mode--strict"
    assert github_slug("verify.json") == "verifyjson"
    assert github_slug("Model consistency (`check-model`)") == "model-consistency-check-model"
    assert github_slug("Table 3: computation time per MPC step") == "table-3-computation-time-per-mpc-step"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    broken = []
    for target in relative_links(page):
        path, _, anchor = target.partition("#")
        resolved = (page.parent / path).resolve() if path else page
        if not resolved.exists() or ROOT not in (resolved, *resolved.parents):
            broken.append(f"{target}: no such file in the repository")
        elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
            broken.append(f"{target}: no heading with anchor #{anchor} in {resolved.relative_to(ROOT)}")
    assert not broken, f"{page.relative_to(ROOT)}: " + "; ".join(broken)


def test_the_link_check_can_fail(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("# Title\n\n[ok](#title) [gone](missing.md) [bad](#nothing) `[code](ignored.md)`\n"
                    "```\n[fenced](ignored.md)\n```\n[web](https://example.org)\n", encoding="utf-8")
    assert relative_links(page) == ["#title", "missing.md", "#nothing"]
    assert anchors(page) == {"title"}


@pytest.mark.parametrize("page", [p for p in PAGES if p.parent.name != "reports"],
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_documentation_stands_alone(page):
    """No reference to documents outside the repository and no path of the machine that wrote it."""
    text = page.read_text(encoding="utf-8")
    assert "DESIGN" not in text and "../shared" not in text
    match = MACHINE_PATH.search(text)
    assert match is None, f"{page.name}: machine path at {text[max(match.start() - 40, 0):match.end() + 40]!r}"


def cited_equations(source: str) -> dict[str, set[int]]:
    """Qualified function name -> the equation numbers its docstring cites (see the module docstring)."""
    out: dict[str, set[int]] = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                name = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    numbers = set()
                    for match in CITATION.finditer(ast.get_docstring(child) or ""):
                        first = int(match.group(1))
                        last = int(match.group(2)) if match.group(2) else first
                        numbers.update(range(first, last + 1))
                    if numbers:
                        out[name] = numbers
                visit(child, f"{name}.")

    visit(ast.parse(source), "")
    return out


def citations() -> dict[int, list[str]]:
    """Paper equation -> the functions (``module:qualified.name``) whose docstrings cite it."""
    by_equation: dict[int, list[str]] = defaultdict(list)
    for path in sorted(PACKAGE.rglob("*.py")):
        module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        for name, numbers in cited_equations(path.read_text(encoding="utf-8")).items():
            for number in numbers:
                by_equation[number].append(f"{module}:{name}")
    return by_equation


def test_the_citation_parser_counts_only_function_docstrings():
    source = ('"""Module (1)."""\nclass A:\n    """Class (2)."""\n    def f(self):\n'
              '        """Of (13)-(15) and (6)."""\n        # (3)\n        return "(4)"\n'
              'def g():\n    """Shape (5,), see `f`."""\n')
    assert cited_equations(source) == {"A.f": {6, 13, 14, 15}}


def test_each_paper_equation_is_cited_by_exactly_one_function():
    by_equation = citations()
    wrong = {number: by_equation.get(number, []) for number in PAPER_EQUATIONS if len(by_equation.get(number, [])) != 1}
    assert not wrong, f"paper equations not cited by exactly one function: {wrong}"


def test_the_equation_table_names_the_implementing_functions():
    """docs/cost.md's table from each equation to its function agrees with the docstrings."""
    text = (ROOT / "docs" / "cost.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\| \((\d+)\) \| [^|]* \| `([\w.]+)` \| `([\w.]+)`", text, re.M)
    table = {int(number): f"{module}:{function}" for number, module, function in rows}
    assert sorted(table) == list(PAPER_EQUATIONS)
    by_equation = citations()
    assert {number: by_equation[number] for number in PAPER_EQUATIONS} == {n: [f] for n, f in table.items()}


def test_results_md_is_the_rendering_of_the_committed_report():
    """reports/RESULTS.md is what `pulley-verify report` writes from reports/report.json, byte for byte."""
    data = json.loads((ROOT / "reports" / "report.json").read_text(encoding="utf-8"))
    committed = (ROOT / "reports" / RESULTS_FILE).read_bytes()
    assert render_results(data).encode("utf-8") == committed, "run the report again, or render_results(report.json)"
