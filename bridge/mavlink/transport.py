"""Thin byte transports for the HIL link: a TCP server and a UDP endpoint (selectors).

How it works. The simulator is the server (PX4's simulator_mavlink is the TCP
client of port 4560 + instance and retries until accepted). ``TcpServer``
listens on 127.0.0.1 by default and serves **one peer at a time**, because the
peer flies the vehicle:

- While a client is connected, a second connection is accepted and closed
  (``refused_connections``, a ``("refused", address)`` event) within
  ``restart_grace_s`` (0.1 s): it is never left waiting in the backlog to take
  over when the first one leaves (the old design did that, and a queued client
  once flew the vehicle at full thrust to 239 m after the autopilot
  disconnected). A third one meanwhile is closed at once.
- After the client leaves, no new one is accepted until the owner calls
  ``accept_peers()``: the simulator first makes the vehicle safe (disarmed
  ESCs, on the ground or at rest, or a bounded time: ``sim_server``).
  Connections that arrive meanwhile wait in the kernel's backlog, their bytes
  buffered, and the first is accepted then.
- A restarting PX4 still gets in: its new connection can arrive before the old
  one's EOF has been read (and, on a 2-core machine, the old socket's FIN can
  even be processed after the new SYN). So a newcomer is first held, unread,
  for ``restart_grace_s`` while the server reads everything the current client
  sent: when that ends in EOF the old client is gone and the held newcomer is
  the next peer, served after ``accept_peers()`` with its bytes intact; when the
  current client is still there at the deadline, the newcomer is refused.

``UdpEndpoint`` binds a port and takes its peer from the first datagram;
datagrams from any other address are dropped and counted
(``foreign_datagrams``) while the peer is live. A peer silent for longer than
``peer_timeout_s`` is gone when another address speaks (a ``disconnected``
event); as with TCP, the next peer is taken only after ``accept_peers()``.

Both have the same small API, with no protocol knowledge:

- ``poll(timeout_s) -> list[(kind, value)]``: waits at most ``timeout_s`` for
  I/O and returns events ``("connected", peer)``, ``("data", bytes)``,
  ``("disconnected", reason)``, ``("refused", address)``, in order;
- ``send(data)``: queues bytes for the current peer (dropped and counted when
  there is none); TCP flushes as the socket accepts, and a client that stops
  reading for more than ``max_queued_bytes`` is disconnected rather than letting
  memory grow;
- ``accepting`` / ``accept_peers()``: whether a new peer may be taken (True at
  start, False after every disconnect until ``accept_peers()``);
- ``close()``; ``port`` is the bound port (bind port 0 to get a free one).

Loopback by default: every quadlink program binds 127.0.0.1 unless told
otherwise; ``exposure_warning`` is the warning each prints (on stderr) for an
address that is not a loopback one.

TCP_NODELAY is set on the client socket: in lockstep every step is a small
request/response exchange, and Nagle's algorithm with delayed ACKs would add
up to ~40 ms to each.

The steady lockstep's fast path (``TcpServer.recv_into``, ``sim_server``):
a ``poll(2)`` on the client alone, bounded by ``FAST_RECV_TIMEOUT_S``, then one
``recv`` into the caller's buffer, instead of an epoll wait over every socket
and an event list; ``fast_ready`` says when it may be used (a client, nothing
held, pending or queued). A signal does not extend the bound: CPython retries
an interrupted poll with the time left (PEP 475), where a blocking ``recv``
under ``SO_RCVTIMEO`` would start its whole timeout again at every signal
(a 20 Hz timer kept it from ever returning). The listener is not watched during
such a receive; the owner goes back to ``poll`` within tens of milliseconds
(``sim_server``), well inside ``restart_grace_s``.
"""

from __future__ import annotations

import errno
import ipaddress
import os
import select
import selectors
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

__all__ = ["Endpoint", "parse_endpoint", "TcpServer", "UdpEndpoint", "open_server", "TransportStatistics",
           "is_loopback", "exposure_warning"]

