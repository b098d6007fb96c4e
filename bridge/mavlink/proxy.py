"""``quadlink proxy``: a faulty network between two MAVLink ends, on loopback.

    quadlink proxy SCENARIO --link offboard_link --listen udp://127.0.0.1:14540 --forward udp://127.0.0.1:14600
    quadlink proxy SCENARIO --link hil_link --listen tcp://127.0.0.1:4560 --forward tcp://127.0.0.1:4600

How it works. The scenario's ``faults.<link>`` block (``bridge.faults``)
is applied by a ``LinkFaults`` model to everything the proxy carries; the
proxy itself is a thin selector loop and knows nothing of the faults.

- **UDP** (offboard and GCS links): the *vehicle side* (PX4 or the mock
  autopilot, which sends to 14540 + N) sends to ``--listen``; each datagram
  goes on to ``--forward`` (the companion, which answers whoever spoke, here
  the proxy's own socket) and each answer goes back to the address the
  vehicle side last sent from. One unit = one datagram.
- **TCP** (HIL link): the autopilot connects to ``--listen`` as it would to
  the simulator; the proxy then connects to the simulator at ``--forward``
  and carries both byte streams. A TCP link cannot lose bytes, so the
  streams are cut on MAVLink frame boundaries (``MavlinkFramer``, byte
  exact) and the faults act on whole frames: delay, jitter and the outage
  hold them; loss, corruption, duplication and reordering apply to every
  frame except the lockstep pair HIL_SENSOR and HIL_ACTUATOR_CONTROLS, whose
  loss would stop PX4 and the simulator for good (neither resends). One
  autopilot at a time; when either end closes, both connections close and
  the next autopilot is accepted.

Clocks (``LinkFaults``): the outage is on the vehicle clock read from the
traffic; UDP delays are on it too (a 20 ms delay is 20 ms of vehicle time,
however fast the run goes), TCP delays and holds on the host's monotonic
clock (a lockstep HIL link's vehicle clock stops while its frames wait). The proxy also taps
the vehicle side's HEARTBEATs and STATUSTEXTs (read before any fault is
applied, so an outage hides nothing from it): the autopilot's mode, armed
state and failsafe changes, with the vehicle time, go into the statistics
(``events``).

Loopback only: ``--listen``/``--forward`` hosts must be 127.0.0.1 or
localhost. Bounded: the loop wakes at least every 50 ms, queues are bounded
(``--max-queued``), SIGINT/SIGTERM end it cleanly (exit 0), every socket is
closed, and ``--stats PATH`` writes the statistics JSON at the end (and
every second while running, so a killed proxy leaves them too).
"""

from __future__ import annotations

import argparse
import json
import selectors
import signal
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from bridge.faults import LINKS, LinkFaultConfig, LinkFaults, MavlinkFramer, frame_message_id

from .transport import Endpoint, parse_endpoint

__all__ = ["UdpProxy", "TcpProxy", "VehicleTap", "DIRECTIONS", "PROTECTED_HIL_IDS", "add_arguments",
           "run_from_args", "cli_main"]

_RECV = 65536
_POLL_S = 0.05
PROTECTED_HIL_IDS = frozenset((107, 93))  # HIL_SENSOR, HIL_ACTUATOR_CONTROLS: the lockstep pair
# The two directions of each link, named for where the units go (the vehicle side first).
DIRECTIONS: dict[str, tuple[str, str]] = {
    "hil_link": ("simulator_to_autopilot", "autopilot_to_simulator"),
    "offboard_link": ("autopilot_to_companion", "companion_to_autopilot"),
    "gcs_link": ("autopilot_to_gcs", "gcs_to_autopilot"),
}
_LOOPBACK = ("127.0.0.1", "localhost")


def _now_us() -> int:
    return time.monotonic_ns() // 1000


# ----------------------------------------------------------------------------- the tap
_PX4_MODES = {(1, 0): "MANUAL", (2, 0): "ALTCTL", (3, 0): "POSCTL", (4, 2): "TAKEOFF", (4, 3): "HOLD",
              (4, 4): "MISSION", (4, 5): "RTL", (4, 6): "LAND", (6, 0): "OFFBOARD", (8, 0): "STABILIZED"}
