"""The in-process closed loop: scenario -> simulator + controller -> log, summary, report.

How it works. ``build_simulator`` turns a validated Scenario into the true
plant (nominal parameters times the scenario's variations), its ESCs (the
speed-loop law built from the *nominal* motor model, as firmware would be),
wind and sensors, with every random stream derived from the scenario's one
seed. ``run_inprocess`` then steps the controller at its rate: it fills one
reusable FrameMeasurement from the simulator's truth, asks the reference for
the flat output at t, steps the controller, hands its ESC inputs to the
simulator and advances one controller period. Every step is one log row,
streamed to disk; the true disturbance delta of each channel is computed here
(the runner is the only place that knows both the plant and the nominal
model) and logged next to the estimator's xi_2. A run that raises or is
interrupted still closes its log and writes a summary that says so.

The log (``log.f64``, bridge.logging) is read back once, after the loop: the
summary's metrics and the report's figures come from that one dict, which
the RunResult carries on (``compare``, ``replicate``).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from controllers.motor_loop import make_motor_loop
from controllers.reference import make_reference
from controllers.types import FlatReference, FrameMeasurement
from sim.sensors import SensorSuite
from sim.simulator import Simulator
from sim.wind import make_wind

from .logging import (LOG_FILE, WHOLE_READ_MAX_BYTES, LogColumns, LogWriter, log_row_count, log_size_bytes, read_log,
                      read_log_columns, standard_columns)
from .metrics import compute_metrics, evaluate_expectations, raw_target_series
from .scenario import Scenario

CHANNELS = ("x", "y", "z", "phi", "theta", "psi")


def rng_streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(wind, sensors) generators, both spawned from the run's single seed.

    Separate streams keep the wind identical across controllers (sensor draws
    cannot shift it), which is what a fair comparison needs.
    """
    root = np.random.default_rng(seed)
    wind_rng, sensor_rng = root.spawn(2)
    return wind_rng, sensor_rng


def build_simulator(scenario: Scenario, *, with_sensors: bool = True) -> Simulator:
    """The true plant of a scenario, reset to its initial state."""
    wind_rng, sensor_rng = rng_streams(scenario.seed)
    plant = scenario.plant
    esc_law = None
    if scenario.esc.mode == "speed_loop":
        esc_law = make_motor_loop(scenario.esc.law, scenario.vehicle, scenario.motor_loop,
                                  plant.airframe.n_rotors)
    sensors = SensorSuite(scenario.sensors, sensor_rng) if with_sensors else None
    sim = Simulator(plant, scenario.sim_config, make_wind(scenario.wind), scenario.aero, sensors, esc_law,
                    wind_rng)
    sim.reset(scenario.initial)
    return sim


def build_controller(scenario: Scenario):
    """The scenario's frame controller, built from the nominal model only."""
    from controllers.outer_loop import make_outer_loop

    c = scenario.controller
    gains = c.px4 if c.name == "px4_pid" else c.outer
    return make_outer_loop(c.name, scenario.vehicle, gains, scenario.rates.controller_hz)


def with_controller(scenario: Scenario, name: str) -> Scenario:
    """The same scenario flown by another controller, with the ESC mode its output needs."""
    mode = "open_loop" if name == "px4_pid" else "speed_loop"
    return replace(scenario, controller=replace(scenario.controller, name=name),
                   esc=replace(scenario.esc, mode=mode))


@dataclass
class RunResult:
    out_dir: Path
    summary: dict[str, Any]
    exit_code: int
    log: Mapping[str, np.ndarray] | None = None  # the run's log as read once for the summary (load_run_log)


class Progress:
    """A one-line progress bar on a terminal; silent when stderr is not a TTY."""

    def __init__(self, total_s: float, label: str, enabled: bool | None = None) -> None:
        self.total, self.label = total_s, label
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self._last = 0.0
        self._t0 = time.perf_counter()

    def update(self, t_s: float) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < 0.1 and t_s < self.total:
            return
        self._last = now
        frac = min(t_s / self.total, 1.0) if self.total > 0 else 1.0
        wall = now - self._t0
        rtf = t_s / wall if wall > 0 else 0.0
        bar = "#" * int(30 * frac)
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {100 * frac:5.1f}%  t={t_s:6.2f}/{self.total:g} s  {rtf:5.2f}x real time")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


