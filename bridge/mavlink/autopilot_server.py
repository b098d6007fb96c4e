"""``quadlink autopilot --hil tcp://127.0.0.1:4560 --mavlink udp://127.0.0.1:14540``: the mock PX4 on sockets.

How it works. A thin loop around the sans-IO ``autopilot.MockAutopilot``:

- HIL link: like PX4's ``simulator_mavlink``, the autopilot is the **TCP
  client** of the simulator (``tcp://HOST:PORT``), connecting and retrying
  every ``retry_s`` until the simulator accepts, and again after the simulator
  leaves. ``udp://HOST:PORT`` sends to the simulator from an ephemeral port
  (the simulator learns its peer from the first datagram; the mock greets with
  a heartbeat).
- MAVLink API links: like PX4's ``mavlink -u 14580 -o 14540``, each link binds
  a local UDP port (the remote port + 40 unless given: 14580 for 14540, 14590
  for 14550) on 127.0.0.1 (``--bind`` for another address, with a warning) and
  talks to its **configured remote only**: datagrams from any other address
  are dropped and counted (``foreign_datagrams``), never answered, so a stray
  sender can neither divert the telemetry (as a HEARTBEAT every 0.5 s once did,
  when replies went to the latest sender) nor command the vehicle. Which
  *system ids* may change state is the core's ``trusted_system_ids``
  (``--trusted-sysid``).
- Signing: with a key (``--signing-key-file PATH``, 32 raw bytes or 64 hex
  characters, or the environment variable ``QUADLINK_SIGNING_KEY``; never on
  the command line or in a scenario) every API link signs and takes only
  validly signed frames (core.py, "Signing"). The key is never printed or
  written to the statistics.
- One poll(2) waits on every socket at most until the core's next timer
  (``get_timer``) or 50 ms; a ready socket is read once (one TCP chunk or one
  datagram: poll reports it again while more is waiting), the chunk goes to
  the core with the host monotonic clock in microseconds, and whatever the
  core queued is sent at once (one datagram per API link, one send to the
  simulator). In lockstep a HIL step so costs six system calls: the poll and
  the read of the simulator's step, the companion's telemetry, the poll and the
  read of its answer, the actuator message.
- The steady lockstep (the offboard flight on autopilot_fast's compiled step)
  runs in ``autopilot_loop``'s compiled loop: the same polls, reads and sends,
  many steps per call, back to this loop for anything else (its docstring).

``serve_autopilot`` runs the loop until ``stop()``; ``cli_main(argv)`` is the
command line (SIGINT/SIGTERM end it cleanly, ``--stats PATH`` writes the
link statistics as JSON).
"""

from __future__ import annotations

import argparse
import errno
import json
import select
import selectors
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .autopilot import AutopilotConfig, MockAutopilot, warm_up_compiled_baseline
from .core import SigningConfig, key_file_exposure, load_signing_key
from .estimator import EstimatorConfig
from .transport import Endpoint, exposure_warning, parse_endpoint

__all__ = ["HilClient", "UdpLink", "serve_autopilot", "add_arguments", "run_from_args", "cli_main"]

_MAX_POLL_S = 0.05
_RECV = 65536


def _now_us() -> int:
    return time.monotonic_ns() // 1000


class _Poller:
    """``select.poll`` by file descriptor (one syscall per wait, no per-call Python bookkeeping), or the
    same interface on ``selectors`` where the platform has no poll(2)."""

    def __init__(self) -> None:
        self._poll = select.poll() if hasattr(select, "poll") else None
        self._sel = selectors.DefaultSelector() if self._poll is None else None
        self.poll_fn = self._poll.poll if self._poll is not None else self.poll  # (timeout_ms) -> [(fd, events)]

    def register(self, fd: int, mask: int) -> None:
        if self._poll is not None:
            self._poll.register(fd, mask)
        else:
            self._sel.register(fd, _to_sel(mask))  # type: ignore[union-attr]

    def modify(self, fd: int, mask: int) -> None:
        if self._poll is not None:
            self._poll.modify(fd, mask)
        else:
            self._sel.modify(fd, _to_sel(mask))  # type: ignore[union-attr]

    def unregister(self, fd: int) -> None:
        try:
            if self._poll is not None:
                self._poll.unregister(fd)
            else:
                self._sel.unregister(fd)  # type: ignore[union-attr]
        except (KeyError, ValueError, OSError):
            pass

    def poll(self, timeout_ms: int) -> list[tuple[int, int]]:
        if self._poll is not None:
            return self._poll.poll(timeout_ms)
        return [(k.fd, (POLLIN if m & selectors.EVENT_READ else 0) | (POLLOUT if m & selectors.EVENT_WRITE else 0))
                for k, m in self._sel.select(timeout_ms * 1e-3)]  # type: ignore[union-attr]

    def close(self) -> None:
        if self._sel is not None:
            self._sel.close()


