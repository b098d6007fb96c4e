"""The compiled frame controller computes bit for bit what NominalController/RobustController compute.

controllers.outer_loop_kernel packs a controller (after reset()) into flat
arrays, and ``outer_loop_step`` is its ``step`` followed by ``telemetry()``.
Each test steps the Python object and the kernel side by side on the same
measurements and compares every output of every step (the ActuatorCommand's
u, U, rotor speed references and saturation flags, and every telemetry
value) bit for bit: measured, they are bit-identical (0 differing bits,
stricter than the contract's 1e-12 relative; -0.0 and 0.0 count as different),
over hover about the reference, errors large enough to saturate the
allocation, the tilt and the rate limits, the landed flag on then off, the
aerodynamic and rotor-speed measurements present and absent, and irregular
measured steps. The one place with a tolerance: a filtered differentiator's
discretisation for a step it has never seen, which the Python class takes
from scipy's expm and the kernel computes itself (agrees to ~1e-15 relative
on the coefficients, asserted 1e-13 of each block's scale; over a run on
fresh steps the states then stay within ~1e-14 relative, and U and the
telemetry within 5e-9 of their scale, asserted 1e-7: the allocation's
rounding tolerance is a discontinuity that an ulp can cross). The same file
passes with QUADLINK_NO_JIT=1 (the kernel as plain Python).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bridge.runner import build_controller, build_simulator, with_controller
from bridge.scenario import load_scenario
from controllers import outer_loop_kernel as olk
from controllers.gains import DifferentiatorGains, LargeSignalGains, OuterLoopGains
from controllers.kernel_layout import cmd_omega_ref, cmd_saturated, cmd_size, cmd_U
from controllers.outer_loop import NominalController, RobustController, make_outer_loop
from controllers.types import FlatReference, FrameMeasurement
from sim.params import VehicleParams

ROOT = Path(__file__).resolve().parents[1]
NOMINAL = VehicleParams()


def vehicle(geometry: str) -> VehicleParams:
    return replace(NOMINAL, airframe=replace(NOMINAL.airframe, geometry=geometry))


def python_outputs(cmd, tel: np.ndarray) -> np.ndarray:
    """The Python step's outputs in the kernel's order (CMD layout, then telemetry)."""
    return np.concatenate((cmd.u, cmd.U, cmd.rotor_speed_ref_rad_s, cmd.saturated.astype(float), tel))


def differing_bits(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mask of entries whose 64 bits differ (so -0.0 != 0.0 and NaN == NaN of the same payload)."""
    return a.view(np.int64) != b.view(np.int64)


class Lockstep:
    """A controller and its packed kernel, stepped on the same measurement and reference."""

    def __init__(self, ctrl) -> None:
        self.ctrl = ctrl
        self.n = ctrl.n_rotors
        self.P, self.S = olk.pack_outer_loop(ctrl)
        self.M, self.R, self.C, self.T = olk.empty_io(self.n)
        self.steps = 0
        self.bad_steps = 0
        self.first_bad: tuple | None = None

    def step(self, meas: FrameMeasurement, ref: FlatReference, t_s: float) -> np.ndarray:
        cmd = self.ctrl.step(meas, ref, t_s)
        a = python_outputs(cmd, self.ctrl.telemetry())
        olk.fill_meas(self.M, meas)
        olk.fill_ref(self.R, ref)
        olk.outer_loop_step(self.P, self.S, self.M, self.R, t_s, self.C, self.T)
        b = np.concatenate((self.C, self.T))
        bad = differing_bits(a, b)
        if bad.any():
            self.bad_steps += 1
            if self.first_bad is None:
                self.first_bad = (self.steps, np.nonzero(bad)[0].tolist(), a[bad].tolist(), b[bad].tolist())
        self.steps += 1
        return b

    def assert_identical(self) -> None:
        assert self.steps > 0
        assert self.bad_steps == 0, f"{self.bad_steps} of {self.steps} steps differ; first {self.first_bad}"


