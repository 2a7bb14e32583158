"""The numba kernels against the numpy oracles (tests/oracles): closed loops on the software plant,
each kernel on its own, safety faults, allocation, warm-up and the cache directory."""

import math
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from arrowd.config import config_from_text, load_config
from arrowd.config.daemon import SafetyConfig
from arrowd.control import (
    L1Controller,
    VelocityEstimator,
    configure_cache,
    kernels,
    make_controller,
    warm_up,
)
from arrowd.control.jit import cache_dir_for
from arrowd.errors import ConfigError
from arrowd.safety import SafetyMonitor
from arrowd.trajectory import plan_moves, reference_trajectory
from sim_plant.dynamics import RobotPlant

from conftest import ROOT
from oracles import controllers as oracle
from oracles.filters import VelocityOracle
from oracles.joint import joint_state as joint_state_oracle
from oracles.projection import projected_euler_step, smooth_projection
from oracles.safety import SafetyOracle

DT = 2e-4
CYCLES = 3000              # 0.6 s: rest, then the first move at up to 0.6 m/s


def assert_close(got, ref, what):
    """|got - ref| <= 1e-12 max(1, |ref|) elementwise (NaN equal to NaN)."""
    got, ref = np.asarray(got, dtype=float), np.asarray(ref, dtype=float)
    tol = 1e-12 * np.maximum(1.0, np.abs(ref))
    bad = ~((np.abs(got - ref) <= tol) | (np.isnan(got) & np.isnan(ref)))
    assert not bad.any(), f"{what}: {got[bad]} vs {ref[bad]}"


@pytest.fixture(scope="module")
def cfg(config_path):
    return load_config(config_path)


@pytest.fixture(scope="module")
def traj(model):
    start, moves, _ = reference_trajectory(1)
    return plan_moves(model, start, moves, DT, rest_before_s=0.05, rest_after_s=0.0).head(CYCLES)


def _stack(model, cfg, ccfg, traj, name, kernels_or_oracle):
    plant = RobotPlant(model, cfg.plant, DT, seed=1, X0=traj.X[0])
    if kernels_or_oracle == "oracle":
        ctrl = oracle.make_oracle(name, ccfg, DT)
        vel = VelocityOracle(DT, 6, ccfg.velocity_cutoff_hz)
    else:
        ctrl = make_controller(name, ccfg, DT)
        vel = VelocityEstimator(DT, 6, ccfg.velocity_cutoff_hz)
    q0 = plant.measured_positions() - plant.encoder_offsets_m
    ctrl.reset(q0)
    vel.reset(q0)
    return plant, ctrl, vel


L1_MODES = {"l1": "current", "l1_running_max": "running_max", "l1_window": "window"}


@pytest.mark.parametrize("case", ["pd", "l1", "l1_running_max", "l1_window", "extended_l1",
                                  "extended_l1_friction"])
def test_closed_loop_kernels_equal_the_oracles(model, cfg, traj, case):
    """Two loops side by side, each a plant, velocity estimator and controller (oracle | kernel):
    forces, their parts, r, saturation, r_hat and every estimate agree to 1e-12 at every cycle."""
    name = "l1" if case in L1_MODES else case
    ccfg = cfg.control
    if case in L1_MODES:
        ccfg = replace(ccfg, l1=replace(ccfg.l1, rt_norm=L1_MODES[case], rt_window_s=0.01))
    ref = _stack(model, cfg, ccfg, traj, name, "oracle")
    fast = _stack(model, cfg, ccfg, traj, name, "kernels")
    assert isinstance(ref[1], oracle.ORACLES[name]) and not isinstance(fast[1], oracle.ORACLES[name])
    pending = {id(ref): np.zeros(6), id(fast): np.zeros(6)}
    est = {id(s): (np.zeros(6), np.zeros(6), np.zeros(6)) for s in (ref, fast)}
    outs = {}
    peak = 0.0
    for k in range(len(traj)):
        for s in (ref, fast):
            plant, ctrl, vel = s
            qm = plant.measured_positions() - plant.encoder_offsets_m
            v = vel.update(qm)
            out = ctrl.step(qm, v, traj.q[k], traj.qdot[k], traj.qddot[k], traj.Y[k], traj.R[k])
            plant.step(pending[id(s)])
            pending[id(s)][:] = out.force_n
            ctrl.estimates_into(*est[id(s)])
            outs[id(s)] = (out, v)
        (o_ref, v_ref), (o_fast, v_fast) = outs[id(ref)], outs[id(fast)]
        assert_close(v_fast, v_ref, f"qdot at {k}")
        assert_close(o_fast.buf, o_ref.buf, f"outputs at {k}")
        np.testing.assert_array_equal(o_fast.saturated, o_ref.saturated)
        for a, b, what in zip(est[id(fast)], est[id(ref)], ("theta_hat", "sigma_hat", "Theta_hat")):
            assert_close(a, b, f"{what} at {k}")
        if name != "pd":
            assert_close(fast[1].r_hat, ref[1].r_hat, f"r_hat at {k}")
            assert_close(fast[1].c_filter.state, ref[1].c_filter.state, f"C(z) at {k}")
        peak = max(peak, float(np.max(np.abs(o_ref.force_n))))
    # the run is not vacuous: the robot moved under load and the estimates adapted
    assert np.max(np.abs(traj.qdot)) > 0.3 and peak > 50.0
    assert np.max(np.abs(ref[0].q - traj.q[0])) > 0.05
    th, sg, TH = est[id(ref)]
    if name != "pd":
        assert np.any(sg != 0) and np.any(th != 0)
    if name.startswith("extended_l1"):
        assert np.all(TH[:3] > 1.0)
    if name == "extended_l1_friction":
        assert np.all(TH[4:] > 0.005)         # the friction estimates adapted too (from 0)