POLLIN = getattr(select, "POLLIN", 1)
POLLOUT = getattr(select, "POLLOUT", 4)
_POLL_FAIL = getattr(select, "POLLERR", 8) | getattr(select, "POLLHUP", 16) | getattr(select, "POLLNVAL", 32)


def _to_sel(mask: int) -> int:
    return (selectors.EVENT_READ if mask & POLLIN else 0) | (selectors.EVENT_WRITE if mask & POLLOUT else 0)


def _end_orderly(sock: socket.socket, linger_s: float) -> None:
    """Our end of a TCP link: a FIN first (shutdown), then what the peer still sends read and dropped
    until its own FIN, for at most ``linger_s``. Draining before a plain close is not enough: in
    lockstep the simulator answers our last HIL_ACTUATOR_CONTROLS with one more step's sensors, and
    bytes that arrive after close() are answered with a reset."""
    try:
        sock.shutdown(socket.SHUT_WR)
    except OSError:
        return  # not connected any more
    end = time.monotonic() + linger_s
    p = select.poll()
    p.register(sock.fileno(), POLLIN)
    sock.setblocking(False)
    while True:
        left = end - time.monotonic()
        try:
            if left <= 0 or not p.poll(max(1, int(left * 1000))):
                return
            if not sock.recv(65536):
                return  # the peer's FIN: both ends closed in order
        except (BlockingIOError, InterruptedError):
            continue  # a spurious wake-up or a signal: wait on for what is left of the bound
        except OSError:
            return  # reset by the peer: nothing more to wait for


def _drain(sock: socket.socket, max_reads: int = 64) -> None:
    """Read and drop what is waiting: a TCP socket closed with unread bytes sends a reset instead of
    an orderly end, and the simulator would report "connection reset by peer" for a clean stop (in
    lockstep its last step's sensors are always unread)."""
    try:
        sock.setblocking(False)
        for _ in range(max_reads):
            if not sock.recv(65536):
                break
    except OSError:  # nothing more (EAGAIN), or the link is already broken
        pass


