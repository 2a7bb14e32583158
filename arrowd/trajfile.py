"""Trajectory files: CSV samples or YAML moves, parsed for arrowctl (to send) and the daemon (to check).

**CSV** (``.csv``): a header line then one sample per line; blank lines and lines starting with ``#``
are skipped.  Columns ``t,x,y,z,theta`` (s, m, m, m, rad) are required, in any order; the velocity
columns ``vx,vy,vz,vtheta`` (m/s, rad/s) and then the acceleration columns ``ax,ay,az,atheta``
(m/s^2, rad/s^2) are optional, each set all or nothing (accelerations need velocities).

Missing derivatives come from the quintic interpolating spline through the samples (the one
``scipy.interpolate.make_interp_spline(k=5)`` gives; :mod:`arrowd.trajectory.splines` solves for its
knot derivatives) with zero velocity and zero acceleration at both ends:
a run starts and ends at rest (the daemon holds the pose before and after), the quintic is C4 so the
acceleration that feeds the adaptive feedforward is smooth and its jerk continuous, where a cubic
spline's acceleration is piecewise linear with a kink at every sample.  With velocities but no
accelerations, the accelerations are the second derivative of the cubic Hermite interpolant of
(X, Xdot) (consistent with both).

**YAML** (``.yaml``/``.yml``): ``moves:`` (or a bare top-level list), each
``{to: [x, y, z, theta_deg], duration: s, rest: s}`` (``rest`` optional: the planner's default).
theta is in degrees in the file and converted to radians when read; everything returned is SI.

Every refusal is a :class:`TrajectoryFileError` naming the file and line:
``traj.csv:14: sample 12 (t = 0.24 s): pose z = -0.45 m is outside the workspace [-0.4, -0.22] m``.

The JSON shape of the ``run`` method is made by :func:`samples_to_params` / :func:`moves_to_params`
and read back (and checked again) by :func:`params_to_samples` / :func:`params_to_moves`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from arrowd.errors import ConfigError, TrajectoryError

POSE_COLUMNS = ("x", "y", "z", "theta")
VELOCITY_COLUMNS = ("vx", "vy", "vz", "vtheta")
ACCELERATION_COLUMNS = ("ax", "ay", "az", "atheta")
ALL_COLUMNS = ("t",) + POSE_COLUMNS + VELOCITY_COLUMNS + ACCELERATION_COLUMNS
MOVE_KEYS = ("to", "duration", "rest")


class TrajectoryFileError(TrajectoryError):
    """A refused trajectory; ``index`` (sample or move, 0-based), ``line`` and ``limit`` when known."""

    def __init__(self, message: str, *, index: int | None = None, line: int | None = None,
                 limit: str | None = None):
        super().__init__(message)
        self.index = index
        self.line = line
        self.limit = limit


@dataclass
class Samples:
    """A sampled trajectory: ``t`` (N,) s and ``X``, ``Xdot``, ``Xddot`` (N, 4) in SI.

    ``given`` says which derivatives came from the source (``"X"``, ``"Xdot"``, ``"Xddot"``);
    ``lines[k]`` is the file line of sample k (a sequence of ints, an ``array('l')`` from a file;
    None for samples from JSON).
    """

    t: np.ndarray
    X: np.ndarray
    Xdot: np.ndarray
    Xddot: np.ndarray
    given: tuple[str, ...] = ("X",)
    source: str = "<samples>"
    lines: Any = None

    kind = "samples"

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def line_of(self, index: int) -> int | None:
        return self.lines[index] if self.lines and 0 <= index < len(self.lines) else None


@dataclass
class Moves:
    """A list of moves, each ``{"to": [x, y, z, theta_rad], "duration": s, "rest": s | None}``."""

    moves: list[dict]
    source: str = "<moves>"
    lines: list | None = None

    kind = "moves"

    def __len__(self) -> int:
        return len(self.moves)

    def line_of(self, index: int) -> int | None:
        return self.lines[index] if self.lines and 0 <= index < len(self.lines) else None

    def to_moves(self) -> list:
        """The moves as :class:`arrowd.trajectory.Move` for the planner."""
        from arrowd.trajectory import Move

        return [Move(tuple(m["to"]), m["duration"], m.get("rest")) for m in self.moves]

    def targets(self) -> np.ndarray:
        return np.array([m["to"] for m in self.moves], dtype=float).reshape(-1, 4)


Trajectory = Samples | Moves


# ------------------------------------------------------------------ loading
#: a trajectory file larger than this is refused before it is read (config: trajectory.max_file_mb)
MAX_FILE_BYTES = 256 * 2 ** 20
#: a CSV line longer than this is refused (a file without line ends is not gathered up to the limit)
MAX_LINE_BYTES = 2 ** 20


def _chunks(path: str | Path, max_bytes: int):
    """The bytes of ``path`` in chunks of at most 1 MiB, never more than ``max_bytes`` in all (a
    regular file's size is checked first; a device or pipe such as ``/dev/zero`` is cut off at the
    limit).

    :raises TrajectoryFileError: unreadable or larger than the limit."""
    import os
    import stat

    limit_mb = f"{max_bytes / 2 ** 20:.4g} MiB"
    try:
        with open(path, "rb") as f:
            st = os.fstat(f.fileno())
            if stat.S_ISREG(st.st_mode) and st.st_size > max_bytes:
                raise TrajectoryFileError(f"{path}: {st.st_size / 2 ** 20:.4g} MiB is larger than the "
                                          f"limit for a trajectory file, {limit_mb}")
            total = 0
            while True:
                chunk = f.read(min(1 << 20, max_bytes + 1 - total))
                if not chunk:
                    return
                total += len(chunk)
                if total > max_bytes:
                    raise TrajectoryFileError(f"{path}: more than {limit_mb} (the limit for a trajectory "
                                              f"file): not read further")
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


def load_trajectory(path: str | Path, model: Any = None, *, max_bytes: int = MAX_FILE_BYTES) -> Samples | Moves:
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
    of 8 bytes a sample at most) plus one chunk, not the text and a Python float per number (a
    50 Hz file of 600 s: 4.4 MB, parsed whole it raised the resident memory by 75 MB).  The limit
    as :func:`read_bounded`'s: a regular file's size first, any other cut off at ``max_bytes``.

    :raises TrajectoryFileError: unreadable, over the limit, not UTF-8 text, or a bad line (named)."""
    reader = _CsvReader(str(path))
    lineno, tail = 0, b""
    for chunk in _chunks(path, max_bytes):
        data = tail + chunk
        end = data.rfind(b"\n") + 1
        tail = data[end:]
        if len(tail) > MAX_LINE_BYTES:               # /dev/zero: refused here, not copied on and on
            raise TrajectoryFileError(f"{path}:{lineno + 1}: a line longer than {MAX_LINE_BYTES >> 20} MiB: "
                                      f"not a CSV file of samples", line=lineno + 1)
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
        from array import array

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
                                      f"({','.join(header)}), got {len(cells)}", index=self.n, line=lineno)
        values = []
        for name, cell in zip(header, cells):
            try:
                v = float(cell)
            except ValueError:
                raise TrajectoryFileError(f"{source}:{lineno}: column {name}: not a number: {cell!r}",
                                          index=self.n, line=lineno) from None
            if not math.isfinite(v):
                raise TrajectoryFileError(f"{source}:{lineno}: column {name}: {cell} is not a finite "
                                          f"number", index=self.n, line=lineno)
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
            raise TrajectoryFileError(f"{source}: empty file (expected a header t,x,y,z,theta and samples)")
        if self.n < 2:
            raise TrajectoryFileError(f"{source}:{self.header_line}: at least 2 samples are needed, got "
                                      f"{self.n}", line=self.header_line)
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
            raise TrajectoryFileError(f"{where}: bad header: unknown column {name!r}{hint}; expected "
                                      f"t,x,y,z,theta[,vx,vy,vz,vtheta[,ax,ay,az,atheta]]", line=lineno)
    dup = [n for n in names if names.count(n) > 1]
    if dup:
        raise TrajectoryFileError(f"{where}: bad header: column {dup[0]!r} appears twice", line=lineno)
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


