"""Fault injection (issue 8, items 2 and 4): a seeded model of a bad link, a proxy that applies it, and
what a MAVLink run does under it.

The model (bridge.faults.LinkFaults) is pure: the same traffic and seed give the same faults, each
fault happens at the configured rate, the outage follows the vehicle's clock as read from the
traffic, and a link without faults changes nothing. The proxy (``quadlink proxy``) carries traffic
unchanged when the scenario has no faults, over UDP and TCP. The targets fly ``--mode mock``:

1. scenarios/faults_offboard_loss.yaml, 10 % loss and 0-20 ms jitter on the offboard link: the run
   completes within 2 cm;
2. scenarios/faults_offboard_bursts.yaml, 30 % loss in bursts: it completes or ends in a controlled
   landing, never a crash, and the summary says which;
3. scenarios/faults_offboard_outage.yaml, a 2 s outage mid-flight: the autopilot's failsafe, then a
   landing; the summary holds the fault counts, the failsafe with its vehicle time and the end;
4. scenarios/faults_process_kill.yaml, kill -9 of each program: the others stop and the summary says
   who died, how and when.

The mock runs fly concurrently (each is bound by its chain's round trips more than by the CPU).
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from _procs import alive_with

from bridge.faults import (
    REORDER_HOLD_US, FaultsConfig, LinkFaultConfig, LinkFaults, MavlinkFramer, frame_message_id, vehicle_time_us,
)
from bridge.mavlink.core import MavlinkConnection, mavlink2 as m
from bridge.scenario import ScenarioError, load_scenario
from sim.params import ParamError

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "scenarios"
N = 20_000  # datagrams per statistical check


def _conn() -> MavlinkConnection:
    return MavlinkConnection(1, 1)


def _odometry(c: MavlinkConnection, t_us: int) -> bytes:
    return c.send(m.MAVLink_odometry_message(t_us, 1, 0, 1.0, 2.0, 3.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                             0.0, 0.0, 0.0, [0.0] * 21, [0.0] * 21))


def _stream(f: LinkFaults, n: int, direction: str = "a_to_b", step_us: int = 1000) -> list[bytes]:
    """Push n numbered units one step apart and collect everything that comes out."""
    out: list[bytes] = []
    for i in range(n):
        f.push(i.to_bytes(4, "little") + b"payload", i * step_us, direction)
        out += f.pop_due(i * step_us, direction)
    out += f.pop_due(1 << 60, direction)
    return out


# ----------------------------------------------------------------------------- the model
def test_the_same_seed_gives_the_same_faults_and_another_seed_others():
    cfg = LinkFaultConfig(loss_fraction=0.2, burst_length=3.0, jitter_ms=5.0, duplicate_fraction=0.05,
                          reorder_fraction=0.05, corrupt_fraction=0.05)
    a = _stream(LinkFaults(cfg, seed=7), 3000)
    b = _stream(LinkFaults(cfg, seed=7), 3000)
    c = _stream(LinkFaults(cfg, seed=8), 3000)
    assert a == b
    assert a != c


def test_each_fault_happens_at_its_configured_rate():
    cfg = LinkFaultConfig(loss_fraction=0.1, duplicate_fraction=0.05, reorder_fraction=0.03,
                          corrupt_fraction=0.02)
    f = LinkFaults(cfg, seed=1)
    _stream(f, N)
    st = f.statistics()["directions"]["a_to_b"]
    kept = N - st["dropped"]
    print(f"{N} datagrams: {st}")
    # binomial standard deviations: loss 0.0021, the others < 0.0016; bounds are ~5 sigma
    assert abs(st["dropped"] / N - 0.1) < 0.01
    assert abs(st["duplicated"] / kept - 0.05) < 0.008
    assert abs(st["reordered"] / kept - 0.03) < 0.007
    assert abs(st["corrupted"] / kept - 0.02) < 0.006
    assert st["sent"] == kept + st["duplicated"]


def test_losses_come_in_bursts_of_the_configured_mean_length():
    n = 100_000
    f = LinkFaults(LinkFaultConfig(loss_fraction=0.3, burst_length=10.0), seed=2)
    _stream(f, n)
    st = f.statistics()["directions"]["a_to_b"]
    mean_burst = st["dropped"] / st["bursts"]
    print(f"loss {st['dropped'] / n:.3f}, {st['bursts']} bursts of {mean_burst:.2f} on average")
    assert abs(st["dropped"] / n - 0.3) < 0.03
    assert 8.5 < mean_burst < 11.5
    # independent losses (burst_length 1): runs average 1 / (1 - q)
    g = LinkFaults(LinkFaultConfig(loss_fraction=0.3), seed=2)
    _stream(g, n)
    sg = g.statistics()["directions"]["a_to_b"]
    assert abs(sg["dropped"] / sg["bursts"] - 1 / 0.7) < 0.1


def test_delays_lie_between_delay_and_delay_plus_jitter():
    f = LinkFaults(LinkFaultConfig(delay_ms=5.0, jitter_ms=20.0), seed=3)
    sent_at: dict[bytes, int] = {}
    delays = []
    for i in range(N):
        data = i.to_bytes(4, "little")
        sent_at[data] = i * 1000
        f.push(data, i * 1000, "a_to_b")
        for u in f.pop_due(i * 1000, "a_to_b"):
            delays.append(i * 1000 - sent_at[u])
    assert len(delays) > N - 30
    assert min(delays) >= 5000 and max(delays) <= 25_000 + 1000  # popped at the next 1 ms step
    mean = sum(delays) / len(delays)
    assert abs(mean - 15_500) < 600  # 5 + 20/2 ms, plus half a step of popping


def test_a_link_without_faults_changes_nothing():
    f = LinkFaults(LinkFaultConfig(), seed=4)
    units = [random.Random(0).randbytes(random.Random(i).randrange(1, 300)) for i in range(2000)]
    out = []
    for i, u in enumerate(units):
        f.push(u, i, "a_to_b")
        out += f.pop_due(i, "a_to_b")
    assert out == units
    st = f.statistics()["directions"]["a_to_b"]
    assert st["dropped"] == st["corrupted"] == st["duplicated"] == st["reordered"] == st["delayed"] == 0


def test_a_corrupted_datagram_differs_in_exactly_one_byte():
    f = LinkFaults(LinkFaultConfig(corrupt_fraction=1.0), seed=5)
    for i in range(200):
        data = bytes(range(40))
        f.push(data, i, "a_to_b")
        (got,) = f.pop_due(i, "a_to_b")
        assert len(got) == len(data) and sum(x != y for x, y in zip(got, data)) == 1


def test_a_reordered_datagram_comes_right_after_the_next_one_or_after_the_hold():
    f = LinkFaults(LinkFaultConfig(reorder_fraction=1.0), seed=6)
    f.push(b"first", 0, "a_to_b")
    assert f.pop_due(0, "a_to_b") == []
    f.push(b"second", 10, "a_to_b")  # held too (every unit is reordered) ... but the first goes after it
    assert f.pop_due(10, "a_to_b") == [b"second", b"first"]
    f.push(b"alone", 20, "a_to_b")
    assert f.pop_due(20 + REORDER_HOLD_US - 1, "a_to_b") == []
    assert f.pop_due(20 + REORDER_HOLD_US, "a_to_b") == [b"alone"]


def test_the_outage_follows_the_vehicle_clock_in_the_traffic_both_ways():
    """ODOMETRY carries the vehicle's time_usec: from 3 s to 5 s of it, nothing passes either way."""
    c = _conn()
    f = LinkFaults(LinkFaultConfig(outage_s=(3.0, 5.0)), seed=0, directions=("down", "up"))
    passed_down, passed_up = [], []
    for k in range(1000):  # 10 ms of vehicle time per step, host time unrelated (x3)
        t = k * 10_000
        f.push(_odometry(c, t), 3 * t, "down")
        if f.pop_due(3 * t, "down"):
            passed_down.append(t)
        f.push(b"setpoint", 3 * t + 1, "up")
        if f.pop_due(3 * t + 1, "up"):
            passed_up.append(t)
    lost = sorted(set(range(0, 10_000_000, 10_000)) - set(passed_down))
    assert lost[0] == 3_000_000 and lost[-1] == 4_990_000 and len(lost) == 200
    assert set(passed_up) == set(passed_down)
    st = f.statistics()
    assert st["outage"]["started_vehicle_s"] == 3.0 and st["outage"]["ended_vehicle_s"] == 5.0
    assert st["directions"]["down"]["outage_dropped"] == st["directions"]["up"]["outage_dropped"] == 200