class HilClient:
    """The HIL link as PX4 makes it: TCP client with retries (or UDP to the simulator)."""

    def __init__(self, endpoint: Endpoint, poller: _Poller, retry_s: float = 0.5) -> None:
        self.endpoint, self.poller, self.retry_s = endpoint, poller, retry_s
        self.tcp = endpoint.scheme == "tcp"
        self.sock: socket.socket | None = None
        self.fd = -1  # the socket's descriptor while there is one
        self.connected = False
        self._connecting = False
        self._next_try = 0.0
        self._out = bytearray()
        self._mask = 0  # what the poller waits for on fd
        self.connects = 0
        self.bytes_in = self.bytes_out = 0

    def close(self, linger_s: float = 0.0) -> None:
        """Close the link; ``linger_s`` > 0 on a connected TCP link: end it in order (``_end_orderly``),
        as at the end of a run, so the simulator sees our FIN and not a reset."""
        if self.sock is not None:
            self.poller.unregister(self.fd)
            if linger_s > 0 and self.tcp and self.connected and not self._connecting:
                _end_orderly(self.sock, linger_s)
            else:
                _drain(self.sock)
            self.sock.close()
        self.sock = None
        self.fd = -1
        self.connected = self._connecting = False
        self._out.clear()

    def _watch(self, mask: int) -> None:
        if mask != self._mask:
            self._mask = mask
            self.poller.modify(self.fd, mask)

    def maybe_connect(self, now_s: float) -> bool:
        """Start a connection attempt when due; True when the link just came up (UDP: at once)."""
        if self.sock is not None or now_s < self._next_try:
            return False
        self._next_try = now_s + self.retry_s
        ep = self.endpoint
        if ep.scheme == "udp":
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            if ep.host in ("127.0.0.1", "localhost"):
                s.bind(("127.0.0.1", 0))
            # else connect() binds the one interface that routes to the simulator, never all of them
            s.connect((ep.host, ep.port))
            s.setblocking(False)
            self.sock, self.fd, self._mask = s, s.fileno(), POLLIN
            self.poller.register(self.fd, POLLIN)
            self.connected = True
            self.connects += 1
            return True
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # lockstep: small request/response
        s.setblocking(False)
        err = s.connect_ex((ep.host, ep.port))
        if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
            s.close()
            return False
        self.sock, self.fd = s, s.fileno()
        self._connecting = err != 0
        self._mask = POLLOUT if self._connecting else POLLIN
        self.poller.register(self.fd, self._mask)
        if not self._connecting:
            self.connected = True
            self.connects += 1
            return True
        return False

    def on_event(self, mask: int) -> tuple[bool, bytes | None, bool]:
        """(just connected, data or None, lost) for a poll event on this socket: one recv per event (poll
        reports the socket again while more is waiting)."""
        s = self.sock
        if s is None:
            return False, None, False
        if self._connecting:
            err = s.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if err:
                self.close()  # refused: the simulator is not there yet; retry later
                return False, None, False
            self._connecting = False
            self.connected = True
            self.connects += 1
            self._watch(POLLIN)
            self._flush()
            return True, None, False
        if mask & POLLOUT:
            self._flush()
        if not (mask & (POLLIN | _POLL_FAIL)):
            return False, None, False
        try:
            data = s.recv(_RECV)
        except (BlockingIOError, InterruptedError):
            return False, None, False
        except OSError:
            if not self.tcp:
                return False, None, False  # UDP: ICMP port unreachable, the simulator is not up yet
            data = b""  # TCP: reset by the peer, same as closed
        if not data:
            if self.tcp:
                self.close()
                return False, None, True
            return False, None, False
        self.bytes_in += len(data)
        return False, data, False

    def send(self, data: bytes) -> None:
        if not data or self.sock is None or not self.connected:
            return
        if self._out:
            self._out += data
            self._flush()
            return
        try:  # the common case: nothing queued, the whole step goes out in one send
            n = self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError:
            if self.tcp:
                self._out += data  # kept, as _flush keeps it (the loss shows as a read error or end of stream)
            return  # UDP: nobody listening yet
        self.bytes_out += n
        if n < len(data):
            self._out += data[n:]
            self._watch(POLLIN | POLLOUT)

    def _flush(self) -> None:
        s = self.sock
        while self._out and s is not None:
            try:
                n = s.send(self._out)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                if not self.tcp:
                    self._out.clear()  # nobody listening yet
                return
            self.bytes_out += n
            del self._out[:n]
        if s is not None and self.connected:
            self._watch(POLLIN | (POLLOUT if self._out else 0))


class UdpLink:
    """A MAVLink API link: bound local UDP port; talks to its configured remote address only."""

    def __init__(self, remote: Endpoint, local_port: int | None, poller: _Poller, index: int,
                 bind_host: str = "127.0.0.1") -> None:
        if remote.scheme != "udp":
            raise ValueError(f"{remote.url()}: MAVLink API links are udp://HOST:PORT")
        self.index = index
        try:
            host = socket.gethostbyname(remote.host)  # compared with datagram sources: an address, not a name
        except OSError as e:
            raise ValueError(f"{remote.url()}: cannot resolve {remote.host!r} ({e})") from None
        self.remote = (host, remote.port)
        self.peer: tuple[str, int] | None = None  # the remote, once it has spoken
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((bind_host, remote.port + 40 if local_port is None else local_port))
            s.setblocking(False)
        except OSError:
            s.close()
            raise
        self.sock = s
        self.fd = s.fileno()
        poller.register(self.fd, POLLIN)
        self.bytes_in = self.bytes_out = self.dropped = 0
        self.foreign_datagrams = 0  # from another address than the remote: dropped, never answered
        self.foreign_bytes = 0

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def read_one(self) -> bytes | None:
        """One datagram from the remote, or None (none waiting, or one from another address: dropped and
        counted). One recvfrom per poll event: poll reports the socket again while more are waiting."""
        try:
            data, addr = self.sock.recvfrom(_RECV)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:
            return None  # ICMP port unreachable: nobody listens on the remote port yet
        if addr != self.remote:
            self.foreign_datagrams += 1  # a stray or hostile sender: not our peer
            self.foreign_bytes += len(data)
            return None
        self.peer = addr
        self.bytes_in += len(data)
        return data

    def read(self) -> list[bytes]:
        """Every datagram waiting from the remote (others dropped and counted)."""
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(_RECV)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break  # ICMP port unreachable: nobody listens on the remote port yet
            if addr != self.remote:
                self.foreign_datagrams += 1  # a stray or hostile sender: not our peer
                self.foreign_bytes += len(data)
                continue
            self.peer = addr
            self.bytes_in += len(data)
            out.append(data)
        return out

    def statistics(self) -> dict[str, int]:
        return {"bytes_in": self.bytes_in, "bytes_out": self.bytes_out, "dropped_bytes": self.dropped,
                "foreign_datagrams": self.foreign_datagrams, "foreign_bytes": self.foreign_bytes}

    def send(self, data: bytes) -> None:
        if not data:
            return
        dest = self.remote
        if len(data) <= 60000:  # whole messages per datagram (the usual: one step's telemetry)
            try:
                self.bytes_out += self.sock.sendto(data, dest)
            except OSError:
                self.dropped += len(data)
            return
        view = memoryview(data)
        # split on our own frame boundaries only when large
        for i in range(0, len(view), 60000):
            chunk = view[i:i + 60000]
            try:
                self.bytes_out += self.sock.sendto(chunk, dest)
            except OSError:
                self.dropped += len(chunk)

    def close(self) -> None:
        self.sock.close()