def make_samples(t, X, Xdot=None, Xddot=None, *, source: str = "<samples>",
                 lines: list | None = None) -> Samples:
    """Check samples (times strictly increasing, shapes, finite) and fill missing derivatives."""
    t = np.asarray(t, dtype=float)
    X = np.asarray(X, dtype=float)

    def where(k: int) -> str:
        ln = lines[k] if lines else None
        return f"{source}:{ln}" if ln else f"{source}: sample {k}"

    if t.ndim != 1 or t.shape[0] < 2:
        raise TrajectoryFileError(f"{source}: at least 2 samples are needed, got {t.size}")
    if X.shape != (t.shape[0], 4):
        raise TrajectoryFileError(f"{source}: X must have shape ({t.shape[0]}, 4), got {X.shape}")
    given = ["X"]
    Xdot = None if Xdot is None else np.asarray(Xdot, dtype=float)
    Xddot = None if Xddot is None else np.asarray(Xddot, dtype=float)
    for name, a in (("t", t[:, None]), ("X", X), ("Xdot", Xdot), ("Xddot", Xddot)):
        if a is None:
            continue
        if name != "t" and a.shape != X.shape:
            raise TrajectoryFileError(f"{source}: {name} must have shape {X.shape}, got {a.shape}")
        bad = ~np.all(np.isfinite(a), axis=1)
        if np.any(bad):
            k = int(np.argmax(bad))
            raise TrajectoryFileError(f"{where(k)}: {name} is not finite (NaN or Inf)", index=k,
                                      line=lines[k] if lines else None)
    steps = np.diff(t)
    if not np.all(steps > 0):
        k = int(np.argmax(~(steps > 0))) + 1
        raise TrajectoryFileError(f"{where(k)}: time must increase strictly: t = {t[k]:.9g} s after "
                                  f"{t[k - 1]:.9g} s", index=k, line=lines[k] if lines else None)
    if Xddot is not None and Xdot is None:
        raise TrajectoryFileError(f"{source}: accelerations need velocities")
    if Xdot is not None:
        given.append("Xdot")
        if Xddot is not None:
            given.append("Xddot")
        else:
            from arrowd.trajectory.splines import cubic_hermite

            Xddot = cubic_hermite(t, X, Xdot)(t, 2)
    else:
        Xdot, Xddot = spline_derivatives(t, X)
    return Samples(t, X, Xdot, Xddot, tuple(given), source, lines)


