"""PX4's multirotor mixer (controllers.px4_mixer.Px4Mixer.mix_with_status) as compiled kernels.

The one compiled port of the mixer: the compiled PX4-style baseline
(controllers.px4_pid_kernel) mixes with it, and so does the mock autopilot's
offboard actuator path (``mix4``). The same operations in the same order as
the class (PX4 v1.13, airmode disabled), so the outputs are bit for bit the
class's (tests/test_px4_mixer_kernel.py).

``table``: the mixer's rows, flat row-major (n, 4): (roll, pitch, yaw,
thrust scale) of output i at ``4 i`` (``mixer_table``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sim.exact_math import pmax, pmin
from sim.jit import kernel, refresh_cache_on_change

# numba freezes the constants a kernel takes from other files; a change there must recompile it (sim.jit).
refresh_cache_on_change(__file__, ("controllers/px4_mixer.py", "sim/exact_math.py"))

from .px4_mixer import _LOW_CLIP, _YAW_MAX_OUTPUT, Px4Mixer  # noqa: E402

# The bits of PX4's saturation_status ``value`` that mix_with_status returns (bit 0: valid).
SAT_VALID, SAT_MOTOR_POS, SAT_MOTOR_NEG = 1, 1 << 1, 1 << 2
SAT_ROLL_POS, SAT_ROLL_NEG, SAT_PITCH_POS, SAT_PITCH_NEG = 1 << 3, 1 << 4, 1 << 5, 1 << 6
SAT_YAW_POS, SAT_YAW_NEG, SAT_THRUST_POS = 1 << 7, 1 << 8, 1 << 9


def runs_on_kernel(mixer: Any) -> bool:
    """Does mix_with_status compute what ``mixer.mix_with_status`` does? Px4Mixer's own method only
    (not a subclass, not a wrapped or replaced method)."""
    fn = getattr(type(mixer), "mix_with_status", None)
    return (type(mixer) is Px4Mixer and getattr(fn, "__module__", None) == "controllers.px4_mixer"
            and getattr(fn, "__qualname__", None) == "Px4Mixer.mix_with_status")


def mixer_table(mixer: Px4Mixer) -> np.ndarray:
    """The kernels' ``table`` for ``mixer``: (4 n,) float64, (roll, pitch, yaw, thrust scale) per output."""
    return np.array([c for i in range(mixer.n)
                     for c in (mixer._roll[i], mixer._pitch[i], mixer._yaw[i], mixer._thr[i])], dtype=float)


@kernel
def _desaturation_gain(table: np.ndarray, col: int, out: np.ndarray, n: int, lo: float, hi: float
                       ) -> tuple[float, bool, bool]:
    """Px4Mixer._desaturation_gain over column col: (gain, motor_neg, motor_pos)."""
    k_min = 0.0
    k_max = 0.0
    neg = False
    pos = False
    for i in range(n):
        d = table[4 * i + col]
        if abs(d) < 1.1920929e-07:  # FLT_EPSILON: nothing this motor can do
            continue
        o = out[i]
        if o < lo:
            k = (lo - o) / d
            k_min = pmin(k_min, k)
            k_max = pmax(k_max, k)
            neg = True
        if o > hi:
            k = (hi - o) / d
            k_min = pmin(k_min, k)
            k_max = pmax(k_max, k)
            pos = True
    return k_min + k_max, neg, pos


@kernel
def _minimize_saturation(table: np.ndarray, col: int, out: np.ndarray, n: int, lo: float, hi: float,
                         reduce_only: bool) -> int:
    """Px4Mixer._minimize_saturation on out[:n]: the SAT_MOTOR_* bits raised."""
    k1, neg, pos = _desaturation_gain(table, col, out, n, lo, hi)
    if reduce_only and k1 > 0.0:
        return (SAT_MOTOR_NEG if neg else 0) | (SAT_MOTOR_POS if pos else 0)
    for i in range(n):
        out[i] += k1 * table[4 * i + col]
    # a second, half pass equilibrates when the outputs span more than [lo, hi]
    k2, neg2, pos2 = _desaturation_gain(table, col, out, n, lo, hi)
    k2 = 0.5 * k2
    for i in range(n):
        out[i] += k2 * table[4 * i + col]
    return (SAT_MOTOR_NEG if neg or neg2 else 0) | (SAT_MOTOR_POS if pos or pos2 else 0)