# ---------------------------------------------------------------------- kernels one by one
def test_projection_kernel_equals_numpy_across_the_boundary_layer():
    b, eps = 35.0, 0.1
    inner = b / math.sqrt(1 + eps)
    layer_x = np.linspace(inner, b, 60)
    xs = np.concatenate([np.linspace(-b, b, 401), layer_x, -layer_x, [inner * (1 + 1e-12), b * (1 + 1e-9)]])
    ys = np.array([-1e6, -3.0, -1e-9, 0.0, 1e-9, 3.0, 1e6])
    X, Y = np.meshgrid(xs, ys)
    ref = smooth_projection(X, Y, b, eps)
    got = np.vectorize(lambda x, y: kernels.smooth_projection(x, y, b, eps))(X, Y)
    np.testing.assert_array_equal(got, ref)
    layer = (np.abs(X) > inner) & (X * Y > 0)
    assert layer.sum() > 100 and np.any(got[layer] != Y[layer])      # the layer was exercised
    ref_x = projected_euler_step(X.copy(), Y, DT, b, eps)
    got_x = np.vectorize(lambda x, y: kernels.projected_euler(x, y, DT, b, eps))(X, Y)
    np.testing.assert_array_equal(got_x, ref_x)
    assert np.max(np.abs(got_x)) == b                                 # the clip acted


def test_window_norm_ring_equals_the_deque(cfg):
    rng = np.random.default_rng(5)
    vals = np.abs(rng.normal(size=3000)) * rng.choice([1.0, 0.01], size=3000)
    vals[100:140] = 0.5                                               # ties pop the deque
    vals[200] = np.nan
    for window_s in (DT, 3 * DT, 0.01):
        ccfg = replace(cfg.control, l1=replace(cfg.control.l1, rt_norm="window", rt_window_s=window_s))
        ref = oracle.L1Controller(ccfg, DT)
        fast = L1Controller(ccfg, DT)
        ref.reset(np.zeros(6))
        fast.reset(np.zeros(6))
        got, want = [], []
        for k, v in enumerate(vals):
            ref._k = fast._ist[1] = k          # the step counter, as the steps would set it
            want.append(ref._rt(float(v)))
            got.append(kernels.rt_norm(float(v), fast._ipar, fast._ist, fast._fst, fast._ring_k,
                                       fast._ring_v))
        np.testing.assert_array_equal(got, want)
        assert fast._ring_k.size == fast._window + 1
        assert len(set(want)) > 10


def test_l1_rt_norm_modes_through_the_kernel_step(cfg):
    """The L1 step with each rt_norm mode and a sequence of |r| values: the oracle's estimates."""
    rng = np.random.default_rng(1)
    for mode in ("current", "running_max", "window"):
        ccfg = replace(cfg.control, l1=replace(cfg.control.l1, rt_norm=mode, rt_window_s=4 * DT))
        ref, fast = oracle.L1Controller(ccfg, DT), L1Controller(ccfg, DT)
        for c in (ref, fast):
            c.reset(np.zeros(6))
        z = np.zeros(6)
        for k in range(200):
            q = rng.normal(size=6) * 1e-5 * (10.0 if k % 37 == 0 else 1.0)
            a, b = ref.step(q, z, z, z), fast.step(q, z, z, z)
            assert_close(b.buf, a.buf, f"{mode} at {k}")
        assert_close(fast._est, ref._est, mode)
        assert np.any(ref._est[0] != 0)


