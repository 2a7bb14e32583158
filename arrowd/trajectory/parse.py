"""A given trajectory, parsed: the samples or moves of a ``run`` request (or of a file,
:mod:`arrowd.trajectory.files`), checked for shape and numbers and filled to SI samples with their
derivatives, before anything is planned.

Missing derivatives come from the quintic interpolating spline through the samples (the one
``scipy.interpolate.make_interp_spline(k=5)`` gives; :mod:`arrowd.trajectory.splines` solves for its
knot derivatives) with zero velocity and zero acceleration at both ends:
a run starts and ends at rest (the daemon holds the pose before and after), the quintic is C4 so the
acceleration that feeds the adaptive feedforward is smooth and its jerk continuous, where a cubic
spline's acceleration is piecewise linear with a kink at every sample.  With velocities but no
accelerations, the accelerations are the second derivative of the cubic Hermite interpolant of
(X, Xdot) (consistent with both).

The JSON shape of the ``run`` method is made by :func:`samples_to_params` (a block of a file's
columns by :func:`columns_to_params`) / :func:`moves_to_params` and read back (and checked again)
by :func:`params_to_samples` / :func:`params_to_moves`; an upload's chunks by
:func:`params_to_columns`, joined by :func:`columns_to_samples`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from arrowd.errors import TrajectoryError
from arrowd.trajectory.moves import Move
from arrowd.trajectory.splines import cubic_hermite, quintic_spline_derivatives

POSE_COLUMNS = ("x", "y", "z", "theta")
VELOCITY_COLUMNS = ("vx", "vy", "vz", "vtheta")
ACCELERATION_COLUMNS = ("ax", "ay", "az", "atheta")
ALL_COLUMNS = ("t",) + POSE_COLUMNS + VELOCITY_COLUMNS + ACCELERATION_COLUMNS
MOVE_KEYS = ("to", "duration", "rest")


class TrajectoryFileError(TrajectoryError):
    """A refused trajectory; ``index`` (sample or move, 0-based), ``line`` and ``limit`` when
    known."""

    def __init__(self, message: str, *, index: int | None = None, line: int | None = None,
                 limit: str | None = None):
        super().__init__(message)
        self.index = index
        self.line = line
        self.limit = limit


@dataclass
class Samples:
    """A sampled trajectory: ``t`` (N,) s and ``X``, ``Xdot``, ``Xddot`` (N, 4) in SI.

    ``given`` says which derivatives came from the source (``"X"``, ``"Xdot"``, ``"Xddot"``; the
    others are None in samples read only to be sent on, ``make_samples(fill=False)``);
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
        return [Move(tuple(m["to"]), m["duration"], m.get("rest")) for m in self.moves]

    def targets(self) -> np.ndarray:
        return np.array([m["to"] for m in self.moves], dtype=float).reshape(-1, 4)


Trajectory = Samples | Moves


def make_samples(t, X, Xdot=None, Xddot=None, *, source: str = "<samples>",
                 lines: list | None = None, fill: bool = True) -> Samples:
    """Check samples (times strictly increasing, shapes, finite) and fill missing derivatives
    (with ``fill`` False those not given stay None: the samples are only sent on, and their
    receiver fills them)."""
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
        raise TrajectoryFileError(f"{where(k)}: time must increase strictly: t = {t[k]:.9g} s "
                                  f"after {t[k - 1]:.9g} s", index=k,
                                  line=lines[k] if lines else None)
    if Xddot is not None and Xdot is None:
        raise TrajectoryFileError(f"{source}: accelerations need velocities")
    if Xdot is not None:
        given.append("Xdot")
        if Xddot is not None:
            given.append("Xddot")
        elif fill:
            Xddot = cubic_hermite(t, X, Xdot)(t, 2)
    elif fill:
        Xdot, Xddot = spline_derivatives(t, X)
    return Samples(t, X, Xdot, Xddot, tuple(given), source, lines)


