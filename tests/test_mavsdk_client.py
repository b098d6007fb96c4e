"""A real MAVLink client: MAVSDK (the ``mavsdk`` 4.x native binding, asyncio API) flies the mock autopilot.

Specification: with the simulator (``quadlink sim``, real time) and the mock
autopilot (``quadlink autopilot``) running as separate processes on loopback,
MAVSDK, listening with ``udpin://`` as it does for PX4, discovers the system,
reads position, attitude, armed state, flight mode, battery and health, arms
with ``action``, starts offboard with ``set_actuator_control``, sees the
vehicle climb, stops offboard (the mock goes to HOLD), lands and sees it
disarm. Everything is on 127.0.0.1 with free ports, bounded in time, and
every process is stopped at the end.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import ActuatorControl, ActuatorControlGroup, OffboardAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = str(ROOT / "scenarios" / "ci_smoke.yaml")
SIM_SET = ["--set", "rates.esc_hz=2000"]  # a cheaper ESC integration: the simulator keeps real time on 2 cores
TEST_TIMEOUT_S = 40.0
HOVER = 0.50  # ESC input at hover for the paper's plant (5 % heavier than nominal) in speed-loop ESCs


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Chain:
    """The simulator and the mock autopilot as child processes; stopped (and waited for) by ``close``."""

    def __init__(self, tmp: Path) -> None:
        self.hil_port = _free_port(socket.SOCK_STREAM)
        self.api_port = _free_port(socket.SOCK_DGRAM)
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.logs = {n: open(tmp / f"{n}.log", "w+") for n in ("sim", "autopilot")}
        self.procs = [
            subprocess.Popen([sys.executable, "-m", "bridge.cli", "sim", SCENARIO, "--hil",
                              f"tcp://127.0.0.1:{self.hil_port}", "--speed", "1", *SIM_SET],
                             cwd=ROOT, env=env, stdout=self.logs["sim"], stderr=subprocess.STDOUT),
            subprocess.Popen([sys.executable, "-m", "bridge.cli", "autopilot", "--hil",
                              f"tcp://127.0.0.1:{self.hil_port}", "--mavlink", f"udp://127.0.0.1:{self.api_port}",
                              "--mavlink-port", "0", "--scenario", SCENARIO, *SIM_SET,
                              "--param", "COM_DISARM_LAND=1.0", "--param", "MPC_LAND_SPEED=1.0"],
                             cwd=ROOT, env=env, stdout=self.logs["autopilot"], stderr=subprocess.STDOUT),
        ]

    def output(self) -> str:
        out = []
        for name, f in self.logs.items():
            f.flush()
            f.seek(0)
            out.append(f"--- {name}\n{f.read()[-3000:]}")
        return "\n".join(out)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        for f in self.logs.values():
            f.close()


class Px4Chain(Chain):
    """The simulator (real time, no lockstep) and PX4 v1.13.3 nolockstep SITL on quadlink's airframe."""

    def __init__(self, tmp: Path) -> None:
        from bridge.px4_sitl import Px4Process

        self.px4 = Px4Process(os.environ["QUADLINK_PX4_SITL"], tmp / "px4run", lockstep=False, instance=7)
        self.hil_port, self.api_port = self.px4.ports.hil_tcp, self.px4.ports.offboard_udp
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.logs = {"sim": open(tmp / "sim.log", "w+")}
        self.procs = [subprocess.Popen([sys.executable, "-m", "bridge.cli", "sim", SCENARIO, "--hil",
                                        f"tcp://127.0.0.1:{self.hil_port}", "--speed", "1", "--free-run", *SIM_SET],
                                       cwd=ROOT, env=env, stdout=self.logs["sim"], stderr=subprocess.STDOUT)]
        self.px4.start()

    def output(self) -> str:
        return super().output() + "\n--- px4\n" + self.px4.console_text()[-3000:]

    def close(self) -> None:
        self.px4.stop()
        super().close()


_PX4 = os.environ.get("QUADLINK_PX4_SITL", "")


@pytest.fixture(params=["mock", pytest.param("px4", marks=pytest.mark.skipif(
    not (_PX4 and os.access(_PX4, os.X_OK)), reason="QUADLINK_PX4_SITL does not name a PX4 SITL launcher"))])
def chain(request, tmp_path):
    c = Chain(tmp_path) if request.param == "mock" else Px4Chain(tmp_path)
    c.kind = request.param
    try:
        yield c
    finally:
        c.close()


async def _until(get, pred, timeout_s: float, what: str):
    """Poll ``await get()`` until ``pred(value)``; the last value, or AssertionError naming ``what``."""
    t_end = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < t_end:
        value = await get()
        if pred(value):
            return value
        await asyncio.sleep(0.1)
    raise AssertionError(f"{what}: still {value!r} after {timeout_s} s")


