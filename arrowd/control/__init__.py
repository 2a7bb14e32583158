"""Controllers over numpy arrays, pure (no I/O, no clocks, no globals): PD, L1, extended L1 and
extended L1 with friction columns.

Use from the cycle::

    ctrl = make_controller(cfg.control.controller, cfg.control, dt)
    vel = VelocityEstimator(dt, 6, cfg.control.velocity_cutoff_hz)
    ctrl.reset(q); vel.reset(q)
    ...  # every period:
    qdot = vel.update(q)
    out = ctrl.step(q, qdot, q_d, qdot_d, qddot_d, Y_d, R)   # SI in, N out; out reused next step
    send(out.force_n)

Each step is a numba kernel (kernels.py), the one implementation (``tests/oracles`` holds the numpy
reference the tests hold it to).  Importing this package imports no numba; call
:func:`configure_cache` first, then :func:`warm_up` at start-up (constructing a controller or a
velocity estimator warms up too).
"""

from arrowd.control.controllers import (
    CONTROLLERS,
    ControllerArrays,
    ControlOutput,
    ExtendedL1Controller,
    ExtendedL1FrictionController,
    L1Controller,
    PDController,
    make_controller,
)
from arrowd.control.filters import Biquad, VelocityArrays, VelocityEstimator, lowpass2_coefficients
from arrowd.control.jit import configure_cache, warm_up

__all__ = ["CONTROLLERS", "make_controller", "PDController", "L1Controller", "ExtendedL1Controller",
           "ExtendedL1FrictionController", "ControlOutput", "ControllerArrays", "VelocityEstimator",
           "VelocityArrays", "Biquad", "lowpass2_coefficients", "configure_cache", "warm_up"]
