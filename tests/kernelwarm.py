"""Compile every numba kernel once, in a process of its own, before the tests that need them.

``make test`` runs the suite on several pytest workers (pytest-xdist): each would otherwise compile
the same kernels at its first test, at the same time, and so would the daemons they start.  The
controller starts :data:`SCRIPT` once (:func:`start`); every worker's first test waits for the file
it writes (:func:`wait`).  The vcan tier's guest loads the same kernels (the suite compiles them
for a generic CPU: ``tests/conftest.py``, ``tests/vcan/vcanhelp.kernels_for_guest``)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: compiles (or loads) the kernels of the daemon, its cycle, the CAN path and the soft plant
SCRIPT = ROOT / "tests" / "warm_kernels.py"
#: the directory the workers of one run share (set by the controller before they start)
SHARED_ENV = "ARROW_TEST_SHARED"
#: the file there that says the kernels are compiled
KERNELS_READY = "kernels-ready"


def start(ready: Path, env: dict | None = None) -> None:
    """Run :data:`SCRIPT` in the background with ``env`` added to this environment; ``ready``
    appears when it has ended: ``ok``, or why it failed."""
    ready.parent.mkdir(parents=True, exist_ok=True)
    ready.unlink(missing_ok=True)
    p = subprocess.Popen([sys.executable, str(SCRIPT)], cwd=ROOT, env=dict(os.environ, **(env or {})),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def finish():
        err = p.stderr.read()
        code = p.wait()
        tmp = ready.with_suffix(".tmp")
        tmp.write_text("ok" if code == 0 else f"failed (exit code {code}): {err[-2000:]}")
        tmp.replace(ready)

    threading.Thread(target=finish, name="kernel-warm-up", daemon=True).start()


def wait(ready: Path, timeout_s: float) -> str | None:
    """Wait until ``ready`` exists (an upper bound, not a margin): None, or why the kernels are
    not compiled."""
    deadline = time.monotonic() + timeout_s
    while not ready.exists():
        if time.monotonic() > deadline:
            return f"the kernels were not compiled within {timeout_s:.0f} s"
        time.sleep(0.2)
    text = ready.read_text()
    return None if text == "ok" else text
