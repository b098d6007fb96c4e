"""The compiled PX4 cascade computes what Px4PidController computes, step for step.

``px4_pid_step(P, S, meas, ref, t, cmd, tel)`` with ``(P, S) =
pack_px4_pid(controller)`` must give, at every step, the ActuatorCommand
(u, U, rotor_speed_ref_rad_s, saturated) and the telemetry of
``controller.step(meas, ref, t)`` / ``controller.telemetry()`` fed the same
inputs: on closed-loop flights of the scenarios' px4_pid controllers, on
seeded random near-hover sequences, and on saturating ones (tens of metres of
error, upside-down and exactly inverted attitudes, rates of 20 rad/s, time
jumping back and forward), for every configuration the class has: thrust model
factor fitted / 0 / 1, hover thrust given, yaw weight 0 and 1, the D-term
Butterworth on and off (rate below twice its cutoff), feed-forward and D
gains, a high tilt limit, PX4's quad_x and quad_w mixer tables.

Tolerance: 1e-12 relative, 1e-12 absolute near zero. Measured: bit-identical
on every step of every sequence (compiled and QUADLINK_NO_JIT=1). The exactness
rests on reproducing numpy's small dot products (OpenBLAS: a chain of fused
multiply-adds), its 4x4 matrix-vector order and CPython's math.hypot
(controllers/px4_pid_kernel.py).
"""

from __future__ import annotations

import math
import zlib
from pathlib import Path

import numpy as np
import pytest

import controllers.px4_pid as px4_pid
from bridge.runner import build_controller, build_simulator, with_controller
from bridge.scenario import load_scenario
from controllers.kernel_layout import (M_EUL, M_POS, M_RATES, M_VEL, MEAS_SIZE, R_ACC, R_POS, R_VEL, R_YAW,
                                       R_YAW_RATE, REF_SIZE, cmd_size)
from controllers.px4_mixer import Px4Mixer
from controllers.px4_pid import Px4Gains, Px4PidController, make_px4_pid
from controllers.px4_pid_kernel import TELEMETRY_SIZE, pack_px4_pid, px4_pid_step
from controllers.reference import make_reference
from controllers.reference_kernel import pack_reference, reference_sample
from controllers.types import FlatReference, FrameMeasurement
from sim.params import VehicleParams

ROOT = Path(__file__).resolve().parents[1]
NOMINAL = VehicleParams()
N = NOMINAL.airframe.n_rotors
TEL_NAMES = Px4PidController._TELEMETRY
COLUMNS = ([f"u{i}" for i in range(N)] + [f"U{i}" for i in range(4)] + [f"omega_ref{i}" for i in range(N)]
           + [f"saturated{i}" for i in range(N)] + list(TEL_NAMES))
SAT = TEL_NAMES.index("px4_mixer_saturation")

# Branches of the Python reference that the sequences must reach (recorded by wrapping its helpers).
BRANCHES: set[str] = set()


@pytest.fixture(autouse=True)
def record_branches(monkeypatch):
    """Wrap px4_pid's geometry helpers to record which of their branches the inputs took."""
    cxy, dcm, qb = px4_pid._constrain_xy, px4_pid._dcm_to_quat, px4_pid._quat_between

    def constrain_xy(v0, v1, vmax):
        s, d = v0 + v1, v1 - v0
        n0 = math.hypot(v0[0], v0[1])
        BRANCHES.add("xy:inside" if math.hypot(s[0], s[1]) <= vmax else "xy:pos-over" if n0 >= vmax else
                     "xy:parallel" if math.hypot(d[0], d[1]) < 0.001 else "xy:pos-zero" if n0 < 0.001 else
                     "xy:general")
        return cxy(v0, v1, vmax)

    def dcm_to_quat(R):
        i = 0 if R[0, 0] >= R[1, 1] else 1
        i = 2 if R[2, 2] > R[i, i] else i
        BRANCHES.add("dcm:trace" if R[0, 0] + R[1, 1] + R[2, 2] > 0.0 else f"dcm:{i}")
        return dcm(R)

    def quat_between(src, dst):
        cr = np.cross(src, dst)
        BRANCHES.add("qb:opposite" if math.sqrt(cr @ cr) < 1e-5 and src @ dst < 0.0 else "qb:general")
        return qb(src, dst)

    monkeypatch.setattr(px4_pid, "_constrain_xy", constrain_xy)
    monkeypatch.setattr(px4_pid, "_dcm_to_quat", dcm_to_quat)
    monkeypatch.setattr(px4_pid, "_quat_between", quat_between)


