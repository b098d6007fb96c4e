"""The mock autopilot's HIL link (bridge.mavlink.autopilot_server.HilClient), on real loopback sockets.

Protocol rule stated here: the autopilot ends the TCP link in order. In lockstep the simulator answers
the autopilot's last HIL_ACTUATOR_CONTROLS with one more step's sensors, which may arrive after the
autopilot has begun to leave; the simulator must still see a FIN (an orderly end), never a reset.
"""

from __future__ import annotations

import socket
import threading
import time

from bridge.mavlink.autopilot_server import HilClient, _Poller
from bridge.mavlink.transport import parse_endpoint


def _connected_pair():
    lst = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    lst.bind(("127.0.0.1", 0))
    lst.listen(1)
    lst.settimeout(5.0)
    poller = _Poller()
    client = HilClient(parse_endpoint(f"tcp://127.0.0.1:{lst.getsockname()[1]}"), poller)
    assert client.maybe_connect(time.monotonic()) or client.sock is not None
    sim, _ = lst.accept()
    sim.settimeout(5.0)
    deadline = time.monotonic() + 5.0
    while not client.connected and time.monotonic() < deadline:  # the non-blocking connect completes
        for _fd, mask in poller.poll_fn(50):
            client.on_event(mask)
    assert client.connected
    return lst, poller, client, sim


def test_sensors_that_arrive_after_the_autopilot_began_to_leave_still_end_the_link_with_a_fin():
    lst, poller, client, sim = _connected_pair()
    outcome: dict[str, object] = {}

    def simulator() -> None:
        try:
            outcome["first"] = sim.recv(4096)  # the autopilot's FIN: b""
            sim.sendall(b"\xfd" * 600)  # the step its last answer granted, sent after that FIN
            time.sleep(0.1)  # a reset, if one comes, is back by now
            sim.sendall(b"\xfd" * 10)  # raises on a reset (EPIPE / ECONNRESET)
            outcome["after"] = sim.recv(4096)
            outcome["ok"] = True
        except OSError as e:
            outcome["error"] = repr(e)
        finally:
            sim.close()  # the simulator's own FIN ends the autopilot's wait

    th = threading.Thread(target=simulator)
    th.start()
    try:
        t0 = time.monotonic()
        client.close(linger_s=2.0)
        waited = time.monotonic() - t0
    finally:
        th.join(5.0)
        poller.close()
        lst.close()
    assert outcome.get("first") == b"", outcome
    assert outcome.get("ok") is True, outcome  # no reset reached the simulator
    assert outcome.get("after") == b""
    assert waited < 1.5  # it left on the simulator's FIN, not at the bound
    assert client.sock is None and not client.connected


def test_leaving_a_simulator_that_never_closes_is_bounded_by_the_linger():
    lst, poller, client, sim = _connected_pair()
    try:
        t0 = time.monotonic()
        client.close(linger_s=0.3)
        waited = time.monotonic() - t0
        assert 0.25 <= waited < 1.0
        assert sim.recv(4096) == b""  # it still got the FIN
    finally:
        sim.close()
        poller.close()
        lst.close()