Event = tuple[str, Any]
_RECV_SIZE = 65536
_DONTWAIT = socket.MSG_DONTWAIT
# the fast path's wait returns (nothing) after this long: the caller checks its stop flag
FAST_RECV_TIMEOUT_S = 0.05
_FAST_WAIT_MS = int(FAST_RECV_TIMEOUT_S * 1000)


@dataclass(frozen=True)
class Endpoint:
    scheme: str  # "tcp" | "udp"
    host: str
    port: int

    def url(self) -> str:
        return f"{self.scheme}://{self.host}:{self.port}"


def parse_endpoint(url: str, default_port: int = 4560) -> Endpoint:
    """``tcp://HOST:PORT`` or ``udp://HOST:PORT`` -> Endpoint; ValueError naming what is wrong."""
    parts = urlsplit(url)
    if parts.scheme not in ("tcp", "udp"):
        raise ValueError(f"{url!r}: expected tcp://HOST:PORT or udp://HOST:PORT")
    try:
        port = parts.port if parts.port is not None else default_port
    except ValueError as e:
        raise ValueError(f"{url!r}: bad port ({e})") from None
    host = parts.hostname or "127.0.0.1"
    if parts.path not in ("", "/") or parts.query:
        raise ValueError(f"{url!r}: expected nothing after HOST:PORT")
    return Endpoint(parts.scheme, host, port)


