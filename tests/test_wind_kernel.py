"""The compiled wind models and drag (sim.wind_kernel) compute what sim.wind computes.

Each model is driven side by side with its Python object, both fed by rngs of
the same seed (the kernel through sim.noise.NoiseBuffer), along a moving
position, at the physics rate, with noise holds and with jumps in t_us.
Measured: bit-identical (every component equal, tolerance 0), compiled and
with QUADLINK_NO_JIT=1.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.frames import euler_to_rotation
from sim.noise import NoiseBuffer
from sim.wind import AeroParams, ConstantWind, Dryden, PaperGust, WindConfig, aero_drag_components, make_wind
from sim.wind_kernel import (
    WIND_ERR_BACKWARDS,
    WIND_ERR_DT,
    WS_ERROR,
    aero_drag,
    pack_aero,
    pack_wind,
    wind_draws_per_call,
    wind_velocity,
)

SEED = 20240447


def _times(n: int, jumps: bool, rng: np.random.Generator) -> list[int]:
    """n call times: every 1000 us, or with jumps drawn from a few steps (repeats, 1 us, seconds)."""
    if not jumps:
        return [k * 1000 for k in range(n)]
    steps = rng.choice([1000, 1000, 1000, 0, 1, 250, 3000, 2_500_000], size=n)
    return np.cumsum(steps).tolist()


def _compare(make, times: list[int], dts: tuple[int, ...] = (1000,)) -> tuple[int, float]:
    """(number of calls, largest |difference|) of the object and the kernel over ``times``."""
    ref, ker = make(), make()
    ref.reset(np.random.default_rng(SEED))
    ker.reset(np.random.default_rng(SEED))
    W, WS, kind = pack_wind(ker, dts)
    noise = NoiseBuffer(np.random.default_rng(SEED), kind or "normal")
    per_call = wind_draws_per_call(W)
    out = np.zeros(3)
    worst = 0.0
    pos = np.zeros(3)
    for k, t in enumerate(times):
        pos = pos + np.array([0.01, -0.02, 0.005]) * (k % 7)  # a moving vehicle (the models are uniform)
        if k % 64 == 0:
            noise.ensure(64 * per_call)
        v = ref.velocity(t, pos)
        wind_velocity(W, WS, t, float(pos[0]), float(pos[1]), float(pos[2]), noise.buf, noise.cursor, out)
        worst = max(worst, float(np.max(np.abs(v - out))))
        if not np.array_equal(v, out):
            raise AssertionError(f"call {k} at t={t} us: Python {v} vs kernel {out}")
    assert WS[WS_ERROR] == 0
    return len(times), worst


@pytest.mark.parametrize("jumps", [False, True])
@pytest.mark.parametrize("config", [
    WindConfig(model="none"),
    WindConfig(model="constant", speed_kmh=33.0, direction_rad=2.0),
    WindConfig(model="paper_gust"),  # a new uniform pair at every call
    WindConfig(model="paper_gust", noise_hold_us=2500),  # held across calls
    WindConfig(model="paper_gust", noise_hold_us=1000, omega_w_rad_s=3.0, speed_kmh=40.0),
    WindConfig(model="paper_gust", noise_amplitude_m_s=0.0),  # no draws at all
], ids=["none", "constant", "gust", "gust-hold2500", "gust-hold1000-fast", "gust-quiet"])
def test_every_model_gives_the_objects_velocity_bit_for_bit(config: WindConfig, jumps: bool) -> None:
    n, worst = _compare(lambda: make_wind(config), _times(3000, jumps, np.random.default_rng(1)))
    assert n == 3000 and worst == 0.0


DRYDEN_JUMP_DTS = (1, 250, 1000, 3000, 2_500_000)


@pytest.mark.parametrize("jumps", [False, True])
@pytest.mark.parametrize("make", [
    lambda: make_wind(WindConfig(model="dryden")),
    lambda: Dryden(8.0, 0.7, w20_m_s=15.0, altitude_m=50.0, airspeed_m_s=12.0),
    lambda: Dryden(0.0, 0.0, w20_m_s=3.0, vertical=False),  # calm mean, no vertical part
], ids=["paper-config", "strong-high", "calm-horizontal"])
def test_dryden_follows_the_exact_discretisation_draw_for_draw(make, jumps: bool) -> None:
    """Normal draws, 5 at the stationary start and 5 per step with dt > 0 (none at dt = 0)."""
    n, worst = _compare(make, _times(3000, jumps, np.random.default_rng(2)), DRYDEN_JUMP_DTS)
    assert n == 3000 and worst == 0.0


def test_dryden_stationary_start_is_the_same_matrix_product_for_many_seeds() -> None:
    """The first call draws 5 normals and takes P_sqrt @ n (a BLAS product, FMA in part): 400 runs."""
    out = np.zeros(3)
    ref, ker = Dryden(6.0, 1.0, altitude_m=20.0), Dryden(6.0, 1.0, altitude_m=20.0)
    for seed in range(400):
        ref.reset(np.random.default_rng(seed))
        ker.reset(np.random.default_rng(seed))
        W, WS, kind = pack_wind(ker)
        noise = NoiseBuffer(np.random.default_rng(seed), kind)
        noise.ensure(5)
        v = ref.velocity(0, np.zeros(3))
        wind_velocity(W, WS, 0, 0.0, 0.0, 0.0, noise.buf, noise.cursor, out)
        assert out.tolist() == v.tolist() and WS[3:8].tolist() == ref.turbulence_state().tolist()


def test_dryden_steps_not_packed_and_time_going_back_are_flagged_not_guessed() -> None:
    d = make_wind(WindConfig(model="dryden"))
    d.reset(np.random.default_rng(0))
    W, WS, kind = pack_wind(d, (1000,))
    noise = NoiseBuffer(np.random.default_rng(0), kind)
    noise.ensure(100)
    out = np.zeros(3)
    wind_velocity(W, WS, 0, 0.0, 0.0, 0.0, noise.buf, noise.cursor, out)
    wind_velocity(W, WS, 1000, 0.0, 0.0, 0.0, noise.buf, noise.cursor, out)
    state, cursor = WS.copy(), int(noise.cursor[0])
    wind_velocity(W, WS, 1500, 0.0, 0.0, 0.0, noise.buf, noise.cursor, out)  # 500 us: not packed
    assert np.isnan(out).all() and WS[WS_ERROR] == WIND_ERR_DT and int(noise.cursor[0]) == cursor
    WS[WS_ERROR] = 0
    wind_velocity(W, WS, 500, 0.0, 0.0, 0.0, noise.buf, noise.cursor, out)
    assert np.isnan(out).all() and WS[WS_ERROR] == WIND_ERR_BACKWARDS
    WS[WS_ERROR] = 0
    assert np.array_equal(WS, state)  # the state is untouched by a refused call


def test_draw_budget_is_the_most_one_call_takes() -> None:
    budgets = {}
    for name, w in (("gust", PaperGust(5.0, 1.0, 0.1)), ("quiet", PaperGust(5.0, 1.0, 0.1, noise_amplitude=0.0)),
                    ("dryden", Dryden(5.0, 1.0)), ("constant", ConstantWind((1.0, 2.0, 0.0)))):
        w.reset(np.random.default_rng(0))
        budgets[name] = wind_draws_per_call(pack_wind(w)[0])
    assert budgets == {"gust": 2, "quiet": 0, "dryden": 5, "constant": 0}


def test_packing_after_noise_was_drawn_is_refused() -> None:
    g = PaperGust(5.0, 1.0, 0.1)
    g.reset(np.random.default_rng(0))
    g.velocity(0, np.zeros(3))
    with pytest.raises(ValueError, match="drawn noise"):
        pack_wind(g)


@pytest.mark.parametrize("aero", [AeroParams(), AeroParams(0.08, 0.03, 1.3, -0.02, 0.015, -0.04, 1.1)],
                         ids=["default", "asymmetric"])
def test_drag_equals_aero_drag_components_for_any_velocity_attitude_wind(aero: AeroParams) -> None:
    """Random velocities up to 30 m/s, any attitude (also inverted), winds up to 20 m/s."""
    rng = np.random.default_rng(3)
    A = pack_aero(aero)
    out = np.zeros(6)
    for _ in range(3000):
        v = rng.uniform(-30.0, 30.0, 3)
        w = rng.uniform(-20.0, 20.0, 3)
        R = euler_to_rotation(rng.uniform(-math.pi, math.pi), rng.uniform(-math.pi / 2, math.pi / 2),
                              rng.uniform(-math.pi, math.pi))
        ref = aero_drag_components(v.tolist(), R, w, aero)
        aero_drag(A, float(v[0]), float(v[1]), float(v[2]), np.ascontiguousarray(R).ravel(), float(w[0]),
                  float(w[1]), float(w[2]), out)
        assert out.tolist() == list(ref)