def test_vehicle_time_is_read_from_hil_sensor_and_odometry_frames_only():
    c = _conn()
    hil = c.send(m.MAVLink_hil_sensor_message(1_234_567, *([0.0] * 13), 7))
    odo = _odometry(c, 9_000_000)
    hb = c.send(m.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
    assert vehicle_time_us(hil) == 1_234_567
    assert vehicle_time_us(b"garbage" + hb + odo + hil + b"\xfd\x05") == 9_000_000  # the newest
    assert vehicle_time_us(hb) is None
    assert frame_message_id(odo) == 331 and frame_message_id(hb) == 0


def test_delays_on_the_vehicle_clock_wait_for_vehicle_time_and_run_on_when_it_stalls():
    c = _conn()
    f = LinkFaults(LinkFaultConfig(delay_ms=20.0), seed=0, directions=("down", "up"), delay_clock="vehicle",
                   stall_us=50_000)
    f.push(b"before any vehicle time", 0, "up")
    assert f.pop_due(0, "up") == [b"before any vehicle time"]  # nothing waits for a clock that does not run
    f.push(_odometry(c, 1_000_000), 10, "down")
    f.push(b"cmd", 20, "up")
    f.push(_odometry(c, 1_019_000), 30, "down")
    assert f.pop_due(30, "up") == []  # 19 ms of vehicle time: not yet, whatever the host clock says
    f.push(_odometry(c, 1_020_000), 40, "down")
    assert f.pop_due(40, "up") == [b"cmd"]
    f.push(b"cmd2", 50, "up")  # then the vehicle clock stalls: after 50 ms the host clock moves it on
    assert f.pop_due(40 + 50_000 + 19_999, "up") == []
    assert f.pop_due(40 + 50_000 + 20_000, "up") == [b"cmd2"]


def test_a_stream_holds_through_its_outage_loses_nothing_and_keeps_its_order():
    c = _conn()
    f = LinkFaults(LinkFaultConfig(outage_s=(1.0, 1.5), jitter_ms=3.0, loss_fraction=0.5), seed=1,
                   directions=("sim", "ap"), stream=True)
    out = []
    for k in range(300):
        frame = c.send(m.MAVLink_hil_sensor_message(k * 10_000, *([0.0] * 13), 7))
        f.push(frame, k * 1000, "sim", protected=True)  # the lockstep frame: never lost
        out += f.pop_due(k * 1000, "sim")
    held_until = 100 * 1000 + 500_000  # the hold starts at the frame with 1.0 s and lasts 0.5 s (host)
    assert f.pop_due(held_until - 1, "sim") == []
    out += f.pop_due(held_until + 10_000, "sim")
    assert [vehicle_time_us(x) for x in out] == [k * 10_000 for k in range(300)]
    st = f.statistics()["directions"]["sim"]
    assert st["dropped"] == 0 and st["protected"] == 300 and st["outage_held"] == 200


def test_the_framer_cuts_a_stream_into_its_frames_byte_for_byte():
    c = _conn()
    frames = [_odometry(c, t) for t in range(50)] + [b"\x00\x01junk"] + [
        c.send(m.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)) for _ in range(20)]
    data = b"".join(frames)
    rng = random.Random(3)
    fr, units, i = MavlinkFramer(), [], 0
    while i < len(data):
        k = rng.randrange(1, 90)
        units += fr.feed(data[i:i + k])
        i += k
    assert b"".join(units) == data and fr.pending == 0
    assert sum(1 for u in units if frame_message_id(u) == 331) == 50


