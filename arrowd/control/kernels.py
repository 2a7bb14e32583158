"""Compiled (numba) kernels of the cycle's math: the one implementation of the controllers' steps
(PD, L1, extended L1 with or without friction columns), the velocity estimate, the joint state
(q from the feedback, a missing TPDO bridged) and the safety checks.  The objects that own their
state (controllers.py, filters.py, arrowd/safety.py) call them, and so does the cycle's steady path
(arrowd/loop/steady.py); ``tests/oracles`` holds the same equations in numpy, which the tests hold
the kernels to (1e-12: the matrix products R g, Y_d Theta_hat, r Y_d are plain loops here where
numpy calls BLAS, so results agree to rounding, not bitwise).

Every kernel works on arrays it is given (the objects' state, preallocated outputs and scratch) and
creates none.  Importing this module imports numba but compiles nothing: a kernel is compiled (or
loaded from numba's cache) at its first call; :func:`warm_up` does that for all of them.  The cache
lives in ``__pycache__`` beside this file unless ``arrowd.control.jit.configure_cache`` set
``NUMBA_CACHE_DIR`` before this module was first imported.  Constants shared with Python live in
:mod:`arrowd.control.codes`.

Layouts (the objects build them, see ``L1Controller.__init__``):

- ``out`` (5, n): rows force_n, feedback_n, adaptive_n, feedforward_n, r (ControlOutput's views);
- L1 ``par`` float64: lam, a_m, k, eps, theta_b, sigma_b, pred_a, pred_b, b0, b1, b2, a1, a2, dt,
  unit_n, force_limit_n, friction smoothing velocity; ``ipar`` int64: rt_norm mode (RT_CURRENT,
  RT_RUNNING_MAX, RT_WINDOW), window length, feedforward mode (FF_NONE, FF_PAPER, FF_FRICTION),
  adaptation frozen; ``ist`` int64: started, k, ring head, ring size; ``fst``: running max;
  ``tpar`` (5, m): Xi dt, low, high, middle and half width of each Theta_hat component's interval.

:func:`warm_up` compiles each kernel of ``SIGNATURES`` for one signature whose inputs are read-only
float64 arrays of any layout, then disables further compilation: writable, read-only (trajectory
samples) and strided inputs all convert to that one specialisation, so no call compiles; another
dtype raises TypeError.  State and outputs are the objects' own C-contiguous arrays.
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np
from numba import types as nt

from arrowd.control.codes import (
    ENCODER_INCONSISTENT,
    FF_FRICTION,
    FF_NONE,
    FF_PAPER,
    FOLLOWING_ERROR,
    FORCE_SATURATION,
    JOINT_LIMIT,
    MIN_REDUNDANCY,
    N_L1_PAR,
    NON_FINITE,
    OK,
    PAR_A1,
    PAR_A2,
    PAR_AM,
    PAR_B0,
    PAR_B1,
    PAR_B2,
    PAR_DT,
    PAR_EPS,
    PAR_K,
    PAR_LAM,
    PAR_LIM,
    PAR_PRED_A,
    PAR_PRED_B,
    PAR_SIGMA_B,
    PAR_SMOOTHING,
    PAR_THETA_B,
    PAR_UNIT,
    RT_CURRENT,
    RT_MODES,
    RT_RUNNING_MAX,
    RT_WINDOW,
)

__all__ = ["OK", "NON_FINITE", "JOINT_LIMIT", "FOLLOWING_ERROR", "FORCE_SATURATION",
           "ENCODER_INCONSISTENT", "RT_CURRENT", "RT_RUNNING_MAX", "RT_WINDOW", "RT_MODES",
           "FF_NONE", "FF_PAPER", "FF_FRICTION", "N_L1_PAR", "SIGNATURES", "warm_up"]

_jit = numba.njit(cache=True)

# the L1 parameters' indices (arrowd.control.codes)
(_LAM, _AM, _K, _EPS, _TB, _SB, _PA, _PB, _B0, _B1, _B2, _A1, _A2, _DT, _UNIT, _LIM, _VS) = (
    PAR_LAM, PAR_AM, PAR_K, PAR_EPS, PAR_THETA_B, PAR_SIGMA_B, PAR_PRED_A, PAR_PRED_B, PAR_B0, PAR_B1,
    PAR_B2, PAR_A1, PAR_A2, PAR_DT, PAR_UNIT, PAR_LIM, PAR_SMOOTHING)


@_jit
def finish(g, R, use_R, unit, lim, out, sat):
    """Units -> N in g (n,), projection R g of eq. 24 (``use_R``), saturation: out[0], sat."""
    n = g.shape[0]
    f = out[0]
    for i in range(n):
        g[i] = g[i] * unit
    if use_R:
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += R[i, j] * g[j]
            f[i] = s
    else:
        for i in range(n):
            f[i] = g[i]
    for i in range(n):
        x = f[i]
        sat[i] = abs(x) > lim
        if x < -lim:
            f[i] = -lim
        elif x > lim:
            f[i] = lim


@_jit
def pd_step(q, qdot, q_d, qdot_d, R, use_R, kp, kd, r_gain, unit, lim, out, sat, g):
    """Gamma = -Kp (q - q_d) - Kd (qdot - qdot_d), then :func:`finish`; g (n,) scratch."""
    for i in range(q.shape[0]):
        e = q[i] - q_d[i]
        ed = qdot[i] - qdot_d[i]
        u = e * -kp
        u = u - kd * ed
        out[1, i] = u * unit
        out[4, i] = ed + r_gain * e
        g[i] = u
    finish(g, R, use_R, unit, lim, out, sat)


@_jit
def smooth_projection(x, y, bound, eps):
    """Proj(x, y) of one component: the smooth projection of L1 adaptive control (Hovakimyan and
    Cao) with the convex function f(x) = ((eps + 1) x^2 - b^2) / (eps b^2), 0 at |x| = b /
    sqrt(1 + eps) and 1 at |x| = b: y (1 - f) where f > 0 and y points outward (x y > 0), else y,
    so the outward part of an update fades to zero at the bound (each Euler step is then clipped
    to [-b, b]).  eps sets the boundary layer's width: 0.1 lets an estimate move freely up to
    95.3 % of its bound."""
    b2 = bound * bound
    f = ((eps + 1.0) * x * x - b2) / (eps * b2)
    if f > 0.0 and x * y > 0.0:
        return y * (1.0 - f)
    return y


@_jit
def projected_euler(x, y, dt, bound, eps):
    """x + dt Proj(x, y) clipped to [-bound, bound], one component."""
    x = x + dt * smooth_projection(x, y, bound, eps)
    if x < -bound:
        return -bound
    if x > bound:
        return bound
    return x


@_jit
def window_max(rn, k, window, ist, ring_k, ring_v):
    """Largest rn over the last ``window`` steps: a monotone deque in a ring of window + 1 slots
    (head ist[2], size ist[3])."""
    cap = ring_k.shape[0]
    h = ist[2]
    s = ist[3]
    while s > 0 and ring_v[(h + s - 1) % cap] <= rn:
        s -= 1
    pos = (h + s) % cap
    ring_k[pos] = k
    ring_v[pos] = rn
    s += 1
    if ring_k[h] <= k - window:
        h = (h + 1) % cap
        s -= 1
    ist[2] = h
    ist[3] = s
    return ring_v[h]


@_jit
def rt_norm(rn, ipar, ist, fst, ring_k, ring_v):
    """||r_t||_Linf from rn = max_i |r_i(t)| in the configured mode."""
    mode = ipar[0]
    if mode == RT_CURRENT:
        return rn
    if mode == RT_RUNNING_MAX:
        if rn > fst[0]:
            fst[0] = rn
        return fst[0]
    return window_max(rn, ist[1], ipar[1], ist, ring_k, ring_v)


@_jit
def l1_step(q, qdot, q_d, qdot_d, Y_d, R, use_R, par, ipar, gp, ist, fst, ring_k, ring_v,
            est, r_hat, filt, theta, tpar, out, sat, g):
    """L1 (eqs. 8-17) and, with ipar[2] FF_PAPER or FF_FRICTION, extended L1 (eqs. 20-22) with
    eq. 19's regressor or with the friction columns beside it, then :func:`finish`; Theta_hat
    adapts after the command is known, unless ipar[3] (frozen) or a drive saturated.

    State mutated in place: est (2, n) theta_hat/sigma_hat, r_hat, filt (3, n) C(z)'s z1, z2, y,
    theta (m,) Theta_hat in output units, ist, fst, the ring; gp = Sigma diag(P); tpar (5, m):
    Xi dt, low, high, middle and half width of Theta_hat's interval; g (n,) scratch.
    """
    n = q.shape[0]
    lam = par[_LAM]
    r = out[4]
    for i in range(n):                        # eq. 8
        r[i] = (q[i] - q_d[i]) * lam + qdot[i] - qdot_d[i]
    if ist[0] == 0:
        for i in range(n):
            r_hat[i] = r[i]
        ist[0] = 1
        ist[1] = 0
    else:
        ist[1] += 1
    rn = abs(r[0])
    for i in range(1, n):                     # np.max: NaN propagates
        a = abs(r[i])
        if a > rn or a != a:
            rn = a
    rn = rt_norm(rn, ipar, ist, fst, ring_k, ring_v)
    a_m, kk, eps, dt, unit = par[_AM], par[_K], par[_EPS], par[_DT], par[_UNIT]
    b0, b1, b2, a1, a2 = par[_B0], par[_B1], par[_B2], par[_A1], par[_A2]
    for i in range(n):
        ri = r[i]
        y1 = (r_hat[i] - ri) * gp[i]          # eqs. 15-16
        y0 = y1 * rn
        th = projected_euler(est[0, i], y0, dt, par[_TB], eps)
        sg = projected_euler(est[1, i], y1, dt, par[_SB], eps)
        est[0, i] = th
        est[1, i] = sg
        eta = th * rn + sg
        gad = filt[2, i]                      # ZOH C(z): output from past inputs
        out[2, i] = gad * unit
        gm = a_m * ri
        out[1, i] = gm * unit
        r_hat[i] = r_hat[i] * par[_PA] + par[_PB] * (gad - eta + kk * ri)     # eq. 14, ZOH
        g[i] = gm + gad
        y = eta * b0 + filt[0, i]             # C(z) step with eta (transposed DF II)
        filt[0, i] = b1 * eta - a1 * y + filt[1, i]
        filt[1, i] = b2 * eta - a2 * y
        filt[2, i] = y
    mode = ipar[2]
    if mode != FF_NONE:
        m = theta.shape[0]
        for i in range(n):                    # Y_d Theta_hat (eq. 20), the friction columns after eq. 19's
            ff = 0.0
            for j in range(m):
                ff += regressor_entry(Y_d, qdot_d, par[_VS], mode, i, j) * theta[j]
            out[3, i] = ff * unit
            g[i] = g[i] + ff
    finish(g, R, use_R, unit, par[_LIM], out, sat)
    if mode == FF_NONE or ipar[3]:            # no feedforward, or adaptation frozen (a fault)
        return
    for i in range(n):
        if sat[i]:                            # frozen while any drive saturates
            return
    for j in range(theta.shape[0]):           # eq. 22, explicit Euler, projected into [low, high]
        s = 0.0
        for i in range(n):
            s += r[i] * regressor_entry(Y_d, qdot_d, par[_VS], mode, i, j)
        y = -tpar[0, j] * s
        x = theta[j] + smooth_projection(theta[j] - tpar[3, j], y, tpar[4, j], eps)
        if x < tpar[1, j]:
            x = tpar[1, j]
        elif x > tpar[2, j]:
            x = tpar[2, j]
        theta[j] = x


@_jit
def regressor_entry(Y_d, qdot_d, smoothing, mode, i, j):
    """Row i, column j of the extended regressor: Y_d's (eq. 19), then with FF_FRICTION
    (qdot_d_i, tanh(qdot_d_i / smoothing)) (arrowd.model.friction_columns)."""
    if j < 4:
        return Y_d[i, j]
    if j == 4:
        return qdot_d[i]
    return math.tanh(qdot_d[i] / smoothing)


@_jit
def velocity_update(q, q_prev, v, ist, inv_dt, alpha):
    """VelocityEstimator.update: backward difference, first-order low-pass; ist[0] = started."""
    n = q.shape[0]
    if ist[0] == 0:
        for i in range(n):
            q_prev[i] = q[i]
            v[i] = 0.0
        ist[0] = 1
        return
    for i in range(n):
        raw = (q[i] - q_prev[i]) * inv_dt
        q_prev[i] = q[i]
        v[i] = v[i] + (raw - v[i]) * alpha


@_jit
def joint_state(pos, offsets, fresh, bridge, active, dt, periods, q, qdot, was_bridged,
                along_qdot, along_qddot, q_prev, v, vist, inv_dt, alpha):
    """The cycle's joint state, ``periods`` periods after the last cycle: q = raw position +
    homing offsets, then the velocity estimate (:func:`velocity_update` over the time that
    passed) into qdot.

    ``bridge`` (a TPDO is missing now or was in the last cycle): a drive whose TPDO did not come
    (``fresh`` False) keeps its last q moved along the reference, q + h qdot_d + h^2/2 qddot_d
    over the h = dt periods that passed (``along_qdot``, ``along_qddot``; the tracking error
    held), or held where it is without a reference (not ``active``); a drive whose TPDO is back
    after a bridged cycle (``was_bridged``) re-enters the velocity estimate at its measured q
    without a step (its last sample moved back along its velocity: the jump is the bridge's
    error, not a motion).  ``was_bridged`` becomes this cycle's missing drives.  (q_prev, v,
    vist): the velocity estimator's state, ``inv_dt`` and ``alpha`` its 1 / dt and low-pass."""
    n = q.shape[0]
    if bridge:
        h = dt * periods
        h2 = 0.5 * h
        for i in range(n):
            if fresh[i]:
                q[i] = pos[i] + offsets[i]
                if was_bridged[i]:
                    q_prev[i] = q[i] - v[i] * h
            elif active:
                q[i] = (along_qddot[i] * h2 + along_qdot[i]) * h + q[i]
            was_bridged[i] = not fresh[i]
    else:
        for i in range(n):
            q[i] = pos[i] + offsets[i]
    if periods != 1:
        inv_dt = inv_dt / periods
    velocity_update(q, q_prev, v, vist, inv_dt, alpha)
    for i in range(n):
        qdot[i] = v[i]


