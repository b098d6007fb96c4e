"""The in-process closed loop compiled end to end: many controller steps per kernel call.

``run_inprocess`` (bridge.runner) flies a scenario with Python objects, one
call per component per step. This module flies the very same objects'
state, packed into flat float64 arrays, in one numba kernel (``_run_steps``)
that runs up to a chunk of controller steps per call: reference, frame
controller, log row, actuators, and per physics step the wind, drag, the ESC
ticks (the ESC law of controllers.motor_loop and sim.motor's tick), the rigid
body, the ground and the sensors. It follows ``run_inprocess`` and
``Simulator.advance`` step for step and operation for operation, so the two
logs agree to the last bit or within a few ulp grown by the closed loop
(tests/test_compiled_loop.py states the bound).

Between calls, Python writes the finished rows to the log (streamed: memory
does not grow with the flight), tops up the pre-drawn noise (sim.noise) and
updates the progress bar. The kernel stops early when a chunk's rows or
noise would run out, so no read is ever out of bounds.

Each component is packed by its own module (``pack_*`` beside each kernel,
from the reference object itself), so the parameters have one construction
path. A scenario the kernels do not cover raises ``NotImplementedError``
from ``CompiledLoop``; the runner then flies the Python loop and says so.
"""

from __future__ import annotations

import math
import time

import numpy as np

from sim.jit import JIT_ENABLED, kernel, refresh_cache_on_change

from controllers import kernel_layout as KL
from controllers.outer_loop_kernel import outer_loop_step, pack_outer_loop
from controllers.px4_pid_kernel import pack_px4_pid, px4_pid_step
from controllers.reference_kernel import pack_reference, reference_sample
from sim import plant_kernel as PK
from sim.motor import F_VOLTAGE_CLIPPED, M_CURRENT, M_SPEED, M_VOLTAGE

from .compiled_plant import (DELTA_SIZE, MOT_CURRENT_REF, MOT_OMEGA_REF, MOT_U, PackedPlant, esc_estimator_columns,
                             motor_delta_params, plant_advance)

# numba caches a kernel by its own file's stamp only, and _run_steps carries the code of every kernel it
# calls, with the constants those took from their own sources: all of them (transitively) are listed here.
refresh_cache_on_change(__file__, (
    "controllers/outer_loop_kernel.py", "controllers/outer_loop.py", "controllers/differentiators.py",
    "controllers/estimators.py", "controllers/allocation.py", "controllers/px4_pid_kernel.py",
    "controllers/px4_pid.py", "controllers/px4_mixer.py", "controllers/px4_mixer_kernel.py", "sim/exact_math.py",
    "controllers/reference_kernel.py",
    "controllers/reference.py", "controllers/kernel_layout.py", "controllers/motor_loop.py",
    "bridge/compiled_plant.py", "sim/plant_kernel.py", "sim/motor.py", "sim/sensors_kernel.py", "sim/sensors.py",
    "sim/wind_kernel.py", "sim/wind.py"))

CTRL_OUTER, CTRL_PX4 = 0, 1

# CFG: the loop's constants (the plant's are PackedPlant.G).
(C_N, C_N_STD, C_N_TEL, C_HAS_DELTA, C_HAS_ESC_COLS, C_PERIOD_US, C_PHYS_US, C_N_STEPS, C_SPEED_LOOP, C_IDLE,
 C_WIND_MEASURED, C_PERIOD_S, C_WIND_COL, C_CTRL, C_W_DRAWS, C_S_DRAWS) = range(16)
C_MODEL_IDX = 16  # (6) telemetry index of model_acc_c
C_DELTA = 22  # (DELTA_SIZE) compiled_plant.motor_delta_params
C_SIZE = 36
# LS: the loop's own state between calls.
L_K, L_HAVE_PENDING, L_STATUS = 0, 1, 2
L_PREV_ACC = 3  # (6)
L_PREV_V = 9  # (6)
L_BUFFERED = 15  # rows in LOGB not yet written to the log
L_SIZE = 16
RUNNING, COMPLETED, CRASHED = 0.0, 1.0, 2.0


