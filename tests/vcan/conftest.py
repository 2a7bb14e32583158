"""The vcan tier: tests over SocketCAN for real (marker ``vcan``).

Where they run, decided once per session (:func:`vcanhelp.mode`):

- **native**: this kernel has SocketCAN and the suite may create vcan interfaces (root, or inside the
  guest): the tests run here;
- **guest**: otherwise, when QEMU, a Debian kernel and busybox-static are installed
  (``tools/vcan_guest.py``): one guest for the whole tier boots as soon as the session's tests are
  collected and runs the selected vcan tests natively while the other tests run here (a thread
  waits for it); each vcan test here, run last, waits for the guest and reports its outcome (a
  failure carries the guest's report);
- **skip**: neither; every vcan test skips, saying why.

``ARROW_VCAN=native|guest|skip`` forces a mode.  The terminal summary gives the count of vcan tests
passed and the guest's times.

On several pytest workers (pytest-xdist) the first worker (``gw0``) boots the guest and writes its
outcome to ``tier.json`` in the run's shared directory (``tests/conftest.py``); a vcan test on
another worker waits for that file, and the controller's summary reads it.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import vcanhelp  # noqa: E402

#: as tests/conftest.py's (a helper's ``from conftest import ROOT`` may find this module first)
ROOT = vcanhelp.ROOT
CONFIG = ROOT / "config" / "arrow.yaml"
_RESULTS_ENV = "ARROW_VCAN_RESULTS"
_TIER: dict = {}


def _runs_the_guest() -> bool:
    """This process boots the guest: the only one, or the first of several workers."""
    return os.environ.get("PYTEST_XDIST_WORKER", "gw0") == "gw0"


def _tier_file() -> Path | None:
    shared = os.environ.get("ARROW_TEST_SHARED")
    return Path(shared) / "tier.json" if shared else None


def _write_tier() -> None:
    """The tier's outcome for the other workers and the controller (under xdist)."""
    path = _tier_file()
    if path is not None and _runs_the_guest():
        keep = {k: v for k, v in _TIER.items() if k not in ("thread", "cancel")}
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(keep))
        tmp.replace(path)


def pytest_configure(config):
    config.addinivalue_line("markers", "vcan: runs over SocketCAN (vcan), natively or in the Linux guest")


def _is_vcan(item) -> bool:
    return item.get_closest_marker("vcan") is not None


class GuestItem(pytest.Item):
    """A vcan test whose body ran in the guest: reports the guest's outcome."""

    def __init__(self, *, original, **kw):
        super().__init__(**kw)
        self._location = original.location
        self.own_markers = list(original.own_markers)
        self.keywords.update(original.keywords)

    def runtest(self):
        tier = _guest_tier()
        if tier.get("error"):
            raise GuestError(tier["error"])
        res = tier["results"].get(self.nodeid)
        if res is None:
            raise GuestError(f"the guest reported nothing for {self.nodeid} (guest exit code "
                             f"{tier['exit_code']}); its output:\n{tier['tail']}")
        if res["outcome"] == "skipped":
            pytest.skip(f"in the guest: {res['longrepr']}")
        if res["outcome"] != "passed":
            raise GuestError(f"failed in the guest ({res['when']}):\n{res['longrepr']}")

    def repr_failure(self, excinfo):
        if isinstance(excinfo.value, GuestError):
            return str(excinfo.value)
        return super().repr_failure(excinfo)

    def reportinfo(self):
        return self._location


class GuestError(Exception):
    pass


def pytest_collection_modifyitems(session, config, items):
    vcan_items = [it for it in items if _is_vcan(it)]
    if not vcan_items:
        return
    m, reason = vcanhelp.mode()
    _TIER.update(mode=m, reason=reason, nodeids=[it.nodeid for it in vcan_items])
    if m == "skip":
        mark = pytest.mark.skip(reason=f"vcan tier: {reason}")
        for it in vcan_items:
            it.add_marker(mark)
    elif m == "guest":
        for k, it in enumerate(items):
            if _is_vcan(it):
                items[k] = GuestItem.from_parent(it.parent, name=it.name, original=it)
        # last, so that the other tests run while the guest boots and runs these
        items[:] = [it for it in items if not isinstance(it, GuestItem)] + [
            it for it in items if isinstance(it, GuestItem)]
    else:
        # native: the two-process cell's tests first; its fixture stops it after them, so that its
        # two lockstep processes do not spin (a core of the guest) through the tier's other tests
        cell = [it for it in items if "vcan_cell" in getattr(it, "fixturenames", ())]
        items[:] = cell + [it for it in items if it not in cell]


@pytest.fixture(scope="module")
def vcan_cell(tmp_path_factory):
    """arrowd and arrow-sim on vcan0 (:class:`vcanhelp.Cell`), stopped after the module's tests."""
    cell = vcanhelp.Cell(tmp_path_factory.mktemp("cell"))
    try:
        yield cell
    finally:
        cell.stop()


def pytest_sessionfinish(session, exitstatus):
    """A guest whose tests will not be reported is stopped (QEMU killed).  Under xdist another
    worker may still wait for the guest: then it runs to its end unless the run was stopped."""
    t = _TIER.get("thread")
    if t is not None and t.is_alive():
        stopped = session.shouldstop or session.shouldfail or exitstatus == pytest.ExitCode.INTERRUPTED
        if _tier_file() is not None and not stopped:
            t.join(vcanhelp.GUEST_TIMEOUT_S + 300.0)
        _TIER["cancel"].set()
        t.join(60)