@_jit
def inconsistent_encoder(q, q_d, R, window):
    """SafetyMonitor._inconsistent_encoder: the drive whose reading the others contradict (the
    largest normalized residual of (I - R)(q - q_d) over ``window``, named by the smallest
    ||e - b_i e_i||), else -1."""
    n = q.shape[0]
    zmax = 0.0
    for i in range(n):
        s = 1.0 - R[i, i]
        if s > MIN_REDUNDANCY:
            rho = q[i] - q_d[i]
            for j in range(n):
                rho -= R[i, j] * (q[j] - q_d[j])
            z = abs(rho) / math.sqrt(s)
            if z > zmax:
                zmax = z
    if not zmax > window:
        return -1
    best = math.inf
    best_i = -1
    for i in range(n):
        s = 1.0 - R[i, i]
        if s > MIN_REDUNDANCY:
            e = q[i] - q_d[i]
            rho = e
            for j in range(n):
                rho -= R[i, j] * (q[j] - q_d[j])
            if rho == 0.0:
                continue
            b = rho / s
            cost = b * b - 2.0 * e * b
            if cost < best:
                best = cost
                best_i = i
    return best_i


@_jit
def safety_check(q, q_d, qdot_d, force, saturated, motion, check_limits, low, high, base, per_speed,
                 sat_limit, sat_cycles, R, consistency, bridged, residual_window, residual_cycles,
                 residual_limit):
    """SafetyMonitor.check's tests in its order: (code, 0-based index), (OK, -1) when none fails.

    ``consistency``: the encoder-consistency test with R (a fault once over the window
    ``residual_limit`` cycles in a row, ``residual_cycles[0]`` counting them; in the cycles
    before, the reading is suspect and no following error is taken from it).  ``bridged``: q is
    the cycle's extrapolation of a TPDO that did not come, no reading: no consistency test, and
    the count of cycles in a row is held (an extrapolation's error is no encoder's)."""
    n = q.shape[0]
    for i in range(n):
        if not (math.isfinite(q[i]) and math.isfinite(force[i]) and math.isfinite(q_d[i])):
            return NON_FINITE, i
    if check_limits:
        for i in range(n):
            if not low <= q[i] <= high:
                return JOINT_LIMIT, i
    if not motion:
        for i in range(n):
            sat_cycles[i] = 0
        residual_cycles[0] = 0
        return OK, -1
    suspect = False                           # a reading no pose explains: no following error on it
    if bridged:
        pass                                  # no reading to test: the count stands
    elif consistency:
        i = inconsistent_encoder(q, q_d, R, residual_window)
        if i < 0:
            residual_cycles[0] = 0
        else:
            residual_cycles[0] += 1
            if residual_cycles[0] >= residual_limit:
                return ENCODER_INCONSISTENT, i
            suspect = True
    else:
        residual_cycles[0] = 0
    worst = 0.0
    worst_i = -1
    if not suspect:
        for i in range(n):
            excess = abs(q_d[i] - q[i]) - (base + per_speed * abs(qdot_d[i]))
            if excess > worst:
                worst = excess
                worst_i = i
    if worst_i >= 0:
        return FOLLOWING_ERROR, worst_i
    for i in range(n):
        if saturated[i]:
            sat_cycles[i] += 1
        else:
            sat_cycles[i] = 0
        if sat_cycles[i] >= sat_limit:
            return FORCE_SATURATION, i
    return OK, -1


