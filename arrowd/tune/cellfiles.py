"""The files a study's runs read, shipped to the workers with the tasks.

A worker of a Dask cluster shares no disk with the machine that starts the study: it needs only
the package.  :func:`collect` gathers every file the runs read (the configuration and the files it
includes, the drives' EDS and DCF files, the trajectories) with their contents, laid out relative
to their common directory so that each ``include:`` and each file name next to a configuration
resolves there as it does here; :func:`materialize` writes such a bundle into a directory of the
worker's (once per bundle and process) and returns where it is.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from arrowd.config.reader import load_yaml_data
from arrowd.shipped import resolve


@dataclass(frozen=True)
class Bundle:
    files: dict               #: relative path -> bytes
    config: str               #: the configuration's relative path
    trajectories: tuple       #: the trajectories' relative paths, in the order given

    @property
    def digest(self) -> str:
        h = hashlib.sha256()
        for name in sorted(self.files):
            h.update(name.encode() + b"\0" + self.files[name] + b"\0")
        return h.hexdigest()[:16]


def _include_chain(path: Path) -> list[Path]:
    chain = [path]
    for _ in range(6):
        data = load_yaml_data(chain[-1].read_text(), str(chain[-1]))
        inc = data.get("include") if isinstance(data, dict) else None
        if not isinstance(inc, str):
            break
        found = resolve(inc, chain[-1])
        if found is None:
            break
        chain.append(Path(found).absolute())
    return chain


def collect(config_path: str, cfg, trajectory_paths) -> Bundle:
    """The bundle of ``config_path`` (loaded as ``cfg``) and ``trajectory_paths``."""
    config = Path(config_path).absolute()
    paths = _include_chain(config)
    drives = cfg.sections.get("drives")
    if drives is not None:
        paths.append(Path(drives.eds).absolute())
        paths += [Path(d.dcf).absolute() for d in drives.drives if getattr(d, "dcf", None)]
    trajs = [Path(p).absolute() for p in trajectory_paths]
    every = list(dict.fromkeys(paths + trajs))
    root = Path(os.path.commonpath([str(p.parent) for p in every]))
    files = {str(p.relative_to(root)): p.read_bytes() for p in every}
    return Bundle(files, str(config.relative_to(root)),
                  tuple(str(p.relative_to(root)) for p in trajs))


_MATERIALIZED: dict[str, Path] = {}


def materialize(bundle: Bundle) -> Path:
    """The directory of this process holding ``bundle``'s files (written on first use)."""
    key = bundle.digest
    where = _MATERIALIZED.get(key)
    if where is None:
        where = Path(tempfile.mkdtemp(prefix=f"arrow-tune-{key}-"))
        for name, content in bundle.files.items():
            target = where / name
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(content)
        _MATERIALIZED[key] = where
    return where
