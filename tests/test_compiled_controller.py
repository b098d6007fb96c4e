"""A controller on its compiled kernel (controllers.compiled) answers exactly as the class, reset included."""

from pathlib import Path

import numpy as np
import pytest

from bridge.runner import build_controller, with_controller
from bridge.scenario import load_scenario
from controllers.compiled import Compiled, compiled_or_python
from controllers.types import FlatReference, FrameMeasurement
from sim.jit import JIT_ENABLED

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.skipif(not JIT_ENABLED, reason="QUADLINK_NO_JIT=1: no kernel to compare")


def scenario(name: str, controller: str | None = None):
    sc = load_scenario(ROOT / "scenarios" / name)
    return with_controller(sc, controller) if controller else sc


def measurements(n_steps: int, n_rotors: int, seed: int):
    """Hover with noise, then large errors, landed for a while, aero given."""
    rng = np.random.default_rng(seed)
    for k in range(n_steps):
        big = 0.05 if k < n_steps // 2 else 0.6
        m = FrameMeasurement(rotor_speed_rad_s=np.full(n_rotors, 500.0) + rng.normal(0, 20, n_rotors),
                             aero_force_N=rng.normal(0, 0.2, 3), aero_torque_N_m=rng.normal(0, 0.01, 3),
                             landed=k < 40)
        m.position_m[:] = rng.normal(0, big, 3) + (0.0, 0.0, 1.0)
        m.velocity_m_s[:] = rng.normal(0, big, 3)
        m.euler_rad[:] = rng.normal(0, big / 3, 3)
        m.body_rates_rad_s[:] = rng.normal(0, big, 3)
        r = FlatReference()
        r.position_m[:] = (0.5, -0.3, 1.2)
        r.velocity_m_s[:] = rng.normal(0, 0.1, 3)
        yield k, m, r


@pytest.mark.parametrize("name, ctl", [("paper_simulink.yaml", None), ("paper_simulink.yaml", "nominal"),
                                       ("paper_simulink.yaml", "px4_pid"), ("paper_simulink_paper_law.yaml", None)])
def test_the_compiled_controller_is_the_class(name, ctl):
    sc = scenario(name, ctl)
    py, fast = build_controller(sc), Compiled(build_controller(sc))
    py.reset()
    fast.reset()
    assert fast.telemetry_names() == py.telemetry_names()
    n = len(fast.cmd.u)
    for k, m, r in measurements(1200, n, seed=3):
        if k == 700:
            py.reset()
            fast.reset()
        t = 1e-3 * k
        a, b = py.step(m, r, t), fast.step(m, r, t)
        assert a.esc_mode == b.esc_mode
        for field in ("u", "U", "rotor_speed_ref_rad_s", "saturated"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), (k, field)
        assert np.array_equal(py.telemetry(), fast.telemetry(), equal_nan=True), k


def test_a_controller_without_a_kernel_stays_itself():
    class Other:
        def telemetry_names(self):
            return ()

    other = Other()
    assert compiled_or_python(other) is other
