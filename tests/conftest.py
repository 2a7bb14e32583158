import os
from pathlib import Path

import pytest

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config" / "arrow.yaml"


@pytest.fixture(scope="session")
def config_path() -> Path:
    return CONFIG


@pytest.fixture(scope="session")
def model():
    from arrowd.model import load_model

    return load_model(CONFIG)


INSTALLED_DEMO = "tests/test_install.py::test_installed_arrowd_checks_a_printed_config_and_runs_the_demo"


def pytest_collection_finish(session):
    """The installed wheel's pipeline (tests/installhelp.py) starts now, beside the other tests,
    when its test is selected (not for ``--collect-only``)."""
    if session.config.option.collectonly:
        return
    if any(it.nodeid.startswith(INSTALLED_DEMO) for it in session.items):
        import installhelp

        installhelp.start()


def pytest_sessionfinish(session):
    installhelp = __import__("sys").modules.get("installhelp")
    if installhelp is not None:
        installhelp.close()


@pytest.fixture(autouse=True)
def _close_cycles():
    """Shut down every cycle a test opened with cyclehelp.plant_cycle (buses, plant)."""
    yield
    import sys

    helper = sys.modules.get("cyclehelp")
    if helper is not None:
        helper.close_all()
