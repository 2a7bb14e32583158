"""Oracle: the smooth projection operator of L1 adaptive control (Hovakimyan and Cao), per
component, in numpy (the kernels' ``smooth_projection`` and ``projected_euler`` are held to it).

For an estimate component x with bound b (the paper bounds the infinity norm, so each component has
its own convex set |x| <= b) the convex function is

    f(x) = ((eps + 1) x^2 - b^2) / (eps b^2)

which is 0 at |x| = b / sqrt(1 + eps) and 1 at |x| = b.  Proj(x, y) = y (1 - f) when f > 0 and y
points outward (x y > 0), else y: inside the boundary layer the outward part of the update fades
to zero at the bound, so in continuous time |x| never exceeds b.  In discrete time each Euler step is
followed by a clip to [-b, b].

eps (not in the paper) sets the boundary layer's width: 0.1 (the default of ``projection_epsilon``)
lets an estimate move freely up to 95.3 % of its bound, and a narrower layer makes the operator
steeper and the discrete update harsher at the edge.
"""

from __future__ import annotations

import numpy as np


def smooth_projection(x: np.ndarray, y: np.ndarray, bound, eps: float) -> np.ndarray:
    """Proj(x, y) per component (x, y, bound broadcast together)."""
    b2 = np.square(bound)
    f = ((eps + 1.0) * x * x - b2) / (eps * b2)
    return np.where((f > 0.0) & (x * y > 0.0), y * (1.0 - f), y)


def projected_euler_step(x: np.ndarray, y: np.ndarray, dt: float, bound, eps: float) -> np.ndarray:
    """x + dt Proj(x, y), clipped to [-bound, bound] (in place on x; returns x)."""
    x += dt * smooth_projection(x, y, bound, eps)
    np.clip(x, -bound, bound, out=x)
    return x
