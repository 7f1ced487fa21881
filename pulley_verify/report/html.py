"""The report's index.html: self-contained (inline CSS, images and replays by relative links, no network)."""

from __future__ import annotations

import html
from typing import Any

STYLE = """
body { font-family: system-ui, -apple-system, 'Segoe UI', sans-serif; margin: 2em auto; max-width: 1180px;
       color: #1d232b; line-height: 1.45; padding: 0 1em; }
h1 { font-size: 1.6em; } h2 { margin-top: 2em; border-bottom: 1px solid #ccd; padding-bottom: .2em; }
table { border-collapse: collapse; margin: .8em 0; font-size: .92em; }
th, td { border: 1px solid #c8ccd4; padding: .3em .6em; text-align: right; }
th { background: #eef1f6; } td.l, th.l { text-align: left; }
.pass { color: #17733a; font-weight: 600; } .fail { color: #b3261e; font-weight: 600; }
img { max-width: 100%; border: 1px solid #dde; margin: .5em 0; }
.small { color: #556; font-size: .88em; } code { background: #f2f4f8; padding: 0 .25em; }
"""


def esc(value: Any) -> str:
    return html.escape(str(value))


def table(headers: list[str], rows: list[list[Any]], left: int = 1) -> str:
    """An HTML table; the first ``left`` columns left-aligned; cells are escaped unless given as ``Raw``."""
    head = "".join(f'<th class="{"l" if i < left else ""}">{esc(h)}</th>' for i, h in enumerate(headers))
    body = []
    for row in rows:
        cells = "".join(f'<td class="{"l" if i < left else ""}">{c if isinstance(c, Raw) else esc(c)}</td>'
                        for i, c in enumerate(row))
        body.append(f"<tr>{cells}</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


class Raw(str):
    """Trusted HTML (generated here, not from data)."""


def verdict(ok: bool | None, yes: str = "yes", no: str = "NO") -> Raw:
    if ok is None:
        return Raw("&ndash;")
    return Raw(f'<span class="{"pass" if ok else "fail"}">{esc(yes if ok else no)}</span>')


def page(title: str, sections: list[tuple[str, str]], intro: str) -> str:
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{esc(title)}</title>",
             f"<style>{STYLE}</style></head><body><h1>{esc(title)}</h1>{intro}"]
    for heading, content in sections:
        parts.append(f"<h2>{esc(heading)}</h2>{content}")
    parts.append("</body></html>\n")
    return "".join(parts)
