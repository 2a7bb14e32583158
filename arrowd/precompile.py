"""``arrowd --precompile [--config F]``: compile, into numba's cache, every kernel a start of the
daemon with that configuration needs, so that the service's start loads them rather than compiles
them (a first start compiles for a minute or more on a small machine: the shipped unit runs this
as its ``ExecStartPre=``, without a start timeout of its own to outlive).

The kernels in the order the daemon's start needs them: the trajectory kernel (the supervisor's),
then the cycle process's (the control kernels, the cycle's own, the CAN raw path's, the in-memory
bus's when a bus is ``virtual``) and the soft plant's when ``loop.soft_plant`` names one (built
as the cycle process builds it, then closed: nothing is sent on any bus).  A kernel that fails is
named and the command returns 1.  This module imports numpy and numba only inside its functions,
after the caller set ``OPENBLAS_NUM_THREADS`` (``arrowd.daemon``).
"""

from __future__ import annotations

import sys
import time
from typing import Callable

from arrowd.errors import ArrowdError


def stages(cfg, model) -> list[tuple[str, Callable[[], object]]]:
    """(name, compile) for every kernel set the configuration's start needs, in order."""
    # numpy, numba and the kernels' modules: imported once the cache is configured (precompile)
    from arrowd.control import jit
    from arrowd.loop import cycle_kernels
    from arrowd.trajectory.stream import warm_up as trajectory_warm_up
    from drivers import memorybus
    from drivers.batchio import lanes

    out = [("the trajectory kernel (arrowd.model.kernels, arrowd.trajectory.stream)",
            lambda: trajectory_warm_up(model)),
           ("the control kernels (arrowd.control.kernels)", jit.warm_up),
           ("the cycle's kernels (arrowd.loop.cycle_kernels)", cycle_kernels.warm_up),
           ("the CAN raw path's kernels (drivers.batchio)", lanes.warm_up)]
    section = cfg.sections.get("buses")
    buses = section.buses if section is not None else ()
    if any(b.interface == "virtual" for b in buses):
        out.append(("the in-memory bus's kernels (drivers.memorybus)", memorybus.warm_up))
    if cfg.loop.soft_plant != "none":
        out.append((f"the soft plant's kernels (loop.soft_plant: {cfg.loop.soft_plant})",
                    lambda: _build_soft_plant(cfg, model)))
    return out


def _build_soft_plant(cfg, model) -> None:
    """The cycle process's hardware with its soft plant, built (which compiles the plant's
    kernels) and closed, the master never started.  On in-memory buses the plant is powered on
    too (its drives' boot-ups into the memory rings, nothing on any wire): the first frames it
    sends compile the call it makes from Python (``send_all``), which building does not."""
    from arrowd.loop.process import build_hardware

    hw = build_hardware(cfg, model)
    try:
        if hw.plant is not None and all(b.interface == "virtual" for b in cfg.buses.buses):
            hw.plant.start()
    finally:
        hw.close()


def precompile(cfg, model, out=sys.stdout, err=sys.stderr) -> int:
    """Compile (or find in the cache) every kernel of :func:`stages`, one line each; 1 naming the
    first that fails."""
    from arrowd.control.jit import cache_dir_for, configure_cache

    configure_cache(cfg.loop.numba_cache_dir)
    where = (cache_dir_for(cfg.loop.numba_cache_dir) if cfg.loop.numba_cache_dir
             else "numba's cache beside the sources")
    print(f"precompiling the kernels of {cfg.source} into {where}", file=out, flush=True)
    total = time.perf_counter()
    for name, compile_ in stages(cfg, model):
        t0 = time.perf_counter()
        try:
            compile_()
        except Exception as exc:  # noqa: BLE001 - named, whatever numba or LLVM raised
            print(f"arrowd: precompile: {name} failed: {type(exc).__name__}: {exc}", file=err)
            return 1
        print(f"  {name}: {time.perf_counter() - t0:.1f} s", file=out, flush=True)
    print(f"every kernel ready in {time.perf_counter() - total:.1f} s", file=out)
    return 0


def precompile_main(config_path: str) -> int:
    """``arrowd --precompile``: the configuration read (its errors as ``--check`` prints them)."""
    from arrowd.config import load_config, load_model

    try:
        cfg = load_config(config_path)
        model = load_model(cfg)
    except ArrowdError as exc:
        print(f"arrowd: {exc}", file=sys.stderr)
        return 1
    return precompile(cfg, model)
