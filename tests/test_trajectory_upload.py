"""``arrowctl run`` of a CSV file uploads it while it reads it (arrowd.cli.run.send_csv): the
chunks are those of the whole file read first, their binary columns give the daemon the float64
arrowctl read bit for bit, the first one leaves before the file is read to its end, and a refusal
still names the file's line and column."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import numpy as np
import pytest

from arrowd.cli import run
from arrowd.cli.calls import CommandFailed
from arrowd.trajectory import files, parse

CHUNK = run.UPLOAD_CHUNK_SAMPLES
ROOT = Path(__file__).resolve().parents[1]


class FakeDaemon:
    """A client whose ``upload`` answers as the daemon does (the calls kept in order)."""

    def __init__(self, on_upload=None):
        self.calls: list[tuple[str, dict]] = []
        self.replies: list[dict] = []
        self.on_upload = on_upload

    def call(self, method, params, timeout=None):
        params = json.loads(json.dumps(params))     # what the socket carries
        self.calls.append((method, params))
        if self.on_upload is not None:
            self.on_upload(len(self.calls))
        n = sum(len(c["t"]) for c in self.uploads())
        return {"upload": "0123456789abcdef", "samples": n}

    def send(self, method, params):
        """A request sent, its reply kept for :meth:`reply` (the order of the calls kept)."""
        self.replies.append(self.call(method, params))
        return len(self.replies) - 1

    def reply(self, rid, method="request", timeout=None):
        return self.replies[rid]

    def uploads(self) -> list[dict]:
        """Each upload's columns, as the daemon reads them."""
        return [parse.params_to_columns(p["samples"]) for m, p in self.calls if m == "upload"]


def _rows(n: int, start: int = 0, velocities: bool = False) -> list[str]:
    out = []
    for k in range(start, start + n):
        t = 0.02 * k
        row = f"{t:.9g},{0.05 * np.sin(t):.9g},0.001,-0.3,{0.01 * np.cos(t):.9g}"
        out.append(row + (f",{0.05 * np.cos(t):.9g},0,0,0" if velocities else ""))
    return out


def _run_args(path):
    """``arrowctl run PATH --no-wait``'s arguments, as cmd_run takes them."""
    class Args:
        config, file, approach, record = None, str(path), False, None
        timeout, no_wait, json = 10, True, False
    return Args


def _write(tmp_path, lines: list[str], name="long.csv"):
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def test_the_chunks_are_those_of_the_whole_file_read_first(tmp_path):
    """2500 samples with velocities, comments and blank lines between the blocks: the same chunks
    (JSON values equal), the same lines and the same refusal index -> line as the file read whole
    and sent as before."""
    lines = ["# a long file", "t,x,y,z,theta,vx,vy,vz,vtheta"]
    for a in range(0, 2500, 700):
        lines += ["", f"# from sample {a}"] + _rows(min(700, 2500 - a), a, velocities=True)
    path = _write(tmp_path, lines)
    streamed, whole = FakeDaemon(), FakeDaemon()
    traj, params = run.send_csv(streamed, path)
    assert params == {"upload": "0123456789abcdef"}
    expected = files.load_trajectory(path)
    assert run.send_trajectory(whole, expected) == {"upload": "0123456789abcdef"}
    assert streamed.calls == whole.calls
    assert [len(c["t"]) for c in streamed.uploads()] == [1000, 1000, 500]
    assert list(streamed.uploads()[0]) == ["t", "x", "y", "z", "theta", "vx", "vy", "vz", "vtheta"]
    assert list(traj.lines) == list(expected.lines) and len(traj) == 2500
    np.testing.assert_array_equal(traj.Xdot, expected.Xdot)
    assert traj.given == ("X", "Xdot") and traj.Xddot is None     # the daemon fills it
    assert parse.locate(traj, 1234) == parse.locate(expected, 1234)


@pytest.mark.parametrize("n, uploads", [(2, []), (CHUNK, []), (CHUNK + 1, [CHUNK, 1])])
def test_a_file_of_one_chunk_goes_in_the_run_request(tmp_path, n, uploads):
    path = _write(tmp_path, ["t,x,y,z,theta"] + _rows(n))
    client = FakeDaemon()
    traj, params = run.send_csv(client, path)
    assert [len(c["t"]) for c in client.uploads()] == uploads
    if uploads:
        assert params == {"upload": "0123456789abcdef"}
        assert client.calls[1][1]["upload"] == "0123456789abcdef"     # appended to the first
    else:
        assert params == parse.to_run_params(files.load_trajectory(path), binary=True)
        assert not client.calls