def spline_derivatives(t: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Xdot, Xddot) at the samples from a quintic interpolating spline at rest at both ends."""
    from arrowd.trajectory.splines import quintic_spline_derivatives

    return quintic_spline_derivatives(t, X)


def parse_moves_yaml(text: str, source: str = "<yaml>") -> Moves:
    from arrowd.config.reader import Section, load_yaml_data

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


# ------------------------------------------------------------------ checks
#: samples checked by one call of the model in :func:`check_reachable`
CHECK_BLOCK = 4096


def check_reachable(traj: Samples | Moves, model: Any) -> None:
    """Refuse the first sample (or move target) ``model.first_violation`` rejects, naming its line;
    4096 samples at a time (the model's check of a whole file at once peaked at 1.4 kB a sample)."""
    if isinstance(traj, Samples):
        Xs = traj.X
    else:
        Xs = traj.targets()
    for k0 in range(0, len(Xs), CHECK_BLOCK):
        bad = model.first_violation(Xs[k0:k0 + CHECK_BLOCK])
        if bad is not None:
            break
    else:
        return
    k, limit, message = bad
    k += k0
    ln = traj.line_of(k)
    where = f"{traj.source}:{ln}" if ln else traj.source
    if isinstance(traj, Samples):
        label = f"sample {k} (t = {traj.t[k]:.6g} s)"
    else:
        label = f"move {k + 1} (target)"
    raise TrajectoryFileError(f"{where}: {label}: {message}", index=k, line=ln, limit=limit)


def locate(traj: Samples | Moves, index: int | None) -> str | None:
    """``file:line`` of sample/move ``index`` (to annotate a refusal the daemon names by index)."""
    if index is None:
        return None
    ln = traj.line_of(int(index))
    return f"{traj.source}:{ln}" if ln else None


# ------------------------------------------------------------------ the JSON shape of `run`
def samples_to_params(traj: Samples, *, derivatives: bool | None = None) -> dict:
    """``{"t": [...], "x": [...], ..., "theta": [...]}`` plus ``vx..vtheta``/``ax..atheta``.

    :param derivatives: send the derivatives too; by default only those the source gave (the
        daemon fills the others with the same spline, so both sides see the same trajectory).
    """
    out: dict[str, list] = {"t": traj.t.tolist()}
    for j, c in enumerate(POSE_COLUMNS):
        out[c] = traj.X[:, j].tolist()
    send_v = derivatives if derivatives is not None else "Xdot" in traj.given
    send_a = derivatives if derivatives is not None else "Xddot" in traj.given
    if send_v:
        for j, c in enumerate(VELOCITY_COLUMNS):
            out[c] = traj.Xdot[:, j].tolist()
    if send_a:
        for j, c in enumerate(ACCELERATION_COLUMNS):
            out[c] = traj.Xddot[:, j].tolist()
    return out


def params_to_samples(params: Any, source: str = "samples") -> Samples:
    """Check the ``samples`` object of ``run`` and rebuild :class:`Samples` (derivatives filled).

    :raises TrajectoryFileError: a missing, unknown or non-numeric column, lengths that differ,
        times not increasing, NaN (the message names the column and the sample index).
    """
    return columns_to_samples(params_to_columns(params, source), source)


def params_to_columns(params: Any, source: str = "samples", first: int = 0) -> dict[str, np.ndarray]:
    """The checked columns of a ``samples`` object (or one chunk of it: ``first`` is the index of
    its sample 0, for messages): every column a list of numbers of one length, the pose columns
    present, velocities and accelerations all or nothing."""
    if not isinstance(params, dict):
        raise TrajectoryFileError(f"{source}: expected an object of columns, got {type(params).__name__}")
    for key in params:
        if key not in ALL_COLUMNS:
            raise TrajectoryFileError(f"{source}: unknown column {key!r}")
    for c in ("t",) + POSE_COLUMNS:
        if c not in params:
            raise TrajectoryFileError(f"{source}: missing column {c!r}")
    n = None
    cols: dict[str, np.ndarray] = {}
    for key, values in params.items():
        if not isinstance(values, list):
            raise TrajectoryFileError(f"{source}.{key}: expected a list of numbers")
        for i, v in enumerate(values):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise TrajectoryFileError(f"{source}.{key}[{first + i}]: not a number: {v!r}", index=first + i)
        if n is None:
            n = len(values)
        elif len(values) != n:
            raise TrajectoryFileError(f"{source}.{key}: {len(values)} values, but t has {n}")
        try:
            cols[key] = np.array(values, dtype=float)
        except OverflowError:
            raise TrajectoryFileError(f"{source}.{key}: a number too large for a float") from None
    for group in (VELOCITY_COLUMNS, ACCELERATION_COLUMNS):
        present = [c for c in group if c in cols]
        if present and len(present) != 4:
            raise TrajectoryFileError(f"{source}: {','.join(group)} go together")
    return cols


def columns_to_samples(cols: dict[str, np.ndarray], source: str = "samples") -> Samples:
    """:class:`Samples` from checked columns (:func:`params_to_columns`), derivatives filled."""
    X = np.stack([cols[c] for c in POSE_COLUMNS], axis=1)
    Xdot = np.stack([cols[c] for c in VELOCITY_COLUMNS], axis=1) if "vx" in cols else None
    Xddot = np.stack([cols[c] for c in ACCELERATION_COLUMNS], axis=1) if "ax" in cols else None
    return make_samples(cols["t"], X, Xdot, Xddot, source=source)


def chunk_params(params: dict, samples_per_chunk: int) -> list[dict]:
    """A ``samples`` object cut into objects of at most ``samples_per_chunk`` samples each (the
    ``upload`` method takes a long trajectory that would not fit in one request line)."""
    n = len(params["t"])
    return [{k: v[a:a + samples_per_chunk] for k, v in params.items()} for a in range(0, n, samples_per_chunk)]


def moves_to_params(traj: Moves) -> list[dict]:
    return [dict(m, to=list(m["to"])) for m in traj.moves]


def params_to_moves(params: Any, source: str = "moves") -> Moves:
    """Check the ``moves`` list of ``run`` (theta in rad) and rebuild :class:`Moves`."""
    if not isinstance(params, list) or not params:
        raise TrajectoryFileError(f"{source}: expected a non-empty list of moves")
    moves = []
    for i, m in enumerate(params):
        where = f"{source}[{i}]"
        if not isinstance(m, dict):
            raise TrajectoryFileError(f"{where}: expected an object {{to, duration, rest}}", index=i)
        for key in m:
            if key not in MOVE_KEYS:
                raise TrajectoryFileError(f"{where}: unknown key {key!r} (expected to, duration, rest)",
                                          index=i)
        for key in ("to", "duration"):
            if key not in m:
                raise TrajectoryFileError(f"{where}: missing key {key!r}", index=i)
        to = m["to"]
        if (not isinstance(to, list) or len(to) != 4
                or not all(_finite_number(v) for v in to)):
            raise TrajectoryFileError(f"{where}.to: expected 4 finite numbers [x, y, z, theta_rad], "
                                      f"got {to!r}", index=i)
        if not _finite_number(m["duration"]) or not m["duration"] > 0:
            raise TrajectoryFileError(f"{where}.duration: must be a number above 0, got {m['duration']!r}",
                                      index=i)
        move = {"to": [float(v) for v in to], "duration": float(m["duration"])}
        if m.get("rest") is not None:
            if not _finite_number(m["rest"]) or m["rest"] < 0:
                raise TrajectoryFileError(f"{where}.rest: must be a number at least 0, got {m['rest']!r}",
                                          index=i)
            move["rest"] = float(m["rest"])
        moves.append(move)
    return Moves(moves, source)


def _finite_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def to_run_params(traj: Samples | Moves) -> dict:
    """The trajectory part of the ``run`` parameters: ``{"samples": ...}`` or ``{"moves": ...}``."""
    if isinstance(traj, Samples):
        return {"samples": samples_to_params(traj)}
    return {"moves": moves_to_params(traj)}


__all__ = ["Samples", "Moves", "TrajectoryFileError", "load_trajectory", "parse_csv", "read_csv",
           "parse_moves_yaml", "make_samples", "spline_derivatives", "check_reachable", "locate",
           "samples_to_params", "params_to_samples", "moves_to_params", "params_to_moves",
           "to_run_params"]
