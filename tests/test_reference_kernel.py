"""The reference kernel samples exactly what the reference generators sample.

``controllers.reference_kernel.reference_sample(pack_reference(g), t, out)``
must equal ``g.sample(t, FlatReference())`` in every field, for every type
``make_reference`` builds and every ReferenceConfig option (step orders 3/4/5,
start/target/yaw, t0, bandwidth, durations, one or many waypoints, circles with
and without a ramp), at times before t0, exactly on every segment boundary,
inside, and after the end. Tolerance: 1e-12 relative (and 1e-12 absolute near
zero); measured bit-identical, compiled and with QUADLINK_NO_JIT=1.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.kernel_layout import R_ACC, R_JERK, R_POS, R_VEL, R_YAW, R_YAW_ACC, R_YAW_RATE, REF_SIZE
from controllers.reference import Circle, MinimumJerk, ReferenceConfig, Step, TimedWaypoints, make_reference
from controllers.reference_kernel import pack_reference, reference_sample
from controllers.types import FlatReference

RNG = np.random.default_rng(20240447)


def flat(ref: FlatReference) -> np.ndarray:
    out = np.empty(REF_SIZE)
    out[R_POS:R_POS + 3] = ref.position_m
    out[R_VEL:R_VEL + 3] = ref.velocity_m_s
    out[R_ACC:R_ACC + 3] = ref.acceleration_m_s2
    out[R_JERK:R_JERK + 3] = ref.jerk_m_s3
    out[R_YAW] = ref.yaw_rad
    out[R_YAW_RATE] = ref.yaw_rate_rad_s
    out[R_YAW_ACC] = ref.yaw_acceleration_rad_s2
    return out


def boundary_times(gen) -> list[float]:
    """The instants where a generator changes branch, and their float neighbours."""
    if isinstance(gen, Step):
        edges = [gen.t0]
    elif isinstance(gen, MinimumJerk):
        edges = [gen.t0, gen.t0 + gen.T]
    elif isinstance(gen, TimedWaypoints):
        edges = list(gen.times)
    else:
        edges = [gen.t0, gen.t0 + gen.ramp]
    out = []
    for e in edges:
        out += [e, math.nextafter(e, -math.inf), math.nextafter(e, math.inf), e - 1e-9, e + 1e-9]
    return out


def sample_times(gen, n_random: int = 400) -> np.ndarray:
    """Boundaries, a 250 Hz grid from before the start to well after the end, and random instants."""
    b = boundary_times(gen)
    lo, hi = min(b) - 2.0, max(b) + 5.0
    grid = np.arange(lo, hi, 4e-3)
    return np.concatenate([b, grid, RNG.uniform(lo, hi, n_random), [-1e6, 1e6, 0.0, -0.0]])


def assert_same(gen, times: np.ndarray) -> None:
    R = pack_reference(gen)
    want = np.empty((len(times), REF_SIZE))
    got = np.full((len(times), REF_SIZE), np.nan)  # NaN: every field must be written
    for k, t in enumerate(times.tolist()):
        want[k] = flat(gen.sample(t, FlatReference()))
        reference_sample(R, t, got[k])
    bad = ~np.isclose(got, want, rtol=1e-12, atol=1e-12)
    assert not bad.any(), (f"{type(gen).__name__}: {bad.any(axis=1).sum()} of {len(times)} instants differ, "
                           f"first at t={times[np.argmax(bad.any(axis=1))]!r}")


def random_vec(scale: float = 3.0) -> tuple[float, float, float]:
    return tuple(float(v) for v in RNG.uniform(-scale, scale, 3))


@pytest.mark.parametrize("order", [3, 4, 5])
def test_shaped_step_every_order_equals_the_generator(order: int) -> None:
    for _ in range(4):
        cfg = ReferenceConfig(type="step", target_m=random_vec(), start_m=random_vec(),
                              yaw_rad=float(RNG.uniform(-3, 3)), start_yaw_rad=float(RNG.uniform(-3, 3)),
                              t0_s=float(RNG.uniform(-1, 3)), bandwidth_rad_s=float(RNG.uniform(0.2, 20.0)),
                              step_order=order)
        gen = make_reference(cfg)
        assert_same(gen, sample_times(gen))


def test_paper_step_equals_the_generator() -> None:
    gen = make_reference(ReferenceConfig())  # paper 5.2: (0,0,0) -> (1,1,1) m at t = 0, w = 2 rad/s
    assert_same(gen, sample_times(gen))


def test_minimum_jerk_segment_equals_the_generator() -> None:
    for _ in range(5):
        cfg = ReferenceConfig(type="min_jerk", start_m=random_vec(), target_m=random_vec(),
                              start_yaw_rad=float(RNG.uniform(-3, 3)), yaw_rad=float(RNG.uniform(-3, 3)),
                              t0_s=float(RNG.uniform(-1, 3)), duration_s=float(RNG.uniform(0.05, 8.0)))
        gen = make_reference(cfg)
        assert_same(gen, sample_times(gen))


@pytest.mark.parametrize("n_rows", [1, 2, 3, 7])
def test_timed_waypoints_equal_the_generator(n_rows: int) -> None:
    """One row (hold only), and 1..6 minimum-jerk segments; every waypoint time is a boundary."""
    for _ in range(3):
        times = np.cumsum(RNG.uniform(0.1, 3.0, n_rows)) + float(RNG.uniform(-2, 2))
        rows = tuple((float(t), *random_vec(), float(RNG.uniform(-3, 3))) for t in times)
        gen = make_reference(ReferenceConfig(type="waypoints", waypoints=rows))
        assert isinstance(gen, TimedWaypoints)
        ts = sample_times(gen)
        assert_same(gen, ts)
        # time running backwards and jumping (the generator's cached segment must not matter)
        assert_same(gen, ts[::-1])
        assert_same(gen, RNG.permutation(ts))


def test_square_waypoints_scenario_equals_the_generator() -> None:
    from pathlib import Path

    from bridge.scenario import load_scenario

    sc = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "waypoints_square.yaml")
    gen = make_reference(sc.reference)
    assert_same(gen, sample_times(gen))


@pytest.mark.parametrize("ramp_s", [0.0, 0.7, 2.0, 5.0])
def test_circle_equals_the_generator(ramp_s: float) -> None:
    for _ in range(3):
        cfg = ReferenceConfig(type="circle", radius_m=float(RNG.uniform(0.1, 5.0)),
                              period_s=float(RNG.uniform(0.5, 30.0)),
                              center_m=(float(RNG.uniform(-3, 3)), float(RNG.uniform(-3, 3))),
                              altitude_m=float(RNG.uniform(0.2, 10.0)), yaw_rad=float(RNG.uniform(-3, 3)),
                              t0_s=float(RNG.uniform(-1, 3)), ramp_s=ramp_s)
        gen = make_reference(cfg)
        assert_same(gen, sample_times(gen))


def test_generators_built_directly_equal_their_kernels() -> None:
    """Constructor-only forms (no ReferenceConfig) pack and sample the same way."""
    gens = [Step((2.0, -1.0, 3.0), 0.5, yaw_rad=1.0, bandwidth_rad_s=4.0, order=4),
            MinimumJerk((0, 0, 0), (1, 2, 3), 1.0, 2.0, start_yaw_rad=-1.0, end_yaw_rad=2.0),
            TimedWaypoints([(0.0, (0, 0, 1), 0.0), (2.0, (1, 0, 1), 0.5), (4.0, (1, 1, 2), -0.5)]),
            Circle(1.5, 6.0, (0.5, -0.5), 2.0, yaw_rad=0.3, t0_s=1.0, ramp_s=0.0)]
    for g in gens:
        assert_same(g, sample_times(g))


def test_pack_rejects_what_it_cannot_run() -> None:
    class Other:
        def sample(self, t_s, out=None):
            return out

    with pytest.raises(NotImplementedError):
        pack_reference(Other())