@_jit
def count_feedback(fresh, missing, limit):
    """SafetyMonitor.count_feedback: the 0-based drive with ``limit`` cycles in a row without a
    TPDO, else -1."""
    for i in range(fresh.shape[0]):
        if fresh[i]:
            missing[i] = 0
            continue
        missing[i] += 1
        if missing[i] >= limit:
            return i
    return -1


_F, _B, _I = nt.float64, nt.boolean, nt.int64
_IN1, _IN2 = nt.Array(_F, 1, "A", readonly=True), nt.Array(_F, 2, "A", readonly=True)
_INB = nt.Array(_B, 1, "A", readonly=True)
_W1, _W2, _WI, _WB = nt.Array(_F, 1, "C"), nt.Array(_F, 2, "C"), nt.Array(_I, 1, "C"), nt.Array(_B, 1, "C")

#: the kernels the objects call -> their one argument signature
SIGNATURES = {
    pd_step: (_IN1, _IN1, _IN1, _IN1, _IN2, _B, _F, _F, _F, _F, _F, _W2, _WB, _W1),
    l1_step: (_IN1, _IN1, _IN1, _IN1, _IN2, _IN2, _B, _IN1, _WI, _IN1, _WI, _W1, _WI, _W1,
              _W2, _W1, _W2, _W1, _IN2, _W2, _WB, _W1),
    velocity_update: (_IN1, _W1, _W1, _WI, _F, _F),
    joint_state: (_IN1, _IN1, _INB, _B, _B, _F, _I, _W1, _W1, _WB, _IN1, _IN1, _W1, _W1, _WI, _F, _F),
    safety_check: (_IN1, _IN1, _IN1, _IN1, _INB, _B, _B, _F, _F, _F, _F, _I, _WI, _IN2, _B, _B, _F, _WI,
                   _I),
    count_feedback: (_INB, _WI, _I),
}


