"""The simulator program's plant on compiled kernels: one numba call per HIL step.

How it works. ``quadlink sim`` steps a ``sim.simulator.Simulator`` by one HIL
step per autopilot answer; in Python that step (4 physics steps against PX4:
wind, drag, 32 ESC ticks of the law and the motors, the rigid body, the
sensors) was most of the program's time per step (docs/px4.md).
``CompiledPlant`` wraps the same Simulator, packs its plant
(bridge.compiled_plant.PackedPlant, the arrays the in-process compiled loop
flies too) and runs a whole ``advance`` in one ``plant_advance`` call: armed or disarmed ESCs, open loop or speed loop, and
the take-off wind clock (``sim_server.TakeoffClockWind``: calm air until the
first armed thrust, then ``wind(t - t0)``), bit-identical to the Python path.

The Simulator object keeps everything else: ``set_actuators`` (validation,
idle, the law's reset when disarmed), the parameters, the ESC law object. Its
``truth`` arrays are made views of the kernel's state, so reading the truth
costs nothing after a step (the scalars are set after each ``advance``). The
sensors come out as the kernel's flat sample block (``sensor_block``, the
layout of sim.sensors_kernel's ``out`` with the counts summed over the call)
instead of typed samples; ``HilSimulatorCore`` reads either.

What it does not cover (a wind model or an ESC law without a kernel, numba
off): ``compiled_plant(sim)`` returns None and the caller keeps the Python
Simulator.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sim.jit import JIT_ENABLED

from ..compiled_plant import MOT_CURRENT_REF, MOT_OMEGA_REF, MOT_U, PackedPlant, plant_advance

if JIT_ENABLED:
    from sim import plant_kernel as PK
    from sim.motor import F_CURRENT_LIMITED, F_VOLTAGE_CLIPPED, M_CURRENT, M_SPEED, M_VOLTAGE
    from sim.sensors_kernel import O_N_GPS, O_N_IMU

__all__ = ["CompiledPlant", "compiled_plant", "direct_entry"]


class CompiledPlant:
    """A Simulator whose ``advance`` runs on compiled kernels (module docstring); same interface.

    ``sensor_block()`` replaces ``sensor_samples()`` for the HIL core: the (OUT_SIZE,) block of the
    newest sample of each sensor with, in its first 4 entries, how many of each the last advances
    produced (0: that sensor's values are older). ``sensor_samples()`` still answers (an empty list):
    the samples are not built as objects.
    """

    def __init__(self, sim: Any) -> None:
        if not JIT_ENABLED:
            raise NotImplementedError("numba is off (QUADLINK_NO_JIT=1 or numba missing)")
        from .sim_server import TakeoffClockWind

        self.sim = sim
        wind = sim.wind
        self._start_us: Callable[[], int | None] | None = None  # asked until it answers (then _t0)
        self._t0 = 0  # the wind clock's origin: 0, or the take-off once known
        if isinstance(wind, TakeoffClockWind):
            self._start_us = wind._start_us
            wind = wind.inner
        self.packed = P = PackedPlant(sim, wind)
        self.X, self.M, self.F, self.MOT, self.bat, self.eul = P.X, P.M, P.F, P.MOT, P.bat, P.eul
        self._phys_us = sim.physics_period_us
        self._t_us = sim.t_us
        self._crashed = bool(sim._crashed)
        # The truth's arrays become views of the kernel's state (read after a step at no cost).
        tr = sim.truth
        X, M, F = self.X, self.M, self.F
        tr.position_m = X[PK.X_STATE:PK.X_STATE + 3]
        tr.velocity_m_s = X[PK.X_STATE + 3:PK.X_STATE + 6]
        tr.quaternion = X[PK.X_STATE + 6:PK.X_STATE + 10]
        tr.body_rates_rad_s = X[PK.X_STATE + 10:PK.X_STATE + 13]
        tr.acceleration_m_s2 = X[PK.X_DERIV + 3:PK.X_DERIV + 6]
        tr.angular_acceleration_rad_s2 = X[PK.X_DERIV + 10:PK.X_DERIV + 13]
        tr.wind_velocity_m_s = X[PK.X_WIND:PK.X_WIND + 3]
        tr.aero_force_N = X[PK.X_FAERO:PK.X_FAERO + 3]
        tr.aero_torque_N_m = X[PK.X_TAERO:PK.X_TAERO + 3]
        tr.rotor_speed_rad_s = M[M_SPEED]
        tr.motor_current_A = M[M_CURRENT]
        tr.motor_voltage_V = M[M_VOLTAGE]
        tr.voltage_saturated = F[F_VOLTAGE_CLIPPED]
        tr.current_saturated = F[F_CURRENT_LIMITED]
        if sim._speed_loop:  # open loop keeps the Simulator's NaN references
            tr.omega_ref_rad_s = self.MOT[MOT_OMEGA_REF]
            tr.current_ref_A = self.MOT[MOT_CURRENT_REF]
        self.eul[:] = tr.euler_rad
        tr.euler_rad = self.eul
        self.truth = tr
        self._args = P.args()
        self._call(0, -1)  # compile, or load numba's disk cache, now (not in the first HIL step)
        # then the compiled overload itself, without numba's dispatch on 36 arguments' types each step
        self._advance = direct_entry(plant_advance, (0, -1, 0, *self._args))
        self._i_thrust, self._i_landed, self._i_crashed = PK.X_THRUST, PK.X_LANDED, PK.X_CRASHED
        self._mu = self.MOT[MOT_U]  # the kernel's ESC inputs (a view)

    # ------------------------------------------------------------------ the Simulator's interface
    @property
    def t_us(self) -> int:
        return self._t_us

    @property
    def physics_period_us(self) -> int:
        return self._phys_us

    @property
    def n(self) -> int:
        return self.sim.n

    @property
    def sensors(self) -> Any:
        return self.sim.sensors

    @property
    def esc_law(self) -> Any:
        return self.sim.esc_law

    @property
    def config(self) -> Any:
        return self.sim.config

    def set_actuators(self, u: Any, armed: bool = True) -> None:
        """``Simulator.set_actuators`` (clamping, idle, the law's reset on disarming), then into the kernel's inputs."""
        sim = self.sim
        sim.set_actuators(u, armed)
        mu = self._mu
        su = sim._u
        for k in range(len(su)):
            mu[k] = su[k]

    def advance(self, duration_us: int) -> None:
        """``Simulator.advance``: whole physics steps, in one compiled call."""
        phys = self._phys_us
        if duration_us % phys:
            raise ValueError(f"advance({duration_us}) is not a multiple of the physics period {phys} us")
        start = self._start_us
        if start is None:
            t0 = self._t0
        else:
            s = start()
            if s is None:
                t0 = -1
            else:  # the take-off, once known, stays (TakeoffClockWind keeps its t0 the same way)
                t0 = self._t0 = int(s)
                self._start_us = None
        self.ensure_noise(duration_us)
        self._advance(duration_us, t0, 1 if self.sim._armed else 0, *self._args)
        self._t_us += duration_us
        self._sync_truth()

    def ensure_noise(self, duration_us: int) -> None:
        """Enough pre-drawn noise for an advance of ``duration_us`` (drawn as the advance itself would)."""
        if self.packed.ensure_noise(duration_us // self._phys_us):
            self._args = self.packed.args()
            # new noise buffers: the overload is looked up again for their types (the dispatcher if none)
            self._advance = direct_entry(plant_advance, (0, -1, 0, *self._args))

    def _sync_truth(self) -> None:
        """The truth's scalars after the kernel advanced to ``_t_us`` (also after sim_fast's steps)."""
        X, tr = self.X, self.truth
        tr.t_us = self._t_us
        tr.battery_voltage_V, tr.battery_current_A = self.bat.tolist()[:2]
        tr.thrust_N = float(X[self._i_thrust])
        tr.landed = X[self._i_landed] != 0.0
        if not self._crashed and X[self._i_crashed] != 0.0:
            self._crashed = True
            tr.crashed = True
            tr.crash_reason = PK.crash_reason(X, self.sim)

    def _call(self, duration_us: int, t0: int) -> None:
        plant_advance(duration_us, t0, 1 if self.sim._armed else 0, *self._args)

    def sensor_block(self) -> np.ndarray:
        """The newest sample of each sensor (sim.sensors_kernel's ``out`` layout) with, in entries 0..3, the
        counts of imu, baro, mag, gps samples since the last call; the counts are then reset."""
        P = self.packed
        out = P.sout
        out[O_N_IMU:O_N_GPS + 1] = P.acc
        P.acc[:] = 0.0
        return out

    def sensor_samples(self) -> list:
        return []


def direct_entry(dispatcher: Any, args: tuple) -> Any:
    """The compiled overload of numba ``dispatcher`` for ``args``' types, as a plain callable: the call then
    skips numba's dispatch on the arguments' types (~1 us for plant_advance's 36). For a call site whose
    arguments keep their types (the same arrays, or arrays of the same dtype and layout, and ints); the
    dispatcher itself when it has no such overload yet (or numba is off)."""
    if not JIT_ENABLED:
        return dispatcher
    import numba

    try:
        return dispatcher.overloads[tuple(numba.typeof(a) for a in args)].entry_point
    except (KeyError, AttributeError, ValueError):
        return dispatcher


def compiled_plant(sim: Any) -> CompiledPlant | None:
    """``CompiledPlant(sim)``, or None when the kernels do not cover this simulator (the caller keeps it)."""
    if not JIT_ENABLED:
        return None
    try:
        return CompiledPlant(sim)
    except (NotImplementedError, TypeError, ValueError) as exc:
        import sys

        sys.stderr.write(f"quadlink sim: physics in Python (the compiled plant does not cover this: {exc})\n")
        return None
