"""Test oracles: the rules of the compiled kernels written a second time, plainly (numpy, struct),
as the independent reference the kernels (the one implementation) are tested against.  Nothing in
``arrowd``, ``drivers`` or ``sim_plant`` imports them.

- :mod:`oracles.projection`: the smooth projection of the L1 estimates;
- :mod:`oracles.filters`: the C(z) biquad step and the velocity estimator;
- :mod:`oracles.controllers`: PD, L1, extended L1 and extended L1 with friction;
- :mod:`oracles.safety`: the safety checks (``SafetyMonitor.check``, ``count_feedback``);
- :mod:`oracles.joint`: the joint state with a missing TPDO bridged;
- :mod:`oracles.publish`: the telemetry row and the status header;
- :mod:`oracles.drivers_cyclic`: the cyclic codec (PDO decode, counters, SI feedback).
- :mod:`oracles.rail_arms`: the rail-and-arm workspace check and a desired motion's terms.

Tests import them as ``oracles.*`` (``tests/`` is on the path, as for ``cyclehelp``).
"""
