"""Raising from a signal handler safely.

Python runs a signal handler in the main thread between two of its steps, and that step may be
inside an object's finalizer (``__del__``: llvmlite's, for one, run by the garbage collector while
numba compiles).  An exception raised there never reaches the code that waits for it: Python
prints it as "Exception ignored in ..." and goes on.  A handler that stops the start-up by raising
therefore asks :func:`in_finalizer` first, and where it is true leaves the request noted for the
start's next stage boundary to act on.
"""

from __future__ import annotations


def in_finalizer(frame) -> bool:
    """True when ``frame`` (the one a signal handler interrupted) or one of its callers is an
    object's ``__del__``."""
    while frame is not None:
        if frame.f_code.co_name == "__del__":
            return True
        frame = frame.f_back
    return False
