"""arrowctl as a subprocess against an in-process fake daemon on a real Unix socket."""

from __future__ import annotations

import json
import math
import os
import pty
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from arrowd.config import load_model
from arrowd.server import Server, StateRefused, TrajectoryRefused
from arrowd.telemetry import DEFAULT_LAYOUT, save_run
from arrowd.trajectory import parse

ROOT = Path(__file__).resolve().parents[1]


class FakeDaemon:
    """Just enough of the daemon's state machine to drive the CLI."""

    def __init__(self):
        self.state = "disabled"
        self.homed = False
        self.controller = "extended_l1"
        self.pose = [0.0, 0.0, -0.3, 0.0]
        self.fault = None
        self.progress = None
        self.calls = []
        self.fail_next_run = False
        self.last_record = None
        self.runs_dir = Path(tempfile.mkdtemp(prefix="arc-runs", dir="/tmp"))

    def register(self, srv: Server) -> None:
        r = srv.register
        r("status", self.status, params=(), inline=True)
        r("enable", self.enable, params=())
        r("disable", self.simple("disabled"), params=())
        r("stop", self.simple("ready"), params=())
        r("estop", self.simple("estop"), params=())
        r("reset", self.reset, params=())
        r("home", self.home, params=())
        r("move_to", self.move_to, params=("pose", "duration"))
        r("run", self.run, params=("samples", "moves", "record", "approach"))
        r("set_controller", self.set_controller, params=("name",))
        r("get_estimates", lambda req: {"Theta_hat": [10.4, 10.8, 14.1, 0.3]}, params=())
        r("record", self.record, params=("action", "path"))

    def status(self, req):
        self._advance()
        return {"state": self.state, "homed": self.homed, "controller": self.controller,
                "pose": self.pose, "fault": self.fault, "progress": self.progress,
                "last_record": self.last_record,
                "cycle": {"rate_hz": 5000.0, "cycles": 1234, "overruns": 0, "missed_feedback": 0,
                          "compute_us": {"p50": 39.0, "p99": 69.0, "max": 90.0},
                          "latency_us": {"p50": 20.0, "p99": 30.0, "max": 41.0}}}

    def simple(self, state):
        def h(req):
            self.state = state
            return {"state": state}
        return h

    def enable(self, req):
        if self.fault:
            raise StateRefused("a fault is latched; reset first")
        self.state = "ready" if self.homed else "disabled_enabled"
        return {"state": self.state}

    def reset(self, req):
        self.fault = None
        self.state = "disabled"
        return {"state": "disabled"}

    def _motion(self, state, steps, then, fault=None):
        """A motion of ``steps`` steps that advances one step per ``status`` call (what a waiting
        arrowctl polls), never by the clock: it lasts as long as its client watches it."""
        self.state = state
        self.progress = {"done": 0, "total": steps}
        self._moving = [0, steps, then, fault]

    def _advance(self):
        m = getattr(self, "_moving", None)
        if m is None:
            return
        m[0] += 1
        done, steps, then, fault = m
        self.progress = {"done": done, "total": steps}
        if fault and done == steps // 2:
            self.fault, self.state, self._moving = fault, "fault", None
        elif done >= steps:
            then()
            self.state, self._moving = "ready", None

    def home(self, req):
        self.calls.append(("home", {}))
        self._motion("homing", 5, lambda: setattr(self, "homed", True))
        return {"started": True}

    def move_to(self, req):
        pose = req.pose("pose")
        duration = req.float("duration", 1.0, above=0)
        self.calls.append(("move_to", {"pose": pose, "duration": duration}))
        if not self.homed:
            raise StateRefused("not homed")
        self._motion("running", 3, lambda: setattr(self, "pose", pose))
        return {"started": True}

    def run(self, req):
        params = dict(req.params)
        self.calls.append(("run", params))
        if not self.homed:
            raise StateRefused("not homed")
        samples = params.get("samples")
        if samples:                               # read as the daemon reads them (binary or lists)
            samples = parse.params_to_columns(samples)
        if samples and max(samples["z"]) > -0.2:
            k = int(np.argmax(samples["z"] > -0.2))
            raise TrajectoryRefused(f"sample {k}: pose z outside the workspace", data={"index": k, "limit": "box.z"})
        fault = None
        if self.fail_next_run:
            fault = {"kind": "following_error", "drive": 3, "message": "following error 4.1 mm > 2 mm"}
        result = {"started": True, "samples": len(samples["t"]) if samples else None}
        if params.get("record"):                  # the daemon writes under its runs_dir only
            theirs = self.runs_dir / params["record"]
            result["record"] = str(theirs)

            def recorded():
                theirs.parent.mkdir(parents=True, exist_ok=True)
                theirs.write_text("t,q1\n0,0\n")
                self.last_record = {"path": str(theirs), "rows": 1, "dropped_rows": 0, "error": None}
        else:
            recorded = lambda: None  # noqa: E731
        self._motion("running", 6, recorded, fault)
        return result

    def set_controller(self, req):
        self.controller = req.str("name", choices=("pd", "l1", "extended_l1"))
        return {"controller": self.controller}

    def record(self, req):
        return {"action": req.str("action", choices=("start", "stop")), "path": req.str("path", None)}


