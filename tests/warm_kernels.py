"""Compile (into numba's cache: ``NUMBA_CACHE_DIR``, or beside the sources) every numba kernel
the suite's processes use: the controllers, the cycle's steady path, the batched raw CAN path, the
plant's step and drive bank and its raw socket's sendmmsg, the daemon's trajectory kernel.  Run
once per ``make test`` before the workers' tests, and for the vcan tier's guest
(:mod:`kernelwarm`); a kernel left out is compiled by the first process that needs it (in the
guest at a tenth of the speed)."""

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from arrowd.config import load_config, load_model  # noqa: E402
from arrowd.control.jit import warm_up  # noqa: E402
from arrowd.loop.steady import warm_up as warm_up_steady  # noqa: E402
from arrowd.trajectory.stream import warm_up as warm_up_trajectories  # noqa: E402
from drivers import batchio  # noqa: E402
from sim_plant.plant import plant_from_config  # noqa: E402

cfg = load_config(ROOT / "config" / "arrow.yaml")
warm_up()
batchio.warm_up()
warm_up_steady()
plant_from_config(cfg, lockstep=True).close()          # the compiled drive bank's kernels too
# the plant's raw socket (sim_plant.rawbatch.RawBatch.flush) calls sendmmsg from Python with its
# header's address as an int: a signature of its own (nothing sent for 0 frames)
batchio.send_all(-1, 0, 0, 0, np.zeros(batchio.ST_SIZE, dtype=np.int64))
warm_up_trajectories(load_model(cfg))