class _DeltaModel:
    """True disturbance of each channel, for the estimator plots (Fig. 12-14).

    Outer channels: delta_c = (mean true acceleration of the channel over the
    control period that follows the step) - (the controller's model
    acceleration at that step); that is exactly what the estimator integrates.
    Motors: delta_omega, delta_i from eq. 4 with the plant's and the nominal
    parameters at the present state (equations.md section 7).
    """

    def __init__(self, scenario: Scenario) -> None:
        nom, pl = scenario.vehicle, scenario.plant
        self.nom_m, self.pl_m = nom.motor, pl.motor
        self.nom_kt, self.pl_kt = nom.airframe.kappa_tau, pl.airframe.kappa_tau

    def motor(self, omega: np.ndarray, current: np.ndarray, voltage: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        def w_dot(m, kt):
            return (m.K_m_N_m_A * current - m.B_m_N_m_s_rad * omega - kt * omega * np.abs(omega)) / m.J_m_kg_m2

        def i_dot(m):
            return (voltage - m.R_ohm * current - m.K_b_V_s_rad * omega) / m.L_H

        return (w_dot(self.pl_m, self.pl_kt) - w_dot(self.nom_m, self.nom_kt),
                i_dot(self.pl_m) - i_dot(self.nom_m))


def _telemetry_index(names: tuple[str, ...], prefix: str) -> list[int] | None:
    idx = [names.index(f"{prefix}_{c}") if f"{prefix}_{c}" in names else -1 for c in CHANNELS]
    return None if -1 in idx else idx


def default_out_dir(scenario: Scenario, controller: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{scenario.name}-{controller}-{stamp}"


def run_inprocess(scenario: Scenario, out_dir: str | os.PathLike[str] | None = None, *,
                  progress: bool | None = None, write_report: bool = True, figures: bool = True,
                  compiled: bool | None = None) -> RunResult:
    """Fly a scenario closed loop in this process; writes log.f64, summary.json, report.md and its figures.

    ``write_report=False``: no report and no figures (campaigns, benchmarks); ``figures=False``: the
    report without its PNGs (``quadlink run --no-figures``). ``compiled``: fly the compiled loop
    (bridge.compiled_loop, True), the Python objects step by step (False), or the compiled loop where
    it covers the scenario and numba is on (None); the summary's ``loop`` says which flew.
    """
    early = None
    if write_report and figures:
        # The figures' workers, forked now (no thread yet) to import and warm matplotlib on the core
        # that idles while this one loads the compiled loop and flies; they draw after the loop.
        from .report import EarlyFigureWorkers

        early = EarlyFigureWorkers.start()
    try:
        return _run_inprocess(scenario, out_dir, progress=progress, write_report=write_report, figures=figures,
                              compiled=compiled, early=early)
    finally:
        if early is not None:
            early.close()  # idempotent: ends workers that did not draw (an error, a run too long for them)


def _run_inprocess(scenario: Scenario, out_dir: str | os.PathLike[str] | None, *, progress: bool | None,
                   write_report: bool, figures: bool, compiled: bool | None, early: Any) -> RunResult:
    ctrl_name = scenario.controller.name
    out = Path(out_dir) if out_dir is not None else default_out_dir(scenario, ctrl_name)
    out.mkdir(parents=True, exist_ok=True)
    sim = build_simulator(scenario)
    controller = build_controller(scenario)
    controller.reset()
    reference = make_reference(scenario.reference)
    n = sim.n
    tel_names = tuple(controller.telemetry_names())
    xi2_idx = _telemetry_index(tel_names, "xi2")
    model_idx = _telemetry_index(tel_names, "model_acc")
    motor_cols: list[str] = []
    esc = sim.esc_law
    if esc is not None:
        for name in ("xi_omega1", "xi_omega2", "xi_i1", "xi_i2", "e_omega", "e_i", "delta_omega", "delta_i"):
            motor_cols += [f"{name}_{k + 1}" for k in range(n)]
    delta_cols = [f"delta_{c}" for c in CHANNELS] if (xi2_idx and model_idx) else []
    columns = list(standard_columns(n)) + [f"ctl_{c}" if c in standard_columns(n) else c for c in tel_names]
    columns += delta_cols + motor_cols
    log_path = out / LOG_FILE
    log = LogWriter(log_path, columns)
    # The truth carries the wind and drag held over the physics step that ended
    # at t; the t = 0 row has no such step (reset leaves them at 0), so it takes
    # those of the first step, which starts at t = 0 (read after that step).
    wind_cols = slice(columns.index("wind_vx_m_s"), columns.index("wind_Tz_N_m") + 1)
    phys_us = sim.physics_period_us
    n_std, n_tel = len(standard_columns(n)), len(tel_names)
    row = np.zeros(len(columns))
    pending = np.zeros(len(columns))
    have_pending = False
    deltas = _DeltaModel(scenario)

    meas = FrameMeasurement(rotor_speed_rad_s=np.zeros(n), aero_force_N=np.zeros(3) if scenario.controller.wind_measured else None,
                            aero_torque_N_m=np.zeros(3) if scenario.controller.wind_measured else None)
    ref = FlatReference()
    period_us = scenario.rates.controller_period_us
    period_s = period_us * 1e-6
    n_steps = scenario.duration_us // period_us
    tr = sim.truth
    prev_acc = np.zeros(6)
    prev_v = np.zeros(6)
    status, error = "completed", ""
    bar = Progress(scenario.duration_s, f"{scenario.name}/{ctrl_name}", progress)
    fast, loop_note = None, "python"
    if compiled is not False:
        try:
            from .compiled_loop import CompiledLoop

            fast = CompiledLoop(scenario, sim, controller, reference, columns, n_std, bool(delta_cols), model_idx,
                                deltas)
            if bar.enabled:
                sys.stderr.write("loading the compiled loop (the first run on a machine compiles it: ~30 s)\r")
                sys.stderr.flush()
            compile_s = fast.compile()  # outside the timed loop: the real-time factor is the loop's own
            loop_note = "compiled"
            if bar.enabled and compile_s > 2.0:
                sys.stderr.write(f"\ncompiled the closed loop in {compile_s:.0f} s (cached for the next runs)\n")
        except Exception as exc:  # noqa: BLE001 - not covered, or numba unusable here: fly the Python objects
            if compiled:
                log.close()
                raise
            fast = None
            why = str(exc) if isinstance(exc, NotImplementedError) else f"{type(exc).__name__}: {exc}"
            loop_note = f"python (compiled loop unavailable: {why})"
    wall0 = time.perf_counter()
    try:
        if fast is not None:
            fast.run(log, bar)
            n_steps = -1  # the compiled loop has flown the run: skip the Python one
        for k in range(n_steps + 1):
            t_s = sim.t_us * 1e-6
            meas.position_m[:] = tr.position_m
            meas.velocity_m_s[:] = tr.velocity_m_s
            meas.euler_rad[:] = tr.euler_rad
            meas.body_rates_rad_s[:] = tr.body_rates_rad_s
            meas.rotor_speed_rad_s[:] = tr.rotor_speed_rad_s
            meas.landed = tr.landed
            if meas.aero_force_N is not None:
                meas.aero_force_N[:] = tr.aero_force_N
                meas.aero_torque_N_m[:] = tr.aero_torque_N_m
            reference.sample(t_s, ref)
            cmd = controller.step(meas, ref, t_s)
            tel = controller.telemetry()
            # The pending row (previous step) gets its true delta now that the period has run.
            vel6 = np.concatenate((tr.velocity_m_s, tr.body_rates_rad_s))
            if have_pending:
                if delta_cols:
                    pending[n_std + n_tel:n_std + n_tel + 6] = (vel6 - prev_v) / period_s - prev_acc
                log.write_row(pending)
            _fill_row(row, t_s, tr, ref, cmd, tel, n)
            row[n_std:n_std + n_tel] = tel
            if esc is not None:
                base = n_std + n_tel + len(delta_cols)
                d_w, d_i = deltas.motor(tr.rotor_speed_rad_s, tr.motor_current_A, tr.motor_voltage_V)
                xw, xi = esc.xi_omega, esc.xi_current
                row[base:base + 8 * n] = np.concatenate((
                    xw[0], xw[1], xi[0], xi[1],
                    tr.rotor_speed_rad_s - tr.omega_ref_rad_s, tr.motor_current_A - tr.current_ref_A, d_w, d_i))
            if delta_cols:
                prev_acc[:] = tel[model_idx]
                row[n_std + n_tel:n_std + n_tel + 6] = np.nan
            prev_v[:] = vel6
            pending, row = row, pending
            have_pending = True
            if tr.crashed:
                status = "crashed"
                break
            if k == n_steps:
                break
            sim.set_actuators(cmd.u, armed=True)
            if k == 0:  # the t = 0 row gets the wind of the step that starts at t = 0 (above)
                sim.advance(phys_us)
                pending[wind_cols] = (*tr.wind_velocity_m_s, *tr.aero_force_N, *tr.aero_torque_N_m)
                if period_us > phys_us:
                    sim.advance(period_us - phys_us)
            else:
                sim.advance(period_us)
            sim.sensor_samples()  # nothing in process reads them: drop them, or they pile up over the flight
            bar.update(sim.t_us * 1e-6)
    except KeyboardInterrupt:
        status, error = "interrupted", "interrupted by the user (Ctrl-C)"
    except Exception as exc:  # the run failed: keep what was logged and say why
        status, error = "failed", f"{type(exc).__name__}: {exc}"
    finally:
        if fast is not None:
            if fast.status != "running":
                status = fast.status
            have_pending, pending = fast.has_pending, fast.pending_row
        if have_pending:
            log.write_row(pending)
        log.close()
        bar.close()
    wall_s = time.perf_counter() - wall0
    data = load_run_log(log_path)  # once: the summary and the report share it
    t_end_s, crash_reason = (fast.t_us * 1e-6, fast.crash_reason) if fast is not None else (sim.t_us * 1e-6,
                                                                                            tr.crash_reason)
    summary = summarize(scenario, out, status, error, wall_s, t_end_s, crash_reason, {"loop": loop_note}, log=data)
    code = summary["exit_code"]
    if write_report:
        _write_report(out, summary, data, figures=figures, early=early)
    if error and status == "failed":
        summary["traceback_hint"] = "see summary.json 'error'"
    return RunResult(out, summary, code, data)


REPORT_MAX_ROWS = 20_000  # a long flight's figures are drawn from every k-th row, at most this many


def load_run_log(path: Path) -> Mapping[str, np.ndarray]:
    """A run's log for its summary and report: read whole when it is small, else as LogColumns
    (a section's columns at a time), so that memory does not grow with the flight's length."""
    if log_size_bytes(path) <= WHOLE_READ_MAX_BYTES:
        return read_log(path)
    return LogColumns(path)


def report_view(log: Mapping[str, np.ndarray], path: Path) -> tuple[Mapping[str, np.ndarray], int]:
    """(the log the figures and tables are drawn from, the row stride): a LogColumns log becomes its
    every k-th row (k chosen for at most REPORT_MAX_ROWS rows), read in one pass; a dict stays itself."""
    if not isinstance(log, LogColumns):
        return log, 1
    n = log_row_count(path)
    every = max(1, -(-n // REPORT_MAX_ROWS))
    return read_log_columns(path, list(log.columns), every=every), every


def _fill_row(row: np.ndarray, t_s: float, tr, ref: FlatReference, cmd, tel: np.ndarray, n: int) -> None:
    p, r = tr.position_m, ref.position_m
    i = 0

    def put(values):
        nonlocal i
        k = len(values)
        row[i:i + k] = values
        i += k

    row[0] = t_s
    i = 1
    put(p)
    put(r)
    put(p - r)
    put(tr.velocity_m_s)
    put(ref.velocity_m_s)
    put(tr.euler_rad)
    put((np.nan, np.nan, ref.yaw_rad))  # phi_d, theta_d filled from the controller's telemetry below if known
    put(tr.body_rates_rad_s)
    put(tr.rotor_speed_rad_s)
    put(cmd.rotor_speed_ref_rad_s)
    put(tr.motor_current_A)
    put(tr.current_ref_A)
    put(tr.motor_voltage_V)
    put(cmd.U)
    put((tr.battery_voltage_V, tr.battery_current_A))
    put(tr.wind_velocity_m_s)
    put(tr.aero_force_N)
    put(tr.aero_torque_N_m)
    put(cmd.saturated)
    put(tr.voltage_saturated)
    put((1.0 if tr.landed else 0.0,))


def summarize(scenario: Scenario, out: Path, status: str, error: str, wall_s: float, sim_s: float,
              crash_reason: str, extra: dict[str, Any] | None = None, *,
              log: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Metrics and expectations of a run; writes ``out/summary.json``. ``log``: the run's log already read
    (``read_log(out / LOG_FILE)`` otherwise)."""
    if log is None:
        log = read_log(out / LOG_FILE)
    t_log = log.get("t_s")
    raw = raw_target_series(scenario.reference, t_log) if t_log is not None else None
    metrics = compute_metrics(log, raw_target_m=raw)
    metrics["crashed"] = status == "crashed"
    metrics["completed"] = status in ("completed", "crashed")
    metrics["real_time_factor"] = sim_s / wall_s if wall_s > 0 else None
    results = evaluate_expectations(metrics, scenario.expect)
    passed = status == "completed" and all(r["pass"] for r in results)
    exit_code = 0 if passed else (1 if status in ("completed", "crashed") else (130 if status == "interrupted" else 1))
    summary = {
        "scenario": scenario.name,
        "scenario_file": scenario.source_path,
        "controller": scenario.controller.name,
        "mode": "inprocess",
        "seed": scenario.seed,
        "status": status,
        "error": error or None,
        "crash_reason": crash_reason or None,
        "duration_s": sim_s,
        "wall_s": wall_s,
        **metrics,
        "expect": results,
        "pass": passed,
        "exit_code": exit_code,
        "log": LOG_FILE,
    }
    if extra:
        summary.update(extra)
    (out / "summary.json").write_text(json.dumps(_json_safe(summary), indent=2) + "\n")
    return summary


def _write_report(out: Path, summary: dict[str, Any], log: dict[str, np.ndarray] | None = None, *,
                  figures: bool = True, run_logs: dict[str, Any] | None = None, early: Any = None) -> None:
    """report.md (and, with ``figures``, its PNGs) from the run's log (read here only when not given).

    ``run_logs``: the MAVLink run's other logs already read (``offboard``, ``sim_truth``), for the report's
    estimate-vs-truth section. ``early``: the run's ``EarlyFigureWorkers`` (bridge.report), which draw
    the figures from ``log.f64`` when it was read whole (else they are ended and ``write_plots`` draws).
    """
    from .report import write_plots, write_report

    if log is None:
        log = load_run_log(out / LOG_FILE)
    whole = isinstance(log, dict)
    log, every = report_view(log, out / LOG_FILE)
    if every > 1:
        summary = {**summary, "report_row_stride": every}
    tel = [c for c in log if c not in standard_columns()]
    if not figures:
        drawn = []
    elif early is not None and whole:
        drawn = early.draw(out / LOG_FILE, out, tel)
    else:
        if early is not None:
            early.close()
        drawn = write_plots(log, out, tel)
    write_report(out, summary, drawn, log=log, draw=figures, run_logs=run_logs)


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value
