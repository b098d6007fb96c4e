"""The simulator's steady lockstep as one compiled loop: many HIL steps per call from Python.

``sim_server.serve_hil``'s fast path runs, per HIL step, a receive of the
autopilot's answer (``TcpServer.recv_into``), ``HilSimulatorCore.step_on_answer``
(the kernel's decode, ``_actuators``, the compiled plant's advance, the due
streams, the kernel's frames, the statistics), the send and the truth row: a
few kernel calls joined by some fifty Python calls, most of the simulator's
CPU per step. ``steady_loop`` does all of it in nopython code, the socket
calls included (libc ``poll``/``recv``/``send``/``clock_gettime``, bound by
name so that numba's disk cache keeps the kernel), step after step, and
returns to Python only when something is not the steady step:

- the answer is not exactly one unsigned, CRC-good HIL_ACTUATOR_CONTROLS from
  a sender it knows, or it changes what Python decides (the armed state, the
  lockstep flag off, a stale ``time_usec``), or the step needs Python (a
  stream it does not pack is due): the bytes stay
  in the receive buffer, untouched and uncounted but as received, and the
  caller gives them to ``step_on_answer`` (the general step, the reference);
- the wall-clock slice is over, the duration reached, the stop bound near
  (``stop`` is Python's), no answer came, a client knocks on the listener,
  the socket failed or closed, a send was short, the vehicle crashed, the
  truth block is full, or the noise buffers need drawing (numpy's generators);

Behind a companion gate (``sim_server.CompanionGate``, PX4's chain) the loop
reads the gate's stamps and waits while it holds, as ``CompanionGate.holding``
and ``wait`` do before each step of the Python path.

Nothing is decided differently: every check comes before the step changes
anything, and the step is ``step_on_answer``'s operation for operation (the
same kernels: hil_kernel's decode and ``encode_step``, compiled_plant's
``plant_advance``, truthlog's ``_truth_row``). Counters accumulate in arrays
and are folded into the statistics objects on every return (``SteadyLoop``),
so Python sees the state it would have made itself (tests/test_sim_steady_loop.py
flies both). Only for the simulator program's own case: a compiled plant, the
lean step, a TcpServer, the compiled truth log or none; with or without a
companion gate.
"""

from __future__ import annotations

import errno
import select
import socket
import struct
import sys
import time
from typing import Any

import numpy as np

from sim.jit import JIT_ENABLED, kernel, refresh_cache_on_change

__all__ = ["SteadyLoop", "steady_loop", "CARRY_ON", "R_SLICE", "R_LIMIT", "R_TIMEOUT", "R_INTERRUPTED", "R_UNTAKEN",
           "R_RECV_END", "R_SEND_SHORT", "R_CRASHED", "R_BLOCK_FULL", "R_LISTENER", "R_STOP_CHECK",
           "R_NOISE"]

# Why steady_loop returned.
(R_SLICE, R_LIMIT, R_TIMEOUT, R_INTERRUPTED, R_UNTAKEN, R_RECV_END, R_SEND_SHORT, R_CRASHED, R_BLOCK_FULL,
 R_LISTENER, R_STOP_CHECK, R_NOISE) = range(12)
# after these the caller checks what it checks before a step and calls again (the rest: its general loop's,
# or R_UNTAKEN's answer to its Python step)
CARRY_ON = (R_BLOCK_FULL, R_CRASHED, R_SEND_SHORT, R_INTERRUPTED, R_STOP_CHECK, R_NOISE)

# I: the loop's integer state (in and out) and, from C_STEPS on, the counters it adds (folded, then zeroed).
(I_FD, I_LISTENER_FD, I_SEQ, I_ARMED, I_LAST_SENSOR_T, I_FIRST_THRUST, I_HAS_OFF, I_OFF, I_T_US, I_T0, I_T_END,
 I_MATCH_TIME, I_N, I_STEP_US, I_PHYS_US, I_W_DRAWS, I_S_DRAWS, I_EPOCH, I_ROWS, I_LOG, I_CRASHED, I_N_KEYS, I_RX_N,
 I_RESULT, I_ERRNO, I_TX_SIZE, I_T0_PENDING, I_GATE_FD, I_GATE_HAS, I_GATE_LATEST, I_GATE_LAG, I_HELD,
 I_GATE_HELD_T,
 C_STEPS, C_ACTUATORS, C_NAN, C_CLAMPED, C_DISARMED, C_SENSOR, C_GPS, C_HSQ, C_RPM, C_ESC, C_ODOM, C_FRAMES_OUT,
 C_BYTES_OUT, C_FRAMES_IN, C_BYTES_IN, C_CRC_BYTES, C_DROPS, C_RECEIVED, C_SENT, C_ANSWERED, C_GATE_BAD,
 C_GATE_HOLDS, C_GATE_STEP_RELEASES) = range(56)
