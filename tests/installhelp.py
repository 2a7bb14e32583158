"""The installed wheel of tests/test_install.py, built and its demo run in the background.

The demo from a fresh install compiles every numba kernel for the install's own paths (numba's
cache is keyed by the source files' paths): some 40 s of one core, most of that test's minute.  So
the whole pipeline (the wheel from a fresh copy of the tree, a venv, the install, then the
README's steps and the demo) starts in a thread when collection ends (``tests/conftest.py``) and
runs beside the other tests; the tests of test_install.py wait for its outcome and assert on it.
Every step's process and output are kept (``steps``), so a failure is reported by the test that
needs the step, with its output.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

SHORT_MOVES = """moves:
  - {to: [0.03, 0.01, -0.29, 4], duration: 0.25}
  - {to: [0.00, 0.00, -0.30, 0], duration: 0.25, rest: 0.1}
"""
#: the pipeline's bound (its steps have their own timeouts)
TIMEOUT_S = 1800.0


def env() -> dict:
    out = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "JOURNAL_STREAM")}
    out.update(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return out


def _dependency_dirs() -> list[str]:
    """Where this environment's dependencies are (found, not imported: the thread runs beside tests
    that check what a process imports)."""
    dirs = []
    for mod in ("numpy", "scipy", "numba", "llvmlite", "yaml", "can", "canopen", "msgpack", "matplotlib"):
        spec = importlib.util.find_spec(mod)
        if spec is None or spec.origin is None:
            continue
        d = str(Path(spec.origin).resolve().parents[1])
        if d not in dirs:
            dirs.append(d)
    return dirs


def _fresh_copy(dest: Path) -> Path:
    """The repository's files as a fresh clone has them (tracked and new ones, links kept as links),
    so the wheel is built from nothing but them (no build/ left over in the tree)."""
    names = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split("\n")
    for name in filter(None, names):
        src, dst = ROOT / name, dest / name
        if not (src.is_symlink() or src.is_file()):
            continue                                   # deleted in the work tree
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            os.symlink(os.readlink(src), dst)
        else:
            shutil.copy2(src, dst)
    return dest


class StepFailed(AssertionError):
    pass


class InstalledRun:
    """The pipeline in a thread: :meth:`installed` and :meth:`step` wait for what they need."""

    def __init__(self):
        self.base = Path(tempfile.mkdtemp(prefix="arrowd-install-"))
        self.steps: dict[str, subprocess.CompletedProcess] = {}
        self.paths: tuple | None = None
        self.error: str | None = None
        self._installed = threading.Event()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="installed-wheel", daemon=True)
        self._thread.start()

    def _run_step(self, name: str, argv: list, timeout: float, **kw) -> subprocess.CompletedProcess:
        p = subprocess.run([str(a) for a in argv], capture_output=True, text=True, timeout=timeout,
                           env=env(), **kw)
        self.steps[name] = p
        return p

    def _run(self) -> None:
        try:
            self._install()
            self._installed.set()
            self._readme_steps()
        except BaseException as exc:  # noqa: BLE001 - reported by the test that waits for it
            import traceback

            self.error = f"{exc!r}\n{traceback.format_exc()[-3000:]}"
        finally:
            self._installed.set()
            self._done.set()

    def _install(self) -> None:
        base = self.base
        wheels = base / "wheels"
        src = _fresh_copy(base / "src")
        p = self._run_step("wheel", [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", wheels, src], 600)
        if p.returncode:
            raise StepFailed(p.stdout + p.stderr)
        (wheel,) = wheels.glob("arrowd-*.whl")
        venv = base / "venv"
        self._run_step("venv", [sys.executable, "-m", "venv", "--without-pip", venv], 120).check_returncode()
        py = venv / "bin" / "python"
        p = self._run_step("install", [sys.executable, "-m", "pip", "--python", py, "install", "-q", "--no-deps",
                                       "--no-index", wheel], 600)
        if p.returncode:
            raise StepFailed(p.stdout + p.stderr)
        purelib = self._run_step("purelib", [py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                 120).stdout.strip()
        if not purelib or purelib == sysconfig.get_paths()["purelib"]:
            raise StepFailed(f"the venv's purelib is {purelib!r}")
        Path(purelib, "arrowd-test-dependencies.pth").write_text("\n".join(_dependency_dirs()) + "\n")
        work = base / "cell"
        work.mkdir()
        self.paths = (py, venv / "bin", work)

    def _readme_steps(self) -> None:
        """The README's steps in the cell's directory, then the demo from the wheel on a short file
        of moves, then arrowctl's report of its recording."""
        py, bin_, work = self.paths
        p = self._run_step("print-config", [bin_ / "arrowd", "--print-config", "arrow.yaml"], 120, cwd=work)
        if p.returncode:
            return
        (work / "arrow.yaml").write_text(p.stdout)
        self._run_step("check", [bin_ / "arrowd", "--config", "arrow.yaml", "--check"], 300, cwd=work)
        self._run_step("version", [py, "-m", "arrowd", "--version"], 120, cwd=work)
        (work / "moves.yaml").write_text(SHORT_MOVES)
        p = self._run_step("demo", [py, "-m", "arrowd.demo", "--out", "out", "--moves", "moves.yaml"], 900, cwd=work)
        if p.returncode == 0:
            self._run_step("report", [bin_ / "arrowctl", "report", "out/l1.npz"], 300, cwd=work)

    def installed(self) -> tuple:
        """(venv python, venv bin, the cell's directory outside the tree), once installed."""
        if not self._installed.wait(TIMEOUT_S) or self.paths is None:
            raise StepFailed(f"the wheel was not installed: {self.error or 'timed out'}")
        return self.paths

    def step(self, name: str) -> subprocess.CompletedProcess:
        """A step's process once the pipeline is over (its outcome, or why it never ran)."""
        if not self._done.wait(TIMEOUT_S):
            raise StepFailed(f"the installed wheel's steps did not end within {TIMEOUT_S:.0f} s")
        if name not in self.steps:
            raise StepFailed(f"step {name!r} never ran: {self.error or 'an earlier step failed'} "
                             f"(steps: {', '.join(self.steps)})")
        return self.steps[name]

    def close(self) -> None:
        if self._done.wait(60.0):
            shutil.rmtree(self.base, ignore_errors=True)


_RUN: list[InstalledRun] = []


def start() -> InstalledRun:
    """The one pipeline of this session (started at its first call)."""
    if not _RUN:
        _RUN.append(InstalledRun())
    return _RUN[0]


def close() -> None:
    if _RUN:
        _RUN.pop().close()
