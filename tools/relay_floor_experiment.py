"""The mock chain's hand-over cost, with work between the hops and with spinning waits (docs/architecture.md,
"Where a mock step goes").

Three processes relay one lockstep step as the mock chain does (simulator -TCP- autopilot -UDP-
companion and back, the chain's bytes a step), each busy for ``--work-us`` before each send, waiting
either in poll (the programs' way), spinning on poll(0) for ``--spin-us`` first, or spinning with
sched_yield. Prints the wall time per step; run it with and without ``--pin`` (all three on the last CPU).

    python tools/relay_floor_experiment.py --steps 5000 --work-us 30 [--pin] [--spin-us 60 [--yield]]

Bounded: ``--steps`` steps, every process it forks is reaped before it exits. Linux only (fork, poll).
"""

from __future__ import annotations

import argparse
import os
import select
import socket
import time

SIZES = (444, 331, 55, 93)  # bytes a step: to the autopilot, to the companion, back, to the simulator


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--work-us", type=float, default=0.0, help="busy time before each send")
    ap.add_argument("--spin-us", type=float, default=0.0, help="spin on poll(0) this long before blocking")
    ap.add_argument("--yield", dest="yield_", action="store_true", help="sched_yield while spinning")
    ap.add_argument("--pin", action="store_true", help="all three processes on the last CPU")
    a = ap.parse_args()
    n, pc = a.steps, time.perf_counter
    lst = socket.socket()
    lst.bind(("127.0.0.1", 0))
    lst.listen(1)
    ua = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    uc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ua.bind(("127.0.0.1", 0))
    uc.bind(("127.0.0.1", 0))
    ua.connect(uc.getsockname())
    uc.connect(ua.getsockname())
    if a.pin:
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})

    def work() -> None:
        end = pc() + a.work_us * 1e-6
        while pc() < end:
            pass

    def wait(p: select.poll) -> None:
        if a.spin_us:
            end = pc() + a.spin_us * 1e-6
            while not p.poll(0):
                if pc() > end:
                    break
                if a.yield_:
                    os.sched_yield()
            else:
                return
        if not p.poll(10_000):
            raise SystemExit("the chain stopped")

    def companion() -> None:
        b = bytearray(4096)
        p = select.poll()
        p.register(uc.fileno(), select.POLLIN)
        for _ in range(n):
            wait(p)
            uc.recv_into(b)
            work()
            uc.send(bytes(SIZES[2]))

    def autopilot() -> None:
        c, _ = lst.accept()
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        b = bytearray(4096)
        pt, pu = select.poll(), select.poll()
        pt.register(c.fileno(), select.POLLIN)
        pu.register(ua.fileno(), select.POLLIN)
        for _ in range(n):
            got = 0
            while got < SIZES[0]:
                wait(pt)
                got += c.recv_into(b)
            work()
            ua.send(bytes(SIZES[1]))
            wait(pu)
            ua.recv_into(b)
            work()
            c.send(bytes(SIZES[3]))
        c.close()

    kids = []
    for fn in (companion, autopilot):
        pid = os.fork()
        if pid == 0:
            try:
                fn()
            finally:
                os._exit(0)
        kids.append(pid)
    s = socket.create_connection(lst.getsockname())
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    b = bytearray(4096)
    p = select.poll()
    p.register(s.fileno(), select.POLLIN)
    try:
        t0 = pc()
        for _ in range(n):
            work()
            s.send(bytes(SIZES[0]))
            got = 0
            while got < SIZES[3]:
                wait(p)
                got += s.recv_into(b)
        us = 1e6 * (pc() - t0) / n
    finally:
        s.close()
        for pid in kids:
            os.waitpid(pid, 0)
    how = ("pinned" if a.pin else "unpinned") + (f", spin {a.spin_us:g} us" + (" with yield" if a.yield_ else "")
                                                  if a.spin_us else "")
    print(f"{how}, {a.work_us:g} us of work a hop: {us:.1f} us a step ({1000 / us:.1f}x real time at 1 ms steps)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