I_SIZE = 56
# T: wall-clock state (monotonic seconds) and the timing sums it adds; the companion gate's clocks and bounds.
(T_SLICE_END, T_STOP_BY, T_SENT, T_COMPUTE, T_WAIT, T_OVERLAPPED, T_GATE_DRAINED, T_GATE_LAST, T_GATE_RELEASE,
 T_GATE_READ, T_GATE_WAIT, T_GATE_HOLD_S, T_GATE_HELD_SINCE, T_GATE_STEP_RELEASE) = range(14)
T_SIZE = 14
# S rows: the interval streams in hil.STREAM_IDS order: the kernel's KIND (-1: not packed here), interval, next due.
MAX_KEYS = 8  # (system, component) senders whose sequence numbers it follows

from .libc_kernel import CLOCK_MONOTONIC as _CLOCK_MONOTONIC
from .libc_kernel import EINTR as _EINTR
from .libc_kernel import MSG_DONTWAIT as _MSG_DONTWAIT
from .libc_kernel import POLLIN as _POLLIN

if JIT_ENABLED:
    from sim import plant_kernel as PK

    from ..compiled_plant import MOT_U, plant_advance
    from ..truthlog import _truth_row
    from .hil_kernel import KIND_RAW_RPM, S_FRAMES, S_GPS_SENT, decode_actuators, encode_step
    from .wire_kernel import get_uint

    refresh_cache_on_change(__file__, ("bridge/mavlink/hil_kernel.py", "bridge/mavlink/wire_kernel.py",
                                       "bridge/compiled_plant.py", "bridge/truthlog.py", "sim/plant_kernel.py",
                                       "sim/motor.py", "sim/sensors_kernel.py", "sim/sensors.py", "sim/wind_kernel.py",
                                       "sim/wind.py", "sim/exact_math.py", "controllers/motor_loop.py",
                                       "bridge/mavlink/units.py", "bridge/mavlink/libc_kernel.py"))
    # libc by name (bridge/mavlink/libc_kernel.py: resolved in the process at load time, so the kernel stays
    # cacheable)
    from .libc_kernel import clock_gettime as _clock_gettime
    from .libc_kernel import errno_location as _errno_location
    from .libc_kernel import load_i32 as _load_i32
    from .libc_kernel import poll as _poll
    from .libc_kernel import recv as _recv
    from .libc_kernel import send as _send

    _X_CRASHED = PK.X_CRASHED
else:
    _X_CRASHED = 0


@kernel
def _now(ts):
    """CLOCK_MONOTONIC in seconds (Python's time.monotonic)."""
    _clock_gettime(_CLOCK_MONOTONIC, ts.ctypes.data)
    return ts[0] + ts[1] * 1e-9


