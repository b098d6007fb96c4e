"""A PX4-like autopilot on a raw loopback socket, for the simulator's HIL tests (tests/test_hil_socket.py,
tests/test_sim_steady_loop.py): heartbeat, then one HIL_ACTUATOR_CONTROLS per HIL_SENSOR, each a fixed
function of the step number (``answer``, so two runs answer alike), with ``extra[k]`` (each alone, in a
segment of its own) before the k-th answer. Every byte received is kept; other messages go to ``other``."""

from __future__ import annotations

import socket
import time

from bridge.mavlink.core import MavlinkConnection

TIMEOUT_S = 10.0


class LockstepPeer:
    def __init__(self, port: int, extra: dict[int, list[bytes]] | None = None) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT_S)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.conn = MavlinkConnection(1, 1)
        self.extra = extra or {}
        self.received = bytearray()
        self.times: list[int] = []
        self.other: list = []
        self.sock.sendall(self.conn.send(self.conn.mav.heartbeat_encode(2, 12, 0, 0, 3)))

    def answer(self, k: int, t_us: int) -> bytes:
        raise NotImplementedError

    def _read(self, deadline: float, what: str) -> list:
        assert time.monotonic() < deadline, what
        data = self.sock.recv(65536)
        assert data, "the server closed the connection"
        self.received += data
        self.conn.receive_data(data)
        return list(self.conn.events())

    def run(self, steps: int) -> None:
        """Answer HIL_SENSOR until ``steps`` have been answered in all."""
        deadline = time.monotonic() + TIMEOUT_S
        while len(self.times) < steps:
            for msg in self._read(deadline, f"no HIL_SENSOR after {len(self.times)} steps"):
                if msg.get_type() != "HIL_SENSOR":
                    self.other.append(msg)
                    continue
                k = len(self.times)
                for b in self.extra.get(k, []):
                    self.sock.sendall(b)
                    time.sleep(0.002)  # a segment of its own
                self.sock.sendall(self.answer(k, msg.time_usec))
                self.times.append(msg.time_usec)

    def settle(self) -> None:
        """Read up to the next HIL_SENSOR without answering it: the server then waits for its answer."""
        deadline = time.monotonic() + TIMEOUT_S
        while True:
            if any(m.get_type() == "HIL_SENSOR" for m in self._read(deadline, "no HIL_SENSOR")):
                return

    def close(self) -> None:
        self.sock.close()