@kernel
def mix_with_status(table: np.ndarray, n: int, thrust_model_factor: float, out: np.ndarray, u: np.ndarray,
                    roll: float, pitch: float, yaw: float, thrust: float) -> int:
    """Px4Mixer.mix_with_status: u[:n] the outputs in [0, 1]; out (2 n,) scratch left holding the
    desaturated mix before the thrust model, then the linear mix of the clamped inputs (the class's
    ``changed`` is ``|out[i] - out[n + i]| > 1e-12 or not 0 <= out[n + i] <= 1``); returns PX4's
    saturation_status value (SAT_* bits)."""
    roll = -1.0 if roll < -1.0 else (1.0 if roll > 1.0 else roll)
    pitch = -1.0 if pitch < -1.0 else (1.0 if pitch > 1.0 else pitch)
    yaw = -1.0 if yaw < -1.0 else (1.0 if yaw > 1.0 else yaw)
    thrust = 0.0 if thrust < 0.0 else (1.0 if thrust > 1.0 else thrust)
    for i in range(n):
        o = 4 * i
        out[i] = roll * table[o] + pitch * table[o + 1] + thrust * table[o + 3]
        out[n + i] = out[i] + yaw * table[o + 2]
    # mix_airmode_disabled: thrust (reduce only), roll, pitch
    st = SAT_VALID
    st |= _minimize_saturation(table, 3, out, n, 0.0, 1.0, True)
    st |= _minimize_saturation(table, 0, out, n, 0.0, 1.0, False)
    st |= _minimize_saturation(table, 1, out, n, 0.0, 1.0, False)
    # mix_yaw: add yaw, yaw against [0, 1.15], thrust (reduce only)
    for i in range(n):
        out[i] += yaw * table[4 * i + 2]
    st |= _minimize_saturation(table, 2, out, n, 0.0, _YAW_MAX_OUTPUT, False)
    st |= _minimize_saturation(table, 3, out, n, 0.0, 1.0, True)
    f = thrust_model_factor
    for i in range(n):
        o = 4 * i
        x = out[i]
        if f > 0.0:  # thrust_to_output: PX4 inverts f u^2 + (1 - f) u
            a = (1.0 - f) / (2.0 * f)
            v = -a + math.sqrt(a * a + (x / f if x > 0.0 else 0.0))
        else:
            v = x
        v = 0.0 if v < 0.0 else (1.0 if v > 1.0 else v)
        u[i] = v
        if v < _LOW_CLIP:  # update_saturation_status(clipping_low_roll_pitch and _yaw)
            if table[o] > 0.0:
                st |= SAT_ROLL_NEG
            elif table[o] < 0.0:
                st |= SAT_ROLL_POS
            if table[o + 1] > 0.0:
                st |= SAT_PITCH_NEG
            elif table[o + 1] < 0.0:
                st |= SAT_PITCH_POS
            st |= SAT_THRUST_POS
            if table[o + 2] > 0.0:
                st |= SAT_YAW_NEG
            elif table[o + 2] < 0.0:
                st |= SAT_YAW_POS
    return st


# mix4's M: the table (16), THR_MDL_FAC, then scratch: out (8), u (4)
_M4_F, _M4_OUT, _M4_U, M4_SIZE = 16, 17, 25, 29


def mix4_arrays(mixer: Px4Mixer) -> np.ndarray | None:
    """mix4's M for ``mixer``; None when the kernel does not run it (not runs_on_kernel, not 4 outputs)."""
    if not runs_on_kernel(mixer) or mixer.n != 4:
        return None
    M = np.zeros(M4_SIZE)
    M[:16] = mixer_table(mixer)
    M[_M4_F] = mixer.thrust_model_factor
    return M


@kernel
def mix4(M: np.ndarray, roll: float, pitch: float, yaw: float, thrust: float
         ) -> tuple[float, float, float, float, float]:
    """mix_with_status's four outputs for M (mix4_arrays), and the largest difference between them and
    the linear mix ``table @ (roll, pitch, yaw, thrust)`` of the inputs as given (NaN carries): the
    mock autopilot's test of "PX4 desaturated what was asked"."""
    table = M[:16]
    u = M[_M4_U:_M4_U + 4]
    mix_with_status(table, 4, M[_M4_F], M[_M4_OUT:_M4_OUT + 8], u, roll, pitch, yaw, thrust)
    dmax = 0.0
    for i in range(4):
        o = 4 * i
        e = abs(u[i] - (roll * table[o] + pitch * table[o + 1] + yaw * table[o + 2] + thrust * table[o + 3]))
        if not e <= dmax:
            dmax = e
    return u[0], u[1], u[2], u[3], dmax
