"""The offboard companion's sans-IO core (bridge/mavlink/offboard.py), clock advanced by hand.

Specification: the companion waits for a PX4 heartbeat, asks for the
telemetry it needs at its control rate (retrying unanswered commands like
MAVSDK), never arms before its checks pass (on the ground, pre-arm bit) and
never forces, streams setpoints for more than 1 s before asking for OFFBOARD
and arms in OFFBOARD (PX4 v1.14+ refuses to arm in POSCTL without manual control),
answers every ODOMETRY with a setpoint that echoes its time (the lockstep
handshake), sends exactly the controller's motor outputs through the inverse
of PX4's mixer, stops and reports when the autopilot leaves OFFBOARD or the
link is lost, asks for its telemetry again when the autopilot comes back, and
lands at the end. Flown through the mock autopilot and the simulator
(in-process, no sockets), the loop matches the in-process run of the same
controller.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.mavlink.autopilot import AutopilotConfig, MockAutopilot
from bridge.mavlink.core import MAVLINK_MSG_ID_ESC_STATUS, MavlinkConnection, mavlink2 as m
from bridge.mavlink.hil import HilConfig, HilSimulatorCore
from bridge.mavlink.offboard import OffboardCompanion, OffboardConfig
from controllers.px4_mixer import Px4Mixer
from controllers.types import ActuatorCommand, FlatReference, FrameMeasurement
from sim.params import VehicleParams
from _sans_io_chain import fire_due_timers

STEP_US = 4000
U_FIXED = np.array([0.50, 0.46, 0.48, 0.52])  # reproducible through PX4's quad_x mixer


class StubController:
    """A frame controller with fixed outputs, recording what it was given."""

    def __init__(self) -> None:
        self.calls: list[tuple[float, np.ndarray]] = []
        self.resets = 0
        self.U = np.array([14.0, 0.0, 0.0, 0.0])

    def reset(self) -> None:
        self.resets += 1

    def telemetry_names(self) -> tuple[str, ...]:
        return ("phi_d_rad", "theta_d_rad")

    def telemetry(self) -> np.ndarray:
        return np.array([0.02, -0.01])  # tilt references [rad]

    def step(self, meas: FrameMeasurement, ref: FlatReference, t_s: float) -> ActuatorCommand:
        self.calls.append((t_s, meas.position_m.copy()))
        return ActuatorCommand(u=U_FIXED.copy(), esc_mode="speed_loop", U=self.U.copy(),
                               rotor_speed_ref_rad_s=np.zeros(4), saturated=np.zeros(4, dtype=bool))


class StubReference:
    def sample(self, t_s: float, out: FlatReference | None = None) -> FlatReference:
        out = out if out is not None else FlatReference()
        out.position_m[:] = (0.0, 0.0, min(t_s, 1.0))
        out.yaw_rad = math.pi / 2  # nose north, as the odometry's (1, 0, 0, 0) in NED
        return out


class FakePx4:
    """A scripted PX4 on the other end of the link; the companion's output is decoded into ``log``."""

    def __init__(self, **cfg) -> None:
        cfg.setdefault("duration_s", 1.0)
        self.ctrl = StubController()
        self.comp = OffboardCompanion(OffboardConfig(**cfg), self.ctrl, StubReference(), VehicleParams(), 0)
        self.px4 = MavlinkConnection(1, 1)
        self.sim = MavlinkConnection(1, 51)
        self.rx = MavlinkConnection(9, 9)
        self.log: list = []
        self.now = 0
        self.t = 0  # autopilot (vehicle) time [us]
        self.armed = False
        self.mode = (4, 3)

    def feed(self, msg, conn: MavlinkConnection | None = None) -> None:
        self.comp.receive_data((conn or self.px4).send(msg), self.now)
        self.drain()

    def drain(self) -> None:
        self.rx.receive_data(self.comp.data_to_send())
        self.log += list(self.rx.events())

    def tick(self, us: int) -> None:
        end = self.now + us
        while self.now < end:
            self.now = min(end, self.now + 10_000)
            t = self.comp.get_timer()
            if t is not None and t <= self.now:
                self.comp.handle_timer(self.now)
        self.drain()

    def heartbeat(self) -> None:
        main, sub = self.mode
        base = 1 | (128 if self.armed else 0)
        self.feed(m.MAVLink_heartbeat_message(2, 12, base, (main << 16) | (sub << 24), 3, 3))

    def of(self, name: str, since: int = 0) -> list:
        return [x for x in self.log[since:] if x.get_type() == name]

    def commands(self, since: int = 0) -> list:
        return self.of("COMMAND_LONG", since)

    def ack_all(self, result: int = 0) -> None:
        """Answer every command not answered yet."""
        start, end = getattr(self, "_acked", 0), len(self.log)
        self._acked = end
        for c in [x for x in self.log[start:end] if x.get_type() == "COMMAND_LONG"]:
            self.feed(m.MAVLink_command_ack_message(c.command, result, 0, 0, 1, 191))

    def odometry(self, n: int = 1, z_ned: float = 0.0) -> None:
        for _ in range(n):
            self.t += STEP_US
            self.now += STEP_US
            self.feed(m.MAVLink_odometry_message(
                self.t, m.MAV_FRAME_LOCAL_NED, m.MAV_FRAME_BODY_FRD, 0.0, 0.0, z_ned, [1.0, 0.0, 0.0, 0.0],
                0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [float("nan")] + [0.0] * 20, [float("nan")] + [0.0] * 20, 0, 1, 100))

    def status(self, landed: bool = True, prearm: bool = True) -> None:
        self.feed(m.MAVLink_extended_sys_state_message(0, 1 if landed else 2))
        pre = m.MAV_SYS_STATUS_PREARM_CHECK
        self.feed(m.MAVLink_sys_status_message(pre, pre, pre if prearm else 0, 0, 11100, 0, 90, 0, 0, 0, 0, 0, 0))

    def configured(self) -> None:
        self.heartbeat()
        for _ in range(6):
            self.tick(100_000)  # a queued command goes out after 100 ms without ODOMETRY to ride on
            self.ack_all()
        assert self.comp.phase == "wait_ready"

    def flying(self) -> None:
        """Drive the companion to OFFBOARD and its first control step."""
        self.configured()
        self.status()
        self.odometry(310)  # > 1.2 s of prestream
        mode = [c for c in self.commands() if c.command == m.MAV_CMD_DO_SET_MODE]
        assert mode
        self.mode = (6, 0)
        self.ack_all()
        self.odometry(1)  # the arm request rides on the next setpoint
        self.armed = True
        self.ack_all()
        self.heartbeat()
        assert self.comp.phase == "flying"
        self.odometry(1)