_MAV_STATE_CRITICAL, _MAV_STATE_EMERGENCY = 5, 6
_MAV_TYPE_GCS, _MAV_AUTOPILOT_INVALID = 6, 8


def _frames(data: bytes) -> list[tuple[int, int, bytes]]:
    """(message id, source system, payload) of each whole frame in a datagram (a peek; no CRC check)."""
    out = []
    i, n = 0, len(data)
    while i < n:
        c = data[i]
        if c == 0xFD and i + 10 <= n:
            ln = data[i + 1]
            flen = 12 + ln + (13 if data[i + 2] & 1 else 0)
            mid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            out.append((mid, data[i + 5], data[i + 10:i + 10 + ln]))
            i += flen
        elif c == 0xFE and i + 6 <= n:
            ln = data[i + 1]
            out.append((data[i + 5], data[i + 3], data[i + 6:i + 6 + ln]))
            i += 8 + ln
        else:
            i += 1
    return out


class VehicleTap:
    """What the vehicle side said about itself: mode, armed and failsafe changes, STATUSTEXTs (vehicle time)."""

    def __init__(self, max_events: int = 200) -> None:
        self.events: list[dict[str, Any]] = []
        self.max_events = max_events
        self._state: tuple[str, bool, bool] | None = None

    def _add(self, ev: dict[str, Any]) -> None:
        if len(self.events) < self.max_events:
            self.events.append(ev)

    def feed(self, data: bytes, vehicle_us: int | None) -> None:
        t = None if vehicle_us is None else round(vehicle_us * 1e-6, 6)
        for mid, _src, payload in _frames(data):
            if mid == 0:
                p = bytes(payload[:9]) + b"\x00" * max(0, 9 - len(payload))
                custom_mode, mtype, autopilot, base_mode, status = struct.unpack_from("<IBBBB", p)
                if mtype == _MAV_TYPE_GCS or autopilot == _MAV_AUTOPILOT_INVALID:
                    continue  # not an autopilot
                main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
                mode = _PX4_MODES.get((main, sub if main == 4 else 0), f"{main}/{sub}")
                state = (mode, bool(base_mode & 128), status in (_MAV_STATE_CRITICAL, _MAV_STATE_EMERGENCY))
                if state != self._state:
                    old = self._state
                    self._state = state
                    ev: dict[str, Any] = {"vehicle_time_s": t, "mode": mode, "armed": state[1],
                                          "failsafe": state[2]}
                    if old is not None and state[2] and not old[2]:
                        ev["event"] = "failsafe"
                    elif old is not None and old[1] and not state[1]:
                        ev["event"] = "disarmed"
                    elif old is not None and state[1] and not old[1]:
                        ev["event"] = "armed"
                    else:
                        ev["event"] = "mode"
                    self._add(ev)
            elif mid == 253 and payload:
                text = bytes(payload[1:51]).split(b"\x00", 1)[0].decode("ascii", "replace")
                self._add({"vehicle_time_s": t, "event": "statustext", "severity": payload[0], "text": text})


