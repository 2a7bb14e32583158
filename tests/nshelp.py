"""Tests that need multicast on loopback run inside a private network namespace that the suite
makes itself (``unshare -n``, lo up, 224.0.0.0/4 routed to lo: ``sim_plant.netns``), never in the
host's.  A launcher test re-runs a whole test file there; that file's tests skip elsewhere."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from sim_plant import netns

from conftest import ROOT

ENV_FLAG = "ARROW_UDPCAN_NS"
#: generous upper bound for a frame that is sent (both cores may be busy)
WAIT_S = 10.0


def only_in_namespace(launcher: str):
    """The ``pytestmark`` of a file run by ``launcher`` (named in the skip reason)."""
    return pytest.mark.skipif(os.environ.get(ENV_FLAG) != "1" or not netns.inside_private_namespace(),
                              reason=f"multicast only inside a private network namespace: run by {launcher}")


def run_in_namespace(test_file: str) -> None:
    """Run ``tests/<test_file>`` inside a new private namespace; every test there must pass."""
    reason = netns.problem()
    if reason:
        pytest.skip(reason)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT), **{ENV_FLAG: "1"})
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", str(ROOT / "tests" / test_file)]
    r = subprocess.run(netns.command(cmd), capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    tail = (r.stdout + r.stderr)[-6000:]
    assert r.returncode == 0, f"namespaced tests of {test_file} failed (rc {r.returncode}):\n{tail}"
    assert " passed" in r.stdout and "skipped" not in r.stdout.splitlines()[-1], tail
