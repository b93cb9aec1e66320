"""Stop requests: Ctrl-C and SIGTERM ask a run to stop at its next safe point (between
tasks, between episode steps, while waiting for workers). A module of its own, imported by
the episode loop, the executors and the command line alike, so that none of them imports
another for it."""

from __future__ import annotations

import contextlib
import os
import select
import signal
import threading
import time

__all__ = ["Terminated", "install_signal_handlers", "signal_handlers", "check_stop",
           "users_interrupt",
           "noting_sigint"]


class Terminated(KeyboardInterrupt):
    """SIGTERM: stops a run like Ctrl-C does."""


_STOP: dict[str, int | None] = {"signal": None, "acted": 0}
_NOTED = {"sigint": False}  # a SIGINT seen by :func:`noting_sigint`'s handler
# the wakeup fd of the signal watcher, and the one it replaced
_WATCHER: dict[str, int | None] = {"fd": None, "old": -1}


def install_signal_handlers() -> None:
    """For the command line: Ctrl-C and SIGTERM request a clean stop, acted upon at the next
    safe point (:func:`check_stop`: between tasks and episode steps, while waiting for
    workers). Raising from the handler itself is not safe: it may land inside an import of
    JAX (a crash) or a garbage-collector callback (silently ignored). A second signal exits
    at once (pool workers die with the process).

    Python runs a signal's handler only when the main thread is back in the interpreter; a
    library call that never returns (pyarrow waiting for a thread it could not start under
    ``ulimit -v``) would ignore both signals. So the signals also wake a watcher thread
    (:func:`signal.set_wakeup_fd`), which exits the process itself on the second one, or
    when no safe point was reached :data:`STOP_GRACE_S` after the first."""

    def handler(signum, frame):  # noqa: ARG001
        if _STOP["signal"] is not None:
            os._exit(128 + signum)
        _STOP["signal"] = signum

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    _start_watcher()


@contextlib.contextmanager
def signal_handlers():
    """:func:`install_signal_handlers` for the duration of a command, then the process's
    own handlers, wakeup fd and stop state back (a command run in a longer-lived process,
    e.g. ``mcjax.cli.main`` called from Python, leaves nothing behind that would act on a
    later signal)."""
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    main = threading.current_thread() is threading.main_thread()
    install_signal_handlers()
    try:
        yield
    finally:
        _stop_watcher()
        if main:
            for s, h in old.items():
                signal.signal(s, h if h is not None else signal.SIG_DFL)
        _STOP.update(signal=None, acted=0)


STOP_GRACE_S = 60.0  # a stop request not acted upon within this is acted upon by the watcher
_WAKE_STOP = 0  # the byte that tells the watcher to end (no signal's number)


def _stop_watcher() -> None:
    w = _WATCHER["fd"]
    if w is None:
        return
    _WATCHER["fd"] = None
    with contextlib.suppress(ValueError, OSError):
        signal.set_wakeup_fd(_WATCHER.get("old", -1) or -1)
    with contextlib.suppress(OSError):
        os.write(w, bytes([_WAKE_STOP]))


def _start_watcher() -> None:
    if _WATCHER["fd"] is not None:
        return
    r, w = os.pipe()
    os.set_blocking(w, False)
    try:
        _WATCHER["old"] = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    except ValueError:  # not the main thread: the handlers above are all there is
        os.close(r)
        os.close(w)
        return
    _WATCHER["fd"] = w

    def exit_now(signum: int, why: str) -> None:
        name = "terminated" if signum == signal.SIGTERM else "interrupted"
        os.write(2, f"mcjax: {name} ({why}); rows written so far are kept (--resume "
                    "continues)\n".encode())
        os._exit(128 + signum)

    def watch() -> None:
        seen = 0
        deadline = None
        while True:
            timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([r], [], [], timeout)
            if not ready:
                if _STOP["acted"]:  # a safe point was reached: the main thread is not stuck
                    deadline = None
                    continue
                # the grace ran out: the main thread is stuck in a library call
                exit_now(_STOP["signal"] or signal.SIGTERM,
                         f"no safe point reached within {STOP_GRACE_S:g} s of the request")
            data = os.read(r, 64)
            if _WAKE_STOP in data:  # the command is over: its handlers are gone
                os.close(r)
                os.close(w)
                return
            for signum in data:
                if signum not in (signal.SIGINT, signal.SIGTERM):
                    continue
                seen += 1
                if seen >= 2:
                    exit_now(signum, "a second signal")
                deadline = time.monotonic() + STOP_GRACE_S

    threading.Thread(target=watch, name="mcjax-stop-watcher", daemon=True).start()


def check_stop() -> None:
    """Raise KeyboardInterrupt (Ctrl-C) or :class:`Terminated` (SIGTERM) if one was asked."""
    s = _STOP["signal"]
    if s is not None:
        _STOP["acted"] = 1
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