def is_loopback(host: str) -> bool:
    """True when ``host`` (an address or a name) is only ever this machine: 127.0.0.0/8, ::1, localhost."""
    h = host.strip("[]")
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        pass
    if h.lower() == "localhost":
        return True
    try:
        infos = socket.getaddrinfo(h, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


def exposure_warning(host: str, option: str) -> str | None:
    """The warning a program prints when ``option`` puts a link on ``host`` beyond this machine; None for
    a loopback address. MAVLink has no authentication unless signed: any host that reaches the port can
    arm the vehicle."""
    if is_loopback(host):
        return None
    where = "every interface" if host.strip("[]") in ("0.0.0.0", "::", "") else host
    return (f"warning: {option} uses {where}, not loopback: other machines can reach this link "
            f"(MAVLink is unauthenticated unless signed; see README, Security)")


@dataclass(slots=True)
class TransportStatistics:
    connections: int = 0
    bytes_received: int = 0
    bytes_sent: int = 0
    bytes_dropped: int = 0  # sent while no peer was connected, or left unsent at a disconnect
    overflow_disconnects: int = 0
    refused_connections: int = 0  # TCP: connections closed (within restart_grace_s) because a peer was active
    foreign_datagrams: int = 0  # UDP: datagrams from another address than the peer's, dropped

    def as_dict(self) -> dict[str, int]:
        return {f: getattr(self, f) for f in self.__slots__}  # type: ignore[attr-defined]


class TcpServer:
    """Listening TCP socket with at most one client; see the module docstring."""

    def __init__(self, host: str = "127.0.0.1", port: int = 4560, max_queued_bytes: int = 4 << 20,
                 restart_grace_s: float = 0.1, clock: Callable[[], float] = time.monotonic) -> None:
        self.statistics = TransportStatistics()
        self.max_queued_bytes = max_queued_bytes
        self.restart_grace_s = restart_grace_s
        self._clock = clock
        # a newcomer while a client was active: (socket, address, deadline); the restart race (docstring)
        self._held: tuple[socket.socket, Any, float] | None = None
        self._sel = selectors.DefaultSelector()
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, port))
            self._listener.listen(4)
            self._listener.setblocking(False)
        except OSError:
            self._listener.close()
            self._sel.close()
            raise
        self._sel.register(self._listener, selectors.EVENT_READ, "listen")
        self._listening = True  # the listener is in the selector: a client to refuse, or accepting
        self._client: socket.socket | None = None
        self._peer: Any = None
        self._out = bytearray()
        self._want = selectors.EVENT_READ  # the client's registered interest
        self._pending: list[Event] = []  # events produced inside send() (a disconnect), reported by poll()
        self._closed = False
        self._accepting = True
        self._client_poll: Any = None  # poll(2) on the client alone, for recv_into (None: no fast path)

    @property
    def port(self) -> int:
        return self._listener.getsockname()[1]

    @property
    def connected(self) -> bool:
        return self._client is not None

    @property
    def peer(self) -> Any:
        return self._peer

    @property
    def accepting(self) -> bool:
        """Whether a new client may be taken now (False after a disconnect until ``accept_peers()``)."""
        return self._accepting

    def accept_peers(self) -> None:
        """Take the next client (the owner made the vehicle safe): the first in the backlog gets in."""
        self._accepting = True
        self._update_listener()

    def poll(self, timeout_s: float) -> list[Event]:
        if self._closed:
            return []
        events, self._pending = self._pending, []
        if events:
            timeout_s = 0.0
        held = self._held
        if held is not None:
            if self._client is not None:
                timeout_s = min(timeout_s, held[2] - self._clock())
            elif self._accepting:
                timeout_s = 0.0  # taken now
        ready = self._sel.select(max(0.0, timeout_s))
        listen = False
        # the client first: its EOF must be seen before a newcomer is judged (a restarting PX4)
        for key, mask in ready:
            if key.data == "listen":
                listen = True
            elif key.fileobj is self._client:
                if mask & selectors.EVENT_READ:
                    self._read(events)
                if self._client is not None and mask & selectors.EVENT_WRITE:
                    self._flush(events)
        self._settle_held(events)
        if listen:
            self._on_listener(events)
        return events

    def send(self, data: bytes) -> None:
        if not data:
            return
        sock = self._client
        if sock is None:
            self.statistics.bytes_dropped += len(data)
            return
        if not self._out:
            # nothing queued (every lockstep step): straight to the socket, the rest queued
            why = ""
            try:
                n: int | None = sock.send(data, _DONTWAIT)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as e:
                n = 0 if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK) else None
                why = str(e)
            self._sent(data, n, why)
            return
        self._out += data
        events: list[Event] = []
        self._flush(events)
        self._pending.extend(events)
        self._check_overflow()

    def _sent(self, data: bytes, n: int | None, why: str) -> None:
        """``data``'s first send (nothing was queued) sent ``n`` bytes (None: failed, ``why``): the rest queued."""
        sock = self._client
        assert sock is not None
        if n is None:
            self.statistics.bytes_dropped += len(data)
            self._drop_client(self._pending, f"send error: {why}")
            return
        self.statistics.bytes_sent += n
        if n == len(data):
            return
        self._out += memoryview(data)[n:]
        self._sel.modify(sock, selectors.EVENT_READ | selectors.EVENT_WRITE, "client")
        self._want = selectors.EVENT_READ | selectors.EVENT_WRITE
        self._check_overflow()

    def _check_overflow(self) -> None:
        if len(self._out) > self.max_queued_bytes:
            self.statistics.overflow_disconnects += 1
            self._drop_client(self._pending, "peer stopped reading (send queue overflow)")

    def client_fd(self) -> int:
        """The client's file descriptor (-1: none), for a compiled receive and send (sim_fast: its failures
        come back through ``fast_recv_failed`` and ``fast_send_rest``)."""
        return self._client.fileno() if self._client is not None else -1

    def listener_fd(self) -> int:
        """The listener's file descriptor while ``poll`` watches it (-1: not now), for a compiled wait that
        hands back to ``poll`` when a client knocks."""
        return self._listener.fileno() if self._listening and not self._closed else -1

    def fast_recv_failed(self, result: int, err: int) -> None:
        """What ``recv_into`` does when its receive returned ``result`` (0: EOF; < 0: failed with ``err``)."""
        if result < 0 and err in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
            return
        if result < 0:
            self._drop_client(self._pending, f"receive error: {OSError(err, os.strerror(err))}")
        else:
            self._drop_client(self._pending, "peer closed the connection")

    def fast_send_rest(self, data: bytes, result: int, err: int) -> None:
        """What ``send(data)`` does after its first send returned ``result`` (< 0: failed with ``err``)."""
        if result >= 0 or err in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
            self._sent(data, max(result, 0), "")
        else:
            self._sent(data, None, str(OSError(err, os.strerror(err))))

    def fast_ready(self) -> bool:
        """Whether ``recv_into`` may serve now: a client, no newcomer held, no event pending, nothing queued."""
        return (self._client is not None and self._held is None and not self._pending and not self._out
                and self._client_poll is not None)

    def recv_into(self, buf: bytearray) -> int:
        """One receive from the client into ``buf``, waiting at most ``FAST_RECV_TIMEOUT_S`` for it (the steady
        lockstep's fast path; ``fast_ready`` first): the number of bytes read, 0 when none came in time or the
        client left (its ``disconnected`` event then comes from the next ``poll``)."""
        sock, wait = self._client, self._client_poll
        if sock is None or wait is None:
            return 0
        try:
            if not wait.poll(_FAST_WAIT_MS):
                return 0
            n = sock.recv_into(buf)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                return 0
            self._drop_client(self._pending, f"receive error: {e}")
            return 0
        if not n:
            self._drop_client(self._pending, "peer closed the connection")
            return 0
        self.statistics.bytes_received += n
        return n

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._client is not None:
            self._drop_client([], "closed")
        if self._held is not None:
            self._held[0].close()
            self._held = None
        if self._listening:
            self._sel.unregister(self._listener)
            self._listening = False
        self._listener.close()
        self._sel.close()

    def __enter__(self) -> "TcpServer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _update_listener(self) -> None:
        """Poll the listener while there is a client (to refuse newcomers) or a client may be taken;
        otherwise newcomers wait in the backlog (after a disconnect, until ``accept_peers()``)."""
        if self._closed:
            return
        want = self._client is not None or self._accepting
        if want and not self._listening:
            self._sel.register(self._listener, selectors.EVENT_READ, "listen")
        elif not want and self._listening:
            self._sel.unregister(self._listener)
        self._listening = want

    def _drain_client(self, events: list[Event]) -> None:
        """Read what the current client has sent so far: an EOF in it ends it (a restarting autopilot
        closed the old connection before opening the new one)."""
        for _ in range(64):  # bounded: a client streaming faster than we read is alive
            if self._client is None or not self._read(events):
                return

    def _refuse(self, sock: socket.socket, addr: Any, events: list[Event]) -> None:
        self.statistics.refused_connections += 1
        try:
            sock.close()
        except OSError:
            pass
        events.append(("refused", addr))

    def _take(self, sock: socket.socket, addr: Any, events: list[Event]) -> None:
        sock.setblocking(False)
        if hasattr(select, "poll"):  # recv_into's wait on this client alone
            self._client_poll = select.poll()
            self._client_poll.register(sock, select.POLLIN)
        else:
            self._client_poll = None
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except OSError:
            pass
        self._client, self._peer = sock, addr
        self._out.clear()
        self._sel.register(sock, selectors.EVENT_READ, "client")
        self._want = selectors.EVENT_READ
        self.statistics.connections += 1
        self._update_listener()
        events.append(("connected", addr))

    def _settle_held(self, events: list[Event]) -> None:
        """The held newcomer: the next peer once the old one is gone and the owner accepts; refused when
        the old one is still there at the deadline."""
        held = self._held
        if held is None:
            return
        if self._client is None:
            if self._accepting:
                self._held = None
                self._take(held[0], held[1], events)
            return  # kept, unread, until accept_peers()
        self._drain_client(events)
        if self._client is not None and self._clock() >= held[2]:
            self._held = None
            self._refuse(held[0], held[1], events)  # one peer at a time: never queued to take over later
        elif self._client is None:
            self._settle_held(events)

    def _on_listener(self, events: list[Event]) -> None:
        if self._client is not None:
            self._drain_client(events)
        while True:
            if self._client is None and (not self._accepting or self._held is not None):
                return  # made safe first (or the held one goes first): the connection waits in the backlog
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if self._client is None:
                self._take(sock, addr, events)
            elif self._held is None:
                # a client is active: a second peer, or the old one's restart whose EOF is still on its way
                self._held = (sock, addr, self._clock() + self.restart_grace_s)
            else:
                self._refuse(sock, addr, events)

    def _read(self, events: list[Event]) -> bool:
        """One recv from the client; True when it returned data (there may be more)."""
        sock = self._client
        assert sock is not None
        try:
            data = sock.recv(_RECV_SIZE, _DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as e:
            self._drop_client(events, f"receive error: {e}")
            return False
        if not data:
            self._drop_client(events, "peer closed the connection")
            return False
        self.statistics.bytes_received += len(data)
        events.append(("data", data))
        return True

    def _flush(self, events: list[Event]) -> None:
        sock = self._client
        if sock is None:
            return
        while self._out:
            try:
                n = sock.send(self._out, _DONTWAIT)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    break
                self._drop_client(events, f"send error: {e}")
                return
            self.statistics.bytes_sent += n
            del self._out[:n]
        want = selectors.EVENT_READ | (selectors.EVENT_WRITE if self._out else 0)
        if want != self._want:  # an epoll_ctl only when the interest changes (not on every step's send)
            self._sel.modify(sock, want, "client")
            self._want = want

    def _drop_client(self, events: list[Event], reason: str) -> None:
        sock = self._client
        if sock is None:
            return
        self.statistics.bytes_dropped += len(self._out)
        self._out.clear()
        try:
            self._sel.unregister(sock)
        except (KeyError, ValueError):
            pass
        sock.close()
        self._client, self._peer, self._client_poll = None, None, None
        self._accepting = False  # the next client only after accept_peers() (the vehicle made safe)
        self._update_listener()
        events.append(("disconnected", reason))


class UdpEndpoint:
    """Bound UDP socket with one peer at a time (the first address heard); see the module docstring."""

    def __init__(self, host: str = "127.0.0.1", port: int = 4560, peer_timeout_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.statistics = TransportStatistics()
        self.peer_timeout_s = peer_timeout_s
        self._clock = clock
        self._heard = 0.0  # clock of the peer's latest datagram
        self._accepting = True
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, port))
            self._sock.setblocking(False)
        except OSError:
            self._sock.close()
            raise
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._sock, selectors.EVENT_READ)
        self._peer: Any = None
        self._closed = False

    @property
    def port(self) -> int:
        return self._sock.getsockname()[1]

    @property
    def connected(self) -> bool:
        return self._peer is not None

    @property
    def peer(self) -> Any:
        return self._peer

    @property
    def accepting(self) -> bool:
        return self._accepting

    def accept_peers(self) -> None:
        """The next datagram from any address may make a new peer (the vehicle was made safe)."""
        self._accepting = True

    def poll(self, timeout_s: float) -> list[Event]:
        if self._closed:
            return []
        events: list[Event] = []
        if not self._sel.select(max(0.0, timeout_s)):
            return events
        st = self.statistics
        while True:
            try:
                data, addr = self._sock.recvfrom(_RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break  # e.g. ICMP port unreachable from a vanished peer: keep serving
            now = self._clock()
            if addr != self._peer:
                if self._peer is not None:
                    silent = now - self._heard
                    if silent <= self.peer_timeout_s:
                        st.foreign_datagrams += 1  # one peer at a time: another sender is ignored
                        continue
                    events.append(("disconnected", f"peer {self._peer} silent for {silent:.1f} s"))
                    self._peer = None
                    self._accepting = False
                if not self._accepting:
                    st.foreign_datagrams += 1  # the vehicle is being made safe: nobody is taken yet
                    continue
                self._peer = addr
                st.connections += 1
                events.append(("connected", addr))
            self._heard = now
            st.bytes_received += len(data)
            events.append(("data", data))
        return events

    def send(self, data: bytes) -> None:
        if not data:
            return
        if self._peer is None:
            self.statistics.bytes_dropped += len(data)
            return
        # A step's messages fit one datagram; split only what exceeds a UDP payload.
        view = memoryview(data)
        for i in range(0, len(view), 65000):
            chunk = view[i:i + 65000]
            try:
                self.statistics.bytes_sent += self._sock.sendto(chunk, self._peer)
            except OSError:
                self.statistics.bytes_dropped += len(chunk)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._sel.close()
        self._sock.close()

    def __enter__(self) -> "UdpEndpoint":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_server(endpoint: Endpoint) -> TcpServer | UdpEndpoint:
    """The listening transport an endpoint names."""
    if endpoint.scheme == "tcp":
        return TcpServer(endpoint.host, endpoint.port)
    return UdpEndpoint(endpoint.host, endpoint.port)