@kernel
def _fill_row(row, CFG, X, MOT, M, F, bat, ref, cmd, tel, lawS, eul):
    """bridge.runner._fill_row and the telemetry / ESC-estimator columns of run_inprocess."""
    n = int(CFG[C_N])
    nan = math.nan
    speed_loop = CFG[C_SPEED_LOOP] != 0.0
    x = X[PK.X_STATE:PK.X_STATE + 13]
    row[0] = X[PK.X_T_US] * 1e-6
    i = 1
    for j in range(3):
        row[i + j] = x[j]
        row[i + 3 + j] = ref[KL.R_POS + j]
        row[i + 6 + j] = x[j] - ref[KL.R_POS + j]
        row[i + 9 + j] = x[3 + j]
        row[i + 12 + j] = ref[KL.R_VEL + j]
        row[i + 15 + j] = eul[j]
    i += 18
    row[i] = nan
    row[i + 1] = nan
    row[i + 2] = ref[KL.R_YAW]
    i += 3
    for j in range(3):
        row[i + j] = x[10 + j]
    i += 3
    cu, cw, cs = KL.cmd_U(n), KL.cmd_omega_ref(n), KL.cmd_saturated(n)
    for k in range(n):
        row[i + k] = M[M_SPEED, k]
        row[i + n + k] = cmd[cw + k]
        row[i + 2 * n + k] = M[M_CURRENT, k]
        row[i + 3 * n + k] = MOT[MOT_CURRENT_REF, k] if speed_loop else nan
        row[i + 4 * n + k] = M[M_VOLTAGE, k]
    i += 5 * n
    for j in range(4):
        row[i + j] = cmd[cu + j]
    i += 4
    row[i] = bat[0]
    row[i + 1] = bat[1]
    i += 2
    for j in range(3):
        row[i + j] = X[PK.X_WIND + j]
        row[i + 3 + j] = X[PK.X_FAERO + j]
        row[i + 6 + j] = X[PK.X_TAERO + j]
    i += 9
    for k in range(n):
        row[i + k] = cmd[cs + k]
        row[i + n + k] = 1.0 if F[F_VOLTAGE_CLIPPED, k] else 0.0
    i += 2 * n
    row[i] = 1.0 if X[PK.X_LANDED] != 0.0 else 0.0
    i += 1
    n_tel = int(CFG[C_N_TEL])
    for j in range(n_tel):
        row[i + j] = tel[j]
    i += n_tel
    if CFG[C_HAS_DELTA] != 0.0:
        for j in range(6):
            row[i + j] = nan
        i += 6
    if CFG[C_HAS_ESC_COLS] != 0.0:
        esc_estimator_columns(row, i, n, lawS, M, MOT, speed_loop, CFG[C_DELTA:C_DELTA + DELTA_SIZE])