class SideBySide:
    """One controller and its kernel, fed the same inputs; rows of every output, both ways."""

    def __init__(self, controller: Px4PidController) -> None:
        controller.reset()
        self.c = controller
        self.P, self.S = pack_px4_pid(controller)
        self.meas = np.zeros(MEAS_SIZE + N)
        self.ref = np.zeros(REF_SIZE)
        self.cmd = np.zeros(cmd_size(N))
        self.tel = np.zeros(TELEMETRY_SIZE)
        self.py: list[np.ndarray] = []
        self.jit: list[np.ndarray] = []

    def step(self, fm: FrameMeasurement, fr: FlatReference, t: float):
        m, r = self.meas, self.ref
        m[M_POS:M_POS + 3], m[M_VEL:M_VEL + 3] = fm.position_m, fm.velocity_m_s
        m[M_EUL:M_EUL + 3], m[M_RATES:M_RATES + 3] = fm.euler_rad, fm.body_rates_rad_s
        r[R_POS:R_POS + 3], r[R_VEL:R_VEL + 3], r[R_ACC:R_ACC + 3] = fr.position_m, fr.velocity_m_s, \
            fr.acceleration_m_s2
        r[R_YAW], r[R_YAW_RATE] = fr.yaw_rad, fr.yaw_rate_rad_s
        cmd = self.c.step(fm, fr, t)
        self.py.append(np.concatenate((cmd.u, cmd.U, cmd.rotor_speed_ref_rad_s, cmd.saturated, self.c.telemetry())))
        self.cmd[:] = np.nan  # every output must be written
        self.tel[:] = np.nan
        px4_pid_step(self.P, self.S, m, r, t, self.cmd, self.tel)
        self.jit.append(np.concatenate((self.cmd, self.tel)))
        return cmd

    def reset(self) -> None:
        """Controller reset, kernel re-packed from it (the one construction path)."""
        self.c.reset()
        self.P, self.S = pack_px4_pid(self.c)

    def assert_equal(self) -> np.ndarray:
        py, jit = np.array(self.py), np.array(self.jit)
        assert py.shape == jit.shape and len(py) > 0
        bad = ~np.isclose(jit, py, rtol=1e-12, atol=1e-12)
        if bad.any():
            k, j = np.argwhere(bad)[0]
            raise AssertionError(f"{bad.any(axis=1).sum()} of {len(py)} steps differ; first at step {k}, "
                                 f"{COLUMNS[j]}: kernel {jit[k, j]!r} vs Python {py[k, j]!r}")
        return py


def random_inputs(rng: np.random.Generator, saturating: bool, fm: FrameMeasurement, fr: FlatReference,
                  kp_xy: float) -> None:
    """Near-hover noise, or large-signal inputs with the corner cases PX4's geometry code branches on."""
    if not saturating:
        fm.position_m[:] = fr.position_m + rng.normal(0.0, 0.3, 3)
        fm.velocity_m_s[:] = rng.normal(0.0, 0.5, 3)
        fm.euler_rad[:] = rng.normal(0.0, 0.1, 3)
        fm.euler_rad[2] = fr.yaw_rad + rng.normal(0.0, 0.2)
        fm.body_rates_rad_s[:] = rng.normal(0.0, 0.5, 3)
        fr.velocity_m_s[:] = rng.normal(0.0, 0.3, 3)
        fr.acceleration_m_s2[:] = rng.normal(0.0, 0.5, 3)
        fr.yaw_rate_rad_s = float(rng.normal(0.0, 0.2))
        return
    case = int(rng.integers(0, 8))
    fm.position_m[:] = rng.normal(0.0, 20.0, 3)
    fm.velocity_m_s[:] = rng.normal(0.0, 8.0, 3)
    fm.euler_rad[:] = (rng.uniform(-math.pi, math.pi), rng.uniform(-1.5, 1.5), rng.uniform(-math.pi, math.pi))
    fm.body_rates_rad_s[:] = rng.normal(0.0, 20.0, 3)
    fr.position_m[:] = rng.normal(0.0, 20.0, 3)
    fr.velocity_m_s[:] = rng.normal(0.0, 10.0, 3)
    fr.acceleration_m_s2[:] = rng.normal(0.0, 15.0, 3)
    fr.yaw_rad = float(rng.uniform(-4.0, 4.0))
    fr.yaw_rate_rad_s = float(rng.normal(0.0, 5.0))
    if case == 1:  # exactly upside down, asked to hover level: opposite thrust axes
        fm.euler_rad[:] = (math.pi, 0.0, float(rng.uniform(-3, 3)))
        fr.velocity_m_s[:] = 0.0
        fr.acceleration_m_s2[:] = 0.0
        fr.position_m[:] = fm.position_m
    elif case == 2:  # on the position set point, fast feed-forward: position part ~ 0
        fr.position_m[:] = fm.position_m
        fr.velocity_m_s[:2] = rng.normal(0.0, 15.0, 2)
    elif case == 3:  # feed-forward equal to the position part, both over half the limit
        fr.position_m[:2] = fm.position_m[:2] + rng.uniform(7.0, 11.0) / kp_xy * np.array([1.0, 0.5])
        fr.velocity_m_s[:2] = kp_xy * (fr.position_m[:2] - fm.position_m[:2])
    elif case == 4:  # hard horizontal acceleration, yaw about half a turn: large desired rotations
        fr.acceleration_m_s2[:2] = rng.normal(0.0, 60.0, 2)
        fr.acceleration_m_s2[2] = rng.uniform(-30.0, 5.0)
        fr.yaw_rad = float(rng.uniform(-4.0, 4.0))
    elif case == 5:  # free fall asked for: thrust at its minimum
        fr.acceleration_m_s2[2] = -40.0
    elif case == 6:  # the vehicle where it should be, level, rotor-limited rates only
        fm.position_m[:] = fr.position_m
        fm.euler_rad[:2] = 0.0


