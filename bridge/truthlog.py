"""The simulator's ground truth as a binary log (bridge.logging), for runs where the controller is another process.

In ``--mode mock`` the simulator, the autopilot and the companion are three
processes; the simulator writes what only it knows (the true state, motors,
wind, contact) after each HIL step, the companion writes what it measured,
asked and sent, and ``bridge.mock_run`` joins the two on the HIL clock
(``time_usec``) into the same log as an in-process run.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sim.jit import JIT_ENABLED, kernel, refresh_cache_on_change

from .logging import LogWriter

if JIT_ENABLED:
    from sim import plant_kernel as PK
    from sim.motor import F_VOLTAGE_CLIPPED, M_CURRENT, M_SPEED, M_VOLTAGE

    from .compiled_plant import G_SPEED_LOOP, MOT_CURRENT_REF, MOT_OMEGA_REF, esc_estimator_columns, motor_delta_params

    refresh_cache_on_change(__file__, ("bridge/compiled_plant.py", "sim/plant_kernel.py", "sim/motor.py",
                                       "controllers/motor_loop.py"))


_NAN = float("nan")
MOTOR_ESTIMATOR_NAMES = ("xi_omega1", "xi_omega2", "xi_i1", "xi_i2", "e_omega", "e_i", "delta_omega", "delta_i")


def motor_estimator_columns(n: int) -> list[str]:
    """The ESC law's estimator states, errors and the true variations (Figs. 13-14), as bridge.runner logs them."""
    return [f"{name}_{k}" for name in MOTOR_ESTIMATOR_NAMES for k in range(1, n + 1)]


def truth_columns(n: int, esc_estimators: bool = False) -> list[str]:
    return _base_columns(n) + (motor_estimator_columns(n) if esc_estimators else [])


def _base_columns(n: int) -> list[str]:
    m = range(1, n + 1)
    return (["time_usec", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "phi_rad", "theta_rad", "psi_rad",
             "p_rad_s", "q_rad_s", "r_rad_s"]
            + [f"omega_{i}_rad_s" for i in m] + [f"current_{i}_A" for i in m] + [f"current_ref_{i}_A" for i in m]
            + [f"omega_esc_ref_{i}_rad_s" for i in m] + [f"voltage_{i}_V" for i in m]
            + ["v_bat_V", "battery_current_A", "wind_vx_m_s", "wind_vy_m_s", "wind_vz_m_s",
               "wind_Fx_N", "wind_Fy_N", "wind_Fz_N", "wind_Tx_N_m", "wind_Ty_N_m", "wind_Tz_N_m"]
            + [f"sat_voltage_{i}" for i in m] + ["landed", "crashed", "autopilot_clock_offset_us"])