# ----------------------------------------------------------------------------- UDP
class UdpProxy:
    """Datagram proxy: vehicle side -> ``listen`` -> faults -> ``forward`` and back (module docstring)."""

    def __init__(self, faults: LinkFaults, listen: tuple[str, int], forward: tuple[str, int],
                 sel: selectors.BaseSelector, max_queued: int = 10_000) -> None:
        self.faults, self.forward, self.sel = faults, forward, sel
        self.to_peer, self.to_vehicle = faults.directions
        self.max_queued = max_queued
        self.vehicle_addr: tuple[str, int] | None = None
        self.tap = VehicleTap()
        self.no_peer_drops = self.queue_drops = self.send_errors = 0
        self.vsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.psock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.vsock.bind(listen)
            self.psock.bind(("127.0.0.1", 0))
        except OSError:
            self.close()
            raise
        for s, tag in ((self.vsock, "vehicle"), (self.psock, "peer")):
            s.setblocking(False)
            sel.register(s, selectors.EVENT_READ, (self, tag))

    @property
    def listen_port(self) -> int:
        return self.vsock.getsockname()[1]

    def on_readable(self, tag: str, now_us: int) -> None:
        sock = self.vsock if tag == "vehicle" else self.psock
        for _ in range(256):  # bounded per wake-up
            try:
                data, addr = sock.recvfrom(_RECV)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # ICMP port unreachable from an earlier send: nobody listening yet
            if self.faults.queued() >= self.max_queued:
                self.queue_drops += 1
                continue
            if tag == "vehicle":
                self.vehicle_addr = addr
                self.faults.push(data, now_us, self.to_peer)
                self.tap.feed(data, self.faults.vehicle_us)
            else:
                if addr != self.forward:
                    continue  # only the configured peer answers through us
                self.faults.push(data, now_us, self.to_vehicle)

    def flush(self, now_us: int) -> None:
        for data in self.faults.pop_due(now_us, self.to_peer):
            self._send(self.psock, data, self.forward)
        for data in self.faults.pop_due(now_us, self.to_vehicle):
            if self.vehicle_addr is None:
                self.no_peer_drops += 1
                continue
            self._send(self.vsock, data, self.vehicle_addr)

    def _send(self, sock: socket.socket, data: bytes, addr: tuple[str, int]) -> None:
        try:
            sock.sendto(data, addr)
        except OSError:
            self.send_errors += 1

    def close(self) -> None:
        for s in (self.vsock, self.psock):
            try:
                self.sel.unregister(s)
            except (KeyError, ValueError):
                pass
            s.close()

    def statistics(self) -> dict[str, Any]:
        return {"transport": "udp", "vehicle_address": list(self.vehicle_addr) if self.vehicle_addr else None,
                "no_peer_drops": self.no_peer_drops, "queue_drops": self.queue_drops,
                "send_errors": self.send_errors}


