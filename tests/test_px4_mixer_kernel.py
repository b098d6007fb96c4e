"""The compiled mixer (controllers.px4_mixer_kernel) is PX4's mixer of controllers.px4_mixer, bit for bit.

It is the one compiled port: the compiled baseline and the mock autopilot's
offboard actuator path both mix through it.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers import px4_mixer_kernel as MK
from controllers.px4_mixer import Px4Mixer

MIXERS = [("quad_x", 0.0), ("quad_x", 0.6), ("quad_w", 0.0), ("quad_w", 1.0)]
demand = st.floats(-3.0, 3.0, allow_nan=False)
thrust = st.floats(-0.5, 1.5, allow_nan=False)


def _kernel_mix(m: Px4Mixer, c: tuple[float, float, float, float]) -> tuple[np.ndarray, int, np.ndarray]:
    out, u = np.zeros(2 * m.n), np.zeros(m.n)
    status = MK.mix_with_status(MK.mixer_table(m), m.n, m.thrust_model_factor, out, u, *c)
    lin = out[m.n:]
    changed = (np.abs(out[:m.n] - lin) > 1e-12) | ~((lin >= 0.0) & (lin <= 1.0))
    return u, status, changed


@pytest.mark.parametrize("geometry,f", MIXERS)
@settings(max_examples=400, deadline=None)
@given(roll=demand, pitch=demand, yaw=demand, thr=thrust)
def test_outputs_saturation_status_and_changed_are_the_classs(geometry, f, roll, pitch, yaw, thr):
    m = Px4Mixer(geometry, f)
    want_u, want_sat, want_changed = m.mix_with_status(roll, pitch, yaw, thr)
    u, status, changed = _kernel_mix(m, (roll, pitch, yaw, thr))
    assert u.tobytes() == want_u.tobytes()
    assert status == want_sat.value
    assert (changed == want_changed).all()


def test_saturating_demands_raise_the_flags_a_hover_does_not():
    m = Px4Mixer("quad_x", 0.0)
    _, hover, _ = _kernel_mix(m, (0.0, 0.0, 0.0, 0.5))
    assert hover == MK.SAT_VALID
    _, hard, changed = _kernel_mix(m, (1.0, 0.0, 0.0, 0.95))  # full roll near full thrust
    assert hard & (MK.SAT_MOTOR_POS | MK.SAT_MOTOR_NEG) and changed.any()


def test_a_nan_demand_carries_through_as_the_class_does():
    m = Px4Mixer("quad_x", 0.0)
    want_u, want_sat, _ = m.mix_with_status(float("nan"), 0.0, 0.0, 0.5)
    u, status, _ = _kernel_mix(m, (float("nan"), 0.0, 0.0, 0.5))
    assert np.array_equal(u, want_u, equal_nan=True) and status == want_sat.value


@pytest.mark.parametrize("geometry,f", MIXERS)
def test_mix4_gives_the_outputs_and_their_distance_from_the_linear_mix(geometry, f):
    m = Px4Mixer(geometry, f)
    M = MK.mix4_arrays(m)
    rng = np.random.default_rng(4)
    for _ in range(2000):
        c = tuple(rng.uniform(-1.2, 1.2, 3).tolist()) + (float(rng.uniform(-0.1, 1.1)),)
        *u, d = MK.mix4(M, *c)
        want = m.mix_with_status(*c)[0]
        assert np.asarray(u).tobytes() == want.tobytes()
        assert d == pytest.approx(np.abs(want - m.table @ np.asarray(c)).max(), abs=1e-12)


def test_only_px4mixers_own_algorithm_runs_on_the_kernel(monkeypatch):
    class Probe(Px4Mixer):
        pass

    assert MK.runs_on_kernel(Px4Mixer("quad_x")) and not MK.runs_on_kernel(Probe("quad_x"))
    assert MK.mix4_arrays(Probe("quad_x")) is None
    orig = Px4Mixer.mix_with_status
    monkeypatch.setattr(Px4Mixer, "mix_with_status", lambda self, *c: orig(self, *c))
    assert not MK.runs_on_kernel(Px4Mixer("quad_x"))
