"""The constants the cycle's kernels share with the Python that calls them, in one place.

This module imports nothing heavy (no numba): ``arrowd.safety`` and ``arrowd.loop.cycle`` read the
safety codes at their import, before a numba cache directory is configured
(``arrowd.control.jit``), and the kernels (``arrowd.control.kernels``, ``arrowd.loop.steady``)
import them from here.
"""

#: ``kernels.safety_check``'s codes (with the 0-based drive it names): no fault, then each fault
OK, NON_FINITE, JOINT_LIMIT, FOLLOWING_ERROR, FORCE_SATURATION, ENCODER_INCONSISTENT = 0, 1, 2, 3, 4, 5

#: a joint with (I - R)_ii at or below this has no redundancy (R = I while homing): not checked
MIN_REDUNDANCY = 1e-9

#: ||r_t||_Linf modes of the L1 step (``l1_step``'s ipar[0]), by their config name
RT_CURRENT, RT_RUNNING_MAX, RT_WINDOW = 0, 1, 2
RT_MODES = {"current": RT_CURRENT, "running_max": RT_RUNNING_MAX, "window": RT_WINDOW}

#: the L1 step's feedforward modes (ipar[2]): none (L1), eq. 19's regressor, with friction columns
FF_NONE, FF_PAPER, FF_FRICTION = 0, 1, 2

#: the kind of controller a kernel context steps: the PD step or the L1 step
KIND_PD, KIND_L1 = 0, 1

#: the L1 step's float parameters (``l1_step``'s ``par``), by index
(PAR_LAM, PAR_AM, PAR_K, PAR_EPS, PAR_THETA_B, PAR_SIGMA_B, PAR_PRED_A, PAR_PRED_B, PAR_B0, PAR_B1,
 PAR_B2, PAR_A1, PAR_A2, PAR_DT, PAR_UNIT, PAR_LIM, PAR_SMOOTHING, N_L1_PAR) = range(18)
