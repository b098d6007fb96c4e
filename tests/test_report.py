"""Plots, report.md and compare.md are written from a log, and say what they could not draw."""

from __future__ import annotations

import re
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from bridge.logging import STANDARD_COLUMNS, LogWriter, read_log
from bridge.metrics import compute_metrics, evaluate_expectations
from bridge.report import FIGURE_KEYS, FigureResult, decimate, write_comparison, write_plots, write_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CHANNELS = ("x", "y", "z", "phi", "theta", "psi")
OUTER_TEL = tuple(f"{p}_{c}" for c in CHANNELS for p in ("e2", "xi1", "xi2", "delta"))
MOTOR_TEL = tuple(f"{p}_{i}" for i in range(1, 5)
                  for p in ("xi_omega1", "xi_omega2", "xi_i1", "xi_i2", "delta_omega", "delta_i"))


def synthetic_log(n: int = 400, dt: float = 0.01, telemetry: tuple[str, ...] = OUTER_TEL + MOTOR_TEL,
                  seed: int = 0, gain: float = 1.0) -> dict[str, np.ndarray]:
    """A smooth step to (1, 1, 1) with every standard column and the given telemetry columns."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    s = 1.0 - np.exp(-gain * t) * (1.0 + gain * t)
    log = {c: 0.01 * rng.standard_normal(n) for c in STANDARD_COLUMNS + telemetry}
    log["t_s"] = t
    for a in "xyz":
        log[f"{a}_ref_m"] = 1.0 - np.exp(-2.0 * t)
        log[f"{a}_m"] = s
        log[f"e{a}_m"] = s - log[f"{a}_ref_m"]
    for i in range(1, 5):
        log[f"omega_ref_{i}_rad_s"] = 500.0 + 10 * np.sin(t)
        log[f"omega_{i}_rad_s"] = log[f"omega_ref_{i}_rad_s"] + rng.standard_normal(n)
        log[f"sat_motor_{i}"] = (t < 0.2).astype(float)
    log["v_bat_V"] = np.full(n, 16.0)
    log["battery_current_A"] = np.full(n, 12.0)
    return log


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    log = synthetic_log()
    figs = write_plots(log, out, OUTER_TEL + MOTOR_TEL)
    return out, log, figs


def test_every_paper_figure_is_drawn_from_a_complete_log(full_run):
    out, _, figs = full_run
    keys = [f.key for f in figs]
    assert tuple(keys) == FIGURE_KEYS
    for k in ("fig04_wind", "fig05_trajectory_3d", "fig06_position", "fig07_velocity", "fig08_attitude",
              "fig09_rates", "fig10_motor_speed", "fig11_current", "fig12_estimators",
              "fig12b_estimators_attitude", "fig13_motor_speed_estimators", "fig14_current_estimators"):
        assert k in keys
    for f in figs:
        assert f.filename is not None, f
        data = (out / f.filename).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 5000


def test_report_embeds_existing_figures_and_shows_the_expectation_verdicts(full_run):
    out, log, figs = full_run
    metrics = compute_metrics(log)
    exps = evaluate_expectations(metrics, [{"metric": "final_position_error_m", "max": 0.5},
                                           {"metric": "peak_tilt_deg", "max": 0.0001}])
    summary = {"scenario": "paper_5_2", "controller": "robust", "seed": 42, "crashed": False,
               "metrics": metrics, "expectations": exps}
    path = write_report(out, summary, figs)
    text = path.read_text()
    assert path.name == "report.md"
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert len(links) == len(figs)
    for rel in links:
        assert not Path(rel).is_absolute() and (out / rel).stat().st_size > 0
    assert "paper_5_2" in text and "robust" in text and "| seed | 42 |" in text
    assert "1/2 passed" in text and "**FAIL**" in text and "| pass |" in text
    assert "| final_position_error_m |" in text


def test_metrics_that_cannot_be_computed_read_n_a_not_a_number(tmp_path):
    log = synthetic_log(n=200, telemetry=())
    log["x_m"] = 1.0 + 0.2 * np.cos(np.arange(200))  # never settles
    metrics = compute_metrics(log)
    assert metrics["settling_time_s"] is None
    text = write_report(tmp_path, {"scenario": "s", "controller": "nominal", "seed": 1, "metrics": metrics},
                        []).read_text()
    assert re.search(r"\| settling_time_s \| n/a \|", text)
    assert "| crashed | n/a |" in text  # the summary did not say: not "no"


def test_missing_estimator_columns_skip_figures_and_the_report_says_so(tmp_path):
    # e.g. the PX4 PID baseline: no estimators, no e2; the log goes through the binary log on disk
    log = synthetic_log(n=200, telemetry=("xi1_x",))
    cols = list(log)
    with LogWriter(tmp_path / "log.f64", cols) as w:
        for row in np.column_stack([log[c] for c in cols]):
            w.write_row(row)
    back = read_log(tmp_path / "log.f64")
    wanted = ("fig06_position", "fig07_velocity", "fig09_rates", "fig12_estimators", "fig12b_estimators_attitude",
              "fig13_motor_speed_estimators", "fig14_current_estimators")
    figs = write_plots(back, tmp_path, ("xi1_x",), only=wanted)
    assert all(isinstance(f, FigureResult) for f in figs)
    by_key = {f.key: f for f in figs}
    assert set(by_key) == set(wanted)
    assert by_key["fig06_position"].filename == "fig06_position.png"
    for k in ("fig12_estimators", "fig12b_estimators_attitude", "fig13_motor_speed_estimators",
              "fig14_current_estimators"):  # xi1_x alone is not an estimator set
        assert by_key[k].filename is None and by_key[k].note
        assert not (tmp_path / f"{k}.png").exists()
    assert by_key["fig07_velocity"].filename and "v - v_ref" in by_key["fig07_velocity"].note
    assert by_key["fig09_rates"].filename and "e2" in by_key["fig09_rates"].note
    text = write_report(tmp_path, {"scenario": "s", "controller": "px4_pid", "seed": 0}, figs).read_text()
    assert "Figures not drawn" in text
    assert "fig13_motor_speed_estimators" in text and "absent" in text
    assert "No metrics" in text and "no expectations" in text


def test_comparison_has_one_table_with_one_row_per_controller(tmp_path):
    runs = []
    for k, (label, crashed) in enumerate((("robust", False), ("nominal", False), ("px4_pid", True))):
        log = synthetic_log(n=300, telemetry=(), seed=k, gain=1.0 + k)
        summary = {"scenario": "paper_5_2", "controller": label, "crashed": crashed,
                   "crash_reason": "tilt > 80 deg" if crashed else None}
        if k == 0:
            summary["metrics"] = compute_metrics(log)
        runs.append((label, log, summary))
    path = write_comparison(tmp_path, runs)
    text = path.read_text()
    table = [ln for ln in text.splitlines() if ln.startswith("|")]
    assert len(table) == 2 + 3  # header, rule, one row per controller
    assert sum(1 for ln in text.splitlines() if ln.startswith("|---")) == 1  # ONE table
    header = [c.strip() for c in table[0].strip("|").split("|")]
    assert header[0] == "controller" and header[-1] == "crashed"
    assert {"settling [s]", "peak tilt [deg]", "motor sat. [s]", "energy [J]", "RMS e_z [m]",
            "final e_x [m]", "overshoot y [%]"} <= set(header)
    rows = {r.strip("|").split("|")[0].strip(): [c.strip() for c in r.strip("|").split("|")] for r in table[2:]}
    assert set(rows) == {"robust", "nominal", "px4_pid"}
    assert rows["px4_pid"][-1].startswith("yes") and rows["robust"][-1] == "no"
    i_sat = header.index("motor sat. [s]")
    assert float(rows["nominal"][i_sat]) == pytest.approx(0.2, abs=0.011)  # 20 saturated samples of 10 ms
    for rel in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
        assert (tmp_path / rel).read_bytes().startswith(PNG_MAGIC)
    assert {"compare_position.png", "compare_tilt.png", "compare_motor_speed.png"} <= {
        p.name for p in tmp_path.iterdir()}


def test_decimation_bounds_points_and_keeps_the_envelope():
    t = np.arange(200_001) * 1e-4
    y = np.sin(t) + 0.5 * np.where(np.arange(t.size) % 2 == 0, 1.0, -1.0)  # chattering: alternate samples
    y[123_457] = 9.0  # one spike
    td, yd = decimate(t, y, 5000)
    assert td.size <= 5000 and np.all(np.diff(td) > 0)
    assert yd.max() == 9.0 and yd.min() == y.min()  # plain striding would drop the spike and half the band
    assert decimate(t[:100], y[:100])[1].size == 100


def test_unknown_figure_keys_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="fig99"):
        write_plots(synthetic_log(n=10), tmp_path, (), only=("fig99_nothing",))


def test_flat_runner_summaries_are_read_like_nested_ones(tmp_path):
    log = synthetic_log(n=120, telemetry=())
    metrics = compute_metrics(log)
    exps = evaluate_expectations(metrics, [{"metric": "peak_tilt_deg", "max": 90.0}])
    flat = {"scenario": "hover", "controller": "nominal", "seed": 3, "status": "failed", "error": "ValueError: x",
            "crash_reason": None, **metrics, "crashed": False, "completed": False, "expect": exps, "pass": False}
    text = write_report(tmp_path, flat, []).read_text()
    assert "| status | failed |" in text and "| crashed | no |" in text
    assert "| peak_tilt_deg |" in text and "1/1 passed" in text
    assert text.count("| energy_J |") == 1  # a metric is listed once, in the metrics table
    cmp_text = write_comparison(tmp_path, [("nominal", log, flat)]).read_text()
    row = [ln for ln in cmp_text.splitlines() if ln.startswith("| nominal")][0]
    assert row.rstrip(" |").endswith("no (run failed)")


# ----------------------------------------------------------------------------- runs through MAVLink / PX4

STEP_US = 4000
OFFSET_US = 1_000_000  # a nolockstep PX4: its clock runs 1 s ahead of the simulator's
EST_BIAS = (0.001, -0.002, 0.003)  # what the fake estimator gets wrong, per axis [m]
ULG_BIAS = (0.004, 0.005, 0.006)  # PX4's logged estimate minus the truth, world frame [m]


def _truth_xyz(t_us: np.ndarray) -> np.ndarray:
    t = t_us * 1e-6
    return np.column_stack([np.sin(3.0 * t), 0.5 * np.cos(2.0 * t), 1.0 - np.exp(-t)])  # ~m/s: a bad join shows


def _write_log(path: Path, cols: dict[str, np.ndarray]) -> None:
    names = list(cols)
    with LogWriter(path, names) as w:
        for row in np.column_stack([cols[c] for c in names]):
            w.write_row(row)


def _ulog_msg(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), kind[0]) + payload


def _ulog_bytes(t_us: np.ndarray, ned: np.ndarray) -> bytes:
    """A minimal valid ULog v1: header, flag bits, one format, one subscription, vehicle_local_position data."""
    out = b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", 0)
    out += _ulog_msg(b"B", bytes(40))  # no (in)compatible flags
    out += _ulog_msg(b"F", b"vehicle_local_position:uint64_t timestamp;uint64_t timestamp_sample;"
                           b"float x;float y;float z;")
    out += _ulog_msg(b"A", struct.pack("<BH", 0, 7) + b"vehicle_local_position")
    for t, (x, y, z) in zip(t_us, ned):  # published 1 ms after the sample, as PX4 does
        out += _ulog_msg(b"D", struct.pack("<HQQfff", 7, int(t) + 1000, int(t), x, y, z))
    return out


def fake_mavlink_run(out: Path, *, ulg: bytes | None = None, n: int = 500) -> dict:
    """A run directory as ``--mode px4`` leaves it (log.f64, offboard.f64, sim_truth.f64), no PX4 needed."""
    t_sim = (np.arange(2 * n + 100) + 1) * STEP_US  # the simulator's HIL steps
    truth = _truth_xyz(t_sim)
    off = np.full(t_sim.size, float(OFFSET_US))
    off[:5] = np.nan  # before the first actuator message the offset is unknown
    _write_log(out / "sim_truth.f64", {"time_usec": t_sim.astype(float), "x_m": truth[:, 0], "y_m": truth[:, 1],
                                       "z_m": truth[:, 2], "autopilot_clock_offset_us": off})
    k = np.arange(n) * 2 + 50  # the companion at half the HIL rate, from step 50 on
    t_comp = t_sim[k] + OFFSET_US  # its time_usec: PX4's clock
    est = truth[k] + np.array(EST_BIAS)
    _write_log(out / "offboard.f64", {"t_s": (t_comp - t_comp[0]) * 1e-6, "time_usec": t_comp.astype(float),
                                      "x_m": est[:, 0], "y_m": est[:, 1], "z_m": est[:, 2]})
    _write_log(out / "log.f64", synthetic_log(n=n, telemetry=()))
    if ulg is not None:
        (out / "px4.ulg").write_bytes(ulg)
    return {"scenario": "paper_px4", "controller": "robust", "seed": 0, "mode": "px4", "status": "completed",
            "rms_error_x": 0.01, "interface": "rates",
            "px4": {"version": "v1.13", "lockstep": False, "state_source": "ekf2_vision"}}


def _valid_ulg() -> bytes:
    t_sim = (np.arange(1100) + 1) * STEP_US
    enu = _truth_xyz(t_sim) + np.array(ULG_BIAS)
    ned = np.column_stack([enu[:, 1], enu[:, 0], -enu[:, 2]])  # x_ned = y_world, y_ned = x_world, z_ned = -z
    return _ulog_bytes(t_sim + OFFSET_US, ned)


def _metric(text: str, name: str) -> float:
    return float(re.search(rf"\| {name} \| ([^ |]+) \|", text).group(1))


def test_a_px4_run_gets_fig15_the_state_source_and_the_estimate_error(tmp_path):
    summary = fake_mavlink_run(tmp_path, ulg=_valid_ulg())
    text = write_report(tmp_path, summary, []).read_text()
    for name in ("fig15_px4_position.png", "fig_estimate_vs_truth.png"):
        data = (tmp_path / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 5000
        assert f"]({name})" in text
    assert "paper Fig. 15" in text
    assert "flew on **ekf2_vision**" in text and "EKF2 fusing the simulator's pose as vision" in text
    # The join undoes the 1 s clock offset: the RMS is the estimator's bias, not the trajectory's motion in 1 s.
    for a, bias in zip("xyz", EST_BIAS):
        assert _metric(text, f"estimate_rms_error_{a}_m") == pytest.approx(abs(bias), rel=1e-3)
    assert "px4.ulg was read" in text and "timestamp_sample" in text
    # PX4's NED estimate in the z-up world: swapping x/y or z's sign would not give the world-frame biases.
    m = re.search(r"px4\.ulg\) minus the truth.*RMS x ([\d.e-]+) m, y ([\d.e-]+) m, z ([\d.e-]+) m", text)
    assert m is not None
    assert [float(v) for v in m.groups()] == pytest.approx(ULG_BIAS, rel=1e-3)


@pytest.mark.parametrize("ulg", [b"\x00garbage, not a ULog\xff" * 10, b"ULog\x01\x12\x35\x01" + bytes(8) + b"\x05"],
                         ids=["garbage", "truncated"])
def test_an_unreadable_ulg_costs_one_line_not_the_report(tmp_path, ulg):
    summary = fake_mavlink_run(tmp_path, ulg=ulg, n=200)
    text = write_report(tmp_path, summary, []).read_text()
    lines = [ln for ln in text.splitlines() if "px4.ulg could not be read" in ln]
    assert len(lines) == 1 and "Traceback" not in text
    assert (tmp_path / "fig_estimate_vs_truth.png").exists() and (tmp_path / "fig15_px4_position.png").exists()
    assert _metric(text, "estimate_rms_error_z_m") == pytest.approx(EST_BIAS[2], rel=1e-3)


def test_without_pyulog_the_report_says_so_and_carries_on(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyulog", None)  # import pyulog now raises ImportError
    summary = fake_mavlink_run(tmp_path, ulg=_valid_ulg(), n=200)
    text = write_report(tmp_path, summary, [], run_files=True).read_text()
    assert "px4.ulg could not be read: pyulog is not installed" in text
    assert "estimate_rms_error_x_m" in text


def test_a_mock_run_names_its_scenario_state_source_and_an_inprocess_run_gets_none(tmp_path):
    mock = tmp_path / "mock"
    mock.mkdir()
    summary = fake_mavlink_run(mock, n=200)
    summary.update(mode="mock", scenario="paper_simulink")
    del summary["px4"]
    (mock / "scenario.yaml").write_text("name: paper_simulink\ncontroller:\n  state_source: truth\n")
    text = write_report(mock, summary, []).read_text()
    assert "flew on **truth**" in text and "simulator's truth passed on by the mock" in text
    assert "scenario.yaml controller.state_source" in text
    assert not (mock / "fig15_px4_position.png").exists()  # not a PX4 run
    assert (mock / "fig_estimate_vs_truth.png").exists() and "px4.ulg" not in text  # the mock has no ulg
    inproc = tmp_path / "inproc"
    inproc.mkdir()
    text = write_report(inproc, {"scenario": "paper_simulink", "mode": "inprocess"}, []).read_text()
    assert "State estimate" not in text and "estimate_rms_error" not in text


def test_a_px4_run_with_its_files_missing_says_what_was_not_drawn(tmp_path):
    text = write_report(tmp_path, {"scenario": "paper_px4", "mode": "px4", "px4": {"state_source": "ekf2"}},
                        []).read_text()
    assert "flew on **ekf2**" in text and "GPS/baro/mag" in text
    assert "fig15_px4_position" in text and "log.f64 absent" in text
    assert "offboard.f64 absent" in text and "px4.ulg: not in the run directory" in text


def test_without_figures_a_mavlink_report_keeps_its_estimate_error_and_draws_nothing(tmp_path):
    summary = fake_mavlink_run(tmp_path, ulg=_valid_ulg(), n=200)
    text = write_report(tmp_path, summary, [], draw=False).read_text()
    assert not list(tmp_path.glob("*.png")) and ".png" not in text and "--no-figures" in text
    assert _metric(text, "estimate_rms_error_z_m") == pytest.approx(EST_BIAS[2], rel=1e-3)


def test_logs_already_read_are_used_instead_of_the_files(tmp_path):
    summary = fake_mavlink_run(tmp_path, n=200)
    logs = {"offboard": read_log(tmp_path / "offboard.f64"), "sim_truth": read_log(tmp_path / "sim_truth.f64")}
    for name in ("offboard.f64", "sim_truth.f64"):
        (tmp_path / name).unlink()  # gone from the disk: only the dicts can give the numbers
    text = write_report(tmp_path, summary, [], run_logs=logs, log=read_log(tmp_path / "log.f64")).read_text()
    assert _metric(text, "estimate_rms_error_x_m") == pytest.approx(abs(EST_BIAS[0]), rel=1e-3)
    assert (tmp_path / "fig15_px4_position.png").exists()


def test_figures_shared_out_over_forked_workers_are_the_same_pngs(tmp_path):
    """In a fresh process (no other thread, so fork is safe): two workers draw what one process draws, byte for
    byte, in FIGURES order, and a figure that fails in a worker says so in its result."""
    import subprocess

    code = f"""
