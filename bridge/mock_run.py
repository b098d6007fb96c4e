"""``quadlink run SCENARIO --mode mock``: the whole MAVLink chain as three processes on loopback.

How it works. The resolved scenario is written to ``out/scenario.yaml`` so the
three programs fly exactly the same thing. Then, on free loopback ports:

1. ``quadlink sim``        — the simulator, HIL TCP server, lockstep, as fast as possible,
                             writing the ground truth after every HIL step (``sim_truth.f64``);
2. ``quadlink autopilot``  — the mock autopilot, HIL TCP client of the simulator
                             (retrying, as PX4 does), MAVLink on UDP to the companion;
3. ``quadlink offboard``   — the paper's controller as a companion program: arms,
                             switches to OFFBOARD, flies the reference, lands, disarms,
                             writing every control step (``offboard.f64``).

Rates and clocks, so that a mock run flies what ``--mode inprocess`` flies:

- the HIL step is the scenario's controller period (``rates.controller_hz``,
  1 kHz in paper_simulink; ``quadlink sim --step-us``), the autopilot follows
  the simulator's step and the companion runs at ``controller_hz``: one
  controller step per HIL step, in lockstep. ``--mode px4`` keeps PX4 SITL's
  4000 us (250 Hz) and runs the companion at 250 Hz;
- the simulator sends ODOMETRY (float local NED) every step, so the estimate
  the mock passes on is the truth without HIL_STATE_QUATERNION's ~1 cm quantum;
- the flight's t = 0 is the take-off, about 1.3 s into simulator time (boot,
  arming, PX4's 1 s setpoint stream before OFFBOARD): the reference starts
  there (the companion's clock) and so does the wind (``--wind-clock
  takeoff``: calm air before the first armed motor command, then the
  scenario's wind at ``t - t_takeoff``), so the gust has the in-process phase;
- the autopilot holds an early step until the companion answers
  (``--wait-companion``) and waits for its setpoint at every step: the run is
  deterministic (byte-identical logs) and as fast as the three programs are.

What still differs from in-process (and why RMS errors agree within a few per
cent, not exactly): the companion gets no aerodynamic-force ("pitot")
measurement over MAVLink, so ``controller.wind_measured`` is off in effect and
the disturbance estimators take the gust; rotor speeds arrive as ESC_STATUS
integer rpm; the controller's ``landed`` input is the autopilot's land
detector (EXTENDED_SYS_STATE) instead of the simulator's contact flag; and
PX4's mixer is in the loop (the companion inverts it exactly, see
``controllers.px4_mixer``).

When the companion exits (or the wall-clock bound runs out) the autopilot and
the simulator are stopped with SIGINT (then SIGKILL), and the two logs are
joined on the HIL clock into the same ``log.f64``/``summary.json``/report as
an in-process run (each log read once: the join, the summary and the report
share what was read), plus the MAVLink link statistics (``summary["mavlink"]``:
per link the messages of each type both ways, sequence drops, CRC and other
parse errors, and the round-trip latencies: TIMESYNC, the lockstep wait for
the companion and the HIL step's wall time; the raw per-program statistics
are under ``mavlink.programs``).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .cpu_affinity import CpuClaim, CpuPolicy, claim_cpu, cpu_idle_ticks, idlest_first
from .faults import LinkFaultConfig
from .logging import (LOG_FILE, OFFBOARD_FILE, TRUTH_FILE, LogWriter, columns_path, log_row_count, read_last_row,
                      read_log, standard_columns)
from .px4_sitl import Px4LaunchError, die_with_parent
from .runner import Progress, RunResult, _write_report, default_out_dir, summarize
from .scenario import Scenario, scenario_to_dict


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


_ROOT = Path(__file__).resolve().parents[1]  # the repository: where ``python -m bridge.cli`` is found


def _start(name: str, args: list[str], out: Path) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(_ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    with open(out / f"{name}.stderr.txt", "w", encoding="utf-8") as err:  # the child keeps its own copy
        return subprocess.Popen([sys.executable, "-m", "bridge.cli", *args], stdout=err, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, cwd=os.getcwd(), env=env, preexec_fn=die_with_parent)


def _wait_ready(ready: Path, proc: subprocess.Popen, bound_s: float) -> None:
    """Until the companion has written its ready file (``quadlink offboard --ready-file``), has exited (the
    chain's checks then say why), or ``bound_s`` has passed."""
    end = time.perf_counter() + bound_s
    while not ready.exists() and proc.poll() is None and time.perf_counter() < end:
        time.sleep(0.02)


def _stop(p: subprocess.Popen, wait_s: float = 5.0, grace_s: float = 0.0) -> int | None:
    """Stop a program: let it exit by itself for ``grace_s``, then SIGINT, then (after ``wait_s``) SIGKILL."""
    if grace_s > 0 and p.poll() is None:
        try:
            p.wait(grace_s)
        except subprocess.TimeoutExpired:
            pass
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(wait_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(wait_s)
    return p.returncode


PX4_STEP_US = 4000  # PX4 SITL's HIL step (250 Hz)
PX4_ODOMETRY_PERIOD_US = 8000  # what PX4 streams to a companion in lockstep, whatever is asked (docs/px4.md)
LANDING_WAIT_S = 60.0  # wall-clock bound on the autopilot's failsafe landing after the companion has gone
SIM_MARGIN_S = 120.0  # vehicle time the simulator runs past the scenario's duration at most


def run_mock(scenario: Scenario, out_dir: str | os.PathLike[str] | None = None, *,
             progress: bool | None = None, write_report: bool = True, wall_timeout_s: float | None = None,
             control_rate_hz: float | None = None, interface: str = "actuators",
             wait_companion_s: float = 10.0, figures: bool = True, cpu: CpuPolicy = "off") -> RunResult:
    """Simulator + mock autopilot + companion, lockstep through the whole chain, as fast as possible.

    The HIL step is the controller period (``control_rate_hz``, default the
    scenario's ``rates.controller_hz``); it must be a whole number of physics
    periods. ``wait_companion_s`` bounds the autopilot's startup gate.
    ``cpu``: where the unpaced lockstep chain runs (``bridge.cpu_affinity``).
    """
    rate = float(control_rate_hz if control_rate_hz is not None else scenario.rates.controller_hz)
    step_us = int(round(1e6 / rate))
    phys_us = scenario.rates.physics_period_us
    if step_us * rate != 1e6 or step_us % phys_us:
        raise ValueError(f"control rate {rate:g} Hz: its period must be a whole number of microseconds and "
                         f"of physics periods ({phys_us} us)")
    hil_port, mav_port = _free_port(socket.SOCK_STREAM), _free_port(socket.SOCK_DGRAM)
    # the companion takes the autopilot's system id (1): only it may change the vehicle's state
    speed, autopilot_args = "0", ["--wait-companion", f"{wait_companion_s:g}", "--mavlink-port", "0",
                                  "--trusted-sysid", "1"]
    if not lockstep_survives(scenario.faults.offboard_link):
        # A lossy or slow offboard link and the lockstep handshake do not mix: every lost datagram would
        # hold the step for the autopilot's 100 ms bound (100 s of wall time for ci_smoke at 10 % loss)
        # and a delay would never be seen by the vehicle. So the companion runs free, as against PX4,
        # and the simulator at real time at most (PX4 SITL's speed), so that the latency the companion
        # adds in vehicle time is its real one. The run is no longer byte-deterministic; its faults
        # are (seeded, on the vehicle clock: bridge.faults).
        speed = "1"
        autopilot_args.append("--no-companion-lockstep")
    not_pinned = "" if speed == "0" else "the chain is paced at real time (a lossy or slow offboard link): not pinned"
    return _run_chain(scenario, out_dir, "mock", f"tcp://127.0.0.1:{hil_port}", f"udp://127.0.0.1:{mav_port}",
                      with_autopilot=True,
                      sim_args=["--speed", speed, "--exit-on-disconnect", "--step-us", str(step_us),
                                "--wind-clock", "takeoff"],
                      autopilot_args=autopilot_args,
                      airframe="quad_x", interface=interface, progress=progress, write_report=write_report,
                      wall_timeout_s=wall_timeout_s, control_rate_hz=rate, step_us=step_us, figures=figures,
                      cpu=cpu, not_pinned=not_pinned)


def lockstep_survives(faults: LinkFaultConfig | None) -> bool:
    """Whether the mock's lockstep handshake with the companion survives these offboard-link faults.

    An outage costs one bounded wait (100 ms of wall time) when it starts, after which the autopilot
    runs on until the companion answers again; duplicates are harmless. Loss, corruption (a lost
    datagram for the receiver), delay, jitter and reordering would cost that wait on every unit hit.
    """
    if faults is None or not faults.active:
        return True
    return not any((faults.loss_fraction, faults.corrupt_fraction, faults.delay_ms, faults.jitter_ms,
                    faults.reorder_fraction))


def run_px4(scenario: Scenario, out_dir: str | os.PathLike[str] | None = None, *,
            progress: bool | None = None, write_report: bool = True, wall_timeout_s: float | None = None,
            control_rate_hz: float = 1e6 / PX4_STEP_US, interface: str = "rates", free_run: bool = False,
            launcher: str | os.PathLike[str] | None = None, version: str = "v1.13", instance: int | None = None,
            mixer: str = "quad_x", speed: float = 0.0, figures: bool = True, cpu: CpuPolicy = "off") -> RunResult:
    """Simulator + companion against PX4 SITL: started here from ``launcher``, or already running.

    With a ``launcher`` (``bridge.px4_sitl``) PX4 runs in ``out/px4`` on
    quadlink's airframe for this vehicle (``bridge/px4/airframes``), on a
    free instance, and is stopped by PID at the end; ``px4.out`` and
    ``px4.ulg`` stay in the run directory. Without one, a PX4 the user
    started on ``instance`` (default 0) is used: it must fly quadlink's
    airframe (or pass ``mixer="quad_w"`` for PX4's iris). ``free_run`` is for
    ``px4_sitl_nolockstep`` builds: the simulator runs at real time and the
    ``actuators`` interface is possible. The companion flies on PX4's
    estimate, with the simulator's ODOMETRY fused as vision when the
    scenario's ``controller.state_source`` is ``ekf2_vision``. The HIL step
    is PX4's 4000 us; the wind starts at the first armed motor command.

    ``speed``: simulated time per wall time in lockstep (0: as fast as PX4
    and the companion go). PX4's lockstep does not wait for the companion:
    ungated, at ~2x under load, the v1.15 run was seen to oscillate (64 deg
    of tilt). So the simulator also waits for the companion's answers (its
    companion gate, ``sim --companion-gate``), which bounds the companion's
    lag in vehicle time whatever the speed, while it answers (``CompanionGate``).

    ``cpu``: where the chain runs, PX4 included (``bridge.cpu_affinity``): only a lockstep PX4 that
    quadlink starts is pinned (a running PX4's CPUs are its own; a free-running one keeps wall time).
    """
    from .px4_sitl import Px4Process

    vision = scenario.controller.state_source == "ekf2_vision"
    out = Path(out_dir) if out_dir is not None else default_out_dir(scenario, f"{scenario.controller.name}-px4")
    px4 = None
    if launcher is not None:
        px4 = Px4Process(launcher, out, version=version, lockstep=not free_run, instance=instance, vision=vision)
        ports = px4.ports
    else:
        from .px4_sitl import Px4Ports

        ports = Px4Ports(0 if instance is None else int(instance))
    sim_args = ["--speed", "1", "--free-run"] if free_run else ["--speed", f"{speed:g}"]
    sim_args += ["--step-us", str(PX4_STEP_US), "--wind-clock", "takeoff",
                 "--odometry-as", "vision" if vision else "mocap",
                 # PX4's simulator module reads neither (SimulatorMavlink::handle_message, v1.13 and v1.15), and
                 # the compiled loop would hand their steps to Python
                 "--stream", "HEARTBEAT=0", "--stream", "ESC_INFO=0"]
    # the rotor speeds and the land detector as often as PX4's ODOMETRY, not twice as often
    offboard_args: list[str] = ["--state-interval-us", str(PX4_ODOMETRY_PERIOD_US)]
    if not free_run:
        # lockstep through the companion too (bridge.mavlink.sim_server.CompanionGate): PX4 does not wait
        gate_port = _free_port(socket.SOCK_DGRAM)
        sim_args += ["--companion-gate", str(gate_port)]
        offboard_args += ["--gate", f"udp://127.0.0.1:{gate_port}"]
    return _run_chain(scenario, out, "px4", f"tcp://127.0.0.1:{ports.hil_tcp}",
                      f"udp://127.0.0.1:{ports.offboard_udp}",
                      with_autopilot=False, sim_args=sim_args, autopilot_args=[], airframe=mixer,
                      interface=interface, progress=progress, write_report=write_report,
                      wall_timeout_s=wall_timeout_s, control_rate_hz=control_rate_hz, step_us=PX4_STEP_US,
                      px4=px4, offboard_args=offboard_args, figures=figures, cpu=cpu,
                      not_pinned=("PX4 runs on the wall clock (--free-run): not pinned" if free_run else
                                  "" if px4 is not None else "PX4 was started outside quadlink: not pinned"),
                      extra={"px4": {"version": version, "lockstep": not free_run,
                                              "instance": ports.instance, "started_by_quadlink": px4 is not None,
                                              "sim_speed": 1.0 if free_run else speed,
                                              "state_source": scenario.controller.state_source}})


def _run_chain(scenario: Scenario, out_dir, mode: str, hil: str, mav: str, *, with_autopilot: bool,
               sim_args: list[str], autopilot_args: list[str], airframe: str, interface: str,
               progress: bool | None, write_report: bool, wall_timeout_s: float | None, control_rate_hz: float,
               step_us: int, px4: Any = None, extra: dict[str, Any] | None = None,
               landing_wait_s: float = LANDING_WAIT_S, offboard_args: list[str] | None = None,
               figures: bool = True, cpu: CpuPolicy = "off", not_pinned: str = "") -> RunResult:
    out = Path(out_dir) if out_dir is not None else default_out_dir(scenario, f"{scenario.controller.name}-{mode}")
    out.mkdir(parents=True, exist_ok=True)
    resolved = out / "scenario.yaml"
    resolved.write_text(yaml.safe_dump(scenario_to_dict(scenario), sort_keys=False))
    for name in (TRUTH_FILE, OFFBOARD_FILE, LOG_FILE):
        # a reused directory: a program that dies before it opens its log must not leave the last run's
        # log to be joined, and the companion's log says when this chain flies
        for stale in (out / name, columns_path(out / name)):
            stale.unlink(missing_ok=True)
    # Generous bound: take-off preparation + flight + landing, at a pessimistic 0.3x real time.
    bound = wall_timeout_s if wall_timeout_s is not None else 60.0 + (scenario.duration_s + 30.0) / 0.3
    # A faulty link gets a proxy (``quadlink proxy``) on the port the connecting end knows; the listening
    # end (the simulator on the HIL link, the companion on the offboard link) moves to a free port.
    faulty = scenario.faults.links()
    sim_hil, comp_mav = hil, mav
    proxies: dict[str, tuple[str, str]] = {}
    if "hil_link" in faulty:
        sim_hil = f"tcp://127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
        proxies["hil_link"] = (hil, sim_hil)
    if "offboard_link" in faulty:
        comp_mav = f"udp://127.0.0.1:{_free_port(socket.SOCK_DGRAM)}"
        proxies["offboard_link"] = (mav, comp_mav)
    procs: dict[str, subprocess.Popen] = {}
    status, error = "completed", ""
    died: dict[str, Any] | None = None  # the first program that exited by itself, too early
    landing_wait: dict[str, Any] | None = None
    bar = Progress(scenario.duration_s, f"{scenario.name}/{scenario.controller.name} ({mode})", progress)
    wall0 = time.perf_counter()
    codes: dict[str, int | None] = {}
    # One CPU for the whole chain once it flies (bridge.cpu_affinity), claimed then, released at the end.
    # ``auto`` pins only a chain that gains from it; a CPU number is the user's choice, always applied.
    pin_wanted = isinstance(cpu, int) or (cpu != "off" and not not_pinned)
    chain_cpu = CpuClaim(cpu, None, "off (--cpu off)" if cpu == "off" else
                         not_pinned or "the run ended before the companion flew: not pinned")
    next_claim_s = 0.0  # wall time (from wall0) of the next try to claim a CPU, once the chain flies
    idle0 = cpu_idle_ticks() if pin_wanted else {}

    class _Stopped(Exception):
        pass

    def _on_signal(signum: int, _frame: Any) -> None:
        raise _Stopped(signal.Signals(signum).name)

    def _early(exited: list[tuple[str, int | None]]) -> None:
        """Programs found gone by themselves: the first cause is the one killed by a signal, else the one
        that failed, else the first (a simulator leaves with code 0 when its autopilot has gone)."""
        nonlocal died, status, error
        if died is not None or not exited:
            return
        rank = {"px4": 0, "autopilot": 0, "offboard": 1, "sim": 2}
        exited = sorted(exited, key=lambda e: (0 if (e[1] or 0) < 0 else 1 if e[1] else 2, rank.get(e[0], 3)))
        name, code = exited[0]
        died = _death_record(name, code, out, time.perf_counter() - wall0)
        died["also_exited"] = [{"process": n, "exit_code": c} for n, c in exited[1:]]
        status, error = "failed", (f"{'PX4' if name == 'px4' else 'quadlink ' + name} {died['how']} at vehicle "
                                   f"time {_fmt_s(died['vehicle_time_s'])}; see "
                                   f"{'px4.out' if name == 'px4' else name + '.stderr.txt'}")

    def _off_cpu() -> None:
        """The chain off its one CPU (before any of it is reaped: see the ``finally`` below)."""
        for name, pid in _chain(procs, px4):
            chain_cpu.unpin(name, pid)

    def _gone() -> list[tuple[str, int | None]]:
        ended = [p for k, p in procs.items() if k != "offboard" and _exited(p)]
        px4_ended = px4 is not None and px4.proc is not None and _exited(px4.proc)
        if not ended and not px4_ended:
            return []
        _off_cpu()
        found = [(k, p.returncode) for k, p in procs.items() if k != "offboard" and p.poll() is not None]
        if px4 is not None and px4.proc is not None and not px4.alive:
            found.append(("px4", px4.proc.returncode))
        return found

    def _others_alive() -> bool:
        return (all(p.poll() is None for k, p in procs.items() if k != "offboard")
                and (px4 is None or px4.alive))

    ready, ready_wait_s = out / "offboard.ready", 0.0  # (--mode px4: the companion's, below)
    old_handlers: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGHUP):  # SIGINT arrives as KeyboardInterrupt
            old_handlers[sig] = signal.signal(sig, _on_signal)
    try:  # every process started is stopped in the finally, whatever fails
        for link, (listen, forward) in proxies.items():
            procs[f"proxy_{link}"] = _start(f"proxy_{link}", [
                "proxy", str(resolved), "--link", link, "--listen", listen, "--forward", forward,
                "--stats", str(out / f"proxy_{link}_stats.json")], out)
        offboard_cmd = ["offboard", str(resolved), "--connect", comp_mav, "--airframe", airframe, "--interface",
                        interface, "--rate", f"{control_rate_hz:g}", "--log", str(out / OFFBOARD_FILE), "--stats",
                        str(out / "offboard_stats.json"), "--timeout", f"{bound:g}", *(offboard_args or [])]

        def companion_ready() -> None:
            nonlocal ready_wait_s
            t_wait = time.perf_counter()
            _wait_ready(ready, procs["offboard"], bound)
            ready_wait_s = time.perf_counter() - t_wait  # (the companion's --timeout runs from here on)

        if mode == "px4":
            # PX4 does not wait for the companion: a companion still compiling its kernels (a cold cache,
            # a changed file) while the simulator and PX4 boot, take off and time out missed the flight
            # (the simulator's 130 s of vehicle time went by in 7.5 s). So PX4 starts once the companion is
            # ready; the simulator meanwhile (nothing steps it before PX4), unless PX4 is already running.
            ready.unlink(missing_ok=True)
            procs["offboard"] = _start("offboard", [*offboard_cmd, "--ready-file", str(ready)], out)
            if px4 is None:
                companion_ready()
        # (a companion gone already: nothing else starts, and the checks below say why)
        if "offboard" not in procs or procs["offboard"].poll() is None:
            # the simulator stops by itself SIM_MARGIN_S of vehicle time past the flight (boot, landing and
            # failsafes take at most ~35 s): a chain whose parent stalls cannot fill the disk
            procs["sim"] = _start("sim", ["sim", str(resolved), "--hil", sim_hil, *sim_args,
                                          "--duration", f"{scenario.duration_s + SIM_MARGIN_S:g}",
                                          "--log", str(out / TRUTH_FILE), "--stats", str(out / "sim_stats.json")],
                                  out)
            if with_autopilot:
                procs["autopilot"] = _start("autopilot", ["autopilot", "--hil", hil, "--mavlink", mav, "--scenario",
                                                          str(resolved), "--airframe", airframe,
                                                          "--seed", str(scenario.seed), "--quiet",
                                                          "--stats", str(out / "autopilot_stats.json"),
                                                          *autopilot_args], out)
            if "offboard" not in procs:
                procs["offboard"] = _start("offboard", offboard_cmd, out)
            if px4 is not None:
                companion_ready()
                if procs["offboard"].poll() is None:
                    if pin_wanted and px4.lockstep:
                        # PX4 starts on the chain's CPU (its threads inherit it); the rest join it once flying
                        chain_cpu = claim_cpu(cpu, prefer=idlest_first(idle0))
                    px4.start(chain_cpu.preexec(die_with_parent))
        for name, pid in _chain(procs, px4):  # where they start (``pin`` records where they move)
            chain_cpu.observe(name, pid)
        off = procs["offboard"]
        while not _exited(off):
            if time.perf_counter() - wall0 > bound + 10 + ready_wait_s:
                status, error = "failed", f"the companion did not finish within {bound:.0f} s of wall time"
                break
            _early(_gone())
            if status == "failed":
                break
            if bar.enabled:  # counting the log's rows costs; only for a bar someone sees
                bar.update(log_row_count(out / OFFBOARD_FILE) / control_rate_hz)
            now_s = time.perf_counter() - wall0
            if (pin_wanted and chain_cpu.pinned_after_s is None and now_s >= next_claim_s
                    and _companion_flies(out)):
                # the chain runs (the companion has logged steps): now onto one CPU, start-up done; the
                # CPU left idlest meanwhile first (another job's core comes last). Every CPU claimed by
                # other runs: tried again every 2 s, as they end.
                next_claim_s = now_s + 2.0
                if chain_cpu.cpu is None:
                    seen = chain_cpu.programs
                    chain_cpu = claim_cpu(cpu, prefer=idlest_first(idle0))
                    chain_cpu.programs.update(seen)
                if chain_cpu.cpu is not None:
                    chain_cpu.pinned_after_s = now_s
                for name, p in procs.items():
                    chain_cpu.pin(name, p.pid)
                if px4 is not None and px4.proc is not None:
                    chain_cpu.observe("px4", px4.proc.pid)
            time.sleep(0.1)
        off_code = _exit_code(off)  # read, not reaped: the companion is reaped after the chain stops
        if status == "completed" and off_code not in (0, None):
            if off_code < 0:  # killed by a signal: it died, it did not give up
                _early([("offboard", off_code)])
            else:
                status, error = ("failed", f"quadlink offboard exited with code {off_code}"
                                 f"{_companion_says(out)}; see offboard.stderr.txt")
        if (off_code is not None and off_code != 0 and status != "interrupted" and landing_wait_s > 0
                and _others_alive()):
            # The companion is gone (it gave up, or died) while the vehicle may still be in the air: the
            # autopilot's failsafe has it (COM_OF_LOSS_T, then COM_OBL_ACT), as on a real vehicle. The run
            # ends when the vehicle is down and disarmed, so its record says how the flight ended.
            landing_wait = _wait_until_safe(out, landing_wait_s, _others_alive)
            _early(_gone())
    except KeyboardInterrupt:
        status, error = "interrupted", "interrupted by the user (Ctrl-C)"
    except Px4LaunchError as e:
        status, error = "failed", str(e)
    except _Stopped as e:
        status, error = "interrupted", f"stopped by {e}"
    finally:
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
        try:
            # Off the one CPU, and the companion reaped only once the rest of the chain has stopped: a
            # process pinned to a CPU that a lockstep pair keeps busy could not be reaped until the
            # pair stopped (reproduced: docs/architecture.md, "One CPU for the chain").
            _off_cpu()
            _stop_chain(procs, px4, codes, with_autopilot)
        finally:
            chain_cpu.release()  # whatever the stops raise (a second Ctrl-C), the CPU is free again
            bar.close()
            ready.unlink(missing_ok=True)
    wall_s = time.perf_counter() - wall0
    # Each log is read once: the join, the summary and the report share these.
    truth, comp = _read_if_there(out / TRUTH_FILE), _read_if_there(out / OFFBOARD_FILE)
    crashed = _join_logs(scenario, out, control_rate_hz, truth=truth, comp=comp)
    log = _read_if_there(out / LOG_FILE)
    if status == "completed" and crashed:
        status = "crashed"
    faults = _fault_stats(out, scenario, proxies)
    flight = _flight_outcome(out, crashed, faults, landing_wait)
    more: dict[str, Any] = {"flight_end": flight["end"], "flight": flight, "early_exit": died}
    if faults:
        more["faults"] = faults
    summary = summarize(scenario, out, status, error, wall_s, _flight_s(log), "" if not crashed else "see sim_truth.f64",
                        extra={"mode": mode, "interface": interface, "control_rate_hz": control_rate_hz,
                               "step_us": step_us, "process_exit_codes": codes, "cpu": chain_cpu.as_dict(),
                               "mavlink": _link_stats(out, step_us), **more, **(extra or {})}, log=log)
    if write_report:
        given = {k: v for k, v in (("offboard", comp), ("sim_truth", truth)) if v}
        _write_report(out, summary, log, figures=figures, run_logs=given)
    return RunResult(out, summary, summary["exit_code"], log)


def _stop_chain(procs: dict[str, subprocess.Popen], px4: Any, codes: dict[str, int | None],
                with_autopilot: bool) -> None:
    """Stop every program of the chain, recording exit codes in ``codes``. The companion first (it is
    done or stuck), then the autopilot; the simulator (--exit-on-disconnect) leaves when the autopilot
    does, writing its log and statistics: it gets a moment for that. PX4 goes before the simulator: a
    lockstep PX4 whose simulator is gone ignores SIGTERM. The proxies go last, so that their statistics
    hold everything they carried."""
    exited = "offboard" in procs and _exited(procs["offboard"])  # reaped last (``_run_chain``'s finally)
    for name in ("offboard", "autopilot"):
        if name in procs and not (name == "offboard" and exited):
            codes[name] = _stop(procs[name])
    if px4 is not None:
        codes["px4"] = px4.stop()
        px4.collect()
    if "sim" in procs:
        codes["sim"] = _stop(procs["sim"], grace_s=5.0 if with_autopilot else 0.0)
    for name in [k for k in procs if k.startswith("proxy_")]:
        codes[name] = _stop(procs[name])
    if exited:
        codes["offboard"] = _stop(procs["offboard"])


def _chain(procs: dict[str, subprocess.Popen], px4: Any) -> list[tuple[str, int]]:
    """(name, pid) of every program of the chain started here, PX4 included."""
    out = [(name, p.pid) for name, p in procs.items()]
    if px4 is not None and px4.proc is not None:
        out.append(("px4", px4.proc.pid))
    return out


def _exited(p: subprocess.Popen) -> bool:
    """Whether ``p`` has exited, without reaping it (``_exit_code``): the companion is reaped only once
    the rest of the chain has stopped."""
    return _exit_code(p) is not None


def _exit_code(p: subprocess.Popen) -> int | None:
    """``p``'s exit code as ``Popen.returncode`` gives it (negative: the signal), read without reaping
    it (``waitid`` with WNOWAIT); None while it runs."""
    if p.returncode is not None:
        return p.returncode
    try:
        info = os.waitid(os.P_PID, p.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    except (AttributeError, OSError):  # reaped elsewhere (ECHILD), or no waitid here: Popen.poll
        return p.poll()
    if info is None:
        return None
    return info.si_status if info.si_code == os.CLD_EXITED else -info.si_status


def _companion_flies(out: Path) -> bool:
    """The companion has logged controller steps: every program of the chain is past its start-up
    (``_run_chain`` removed any log a previous run left in ``out``)."""
    try:
        return os.stat(out / OFFBOARD_FILE).st_size > 0
    except OSError:
        return False


def _read_if_there(path: Path) -> dict[str, np.ndarray]:
    """A log, or {} when it is absent or unreadable (a program that died before writing it)."""
    try:
        return read_log(path)
    except (OSError, ValueError):
        return {}



def _fmt_s(t: float | None) -> str:
    return "unknown" if t is None else f"{t:.3f} s"


def truth_tail(out: Path) -> dict[str, float] | None:
    """The simulator's newest ground-truth row (``sim_truth.f64``, appended as the HIL steps go), or None.

    The last whole row of the file (one seek, one read), so it costs the same however long the run: the
    vehicle time of an event seen from outside (a program that died) and the
    vehicle's state (landed, crashed, motor voltages) while the run goes on.
    """
    return read_last_row(out / TRUTH_FILE)


def _vehicle_safe(row: dict[str, float] | None) -> bool:
    """On the ground with every motor unpowered (disarmed), or crashed: nothing more will happen."""
    if row is None:
        return False
    if row.get("crashed", 0.0) > 0:
        return True
    volts = [v for k, v in row.items() if k.startswith("voltage_") and k.endswith("_V")]
    return row.get("landed", 0.0) > 0 and all(v == 0.0 for v in volts)


def _wait_until_safe(out: Path, wait_s: float, alive: Any) -> dict[str, Any]:
    """Wait (at most ``wait_s`` of wall time) for the vehicle to be down and disarmed; what was seen."""
    t0 = time.perf_counter()
    row = truth_tail(out)
    start = None if row is None else row["time_usec"] * 1e-6
    while not _vehicle_safe(row) and time.perf_counter() - t0 < wait_s and alive():
        time.sleep(0.1)
        row = truth_tail(out)
    return {"vehicle_time_start_s": start, "vehicle_time_end_s": None if row is None else row["time_usec"] * 1e-6,
            "wall_s": time.perf_counter() - t0, "safe": _vehicle_safe(row)}


def _death_record(name: str, code: int | None, out: Path, wall_s: float) -> dict[str, Any]:
    """Who died, how (exit code or signal) and when (the simulator's vehicle time, wall time since the start)."""
    row = truth_tail(out)
    sig = None
    if code is not None and code < 0:
        try:
            sig = signal.Signals(-code).name
        except ValueError:
            sig = f"signal {-code}"
    how = f"was killed by {sig}" if sig else f"exited early (code {code})"
    return {"process": name, "exit_code": code, "signal": sig, "how": how,
            "vehicle_time_s": None if row is None else row["time_usec"] * 1e-6, "wall_s": wall_s}


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _companion_says(out: Path) -> str:
    st = _read_json(out / "offboard_stats.json") or {}
    return f" ({st['result']})" if st.get("result") else ""


def _fault_stats(out: Path, scenario: Scenario, proxies: dict[str, tuple[str, str]]) -> dict[str, Any]:
    """``summary["faults"]``: per faulty link, what was configured and what the proxy did (its counters)."""
    res: dict[str, Any] = {}
    fc = scenario.faults
    for link, cfg in fc.links().items():
        if link not in proxies:
            res[link] = {"config": cfg.as_dict(), "applied": False,
                         "note": "no such link in this run (nothing uses a ground-station link here)"}
            continue
        st = _read_json(out / f"proxy_{link}_stats.json")
        if st is None:
            res[link] = {"config": cfg.as_dict(), "applied": False, "note": "the proxy left no statistics"}
            continue
        dirs = st.get("directions") or {}
        total = {k: sum(int(d.get(k, 0)) for d in dirs.values())
                 for k in ("received", "sent", "dropped", "outage_dropped", "outage_held", "duplicated",
                           "reordered", "corrupted", "delayed", "protected")}
        res[link] = {"config": st.get("config", cfg.as_dict()), "applied": True,
                     "seed": st.get("seed"), "transport": st.get("transport"),
                     "listen": st.get("listen"), "forward": st.get("forward"), "totals": total,
                     "directions": dirs, "outage": st.get("outage"), "events": st.get("events", [])}
    return res


def _flight_outcome(out: Path, crashed: bool, faults: dict[str, Any],
                    landing_wait: dict[str, Any] | None) -> dict[str, Any]:
    """How the flight ended, from every end's record.

    ``end``: "completed" (the companion flew the reference and landed, no
    failsafe), "completed_after_reengaging" (it did, after taking the vehicle
    back from a failsafe's HOLD), "landed_by_failsafe" (down and disarmed after a failsafe of
    the autopilot, whatever the companion believes),
    "landed" (down and disarmed otherwise), "crashed", "in_air" (the run
    stopped with the vehicle flying, e.g. a program died), "landed_armed"
    (on the ground, motors still powered), "on_ground" (it never took off),
    or "unknown" (no ground truth). ``failsafes``: the mock autopilot's own
    count; against PX4, the failsafes seen on a faulty link's heartbeats.
    """
    comp = _read_json(out / "offboard_stats.json") or {}
    ap = _read_json(out / "autopilot_stats.json") or {}
    ap_st = ((ap.get("links") or {}).get("autopilot") or {})
    events = [e for f in faults.values() for e in (f.get("events") or [])]
    failsafe_events = [e for e in events if e.get("event") == "failsafe"
                       or (e.get("event") == "statustext" and "failsafe" in str(e.get("text", "")).lower())]
    failsafes = int(ap_st.get("failsafes", 0)) if ap_st else len(failsafe_events)
    row = truth_tail(out)
    took_off = (_read_json(out / "sim_stats.json") or {}).get("hil", {}).get("first_thrust_us") is not None
    if crashed:
        end = "crashed"
    elif row is None:
        end = "unknown"
    elif comp.get("phase") == "done" and comp.get("result") == "completed" and not failsafes:
        end = "completed"
    elif (comp.get("phase") == "done" and comp.get("result") == "completed"
          and int((comp.get("statistics") or {}).get("reengaged", 0)) > 0):
        end = "completed_after_reengaging"  # a failsafe took the vehicle, the companion took it back
    elif _vehicle_safe(row):
        end = ("landed_by_failsafe" if failsafes else "landed") if took_off else "on_ground"
    else:
        end = "in_air" if row.get("landed", 0.0) == 0 else ("on_ground" if not took_off else "landed_armed")
    return {"end": end, "failsafes": failsafes, "failsafe_events": failsafe_events,
            "companion_phase": comp.get("phase"), "companion_result": comp.get("result"),
            "final_vehicle_time_s": None if row is None else row["time_usec"] * 1e-6,
            "landing_wait": landing_wait, "vehicle_events": events}


def _flight_s(log: dict[str, np.ndarray]) -> float:
    """The joined log's last time [s] (0 when it has no row)."""
    t = log.get("t_s")
    return float(t[-1]) if t is not None and t.size else 0.0


def _link_stats(out: Path, step_us: int) -> dict[str, Any]:
    """The MAVLink statistics of a chain run: per link both ends' counters, and the round trips.

    ``hil`` is simulator <-> autopilot (PX4 in px4 mode, whose side is not
    known), ``api`` autopilot <-> companion. Per end: messages sent and
    received per type, frames, sequence drops (gaps in the peer's sequence
    numbers), CRC errors and other parse errors. Round trips: TIMESYNC
    (companion <-> autopilot, host clock), the lockstep wait (autopilot:
    ODOMETRY out to the answering setpoint in) and the HIL step's wall time
    (simulator: one step = sensors out, the whole chain, actuators back).
    """
    programs: dict[str, Any] = {}
    for name in ("sim", "autopilot", "offboard"):
        p = out / f"{name}_stats.json"
        try:
            programs[name] = json.loads(p.read_text())
        except (OSError, ValueError):
            programs[name] = None
    sim, ap, off = programs["sim"], programs["autopilot"], programs["offboard"]
    ap_links = (ap or {}).get("links") or {}

    def end(link: dict[str, Any] | None) -> dict[str, Any] | None:
        if not link:
            return None
        return {"messages_sent": link.get("messages_out", {}), "messages_received": link.get("messages_in", {}),
                "frames_sent": link.get("frames_out", 0), "frames_received": link.get("frames_in", 0),
                "drops": link.get("drops", 0), "bad_crc": link.get("bad_crc", 0),
                "parse_errors": sum(int(link.get(k, 0)) for k in ("bad_length", "decode_errors", "unknown_id")),
                "garbage_bytes": link.get("garbage_bytes", 0)}

    def totals(ends: dict[str, Any]) -> dict[str, int]:
        known = [e for e in ends.values() if e is not None]
        return {k: sum(int(e[k]) for e in known) for k in ("drops", "bad_crc", "parse_errors")}

    def ms(us: float | None) -> float | None:
        return None if us is None or us != us else us * 1e-3

    hil_ends = {"simulator": end((sim or {}).get("link")), "autopilot": end(ap_links.get("hil"))}
    hil: dict[str, Any] = {"step_us": step_us, **totals(hil_ends), "ends": hil_ends}
    if sim:
        steps = int((sim.get("hil") or {}).get("steps", 0))
        hil["steps"] = steps
        hil["step_round_trip_ms_mean"] = ms(sim["wall_time_s"] * 1e6 / steps) if steps else None
        hil["stale_actuator_messages"] = (sim.get("hil") or {}).get("stale_actuator_messages")
        tm = sim.get("timing") or {}
        if tm and sim.get("wall_time_s"):
            # the autopilot's (PX4's) share of the wall time: sensors out -> its answer; the simulator's own
            wall = float(sim["wall_time_s"])
            hil["autopilot_share_of_wall"] = tm.get("autopilot_answer_wait_s", 0.0) / wall
            hil["simulator_share_of_wall"] = tm.get("simulator_compute_s", 0.0) / wall
            if tm.get("simulator_cpu_s") is not None:
                # the simulator process's CPU time (physics, MAVLink, sockets, truth log) per wall second
                hil["simulator_cpu_share_of_wall"] = tm["simulator_cpu_s"] / wall
                hil["simulator_cpu_per_step_ms"] = 1e3 * tm["simulator_cpu_s"] / steps if steps else None
            if tm.get("simulator_system_cpu_s") is not None:
                # of it, the kernel's: the sockets' floor (docs/px4.md)
                hil["simulator_system_cpu_share_of_wall"] = tm["simulator_system_cpu_s"] / wall
                hil["simulator_system_cpu_per_step_us"] = (1e6 * tm["simulator_system_cpu_s"] / steps
                                                           if steps else None)
            hil["autopilot_answer_mean_ms"] = tm.get("autopilot_answer_mean_ms")
            hil["simulator_step_mean_ms"] = tm.get("simulator_step_mean_ms")
        if steps:
            # each quadlink program's CPU time (user + system, while it served) per HIL step: where a
            # lockstep chain's step goes (a PX4 in the chain reports none)
            cpu = {"sim": tm.get("simulator_cpu_s"), "autopilot": (ap or {}).get("cpu_s"),
                   "offboard": (off or {}).get("cpu_s")}
            hil["cpu_per_step_us"] = {k: 1e6 * float(v) / steps for k, v in cpu.items() if v is not None}
    api_ends = {"autopilot": end(ap_links.get("mavlink0")), "companion": end((off or {}).get("link"))}
    api: dict[str, Any] = {**totals(api_ends), "ends": api_ends}
    st = (off or {}).get("statistics") or {}
    if st:
        api["timesync_round_trip_ms"] = {"count": st.get("rtt_count", 0), "mean": ms(st.get("rtt_mean_us")),
                                         "max": ms(st.get("rtt_max_us"))}
    a = ap_links.get("autopilot") or {}
    if a:
        matched = int(a.get("companion_matched", 0))
        api["lockstep_round_trip_ms"] = {
            "matched": matched, "timeouts": a.get("companion_timeouts", 0),
            "mean": ms(a["companion_wait_total_us"] / matched) if matched else None,
            "max": ms(a.get("companion_wait_max_us"))}
    return {"hil": hil, "api": api, "programs": programs}


def clock_offset_us(truth: dict[str, np.ndarray]) -> float:
    """The autopilot's clock minus the simulator's, measured on the HIL link (median; 0 when unknown).

    In lockstep every HIL_ACTUATOR_CONTROLS carries the time of the HIL_SENSOR
    it answers (0). PX4 built without lockstep stamps its host monotonic clock
    (~1,600 s here), and so do the ODOMETRY messages the companion logs.
    """
    off = truth.get("autopilot_clock_offset_us")
    if off is None:
        return 0.0
    off = off[np.isfinite(off)]
    return float(np.median(off)) if len(off) else 0.0


def _join_logs(scenario: Scenario, out: Path, control_rate_hz: float, *,
               truth: dict[str, np.ndarray] | None = None, comp: dict[str, np.ndarray] | None = None) -> bool:
    """Join the simulator's truth and the companion's steps into ``log.f64``; True if the vehicle crashed.

    ``truth``/``comp``: ``sim_truth.f64`` and ``offboard.f64`` already read (read here when None).

    The columns are an in-process run's (bridge.runner): the standard ones, the controller's telemetry
    (``ctl_`` where a name is also a standard column), the true channel variations delta_c and the ESC
    law's estimators, so that the same figures are drawn. delta_c is what the estimator integrates: the
    mean true acceleration over the companion's next step minus the controller's model acceleration.
    """
    from .runner import CHANNELS
    from .truthlog import motor_estimator_columns

    n = scenario.plant.airframe.n_rotors
    std = list(standard_columns(n))
    truth = truth if truth is not None else _read_if_there(out / TRUTH_FILE)
    comp = comp if comp is not None else _read_if_there(out / OFFBOARD_FILE)
    known = set(std) | {"time_usec", "sp_0", "sp_1", "sp_2", "sp_3", "saturated", "u_1", "u_2", "u_3", "u_4",
                        "vx_ref_m_s", "vy_ref_m_s", "vz_ref_m_s", "psi_ref_rad"}
    tel = [c for c in comp if c not in known]  # the controller's telemetry, as the companion logged it
    tel_cols = [f"ctl_{c}" if c in std else c for c in tel]
    model = [f"model_acc_{c}" for c in CHANNELS]
    delta_cols = [f"delta_{c}" for c in CHANNELS] if all(m in comp for m in model) else []
    motor_cols = [c for c in motor_estimator_columns(n) if c in truth]
    cols = std + tel_cols + delta_cols + motor_cols
    writer = LogWriter(out / LOG_FILE, cols)
    crashed = False
    try:
        if not truth or not comp or len(comp.get("t_s", ())) == 0 or len(truth.get("time_usec", ())) == 0:
            return bool(truth and len(truth.get("crashed", ())) and truth["crashed"].max() > 0)
        crashed = bool(truth["crashed"].max() > 0)
        flying = np.flatnonzero((comp["t_s"] >= -1e-9) & (comp["t_s"] <= scenario.duration_s + 1e-9))
        t_truth = truth["time_usec"]
        offset = clock_offset_us(truth)
        omega_max = scenario.vehicle.motor.omega_max_rad_s
        idx = {c: i for i, c in enumerate(cols)}
        # The truth the companion's measurement came from: the HIL step at its time_usec. Steps before
        # the first truth row (none in practice) are left out. Column by column over all rows at once:
        # the same element-wise arithmetic as one row at a time, so the same bytes.
        js_all = np.searchsorted(t_truth, comp["time_usec"][flying] - offset, side="right") - 1
        keep = js_all >= 0
        ks, js = flying[keep], js_all[keep]
        if len(ks) == 0:  # no step the companion flew has a truth row: an empty log, as before
            return crashed
        block = np.full((len(ks), len(cols)), np.nan)
        block[:, 0] = comp["t_s"][ks]
        for c in std + motor_cols:
            if c in truth and c != "time_usec":
                block[:, idx[c]] = truth[c][js]
        if len(flying) > 1 and keep[0]:
            # the first row carries the wind of the first step, as an in-process log's does
            for c in std:
                if c.startswith("wind_") and c in truth:
                    block[0, idx[c]] = truth[c][min(int(js[0]) + 1, len(t_truth) - 1)]
        for a in ("x", "y", "z"):
            ref = comp[f"{a}_ref_m"][ks]
            block[:, idx[f"{a}_ref_m"]] = ref
            block[:, idx[f"e{a}_m"]] = block[:, idx[f"{a}_m"]] - ref
            if f"v{a}_ref_m_s" in comp:
                block[:, idx[f"v{a}_ref_m_s"]] = comp[f"v{a}_ref_m_s"][ks]
        for c in ("psi_ref_rad", "phi_d_rad", "theta_d_rad"):
            if c in comp:
                block[:, idx[c]] = comp[c][ks]
        for c in ("U1_N", "U2_N", "U3_N", "U4_N_m"):
            block[:, idx[c]] = comp[c][ks]
        for c, name in zip(tel, tel_cols):
            block[:, idx[name]] = comp[c][ks]
        for i in range(1, n + 1):
            u = comp.get(f"u_{i}")
            if u is not None:
                uk = u[ks]
                block[:, idx[f"omega_ref_{i}_rad_s"]] = uk * omega_max
                block[:, idx[f"sat_motor_{i}"]] = np.where((uk <= 0.0) | (uk >= 1.0), 1.0, 0.0)
        if delta_cols:
            # delta_c: the mean true acceleration over the companion's next step (the next flying step's
            # HIL step, when it is a later one) minus the controller's model acceleration
            nxt = np.append(js_all[1:], -1)[keep]  # the next flying step's truth row; none for the last
            has = nxt > js
            j1, j2 = js[has], nxt[has]
            vel6 = np.column_stack([truth[c] for c in ("vx_m_s", "vy_m_s", "vz_m_s", "p_rad_s", "q_rad_s", "r_rad_s")])
            acc = (vel6[j2] - vel6[j1]) / ((t_truth[j2] - t_truth[j1]) * 1e-6)[:, None]
            for ch, (dc, mc) in enumerate(zip(delta_cols, model)):
                block[has, idx[dc]] = acc[:, ch] - comp[mc][ks[has]]
        writer.write_rows(block)
    finally:
        writer.close()
    return crashed
