"""Against the real PX4 SITL (v1.13.3 lockstep and nolockstep, v1.15.2), when ``QUADLINK_PX4_SITL`` names a launcher.

Specification:
- every ``quadlink run ... --mode px4`` command of the README works as pasted
  and flies the paper's Section 5.3 scenario through PX4 to its targets
  (rates path: final error < 5 cm on v1.13 and v1.15; actuators path: final
  < 2 cm, RMS against the shaped reference < 5 cm; PX4 on the wall clock,
  that flight is flown a second time when the first misses, and the second
  must pass);
- PX4's own AUTO take-off on quadlink's simulator climbs to about 2.5 m and
  holds it;
- the mock autopilot and PX4 fly the same scenario on the same path within
  a factor of 2 of each other's RMS error (PX4's own spread run to run);
- in lockstep the companion gate's lag is one ODOMETRY period and two HIL
  steps (16 ms);
- the simulator sends PX4 no HEARTBEAT or ESC_INFO, and the companion gets
  ESC_STATUS and EXTENDED_SYS_STATE about once per ODOMETRY.
(The MAVSDK client test against PX4 is in test_mavsdk_client.py.)

Each test runs its own PX4 instance (its own ports) and stops it by PID.
Without the launcher every test here skips, and says why.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
LAUNCHER = os.environ.get("QUADLINK_PX4_SITL", "")
needs_px4 = pytest.mark.skipif(not (LAUNCHER and os.access(LAUNCHER, os.X_OK)),
                               reason="QUADLINK_PX4_SITL does not name a PX4 SITL launcher (.ci/run sets it)")
RUN_TIMEOUT_S = 240


def readme_px4_commands() -> list[str]:
    """The ``quadlink run ... --mode px4`` command lines of the README, as written."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return [m.group(1).strip() for m in re.finditer(r"^ {4}(quadlink run [^\n]*--mode px4[^\n]*)$", text, re.M)]


