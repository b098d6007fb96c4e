"""A Simulator's plant on compiled kernels: its state packed into flat arrays and ``plant_advance``.

``Simulator.advance`` (sim/simulator.py) sequences, per physics step, the
wind and drag, the ESC ticks (the ESC law of controllers.motor_loop and
sim.motor's tick, or the open-loop duty, or a disarmed ESC's freewheel or
brake), the rigid body and the ground, and the sensors. ``plant_advance``
does the same, operation for operation, on the arrays ``PackedPlant`` packs
from the Simulator right after its reset, with the kernels of sim.plant_kernel,
sim.wind_kernel, sim.sensors_kernel, sim.motor and controllers.motor_loop: the
results are the Python simulator's, bit for bit (tests/test_compiled_loop.py,
tests/test_lean_step.py).

Two users: the in-process compiled loop (bridge.compiled_loop, which calls
``plant_advance`` from its own kernel) and the simulator program
(bridge.mavlink.plant, one call per HIL step). It lives here, not in sim/,
because the ESC law's kernel is the firmware's (controllers), which sim does
not import. A scenario the kernels do not cover (a wind model or ESC law
without a kernel, numba off) raises NotImplementedError from PackedPlant.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from sim.jit import JIT_ENABLED, kernel, refresh_cache_on_change

if JIT_ENABLED:
    from controllers.motor_loop import _P_SIZE, _S_CREF, _S_SIZE, _S_XI1, _S_XI2, _S_XW1, _S_XW2, _compiled_law_kernel
    from sim import plant_kernel as PK
    from sim.motor import (DISARMED_OUTPUT, ESC_DRIVE, M_CURRENT, M_SPEED, M_SUM_W, M_SUM_W2, M_VOLTAGE,
                           compiled_esc_tick, esc_tick_params)
    from sim.noise import NoiseBuffer
    from sim.sensors_kernel import O_N_GPS, O_N_IMU, OUT_SIZE, pack_sensors, sensor_draws_per_call, sensors_update
    from sim.wind_kernel import (WIND_ERR_BACKWARDS, WS_ERROR, aero_drag, pack_aero, pack_wind, wind_draws_per_call,
                                 wind_velocity)

    # numba caches plant_advance by this file's stamp only: a change in the kernels it compiles in must
    # invalidate it too (sim.jit.refresh_cache_on_change).
    refresh_cache_on_change(__file__, ("controllers/motor_loop.py", "sim/plant_kernel.py", "sim/motor.py",
                                       "sim/sensors_kernel.py", "sim/sensors.py", "sim/wind_kernel.py", "sim/wind.py"))
    _esc_tick = compiled_esc_tick()
    _law = _compiled_law_kernel()
    _X_T_US, _X_STATE, _X_DERIV = PK.X_T_US, PK.X_STATE, PK.X_DERIV
    _X_WIND, _X_FAERO, _X_TAERO, _X_CRASHED = PK.X_WIND, PK.X_FAERO, PK.X_TAERO, PK.X_CRASHED
    _X_VBAT, _X_IBAT = PK.X_VBAT, PK.X_IBAT
    _quat_to_rotation, _quat_to_euler, _rigid_body_step = PK.quat_to_rotation, PK.quat_to_euler, PK.rigid_body_step
else:  # the Python Simulator is used instead
    from controllers.motor_loop import _S_CREF, _S_XI1, _S_XI2, _S_XW1, _S_XW2
    from sim.motor import M_CURRENT, M_SPEED, M_VOLTAGE

# G: the plant's constants for plant_advance.
G_N, G_PHYS_US, G_N_SUB, G_DT_ESC, G_SPEED_LOOP, G_OMEGA_MAX, G_SENSORS = range(7)
G_SIZE = 7
# MOT rows: ESC inputs u, speed reference, current reference.
MOT_U, MOT_OMEGA_REF, MOT_CURRENT_REF = 0, 1, 2
# acc: samples of each sensor produced over one advance (imu, baro, mag, gps), as sout's counts.
_N_ACC = O_N_GPS + 1 - O_N_IMU if JIT_ENABLED else 4


def plant_advance(duration_us, t0_us, armed, G, PL, X, MOT, M, F, bat, prm, prm_off, lawP, lawS, lawB, W, WS,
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
    plant_advance = kernel(plant_advance)

# The true motor variations of runner._DeltaModel as numbers: plant then nominal K_m, B_m, J_m, kappa_tau,
# R, K_b, L (eq. 4's right-hand sides, equations.md section 7).
DELTA_SIZE = 14


def motor_delta_params(deltas: Any) -> np.ndarray:
    """``esc_estimator_columns``'s ``D`` from a runner._DeltaModel."""
    D = np.zeros(DELTA_SIZE)
    for off, m, kt in ((0, deltas.pl_m, deltas.pl_kt), (7, deltas.nom_m, deltas.nom_kt)):
        D[off:off + 7] = (m.K_m_N_m_A, m.B_m_N_m_s_rad, m.J_m_kg_m2, kt, m.R_ohm, m.K_b_V_s_rad, m.L_H)
    return D


