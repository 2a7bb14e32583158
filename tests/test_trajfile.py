"""Trajectory files: each kind of mistake refused naming its line; the JSON shape of `run`."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arrowd.config import load_model
from arrowd.trajectory.files import load_trajectory
from arrowd.trajectory.parse import (
    TrajectoryFileError,
    locate,
    moves_to_params,
    params_to_moves,
    params_to_samples,
    samples_to_params,
    to_run_params,
)

CONFIG = "config/arrow.yaml"


@pytest.fixture(scope="module")
def model():
    return load_model(CONFIG)


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD_CSV = """# a comment line
t,x,y,z,theta
0.0,0.00,0.0,-0.30,0.0

0.5,0.05,0.0,-0.30,0.0
1.0,0.10,0.01,-0.28,0.1
"""


def test_csv_read_with_lines_and_spline_derivatives_at_rest(tmp_path, model):
    traj = load_trajectory(_write(tmp_path, "a.csv", GOOD_CSV), model)
    assert traj.kind == "samples" and len(traj) == 3
    assert list(traj.lines) == [3, 5, 6]
    np.testing.assert_array_equal(traj.t, [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(traj.X[2], [0.10, 0.01, -0.28, 0.1])
    np.testing.assert_allclose(traj.Xdot[[0, -1]], 0.0, atol=1e-12)    # at rest at both ends
    np.testing.assert_allclose(traj.Xddot[[0, -1]], 0.0, atol=1e-10)
    assert traj.Xdot[1, 0] > 0.1   # moving forward in x mid-way
    assert traj.given == ("X",)


def test_spline_derivatives_match_a_quintic_move(tmp_path):
    T, d = 1.0, 0.2
    t = np.linspace(0, T, 41)
    tau = t / T
    x = d * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)
    v = d * 30 * tau**2 * (1 - tau) ** 2 / T
    a = d * 60 * tau * (1 - tau) * (1 - 2 * tau) / T**2
    rows = "\n".join(f"{float(ti)!r},{float(xi)!r},0,-0.3,0" for ti, xi in zip(t, x))
    traj = load_trajectory(_write(tmp_path, "q.csv", "t,x,y,z,theta\n" + rows + "\n"))
    np.testing.assert_allclose(traj.Xdot[:, 0], v, atol=2e-5)
    np.testing.assert_allclose(traj.Xddot[:, 0], a, atol=2e-3)


def test_csv_with_derivative_columns_in_any_order(tmp_path):
    text = ("theta,t,x,y,z,vx,vy,vz,vtheta,ax,ay,az,atheta\n"
            "0,0,0,0,-0.3,0,0,0,0,0,0,0,0\n"
            "0,1,0.1,0,-0.3,0.2,0,0,0,1.5,0,0,0\n")
    traj = load_trajectory(_write(tmp_path, "d.csv", text))
    assert traj.given == ("X", "Xdot", "Xddot")
    np.testing.assert_array_equal(traj.Xdot[1], [0.2, 0, 0, 0])
    np.testing.assert_array_equal(traj.Xddot[1], [1.5, 0, 0, 0])
    params = samples_to_params(traj)
    assert set(params) == {"t", "x", "y", "z", "theta", "vx", "vy", "vz", "vtheta",
                           "ax", "ay", "az", "atheta"}


def test_velocities_only_give_hermite_accelerations(tmp_path):
    text = "t,x,y,z,theta,vx,vy,vz,vtheta\n0,0,0,-0.3,0,0,0,0,0\n1,1,0,-0.3,0,0,0,0,0\n"
    traj = load_trajectory(_write(tmp_path, "v.csv", text))
    # cubic Hermite from rest to rest over 1 m in 1 s: x = 3t^2 - 2t^3, x'' = 6 - 12 t
    np.testing.assert_allclose(traj.Xddot[:, 0], [6.0, -6.0])


@pytest.mark.parametrize("text, fragment", [
    ("t,x,y,z\n0,0,0,-0.3\n1,0,0,-0.3\n", ":1: bad header: missing column 'theta'"),
    ("t,x,y,z,theta,speed\n", ":1: bad header: unknown column 'speed'"),
    ("0,0,0,-0.3,0\n1,0,0,-0.3,0\n", ":1: bad header: unknown column '0' (the first line must be the header"),
    ("t,x,y,z,theta,x\n", ":1: bad header: column 'x' appears twice"),
    ("t,x,y,z,theta,vx,vy\n", ":1: bad header: vx,vy,vz,vtheta go together; missing 'vz'"),
    ("t,x,y,z,theta,ax,ay,az,atheta\n", ":1: bad header: acceleration columns need the velocity"),
    ("t,x,y,z,theta\n0,0,0,-0.3,0\n1,0,0,-0.3\n", ":3: expected 5 columns (t,x,y,z,theta), got 4"),
    ("t,x,y,z,theta\n0,0,0,-0.3,0\n\n1,0,zero,-0.3,0\n", ":4: column y: not a number: 'zero'"),
    ("t,x,y,z,theta\n0,0,0,-0.3,0\n1,0,0,nan,0\n", ":3: column z: nan is not a finite number"),
    ("t,x,y,z,theta\n0,0,0,-0.3,0\n1,inf,0,-0.3,0\n", ":3: column x: inf is not a finite number"),
    ("t,x,y,z,theta\n0,0,0,-0.3,0\n0.5,0,0,-0.3,0\n0.5,0,0,-0.3,0\n",
     ":4: time must increase strictly: t = 0.5 s after 0.5 s"),
    ("t,x,y,z,theta\n0,0,0,-0.3,0\n1,0,0,-0.3,0\n0.9,0,0,-0.3,0\n", ":4: time must increase strictly"),
    ("t,x,y,z,theta\n0,0,0,-0.3,0\n", ":1: at least 2 samples are needed, got 1"),
    ("# only a comment\n", ": empty file"),
])
def test_csv_mistakes_refused_naming_the_line(tmp_path, text, fragment):
    path = _write(tmp_path, "bad.csv", text)
    with pytest.raises(TrajectoryFileError) as ei:
        load_trajectory(path)
    assert str(ei.value).startswith(str(path))
    assert fragment in str(ei.value)


def test_unreachable_sample_refused_naming_line_and_limit(tmp_path, model):
    text = ("t,x,y,z,theta\n0,0,0,-0.30,0\n0.5,0,0,-0.35,0\n"
            "# z below the box from here\n1.0,0,0,-0.45,0\n1.5,0,0,-0.30,0\n")
    path = _write(tmp_path, "far.csv", text)
    with pytest.raises(TrajectoryFileError) as ei:
        load_trajectory(path, model)
    err = ei.value
    assert (err.index, err.line, err.limit) == (2, 5, "box.z")
    assert str(err).startswith(f"{path}:5: sample 2 (t = 1 s): pose z = -0.45 m is outside the workspace")
    # without a model the file itself is fine (the daemon checks again)
    traj = load_trajectory(path)
    assert locate(traj, 2) == f"{path}:5"


GOOD_YAML = """# reference moves, theta in degrees
moves:
  - {to: [0.20, 0.00, -0.30, 0], duration: 0.6}
  - to: [0.0, 0.0, -0.30, 15]
    duration: 0.6
    rest: 0.5
