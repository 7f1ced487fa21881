"""Ctrl-C deferred to a safe point: long loops stop between steps, never inside a C extension's call.

A KeyboardInterrupt raised in the middle of a CasADi, Clarabel or Drake call can surface as a `SystemError` from
the extension instead; so while a `DeferredInterrupt` is active, the first SIGINT only sets ``requested`` and the
loop ends after its current step; a second SIGINT interrupts at once (the previous handler is restored after the
first). Nested ones (a closed loop inside a report) pass the request outward, so every loop ends at its next safe
point. Outside the main thread (where handlers cannot be installed) it does nothing.
"""

from __future__ import annotations

import signal
import threading


class DeferredInterrupt:
    """Context manager: ``with DeferredInterrupt() as interrupt: ... if interrupt.requested: break``."""

    def __init__(self) -> None:
        self.requested = False
        self._previous = None
        self._installed = False

    def _handle(self, signum, frame) -> None:
        self.requested = True
        outer = getattr(self._previous, "__self__", None)
        if isinstance(outer, DeferredInterrupt):  # nested (a run inside a report): the outer loop stops too
            outer.requested = True
        signal.signal(signal.SIGINT, self._previous)  # a second Ctrl-C acts at once (or reaches the outer one)

    def __enter__(self) -> DeferredInterrupt:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.getsignal(signal.SIGINT)
            signal.signal(signal.SIGINT, self._handle)
            self._installed = True
        return self

    def __exit__(self, *exc) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous)
            self._installed = False