@dataclass
class AutopilotRunResult:
    reason: str
    wall_time_s: float
    vehicle_time_us: int
    statistics: dict[str, Any]
    hil_connects: int
    cpu_s: float = 0.0  # this process's CPU time (user + system) while it served

    def as_dict(self) -> dict[str, Any]:
        return {"reason": self.reason, "wall_time_s": self.wall_time_s, "vehicle_time_us": self.vehicle_time_us,
                "hil_connects": self.hil_connects, "cpu_s": self.cpu_s, "links": self.statistics}


def serve_autopilot(core: MockAutopilot, hil: Endpoint, links: Sequence[tuple[Endpoint, int | None]],
                    *, stop: Callable[[], bool] = lambda: False, log: Callable[[str], None] | None = None,
                    on_ready: Callable[[list[int]], None] | None = None,
                    on_statustext: Callable[[int, str], None] | None = None,
                    bind_host: str = "127.0.0.1") -> AutopilotRunResult:
    """Run the mock on sockets until ``stop()``. ``links``: (remote endpoint, local port or None) per API link.

    ``on_ready(local_ports)`` is called once the API sockets are bound (on
    ``bind_host``). Never blocks longer than 50 ms without checking ``stop``.
    The result's ``statistics["udp"]`` has each link's socket counters
    (``foreign_datagrams``: from other addresses than the remote, dropped).
    """
    say = log or (lambda _m: None)
    statustext = on_statustext or (lambda _sev, _text: None)
    statustexts_shown = core.statustexts_total
    if len(links) != len(core.links):
        raise ValueError(f"{len(links)} link endpoints for {len(core.links)} configured links")
    poller = _Poller()
    api: list[UdpLink] = []
    hil_link = HilClient(hil, poller)
    fast = None
    wall0 = time.monotonic()
    cpu0 = time.process_time()
    reason = "stopped"
    clock_ns = time.monotonic_ns
    receive_hil, receive_api = core.receive_hil, core.receive_mavlink
    out_hil, out_api, get_timer = core.data_to_send_hil, core.data_to_send, core.get_timer

    def send_out() -> None:
        """What the core queued: to the simulator, and one datagram per API link."""
        d = out_hil()
        if d:
            hil_link.send(d)
        for ln in api:
            d = out_api(ln.index)
            if d:
                ln.send(d)

    try:
        for i, (ep, lp) in enumerate(links):
            api.append(UdpLink(ep, lp, poller, i, bind_host))
        by_fd = {ln.fd: ln for ln in api}
        # the steady lockstep's compiled loop (autopilot_loop): the same events and sends, many steps per call;
        # compiled or loaded here, before the peers are told the ports
        from .autopilot_loop import make_loop

        fast = make_loop(core, hil_link, api)
        if on_ready is not None:
            on_ready([ln.local_port for ln in api])
        say(f"MAVLink: " + ", ".join(f"{bind_host}:{ln.local_port} -> {ln.remote[0]}:{ln.remote[1]}" for ln in api)
            + f"; simulator at {hil.url()}")
        # One poll per wait, one read per ready socket; after each read the core's output goes out (one
        # datagram per API link, one send to the simulator), as it has been queued.
        poll = poller.poll_fn
        timer = get_timer()
        while not stop():
            if hil_link.sock is None:
                now_s = time.monotonic()
                if hil_link.maybe_connect(now_s):
                    say(f"connected to the simulator at {hil.url()}")
                    core.hil_connected(clock_ns() // 1000)
                timer = get_timer()
            if fast is not None and fast.usable() and not fast.run(receive_hil, receive_api, send_out, clock_ns):
                wait_us = -1  # (its poll was the round's: straight to the timer check)
            else:
                now = clock_ns() // 1000
                wait_us = 50_000 if timer is None else min(50_000, max(0, timer - now))
                if hil_link.sock is None:
                    wait_us = min(wait_us, max(0, int((hil_link._next_try - time.monotonic()) * 1e6)))
            for fd, mask in (poll((wait_us + 999) // 1000) if wait_us >= 0 else ()):
                if fd == hil_link.fd:
                    up, data, lost = hil_link.on_event(mask)
                    if up:
                        say(f"connected to the simulator at {hil.url()}")
                        core.hil_connected(clock_ns() // 1000)
                    if data:
                        receive_hil(data, clock_ns() // 1000)
                    if lost:
                        say("simulator disconnected; retrying")
                        core.hil_disconnected(clock_ns() // 1000)
                else:
                    ln = by_fd.get(fd)
                    if ln is None:
                        continue
                    data = ln.read_one()
                    if data is not None:
                        receive_api(data, clock_ns() // 1000, ln.index)
                send_out()
            now = clock_ns() // 1000
            timer = get_timer()  # (also the next wait's bound: nothing changes the core until then)
            if timer is not None and now >= timer:
                core.handle_timer(now)
                send_out()
                timer = get_timer()
            while statustexts_shown < core.statustexts_total:
                k = core.statustexts_total - statustexts_shown
                sev, text = core.statustexts[-k] if k <= len(core.statustexts) else (6, "...")
                statustext(sev, text)
                statustexts_shown += 1
    finally:
        if fast is not None:
            say(fast.summary())
        hil_link.close(linger_s=0.5)
        for ln in api:
            ln.close()
        poller.close()
    statistics = core.link_statistics()
    statistics["udp"] = {f"mavlink{ln.index}": ln.statistics() for ln in api}
    return AutopilotRunResult(reason, time.monotonic() - wall0, core.t_us, statistics, hil_link.connects,
                              time.process_time() - cpu0)


# ----------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``quadlink autopilot`` options (for bridge/cli.py's subparser)."""
    p.add_argument("--hil", default="tcp://127.0.0.1:4560", metavar="URL",
                   help="the simulator to connect to (tcp://HOST:PORT as PX4, or udp://HOST:PORT)")
    p.add_argument("--mavlink", default="udp://127.0.0.1:14540", metavar="URL",
                   help="companion (offboard API) link: send to udp://HOST:PORT (PX4 default 14540)")
    p.add_argument("--mavlink-port", type=int, default=None, metavar="PORT",
                   help="local UDP port of the companion link (default: remote port + 40, PX4's 14580)")
    p.add_argument("--gcs", default=None, metavar="URL",
                   help="optional ground-station link (PX4's 14550 'normal' stream set)")
    p.add_argument("--gcs-port", type=int, default=None, metavar="PORT", help="local UDP port of the GCS link")
    p.add_argument("--scenario", default=None, metavar="FILE",
                   help="scenario YAML: the nominal vehicle for the mock's PX4-style controller")
    p.add_argument("--airframe", choices=("quad_x", "quad_w"), default="quad_x",
                   help="PX4 mixer: quad_x (the paper's vehicle) or quad_w (PX4's iris)")
    p.add_argument("--free-run", action="store_true", help="no lockstep: the host clock drives the autopilot")
    p.add_argument("--no-companion-lockstep", action="store_true",
                   help="never wait for the companion's setpoint before answering a HIL step")
    p.add_argument("--odometry-min-interval-us", type=int, default=0, metavar="US",
                   help="the shortest ODOMETRY interval given to a companion, as PX4 SITL's 8000 us (125 Hz) in "
                        "lockstep (default 0: the interval asked)")
    p.add_argument("--wait-companion", type=float, default=0.0, metavar="S",
                   help="hold an early HIL step (at 0.2 s of simulated time) until a lockstep companion "
                        "answers, at most S wall seconds: a mock run is then deterministic (default 0: off)")
    p.add_argument("--estimator", choices=("groundtruth", "complementary"), default="groundtruth",
                   help="the state estimate: the simulator's ground truth (with --estimate-noise/-delay) "
                        "or a complementary filter on HIL_SENSOR + HIL_GPS")
    p.add_argument("--estimate-noise", default=None, metavar="POS,VEL,ATT,RATE",
                   help="ground truth: white-noise std devs [m, m/s, rad, rad/s] (default none)")
    p.add_argument("--estimate-delay-ms", type=float, default=0.0, metavar="MS",
                   help="ground truth: delay of the estimate [ms] (default 0)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="PX4 parameter override at boot (repeatable), e.g. COM_OF_LOSS_T=1.0")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (MAV_SYS_ID)")
    p.add_argument("--bind", default="127.0.0.1", metavar="ADDRESS",
                   help="local address of the MAVLink API links (default 127.0.0.1; any other prints a warning)")
    p.add_argument("--trusted-sysid", type=int, action="append", default=[], metavar="ID",
                   help="a system id whose commands, setpoints and parameter writes are taken (repeatable; "
                        "default: any but 0). Others get COMMAND_ACK DENIED or are dropped, and counted")
    p.add_argument("--signing-key-file", default=None, metavar="PATH",
                   help="MAVLink 2 signing key (32 raw bytes or 64 hex characters) for the API links; without "
                        "it the key is read from the QUADLINK_SIGNING_KEY environment variable (64 hex), if set")
    p.add_argument("--seed", type=int, default=0, help="seed of the estimate's noise")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a --scenario value (repeatable)")
    p.add_argument("--stats", default=None, metavar="PATH", help="write link statistics as JSON at exit")
    p.add_argument("--quiet", action="store_true", help="do not print the autopilot's STATUSTEXTs")


# EKF2 on GPS, baro and mag (PX4 v1.13.3, quadlink's simulator, paper_px4 flight): the estimate minus
# the truth had means of 2, 8 and -9 cm and standard deviations of 4, 6 and 0.4 cm in x, y, z.
EKF2_GPS_BARO_BIAS_STD_M = (0.06, 0.08, 0.08)


def _config_from_args(args: argparse.Namespace) -> tuple[AutopilotConfig, Any]:
    params = []
    for item in args.param:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--param {item!r}: expected NAME=VALUE")
        params.append((name.strip().upper(), float(value)))
    nominal = None
    esc_mode = "speed_loop"
    noise = [0.0] * 4
    if args.estimate_noise:
        noise = [float(x) for x in args.estimate_noise.split(",")]
        if len(noise) != 4:
            raise ValueError(f"--estimate-noise {args.estimate_noise!r}: expected POS,VEL,ATT,RATE")
    est = EstimatorConfig(kind=args.estimator, delay_us=int(round(args.estimate_delay_ms * 1000)),
                          position_noise_m=noise[0], velocity_noise_m_s=noise[1], attitude_noise_rad=noise[2],
                          rate_noise_rad_s=noise[3])
    if args.scenario:
        from bridge.scenario import load_scenario

        scenario = load_scenario(args.scenario, list(args.overrides))
        nominal = scenario.vehicle  # the nominal model (the mock's controller never sees the plant's)
        esc_mode = scenario.esc.mode
        if scenario.controller.state_source == "ekf2" and est.kind == "groundtruth":
            # PX4's EKF2 without vision: its estimate error as measured against PX4 v1.13.3 (docs/px4.md)
            from dataclasses import replace

            est = replace(est, position_bias_std_m=EKF2_GPS_BARO_BIAS_STD_M, position_bias_tau_s=20.0)
    links = ("onboard",) + (("normal",) if args.gcs else ())
    cfg = AutopilotConfig(system_id=args.sysid, airframe=args.airframe, lockstep=not args.free_run,
                          companion_lockstep=not args.no_companion_lockstep, estimator=est, links=links,
                          params=tuple(params), esc_mode=esc_mode, seed=args.seed,
                          trusted_system_ids=tuple(getattr(args, "trusted_sysid", None) or ()),
                          companion_gate_us=int(round(max(args.wait_companion, 0.0) * 1e6)),
                          api_odometry_min_interval_us=max(0, int(args.odometry_min_interval_us)))
    return cfg, nominal


def run_from_args(args: argparse.Namespace, stop: Callable[[], bool] | None = None) -> int:
    def say(msg: str) -> None:
        print(f"quadlink autopilot: {msg}", file=sys.stderr, flush=True)

    try:
        hil = parse_endpoint(args.hil, 4560)
        links = [(parse_endpoint(args.mavlink, 14540), args.mavlink_port)]
        if args.gcs:
            links.append((parse_endpoint(args.gcs, 14550), args.gcs_port))
        for ep, _ in links:
            if ep.scheme != "udp":
                raise ValueError(f"{ep.url()}: MAVLink links are udp://HOST:PORT")
        bind = getattr(args, "bind", "127.0.0.1") or "127.0.0.1"
        for host, option in [(hil.host, "--hil"), (bind, "--bind")] + [(ep.host, "--mavlink/--gcs") for ep, _ in links]:
            exposed = exposure_warning(host, option)
            if exposed:
                say(exposed)
        cfg, nominal = _config_from_args(args)
        key_file = getattr(args, "signing_key_file", None)
        key = load_signing_key(key_file)  # SigningKeyError names the file or the variable, never the key
        signing = None
        if key is not None:
            signing = SigningConfig(key, clock=time.time)
            say(f"MAVLink 2 signing on the API links (key from {key_file or 'QUADLINK_SIGNING_KEY'}): "
                "unsigned, wrongly signed and replayed frames are dropped")
            exposed = key_file_exposure(key_file) if key_file else None
            if exposed:
                say(f"warning: {exposed}")
        # the PX4-style baseline (HOLD/LAND/TAKEOFF, position setpoints) on its compiled kernel, loaded now:
        # loading (or compiling) it must not stall a lockstep step later
        warm_up_compiled_baseline()
        core = MockAutopilot(cfg, nominal, now_us=_now_us(), signing=signing)
        # the steady lockstep step compiled (bridge.mavlink.autopilot_fast), when this configuration is its own
        from .autopilot_fast import attach as _attach_steady

        _attach_steady(core)
    except (ValueError, OSError) as e:  # SigningKeyError is a ValueError
        say(str(e))
        return 2
    stop_flag = threading.Event()
    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda *_: stop_flag.set())
    try:
        # (the flag's own method when there is no other condition: the loop asks every iteration)
        stop_now = stop_flag.is_set if stop is None else (lambda: stop_flag.is_set() or stop())
        result = serve_autopilot(core, hil, links, stop=stop_now,
                                 log=say, on_statustext=None if args.quiet else (lambda _s, text: say(text)),
                                 bind_host=bind)
    except OSError as e:
        say(f"cannot bind: {e}")
        return 1
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
    st = core.statistics
    say(f"stopped after {result.wall_time_s:.2f} s wall, vehicle time {core.t_us * 1e-6:.3f} s; "
        f"{st.cycles} cycles, {st.companion_matched} lockstep matches, {st.companion_timeouts} lockstep timeouts")
    foreign = sum(u["foreign_datagrams"] for u in result.statistics["udp"].values())
    rejected = [sum(int(ln.conn.statistics.as_dict()[k]) for ln in core.links)
                for k in ("unsigned_rejected", "bad_signature", "replayed")]
    if foreign or st.untrusted_commands or st.untrusted_dropped or any(rejected):
        say(f"refused: {foreign} datagrams from other addresses, {st.untrusted_commands} commands and "
            f"{st.untrusted_dropped} setpoints/writes from untrusted systems; signing: {rejected[0]} unsigned, "
            f"{rejected[1]} bad signatures, {rejected[2]} replays")
    if args.stats:
        Path(args.stats).write_text(json.dumps(result.as_dict(), indent=2, sort_keys=True, default=str) + "\n")
    return 0


def cli_main(argv: Sequence[str] | None = None) -> int:
    """``quadlink autopilot --hil URL --mavlink URL [...]`` (argv without "autopilot")."""
    p = argparse.ArgumentParser(prog="quadlink autopilot", description=__doc__.splitlines()[0])
    add_arguments(p)
    args = p.parse_args(list(argv) if argv is not None else None)
    return run_from_args(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(cli_main())
