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
columns by :func:`columns_to_params`; a column a list of numbers, or the base64 text of its float64
values) / :func:`moves_to_params` and read back (and checked again)
by :func:`params_to_samples` / :func:`params_to_moves`; an upload's chunks by
:func:`params_to_columns`, joined by :func:`columns_to_samples`.
"""

from __future__ import annotations

import base64
import binascii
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
def samples_to_columns(traj: Samples, *, derivatives: bool | None = None) -> dict[str, np.ndarray]:
    """The columns of ``run``'s ``samples`` object (``{name: (n,) array}``): t, x..theta, plus
    ``vx..vtheta``/``ax..atheta``.

    :param derivatives: the derivatives too; by default only those the source gave (the daemon
        fills the others with the same spline, so both sides see the same trajectory).
    """
    cols = {"t": traj.t}
    cols.update((c, traj.X[:, j]) for j, c in enumerate(POSE_COLUMNS))
    send_v = derivatives if derivatives is not None else "Xdot" in traj.given
    send_a = derivatives if derivatives is not None else "Xddot" in traj.given
    if send_v:
        cols.update((c, traj.Xdot[:, j]) for j, c in enumerate(VELOCITY_COLUMNS))
    if send_a:
        cols.update((c, traj.Xddot[:, j]) for j, c in enumerate(ACCELERATION_COLUMNS))
    return cols


def samples_to_params(traj: Samples, *, derivatives: bool | None = None,
                      binary: bool = False) -> dict:
    """``run``'s ``samples`` object of ``traj`` (:func:`samples_to_columns`,
    :func:`columns_to_params`)."""
    return columns_to_params(samples_to_columns(traj, derivatives=derivatives), binary=binary)


def columns_to_params(cols: dict[str, np.ndarray], binary: bool = False) -> dict[str, list | str]:
    """Columns (``{name: (n,) array}``) as the ``samples`` object of ``run`` or ``upload``, in the
    order t, x..theta, vx..vtheta, ax..atheta (the columns given only): each a list of floats,
    or with ``binary`` the base64 text of its float64 values, little-endian (what arrowctl sends:
    no float is written as decimal text and read back, and the daemon gets the same float64 bit
    for bit, -0.0 and all)."""
    if binary:
        return {c: base64.b64encode(np.ascontiguousarray(cols[c], dtype="<f8").tobytes()).decode()
                for c in ALL_COLUMNS if c in cols}
    return {c: cols[c].tolist() for c in ALL_COLUMNS if c in cols}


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
        if isinstance(values, str):
            column = binary_column(values, f"{source}.{key}")
            if n is None:
                n = len(column)
            elif len(column) != n:
                raise TrajectoryFileError(f"{source}.{key}: {len(column)} values, but t has {n}")
            cols[key] = column
            continue
        if not isinstance(values, list):
            raise TrajectoryFileError(f"{source}.{key}: expected a list of numbers, or the base64 "
                                      "text of little-endian float64 values")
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


def binary_column(text: str, where: str) -> np.ndarray:
    """A column sent as the base64 text of little-endian float64 values (:func:`columns_to_params`
    with ``binary``), as float64 (NaN and Inf pass here: :func:`make_samples` names the sample)."""
    try:
        raw = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise TrajectoryFileError(f"{where}: not base64 text (expected a list of numbers, or the "
                                  "base64 text of little-endian float64 values)") from None
    if len(raw) % 8:
        raise TrajectoryFileError(f"{where}: {len(raw)} bytes of base64 data, not a whole number "
                                  "of float64 values (8 bytes each)")
    return np.frombuffer(raw, dtype="<f8").astype(float)


def columns_to_samples(cols: dict[str, np.ndarray], source: str = "samples") -> Samples:
    """:class:`Samples` from checked columns (:func:`params_to_columns`), derivatives filled."""
    X = np.stack([cols[c] for c in POSE_COLUMNS], axis=1)
    Xdot = np.stack([cols[c] for c in VELOCITY_COLUMNS], axis=1) if "vx" in cols else None
    Xddot = np.stack([cols[c] for c in ACCELERATION_COLUMNS], axis=1) if "ax" in cols else None
    return make_samples(cols["t"], X, Xdot, Xddot, source=source)


def chunk_params(params: dict, samples_per_chunk: int) -> list[dict]:
    """A ``samples`` object (lists) or its columns (arrays) cut into pieces of at most
    ``samples_per_chunk`` samples each (the ``upload`` method takes a long trajectory that would
    not fit in one request line)."""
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


def to_run_params(traj: Samples | Moves, binary: bool = False) -> dict:
    """The trajectory part of the ``run`` parameters: ``{"samples": ...}`` (``binary``: its
    columns as base64 float64, :func:`columns_to_params`) or ``{"moves": ...}``."""
    if isinstance(traj, Samples):
        return {"samples": samples_to_params(traj, binary=binary)}
    return {"moves": moves_to_params(traj)}


__all__ = ["Samples", "Moves", "TrajectoryFileError", "make_samples", "spline_derivatives",
           "locate", "samples_to_columns", "samples_to_params", "columns_to_params",
           "params_to_samples",
           "params_to_columns", "binary_column", "columns_to_samples", "chunk_params", "moves_to_params",
           "params_to_moves", "to_run_params"]