# ----------------------------------------------------------------------------- discovery and configuration
def test_only_heartbeats_go_out_until_a_px4_autopilot_is_heard():
    f = FakePx4()
    f.tick(3_500_000)
    assert {x.get_type() for x in f.log} == {"HEARTBEAT"}
    hb = f.of("HEARTBEAT")[0]
    # a GCS-type heartbeat, as MAVSDK's: PX4 sends STATUSTEXT only where a GCS is heard
    assert (hb.type, hb.autopilot) == (m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID)
    f.feed(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3),
           MavlinkConnection(255, 190))
    f.feed(m.MAVLink_heartbeat_message(0, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3), f.sim)  # the simulator
    assert f.commands() == [] and f.comp.phase == "wait_heartbeat"
    f.heartbeat()
    assert f.commands() == []  # queued for the next ODOMETRY's answer ...
    f.tick(100_000)  # ... or 100 ms, whichever first
    first = f.commands()[0]
    assert (first.command, first.param1, first.param2) == (m.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                           m.MAVLINK_MSG_ID_ODOMETRY, 4000.0)
    assert (first.target_system, first.target_component) == (1, 1)


def test_telemetry_is_requested_at_the_control_rate():
    f = FakePx4(control_rate_hz=125.0)
    f.configured()
    req = {int(c.param1): c.param2 for c in f.commands() if c.command == m.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert req[m.MAVLINK_MSG_ID_ODOMETRY] == 8000.0
    assert req[MAVLINK_MSG_ID_ESC_STATUS] == 8000.0
    assert m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE in req and m.MAVLINK_MSG_ID_SYS_STATUS in req


def test_the_rotor_speeds_and_land_detector_are_asked_at_the_state_interval_when_one_is_given():
    """PX4 gives ODOMETRY every 8 ms in lockstep whatever is asked: ESC_STATUS and EXTENDED_SYS_STATE
    at the 4 ms control period would only double the datagrams the companion reads."""
    f = FakePx4(control_rate_hz=250.0, state_interval_us=8000)
    f.configured()
    req = {int(c.param1): c.param2 for c in f.commands() if c.command == m.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert req[m.MAVLINK_MSG_ID_ODOMETRY] == 4000.0
    assert req[MAVLINK_MSG_ID_ESC_STATUS] == req[m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE] == 8000.0
    for bad in (-1, 100_001, 2.5):  # (rarer than the rotor speeds' 0.1 s freshness: refused)
        with pytest.raises(ValueError, match="state_interval_us"):
            OffboardConfig(state_interval_us=bad)


def test_the_onboard_streams_the_companion_does_not_read_are_turned_off_after_its_own_requests():
    """PX4's onboard link streams ~25 messages by default; the companion reads a few. Once its own requests
    are answered it asks (interval -1, unacknowledged) for the rest to stop, all together with one answer:
    never the messages it reads, nor HEARTBEAT."""
    from bridge.mavlink.offboard import _UNREAD_STREAMS

    read = {m.MAVLINK_MSG_ID_HEARTBEAT, m.MAVLINK_MSG_ID_ODOMETRY, m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
            m.MAVLINK_MSG_ID_SYS_STATUS, MAVLINK_MSG_ID_ESC_STATUS, m.MAVLINK_MSG_ID_COMMAND_ACK,
            m.MAVLINK_MSG_ID_STATUSTEXT, m.MAVLINK_MSG_ID_TIMESYNC, m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN}
    assert len(_UNREAD_STREAMS) >= 20 and not read & set(_UNREAD_STREAMS)
    for quiet in (True, False):
        f = FakePx4(quiet_unread_streams=quiet)
        f.configured()
        f.tick(100_000)  # (queued: with the next answer, or 100 ms later)
        off = [int(c.param1) for c in f.commands()
               if c.command == m.MAV_CMD_SET_MESSAGE_INTERVAL and c.param2 == -1.0]
        assert off == (list(_UNREAD_STREAMS) if quiet else []), off
        assert f.comp.phase == "wait_ready"
        # their answers, refusals among them, are theirs: no tracked request takes one (an ACK names only
        # the command), nothing is aborted or reported
        reports = len(f.comp.reports)
        for _ in off:
            f.feed(m.MAVLink_command_ack_message(m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAV_RESULT_FAILED, 0, 0, 1, 191))
        assert f.comp.phase == "wait_ready" and len(f.comp.reports) == reports and f.comp._stray_acks == 0


def test_an_unanswered_command_is_retried_three_times_then_given_up():
    """A command is sent four times (0.5 s apart); a required stream's request unanswered so, on the
    ground, starts over ``attempts`` (3) more times before the companion gives up: a bursty link can
    lose four tries in a row (30 % burst loss did, once in a CI run)."""
    f = FakePx4()
    f.heartbeat()
    for _ in range(40):  # 20 s at most
        f.tick(500_000)
        f.heartbeat()
        if f.comp.phase != "configure":
            break
    retries = f.commands()
    assert sorted(c.confirmation for c in retries) == sorted([0, 1, 2, 3] * 4)  # four rounds of four tries
    assert all(c.param1 == m.MAVLINK_MSG_ID_ODOMETRY for c in retries)
    assert f.comp.phase == "aborted" and "never answered the interval request for message 331" in f.comp.result
    assert f.comp.statistics.command_retries == 12
    assert sum("unanswered; asking again" in t for _, t in f.comp.reports) == 3


def test_a_stream_request_answered_on_its_second_round_goes_on():
    f = FakePx4()
    f.heartbeat()
    while not any("asking again" in t for _, t in f.comp.reports):  # the first round: every try lost
        f.tick(100_000)
    f.tick(100_000)
    assert f.comp.phase == "configure"
    f.ack_all()  # the second round's ODOMETRY request accepted
    for _ in range(4):
        f.tick(100_000)
        f.ack_all()
    assert f.comp.phase == "wait_ready"


def test_an_optional_stream_refused_is_reported_and_the_sequence_goes_on():
    f = FakePx4()
    f.heartbeat()
    f.tick(100_000)
    f.ack_all()  # ODOMETRY accepted
    f.tick(100_000)
    f.ack_all(m.MAV_RESULT_DENIED)  # ESC_STATUS refused
    for _ in range(3):
        f.tick(100_000)
        f.ack_all()
    assert f.comp.phase == "wait_ready"
    assert any("not available" in t for _, t in f.comp.reports)


# ----------------------------------------------------------------------------- arming checks
def test_never_arms_without_the_checks_and_never_forces():
    f = FakePx4()
    f.configured()
    f.odometry(500)  # landed state unknown: 2 s of odometry, no arming
    assert not [c for c in f.commands() if c.command == m.MAV_CMD_COMPONENT_ARM_DISARM]
    f.status(landed=True, prearm=False)
    f.odometry(500)
    assert not [c for c in f.commands() if c.command == m.MAV_CMD_COMPONENT_ARM_DISARM]
    neutral = f.of("SET_ACTUATOR_CONTROL_TARGET")
    assert len(neutral) == 1000 and all(list(s.controls) == [0.0] * 8 for s in neutral)  # zero thrust echoes
    f.status(landed=True, prearm=True)
    f.odometry(300)  # the checks pass at the first of these; the prestream is 1.2 s = 300 steps
    assert not [c for c in f.commands() if c.command in (m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_CMD_DO_SET_MODE)]
    f.odometry(1)
    assert [c.command for c in f.commands()][-1:] == [m.MAV_CMD_DO_SET_MODE]  # OFFBOARD first, disarmed
    f.mode = (6, 0)
    f.ack_all()
    f.odometry(1)
    arm = [c for c in f.commands() if c.command == m.MAV_CMD_COMPONENT_ARM_DISARM]
    assert len(arm) == 1 and arm[0].param1 == 1.0 and arm[0].param2 == 0.0


def test_a_refused_arm_is_reported_with_the_autopilots_reason_and_not_forced():
    f = FakePx4()
    f.configured()
    f.status()
    for attempt in range(3):
        f.odometry(320)
        f.ack_all()  # OFFBOARD accepted
        f.odometry(1)
        f.feed(m.MAVLink_statustext_message(2, b"Arming denied: not ready", 0, 0))
        f.ack_all(m.MAV_RESULT_TEMPORARILY_REJECTED)
    arms = [c for c in f.commands() if c.command == m.MAV_CMD_COMPONENT_ARM_DISARM]
    assert len(arms) == 3 and all(c.param2 == 0.0 for c in arms)
    assert any("Arming denied: not ready" in t for _, t in f.comp.reports)
    assert f.comp.phase == "aborted"


# ----------------------------------------------------------------------------- flying
def test_offboard_is_requested_after_more_than_a_second_of_setpoints_and_arming_after_offboard():
    f = FakePx4()
    f.configured()
    f.status()
    f.odometry(302)
    mode = [c for c in f.commands() if c.command == m.MAV_CMD_DO_SET_MODE]
    assert len(mode) == 1 and (mode[0].param1, mode[0].param2, mode[0].param3) == (1.0, 6.0, 0.0)
    assert not [c for c in f.commands() if c.command == m.MAV_CMD_COMPONENT_ARM_DISARM]
    stamps = [s.time_usec for s in f.of("SET_ACTUATOR_CONTROL_TARGET")]
    assert stamps[-1] - stamps[0] >= 1_000_000 and max(np.diff(stamps)) < 500_000
    f.mode = (6, 0)
    f.ack_all()  # OFFBOARD accepted -> arm request, sent with the next setpoint
    f.odometry(1)
    assert [c.command for c in f.commands()][-1] == m.MAV_CMD_COMPONENT_ARM_DISARM


def test_every_odometry_is_answered_with_its_time_and_the_controllers_motor_outputs():
    f = FakePx4()
    f.flying()
    start = len(f.log)
    f.odometry(5)
    sps = f.of("SET_ACTUATOR_CONTROL_TARGET", start)
    assert [s.time_usec for s in sps] == [f.t - STEP_US * k for k in range(4, -1, -1)]
    mix = Px4Mixer("quad_x")
    for s in sps:
        assert s.group_mlx == 0 and (s.target_system, s.target_component) == (1, 1)
        assert mix.mix(*s.controls[:4]) == pytest.approx(U_FIXED, abs=1e-6)
    assert f.ctrl.calls[0][0] == 0.0  # the reference starts when OFFBOARD is in
    assert f.ctrl.calls[-1][0] == pytest.approx(5 * STEP_US * 1e-6)


def test_the_controller_runs_at_its_rate_and_odometry_between_ticks_repeats_the_setpoint():
    f = FakePx4(control_rate_hz=125.0)
    f.flying()
    n0, start = len(f.ctrl.calls), len(f.log)
    f.odometry(10)
    assert len(f.ctrl.calls) - n0 == 5
    assert len(f.of("SET_ACTUATOR_CONTROL_TARGET", start)) == 10


def test_leaving_offboard_armed_hands_the_vehicle_to_the_autopilot_and_is_reported():
    f = FakePx4()
    f.flying()
    f.mode = (4, 3)  # the autopilot's failsafe (or someone) switched to HOLD
    f.feed(m.MAVLink_statustext_message(2, b"Failsafe activated", 0, 0))
    start = len(f.log)
    f.heartbeat()
    assert f.comp.phase == "handed_over"
    assert any("left OFFBOARD" in t and "Failsafe" in t for _, t in f.comp.reports)
    f.odometry(20)
    assert f.of("SET_ACTUATOR_CONTROL_TARGET", start) == []  # it stops streaming, it does not fight
    assert [c.command for c in f.commands(start)] == [m.MAV_CMD_NAV_LAND]
    f.armed = False
    f.heartbeat()
    assert f.comp.phase == "done"


def test_a_lost_land_command_keeps_the_vehicle_flown_until_the_autopilot_takes_it():
    f = FakePx4(duration_s=0.1)
    f.flying()
    f.odometry(30)  # the reference ends: NAV_LAND goes out ... and is lost (no ACK, still OFFBOARD)
    assert f.comp.phase == "landing" and [c for c in f.commands() if c.command == m.MAV_CMD_NAV_LAND]
    start = len(f.log)
    f.odometry(10)
    sps = f.of("SET_ACTUATOR_CONTROL_TARGET", start)
    assert len(sps) == 10 and all(max(abs(v) for v in s.controls[:4]) > 0 for s in sps)  # never zero thrust
    f.ack_all()  # LAND taken
    start = len(f.log)
    f.odometry(5)
    assert all(list(s.controls) == [0.0] * 8 for s in f.of("SET_ACTUATOR_CONTROL_TARGET", start))


def test_link_loss_stops_the_stream_and_a_returning_autopilot_gets_its_streams_requested_again():
    f = FakePx4()
    f.configured()
    f.status()
    f.odometry(100)
    f.heartbeat()
    f.tick(2_900_000)
    assert f.comp.phase == "prestream"
    f.tick(200_000)
    assert f.comp.phase == "link_lost"
    start = len(f.log)
    f.odometry(10)
    assert f.of("SET_ACTUATOR_CONTROL_TARGET", start) == []
    f.heartbeat()  # the autopilot is back (restarted)
    f.tick(100_000)
    req = [c for c in f.commands(start) if c.command == m.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert req and req[0].param1 == m.MAVLINK_MSG_ID_ODOMETRY
    for _ in range(6):
        f.ack_all()
        f.tick(100_000)
    assert f.comp.phase == "wait_ready"


def test_an_autopilot_whose_clock_jumps_back_has_restarted():
    f = FakePx4()
    f.configured()
    f.odometry(600)
    start = len(f.log)
    f.t = 0
    f.odometry(1)
    assert f.comp.statistics.restarts == 1
    assert [c.param1 for c in f.commands(start)][:1] == [m.MAVLINK_MSG_ID_ODOMETRY]


def test_the_rates_interface_sends_body_rates_and_collective_thrust_echoing_time_boot_ms():
    f = FakePx4(interface="rates")
    f.flying()
    sp = f.of("SET_ATTITUDE_TARGET")[-1]
    assert sp.type_mask == 128 and sp.time_boot_ms == f.t // 1000
    # level, on heading: PX4's attitude P (6.5 /s) toward phi_d = 0.02, theta_d = -0.01 (FLU, rad):
    # FLU rates ~ (0.13, -0.065, 0), FRD (0.13, 0.065, 0)
    assert sp.body_roll_rate == pytest.approx(0.13, rel=0.01)
    assert sp.body_pitch_rate == pytest.approx(0.065, rel=0.01)
    assert abs(sp.body_yaw_rate) < 1e-3
    v = VehicleParams()
    thrust = math.sqrt(14.0 / (4 * v.airframe.kappa_b * v.motor.omega_max_rad_s ** 2))
    assert sp.thrust == pytest.approx(thrust, rel=1e-6)


def test_after_the_reference_it_lands_and_is_done_once_disarmed_on_the_ground():
    f = FakePx4(duration_s=0.1)
    f.flying()
    f.odometry(30)
    land = [c for c in f.commands() if c.command == m.MAV_CMD_NAV_LAND]
    assert len(land) == 1 and f.comp.phase == "landing"
    f.ack_all()
    f.mode = (4, 6)
    f.heartbeat()  # LAND is not "leaving OFFBOARD" once we asked for it
    assert f.comp.phase == "landing"
    f.odometry(5)
    assert f.comp.phase == "landing"  # old news (landed before the flight) does not count
    f.status(landed=True)
    f.odometry(1)
    disarm = [c for c in f.commands() if c.command == m.MAV_CMD_COMPONENT_ARM_DISARM and c.param1 == 0.0]
    assert len(disarm) == 1 and disarm[0].param2 == 0.0
    f.armed = False
    f.heartbeat()
    f.odometry(1)
    assert f.comp.phase == "done" and f.comp.result == "completed"


# ----------------------------------------------------------------------------- the whole chain, in-process
def _chain(steps_limit: int, overrides: list[str], interface: str = "actuators", odometry: bool = True):
    from bridge.runner import build_simulator
    from bridge.scenario import load_scenario
    from controllers.outer_loop import make_outer_loop
    from controllers.reference import make_reference

    sc = load_scenario("scenarios/ci_smoke.yaml", overrides)
    sim = build_simulator(sc)
    # odometry: the simulator's ODOMETRY every step (float local NED, as PX4 takes vision/mocap odometry);
    # without it the mock has HIL_STATE_QUATERNION's degE7 / cm/s only
    odo_us = 4000 if odometry else 0
    hil = HilSimulatorCore(sim, HilConfig(odometry_interval_us=odo_us))
    ap = MockAutopilot(AutopilotConfig(params=(("COM_DISARM_LAND", 1.0),), hil_odometry_interval_us=odo_us),
                       sc.vehicle, now_us=0)
    ctrl = make_outer_loop(sc.controller.name, sc.vehicle, sc.controller.outer, 250.0)
    comp = OffboardCompanion(OffboardConfig(interface=interface, duration_s=sc.duration_s, home=sc.sensors.home),
                             ctrl, make_reference(sc.reference), sc.vehicle, 0)
    track, sent = [], []
    comp.on_step = lambda r: track.append((r.t_s, sim.truth.position_m.copy(), r.reference.position_m.copy()))
    now = 0
    hil.on_connect()
    ap.hil_connected(now)
    for _ in range(steps_limit):
        now += 1000
        hil.receive_data(ap.data_to_send_hil())
        stepped = hil.ready_to_step()
        if stepped:
            hil.step()
        ap.receive_hil(hil.data_to_send(), now)
        for _ in range(3):
            comp.receive_data(ap.data_to_send(0), now)
            out = comp.data_to_send()
            sent.append(out)
            ap.receive_mavlink(out, now, 0)
        fire_due_timers((ap, comp), now)
        if comp.done:
            break
    return sc, sim, ap, comp, track, b"".join(sent)


def _inprocess_track(overrides: list[str], n: int):
    from bridge.runner import build_controller, build_simulator
    from bridge.scenario import load_scenario
    from controllers.reference import make_reference

    sc = load_scenario("scenarios/ci_smoke.yaml", overrides + ["rates.controller_hz=250",
                                                               "controller.wind_measured=false"])
    sim, ctrl, ref = build_simulator(sc), build_controller(sc), make_reference(sc.reference)
    ctrl.reset()
    meas, r, tr = FrameMeasurement(rotor_speed_rad_s=np.zeros(4)), FlatReference(), sim.truth
    out = []
    for _ in range(n):
        t = sim.t_us * 1e-6
        meas.position_m[:], meas.velocity_m_s[:] = tr.position_m, tr.velocity_m_s
        meas.euler_rad[:], meas.body_rates_rad_s[:] = tr.euler_rad, tr.body_rates_rad_s
        meas.rotor_speed_rad_s[:] = tr.rotor_speed_rad_s
        meas.landed = tr.landed  # as bridge/runner.py: the simulator's contact flag
        ref.sample(t, r)
        cmd = ctrl.step(meas, r, t)
        out.append((t, tr.position_m.copy(), r.position_m.copy()))
        sim.set_actuators(cmd.u, armed=True)
        sim.advance(STEP_US)
    return out


@pytest.mark.parametrize("odometry", [False, True], ids=["hil-only", "with-odometry"])
def test_the_chain_through_the_mock_flies_like_the_inprocess_loop_and_lands(odometry):
    """Simulator -> HIL -> mock autopilot -> ODOMETRY -> companion -> PX4 mixer -> motors, in lockstep.

    The in-process run uses the same plant, controller and rate (250 Hz) with
    exact truth and no measured wind. Through HIL alone the mock's position
    comes from HIL_STATE_QUATERNION's lat/lon in 1e-7 deg: moving, the mock's
    kinematic filter recovers millimetres, but at rest it cannot beat the
    quantum (1.1 cm north, 0.75 cm east), so the hover holds a bias of up to
    half of it and the RMS error is up to ~30 % larger. A simulator that also
    sends ODOMETRY (float local NED, which PX4 accepts as vision/mocap input)
    removes that: then the loop matches the in-process one within 20 % RMS and
    5 mm final error (what ``quadlink run --mode mock`` must show).
    """
    ov = ["rates.esc_hz=2000", "duration_s=2.0"]
    sc, sim, ap, comp, track, _ = _chain(4000, ov, odometry=odometry)
    assert comp.phase == "done" and comp.result == "completed", comp.reports
    assert not sim.truth.crashed and not ap.armed
    assert sim.truth.position_m[2] == pytest.approx(0.0, abs=0.05)
    st = ap.statistics
    assert st.companion_timeouts == 0 and st.companion_matched >= 1000  # every step answered in lockstep
    assert comp.statistics.unreproducible == 0  # PX4's mixer gave exactly the controller's outputs
    ref_track = _inprocess_track(ov, len(track))
    assert len(track) == 501  # 0 .. 2 s inclusive at 250 Hz, as an in-process log
    diff = max(float(np.linalg.norm(a[1] - b[1])) for a, b in zip(track, ref_track))
    e_chain = np.sqrt(np.mean([np.sum((p - r) ** 2) for _, p, r in track]))
    e_inproc = np.sqrt(np.mean([np.sum((p - r) ** 2) for _, p, r in ref_track]))
    f_chain = float(np.linalg.norm(track[-1][1] - track[-1][2]))
    f_inproc = float(np.linalg.norm(ref_track[-1][1] - ref_track[-1][2]))
    assert diff < 0.015  # trajectories within 1.5 cm of each other over the 2 s flight
    if odometry:
        assert abs(e_chain - e_inproc) < 0.2 * e_inproc
        assert abs(f_chain - f_inproc) < 0.005
    else:
        assert abs(e_chain - e_inproc) < 0.4 * e_inproc


def test_the_rates_interface_flies_the_chain_through_px4s_rate_controller():
    """SET_ATTITUDE_TARGET (body rates + thrust) through the mock's PX4-style rate loop: a looser fit."""
    sc, sim, ap, comp, track, _ = _chain(4000, ["rates.esc_hz=2000", "duration_s=2.0"], interface="rates")
    assert comp.phase == "done" and not sim.truth.crashed, comp.reports
    assert len(track) == 501
    e = np.sqrt(np.mean([np.sum((p - r) ** 2) for _, p, r in track]))
    assert e < 0.045  # ~4 cm RMS over the step's first 2 s (the full paper cascade: ~1 cm)
    assert ap.statistics.companion_timeouts == 0


# ----------------------------------------------------------------------------- the three programs on sockets
def _free_port(kind) -> int:
    import socket

    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_programs(tmp, tag: str, start_delay_s: float) -> tuple[int, bytes, str, int]:
    """``quadlink sim | autopilot | offboard`` as three processes; (offboard exit code, its binary log's bytes,
    its output, the log's rows)."""
    from bridge.logging import log_row_count

    import os
    import signal
    import socket
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    scen = str(root / "scenarios" / "ci_smoke.yaml")
    short = ["--set", "rates.esc_hz=2000", "--set", "duration_s=1.0"]
    hil, api = _free_port(socket.SOCK_STREAM), _free_port(socket.SOCK_DGRAM)
    cli = [sys.executable, "-m", "bridge.cli"]
    procs = [subprocess.Popen(cli + ["sim", scen, "--hil", f"tcp://127.0.0.1:{hil}", "--speed", "0", *short],
                              cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
             subprocess.Popen(cli + ["autopilot", "--hil", f"tcp://127.0.0.1:{hil}", "--mavlink",
                                     f"udp://127.0.0.1:{api}", "--mavlink-port", "0", "--scenario", scen, *short,
                                     "--param", "COM_DISARM_LAND=1.0", "--wait-companion", "10", "--quiet"],
                              cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    log = Path(tmp) / f"offboard-{tag}.f64"
    try:
        time.sleep(start_delay_s)
        off = subprocess.run(cli + ["offboard", scen, "--connect", f"udp://127.0.0.1:{api}", *short,
                                    "--timeout", "25", "--log", str(log)],
                             cwd=root, env=env, capture_output=True, text=True, timeout=40)
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
    return off.returncode, log.read_bytes() if log.exists() else b"", off.stderr, log_row_count(log)


def test_three_processes_on_loopback_fly_the_same_flight_whatever_the_start_timing(tmp_path):
    """``--wait-companion``: the simulator does not run ahead of a late companion; logs are byte-identical."""
    rc1, log1, err1, rows1 = _run_programs(tmp_path, "a", 0.2)  # the companion starts early ...
    rc2, log2, err2, _ = _run_programs(tmp_path, "b", 1.2)  # ... or well after
    assert rc1 == 0 and "landed and disarmed" in err1, err1
    assert rc2 == 0, err2
    assert rows1 == 251  # 0 .. 1 s inclusive at 250 Hz
    assert log1 == log2


def test_set_actuator_control_target_golden_bytes():
    """The companion's setpoint frame, byte for byte (MAVLink 2, message 139, CRC_EXTRA 168)."""
    import struct

    from bridge.mavlink.core import crc_x25

    f = FakePx4()
    f.flying()
    comp = f.comp
    comp.data_to_send()
    seq = comp.conn.mav.seq
    comp._send_setpoint(123456, (0.1, -0.2, 0.3, 0.5))
    frame = comp.data_to_send()
    payload = struct.pack("<Q8fBBB", 123456, 0.1, -0.2, 0.3, 0.5, 0, 0, 0, 0, 0, 1, 1)
    header = bytes([0xFD, len(payload), 0, 0, seq, 1, 191, 139, 0, 0])
    assert frame == header + payload + struct.pack("<H", crc_x25(header[1:] + payload, 168))


def test_a_link_lost_in_flight_never_restarts_the_sequence_and_hands_the_vehicle_to_the_autopilot():
    f = FakePx4()
    f.flying()
    f.tick(3_100_000)  # nothing from the autopilot for longer than the 3 s link timeout
    assert f.comp.phase == "link_lost"
    start = len(f.log)
    f.mode = (4, 3)  # PX4's failsafe took it to HOLD meanwhile; still armed
    f.heartbeat()
    f.odometry(50)
    assert f.comp.phase == "handed_over" and f.comp.statistics.restarts == 0
    assert f.of("SET_ACTUATOR_CONTROL_TARGET", start) == []  # no neutral (zero-thrust) setpoints into the air
    assert not [c for c in f.commands(start) if c.command in (m.MAV_CMD_COMPONENT_ARM_DISARM,
                                                               m.MAV_CMD_DO_SET_MODE)]
    assert [c.command for c in f.commands(start)] == [m.MAV_CMD_NAV_LAND]
    f.armed = False
    f.heartbeat()
    assert f.comp.phase == "done" and "link loss" in f.comp.result


def test_any_autopilot_message_keeps_the_link_alive_not_heartbeats_alone():
    f = FakePx4(duration_s=10.0)
    f.flying()
    for _ in range(10):  # 4 s of ODOMETRY with no heartbeat at all
        f.odometry(100)
        f.tick(1)
    assert f.comp.phase == "flying" and f.comp.statistics.link_losses == 0


def test_with_reengage_allowed_it_takes_the_vehicle_back_from_hold_with_live_setpoints():
    f = FakePx4(duration_s=10.0, reengage_after_link_loss=True)
    f.flying()
    f.odometry(50)
    f.mode = (4, 3)  # the failsafe: HOLD, armed
    f.heartbeat()
    assert f.comp.phase == "reengage_wait"
    start = len(f.log)
    f.odometry(5)
    sps = f.of("SET_ACTUATOR_CONTROL_TARGET", start)
    assert len(sps) == 5 and all(max(abs(v) for v in s.controls[:4]) > 0 for s in sps)  # live, never zero thrust
    f.heartbeat()  # still HOLD: ask for OFFBOARD again (the request rides on the next setpoint)
    f.odometry(1)
    mode = [c for c in f.commands(start) if c.command == m.MAV_CMD_DO_SET_MODE]
    assert len(mode) == 1 and mode[0].param2 == 6.0
    assert not [c for c in f.commands(start) if c.command == m.MAV_CMD_NAV_LAND]
    f.mode = (6, 0)
    f.ack_all()
    assert f.comp.phase == "flying" and f.comp.statistics.reengaged == 1
    n = len(f.ctrl.calls)
    f.odometry(5)
    assert len(f.ctrl.calls) == n + 5 and f.ctrl.calls[-1][0] > 0.2  # the reference flies on, not from 0


def test_with_reengage_allowed_it_never_takes_the_vehicle_back_from_a_failsafe_landing():
    f = FakePx4(duration_s=10.0, reengage_after_link_loss=True)
    f.flying()
    f.mode = (4, 3)
    f.heartbeat()
    start = len(f.log)
    f.mode = (4, 6)  # the failsafe moved on to LAND
    f.heartbeat()
    assert f.comp.phase == "handed_over"
    assert not [c for c in f.commands(start) if c.command == m.MAV_CMD_DO_SET_MODE]
