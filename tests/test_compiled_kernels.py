"""The numba kernels compute what the Python code computes, and are compiled once per machine.

controllers.motor_loop has two implementations of the ESC law (Python loops,
``_law_step_kernel`` compiled); sim.simulator runs its ESC ticks either in a
Python loop or with the compiled law plus ``sim.motor.esc_tick``. Same inputs
must give the same numbers: the equivalence bound is 1e-12 relative for the
law and 1e-9 for a whole closed-loop log (measured: bit-identical), and
QUADLINK_NO_JIT=1 is the one switch between them.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import controllers.motor_loop as motor_loop
from bridge.runner import build_simulator, run_inprocess
from bridge.scenario import load_scenario
from controllers.motor_loop import MotorLoopGains, make_motor_loop
from sim.motor import compiled_esc_tick, motor_constants, motor_rk4
from sim.params import ParameterFactors, VehicleParams
from sim.simulator import Simulator
from sim.wind import make_wind

ROOT = Path(__file__).resolve().parents[1]
NOMINAL = VehicleParams()
W_HOVER = NOMINAL.airframe.hover_rotor_speed_rad_s
V_BAT = NOMINAL.battery.voltage_V
DT = 1.0 / 8000.0

# Module-level warm-up: the kernels are loaded (or compiled, on a fresh
# checkout) once for this file, not per test.
_t0 = time.perf_counter()
make_motor_loop("robust", NOMINAL, None, 4, compiled=True).step(np.full(4, W_HOVER), np.zeros(4), np.zeros(4),
                                                                 V_BAT, DT)
compiled_esc_tick()
WARMUP_S = time.perf_counter() - _t0


def trajectory_reference(t: float) -> np.ndarray:
    """Four rotors doing different things: a sine about hover, a step beyond what the battery
    can reach (V clipped at V_bat), a staircase, and a spin-up then cut to 0 (V clipped at 0)."""
    return np.array([W_HOVER + 80.0 * math.sin(2 * math.pi * 3 * t),
                     1000.0 if t < 0.15 else 300.0,
                     W_HOVER + (60.0 if t % 0.1 > 0.05 else 0.0),
                     500.0 if 0.05 < t < 0.2 else 0.0])


def compare_laws(name: str, gains: MotorLoopGains, plant: VehicleParams, steps: int) -> int:
    """Run the Python and the compiled law side by side on the same measurements; returns the
    number of steps where any output differed in any bit (0 = bit-identical)."""
    py = make_motor_loop(name, NOMINAL, gains, 4, compiled=False)
    jit = make_motor_loop(name, NOMINAL, gains, 4, compiled=True)
    assert not py.compiled and jit.compiled
    c = motor_constants(plant.motor, plant.airframe.kappa_tau)
    w = np.array([W_HOVER, 0.0, 350.0, 0.0])
    i = np.array([2.9, 0.0, 2.2, 0.0])
    wr = np.zeros(4)
    rows_py, rows_jit, flags_py, flags_jit = [], [], [], []
    for k in range(steps):
        t = k * DT
        if k % 8 == 0:  # the frame controller's 1 kHz staircase
            wr[:] = trajectory_reference(t)
        if k == steps // 2:  # disarm/arm in the middle: both restart from the measured speed
            py.reset()
            jit.reset()
        v_bat = V_BAT - 0.3 * math.sin(40.0 * t)  # battery sag changes the clip level
        Vp = py.step(wr, w, i, v_bat, DT)
        Vj = jit.step(wr, w, i, v_bat, DT)
        for law, V, rows, flags in ((py, Vp, rows_py, flags_py), (jit, Vj, rows_jit, flags_jit)):
            rows.append(np.concatenate((V, law.current_ref_A, law.xi_omega.ravel(), law.xi_current.ravel(),
                                        law.integrals.ravel(), law.omega_ref_filtered_rad_s.ravel(),
                                        law.current_ref_rate_A_s)))
            flags.append(np.concatenate((law.voltage_saturated, law.current_limited)))
        for m in range(4):  # the plant, driven by the Python law's voltages
            i[m], w[m] = motor_rk4(i[m], w[m], Vp[m], DT, c)
    a, b = np.array(rows_py), np.array(rows_jit)
    # V, i_ref, xi_w1, xi_w2, xi_i1, xi_i2, I_ew, I_ei, r, r_dot, r_ddot, di_ref/dt: 1e-12 relative
    # to each quantity's scale (near-zero samples of a signed quantity have no relative error of their own)
    scale = np.abs(a).reshape(steps, -1, 4).max(axis=(0, 2)).repeat(4)
    err = np.abs(b - a) / np.maximum(np.abs(a) + scale, 1e-300)  # xi = 0 throughout for nominal
    assert err.max() <= 1e-12, (np.unravel_index(err.argmax(), err.shape), err.max())
    assert np.array_equal(np.array(flags_py), np.array(flags_jit))
    return int(np.count_nonzero((a != b).any(axis=1)))


@pytest.mark.parametrize("name", ["nominal", "robust"])
def test_compiled_law_matches_the_python_law_on_a_saturating_trajectory(name):
    plant = NOMINAL.perturbed(ParameterFactors(K_m=1.05, B_m=1.05, J_m=1.05, L=1.10, C_D=1.2))
    diff_steps = compare_laws(name, MotorLoopGains(), plant, 3000)
    print(f"{name}: steps not bit-identical: {diff_steps} / 3000")
    assert diff_steps == 0  # measured: every step bit-identical (same operations, same order)


def test_compiled_law_matches_at_the_current_limit():
    # a fast prefilter asks for more than the ESC current limit: the i_ref clamp and its anti-windup
    fast = MotorLoopGains(reference_filter_rad_s=3000.0)
    law = make_motor_loop("robust", NOMINAL, fast, 4, compiled=True)
    seen = np.zeros(4, dtype=bool)
    w, i = np.zeros(4), np.zeros(4)
    c = motor_constants(NOMINAL.motor, NOMINAL.airframe.kappa_tau)
    for _ in range(200):
        V = law.step(np.full(4, 800.0), w, i, V_BAT, DT)
        seen |= law.current_limited
        for m in range(4):
            i[m], w[m] = motor_rk4(i[m], w[m], V[m], DT, c)
    assert seen.all()  # the branch is exercised ...
    assert compare_laws("robust", fast, NOMINAL, 1500) == 0  # ... and matches there too


def test_compiled_step_is_the_same_law_without_the_wrapper():
    a = make_motor_loop("robust", NOMINAL, None, 4, compiled=True)
    b = make_motor_loop("robust", NOMINAL, None, 4, compiled=True)
    fn = b.compiled_step(DT)
    w, i, out = np.full(4, 380.0), np.full(4, 2.5), np.zeros(4)
    for k in range(50):
        wr = np.full(4, W_HOVER + k)
        fn(wr, w, i, V_BAT, DT, out)
        assert np.array_equal(out, a.step(wr, w, i, V_BAT, DT))
    assert np.array_equal(a.xi_omega, b.xi_omega) and np.array_equal(b.voltage_V, out)
    assert make_motor_loop("robust", NOMINAL, None, 4, compiled=False).compiled_step(DT) is None
    with pytest.raises(ValueError):
        a.step(np.zeros(3), w, i, V_BAT, DT)  # compiled code has no bounds checks: refused here


def simulator(compiled: bool, gains: MotorLoopGains) -> Simulator:
    sc = load_scenario(ROOT / "scenarios" / "paper_simulink.yaml", [])
    law = make_motor_loop("robust", sc.vehicle, gains, 4, compiled=compiled)
    # an ESC whose hardware current limit (12 A) is below what the law allows itself (30 A)
    plant = replace(sc.plant, motor=replace(sc.plant.motor, current_limit_A=12.0))
    sim = Simulator(plant, sc.sim_config, make_wind(sc.wind), sc.aero, None, law, np.random.default_rng(1))
    sim.reset(sc.initial)
    return sim


def test_simulator_esc_ticks_match_with_and_without_the_compiled_kernels():
    # Throttle steps that hit every branch of the tick: the law's voltage clipped high (full
    # throttle from rest) and low (cut to idle), the plant-side current limit (12 A hardware
    # limit), battery sag, and a disarm (0 V, law reset) in between.
    gains = MotorLoopGains(reference_filter_rad_s=3000.0)
    sims = [simulator(False, gains), simulator(True, gains)]
    assert sims[0]._esc_compiled() is None and sims[1]._esc_compiled() is not None
    seen_vsat = seen_isat = False
    fields = ("rotor_speed_rad_s", "motor_current_A", "motor_voltage_V", "current_ref_A", "omega_ref_rad_s",
              "voltage_saturated", "current_saturated", "battery_voltage_V", "battery_current_A", "thrust_N")
    for u, armed, ms in ((1.0, True, 60), (0.1, True, 60), (0.45, True, 40), (0.45, False, 10),
                         (0.7, True, 60)):
        for _ in range(ms):
            for sim in sims:
                sim.set_actuators(np.full(4, u), armed=armed)
                sim.advance(1000)
            a, b = sims[0].truth, sims[1].truth
            for f in fields:
                assert np.array_equal(getattr(a, f), getattr(b, f)), f  # bit-identical
            # the law clips V to [0, v_bat] itself (the simulator's own clip is a backstop)
            seen_vsat |= bool(sims[1].esc_law.voltage_saturated.any())
            seen_isat |= bool(b.current_saturated.any())
    assert seen_vsat and seen_isat


def read_numbers(path: Path) -> np.ndarray:
    from bridge.logging import read_log

    log = read_log(path)
    return np.column_stack(list(log.values()))


def test_closed_loop_log_is_the_same_with_and_without_jit(tmp_path, monkeypatch):
    sc = load_scenario(ROOT / "scenarios" / "ci_smoke.yaml", ["duration_s=0.5"])
    for flag in (True, False):
        monkeypatch.setattr(motor_loop, "JIT_ENABLED", flag)  # what QUADLINK_NO_JIT=1 sets at import
        assert build_simulator(sc).esc_law.compiled is flag
        r = run_inprocess(sc, tmp_path / str(flag), progress=False, write_report=False)
        assert r.summary["status"] == "completed"
    jit, py = read_numbers(tmp_path / "True" / "log.f64"), read_numbers(tmp_path / "False" / "log.f64")
    assert jit.shape == py.shape and jit.shape[0] == 501
    np.testing.assert_allclose(jit, py, rtol=1e-9, atol=1e-12, equal_nan=True)
    # measured: byte-identical
    assert (tmp_path / "True" / "log.f64").read_bytes() == (tmp_path / "False" / "log.f64").read_bytes()


def test_quadlink_no_jit_selects_python_everywhere_and_never_imports_numba():
    code = ("import sys, numpy as np; import controllers.motor_loop as m; from bridge.runner import build_simulator;"
            "from bridge.scenario import load_scenario;"
            "sim = build_simulator(load_scenario('scenarios/ci_smoke.yaml', []));"
            "sim.set_actuators(np.full(4, 0.4)); sim.advance(2000);"
            "print(m.JIT_ENABLED, sim.esc_law.compiled, sim._esc_compiled() is None, 'numba' in sys.modules)")
    env = dict(os.environ, QUADLINK_NO_JIT="1", PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    assert out == ["False", "False", "True", "False"]
    assert motor_loop.JIT_ENABLED  # this process: numba installed, switch not set


def test_kernels_compile_once_then_load_from_the_cache(tmp_path):
    # Two fresh processes sharing an empty cache: the first compiles, the second only loads.
    code = ("import json, time, numpy as np; t0 = time.perf_counter();"
            "from controllers.motor_loop import make_motor_loop, _compiled_law_kernel;"
            "from sim.motor import compiled_esc_tick; from sim.params import VehicleParams;"
            "import sim.motor as sm; t1 = time.perf_counter();"
            "law = make_motor_loop('robust', VehicleParams(), None, 4, compiled=True);"
            "law.step(np.full(4, 400.0), np.zeros(4), np.zeros(4), 11.1, 1.25e-4);"
            "M = np.zeros((5, 4)); M[1] = 400.0;"
            "prm = sm.esc_tick_params(VehicleParams().motor, VehicleParams().airframe.kappa_tau, 1.25e-4, 11.1, 0.01);"
            "compiled_esc_tick()(np.full(4, 5.0), M, np.zeros((2, 4), dtype=np.bool_), prm, np.array([11.1, 0.0]));"
            "t2 = time.perf_counter();"
            "ks = (_compiled_law_kernel(), compiled_esc_tick());"
            "print(json.dumps({'first_call_s': t2 - t1,"
            " 'hits': sum(sum(k.stats.cache_hits.values()) for k in ks),"
            " 'misses': sum(sum(k.stats.cache_misses.values()) for k in ks)}))")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path), PYTHONPATH=str(ROOT))
    env.pop("QUADLINK_NO_JIT", None)
    runs = [json.loads(subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                                      text=True, timeout=120, check=True).stdout) for _ in range(2)]
    print(f"first call: cold compile {runs[0]['first_call_s']:.2f} s, from cache {runs[1]['first_call_s']:.2f} s; "
          f"this module's warm-up {WARMUP_S:.2f} s")
    assert runs[0]["misses"] >= 2 and runs[0]["hits"] == 0  # law kernel and ESC tick compiled
    assert runs[1]["misses"] == 0 and runs[1]["hits"] >= 2  # ... and only loaded by the next process
    assert any(tmp_path.rglob("*.nbi")) and any(tmp_path.rglob("*.nbc"))
