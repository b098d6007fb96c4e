"""The simulator program's plant on compiled kernels: one numba call per HIL step.

How it works. ``quadlink sim`` steps a ``sim.simulator.Simulator`` by one HIL
step per autopilot answer. In Python that step (4 physics steps against PX4:
wind, drag, 32 ESC ticks of the law and the motors, the rigid body, the
sensors) cost ~300 us of the ~370 us the simulator program spent per step
(measured: /tmp harness of the lean-step work, docs/px4.md). ``CompiledPlant``
wraps the same Simulator, packs its state into the flat arrays of the
existing kernels (sim.plant_kernel, sim.wind_kernel, sim.sensors_kernel,
sim.motor's ESC tick, controllers.motor_loop's law kernel: the kernels
bridge.compiled_loop flies, bit-identical to the Python path) and runs a
whole ``advance`` in ``_hil_advance``, which sequences them as
``Simulator._physics_step`` does, including what the compiled loop leaves
out: disarmed ESCs (freewheel or brake, the law not run), open-loop ESCs and
the take-off wind clock (``sim_server.TakeoffClockWind``: calm air until the
first armed thrust, then ``wind(t - t0)``).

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

from sim.jit import JIT_ENABLED, kernel, refresh_cache_on_change

__all__ = ["CompiledPlant", "compiled_plant"]

if JIT_ENABLED:
    from controllers.motor_loop import _S_CREF, _compiled_law_kernel
    from sim import plant_kernel as PK
    from sim.motor import (DISARMED_OUTPUT, ESC_DRIVE, F_CURRENT_LIMITED, F_VOLTAGE_CLIPPED, M_CURRENT,
                           M_SPEED, M_SUM_W, M_SUM_W2, M_VOLTAGE, compiled_esc_tick, esc_tick_params)
    from sim.noise import NoiseBuffer
    from sim.sensors_kernel import O_N_GPS, O_N_IMU, OUT_SIZE, pack_sensors, sensor_draws_per_call, sensors_update
    from sim.wind_kernel import aero_drag, pack_aero, pack_wind, wind_draws_per_call, wind_velocity

    # (paths from this file's grandparent, bridge/: refresh_cache_on_change expects a top-level package file)
    refresh_cache_on_change(__file__, ("../controllers/motor_loop.py", "../sim/plant_kernel.py", "../sim/motor.py",
                                       "../sim/sensors_kernel.py", "../sim/wind_kernel.py"))
    _esc_tick = compiled_esc_tick()
    _law = _compiled_law_kernel()
    _X_T_US, _X_STATE, _X_DERIV = PK.X_T_US, PK.X_STATE, PK.X_DERIV
    _X_WIND, _X_FAERO, _X_TAERO, _X_CRASHED = PK.X_WIND, PK.X_FAERO, PK.X_TAERO, PK.X_CRASHED
    _X_VBAT, _X_IBAT = PK.X_VBAT, PK.X_IBAT
    _quat_to_rotation, _quat_to_euler, _rigid_body_step = PK.quat_to_rotation, PK.quat_to_euler, PK.rigid_body_step
else:  # pragma: no cover - the Python Simulator is used instead
    _S_CREF = 0

# CFG: the plant's constants for _hil_advance.
G_N, G_PHYS_US, G_N_SUB, G_DT_ESC, G_SPEED_LOOP, G_OMEGA_MAX, G_SENSORS = range(7)
G_SIZE = 7
# MOT rows: ESC inputs u, speed reference, current reference (the compiled loop's layout).
MOT_U, MOT_OMEGA_REF, MOT_CURRENT_REF = 0, 1, 2
# acc: samples of each sensor produced over one advance (imu, baro, mag, gps), as sout's counts.
_N_ACC = 4


def _hil_advance(duration_us, t0_us, armed, G, PL, X, MOT, M, F, bat, prm, prm_off, lawP, lawS, lawB, W, WS,
                 wnoise, wcur, A, C, SS, snoise, scur, sout, acc, eul, K, y, R9, d6, wv3, V_cmd, w_start):
    """``Simulator.advance(duration_us)`` in one call (Simulator._physics_step, armed or not).

    ``t0_us``: the wind clock's origin (< 0: calm air, the take-off has not happened). ``armed``: the
    ESCs drive (1) or are disarmed (0: no law, ``prm_off``'s freewheel or brake). The sensors' latest
    samples accumulate in ``sout`` and their counts in ``acc``; the Euler angles of the final attitude
    go to ``eul``.
    """
    n = int(G[G_N])
    phys = int(G[G_PHYS_US])
    n_sub = int(G[G_N_SUB])
    dt = G[G_DT_ESC]
    speed_loop = G[G_SPEED_LOOP] != 0.0
    x = X[_X_STATE:_X_STATE + 13]
    w_row = M[M_SPEED]
    i_row = M[M_CURRENT]
    for _ in range(duration_us // phys):
        if X[_X_CRASHED] != 0.0:
            X[_X_T_US] = int(X[_X_T_US]) + phys
            continue
        t_us = int(X[_X_T_US])
        # wind and drag, held over the step (TakeoffClockWind: calm before t0, then wind(t - t0))
        if t0_us < 0 or t_us < t0_us:
            wv3[0] = 0.0
            wv3[1] = 0.0
            wv3[2] = 0.0
        else:
            wind_velocity(W, WS, t_us - t0_us, x[0], x[1], x[2], wnoise, wcur, wv3)
        _quat_to_rotation(x[6], x[7], x[8], x[9], R9)
        aero_drag(A, x[3], x[4], x[5], R9, wv3[0], wv3[1], wv3[2], d6)
        for j in range(3):
            X[_X_WIND + j] = wv3[j]
            X[_X_FAERO + j] = d6[j]
            X[_X_TAERO + j] = d6[3 + j]
        for k in range(n):
            w_start[k] = w_row[k]
            M[M_SUM_W2, k] = 0.0
            M[M_SUM_W, k] = 0.0
        vbat = bat[0]
        if armed == 0:
            for k in range(n):
                V_cmd[k] = 0.0
            for _s in range(n_sub):
                _esc_tick(V_cmd, M, F, prm_off, bat)
        elif speed_loop:
            wr = MOT[MOT_OMEGA_REF]
            om = G[G_OMEGA_MAX]
            for k in range(n):
                wr[k] = MOT[MOT_U, k] * om
            for _s in range(n_sub):
                _law(lawP, lawS, lawB, wr, w_row, i_row, vbat, dt, V_cmd)
                vbat = _esc_tick(V_cmd, M, F, prm, bat)
            for k in range(n):
                MOT[MOT_CURRENT_REF, k] = lawS[_S_CREF, k]
        else:  # open loop: the duty times the battery voltage of each tick
            for _s in range(n_sub):
                for k in range(n):
                    V_cmd[k] = MOT[MOT_U, k] * bat[0]
                vbat = _esc_tick(V_cmd, M, F, prm, bat)
        X[_X_VBAT] = bat[0]
        X[_X_IBAT] = bat[1]
        _rigid_body_step(X, PL, n, M[M_SUM_W2], M[M_SUM_W], w_row, w_start, K, y)
        t_new = t_us + phys
        X[_X_T_US] = t_new
        if G[G_SENSORS] != 0.0:
            d = X[_X_DERIV:_X_DERIV + 13]
            sensors_update(C, SS, t_new, x[0:3], x[3:6], x[6:10], x[10:13], d[3:6], snoise, scur, sout)
            for j in range(_N_ACC):
                acc[j] += sout[j]
    _quat_to_euler(x[6], x[7], x[8], x[9], eul, 0)


if JIT_ENABLED:
    _hil_advance = kernel(_hil_advance)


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
        from sim.sensors import SensorSuite  # noqa: F401  (the kernels' types)
        from .sim_server import TakeoffClockWind

        self.sim = sim
        n = sim.n
        esc = sim.esc_law
        speed_loop = sim._speed_loop
        if speed_loop and (esc is None or getattr(esc, "compiled_step", lambda _dt: None)(sim._dt_esc) is None):
            raise NotImplementedError("the ESC law has no compiled kernel")
        if speed_loop and getattr(esc, "n", n) != n:
            raise NotImplementedError("ESC law motor count differs from the airframe's")
        if sim.t_us != 0:
            raise NotImplementedError("pack right after reset (the noise streams must not have drawn)")
        wind = sim.wind
        self._start_us: Callable[[], int | None] | None = None
        if isinstance(wind, TakeoffClockWind):
            self._start_us = wind._start_us
            wind = wind.inner
        self.W, self.WS, wkind = pack_wind(wind, (sim.physics_period_us,))
        self.A = pack_aero(sim.aero)
        self.wnoise = NoiseBuffer(sim.rng, wkind or "uniform")
        self.w_draws = wind_draws_per_call(self.W) if wkind else 0
        if sim.sensors is not None:
            self.C, self.SS = pack_sensors(sim.sensors)
            self.snoise = NoiseBuffer(sim.sensors.rng, "normal")
            self.s_draws = sensor_draws_per_call(self.C)
        else:
            self.C, self.SS = np.zeros(1), np.zeros(1)
            self.snoise = NoiseBuffer(np.random.default_rng(0), "normal")
            self.s_draws = 0
        self.PL = PK.pack_plant(sim)
        self.X = PK.pack_state(sim)
        self.M = np.zeros((5, n))
        self.M[M_CURRENT] = sim._i
        self.M[M_SPEED] = sim._w
        self.M[M_VOLTAGE] = sim._V
        self.F = np.zeros((2, n), dtype=np.bool_)
        self.bat = np.array([sim._v_bat, sim._i_bat])
        self.prm = esc_tick_params(sim.plant.motor, sim._kt, sim._dt_esc, sim._V_oc, sim._R_int, ESC_DRIVE)
        self.prm_off = esc_tick_params(sim.plant.motor, sim._kt, sim._dt_esc, sim._V_oc, sim._R_int,
                                       DISARMED_OUTPUT[sim.config.esc.disarmed])
        if speed_loop:
            self.lawP, self.lawS, self.lawB = esc._P, esc._S, esc._B
        else:
            self.lawP, self.lawS, self.lawB = np.zeros(26), np.zeros((20, n)), np.zeros((2, n), dtype=np.bool_)
        self.MOT = np.zeros((3, n))
        self.MOT[MOT_U] = sim._u
        self.MOT[MOT_OMEGA_REF] = sim._omega_ref
        self.MOT[MOT_CURRENT_REF] = sim._current_ref
        G = np.zeros(G_SIZE)
        G[G_N], G[G_PHYS_US], G[G_N_SUB], G[G_DT_ESC] = n, sim.physics_period_us, sim._n_sub, sim._dt_esc
        G[G_SPEED_LOOP], G[G_OMEGA_MAX] = float(speed_loop), sim._omega_max
        G[G_SENSORS] = 1.0 if sim.sensors is not None else 0.0
        self.G = G
        self.sout = np.zeros(OUT_SIZE)
        self.acc = self.sout[O_N_IMU:O_N_GPS + 1].copy()
        self.eul = np.zeros(3)
        self._scratch = (np.zeros((5, 13)), np.zeros(13), np.zeros(9), np.zeros(6), np.zeros(3), np.zeros(n),
                         np.zeros(n))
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
        if speed_loop:  # open loop keeps the Simulator's NaN references
            tr.omega_ref_rad_s = self.MOT[MOT_OMEGA_REF]
            tr.current_ref_A = self.MOT[MOT_CURRENT_REF]
        self.eul[:] = tr.euler_rad
        tr.euler_rad = self.eul
        self.truth = tr
        self._call(0, -1)  # compile, or load numba's disk cache, now (not in the first HIL step)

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
        mu = self.MOT[MOT_U]
        su = sim._u
        for k in range(len(su)):
            mu[k] = su[k]

    def advance(self, duration_us: int) -> None:
        """``Simulator.advance``: whole physics steps, in one compiled call."""
        phys = self._phys_us
        if duration_us % phys:
            raise ValueError(f"advance({duration_us}) is not a multiple of the physics period {phys} us")
        steps = duration_us // phys
        t0 = -1
        if self._start_us is not None:
            s = self._start_us()
            t0 = -1 if s is None else int(s)
        else:
            t0 = 0
        if self.w_draws:
            self.wnoise.ensure(self.w_draws * steps)
        if self.s_draws:
            self.snoise.ensure(self.s_draws * steps)
        self._call(duration_us, t0)
        self._t_us += duration_us
        X, tr = self.X, self.truth
        tr.t_us = self._t_us
        tr.battery_voltage_V = float(self.bat[0])
        tr.battery_current_A = float(self.bat[1])
        tr.thrust_N = float(X[PK.X_THRUST])
        tr.landed = X[PK.X_LANDED] != 0.0
        if not self._crashed and X[PK.X_CRASHED] != 0.0:
            self._crashed = True
            tr.crashed = True
            tr.crash_reason = PK.crash_reason(X, self.sim)

    def _call(self, duration_us: int, t0: int) -> None:
        k, y, R9, d6, wv3, V_cmd, w_start = self._scratch
        _hil_advance(duration_us, t0, 1 if self.sim._armed else 0, self.G, self.PL, self.X, self.MOT, self.M,
                     self.F, self.bat, self.prm, self.prm_off, self.lawP, self.lawS, self.lawB, self.W, self.WS,
                     self.wnoise.buf, self.wnoise.cursor, self.A, self.C, self.SS, self.snoise.buf,
                     self.snoise.cursor, self.sout, self.acc, self.eul, k, y, R9, d6, wv3, V_cmd, w_start)

    def sensor_block(self) -> np.ndarray:
        """The newest sample of each sensor (sim.sensors_kernel's ``out`` layout) with, in entries 0..3, the
        counts of imu, baro, mag, gps samples since the last call; the counts are then reset."""
        out = self.sout
        out[O_N_IMU:O_N_GPS + 1] = self.acc
        self.acc[:] = 0.0
        return out

    def sensor_samples(self) -> list:
        return []


def compiled_plant(sim: Any) -> CompiledPlant | None:
    """``CompiledPlant(sim)``, or None when the kernels do not cover this simulator (the caller keeps it)."""
    if not JIT_ENABLED:
        return None
    try:
        return CompiledPlant(sim)
    except (NotImplementedError, TypeError, ValueError):
        return None
