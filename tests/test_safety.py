"""SafetyMonitor on its own: each limit at its boundary, with the numpy and the compiled checks."""

import numpy as np
import pytest

from arrowd.config.daemon import SafetyConfig
from arrowd.safety import SafetyMonitor

N = 6
Q = np.array([-0.77, 0.77, -0.5, -0.5, -0.77, 0.77])
NOSAT = np.zeros(N, dtype=bool)


@pytest.fixture(params=[False, True], ids=["numpy", "compiled"])
def monitor(request):
    return lambda **kw: make_monitor(request.param, **kw)


def make_monitor(compiled, **kw):
    base = dict(following_error_m=0.002, following_error_per_speed_s=0.005, saturation_time_s=0.001,
                feedback_missing_cycles=3, overrun_limit=3, overrun_window_cycles=10,
                max_joint_speed_m_s=2.0, max_joint_accel_m_s2=40.0, stop_decel_m_s2=4.0,
                start_tolerance_m=0.001)
    base.update(kw)
    return SafetyMonitor(SafetyConfig(**base), N, 2e-4, -1.35, 1.35, compiled=compiled)


def test_following_error_window_grows_with_speed(monitor):
    s = monitor()
    qd = Q.copy()
    qd[2] += 0.0039                                   # 3.9 mm behind
    slow, fast = np.zeros(N), np.full(N, 0.4)         # window 2 mm at rest, 4 mm at 0.4 m/s
    f = s.check(Q, qd, slow, np.zeros(N), NOSAT, True)
    assert f.kind == "following_error" and f.drive == 3
    assert f.values["window_m"] == pytest.approx(0.002) and f.values["error_m"] == pytest.approx(0.0039)
    assert s.check(Q, qd, fast, np.zeros(N), NOSAT, True) is None
    assert s.check(Q, qd, slow, np.zeros(N), NOSAT, False) is None      # drives off: no window


def test_saturation_must_last_in_a_row(monitor):
    s = monitor()                                     # 1 ms = 5 cycles
    sat = NOSAT.copy()
    sat[4] = True
    for _ in range(4):
        assert s.check(Q, Q, np.zeros(N), np.full(N, 600.0), sat, True) is None
    assert s.check(Q, Q, np.zeros(N), np.full(N, 600.0), NOSAT, True) is None   # a gap resets it
    for _ in range(4):
        assert s.check(Q, Q, np.zeros(N), np.full(N, 600.0), sat, True) is None
    f = s.check(Q, Q, np.zeros(N), np.full(N, 600.0), sat, True)
    assert f.kind == "force_saturation" and f.drive == 5


def test_joint_limits_only_once_homed_and_nan(monitor):
    s = monitor()
    q = Q.copy()
    q[1] = 1.4
    assert s.check(q, q, np.zeros(N), np.zeros(N), NOSAT, False).kind == "joint_limit"
    s.check_limits = False
    assert s.check(q, q, np.zeros(N), np.zeros(N), NOSAT, False) is None
    f = np.zeros(N)
    f[3] = np.inf
    fault = s.check(Q, Q, np.zeros(N), f, NOSAT, True)
    assert fault.kind == "non_finite" and fault.drive == 4


def test_missing_feedback_in_a_row_and_overruns_in_a_window(monitor):
    s = monitor()
    fresh = np.ones(N, dtype=bool)
    fresh[0] = False
    assert s.count_feedback(fresh) is None and s.count_feedback(fresh) is None
    assert s.count_feedback(np.ones(N, dtype=bool)) is None                   # arrived: reset
    assert s.count_feedback(fresh) is None and s.count_feedback(fresh) is None
    assert s.count_feedback(fresh).drive == 1
    for k in range(20):                               # 2 overruns per 10 cycles: under the limit
        assert s.count_overrun(k % 5 == 0) is None
    s.reset()
    assert s.count_overrun(True) is None and s.count_overrun(True) is None
    assert s.count_overrun(True).kind == "overruns"