@pytest.mark.parametrize("name", ["pd", "l1", "extended_l1", "extended_l1_friction"])
@pytest.mark.parametrize("projection", [True, False])
def test_saturation_flags_and_projection(cfg, model, name, projection):
    ccfg = replace(cfg.control, projection=projection)
    ref, fast = oracle.make_oracle(name, ccfg, DT), make_controller(name, ccfg, DT)
    R = model.projector(model.home_pose)
    Y = np.arange(24.0).reshape(6, 4) / 10
    rng = np.random.default_rng(2)
    z = np.zeros(6)
    seen = np.zeros(6, dtype=bool)
    for c in (ref, fast):
        c.reset(z)
    for k in range(60):
        e = rng.normal(size=6) * (3e-3 if k % 3 else 1e-5)       # some steps far past the limit
        for use_R in (R, None):
            a = ref.step(e, z, z, z, z, Y, use_R)
            b = fast.step(e, z, z, z, z, Y, use_R)
            np.testing.assert_array_equal(b.saturated, a.saturated)
            assert_close(b.buf, a.buf, f"{name} at {k}")
            assert np.max(np.abs(b.force_n)) <= ccfg.force_limit_n
            seen |= b.saturated
    assert seen.sum() >= 3


def test_non_finite_input_propagates_as_in_the_oracle(cfg):
    for name in ("pd", "extended_l1", "extended_l1_friction"):
        ref, fast = oracle.make_oracle(name, cfg.control, DT), make_controller(name, cfg.control, DT)
        z = np.zeros(6)
        q = np.full(6, 1e-5)
        q[2] = np.nan
        Y = np.ones((6, 4))
        a, b = ref.step(q, z, z, z, z, Y, np.eye(6)), fast.step(q, z, z, z, z, Y, np.eye(6))
        assert_close(b.buf, a.buf, name)
        np.testing.assert_array_equal(b.saturated, a.saturated)
        assert np.isnan(b.force_n).any()


def test_velocity_estimator_kernel(cfg):
    rng = np.random.default_rng(3)
    for cutoff in (1000.0, None):
        ref, fast = VelocityOracle(DT, 6, cutoff), VelocityEstimator(DT, 6, cutoff)
        for k in range(3000):
            if k == 1500:
                q0, v0 = rng.normal(size=6), rng.normal(size=6)
                ref.reset(q0, v0)
                fast.reset(q0, v0)
            q = np.round((np.sin(k * DT * np.arange(1, 7)) + rng.normal(size=6) * 1e-6) / 1e-7) * 1e-7
            a, b = ref.update(q), fast.update(q)      # the first call starts the estimator
            np.testing.assert_array_equal(b, a)
            assert b is fast.v
        assert np.any(fast.v != 0)


@pytest.mark.parametrize("active", [True, False])
def test_joint_state_kernel_equals_the_oracle(active):
    """q from the feedback, drives missing now and then (bridged along a reference, or held
    without one), back into the velocity estimate without a step, overruns between: the kernel's
    q, qdot and bridged drives are the oracle's bit for bit."""
    rng = np.random.default_rng(9)
    off = rng.normal(size=6) * 1e-3
    fast, ref = VelocityEstimator(DT, 6, 1000.0), VelocityOracle(DT, 6, 1000.0)
    q = {id(fast): np.zeros(6), id(ref): np.zeros(6)}
    qdot = np.zeros(6)
    was = {id(fast): np.zeros(6, dtype=bool), id(ref): np.zeros(6, dtype=bool)}
    bridging = False
    bridged = back = 0
    va = fast.kernel_arrays()
    for k in range(2000):
        t = k * DT
        pos = np.round(0.1 * np.sin(t * np.arange(1, 7)) / 1e-7) * 1e-7
        fresh = rng.random(6) > (0.1 if 200 < k < 1800 else 0.0)
        v_d, a_d = 0.1 * np.cos(t * np.arange(1, 7)), rng.normal(size=6)
        periods = 1 + int(k % 97 == 0)
        bridge = not fresh.all() or bridging
        prev = was[id(ref)].copy()
        kernels.joint_state(pos, off, fresh, bridge, active, DT, periods, q[id(fast)], qdot, was[id(fast)],
                            v_d, a_d, va.q_prev, va.v, va.ist, va.inv_dt, va.alpha)
        v = joint_state_oracle(pos, off, fresh, bridge, active, DT, periods, q[id(ref)], was[id(ref)],
                               v_d, a_d, ref)
        np.testing.assert_array_equal(q[id(fast)], q[id(ref)])
        np.testing.assert_array_equal(qdot, v)
        np.testing.assert_array_equal(was[id(fast)], was[id(ref)])
        bridged += int((~fresh).sum())
        back += int((prev & fresh).sum())
        bridging = not fresh.all()
    assert bridged > 100 and back > 50 and np.any(qdot != 0)