def test_the_first_upload_leaves_before_the_file_is_read_to_its_end(tmp_path):
    """Through a pipe: the writer writes the header and one chunk and a sample more, then waits
    until the first upload has left (a state, bounded only to fail rather than hang), then writes
    the rest.  A reader that read the whole file first would upload only after that bound."""
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    first_upload = threading.Event()
    order: list[str] = []

    def write():
        with open(fifo, "w") as f:
            f.write("\n".join(["t,x,y,z,theta"] + _rows(CHUNK + 1)) + "\n")
            f.flush()
            if not first_upload.wait(120):
                order.append("no upload before the rest")
            f.write("\n".join(_rows(1500, CHUNK + 1)) + "\n")
            order.append("rest written")

    def on_upload(k):
        if k == 1:
            order.append("first upload")
            first_upload.set()

    writer = threading.Thread(target=write)
    writer.start()
    client = FakeDaemon(on_upload)
    traj, params = run.send_csv(client, fifo)
    writer.join()
    assert order == ["first upload", "rest written"]
    assert len(traj) == CHUNK + 1 + 1500 and params == {"upload": "0123456789abcdef"}
    assert [len(c["t"]) for c in client.uploads()] == [1000, 1000, 501]


def test_refusals_name_the_line_wherever_they_are(tmp_path):
    rows = _rows(3000)
    # a bad cell in the first chunk: refused before anything is sent
    bad = rows[:500] + ["10.0,0.01,zero,-0.3,0"] + rows[501:]
    path = _write(tmp_path, ["t,x,y,z,theta"] + bad, "cell.csv")
    client = FakeDaemon()
    with pytest.raises(parse.TrajectoryFileError) as ei:
        run.send_csv(client, path)
    assert str(ei.value) == f"{path}:502: column y: not a number: 'zero'" and not client.calls
    assert (ei.value.index, ei.value.line) == (500, 502)
    # a bad column count in the third chunk: named after the first two chunks went out
    bad = rows[:2100] + ["42.0,0.01,0,-0.3"] + rows[2101:]
    path = _write(tmp_path, ["t,x,y,z,theta"] + bad, "count.csv")
    client = FakeDaemon()
    with pytest.raises(parse.TrajectoryFileError) as ei:
        run.send_csv(client, path)
    assert str(ei.value) == f"{path}:2102: expected 5 columns (t,x,y,z,theta), got 4"
    assert [len(c["t"]) for c in client.uploads()] == [1000, 1000]
    # time going back in the second chunk: the whole is checked before its last chunk leaves
    bad = rows[:1500] + ["1.0,0.01,0,-0.3,0"] + rows[1501:]
    path = _write(tmp_path, ["t,x,y,z,theta", "# comment"] + bad, "time.csv")
    client = FakeDaemon()
    with pytest.raises(parse.TrajectoryFileError) as ei:
        run.send_csv(client, path)
    assert str(ei.value) == f"{path}:1503: time must increase strictly: t = 1 s after 29.98 s"
    assert len(client.uploads()) == 2 and not any(m == "run" for m, _ in client.calls)


def test_arrowctl_run_reports_a_refusal_with_its_line(tmp_path):
    """cmd_run turns the refusal into arrowctl's message (exit 1): file, line and column."""
    path = _write(tmp_path, ["t,x,y,z,theta"] + _rows(1200)[:1100] + ["22,0,0,nan,0"], "nan.csv")

    Args = _run_args(path)
    client = FakeDaemon()
    with pytest.raises(CommandFailed) as ei:
        run.cmd_run(client, Args)
    assert str(ei.value) == f"{path}:1102: column z: nan is not a finite number"
    assert len(client.uploads()) == 1 and not any(m == "run" for m, _ in client.calls)


def test_a_chunk_the_daemon_refuses_is_named_by_its_file_line(tmp_path):
    """The daemon refuses an upload's sample by its index in the upload (``data.index``, the
    chunk's reachability: arrowd.trajectory.check.check_reachable_chunk): arrowctl adds the file's
    line of that sample, a CSV streamed or a file read whole; nothing more is sent."""
    from arrowd.server.errors import RpcError

    class Refusing(FakeDaemon):
        """Refuses the second upload, in its reply (sent ahead or not)."""

        def call(self, method, params, timeout=None):
            result = super().call(method, params, timeout)
            if method == "upload" and len(self.uploads()) == 2:
                raise RpcError("upload: sample 1500 (t = 30 s): pose z = -0.45 m is outside the "
                               "workspace", -32002, {"index": 1500, "limit": "workspace"})
            return result

        def send(self, method, params):
            try:
                return super().send(method, params)
            except RpcError as exc:            # the error comes with the reply
                self.replies.append(exc)
                return len(self.replies) - 1

        def reply(self, rid, method="request", timeout=None):
            if isinstance(self.replies[rid], RpcError):
                raise self.replies[rid]
            return self.replies[rid]

    rows = _rows(2500)
    path = _write(tmp_path, ["# comment", "t,x,y,z,theta", ""] + rows, "far.csv")

    Args = _run_args(path)
    client = Refusing()
    with pytest.raises(CommandFailed) as ei:
        run.cmd_run(client, Args)
    assert str(ei.value).endswith(f"outside the workspace ({path}:1504)"), str(ei.value)
    assert ei.value.error["code"] == -32002
    assert len(client.uploads()) == 2 and not any(m == "run" for m, _ in client.calls)
    Args.config = str(ROOT / "config" / "sim.yaml")     # read whole and checked first, then sent
    client = Refusing()
    with pytest.raises(CommandFailed) as ei:
        run.cmd_run(client, Args)
    assert str(ei.value).endswith(f"outside the workspace ({path}:1504)"), str(ei.value)
    assert len(client.uploads()) == 2 and not any(m == "run" for m, _ in client.calls)


