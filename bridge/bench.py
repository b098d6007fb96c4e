"""``quadlink bench [--quick] [--json [PATH]]``: speed of the hot paths, as ratios measured side by side in one run.

These machines are shared and noisy, so absolute times drift; each figure is
reported next to a reference measured in the same run:

- per-call cost of the hot-path steps (min of several repeats): the physics
  step (``Simulator.advance`` of one physics period, compiled and Python ESC
  ticks), the ESC law step (4 motors), the outer-loop controller ``step``
  (robust, nominal, px4_pid) and the rigid-body RK4 against the naive numpy
  formulation, each as a share of its real-time budget;
- ``reference``: a plain implementation of the same plant (rigid body + 4
  BLDC motors behind a continuous PI speed loop, a PD hover controller),
  integrated with ``scipy.integrate.solve_ivp`` (RK45, scipy's default
  tolerances, as RotorPy does) once per physics period, timed here: the
  noise-proof yardstick of ``inprocess`` and of the plant step;
- ``inprocess``: the real-time factor of the paper scenario's closed loop
  (``bridge.runner.run_inprocess``, loop only, no figures);
- ``mock``: ``--mode mock`` runs (``bridge.mock_run.run_mock`` on the paper
  scenario's 20 s flight, 1 s of ``scenarios/ci_smoke.yaml`` with ``--quick``;
  ``--mock-scenario`` chooses): the chain's real-time factor (HIL steps of
  simulated time per wall second of the simulator's loop) and the whole
  run's (flight seconds per wall second, process start-up included);
- ``socket_limit``: loopback round trips of small messages between two
  processes (UDP datagrams, TCP with TCP_NODELAY), median;
- ``codec``: pymavlink encode (construct + pack through
  ``bridge.mavlink.core.MavlinkConnection.send``) and decode
  (``receive_data`` + ``next_event``) of the chain's messages; with the
  socket limit this gives ``floor``, the chain's cost per HIL step if it did
  nothing but encode, decode and cross the sockets;
- ``offboard_latency``: ODOMETRY in -> setpoint out of the sans-IO companion
  (``bridge.mavlink.offboard.OffboardCompanion``) run in another process on
  a UDP socket, median and p99 (the lockstep wait of the mock run next to
  it, mean and max);
- ``whole_run``: ``quadlink run`` of the paper scenario in process as a
  child process, with its figures and with ``--no-figures`` in turn: wall
  time from start to exit beyond the loop's own (the summary's ``wall_s``);
  the imports, the set-up, the log read back, the summary, the report and
  the 12 figures;
- ``peak_rss_mib``: the bench process's peak resident memory
  (``resource.getrusage``), and its children's.

Benchmarks are not tests: no test asserts a time (tests/test_bench.py checks
that the JSON keys exist and are finite).

Run: ``make bench`` or ``quadlink bench [--quick] [--json [PATH]]``.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import platform
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import timeit
from typing import Any, Callable, Sequence

import numpy as np

from sim.dynamics import rigid_body_rk4

SMALL_MESSAGE_BYTES = 64  # a small MAVLink frame (HIL_ACTUATOR_CONTROLS is 81 B, HEARTBEAT 21 B)


# ----------------------------------------------------------------------------- timing helpers
def _per_call_us(fn: Callable[[], object], number: int, repeat: int = 5) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


def _interleaved_us(fns: Sequence[Callable[[], object]], number: int, rounds: int = 3) -> list[float]:
    """Per-call us of each fn, min over ``rounds`` rounds that run them in turn (shared noise)."""
    best = [float("inf")] * len(fns)
    for _ in range(rounds):
        for j, fn in enumerate(fns):
            best[j] = min(best[j], _per_call_us(fn, number, 2))
    return best


def _numpy_rk4_step(x: np.ndarray, dt: float, T: float, tau: np.ndarray, F: np.ndarray, m: float,
                    I: np.ndarray, g: float) -> np.ndarray:
    """The rigid body written the naive way (numpy vectors, np.cross), for the ratio."""

    def f(s):
        q = s[6:10]
        w = s[10:13]
        R3 = np.array([2 * (q[1] * q[3] + q[0] * q[2]), 2 * (q[2] * q[3] - q[0] * q[1]),
                       1 - 2 * (q[1] ** 2 + q[2] ** 2)])
        acc = R3 * T / m + F / m - np.array([0.0, 0.0, g])
        qd = 0.5 * np.array([-q[1:] @ w, q[0] * w[0] + q[2] * w[2] - q[3] * w[1],
                             q[0] * w[1] - q[1] * w[2] + q[3] * w[0], q[0] * w[2] + q[1] * w[1] - q[2] * w[0]])
        wd = (tau - np.cross(w, I * w)) / I
        return np.concatenate((s[3:6], acc, qd, wd))

    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    y = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    y[6:10] /= np.linalg.norm(y[6:10])
    return y


def _percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q))


# ----------------------------------------------------------------------------- socket limit
def _echo_server(kind: str, conn: Any, size: int) -> None:
    """Child process: echo ``size``-byte messages on 127.0.0.1 until the peer closes or sends b'' / b'q'."""
    if kind == "udp":
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.settimeout(10.0)
        conn.send(s.getsockname()[1])
        try:
            while True:
                data, addr = s.recvfrom(65536)
                if data == b"q":
                    break
                s.sendto(data, addr)
        except OSError:
            pass
        finally:
            s.close()
        return
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(10.0)
    conn.send(srv.getsockname()[1])
    try:
        c, _ = srv.accept()
    except OSError:
        srv.close()
        return
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    c.settimeout(10.0)
    buf = bytearray(size)
    view = memoryview(buf)
    try:
        while True:
            got = 0
            while got < size:
                k = c.recv_into(view[got:], size - got)
                if k == 0:
                    return
                got += k
            c.sendall(buf)
    except OSError:
        pass
    finally:
        c.close()
        srv.close()


def _stop_peer(sock: Any, proc: Any, parent: Any, child: Any) -> None:
    """Close a measurement's socket, then its peer process (joined, terminated if it hangs) and pipe."""
    if sock is not None:
        sock.close()
    proc.join(5.0)
    if proc.is_alive():
        proc.terminate()
        proc.join(2.0)
    parent.close()
    child.close()