# ---------------------------------------------------------------------- safety
def _monitors(**kw):
    base = dict(following_error_m=0.002, following_error_per_speed_s=0.005, saturation_time_s=0.001,
                feedback_missing_cycles=3, overrun_limit=3, overrun_window_cycles=10,
                max_joint_speed_m_s=2.0, max_joint_accel_m_s2=40.0, stop_decel_m_s2=4.0,
                start_tolerance_m=0.001)
    base.update(kw)
    return [cls(SafetyConfig(**base), 6, 2e-4, -1.35, 1.35) for cls in (SafetyOracle, SafetyMonitor)]


def _same(results):
    ref, fast = results
    assert (ref is None) == (fast is None), results
    if ref is not None:
        assert repr(fast.as_dict()) == repr(ref.as_dict())     # same text, values and types; NaN too
    return ref


def test_safety_faults_of_the_kernel_equal_the_oracles(model):
    q = np.array([-0.77, 0.77, -0.5, -0.5, -0.77, 0.77])
    nosat, z = np.zeros(6, dtype=bool), np.zeros(6)
    mons = _monitors()

    def check(*args):
        return _same([m.check(*args) for m in mons])

    kinds = set()
    bad = q.copy()
    bad[1], bad[4] = np.nan, np.inf
    kinds.add(check(bad, q, z, z, nosat, True).kind)
    f = np.zeros(6)
    f[3] = -np.inf
    fault = check(q, q, z, f, nosat, True)
    assert fault.drive == 4
    kinds.add(fault.kind)
    out = q.copy()
    out[5] = 1.36
    fault = check(out, out, z, z, nosat, False)
    assert fault.kind == "joint_limit" and fault.drive == 6
    kinds.add(fault.kind)
    for m in mons:
        m.check_limits = False
    assert check(out, out, z, z, nosat, False) is None
    qd = q.copy()
    qd[2] += 0.0039
    qd[0] -= 0.0041
    fault = check(q, qd, z, z, nosat, True)          # the larger excess wins
    assert fault.drive == 1 and "4.100 mm exceeds the window 2.000 mm" in fault.message
    kinds.add(fault.kind)
    assert check(q, qd, np.full(6, 0.5), z, nosat, True) is None
    sat = nosat.copy()
    sat[[2, 4]] = True
    for _ in range(4):
        assert check(q, q, z, np.full(6, 600.0), sat, True) is None
    fault = check(q, q, z, np.full(6, 600.0), sat, True)
    assert fault.drive == 3 and "for 1.0 ms" in fault.message
    kinds.add(fault.kind)
    np.testing.assert_array_equal(mons[1].sat_cycles, mons[0].sat_cycles)
    assert check(q, q, z, z, sat, False) is None     # drives off: counters cleared
    assert list(mons[1].sat_cycles) == list(mons[0].sat_cycles) == [0] * 6
    for m in mons:
        m.check_limits = True
    R = model.projector(np.array([0.05, 0.02, -0.30, 0.1]))
    bad = qd.copy()
    bad[4] += 1e-4                                   # 0.1 mm that no pose explains
    for _ in range(2):                               # (a fault once it lasts 3 cycles)
        assert check(bad, qd, z, z, nosat, True, R) is None
    np.testing.assert_array_equal(mons[1].residual_cycles, mons[0].residual_cycles)
    assert int(mons[0].residual_cycles[0]) == 2
    fault = check(bad, qd, z, z, nosat, True, R)
    assert fault.drive == 5 and "0.050 mm" in fault.message
    kinds.add(fault.kind)
    assert kinds == {"non_finite", "joint_limit", "following_error", "force_saturation", "encoder_inconsistent"}