def next_time(rng: np.random.Generator, t: float, dt: float, irregular: bool) -> float:
    if not irregular:
        return t + dt
    r = rng.random()
    if r < 0.05:
        return t  # the same instant again (dt clamped to 0.125 ms)
    if r < 0.08:
        return t - 0.01  # backwards
    if r < 0.11:
        return t + 0.7  # a gap (dt clamped to 20 ms)
    return t + dt * rng.uniform(0.5, 1.5)


def drive(controller: Px4PidController, steps: int, seed: int) -> np.ndarray:
    """Alternating near-hover and saturating stretches, one reset half way; returns the Python rows."""
    sbs = SideBySide(controller)
    rng = np.random.default_rng(seed)
    fm, fr = FrameMeasurement(), FlatReference()
    fr.position_m[:] = (1.0, 1.0, 1.0)
    dt = 1.0 / controller.rate_hz
    kp_xy = controller.gains.mpc_xy_p
    t = float(rng.uniform(0.0, 5.0))
    for k in range(steps):
        saturating = (k // 150) % 2 == 1
        random_inputs(rng, saturating, fm, fr, kp_xy)
        t = next_time(rng, t, dt, saturating)
        sbs.step(fm, fr, t)
        if k == steps // 2:
            sbs.reset()
    return sbs.assert_equal()


CONFIGS = {
    "defaults_250Hz": lambda: make_px4_pid(NOMINAL),
    "thrust_linear_f0": lambda: make_px4_pid(NOMINAL, Px4Gains(thr_mdl_fac=0.0), 400.0),
    "f1_hover_yaw0_ff_d": lambda: make_px4_pid(NOMINAL, Px4Gains(
        thr_mdl_fac=1.0, mpc_thr_hover=0.3, mc_yaw_weight=0.0, mc_rollrate_ff=0.05, mc_pitchrate_ff=0.04,
        mc_yawrate_ff=0.1, mpc_z_vel_d_acc=0.3, mc_yawrate_d=0.01, mc_rr_int_lim=0.05), 1000.0),
    "no_dgyro_filter_yaw1_tilt89": lambda: make_px4_pid(NOMINAL, Px4Gains(
        mc_yaw_weight=1.0, mpc_tiltmax_air=89.0, mpc_thr_min=0.0, mpc_thr_max=0.8, mpc_xy_vel_max=3.0,
        mpc_thr_xy_marg=0.0), 50.0),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_kernel_equals_the_controller_on_random_and_saturating_inputs(name: str) -> None:
    py = drive(CONFIGS[name](), 1200, seed=zlib.crc32(name.encode()))
    sat = py[:, len(COLUMNS) - len(TEL_NAMES) + SAT].astype(int)
    assert (sat != 1).any() and (sat == 1).any(), "the mixer both saturated and did not"


def test_quad_w_mixer_table_equals_the_controller() -> None:
    """PX4's other quad geometry (the iris's 4w table) in place of quad_x."""
    c = make_px4_pid(NOMINAL)
    c.mixer = Px4Mixer("quad_w", c.scaling.thrust_model_factor)
    drive(c, 1200, seed=7)


def test_every_geometry_branch_was_compared() -> None:
    """The sequences above reached every branch of PX4's geometry helpers (so each was compared)."""
    want = {"xy:inside", "xy:pos-over", "xy:parallel", "xy:pos-zero", "xy:general", "dcm:trace", "dcm:0",
            "dcm:1", "dcm:2", "qb:opposite", "qb:general"}
    if not want <= BRANCHES:  # run standalone: drive the configurations first
        for name in sorted(CONFIGS):
            drive(CONFIGS[name](), 1200, seed=zlib.crc32(name.encode()))
    assert want <= BRANCHES, f"never reached: {sorted(want - BRANCHES)}"


def test_pack_after_reset_is_the_reset_state() -> None:
    c = make_px4_pid(NOMINAL)
    P0, S0 = pack_px4_pid(c)
    drive(c, 300, seed=3)
    c.reset()
    P1, S1 = pack_px4_pid(c)
    assert np.array_equal(P0, P1) and np.array_equal(S0, S1)


def fly(scenario, seconds: float) -> tuple[SideBySide, np.ndarray]:
    """Closed loop on the scenario's plant, flown by the Python controller; the kernel sees the same inputs.

    The reference comes from the reference kernel, checked against the generator on the way.
    """
    sim = build_simulator(scenario, with_sensors=False)
    c = build_controller(scenario)
    assert isinstance(c, Px4PidController)
    sbs = SideBySide(c)
    gen = make_reference(scenario.reference)
    R = pack_reference(gen)
    ref_k = np.zeros(REF_SIZE)
    fm, fr = FrameMeasurement(), FlatReference()
    tr = sim.truth
    period_us = scenario.rates.controller_period_us
    for _ in range(int(seconds * 1e6) // period_us):
        t = sim.t_us * 1e-6
        fm.position_m[:], fm.velocity_m_s[:] = tr.position_m, tr.velocity_m_s
        fm.euler_rad[:], fm.body_rates_rad_s[:] = tr.euler_rad, tr.body_rates_rad_s
        gen.sample(t, fr)
        reference_sample(R, t, ref_k)
        assert np.array_equal(ref_k, np.concatenate((fr.position_m, fr.velocity_m_s, fr.acceleration_m_s2,
                                                     fr.jerk_m_s3, (fr.yaw_rad, fr.yaw_rate_rad_s,
                                                                    fr.yaw_acceleration_rad_s2))))
        cmd = sbs.step(fm, fr, t)
        assert not tr.crashed
        sim.set_actuators(cmd.u, armed=True)
        sim.advance(period_us)
    return sbs, tr.position_m.copy()


def test_paper_simulink_flown_by_px4_pid_matches_step_for_step() -> None:
    """Paper 5.2's run with the baseline swapped in (1 kHz): 6 s, takeoff, step and wind gust."""
    sc = with_controller(load_scenario(ROOT / "scenarios" / "paper_simulink.yaml"), "px4_pid")
    sbs, final = fly(sc, 6.0)
    sbs.assert_equal()
    assert np.linalg.norm(final - 1.0) < 0.3  # it took off and flew to the (1, 1, 1) m step


def test_paper_px4_pid_scenario_matches_step_for_step() -> None:
    """scenarios/paper_px4_pid.yaml (in process, state_source truth, 250 Hz): its whole 20 s."""
    sc = load_scenario(ROOT / "scenarios" / "paper_px4_pid.yaml")
    assert sc.controller.name == "px4_pid" and sc.controller.state_source == "truth"
    sbs, final = fly(sc, sc.duration_s)
    sbs.assert_equal()
    assert np.linalg.norm(final - 1.0) < 0.05


def test_pack_rejects_what_the_kernel_does_not_run() -> None:
    class Tweaked(Px4PidController):
        def _rates(self, w, rate_sp, dt, first):  # a different algorithm
            return super()._rates(w, rate_sp, dt, first) * 0.5

    with pytest.raises(NotImplementedError, match="_rates"):
        pack_px4_pid(Tweaked(NOMINAL))
    with pytest.raises(NotImplementedError):
        pack_px4_pid(object())
    c = make_px4_pid(NOMINAL)
    c.mixer = object()  # not a Px4Mixer
    with pytest.raises(NotImplementedError, match="mixer"):
        pack_px4_pid(c)
