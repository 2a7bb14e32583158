"""The rail-and-arm workspace rule, one implementation (the kernel, arrowd.model.kernels): the
sentences of one pose, the check of many and a trajectory's refusal agree with each other
everywhere, on each limit's very edge too, and with the numpy oracle (tests/oracles/rail_arms.py)
away from it."""

import copy

import numpy as np
import pytest

from arrowd.errors import TrajectoryError
from arrowd.trajectory import joint_trajectory
from arrowd.trajectory.stream import warm_up

from oracles import rail_arms as oracle

ZERO = np.zeros((1, 4))


def widened(model, **attrs):
    """A copy of the model whose box (and whatever ``attrs`` set) no longer hides the limit a
    test walks to."""
    m = copy.copy(model)
    m.box_low = model.box_low - 10.0
    m.box_high = model.box_high + 10.0
    for name, value in attrs.items():
        setattr(m, name, value)
    return m


def limits_of(model, X) -> list[str]:
    return [limit for limit, _ in model.pose_violations(X)]


def test_the_sentences_of_a_pose_are_the_oracles(model):
    """Poses across the box and far beyond it (out of the box, unreachable, near singularities,
    carriages out of travel): the same limits in the same order with the same sentences."""
    rng = np.random.default_rng(3)
    lo, hi = model.box_low, model.box_high
    Xs = rng.uniform(lo - 1.5 * (hi - lo), hi + 1.5 * (hi - lo), size=(1500, 4))
    seen = set()
    for X in Xs:
        v = model.pose_violations(X)
        assert v == oracle.pose_violations(model, X), X
        seen.update(limit.split(".")[0] for limit, _ in v)
    assert {"box", "reach", "condition", "rail_travel"} <= seen
    gap = widened(model, min_gap=0.5)
    for X in rng.uniform(lo, hi, size=(200, 4)):
        assert gap.pose_violations(X) == oracle.pose_violations(gap, X)


def _edge(model, X_good, X_bad, axis, limit):
    """Poses on both sides of where ``limit`` starts to break along ``axis`` between a pose that
    keeps it and one that breaks it, the two adjacent floats of that coordinate found by bisection
    on the kernel's own verdict; returns 8 poses, the last 4 floats that keep it and the first 4
    that break it."""
    assert limit not in limits_of(model, X_good) and limit in limits_of(model, X_bad)
    a, b = float(X_good[axis]), float(X_bad[axis])
    X = np.array(X_good, dtype=float)
    while np.nextafter(a, b) != b:
        X[axis] = (a + b) / 2.0
        if X[axis] in (a, b):
            break
        if limit in limits_of(model, X):
            b = float(X[axis])
        else:
            a = float(X[axis])
    step = np.copysign(np.inf, b - a)                               # towards the breaking side
    v = a
    for _ in range(3):
        v = np.nextafter(v, -step)
    poses = []
    for _ in range(8):
        X = np.array(X_good, dtype=float)
        X[axis] = v
        poses.append(X)
        v = np.nextafter(v, step)
    assert limit not in limits_of(model, poses[3]) and limit in limits_of(model, poses[4])
    return poses