def test_encoder_consistency_of_the_kernel_equals_the_oracle(model):
    """The residual test on poses of the reference trajectory, each reading of a random pose error
    (up to 20 um and 1e-4 rad, the tracking of the reference run) and one drive's bias (up to 0.2
    mm; none in a fifth of the cases): the two paths give the same fault, drive and description."""
    from arrowd.trajectory import plan_moves, reference_trajectory

    start, moves, rests = reference_trajectory(4)
    tr = plan_moves(model, start, moves, DT, **rests)
    mons = _monitors(following_error_m=0.05, encoder_residual_cycles=1)      # each case on its own
    rng = np.random.default_rng(11)
    named = right = 0
    for k in rng.integers(0, len(tr), 400):
        dX = np.concatenate([rng.uniform(-2e-5, 2e-5, 3), rng.uniform(-1e-4, 1e-4, 1)])
        q = model.inverse_kinematics(tr.X[k] + dX)
        j = int(rng.integers(0, 6))
        if rng.random() > 0.2:
            q[j] += rng.uniform(-2e-4, 2e-4)
        f = _same([m.check(q, tr.q[k], tr.qdot[k], np.zeros(6), np.zeros(6, dtype=bool), True, tr.R[k])
                   for m in mons])
        if f is not None:
            assert f.kind == "encoder_inconsistent"
            named += 1
            right += f.drive == j + 1
    print(f"\n{named} of 400 fired, {right} naming the biased drive")
    assert named > 100 and right == named, (named, right)


def test_feedback_count_of_the_kernel_equals_the_oracle():
    mons = _monitors()
    rng = np.random.default_rng(6)
    faults = 0
    for _ in range(300):
        fresh = rng.random(6) > 0.3
        f = _same([m.count_feedback(fresh) for m in mons])
        if f is not None:
            assert f.kind == "feedback_missing" and f.values["cycles"] == 3
            assert type(f.values["cycles"]) is int
            faults += 1
            for m in mons:
                m.reset()
        np.testing.assert_array_equal(mons[1].missing_cycles, mons[0].missing_cycles)
    assert faults > 5


# ---------------------------------------------------------------------- warm-up, allocation, cache
def test_warm_up_leaves_one_specialisation_per_kernel():
    assert warm_up() >= 0.0
    vel = VelocityEstimator(DT, 6, 1000.0)
    ro = np.zeros(6)
    ro.flags.writeable = False
    for q in (np.zeros(6), ro, np.zeros(12)[::2]):     # writable, read-only, strided
        vel.update(q)
    for kernel in kernels.SIGNATURES:
        assert len(kernel.signatures) == 1, kernel
    with pytest.raises(TypeError):                     # a wrong dtype is refused, not compiled
        vel.update(np.zeros(6, dtype=np.float32))


def test_kernels_allocate_nothing(cfg, model):
    """NRT counts one allocation per array argument (its unboxing) and none more per call."""
    from numba.core.runtime import _nrt_python as nrt

    @kernels.numba.njit
    def allocating(a):
        b = np.empty(3)
        b[0] = a[0]
        return b[0]

    z = np.zeros(6)
    Y, R = np.ones((6, 4)), model.projector(model.home_pose)
    ctrls = [make_controller(n, cfg.control, DT) for n in ("pd", "l1", "extended_l1", "extended_l1_friction")]
    vel = VelocityEstimator(DT, 6, 1000.0)
    mon = _monitors()[1]
    fresh = np.ones(6, dtype=bool)
    calls = [(c.step, (np.full(6, 1e-5), z, z, z, z, Y, R), c._kernel) for c in ctrls]
    calls += [(vel.update, (z,), kernels.velocity_update),
              (mon.check, (z, z, z, z, np.zeros(6, dtype=bool), True, R), kernels.safety_check),
              (mon.count_feedback, (fresh,), kernels.count_feedback),
              (allocating, (z,), allocating)]
    allocating(z)
    nrt.memsys_enable_stats()
    try:
        for fn, args, kernel in calls:
            fn(*args)
            n_arrays = sum(isinstance(t, kernels.nt.Array) for t in kernel.signatures[0])
            a0 = nrt.memsys_get_stats_alloc()
            for _ in range(10):
                fn(*args)
            extra = (nrt.memsys_get_stats_alloc() - a0) / 10 - n_arrays
            assert extra == (1 if fn is allocating else 0), kernel
    finally:
        nrt.memsys_disable_stats()