def _bits(chunk: dict) -> dict:
    return {k: np.asarray(v, dtype=float).view(np.int64).tolist() for k, v in chunk.items()}


#: cells as a file may write them, JSON numbers or not
CELLS = ["0", "-0", "-0.0", "5", "-7", "1e-07", "-4.58792526e-07", "1E+3", "2.5e0", "0.1",
         "0.1000000000000000055511151231257827", "123456789012345678901", "9.999e99",
         "-0.30000221", "1e-320", "+1", ".5", "-.5", "1.", "1.e3", "007", "-01", " 1"]


def test_the_daemon_reads_the_floats_arrowctl_read_bit_for_bit(tmp_path):
    """Every cell numpy reads (JSON numbers or not: ``+1``, ``.5``, ``007``, a space; ``-0`` with
    its sign; a subnormal) reaches the daemon's reader (``params_to_columns``) as the same float64,
    bit for bit, in every block and in the file read whole; lists of numbers read as the same."""
    rng = np.random.default_rng(3)
    lines = ["t,x,y,z,theta"]
    for k in range(3 * CHUNK + 10):
        lines.append(",".join([f"{0.02 * k:.9g}"] + [CELLS[int(i)] for i in
                                                     rng.integers(len(CELLS), size=4)]))
    path = _write(tmp_path, lines)
    streamed, whole = FakeDaemon(), FakeDaemon()
    traj, _ = run.send_csv(streamed, path)
    run.send_trajectory(whole, files.load_trajectory(path))
    read = np.loadtxt(path, delimiter=",", skiprows=1)
    got = {k: np.concatenate([c[k] for c in streamed.uploads()]) for k in ("t", "x", "y", "z", "theta")}
    assert _bits(got) == _bits({k: read[:, i] for i, k in enumerate(("t", "x", "y", "z", "theta"))})
    assert [_bits(c) for c in streamed.uploads()] == [_bits(c) for c in whole.uploads()]
    assert np.signbit(got["x"]).sum() == np.signbit(read[:, 1]).sum() > 0      # -0 kept
    as_lists = parse.params_to_columns(parse.columns_to_params(got))
    assert _bits(as_lists) == _bits(got)


@pytest.mark.parametrize("column, message", [
    ("not base64!", "samples.x: not base64 text"),
    ("AAAA", "samples.x: 3 bytes of base64 data, not a whole number of float64 values"),
    (parse.columns_to_params({"x": np.zeros(3)}, binary=True)["x"], "samples.x: 3 values, but t has 2"),
    (7, "samples.x: expected a list of numbers, or the base64 text of little-endian float64"),
])
def test_a_bad_binary_column_is_refused_naming_it(column, message):
    params = parse.columns_to_params({k: np.zeros(2) for k in ("t", "x", "y", "z", "theta")},
                                     binary=True)
    params["x"] = column
    with pytest.raises(parse.TrajectoryFileError) as ei:
        parse.params_to_columns(params)
    assert str(ei.value).startswith(message), str(ei.value)


def test_the_next_block_is_read_while_the_daemon_takes_one_and_the_chunks_stay_in_order(
        tmp_path, monkeypatch):
    """Each upload after the first is sent, then the next block read, then its reply awaited
    before the next upload goes (one request at a time: the daemon may serve a connection's
    requests in any order)."""
    events: list[str] = []
    block = files.CsvStream._block
    monkeypatch.setattr(files.CsvStream, "_block",
                        lambda self: events.append("read") or block(self))

    class Ordered(FakeDaemon):
        outstanding = 0

        def send(self, method, params):
            assert self.outstanding == 0, events           # one request at a time
            self.outstanding += 1
            events.append("sent")
            return super().send(method, params)

        def reply(self, rid, method="request", timeout=None):
            self.outstanding -= 1
            events.append("replied")
            return super().reply(rid, method, timeout)

        def call(self, method, params, timeout=None):
            if events[-1] != "sent":
                assert self.outstanding == 0, events
                events.append(f"called {method}")
            return super().call(method, params, timeout)

    path = _write(tmp_path, ["t,x,y,z,theta"] + _rows(4 * CHUNK + 5))
    client = Ordered()
    traj, params = run.send_csv(client, path)
    assert [len(c["t"]) for c in client.uploads()] == [CHUNK] * 4 + [5]
    assert events == ["read", "called upload", "read", "sent", "read", "replied", "sent", "read",
                      "replied", "sent", "read", "replied", "called upload"], events
