"""Scalar metrics of a run log and their check against a scenario's expectations.

``compute_metrics(log)`` takes the column dict of ``bridge.logging.read_log``
(architecture.md "Log") and returns plain floats/bools/None, JSON-serialisable
with ``allow_nan=False``: a metric that cannot be computed (column absent, no
samples in its window, never settled) is ``None``, never a made-up number.

Definitions (the replication's own figures, equations.md section 8):

- position error ``e = p - p_ref`` (columns ``ex_m``.. or computed from
  ``x_m - x_ref_m``); ``final_*`` at the last sample, ``rms_*`` over the run.
- settling: per axis with a reference change ``step = r_final - r_initial``
  (``|step| > 1e-9`` m), the band is ``settle_band_fraction * |step|`` around
  ``r_final``; the axis settles at the first sample after which
  ``|p - r_final|`` stays within the band. The time is measured from the onset
  of that axis's reference change (first sample where the reference has left
  its initial value); ``settling_time_s`` is the max over the stepped axes and
  ``None`` if any stepped axis never settles or no axis steps.
- overshoot: ``max(0, max_t sign(step)(p - r_final)) / |step| * 100`` per axis,
  ``None`` for an axis without a step.
- motor and current errors are RMS over all motors after the first second.
- estimator error: RMS of ``xi2_c - delta_c`` after ``convergence_time_s``
  (default 2 s) for every channel c with both columns; the ESC's estimators
  (``esc_estimator_rms_error_omega_rad_s2``: ``xi_omega2_i - delta_omega_i``,
  ``esc_estimator_rms_error_i_A_s``: ``xi_i2_i - delta_i_i``, over all
  motors) next to the standard deviation of the delta they estimate
  (``esc_delta_*_std_*``), so that an error can be read against the size of
  what is estimated (Figs. 13-14).

Honest figures (issue 10): the log's ``*_ref_m`` is the *shaped* reference,
which the vehicle tracks within millimetres while the reference itself lags
the commanded step by seconds. So:

- ``raw_target_m`` (``raw_target_series``): the unshaped target the scenario
  commands (a step: ``start_m`` before ``t0_s``, ``target_m`` from then on);
  ``rms_position_error_raw_m`` and ``final_position_error_raw_m`` are the
  errors against it (None when the reference has no unshaped form, e.g. a
  circle). The RMS against the raw target is dominated by the reference
  filter's own delay: it says how fast the commanded move is, not how well
  it is tracked.
- ``reference_settling_time_s``: when the shaped reference itself enters the
  settling band for good (same band, same onset, max over the stepped axes);
  ``settling_time_s`` is the vehicle's; ``settling_lag_s`` = vehicle minus
  reference, the part of the settling time the controller is responsible for.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from controllers.reference import ReferenceConfig

AXES = ("x", "y", "z")
ESTIMATOR_CHANNELS = ("x", "y", "z", "phi", "theta", "psi")
DEFAULT_CONVERGENCE_TIME_S = 2.0
TRANSIENT_SKIP_S = 1.0  # motor/current errors exclude the spin-up of the first second
STEP_EPS_M = 1e-9


def _num(x: float | np.floating | None) -> float | None:
    """float, or None when not finite (JSON has no NaN)."""
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def _rms(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    if a.size == 0:
        return None
    return _num(np.sqrt(np.mean(a * a)))


def _rms_of_parts(parts: Iterable[np.ndarray]) -> float | None:
    """_rms of the parts joined, without joining them: the finite values' squares summed part by part."""
    total, count = 0.0, 0
    for a in parts:
        a = a[np.isfinite(a)]
        total += float(np.sum(a * a))
        count += int(a.size)
    return _num(math.sqrt(total / count)) if count else None


def _motor_indices(log: Mapping[str, np.ndarray], prefix: str, suffix: str) -> list[int]:
    """1-based motor indices i for which ``{prefix}{i}{suffix}`` is a column."""
    out: list[int] = []
    i = 1
    while f"{prefix}{i}{suffix}" in log:
        out.append(i)
        i += 1
    return out


