"""Ctrl-C held back where acting on it at once would break something: inside a compiled call
whose worker threads write into arrays the interrupted caller would free (scipy's parallel
k-d tree queries: a segmentation fault), between h5py calls whose weakref callbacks would
swallow the KeyboardInterrupt (the export then carries on), or while files move into place
(an export half replaced). And ignored by worker processes, which their parent stops.

    >>> with deferred_interrupt() as check:
    ...     for frame in range(3):
    ...         check()          # a KeyboardInterrupt here, once Ctrl-C came, at a safe point
"""

from __future__ import annotations

import signal
import sys
import threading
from contextlib import contextmanager

#: Whether Ctrl-C (or SIGTERM, taken as it) came while the command line's handler was in place
#: (:func:`taken_signals`). Raised at once as KeyboardInterrupt, which Python swallows where it
#: lands in a callback (h5py's weakref ones, amid every frame written: a run went on to its
#: end); so the models' call loops raise it again at their next call (:func:`check_requested`).
_requested = False


@contextmanager
def taken_signals():
    """The command line's handling, for the block: SIGINT and SIGTERM (a batch scheduler's stop,
    ``kill``) raise KeyboardInterrupt and are remembered, so that a run stops cleanly, keeps what
    it wrote and stops its child processes; the handlers before are put back after. Main thread
    only (elsewhere a no-op)."""
    global _requested
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _requested = False
    hook = sys.unraisablehook
    if hook is not _unraisable:        # (a block inside another keeps the outer one's default)
        _unraisable.default = hook
    sys.unraisablehook = _unraisable
    try:
        with _handler(_request, (signal.SIGINT, signal.SIGTERM)):
            yield
    finally:
        sys.unraisablehook = hook
        _requested = False


def _unraisable(info) -> None:
    """A KeyboardInterrupt that Python swallowed in a callback is raised again at the next
    safe point: not printed as "Exception ignored" meanwhile. Anything else as before."""
    if not (_requested and isinstance(info.exc_value, KeyboardInterrupt)):
        _unraisable.default(info)


def _request(signum, frame) -> None:
    global _requested
    _requested = True
    raise KeyboardInterrupt


def check_requested() -> None:
    """KeyboardInterrupt if a Ctrl-C or SIGTERM came (under :func:`taken_signals`): a safe point
    between two calls of a long loop."""
    if _requested:
        raise KeyboardInterrupt


@contextmanager
def deferred_interrupt():
    """Hold SIGINT and SIGTERM (in the main thread) for the block: they are raised as
    KeyboardInterrupt by the block's ``check()`` calls, or when the block ends. Elsewhere, a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return
    got: list[int] = []

    def check() -> None:
        if got or _requested:
            raise KeyboardInterrupt

    with _handler(lambda signum, frame: got.append(signum), (signal.SIGINT, signal.SIGTERM)):
        yield check
    check()


@contextmanager
def ignored_interrupt():
    """SIGINT ignored (in the main thread) for the block: processes started in it ignore it too
    (an ignored signal stays ignored across exec), so that Ctrl-C at a terminal, which reaches
    the whole process group, stops only this one, which then stops them."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    with _handler(signal.SIG_IGN):
        yield


@contextmanager
def _handler(handler, signals=(signal.SIGINT,)):
    old = [signal.signal(s, handler) for s in signals]
    try:
        yield
    finally:
        for s, h in zip(signals, old):
            signal.signal(s, h if h is not None else (signal.default_int_handler if s == signal.SIGINT
                                                       else signal.SIG_DFL))
