"""Stop requests: Ctrl-C and SIGTERM ask a run to stop at its next safe point (between
tasks, between episode steps, while waiting for workers). A module of its own, imported by
the episode loop, the executors and the command line alike, so that none of them imports
another for it."""

from __future__ import annotations

import contextlib
import os
import signal
import threading

__all__ = ["Terminated", "install_signal_handlers", "check_stop", "users_interrupt",
           "noting_sigint"]


class Terminated(KeyboardInterrupt):
    """SIGTERM: stops a run like Ctrl-C does."""


_STOP: dict[str, int | None] = {"signal": None}
_NOTED = {"sigint": False}  # a SIGINT seen by :func:`noting_sigint`'s handler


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


def users_interrupt(e: BaseException) -> bool:
    """``e`` is the user's own stop (Ctrl-C or SIGTERM delivered to this process), not a
    KeyboardInterrupt that plugin code raised itself (docs/design.md §4.4, user code is
    contained). Known for sure where mcjax's handlers or :func:`noting_sigint` are in
    place; where Python's own Ctrl-C handler is (a script's main thread outside a run) a
    KeyboardInterrupt is taken as the user's. Elsewhere (pool workers ignore SIGINT, Dask
    runs tasks in threads, which no signal interrupts) it is plugin code's."""
    if not isinstance(e, KeyboardInterrupt):
        return False
    if _STOP["signal"] is not None or _NOTED["sigint"]:
        return True
    return (threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler)


@contextlib.contextmanager
def noting_sigint():
    """Where Python's own Ctrl-C handler is in place (the API, main thread): a SIGINT still
    raises KeyboardInterrupt at once, but is noted first, so that :func:`users_interrupt`
    tells it from a KeyboardInterrupt raised by plugin code."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return

    def handler(signum, frame):  # noqa: ARG001
        _NOTED["sigint"] = True
        raise KeyboardInterrupt

    _NOTED["sigint"] = False
    signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        _NOTED["sigint"] = False
