"""Names of a package imported on first use (PEP 562), so that importing the package costs only what is used."""

from __future__ import annotations

import importlib
import sys


def lazy_exports(package: str, exports: dict[str, str]):
    """``(__getattr__, __dir__)`` for ``package`` whose public names ``exports`` maps to their defining modules."""

    def module_getattr(name: str):
        if name in exports:
            return getattr(importlib.import_module(exports[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def module_dir():
        return sorted(set(vars(sys.modules[package])) | set(exports))

    return module_getattr, module_dir
