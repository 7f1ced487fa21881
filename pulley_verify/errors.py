"""Error types that carry the file, key and value a user got wrong."""

from __future__ import annotations

from pathlib import Path


class ConfigError(ValueError):
    """A configuration value is missing, malformed or out of range.

    The message is one line: ``FILE: KEY = VALUE: what is wrong``, so the CLI can print it as is.
    """

    def __init__(self, reason: str, *, file: str | Path | None = None, key: str | None = None,
                 value: object = None) -> None:
        self.file = None if file is None else str(file)
        self.key = key
        self.value = value
        self.reason = reason
        parts = []
        if self.file is not None:
            parts.append(self.file)
        if key is not None:
            parts.append(f"{key} = {value!r}" if value is not None else key)
        parts.append(reason)
        super().__init__(": ".join(parts))


class NumericalFault(ArithmeticError):  # noqa: N818 (a fault the flight survives, not an error)
    """One MPC step could not produce a usable solution: a non-finite linearization, a failed QP, a non-finite step.

    The closed loop survives it (the step falls back on the shifted previous solution and is recorded as a fault);
    any other exception inside a step is a bug and surfaces.
    """


class PlantFailure(ArithmeticError):  # noqa: N818 (the simulated flight ends, the run is recorded)
    """The simulated plant could not advance (Drake's integrator or discrete solver gave up, or a non-finite force).

    The closed loop ends the flight there with the status ``diverged: ...`` and keeps everything flown until then.
    """