def warm_up(n: int = 6, m: int = 4) -> float:
    """Compile (or load from the cache) every kernel of ``SIGNATURES`` and run each once on dummy
    data, so that no cycle compiles.  Returns the seconds it took."""
    t0 = time.perf_counter()
    for kernel, sig in SIGNATURES.items():
        if not kernel.signatures:
            kernel.compile(sig)
            kernel.disable_compile()     # calls convert their arguments to this signature
    z = np.zeros(n)
    zi = np.zeros(4, dtype=np.int64)
    sat = np.zeros(n, dtype=bool)
    out = np.zeros((5, n))
    R = np.eye(n)
    pd_step(z, z.copy(), z.copy(), z.copy(), R, True, 1.0, 1.0, 1.0, 1.0, 1.0, out, sat, z.copy())
    par = np.ones(N_L1_PAR)
    for mode, m_ in ((FF_NONE, m), (FF_PAPER, m), (FF_FRICTION, m + 2)):
        ipar = np.array([RT_WINDOW, 2, mode, 0], dtype=np.int64)
        tpar = np.zeros((5, m_))
        tpar[2] = tpar[4] = 1.0
        l1_step(z, z.copy(), z.copy(), z.copy(), np.zeros((n, m)), R, False, par, ipar, z.copy(),
                np.zeros(4, dtype=np.int64), np.zeros(1), np.zeros(3, dtype=np.int64), np.zeros(3),
                np.zeros((2, n)), z.copy(), np.zeros((3, n)), np.zeros(m_), tpar, out, sat,
                z.copy())
    velocity_update(z, z.copy(), z.copy(), zi, 1.0, 1.0)
    joint_state(z, z, sat, True, True, 1.0, 2, z.copy(), z.copy(), sat.copy(), z, z, z.copy(), z.copy(),
                zi.copy(), 1.0, 1.0)
    safety_check(z, z, z, z, sat, True, True, -1.0, 1.0, 1.0, 1.0, 1, np.zeros(n, dtype=np.int64), R, True,
                 False, 1.0, np.zeros(1, dtype=np.int64), 1)
    count_feedback(sat, np.zeros(n, dtype=np.int64), 3)
    return time.perf_counter() - t0
