"""Where numba keeps its compiled kernels, and their warm-up; this module does not import numba.

By default numba caches a ``cache=True`` kernel in ``__pycache__`` beside its source, which a
read-only install cannot write.  :func:`configure_cache` must run before
``arrowd.control.kernels`` is first imported (a kernel's cache location is fixed when its module
is imported); importing ``arrowd.control`` does not import the kernels, constructing a controller,
a velocity estimator or a safety monitor, or calling :func:`warm_up` does.

numba knows a cached kernel by the content of its own source file only, and a kernel that calls
one of another module (the codec's kernels call :mod:`drivers.memorybus`'s, the steady path the
controllers') keeps that callee as it was compiled.  So a configured cache directory holds the
kernels of one version of the sources: ``path/kernels-<fingerprint>``, the fingerprint a hash of
every source file of ``arrowd``, ``drivers`` and ``sim_plant`` and of numba's version
(:func:`kernel_fingerprint`); another version's directory there is removed.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from importlib import metadata
from pathlib import Path

_KERNELS = "arrowd.control.kernels"
#: the packages whose sources the kernels are compiled from (siblings in a checkout and an install)
PACKAGES = ("arrowd", "drivers", "sim_plant")
_ROOT = Path(__file__).resolve().parents[2]


def kernel_fingerprint(root: str | os.PathLike | None = None) -> str:
    """16 hex digits of sha256 over numba's version and every ``*.py`` of :data:`PACKAGES` under
    ``root`` (default: where this package is), path and content, in a fixed order."""
    base = Path(root) if root is not None else _ROOT
    h = hashlib.sha256()
    try:
        h.update(metadata.version("numba").encode())
    except metadata.PackageNotFoundError:
        h.update(b"numba ?")
    for pkg in PACKAGES:
        for f in sorted((base / pkg).rglob("*.py")):
            h.update(f.relative_to(base).as_posix().encode() + b"\0")
            h.update(f.read_bytes())
            h.update(b"\0")
    return h.hexdigest()[:16]


def cache_dir_for(path: str | os.PathLike) -> str:
    """The directory :func:`configure_cache` puts this version's kernels in under ``path``."""
    return os.path.join(os.path.abspath(os.fspath(path)), "kernels-" + kernel_fingerprint())


def configure_cache(path: str | None) -> None:
    """Cache compiled kernels under ``path`` (created if missing; this version's in
    :func:`cache_dir_for`, other versions' removed) instead of beside the source; None keeps
    numba's default (or an ``NUMBA_CACHE_DIR`` from the environment).

    :raises RuntimeError: the kernels module is already imported (too late to move its cache)
    """
    if path is None:
        return
    base = os.path.abspath(os.fspath(path))
    path = cache_dir_for(base)
    if _KERNELS in sys.modules:
        if os.environ.get("NUMBA_CACHE_DIR") == path:
            return                # set up so already (a cycle process forked from the supervisor)
        raise RuntimeError("configure_cache must be called before arrowd.control.kernels is imported")
    os.makedirs(path, exist_ok=True)
    for other in Path(base).glob("kernels-*"):          # another version's kernels
        if other.is_dir() and str(other) != path:
            shutil.rmtree(other, ignore_errors=True)
    os.environ["NUMBA_CACHE_DIR"] = path
    config = sys.modules.get("numba.core.config")
    if config is not None:        # numba already imported (by another module): it read the env then
        config.CACHE_DIR = path


def _kernels_module():
    # imported here, not at the top: the kernels' cache directory is fixed when numba first
    # imports them, so configure_cache must be able to run before (the module's text)
    import arrowd.control.kernels as kernels

    return kernels


def warm_up() -> float:
    """Compile or load every kernel and run each once, so that no cycle compiles; seconds taken."""
    return _kernels_module().warm_up()


def warmed_kernels():
    """The kernels module (``arrowd.control.kernels``), every kernel compiled or loaded from the
    cache now (:func:`warm_up`) rather than in a cycle: where the objects that call a kernel take
    it from when they are constructed."""
    kernels = _kernels_module()
    kernels.warm_up()
    return kernels
