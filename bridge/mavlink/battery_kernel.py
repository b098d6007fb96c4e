"""The mock autopilot's consumed charge: one formula for its Python step, its compiled step and its loop.

PX4's battery status integrates the current the ESCs report over the vehicle
time between steps; a gap longer than ``MAX_GAP_US`` (a pause, a reconnect, a
clock jump) is not integrated, as a stale current would say nothing of it.
"""

from __future__ import annotations

from sim.jit import kernel

__all__ = ["MAX_GAP_US", "consumed_mah"]

MAX_GAP_US = 100_000


@kernel
def consumed_mah(mah, amps, t_us, last_t_us):
    """The charge consumed [mAh] after the step at ``t_us``: ``mah`` plus ``amps`` over the vehicle time since
    the previous step at ``last_t_us`` (< 0: none yet) when that is within MAX_GAP_US (A * s / 3.6 = mAh)."""
    if last_t_us >= 0 and 0 < t_us - last_t_us <= MAX_GAP_US:
        return mah + amps * (t_us - last_t_us) * 1e-6 / 3.6
    return mah
