"""The mock run's simulator and autopilot as sans-IO cores wired by hand (no sockets), for the lean-path
tests that feed both a fast and a slow companion the same traffic."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

from bridge.mavlink import autopilot_server as aps
from bridge.mavlink.autopilot import MockAutopilot
from bridge.mavlink.hil import HilConfig, HilSimulatorCore
from bridge.mavlink.sim_server import TakeoffClockWind, _build_simulator
from bridge.scenario import Scenario, load_scenario


def simulator_and_autopilot(scenario: str, overrides: Sequence[str] = (), autopilot_args: Sequence[str] = (),
                            signing: Any = None) -> tuple[Scenario, int, HilSimulatorCore, MockAutopilot]:
    """(scenario, HIL step [us], the simulator's HIL core with the take-off wind clock, the mock autopilot
    configured as ``quadlink autopilot --scenario`` configures it), at the scenario's controller rate."""
    sc = load_scenario(scenario, list(overrides))
    step = int(round(1e6 / sc.rates.controller_hz))
    sim = _build_simulator(sc)
    cores: list = []
    sim.wind = TakeoffClockWind(sim.wind, lambda: cores[0].statistics.first_thrust_us if cores else None)
    hil = HilSimulatorCore(sim, HilConfig.for_step(step))
    cores.append(hil)
    p = argparse.ArgumentParser()
    aps.add_arguments(p)
    cfg, nominal = aps._config_from_args(p.parse_args(["--hil", "tcp://127.0.0.1:4560", "--scenario", scenario,
                                                       "--seed", str(sc.seed), "--wait-companion", "10",
                                                       *autopilot_args]))
    return sc, step, hil, MockAutopilot(cfg, nominal, now_us=0, signing=signing)


def fire_due_timers(cores: Sequence[Any], now_us: int) -> None:
    """Each sans-IO core's timer that is due at host time ``now_us`` fires (what its program's loop does)."""
    for core in cores:
        t = core.get_timer()
        if t is not None and t <= now_us:
            core.handle_timer(now_us)


def lockstep_turn(hil: HilSimulatorCore, ap: MockAutopilot, now_us: int) -> tuple[bytes, bytes]:
    """One lockstep turn between the two cores at host time ``now_us``: the autopilot's HIL bytes to the
    simulator, its step if granted, the step's messages to the autopilot. (those HIL bytes, what the
    autopilot then has for its first API link)."""
    to_sim = ap.data_to_send_hil()
    hil.receive_data(to_sim)
    if hil.ready_to_step():
        hil.step()
    ap.receive_hil(hil.data_to_send(), now_us)
    return to_sim, ap.data_to_send(0)
