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