@pytest.fixture
def daemon(short_tmp):
    path = short_tmp / "arrowd.sock"
    fake = FakeDaemon()
    srv = Server(path, workers=2)
    fake.register(srv)
    srv.start()
    fake.path = path
    yield fake
    srv.stop()
    shutil.rmtree(fake.runs_dir, ignore_errors=True)


def arrowctl(*args, sock=None, env=None, timeout=120):
    cmd = [sys.executable, "-m", "arrowd.cli"]
    if sock is not None:
        cmd += ["--socket", str(sock)]
    e = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    e.update(env or {})
    return subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT, env=e)


def test_status_human_and_json(daemon):
    r = arrowctl("status", sock=daemon.path)
    assert r.returncode == 0, r.stderr
    assert "state       disabled (not homed)" in r.stdout
    assert "pose        x +0.0000 m  y +0.0000 m  z -0.3000 m  theta +0.000 deg" in r.stdout
    assert "compute_us  p50 39.0  p99 69.0  max 90.0" in r.stdout
    r = arrowctl("--json", "status", sock=daemon.path)
    assert r.returncode == 0
    st = json.loads(r.stdout)
    assert st["cycle"]["latency_us"]["max"] == 41.0 and st["fault"] is None


def test_unreachable_daemon_exits_3(tmp_path):
    r = arrowctl("status", sock=tmp_path / "nobody.sock")
    assert r.returncode == 3
    assert "cannot reach arrowd at" in r.stderr and r.stdout == ""


@pytest.mark.parametrize("args", [[], ["fly"], ["move", "0.1", "0"], ["controller", "pid"],
                                  ["move", "a", "0", "0", "0"], ["status", "--bogus"]])
def test_usage_errors_exit_2(daemon, args):
    r = arrowctl(*args, sock=daemon.path)
    assert r.returncode == 2
    assert "usage: arrowctl" in r.stderr


def test_refused_command_exits_1_with_daemon_reason(daemon):
    r = arrowctl("move", 0.1, 0, -0.3, 5, sock=daemon.path)
    assert r.returncode == 1
    assert r.stderr.strip() == "arrowctl: move: not homed"
    r = arrowctl("--json", "move", 0.1, 0, -0.3, 5, sock=daemon.path)
    assert r.returncode == 1
    assert json.loads(r.stdout)["error"]["code"] == -32000


def test_home_then_move_waits_and_sends_radians(daemon):
    r = arrowctl("home", sock=daemon.path)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "home: done (ready)\n"     # not a TTY: no progress bar
    assert daemon.homed and daemon.state == "ready"
    r = arrowctl("move", 0.1, 0.02, -0.28, 15, "--duration", 0.8, sock=daemon.path)
    assert r.returncode == 0, r.stderr
    name, params = daemon.calls[-1]
    assert name == "move_to" and params["duration"] == 0.8
    assert params["pose"] == pytest.approx([0.1, 0.02, -0.28, math.radians(15)])
    assert daemon.pose == params["pose"]


def test_simple_commands_and_controller(daemon):
    for cmd, text in (("enable", "enable: state disabled_enabled"), ("disable", "disable: state disabled"),
                      ("stop", "stop: state ready"), ("estop", "estop: state estop"),
                      ("reset", "reset: state disabled")):
        r = arrowctl(cmd, sock=daemon.path)
        assert (r.returncode, r.stdout.strip()) == (0, text)
    r = arrowctl("controller", "l1", sock=daemon.path)
    assert (r.returncode, r.stdout.strip(), daemon.controller) == (0, "controller: l1", "l1")
    r = arrowctl("estimates", sock=daemon.path)
    assert r.returncode == 0 and r.stdout.split() == ["Theta_hat", "10.4", "10.8", "14.1", "0.3"]
    r = arrowctl("--json", "estimates", sock=daemon.path)
    assert json.loads(r.stdout) == {"Theta_hat": [10.4, 10.8, 14.1, 0.3]}


