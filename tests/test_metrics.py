"""Run metrics on synthetic logs whose answers are known in closed form."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

from bridge.logging import STANDARD_COLUMNS
from bridge.metrics import compute_metrics, evaluate_expectations

DT = 1e-3


def make_log(duration_s: float = 10.0, **cols: np.ndarray | float) -> dict[str, np.ndarray]:
    """A log with every standard column zero (hover at the origin), overridden by ``cols``."""
    t = np.arange(int(round(duration_s / DT)) + 1) * DT
    log = {c: np.zeros_like(t) for c in STANDARD_COLUMNS}
    log["t_s"] = t
    for k, v in cols.items():
        log[k] = np.broadcast_to(np.asarray(v, dtype=float), t.shape).copy()
    for a in "xyz":
        log[f"e{a}_m"] = log[f"{a}_m"] - log[f"{a}_ref_m"]
    return log


def _time(duration_s: float = 10.0) -> np.ndarray:
    return np.arange(int(round(duration_s / DT)) + 1) * DT


def test_constant_error_gives_that_error_everywhere():
    log = make_log(x_ref_m=1.0, y_ref_m=1.0, z_ref_m=1.0, x_m=1.03, y_m=0.96, z_m=1.0)
    m = compute_metrics(log)
    assert m["final_position_error_m"] == pytest.approx(0.05)
    assert m["rms_position_error_m"] == pytest.approx(0.05)
    assert m["rms_error_x"] == pytest.approx(0.03)
    assert m["final_error_y"] == pytest.approx(0.04)  # magnitude, not signed
    assert m["rms_error_z"] == 0.0


def test_first_order_step_settles_at_tau_ln50_without_overshoot():
    tau, t_step = 0.5, 1.0
    t = _time(10.0)
    ref = np.where(t >= t_step, 2.0, 0.0)  # step of 2 m at t = 1 s on x
    x = np.where(t >= t_step, 2.0 * (1.0 - np.exp(-(t - t_step) / tau)), 0.0)
    m = compute_metrics(make_log(x_ref_m=ref, x_m=x))
    # |x - 2| = 2 exp(-t/tau) <= 0.02 * 2  <=>  t >= tau ln 50, measured from the step onset
    assert m["settling_time_x_s"] == pytest.approx(tau * math.log(50.0), abs=2 * DT)
    assert m["settling_time_s"] == m["settling_time_x_s"]  # y and z have no step: not in the max
    assert m["overshoot_x_pct"] == 0.0
    assert m["overshoot_y_pct"] is None and m["settling_time_y_s"] is None
    # after settling, the worst tracking error is the band edge (ref is already at 2)
    assert m["max_position_error_after_settling_m"] == pytest.approx(0.04, abs=1e-3)


def test_underdamped_step_overshoot_matches_the_second_order_formula():
    zeta, wn = 0.5, 4.0
    t = _time(10.0)
    wd = wn * math.sqrt(1 - zeta**2)
    phase = math.acos(zeta)
    resp = 1 - np.exp(-zeta * wn * t) * np.sin(wd * t + phase) / math.sqrt(1 - zeta**2)
    ref = np.where(t > 0, 1.0, -0.5)  # reference change of 1.5 m at the first sample
    m = compute_metrics(make_log(z_ref_m=ref, z_m=-0.5 + 1.5 * resp))
    expected = 100.0 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))  # 16.30 %
    assert m["overshoot_z_pct"] == pytest.approx(expected, rel=1e-3)
    # 2 % settling of this response lies between the envelope bound and 4/(zeta wn) + one period
    assert 1.0 < m["settling_time_z_s"] < 4.0 / (zeta * wn) + 2 * math.pi / wd


def test_an_error_that_never_stays_in_the_band_has_no_settling_time():
    t = _time(10.0)
    x = 1.0 + 0.1 * np.cos(2 * np.pi * t)  # oscillates +-10 % around the 1 m target, out of band at the end
    m = compute_metrics(make_log(x_ref_m=np.where(t > 0, 1.0, 0.0), x_m=x))
    assert m["settling_time_s"] is None
    assert m["max_position_error_after_settling_m"] is None
    assert m["overshoot_x_pct"] == pytest.approx(10.0, rel=1e-3)
    json.dumps(m, allow_nan=False)


def test_hover_without_a_step_reports_settling_as_not_applicable():
    m = compute_metrics(make_log(z_ref_m=1.0, z_m=1.0))
    assert m["settling_time_s"] is None
    assert all(m[f"overshoot_{a}_pct"] is None for a in "xyz")


def test_energy_of_a_constant_power_is_power_times_time():
    m = compute_metrics(make_log(5.0, v_bat_V=16.0, battery_current_A=10.0))
    assert m["energy_J"] == pytest.approx(16.0 * 10.0 * 5.0, rel=1e-12)


def test_saturation_fraction_counts_samples_with_any_motor_saturated():
    t = _time(8.0)
    sat3 = (t < 2.0).astype(float)
    sat1 = ((t >= 1.0) & (t < 3.0)).astype(float)  # overlaps motor 3 during [1, 2)
    m = compute_metrics(make_log(8.0, sat_motor_3=sat3, sat_motor_1=sat1))
    assert m["saturation_fraction"] == pytest.approx(3.0 / 8.0, abs=2 / t.size)
    assert m["saturation_time_s"] == pytest.approx(3.0, abs=2 * DT)


def test_peak_tilt_is_the_angle_between_body_and_world_z():
    t = _time(2.0)
    phi = np.where(np.abs(t - 1.0) < 1e-9, math.radians(45), 0.0)
    m = compute_metrics(make_log(2.0, phi_rad=phi, theta_rad=phi))
    assert m["peak_tilt_deg"] == pytest.approx(60.0)  # acos(cos45 cos45) = acos(1/2)
    assert compute_metrics(make_log(2.0, phi_rad=math.radians(30)))["peak_tilt_deg"] == pytest.approx(30.0)


def test_motor_errors_skip_the_first_second_and_nan_current_refs_are_not_invented():
    t = _time(5.0)
    err = np.where(t < 1.0, 100.0, 2.0)
    cols = {f"omega_ref_{i}_rad_s": 500.0 for i in range(1, 5)}
    cols |= {f"omega_{i}_rad_s": 500.0 + err * (1 if i % 2 else -1) for i in range(1, 5)}
    cols |= {f"current_ref_{i}_A": np.nan for i in range(1, 5)}
    m = compute_metrics(make_log(5.0, **cols))
    assert m["rms_motor_speed_error_rad_s"] == pytest.approx(2.0)
    assert m["rms_current_error_A"] is None  # open-loop ESC: no current reference
    cols |= {f"current_ref_{i}_A": 3.0 for i in range(1, 5)} | {f"current_{i}_A": 3.5 for i in range(1, 5)}
    assert compute_metrics(make_log(5.0, **cols))["rms_current_error_A"] == pytest.approx(0.5)


def test_estimator_error_is_measured_after_convergence():
    t = _time(6.0)
    log = make_log(6.0)
    log["xi2_x"] = np.where(t < 2.0, 5.0, 1.1)
    log["delta_x"] = np.full_like(t, 1.0)
    log["xi2_phi"] = np.where(t < 3.0, 7.0, 0.3)
    log["delta_phi"] = np.zeros_like(t)
    m = compute_metrics(log)
    assert m["estimator_rms_error_x"] == pytest.approx(0.1)
    assert m["estimator_rms_error_phi"] > 1.0  # its transient lasts to 3 s, past the default 2 s
    assert compute_metrics(log, convergence_time_s=3.0)["estimator_rms_error_phi"] == pytest.approx(0.3)
    assert "estimator_rms_error_y" not in m  # no estimator columns: no metric


def test_every_metric_is_json_serialisable_even_for_an_empty_or_nan_log():
    empty = {c: np.empty(0) for c in STANDARD_COLUMNS}
    m0 = compute_metrics(empty)
    json.dumps(m0, allow_nan=False)
    assert m0["final_position_error_m"] is None and m0["energy_J"] is None
    bad = make_log(3.0, x_m=np.nan, v_bat_V=np.nan)
    m1 = compute_metrics(bad)
    json.dumps(m1, allow_nan=False)
    assert m1["final_position_error_m"] is None and m1["energy_J"] is None
    for v in m1.values():
        assert v is None or isinstance(v, (bool, int, float))


@dataclass(frozen=True)
class Exp:
    metric: str
    max: float | None = None
    min: float | None = None
    equals: object = None


def test_expectations_pass_fail_and_missing_metrics():
    metrics = {"final_position_error_m": 0.01, "settling_time_s": None, "crashed": False, "peak_tilt_deg": 12.0}
    rows = evaluate_expectations(metrics, [
        Exp("final_position_error_m", max=0.02),
        Exp("peak_tilt_deg", min=1.0, max=10.0),
        Exp("settling_time_s", max=5.0),
        Exp("crashed", equals=False),
        {"metric": "no_such_metric", "max": 1.0},
    ])
    assert [(r["metric"], r["op"], r["pass"]) for r in rows] == [
        ("final_position_error_m", "<=", True),
        ("peak_tilt_deg", "<=", False),
        ("peak_tilt_deg", ">=", True),
        ("settling_time_s", "<=", False),  # not computable is not a pass
        ("crashed", "==", True),
        ("no_such_metric", "<=", False),
    ]
    assert rows[0]["limit"] == 0.02 and rows[0]["value"] == 0.01
    assert rows[3]["value"] is None and "note" in rows[3]
    assert rows[5]["note"] == "unknown metric"
    assert evaluate_expectations({"crashed": True}, [Exp("crashed", equals=False)])[0]["pass"] is False
    json.dumps(rows, allow_nan=False)


# --- honest figures: the raw target, the reference's own settling, the ESC estimators (issue 10)

from bridge.metrics import raw_target_series  # noqa: E402
from controllers.reference import ReferenceConfig, Step  # noqa: E402


def _shaped_step_log(duration_s: float, lag_s: float = 0.0, w: float = 2.0) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """x, y, z follow the paper's shaped unit step (w^3/(s+w)^3), the vehicle ``lag_s`` behind it."""
    t = _time(duration_s)
    step = Step((1.0, 1.0, 1.0), 0.0, bandwidth_rad_s=w)
    ref = np.array([step.sample(tk).position_m for tk in t])
    veh = np.array([step.sample(tk - lag_s).position_m for tk in t])
    cols = {f"{a}_ref_m": ref[:, j] for j, a in enumerate("xyz")} | {f"{a}_m": veh[:, j] for j, a in enumerate("xyz")}
    return make_log(duration_s, **cols), t


