"""Compiled (numba) step of :class:`sim_plant.dynamics.RobotPlant` for the rail-and-arm layout.

The same formulas, in the same order, as ``RobotPlant._stage``/``_integrate_fast`` (the reference),
on two preallocated float arrays: the state ``S`` (updated in place; ``RobotPlant`` exposes views
of it as ``X``, ``Xdot``, ``q``, ...) and the parameters ``P`` (geometry, masses, effect
constants).  One call per plant step, nothing allocated inside.  Layout: :func:`layout`.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# parameter slots after the per-joint blocks (see layout)
_CV, _FC, _IVC, _AR, _KR, _KB, _DB, _FBMAX, _LAG, _E1, _E2, _H, _SUB, _QUANT, _QN, _RES, _EQUANT = range(17)
N_SCALARS = 17


def layout(n: int) -> dict[str, slice]:
    """Slices of S and P for n joints."""
    s = {"X": slice(0, 4), "V": slice(4, 8)}
    k = 8
    for name in ("F", "q", "qd", "cmd", "bpos", "braked", "f1", "f2", "meas"):
        s[name] = slice(k, k + n)
        k += n
    s["S_size"] = slice(0, k)
    p = {"joints": slice(0, 7 * n), "ma": slice(7 * n, 8 * n), "mp": slice(8 * n, 8 * n + 4),
         "g": slice(8 * n + 4, 8 * n + 8), "offsets": slice(8 * n + 8, 9 * n + 8),
         "scalars": slice(9 * n + 8, 9 * n + 8 + N_SCALARS)}
    p["P_size"] = slice(0, 9 * n + 8 + N_SCALARS)
    return {"S": s, "P": p}


@numba.njit(cache=True, inline="always", error_model="numpy")
def _arm(P, j, c, s, x, y, z):
    """The inverse kinematics of joint j's arm at pose (x, y, z, theta = atan2(s, c)):
    (rbx, rby, dy, dz, dx) with q = x + rbx - dx (RailArmsModel; NaN past the arm's reach)."""
    bx, by, bz, ry, rz, L2, br = P[j], P[j + 1], P[j + 2], P[j + 3], P[j + 4], P[j + 5], P[j + 6]
    rbx = c * bx - s * by
    rby = s * bx + c * by
    dy = (y - ry) + rby
    dz = (z - rz) + bz
    rad = L2 - dy * dy - dz * dz
    dx = br * (math.sqrt(rad) if rad >= 0.0 else math.nan)
    return rbx, rby, dy, dz, dx


@numba.njit(cache=True, inline="always", error_model="numpy")
def _stage(x, y, z, th, v0, v1, v2, v3, S, fo, P, n, anyb):
    """Xddot for pose (x..th), velocity (v0..v3) and motor forces S[fo:fo+n]."""
    c, s = math.cos(th), math.sin(th)
    sc = 9 * n + 8
    cv, fc, ivc, ar, kr = P[sc + _CV], P[sc + _FC], P[sc + _IVC], P[sc + _AR], P[sc + _KR]
    kb, db, fbmax = P[sc + _KB], P[sc + _DB], P[sc + _FBMAX]
    bo = 8 + 4 * n      # bpos
    fb_o = 8 + 5 * n    # braked flags
    w00 = w01 = w02 = w03 = w11 = w12 = w13 = w22 = w23 = w33 = 0.0
    r0 = r1 = r2 = r3 = 0.0
    for i in range(n):
        ma = P[7 * n + i]
        rbx, rby, dy, dz, dx = _arm(P, 7 * i, c, s, x, y, z)
        q = x + rbx - dx
        w3 = dy * rbx - dx * rby
        inv = 1.0 / dx
        j1 = dy * inv
        j2 = dz * inv
        j3 = w3 * inv
        qd = v0 + j1 * v1 + j2 * v2 + j3 * v3
        ddx = v0 - rby * v3 - qd
        ddy = v1 + rbx * v3
        wd3 = ddx * -rby + ddy * rbx - (dx * rbx + dy * rby) * v3
        wdX = ddx * v0 + ddy * v1 + v2 * v2 + wd3 * v3
        wX = dx * v0 + dy * v1 + dz * v2 + w3 * v3
        jdx = (wdX - wX * ddx * inv) * inv
        f = S[fo + i]
        if cv:
            f -= cv * qd
        if fc:
            f -= fc * math.tanh(qd * ivc)
        if ar:
            f += ar * math.sin(kr * q)
        if anyb and S[fb_o + i] != 0.0:
            fb = -kb * (q - S[bo + i]) - db * qd
            fbm = fbmax * S[fb_o + i]
            f += fbm if fb > fbm else (-fbm if fb < -fbm else fb)
        g = f - ma * jdx
        r0 += g
        r1 += j1 * g
        r2 += j2 * g
        r3 += j3 * g
        m1, m2, m3 = ma * j1, ma * j2, ma * j3
        w00 += ma
        w01 += m1
        w02 += m2
        w03 += m3
        w11 += m1 * j1
        w12 += m1 * j2
        w13 += m1 * j3
        w22 += m2 * j2
        w23 += m2 * j3
        w33 += m3 * j3
    mo = 8 * n
    mp0, mp1, mp2, mp3 = P[mo], P[mo + 1], P[mo + 2], P[mo + 3]
    w00 += mp0
    w11 += mp1
    w22 += mp2
    w33 += mp3
    g0, g1, g2, g3 = P[mo + 4], P[mo + 5], P[mo + 6], P[mo + 7]
    r0 += mp2 * g0
    r1 += mp2 * g1
    r2 += mp2 * g2
    r3 += mp2 * g3
    sqrt = math.sqrt
    l00 = sqrt(w00)
    l10 = w01 / l00
    l20 = w02 / l00
    l30 = w03 / l00
    l11 = sqrt(w11 - l10 * l10)
    l21 = (w12 - l20 * l10) / l11
    l31 = (w13 - l30 * l10) / l11
    l22 = sqrt(w22 - l20 * l20 - l21 * l21)
    l32 = (w23 - l30 * l20 - l31 * l21) / l22
    l33 = sqrt(w33 - l30 * l30 - l31 * l31 - l32 * l32)
    y0 = r0 / l00
    y1 = (r1 - l10 * y0) / l11
    y2 = (r2 - l20 * y0 - l21 * y1) / l22
    y3 = (r3 - l30 * y0 - l31 * y1 - l32 * y2) / l33
    a3 = y3 / l33
    a2 = (y2 - l32 * a3) / l22
    a1 = (y1 - l21 * a2 - l31 * a3) / l11
    a0 = (y0 - l10 * a1 - l20 * a2 - l30 * a3) / l00
    return a0, a1, a2, a3


@numba.njit(cache=True, inline="always", error_model="numpy")
def _joint_state(S, P, n):
    """q and qdot (S's q, qd blocks) from X, Xdot."""
    x, y, z, th = S[0], S[1], S[2], S[3]
    v0, v1, v2, v3 = S[4], S[5], S[6], S[7]
    c, s = math.cos(th), math.sin(th)
    qo, qdo = 8 + n, 8 + 2 * n
    for i in range(n):
        rbx, rby, dy, dz, dx = _arm(P, 7 * i, c, s, x, y, z)
        inv = 1.0 / dx
        S[qo + i] = x + rbx - dx
        S[qdo + i] = v0 + dy * inv * v1 + dz * inv * v2 + (dy * rbx - dx * rby) * inv * v3


@numba.njit(cache=True, error_model="numpy")
def joint_state(S, P, n):
    """q and qdot of the current X, Xdot into S."""
    _joint_state(S, P, n)


@numba.njit(cache=True, error_model="numpy")
def step(S, P, force, brakes, n):
    """One plant step in place: brakes (0/1 per joint, engage at the current q), command
    quantisation, ``substeps`` RK4 steps with the exact current-loop lag, then q and qdot.
    Returns True when X and Xdot are finite."""
    sc = 9 * n + 8
    Fo, qo, cmo, bo, bfo, f1o, f2o = 8, 8 + n, 8 + 3 * n, 8 + 4 * n, 8 + 5 * n, 8 + 6 * n, 8 + 7 * n
    anyb = False
    quant, qn = P[sc + _QUANT] != 0.0, P[sc + _QN]
    for i in range(n):
        u = force[i]
        if brakes[i]:
            if S[bfo + i] == 0.0:          # engages now (a value above 1 is a jam: RobotPlant.jam)
                S[bo + i] = S[qo + i]
                S[bfo + i] = 1.0
            u = 0.0
            anyb = True
        else:
            S[bfo + i] = 0.0
            S[bo + i] = math.nan
        if quant:
            u = np.rint(u / qn) * qn
        S[cmo + i] = u
    lag = P[sc + _LAG] != 0.0
    e1, e2, h = P[sc + _E1], P[sc + _E2], P[sc + _H]
    hh, h6 = 0.5 * h, h / 6.0
    x, y, z, th = S[0], S[1], S[2], S[3]
    v0, v1, v2, v3 = S[4], S[5], S[6], S[7]
    for _ in range(int(P[sc + _SUB])):
        if lag:
            for i in range(n):
                ui = S[cmo + i]
                fi = S[Fo + i]
                S[f1o + i] = ui + (fi - ui) * e1
                S[f2o + i] = ui + (fi - ui) * e2
            a10, a11, a12, a13 = _stage(x, y, z, th, v0, v1, v2, v3, S, Fo, P, n, anyb)
            o1, o2 = f1o, f2o
        else:
            a10, a11, a12, a13 = _stage(x, y, z, th, v0, v1, v2, v3, S, cmo, P, n, anyb)
            o1 = o2 = cmo
        k20, k21, k22, k23 = v0 + hh * a10, v1 + hh * a11, v2 + hh * a12, v3 + hh * a13
        a20, a21, a22, a23 = _stage(x + hh * v0, y + hh * v1, z + hh * v2, th + hh * v3,
                                    k20, k21, k22, k23, S, o1, P, n, anyb)
        k30, k31, k32, k33 = v0 + hh * a20, v1 + hh * a21, v2 + hh * a22, v3 + hh * a23
        a30, a31, a32, a33 = _stage(x + hh * k20, y + hh * k21, z + hh * k22, th + hh * k23,
                                    k30, k31, k32, k33, S, o1, P, n, anyb)
        k40, k41, k42, k43 = v0 + h * a30, v1 + h * a31, v2 + h * a32, v3 + h * a33
        a40, a41, a42, a43 = _stage(x + h * k30, y + h * k31, z + h * k32, th + h * k33,
                                    k40, k41, k42, k43, S, o2, P, n, anyb)
        x = x + h6 * (v0 + 2.0 * k20 + 2.0 * k30 + k40)
        y = y + h6 * (v1 + 2.0 * k21 + 2.0 * k31 + k41)
        z = z + h6 * (v2 + 2.0 * k22 + 2.0 * k32 + k42)
        th = th + h6 * (v3 + 2.0 * k23 + 2.0 * k33 + k43)
        v0n = v0 + h6 * (a10 + 2.0 * a20 + 2.0 * a30 + a40)
        v1n = v1 + h6 * (a11 + 2.0 * a21 + 2.0 * a31 + a41)
        v2n = v2 + h6 * (a12 + 2.0 * a22 + 2.0 * a32 + a42)
        v3n = v3 + h6 * (a13 + 2.0 * a23 + 2.0 * a33 + a43)
        v0, v1, v2, v3 = v0n, v1n, v2n, v3n
        for i in range(n):
            S[Fo + i] = S[o2 + i]
    S[0], S[1], S[2], S[3] = x, y, z, th
    S[4], S[5], S[6], S[7] = v0, v1, v2, v3
    _joint_state(S, P, n)
    return (math.isfinite(x) and math.isfinite(y) and math.isfinite(z) and math.isfinite(th)
            and math.isfinite(v0) and math.isfinite(v1) and math.isfinite(v2) and math.isfinite(v3))


@numba.njit(cache=True, error_model="numpy")
def measure(q, S, P, n):
    """Encoder reading without noise into S's meas block: q + offset, quantised when enabled.
    Returns True when every reading is finite."""
    sc = 9 * n + 8
    oo, mo = 8 * n + 8, 8 + 8 * n
    res = P[sc + _RES]
    quant = P[sc + _EQUANT] != 0.0
    ok = True
    for i in range(n):
        m = q[i] + P[oo + i]
        if quant:
            m = np.rint(m / res) * res
        S[mo + i] = m
        if not math.isfinite(m):
            ok = False
    return ok


def warm_up(n: int = 6) -> None:
    """Compile (or load from numba's cache) every kernel, on throw-away arrays."""
    lay = layout(n)
    S = np.zeros(lay["S"]["S_size"].stop)
    P = np.zeros(lay["P"]["P_size"].stop)
    P[lay["P"]["joints"]] = np.tile([0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0], n)
    P[lay["P"]["ma"]] = 1.0
    P[lay["P"]["mp"]] = 1.0
    sc = lay["P"]["scalars"].start
    P[sc + _H], P[sc + _SUB], P[sc + _QN], P[sc + _RES] = 1e-4, 1.0, 1.0, 1.0
    step(S, P, np.zeros(n), np.zeros(n, dtype=np.bool_), n)
    joint_state(S, P, n)
    measure(S[lay["S"]["q"]], S, P, n)
