"""The in-process closed loop: determinism, outputs on disk, failures that keep their log."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bridge.logging import read_log
from bridge.runner import build_simulator, run_inprocess, with_controller
from bridge.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "scenarios" / "ci_smoke.yaml"


def short(duration="0.3", *extra):
    return load_scenario(SMOKE, [f"duration_s={duration}", *extra])


def test_same_scenario_and_seed_give_byte_identical_logs(tmp_path):
    sc = short("0.3", "wind.model=dryden", "wind.speed_kmh=30")
    a = run_inprocess(sc, tmp_path / "a", progress=False, write_report=False)
    b = run_inprocess(sc, tmp_path / "b", progress=False, write_report=False)
    assert a.summary["status"] == "completed"
    assert (tmp_path / "a" / "log.f64").read_bytes() == (tmp_path / "b" / "log.f64").read_bytes()


def test_another_seed_changes_the_noise(tmp_path):
    a = run_inprocess(short("0.2", "wind.model=dryden"), tmp_path / "a", progress=False, write_report=False)
    b = run_inprocess(short("0.2", "wind.model=dryden", "seed=7"), tmp_path / "b", progress=False,
                      write_report=False)
    la, lb = read_log(a.out_dir / "log.f64"), read_log(b.out_dir / "log.f64")
    assert not np.array_equal(la["wind_vx_m_s"], lb["wind_vx_m_s"])


def test_sensor_streams_are_deterministic_too():
    sc = short("0.1")
    s1, s2 = build_simulator(sc), build_simulator(sc)
    for s in (s1, s2):
        s.set_actuators([0.5] * 4)
        s.advance(100_000)
    a, b = s1.sensor_samples(), s2.sensor_samples()
    assert len(a) == len(b) > 100
    assert all(repr(x) == repr(y) for x, y in zip(a, b))


def test_run_writes_log_summary_plots_and_report(tmp_path):
    res = run_inprocess(short("0.5"), tmp_path / "run", progress=False)
    out = res.out_dir
    s = json.loads((out / "summary.json").read_text())
    for key in ("scenario", "controller", "seed", "duration_s", "wall_s", "real_time_factor",
                "final_position_error_m", "rms_position_error_m", "max_position_error_after_settling_m",
                "settling_time_s", "overshoot_x_pct", "rms_motor_speed_error_rad_s", "saturation_fraction",
                "crashed", "expect", "pass"):
        assert key in s
    assert s["duration_s"] == pytest.approx(0.5)
    log = read_log(out / "log.f64")
    assert len(log["t_s"]) == 501
    for col in ("xi2_x", "delta_x", "omega_ref_1_rad_s", "current_ref_1_A", "wind_Fx_N", "sat_motor_1"):
        assert col in log
    report = (out / "report.md").read_text()
    assert "fig06_position.png" in report and (out / "fig06_position.png").stat().st_size > 1000


def test_true_delta_is_what_the_estimator_should_converge_to(tmp_path):
    # Hover with no wind on a heavier plant: the z-channel delta is the thrust deficit of the mass error.
    sc = load_scenario(ROOT / "scenarios" / "hover.yaml", ["duration_s=6", "variations.m=1.1"])
    res = run_inprocess(sc, tmp_path / "h", progress=False, write_report=False)
    log = read_log(res.out_dir / "log.f64")
    late = log["t_s"] > 4.0
    err = log["xi2_z"][late] - log["delta_z"][late]
    assert np.sqrt(np.nanmean(err**2)) < 0.05 * np.nanmax(np.abs(log["delta_z"][late]) + 0.1)


def test_a_crash_is_a_completed_run_that_fails_its_expectations(tmp_path):
    # A battery too weak to hover (1 V): released at 5 m the vehicle falls and hits the ground hard.
    sc = short("2.0", "initial.position_m=[0.0,0.0,5.0]", "vehicle.battery.voltage_V=1.0")
    res = run_inprocess(sc, tmp_path / "c", progress=False, write_report=False)
    assert res.summary["status"] == "crashed" and res.summary["crashed"] is True
    assert res.exit_code == 1
    assert (tmp_path / "c" / "log.f64").exists() and (tmp_path / "c" / "summary.json").exists()


def test_controller_switch_picks_the_esc_its_output_needs():
    sc = with_controller(short(), "px4_pid")
    assert sc.controller.name == "px4_pid" and sc.esc.mode == "open_loop"
    assert with_controller(sc, "robust").esc.mode == "speed_loop"


def test_the_summary_and_the_report_read_the_log_once(tmp_path, monkeypatch):
    import bridge.logging as logging_mod
    import bridge.runner as runner_mod

    calls: list[str] = []
    real = logging_mod.read_log

    def counting(path):
        calls.append(Path(path).name)
        return real(path)

    monkeypatch.setattr(runner_mod, "read_log", counting)
    monkeypatch.setattr(logging_mod, "read_log", counting)  # what bridge.report imports
    res = run_inprocess(short("0.3"), tmp_path / "once", progress=False)
    assert calls == ["log.f64"]
    assert (tmp_path / "once" / "report.md").exists() and (tmp_path / "once" / "fig06_position.png").exists()
    # the run hands the dict it read on (compare, replicate): the file's columns, bit for bit
    back = real(tmp_path / "once" / "log.f64")
    assert list(res.log) == list(back) and all(np.array_equal(res.log[c], back[c], equal_nan=True) for c in back)


def test_no_figures_writes_the_report_without_pngs(tmp_path):
    from bridge.cli import main

    out = tmp_path / "nofig"
    code = main(["run", str(SMOKE), "--set", "duration_s=0.3", "--out", str(out), "--no-progress", "--no-figures"])
    assert code in (0, 1)  # a 0.3 s flight is not judged by ci_smoke's expectations
    assert not list(out.glob("*.png"))
    text = (out / "report.md").read_text()
    assert "## Metrics" in text and "--no-figures" in text and ".png" not in text
    assert json.loads((out / "summary.json").read_text())["log"] == "log.f64"


def test_export_writes_the_csv_of_the_binary_log_exactly(tmp_path, capsys):
    from bridge.cli import main

    res = run_inprocess(short("0.3", "wind.model=dryden", "wind.speed_kmh=30"), tmp_path / "run", progress=False,
                        write_report=False)
    assert main(["export", str(res.out_dir), "--csv"]) == 0
    csv = res.out_dir / "log.csv"
    binary = read_log(res.out_dir / "log.f64")
    with open(csv) as f:
        assert f.readline().rstrip("\n").split(",") == list(binary)  # the header of the old CSV log
    back = np.loadtxt(csv, delimiter=",", skiprows=1, ndmin=2)
    assert back.shape == (301, len(binary))
    for j, c in enumerate(binary):
        assert back[:, j].tobytes() == binary[c].tobytes(), c  # every bit, NaN included
    # --out names the file; a directory that is not a run is bad input (exit 2), not a traceback
    assert main(["export", str(res.out_dir), "--csv", "--out", str(tmp_path / "x.csv")]) == 0
    assert (tmp_path / "x.csv").read_bytes() == csv.read_bytes()
    assert main(["export", str(tmp_path), "--csv"]) == 2
    assert "no binary log" in capsys.readouterr().err
