"""Where the package's data (``models/``, ``ocp/``) lives, in a checkout and in an installed wheel."""

from __future__ import annotations

from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parent


def data_dir(name: str) -> Path:
    """Directory of the data folder ``name`` ("models" or "ocp").

    A wheel carries the folders as ``pulley_verify/_data/<name>``; a source checkout (or an editable install) has them
    at the repository root beside the package.
    """
    for candidate in (_PACKAGE_DIR / "_data" / name, _PACKAGE_DIR.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"data folder {name!r} not found beside {_PACKAGE_DIR}")


def portable_path(path: str | Path) -> str:
    """``path`` as a committed result should record it: a packaged data file as its data name
    (``ocp/fig4a.toml``), a file of the checkout relative to the repository, anything else as given."""
    text = str(path)
    if text.startswith("<"):  # "<python>", "<data>": not a file
        return text
    resolved = Path(path).resolve()
    for root in (_PACKAGE_DIR / "_data", _PACKAGE_DIR.parent):
        if resolved.is_relative_to(root) and root.is_dir():
            return resolved.relative_to(root).as_posix()
    return text
