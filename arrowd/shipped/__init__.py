"""The files arrowd ships: the configurations and the simulated drive's EDS (``config/``) and the
example trajectories (``examples/``), read with :mod:`importlib.resources`.

In the repository ``arrowd/shipped/config`` and ``arrowd/shipped/examples`` are links to the
top-level ``config/`` and ``examples/`` (one copy of each file, where users look for it); a wheel
carries the files themselves (``pyproject.toml``, package data of ``arrowd.shipped``).  The same
calls work in both.

A configuration may name a shipped file by its bare name (``eds: arrow-drive.eds``,
``include: arrow.yaml``): :func:`resolve` takes the file next to the configuration when there is
one, else the shipped file of that name.
"""

from __future__ import annotations

from importlib.resources import files
from importlib.resources.abc import Traversable
from pathlib import Path

KINDS = ("config", "examples")


def _dir(kind: str) -> Traversable:
    if kind not in KINDS:
        raise ValueError(f"shipped files are of kind {' or '.join(KINDS)}, not {kind!r}")
    return files(__name__) / kind


def names(kind: str = "config") -> list[str]:
    """The shipped files of ``kind`` (``config``: ``*.yaml`` and ``*.eds``; ``examples``)."""
    return sorted(p.name for p in _dir(kind).iterdir()
                  if p.is_file() and not p.name.startswith("."))


def configs() -> list[str]:
    """The shipped configuration files (``arrowd --print-config NAME``)."""
    return [n for n in names("config") if n.endswith((".yaml", ".yml"))]


def path(name: str, kind: str = "config") -> Path:
    """The shipped file ``name`` as a filesystem path.

    :raises FileNotFoundError: naming the file and the shipped ones of that kind.
    """
    entry = _dir(kind) / name
    if "/" in name or not entry.is_file():
        raise FileNotFoundError(f"no shipped {kind} file {name!r} (shipped: {', '.join(names(kind))})")
    if not isinstance(entry, Path):    # pip installs a wheel as files; a zipped install has no paths
        raise FileNotFoundError(f"shipped {kind} file {name!r} is not on the filesystem ({entry})")
    return entry


def text(name: str, kind: str = "config") -> str:
    """The text of the shipped file ``name``."""
    return path(name, kind).read_text()


def resolve(name: str, next_to: str | Path, kind: str = "config") -> Path | None:
    """``name`` as a configuration names it: absolute as is; relative, the file next to
    ``next_to`` (a file) when it exists, else the shipped file of that bare name; None when
    neither exists."""
    p = Path(name)
    if p.is_absolute():
        return p if p.exists() else None
    local = Path(next_to).resolve().parent / p
    if local.exists():
        return local
    if p.name == name:
        try:
            return path(name, kind)
        except FileNotFoundError:
            return None
    return None