def steady_loop(I, T, rx, pfd, ts, S, keys, lastu, idle, P, tx, pay, f4, u4, SST, H, plan, controls, head,
                block, D, speed_loop, gbuf, gpfd):
    """Steady lockstep steps until one needs Python (module docstring); the reason (R_*). ``P``:
    plant_advance's arrays (PackedPlant.args); ``block``: truth rows, filled from I[I_ROWS] on; ``gbuf``, ``gpfd``:
    the gate's receive buffer (CompanionGate._drain's 64 bytes) and pollfd."""
    fd = I[I_FD]
    n = I[I_N]
    step_us = I[I_STEP_US]
    phys_steps = step_us // I[I_PHYS_US]
    wnoise, wcur, snoise, scur = P[14], P[15], P[19], P[20]
    X, MOT, M, F, bat, eul, lawS = P[2], P[3], P[4], P[5], P[6], P[23], P[10]
    pfd[0] = fd
    pfd[2] = I[I_LISTENER_FD]  # < 0: not watched (poll skips it)
    while True:
        now = _now(ts)
        if now >= T[T_SLICE_END]:
            return R_SLICE
        if now >= T[T_STOP_BY]:
            return R_STOP_CHECK
        t = I[I_T_US]
        if t >= I[I_T_END]:
            return R_LIMIT
        # the companion gate: CompanionGate.holding, as before every step of the Python path (its stamps read
        # past the lag or when due a read); while it holds, its wait, then the checks again
        if I[I_GATE_FD] >= 0:
            lim = t - I[I_GATE_LAG]  # (t - latest <= lag without an int64 overflow for any stamp)
            if not (I[I_GATE_HAS] != 0 and I[I_GATE_LATEST] >= lim and now - T[T_GATE_DRAINED] < T[T_GATE_READ]):
                T[T_GATE_DRAINED] = now
                while True:  # CompanionGate._drain
                    got = _recv(I[I_GATE_FD], gbuf.ctypes.data, gbuf.size, _MSG_DONTWAIT)
                    if got < 0:
                        break
                    if got != 8:
                        I[C_GATE_BAD] += 1
                        continue
                    stamp = np.int64(get_uint(gbuf, 0, 8, 0, 8))
                    if I[I_GATE_HAS] == 0 or stamp > I[I_GATE_LATEST]:  # (a stale or repeated stamp: no answer)
                        I[I_GATE_LATEST] = stamp
                        I[I_GATE_HAS] = 1
                        T[T_GATE_LAST] = _now(ts)
                t_hold = _now(ts)
                held = I[I_GATE_HAS] != 0 and I[I_GATE_LATEST] < lim and t_hold - T[T_GATE_LAST] < T[T_GATE_RELEASE]
                if held:  # CompanionGate.holding's step release: a step held step_release_s goes through
                    if I[I_GATE_HELD_T] != t:
                        I[I_GATE_HELD_T] = t
                        T[T_GATE_HELD_SINCE] = t_hold
                    elif T[T_GATE_HELD_SINCE] == -np.inf:
                        held = False  # (let through already, asked again before it stepped)
                    elif (t_hold - T[T_GATE_HELD_SINCE] >= T[T_GATE_STEP_RELEASE]
                          and t_hold - T[T_GATE_LAST] >= T[T_GATE_STEP_RELEASE]):  # (and the companion silent)
                        I[C_GATE_STEP_RELEASES] += 1
                        T[T_GATE_HELD_SINCE] = -np.inf
                        held = False
                if held:
                    stop_ms = int((T[T_STOP_BY] - t_hold) * 1000.0)
                    if stop_ms <= 0:
                        return R_STOP_CHECK  # (the stop bound within a millisecond: Python's check, then on)
                    wait_ms = int(np.ceil(T[T_GATE_WAIT] * 1000.0))
                    if wait_ms > stop_ms:
                        wait_ms = stop_ms
                    gpfd[0] = I[I_GATE_FD]
                    gpfd[1] = _POLLIN
                    gpfd[2] = I[I_LISTENER_FD]  # (a client knocking meanwhile: as in the answer's wait)
                    gpfd[3] = _POLLIN
                    r = _poll(gpfd.ctypes.data, 2, wait_ms)
                    I[C_GATE_HOLDS] += 1
                    T[T_GATE_HOLD_S] += _now(ts) - t_hold
                    # the answer after a hold waited for the companion too: not timed as PX4's (the Python
                    # path's step after its hold is not timed either)
                    I[I_HELD] = 1
                    if r < 0:
                        I[I_ERRNO] = _load_i32(_errno_location())
                        return R_INTERRUPTED if I[I_ERRNO] == _EINTR else R_TIMEOUT
                    if r > 0 and (gpfd[3] >> 16) != 0:
                        return R_LISTENER
                    continue
        if I[I_LOG] != 0 and I[I_ROWS] >= block.shape[0]:
            return R_BLOCK_FULL
        # the noise buffers refilled (CompiledPlant.ensure_noise) before the answer: nothing else draws from
        # their generators, so the draws are the ones the step's own refill would make
        if I[I_W_DRAWS] and wnoise.shape[0] - wcur[0] < I[I_W_DRAWS] * phys_steps:
            return R_NOISE
        if I[I_S_DRAWS] and snoise.shape[0] - scur[0] < I[I_S_DRAWS] * phys_steps:
            return R_NOISE
        # one wait on the autopilot's socket, bounded so that Python checks stop at least every 50 ms
        wait_ms = int((T[T_STOP_BY] - now) * 1000.0)
        if wait_ms < 0:
            wait_ms = 0
        pfd[1] = _POLLIN
        pfd[3] = _POLLIN
        r = _poll(pfd.ctypes.data, 2, wait_ms)
        if r < 0:  # a signal (Python runs its handler, then the caller checks stop), else the general loop
            I[I_ERRNO] = _load_i32(_errno_location())
            return R_INTERRUPTED if I[I_ERRNO] == _EINTR else R_TIMEOUT
        if r == 0:  # silent since the call began: the general loop's; else only the stop bound was near
            return R_TIMEOUT if I[C_STEPS] == 0 else R_STOP_CHECK
        if (pfd[3] >> 16) != 0:
            return R_LISTENER  # a second client: the general loop's poll refuses it (or takes a restart)
        if (pfd[1] >> 16) == 0:
            return R_TIMEOUT
        got = _recv(fd, rx.ctypes.data, rx.size, 0)
        if got <= 0:
            I[I_RESULT] = got
            I[I_ERRNO] = _load_i32(_errno_location()) if got < 0 else 0
            return R_RECV_END
        t_in = _now(ts)
        I[C_RECEIVED] += got
        I[I_RX_N] = got
        # ---- is it the steady answer? (nothing changes before every check has passed)
        if not decode_actuators(rx, got, f4, u4, controls, head):
            return R_UNTAKEN
        k_key = -1
        for j in range(I[I_N_KEYS]):
            if keys[j, 0] == rx[5] and keys[j, 1] == rx[6]:
                k_key = j
        if k_key < 0:
            return R_UNTAKEN
        time_usec, flags, mode = np.int64(head[0]), head[1], head[2]
        if time_usec < 0 or (flags & np.uint64(1)) == 0:
            return R_UNTAKEN  # beyond int64, or the lockstep flag off: Python's (the warning)
        armed = (mode & np.uint64(128)) != 0
        if armed != (I[I_ARMED] != 0):
            return R_UNTAKEN  # arming or disarming: Simulator.set_actuators (the law's reset)
        last = I[I_LAST_SENSOR_T]
        if not (I[I_MATCH_TIME] == 0 or time_usec == 0 or last == 0 or time_usec >= last):
            return R_UNTAKEN  # a stale answer: counted by Python, no step
        t_new = t + step_us
        n_plan = 0
        for s in range(S.shape[0]):
            iv = S[s, 1]
            if iv != 0 and t_new >= S[s, 2]:
                if S[s, 0] < 0:
                    return R_UNTAKEN  # HEARTBEAT, ESC_INFO, BATTERY_STATUS: hil._emit_stream
                plan[n_plan] = S[s, 0]
                n_plan += 1
        # ---- the answer (HilSimulatorCore._actuators, LinkStatistics via account_frame)
        I[C_BYTES_IN] += got
        I[C_CRC_BYTES] += got - 2
        I[C_FRAMES_IN] += 1
        seq_in = np.int64(rx[4])
        if keys[k_key, 2] >= 0:
            gap = (seq_in - keys[k_key, 2] - 1) & 0xFF
            if gap != 0 and gap != 255:
                I[C_DROPS] += gap
        keys[k_key, 2] = seq_in
        I[C_ACTUATORS] += 1
        if time_usec != 0:
            I[I_HAS_OFF] = 1
            I[I_OFF] = time_usec - t
        umax = 0.0
        for k in range(n):
            v = controls[k]
            if not (0.0 <= v <= 1.0):
                if v != v or v == np.inf or v == -np.inf:
                    I[C_NAN] += 1
                    v = 0.0
                elif v < 0.0:
                    I[C_CLAMPED] += 1
                    v = 0.0
                else:
                    I[C_CLAMPED] += 1
                    v = 1.0
            if not armed:
                v = 0.0
            lastu[k] = v
            if v > umax or k == 0:
                umax = v
            # Simulator.set_actuators (the value is already in [0, 1]), then CompiledPlant's copy
            MOT[MOT_U, k] = idle + (1.0 - idle) * v if armed else 0.0
        if not armed:
            I[C_DISARMED] += 1
        if I[I_FIRST_THRUST] < 0 and armed and umax > 0.0:
            I[I_FIRST_THRUST] = t
        # ---- the step (HilSimulatorCore._run_step, CompiledPlant.advance)
        if I[I_T0_PENDING] != 0:  # the take-off wind clock (sim_server.FirstThrustClock): calm until it is known
            if I[I_FIRST_THRUST] >= 0:
                I[I_T0] = I[I_FIRST_THRUST]
                I[I_T0_PENDING] = 0
            else:
                I[I_T0] = -1
        plant_advance(step_us, I[I_T0], 1 if armed else 0, *P)
        I[I_T_US] = t_new
        I[C_STEPS] += 1
        for s in range(S.shape[0]):
            iv = S[s, 1]
            if iv != 0 and t_new >= S[s, 2]:
                S[s, 2] += iv
                if S[s, 2] <= t_new:
                    S[s, 2] = t_new + iv
        for s in range(n_plan, plan.shape[0]):
            plan[s] = 0
        size = encode_step(tx, t_new, I[I_EPOCH], I[I_SEQ], plan, n_plan, SST, P[21], P[22], X, M, H, pay, f4, u4)
        frames = int(SST[S_FRAMES])
        I[I_SEQ] = (I[I_SEQ] + frames) & 0xFF
        I[C_FRAMES_OUT] += frames
        I[C_BYTES_OUT] += size
        I[C_SENSOR] += 1
        if SST[S_GPS_SENT] != 0.0:
            I[C_GPS] += 1
        for s in range(n_plan):
            kind = plan[s]
            I[C_HSQ + kind] += n if kind == KIND_RAW_RPM else 1
        I[I_LAST_SENSOR_T] = t_new
        sent = _send(fd, tx.ctypes.data, size, _MSG_DONTWAIT)
        t_sent = _now(ts)
        if I[I_HELD] == 0:
            T[T_WAIT] += t_in - T[T_SENT]
            I[C_ANSWERED] += 1
        I[I_HELD] = 0
        T[T_COMPUTE] += t_sent - t_in
        T[T_SENT] = t_sent
        I[I_TX_SIZE] = size
        short = sent != size
        if short:
            I[I_RESULT] = sent
            I[I_ERRNO] = _load_i32(_errno_location()) if sent < 0 else 0
        else:
            I[C_SENT] += size
        # ---- the truth row, while the autopilot works (TruthLog._write_compiled)
        crashed = I[I_CRASHED] != 0 or X[_X_CRASHED] != 0.0
        if I[I_LOG] != 0:
            off = np.float64(I[I_OFF]) if I[I_HAS_OFF] != 0 else np.nan
            _truth_row(block[I[I_ROWS]], n, X, M, F, MOT, bat, eul, lawS, D, speed_loop, crashed, off, t_new)
            I[I_ROWS] += 1
            T[T_OVERLAPPED] += _now(ts) - t_sent
        if short:
            return R_SEND_SHORT
        if crashed and I[I_CRASHED] == 0:
            return R_CRASHED  # CompiledPlant's crash bookkeeping (its reason) is Python's