def socket_round_trips(kind: str, n: int, size: int = SMALL_MESSAGE_BYTES, warmup: int = 200) -> list[float]:
    """Round-trip times [us] of ``n`` ``size``-byte messages to an echo process on 127.0.0.1 (``udp``/``tcp``)."""
    ctx = mp.get_context("spawn")  # no fork of a process that may hold numba's or dask's threads
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_echo_server, args=(kind, child, size), daemon=True)
    proc.start()
    out: list[float] = []
    s = None
    try:
        if not parent.poll(30.0):
            raise RuntimeError(f"{kind} echo process did not start")
        port = parent.recv()
        msg = bytes(range(256)) * (size // 256 + 1)
        msg = msg[:size]
        perf = time.perf_counter_ns
        if kind == "udp":
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.settimeout(5.0)
            s.connect(("127.0.0.1", port))
            for k in range(warmup + n):
                t0 = perf()
                s.send(msg)
                s.recv(65536)
                if k >= warmup:
                    out.append((perf() - t0) * 1e-3)
            s.send(b"q")
        else:
            s = socket.create_connection(("127.0.0.1", port), timeout=5.0)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            buf = bytearray(size)
            view = memoryview(buf)
            for k in range(warmup + n):
                t0 = perf()
                s.sendall(msg)
                got = 0
                while got < size:
                    r = s.recv_into(view[got:], size - got)
                    if r == 0:
                        raise RuntimeError("tcp echo closed")
                    got += r
                if k >= warmup:
                    out.append((perf() - t0) * 1e-3)
    finally:
        _stop_peer(s, proc, parent, child)
    return out


# ----------------------------------------------------------------------------- relay chain
# bytes a step on the mock chain's hops (simulator -> autopilot -> companion -> autopilot -> simulator),
# ci_smoke's link statistics; a bench measures its own mock run's instead
MOCK_STEP_BYTES = (444, 331, 55, 93)


def _relay_hop(role: str, conn: Any, cpu: int | None, n: int, sizes: tuple[int, int, int, int]) -> None:
    """Child process of ``relay_chain``: the autopilot's hops (``ap``: TCP from the simulator, UDP to and
    from the companion, TCP back) or the companion's (``comp``: UDP in, UDP out), one poll and one
    receive per message, as the mock chain's programs wait, and nothing else."""
    import select

    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    to_ap, to_comp, to_ap_back, to_sim = sizes
    u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    u.bind(("127.0.0.1", 0))
    u.settimeout(10.0)
    conn.send(u.getsockname()[1])
    peer = conn.recv()  # the other UDP end (and, for ap, the simulator's TCP port)
    buf = bytearray(65536)
    p = select.poll()
    try:
        if role == "comp":
            u.connect(("127.0.0.1", peer))
            p.register(u.fileno(), select.POLLIN)
            out = bytes(to_ap_back)
            for _ in range(n):
                if not p.poll(10_000):
                    return
                u.recv_into(buf)
                u.send(out)
            return
        u.connect(("127.0.0.1", peer[0]))
        t = socket.create_connection(("127.0.0.1", peer[1]), timeout=10.0)
        t.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        p.register(t.fileno(), select.POLLIN)
        p.register(u.fileno(), select.POLLIN)
        fwd, back = bytes(to_comp), bytes(to_sim)
        try:
            for _ in range(n):
                got = 0
                while got < to_ap:
                    if not p.poll(10_000):
                        return
                    k = t.recv_into(buf)
                    if not k:
                        return
                    got += k
                u.send(fwd)
                if not p.poll(10_000):
                    return
                u.recv_into(buf)
                t.send(back)
        finally:
            t.close()
    except OSError:
        pass
    finally:
        u.close()


def relay_chain(n: int, sizes: tuple[int, int, int, int], cpu: int | None) -> float:
    """Wall time [us] of one lockstep step through three processes that only relay: this one (the
    simulator) sends ``sizes[0]`` bytes over TCP to a relay (the autopilot), which sends ``sizes[1]``
    over UDP to a second (the companion), which answers ``sizes[2]``; ``sizes[3]`` bytes come back over
    TCP. The mock chain's hops, socket calls and hand-overs with no work between them: its socket
    floor. ``cpu``: all three pinned to that CPU (None: where the scheduler puts them). Median of 5
    blocks of ``n // 5`` steps, after a warm-up."""
    import select

    ctx = mp.get_context("spawn")  # no fork of a process that may hold numba's or dask's threads
    warm = 500
    total = warm + 5 * (n // 5)
    pipes = [ctx.Pipe() for _ in range(2)]
    procs = [ctx.Process(target=_relay_hop, args=(role, child, cpu, total, sizes), daemon=True)
             for role, (_parent, child) in zip(("ap", "comp"), pipes)]
    lst = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s = None
    old = os.sched_getaffinity(0) if cpu is not None else None
    try:
        lst.bind(("127.0.0.1", 0))
        lst.listen(1)
        lst.settimeout(30.0)
        for pr in procs:
            pr.start()
        ports = []
        for parent, _child in pipes:
            if not parent.poll(30.0):
                raise RuntimeError("a relay process did not start")
            ports.append(parent.recv())
        pipes[0][0].send((ports[1], lst.getsockname()[1]))
        pipes[1][0].send(ports[0])
        s, _ = lst.accept()
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})
        out, want = bytes(sizes[0]), sizes[3]
        buf = bytearray(65536)
        p = select.poll()
        p.register(s.fileno(), select.POLLIN)
        perf = time.perf_counter_ns
        blocks: list[float] = []
        t0 = perf()
        for k in range(total):
            if k >= warm and (k - warm) % (n // 5) == 0:
                if k > warm:
                    blocks.append((perf() - t0) * 1e-3 / (n // 5))
                t0 = perf()
            s.send(out)
            got = 0
            while got < want:
                if not p.poll(10_000):
                    raise RuntimeError("the relay chain stopped answering")
                r = s.recv_into(buf)
                if not r:
                    raise RuntimeError("the relay chain closed")
                got += r
        blocks.append((perf() - t0) * 1e-3 / (n // 5))
        return statistics.median(blocks)
    finally:
        if old is not None:
            os.sched_setaffinity(0, old)
        if s is not None:
            s.close()
        lst.close()
        for pr, (parent, child) in zip(procs, pipes):
            if pr.pid is None:  # never started
                parent.close()
                child.close()
            else:
                _stop_peer(None, pr, parent, child)


# ----------------------------------------------------------------------------- codec
def chain_messages(conn: Any) -> dict[str, Any]:
    """One of each message of the chain's lockstep step, with flight-like values (pymavlink objects)."""
    mav = conn.mav
    return {
        "HIL_SENSOR": mav.hil_sensor_encode(1_234_567, 0.01, -0.02, -9.81, 0.001, -0.002, 0.003, 0.21, 0.01, 0.42,
                                            1013.2, 0.0, 12.3, 25.0, 0x1FFF, 0),
        "HIL_ACTUATOR_CONTROLS": mav.hil_actuator_controls_encode(1_234_567, [0.51, 0.52, 0.53, 0.54] + [0.0] * 12,
                                                                  129, 1),
        "ODOMETRY": mav.odometry_encode(1_234_567, 1, 8, 1.0, -1.0, -1.0, [1.0, 0.001, -0.002, 0.0003],
                                        0.1, 0.2, -0.1, 0.01, -0.02, 0.003, [float("nan")] * 21,
                                        [float("nan")] * 21, 0, 0),
        "SET_ACTUATOR_CONTROL_TARGET": mav.set_actuator_control_target_encode(
            1_234_567, 0, 1, 1, [0.01, -0.02, 0.003, 0.55, 0.0, 0.0, 0.0, 0.0]),
    }


def codec_costs(number: int) -> dict[str, Any]:
    """Per-message encode and decode cost [us] through the sans-IO MavlinkConnection."""
    from .mavlink.core import MavlinkConnection

    tx = MavlinkConnection(1, 1)
    rx = MavlinkConnection(2, 1)
    msgs = chain_messages(tx)
    per: dict[str, dict[str, float]] = {}
    for name, msg in msgs.items():
        mav = tx.mav
        enc_name = f"{name.lower()}_encode"
        args = [getattr(msg, f) for f in msg.fieldnames]
        ctor = getattr(mav, enc_name)

        def enc(ctor=ctor, args=args) -> bytes:
            return tx.send(ctor(*args))

        frame = enc()

        def dec(frame=frame) -> Any:
            rx.receive_data(frame)
            return rx.next_event()

        got = dec()
        if got is None or got.get_type() != name:
            raise RuntimeError(f"{name}: decoded {got!r}")
        e, d = _interleaved_us([enc, dec], number)
        per[name] = {"encode_us": e, "decode_us": d, "bytes": len(frame)}
    return {"encode_us": statistics.fmean(v["encode_us"] for v in per.values()),
            "decode_us": statistics.fmean(v["decode_us"] for v in per.values()),
            "messages": per}


# ----------------------------------------------------------------------------- reference plant
class ReferencePlant:
    """The same quadrotor written plainly for ``scipy.integrate.solve_ivp``: RotorPy's way.

    State (25): p, v (world, z up), q [w x y z] body FLU -> world, body rates,
    rotor speeds w (4), winding currents i (4), and the integrators of a
    continuous PI speed loop per ESC (4), ``V = clip(V_ff(w_ref) + kp e + ki
    int e, 0, V_bat)``. Motors: paper eq. 4 (sim/motor.py); allocation rows of
    docs/architecture.md. No wind and no ground: the cost of the integration is
    what is measured. ``omega_ref`` is held over each ``solve_ivp`` call (one
    physics period), set by a PD hover controller.
    """

    KP_V_S_RAD = 0.01  # PI speed loop [V per rad/s]: loop gain ~0.8 against the motor's ~80 rad/s per V
    KI_V_RAD = 0.5  # [V per rad]

    def __init__(self, plant: Any) -> None:
        af, mo = plant.airframe, plant.motor
        self.m, self.g = af.mass_kg, af.gravity_m_s2
        self.I = np.array([af.Ixx_kg_m2, af.Iyy_kg_m2, af.Izz_kg_m2])
        self.kb, self.kt = af.kappa_b, af.kappa_tau
        self.l_kp = af.arm_length_m * af.kappa_p
        self.mo = mo
        self.v_bat = plant.battery.voltage_V
        # rows: U1 = kb sum w^2; roll l*kp(-1 +1 +1 -1); pitch l*kp(-1 +1 -1 +1); yaw kt(-1 -1 +1 +1)
        self.A = np.array([[self.kb] * 4, [-self.l_kp, self.l_kp, self.l_kp, -self.l_kp],
                           [-self.l_kp, self.l_kp, -self.l_kp, self.l_kp], [-self.kt, -self.kt, self.kt, self.kt]])
        self.A_inv = np.linalg.inv(self.A)
        self.w_hover = af.hover_rotor_speed_rad_s
        self.omega_ref = np.full(4, self.w_hover)

    def initial_state(self) -> np.ndarray:
        mo = self.mo
        y = np.zeros(25)
        y[2] = 0.9  # 10 cm below the 1 m target, rolled 0.1 rad: the PD law has something to do
        y[6], y[7] = math.cos(0.05), math.sin(0.05)
        y[13:17] = self.w_hover
        load = mo.B_m_N_m_s_rad * self.w_hover + self.kt * self.w_hover ** 2
        y[17:21] = load / mo.K_m_N_m_A
        return y

    def derivative(self, _t: float, y: np.ndarray) -> np.ndarray:
        mo = self.mo
        v, q, om = y[3:6], y[6:10], y[10:13]
        w, i, z = y[13:17], y[17:21], y[21:25]
        qw, qx, qy, qz = q
        w2 = w * np.abs(w)
        U = self.A @ w2
        R3 = np.array([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)])
        acc = R3 * (U[0] / self.m) - np.array([0.0, 0.0, self.g])
        qd = 0.5 * np.array([-qx * om[0] - qy * om[1] - qz * om[2], qw * om[0] + qy * om[2] - qz * om[1],
                             qw * om[1] - qx * om[2] + qz * om[0], qw * om[2] + qx * om[1] - qy * om[0]])
        tau = U[1:]
        wd = (tau - np.cross(om, self.I * om)) / self.I
        e = self.omega_ref - w
        v_ff = mo.R_ohm * (mo.B_m_N_m_s_rad * self.omega_ref + self.kt * self.omega_ref ** 2) / mo.K_m_N_m_A \
            + mo.K_b_V_s_rad * self.omega_ref
        V = np.clip(v_ff + self.KP_V_S_RAD * e + self.KI_V_RAD * z, 0.0, self.v_bat)
        di = (V - mo.R_ohm * i - mo.K_b_V_s_rad * w) / mo.L_H
        dw = (mo.K_m_N_m_A * i - mo.B_m_N_m_s_rad * w - self.kt * w2) / mo.J_m_kg_m2
        return np.concatenate((v, acc, qd, wd, dw, di, e))

    def control(self, y: np.ndarray, z_ref: float) -> None:
        """PD hover law: thrust on the height error, torques on the attitude vector part and rates."""
        T = self.m * (self.g + 4.0 * (z_ref - y[2]) - 3.0 * y[5])
        tau = -self.I * (60.0 * 2.0 * y[7:10] * np.sign(y[6]) + 15.0 * y[10:13])
        w2 = self.A_inv @ np.array([T, *tau])
        self.omega_ref[:] = np.sqrt(np.maximum(w2, 0.0))


def reference_real_time_factor(plant: Any, sim_s: float, period_us: int) -> dict[str, Any]:
    """Simulated seconds per wall second of ``ReferencePlant`` with solve_ivp once per period."""
    from scipy.integrate import solve_ivp

    ref = ReferencePlant(plant)
    y = ref.initial_state()
    dt = period_us * 1e-6
    n = max(1, int(round(sim_s / dt)))
    nfev = 0
    t = 0.0
    t0 = time.perf_counter()
    for _ in range(n):
        ref.control(y, 1.0)
        sol = solve_ivp(ref.derivative, (t, t + dt), y)
        y = sol.y[:, -1]
        y[6:10] /= np.linalg.norm(y[6:10])
        nfev += sol.nfev
        t += dt
    wall = time.perf_counter() - t0
    return {"solve_ivp_real_time_factor": n * dt / wall, "solve_ivp_step_us": wall / n * 1e6,
            "solve_ivp_evaluations_per_step": nfev / n, "sim_s": n * dt,
            "final_height_error_m": float(abs(y[2] - 1.0)),
            "final_tilt_rad": float(2.0 * math.asin(min(1.0, math.hypot(y[7], y[8]))))}


# ----------------------------------------------------------------------------- offboard latency
def _offboard_server(scenario_path: str, conn: Any, rate_hz: float) -> None:
    """Child process: the sans-IO companion on a UDP socket, put straight into its flying phase."""
    from controllers.outer_loop import make_outer_loop
    from controllers.reference import make_reference

    from .mavlink.offboard import OffboardCompanion, OffboardConfig
    from .scenario import load_scenario

    sc = load_scenario(scenario_path)
    c = sc.controller
    ctl = make_outer_loop(c.name, sc.vehicle, c.px4 if c.name == "px4_pid" else c.outer, rate_hz)
    cfg = OffboardConfig(interface="actuators", control_rate_hz=rate_hz, duration_s=1e6,
                         initial_position_m=tuple(sc.initial.position_m), timesync_interval_us=0)
    core = OffboardCompanion(cfg, ctl, make_reference(sc.reference), sc.vehicle, time.monotonic_ns() // 1000)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(10.0)
    conn.send(s.getsockname()[1])
    busy: list[float] = []
    perf = time.perf_counter_ns
    try:
        while True:
            data, addr = s.recvfrom(65536)
            if data == b"q":
                break
            t0 = perf()
            core.receive_data(data, time.monotonic_ns() // 1000)
            if getattr(core, "_target", None) is not None and core.phase != "flying":
                # Skip the handshake (commands, arming): the flying phase is what is timed.
                core.phase = "flying"
                for name in ("_commands", "_cmd_queue"):
                    q = getattr(core, name, None)
                    if q is not None:
                        q.clear()
            out = core.data_to_send()
            busy.append((perf() - t0) * 1e-3)
            if out:
                s.sendto(out, addr)
    except OSError:
        pass
    finally:
        s.close()
        conn.send(busy)


def offboard_latency(scenario_path: str, n: int, rate_hz: float = 1000.0,
                     warmup: int = 100) -> tuple[list[float], list[float]]:
    """ODOMETRY out -> SET_ACTUATOR_CONTROL_TARGET back [us], through the companion in another process.

    Returns (round trips seen here, the companion's own processing time per datagram: bytes in to bytes out).
    """
    from .mavlink.core import MavlinkConnection, mavlink2 as m

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_offboard_server, args=(scenario_path, child, rate_hz), daemon=True)
    proc.start()
    ap = MavlinkConnection(1, 1)
    out: list[float] = []
    s = None
    try:
        if not parent.poll(60.0):
            raise RuntimeError("companion process did not start")
        port = parent.recv()
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.settimeout(5.0)
        s.connect(("127.0.0.1", port))
        s.send(ap.send(ap.mav.heartbeat_encode(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4,
                                               m.MAV_MODE_FLAG_SAFETY_ARMED | m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                               6 << 16, m.MAV_STATE_ACTIVE)))
        period = int(round(1e6 / rate_hz))
        perf = time.perf_counter_ns
        nan21 = [float("nan")] * 21
        for k in range(warmup + n):
            t_us = 1_000_000 + k * period
            z = -min(1.0, k * 1e-3)
            frame = ap.send(ap.mav.odometry_encode(t_us, m.MAV_FRAME_LOCAL_NED, m.MAV_FRAME_BODY_FRD,
                                                   0.0, 0.0, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                   0.0, 0.0, 0.0, nan21, nan21, 0, 0))
            t0 = perf()
            s.send(frame)
            answered = False
            while not answered:
                ap.receive_datagram(s.recv(65536))
                for msg in ap.events():
                    if msg.get_type() in ("SET_ACTUATOR_CONTROL_TARGET", "SET_ATTITUDE_TARGET"):
                        answered = True
            if k >= warmup:
                out.append((perf() - t0) * 1e-3)
        s.send(b"q")
        busy = parent.recv() if parent.poll(10.0) else []
    finally:
        _stop_peer(s, proc, parent, child)
    return out, busy[1 + warmup:]


# ----------------------------------------------------------------------------- hot-path steps
def step_costs(sc: Any, quick: bool) -> dict[str, float]:
    """Per-call costs [us] of the rigid-body RK4, controller steps, ESC law and the physics step."""
    from controllers.motor_loop import make_motor_loop
    from controllers.types import FlatReference, FrameMeasurement
    from sim.simulator import Simulator
    from sim.wind import make_wind

    from .runner import build_controller, with_controller

    nominal = sc.vehicle
    af = nominal.airframe
    scale = 0.4 if quick else 1.0
    out: dict[str, float] = {}

    xs = [0.0, 0.0, 1.0, 0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.1, -0.2, 0.05]
    xa = np.array(xs)
    inertia = (af.Ixx_kg_m2, af.Iyy_kg_m2, af.Izz_kg_m2)
    Ia = np.array(inertia)
    T = af.mass_kg * af.gravity_m_s2
    ours, naive = _interleaved_us([
        lambda: rigid_body_rk4(xs, 1e-3, T, (0.01, 0.0, 0.0), (0.1, 0.0, 0.0), 0.0, af.mass_kg, inertia,
                               af.gravity_m_s2),
        lambda: _numpy_rk4_step(xa, 1e-3, T, np.array([0.01, 0, 0]), np.array([0.1, 0, 0]), af.mass_kg, Ia,
                                af.gravity_m_s2)], int(1000 * scale))
    out["rigid_body_rk4"], out["rigid_body_rk4_numpy"] = ours, naive

    # Controller steps at hover with a small error (all six estimators active for robust).
    meas = FrameMeasurement(rotor_speed_rad_s=np.full(4, af.hover_rotor_speed_rad_s))
    meas.position_m[:] = (0.01, -0.02, 0.98)
    ref = FlatReference()
    ref.position_m[:] = (0.0, 0.0, 1.0)
    for name in ("robust", "nominal", "px4_pid"):
        ctl = build_controller(with_controller(sc, name))
        ctl.reset()
        t = [0.0]

        def step(ctl=ctl, t=t) -> None:
            t[0] += 1e-3
            ctl.step(meas, ref, t[0])

        us = _per_call_us(step, int(400 * scale), 3)
        out["controller_step" if name == "robust" else f"controller_step_{name}"] = us

    w = np.full(4, af.hover_rotor_speed_rad_s)
    i = np.full(4, 3.0)
    wr = w + 5.0
    laws = [make_motor_loop(sc.esc.law, nominal, sc.motor_loop, 4, compiled=c) for c in (False, True)]
    for law in laws:
        law.reset()
    py, jit = _interleaved_us([lambda law=law: law.step(wr, w, i, 11.1, 1.25e-4) for law in laws],
                              int(2000 * scale))
    out["esc_step_python"], out["esc_step"] = py, jit

    # The whole physics step (ESC ticks + motors + rigid body + wind) with the compiled and the Python ESC.
    sims = []
    for compiled in (True, False):
        law = make_motor_loop(sc.esc.law, nominal, sc.motor_loop, af.n_rotors, compiled=compiled)
        sim = Simulator(sc.plant, sc.sim_config, make_wind(sc.wind), sc.aero, None, law, np.random.default_rng(0))
        sim.reset(sc.initial)
        sim.set_actuators(np.full(af.n_rotors, af.hover_rotor_speed_rad_s / sc.plant.motor.omega_max_rad_s))
        sim.advance(20 * sim.physics_period_us)  # past the first step: compiled path set up
        sims.append(sim)
    jit, py = _interleaved_us([lambda sim=sim: sim.advance(sim.physics_period_us) for sim in sims],
                              int(300 * scale))
    out["physics_step"], out["physics_step_python_esc"] = jit, py
    out.update(_compiled_step_costs(sc, scale, meas, ref))
    return out


def _compiled_step_costs(sc: Any, scale: float, meas: Any, ref: Any) -> dict[str, float]:
    """Per-call costs [us] of the compiled plant (one 1 ms physics step with sensors, called from Python,
    bridge.compiled_plant) and the compiled controllers (called from Python; inside the compiled loop the
    call itself costs nothing)."""
    from sim.jit import JIT_ENABLED

    if not JIT_ENABLED:
        return {}
    from controllers import kernel_layout as KL
    from controllers.outer_loop_kernel import outer_loop_step, pack_outer_loop
    from controllers.px4_pid_kernel import pack_px4_pid, px4_pid_step

    from .mavlink.plant import CompiledPlant
    from .runner import build_controller, build_simulator, with_controller

    out: dict[str, float] = {}
    plant = CompiledPlant(build_simulator(sc))
    n = plant.n
    plant.set_actuators(np.full(n, sc.vehicle.airframe.hover_rotor_speed_rad_s / sc.plant.motor.omega_max_rad_s))
    plant.advance(20 * plant.physics_period_us)
    out["physics_step_compiled"] = _per_call_us(lambda: plant.advance(plant.physics_period_us), int(2000 * scale), 3)
    m = np.zeros(KL.MEAS_SIZE + n)
    m[KL.M_POS:KL.M_POS + 3] = meas.position_m
    m[KL.M_HAS_ROTOR] = 1.0
    m[KL.M_ROTOR:KL.M_ROTOR + n] = meas.rotor_speed_rad_s
    r = np.zeros(KL.REF_SIZE)
    r[KL.R_POS:KL.R_POS + 3] = ref.position_m
    cmd = np.zeros(KL.cmd_size(n))
    for name, pack, step in (("robust", pack_outer_loop, outer_loop_step), ("px4_pid", pack_px4_pid, px4_pid_step)):
        ctl = build_controller(with_controller(sc, name))
        ctl.reset()
        P, S = pack(ctl)
        tel = np.zeros(len(ctl.telemetry_names()))
        t = [0.0]

        def call(P=P, S=S, tel=tel, t=t, step=step) -> None:
            t[0] += 1e-3
            step(P, S, m, r, t[0], cmd, tel)

        out[f"controller_step_compiled_{name}"] = _per_call_us(call, int(2000 * scale), 3)
    return out


# ----------------------------------------------------------------------------- the runs
def inprocess_runs(sc: Any, seconds: float, quick: bool) -> dict[str, Any]:
    """Real-time factors of the in-process closed loop (loop only, no report): compiled and Python objects.

    The compiled loop (bridge.compiled_loop) is timed on the whole flight; the Python objects' loop on
    a shorter one (it is ~40x slower), both in this run, so the ratio holds on a noisy machine.
    """
    from dataclasses import replace

    import controllers.motor_loop as motor_loop

    from .runner import run_inprocess, with_controller

    run = replace(sc, duration_s=seconds)
    py_run = replace(sc, duration_s=min(seconds, 1.0 if quick else 4.0))
    res: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as d:
        run_inprocess(replace(sc, duration_s=0.1), f"{d}/warm", progress=False, write_report=False)  # kernels loaded
        r = run_inprocess(run, f"{d}/robust", progress=False, write_report=False)
        s = r.summary
        res.update(real_time_factor=s["real_time_factor"], sim_s=s["duration_s"], loop_wall_s=s["wall_s"],
                   loop=s.get("loop"), status=s["status"], controller=s["controller"],
                   final_position_error_m=s.get("final_position_error_m"))
        r1 = run_inprocess(py_run, f"{d}/objects", progress=False, write_report=False, compiled=False)
        res["real_time_factor_python_loop"] = r1.summary["real_time_factor"]
        res["python_loop_sim_s"] = r1.summary["duration_s"]
        r2 = run_inprocess(with_controller(run, "px4_pid"), f"{d}/px4_pid", progress=False, write_report=False)
        res["real_time_factor_px4_pid"] = r2.summary["real_time_factor"]
        if not quick:  # the objects' loop with the Python ESC too: the QUADLINK_NO_JIT=1 path
            jit_default, motor_loop.JIT_ENABLED = motor_loop.JIT_ENABLED, False
            try:
                r0 = run_inprocess(py_run, f"{d}/python", progress=False, write_report=False, compiled=False)
            finally:
                motor_loop.JIT_ENABLED = jit_default
            res["real_time_factor_python_esc"] = r0.summary["real_time_factor"]
    return res


def mock_run(scenario_path: str, seconds: float | None, cpu: str = "off") -> dict[str, Any]:
    """A short --mode mock run: chain and whole-run real-time factors, step costs, lockstep wait.
    ``cpu``: the chain's CPU policy (bridge.cpu_affinity; the bench compares auto with off)."""
    from .mock_run import run_mock
    from .scenario import load_scenario

    sc = load_scenario(scenario_path, [f"duration_s={seconds:g}"] if seconds else [])
    with tempfile.TemporaryDirectory() as d:
        wall0 = time.perf_counter()
        r = run_mock(sc, d, progress=False, write_report=False, cpu=cpu)
        wall = time.perf_counter() - wall0
    s = r.summary
    mav = s.get("mavlink") or {}
    sim = (mav.get("programs") or {}).get("sim") or {}
    hil = mav.get("hil") or {}
    api = mav.get("api") or {}
    steps = int((sim.get("hil") or {}).get("steps", 0) or hil.get("steps", 0) or 0)
    sim_time = float(sim.get("sim_time_s") or 0.0)
    loop_wall = float(sim.get("wall_time_s") or 0.0)
    frames = 0
    for side in ("hil", "api"):
        for end in ((mav.get(side) or {}).get("ends") or {}).values():
            if end:
                frames += int(end.get("frames_sent", 0))
    out: dict[str, Any] = {
        "status": s["status"], "scenario": s["scenario"], "flight_s": s["duration_s"], "run_wall_s": wall,
        "real_time_factor": sim_time / loop_wall if loop_wall > 0 else None,
        "run_real_time_factor": s["duration_s"] / wall if wall > 0 else None,
        "hil_steps": steps, "hil_step_us": hil.get("step_us"),
        "step_wall_us": loop_wall / steps * 1e6 if steps else None,
        "messages_per_step": frames / steps if steps else None,
        "cpu": s.get("cpu"),
        # each program's CPU time per HIL step (start-up excluded, the boot at real time included)
        "cpu_per_step_us": hil.get("cpu_per_step_us"),
    }
    off = (mav.get("programs") or {}).get("offboard") or {}
    sl, ol = sim.get("link") or {}, off.get("link") or {}
    if steps and ol.get("frames_in"):
        # bytes a step on each hop (simulator -> autopilot, -> companion, back, -> simulator): relay_chain's
        out["step_bytes"] = [int(round(v / steps)) for v in (sl.get("bytes_out", 0), ol.get("bytes_in", 0),
                                                             ol.get("bytes_out", 0), sl.get("bytes_in", 0))]
    lock = api.get("lockstep_round_trip_ms") or {}
    out["lockstep_wait_ms_mean"] = lock.get("mean")
    out["lockstep_wait_ms_max"] = lock.get("max")
    return out


def px4_run(launcher: str, seconds: float, version: str = "v1.15", cpu: str = "off") -> dict[str, Any]:
    """A short lockstep flight through real PX4 SITL (paper_px4, rates interface, gated companion): the
    run's real-time factor and quadlink's share of a lockstep step.

    Two shares, both of the simulator loop's wall time: ``simulator_share`` is the critical path (from
    the autopilot's answer to the next step's sensors sent, our send included, in which PX4 itself may
    already run); ``simulator_cpu_share`` is the simulator process's CPU time (everything it does,
    truth log included). PX4's answer time is the wait from our send to its answer.
    """
    from .mock_run import run_px4
    from .scenario import load_scenario

    sc = load_scenario("scenarios/paper_px4.yaml", [f"duration_s={seconds:g}"])
    with tempfile.TemporaryDirectory() as d:
        r = run_px4(sc, d, progress=False, write_report=False, launcher=launcher, version=version, cpu=cpu)
    s = r.summary
    hil = (s.get("mavlink") or {}).get("hil") or {}
    sim = ((s.get("mavlink") or {}).get("programs") or {}).get("sim") or {}
    tm = sim.get("timing") or {}
    loop_wall = float(sim.get("wall_time_s") or 0.0)
    return {"status": s["status"], "version": version, "flight_s": s["duration_s"],
            "real_time_factor": float(sim.get("sim_time_s") or 0.0) / loop_wall if loop_wall > 0 else None,
            "step_wall_us": 1e3 * hil["step_round_trip_ms_mean"] if hil.get("step_round_trip_ms_mean") else None,
            "px4_answer_us": 1e3 * hil["autopilot_answer_mean_ms"] if hil.get("autopilot_answer_mean_ms") else None,
            "simulator_step_us": 1e3 * hil["simulator_step_mean_ms"] if hil.get("simulator_step_mean_ms") else None,
            "simulator_cpu_per_step_us": (1e3 * hil["simulator_cpu_per_step_ms"]
                                          if hil.get("simulator_cpu_per_step_ms") else None),
            "simulator_share": hil.get("simulator_share_of_wall"),
            "simulator_cpu_share": hil.get("simulator_cpu_share_of_wall"),
            "simulator_system_cpu_per_step_us": hil.get("simulator_system_cpu_per_step_us"),
            "simulator_system_cpu_share": hil.get("simulator_system_cpu_share_of_wall"),
            "simulator_context_switches_per_step": _per_step(tm.get("context_switches"), hil.get("steps")),
            "companion_cpu_per_step_us": (hil.get("cpu_per_step_us") or {}).get("offboard"),
            "cpu": s.get("cpu")}


def _per_step(counts: dict[str, Any] | None, steps: Any) -> dict[str, float] | None:
    """Counters per HIL step (None without them)."""
    if not counts or not steps:
        return None
    return {k: float(v) / float(steps) for k, v in counts.items()}


def _median_run(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Of several runs, the one with the median chain real-time factor (the others' factors beside it)."""
    ok = sorted((r for r in runs if r.get("status") == "completed" and r.get("real_time_factor")),
                key=lambda r: r["real_time_factor"])
    if not ok:
        return dict(runs[0])
    out = dict(ok[(len(ok) - 1) // 2])
    out["real_time_factors"] = [r.get("real_time_factor") for r in runs]
    return out


def whole_run(scenario_path: str, rounds: int) -> dict[str, Any]:
    """``quadlink run SCENARIO`` in process as a child, with and without figures in turn (``rounds`` of
    each): wall time from start to exit beyond the loop's own, min and median."""
    out: dict[str, Any] = {"scenario": scenario_path, "rounds": rounds}
    beyond: dict[str, list[float]] = {"figures": [], "no_figures": []}
    with tempfile.TemporaryDirectory() as d:
        for i in range(rounds):
            for kind in ("figures", "no_figures"):
                run_dir = os.path.join(d, f"{kind}-{i}")
                cmd = [sys.executable, "-m", "bridge.cli", "run", scenario_path, "--out", run_dir, "--no-progress"]
                if kind == "no_figures":
                    cmd.append("--no-figures")
                t0 = time.perf_counter()
                try:
                    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
                except subprocess.TimeoutExpired:  # reported, not fatal: the bench's other figures stand
                    return {**out, "status": "failed", "error": f"{' '.join(cmd[2:])}: no exit within 300 s"}
                wall = time.perf_counter() - t0
                try:
                    with open(os.path.join(run_dir, "summary.json"), encoding="utf-8") as f:
                        loop_s = float(json.load(f)["wall_s"])
                except (OSError, ValueError, KeyError, TypeError):
                    return {**out, "status": "failed", "error": f"exit {proc.returncode}: {proc.stderr[-500:]}"}
                beyond[kind].append(wall - loop_s)
    for kind, v in beyond.items():
        out[f"beyond_loop_s_{kind}_min"] = min(v)
        out[f"beyond_loop_s_{kind}_median"] = statistics.median(v)
    out["figures_s_median"] = out["beyond_loop_s_figures_median"] - out["beyond_loop_s_no_figures_median"]
    return out


# ----------------------------------------------------------------------------- report
def machine() -> dict[str, Any]:
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return {"cpus": cores, "cpu": model, "python": platform.python_version(), "platform": platform.platform(),
            "numpy": np.__version__}


def peak_rss() -> dict[str, float]:
    scale = 1024.0 if sys.platform != "darwin" else 1024.0 * 1024.0  # ru_maxrss: KiB on Linux, bytes on macOS
    return {"self": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / scale,
            "children": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / scale}


def run_bench(*, quick: bool = False, scenario: str = "scenarios/paper_simulink.yaml",
              mock_scenario: str | None = None, seconds: float | None = None,
              log: Callable[[str], None] = lambda _m: None) -> dict[str, Any]:
    """Every measurement of the bench, as one JSON-able dict (see the module docstring)."""
    from .scenario import load_scenario

    wall0 = time.perf_counter()
    sc = load_scenario(scenario)
    seconds = seconds if seconds is not None else (1.0 if quick else sc.duration_s)
    if mock_scenario is None:  # the paper's 20 s flight through the chain; --quick: 1 s of ci_smoke
        mock_scenario = "scenarios/ci_smoke.yaml" if quick else scenario
    res: dict[str, Any] = {"quick": quick, "scenario": scenario, "mock_scenario": mock_scenario, "machine": machine()}

    log("hot-path steps ...")
    res["per_call_us"] = steps = step_costs(sc, quick)
    # The reference is timed in two halves, just before and just after the in-process run, so that the
    # ratio of the two sees the same load on a shared machine.
    log("reference plant (solve_ivp), first half ...")
    half = 0.1 if quick else 0.5
    r1 = reference_real_time_factor(sc.plant, half, sc.rates.physics_period_us)
    log(f"in-process closed loop ({seconds:g} s) ...")
    res["inprocess"] = inproc = inprocess_runs(sc, seconds, quick)
    log("reference plant (solve_ivp), second half ...")
    r2 = reference_real_time_factor(sc.plant, half, sc.rates.physics_period_us)
    wall = r1["sim_s"] / r1["solve_ivp_real_time_factor"] + r2["sim_s"] / r2["solve_ivp_real_time_factor"]
    ref = dict(r2)
    ref.update(sim_s=r1["sim_s"] + r2["sim_s"], solve_ivp_real_time_factor=(r1["sim_s"] + r2["sim_s"]) / wall,
               solve_ivp_step_us=0.5 * (r1["solve_ivp_step_us"] + r2["solve_ivp_step_us"]),
               solve_ivp_real_time_factor_before=r1["solve_ivp_real_time_factor"],
               solve_ivp_real_time_factor_after=r2["solve_ivp_real_time_factor"])
    plant_rtf = sc.rates.physics_period_us / steps["physics_step"]
    ref["quadlink_plant_real_time_factor"] = plant_rtf
    ref["plant_speedup"] = plant_rtf / ref["solve_ivp_real_time_factor"]
    if steps.get("physics_step_compiled"):
        ref["compiled_plant_real_time_factor"] = sc.rates.physics_period_us / steps["physics_step_compiled"]
        ref["compiled_plant_speedup"] = ref["compiled_plant_real_time_factor"] / ref["solve_ivp_real_time_factor"]
    ref["inprocess_speedup"] = inproc["real_time_factor"] / ref["solve_ivp_real_time_factor"]
    res["reference"] = ref

    log("socket limit ...")
    n_rt = 1000 if quick else 5000
    udp = socket_round_trips("udp", n_rt)
    tcp = socket_round_trips("tcp", n_rt)
    res["socket_limit"] = {"udp_round_trip_us": statistics.median(udp), "tcp_round_trip_us": statistics.median(tcp),
                           "udp_round_trip_us_p99": _percentile(udp, 99), "tcp_round_trip_us_p99": _percentile(tcp, 99),
                           "message_bytes": SMALL_MESSAGE_BYTES, "samples": n_rt}
    log("codec ...")
    res["codec"] = codec = codec_costs(500 if quick else 2000)

    log("offboard latency ...")
    lat, busy = offboard_latency(scenario, 1000 if quick else 5000)
    res["offboard_latency"] = {"median_us": statistics.median(lat), "p99_us": _percentile(lat, 99),
                               "max_us": max(lat), "samples": len(lat),
                               "companion_processing_us_median": statistics.median(busy) if busy else None,
                               "companion_processing_us_p99": _percentile(busy, 99) if busy else None,
                               "udp_round_trip_us": res["socket_limit"]["udp_round_trip_us"]}

    # The chain where the scheduler puts it (the default) and, in the full bench, on one CPU (--cpu auto),
    # interleaved: the pinning's gain (bridge.cpu_affinity) is a ratio of this run, whatever the load.
    log("mock runs" + ("" if quick else ", unpinned and on one CPU") + " ...")
    unpinned, pinned = [], []
    for _ in range(1 if quick else 2):
        unpinned.append(mock_run(mock_scenario, 1.0 if quick else None, cpu="off"))
        if not quick:
            pinned.append(mock_run(mock_scenario, None, cpu="auto"))
    res["mock"] = mock = _median_run(unpinned)
    if pinned:
        res["mock_pinned"] = mp = _median_run(pinned)
        if (mp.get("real_time_factor") and mock.get("real_time_factor")
                and all((r.get("cpu") or {}).get("pinned_to") is not None for r in pinned)):
            mp["pinning_speedup"] = mp["real_time_factor"] / mock["real_time_factor"]
    res["offboard_latency"]["mock_lockstep_wait_ms_mean"] = mock.get("lockstep_wait_ms_mean")
    res["offboard_latency"]["mock_lockstep_wait_ms_max"] = mock.get("lockstep_wait_ms_max")

    # The chain's socket floor: its four hops, relayed by processes that do nothing else, where the
    # scheduler puts them and on one CPU (claimed as --cpu auto claims it, so no other run shares it)
    log("relay chain (the mock chain's hops, no work), unpinned and on one CPU ...")
    sizes = tuple(mock.get("step_bytes") or MOCK_STEP_BYTES)
    n_relay = 2000 if quick else 10000
    relay: dict[str, Any] = {"step_bytes": list(sizes), "steps": n_relay}
    relay["step_us"] = relay_chain(n_relay, sizes, None)
    from .cpu_affinity import claim_cpu

    claim = claim_cpu("auto")
    try:
        relay["pinned_cpu"] = claim.cpu
        relay["pinned_step_us"] = relay_chain(n_relay, sizes, claim.cpu) if claim.cpu is not None else None
    finally:
        claim.release()
    if mock.get("hil_step_us"):
        relay["real_time_factor"] = mock["hil_step_us"] / relay["step_us"]
        relay["mock_fraction"] = (mock.get("real_time_factor") or 0.0) / relay["real_time_factor"]
        if relay["pinned_step_us"]:
            relay["pinned_real_time_factor"] = mock["hil_step_us"] / relay["pinned_step_us"]
            if pinned and res["mock_pinned"].get("real_time_factor"):
                relay["mock_pinned_fraction"] = res["mock_pinned"]["real_time_factor"] / relay["pinned_real_time_factor"]
    res["relay_floor"] = relay

    # The chain's floor: per HIL step each message encoded and decoded once, and two round trips
    # (simulator <-> autopilot over TCP, autopilot <-> companion over UDP).
    mps = mock.get("messages_per_step")
    if mps and mock.get("hil_step_us"):
        floor_us = mps * (codec["encode_us"] + codec["decode_us"]) + res["socket_limit"]["tcp_round_trip_us"] \
            + res["socket_limit"]["udp_round_trip_us"]
        # the same without the codec: the lean steps' kernels frame and decode a step in ~2 us, so what
        # the sockets take is the floor left for a chain that does nothing else
        socket_us = res["socket_limit"]["tcp_round_trip_us"] + res["socket_limit"]["udp_round_trip_us"]
        res["floor"] = {"step_us": floor_us, "real_time_factor": mock["hil_step_us"] / floor_us,
                        "mock_fraction_of_floor": (mock["real_time_factor"] or 0.0) / (mock["hil_step_us"] / floor_us),
                        "socket_step_us": socket_us, "socket_real_time_factor": mock["hil_step_us"] / socket_us}
    from .px4_sitl import default_launcher

    launcher = default_launcher()
    if launcher is not None and not quick:
        log("PX4 SITL lockstep run ...")
        for key, cpu in (("px4", "off"), ("px4_pinned", "auto")):
            try:
                res[key] = px4_run(str(launcher), 10.0, cpu=cpu)
            except Exception as exc:  # PX4 is a fixture outside quadlink: a failed start is reported, not fatal
                res[key] = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
        if (res["px4"].get("real_time_factor") and res["px4_pinned"].get("real_time_factor")
                and (res["px4_pinned"].get("cpu") or {}).get("pinned_to") is not None):
            res["px4_pinned"]["pinning_speedup"] = (res["px4_pinned"]["real_time_factor"]
                                                    / res["px4"]["real_time_factor"])
    log("whole in-process run, with and without figures ...")
    res["whole_run"] = whole_run(scenario, 1 if quick else 3)
    rss = peak_rss()
    res["peak_rss_mib"] = rss["self"]
    res["peak_rss_children_mib"] = rss["children"]
    res["wall_s"] = time.perf_counter() - wall0
    return res


def _fmt(v: Any, unit: str = "", digits: int = 1) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{digits}f}{unit}"


_SHORT = {"HIL_SENSOR": "HIL_SENSOR", "HIL_ACTUATOR_CONTROLS": "HIL_ACT", "ODOMETRY": "ODOM",
          "SET_ACTUATOR_CONTROL_TARGET": "SET_ACT"}


def table_rows(r: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(measurement, value, ratio in the same run) rows of the bench table."""
    st, ref, ip, mk = r["per_call_us"], r["reference"], r["inprocess"], r["mock"]
    sl, cd, ol = r["socket_limit"], r["codec"], r["offboard_latency"]
    phys_us = 1e6 / 1000.0
    rows = [
        ("in-process closed loop, compiled (paper, robust)", _fmt(ip["real_time_factor"], "x RT", 1),
         f"{ref['inprocess_speedup']:.1f}x the solve_ivp reference plant alone"),
        ("reference plant, solve_ivp at 1 kHz", _fmt(ref["solve_ivp_real_time_factor"], "x RT", 2),
         f"{ref['solve_ivp_step_us']:.0f} us a step, {ref['solve_ivp_evaluations_per_step']:.1f} evaluations; "
         f"{ref['solve_ivp_real_time_factor_before']:.2f}x before, {ref['solve_ivp_real_time_factor_after']:.2f}x after"),
        ("quadlink plant alone (physics step)", _fmt(ref["quadlink_plant_real_time_factor"], "x RT", 1),
         f"{ref['plant_speedup']:.1f}x the solve_ivp reference"),
    ]
    if "compiled_plant_real_time_factor" in ref:
        rows.append(("quadlink plant alone, compiled (bridge.compiled_plant)",
                     _fmt(ref["compiled_plant_real_time_factor"], "x RT", 0),
                     f"{ref['compiled_plant_speedup']:.0f}x the solve_ivp reference"))
    rows.append(("in-process, Python objects (reference loop)", _fmt(ip["real_time_factor_python_loop"], "x RT", 2),
                 f"the compiled loop is {ip['real_time_factor'] / ip['real_time_factor_python_loop']:.0f}x faster"))
    if "real_time_factor_python_esc" in ip:
        rows.append(("in-process, Python objects and ESC (QUADLINK_NO_JIT path)",
                     _fmt(ip["real_time_factor_python_esc"], "x RT", 2),
                     f"the compiled loop is {ip['real_time_factor'] / ip['real_time_factor_python_esc']:.0f}x faster"))
    rows.append(("in-process compiled, px4_pid", _fmt(ip["real_time_factor_px4_pid"], "x RT", 1),
                 f"{ip['real_time_factor_px4_pid'] / ip['real_time_factor']:.2f}x the robust run"))
    rows += [
        (f"--mode mock chain ({mk.get('scenario', '?')})", _fmt(mk["real_time_factor"], "x RT", 2),
         f"whole run {_fmt(mk['run_real_time_factor'], 'x', 2)} (start-up included), "
         f"{_fmt(mk['step_wall_us'], ' us', 0)} a HIL step"),
    ]
    mp = r.get("mock_pinned")
    if mp:
        rows.append(("--mode mock chain on one CPU (--cpu auto)", _fmt(mp["real_time_factor"], "x RT", 2),
                     (f"{_fmt(mp.get('pinning_speedup'), 'x', 2)} the unpinned chain "
                      if mp.get("pinning_speedup") else
                      "no ratio: not every --cpu auto run was pinned (every CPU claimed by other runs) ")
                     + f"(interleaved runs: {', '.join(_fmt(x, '', 2) for x in mp.get('real_time_factors', []))} "
                     f"against {', '.join(_fmt(x, '', 2) for x in mk.get('real_time_factors', []))})"))
    if "floor" in r:
        fl = r["floor"]
        rows.append(("codec + socket floor of the chain", _fmt(fl["real_time_factor"], "x RT", 1),
                     f"{mk['messages_per_step']:.1f} messages a step; mock at {100 * fl['mock_fraction_of_floor']:.0f} % of it"))
        if fl.get("socket_real_time_factor"):
            rows.append(("socket floor alone (2 loopback round trips a step)", _fmt(fl["socket_real_time_factor"], "x RT", 0),
                         f"{fl['socket_step_us']:.1f} us a step: what is left when framing costs nothing"))
    rf = r.get("relay_floor")
    if rf:
        rows.append(("relay floor: the mock chain's 4 hops, no work", _fmt(rf.get("real_time_factor"), "x RT", 1),
                     f"{_fmt(rf['step_us'], ' us', 1)} a step where the scheduler puts the 3 processes; mock at "
                     f"{_fmt(100 * (rf.get('mock_fraction') or math.nan), ' %', 0)} of it"))
        if rf.get("pinned_step_us"):
            rows.append(("relay floor on one CPU", _fmt(rf.get("pinned_real_time_factor"), "x RT", 0),
                         f"{_fmt(rf['pinned_step_us'], ' us', 1)} a step"
                         + (f"; the pinned mock at {100 * rf['mock_pinned_fraction']:.0f} % of it"
                            if rf.get("mock_pinned_fraction") else "")))
    for key, label in (("mock", "unpinned"), ("mock_pinned", "on one CPU")):
        cps = (r.get(key) or {}).get("cpu_per_step_us")
        if cps:
            rows.append((f"mock chain CPU per HIL step, {label}", _fmt(sum(cps.values()), " us", 0),
                         ", ".join(f"{k} {v:.0f}" for k, v in cps.items()) + " us (boot at real time included)"))
    px = r.get("px4")
    if px and px.get("status") != "failed":
        rows.append((f"PX4 {px['version']} lockstep chain (paper_px4)", _fmt(px["real_time_factor"], "x RT", 2),
                     f"{_fmt(px['step_wall_us'], ' us', 0)} a 4 ms step, PX4 answers in {_fmt(px['px4_answer_us'], ' us', 0)}"))
        pp = r.get("px4_pinned")
        if pp and pp.get("status") != "failed":
            rows.append(("PX4 lockstep chain on one CPU (--cpu auto)", _fmt(pp["real_time_factor"], "x RT", 2),
                         f"{_fmt(pp.get('pinning_speedup'), 'x', 2)} the unpinned chain; simulator CPU "
                         f"{_fmt(pp['simulator_cpu_per_step_us'], ' us', 0)} a step on one CPU"))
        # the CPU share is the comparable figure: the span from PX4's answer to our send returned holds
        # PX4's own work whenever PX4 runs inside that send (always, on one CPU: docs/px4.md)
        rows.append(("quadlink's share of a PX4 lockstep step (simulator CPU)",
                     _fmt(100 * (px["simulator_cpu_share"] or math.nan), " %", 0),
                     f"{_fmt(px['simulator_cpu_per_step_us'], ' us', 0)} of simulator CPU a step; answer recv to "
                     f"send returned {_fmt(px['simulator_step_us'], ' us', 0)} = "
                     f"{_fmt(100 * (px['simulator_share'] or math.nan), ' %', 0)} (PX4 runs inside that send)"))
        if px.get("simulator_system_cpu_share") is not None:
            cs = px.get("simulator_context_switches_per_step") or {}
            rows.append(("  of it in the kernel (the sockets' floor)",
                         _fmt(100 * px["simulator_system_cpu_share"], " %", 0),
                         f"{_fmt(px['simulator_system_cpu_per_step_us'], ' us', 0)} of system CPU a step; "
                         f"{cs.get('voluntary', math.nan):.2f} + {cs.get('involuntary', math.nan):.2f} context "
                         "switches a step (waits + preemptions)"))
        if px.get("companion_cpu_per_step_us") is not None and px.get("step_wall_us"):
            rows.append(("the companion's CPU beside it (the controller under test)",
                         _fmt(100 * px["companion_cpu_per_step_us"] / px["step_wall_us"], " %", 0),
                         f"{_fmt(px['companion_cpu_per_step_us'], ' us', 0)} a HIL step (an ODOMETRY every "
                         "second step)"))
    rows += [
        ("physics step, compiled ESC", _fmt(st["physics_step"], " us"),
         f"{st['physics_step_python_esc'] / st['physics_step']:.1f}x faster than Python ESC ({st['physics_step_python_esc']:.0f} us), "
         f"{100 * st['physics_step'] / phys_us:.1f} % of 1 ms"),
        ("ESC law step (4 motors), compiled", _fmt(st["esc_step"], " us"),
         f"{st['esc_step_python'] / st['esc_step']:.1f}x faster than Python ({st['esc_step_python']:.1f} us)"),
        ("controller step, robust", _fmt(st["controller_step"], " us"),
         f"nominal {st['controller_step_nominal']:.1f} us, px4_pid {st['controller_step_px4_pid']:.1f} us"),
    ]
    if "physics_step_compiled" in st:
        rows += [
            ("physics step, compiled plant (1 ms, sensors)", _fmt(st["physics_step_compiled"], " us", 2),
             f"{st['physics_step'] / st['physics_step_compiled']:.0f}x faster than Simulator.advance"),
            ("controller step compiled, robust / px4_pid", f"{st['controller_step_compiled_robust']:.2f} / "
             f"{st['controller_step_compiled_px4_pid']:.2f} us",
             f"{st['controller_step'] / st['controller_step_compiled_robust']:.0f}x / "
             f"{st['controller_step_px4_pid'] / st['controller_step_compiled_px4_pid']:.0f}x faster than Python"),
        ]
    wr = r.get("whole_run") or {}
    if wr.get("status") != "failed" and wr.get("beyond_loop_s_figures_median") is not None:
        rows.append(("whole `quadlink run` in process, beyond its loop", _fmt(wr["beyond_loop_s_figures_median"], " s", 2),
                     f"with the 12 figures (min {wr['beyond_loop_s_figures_min']:.2f} s); "
                     f"{wr['beyond_loop_s_no_figures_median']:.2f} s with --no-figures, "
                     f"{wr['rounds']} round(s) each, interleaved"))
    if ip.get("loop_wall_s") and ip.get("sim_s"):
        rows.append(("compiled loop, per 1 ms controller step", _fmt(1e3 * ip["loop_wall_s"] / ip["sim_s"], " us", 2),
                     "reference, controller, 8 ESC ticks, rigid body, wind, sensors and the log row"))
    rows += [
        ("rigid-body RK4 (sim.dynamics)", _fmt(st["rigid_body_rk4"], " us"),
         f"{st['rigid_body_rk4_numpy'] / st['rigid_body_rk4']:.1f}x faster than numpy"),
        ("loopback round trip, UDP 64 B", _fmt(sl["udp_round_trip_us"], " us"), f"p99 {sl['udp_round_trip_us_p99']:.1f} us"),
        ("loopback round trip, TCP 64 B", _fmt(sl["tcp_round_trip_us"], " us"), f"p99 {sl['tcp_round_trip_us_p99']:.1f} us"),
        ("MAVLink encode / decode (mean of 4)", f"{cd['encode_us']:.1f} / {cd['decode_us']:.1f} us",
         ", ".join(f"{_SHORT.get(k, k)} {v['encode_us']:.1f}/{v['decode_us']:.1f}" for k, v in cd["messages"].items())),
        ("offboard latency ODOMETRY->setpoint", f"{ol['median_us']:.0f} us",
         f"p99 {ol['p99_us']:.0f} us; companion busy {_fmt(ol['companion_processing_us_median'], ' us', 0)} of it"),
        ("peak RSS (bench / children)", f"{r['peak_rss_mib']:.0f} MiB", f"children {r['peak_rss_children_mib']:.0f} MiB"),
    ]
    return rows


def format_table(r: dict[str, Any]) -> str:
    m = r["machine"]
    head = (f"quadlink bench{' --quick' if r['quick'] else ''}: {m['cpus']} cores ({m['cpu']}), Python {m['python']}; "
            f"{r['wall_s']:.1f} s")
    lines = [head, f"  {'measurement':<46} {'value':>14}   ratio (same run)"]
    lines += [f"  {a:<46} {b:>14}   {c}" for a, b, c in table_rows(r)]
    return "\n".join(lines)


def _json_safe(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="quadlink bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short runs and fewer repeats (under ~30 s)")
    ap.add_argument("--json", nargs="?", const="-", default=None, metavar="PATH",
                    help="write the results as JSON to PATH, or to stdout (the table then goes to stderr)")
    ap.add_argument("--scenario", default="scenarios/paper_simulink.yaml", help="in-process scenario")
    ap.add_argument("--mock-scenario", default=None,
                    help="--mode mock scenario (default: --scenario's; ci_smoke with --quick)")
    ap.add_argument("--seconds", type=float, default=None,
                    help="simulated seconds of the in-process run (default: the scenario's, 1 with --quick)")
    args = ap.parse_args(argv)
    to_stdout = args.json == "-"
    table_out = sys.stderr if to_stdout else sys.stdout
    if args.json is not None and not to_stdout:
        # checked before minutes of measuring, not after
        folder = os.path.dirname(os.path.abspath(args.json))
        if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
            print(f"quadlink bench: --json {args.json}: cannot write there (no such folder, or not writable: "
                  f"{folder})", file=sys.stderr)
            return 2

    def log(msg: str) -> None:
        print(f"quadlink bench: {msg}", file=sys.stderr, flush=True)

    r = _json_safe(run_bench(quick=args.quick, scenario=args.scenario, mock_scenario=args.mock_scenario,
                             seconds=args.seconds, log=log))
    print(format_table(r), file=table_out, flush=True)
    if args.json is not None:
        text = json.dumps(r, indent=2, allow_nan=False) + "\n"
        if to_stdout:
            sys.stdout.write(text)
        else:
            try:
                with open(args.json, "w", encoding="utf-8") as f:
                    f.write(text)
            except OSError as e:  # the folder went away meanwhile: the results still reach the user
                print(f"quadlink bench: cannot write {args.json} ({e.strerror}); the JSON follows on stdout",
                      file=sys.stderr)
                sys.stdout.write(text)
                return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