def _edges(model):
    home = np.array(model.home_pose, dtype=float)
    cases = []
    for axis, name in enumerate(("x", "y", "z", "theta")):
        bad = home.copy()
        bad[axis] = model.box_high[axis] + 0.01
        cases.append((model, home, bad, axis, f"box.{name}"))
    bad = home.copy()
    bad[0] = model.box_low[0] - 0.01
    cases.append((model, home, bad, 0, "box.x"))
    # the arms stretched to their length (the condition, which breaks first, out of the way)
    far = widened(model, max_condition=np.inf)
    cases.append((far, home, home + [0, 0, -0.9, 0], 2, "reach"))
    # the short arms nearly perpendicular to their rails (test_model's near-singular pose)
    z = -np.sqrt(0.61 ** 2 - 0.25 ** 2) + 0.002 - 0.05
    cases.append((widened(model), home, np.array([0.0, 0.0, z, 0.0]), 2, "condition"))
    # every carriage moves with x: the first to leave its travel
    cases.append((widened(model), home, home + [2.0, 0, 0, 0], 0, "rail_travel"))
    # carriages 1 and 3 (neighbours on the left rail) closer as the platform turns: the minimum
    # gap set between their gaps at theta 0 and 0.3
    assert [0, 2] in model.neighbour_pairs.tolist()
    turned = home + [0, 0, 0, 0.3]
    gaps = [q[2] - q[0] for q in (model.inverse_kinematics(home), model.inverse_kinematics(turned))]
    assert gaps[1] < gaps[0]
    cases.append((widened(model, min_gap=float(np.mean(gaps))), home, turned, 3, "carriage_gap"))
    # carriages 3 and 4 (different rails) change places as the platform turns through theta = 0:
    # as a pair of neighbours they show the order's edge
    swap = widened(model, neighbour_pairs=np.array([[3, 2]]), min_gap=1e-300)
    cases.append((swap, home + [0, 0, 0, 0.3], home + [0, 0, 0, -0.3], 3, "carriage_order"))
    return cases


EDGES = ["box.x", "box.y", "box.z", "box.theta", "box.x low", "reach", "condition", "rail_travel",
         "carriage_gap", "carriage_order"]


@pytest.mark.parametrize("case", range(len(EDGES)), ids=EDGES)
def test_on_and_around_a_limits_edge_the_kernel_and_the_sentence_agree(model, case):
    """On the very edge of each limit (the last float that keeps it, the first that breaks it, and
    a few either side): a pose the kernel refuses is refused by every check with its limit's
    sentence, by a trajectory naming the same; one it accepts has finite terms everywhere.  (On
    the condition's edge numpy's cond(J_m), the oracle, decides the first breaking float otherwise:
    the disagreement the kernel's one rule removes.)"""
    m, X_good, X_bad, axis, limit = _edges(model)[case]
    refused = []
    for X in _edge(m, X_good, X_bad, axis, limit):
        v = m.pose_violations(X)
        first, name, terms = m.trajectory_terms(X[None], ZERO, ZERO)
        assert (first == 0) == bool(v)
        refused.append(bool(v))
        if v:
            assert name == v[0][0]
            assert m.first_violation(X[None]) == (0, v[0][0], v[0][1])
            assert m.first_violation(np.array([X_good, X_good, X])) == (2, v[0][0], v[0][1])
            with pytest.raises(TrajectoryError) as exc:
                joint_trajectory(m, np.arange(2) * 2e-4, np.array([X_good, X]), np.zeros((2, 4)),
                                 np.zeros((2, 4)), 2e-4, first_sample=7)
            assert str(exc.value) == f"sample 8 (t = 0.0002 s) breaks the {v[0][0]} limit: {v[0][1]}"
        else:
            assert name is None and m.first_violation(X[None]) is None
            for a in terms:
                assert np.all(np.isfinite(a))
            traj = joint_trajectory(m, np.arange(2) * 2e-4, np.array([X_good, X]), np.zeros((2, 4)),
                                    np.zeros((2, 4)), 2e-4)
            assert np.all(np.isfinite(traj.Y)) and np.all(np.isfinite(traj.R))
    assert refused == [False] * 4 + [True] * 4
    # away from the edge the oracle decides as the kernel does
    assert (oracle.first_violation(m, X_good[None]) is None) and oracle.first_violation(m, X_bad[None])