def _csv(tmp_path, zs):
    lines = ["t,x,y,z,theta"] + [f"{0.1 * i},0,0,{z},0" for i, z in enumerate(zs)]
    p = tmp_path / "traj.csv"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_run_csv_sends_samples_records_and_waits(daemon, tmp_path):
    daemon.homed, daemon.state = True, "ready"
    path = _csv(tmp_path, [-0.3, -0.31, -0.32, -0.3])
    out = tmp_path / "out" / "run.csv"
    r = arrowctl("run", path, "--approach", "--record", out, sock=daemon.path)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "run: done (ready)\n" and "\r" not in r.stdout
    name, params = daemon.calls[-1]
    assert name == "run" and params["approach"] is True
    # the daemon was asked for a new name under its runs_dir; arrowctl copied its file to OUT
    assert params["record"].startswith("arrowctl/run-") and params["record"].endswith(".csv")
    assert out.read_text() == "t,q1\n0,0\n"
    assert (daemon.runs_dir / params["record"]).exists()
    samples = parse.params_to_columns(params["samples"])          # binary columns on the wire
    assert isinstance(params["samples"]["z"], str)
    assert samples["z"].tolist() == [-0.3, -0.31, -0.32, -0.3]
    assert samples["t"].tolist() == [0.1 * i for i in range(4)]     # the file's floats, exactly


def test_run_yaml_converts_degrees(daemon, tmp_path):
    daemon.homed, daemon.state = True, "ready"
    p = tmp_path / "m.yaml"
    p.write_text("moves:\n  - {to: [0.1, 0, -0.3, 10], duration: 0.5, rest: 0.2}\n")
    r = arrowctl("--json", "run", p, sock=daemon.path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["status"]["state"] == "ready" and out["result"]["started"] is True
    name, params = daemon.calls[-1]
    assert params["moves"] == [{"to": [0.1, 0.0, -0.3, pytest.approx(math.radians(10))],
                                "duration": 0.5, "rest": 0.2}]
    assert params["approach"] is False and "record" not in params


def test_run_bad_file_refused_locally_naming_the_line(daemon, tmp_path):
    daemon.homed, daemon.state = True, "ready"
    p = tmp_path / "bad.csv"
    p.write_text("t,x,y,z,theta\n0,0,0,-0.3,0\n0.1,0,0,oops,0\n")
    r = arrowctl("run", p, sock=daemon.path)
    assert r.returncode == 1
    assert f"{p}:3: column z: not a number: 'oops'" in r.stderr
    assert not any(c[0] == "run" for c in daemon.calls)     # nothing sent
    r = arrowctl("run", _csv(tmp_path, [-0.3, -0.45, -0.3]), "--config", "config/arrow.yaml",
                 sock=daemon.path)
    assert r.returncode == 1 and "traj.csv:3: sample 1 (t = 0.1 s): pose z = -0.45 m" in r.stderr


def test_run_refused_by_daemon_names_the_file_line(daemon, tmp_path):
    daemon.homed, daemon.state = True, "ready"
    r = arrowctl("run", _csv(tmp_path, [-0.3, -0.25, -0.1, -0.3]), sock=daemon.path)
    assert r.returncode == 1
    assert r.stderr.strip().endswith(f"sample 2: pose z outside the workspace ({tmp_path / 'traj.csv'}:4)")


def test_run_that_faults_exits_1_with_the_fault(daemon, tmp_path):
    daemon.homed, daemon.state = True, "ready"
    daemon.fail_next_run = True
    r = arrowctl("run", _csv(tmp_path, [-0.3, -0.31, -0.3]), sock=daemon.path)
    assert r.returncode == 1
    assert "run failed: following_error: following error 4.1 mm > 2 mm" in r.stderr


def test_run_no_wait_returns_at_once(daemon, tmp_path):
    daemon.homed, daemon.state = True, "ready"
    r = arrowctl("run", _csv(tmp_path, [-0.3, -0.31, -0.3]), "--no-wait", sock=daemon.path)
    assert (r.returncode, r.stdout.strip()) == (0, "run: accepted")
    assert daemon.state == "running"


def test_watch_non_tty_prints_one_line_per_refresh(daemon):
    r = arrowctl("watch", "--count", 3, "--interval", 0.01, sock=daemon.path)
    assert r.returncode == 0
    lines = r.stdout.splitlines()
    assert len(lines) == 3 and all("disabled pose +0.0000 +0.0000 -0.3000 +0.00deg" in ln for ln in lines)
    assert "\x1b" not in r.stdout


def test_record_start_needs_a_path(daemon, tmp_path):
    r = arrowctl("record", "start", sock=daemon.path)
    assert r.returncode == 2 and "record start needs a file" in r.stderr
    r = arrowctl("--json", "record", "start", "x.csv", sock=daemon.path)     # a name under runs_dir
    assert r.returncode == 0 and json.loads(r.stdout) == {"action": "start", "path": "x.csv"}


def test_status_imports_no_numpy(daemon):
    code = ("import sys; from arrowd.cli import main; rc = main(['--socket', sys.argv[1], 'status']); "
            "print([m for m in ('numpy', 'scipy', 'can', 'yaml') if m in sys.modules], rc)")
    r = subprocess.run([sys.executable, "-c", code, str(daemon.path)], capture_output=True, text=True,
                       timeout=30, cwd=ROOT)
    assert r.stdout.strip().splitlines()[-1] == "[] 0"


def _recorded_run(tmp_path, ext=".npz", friction=False):
    """A fake recording: the robot lags a quintic move by a known joint error."""
    model = load_model(ROOT / "config/arrow.yaml")
    L = DEFAULT_LAYOUT
    t = np.arange(0, 1.0, 2e-3)
    X = np.zeros((t.size, 4))
    X[:, 2] = -0.3
    X[:, 0] = 0.1 * np.sin(2 * np.pi * t)
    qd = model.inverse_kinematics(X)
    data = np.zeros((t.size, L.width))
    data[:, L["t"]] = t[:, None]
    data[:, L["xd"]] = X
    data[:, L["qd"]] = qd
    data[:, L["q"]] = qd - 1e-5          # every joint 0.01 mm behind
    data[:, L["f"]] = 10.0
    est = data[:, L["est"]]
    est[:, :4] = model.theta_true
    if friction:
        est[:, 4:] = (19.5, 4.8)
    return save_run(tmp_path / f"run{ext}", data, L, {"controller": "extended_l1_friction" if friction
                                                      else "extended_l1",
                                                      "config": str(ROOT / "config/arrow.yaml")}), model


def test_report_prints_rms_from_a_run_file(tmp_path):
    path, model = _recorded_run(tmp_path)
    r = arrowctl("report", path)
    assert r.returncode == 0, r.stderr
    assert "RMS_J (26)  0.0245 mm" in r.stdout           # sqrt(6) * 0.01 mm
    r = arrowctl("--json", "report", path)
    out = json.loads(r.stdout)
    assert out["rms_j_mm"] == pytest.approx(math.sqrt(6) * 0.01, rel=1e-6)
    # e_q equal on every joint is a pure x translation here (every row of J_m has x component 1)
    assert out["rms_t_mm"] == pytest.approx(0.01, rel=1e-3)
    assert out["rms_r_deg"] == pytest.approx(0.0, abs=1e-9)
    assert out["rows"] == 500 and out["controller"] == "extended_l1"
    assert out["estimates_final"] == pytest.approx(dict(zip(("m_as", "m_ap", "m_p", "I_p"),
                                                             model.theta_true)))


def test_report_shows_the_friction_estimates_in_si(tmp_path):
    path, model = _recorded_run(tmp_path, friction=True)
    r = arrowctl("report", path)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("estimates"))
    assert f"m_p {model.theta_true[2]:.4g} kg (model {model.theta_true[2]:.4g})" in line
    assert "viscous 19.5 N s/m" in line and "coulomb 4.8 N" in line
    out = json.loads(arrowctl("--json", "report", path).stdout)
    assert out["estimates_final"]["viscous_n_s_per_m"] == pytest.approx(19.5)
    assert out["estimates_final"]["coulomb_n"] == pytest.approx(4.8)
    assert out["controller"] == "extended_l1_friction"