def _position_errors(log: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    errs: dict[str, np.ndarray] = {}
    for a in AXES:
        if f"e{a}_m" in log:
            errs[a] = np.asarray(log[f"e{a}_m"], dtype=float)
        elif f"{a}_m" in log and f"{a}_ref_m" in log:
            errs[a] = np.asarray(log[f"{a}_m"], dtype=float) - np.asarray(log[f"{a}_ref_m"], dtype=float)
    return errs


def _settling_axis(t: np.ndarray, pos: np.ndarray, ref: np.ndarray, fraction: float
                   ) -> tuple[float | None, float | None, float | None]:
    """(settling duration s, absolute settling time s, overshoot %) for one axis; None when n/a."""
    r0, rf = float(ref[0]), float(ref[-1])
    step = rf - r0
    if not (math.isfinite(step) and abs(step) > STEP_EPS_M):
        return None, None, None
    moved = np.nonzero(np.abs(ref - r0) > STEP_EPS_M)[0]
    t_onset = float(t[moved[0]]) if moved.size else float(t[0])
    dev = pos - rf
    signed = np.sign(step) * dev
    finite = signed[np.isfinite(signed)]
    overshoot = _num(max(0.0, float(finite.max())) / abs(step) * 100.0) if finite.size else None
    outside = ~(np.abs(dev) <= fraction * abs(step))  # NaN counts as outside
    if outside[-1]:
        return None, None, overshoot
    idx = np.nonzero(outside)[0]
    k = int(idx[-1]) + 1 if idx.size else 0
    t_settle = float(t[k])
    return max(0.0, t_settle - t_onset), t_settle, overshoot


def raw_target_series(reference: ReferenceConfig, t_s: np.ndarray) -> np.ndarray | None:
    """(n, 3) unshaped target [m] at the times ``t_s``: what the scenario commands before shaping.

    step, min_jerk: ``start_m`` before ``t0_s``, ``target_m`` from ``t0_s`` on
    (the paper's x_ref = y_ref = z_ref = 1 m step). waypoints: the waypoint the
    reference is heading for (the next one whose time is still ahead; the last
    one after it). circle: None (the circle is the target; there is nothing
    unshaped to compare with).
    """
    t = np.asarray(t_s, dtype=float)
    if reference.type in ("step", "min_jerk"):
        out = np.empty((t.size, 3))
        after = t >= reference.t0_s
        out[:] = np.asarray(reference.start_m, float)
        out[after] = np.asarray(reference.target_m, float)
        return out
    if reference.type == "waypoints" and reference.waypoints:
        times = np.array([w[0] for w in reference.waypoints], float)
        pts = np.array([w[1:4] for w in reference.waypoints], float)
        k = np.searchsorted(times, t, side="right")  # first waypoint strictly ahead of t
        return pts[np.minimum(k, len(times) - 1)]
    return None


def _band_entry(t: np.ndarray, y: np.ndarray, r_final: float, band: float) -> float | None:
    """First time after which |y - r_final| stays <= band (NaN counts as outside); None if it never does."""
    outside = ~(np.abs(y - r_final) <= band)
    if outside[-1]:
        return None
    idx = np.nonzero(outside)[0]
    return float(t[int(idx[-1]) + 1 if idx.size else 0])


def _prefetch(log: Mapping[str, np.ndarray], names: Iterable[str]) -> None:
    """Ask a lazily read log (bridge.logging.LogColumns) for the columns of the next section in one pass."""
    fetch = getattr(log, "prefetch", None)
    if fetch is not None:
        fetch(list(names))


def _pair(log: Mapping[str, np.ndarray], a: str, b: str) -> tuple[np.ndarray, np.ndarray]:
    """Columns a and b as float arrays (read together from a LogColumns log)."""
    _prefetch(log, [a, b])
    return np.asarray(log[a], float), np.asarray(log[b], float)


def compute_metrics(log: Mapping[str, np.ndarray], *, settle_band_fraction: float = 0.02,
                    convergence_time_s: float | None = None,
                    raw_target_m: np.ndarray | None = None) -> dict[str, Any]:
    """Scalar metrics of one run (see the module docstring); values are float, bool, int or None.

    ``raw_target_m``: (n, 3) unshaped target per log row (``raw_target_series``)
    or None; the ``*_raw_m`` metrics are None without it.
    """
    conv_s = DEFAULT_CONVERGENCE_TIME_S if convergence_time_s is None else float(convergence_time_s)
    # Each section names its columns first: a LogColumns log reads them in one pass (and drops the last
    # section's), so memory is one section's columns; a plain dict ignores this.
    _prefetch(log, ["t_s", *(f"e{a}_m" for a in AXES)])
    t = np.asarray(log.get("t_s", np.empty(0)), dtype=float)
    n = int(t.size)
    m: dict[str, Any] = {"n_samples": n,
                         "duration_s": _num(t[-1] - t[0]) if n else None}
    t0 = float(t[0]) if n else 0.0

    # --- position tracking
    errs = _position_errors(log) if n else {}
    for a in AXES:
        e = errs.get(a)
        m[f"rms_error_{a}"] = _rms(e) if e is not None else None
        m[f"final_error_{a}"] = _num(abs(e[-1])) if e is not None else None
    if n and len(errs) == 3:
        enorm = np.sqrt(errs["x"] ** 2 + errs["y"] ** 2 + errs["z"] ** 2)
        m["final_position_error_m"] = _num(enorm[-1])
        m["rms_position_error_m"] = _rms(enorm)
    else:
        enorm = None
        m["final_position_error_m"] = None
        m["rms_position_error_m"] = None
    # --- against the unshaped target (module docstring, "Honest figures")
    raw = None if raw_target_m is None else np.asarray(raw_target_m, dtype=float)
    _prefetch(log, [f"{a}_m" for a in AXES])
    if n and raw is not None and raw.shape == (n, 3) and all(f"{a}_m" in log for a in AXES):
        p = np.column_stack([np.asarray(log[f"{a}_m"], float) for a in AXES])
        eraw = np.sqrt(np.sum((p - raw) ** 2, axis=1))
        m["final_position_error_raw_m"] = _num(eraw[-1])
        m["rms_position_error_raw_m"] = _rms(eraw)
    else:
        m["final_position_error_raw_m"] = None
        m["rms_position_error_raw_m"] = None

    # --- settling and overshoot
    settle: dict[str, float | None] = {}
    settle_abs: list[float | None] = []
    ref_settle: list[float | None] = []
    for a in AXES:
        _prefetch(log, [f"{a}_m", f"{a}_ref_m"])
        pos, ref = log.get(f"{a}_m"), log.get(f"{a}_ref_m")
        if n and pos is not None and ref is not None:
            ref_a = np.asarray(ref, float)
            dur, t_abs, ov = _settling_axis(t, np.asarray(pos, float), ref_a, settle_band_fraction)
            stepped = abs(float(ref[-1]) - float(ref[0])) > STEP_EPS_M
        else:
            dur, t_abs, ov, stepped = None, None, None, False
        m[f"overshoot_{a}_pct"] = ov
        m[f"settling_time_{a}_s"] = dur
        if stepped:
            settle[a] = dur
            settle_abs.append(t_abs)
            # The shaped reference's own settling, same band and onset as the vehicle's.
            r0, rf = float(ref_a[0]), float(ref_a[-1])
            moved = np.nonzero(np.abs(ref_a - r0) > STEP_EPS_M)[0]
            t_on = float(t[moved[0]]) if moved.size else float(t[0])
            t_r = _band_entry(t, ref_a, rf, settle_band_fraction * abs(rf - r0))
            ref_settle.append(None if t_r is None else max(0.0, t_r - t_on))
    if ref_settle and all(v is not None for v in ref_settle):
        m["reference_settling_time_s"] = _num(max(v for v in ref_settle if v is not None))
    else:
        m["reference_settling_time_s"] = None
    if settle and all(v is not None for v in settle.values()):
        m["settling_time_s"] = _num(max(v for v in settle.values() if v is not None))
        t_settled = max(v for v in settle_abs if v is not None)
        after = t >= t_settled
        m["max_position_error_after_settling_m"] = (
            _num(np.nanmax(enorm[after])) if enorm is not None and after.any() else None)
    else:
        m["settling_time_s"] = None
        m["max_position_error_after_settling_m"] = None
    del errs, enorm  # a long flight's summary keeps one section's columns at a time
    ts, tr_ = m["settling_time_s"], m["reference_settling_time_s"]
    m["settling_lag_s"] = _num(ts - tr_) if ts is not None and tr_ is not None else None

    # --- motors (after the first second)
    late = t >= t0 + TRANSIENT_SKIP_S if n else np.zeros(0, bool)
    idx_w = [i for i in _motor_indices(log, "omega_", "_rad_s") if f"omega_ref_{i}_rad_s" in log]
    if n and idx_w and late.any():
        m["rms_motor_speed_error_rad_s"] = _rms_of_parts(
            np.subtract(*_pair(log, f"omega_{i}_rad_s", f"omega_ref_{i}_rad_s"))[late] for i in idx_w)
    else:
        m["rms_motor_speed_error_rad_s"] = None
    idx_i = [i for i in _motor_indices(log, "current_", "_A") if f"current_ref_{i}_A" in log]
    if n and idx_i and late.any():
        # NaN references (no current loop) drop out; all NaN -> None
        m["rms_current_error_A"] = _rms_of_parts(
            np.subtract(*_pair(log, f"current_{i}_A", f"current_ref_{i}_A"))[late] for i in idx_i)
    else:
        m["rms_current_error_A"] = None

    sat_cols = [f"sat_motor_{i}" for i in _motor_indices(log, "sat_motor_", "")]
    _prefetch(log, sat_cols)
    if n and sat_cols:
        sat_any = np.zeros(n, dtype=bool)
        for c in sat_cols:
            sat_any |= np.asarray(log[c], float) > 0.5
        m["saturation_fraction"] = float(np.mean(sat_any))
        # Each sample stands for one controller period: count * median step.
        dt = float(np.median(np.diff(t))) if n > 1 else 0.0
        m["saturation_time_s"] = _num(float(np.count_nonzero(sat_any)) * dt)
        del sat_any
    else:
        m["saturation_fraction"] = None
        m["saturation_time_s"] = None

    # --- attitude and energy
    _prefetch(log, ["phi_rad", "theta_rad", "v_bat_V", "battery_current_A"])
    if n and "phi_rad" in log and "theta_rad" in log:
        c = np.cos(np.asarray(log["phi_rad"], float)) * np.cos(np.asarray(log["theta_rad"], float))
        tilt = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))  # angle between body z and world z
        m["peak_tilt_deg"] = _num(np.nanmax(tilt)) if np.isfinite(tilt).any() else None
        del c, tilt
    else:
        m["peak_tilt_deg"] = None
    if n > 1 and "v_bat_V" in log and "battery_current_A" in log:
        power = np.asarray(log["v_bat_V"], float) * np.asarray(log["battery_current_A"], float)
        m["energy_J"] = _num(np.trapezoid(power, t))
        del power
    else:
        m["energy_J"] = None

    # --- super-twisting estimators: xi2 -> delta (equations.md section 6)
    conv = t >= t0 + conv_s if n else np.zeros(0, bool)
    for ch in ESTIMATOR_CHANNELS:
        if f"xi2_{ch}" in log and f"delta_{ch}" in log:
            d = np.subtract(*_pair(log, f"xi2_{ch}", f"delta_{ch}"))
            m[f"estimator_rms_error_{ch}"] = _rms(d[conv]) if n and conv.any() else None
    # --- the ESC's super-twisting estimators: xi_2 -> delta over all motors (equations.md section 7)
    for key, xi, delta, unit in (("omega", "xi_omega2_", "delta_omega_", "rad_s2"), ("i", "xi_i2_", "delta_i_", "A_s")):
        idx = [i for i in _motor_indices(log, xi, "") if f"{delta}{i}" in log]
        if n and idx and conv.any():
            errs_i, ds_ok = [], []
            for i in idx:
                x_i, d_i = (c[conv] for c in _pair(log, f"{xi}{i}", f"{delta}{i}"))
                errs_i.append(x_i - d_i)
                ds_ok.append(d_i[np.isfinite(d_i)])
                del x_i, d_i
            m[f"esc_estimator_rms_error_{key}_{unit}"] = _rms_of_parts(errs_i)
            del errs_i
            ds = np.concatenate(ds_ok)
            del ds_ok
            m[f"esc_delta_{key}_std_{unit}"] = _num(np.std(ds)) if ds.size else None
            del ds
        else:
            m[f"esc_estimator_rms_error_{key}_{unit}"] = None
            m[f"esc_delta_{key}_std_{unit}"] = None
    return m