def test_configure_cache_before_import_and_no_numba_at_import(tmp_path):
    code = ("import sys\n"
            "import arrowd.control, arrowd.safety, arrowd.loop.cycle, arrowd.loop.process\n"
            "assert 'numba' not in sys.modules\n"
            f"arrowd.control.configure_cache({str(tmp_path / 'nb')!r})\n"
            "from arrowd.control import kernels\n"
            "import numpy as np\n"
            "print(kernels.count_feedback(np.ones(6, dtype=bool), np.zeros(6, dtype=np.int64), 3))\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("NUMBA_CACHE_DIR", None)
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "-1"
    cached = [p for p in (tmp_path / "nb").rglob("*") if p.is_file()]
    assert any(p.name.startswith("kernels.count_feedback") and p.name.endswith(".nbi") for p in cached), cached
    # under this version's own directory
    assert all(str(p).startswith(cache_dir_for(tmp_path / "nb") + os.sep) for p in cached), cached


def test_a_configured_cache_holds_one_version_of_the_sources(tmp_path):
    """numba knows a kernel by its own file only (a kernel keeps a callee of another module as it
    was compiled), so the configured directory is per version of every source: a change in one
    file is another directory, and configure_cache removes other versions' directories (nothing
    else)."""
    import shutil as sh

    from arrowd.control.jit import PACKAGES, kernel_fingerprint
    for pkg in PACKAGES:
        sh.copytree(ROOT / pkg, tmp_path / "src" / pkg, ignore=sh.ignore_patterns("__pycache__"))
    before = kernel_fingerprint(tmp_path / "src")
    assert before == kernel_fingerprint(ROOT) and len(before) == 16
    callee = tmp_path / "src" / "drivers" / "memorybus.py"
    callee.write_text(callee.read_text() + "\n# a change in a callee's module only\n")
    assert kernel_fingerprint(tmp_path / "src") != before
    base = tmp_path / "nb"
    (base / "kernels-0123456789abcdef").mkdir(parents=True)        # an older version's
    (base / "notes.txt").write_text("kept")
    code = ("import sys, arrowd.control\n"
            f"arrowd.control.configure_cache({str(base)!r})\n"
            "import os; print(os.environ['NUMBA_CACHE_DIR'])\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("NUMBA_CACHE_DIR", None)
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == cache_dir_for(base) == str(base / f"kernels-{before}")
    assert sorted(p.name for p in base.iterdir()) == sorted([f"kernels-{before}", "notes.txt"])


def test_configure_cache_after_the_kernels_is_refused(monkeypatch):
    assert "arrowd.control.kernels" in sys.modules
    with pytest.raises(RuntimeError, match="before arrowd.control.kernels"):
        configure_cache("/tmp/never")
    configure_cache(None)                   # keeps the default: allowed at any time
    # the directory it is set to already (a cycle process forked from its supervisor): a no-op
    monkeypatch.setenv("NUMBA_CACHE_DIR", cache_dir_for("/tmp/arrowd-nb"))
    configure_cache("/tmp/arrowd-nb/")
    with pytest.raises(RuntimeError, match="before arrowd.control.kernels"):
        configure_cache("/tmp/arrowd-nb-other")


def test_the_config_key_compiled_is_gone(config_path):
    """The kernels are the one implementation: ``control.compiled`` is no key any more (a config
    that sets it is refused, naming it)."""
    text = config_path.read_text()
    src = str(ROOT / "config" / "cell.yaml")
    assert not hasattr(load_config(config_path).control, "compiled")
    bad = text.replace("  projection: true", "  projection: true\n  compiled: false")
    with pytest.raises(ConfigError, match=r"cell.yaml:\d+: .*control.compiled"):
        config_from_text(bad, src)


def test_the_cycle_kernels_warm_up_compiles_each_for_its_own_signature(tmp_path):
    """In a process with an empty cache, ``cycle_kernels.warm_up`` leaves every kernel of its
    table compiled for the table's signature, compile disabled: a kernel compiled first as another's
    callee (load_sample inside steady_control, with that caller's argument types) gets its own
    signature too, so that a process that loads the callers from the cache (the vcan guest, a
    cell's second start) finds it there instead of compiling it at its first sample."""
    code = ("from arrowd.loop import cycle_kernels as CK\n"
            "CK.warm_up()\n"
            "CK.warm_up()\n"
            "for k, sig in CK.SIGNATURES.items():\n"
            "    sigs = [tuple(s) for s in k.signatures]\n"
            "    assert tuple(sig) in sigs, (k.__name__, sigs)\n"
            "    assert not k._can_compile, k.__name__\n"
            "print('ok')\n")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"), OPENBLAS_NUM_THREADS="1")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT,
                       timeout=900)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stdout + p.stderr
