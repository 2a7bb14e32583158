"""The suite's shared fixtures, its tiers (markers by file) and ``--reverse``.

The tiers (markers registered in pyproject.toml; ``make test-fast`` runs what none of them marks):
``e2e`` a file that runs the daemon (or the demo) as a process, ``netns`` a test that needs a
private network namespace, ``slow`` one that takes more than a few seconds on its own, ``vcan``
the SocketCAN tier (tests/vcan marks its own files).  ``TIERS`` below is the one list of which
file or test is in which tier; a name in it that no longer exists is an error, so that a renamed
file cannot fall silently into the fast tier.
"""

import os
import sys
from pathlib import Path

import pytest

from arrowd.model import load_model

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "arrow.yaml"
TESTS = Path(__file__).resolve().parent

#: marker -> test files under tests/ (the whole file) or "file::test" (that test, every
#: parametrization of it)
TIERS = {
    "e2e": [
        "test_e2e_daemon.py",
        "test_e2e_demo.py",
        "test_e2e_faults.py",
        "test_fuzz_daemon.py",
        "test_daemon_access.py",
        "test_daemon_can.py",
        "test_daemon_lifecycle.py",
        "test_daemon_process.py",
    ],
    "netns": [
        "test_batchio.py::test_batched_path_over_udp_can_in_a_private_network_namespace",
        "test_udpcan.py::test_udp_can_in_a_private_network_namespace",
        "test_can_crossprocess.py",
    ],
    "slow": [],
}


def pytest_addoption(parser):
    parser.addoption("--reverse", action="store_true",
                     help="run the collected tests in reverse order (a check that they do not "
                          "depend on the tests before them)")


def _tier_entries():
    for marker, names in TIERS.items():
        for name in names:
            file, _, test = name.partition("::")
            yield marker, file, test


def pytest_configure(config):
    missing = [f for _, f, _ in _tier_entries() if not (TESTS / f).is_file()]
    if missing:
        raise pytest.UsageError(f"tests/conftest.py TIERS names test files that do not exist: {missing}")


@pytest.hookimpl(tryfirst=True)           # before -m deselects by marker
def pytest_collection_modifyitems(config, items):
    by_file: dict[str, list] = {}
    for item in items:
        if item.path.is_relative_to(TESTS):
            by_file.setdefault(item.path.relative_to(TESTS).as_posix(), []).append(item)
    for marker, file, test in _tier_entries():
        collected = by_file.get(file, [])
        if not test:
            for item in collected:
                item.add_marker(marker)
            continue
        chosen = [it for it in collected if it.originalname == test]
        if collected and not chosen:
            raise pytest.UsageError(f"tests/conftest.py TIERS: no test {test} in {file}")
        for item in chosen:
            item.add_marker(marker)
    if config.getoption("--reverse"):
        items.reverse()


@pytest.fixture(scope="session")
def config_path() -> Path:
    return CONFIG


@pytest.fixture(scope="session")
def model():
    return load_model(CONFIG)


@pytest.fixture(autouse=True)
def _close_cycles():
    """Shut down every cycle a test opened with cyclehelp.plant_cycle (buses, plant)."""
    yield
    helper = sys.modules.get("cyclehelp")
    if helper is not None:
        helper.close_all()
