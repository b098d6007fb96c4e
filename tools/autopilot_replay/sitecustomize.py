"""Record or replay the mock autopilot core's calls (tools/autopilot_replay.py puts this on PYTHONPATH).

Only the ``quadlink autopilot`` process acts on it, and only when QUADLINK_AP_RECORD or
QUADLINK_AP_REPLAY names a file: the server's calls into the sans-IO core (bytes in, the host clock, the
timers, what it asks to send) are recorded with their results, or replayed into a new core built the
same way (the same boot time) with the sockets left out, its outputs compared byte for byte.
"""

import os
import sys

_REC, _REP = os.environ.get("QUADLINK_AP_RECORD"), os.environ.get("QUADLINK_AP_REPLAY")


def _install() -> None:
    import json
    import pickle
    import time

    import bridge.mavlink.autopilot_server as srv

    names = ("receive_hil", "receive_mavlink", "data_to_send_hil", "data_to_send", "get_timer", "handle_timer",
             "hil_connected", "hil_disconnected")
    outputs = ("data_to_send_hil", "data_to_send")
    real_now = srv._now_us

    def recording(core, *a, **k):
        log = []
        for n in names:
            f = getattr(core, n)

            def wrapped(*args, _f=f, _n=n):
                r = _f(*args)
                log.append((_n, args, r))
                return r

            setattr(core, n, wrapped)
        try:
            return srv._serve(core, *a, **k)
        finally:
            with open(_REC, "wb") as fh:
                pickle.dump(log, fh)

    def replaying(core, hil, links, **_k):
        with open(_REP, "rb") as fh:
            log = pickle.load(fh)
        lp = None
        lines = os.environ.get("QUADLINK_AP_LINES")
        if lines:  # line_profiler on the named functions (module:Qualified.name, comma-separated)
            import importlib

            from line_profiler import LineProfiler

            lp = LineProfiler()
            for spec in lines.split(","):
                mod, _, qual = spec.partition(":")
                obj = importlib.import_module(mod)
                parts = qual.split(".")
                for p in parts[:-1]:
                    obj = getattr(obj, p)
                fn = getattr(obj, parts[-1])
                setattr(obj, parts[-1], lp(fn))
        calls = [(getattr(core, n), args, r, n in outputs) for n, args, r in log]
        prof = None
        if os.environ.get("QUADLINK_AP_CPROFILE"):  # cProfile of the whole replay, to that file
            import cProfile

            prof = cProfile.Profile()
            prof.enable()
        t0, c0 = time.perf_counter(), time.process_time()
        bad = 0
        for f, args, r, check in calls:
            got = f(*args)
            if check and got != r:
                bad += 1
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if prof is not None:
            prof.disable()
            prof.dump_stats(os.environ["QUADLINK_AP_CPROFILE"])
        if lp is not None:
            with open(_REP + ".lines.txt", "w") as fh:
                lp.print_stats(stream=fh, output_unit=1e-6)
        cycles = core.statistics.cycles
        result = {"calls": len(calls), "cycles": cycles, "wall_us_per_cycle": 1e6 * dt / max(cycles, 1),
                  "cpu_us_per_cycle": 1e6 * dc / max(cycles, 1), "output_mismatches": bad}
        with open(_REP + ".result.json", "w") as fh:
            json.dump(result, fh)
        st = core.link_statistics()
        st["udp"] = {}
        return srv.AutopilotRunResult("replayed", dt, core.t_us, st, 0, dc)

    srv._serve = srv.serve_autopilot
    srv.serve_autopilot = recording if _REC else replaying
    if _REC:
        def now_recorded() -> int:
            v = real_now()
            with open(_REC + ".boot", "w") as fh:
                json.dump({"now_us": v, "argv": sys.argv[1:]}, fh)
            return v

        srv._now_us = now_recorded
    else:
        with open(_REP + ".boot") as fh:
            boot = json.load(fh)["now_us"]
        srv._now_us = lambda: boot


if (_REC or _REP) and sys.orig_argv[1:4] == ["-m", "bridge.cli", "autopilot"]:
    _install()