@kernel
def esc_estimator_columns(row, i, n, lawS, M, MOT, speed_loop, D):
    """The ESC law's estimator columns from ``row[i]`` (truthlog.MOTOR_ESTIMATOR_NAMES, 8 n values): its
    states, the speed and current errors, and the true variations of runner._DeltaModel.motor."""
    nan = math.nan
    for k in range(n):
        w, cur, v = M[M_SPEED, k], M[M_CURRENT, k], M[M_VOLTAGE, k]
        row[i + k] = lawS[_S_XW1, k]
        row[i + n + k] = lawS[_S_XW2, k]
        row[i + 2 * n + k] = lawS[_S_XI1, k]
        row[i + 3 * n + k] = lawS[_S_XI2, k]
        row[i + 4 * n + k] = w - (MOT[MOT_OMEGA_REF, k] if speed_loop else nan)
        row[i + 5 * n + k] = cur - (MOT[MOT_CURRENT_REF, k] if speed_loop else nan)
        # _DeltaModel.motor: (plant - nominal) of eq. 4's right-hand sides, in its operation order.
        wd_pl = (D[0] * cur - D[1] * w - D[3] * w * abs(w)) / D[2]
        wd_nom = (D[7] * cur - D[8] * w - D[10] * w * abs(w)) / D[9]
        id_pl = (v - D[4] * cur - D[5] * w) / D[6]
        id_nom = (v - D[11] * cur - D[12] * w) / D[13]
        row[i + 6 * n + k] = wd_pl - wd_nom
        row[i + 7 * n + k] = id_pl - id_nom



class PackedPlant:
    """A Simulator's plant state and constants as ``plant_advance``'s arrays (the Simulator keeps its objects).

    Pack right after ``Simulator.reset``: the noise streams must not have drawn. ``inner_wind``: the wind
    model to pack when the Simulator's is a wrapper (the simulator program's take-off clock).
    """

    def __init__(self, sim: Any, inner_wind: Any | None = None) -> None:
        if not JIT_ENABLED:
            raise NotImplementedError("numba is off (QUADLINK_NO_JIT=1 or numba missing)")
        n = sim.n
        esc = sim.esc_law
        speed_loop = sim._speed_loop
        if speed_loop and (esc is None or getattr(esc, "compiled_step", lambda _dt: None)(sim._dt_esc) is None):
            raise NotImplementedError("the ESC law has no compiled kernel")
        if speed_loop and getattr(esc, "n", n) != n:
            raise NotImplementedError("ESC law motor count differs from the airframe's")
        if sim.t_us != 0:
            raise NotImplementedError("pack right after reset (the noise streams must not have drawn)")
        try:
            self.W, self.WS, wkind = pack_wind(inner_wind if inner_wind is not None else sim.wind,
                                               (sim.physics_period_us,))
        except TypeError as exc:  # a wind model without a kernel
            raise NotImplementedError(str(exc)) from None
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
        if speed_loop:  # the law object's own arrays: its state is the kernel's
            self.lawP, self.lawS, self.lawB = esc._P, esc._S, esc._B
        else:
            self.lawP, self.lawS, self.lawB = (np.zeros(_P_SIZE), np.zeros((_S_SIZE, n)),
                                               np.zeros((2, n), dtype=np.bool_))  # unused: open loop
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
        self.eul = np.array(sim.truth.euler_rad, dtype=float)
        self.scratch = (np.zeros((5, 13)), np.zeros(13), np.zeros(9), np.zeros(6), np.zeros(3), np.zeros(n),
                        np.zeros(n))

    def ensure_noise(self, physics_steps: int) -> bool:
        """Enough pre-drawn noise for ``physics_steps`` physics steps; True when a buffer was replaced
        (``args()`` then holds the new one)."""
        bufs = (self.wnoise.buf, self.snoise.buf)
        if self.w_draws:
            self.wnoise.ensure(self.w_draws * physics_steps)
        if self.s_draws:
            self.snoise.ensure(self.s_draws * physics_steps)
        return self.wnoise.buf is not bufs[0] or self.snoise.buf is not bufs[1]

    def check_wind(self) -> None:
        """Raise what the Python wind model would have raised (the kernel wrote NaN wind and a code instead)."""
        code = self.WS[WS_ERROR]
        if code == WIND_ERR_BACKWARDS:
            raise ValueError("wind: time went backwards (the wind model needs increasing times)")
        if code != 0.0:
            raise NotImplementedError("wind: a physics step the compiled Dryden filter was not packed for")

    def args(self) -> tuple:
        """``plant_advance``'s arguments after (duration_us, t0_us, armed)."""
        return (self.G, self.PL, self.X, self.MOT, self.M, self.F, self.bat, self.prm, self.prm_off, self.lawP,
                self.lawS, self.lawB, self.W, self.WS, self.wnoise.buf, self.wnoise.cursor, self.A, self.C,
                self.SS, self.snoise.buf, self.snoise.cursor, self.sout, self.acc, self.eul, *self.scratch)