def test_report_plots_and_bad_file(tmp_path):
    pytest.importorskip("matplotlib")
    path, _ = _recorded_run(tmp_path, ".csv")
    r = arrowctl("report", path, "--plot", tmp_path / "plots")
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert names == ["cartesian_errors.png", "estimates.png", "forces.png", "joint_errors.png"]
    assert all((tmp_path / "plots" / n).read_bytes()[:4] == b"\x89PNG" for n in names)
    r = arrowctl("report", tmp_path / "missing.npz")
    assert r.returncode == 1 and "cannot read the run" in r.stderr


def test_progress_bar_only_on_a_terminal(daemon, tmp_path):
    daemon.homed, daemon.state = True, "ready"
    master, slave = pty.openpty()
    cmd = [sys.executable, "-m", "arrowd.cli", "--socket", str(daemon.path), "run",
           str(_csv(tmp_path, [-0.3, -0.31, -0.3]))]
    p = subprocess.Popen(cmd, stdout=slave, stderr=subprocess.PIPE, cwd=ROOT,
                         env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
    os.close(slave)
    out = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:
            break
        if not chunk:
            break
        out += chunk
    assert p.wait(30) == 0
    os.close(master)
    text = out.decode()
    assert "\rrun [" in text and "100.0 %" in text and text.rstrip().endswith("run: done (ready)")
