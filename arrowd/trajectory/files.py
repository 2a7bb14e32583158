"""Trajectory files: CSV samples or YAML moves, read for arrowctl (to send) and the daemon (to
check).

**CSV** (``.csv``): a header line then one sample per line; blank lines and lines starting with
``#`` are skipped.  Columns ``t,x,y,z,theta`` (s, m, m, m, rad) are required, in any order; the
velocity columns ``vx,vy,vz,vtheta`` (m/s, rad/s) and then the acceleration columns
``ax,ay,az,atheta`` (m/s^2, rad/s^2) are optional, each set all or nothing (accelerations need
velocities).  Missing derivatives are filled as :func:`arrowd.trajectory.parse.make_samples` says.

**YAML** (``.yaml``/``.yml``): ``moves:`` (or a bare top-level list), each
``{to: [x, y, z, theta_deg], duration: s, rest: s}`` (``rest`` optional: the planner's default).
theta is in degrees in the file and converted to radians when read; everything returned is SI.

Every refusal is a :class:`arrowd.trajectory.parse.TrajectoryFileError` naming the file and line:
``traj.csv:14: sample 12 (t = 0.24 s): pose z = -0.45 m is outside the workspace [-0.4, -0.22] m``.
"""

from __future__ import annotations

import math
import os
import stat
from array import array
from pathlib import Path
from typing import Any

import numpy as np

from arrowd.config.reader import Section, load_yaml_data
from arrowd.errors import ConfigError
from arrowd.trajectory.check import check_reachable
from arrowd.trajectory.parse import (
    ACCELERATION_COLUMNS,
    ALL_COLUMNS,
    POSE_COLUMNS,
    VELOCITY_COLUMNS,
    Moves,
    Samples,
    TrajectoryFileError,
    make_samples,
)

#: a trajectory file larger than this is refused before it is read (config: trajectory.max_file_mb)
MAX_FILE_BYTES = 256 * 2 ** 20
#: a CSV line longer than this is refused (a file without line ends is not gathered up to the limit)
MAX_LINE_BYTES = 2 ** 20


def _chunks(path: str | Path, max_bytes: int):
    """The bytes of ``path`` in chunks of at most 1 MiB, never more than ``max_bytes`` in all (a
    regular file's size is checked first; a device or pipe such as ``/dev/zero`` is cut off at the
    limit).

    :raises TrajectoryFileError: unreadable or larger than the limit."""
    limit_mb = f"{max_bytes / 2 ** 20:.4g} MiB"
    try:
        with open(path, "rb") as f:
            st = os.fstat(f.fileno())
            if stat.S_ISREG(st.st_mode) and st.st_size > max_bytes:
                raise TrajectoryFileError(f"{path}: {st.st_size / 2 ** 20:.4g} MiB is larger than "
                                          f"the limit for a trajectory file, {limit_mb}")
            total = 0
            while True:
                chunk = f.read(min(1 << 20, max_bytes + 1 - total))
                if not chunk:
                    return
                total += len(chunk)
                if total > max_bytes:
                    raise TrajectoryFileError(f"{path}: more than {limit_mb} (the limit for a "
                                              f"trajectory file): not read further")
                yield chunk
    except OSError as exc:
        raise TrajectoryFileError(f"{path}: cannot read trajectory file: {exc.strerror}") from exc


def read_bounded(path: Path, max_bytes: int = MAX_FILE_BYTES) -> str:
    """The text of ``path``, read in chunks and never more than ``max_bytes`` (:func:`_chunks`).

    :raises TrajectoryFileError: unreadable, larger than the limit, or not UTF-8 text."""
    data = b"".join(_chunks(path, max_bytes))
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise TrajectoryFileError(f"{path}: not a text file: {exc}") from exc


