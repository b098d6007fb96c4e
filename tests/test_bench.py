"""``quadlink bench --quick --json``: the report has every figure the speed targets are measured by.

Benchmarks are not tests: nothing here asserts a time. What is checked is
that each measurement exists, is a finite positive number, and that the
JSON on stdout is the whole of stdout (the table goes to stderr then).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

REQUIRED = (
    "inprocess.real_time_factor",
    "mock.real_time_factor",
    "socket_limit.udp_round_trip_us",
    "socket_limit.tcp_round_trip_us",
    "codec.encode_us",
    "codec.decode_us",
    "reference.solve_ivp_real_time_factor",
    "per_call_us.physics_step",
    "per_call_us.esc_step",
    "per_call_us.controller_step",
    "offboard_latency.median_us",
    "offboard_latency.p99_us",
    "peak_rss_mib",
    "floor.real_time_factor",
    "floor.socket_real_time_factor",
    "relay_floor.step_us",
    "relay_floor.real_time_factor",
    "whole_run.beyond_loop_s_figures_median",
    "whole_run.beyond_loop_s_no_figures_median",
)


@pytest.fixture(scope="module")
def bench() -> dict:
    proc = subprocess.run([sys.executable, "-m", "bridge.bench", "--quick", "--json"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "in-process closed loop" in proc.stderr  # the table, on stderr when the JSON takes stdout
    return json.loads(proc.stdout)


def _get(d: dict, dotted: str):
    for part in dotted.split("."):
        d = d[part]
    return d


@pytest.mark.parametrize("key", REQUIRED)
def test_every_required_figure_is_a_finite_positive_number(bench: dict, key: str) -> None:
    v = _get(bench, key)
    assert isinstance(v, (int, float)) and not isinstance(v, bool), (key, v)
    assert math.isfinite(v) and v > 0, (key, v)


def test_percentiles_are_ordered_and_the_mock_run_completed(bench: dict) -> None:
    lat = bench["offboard_latency"]
    assert lat["median_us"] <= lat["p99_us"] <= lat["max_us"]
    assert bench["mock"]["status"] == "completed"
    assert bench["inprocess"]["status"] == "completed"
    # the four messages of the chain's lockstep step were each encoded and decoded
    assert set(bench["codec"]["messages"]) == {"HIL_SENSOR", "HIL_ACTUATOR_CONTROLS", "ODOMETRY",
                                               "SET_ACTUATOR_CONTROL_TARGET"}
    assert bench["machine"]["cpus"] >= 1 and bench["quick"] is True


def test_the_table_reports_a_px4_run_and_a_failed_one(bench: dict) -> None:
    """A full bench with QUADLINK_PX4_SITL set flies PX4 (bench.px4_run); its rows say the run's speed and
    quadlink's share of the lockstep step, and a PX4 that failed to start is left out of the table."""
    from bridge.bench import table_rows

    px4 = {"status": "completed", "version": "v1.15", "flight_s": 10.0, "real_time_factor": 5.0,
           "step_wall_us": 800.0, "px4_answer_us": 600.0, "simulator_step_us": 150.0,
           "simulator_cpu_per_step_us": 120.0, "simulator_share": 0.19, "simulator_cpu_share": 0.15,
           "simulator_system_cpu_per_step_us": 48.0, "simulator_system_cpu_share": 0.06,
           "simulator_context_switches_per_step": {"voluntary": 0.7, "involuntary": 0.6},
           "companion_cpu_per_step_us": 160.0}
    rows = {a: (b, c) for a, b, c in table_rows({**bench, "px4": px4})}
    share = rows["quadlink's share of a PX4 lockstep step (simulator CPU)"]
    assert share[0] == "15 %"
    assert share[1].startswith("120 us of simulator CPU a step; answer recv to send returned 150 us = 19 %")
    kernel = rows["  of it in the kernel (the sockets' floor)"]
    assert kernel == ("6 %", "48 us of system CPU a step; 0.70 + 0.60 context switches a step (waits + preemptions)")
    assert rows["the companion's CPU beside it (the controller under test)"] == (
        "20 %", "160 us a HIL step (an ODOMETRY every second step)")
    assert rows["PX4 v1.15 lockstep chain (paper_px4)"][0] == "5.00x RT"
    failed = {a for a, _, _ in table_rows({**bench, "px4": {"status": "failed", "error": "no PX4"}})}
    assert not any("PX4" in a for a in failed)
    pinned = {**px4, "real_time_factor": 6.25, "simulator_cpu_per_step_us": 100.0, "pinning_speedup": 1.25}
    rows = {a: (b, c) for a, b, c in table_rows({**bench, "px4": px4, "px4_pinned": pinned})}
    assert rows["PX4 lockstep chain on one CPU (--cpu auto)"] == ("6.25x RT", "1.25x the unpinned chain; simulator "
                                                                  "CPU 100 us a step on one CPU")


def test_the_mock_chain_runs_unpinned_by_default_and_the_full_bench_adds_one_cpu_beside_it(bench: dict) -> None:
    """bridge.cpu_affinity's gain is a ratio of one bench run (the full bench): the chain where the
    scheduler puts it (the default) and on one CPU. The quick bench runs the default only."""
    from bridge.bench import table_rows

    mk = bench["mock"]
    assert mk["cpu"]["policy"] == "off" and mk["cpu"]["pinned_to"] is None and "mock_pinned" not in bench
    assert set(mk["cpu"]["programs"]) == {"sim", "autopilot", "offboard"}
    pinned = {**mk, "real_time_factor": 2 * mk["real_time_factor"], "pinning_speedup": 2.0,
              "real_time_factors": [2 * mk["real_time_factor"]]}
    rows = {a: (b, c) for a, b, c in table_rows({**bench, "mock_pinned": pinned})}
    value, ratio = rows["--mode mock chain on one CPU (--cpu auto)"]
    assert value == f"{2 * mk['real_time_factor']:.2f}x RT" and ratio.startswith("2.00x the unpinned chain")


def test_a_json_path_that_cannot_be_written_is_refused_before_measuring(tmp_path) -> None:
    target = tmp_path / "no-such-folder" / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "bridge.bench", "--quick", "--json", str(target)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "cannot write there" in proc.stderr and "Traceback" not in proc.stderr
    assert "hot-path steps" not in proc.stderr  # refused before any measurement started


def test_the_relay_floor_relays_the_mock_chains_own_bytes_and_leaves_no_process(bench: dict) -> None:
    """bench.relay_chain: the mock chain's four hops (its measured bytes a step) through three processes
    that do nothing else, where the scheduler puts them and on one CPU; every process it started is gone."""
    import multiprocessing

    from bridge.bench import relay_chain

    rf, mk = bench["relay_floor"], bench["mock"]
    assert rf["step_bytes"] == mk["step_bytes"] and all(b > 0 for b in rf["step_bytes"])
    # the sensors out are the biggest hop; the setpoint the smallest (the chain's shape, not a speed)
    assert rf["step_bytes"][0] == max(rf["step_bytes"]) and rf["step_bytes"][2] == min(rf["step_bytes"])
    assert rf["real_time_factor"] == pytest.approx(mk["hil_step_us"] / rf["step_us"])
    assert set(mk["cpu_per_step_us"]) == {"sim", "autopilot", "offboard"}
    us = relay_chain(500, (40, 30, 20, 10), None)
    assert math.isfinite(us) and us > 0
    assert multiprocessing.active_children() == []