class TruthLog:
    """One row of ``truth_columns`` per ``write()``, from ``sim.truth``.

    ``clock_offset()``: the autopilot's clock minus the simulator's, as last
    measured on the HIL link (None: not yet; NaN in the log), which joins a
    companion's log stamped on the autopilot's clock to this one.
    """

    def __init__(self, path: str, sim, clock_offset: Callable[[], int | None] = lambda: None,
                 scenario: Any = None) -> None:
        self.sim = sim
        self.clock_offset = clock_offset
        self.n = sim.n
        esc = getattr(sim, "esc_law", None)
        # with the scenario, the ESC law's estimators and the true motor variations (its delta model)
        self._deltas = None
        if scenario is not None and esc is not None and hasattr(esc, "xi_omega"):
            from .runner import _DeltaModel

            self._deltas = _DeltaModel(scenario)
        self.writer = LogWriter(path, truth_columns(self.n, self._deltas is not None))
        self._row = np.zeros(len(self.writer.columns))
        packed = getattr(sim, "packed", None)  # a bridge.mavlink.plant.CompiledPlant: its arrays are the truth
        if JIT_ENABLED and packed is not None:
            self._packed = packed
            self._D = motor_delta_params(self._deltas) if self._deltas is not None else np.zeros(0)
            self._speed_loop = bool(packed.G[G_SPEED_LOOP])
            # compiled (or loaded from numba's cache) now, on a scratch row, not in the first step's write
            args = (np.zeros_like(self._row), self.n, packed.X, packed.M, packed.F, packed.MOT, packed.bat,
                    packed.eul, packed.lawS, self._D, self._speed_loop, False, _NAN, 0)
            _truth_row(*args)
            from .mavlink.plant import direct_entry

            self._kernel = direct_entry(_truth_row, args)  # its overload, without numba's dispatch
            self.write = self._write_compiled  # type: ignore[method-assign]

    def _write_compiled(self) -> None:
        """``write`` from the compiled plant's arrays in one kernel call (the same row, bit for bit)."""
        P, tr = self._packed, self.sim.truth
        off = self.clock_offset()
        args = (self._row, self.n, P.X, P.M, P.F, P.MOT, P.bat, P.eul, P.lawS, self._D, self._speed_loop,
                bool(tr.crashed), _NAN if off is None else float(off), int(tr.t_us))
        self._kernel(*args)
        self.writer.write_row(self._row)

    def write(self) -> None:
        tr, row, n = self.sim.truth, self._row, self.n
        row[0] = tr.t_us
        row[1:4] = tr.position_m
        row[4:7] = tr.velocity_m_s
        row[7:10] = tr.euler_rad
        row[10:13] = tr.body_rates_rad_s
        k = 13
        for arr in (tr.rotor_speed_rad_s, tr.motor_current_A, tr.current_ref_A, tr.omega_ref_rad_s,
                    tr.motor_voltage_V):
            row[k:k + n] = arr
            k += n
        row[k] = tr.battery_voltage_V
        row[k + 1] = tr.battery_current_A
        row[k + 2:k + 5] = tr.wind_velocity_m_s
        row[k + 5:k + 8] = tr.aero_force_N
        row[k + 8:k + 11] = tr.aero_torque_N_m
        k += 11
        row[k:k + n] = tr.voltage_saturated
        row[k + n] = 1.0 if tr.landed else 0.0
        row[k + n + 1] = 1.0 if tr.crashed else 0.0
        off = self.clock_offset()
        row[k + n + 2] = float("nan") if off is None else off
        if self._deltas is not None:
            esc, b = self.sim.esc_law, k + n + 3
            d_w, d_i = self._deltas.motor(tr.rotor_speed_rad_s, tr.motor_current_A, tr.motor_voltage_V)
            xw, xi = esc.xi_omega, esc.xi_current
            row[b:b + 8 * n] = np.concatenate((xw[0], xw[1], xi[0], xi[1], tr.rotor_speed_rad_s - tr.omega_ref_rad_s,
                                               tr.motor_current_A - tr.current_ref_A, d_w, d_i))
        self.writer.write_row(row)

    def close(self) -> None:
        self.writer.close()


@kernel
def _truth_row(row, n, X, M, F, MOT, bat, eul, lawS, D, speed_loop, crashed, clock_offset, t_us):
    """TruthLog.write's row from a compiled plant's arrays (bridge.compiled_plant.PackedPlant)."""
    nan = np.nan
    row[0] = t_us
    for j in range(3):
        row[1 + j] = X[PK.X_STATE + j]
        row[4 + j] = X[PK.X_STATE + 3 + j]
        row[7 + j] = eul[j]
        row[10 + j] = X[PK.X_STATE + 10 + j]
    k = 13
    for m in range(n):
        row[k + m] = M[M_SPEED, m]
        row[k + n + m] = M[M_CURRENT, m]
        row[k + 2 * n + m] = MOT[MOT_CURRENT_REF, m] if speed_loop else nan
        row[k + 3 * n + m] = MOT[MOT_OMEGA_REF, m] if speed_loop else nan
        row[k + 4 * n + m] = M[M_VOLTAGE, m]
    k += 5 * n
    row[k] = bat[0]
    row[k + 1] = bat[1]
    for j in range(3):
        row[k + 2 + j] = X[PK.X_WIND + j]
        row[k + 5 + j] = X[PK.X_FAERO + j]
        row[k + 8 + j] = X[PK.X_TAERO + j]
    k += 11
    for m in range(n):
        row[k + m] = 1.0 if F[F_VOLTAGE_CLIPPED, m] else 0.0
    row[k + n] = 1.0 if X[PK.X_LANDED] != 0.0 else 0.0
    row[k + n + 1] = 1.0 if crashed else 0.0
    row[k + n + 2] = clock_offset
    if D.size:
        esc_estimator_columns(row, k + n + 3, n, lawS, M, MOT, speed_loop, D)