if JIT_ENABLED:
    import numba

    # without the GIL while it waits on the socket: an autopilot on a thread of this process (the tests) runs
    steady_loop = numba.njit(cache=True, nogil=True)(steady_loop)


class SteadyLoop:
    """``steady_loop`` for one serve_hil: its arrays, and the folding of its state into the Python objects.

    Raises NotImplementedError when the case is not the one it covers (module docstring)."""

    def __init__(self, core: Any, transport: Any, truth_log: Any = None, block_rows: int = 512) -> None:
        if not JIT_ENABLED:
            raise NotImplementedError("numba is off")
        lean, plant = core._lean, core.sim
        if lean is None or getattr(plant, "packed", None) is None or not hasattr(plant, "_sync_truth"):
            raise NotImplementedError("not the lean step on a compiled plant")
        if not hasattr(transport, "client_fd") or not core.config.lockstep:
            raise NotImplementedError("not a lockstep TcpServer")
        if truth_log is not None and (getattr(truth_log, "_packed", None) is None or truth_log.sim is not plant
                                      or truth_log.clock_offset != core.clock_offset_us):
            # (the loop writes this plant's row with this core's clock offset)
            raise NotImplementedError("the truth log is not the compiled one of this plant and core")
        if (not sys.platform.startswith("linux") or sys.byteorder != "little" or struct.calcsize("l") != 8
                or (select.POLLIN, socket.MSG_DONTWAIT, time.CLOCK_MONOTONIC, errno.EINTR) != (
                _POLLIN, _MSG_DONTWAIT, _CLOCK_MONOTONIC, _EINTR)):
            # (pollfd's events/revents read as one little-endian int32, a 64-bit nfds_t and timespec, glibc's or
            # musl's __errno_location)
            raise NotImplementedError("this platform's poll/send/clock constants are not the ones compiled in")
        if core.n_motors > 16:
            raise NotImplementedError("more motors than HIL_ACTUATOR_CONTROLS has controls")
        self.core, self.transport, self.plant, self.lean, self.truth_log = core, transport, plant, lean, truth_log
        cfg = core.config
        self.I = np.zeros(I_SIZE, dtype=np.int64)
        self.T = np.zeros(T_SIZE)
        I = self.I
        I[I_N], I[I_STEP_US], I[I_PHYS_US] = core.n_motors, cfg.step_us, plant.physics_period_us
        I[I_MATCH_TIME] = 1 if cfg.match_time_usec else 0
        I[I_EPOCH] = lean.epoch_us
        P = plant.packed
        I[I_W_DRAWS], I[I_S_DRAWS] = P.w_draws, P.s_draws
        self.pfd = np.zeros(4, dtype=np.int32)  # struct pollfd[2]: the client, the listener
        self.ts = np.zeros(2, dtype=np.int64)
        self.S = np.zeros((len(core._streams), 3), dtype=np.int64)
        self.S[:, 0] = [lean.kinds.get(s.msg_id, -1) for s in core._streams]
        self.keys = np.full((MAX_KEYS, 3), -1, dtype=np.int64)
        self.lastu = np.zeros(core.n_motors)
        self.plan = np.zeros(len(core._streams), dtype=np.int64)
        if truth_log is not None:
            self.block = np.zeros((block_rows, len(truth_log.writer.columns)))
            self.D, self.speed_loop = truth_log._D, truth_log._speed_loop
        else:
            self.block, self.D, self.speed_loop = np.zeros((1, 1)), np.zeros(0), False
        self._rx: Any = None
        self._rx_u8 = np.zeros(0, dtype=np.uint8)
        self._answered = self._stepped = 0
        from .sim_server import FirstThrustClock

        self._first_thrust_clock = FirstThrustClock
        # compile (or load numba's cache) now, not in the first steady step: a call that returns at once
        self.T[T_SLICE_END] = -np.inf
        self.I[I_GATE_FD] = -1
        self.gbuf = np.zeros(64, dtype=np.uint8)
        self.gpfd = np.zeros(4, dtype=np.int32)  # struct pollfd[2]: the gate, the listener
        self._call(np.zeros(0, dtype=np.uint8))

    def _call(self, rx: np.ndarray) -> int:
        lean, plant = self.lean, self.plant
        return int(steady_loop(self.I, self.T, rx, self.pfd, self.ts, self.S, self.keys, self.lastu,
                               float(plant.sim._idle), plant._args, lean.tx, lean.pay, lean.f4, lean.u4, lean.SST,
                               lean.H, self.plan, lean.controls, lean.head, self.block, self.D, self.speed_loop,
                               self.gbuf, self.gpfd))

    def usable(self) -> bool:
        """Whether the state allows the loop now: what ``step_on_answer`` would otherwise take in Python."""
        core, plant = self.core, self.plant
        return (not core.conn.pending_bytes and not core._out and not core._credit and not core.safing
                and core.autopilot_seen and core.actuator_seen and self._wind_clock_known()
                and not any(s.once for s in core._streams) and len(core.conn._last_seq) <= MAX_KEYS
                and _fits(core.statistics.autopilot_clock_offset_us))

    def _wind_clock_known(self) -> bool:
        """The plant's wind clock is fixed, or waits for this core's first thrust (which the loop computes)."""
        start = self.plant._start_us
        if start is None:
            return True
        return isinstance(start, self._first_thrust_clock) and bool(start.cores) and start.cores[0] is self.core

    def run(self, buf: bytearray, t_sent: float, slice_end: float, stop_by: float, t_end_us: int,
            gate: Any = None) -> int:
        """Steps until one needs Python; the reason (R_*). ``buf``: the caller's receive buffer (R_UNTAKEN:
        the answer is in ``buf[:rx_n]``); times on time.monotonic's clock; ``t_end_us``: the simulator time
        to stop at (the duration); ``gate``: the run's CompanionGate, or None."""
        core, plant, lean, I, T = self.core, self.plant, self.lean, self.I, self.T
        if buf is not self._rx:
            self._rx, self._rx_u8 = buf, np.frombuffer(buf, dtype=np.uint8)
        st = core.statistics
        I[I_FD], I[I_LISTENER_FD] = self.transport.client_fd(), self.transport.listener_fd()
        I[I_SEQ] = core.conn.mav.seq
        I[I_ARMED] = 1 if plant.sim._armed else 0
        I[I_LAST_SENSOR_T] = core._last_sensor_time_us
        I[I_FIRST_THRUST] = -1 if st.first_thrust_us is None else st.first_thrust_us
        off = st.autopilot_clock_offset_us
        I[I_HAS_OFF], I[I_OFF] = (0, 0) if off is None else (1, off)
        I[I_T_US], I[I_T0], I[I_T_END] = plant.t_us, plant._t0, t_end_us
        I[I_T0_PENDING] = 0 if plant._start_us is None else 1
        I[I_ROWS], I[I_LOG] = 0, 1 if self.truth_log is not None else 0
        I[I_CRASHED] = 1 if getattr(plant.truth, "crashed", False) else 0
        last_seq = core.conn._last_seq
        keys = self.keys
        for j, ((sysid, compid), seq) in enumerate(last_seq.items()):
            keys[j] = (sysid, compid, seq)
        I[I_N_KEYS] = len(last_seq)
        for j, s in enumerate(core._streams):
            self.S[j, 1], self.S[j, 2] = s.interval_us, s.next_due_us
        T[T_SENT], T[T_SLICE_END], T[T_STOP_BY] = t_sent, slice_end, stop_by
        if gate is None:
            I[I_GATE_FD] = -1
        else:
            I[I_GATE_FD], I[I_GATE_LAG] = gate.sock.fileno(), gate.lag_us
            I[I_GATE_HAS], I[I_GATE_LATEST] = (0, 0) if gate.latest_us is None else (1, gate.latest_us)
            T[T_GATE_DRAINED], T[T_GATE_LAST] = gate._drained_at, gate._last_wall
            T[T_GATE_RELEASE], T[T_GATE_READ], T[T_GATE_WAIT] = gate.release_s, gate.read_s, gate.hold_wait_s
            I[I_GATE_HELD_T], T[T_GATE_HELD_SINCE], T[T_GATE_STEP_RELEASE] = (gate._held_t, gate._held_since,
                                                                              gate.step_release_s)
        T[T_COMPUTE] = T[T_WAIT] = T[T_OVERLAPPED] = T[T_GATE_HOLD_S] = 0.0
        code = R_INTERRUPTED  # what the kernel's state says when a signal handler raises on its way back
        try:
            code = self._call(self._rx_u8)
        finally:  # the steps it took, into the Python objects, even then (its plant already moved on)
            if gate is not None:  # what its reads and holds changed
                gate.bad_datagrams += int(I[C_GATE_BAD])
                gate.holds += int(I[C_GATE_HOLDS])
                gate.hold_s += float(T[T_GATE_HOLD_S])
                if I[I_GATE_HAS]:
                    gate.latest_us = int(I[I_GATE_LATEST])
                gate._drained_at, gate._last_wall = float(T[T_GATE_DRAINED]), float(T[T_GATE_LAST])
                gate.step_releases += int(I[C_GATE_STEP_RELEASES])
                gate._held_t, gate._held_since = int(I[I_GATE_HELD_T]), float(T[T_GATE_HELD_SINCE])
            self._fold(code)
        return code

    def _fold(self, code: int) -> None:
        """The loop's state and counters into the Python objects, as the Python steps would have left them."""
        core, plant, I, T = self.core, self.plant, self.I, self.T
        st, conn, link = core.statistics, core.conn, core.conn.statistics
        steps = int(I[C_STEPS])
        if steps:
            st.steps += steps
            st.actuator_messages += int(I[C_ACTUATORS])
            st.nan_controls += int(I[C_NAN])
            st.clamped_controls += int(I[C_CLAMPED])
            st.disarmed_actuator_messages += int(I[C_DISARMED])
            st.hil_sensor_sent += int(I[C_SENSOR])
            st.hil_gps_sent += int(I[C_GPS])
            st.autopilot_lockstep_flag = True
            if I[I_HAS_OFF]:
                st.autopilot_clock_offset_us = int(I[I_OFF])
            if I[I_FIRST_THRUST] >= 0 and st.first_thrust_us is None:
                st.first_thrust_us = int(I[I_FIRST_THRUST])
            core._last_sensor_time_us = int(I[I_LAST_SENSOR_T])
            u, su, mu = core._u, plant.sim._u, plant._mu
            for k in range(core.n_motors):
                u[k] = float(self.lastu[k])
                su[k] = float(mu[k])
            conn.mav.seq = int(I[I_SEQ])
            link.frames_out += int(I[C_FRAMES_OUT])
            link.bytes_out += int(I[C_BYTES_OUT])
            link.frames_in += int(I[C_FRAMES_IN])
            link.bytes_in += int(I[C_BYTES_IN])
            link.candidates += int(I[C_FRAMES_IN])
            link.crc_bytes += int(I[C_CRC_BYTES])
            link.drops += int(I[C_DROPS])
            _add(link.messages_in, "HIL_ACTUATOR_CONTROLS", I[C_FRAMES_IN])
            out = link.messages_out
            for name, c in (("HIL_SENSOR", I[C_SENSOR]), ("HIL_GPS", I[C_GPS]), ("HIL_STATE_QUATERNION", I[C_HSQ]),
                            ("RAW_RPM", I[C_RPM]), ("ESC_STATUS", I[C_ESC]), ("ODOMETRY", I[C_ODOM])):
                _add(out, name, c)
            last_seq = conn._last_seq
            for sysid, compid, seq in self.keys[:int(I[I_N_KEYS])].tolist():
                last_seq[(sysid, compid)] = seq
            for s, due in zip(core._streams, self.S[:, 2].tolist()):
                s.next_due_us = due
            plant._t_us = int(I[I_T_US])
            if plant._start_us is not None and I[I_T0_PENDING] == 0:  # CompiledPlant.advance's take-off, as it keeps it
                plant._t0, plant._start_us = int(I[I_T0]), None
            plant._sync_truth()
        self._answered = int(I[C_ANSWERED])
        self._stepped = steps
        tstat = self.transport.statistics
        tstat.bytes_received += int(I[C_RECEIVED])
        tstat.bytes_sent += int(I[C_SENT])
        I[C_STEPS:] = 0
        if self.truth_log is not None and I[I_ROWS]:
            self.truth_log.writer.write_rows(self.block[:int(I[I_ROWS])])
            I[I_ROWS] = 0
        tr = self.transport
        if code == R_NOISE:
            plant.ensure_noise(int(I[I_STEP_US]))
        elif code == R_RECV_END:
            tr.fast_recv_failed(int(I[I_RESULT]), int(I[I_ERRNO]))
        elif code == R_SEND_SHORT:
            tr.fast_send_rest(self.lean.tx[:int(I[I_TX_SIZE])].tobytes(), int(I[I_RESULT]), int(I[I_ERRNO]))

    @property
    def rx_n(self) -> int:
        """The bytes of the answer left for Python (R_UNTAKEN)."""
        return int(self.I[I_RX_N])

    @property
    def t_sent(self) -> float:
        return float(self.T[T_SENT])

    def timing(self) -> tuple[float, float, float, int, int]:
        """(compute_s, answer_wait_s, overlapped_s, answered, steps) of the last run: ``answered`` the steps
        whose answer's wait is in answer_wait_s (not those after a hold of the companion gate)."""
        return (float(self.T[T_COMPUTE]), float(self.T[T_WAIT]), float(self.T[T_OVERLAPPED]), self._answered,
                self._stepped)


def _fits(v: int | None) -> bool:
    """None, or an int the loop's int64 state holds (a hostile time_usec near 2**64 makes a clock offset beyond)."""
    return v is None or -2**62 <= v <= 2**62


def _add(d: dict[str, int], name: str, c: Any) -> None:
    if c:
        d[name] = d.get(name, 0) + int(c)

