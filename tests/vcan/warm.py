"""Compile (into NUMBA_CACHE_DIR) every numba kernel the vcan tier's processes use: the controllers,
the batched raw CAN path and the plant's step.  Run by vcanhelp.precompile_for_guest."""

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from arrowd.config import load_config  # noqa: E402
from arrowd.control.jit import warm_up  # noqa: E402
from drivers.batchio import warm_up as warm_up_raw_path  # noqa: E402
from arrowd.loop.steady import warm_up as warm_up_steady  # noqa: E402
from sim_plant.plant import plant_from_config  # noqa: E402

warm_up()
warm_up_raw_path()
warm_up_steady()
plant_from_config(load_config(ROOT / "config" / "arrow.yaml"), lockstep=True).close()
