"""A disarmed ESC lets its motor freewheel, or brakes it to rest; it never reverses it.

EscConfig.disarmed: ``freewheel`` (open windings: no current, the rotor coasts
down on propeller drag and bearing friction) or ``brake`` (windings shorted
until the rotor stops). The spun-down rotor must never cross zero: before this
option existed a disarmed ESC applied 0 V and the lightly damped
electromechanical mode swung a rotor from 468 rad/s on through zero.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

import sim.motor as motor_mod
import sim.simulator as simulator_mod
from bridge.scenario import ScenarioError, load_scenario
from sim.config import EscConfig, GroundConfig, InitialState, SimConfig
from sim.motor import (ESC_BRAKE, ESC_FREEWHEEL, M_CURRENT, M_SPEED, M_VOLTAGE, disarmed_step, esc_tick_params,
                       motor_constants, motor_rk4, steady_state, voltage_for_speed)
from sim.params import ParamError, VehicleParams
from sim.simulator import Simulator
from sim.wind import AeroParams, NoWind

ROOT = Path(__file__).resolve().parents[1]
V = VehicleParams()
MO, KT = V.motor, V.airframe.kappa_tau
C = motor_constants(MO, KT)
DT_ESC = 1.0 / 8000.0
W0 = 468.0  # rad/s, the speed of the report (above hover, 404 rad/s)


def freewheel_analytic(t: np.ndarray, w0: float) -> np.ndarray:
    """Closed form of J dw/dt = -B w - kappa_tau w^2 (w > 0): w0 b e^-bt / (b + k w0 (1 - e^-bt))."""
    b, k = MO.B_m_N_m_s_rad / MO.J_m_kg_m2, KT / MO.J_m_kg_m2
    e = np.exp(-b * t)
    return w0 * b * e / (b + k * w0 * (1.0 - e))


def spun_up_then_disarmed(disarmed: str, duration_ms: int = 500):
    """Open-loop plant held at W0 in the air (ground off), then disarmed: per-ms truth rows."""
    sim = Simulator(V, SimConfig(esc=EscConfig(mode="open_loop", disarmed=disarmed),
                                 ground=GroundConfig(enabled=False)), NoWind(), AeroParams())
    sim.reset(InitialState(position_m=(0.0, 0.0, 100.0), rotor_speed_rad_s=W0))
    sim.set_actuators([voltage_for_speed(W0, MO, KT) / V.battery.voltage_V] * 4)
    sim.advance(100_000)
    w_armed = sim.truth.rotor_speed_rad_s.copy()
    rows = []
    sim.set_actuators([0.7] * 4, armed=False)  # u is ignored while disarmed
    for _ in range(duration_ms):
        sim.advance(1000)
        tr = sim.truth
        rows.append((tr.rotor_speed_rad_s.copy(), tr.motor_current_A.copy(), tr.motor_voltage_V.copy(),
                     tr.battery_current_A))
    w = np.array([r[0] for r in rows])
    return w_armed, w, np.array([r[1] for r in rows]), np.array([r[2] for r in rows]), np.array([r[3] for r in rows])


def time_below(w: np.ndarray, level: float) -> float:
    """First time [s] after disarming (1 ms rows) at which every rotor is below ``level``."""
    return (int(np.argmax(w.max(axis=1) < level)) + 1) * 1e-3


# --------------------------------------------------------------- configuration
def test_default_is_freewheel_and_other_values_are_refused():
    assert EscConfig().disarmed == "freewheel"
    assert EscConfig(disarmed="brake").disarmed == "brake"
    with pytest.raises(ParamError, match="disarmed"):
        EscConfig(disarmed="reverse")


def test_scenario_files_set_it_under_esc():
    path = ROOT / "scenarios" / "ci_smoke.yaml"
    assert load_scenario(path, []).sim_config.esc.disarmed == "freewheel"
    assert load_scenario(path, ["esc.disarmed=brake"]).sim_config.esc.disarmed == "brake"
    with pytest.raises(ScenarioError, match="esc.disarmed"):
        load_scenario(path, ["esc.disarmed=coast"])


# --------------------------------------------------------------- the motor step
@pytest.mark.parametrize("brake", [False, True])
def test_disarmed_step_from_a_loaded_rotor_never_crosses_zero(brake):
    i, w = steady_state(voltage_for_speed(W0, MO, KT), MO, KT)  # 3.6 A at 468 rad/s
    ws, currents = [], []
    for _ in range(8000):  # 1 s
        i, w = disarmed_step(i, w, DT_ESC, C, brake)
        ws.append(w)
        currents.append(i)
    ws, currents = np.array(ws), np.array(currents)
    assert ws.min() >= 0.0 and np.all(np.diff(ws) <= 0.0)  # monotone spin-down, never reversed
    if brake:
        assert ws[-1] == 0.0 and currents[-1] == 0.0  # stopped and released
        assert currents.min() < -10.0  # the short-circuit current brakes it (K_b w / R ~ 24 A at first)
    else:
        assert np.all(currents == 0.0)  # open windings: back-EMF drives no current
    # the 0 V short without the stop would have reversed it: the case the clamp is for
    i, w = steady_state(voltage_for_speed(W0, MO, KT), MO, KT)
    w_min = w
    for _ in range(8000):
        i, w = motor_rk4(i, w, 0.0, DT_ESC, C)
        w_min = min(w_min, w)
    assert w_min < -50.0  # measured -92 rad/s


def test_freewheeling_rotor_follows_the_drag_and_friction_decay_exactly():
    # Open circuit: J dw/dt = -B w - kappa_tau w^2 only, whatever the current was at the cut.
    i, w = 25.0, W0
    t = np.arange(1, 1601) * DT_ESC  # 0.2 s
    out = []
    for _ in t:
        i, w = disarmed_step(i, w, DT_ESC, C, brake=False)
        out.append(w)
    np.testing.assert_allclose(out, freewheel_analytic(t, W0), rtol=1e-9)


# ------------------------------------------------------------------ simulator
def test_simulator_freewheel_coasts_down_with_no_current():
    w_armed, w, i, v, i_bat = spun_up_then_disarmed("freewheel")
    assert np.allclose(w_armed, W0, rtol=1e-6)
    assert w.min() >= 0.0 and np.all(np.diff(w, axis=0) <= 0.0)
    assert np.all(i == 0.0) and np.all(v == 0.0) and np.all(i_bat == 0.0)
    t = np.arange(1, w.shape[0] + 1) * 1e-3
    np.testing.assert_allclose(w[:200, 0], freewheel_analytic(t[:200], w_armed[0]), rtol=1e-8)
    t_half, t_10 = time_below(w, 0.5 * W0), time_below(w, 0.1 * W0)
    print(f"freewheel from {W0} rad/s: half speed after {t_half * 1e3:.0f} ms, 10 % after {t_10 * 1e3:.0f} ms, "
          f"{w[99, 0]:.2f} rad/s at 100 ms, {w[-1, 0]:.1e} rad/s at {w.shape[0]} ms")
    assert 0.010 < t_half < 0.020 and 0.040 < t_10 < 0.070  # drag + friction (J/B = 24.5 ms) only


def test_simulator_brake_stops_the_rotor_faster_and_holds_it_at_rest():
    _, w_b, i_b, v_b, i_bat_b = spun_up_then_disarmed("brake")
    _, w_f, _, _, _ = spun_up_then_disarmed("freewheel")
    assert w_b.min() >= 0.0 and np.all(np.diff(w_b, axis=0) <= 0.0)  # no reversal
    assert np.all(v_b == 0.0) and np.all(i_bat_b == 0.0)  # shorted windings draw nothing from the battery
    t_stop = time_below(w_b, 1e-300)  # every rotor exactly at rest
    assert np.all(w_b[int(round(t_stop * 1e3)) - 1:] == 0.0) and np.all(i_b[-1] == 0.0)
    t_half_b, t_half_f = time_below(w_b, 0.5 * W0), time_below(w_f, 0.5 * W0)
    t_1_f = time_below(w_f, 1.0)
    print(f"brake from {W0} rad/s: half speed after {t_half_b * 1e3:.0f} ms, at rest after {t_stop * 1e3:.0f} ms; "
          f"freewheel: half after {t_half_f * 1e3:.0f} ms, below 1 rad/s after {t_1_f * 1e3:.0f} ms")
    assert t_half_b < 0.5 * t_half_f and t_stop < 0.5 * t_1_f


# ---------------------------------------------- Python ticks == the esc_tick kernel
class ProportionalLaw:
    """A small speed-loop ESC law, with a 'compiled_step' twin that is the same arithmetic."""

    n = 4
    current_ref_A = None

    def __init__(self, offer_kernel: bool) -> None:
        self.offer_kernel = offer_kernel

    def reset(self) -> None:
        pass

    @staticmethod
    def _law(wr, w, v_bat, out) -> None:
        for k in range(4):
            v = MO.K_b_V_s_rad * wr[k] + 0.02 * (wr[k] - w[k])
            out[k] = 0.0 if v < 0.0 else (v_bat if v > v_bat else v)

    def step(self, omega_ref, omega, current, v_bat, dt_s):
        out = np.zeros(4)
        self._law(omega_ref, omega, v_bat, out)
        return out

    def compiled_step(self, dt_s):
        if not self.offer_kernel:
            return None
        return lambda wr, w, i, v_bat, dt, out: self._law(wr, w, v_bat, out)


TICKS = ["python"] + (["numba"] if importlib.util.find_spec("numba") is not None else [])


@pytest.mark.parametrize("tick", TICKS)
@pytest.mark.parametrize("disarmed", ["freewheel", "brake"])
def test_disarmed_ticks_are_bit_identical_in_both_simulator_paths(monkeypatch, disarmed, tick):
    # The simulator's Python loop (disarmed_step) against esc_tick (disarmed_step inlined):
    # run as Python here, and compiled by numba where it is installed.
    if tick == "python":
        monkeypatch.setattr(motor_mod, "_motor_rk4_compiled", motor_rk4)
        monkeypatch.setattr(simulator_mod, "compiled_esc_tick", lambda: motor_mod._esc_tick)
    cfg = SimConfig(esc=EscConfig(mode="speed_loop", disarmed=disarmed), ground=GroundConfig(enabled=False))
    sims = [Simulator(V, cfg, NoWind(), AeroParams(), None, ProportionalLaw(k)) for k in (False, True)]
    for s in sims:
        s.reset(InitialState(position_m=(0.0, 0.0, 50.0)))
    assert sims[0]._esc_compiled() is None and sims[1]._esc_compiled() is not None
    fields = ("rotor_speed_rad_s", "motor_current_A", "motor_voltage_V", "battery_voltage_V",
              "battery_current_A", "thrust_N", "angular_acceleration_rad_s2")
    for u, armed, ms in ((0.55, True, 80), (0.55, False, 40), (0.3, True, 30), (0.0, False, 60)):
        for _ in range(ms):
            for s in sims:
                s.set_actuators([u] * 4, armed=armed)
                s.advance(1000)
            for f in fields:
                assert np.array_equal(getattr(sims[0].truth, f), getattr(sims[1].truth, f)), f
            assert sims[0].truth.rotor_speed_rad_s.min() >= 0.0
    assert np.all(sims[0].truth.rotor_speed_rad_s == 0.0) == (disarmed == "brake")


@pytest.mark.parametrize("output", [ESC_FREEWHEEL, ESC_BRAKE])
def test_esc_tick_kernel_ignores_the_command_and_matches_disarmed_step(monkeypatch, output):
    monkeypatch.setattr(motor_mod, "_motor_rk4_compiled", motor_rk4)
    prm = esc_tick_params(MO, KT, DT_ESC, 11.1, 0.02, output)
    M = np.zeros((5, 3))
    M[M_CURRENT], M[M_SPEED] = (3.6, 0.0, -2.0), (W0, 0.0, 1.0)
    F = np.ones((2, 3), dtype=np.bool_)
    bat = np.array([11.1, 5.0])
    expect = [disarmed_step(i, w, DT_ESC, C, output == ESC_BRAKE) for i, w in zip(M[M_CURRENT], M[M_SPEED])]
    v_new = motor_mod._esc_tick(np.full(3, 9.0), M, F, prm, bat)
    assert [tuple(p) for p in zip(M[M_CURRENT], M[M_SPEED])] == expect
    assert np.all(M[M_VOLTAGE] == 0.0) and not F.any()
    assert v_new == 11.1 and bat[1] == 0.0  # no battery current while disarmed
    with pytest.raises(ValueError):
        esc_tick_params(MO, KT, DT_ESC, 11.1, 0.02, 7)
    # at rest it stays at rest; a rotor nearly stopped with a current that would turn it the
    # other way (motor 3) ends at rest when braked, and coasts on (no current) when freewheeling
    assert expect[1] == (0.0, 0.0)
    assert expect[2] == ((0.0, 0.0) if output == ESC_BRAKE else (0.0, pytest.approx(1.0, rel=1e-2)))
