"""``quadlink run --mode mock``: the MAVLink chain flies what the in-process loop flies.

Issue 4, section 4: the simulator, the mock autopilot and the offboard
companion run as three processes on loopback, lockstep through the whole
chain, and the run writes the same log/summary as ``--mode inprocess`` plus
the link statistics. These tests fly ``scenarios/ci_smoke.yaml`` (the paper's
section 5.2 run, first 3 s: 1 kHz controller, wind gust, perturbed plant):

- the mock run passes the scenario's expectations;
- it agrees with the in-process run: RMS position error within 20 % and final
  error within 5 mm (what remains differs because the companion gets no
  "pitot" aerodynamic-force measurement over MAVLink and its ``landed`` input
  is the autopilot's land detector, not the simulator's contact flag; see
  bridge/mock_run.py);
- two mock runs write byte-identical logs (determinism through the chain);
- the summary carries the MAVLink link statistics;
- every process is stopped, also when the run fails.

The two mock runs fly at the same time (each is bound by the round trips of
its chain, not by the CPU), so the file takes about 30 s.
"""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from _procs import alive_with

from bridge.logging import log_row_count, read_log
from bridge.mock_run import run_mock
from bridge.runner import run_inprocess
from bridge.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "ci_smoke.yaml"


_alive_with = alive_with


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two mock runs (concurrently), one in-process run of the same scenario, then one mock run on one CPU."""
    base = tmp_path_factory.mktemp("mock_mode")
    scenario = load_scenario(str(SCENARIO))
    with ThreadPoolExecutor(2) as pool:
        futures = [pool.submit(run_mock, scenario, base / f"mock{k}", progress=False, write_report=False)
                   for k in (1, 2)]
        inproc = run_inprocess(scenario, base / "inprocess", progress=False, write_report=False)
        mocks = [f.result() for f in futures]
    # --cpu auto alone, as it is meant to run: a pinned chain beside another run's reaping is the
    # kernel stall of docs/architecture.md ("One CPU for the chain")
    pinned = run_mock(scenario, base / "pinned", progress=False, write_report=False, cpu="auto")
    return {"scenario": scenario, "mock": mocks[0], "mock2": mocks[1], "pinned": pinned, "inprocess": inproc,
            "base": base}


def _errors(log: dict) -> np.ndarray:
    return np.sqrt(log["ex_m"] ** 2 + log["ey_m"] ** 2 + log["ez_m"] ** 2)


def test_the_mock_run_completes_and_passes_the_scenarios_expectations(runs):
    s = runs["mock"].summary
    assert s["status"] == "completed" and s["pass"] and runs["mock"].exit_code == 0, s.get("error")
    assert s["mode"] == "mock" and s["interface"] == "actuators"
    assert all(r["pass"] for r in s["expect"]) and {r["metric"] for r in s["expect"]} >= {"final_position_error_m"}
    # one controller step per HIL step at the scenario's controller rate (1 kHz), as in-process
    assert s["control_rate_hz"] == runs["scenario"].rates.controller_hz == 1000.0 and s["step_us"] == 1000
    assert s["process_exit_codes"] == {"offboard": 0, "autopilot": 0, "sim": 0}
    reports = s["mavlink"]["programs"]["offboard"]["reports"]
    assert reports[-1] == "landed and disarmed"  # the companion landed and disarmed after the reference


def test_the_mock_run_agrees_with_the_inprocess_run(runs):
    """RMS position error within 20 % and final error within 5 mm of the in-process run (issue 4)."""
    mock, inproc = read_log(runs["mock"].out_dir / "log.f64"), read_log(runs["inprocess"].out_dir / "log.f64")
    # the same time grid: t = 0 .. duration at the controller rate, both ends included
    assert len(mock["t_s"]) == len(inproc["t_s"]) == 3001
    assert np.allclose(mock["t_s"], inproc["t_s"], atol=1e-9)
    e_m, e_i = _errors(mock), _errors(inproc)
    rms_m, rms_i = float(np.sqrt(np.mean(e_m ** 2))), float(np.sqrt(np.mean(e_i ** 2)))
    assert abs(rms_m - rms_i) <= 0.2 * rms_i, (rms_m, rms_i)
    assert abs(float(e_m[-1]) - float(e_i[-1])) <= 0.005, (e_m[-1], e_i[-1])
    assert runs["mock"].summary["rms_position_error_m"] == pytest.approx(rms_m, rel=1e-6)
    # the reference and the gust start at the take-off in both runs: the same reference and wind samples
    for c in ("x_ref_m", "y_ref_m", "z_ref_m"):
        assert np.allclose(mock[c], inproc[c], atol=1e-9), c  # the same reference at the same times
    assert np.array_equal(mock["wind_vx_m_s"], inproc["wind_vx_m_s"])
    assert np.array_equal(mock["wind_vy_m_s"], inproc["wind_vy_m_s"])
    # same flight: within 2 cm everywhere (the take-off transient, where the missing "pitot" input shows)
    d = np.sqrt((mock["x_m"] - inproc["x_m"]) ** 2 + (mock["y_m"] - inproc["y_m"]) ** 2
                + (mock["z_m"] - inproc["z_m"]) ** 2)
    assert d.max() < 0.02 and d[-1] < 0.005


def _lockstep_timeouts(res) -> int:
    return res.summary["mavlink"]["api"]["lockstep_round_trip_ms"]["timeouts"]


def _differing_logs(a: Path, b: Path) -> list[str]:
    return [name for name in ("log.f64", "offboard.f64", "log.columns.json", "offboard.columns.json")
            if (a / name).read_bytes() != (b / name).read_bytes()]


def test_two_mock_runs_write_byte_identical_logs(runs):
    """Lockstep through simulator, autopilot and companion: wall-clock timing never enters the flight.

    The one documented exception (bridge/mavlink/autopilot.py, "Lockstep through the companion"): a
    companion answer later than ``companion_wait_us`` (100 ms of host time) is flown without. Every run
    has one such miss, after the companion has left; a pair in which a run missed more (a machine
    stalled for 100 ms) is flown again, once, and that pair must then be identical."""
    pair = (runs["mock"], runs["mock2"])
    differ = _differing_logs(pair[0].out_dir, pair[1].out_dir)
    missed = [_lockstep_timeouts(r) for r in pair]
    if differ and max(missed) > 1:
        retry = runs["base"] / "determinism_retry"
        with ThreadPoolExecutor(2) as pool:
            pair = tuple(pool.map(lambda k: run_mock(runs["scenario"], retry / f"mock{k}", progress=False,
                                                     write_report=False), (1, 2)))
        differ = _differing_logs(pair[0].out_dir, pair[1].out_dir)
        missed = [_lockstep_timeouts(r) for r in pair]
    assert not differ, (differ, "lockstep timeouts per run:", missed)
    assert pair[0].summary["final_position_error_m"] == pair[1].summary["final_position_error_m"]


def test_the_summary_has_the_mavlink_link_statistics(runs):
    mv = runs["mock"].summary["mavlink"]
    hil, api = mv["hil"], mv["api"]
    steps = hil["steps"]
    sim_end, ap_hil = hil["ends"]["simulator"], hil["ends"]["autopilot"]
    ap_api, comp = api["ends"]["autopilot"], api["ends"]["companion"]
    # messages per type, both ways: one HIL_SENSOR, truth and ODOMETRY per step, one answer per step
    assert sim_end["messages_sent"]["HIL_SENSOR"] == steps
    assert sim_end["messages_sent"]["ODOMETRY"] == steps and sim_end["messages_sent"]["HIL_STATE_QUATERNION"] >= 0.98 * steps  # honoured from the autopilot's interval request, which lands a few steps in (wall-clock dependent)
    assert sim_end["messages_received"]["HIL_ACTUATOR_CONTROLS"] >= steps - 1
    assert ap_hil["messages_received"]["HIL_SENSOR"] >= steps - 1
    assert comp["messages_sent"]["SET_ACTUATOR_CONTROL_TARGET"] == ap_api["messages_received"]["SET_ACTUATOR_CONTROL_TARGET"]
    assert ap_api["messages_sent"]["ODOMETRY"] >= comp["messages_received"]["ODOMETRY"] > 3000
    assert {"HEARTBEAT", "COMMAND_LONG", "TIMESYNC"} <= set(comp["messages_sent"])
    # loopback loses nothing and corrupts nothing (drops: gaps in the peers' sequence numbers)
    for link in (hil, api):
        assert link["drops"] == 0 and link["bad_crc"] == 0 and link["parse_errors"] == 0
    # round trips: TIMESYNC (host clock), the lockstep wait for the companion, the whole HIL step
    ts = api["timesync_round_trip_ms"]
    # (one TIMESYNC per wall-clock second: a run of a few seconds has only a few)
    assert ts["count"] >= 1 and 0 < ts["mean"] <= ts["max"] < 1000
    ls = api["lockstep_round_trip_ms"]
    assert ls["matched"] >= 3000 and 0 < ls["mean"] <= ls["max"]
    assert hil["step_us"] == 1000 and 0 < hil["step_round_trip_ms_mean"] < 1000
    assert math.isfinite(hil["step_round_trip_ms_mean"])
    # the simulator's CPU a step, and the kernel's part of it; each step it is switched out, waiting for the
    # answer or (on the autopilot's CPU) preempted by it
    assert 0 <= hil["simulator_system_cpu_share_of_wall"] <= hil["simulator_cpu_share_of_wall"]
    switches = mv["programs"]["sim"]["timing"]["context_switches"]
    assert switches["voluntary"] + switches["involuntary"] >= 0.5 * steps, switches
    # the raw per-program statistics stay available
    assert set(mv["programs"]) == {"sim", "autopilot", "offboard"} and all(mv["programs"].values())


def test_every_program_is_stopped_after_the_runs(runs):
    for key in ("mock", "mock2"):
        assert _alive_with(str(runs[key].out_dir)) == []


def test_a_run_that_fails_still_stops_all_three_programs(runs):
    """A wall-clock bound too short for the flight: the run fails, says why, and leaves nothing behind.

    30 s of flight in 2 s of wall time: 15x real time, beyond what the chain does on any machine (the
    scenario's own 3 s would fit in 2 s on a fast one)."""
    out = runs["base"] / "too_short"
    t0 = time.monotonic()
    res = run_mock(load_scenario(str(SCENARIO), ["duration_s=30"]), out, progress=False, write_report=False,
                   wall_timeout_s=2.0)
    assert res.summary["status"] == "failed" and res.exit_code != 0
    assert "offboard" in res.summary["error"]  # the companion gave up (its --timeout) and said so
    assert time.monotonic() - t0 < 30
    assert _alive_with(str(out)) == []


def test_a_shifted_autopilot_clock_joins_to_the_same_log(runs, tmp_path):
    """PX4 without lockstep stamps its host clock (~1,600 s): the join uses the offset measured on the HIL
    link, so shifting the autopilot's clock by 1,600 s leaves the joined log, and so every metric, unchanged."""
    from bridge.logging import LogWriter
    from bridge.mock_run import _join_logs

    src, shift = runs["mock"].out_dir, 1_600_000_000
    truth, comp = read_log(src / "sim_truth.f64"), read_log(src / "offboard.f64")
    assert np.nanmax(np.abs(truth["autopilot_clock_offset_us"])) == 0  # lockstep: the same clock
    truth["autopilot_clock_offset_us"] = np.full_like(truth["time_usec"], shift)
    comp["time_usec"] = comp["time_usec"] + shift
    for name, data in (("sim_truth.f64", truth), ("offboard.f64", comp)):
        w = LogWriter(tmp_path / name, list(data))
        for row in np.column_stack(list(data.values())):
            w.write_row(row)
        w.close()
    _join_logs(runs["scenario"], tmp_path, 1000.0)
    a, b = read_log(src / "log.f64"), read_log(tmp_path / "log.f64")
    assert len(a["t_s"]) == len(b["t_s"]) > 0
    for k in ("x_m", "ex_m", "ey_m", "ez_m", "phi_rad", "omega_1_rad_s"):
        assert np.array_equal(a[k], b[k], equal_nan=True), k


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"])
def test_a_signal_to_quadlink_run_stops_every_child_and_leaves_a_summary(tmp_path, sig):
    import signal
    import subprocess
    import sys

    out = tmp_path / f"signalled-{sig}"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "bridge.cli", "run", str(SCENARIO), "--mode", "mock", "--out", str(out),
                          "--no-progress"], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and log_row_count(out / "offboard.f64") < 64:
            time.sleep(0.1)
        assert log_row_count(out / "offboard.f64") >= 64, "the run never started flying"
        p.send_signal(getattr(signal, sig))
        code = p.wait(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert code == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and sig in summary["error"]
    assert (out / "log.f64").exists()
    deadline = time.monotonic() + 2.0
    while _alive_with(str(out)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _alive_with(str(out)) == []


def test_a_chain_with_cpu_auto_moves_onto_one_cpu_once_it_flies_and_one_with_off_stays_put(runs):
    """bridge.cpu_affinity, read back from the OS for every program; where the chain runs changes
    nothing in its flight (the same bytes as the unpinned runs)."""
    auto, off = runs["pinned"].summary["cpu"], runs["mock2"].summary["cpu"]
    assert set(auto["programs"]) == set(off["programs"]) == {"sim", "autopilot", "offboard"}
    if len(os.sched_getaffinity(0)) >= 2:  # the tests' own lock directory (conftest.py): a free CPU
        assert auto["pinned_to"] is not None and auto["pinned_after_s"] > 0, auto
        assert all(cpus == [auto["pinned_to"]] for cpus in auto["programs"].values()), auto
    assert off["pinned_to"] is None and off["reason"] == "off (--cpu off)"
    assert all(cpus == sorted(os.sched_getaffinity(0)) for cpus in off["programs"].values()), off
    assert not _differing_logs(runs["pinned"].out_dir, runs["mock2"].out_dir)


def test_the_chain_stops_soon_after_the_companion(runs):
    """The autopilot and simulator step flat out once the companion has gone: the run stops them at
    once; the simulator bounds itself (``SIM_MARGIN_S`` past the flight) should that stop stall (seen
    with pinned chains on a loaded machine: docs/architecture.md)."""
    from bridge.mock_run import SIM_MARGIN_S

    duration = runs["scenario"].duration_s
    for key in ("mock", "mock2"):
        unpinned = runs[key].summary["mavlink"]["programs"]["sim"]["sim_time_s"]
        # (ci_smoke's 3 s: 11.7 s on a quiet host, 19.5 s once in a fresh clone's make test on a loaded one,
        # where the chain's steps outran the parent's stop)
        assert unpinned <= duration + 30.0, unpinned
    pinned = runs["pinned"].summary["mavlink"]["programs"]["sim"]["sim_time_s"]
    assert pinned <= duration + SIM_MARGIN_S + 0.01, pinned


def test_the_joined_log_is_the_truth_at_each_companion_step(runs):
    """log.f64 row by row (bridge.mock_run._join_logs, which fills it column by column): for each step
    the companion flew, the truth of the HIL step its measurement came from, its reference and command,
    and delta_c = the mean true acceleration over its next step minus the controller's model one."""
    out, sc = runs["mock"].out_dir, runs["scenario"]
    truth, comp, log = read_log(out / "sim_truth.f64"), read_log(out / "offboard.f64"), read_log(out / "log.f64")
    flying = np.flatnonzero((comp["t_s"] >= -1e-9) & (comp["t_s"] <= sc.duration_s + 1e-9))
    js = np.searchsorted(truth["time_usec"], comp["time_usec"][flying], side="right") - 1
    assert (js >= 0).all() and len(log["t_s"]) == len(flying)
    omega_max = sc.vehicle.motor.omega_max_rad_s
    vel = ("vx_m_s", "vy_m_s", "vz_m_s", "p_rad_s", "q_rad_s", "r_rad_s")
    # row 0 carries the wind of the HIL step after its own (the first step's, as in process)
    assert log["wind_Fx_N"][0] == truth["wind_Fx_N"][js[0] + 1] and log["x_m"][0] == truth["x_m"][js[0]]
    for pos in sorted({1, 2, len(flying) // 3, len(flying) // 2, len(flying) - 2}):
        k, j, j2 = flying[pos], js[pos], js[pos + 1]
        assert log["t_s"][pos] == comp["t_s"][k]
        assert log["x_m"][pos] == truth["x_m"][j] and log["omega_2_rad_s"][pos] == truth["omega_2_rad_s"][j]
        assert log["ez_m"][pos] == truth["z_m"][j] - comp["z_ref_m"][k]
        assert log["omega_ref_3_rad_s"][pos] == comp["u_3"][k] * omega_max
        assert log["sat_motor_3"][pos] == (1.0 if not 0.0 < comp["u_3"][k] < 1.0 else 0.0)
        assert j2 > j
        acc = (truth[vel[2]][j2] - truth[vel[2]][j]) / ((truth["time_usec"][j2] - truth["time_usec"][j]) * 1e-6)
        assert log["delta_z"][pos] == acc - comp["model_acc_z"][k]
    assert np.isnan(log["delta_z"][-1])  # the last step has no next one


def test_the_autopilot_ends_the_hil_link_in_order_not_with_a_reset(runs):
    """At the end of a run the autopilot leaves with the simulator's last sensors unread; it reads them
    before closing, so TCP ends the link with a FIN and the simulator reports a clean close."""
    said = (runs["mock"].out_dir / "sim.stderr.txt").read_text()
    assert "autopilot disconnected: peer closed the connection" in said, said[-500:]
    assert "reset" not in said.lower(), said[-500:]
