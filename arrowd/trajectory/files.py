"""Trajectory files: CSV samples or YAML moves, read for arrowctl (to send) and the daemon (to
check).

**CSV** (``.csv``): a header line then one sample per line; blank lines and lines starting with
``#`` are skipped.  Columns ``t,x,y,z,theta`` (s, m, m, m, rad) are required, in any order; the
velocity columns ``vx,vy,vz,vtheta`` (m/s, rad/s) and then the acceleration columns
``ax,ay,az,atheta`` (m/s^2, rad/s^2) are optional, each set all or nothing (accelerations need
velocities).  Missing derivatives are filled as :func:`arrowd.trajectory.parse.make_samples` says.
Read in blocks (:class:`CsvStream`, numpy's compiled reader), so that arrowctl uploads a long
file while it reads it (:func:`arrowd.cli.run.send_csv`).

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
                chunk = f.read1(min(1 << 20, max_bytes + 1 - total))    # a pipe: what is there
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
    stream = CsvStream(source)
    for _ in stream.feed(text.splitlines()):
        pass
    for _ in stream.finish():
        pass
    return stream.samples()


def read_csv(path: str | Path, max_bytes: int = MAX_FILE_BYTES) -> Samples:
    """Samples from a CSV file read as a stream (:func:`iter_csv`), so the memory is the samples'
    arrays (13 floats of 8 bytes a sample at most) plus one chunk of the file, not its text and a
    Python float per number.  The limit as :func:`read_bounded`'s: a regular file's size first,
    any other cut off at ``max_bytes``.

    :raises TrajectoryFileError: unreadable, over the limit, not UTF-8 text, or a bad line
        (named)."""
    stream = CsvStream(str(path))
    for _ in iter_csv(path, stream, max_bytes):
        pass
    return stream.samples()


def iter_csv(path: str | Path, stream: CsvStream, max_bytes: int = MAX_FILE_BYTES):
    """The column blocks of a CSV file as it is read (:meth:`CsvStream.feed`): the file 1 MiB at
    a time (a pipe as its writer writes), so that the first block is out before the rest is
    read; :meth:`CsvStream.samples` then checks the whole.

    :raises TrajectoryFileError: unreadable, over the limit, not UTF-8 text, or a bad line
        (named)."""
    tail = b""
    for chunk in _chunks(path, max_bytes):
        data = tail + chunk
        end = data.rfind(b"\n") + 1
        tail = data[end:]
        if len(tail) > MAX_LINE_BYTES:               # /dev/zero: refused here, not copied on and on
            line = stream.lineno + 1
            raise TrajectoryFileError(f"{path}:{line}: a line longer than "
                                      f"{MAX_LINE_BYTES >> 20} MiB: not a CSV file of samples",
                                      line=line)
        yield from stream.feed(_decode(data[:end], path).splitlines())
    if tail:
        yield from stream.feed([_decode(tail, path)])
    yield from stream.finish()


def _decode(data: bytes, path) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise TrajectoryFileError(f"{path}: not a text file: {exc}") from exc


class CsvStream:
    """One CSV file's samples, read a piece at a time: :meth:`feed` takes the file's next lines and
    yields a block of columns (``{name: (n,) array}``, the file's own columns) of ``block_samples``
    samples once the sample after them is read (a block from :meth:`feed` is never the last),
    :meth:`finish` the last one, :meth:`samples` checks and returns the whole.

    A block's cells are parsed by numpy's compiled reader (``numpy.loadtxt``, with no comment
    character: the lines given it are the samples' own); a block it refuses, or one with a number
    that is not finite, is read again a cell at a time (:meth:`_parse_rows`, Python's ``float``),
    which names the first bad line and column, so a refusal is the same whichever reader found
    it, and a cell numpy refuses but ``float`` reads (``1_0``) is read as it always was.
"""

    def __init__(self, source: str, block_samples: int = 4096):
        self.source = source
        self.block_samples = int(block_samples)
        self.header: list[str] | None = None
        self.header_line = 0
        self.lineno = 0                            # lines fed so far
        self.rows: list[str] = []                  # the block being gathered, and its lines
        self.row_lines: list[int] = []
        self.blocks: list[np.ndarray] = []
        self.lines = array("l")                    # the file line of each sample
        self.n = 0                                 # samples in the blocks
        self.finished = False                      # the whole file fed (:meth:`finish`)

    def feed(self, lines: list[str]):
        """Take the file's next lines (without their ends); yield each block completed.

        Lines after the header with no comment and no blank line among them (a file's usual
        chunk) are taken whole, without looking at each; a line's spaces are then left to the
        reader (numpy's and Python's both skip them around a number)."""
        if self.header is not None and lines and "" not in lines and \
                not any(map(str.isspace, lines)) and "#" not in "".join(lines):
            first = self.lineno + 1
            self.rows.extend(lines)
            self.row_lines.extend(range(first, first + len(lines)))
            self.lineno += len(lines)
            while len(self.rows) > self.block_samples:
                yield self._block()
            return
        rows, row_lines, lineno = self.rows, self.row_lines, self.lineno
        for k, raw in enumerate(lines):
            lineno += 1
            line = raw.strip()
            if not line or line[0] == "#":
                continue
            if self.header is None:
                cells = [c.strip() for c in line.split(",")]
                self.header, self.header_line = _check_header(cells, self.source, lineno), lineno
                self.lineno = lineno
                yield from self.feed(lines[k + 1:])      # the lines after it: whole if plain
                return
            rows.append(line)
            row_lines.append(lineno)
            if len(rows) > self.block_samples:       # a block, and the sample after it is read
                self.lineno = lineno
                yield self._block()
                rows, row_lines = self.rows, self.row_lines
        self.lineno = lineno

    def finish(self):
        """Yield the last block (if any samples are left): the file is read (:attr:`finished`)."""
        self.finished = True
        if self.rows:
            yield self._block()

    def _block(self) -> dict[str, np.ndarray]:
        n = min(len(self.rows), self.block_samples)
        rows, row_lines = self.rows[:n], self.row_lines[:n]
        del self.rows[:n], self.row_lines[:n]
        width = len(self.header)
        try:
            data = np.loadtxt(rows, delimiter=",", comments=None, dtype=float, ndmin=2)
            good = data.shape == (len(rows), width) and bool(np.isfinite(data).all())
        except ValueError:
            good = False
        if not good:
            data = self._parse_rows(rows, row_lines)
        self.blocks.append(data)
        self.lines.extend(row_lines)
        self.n += len(rows)
        return {name: data[:, i] for i, name in enumerate(self.header)}

    def locate(self, index: int | None) -> str | None:
        """``file:line`` of sample ``index`` of the blocks read so far (None: not read)."""
        if not isinstance(index, int) or not 0 <= index < len(self.lines):
            return None
        return f"{self.source}:{self.lines[index]}"

    def _parse_rows(self, rows: list[str], row_lines: list[int]) -> np.ndarray:
        """The rows a cell at a time: the first bad one refused, naming its line and column."""
        source, header = self.source, self.header
        values = np.empty((len(rows), len(header)))
        for k, (line, lineno) in enumerate(zip(rows, row_lines)):
            cells = [c.strip() for c in line.split(",")]
            index = self.n + k
            if len(cells) != len(header):
                raise TrajectoryFileError(f"{source}:{lineno}: expected {len(header)} columns "
                                          f"({','.join(header)}), got {len(cells)}", index=index,
                                          line=lineno)
            for i, (name, cell) in enumerate(zip(header, cells)):
                try:
                    v = float(cell)
                except ValueError:
                    raise TrajectoryFileError(f"{source}:{lineno}: column {name}: not a number: "
                                              f"{cell!r}", index=index, line=lineno) from None
                if not math.isfinite(v):
                    raise TrajectoryFileError(f"{source}:{lineno}: column {name}: {cell} is not "
                                              f"a finite number", index=index, line=lineno)
                values[k, i] = v
        return values

    def columns(self) -> dict[str, np.ndarray]:
        """The whole file's columns (after the last block), its size checked."""
        source, header = self.source, self.header
        if header is None:
            raise TrajectoryFileError(f"{source}: empty file (expected a header t,x,y,z,theta and "
                                      f"samples)")
        if self.n < 2:
            raise TrajectoryFileError(f"{source}:{self.header_line}: at least 2 samples are "
                                      f"needed, got {self.n}", line=self.header_line)
        if len(self.blocks) > 1:
            self.blocks = [np.concatenate(self.blocks)]
        data = self.blocks[0]
        return {name: data[:, i] for i, name in enumerate(header)}

    def samples(self, fill: bool = True) -> Samples:
        """The whole file's samples, checked (:func:`arrowd.trajectory.parse.make_samples`; with
        ``fill`` False the derivatives the file does not give stay None: arrowctl sends the given
        columns only, and the daemon fills the rest)."""
        col = self.columns()
        t = np.ascontiguousarray(col["t"])
        X = np.stack([col[c] for c in POSE_COLUMNS], axis=1)
        Xdot = np.stack([col[c] for c in VELOCITY_COLUMNS], axis=1) if "vx" in col else None
        Xddot = np.stack([col[c] for c in ACCELERATION_COLUMNS], axis=1) if "ax" in col else None
        return make_samples(t, X, Xdot, Xddot, source=self.source, lines=self.lines, fill=fill)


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
    """Moves from the text of a YAML file (see the module), read by libyaml (PyYAML's compiled
    parser) when it is installed."""
    # the configuration package imports the CAN drivers (a third of arrowctl's start): a CSV file
    # never needs its reader
    from arrowd.config.reader import Section, load_yaml_data

    try:
        data = load_yaml_data(text, source, compiled=True)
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


__all__ = ["load_trajectory", "parse_csv", "read_csv", "iter_csv", "CsvStream", "parse_moves_yaml",
           "read_bounded", "MAX_FILE_BYTES", "MAX_LINE_BYTES"]
