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
import threading
from contextlib import contextmanager


@contextmanager
def deferred_interrupt():
    """Hold SIGINT (in the main thread) for the block: it is raised as KeyboardInterrupt by the
    block's ``check()`` calls, or when the block ends. Elsewhere, a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return
    got: list[int] = []

    def check() -> None:
        if got:
            raise KeyboardInterrupt

    with _handler(lambda signum, frame: got.append(signum)):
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
def _handler(handler):
    old = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old if old is not None else signal.default_int_handler)