def _controls(thrust: float) -> ActuatorControl:
    # group 0: roll, pitch, yaw, thrust (PX4 v1.13 semantics); the rest unused
    return ActuatorControl([ActuatorControlGroup([0.0, 0.0, 0.0, thrust, 0.0, 0.0, 0.0, 0.0])])


async def _fly(chain: Chain) -> dict:
    seen: dict = {}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{chain.api_port}")
        system = await mavsdk.first_autopilot(timeout_s=15.0)
        assert system is not None, "no autopilot discovered"
        seen["autopilot"] = await system.autopilot_type()
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        pos = await _until(tel.position, lambda p: math.isfinite(p.latitude_deg), 10.0, "position")
        seen["position"] = pos
        seen["attitude"] = await tel.attitude_euler()
        seen["armed0"] = await tel.armed()
        seen["mode0"] = await _until(tel.flight_mode, lambda f: f != FlightMode.UNKNOWN, 5.0, "flight mode")
        seen["battery"] = await _until(tel.battery, lambda b: math.isfinite(b.voltage_v), 3.0, "battery")  # 1 Hz
        seen["health"] = await _until(tel.health, lambda h: h.is_armable and h.is_global_position_ok, 10.0,
                                      "health")

        await action.arm()
        seen["armed1"] = await _until(tel.armed, bool, 3.0, "armed")
        await offboard.set_actuator_control(_controls(0.0))  # the setpoint stream first (PX4's rule)
        await asyncio.sleep(1.3)
        alt0 = (await tel.position()).relative_altitude_m
        await offboard.set_actuator_control(_controls(HOVER + 0.04))
        await offboard.start()
        seen["mode1"] = await _until(tel.flight_mode, lambda f: f == FlightMode.OFFBOARD, 3.0, "OFFBOARD")
        climbed = await _until(tel.position, lambda p: p.relative_altitude_m > alt0 + 1.0, 6.0, "climb")
        seen["climb_m"] = climbed.relative_altitude_m - alt0
        seen["in_air"] = await _until(tel.in_air, bool, 2.0, "in air")  # EXTENDED_SYS_STATE, 5 Hz
        await offboard.set_actuator_control(_controls(HOVER))
        await offboard.stop()
        seen["mode2"] = await _until(tel.flight_mode, lambda f: f == FlightMode.HOLD, 3.0, "HOLD after stop")
        await action.land()
        seen["mode3"] = await _until(tel.flight_mode, lambda f: f == FlightMode.LAND, 3.0, "LAND")
        # PX4 lands at MPC_LAND_SPEED 0.7 m/s and disarms COM_DISARM_LAND 2 s after touchdown (the mock
        # here: 1 m/s, 1 s)
        land_s = 12.0 if getattr(chain, "kind", "mock") == "mock" else 30.0
        seen["armed2"] = await _until(tel.armed, lambda a: not a, land_s, "disarmed after landing")
        seen["final_alt_m"] = (await tel.position()).relative_altitude_m
    return seen


def test_mavsdk_sees_arms_flies_offboard_holds_lands_and_disarms(chain):
    """The same client and the same expectations against the mock and against PX4 v1.13.3."""
    try:
        seen = asyncio.run(asyncio.wait_for(_fly(chain), TEST_TIMEOUT_S + (50 if chain.kind == "px4" else 0)))
    except BaseException as e:
        raise AssertionError(f"{type(e).__name__}: {e}\n{chain.output()}") from e
    pos = seen["position"]
    # PX4's SITL home (EKF2's GPS estimate of it, against PX4)
    assert pos.latitude_deg == pytest.approx(47.397742, abs=1e-5)
    assert pos.longitude_deg == pytest.approx(8.545594, abs=1e-5)
    assert pos.absolute_altitude_m == pytest.approx(488.0, abs=1.0)
    assert abs(pos.relative_altitude_m) < 0.3
    att = seen["attitude"]
    assert abs(att.roll_deg) < 2 and abs(att.pitch_deg) < 2
    assert seen["armed0"] is False and seen["mode0"] != FlightMode.UNKNOWN
    if chain.kind == "mock":
        assert seen["mode0"] == FlightMode.HOLD
        assert seen["battery"].voltage_v == pytest.approx(11.1, abs=0.2)  # PX4 simulates its own battery
    assert seen["health"].is_armable
    if chain.kind == "mock":  # PX4 v1.13.3 SITL leaves the gyro calibration health bit clear
        assert seen["health"].is_gyrometer_calibration_ok
    assert seen["armed1"] is True
    assert seen["mode1"] == FlightMode.OFFBOARD
    assert seen["climb_m"] > 1.0 and seen["in_air"] is True
    assert seen["mode2"] == FlightMode.HOLD
    assert seen["armed2"] is False
    assert abs(seen["final_alt_m"]) < 0.3
