"""Atomic writes of results: JSON, text and ``.npz`` (no pickle), never half-written."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np


def _atomic_replace(path: Path, write) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        value = float(value)
        return value if math.isfinite(value) else None
    return value


def write_json(path: str | Path, data: Any) -> Path:
    """Write ``data`` as indented JSON (numpy values converted, non-finite floats as null), atomically."""
    text = json.dumps(_jsonable(data), indent=2, sort_keys=False) + "\n"
    return _atomic_replace(Path(path), lambda h: h.write(text.encode("utf-8")))


def write_text(path: str | Path, text: str) -> Path:
    """Write UTF-8 text atomically."""
    return _atomic_replace(Path(path), lambda h: h.write(text.encode("utf-8")))


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write bytes (a PNG, ...) atomically."""
    return _atomic_replace(Path(path), lambda h: h.write(data))


def write_npz(path: str | Path, **arrays: np.ndarray) -> Path:
    """Write arrays to an uncompressed ``.npz`` atomically (numeric arrays only; loading needs no pickle)."""
    for name, array in arrays.items():
        if np.asarray(array).dtype == object:
            raise TypeError(f"array {name!r} has dtype object, which would need pickle")
    return _atomic_replace(Path(path), lambda h: np.savez(h, **arrays))


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Read an ``.npz`` written by `write_npz`, with ``allow_pickle=False``."""
    with np.load(Path(path), allow_pickle=False) as data:
        return {name: data[name] for name in data.files}