import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})
from pathlib import Path
import bridge.report as rp
from test_report import synthetic_log, OUTER_TEL, MOTOR_TEL
log = synthetic_log(n=300)
del log["wind_Fx_N"]  # fig04 cannot draw: its note must come back from the worker
keys = ("fig04_wind", "fig06_position", "fig10_motor_speed", "fig12_estimators")
calls = []
real = rp._draw_forked
rp._draw_forked = lambda *a: calls.append(a[-1]) or real(*a)
one = rp.write_plots(log, Path({str(tmp_path)!r}) / "one", OUTER_TEL + MOTOR_TEL, only=keys, workers=1)
two = rp.write_plots(log, Path({str(tmp_path)!r}) / "two", OUTER_TEL + MOTOR_TEL, only=keys, workers=2)
assert calls == [2], calls  # the second call forked two workers, the first none
assert one == two, (one, two)
assert [f.key for f in two] == list(keys) and two[0].filename is None and two[0].note
for f in one[1:]:
    a = (Path({str(tmp_path)!r}) / "one" / f.filename).read_bytes()
    assert a == (Path({str(tmp_path)!r}) / "two" / f.filename).read_bytes(), f.key
print("ok", len(one))
"""
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and "ok 4" in r.stdout, r.stdout + r.stderr
