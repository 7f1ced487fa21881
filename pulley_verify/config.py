"""Strict reading of TOML configuration files: unknown keys, wrong types and bad numbers become `ConfigError`."""

from __future__ import annotations

import difflib
import math
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from pulley_verify.errors import ConfigError


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing, non-UTF-8 or malformed file raises `ConfigError` naming it (and the line)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError("file not found", file=path) from None
    except OSError as exc:
        raise ConfigError(f"cannot read file ({exc.strerror})", file=path) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not UTF-8 (byte {exc.start})", file=path) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML ({exc})", file=path) from None


class Table:
    """A TOML table read key by key; `finish` rejects every key that was not read (with a spelling suggestion)."""

    def __init__(self, data: dict[str, Any], *, file: str | Path | None, prefix: str = "") -> None:
        if not isinstance(data, dict):
            raise ConfigError("expected a table", file=file, key=prefix.rstrip(".") or None, value=data)
        self.data = data
        self.file = file
        self.prefix = prefix
        self._known: set[str] = set()

    def key(self, name: str) -> str:
        """Dotted key path of ``name`` inside this table, for messages."""
        return f"{self.prefix}{name}"

    def error(self, name: str, reason: str, value: object = None) -> ConfigError:
        return ConfigError(reason, file=self.file, key=self.key(name), value=value)

    def has(self, name: str) -> bool:
        self._known.add(name)
        return name in self.data

    def raw(self, name: str, default: Any = None, *, required: bool = False) -> Any:
        self._known.add(name)
        if name not in self.data:
            if required:
                close = difflib.get_close_matches(name, [k for k in self.data if isinstance(k, str)], n=1)
                hint = f" (is {close[0]!r} a misspelling? did you mean {name!r}?)" if close else ""
                raise ConfigError(f"required key is missing{hint}", file=self.file, key=self.key(name))
            return default
        return self.data[name]

    def table(self, name: str, *, required: bool = False) -> Table:
        value = self.raw(name, {}, required=required)
        if not isinstance(value, dict):
            raise self.error(name, "expected a table", value)
        return Table(value, file=self.file, prefix=self.key(name) + ".")

    def tables(self, name: str) -> list[Table]:
        value = self.raw(name, [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(name, "expected an array of tables ([[...]])", value)
        return [Table(v, file=self.file, prefix=f"{self.key(name)}[{i}].") for i, v in enumerate(value)]

    def number(self, name: str, default: float | None = None, *, required: bool = False, positive: bool = False,
               nonnegative: bool = False, minimum: float | None = None, maximum: float | None = None) -> float:
        value = self.raw(name, default, required=required or default is None)
        return check_number(value, self.error_for(name), positive=positive, nonnegative=nonnegative,
                            minimum=minimum, maximum=maximum)

    def integer(self, name: str, default: int | None = None, *, required: bool = False, minimum: int | None = None,
                maximum: int | None = None) -> int:
        value = self.raw(name, default, required=required or default is None)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, "expected an integer", value)
        if minimum is not None and value < minimum:
            raise self.error(name, f"must be >= {minimum}", value)
        if maximum is not None and value > maximum:
            raise self.error(name, f"must be <= {maximum}", value)
        return value

    def boolean(self, name: str, default: bool) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, "expected true or false", value)
        return value

    def string(self, name: str, default: str | None = None, *, choices: Iterable[str] | None = None) -> str:
        value = self.raw(name, default, required=default is None)
        if not isinstance(value, str):
            raise self.error(name, "expected a string", value)
        if choices is not None and value not in (choices := tuple(choices)):
            raise self.error(name, f"must be one of {', '.join(choices)}", value)
        return value

    def vector(self, name: str, length: int, default: Iterable[float] | None = None, *, required: bool = False,
               positive: bool = False) -> np.ndarray:
        value = self.raw(name, None if default is None else list(default), required=required or default is None)
        return check_vector(value, length, self.error_for(name), positive=positive)

    def matrix(self, name: str, shape: tuple[int, int], default: Any = None) -> np.ndarray:
        value = self.raw(name, default, required=default is None)
        rows = value if isinstance(value, list) else None
        if rows is None or len(rows) != shape[0]:
            raise self.error(name, f"expected a {shape[0]}x{shape[1]} array of numbers", value)
        return np.array([check_vector(row, shape[1], self.error_for(name)) for row in rows])

    def error_for(self, name: str):
        """A callable building this key's `ConfigError` for a given reason and value."""
        return lambda reason, value: self.error(name, reason, value)

    def finish(self) -> None:
        """Raise on the first key of this table that was never read."""
        for name in self.data:
            if name not in self._known:
                close = difflib.get_close_matches(name, sorted(self._known), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else f"; known keys: {', '.join(sorted(self._known))}"
                raise ConfigError(f"unknown key{hint}", file=self.file, key=self.key(name))


def check_number(value: Any, error, *, positive: bool = False, nonnegative: bool = False,
                 minimum: float | None = None, maximum: float | None = None) -> float:
    """Validate one real number; ``error(reason, value)`` builds the exception."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise error("expected a number", value)
    value = float(value)
    if not math.isfinite(value):
        raise error("must be finite", value)
    if positive and value <= 0.0:
        raise error("must be > 0", value)
    if nonnegative and value < 0.0:
        raise error("must be >= 0", value)
    if minimum is not None and value < minimum:
        raise error(f"must be >= {minimum}", value)
    if maximum is not None and value > maximum:
        raise error(f"must be <= {maximum}", value)
    return value


def check_vector(value: Any, length: int, error, *, positive: bool = False) -> np.ndarray:
    """Validate a list of ``length`` finite numbers."""
    if not isinstance(value, list | tuple | np.ndarray) or len(value) != length:
        raise error(f"expected a list of {length} numbers", value)
    out = np.array([check_number(v, lambda reason, _v: error(reason, value), positive=positive) for v in value])
    return out
