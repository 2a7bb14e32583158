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
    from arrowd.config import load_model

    return load_model(CONFIG)


@pytest.fixture(autouse=True)
def _close_cycles():
    """Shut down every cycle a test opened with cyclehelp.plant_cycle (buses, plant)."""
    yield
    import sys

    helper = sys.modules.get("cyclehelp")
    if helper is not None:
        helper.close_all()
