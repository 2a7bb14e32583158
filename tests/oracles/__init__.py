"""Test oracles: the cycle's rules written a second time, in plain numpy, as the independent
reference the compiled kernels (the one implementation, ``arrowd.control.kernels``,
``arrowd.loop.cycle_kernels``) are tested against.  Nothing in ``arrowd`` imports them.

- :mod:`oracles.projection`: the smooth projection of the L1 estimates;
- :mod:`oracles.filters`: the C(z) biquad step and the velocity estimator;
- :mod:`oracles.controllers`: PD, L1, extended L1 and extended L1 with friction;
- :mod:`oracles.safety`: the safety checks (``SafetyMonitor.check``, ``count_feedback``);
- :mod:`oracles.joint`: the joint state with a missing TPDO bridged;
- :mod:`oracles.publish`: the telemetry row and the status header.

Tests import them as ``oracles.*`` (``tests/`` is on the path, as for ``cyclehelp``).
"""