def test_fault_settings_are_checked_and_errors_name_file_key_found_and_expected():
    for bad in ({"loss_fraction": 1.5}, {"jitter_ms": -1.0}, {"delay_ms": float("inf")}, {"burst_length": 0.5},
                {"outage_s": (5.0, 3.0)}, {"duplicate_fraction": float("nan")}):
        with pytest.raises(ParamError):
            LinkFaultConfig(**bad)
    s = load_scenario(SCEN / "ci_smoke.yaml", ["faults.offboard_link.loss_fraction=0.25",
                                               "faults.hil_link.jitter_ms=2", "faults.seed=9"])
    assert s.faults.offboard_link.loss_fraction == 0.25 and s.faults.hil_link.jitter_ms == 2.0
    assert set(s.faults.links()) == {"offboard_link", "hil_link"} and s.faults.seed == 9
    assert load_scenario(SCEN / "ci_smoke.yaml").faults == FaultsConfig()
    with pytest.raises(ScenarioError) as e:
        load_scenario(SCEN / "faults_offboard_loss.yaml", ["faults.offboard_link.loss_fraction=2"])
    msg = str(e.value)
    assert "faults_offboard_loss.yaml" in msg and "faults.offboard_link.loss_fraction" in msg
    assert "found 2" in msg and "expected a fraction in [0, 1]" in msg
    with pytest.raises(ScenarioError, match=r"faults\.gcs_link\.outage: .*did you mean 'outage_s'"):
        load_scenario(SCEN / "ci_smoke.yaml", ["faults.gcs_link.outage=[1, 2]"])