@kernel
def _run_steps(max_rows, CFG, R, CP, CS, meas, ref, cmd, tel, LOGB, pend, row, LS, eul, G, PL, X, MOT, M, F, bat,
               prm, prm_off, lawP, lawS, lawB, W, WS, wnoise, wcur, A, C, SS, snoise, scur, sout, acc, peul, K, y,
               R9, d6, wv3, V_cmd, w_start):
    """Controller steps of run_inprocess until max_rows rows are finished, the noise runs low or the run ends.

    Finished rows go to LOGB[0:rows]; returns rows. LS[L_STATUS] says when the run has ended; the row in
    ``pend`` is then the last one (written by the caller, as run_inprocess's ``finally``).
    """
    n = int(CFG[C_N])
    n_std = int(CFG[C_N_STD])
    n_tel = int(CFG[C_N_TEL])
    n_cols = row.shape[0]
    period_us = int(CFG[C_PERIOD_US])
    phys_us = int(CFG[C_PHYS_US])
    period_s = CFG[C_PERIOD_S]
    n_steps = int(CFG[C_N_STEPS])
    idle = CFG[C_IDLE]
    steps_per_period = period_us // phys_us
    w_need = int(CFG[C_W_DRAWS]) * steps_per_period
    s_need = int(CFG[C_S_DRAWS]) * steps_per_period
    has_delta = CFG[C_HAS_DELTA] != 0.0
    d0 = n_std + n_tel
    wc0 = int(CFG[C_WIND_COL])
    x = X[PK.X_STATE:PK.X_STATE + 13]
    rows = 0
    while LS[L_STATUS] == RUNNING and rows < max_rows:
        if wnoise.shape[0] - wcur[0] < w_need or snoise.shape[0] - scur[0] < s_need:
            break
        k = int(LS[L_K])
        t_s = X[PK.X_T_US] * 1e-6
        PK.quat_to_euler(x[6], x[7], x[8], x[9], eul, 0)
        for j in range(3):
            meas[KL.M_POS + j] = x[j]
            meas[KL.M_VEL + j] = x[3 + j]
            meas[KL.M_EUL + j] = eul[j]
            meas[KL.M_RATES + j] = x[10 + j]
            if CFG[C_WIND_MEASURED] != 0.0:
                meas[KL.M_FAERO + j] = X[PK.X_FAERO + j]
                meas[KL.M_TAERO + j] = X[PK.X_TAERO + j]
        meas[KL.M_LANDED] = X[PK.X_LANDED]
        meas[KL.M_HAS_AERO] = CFG[C_WIND_MEASURED]
        meas[KL.M_HAS_ROTOR] = 1.0
        for j in range(n):
            meas[KL.M_ROTOR + j] = M[M_SPEED, j]
        reference_sample(R, t_s, ref)
        if CFG[C_CTRL] == CTRL_PX4:
            px4_pid_step(CP, CS, meas, ref, t_s, cmd, tel)
        else:
            outer_loop_step(CP, CS, meas, ref, t_s, cmd, tel)
        # The pending row (previous step) gets its true delta now that the period has run.
        if LS[L_HAVE_PENDING] != 0.0:
            if has_delta:
                for j in range(6):
                    v6 = x[3 + j] if j < 3 else x[7 + j]
                    pend[d0 + j] = (v6 - LS[L_PREV_V + j]) / period_s - LS[L_PREV_ACC + j]
            for j in range(n_cols):
                LOGB[rows, j] = pend[j]
            rows += 1
            LS[L_BUFFERED] = rows
        _fill_row(row, CFG, X, MOT, M, F, bat, ref, cmd, tel, lawS, eul)
        if has_delta:
            for j in range(6):
                LS[L_PREV_ACC + j] = tel[int(CFG[C_MODEL_IDX + j])]
        for j in range(6):
            LS[L_PREV_V + j] = x[3 + j] if j < 3 else x[7 + j]
        for j in range(n_cols):
            pend[j] = row[j]
        LS[L_HAVE_PENDING] = 1.0
        if X[PK.X_CRASHED] != 0.0:
            LS[L_STATUS] = CRASHED
            break
        if k == n_steps:
            LS[L_STATUS] = COMPLETED
            break
        for j in range(n):  # Simulator.set_actuators(cmd.u, armed=True)
            v = cmd[KL.cmd_u(n) + j]
            v = 0.0 if not (v == v) or v < 0.0 else (1.0 if v > 1.0 else v)
            MOT[MOT_U, j] = idle + (1.0 - idle) * v
        if k == 0:  # the t = 0 row gets the wind of the step that starts at t = 0
            plant_advance(phys_us, 0, 1, G, PL, X, MOT, M, F, bat, prm, prm_off, lawP, lawS, lawB, W, WS, wnoise,
                          wcur, A, C, SS, snoise, scur, sout, acc, peul, K, y, R9, d6, wv3, V_cmd, w_start)
            for j in range(3):
                pend[wc0 + j] = X[PK.X_WIND + j]
                pend[wc0 + 3 + j] = X[PK.X_FAERO + j]
                pend[wc0 + 6 + j] = X[PK.X_TAERO + j]
            if period_us > phys_us:
                plant_advance(period_us - phys_us, 0, 1, G, PL, X, MOT, M, F, bat, prm, prm_off, lawP, lawS, lawB,
                              W, WS, wnoise, wcur, A, C, SS, snoise, scur, sout, acc, peul, K, y, R9, d6, wv3,
                              V_cmd, w_start)
        else:
            plant_advance(period_us, 0, 1, G, PL, X, MOT, M, F, bat, prm, prm_off, lawP, lawS, lawB, W, WS, wnoise,
                          wcur, A, C, SS, snoise, scur, sout, acc, peul, K, y, R9, d6, wv3, V_cmd, w_start)
        LS[L_K] = k + 1
    return rows


