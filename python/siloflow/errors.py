"""The two ways a siloflow command fails, and the exit status each maps to."""


class InputError(Exception):
    """Invalid input: a scenario key, a file or an option. The CLI prints it and exits 2.

    The message names the key or file and what is wrong; raise it before any output is written.
    """


class RunError(Exception):
    """A run that went wrong (e.g. a numerical blow-up). The CLI prints it and exits 1.

    Raise it after the output written so far has been flushed, so the user keeps it.
    """


def is_engine_panic(exc: BaseException) -> bool:
    """Whether ``exc`` is a panic of the Rust engine (pyo3's ``PanicException``, a
    BaseException): a bug in siloflow, which the command line reports without a traceback."""
    return type(exc).__name__ == "PanicException" and type(exc).__module__ == "pyo3_runtime"