# ----------------------------------------------------------------------------- the proxy
def _proxy_thread(args: list[str], stop: threading.Event) -> tuple[threading.Thread, list[int]]:
    from bridge.mavlink.proxy import add_arguments, run_from_args
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    ns = p.parse_args(args)
    code: list[int] = []
    th = threading.Thread(target=lambda: code.append(run_from_args(ns, stop=stop.is_set)), daemon=True)
    th.start()
    return th, code


def _free(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_udp_proxy_without_faults_passes_every_datagram_unchanged_both_ways(tmp_path):
    listen, fwd = _free(socket.SOCK_DGRAM), _free(socket.SOCK_DGRAM)
    comp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    comp.bind(("127.0.0.1", fwd))
    veh.bind(("127.0.0.1", 0))
    for s in (comp, veh):
        s.settimeout(2.0)
    stop = threading.Event()
    stats = tmp_path / "proxy.json"
    th, code = _proxy_thread([str(SCEN / "ci_smoke.yaml"), "--link", "offboard_link", "--listen",
                              f"udp://127.0.0.1:{listen}", "--forward", f"udp://127.0.0.1:{fwd}",
                              "--stats", str(stats)], stop)
    c = _conn()
    try:
        time.sleep(0.3)
        sent_down = [_odometry(c, 1000 * k) + bytes([k % 256]) * (k % 7) for k in range(300)]
        got_down, got_up = [], []
        for d in sent_down:
            veh.sendto(d, ("127.0.0.1", listen))
            data, peer = comp.recvfrom(65536)
            got_down.append(data)
            comp.sendto(data[::-1], peer)  # the companion answers whoever spoke: the proxy
            got_up.append(veh.recvfrom(65536)[0])
    finally:
        stop.set()
        th.join(5)
        comp.close()
        veh.close()
    assert not th.is_alive() and code == [0]
    assert got_down == sent_down and got_up == [d[::-1] for d in sent_down]
    st = json.loads(stats.read_text())
    dirs = st["directions"]
    assert dirs["autopilot_to_companion"]["received"] == dirs["autopilot_to_companion"]["sent"] == 300
    assert dirs["companion_to_autopilot"]["sent"] == 300 and st["vehicle_time_s"] == 0.299


def test_the_tcp_proxy_without_faults_carries_both_streams_byte_for_byte(tmp_path):
    listen, fwd = _free(socket.SOCK_STREAM), _free(socket.SOCK_STREAM)
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", fwd))
    srv.listen(1)
    srv.settimeout(3.0)
    stop = threading.Event()
    th, code = _proxy_thread([str(SCEN / "ci_smoke.yaml"), "--link", "hil_link", "--listen",
                              f"tcp://127.0.0.1:{listen}", "--forward", f"tcp://127.0.0.1:{fwd}"], stop)
    c = _conn()
    down = b"".join(c.send(m.MAVLink_hil_sensor_message(k, *([0.0] * 13), 7)) for k in range(400)) + b"tail"
    up = b"".join(c.send(m.MAVLink_hil_actuator_controls_message(k, [0.5] * 16, 129, 1)) for k in range(400))
    received: dict[str, bytearray] = {"ap": bytearray(), "sim": bytearray()}
    try:
        time.sleep(0.3)
        ap = socket.create_connection(("127.0.0.1", listen), timeout=3.0)
        sim, _ = srv.accept()
        rng = random.Random(1)
        for src, dst, data, key in ((sim, ap, down, "ap"), (ap, sim, up, "sim")):
            i = 0
            while i < len(data):
                k = rng.randrange(1, 700)
                src.sendall(data[i:i + k])
                i += k
            dst.settimeout(2.0)
            while len(received[key]) < len(data):
                chunk = dst.recv(65536)
                if not chunk:
                    break
                received[key] += chunk
        ap.close()
        sim.close()
    finally:
        stop.set()
        th.join(5)
        srv.close()
    assert not th.is_alive() and code == [0]
    assert bytes(received["ap"]) == down and bytes(received["sim"]) == up


# ----------------------------------------------------------------------------- the targets (mock runs)
_alive_with = alive_with


def _kill_when_flying(out: Path, program: str, flight_s: float, rate_hz: float, deadline_s: float) -> dict:
    """Wait for ``flight_s`` of logged flight, then kill -9 the run's ``program``; what was killed."""
    t_end = time.monotonic() + deadline_s
    from bridge.logging import log_row_count

    log = out / "offboard.f64"
    while time.monotonic() < t_end:
        rows = log_row_count(log)  # whole rows in the companion's binary log so far (0 before it exists)
        if rows >= flight_s * rate_hz:
            break
        time.sleep(0.05)
    for pid, cmd in _alive_with(str(out)):
        if f"bridge.cli {program} " in cmd:
            os.kill(pid, signal.SIGKILL)
            return {"pid": pid, "at": time.monotonic()}
    return {}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from bridge.mock_run import run_mock

    base = tmp_path_factory.mktemp("faults")
    out: dict[str, object] = {"base": base}
    jobs = {name: load_scenario(SCEN / f"faults_{name}.yaml") for name in ("offboard_loss", "offboard_bursts",
                                                                          "offboard_outage",
                                                                          "offboard_outage_reengage")}
    kill = load_scenario(SCEN / "faults_process_kill.yaml")
    t0 = time.monotonic()
    with ThreadPoolExecutor(9) as pool:  # six runs and three killers
        futures = {k: pool.submit(run_mock, sc, base / k, progress=False, write_report=(k == "offboard_outage"))
                   for k, sc in jobs.items()}
        kills = {}
        for prog in ("sim", "autopilot", "offboard"):
            kills[prog] = pool.submit(run_mock, kill, base / f"kill_{prog}", progress=False, write_report=False)
        killed = {prog: pool.submit(_kill_when_flying, base / f"kill_{prog}", prog, 1.0, 250.0, 120.0)
                  for prog in kills}
        for k, f in futures.items():
            out[k] = f.result(timeout=240)
        for prog in kills:
            out[f"kill_{prog}"] = kills[prog].result(timeout=240)
            out[f"killed_{prog}"] = killed[prog].result(timeout=240)
    print(f"fault runs: {time.monotonic() - t0:.1f} s of wall time")
    for k, v in out.items():
        if hasattr(v, "summary"):
            s = v.summary
            print(f"{k}: {s['status']}, flight_end {s['flight_end']}, final error "
                  f"{s.get('final_position_error_m')}, failsafes {s['flight']['failsafes']}, "
                  f"early_exit {s.get('early_exit')}")
    return out


def _totals(summary: dict, link: str = "offboard_link") -> dict:
    return summary["faults"][link]["totals"]


def test_target_1_ten_percent_loss_and_20_ms_jitter_completes_within_2_cm(runs):
    s = runs["offboard_loss"].summary
    t = _totals(s)
    assert s["status"] == "completed" and s["flight_end"] == "completed", s.get("error")
    assert s["final_position_error_m"] < 0.02 and not s["crashed"]
    # the faults happened, at about their rates, and the summary counts them
    assert 0.08 < t["dropped"] / t["received"] < 0.12
    d = s["faults"]["offboard_link"]["directions"]["companion_to_autopilot"]
    assert 7.0 < d["delay_mean_ms"] < 13.0 and d["delay_max_ms"] <= 20.0
    assert s["faults"]["offboard_link"]["config"]["jitter_ms"] == 20.0


def test_target_2_thirty_percent_burst_loss_completes_or_lands_never_crashes(runs):
    s = runs["offboard_bursts"].summary
    t = _totals(s)
    assert not s["crashed"], f"crashed: {s.get('crash_reason')}"
    assert s["flight_end"] in ("completed", "landed_by_failsafe", "landed"), s["flight_end"]
    assert 0.25 < t["dropped"] / t["received"] < 0.35


def test_target_3b_allowed_to_re_engage_the_companion_takes_the_vehicle_back_from_hold_and_finishes(runs):
    s = runs["offboard_outage_reengage"].summary
    fl = s["flight"]
    assert fl["failsafes"] >= 1 and not s["crashed"]
    assert s["flight_end"] == "completed_after_reengaging", s["flight_end"]
    assert s["final_position_error_m"] < 0.05 and s["exit_code"] == 0


def test_target_3_a_two_second_outage_gives_the_failsafe_then_a_landing_and_the_summary_says_so(runs):
    r = runs["offboard_outage"]
    s = r.summary
    f = s["faults"]["offboard_link"]
    assert not s["crashed"] and s["flight_end"] == "landed_by_failsafe", s["flight_end"]
    assert f["outage"]["started_vehicle_s"] == pytest.approx(3.0, abs=0.01)
    assert f["outage"]["ended_vehicle_s"] == pytest.approx(5.0, abs=0.01)
    assert f["totals"]["outage_dropped"] > 400  # 2 s of a 250 Hz stream, and more
    fl = s["flight"]
    assert fl["failsafes"] >= 1
    # the failsafe at COM_OF_LOSS_T (0.5 s) into the outage, seen in the autopilot's own words
    t_fs = min(e["vehicle_time_s"] for e in fl["failsafe_events"])
    assert 3.4 <= t_fs <= 4.0
    assert any(e.get("mode") == "LAND" for e in fl["vehicle_events"])
    # never flown on after it: the companion handed the vehicle over, and the run ends with the landing
    assert fl["companion_phase"] == "done" and s["status"] == "completed", (fl["companion_phase"], s["status"])
    report = (r.out_dir / "report.md").read_text()
    assert "## Faults" in report and "outage_dropped" in report and "landed_by_failsafe" in report


@pytest.mark.parametrize("program", ["sim", "autopilot", "offboard"])
def test_target_4_kill_9_of_a_program_stops_the_others_and_the_summary_says_who_died_and_when(runs, program):
    res, killed = runs[f"kill_{program}"], runs[f"killed_{program}"]
    assert killed, f"the run's {program} was not found to kill"
    s = res.summary
    died = s["early_exit"]
    assert died["process"] == program and died["signal"] == "SIGKILL" and died["exit_code"] == -9
    assert s["status"] == "failed" and program in s["error"] and "SIGKILL" in s["error"]
    assert died["vehicle_time_s"] is not None and died["vehicle_time_s"] > 1.5  # in the flight (take-off ~1.4 s)
    assert _alive_with(str(res.out_dir)) == []
    assert (res.out_dir / "summary.json").exists() and (res.out_dir / "log.f64").exists()
    if program == "offboard":
        # the companion's death leaves the vehicle to the autopilot's failsafe, which lands it
        assert s["flight_end"] == "landed_by_failsafe" and s["flight"]["landing_wait"]["safe"]
    else:
        assert s["flight_end"] == "in_air"  # the run stopped with the vehicle flying, and says so