class CompiledLoop:
    """One scenario's closed loop, packed for ``_run_steps``; ``run(log, progress)`` flies it.

    Built from the same objects run_inprocess flies (build_simulator, build_controller,
    make_reference), so both start from one state. Raises NotImplementedError for what the kernels
    do not cover (the caller flies the Python loop).
    """

    def __init__(self, scenario, sim, controller, reference, columns: list[str], n_std: int,
                 delta_cols: bool, model_idx: list[int] | None, deltas) -> None:
        if not JIT_ENABLED:
            raise NotImplementedError("numba is off (QUADLINK_NO_JIT=1 or numba missing)")
        n = sim.n
        esc = sim.esc_law
        self.sim = sim
        self.plant = P = PackedPlant(sim)  # raises NotImplementedError for what the plant kernels lack
        if scenario.controller.name == "px4_pid":
            kind = CTRL_PX4
            self.CP, self.CS = pack_px4_pid(controller)
        else:
            kind = CTRL_OUTER
            self.CP, self.CS = pack_outer_loop(controller)
        self.R = pack_reference(reference)
        cfg = np.zeros(C_SIZE)
        rates = scenario.rates
        tel_names = tuple(controller.telemetry_names())
        cfg[C_N], cfg[C_N_STD], cfg[C_N_TEL] = n, n_std, len(tel_names)
        cfg[C_HAS_DELTA] = 1.0 if delta_cols else 0.0
        cfg[C_HAS_ESC_COLS] = 1.0 if esc is not None else 0.0
        cfg[C_PERIOD_US], cfg[C_PHYS_US] = rates.controller_period_us, sim.physics_period_us
        cfg[C_N_STEPS] = scenario.duration_us // rates.controller_period_us
        cfg[C_SPEED_LOOP], cfg[C_IDLE] = float(sim._speed_loop), sim._idle
        cfg[C_WIND_MEASURED] = 1.0 if scenario.controller.wind_measured else 0.0
        cfg[C_PERIOD_S] = rates.controller_period_us * 1e-6
        cfg[C_WIND_COL] = columns.index("wind_vx_m_s")
        cfg[C_CTRL] = kind
        cfg[C_W_DRAWS], cfg[C_S_DRAWS] = P.w_draws, P.s_draws
        if model_idx:
            cfg[C_MODEL_IDX:C_MODEL_IDX + 6] = model_idx
        cfg[C_DELTA:C_DELTA + DELTA_SIZE] = motor_delta_params(deltas)
        self.CFG = cfg
        n_cols = len(columns)
        self.n_cols = n_cols
        self.meas = np.zeros(KL.MEAS_SIZE + n)
        self.ref = np.zeros(KL.REF_SIZE)
        self.cmd = np.zeros(KL.cmd_size(n))
        self.tel = np.zeros(len(tel_names))
        self.pend = np.zeros(n_cols)
        self.row = np.zeros(n_cols)
        self.LS = np.zeros(L_SIZE)
        self.eul = np.zeros(3)

    @property
    def status(self) -> str:
        s = self.LS[L_STATUS]
        return "completed" if s == COMPLETED else ("crashed" if s == CRASHED else "running")

    @property
    def t_us(self) -> int:
        return int(self.plant.X[PK.X_T_US])

    @property
    def crash_reason(self) -> str:
        return PK.crash_reason(self.plant.X, self.sim)

    def compile(self) -> float:
        """Compile (or load from numba's disk cache) the loop's kernel without stepping; returns seconds."""
        t0 = time.perf_counter()
        self.step_chunk(0, np.zeros((1, self.n_cols)))
        return time.perf_counter() - t0

    def run(self, log, progress=None, chunk_rows: int = 2000) -> None:
        """Fly to the end (or the crash), streaming rows to ``log`` (LogWriter) chunk by chunk.

        Leaves the last row in ``pending_row`` (written by the caller, like run_inprocess's finally).
        """
        LOGB = np.zeros((chunk_rows, self.n_cols))
        steps_per_period = int(self.CFG[C_PERIOD_US]) // int(self.CFG[C_PHYS_US])
        phys_per_chunk = (chunk_rows + 1) * steps_per_period
        try:
            while self.LS[L_STATUS] == RUNNING:
                self.plant.ensure_noise(phys_per_chunk)
                self.step_chunk(chunk_rows, LOGB)
                self._flush(log, LOGB)
                self.plant.check_wind()
                if progress is not None:
                    progress.update(self.t_us * 1e-6)
        finally:
            self._flush(log, LOGB)  # rows a Ctrl-C caught between the kernel's return and their write

    def _flush(self, log, LOGB: np.ndarray) -> None:
        n, self.LS[L_BUFFERED] = int(self.LS[L_BUFFERED]), 0.0
        if n:
            log.write_rows(LOGB[:n])

    def step_chunk(self, max_rows: int, LOGB: np.ndarray) -> int:
        """At most ``max_rows`` finished rows into LOGB (also counted in LS[L_BUFFERED]); returns their number."""
        return _run_steps(max_rows, self.CFG, self.R, self.CP, self.CS, self.meas, self.ref, self.cmd, self.tel,
                          LOGB, self.pend, self.row, self.LS, self.eul, *self.plant.args())

    @property
    def has_pending(self) -> bool:
        return self.LS[L_HAVE_PENDING] != 0.0

    @property
    def pending_row(self) -> np.ndarray:
        return self.pend