def _run(cmd: str, out: Path, instance: int) -> tuple[int, dict, str]:
    argv = shlex.split(cmd)
    assert argv[:2] == ["quadlink", "run"]
    full = [sys.executable, "-m", "bridge.cli", *argv[1:], "--out", str(out), "--no-progress",
            "--px4-instance", str(instance)]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run(full, cwd=ROOT, env=env, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        summary = {}
    return p.returncode, summary, p.stdout + p.stderr


_RESULTS: dict[str, dict] = {}


def _within_the_actuators_targets(s: dict) -> bool:
    """Issue 7's actuators-path targets: completed, final < 2 cm, RMS < 5 cm."""
    return (s.get("status") == "completed" and s.get("final_position_error_m", 1.0) < 0.02
            and s.get("rms_position_error_m", 1.0) < 0.05)


def test_the_readme_gives_every_px4_path() -> None:
    cmds = readme_px4_commands()
    assert any("--free-run" in c for c in cmds), cmds  # v1.13 nolockstep, actuators
    assert any("--v1.15" in c for c in cmds), cmds
    assert any("--free-run" not in c and "--v1.15" not in c for c in cmds), cmds  # v1.13 lockstep, rates


@needs_px4
@pytest.mark.parametrize("k", range(len(readme_px4_commands())), ids=lambda k: readme_px4_commands()[k])
def test_each_readme_px4_command_flies_section_5_3_through_px4(k: int, tmp_path: Path) -> None:
    cmd = readme_px4_commands()[k]
    attach = "--attach" in cmd
    external = None
    if attach:  # the README's own recipe: PX4 started by hand on quadlink's airframe with vision fusion
        from bridge.px4_sitl import Px4Process

        external = Px4Process(LAUNCHER, tmp_path / "by-hand", instance=1 + k, vision=True)
        external.start()
    run_dir = tmp_path
    try:
        code, s, output = _run(cmd, run_dir, instance=1 + k)
        if "--free-run" in cmd and not _within_the_actuators_targets(s):
            # PX4 on the wall clock: the flight depends on the host's scheduling. Once in 13 runs (a clean
            # clone's CI, 2026-12-18) it fell into a 3 s limit cycle on saturated motors and ended 130 mm off
            # (docs/px4.md); a second flight is flown and both are printed, and the second must pass
            print(f"\n{cmd}: first flight off the targets (status {s.get('status')}, final "
                  f"{s.get('final_position_error_m')} m, RMS {s.get('rms_position_error_m')} m, peak tilt "
                  f"{s.get('peak_tilt_deg')} deg): flown again")
            run_dir = tmp_path / "again"
            code, s, output = _run(cmd, run_dir, instance=1 + k)
    finally:
        if external is not None:
            external.stop()
    detail = f"{cmd}\n{output[-2000:]}\n{(run_dir / 'offboard.stderr.txt').read_text()[-2000:] if (run_dir / 'offboard.stderr.txt').exists() else ''}"
    assert s.get("status") == "completed" and not s.get("crashed"), detail
    if not attach:
        assert (run_dir / "px4.out").stat().st_size > 0 and (run_dir / "px4.ulg").exists(), detail
    # the chain's CPUs (bridge.cpu_affinity; the README's commands keep the default, --cpu off): read
    # back for PX4's threads too, where the scheduler may put them
    cpu = s["cpu"]
    assert cpu["pinned_to"] is None and cpu["reason"] == "off (--cpu off)", cpu
    if not attach:
        assert {"px4", "sim", "offboard"} <= set(cpu["programs"]), cpu
        assert cpu["programs"]["px4"] == sorted(os.sched_getaffinity(0)), cpu
    if "--free-run" not in cmd:  # the companion gate's lag, as the simulator took it
        gate = s["mavlink"]["programs"]["sim"]["timing"]["companion_gate"]
        assert gate["lag_us"] == 16_000, gate
    # the simulator sends PX4 only what its simulator module reads; the companion reads the rotor speeds and
    # the land detector as often as ODOMETRY, not twice as often (docs/px4.md)
    sent = s["mavlink"]["programs"]["sim"]["link"]["messages_out"]
    assert not {"HEARTBEAT", "ESC_INFO"} & set(sent) and sent["HIL_SENSOR"] > 1000, sent
    if "--free-run" not in cmd and not attach:
        got = json.loads((run_dir / "offboard_stats.json").read_text())["link"]["messages_in"]
        # (PX4 v1.13 SITL sends no ESC_STATUS at all, asked or not)
        assert got.get("ESC_STATUS", 0) <= 1.2 * got["ODOMETRY"], got
        assert 0.5 * got["ODOMETRY"] <= got["EXTENDED_SYS_STATE"] <= 1.2 * got["ODOMETRY"], got
    fe, rms = s["final_position_error_m"], s["rms_position_error_m"]
    actuators = s["interface"] == "actuators"
    if actuators:
        assert fe < 0.02 and rms < 0.05, f"final {fe:.4f} m, RMS {rms:.4f} m\n{detail}"
    else:
        assert fe < 0.05, f"final {fe:.4f} m\n{detail}"
    assert code == 0, detail
    if not attach and "--set" not in cmd:
        _RESULTS[s["interface"] + ("-v1.15" if "--v1.15" in cmd else "")] = s
    print(f"\n{cmd}: final {fe * 1000:.1f} mm, RMS {rms * 1000:.1f} mm, peak tilt {s['peak_tilt_deg']:.1f} deg, "
          f"{s['real_time_factor']:.2f}x real time")


@needs_px4
def test_mock_and_px4_agree_on_the_rates_path(tmp_path: Path) -> None:
    px4 = _RESULTS.get("rates")
    if px4 is None:
        code, px4, output = _run("quadlink run scenarios/paper_px4.yaml --mode px4", tmp_path / "px4", instance=5)
        assert px4.get("status") == "completed", output[-2000:]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "bridge.cli", "run", "scenarios/paper_px4.yaml", "--mode", "mock",
                        "--interface", "rates", "--out", str(tmp_path / "mock"), "--no-progress"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    mock = json.loads((tmp_path / "mock" / "summary.json").read_text())
    a, b = mock["rms_position_error_m"], px4["rms_position_error_m"]
    print(f"\nrates path, paper_px4: RMS error mock {a * 1000:.1f} mm, PX4 v1.13 {b * 1000:.1f} mm "
          f"({100 * (a - b) / b:+.0f} %)")
    assert mock["status"] == "completed", p.stdout + p.stderr
    # PX4's lockstep run is not repeatable to the mm: the companion answers within the gate's lag, not at
    # a fixed vehicle time; measured 14.9-17.1 mm RMS over 15 runs at the gate's 16 ms (docs/px4.md), 21.4 mm
    # once in CI at 24 ms (2026-12-17), the mock 12.8 mm: they agree within PX4's spread, a factor of 2 either way
    assert 0.5 * b <= a <= 2.0 * b, f"mock {a:.4f} m against PX4 {b:.4f} m"


@needs_px4
@pytest.mark.parametrize("version", ["v1.13", "v1.15"])
def test_px4s_own_takeoff_on_quadlinks_simulator_climbs_to_2_5_m_and_holds(tmp_path: Path, version: str) -> None:
    from pymavlink import mavutil

    from bridge.logging import read_log
    from bridge.px4_sitl import Px4Process

    px4 = Px4Process(LAUNCHER, tmp_path, instance=6 if version == "v1.13" else 8, version=version)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    truth = tmp_path / "truth.f64"
    sim = subprocess.Popen([sys.executable, "-m", "bridge.cli", "sim", "scenarios/hover.yaml", "--hil",
                            f"tcp://127.0.0.1:{px4.ports.hil_tcp}", "--speed", "0", "--step-us", "4000",
                            "--log", str(truth), "--set", "wind.model=none"],
                           cwd=ROOT, env=env, stdout=open(tmp_path / "sim.out", "w"), stderr=subprocess.STDOUT)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{px4.ports.offboard_udp}", source_system=255)
    z: list[float] = []
    t_last_us = 0
    try:
        px4.start()
        assert gcs.wait_heartbeat(timeout=30), "no PX4 heartbeat"
        import time

        t_end = time.monotonic() + 90
        phase = "wait"
        while time.monotonic() < t_end:
            gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            msg = gcs.recv_match(type=["LOCAL_POSITION_NED", "HEARTBEAT", "COMMAND_ACK"], blocking=True, timeout=0.5)
            if msg is None:
                continue
            if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                armed = bool(msg.base_mode & 128)
                # PX4 boots in a manual mode, where arming needs manual control ("Arming denied! manual
                # control lost", seen once from v1.13): arm in Hold (AUTO.LOITER), as a headless GCS does
                in_hold = ((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF) == (4, 3)
                if phase == "wait" and not in_hold:
                    gcs.mav.command_long_send(px4.ports.system_id, 1, 176, 0, 1, 4, 3, 0, 0, 0, 0)  # DO_SET_MODE
                elif phase == "wait":
                    gcs.mav.command_long_send(px4.ports.system_id, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
                    phase = "arming"
                elif phase == "arming" and armed:
                    gcs.mav.command_long_send(px4.ports.system_id, 1, 22, 0, 0, 0, 0, float("nan"), float("nan"),
                                              float("nan"), float("nan"))
                    phase = "takeoff"
            elif msg.get_type() == "LOCAL_POSITION_NED" and phase == "takeoff":
                z.append(-msg.z)
                t_last_us = int(msg.time_boot_ms) * 1000  # lockstep: PX4's clock is the simulator's
                if len(z) > 400:
                    break
            elif msg.get_type() == "COMMAND_ACK" and msg.command == 400 and msg.result != 0 and phase == "arming":
                phase = "wait"  # not ready yet: ask again at the next heartbeat
    finally:
        gcs.close()
        px4.stop()
        sim.terminate()
        try:
            sim.wait(10)
        except subprocess.TimeoutExpired:
            sim.kill()
    assert len(z) > 400, (f"PX4 did not take off (phase {phase}); simulator: "
                          f"{(tmp_path / 'sim.out').read_text()[-600:]}\nPX4: {px4.console_text()[-1500:]}")
    hold = z[-100:]
    tr = read_log(truth)
    k = int(np.searchsorted(tr["time_usec"], t_last_us))
    z_true = float(tr["z_m"][min(k, len(tr["z_m"]) - 1)])
    print(f"\nPX4 {version} AUTO take-off to 2.5 m: PX4's local z {min(hold):.3f}..{max(hold):.3f} m over its last "
          f"100 samples; the simulator's truth {z_true:.3f} m at the last one (PX4's estimate {z[-1]:.3f} m)")
    assert max(hold) - min(hold) < 0.2  # PX4 holds its own height steadily
    # and the vehicle is truly at the take-off altitude, whatever EKF2's height reference says (its local
    # z was 1-15 cm off the truth on v1.13's barometer, -10..+40 cm on v1.15's GPS here: docs/px4.md;
    # v1.15's truth at the hold 2.325-2.559 m over 4 runs on 2026-12-17, so 25 cm there)
    assert abs(z_true - 2.5) < (0.15 if version == "v1.13" else 0.25)
