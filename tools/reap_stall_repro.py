"""The reduced case of the pinned-chain stall (docs/architecture.md, "One CPU for the chain").

A socket ping-pong runs flat out, pinned to one CPU, as a lockstep pair does. Meanwhile short-lived
children are started, pinned to that CPU and reaped; with ``--proc`` their ``/proc/PID/task/*/children``
entries are read first. Prints each reap slower than 0.5 s and the worst. On Linux 6.18 on the 2-core
development VM (2026-12-17) a reap with ``--proc --pin`` (the 1st, 2nd or 13th) took as long as the
ping-pong had left to run (12-38 s); without ``--proc``, or without ``--pin``, 0 slow reaps in 40-70
tries.

    python tools/reap_stall_repro.py --cpu 1 --seconds 20 --proc --pin

Bounded: the ping-pong stops after ``--seconds``; every process it starts is stopped before it exits.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time

CHILD = ("import threading, time\n"
         "for _ in range(2): threading.Thread(target=time.sleep, args=(0.3,), daemon=True).start()\n"
         "time.sleep(0.15)")


def ping_pong(cpu: int, seconds: float) -> int:
    """Fork a ping-pong pair pinned to ``cpu`` for ``seconds``; the pid of the side that ends it."""
    pid = os.fork()
    if pid:
        return pid
    a, b = socket.socketpair()
    if os.fork() == 0:
        a.close()
        os.sched_setaffinity(0, {cpu})
        while b.recv(64):
            b.send(b"y" * 32)
        os._exit(0)
    b.close()
    os.sched_setaffinity(0, {cpu})
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        a.send(b"x" * 32)
        a.recv(64)
    a.close()
    os.wait()
    os._exit(0)


def read_children_entries(pid: int) -> None:
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/children", encoding="ascii") as f:
            f.read()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cpu", type=int, default=max(os.sched_getaffinity(0)))
    ap.add_argument("--seconds", type=float, default=20.0, help="how long the ping-pong runs")
    ap.add_argument("--tries", type=int, default=50)
    ap.add_argument("--proc", action="store_true", help="read each child's /proc task entries first")
    ap.add_argument("--pin", action="store_true", help="pin each child to --cpu")
    args = ap.parse_args()
    pong = ping_pong(args.cpu, args.seconds)
    worst, slow = 0.0, 0
    try:
        time.sleep(0.5)
        for i in range(args.tries):
            p = subprocess.Popen([sys.executable, "-c", CHILD])
            time.sleep(0.05)
            if args.proc:
                read_children_entries(p.pid)
            if args.pin:
                os.sched_setaffinity(p.pid, {args.cpu})
            while os.waitid(os.P_PID, p.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is None:
                time.sleep(0.01)  # exited: what is left is the reaping
            t0 = time.monotonic()
            p.wait()
            dt = time.monotonic() - t0
            worst = max(worst, dt)
            if dt > 0.5:
                slow += 1
                print(f"reap {i}: {dt:.2f} s", flush=True)
    finally:
        os.waitpid(pong, 0)
    print(f"{args.tries} reaps (--proc {args.proc}, --pin {args.pin}, ping-pong on CPU {args.cpu}): "
          f"{slow} slower than 0.5 s, worst {worst:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