def pytest_collection_finish(session):
    """In guest mode the guest starts now, in a thread, with the vcan tests left after selection
    (``-k``, ``-m``, deselection); not for ``--collect-only``."""
    if not _TIER or session.config.option.collectonly or not _runs_the_guest():
        return
    if _TIER["mode"] != "guest":
        _write_tier()
        return
    ids = [it.nodeid for it in session.items if isinstance(it, GuestItem)]
    if not ids:
        return
    _TIER["nodeids"] = ids
    _TIER["started"] = True
    _write_tier()
    _TIER["cancel"] = threading.Event()
    _TIER["thread"] = threading.Thread(target=_run_guest_tier, name="vcan-guest", daemon=True)
    _TIER["thread"].start()


def _guest_tier() -> dict:
    """The guest's outcome, once its thread (started after collection) has ended; bounded by the
    guest's own timeout (it kills QEMU) and a margin for building its initramfs.  On a worker that
    does not boot the guest, read from the first worker's ``tier.json``."""
    bound = vcanhelp.GUEST_TIMEOUT_S + 300.0
    if not _runs_the_guest():
        if "results" not in _TIER and "error" not in _TIER:
            _TIER.update(_read_tier(bound))
        return _TIER
    t = _TIER.get("thread")
    if t is None:
        _TIER.setdefault("error", "the guest was never started")
        return _TIER
    t.join(bound)
    if t.is_alive():
        _TIER.setdefault("error", f"the guest's thread did not end within {bound:.0f} s")
    return _TIER


def _read_tier(bound: float) -> dict:
    """The first worker's ``tier.json`` once it holds the guest's outcome (under xdist)."""
    path = _tier_file()
    deadline = time.monotonic() + bound
    while True:
        tier = json.loads(path.read_text()) if path is not None and path.exists() else {}
        if "results" in tier or "error" in tier:
            return tier
        if time.monotonic() > deadline:
            return dict(tier, error=f"the first worker reported no guest tier within {bound:.0f} s")
        time.sleep(0.5)


def _run_guest_tier() -> None:
    try:
        _boot_and_run_the_guest()
    except BaseException as exc:  # noqa: BLE001 - reported by every vcan test
        import traceback

        _TIER["error"] = f"the guest tier failed: {exc!r}\n{traceback.format_exc()[-3000:]}"
    finally:
        _write_tier()


def _boot_and_run_the_guest() -> None:
    """Boot the guest once and run every selected vcan test there."""
    import tempfile

    sys.path.insert(0, str(vcanhelp.ROOT / "tools"))
    import vcan_guest

    results = Path(tempfile.mkdtemp(prefix="arrow-vcan-"))
    env = vcanhelp.kernels_for_guest(results / "kernels-ready")
    log = results / "results.jsonl"
    env[_RESULTS_ENV] = str(log)
    env["ARROW_VCAN"] = "native"
    cmd = (f"{vcanhelp.shell_quote(sys.executable)} -m pytest -q -p no:cacheprovider -o addopts= "
           + " ".join(vcanhelp.shell_quote(n) for n in _TIER["nodeids"])
           + f" > {vcanhelp.shell_quote(str(results / 'pytest.out'))} 2>&1")
    run = vcan_guest.run(cmd, results, cwd=str(vcanhelp.ROOT), env=env, timeout_s=vcanhelp.GUEST_TIMEOUT_S,
                         preload=vcanhelp.guest_preload(), cancel=_TIER["cancel"])
    ready = results / "kernels-ready"
    _TIER["kernels"] = ready.read_text() if ready.exists() else "never finished"
    out = (results / "pytest.out").read_text(errors="replace") if (results / "pytest.out").exists() else ""
    res: dict = {}
    if log.exists():
        for line in log.read_text().splitlines():
            r = json.loads(line)
            prev = res.get(r["nodeid"])
            # the worst phase wins (a teardown error after a pass is a failure)
            if prev is None or (prev["outcome"] == "passed" and r["outcome"] != "passed"):
                res[r["nodeid"]] = r
    _TIER.update(results=res, exit_code=run.exit_code, wall_s=run.wall_s, booted_s=run.booted_s,
                 ran_s=run.ran_s, tail=(out or run.console)[-4000:], dir=str(results))


# ---------------------------------------------------------------------- in the guest (or native)
_KERNELS: list = []


def pytest_runtest_setup(item):
    """In the guest, the first vcan test waits for the kernels the host compiles meanwhile."""
    if _is_vcan(item) and not _KERNELS:
        _KERNELS.append(vcanhelp.wait_for_kernels())
    if _KERNELS and _KERNELS[0]:
        pytest.fail(f"the numba kernels for the guest: {_KERNELS[0]}")


def pytest_runtest_logreport(report):
    path = os.environ.get(_RESULTS_ENV)
    if not path:
        return
    longrepr = ""
    if report.outcome == "skipped" and isinstance(report.longrepr, tuple):
        longrepr = report.longrepr[2]
    elif report.longrepr is not None:
        longrepr = str(report.longrepr)
    with open(path, "a") as f:
        f.write(json.dumps({"nodeid": report.nodeid, "when": report.when, "outcome": report.outcome,
                            "longrepr": longrepr, "duration": report.duration}) + "\n")


def pytest_terminal_summary(terminalreporter):
    if not _TIER:
        return
    vcanhelp.write_summary(terminalreporter, _TIER)