class Drive:
    """A seeded sequence of measurements about a moving reference, in phases of 400 steps.

    The vehicle state is a random walk about the reference (velocities and
    rates correlated with it, as in flight): 'hover' small errors, 'large'
    errors of metres, 0.5 rad and rad/s that saturate the allocation, the
    tilt clamp and the rate limits, 'landed' resting at the ground with the
    landed flag set (then off again). The aerodynamic and rotor-speed
    measurements come and go by phase when ``toggle`` is set. ``follow(tel)``
    after each step makes the attitude and the body rates track the
    controller's tilt and rate demands (phi_d, theta_d and rate - e2 of its
    telemetry), as the attitude loop would: without it the open loop would
    keep the allocation saturated even in hover.
    """

    PHASES = ("landed", "hover", "large", "hover", "landed", "large", "hover")

    def __init__(self, n: int, hover_w: float, seed: int, toggle: bool = True, aero: bool = True) -> None:
        self.rng = np.random.default_rng(seed)
        self.n, self.hover_w, self.toggle, self.aero = n, hover_w, toggle, aero
        self.x = np.zeros(12)  # position, velocity, euler, rates offsets (a random walk)
        self.meas = FrameMeasurement()
        self.ref = FlatReference()
        self.w = np.full(n, hover_w)
        self.F, self.T = np.zeros(3), np.zeros(3)
        self.tilt_d = np.zeros(2)
        self.rate_d = np.zeros(3)

    def follow(self, tel: np.ndarray) -> None:
        self.tilt_d[:] = tel[24:26]  # phi_d_rad, theta_d_rad
        self.rate_d[:] = self.meas.body_rates_rad_s - tel[3:6]  # the rate demands: rate - e2

    def sample(self, k: int, t: float) -> tuple[FrameMeasurement, FlatReference]:
        rng, meas, ref = self.rng, self.meas, self.ref
        phase = self.PHASES[(k // 400) % len(self.PHASES)]
        # Reference: a slow climb and a circle, a yaw that crosses +-pi.
        ref.position_m[:] = (math.cos(0.5 * t), math.sin(0.5 * t), 1.0 + 0.1 * t)
        ref.velocity_m_s[:] = (-0.5 * math.sin(0.5 * t), 0.5 * math.cos(0.5 * t), 0.1)
        ref.acceleration_m_s2[:] = (-0.25 * math.cos(0.5 * t), -0.25 * math.sin(0.5 * t), 0.0)
        ref.jerk_m_s3[:] = (0.125 * math.sin(0.5 * t), -0.125 * math.cos(0.5 * t), 0.0)
        ref.yaw_rad = math.remainder(3.0 + 0.4 * t, 2.0 * math.pi)
        ref.yaw_rate_rad_s, ref.yaw_acceleration_rad_s2 = 0.4, 0.0
        scale = {"hover": 0.003, "large": 1.0, "landed": 0.001}[phase]
        self.x = 0.98 * self.x + scale * rng.normal(size=12) * np.array([0.3] * 3 + [0.5] * 3 + [0.15] * 3 + [1.0] * 3)
        pos = ref.position_m + self.x[0:3]
        if phase == "landed":
            pos[2] = 0.0
        meas.position_m[:] = pos
        meas.velocity_m_s[:] = ref.velocity_m_s + self.x[3:6]
        meas.euler_rad[:] = self.x[6:9] + (self.tilt_d[0], self.tilt_d[1], ref.yaw_rad)
        meas.euler_rad[2] = math.remainder(meas.euler_rad[2], 2.0 * math.pi)
        meas.body_rates_rad_s[:] = self.rate_d + self.x[9:12]
        meas.landed = phase == "landed" and (k % 400) < 300  # on, then off while still near the ground
        self.w[:] = self.hover_w * (1.0 + (0.3 if phase == "large" else 0.02) * rng.normal(size=self.n))
        self.F[:] = rng.normal(size=3) * (3.0 if phase == "large" else 0.3)
        self.T[:] = 0.01 * rng.normal(size=3)
        block = k // 250
        with_rotor = not self.toggle or block % 3 != 2
        with_aero = self.aero and (not self.toggle or block % 4 != 1)
        meas.rotor_speed_rad_s = self.w if with_rotor else None
        meas.aero_force_N = self.F if with_aero else None
        meas.aero_torque_N_m = self.T if with_aero else None
        return meas, ref


def run_lockstep(ctrl, steps: int, seed: int, *, toggle: bool = True, jitter: bool = False) -> Lockstep:
    """Step ``ctrl`` (reset first) and its kernel over the seeded Drive; jitter: irregular measured steps."""
    ctrl.reset()
    ls = Lockstep(ctrl)
    drive = Drive(ctrl.n_rotors, ctrl._hover_w, seed, toggle=toggle)
    rng = np.random.default_rng(seed + 1000)
    t_us = 0
    for k in range(steps):
        meas, ref = drive.sample(k, t_us * 1e-6)
        drive.follow(ls.step(meas, ref, t_us * 1e-6)[cmd_size(ls.n):])
        if jitter:
            # A MAVLink cadence: mostly the nominal period, sometimes late, early or lost.
            t_us += int(rng.choice([1000, 1300, 4000, 700, 8000], p=[0.88, 0.04, 0.04, 0.03, 0.01]))
        else:
            t_us += 1000
    return ls


def gains(**kw) -> OuterLoopGains:
    return OuterLoopGains(**kw)


# Configurations: every option of the classes appears (robust flag, governor
# on/off, shaping, Levant / filtered of order 2 and 3, ground hold on/off,
# both tilt mappings, quad/hex/octo).
PAPER_LAW = LargeSignalGains.linear()
NO_GOVERNOR = replace(LargeSignalGains(), governor_rate_rad_s=0.0)  # shaping on, governor off
CONFIGS = {
    "robust_defaults": (RobustController, "quad_x", gains()),
    "nominal_defaults": (NominalController, "quad_x", gains()),
    "robust_paper_law_levant": (RobustController, "quad_x",
                                gains(large_signal=PAPER_LAW, differentiator=DifferentiatorGains(kind="levant"))),
    "nominal_paper_law_filtered3": (NominalController, "quad_x", gains(large_signal=PAPER_LAW)),
    "robust_shaped_no_governor_filtered2_yaw_rotated": (
        RobustController, "quad_x",
        gains(large_signal=NO_GOVERNOR, differentiator=DifferentiatorGains(filter_order=2),
              tilt_mapping="yaw_rotated")),
    "robust_no_hold_yaw_rotated": (RobustController, "quad_x", gains(ground_hold=False, tilt_mapping="yaw_rotated")),
    "nominal_paper_law_levant_no_hold": (
        NominalController, "quad_x",
        gains(large_signal=PAPER_LAW, differentiator=DifferentiatorGains(kind="levant"), ground_hold=False)),
    "robust_hex": (RobustController, "hex_x", gains()),
    "robust_octo_paper_law_levant": (RobustController, "octo_x",
                                     gains(large_signal=PAPER_LAW, differentiator=DifferentiatorGains(kind="levant"))),
    "nominal_hex_filtered2": (NominalController, "hex_x",
                              gains(large_signal=PAPER_LAW, differentiator=DifferentiatorGains(filter_order=2))),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_every_configuration_is_bit_identical_on_hover_saturation_and_landing(name: str) -> None:
    cls, geometry, g = CONFIGS[name]
    ls = run_lockstep(cls(vehicle(geometry), g), 2800, seed=list(CONFIGS).index(name))
    ls.assert_identical()


def test_the_drive_reaches_what_it_claims() -> None:
    """The sequence is hover (much of it unsaturated) and more: it saturates the allocation, clamps
    the tilt, limits the rates, and holds on the ground, so the comparisons above cover those branches."""
    ctrl = RobustController(NOMINAL, gains())
    ctrl.reset()
    names = ctrl.telemetry_names()
    col = {c: i for i, c in enumerate(names)}
    ls = Lockstep(ctrl)
    drive = Drive(4, ctrl._hover_w, seed=3)
    sat = tilt = rate = hold = free = 0
    for k in range(2800):
        meas, ref = drive.sample(k, k * 1e-3)
        out = ls.step(meas, ref, k * 1e-3)
        tel = out[cmd_size(4):]
        drive.follow(tel)
        sat += out[cmd_saturated(4):cmd_saturated(4) + 4].any()
        free += (drive.PHASES[(k // 400) % 7] == "hover") and not out[cmd_saturated(4):cmd_saturated(4) + 4].any()
        tilt += abs(tel[col["sin_theta_d_raw"]]) >= ctrl._s_max
        rate += tel[col["rate_limited_phi"]] != 0.0
        hold += tel[col["ground_hold"]] == 1.0
    ls.assert_identical()
    print('saturated, tilt-clamped, rate-limited, held, unsaturated hover steps:', sat, tilt, rate, hold, free)
    # Measured (seed 3): 1734 saturated, 534 tilt-clamped, 76 rate-limited, 600 held, 663 unsaturated hover steps.
    assert sat > 500 and tilt > 100 and rate > 20 and hold == 600 and free > 300, (sat, tilt, rate, hold, free)


@pytest.mark.parametrize("kind", ["levant", "filtered"])
def test_irregular_steps_seen_before_are_bit_identical(kind: str) -> None:
    """Measured steps (late, early, lost messages) set the differentiator's step as in Python;
    a step the filter discretised earlier comes from the copied cache, bit for bit."""
    g = gains(large_signal=PAPER_LAW, differentiator=DifferentiatorGains(kind=kind))
    ctrl = RobustController(NOMINAL, g)
    run_lockstep(ctrl, 600, seed=7, jitter=True)  # the Python object discretises the jittered steps
    ctrl.reset()  # reset keeps the cache (and the differentiator's current step): pack copies both
    ls = run_lockstep(ctrl, 600, seed=7, jitter=True)
    ls.assert_identical()


def test_a_step_new_to_the_filter_is_discretised_in_the_kernel_within_tolerance() -> None:
    """A step never seen: the kernel's expm (balanced scaling and squaring) against scipy's.

    Measured: coefficients ~1e-15 relative. Over a run on fresh steps the
    controller states stay ~1e-14 apart; the allocated U and the model
    accelerations within 5e-9 of their scale (12 runs of 2800 steps, seeds
    0-5, nominal and robust), from the allocator's tolerance band
    (1e-9 omega_max^2: inside it a demand is clipped, beyond it the yaw is
    given up), which a 1e-16 difference can cross. Rotor speeds compare
    through their squares (the square root of a demand clipped at 0 turns
    3e-11 rad^2/s^2 into 5e-6 rad/s); saturation flags can flip there.
    """
    for w in (40.0, 150.0):
        for order in (2, 3):
            g = gains(large_signal=PAPER_LAW, differentiator=DifferentiatorGains(bandwidth_rad_s=w, filter_order=order))
            ctrl = NominalController(NOMINAL, g)
            P, _ = olk.pack_outer_loop(ctrl)
            for dt in (0.0007, 0.0013, 0.004, 0.02, 0.05):
                ours = np.zeros(15)
                olk._discretise(P, dt, ours, 0)
                theirs = np.zeros(15)
                olk._put_disc(theirs, 0, ctrl.differentiator._discretise(dt), order)
                # Relative to each block's scale (entries that cancel to ~0 have no relative precision).
                for lo, hi in ((0, 9), (9, 12), (12, 15)):
                    scale = np.abs(theirs[lo:hi]).max()
                    assert np.abs(ours[lo:hi] - theirs[lo:hi]).max() <= 1e-13 * scale, (w, order, dt)
    # And the commands over a jittered run with fresh steps.
    ctrl = RobustController(NOMINAL, gains(large_signal=PAPER_LAW))
    ctrl.reset()
    ls = Lockstep(ctrl)
    drive = Drive(4, ctrl._hover_w, seed=11)
    rng = np.random.default_rng(5)
    t_us, worst, n = 0, 0.0, 4
    wmax2 = NOMINAL.motor.omega_max_rad_s ** 2
    rest = np.r_[cmd_U(n):cmd_U(n) + 4, cmd_size(n):cmd_size(n) + olk.N_TELEMETRY]  # U and telemetry
    for k in range(1500):
        meas, ref = drive.sample(k, t_us * 1e-6)
        b = ls.step(meas, ref, t_us * 1e-6)
        drive.follow(b[cmd_size(n):])
        a = python_outputs(ctrl.cmd, ctrl.telemetry())
        # Rotor speeds through their squares (sqrt of a demand clipped at 0 amplifies), the rest as is.
        w_a, w_b = a[cmd_omega_ref(n):cmd_omega_ref(n) + n], b[cmd_omega_ref(n):cmd_omega_ref(n) + n]
        worst = max(worst, np.abs(w_a ** 2 - w_b ** 2).max() / wmax2)
        ra, rb = a[rest], b[rest]
        with np.errstate(invalid="ignore"):  # inf - inf where both are inf (no shaping: af = at = inf)
            d = np.where(ra == rb, 0.0, np.abs(ra - rb) / np.maximum(1.0, np.abs(ra)))
        worst = max(worst, d.max())
        t_us += int(rng.choice([1000, 1000 + int(rng.integers(1, 900)), 3000 + int(rng.integers(0, 5000))],
                               p=[0.9, 0.07, 0.03]))
    assert ls.bad_steps > 0  # the fresh steps did make a (tiny) difference
    print(f'fresh steps: {ls.bad_steps} of {ls.steps} steps differ, worst {worst:.2e}')
    assert worst < 1e-7, worst


def test_pack_reads_the_whole_state_mid_flight() -> None:
    """Packed in the middle of a flight (no reset: integrators, estimators, governor, timing in
    use), the kernel continues exactly where the object is."""
    ctrl = RobustController(NOMINAL, gains())
    ctrl.reset()
    drive = Drive(4, ctrl._hover_w, seed=21)
    for k in range(700):
        meas, ref = drive.sample(k, k * 1e-3)
        ctrl.step(meas, ref, k * 1e-3)
        drive.follow(ctrl.telemetry())
    ls = Lockstep(ctrl)
    for k in range(700, 1400):
        meas, ref = drive.sample(k, k * 1e-3)
        drive.follow(ls.step(meas, ref, k * 1e-3)[cmd_size(4):])
    ls.assert_identical()


def fly_scenario(scenario, seconds: float) -> Lockstep:
    """The in-process closed loop of bridge.runner (Python controller flying the true plant), with the
    kernel stepped beside it on the same measurements: start on the ground, lift-off, the gust."""
    sim = build_simulator(scenario, with_sensors=False)
    ctrl = build_controller(scenario)
    ctrl.reset()
    ls = Lockstep(ctrl)
    n = sim.n
    wm = scenario.controller.wind_measured
    meas = FrameMeasurement(rotor_speed_rad_s=np.zeros(n), aero_force_N=np.zeros(3) if wm else None,
                            aero_torque_N_m=np.zeros(3) if wm else None)
    ref = FlatReference()
    from controllers.reference import make_reference

    reference = make_reference(scenario.reference)
    tr = sim.truth
    period_us = scenario.rates.controller_period_us
    for _ in range(int(round(seconds * 1e6)) // period_us):
        t_s = sim.t_us * 1e-6
        meas.position_m[:] = tr.position_m
        meas.velocity_m_s[:] = tr.velocity_m_s
        meas.euler_rad[:] = tr.euler_rad
        meas.body_rates_rad_s[:] = tr.body_rates_rad_s
        meas.rotor_speed_rad_s[:] = tr.rotor_speed_rad_s
        meas.landed = tr.landed
        if wm:
            meas.aero_force_N[:] = tr.aero_force_N
            meas.aero_torque_N_m[:] = tr.aero_torque_N_m
        reference.sample(t_s, ref)
        ls.step(meas, ref, t_s)
        sim.set_actuators(ctrl.cmd.u, armed=True)
        sim.advance(period_us)
    assert not tr.landed and tr.position_m[2] > 0.05  # it did lift off
    return ls


@pytest.mark.parametrize("variant", ["robust", "nominal", "paper_law"])
def test_the_paper_scenario_controllers_in_their_closed_loop(variant: str) -> None:
    """scenarios/paper_simulink.yaml's own controller (robust), the same scenario flown by the
    nominal one, and paper_simulink_paper_law.yaml (the paper's law, governor off, Levant):
    2 s from rest on the ground through lift-off in the gust, bit-identical every step; then
    the same controllers on the saturating Drive."""
    path = ROOT / "scenarios" / ("paper_simulink_paper_law.yaml" if variant == "paper_law" else "paper_simulink.yaml")
    scenario = load_scenario(path)
    if variant == "nominal":
        scenario = with_controller(scenario, "nominal")
    ctrl = build_controller(scenario)
    assert type(ctrl) is (NominalController if variant == "nominal" else RobustController)
    assert ctrl._governor == (variant != "paper_law")
    fly_scenario(scenario, 2.0).assert_identical()
    run_lockstep(build_controller(scenario), 1400, seed=5, toggle=False).assert_identical()


def test_other_controllers_are_refused() -> None:
    """px4_pid (or any subclass) is not this kernel's: pack says so, and the caller keeps Python."""
    with pytest.raises(NotImplementedError, match="Px4PidController"):
        olk.pack_outer_loop(make_outer_loop("px4_pid", NOMINAL, None, 250.0))

    class Custom(RobustController):
        pass

    with pytest.raises(NotImplementedError, match="Custom"):
        olk.pack_outer_loop(Custom(NOMINAL))


_PLAIN_SCRIPT = """
import sys
import numpy as np
sys.path.insert(0, {root!r})
sys.path.insert(0, {tests!r})
import test_outer_loop_kernel as t
from controllers.outer_loop import RobustController
ls = t.run_lockstep(RobustController(t.NOMINAL, t.gains()), 500, seed=9)
ls.assert_identical()
np.save({out!r}, np.concatenate((ls.C, ls.T, ls.S)))
"""


def test_the_plain_python_kernel_gives_the_compiled_results(tmp_path: Path) -> None:
    """QUADLINK_NO_JIT=1 runs the same kernel source uncompiled: same bits as compiled."""
    out = tmp_path / "plain.npy"
    env = dict(os.environ, QUADLINK_NO_JIT="1")
    script = _PLAIN_SCRIPT.format(root=str(ROOT), tests=str(ROOT / "tests"), out=str(out))
    subprocess.run([sys.executable, "-c", script], env=env, check=True, timeout=120, cwd=ROOT)
    ls = run_lockstep(RobustController(NOMINAL, gains()), 500, seed=9)
    ls.assert_identical()
    here = np.concatenate((ls.C, ls.T, ls.S))
    assert not differing_bits(np.load(out), here).any()