def load_trajectory(path: str | Path, model: Any = None, *,
                    max_bytes: int = MAX_FILE_BYTES) -> Samples | Moves:
    """Read a ``.csv`` (samples) or ``.yaml``/``.yml`` (moves) file of at most ``max_bytes``.

    :param model: when given, every sample (or move target) is checked with
        ``model.first_violation`` and an unreachable one is refused naming its line.
    :raises TrajectoryFileError: the file cannot be read or is refused (file and line named).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".yaml", ".yml"):
        raise TrajectoryFileError(f"{path}: unknown trajectory file type {suffix or '(none)'!r} "
                                  f"(expected .csv samples or .yaml moves)")
    if suffix == ".csv":
        traj: Samples | Moves = read_csv(path, max_bytes)
    else:
        traj = parse_moves_yaml(read_bounded(path, max_bytes), str(path))
    if model is not None:
        check_reachable(traj, model)
    return traj


def parse_csv(text: str, source: str = "<csv>") -> Samples:
    """Samples from the text of a CSV file (see the module); :func:`read_csv` streams a file."""
    reader = _CsvReader(source)
    for lineno, raw in enumerate(text.splitlines(), start=1):
        reader.add(lineno, raw)
    return reader.samples()


def read_csv(path: str | Path, max_bytes: int = MAX_FILE_BYTES) -> Samples:
    """Samples from a CSV file read as a stream: 1 MiB at a time, each line parsed as it comes and
    every 4096 samples packed into a float array, so the memory is the samples' arrays (13 floats
    of 8 bytes a sample at most) plus one chunk, not the text and a Python float per number (some
    twenty times the arrays).  The limit as :func:`read_bounded`'s: a regular file's size first,
    any other cut off at ``max_bytes``.

    :raises TrajectoryFileError: unreadable, over the limit, not UTF-8 text, or a bad line
        (named)."""
    reader = _CsvReader(str(path))
    lineno, tail = 0, b""
    for chunk in _chunks(path, max_bytes):
        data = tail + chunk
        end = data.rfind(b"\n") + 1
        tail = data[end:]
        if len(tail) > MAX_LINE_BYTES:               # /dev/zero: refused here, not copied on and on
            raise TrajectoryFileError(f"{path}:{lineno + 1}: a line longer than "
                                      f"{MAX_LINE_BYTES >> 20} MiB: not a CSV file of samples",
                                      line=lineno + 1)
        try:
            text = data[:end].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise TrajectoryFileError(f"{path}: not a text file: {exc}") from exc
        for raw in text.splitlines():
            lineno += 1
            reader.add(lineno, raw)
    if tail:
        try:
            reader.add(lineno + 1, tail.decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise TrajectoryFileError(f"{path}: not a text file: {exc}") from exc
    return reader.samples()


class _CsvReader:
    """One CSV file's samples, a line at a time (:meth:`add`), packed into float arrays every
    :attr:`BLOCK` samples; :meth:`samples` checks and returns them."""

    BLOCK = 4096

    def __init__(self, source: str):
        self.source = source
        self.header: list[str] | None = None
        self.header_line = 0
        self.rows: list[list[float]] = []          # the block being read
        self.blocks: list[np.ndarray] = []
        self.lines = array("l")                    # the file line of each sample
        self.n = 0

    def add(self, lineno: int, raw: str) -> None:
        line = raw.strip()
        if not line or line.startswith("#"):
            return
        source = self.source
        cells = [c.strip() for c in line.split(",")]
        header = self.header
        if header is None:
            self.header, self.header_line = _check_header(cells, source, lineno), lineno
            return
        if len(cells) != len(header):
            raise TrajectoryFileError(f"{source}:{lineno}: expected {len(header)} columns "
                                      f"({','.join(header)}), got {len(cells)}", index=self.n,
                                      line=lineno)
        values = []
        for name, cell in zip(header, cells):
            try:
                v = float(cell)
            except ValueError:
                raise TrajectoryFileError(f"{source}:{lineno}: column {name}: not a number: "
                                          f"{cell!r}", index=self.n, line=lineno) from None
            if not math.isfinite(v):
                raise TrajectoryFileError(f"{source}:{lineno}: column {name}: {cell} is not a "
                                          f"finite number", index=self.n, line=lineno)
            values.append(v)
        self.rows.append(values)
        self.lines.append(lineno)
        self.n += 1
        if len(self.rows) == self.BLOCK:
            self.blocks.append(np.array(self.rows))
            self.rows = []

    def samples(self) -> Samples:
        source, header = self.source, self.header
        if header is None:
            raise TrajectoryFileError(f"{source}: empty file (expected a header t,x,y,z,theta and "
                                      f"samples)")
        if self.n < 2:
            raise TrajectoryFileError(f"{source}:{self.header_line}: at least 2 samples are "
                                      f"needed, got {self.n}", line=self.header_line)
        if self.rows:
            self.blocks.append(np.array(self.rows))
            self.rows = []
        data = self.blocks[0] if len(self.blocks) == 1 else np.concatenate(self.blocks)
        self.blocks = []
        col = {name: data[:, i] for i, name in enumerate(header)}
        t = np.ascontiguousarray(col["t"])
        X = np.stack([col[c] for c in POSE_COLUMNS], axis=1)
        Xdot = np.stack([col[c] for c in VELOCITY_COLUMNS], axis=1) if "vx" in col else None
        Xddot = np.stack([col[c] for c in ACCELERATION_COLUMNS], axis=1) if "ax" in col else None
        return make_samples(t, X, Xdot, Xddot, source=source, lines=self.lines)


def _check_header(cells: list[str], source: str, lineno: int) -> list[str]:
    where = f"{source}:{lineno}"
    names = [c.lower() for c in cells]
    for name in names:
        if name not in ALL_COLUMNS:
            try:
                float(name)
                hint = " (the first line must be the header t,x,y,z,theta)"
            except ValueError:
                hint = ""
            raise TrajectoryFileError(f"{where}: bad header: unknown column {name!r}{hint}; "
                                      f"expected t,x,y,z,theta[,vx,vy,vz,vtheta[,ax,ay,az,atheta]]",
                                      line=lineno)
    dup = [n for n in names if names.count(n) > 1]
    if dup:
        raise TrajectoryFileError(f"{where}: bad header: column {dup[0]!r} appears twice",
                                  line=lineno)
    missing = [c for c in ("t",) + POSE_COLUMNS if c not in names]
    if missing:
        raise TrajectoryFileError(f"{where}: bad header: missing column {missing[0]!r} "
                                  f"(t,x,y,z,theta are required)", line=lineno)
    for group in (VELOCITY_COLUMNS, ACCELERATION_COLUMNS):
        present = [c for c in group if c in names]
        if present and len(present) != 4:
            absent = [c for c in group if c not in names]
            raise TrajectoryFileError(f"{where}: bad header: {','.join(group)} go together; "
                                      f"missing {absent[0]!r}", line=lineno)
    if "ax" in names and "vx" not in names:
        raise TrajectoryFileError(f"{where}: bad header: acceleration columns need the velocity "
                                  f"columns vx,vy,vz,vtheta", line=lineno)
    return names


def parse_moves_yaml(text: str, source: str = "<yaml>") -> Moves:
    try:
        data = load_yaml_data(text, source)
    except ConfigError as exc:
        raise TrajectoryFileError(str(exc)) from exc
    if isinstance(data, list):
        root = Section({"moves": data}, "", source, getattr(data, "line", None))
    elif isinstance(data, dict):
        root = Section(data, "", source)
    else:
        raise TrajectoryFileError(f"{source}: expected a list of moves or a mapping with 'moves:'")
    moves: list[dict] = []
    lines: list[int] = []
    try:
        for sec in root.sections("moves", min_len=1):
            to = sec.vector("to", 4)
            move = {"to": [float(to[0]), float(to[1]), float(to[2]), math.radians(float(to[3]))],
                    "duration": sec.float("duration", above=0.0)}
            rest = sec.float("rest", None, minval=0.0)
            if rest is not None:
                move["rest"] = rest
            sec.check_unused()
            moves.append(move)
            lines.append(int(sec.where().rsplit(":", 1)[-1]) if ":" in sec.where() else None)
        root.check_unused()
    except ConfigError as exc:
        msg = str(exc)
        raise TrajectoryFileError(msg, index=len(moves), line=_line_in(msg, source)) from exc
    return Moves(moves, source, lines)


def _line_in(message: str, source: str) -> int | None:
    head = message[len(source) + 1:].split(":", 1)[0] if message.startswith(source + ":") else ""
    return int(head) if head.isdigit() else None


__all__ = ["load_trajectory", "parse_csv", "read_csv", "parse_moves_yaml", "read_bounded",
           "MAX_FILE_BYTES", "MAX_LINE_BYTES"]