def _attr(obj: Any, name: str) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(name)
    return getattr(obj, name, None)


def _check(op: str, value: Any, limit: Any) -> bool:
    if value is None:
        return False
    if op == "==":
        if isinstance(value, bool) or isinstance(limit, bool) or isinstance(value, str) or isinstance(limit, str):
            return bool(value == limit)
        return math.isclose(float(value), float(limit), rel_tol=1e-9, abs_tol=1e-12)
    v, lim = float(value), float(limit)
    if not math.isfinite(v):
        return False
    return v <= lim if op == "<=" else v >= lim


def evaluate_expectations(metrics: Mapping[str, Any], expectations: Iterable[Any]) -> list[dict[str, Any]]:
    """One result row per bound: ``{metric, op, limit, value, pass}`` (op ``<=``, ``>=``, ``==``).

    An expectation is any object (or mapping) with ``metric`` and optional
    ``max``/``min``/``equals``. A metric that is missing or None fails its
    bound (the row says ``value: None`` and carries a ``note``).
    """
    rows: list[dict[str, Any]] = []
    for exp in expectations:
        name = str(_attr(exp, "metric"))
        value = metrics.get(name)
        note = None
        if name not in metrics:
            note = "unknown metric"
        elif value is None:
            note = "metric could not be computed"
        bounds = [(op, _attr(exp, key)) for op, key in (("<=", "max"), (">=", "min"), ("==", "equals"))]
        bounds = [(op, lim) for op, lim in bounds if lim is not None]
        if not bounds:
            bounds = [("defined", None)]
        for op, lim in bounds:
            ok = value is not None if op == "defined" else _check(op, value, lim)
            row: dict[str, Any] = {"metric": name, "op": op, "limit": lim, "value": value, "pass": bool(ok)}
            if note:
                row["note"] = note
            rows.append(row)
    return rows