# ----------------------------------------------------------------------------- TCP
class _Conn:
    """One side of a proxied TCP connection: its socket, framer and unsent bytes."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.framer = MavlinkFramer()
        self.out = bytearray()


class TcpProxy:
    """Stream proxy for the HIL link: autopilot -> ``listen``; the proxy connects to the simulator at ``forward``."""

    def __init__(self, faults: LinkFaults, listen: tuple[str, int], forward: tuple[str, int],
                 sel: selectors.BaseSelector, max_queued_bytes: int = 4 << 20,
                 protected_ids: frozenset[int] = PROTECTED_HIL_IDS) -> None:
        self.faults, self.forward, self.sel = faults, forward, sel
        self.to_vehicle, self.to_sim = faults.directions  # simulator -> autopilot, autopilot -> simulator
        self.max_queued_bytes = max_queued_bytes
        self.protected_ids = protected_ids
        self.tap = VehicleTap()
        self.ap: _Conn | None = None
        self.sim: _Conn | None = None
        self.connections = self.refused = self.overflow_disconnects = 0
        self.lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.lsock.bind(listen)
            self.lsock.listen(1)
        except OSError:
            self.lsock.close()
            raise
        self.lsock.setblocking(False)
        sel.register(self.lsock, selectors.EVENT_READ, (self, "listen"))

    @property
    def listen_port(self) -> int:
        return self.lsock.getsockname()[1]

    def _accept(self) -> None:
        try:
            s, _addr = self.lsock.accept()
        except (BlockingIOError, InterruptedError, OSError):
            return
        if self.ap is not None:
            s.close()  # one autopilot at a time
            self.refused += 1
            return
        up = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            up.settimeout(2.0)  # loopback: a listening simulator answers at once
            up.connect(self.forward)
        except OSError:
            up.close()
            s.close()  # the simulator is not there yet: the autopilot retries, as it does against PX4's port
            self.refused += 1
            return
        for x in (s, up):
            x.setblocking(False)
            x.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.ap, self.sim = _Conn(s), _Conn(up)
        self.sel.register(s, selectors.EVENT_READ, (self, "ap"))
        self.sel.register(up, selectors.EVENT_READ, (self, "sim"))
        self.connections += 1

    def _drop(self) -> None:
        for c in (self.ap, self.sim):
            if c is None:
                continue
            try:
                self.sel.unregister(c.sock)
            except (KeyError, ValueError):
                pass
            c.sock.close()
        self.ap = self.sim = None
        self.faults.discard()  # what was in flight belongs to the closed connection

    def on_readable(self, tag: str, now_us: int) -> None:
        if tag == "listen":
            self._accept()
            return
        conn = self.ap if tag == "ap" else self.sim
        if conn is None:
            return
        try:
            data = conn.sock.recv(_RECV)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop()
            return
        direction = self.to_sim if tag == "ap" else self.to_vehicle
        for frame in conn.framer.feed(data):
            mid = frame_message_id(frame)
            self.faults.push(frame, now_us, direction, protected=mid in self.protected_ids)

    def flush(self, now_us: int) -> None:
        for direction, conn in ((self.to_vehicle, self.ap), (self.to_sim, self.sim)):
            units = self.faults.pop_due(now_us, direction)
            if conn is None:
                continue
            for u in units:
                conn.out += u
            self._write(conn)

    def _write(self, conn: _Conn) -> None:
        while conn.out:
            try:
                n = conn.sock.send(conn.out)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._drop()
                return
            del conn.out[:n]
        if len(conn.out) > self.max_queued_bytes:
            self.overflow_disconnects += 1
            self._drop()
            return
        try:
            self.sel.modify(conn.sock, selectors.EVENT_READ | (selectors.EVENT_WRITE if conn.out else 0),
                            self.sel.get_key(conn.sock).data)
        except (KeyError, ValueError):
            pass

    def on_writable(self, tag: str) -> None:
        conn = self.ap if tag == "ap" else self.sim
        if conn is not None:
            self._write(conn)

    def close(self) -> None:
        self._drop()
        try:
            self.sel.unregister(self.lsock)
        except (KeyError, ValueError):
            pass
        self.lsock.close()

    def statistics(self) -> dict[str, Any]:
        return {"transport": "tcp", "connections": self.connections, "refused": self.refused,
                "overflow_disconnects": self.overflow_disconnects,
                "protected_message_ids": sorted(self.protected_ids)}


# ----------------------------------------------------------------------------- the loop
def serve_proxy(proxy: UdpProxy | TcpProxy, sel: selectors.BaseSelector, *, stop: Callable[[], bool],
                on_tick: Callable[[], None] | None = None, tick_s: float = 1.0) -> None:
    """Run until ``stop()``: wait for I/O or the next due unit (at most 50 ms), push, pop, send."""
    next_tick = time.monotonic() + tick_s
    while not stop():
        now = _now_us()
        due = proxy.faults.next_due_us()
        wait = _POLL_S if due is None else min(_POLL_S, max(0.0, (due - now) * 1e-6))
        for key, mask in sel.select(wait):
            obj, tag = key.data
            now = _now_us()
            if mask & selectors.EVENT_READ:
                obj.on_readable(tag, now)
            if mask & selectors.EVENT_WRITE and isinstance(obj, TcpProxy):
                obj.on_writable(tag)
        proxy.flush(_now_us())
        if on_tick is not None and time.monotonic() >= next_tick:
            next_tick = time.monotonic() + tick_s
            on_tick()


def _loopback(ep: Endpoint, what: str) -> tuple[str, int]:
    if ep.host not in _LOOPBACK:
        raise ValueError(f"{what} {ep.url()}: the proxy works on loopback only (127.0.0.1)")
    return ("127.0.0.1", ep.port)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario YAML file: its faults.<link> block and seed")
    p.add_argument("--link", choices=LINKS, required=True, help="which link this proxy is (its faults block)")
    p.add_argument("--listen", required=True, metavar="URL",
                   help="udp://127.0.0.1:PORT (where the autopilot sends) or tcp://127.0.0.1:PORT "
                        "(where the autopilot connects)")
    p.add_argument("--forward", required=True, metavar="URL",
                   help="the other end: udp://127.0.0.1:PORT (companion, GCS) or tcp://127.0.0.1:PORT (simulator)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a scenario value (repeatable), e.g. faults.offboard_link.loss_fraction=0.1")
    p.add_argument("--max-queued", type=int, default=10_000, metavar="N",
                   help="UDP: datagrams held at most (more are dropped and counted)")
    p.add_argument("--stats", default=None, metavar="PATH", help="write the statistics as JSON")


def _statistics(faults: LinkFaults, proxy: UdpProxy | TcpProxy, listen: Endpoint, forward: Endpoint,
                wall0: float, reason: str) -> dict[str, Any]:
    st = faults.statistics()
    st.update(proxy.statistics())
    st.update({"listen": listen.url(), "forward": forward.url(), "wall_time_s": time.monotonic() - wall0,
               "reason": reason, "events": list(proxy.tap.events)})
    return st


def run_from_args(args: argparse.Namespace, stop: Callable[[], bool] | None = None) -> int:
    def say(msg: str) -> None:
        print(f"quadlink proxy: {msg}", file=sys.stderr, flush=True)

    from bridge.scenario import ScenarioError, load_scenario

    try:
        listen, forward = parse_endpoint(args.listen, 0), parse_endpoint(args.forward, 0)
        if listen.scheme != forward.scheme:
            raise ValueError(f"--listen {listen.url()} and --forward {forward.url()}: the same scheme expected")
        want = "tcp" if args.link == "hil_link" else "udp"
        if listen.scheme != want:
            raise ValueError(f"--link {args.link}: expected {want}:// endpoints, found {listen.scheme}://")
        lis, fwd = _loopback(listen, "--listen"), _loopback(forward, "--forward")
        scenario = load_scenario(args.scenario, list(args.overrides))
        if args.max_queued < 1:
            raise ValueError(f"--max-queued: expected an integer >= 1, found {args.max_queued}")
    except (ValueError, OSError, ScenarioError) as e:
        say(str(e))
        return 2
    fc = scenario.faults
    cfg = getattr(fc, args.link) or LinkFaultConfig()
    seed = scenario.seed if fc.seed is None else fc.seed
    stream = listen.scheme == "tcp"
    faults = LinkFaults(cfg, seed, name=args.link, directions=DIRECTIONS[args.link], stream=stream,
                        delay_clock="transport" if stream else "vehicle")
    stop_flag = threading.Event()
    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda *_: stop_flag.set())
    sel = selectors.DefaultSelector()
    wall0 = time.monotonic()
    proxy: UdpProxy | TcpProxy | None = None
    reason = "stopped"

    def write_stats(why: str) -> None:
        if args.stats and proxy is not None:
            tmp = Path(str(args.stats) + ".tmp")
            tmp.write_text(json.dumps(_statistics(faults, proxy, listen, forward, wall0, why), indent=2,
                                      sort_keys=True, default=str) + "\n")
            tmp.replace(args.stats)  # whole or not at all: a reader never sees half a file

    try:
        try:
            proxy = (TcpProxy(faults, lis, fwd, sel) if listen.scheme == "tcp"
                     else UdpProxy(faults, lis, fwd, sel, max_queued=args.max_queued))
        except OSError as e:
            say(f"cannot listen on {listen.url()}: {e}")
            return 1
        say(f"{args.link}: {listen.url()} <-> {forward.url()}; faults {cfg.as_dict() if cfg.active else 'none'}, "
            f"seed {seed}")
        serve_proxy(proxy, sel, stop=lambda: stop_flag.is_set() or (stop is not None and stop()),
                    on_tick=lambda: write_stats("running"))
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        if proxy is not None:
            write_stats(reason)
            proxy.close()
        sel.close()
    dirs = faults.statistics()["directions"]
    say("; ".join(f"{d}: {s['received']} in, {s['sent']} out, {s['dropped'] + s['outage_dropped']} lost, "
                  f"{s['corrupted']} corrupted, {s['duplicated']} duplicated, {s['reordered']} reordered"
                  for d, s in dirs.items()))
    return 0


def cli_main(argv: Sequence[str] | None = None) -> int:
    """``quadlink proxy SCENARIO --link LINK --listen URL --forward URL [--stats PATH]``."""
    p = argparse.ArgumentParser(prog="quadlink proxy", description=__doc__.splitlines()[0])
    add_arguments(p)
    args = p.parse_args(list(argv) if argv is not None else None)
    return run_from_args(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(cli_main())
