"""The mock autopilot's steady lockstep as one compiled loop: many HIL steps per call from Python.

``autopilot_server.serve_autopilot``'s general loop runs, per HIL step, a poll,
the simulator's chunk (``HilClient.on_event`` -> ``MockAutopilot.receive_hil``
-> ``autopilot_fast.FastPath.hil``: the ``hil_chunk`` kernel and its Python
fold-back), ``send_out`` (the streams to the companion), the timer and
statustext checks, a second poll, the companion's datagram
(``UdpLink.read_one`` -> ``receive_mavlink`` -> ``FastPath.api``: the
``sp_datagram`` kernel and its fold-back) and ``send_out`` (the
HIL_ACTUATOR_CONTROLS to the simulator). ``steady_loop`` does all of it in
nopython code, the socket calls included (libc ``poll``/``recv``/``send``/
``recvfrom``/``sendto``/``clock_gettime``, bound by name as sim_fast's are, so
numba's disk cache keeps the kernel), step after step, for the offboard
flight (armed, in the air, OFFBOARD, a lockstep companion: ``hil_chunk``'s
state 0), and keeps what the fold-backs would change in arrays, folded into
the Python objects once, when it returns (``AutopilotLoop._fold``). It
returns to Python when:

- an input is not the steady one (``hil_chunk`` / ``sp_datagram`` decline it,
  a stream or the vehicle-time HEARTBEAT the kernel does not pack is due, a
  sender it does not know, a chunk while it waits for the companion, a
  datagram while it waits for the simulator, ...): the bytes, unchanged, go
  to ``receive_hil`` / ``receive_mavlink`` as the general loop would give
  them (``R_UNTAKEN_HIL`` / ``R_UNTAKEN_API``);
- the core's next timer (``get_timer``, computed here as it computes it) is
  reached, 50 ms have passed (``stop`` is Python's), poll waited in vain or
  was interrupted (a signal), both sockets are ready at once (the general
  loop's order is then Python's), a socket reports an error or hang-up, a
  receive fails or ends, a send to the simulator is short.

A datagram from an address other than the link's remote is dropped and
counted in the loop, as ``UdpLink.read_one`` drops it (``foreign_datagrams``).

Every check comes before any change (the kernels' own rule, and the loop's
own checks before the kernels run), so the state folded back is the state
the general loop would have made: tests/test_autopilot_loop.py flies both on
sockets and compares every byte and the statistics. ``QUADLINK_AP_LOOP=0``
(or ``QUADLINK_AP_FAST=0``, ``QUADLINK_NO_JIT=1``) leaves it off.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import struct
import sys
import time
from typing import Any

import numpy as np

from sim.jit import JIT_ENABLED, refresh_cache_on_change

from . import autopilot_fast as apf

__all__ = ["AutopilotLoop", "steady_loop", "make_loop"]

# Why steady_loop returned.
(R_SLICE, R_TIMER, R_TIMEOUT, R_INTERRUPTED, R_POLL_ERR, R_BOTH, R_HIL_EVENT, R_API_EVENT, R_NOTHING, R_RECV_END,
 R_UNTAKEN_HIL, R_UNTAKEN_API, R_SEND_SHORT, R_BUG) = range(14)
_PYTHON_POLLS = frozenset((R_POLL_ERR, R_BOTH, R_HIL_EVENT, R_API_EVENT, R_RECV_END))  # (the general loop then polls)
REASONS = ("slice", "timer", "timeout", "interrupted", "poll_error", "both", "hil_event", "api_event", "nothing",
           "recv_end", "untaken_hil", "untaken_api", "send_short", "bug")

# L (int64): the loop's state (in and out), then, from C_CHUNKS on, the counters it adds (folded, then zeroed)
(L_HFD, L_UFD, L_PHASE, L_SLICE_END, L_NEXT_HB, L_IDLE_T, L_IDLE_IV, L_LAST_CYCLE, L_WAIT_START, L_WAIT_DEADLINE,
 L_WAIT_US, L_CAP, L_T, L_STEP_T, L_BT, L_NOW, L_PENDING_HOST, L_RX_N, L_RESULT, L_ERRNO, L_SEND_N, L_N_HKEYS,
 L_N_AKEYS, L_ODO_N, L_SP_T, L_KF_SET, L_LB_N, L_TIMER_NOW,
 C_CHUNKS, C_SPS, C_HIL_RECV, C_HIL_BYTES, C_HIL_CRC, C_HIL_DROPS, C_TX_BYTES, C_UDP_OUT, C_UDP_DROPPED,
 C_API_RECV, C_API_BYTES, C_API_CRC, C_API_DROPS, C_SAT, C_HAC_BYTES, C_TCP_OUT, C_WAIT_TOTAL, C_WAIT_MAX,
 C_FOREIGN, C_FOREIGN_BYTES, C_KIND) = range(49)
L_SIZE = C_KIND + 9  # C_KIND + k: the steps that sent a stream of kind k (autopilot_fast.K_*)
F_MAH, F_BAT_A = 0, 1  # F (float64): the battery's integral and current
MAX_KEYS = 8
Q_COLS = 14  # a truth sample: T, position (3), velocity (3), quaternion (4), rates (3)

from .libc_kernel import AF_INET as _AF_INET
from .libc_kernel import CLOCK_MONOTONIC as _CLOCK_MONOTONIC
from .libc_kernel import EAGAIN as _EAGAIN
from .libc_kernel import EINTR as _EINTR
from .libc_kernel import MSG_DONTWAIT as _MSG_DONTWAIT
from .libc_kernel import POLLIN as _POLLIN

_RECV = 65536

if JIT_ENABLED:
    from .battery_kernel import consumed_mah
    from .wire_kernel import get_uint

    refresh_cache_on_change(__file__, ("bridge/mavlink/autopilot_fast.py", "bridge/mavlink/wire_kernel.py",
                                       "bridge/mavlink/battery_kernel.py",
                                       "bridge/mavlink/libc_kernel.py",
                                       "controllers/px4_mixer_kernel.py", "sim/exact_math.py"))
    from .libc_kernel import clock_gettime as _clock_gettime
    from .libc_kernel import errno_location as _errno_location
    from .libc_kernel import load_i32 as _load_i32
    from .libc_kernel import poll as _poll
    from .libc_kernel import recv as _recv
    from .libc_kernel import recvfrom as _recvfrom
    from .libc_kernel import send as _send
    from .libc_kernel import sendto as _sendto

    _hil_chunk, _sp_datagram = apf.hil_chunk, apf.sp_datagram


def _now_us(ts):
    """CLOCK_MONOTONIC in integer microseconds (time.monotonic_ns() // 1000)."""
    _clock_gettime(_CLOCK_MONOTONIC, ts.ctypes.data)
    return (ts[0] * 1_000_000_000 + ts[1]) // 1000


def _timer(L):
    """MockAutopilot.get_timer in the loop's states (no truth pending, no gate, connected, a cycle seen)."""
    t = L[L_NEXT_HB]
    waiting = L[L_PHASE] == 1
    if waiting and L[L_WAIT_DEADLINE] < t:
        t = L[L_WAIT_DEADLINE]
    idle = L[L_IDLE_T]
    if not waiting and idle - L[L_LAST_CYCLE] >= 2 * L[L_IDLE_IV] and idle < t:
        t = idle
    return t


def _find(keys, n, a, b):
    for j in range(n):
        if keys[j, 0] == a and keys[j, 1] == b:
            return j
    return -1


def steady_loop(L, F, I, W, S, est16, u, tx, otail, f4, u4, sc, J, C, M, tx2, rxh, rxu, pfd, ts, addr, raddr,
                alen, hkeys, akeys, ring, Q, lb):
    """Steady lockstep steps until one needs Python (module docstring); the reason (R_*)."""
    hfd = L[L_HFD]
    ufd = L[L_UFD]
    pfd[0] = ufd  # (the poller's order: the API link registered first)
    pfd[2] = hfd
    ns = I[apf.I_NS]
    while True:
        now = _now_us(ts)
        if now >= L[L_SLICE_END]:
            return R_SLICE
        timer = _timer(L)
        wait_us = L[L_SLICE_END] - now
        if timer - now < wait_us:
            wait_us = timer - now
        if wait_us < 0:
            wait_us = 0
        pfd[1] = _POLLIN
        pfd[3] = _POLLIN
        r = _poll(pfd.ctypes.data, 2, np.int32((wait_us + 999) // 1000))
        if r < 0:
            L[L_ERRNO] = _load_i32(_errno_location())
            return R_INTERRUPTED if L[L_ERRNO] == _EINTR else R_POLL_ERR
        if r == 0:
            return R_TIMEOUT
        ev_u = pfd[1] >> 16
        ev_h = pfd[3] >> 16
        if ev_u != 0 and ev_h != 0:
            return R_BOTH
        if ev_h != 0:
            if ev_h != _POLLIN:
                return R_HIL_EVENT  # an error, a hang-up: HilClient.on_event's
            got = _recv(hfd, rxh.ctypes.data, rxh.size, 0)
            if got < 0:
                e = _load_i32(_errno_location())
                if e == _EAGAIN or e == _EINTR:
                    return R_NOTHING
                L[L_RESULT], L[L_ERRNO] = got, e
                return R_RECV_END
            if got == 0:
                L[L_RESULT], L[L_ERRNO] = 0, 0
                return R_RECV_END
            L[C_HIL_RECV] += got  # (HilClient.bytes_in: counted before the core sees it)
            L[L_RX_N] = got
            now = _now_us(ts)
            # ---- the steady chunk? (every check before a change)
            if L[L_PHASE] != 0 or got < 12:
                return R_UNTAKEN_HIL
            kh = _find(hkeys, L[L_N_HKEYS], rxh[5], rxh[6])
            if kh < 0:
                return R_UNTAKEN_HIL
            # the streams due must be the kernel's (else it stops after the estimate: Python's _emit_streams)
            T_peek = np.int64(get_uint(rxh, 10, np.int64(rxh[1]), 0, 8))
            t_peek = T_peek + I[apf.I_OFFSET]
            nh = I[apf.I_NEXT_HB]
            if nh < 0 or t_peek >= nh:
                return R_UNTAKEN_HIL
            odo_due = False
            for row in range(ns):
                if S[row, 3] != 0:
                    return R_UNTAKEN_HIL
                if S[row, 0] != 0 and t_peek >= S[row, 1]:
                    if S[row, 2] == apf.K_NONE:
                        return R_UNTAKEN_HIL
                    if S[row, 2] == apf.K_ODO:
                        odo_due = True
            if not odo_due:
                return R_UNTAKEN_HIL
            I[apf.I_SYS] = hkeys[kh, 0]
            I[apf.I_COMP] = hkeys[kh, 1]
            I[apf.I_LAST_SEQ] = hkeys[kh, 2]
            res = _hil_chunk(rxh, got, I, W, S, est16, u, tx, otail, f4, u4, sc)
            if res == apf.R_DECLINED:
                return R_UNTAKEN_HIL
            if res != apf.R_PACKED:
                return R_BUG  # (cannot be: the streams were checked above)
            # ---- the chunk's changes (FastPath.hil's fold-back, kept here)
            T = I[apf.O_T]
            hkeys[kh, 2] = I[apf.O_SEQ]
            I[apf.I_LAST_HIL_T] = T
            I[apf.I_Q_LAST_T] = T
            if I[apf.O_KF_SET] != 0:
                I[apf.I_KF_T] = T
                I[apf.I_HAS_KF] = 1
            L[L_KF_SET] = I[apf.O_KF_SET]
            L[L_NOW] = now
            I[apf.I_LINK_SEQ] = I[apf.O_LINK_SEQ]
            L[C_CHUNKS] += 1
            L[C_HIL_BYTES] += got
            L[C_HIL_CRC] += I[apf.O_CRC_BYTES]
            L[C_HIL_DROPS] += I[apf.O_DROPS]
            j = L[C_CHUNKS] & 1
            Q[j, 0] = T
            for k in range(3):
                Q[j, 1 + k] = W[apf.W_OP + k]
                Q[j, 4 + k] = W[apf.W_OV + k]
                Q[j, 11 + k] = W[apf.W_RATES + k]
            for k in range(4):
                Q[j, 7 + k] = W[apf.W_Q + k]
            for k in range(got):  # (the last chunk's HIL_SENSOR and ESC_STATUS: ap._last_sensor, ap._esc)
                lb[k] = rxh[k]
            L[L_LB_N] = got
            t = T + I[apf.I_OFFSET]
            L[L_T] = t
            L[L_STEP_T] = T
            L[L_LAST_CYCLE] = now
            L[L_PENDING_HOST] = now
            mask = I[apf.O_MASK]
            for k in range(9):
                if (mask >> k) & 1:
                    L[C_KIND + k] += 1
            if (mask >> apf.K_ODO) & 1:
                ring[L[L_ODO_N] & 63] = t
                L[L_ODO_N] += 1
            n_tx = I[apf.O_TX_N]
            L[C_TX_BYTES] += n_tx
            # the wait for the companion (FastPath.hil, state 0)
            L[L_PHASE] = 1
            L[L_WAIT_START] = now
            L[L_WAIT_DEADLINE] = now + L[L_WAIT_US]
            J[apf.J_WANT] = t
            J[apf.J_STEP_T] = T
            # send_out: the streams, one datagram (UdpLink.send)
            if n_tx > 0:
                sent = _sendto(ufd, tx.ctypes.data, n_tx, 0, raddr.ctypes.data, 16)
                if sent >= 0:
                    L[C_UDP_OUT] += sent
                else:
                    L[C_UDP_DROPPED] += n_tx
        else:
            if ev_u != _POLLIN:
                return R_API_EVENT
            alen[0] = 16
            got = _recvfrom(ufd, rxu.ctypes.data, rxu.size, 0, addr.ctypes.data, alen.ctypes.data)
            if got < 0:
                return R_NOTHING  # (EAGAIN, or ICMP's port unreachable: read_one's None)
            same = alen[0] >= 8 and addr[0] == _AF_INET and addr[1] == 0
            for k in range(2, 8):
                if addr[k] != raddr[k]:
                    same = False
            if not same:  # UdpLink.read_one's drop (a flood costs the loop a receive each, not a return)
                L[C_FOREIGN] += 1
                L[C_FOREIGN_BYTES] += got
            else:
                L[C_API_RECV] += got
                L[L_RX_N] = got
                now = _now_us(ts)
                # ---- the steady setpoint?
                if L[L_PHASE] != 1 or got < 12 or (L[L_CAP] != 0 and got > L[L_CAP]):
                    return R_UNTAKEN_API
                ka = _find(akeys, L[L_N_AKEYS], rxu[5], rxu[6])
                if ka < 0:
                    return R_UNTAKEN_API
                J[apf.J_SYS] = akeys[ka, 0]
                J[apf.J_COMP] = akeys[ka, 1]
                J[apf.J_LAST_SEQ] = akeys[ka, 2]
                size = _sp_datagram(rxu, got, J, C, M, u, tx2, f4, u4)
                if size == 0:
                    return R_UNTAKEN_API
                # ---- its changes (FastPath.api's fold-back, kept here)
                akeys[ka, 2] = J[apf.P_SEQ]
                L[L_NOW] = now
                L[C_SPS] += 1
                L[C_API_BYTES] += got
                L[C_API_CRC] += J[apf.P_CRC_BYTES]
                L[C_API_DROPS] += J[apf.P_DROPS]
                L[C_SAT] += J[apf.P_SAT]
                t = L[L_T]
                L[L_SP_T] = t
                I[apf.I_SP_LAST_T] = t
                waited = now - L[L_WAIT_START]
                L[C_WAIT_TOTAL] += waited
                if waited > L[C_WAIT_MAX]:
                    L[C_WAIT_MAX] = waited
                L[L_PHASE] = 0
                L[C_HAC_BYTES] += size
                hs = (J[apf.J_HIL_SEQ] + 1) & 0xFF
                J[apf.J_HIL_SEQ] = hs
                I[apf.I_HIL_SEQ] = hs
                F[F_MAH] = consumed_mah(F[F_MAH], F[F_BAT_A], t, L[L_BT])
                L[L_BT] = t
                # send_out: HIL_ACTUATOR_CONTROLS to the simulator (HilClient.send: nothing queued)
                sent = _send(hfd, tx2.ctypes.data, size, _MSG_DONTWAIT)
                if sent != size:
                    L[L_SEND_N] = size
                    L[L_RESULT] = sent
                    L[L_ERRNO] = _load_i32(_errno_location()) if sent < 0 else 0
                    return R_SEND_SHORT
                L[C_TCP_OUT] += size
        # the general loop's timer check after the event
        now = _now_us(ts)
        if now >= _timer(L):
            L[L_TIMER_NOW] = now
            return R_TIMER


if JIT_ENABLED:
    import numba

    _now_us = numba.njit(cache=True)(_now_us)
    _timer = numba.njit(cache=True)(_timer)
    _find = numba.njit(cache=True)(_find)
    # without the GIL while it waits: the peers of an in-process test (threads) run meanwhile
    steady_loop = numba.njit(cache=True, nogil=True)(steady_loop)


def _sockaddr(host: str, port: int) -> np.ndarray:
    """struct sockaddr_in of (host, port), as recvfrom fills it (family in host order, port and address in
    network order, zero padding)."""
    b = struct.pack("<H", _AF_INET) + struct.pack("!H", port) + socket.inet_aton(host) + bytes(8)
    return np.frombuffer(b, np.uint8).copy()


def _loop_off() -> bool:
    v = os.environ.get("QUADLINK_AP_LOOP", "1").strip().lower()
    return v in ("0", "false", "no", "off")


def make_loop(core: Any, hil_link: Any, api: list) -> "AutopilotLoop | None":
    """The compiled loop for this serve_autopilot when it applies (the core has autopilot_fast's step, one API
    link on a TCP HIL link, Linux's constants), compiled or loaded now; else None."""
    if not JIT_ENABLED or _loop_off() or getattr(core, "_steady", None) is None or len(api) != 1:
        return None
    if not hil_link.tcp:
        return None
    if (not sys.platform.startswith("linux") or sys.byteorder != "little" or struct.calcsize("l") != 8
            or (select.POLLIN, socket.MSG_DONTWAIT, time.CLOCK_MONOTONIC, errno.EINTR, errno.EAGAIN) != (
            _POLLIN, _MSG_DONTWAIT, _CLOCK_MONOTONIC, _EINTR, _EAGAIN)):
        return None
    try:
        return AutopilotLoop(core, hil_link, api[0])
    except Exception:  # noqa: BLE001 - a loop that does not build: the general loop serves, with the same results
        return None


class AutopilotLoop:
    """``steady_loop`` for one serve_autopilot: its arrays, when it may run (``usable``), the folding of its
    state into the Python objects (``_fold``) and the hand-over of what it returns (``run``)."""

    def __init__(self, core: Any, hil_link: Any, link: Any) -> None:
        self.core, self.hil_link, self.link = core, hil_link, link
        self.fp = core._steady
        self.L = np.zeros(L_SIZE, np.int64)
        self.F = np.zeros(2)
        self.rxh = np.zeros(_RECV, np.uint8)
        self.rxu = np.zeros(_RECV, np.uint8)
        self.pfd = np.zeros(4, np.int32)  # struct pollfd[2]: the API link, the simulator
        self.ts = np.zeros(2, np.int64)
        self.addr = np.zeros(16, np.uint8)
        self.raddr = _sockaddr(*link.remote)
        self.alen = np.zeros(1, np.uint32)
        self.hkeys = np.zeros((MAX_KEYS, 3), np.int64)
        self.akeys = np.zeros((MAX_KEYS, 3), np.int64)
        self.ring = np.zeros(64, np.int64)
        self.Q = np.zeros((2, Q_COLS))
        self.lb = np.zeros(_RECV, np.uint8)
        self.calls = 0
        self.steps = 0
        self.off = False
        self.last = -1
        self.reasons = [0] * len(REASONS)
        self.foreign = 0  # datagrams from other addresses than the link's remote it dropped
        # compile (or load numba's cache) now: a call that returns at once (its slice already over)
        fp = self.fp
        self.L[L_SLICE_END] = -1
        self._call(fp.ap.estimator._est16, fp.ap._u, np.zeros(64))

    def _call(self, est16: Any, u: Any, M: Any) -> int:
        fp = self.fp
        return int(steady_loop(self.L, self.F, fp.I, fp.W, fp.S, est16, u, fp.tx, fp.otail, fp.f4, fp.u4, fp.sc,
                               fp.J, fp.C, M, fp.tx2, self.rxh, self.rxu, self.pfd, self.ts, self.addr, self.raddr,
                               self.alen, self.hkeys, self.akeys, self.ring, self.Q, self.lb))

    def summary(self) -> str:
        """What the loop did (for the program's log)."""
        why = ", ".join(f"{n} {c}" for n, c in zip(REASONS, self.reasons) if c)
        return f"compiled steady loop: {self.steps} steps in {self.calls} calls ({why})"

    # ------------------------------------------------------------------ when
    def usable(self) -> bool:
        """The offboard flight between two steps, as FastPath.hil (state 0) and FastPath.api take it, on links
        with nothing queued: what the loop's steps would otherwise be."""
        ap, hl, ln = self.core, self.hil_link, self.link
        if (self.off or hl.sock is None or not hl.connected or hl._connecting or hl._out or hl._mask != 1 or hl.fd < 0
                or ap._wait_T is not None or ap._pending_T is not None or not ap._hil_connected or ap.failsafe
                or ap._landed_since is not None or ap._api_silent or not ap._gate_open or ap._wait_gate
                or ap._home_enu is None or not ap._odom_per_step or not ap._truth_per_step
                or ap._hil_step_us is None or ap._last_hil_t < 0 or ap._last_odom_t != ap._last_hil_t
                or ap._last_cycle_host_us is None
                or ap._sp_stream_start is None or not ap.armed or ap.landed or ap.mode != "OFFBOARD"
                or ap._sp_last_t is None or ap._hil_out):
            return False
        lk = ap.links[0]
        if not lk.lockstep_peer or lk.out or lk.param_queue:
            return False
        hil, est, e = ap.hil, ap.estimator, ap.estimate
        q = est._queue
        nq = len(q)
        od = est._odom
        if (hil._buf or hil._events or hil._lean is None or (od and max(od) > ap._last_hil_t)
                or est._odom_origin is None or est._geo is None or e is not est.estimate
                or not (e.attitude_valid and e.position_valid) or e.position_m.base is not est._est16
                or not 0 < nq <= 2 or (nq == 2 and q[0].t_us > q[1].t_us)):
            return False
        conn = lk.conn
        fc = ap.flight
        mixer, mk = fc._mixer, fc._mix_k
        if (conn._events or conn._buf or conn._lean is None or mixer is None or mk is None or mk[0] is not mixer
                or mk[1] is None or type(mixer).mix_with_status is not mk[2]
                or not (fc._pid is None or fc._pid_finite) or self.fp._apm._MIXER_KERNEL is None):
            return False
        return len(hil._last_seq) <= MAX_KEYS and len(conn._last_seq) <= MAX_KEYS

    # ------------------------------------------------------------------ the run
    def _prepare(self, now_us: int) -> tuple:
        """The kernels' inputs from the Python objects (FastPath.hil's and FastPath.api's, for state 0)."""
        fp, ap = self.fp, self.core
        ln = ap.links[0]
        if fp.dirty or ln.plan is not fp._plan:
            if not fp._sync_plan(ln):
                return ()
        est = ap.estimator
        W = fp.W
        geo = est._geo
        if geo is not fp._geo:
            apf._PUT5(W, 8 * apf.W_LON0, geo._lon0, geo._lat0, geo._alt0, geo._r_lon, geo._r_lat)
            W[apf.W_L] = est.config.dequantize_gain
            fp._geo = geo
        o = est._odom_origin
        if o is not fp._origin:
            apf._PUT3(W, 8 * apf.W_O0, *o)
            fp._origin = o
        kf = est._kf
        has_kf = kf is not None
        if kf is not fp._kf and has_kf:
            apf._PUT9(W, 8 * apf.W_KP, *kf[1], *kf[2], *kf[3])
        fp._kf = kf
        home = ap._home_enu
        if home is not fp._home:
            W[apf.W_HOME_Z] = home[2]
            fp._home = home
        lim = ap._limits
        if fp._limits_dirty:
            apf._PUT3(W, 8 * apf.W_MAX_CLIMB, lim.max_climb, lim.xy_vel_max, lim.low_throttle)
            fp._limits_dirty = False
        hil = ap.hil
        mav = ln.conn.mav
        cfg = ap.config
        try:
            apf._PUT_I(fp.I, 0, 0, 0, -1, ap._last_hil_t, ap._truth_due_T, ap._hil_offset_us, est._queue[-1].t_us,
                       ap._sp_last_t, lim.of_loss_us, -1 if ap._next_vehicle_heartbeat_us is None else
                       ap._next_vehicle_heartbeat_us, kf[0] if has_kf else -1, 1 if has_kf else 0, mav.seq,
                       mav.srcSystem, mav.srcComponent, len(fp._plan), 0, hil.mav.seq)
            apf._PUT_J(fp.J, 0, 0, 0, -1, cfg.system_id, cfg.component_id, ap.t_us, ap._step_T, hil.mav.seq, 1, 1)
        except struct.error:  # a value beyond int64: not a step the loop takes
            return ()
        hk = list(hil._last_seq.items())
        for j, ((a, b), s) in enumerate(hk):
            self.hkeys[j] = (a, b, s)
        trusted = ap._trusted_ids
        ak = [(k, s) for k, s in ln.conn._last_seq.items() if k[0] != 0 and not (trusted and k[0] not in trusted)]
        for j, ((a, b), s) in enumerate(ak):
            self.akeys[j] = (a, b, s)
        # host times and intervals the loop adds in int64 (now + wait, 2 * idle interval): beyond 2**62 (a
        # configuration's "forever") the general loop's Python ints keep them
        big = 1 << 62
        if (cfg.companion_wait_us >= big or cfg.idle_status_interval_us >= big or (cfg.max_datagram_bytes or 0) >= big
                or not (-big < ap._next_heartbeat_us < big) or not (-big < ap._next_idle_status_us < big)
                or not (-big < ap._last_cycle_host_us < big) or not (-big < now_us < big)):
            return ()
        try:
            L = self.L
            L[L_HFD], L[L_UFD], L[L_PHASE] = self.hil_link.fd, self.link.fd, 0
            L[L_SLICE_END] = now_us + 50_000
            L[L_NEXT_HB], L[L_IDLE_T], L[L_IDLE_IV] = (ap._next_heartbeat_us, ap._next_idle_status_us,
                                                       cfg.idle_status_interval_us)
            L[L_LAST_CYCLE], L[L_WAIT_US], L[L_CAP] = ap._last_cycle_host_us, cfg.companion_wait_us, \
                cfg.max_datagram_bytes or 0
            L[L_T], L[L_STEP_T] = ap.t_us, ap._step_T
            bt = ap._battery_t_us
            L[L_BT] = -1 if bt is None else bt
            L[L_N_HKEYS], L[L_N_AKEYS] = len(hk), len(ak)
            L[L_ODO_N] = 0
            self.F[F_MAH], self.F[F_BAT_A] = ap._battery_mah, ap._battery_a
        except OverflowError:  # a value beyond int64 (guarded above; this is the backstop)
            return ()
        fc = ap.flight
        return hk, ak, fc._mix_k[1]

    def run(self, receive_hil: Any, receive_api: Any, send_out: Any, clock_ns: Any) -> bool:
        """Steps until one needs Python, then what the general loop does with the event that ended them: the
        untaken bytes to the core and send_out, a short send queued. True when the general loop's poll is to
        follow (events the loop leaves to it: both sockets ready, an error or hang-up); the reason is in
        ``last``."""
        ap = self.core
        prep = self._prepare(clock_ns() // 1000)
        if not prep:
            self.off = True  # (a plan the kernel cannot hold: not this run's loop)
            return True
        hk, ak, M = prep
        code = R_INTERRUPTED  # (a signal handler that raises on the way back)
        try:
            code = self._call(ap.estimator._est16, ap._u, M)
        finally:
            self._fold(hk, ak)
        self.calls += 1
        self.reasons[code] += 1
        L = self.L
        if code == R_UNTAKEN_HIL:
            receive_hil(self.rxh[:int(L[L_RX_N])].tobytes(), clock_ns() // 1000)
            send_out()
        elif code == R_UNTAKEN_API:
            receive_api(self.rxu[:int(L[L_RX_N])].tobytes(), clock_ns() // 1000, self.link.index)
            send_out()
        elif code == R_SEND_SHORT:
            self._send_rest(self.fp.tx2[:int(L[L_SEND_N])].tobytes(), int(L[L_RESULT]), int(L[L_ERRNO]))
        elif code == R_BUG:
            raise RuntimeError("autopilot_loop: the kernel stopped for streams the loop found it packs")
        self.last = code
        return code in _PYTHON_POLLS

    def _send_rest(self, data: bytes, sent: int, err: int) -> None:
        """HilClient.send's outcome for a send that gave ``sent`` (or -1 with errno ``err``)."""
        hl = self.hil_link
        if sent < 0:
            if err in (errno.EAGAIN, errno.EINTR):
                sent = 0
            else:
                hl._out += data  # kept, as _flush keeps it (the loss shows as a read error or end of stream)
                return
        hl.bytes_out += sent
        if sent < len(data):
            hl._out += data[sent:]
            hl._watch(1 | 4)  # POLLIN | POLLOUT

    def _fold(self, hk: list, ak: list) -> None:
        """The loop's state and counters into the Python objects, as FastPath.hil / FastPath.api would have
        left them step after step."""
        L, I, fp, ap = self.L, self.fp.I, self.fp, self.core
        ch, sps = int(L[C_CHUNKS]), int(L[C_SPS])
        ln = ap.links[0]
        hil = ap.hil
        ast = ap.statistics
        if ch:
            fp.taken_hil += ch
            fp.taken_by_state[0] += ch
            st = hil.statistics
            st.bytes_in += int(L[C_HIL_BYTES])
            st.candidates += 4 * ch
            st.crc_bytes += int(L[C_HIL_CRC])
            st.frames_in += 4 * ch
            mi = st.messages_in
            for name in ("HIL_SENSOR", "HIL_STATE_QUATERNION", "ESC_STATUS", "ODOMETRY"):
                mi[name] = mi.get(name, 0) + ch
            st.drops += int(L[C_HIL_DROPS])
            ls = hil._last_seq
            for j, (key, _s) in enumerate(hk):
                ls[key] = int(self.hkeys[j, 2])
            T = int(I[apf.O_T])
            ast.hil_sensor_in += ch
            ap._last_hil_t = T
            data = self.lb[:int(L[L_LB_N])].tobytes()
            ap._last_sensor = apf._fields(apf._UNPACK_SENSOR, data, int(I[apf.O_SENSOR_OFF]),
                                          int(I[apf.O_SENSOR_LEN]))
            ap._pending_host_us = int(L[L_PENDING_HOST])
            est = ap.estimator
            W = fp.W
            if L[L_KF_SET]:
                est._kf = fp._kf = (T, apf._GET3(W, 8 * apf.W_FP), apf._GET3(W, 8 * apf.W_FV),
                                    apf._GET3(W, 8 * apf.W_FA))
            q = est._queue
            Q = self.Q
            for c in range(max(0, ch - 2) + 1, ch + 1):
                row = Q[c & 1].tolist()
                Tq = int(row[0])
                q.append(fp._sample(Tq, tuple(row[1:4]), tuple(row[4:7]), tuple(row[7:11]), tuple(row[11:14])))
                while len(q) > 2 and q[1].t_us <= Tq:
                    q.popleft()
            ap._last_truth_t = T
            ap._esc = apf._fields(apf._UNPACK_ESC, data, int(I[apf.O_ESC_OFF]), int(I[apf.O_ESC_LEN]))
            ap._last_odom_t = T
            t = int(L[L_T])
            ap.t_us = t
            ast.cycles += ch
            ap._last_cycle_host_us = int(L[L_LAST_CYCLE])
            ap.estimate.t_us = t
            ap._step_T = T
            S = fp.S
            cst = ln.conn.statistics
            mo = cst.messages_out
            k = 0
            for row, stream, kind in fp._rows:
                c = int(L[C_KIND + kind])
                if c:
                    stream.next_due_us = int(S[row, 1])
                    k += c
                    name = apf._KIND_NAME[kind]
                    mo[name] = mo.get(name, 0) + c
            cst.frames_out += k
            cst.bytes_out += int(L[C_TX_BYTES])
            ln.conn.mav.seq = int(I[apf.I_LINK_SEQ])
            n_odo = int(L[L_ODO_N])
            ro = ln.recent_odometry
            for c in range(max(0, n_odo - 64), n_odo):
                ro.append(int(self.ring[c & 63]))
            ast.companion_waits += ch
            if L[L_PHASE] == 1:
                ap._wait_T = T
                ap._wait_start_us = int(L[L_WAIT_START])
                ap._wait_deadline_us = ap._wait_start_us + ap.config.companion_wait_us  # (FastPath.hil's, in ints)
        if sps:
            fp.taken_api += sps
            conn = ln.conn
            st = conn.statistics
            st.bytes_in += int(L[C_API_BYTES])
            st.candidates += sps
            st.crc_bytes += int(L[C_API_CRC])
            st.frames_in += sps
            mi = st.messages_in
            mi["SET_ACTUATOR_CONTROL_TARGET"] = mi.get("SET_ACTUATOR_CONTROL_TARGET", 0) + sps
            st.drops += int(L[C_API_DROPS])
            ls = conn._last_seq
            for j, (key, _s) in enumerate(ak):
                ls[key] = int(self.akeys[j, 2])
            ast.setpoints_in += sps
            t = int(L[L_SP_T])
            ap._sp_last_t = t
            ap._sp_link = ln.index
            sp = ap._setpoint
            sp.kind = "actuator"
            controls = apf._GET4(fp.C, 0)
            sp.controls = controls
            sp.stamp_us = t
            ln.lockstep_peer = True
            ast.companion_matched += sps
            ast.companion_wait_total_us += int(L[C_WAIT_TOTAL])
            if int(L[C_WAIT_MAX]) > ast.companion_wait_max_us:
                ast.companion_wait_max_us = int(L[C_WAIT_MAX])
            if L[L_PHASE] == 0:
                ap._wait_T = None
            ap._wait_gate = False
            ast.mixer_saturations += int(L[C_SAT])
            ap._controls = controls
            hst = hil.statistics
            hst.frames_out += sps
            hst.bytes_out += int(L[C_HAC_BYTES])
            hmo = hst.messages_out
            hmo["HIL_ACTUATOR_CONTROLS"] = hmo.get("HIL_ACTUATOR_CONTROLS", 0) + sps
            hil.mav.seq = int(fp.J[apf.J_HIL_SEQ])
            ast.actuator_out += sps
            ap._battery_mah = float(self.F[F_MAH])
            ap._battery_t_us = int(L[L_BT])
        if ch or sps:
            ap._host_us = int(L[L_NOW])
            self.steps += ch
        hl, lk = self.hil_link, self.link
        hl.bytes_in += int(L[C_HIL_RECV])
        hl.bytes_out += int(L[C_TCP_OUT])
        if L[C_API_RECV]:
            lk.peer = lk.remote
            lk.bytes_in += int(L[C_API_RECV])
        lk.bytes_out += int(L[C_UDP_OUT])
        lk.dropped += int(L[C_UDP_DROPPED])
        lk.foreign_datagrams += int(L[C_FOREIGN])
        self.foreign += int(L[C_FOREIGN])
        lk.foreign_bytes += int(L[C_FOREIGN_BYTES])
        L[C_CHUNKS:] = 0
