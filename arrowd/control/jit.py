"""Where numba keeps its compiled kernels, and their warm-up; this module does not import numba.

By default numba caches a ``cache=True`` kernel in ``__pycache__`` beside its source, which a
read-only install cannot write.  :func:`configure_cache` must run before
``arrowd.control.kernels`` is first imported (a kernel's cache location is fixed when its module
is imported); importing ``arrowd.control`` does not import the kernels, constructing an object with
``compiled=True`` or calling :func:`warm_up` does.
"""

from __future__ import annotations

import os
import sys

_KERNELS = "arrowd.control.kernels"


def configure_cache(path: str | None) -> None:
    """Cache compiled kernels in ``path`` (created if missing) instead of beside the source;
    None keeps numba's default (or an ``NUMBA_CACHE_DIR`` from the environment).

    :raises RuntimeError: the kernels module is already imported (too late to move its cache)
    """
    if path is None:
        return
    path = os.path.abspath(os.fspath(path))
    if _KERNELS in sys.modules:
        if os.environ.get("NUMBA_CACHE_DIR") == path:
            return                # set up so already (a cycle process forked from the supervisor)
        raise RuntimeError("configure_cache must be called before arrowd.control.kernels is imported")
    os.makedirs(path, exist_ok=True)
    os.environ["NUMBA_CACHE_DIR"] = path
    config = sys.modules.get("numba.core.config")
    if config is not None:        # numba already imported (by another module): it read the env then
        config.CACHE_DIR = path


def warm_up() -> float:
    """Compile or load every kernel and run each once, so that no cycle compiles; seconds taken."""
    from arrowd.control import kernels

    return kernels.warm_up()
