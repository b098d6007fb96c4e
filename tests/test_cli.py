"""The quadlink command line: exit codes and messages a user sees."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def quadlink(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "bridge.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def test_validate_accepts_every_shipped_scenario(capsys):
    from bridge.cli import main

    files = sorted((ROOT / "scenarios").glob("*.yaml"))
    assert len(files) >= 7
    for f in files:
        assert main(["validate", str(f)]) == 0, capsys.readouterr().err
        assert "ok" in capsys.readouterr().out


def test_bad_value_is_exit_code_2_naming_file_and_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("extends: %s\nwind:\n  speed_kmh: -3\n" % (ROOT / "scenarios" / "paper_simulink.yaml"))
    r = quadlink("run", str(bad), "--out", str(tmp_path / "out"))
    assert r.returncode == 2
    assert "bad.yaml" in r.stderr and "wind.speed_kmh" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "out").exists()  # nothing ran


def test_unknown_override_is_exit_code_2():
    r = quadlink("validate", "scenarios/hover.yaml", "--set", "wind.sped_kmh=3")
    assert r.returncode == 2 and "wind.sped_kmh" in r.stderr and "Traceback" not in r.stderr


def test_missing_file_is_exit_code_2():
    r = quadlink("validate", "scenarios/does_not_exist.yaml")
    assert r.returncode == 2 and "does_not_exist.yaml" in r.stderr and "Traceback" not in r.stderr


def test_compare_rejects_an_unknown_controller():
    r = quadlink("compare", "scenarios/hover.yaml", "--controllers", "robust,lqr")
    assert r.returncode == 2 and "--controllers" in r.stderr


def test_run_exit_code_follows_the_expectations(tmp_path):
    ok = quadlink("run", "scenarios/hover.yaml", "--set", "duration_s=0.5", "--set", "expect={}",
                  "--out", str(tmp_path / "ok"))
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "report:" in ok.stdout
    fail = quadlink("run", "scenarios/hover.yaml", "--set", "duration_s=0.5", "--set",
                    "expect={final_position_error_m: {max: 0.0}}", "--out", str(tmp_path / "fail"))
    assert fail.returncode == 1
    s = json.loads((tmp_path / "fail" / "summary.json").read_text())
    assert s["pass"] is False and s["expect"][0]["pass"] is False


def test_a_cpu_that_is_no_cpu_is_exit_code_2_before_anything_runs(tmp_path):
    for mode, value, says in (("mock", "fast", "expected auto, off or a CPU number, found 'fast'"),
                              ("inprocess", "4096", "CPU 4096 is not one this process may use")):
        out = tmp_path / mode
        r = quadlink("run", "scenarios/ci_smoke.yaml", "--mode", mode, "--cpu", value, "--out", str(out))
        assert r.returncode == 2 and "--cpu" in r.stderr and says in r.stderr and "Traceback" not in r.stderr
        assert not out.exists()  # nothing ran


def test_a_companion_rate_or_state_interval_out_of_range_is_exit_code_2_naming_the_option():
    for option, value, says in (("--rate", "5000", "expected a control rate in (0, 1000] Hz"),
                                ("--rate", "nan", "expected a control rate in (0, 1000] Hz"),
                                ("--state-interval-us", "-5", "expected microseconds from 0 to 100000"),
                                ("--state-interval-us", "200000", "the rotor speeds' freshness")):
        r = quadlink("offboard", "scenarios/ci_smoke.yaml", option, value, "--timeout", "2")
        assert r.returncode == 2 and option in r.stderr and says in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_stream_interval_that_is_no_stream_or_no_interval_is_exit_code_2_naming_the_option():
    for spec, says in (("FOO=3", "expected NAME=US with NAME one of HEARTBEAT"),
                       ("HEARTBEAT=-1", "expected an interval in microseconds from 0 (off)"),
                       ("ESC_INFO", "expected NAME=US")):
        r = quadlink("sim", "scenarios/ci_smoke.yaml", "--stream", spec)
        assert r.returncode == 2 and "--stream" in r.stderr and says in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_stream_intervals_name_the_simulators_config_fields():
    from bridge.mavlink.hil import HilConfig
    from bridge.mavlink.sim_server import _STREAM_FIELDS, _stream_intervals

    assert _stream_intervals(["HEARTBEAT=0", "esc_info=0", "ODOMETRY=8000"]) == {
        "heartbeat_interval_us": 0, "esc_info_interval_us": 0, "odometry_interval_us": 8000}
    cfg = HilConfig.for_step(4000, **_stream_intervals(["HEARTBEAT=0", "HIL_STATE_QUATERNION=20000"]))
    assert cfg.heartbeat_interval_us == 0 and cfg.state_interval_us == 20000 and cfg.odometry_interval_us == 4000
    assert all(hasattr(cfg, field) for field in _STREAM_FIELDS.values())