def test_raw_target_of_a_step_is_the_commanded_step_and_waypoints_the_next_corner():
    t = np.array([0.0, 0.5, 1.0, 2.0])
    step = raw_target_series(ReferenceConfig(type="step", start_m=(0.0, 0.0, 0.0), target_m=(1.0, 2.0, 3.0), t0_s=1.0), t)
    np.testing.assert_array_equal(step, [[0, 0, 0], [0, 0, 0], [1, 2, 3], [1, 2, 3]])
    wp = ReferenceConfig(type="waypoints", waypoints=((0.0, 0, 0, 0, 0), (1.0, 0, 0, 1, 0), (3.0, 2, 0, 1, 0)))
    np.testing.assert_array_equal(raw_target_series(wp, np.array([0.0, 0.5, 1.0, 2.0, 5.0])),
                                  [[0, 0, 1], [0, 0, 1], [2, 0, 1], [2, 0, 1], [2, 0, 1]])
    assert raw_target_series(ReferenceConfig(type="circle"), t) is None  # the circle is its own target


def test_error_to_the_raw_step_is_the_shaping_delay_while_the_shaped_error_is_zero():
    log, t = _shaped_step_log(10.0)
    raw = raw_target_series(ReferenceConfig(), t)  # the paper's step to (1, 1, 1) at t = 0
    m = compute_metrics(log, raw_target_m=raw)
    assert m["rms_position_error_m"] == 0.0 and m["final_position_error_m"] == 0.0
    # |p - target| = sqrt(3) (1 - s(t)): its RMS is that of the shaped step's complement, ~0.44 m over 10 s here
    s = np.array([Step((1.0, 0, 0), 0.0).sample(tk).position_m[0] for tk in t])
    expected = math.sqrt(3.0) * np.sqrt(np.mean((1.0 - s) ** 2))
    assert m["rms_position_error_raw_m"] == pytest.approx(expected, rel=1e-9)
    assert m["rms_position_error_raw_m"] > 0.3
    assert m["final_position_error_raw_m"] == pytest.approx(math.sqrt(3.0) * (1.0 - s[-1]), rel=1e-9)
    assert compute_metrics(log)["rms_position_error_raw_m"] is None  # no raw target given: not invented


