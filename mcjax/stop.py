"""Stop requests: Ctrl-C and SIGTERM ask a run to stop at its next safe point (between
tasks, between episode steps, while waiting for workers). A module of its own, imported by
the episode loop, the executors and the command line alike, so that none of them imports
another for it."""

from __future__ import annotations

import os
import signal

__all__ = ["Terminated", "install_signal_handlers", "check_stop"]


class Terminated(KeyboardInterrupt):
    """SIGTERM: stops a run like Ctrl-C does."""


_STOP: dict[str, int | None] = {"signal": None}


def install_signal_handlers() -> None:
    """For the command line: Ctrl-C and SIGTERM request a clean stop, acted upon at the next
    safe point (:func:`check_stop`: between tasks and episode steps, while waiting for
    workers). Raising from the handler itself is not safe: it may land inside an import of
    JAX (a crash) or a garbage-collector callback (silently ignored). A second signal exits
    at once (pool workers die with the process)."""

    def handler(signum, frame):  # noqa: ARG001
        if _STOP["signal"] is not None:
            os._exit(128 + signum)
        _STOP["signal"] = signum

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def check_stop() -> None:
    """Raise KeyboardInterrupt (Ctrl-C) or :class:`Terminated` (SIGTERM) if one was asked."""
    s = _STOP["signal"]
    if s is not None:
        raise Terminated() if s == signal.SIGTERM else KeyboardInterrupt()