def spline_derivatives(t: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Xdot, Xddot) at the samples from a quintic interpolating spline at rest at both ends."""
    return quintic_spline_derivatives(t, X)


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
    cols = {"t": traj.t}
    cols.update((c, traj.X[:, j]) for j, c in enumerate(POSE_COLUMNS))
    send_v = derivatives if derivatives is not None else "Xdot" in traj.given
    send_a = derivatives if derivatives is not None else "Xddot" in traj.given
    if send_v:
        cols.update((c, traj.Xdot[:, j]) for j, c in enumerate(VELOCITY_COLUMNS))
    if send_a:
        cols.update((c, traj.Xddot[:, j]) for j, c in enumerate(ACCELERATION_COLUMNS))
    return columns_to_params(cols)


def columns_to_params(cols: dict[str, np.ndarray]) -> dict[str, list]:
    """Columns (``{name: (n,) array}``) as the ``samples`` object of ``run`` or ``upload``: lists
    of floats in the order t, x..theta, vx..vtheta, ax..atheta (the columns given only)."""
    return {c: cols[c].tolist() for c in ALL_COLUMNS if c in cols}


_NUMBER_BYTES = b"0123456789eE.,+-"
#: the longest a float64's shortest repr can be (``-1.2345678901234567e-308``): a block's text
#: longer than this per cell goes as floats, so that no chunk is longer than its floats would be
#: (the daemon's line limit was sized for those)
MAX_REPR_CHARS = 24


def rows_to_params_text(rows: list[str], header: list[str]) -> str | None:
    """The ``samples`` object of ``upload`` for CSV rows (``header``'s columns; rows that numpy
    read as finite numbers), as JSON text with each number written as the file writes it: what
    :func:`columns_to_params` and ``json.dumps`` make of the same rows, without turning every
    number into a float and back (the receiver's ``json`` reads the same float64 from either:
    both readers round correctly).  None when a cell is not also a JSON number (a space, ``+1``,
    ``.5``, ``1.``, ``007``) or the text is longer than the floats' would be at most: then the
    floats are encoded.

    An integer ``-0`` goes as ``-0.0`` (JSON reads ``-0`` as the integer 0, without its sign)."""
    width = len(header)
    text = "," + ",".join(rows) + ","
    if len(text) > (MAX_REPR_CHARS + 1) * width * len(rows) + 1:
        return None
    negative_zeros = _json_numbers(text)
    if negative_zeros is None:
        return None
    cells = text[1:-1].split(",")
    if len(cells) != width * len(rows):       # numpy read every row as `width` cells
        return None
    for k in negative_zeros.tolist():
        cells[k] = "-0.0"
    order = [header.index(c) for c in ALL_COLUMNS if c in header]
    return "{" + ",".join(f'"{header[i]}":[{",".join(cells[i::width])}]' for i in order) + "}"


def _json_numbers(text: str) -> np.ndarray | None:
    """Whether the cells of ``,a,b,...,z,`` (each a number as ``float`` reads it: numpy's reader
    took them) are JSON numbers too: only digits and ``eE.+-``, no empty cell, no ``+`` but an
    exponent's, a ``.`` between two digits, no leading zero before a digit.  The indices of the
    cells that are ``-0`` (to be sent as ``-0.0``) when they are, else None."""
    raw = text.encode()
    if raw.translate(None, _NUMBER_BYTES):
        return None
    b = np.frombuffer(raw, np.uint8)
    digit = (b >= 0x30) & (b <= 0x39)
    comma = b == 0x2C
    if np.any(comma[:-1] & comma[1:]):                                  # an empty cell
        return None
    if np.any((b[1:-1] == 0x2E) & ~(digit[:-2] & digit[2:])):           # 1. .5 1.e5
        return None
    if np.any((b[1:] == 0x2B) & ~((b[:-1] == 0x65) | (b[:-1] == 0x45))):  # +1
        return None
    minus = b == 0x2D
    start = comma[:-1] | (minus[:-1] & np.concatenate(([False], comma[:-2])))
    if np.any(start[:-1] & (b[1:-1] == 0x30) & digit[2:]):              # 007, -01
        return None
    # "-0" between two commas: the cell that starts after the comma at position p
    at = np.flatnonzero(comma[:-3] & minus[1:-2] & (b[2:-1] == 0x30) & comma[3:])
    return np.searchsorted(np.flatnonzero(comma), at) if at.size else at


def params_to_samples(params: Any, source: str = "samples") -> Samples:
    """Check the ``samples`` object of ``run`` and rebuild :class:`Samples` (derivatives filled).

    :raises TrajectoryFileError: a missing, unknown or non-numeric column, lengths that differ,
        times not increasing, NaN (the message names the column and the sample index).
    """
    return columns_to_samples(params_to_columns(params, source), source)


_NUMBER_TYPES = {int, float}


def params_to_columns(params: Any, source: str = "samples",
                      first: int = 0) -> dict[str, np.ndarray]:
    """The checked columns of a ``samples`` object (or one chunk of it: ``first`` is the index of
    its sample 0, for messages): every column a list of numbers of one length, the pose columns
    present, velocities and accelerations all or nothing."""
    if not isinstance(params, dict):
        raise TrajectoryFileError(f"{source}: expected an object of columns, got "
                                  f"{type(params).__name__}")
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
        if not set(map(type, values)) <= _NUMBER_TYPES:      # JSON's numbers: int and float only
            for i, v in enumerate(values):
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise TrajectoryFileError(f"{source}.{key}[{first + i}]: not a number: "
                                              f"{v!r}", index=first + i)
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
    return [{k: v[a:a + samples_per_chunk] for k, v in params.items()}
            for a in range(0, n, samples_per_chunk)]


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
            raise TrajectoryFileError(f"{where}: expected an object {{to, duration, rest}}",
                                      index=i)
        for key in m:
            if key not in MOVE_KEYS:
                raise TrajectoryFileError(f"{where}: unknown key {key!r} (expected to, duration, "
                                          f"rest)", index=i)
        for key in ("to", "duration"):
            if key not in m:
                raise TrajectoryFileError(f"{where}: missing key {key!r}", index=i)
        to = m["to"]
        if (not isinstance(to, list) or len(to) != 4
                or not all(_finite_number(v) for v in to)):
            raise TrajectoryFileError(f"{where}.to: expected 4 finite numbers "
                                      f"[x, y, z, theta_rad], got {to!r}", index=i)
        if not _finite_number(m["duration"]) or not m["duration"] > 0:
            raise TrajectoryFileError(f"{where}.duration: must be a number above 0, got "
                                      f"{m['duration']!r}", index=i)
        move = {"to": [float(v) for v in to], "duration": float(m["duration"])}
        if m.get("rest") is not None:
            if not _finite_number(m["rest"]) or m["rest"] < 0:
                raise TrajectoryFileError(f"{where}.rest: must be a number at least 0, got "
                                          f"{m['rest']!r}", index=i)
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


__all__ = ["Samples", "Moves", "TrajectoryFileError", "make_samples", "spline_derivatives",
           "locate", "samples_to_params", "columns_to_params", "rows_to_params_text",
           "params_to_samples",
           "params_to_columns", "columns_to_samples", "chunk_params", "moves_to_params",
           "params_to_moves", "to_run_params"]