def test_settling_lag_is_the_vehicles_delay_behind_its_reference():
    # The reference filter itself reaches the 2 % band of a unit step at x = w t = 7.52 (w = 2: 3.76 s).
    for lag in (0.0, 0.25):
        log, _ = _shaped_step_log(12.0, lag_s=lag)
        m = compute_metrics(log)
        assert m["reference_settling_time_s"] == pytest.approx(3.758, abs=2 * DT)
        assert m["settling_time_s"] == pytest.approx(3.758 + lag, abs=2 * DT)
        assert m["settling_lag_s"] == pytest.approx(lag, abs=2 * DT)
    assert compute_metrics(make_log(z_ref_m=1.0, z_m=1.0))["settling_lag_s"] is None  # nothing steps


def test_esc_estimator_error_is_measured_against_the_size_of_delta():
    t = _time(6.0)
    cols = {}
    for i in range(1, 5):
        cols[f"delta_omega_{i}"] = 380.0 + 20.0 * np.sin(2 * np.pi * t)  # std 20/sqrt(2)
        cols[f"xi_omega2_{i}"] = 5.0 * t  # the printed lambda_omega2 = 5 rad/s^3 ramp
        cols[f"delta_i_{i}"] = np.where(np.arange(t.size) % 2, 10.0, -10.0)  # zero-mean, std 10
        cols[f"xi_i2_{i}"] = np.zeros_like(t)
    m = compute_metrics(make_log(6.0, **cols))
    late = t >= 2.0
    err = (5.0 * t - 380.0 - 20.0 * np.sin(2 * np.pi * t))[late]
    assert m["esc_estimator_rms_error_omega_rad_s2"] == pytest.approx(float(np.sqrt(np.mean(err ** 2))), rel=1e-9)
    assert m["esc_delta_omega_std_rad_s2"] == pytest.approx(20.0 / math.sqrt(2.0), rel=1e-3)
    assert m["esc_estimator_rms_error_i_A_s"] == pytest.approx(10.0) and m["esc_delta_i_std_A_s"] == pytest.approx(10.0)
    empty = compute_metrics(make_log(6.0))
    assert empty["esc_estimator_rms_error_omega_rad_s2"] is None and empty["esc_delta_i_std_A_s"] is None