"""


def test_yaml_moves_in_si_with_lines(tmp_path, model):
    traj = load_trajectory(_write(tmp_path, "m.yaml", GOOD_YAML), model)
    assert traj.kind == "moves"
    assert traj.moves == [{"to": [0.2, 0.0, -0.3, 0.0], "duration": 0.6},
                          {"to": [0.0, 0.0, -0.3, math.radians(15)], "duration": 0.6, "rest": 0.5}]
    assert traj.lines == [3, 4]
    mv = traj.to_moves()
    assert mv[1].target[3] == pytest.approx(0.2617993877991494) and mv[1].rest_after_s == 0.5
    assert mv[0].rest_after_s is None
    bare = load_trajectory(_write(tmp_path, "b.yml", "- {to: [0.1, 0, -0.3, -10], duration: 1}\n"))
    assert bare.moves == [{"to": [0.1, 0.0, -0.3, math.radians(-10)], "duration": 1.0}]


@pytest.mark.parametrize("text, fragment", [
    ("moves:\n  - {to: [0.1, 0, -0.3, 0]}\n", "missing required key 'duration'"),
    ("moves:\n  - {to: [0.1, 0, -0.3, 0], duration: 1}\n  - {to: [0, 0, -0.3, 0], duration: 1, speed: 2}\n",
     ":3: moves[1].speed: unknown key"),
    ("moves:\n  - {to: [0.1, 0, -0.3], duration: 1}\n", ":2: moves[0].to: expected shape (4,)"),
    ("moves:\n  - {to: [0.1, 0, -0.3, 0], duration: 0}\n", ":2: moves[0].duration: must be above 0.0"),
    ("moves:\n  - {to: [0.1, 0, -0.3, 0], duration: 1, rest: -1}\n", ":2: moves[0].rest: must be at least 0.0"),
    ("moves:\n  - {to: [0.1, 0, .nan, 0], duration: 1}\n", ":2: moves[0].to: expected finite numbers"),
    ("moves: []\n", ":1: moves: expected at least 1 entries"),
    ("moves:\n  - {to: [0.1, 0, -0.3, 0], duration: 1}\nspeed: 3\n", ":3: speed: unknown key"),
    ("moves:\n  - {to: [0.1, 0, -0.3, 0], duration: 1\n", "not valid YAML"),
])
def test_yaml_mistakes_refused_naming_the_line(tmp_path, text, fragment):
    path = _write(tmp_path, "bad.yaml", text)
    with pytest.raises(TrajectoryFileError) as ei:
        load_trajectory(path)
    assert str(ei.value).startswith(f"{path}:")
    assert fragment in str(ei.value)


def test_unreachable_move_target_named(tmp_path, model):
    text = "moves:\n  - {to: [0.1, 0, -0.3, 0], duration: 1}\n  - {to: [0.1, 0, -0.3, 30], duration: 1}\n"
    path = _write(tmp_path, "far.yaml", text)
    with pytest.raises(TrajectoryFileError) as ei:
        load_trajectory(path, model)
    assert (ei.value.index, ei.value.line, ei.value.limit) == (1, 3, "box.theta")
    assert str(ei.value).startswith(f"{path}:3: move 2 (target): pose theta = 0.523599 rad")


def test_unknown_extension_and_missing_file(tmp_path):
    with pytest.raises(TrajectoryFileError, match="unknown trajectory file type '.txt'"):
        load_trajectory(_write(tmp_path, "a.txt", ""))
    with pytest.raises(TrajectoryFileError, match="cannot read trajectory file"):
        load_trajectory(tmp_path / "nope.csv")


def test_samples_params_round_trip_is_identical(tmp_path):
    traj = load_trajectory(_write(tmp_path, "a.csv", GOOD_CSV))
    params = to_run_params(traj)["samples"]
    assert set(params) == {"t", "x", "y", "z", "theta"}   # derivatives rebuilt by the receiver
    back = params_to_samples(params)
    for a in ("t", "X", "Xdot", "Xddot"):
        np.testing.assert_array_equal(getattr(back, a), getattr(traj, a))
    full = params_to_samples(samples_to_params(traj, derivatives=True))
    assert full.given == ("X", "Xdot", "Xddot")
    np.testing.assert_array_equal(full.Xddot, traj.Xddot)


@pytest.mark.parametrize("params, fragment", [
    ([1, 2], "expected an object of columns"),
    ({"t": [0, 1], "x": [0, 0], "y": [0, 0], "z": [0, 0]}, "missing column 'theta'"),
    ({"t": [0, 1], "x": [0, 0], "y": [0, 0], "z": [0, 0], "theta": [0, 0], "w": [0, 0]}, "unknown column 'w'"),
    ({"t": [0, 1], "x": [0, "a"], "y": [0, 0], "z": [0, 0], "theta": [0, 0]}, "samples.x[1]: not a number"),
    ({"t": [0, 1], "x": [0], "y": [0, 0], "z": [0, 0], "theta": [0, 0]}, "samples.x: 1 values, but t has 2"),
    ({"t": [1, 0], "x": [0, 0], "y": [0, 0], "z": [0, 0], "theta": [0, 0]}, "sample 1: time must increase"),
    ({"t": [0, 1], "x": [0, 0], "y": [0, 0], "z": [0, 0], "theta": [0, 0], "vx": [0, 0]},
     "vx,vy,vz,vtheta go together"),
])
def test_params_to_samples_refusals(params, fragment):
    with pytest.raises(TrajectoryFileError) as ei:
        params_to_samples(params)
    assert fragment in str(ei.value)


def test_moves_params_round_trip_and_refusals(tmp_path):
    traj = load_trajectory(_write(tmp_path, "m.yaml", GOOD_YAML))
    assert params_to_moves(moves_to_params(traj)).moves == traj.moves
    with pytest.raises(TrajectoryFileError, match=r"moves\[0\]: unknown key 'speed'"):
        params_to_moves([{"to": [0, 0, -0.3, 0], "duration": 1, "speed": 1}])
    with pytest.raises(TrajectoryFileError, match=r"moves\[0\]: missing key 'duration'"):
        params_to_moves([{"to": [0, 0, -0.3, 0]}])
    with pytest.raises(TrajectoryFileError, match=r"moves\[1\].to: expected 4 finite numbers"):
        params_to_moves([{"to": [0, 0, -0.3, 0], "duration": 1}, {"to": [0, 0, 0], "duration": 1}])
    with pytest.raises(TrajectoryFileError, match=r"moves\[0\].duration: must be a number above 0"):
        params_to_moves([{"to": [0, 0, -0.3, 0], "duration": -1}])


def test_a_long_csv_is_read_in_blocks_and_its_unreachable_sample_named_past_the_first_block(tmp_path, model):
    """10 000 samples (more than two of the reader's and the check's blocks of 4096), comments
    between them: every sample's value and file line kept, and an unreachable sample at index
    9000 refused naming that index and its line (the block offsets added)."""
    from arrowd.trajectory import check, files

    n = 10_000
    t = np.arange(n) * 0.01
    x = 0.05 * np.sin(t)
    lines = ["t,x,y,z,theta"]
    for k in range(n):
        if k % 3000 == 0:
            lines.append(f"# block {k}")
        z = -0.45 if k == 9000 else -0.30
        lines.append(f"{t[k]:.6f},{x[k]:.9f},0,{z},0")
    path = _write(tmp_path, "long.csv", "\n".join(lines) + "\n")
    traj = load_trajectory(path)
    assert len(traj) == n and n > 2 * files.CsvStream(str(path)).block_samples and n > 2 * check.CHECK_BLOCK
    np.testing.assert_allclose(traj.X[:, 0], np.round(x, 9), rtol=0, atol=1e-12)
    expected = [k + 2 + k // 3000 + 1 for k in range(n)]     # header on line 1, a comment every 3000
    assert list(traj.lines) == expected
    with pytest.raises(TrajectoryFileError) as ei:
        load_trajectory(path, model)
    assert (ei.value.index, ei.value.line) == (9000, expected[9000])
    assert str(ei.value).startswith(f"{path}:{expected[9000]}: sample 9000 (t = 90 s)")


def test_cells_numpy_refuses_but_python_reads_are_read_as_before(tmp_path):
    """A block numpy's reader refuses is read a cell at a time, as the whole file always was:
    spaces around a cell, a digit separator (float("1_0") is 10), CRLF line ends."""
    text = "t,x,y,z,theta\r\n0, 0 ,0,-0.3,0\r\n1,1_0e-3,0,-0.3,0\r\n# end\r\n"
    traj = load_trajectory(_write(tmp_path, "odd.csv", text))
    np.testing.assert_array_equal(traj.X[:, 0], [0.0, 0.01])
    assert list(traj.lines) == [2, 3]


def test_yaml_by_libyaml_names_a_syntax_error_as_the_python_parser_does():
    from arrowd.config.reader import load_yaml_data
    from arrowd.errors import ConfigError

    text = "moves:\n  - {to: [0.1, 0, -0.3, 0], duration: 1\n"
    messages = []
    for compiled in (False, True):
        with pytest.raises(ConfigError) as ei:
            load_yaml_data(text, "m.yaml", compiled=compiled)
        messages.append(str(ei.value))
    assert messages[0] == messages[1] and messages[0].startswith("m.yaml:3: not valid YAML")
    good = load_yaml_data(GOOD_YAML, "m.yaml", compiled=True)
    assert good == load_yaml_data(GOOD_YAML, "m.yaml")
    assert good["moves"].item_lines == [3, 4] and good["moves"][1].key_lines["rest"] == 6
