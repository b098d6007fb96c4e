"""The compiled sensor suite (sim.sensors_kernel) samples what SensorSuite samples.

SensorSuite and the kernel are driven side by side over a random flight
(position, velocity, attitude, rates, acceleration all moving) at 1 kHz, each
fed by an rng of the same seed (the kernel through sim.noise.NoiseBuffer).
After every call, every sample the suite drains must equal the kernel's latest
sample of that sensor, and the counts must agree. Measured: bit-identical
(tolerance 0), compiled and with QUADLINK_NO_JIT=1.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim.frames import euler_to_quat
from sim.noise import NoiseBuffer
from sim.sensors import (BaroConfig, BaroSample, GpsConfig, GpsSample, HomeConfig, ImuConfig, ImuSample, MagConfig,
                         MagSample, SensorConfig, SensorSuite)
from sim.sensors_kernel import (O_BARO_T, O_GPS_T, O_IMU_T, O_MAG_T, O_N_BARO, O_N_GPS, O_N_IMU, O_N_MAG, OUT_SIZE,
                                pack_sensors, sensor_draws_per_call, sensors_update)

SEED = 447
G = 9.80665

# Where each sample type sits in out: (count slot, first slot, length).
_SLOT = {ImuSample: (O_N_IMU, O_IMU_T, 7), BaroSample: (O_N_BARO, O_BARO_T, 4), MagSample: (O_N_MAG, O_MAG_T, 4),
         GpsSample: (O_N_GPS, O_GPS_T, 11)}


def _row(s) -> list[float]:
    """A sample's fields in the kernel's out order."""
    if isinstance(s, ImuSample):
        return [s.t_us, *s.specific_force_body_m_s2.tolist(), *s.gyro_body_rad_s.tolist()]
    if isinstance(s, BaroSample):
        return [s.t_us, s.pressure_Pa, s.temperature_C, s.altitude_m]
    if isinstance(s, MagSample):
        return [s.t_us, *s.field_body_gauss.tolist()]
    return [s.t_us, s.lat_deg, s.lon_deg, s.alt_m, *s.velocity_world_m_s.tolist(), s.eph_m, s.epv_m, s.fix_type,
            s.satellites]


def _flight(n: int, rng: np.random.Generator) -> list[tuple[np.ndarray, ...]]:
    """n states of an aggressive random flight: sines in position, random attitude walk (also large tilt)."""
    f = rng.uniform(0.2, 3.0, 3)
    amp = rng.uniform(1.0, 400.0, 3)  # up to hundreds of metres (also below the ground: baro just reads)
    eul = np.zeros(3)
    out = []
    for k in range(n):
        t = k * 1e-3
        w = 2 * math.pi * f
        pos = amp * np.sin(w * t)
        vel = amp * w * np.cos(w * t)
        acc = -amp * w * w * np.sin(w * t)
        rates = rng.normal(0.0, 2.0, 3)
        eul = eul + rates * 1e-3
        out.append((pos, vel, euler_to_quat(*eul), rates, acc))
    return out


def _compare(config: SensorConfig, times: list[int], seed: int = SEED,
             gps_lons: list[float] | None = None) -> dict[type, int]:
    """Drive both over ``times``; returns how many samples of each type were compared.

    ``gps_lons`` (if given) collects the longitudes of the fixes delivered.
    """
    ref = SensorSuite(config, np.random.default_rng(seed), gravity_m_s2=G)
    C, SS = pack_sensors(SensorSuite(config, np.random.default_rng(seed), gravity_m_s2=G))
    noise = NoiseBuffer(np.random.default_rng(seed), "normal")
    per_call = sensor_draws_per_call(C)
    out = np.zeros(OUT_SIZE)
    states = _flight(len(times), np.random.default_rng(seed + 1))
    seen = {ImuSample: 0, BaroSample: 0, MagSample: 0, GpsSample: 0}
    for k, (t, s) in enumerate(zip(times, states)):
        if k % 128 == 0:
            noise.ensure(128 * per_call)
        n_ref = ref.update(t, *s)
        n_ker = sensors_update(C, SS, t, *s, noise.buf, noise.cursor, out)
        drained = ref.drain()
        assert n_ref == n_ker == len(drained), f"t={t} us: {n_ref} samples in Python, {n_ker} compiled"
        for cls, (cnt, first, size) in _SLOT.items():
            mine = [d for d in drained if type(d) is cls]
            assert out[cnt] == len(mine), f"t={t} us: {len(mine)} {cls.__name__} in Python, {out[cnt]} compiled"
            if mine:  # the latest one is in out
                assert _row(mine[-1]) == out[first:first + size].tolist(), f"t={t} us: {cls.__name__} differs"
                seen[cls] += len(mine)
                if cls is GpsSample and gps_lons is not None:
                    gps_lons.extend(m.lon_deg for m in mine)
    return seen


TICKS_3S = [k * 1000 for k in range(3000)]


def test_default_suite_bit_for_bit() -> None:
    seen = _compare(SensorConfig(), TICKS_3S)
    assert seen == {ImuSample: 3000, BaroSample: 150, MagSample: 300, GpsSample: 30}


@pytest.mark.parametrize("delay_ms", [110.0, 200.0, 250.0, 0.4])
def test_gps_delay_fifo_delivers_the_same_fixes_at_the_same_ticks(delay_ms: float) -> None:
    """Delays shorter than, equal to and longer than the GPS period, also with a 20 Hz GPS."""
    cfg = SensorConfig(gps=GpsConfig(delay_ms=delay_ms, rate_hz=20.0))
    seen = _compare(cfg, TICKS_3S)
    assert seen[GpsSample] == sum(1 for k in range(60) if k * 50_000 + round(delay_ms * 1000) <= 2_999_000)


def test_ideal_sensors_and_switched_off_ones() -> None:
    ideal = _compare(SensorConfig(noise_scale=0.0), TICKS_3S)
    assert ideal[ImuSample] == 3000
    off = SensorConfig(imu=ImuConfig(rate_hz=0), mag=MagConfig(rate_hz=0),
                       baro=BaroConfig(rate_hz=250.0, temperature_C=31.5), gps=GpsConfig(rate_hz=5.0, delay_ms=300))
    assert _compare(off, TICKS_3S) == {ImuSample: 0, BaroSample: 750, MagSample: 0, GpsSample: 14}


def test_disabled_suite_produces_nothing_and_draws_nothing() -> None:
    cfg = SensorConfig(enabled=False)
    assert _compare(cfg, TICKS_3S[:500]) == {ImuSample: 0, BaroSample: 0, MagSample: 0, GpsSample: 0}
    assert sensor_draws_per_call(pack_sensors(SensorSuite(cfg, np.random.default_rng(0)))[0]) == 0


def test_irregular_calls_skip_missed_samples_alike() -> None:
    """A start off the schedule, repeats, 1 us steps and jumps past several periods (several GPS fixes
    delivered by one call); with biases, a 250 Hz IMU and a home on the date line (longitude wrap)."""
    rng = np.random.default_rng(9)
    times = (12_345 + np.cumsum(rng.choice([1000, 1000, 0, 1, 4000, 137, 350_000], size=3000))).tolist()
    imu = ImuConfig(rate_hz=250.0, accel_bias_m_s2=(0.1, -0.2, 0.3), gyro_bias_rad_s=(0.01, 0.0, -0.02))
    cfg = SensorConfig(imu=imu, gps=GpsConfig(delay_ms=320.0, rate_hz=25.0),
                       home=HomeConfig(lat_deg=-33.0, lon_deg=179.9999))
    lons: list[float] = []
    seen = _compare(cfg, times, gps_lons=lons)
    assert all(v > 0 for v in seen.values())
    assert min(lons) < -179.9 and max(lons) > 179.9  # both sides of the date line


def test_draw_budget_covers_every_due_sensor() -> None:
    suite = SensorSuite(SensorConfig(), np.random.default_rng(0))
    assert sensor_draws_per_call(pack_sensors(suite)[0]) == 22
    suite = SensorSuite(dataclasses.replace(SensorConfig(), mag=MagConfig(rate_hz=0)), np.random.default_rng(0))
    assert sensor_draws_per_call(pack_sensors(suite)[0]) == 19