def test_a_sample_that_breaks_a_limit_has_its_terms_and_an_unreachable_one_nan(model):
    """Unchecked, a trajectory outside the box is prepared with its own terms; an unreachable
    sample has none (NaN), and is refused even unchecked, by the reach sentence."""
    home = np.array(model.home_pose, dtype=float)
    X = np.array([home, home + [0.1, 0, 0, 0], home + [0.3, 0.05, 0, 0.1]])
    assert model.first_violation(X) is None
    outside = widened(model)
    outside.box_low, outside.box_high = model.box_low, model.box_high.copy()
    outside.box_high[0] = 0.05                                      # samples 1 and 2 out of the box
    Xd = np.full((3, 4), 0.01)
    first, limit, terms = outside.trajectory_terms(X, Xd, Xd)
    assert (first, limit) == (1, "box.x")
    _, _, inside = model.trajectory_terms(X, Xd, Xd)
    for a, b in zip(terms, inside):
        np.testing.assert_array_equal(a, b)
    traj = joint_trajectory(outside, np.arange(3) * 2e-4, X, Xd, Xd, 2e-4, check=False)
    np.testing.assert_array_equal(traj.Y, inside[4])
    far = X.copy()
    far[2, 2] = -1.2
    first, limit, terms = model.trajectory_terms(far, Xd, Xd)
    assert (first, limit) == (2, "box.z")
    assert all(np.all(np.isnan(a[2])) and np.all(np.isfinite(a[:2])) for a in terms)
    reach = dict(model.pose_violations(far[2]))["reach"]
    assert reach.startswith("arm 1 cannot reach pose")
    with pytest.raises(TrajectoryError) as exc:
        joint_trajectory(model, np.arange(3) * 2e-4, far, Xd, Xd, 2e-4, check=False)
    assert str(exc.value) == f"trajectory cannot be converted to joint space: {reach}"


def test_the_kernel_keeps_its_two_signatures_whatever_the_callers_arrays(model):
    """One pose, many, read-only or not, lists, one sample or a block: the kernel compiled once
    per signature (all terms, the regressor alone), both compiled by the warm-up."""
    from arrowd.model.kernels import rail_arms_terms

    warm_up(model)
    signatures = list(rail_arms_terms.signatures)
    assert len(signatures) == 2
    home = np.array(model.home_pose, dtype=float)
    ro = np.tile(home, (5, 1))
    ro.flags.writeable = False
    model.pose_violations(list(home))
    model.check_pose(home)
    model.first_violation(ro)
    model.first_violation(ro[:1])
    model.first_violation([list(home)] * 3)
    model.trajectory_terms(ro, ro, ro)
    model.trajectory_terms(ro, np.zeros((5, 4)), np.zeros((5, 4)), regressor_only=True)
    model.trajectory_terms(ro[:1], ro[:1], ro[:1], check_condition=False, regressor_only=True)
    assert list(rail_arms_terms.signatures) == signatures


@pytest.mark.slow
def test_the_kernel_caches_where_the_daemon_configures_it_after_a_config_check(tmp_path):
    """A configuration's check runs the kernel (its home pose) before the daemon configures numba's
    cache (``loop.numba_cache_dir``, arrowd.control.jit): what the kernel compiles after that
    (the warm-up's second signature) is kept in the configured directory."""
    import os
    import subprocess
    import sys

    from arrowd.control.jit import cache_dir_for

    from conftest import CONFIG, ROOT

    base = tmp_path / "nb"
    code = ("import sys\n"
            "from arrowd.config import load_model\n"
            f"model = load_model({str(CONFIG)!r})\n"
            "assert 'arrowd.model.kernels' in sys.modules\n"
            "import arrowd.control\n"
            f"arrowd.control.configure_cache({str(base)!r})\n"
            "from arrowd.trajectory.stream import warm_up\n"
            "warm_up(model)\n"
            "print(model.pose_violations(model.home_pose))\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("NUMBA_CACHE_DIR", None)
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"
    cached = [p.name for p in base.rglob("*") if p.is_file()]
    assert any(name.startswith("kernels.rail_arms_terms") and name.endswith(".nbi") for name in cached)
    assert all(str(p).startswith(cache_dir_for(base) + os.sep) for p in base.rglob("*") if p.is_file())
