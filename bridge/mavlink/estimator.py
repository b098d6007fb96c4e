"""The mock autopilot's state estimate, from what a simulator sends over HIL.

How it works. Two estimators with one interface (``on_sensor``,
``on_gps``, ``on_truth``, ``on_odometry`` take the HIL messages as they arrive;
``update(t_us)`` returns the estimate at the autopilot's time ``t_us``):

- ``GroundTruthEstimator``: the simulator's ground truth (HIL_STATE_QUATERNION,
  which PX4 itself only logs) passed through a configurable delay and white
  noise. With a ``delay_us`` the estimate at ``t`` is the newest truth sample
  stamped ``<= t - delay_us``. HIL_STATE_QUATERNION carries lat/lon in 1e-7
  degrees (about 1.1 cm in latitude) and velocity in cm/s: that quantization
  would be part of the estimate: a controller differentiating 1 cm/s steps
  misbehaves (the paper's robust controller at 250 Hz crashes on quantized
  position *and* velocity). So by default (``dequantize_gain`` L > 0)
  position and velocity pass through a kinematic complementary filter driven
  by the message's own acceleration (mG, 0.01 m/s^2 steps): per sample
  ``v += a dt (trapezoid), p += v dt``, then ``v += L (v_msg - v)``,
  ``p += L (p_msg - p)``: no drift, quantization noise cut by ~sqrt(L/2),
  a lag of about 1/L samples on the *quantization* only (the acceleration
  carries the motion). When the simulator also sends ODOMETRY (PX4's
  "vision/mocap" input, float32 metres in local NED), ``prefer_odometry``
  takes position and velocity from it instead (no quantization, no filter).
- ``ComplementaryFilter``: a real estimator from HIL_SENSOR and HIL_GPS.
  Attitude: a Mahony filter (gyro integration, corrected toward the measured
  gravity direction and the magnetometer's horizontal heading, gyro bias by
  an integral term). Position/velocity: the accelerometer's world
  acceleration integrated, corrected at each GPS fix (position and velocity)
  and each barometer sample (height). Valid once the attitude has converged
  for ``init_time_s`` and GPS passes PX4's gates (fix 3, eph < 3 m, >= 6
  satellites).

The local frame is PX4's: origin at the first good GPS fix (or the first
truth sample), world ENU-like (z up) inside quadlink, converted to NED only
in the autopilot's telemetry. Everything here is internal frames and SI
(docs/architecture.md); the conversions from MAVLink units are units.py's.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from sim.frames import quat_multiply, quat_normalize, quat_to_euler, quat_to_rotation

from . import units

# HIL_SENSOR fields_updated groups (PX4 takes a group only when all its bits are set).
_ACC_BITS, _GYRO_BITS, _MAG_BITS, _BARO_BITS = 7, 56, 448, 6656


@dataclass(frozen=True)
class EstimatorConfig:
    """Which estimator, and its noise/delay or gains. SI units."""

    kind: Literal["groundtruth", "complementary"] = "groundtruth"
    # ground truth: delay and white noise (standard deviations)
    delay_us: int = 0
    position_noise_m: float = 0.0
    velocity_noise_m_s: float = 0.0
    attitude_noise_rad: float = 0.0
    rate_noise_rad_s: float = 0.0
    # An EKF2-like position error on top: a first-order Gauss-Markov bias per axis (world x, y, z),
    # stationary from the start (EKF2 initialises off the truth too). PX4 v1.13's EKF2 on GPS, baro
    # and mag here was 2-9 cm off the truth, nearly constant over a 20 s flight (docs/px4.md).
    position_bias_std_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_bias_tau_s: float = 30.0
    prefer_odometry: bool = True  # take position/velocity from the simulator's ODOMETRY when it sends it
    dequantize_gain: float = 0.05  # per truth sample; 0 = off (see GroundTruthEstimator)
    # complementary filter
    acc_gain: float = 1.0  # 1/s, Mahony proportional gain toward gravity
    mag_gain: float = 0.5  # 1/s, heading correction
    bias_gain: float = 0.05  # 1/s^2, gyro bias integral gain
    gps_position_gain: float = 0.25  # fraction of the position innovation taken per fix
    gps_velocity_gain: float = 0.25  # fraction of the velocity innovation taken per fix
    gps_pos_to_vel_gain: float = 0.5  # 1/s, velocity correction from the position innovation
    baro_gain: float = 0.02  # fraction of the height innovation taken per baro sample
    init_time_s: float = 0.5
    gps_max_eph_m: float = 3.0
    gps_min_satellites: int = 6

    def __post_init__(self) -> None:
        if self.kind not in ("groundtruth", "complementary"):
            raise ValueError(f"estimator kind: expected groundtruth | complementary, found {self.kind!r}")
        if self.delay_us < 0:
            raise ValueError(f"delay_us: expected >= 0, found {self.delay_us}")
        for name in ("position_noise_m", "velocity_noise_m_s", "attitude_noise_rad", "rate_noise_rad_s",
                     "acc_gain", "mag_gain", "bias_gain", "baro_gain", "init_time_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite number >= 0, found {v!r}")
        if not (len(self.position_bias_std_m) == 3 and all(math.isfinite(v) and v >= 0
                                                           for v in self.position_bias_std_m)):
            raise ValueError(f"position_bias_std_m: expected 3 finite numbers >= 0, found {self.position_bias_std_m!r}")
        if not (math.isfinite(self.position_bias_tau_s) and self.position_bias_tau_s > 0):
            raise ValueError(f"position_bias_tau_s: expected a time > 0, found {self.position_bias_tau_s!r}")
        for name in ("gps_position_gain", "gps_velocity_gain", "dequantize_gain"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"{name}: expected a fraction in [0, 1], found {v!r}")


@dataclass(frozen=True)
class GeodeticOrigin:
    """The local frame's origin (PX4's EKF origin): lat/lon [deg], alt [m MSL]."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(slots=True)
class StateEstimate:
    """The estimate at ``t_us`` in internal frames: local ENU-like world (z up) about the origin, body FLU."""

    t_us: int = 0
    position_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quaternion: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))  # FLU -> ENU
    euler_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))  # ZYX of quaternion
    body_rates_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))  # FLU
    attitude_valid: bool = False
    position_valid: bool = False
    origin: GeodeticOrigin | None = None

    @property
    def valid(self) -> bool:
        return self.attitude_valid and self.position_valid


def _home_for(origin: GeodeticOrigin) -> Any:
    """The reference object units.geodetic_to_local expects (sim.sensors' home type)."""
    from sim import sensors

    cls = getattr(sensors, "GeodeticHome", None) or getattr(sensors, "HomePosition", None)
    if cls is None:  # pragma: no cover - depends on sim.sensors' naming
        return origin
    return cls(lat_deg=origin.lat_deg, lon_deg=origin.lon_deg, alt_m=origin.alt_m)


class _GeoFrame:
    """Local ENU-like <-> geodetic about an origin, through units.py (the simulator's own projection)."""

    def __init__(self, origin: GeodeticOrigin) -> None:
        self.origin = origin
        self._home = _home_for(origin)
        from sim import sensors

        # sim.sensors.geodetic_to_local's radii of curvature at the origin, computed once (the same floats),
        # for GroundTruthEstimator.on_truth_fields
        self._r_lat, self._r_lon = sensors._radii(self._home)  # type: ignore[arg-type]
        self._lat0, self._lon0, self._alt0 = float(self._home.lat_deg), float(self._home.lon_deg), float(self._home.alt_m)

    def to_local(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        return units.geodetic_to_local(lat_deg, lon_deg, alt_m, self._home)

    def to_geodetic(self, position_m: np.ndarray) -> tuple[float, float, float]:
        return units.local_to_geodetic(position_m, self._home)


def local_to_geodetic(position_m: np.ndarray, origin: GeodeticOrigin) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m) of a local ENU-like position about ``origin``."""
    return _GeoFrame(origin).to_geodetic(position_m)


class Estimator:
    """Interface (and do-nothing defaults) of the mock's estimators."""

    def __init__(self, config: EstimatorConfig, rng: np.random.Generator) -> None:
        self.config, self.rng = config, rng
        self.estimate = StateEstimate()
        self._geo: _GeoFrame | None = None

    @property
    def origin(self) -> GeodeticOrigin | None:
        return self._geo.origin if self._geo is not None else None

    def geodetic(self, position_m: np.ndarray) -> tuple[float, float, float]:
        """Local ENU position -> (lat_deg, lon_deg, alt_m MSL); requires an origin."""
        if self._geo is None:
            raise RuntimeError("no local origin yet")
        return self._geo.to_geodetic(position_m)

    def _set_origin(self, lat_deg: float, lon_deg: float, alt_m: float) -> None:
        self._geo = _GeoFrame(GeodeticOrigin(lat_deg, lon_deg, alt_m))
        self.estimate.origin = self._geo.origin

    def reset(self) -> None:
        self.estimate = StateEstimate()
        self._geo = None

    def on_sensor(self, msg: Any) -> None:  # HIL_SENSOR
        pass

    def on_gps(self, msg: Any) -> None:  # HIL_GPS
        pass

    def on_truth(self, msg: Any) -> None:  # HIL_STATE_QUATERNION
        pass

    def on_odometry(self, msg: Any) -> None:  # ODOMETRY from the simulator (vision/mocap)
        pass

    def update(self, t_us: int) -> StateEstimate:
        self.estimate.t_us = t_us
        return self.estimate

    # The mock autopilot's HIL step hands the hot messages over as payload tuples (core.set_lean: wire
    # order, arrays spread out). An estimator that does not read a message costs nothing for it; one
    # that reads it through on_truth/on_odometry gets a message-like view.
    def on_truth_fields(self, f: tuple) -> None:
        """``on_truth`` of HIL_STATE_QUATERNION's payload tuple."""
        if type(self).on_truth is not Estimator.on_truth:
            self.on_truth(_truth_view(f))

    def on_odometry_fields(self, f: tuple) -> None:
        """``on_odometry`` of ODOMETRY's payload tuple."""
        if type(self).on_odometry is not Estimator.on_odometry:
            self.on_odometry(_odometry_view(f))

    @property
    def reads_sensor(self) -> bool:
        """Does ``on_sensor`` do anything (else the caller may skip it)?"""
        return type(self).on_sensor is not Estimator.on_sensor

    def update_checked(self, t_us: int) -> tuple[StateEstimate, bool]:
        """``update(t_us)`` and whether the estimate is finite (``estimate_finite``)."""
        est = self.update(t_us)
        return est, estimate_finite(est)


def estimate_finite(est: StateEstimate) -> bool:
    """Every vector of the estimate finite, and the sum of their squares too (numpy's dot products)."""
    acc = 0.0
    for a in (est.position_m, est.velocity_m_s, est.quaternion, est.euler_rad, est.body_rates_rad_s):
        acc += float(a @ a)
    return math.isfinite(acc)


class _View:
    """Attribute access to a payload tuple's fields, for estimators written against pymavlink messages."""

    def __init__(self, **fields: Any) -> None:
        self.__dict__.update(fields)


def _truth_view(f: tuple) -> _View:
    return _View(time_usec=f[0], attitude_quaternion=list(f[1:5]), rollspeed=f[5], pitchspeed=f[6],
                 yawspeed=f[7], lat=f[8], lon=f[9], alt=f[10], vx=f[11], vy=f[12], vz=f[13],
                 ind_airspeed=f[14], true_airspeed=f[15], xacc=f[16], yacc=f[17], zacc=f[18])


def _odometry_view(f: tuple) -> _View:
    return _View(time_usec=f[0], x=f[1], y=f[2], z=f[3], q=list(f[4:8]), vx=f[8], vy=f[9], vz=f[10],
                 rollspeed=f[11], pitchspeed=f[12], yawspeed=f[13], pose_covariance=list(f[14:35]),
                 velocity_covariance=list(f[35:56]), frame_id=f[56], child_frame_id=f[57],
                 reset_counter=f[58], estimator_type=f[59], quality=f[60])


def _truth_fields(msg: Any) -> tuple:
    """HIL_STATE_QUATERNION (a pymavlink message) as its payload tuple."""
    return (msg.time_usec, *msg.attitude_quaternion, msg.rollspeed, msg.pitchspeed, msg.yawspeed, msg.lat,
            msg.lon, msg.alt, msg.vx, msg.vy, msg.vz, msg.ind_airspeed, msg.true_airspeed, msg.xacc, msg.yacc,
            msg.zacc)


def _odometry_fields(msg: Any) -> tuple:
    """ODOMETRY (a pymavlink message) as its payload tuple (the fields on_odometry reads; covariances 0)."""
    return (msg.time_usec, msg.x, msg.y, msg.z, *msg.q, msg.vx, msg.vy, msg.vz, msg.rollspeed, msg.pitchspeed,
            msg.yawspeed, *([0.0] * 42), msg.frame_id, msg.child_frame_id, 0, 0, 0)


_S_HALF = math.sqrt(0.5)  # units._swap_quat's s
_dot = np.dot
# Filling the small float64 arrays in place from floats: struct.pack_into writes the same doubles as
# ``a[:] = (...)`` (native layout, a bit copy of each float) without numpy's sequence conversion
_PUT3, _PUT9, _PUT16 = struct.Struct("3d").pack_into, struct.Struct("9d").pack_into, struct.Struct("16d").pack_into
_GET3 = struct.Struct("3d").unpack_from  # (a product's float64 result read back: the floats of .tolist())
_radians = math.radians
_G0 = units.G0_M_S2
_BODY_FRD = 12  # MAV_FRAME_BODY_FRD


@dataclass(slots=True)
class _TruthSample:
    """One truth sample in internal frames; vectors as float tuples or arrays (numpy takes either)."""

    t_us: int
    position_m: Any
    velocity_m_s: Any
    quaternion: Any
    body_rates_rad_s: Any


class GroundTruthEstimator(Estimator):
    """HIL_STATE_QUATERNION (position/velocity optionally from the simulator's ODOMETRY) with delay and noise.

    The per-step work is on floats (the HIL step's payload tuples, ``on_truth_fields`` /
    ``on_odometry_fields``): the operations of the numpy formulation, in its order, so the same
    floats (units.py's conversions, sim.sensors' projection, the filter below); only the body-to-NED
    rotation of ODOMETRY's twist stays a numpy product (OpenBLAS's rounding).
    """

    def __init__(self, config: EstimatorConfig, rng: np.random.Generator) -> None:
        super().__init__(config, rng)
        self._queue: deque[_TruthSample] = deque()
        self._odom: dict[int, tuple[Any, Any]] = {}  # t_us -> (pos ENU local, vel ENU)
        self._odom_origin: tuple[float, float, float] | None = None
        self._bias: np.ndarray | None = None  # the EKF2-like position bias (position_bias_std_m)
        self._bias_t = 0
        self._kf: tuple[int, tuple, tuple, tuple] | None = None  # (t, p, v, a)
        self._R = np.empty((3, 3))  # on_odometry_fields' rotation, filled in place (numpy's product on it)
        self._R9 = self._R.reshape(9)
        self._v = np.empty(3)
        self.estimate = self._new_estimate()
        c = config
        # no noise, no bias: the estimate is the picked sample itself (update's float path)
        self._plain = not (c.position_noise_m > 0 or any(c.position_bias_std_m) or c.velocity_noise_m_s > 0
                           or c.attitude_noise_rad > 0 or c.rate_noise_rad_s > 0)

    def _new_estimate(self) -> StateEstimate:
        """A fresh estimate whose five vectors are views of one buffer (``_est16``: position, velocity,
        quaternion, Euler angles, body rates), so update writes them with one assignment."""
        buf = self._est16 = np.zeros(16)
        buf[6] = 1.0
        return StateEstimate(position_m=buf[0:3], velocity_m_s=buf[3:6], quaternion=buf[6:10],
                             euler_rad=buf[10:13], body_rates_rad_s=buf[13:16])

    def reset(self) -> None:
        self._bias = None
        self._bias_t = 0
        super().reset()
        self.estimate = self._new_estimate()
        self._queue.clear()
        self._odom.clear()
        self._odom_origin = None
        self._kf = None  # (t, p, v, a)

    def on_truth(self, msg: Any) -> None:
        self.on_truth_fields(_truth_fields(msg))

    def on_truth_fields(self, f: tuple) -> None:
        """HIL_STATE_QUATERNION's payload: time_usec, attitude_quaternion[4], rollspeed, pitchspeed,
        yawspeed, lat, lon, alt, vx, vy, vz, ind_airspeed, true_airspeed, xacc, yacc, zacc."""
        lat, lon, alt = f[8] * 1e-7, f[9] * 1e-7, f[10] * 1e-3  # units.degE7_to_deg, mm_to_m
        geo = self._geo
        if geo is None:
            self._set_origin(lat, lon, alt)
            geo = self._geo
        t = int(f[0])
        # units.q_enu_flu_from_q_ned_frd: s (w + z, x + y, x - y, w - z), made w >= 0
        w, x, y, z = f[1], f[2], f[3], f[4]
        s = _S_HALF
        qw = s * (w + z)
        q: tuple = ((qw, s * (x + y), s * (x - y), s * (w - z)) if not qw < 0.0 else
                    (-qw, -(s * (x + y)), -(s * (x - y)), -(s * (w - z))))
        rates = (f[5], -f[6], -f[7])  # units.frd_to_flu
        vel: tuple = (f[12] * 1e-2, f[11] * 1e-2, -(f[13] * 1e-2))  # units.ned_to_enu of cm/s -> m/s
        # geo.to_local: sim.sensors.geodetic_to_local's arithmetic with the origin's radii computed once
        d = lon - geo._lon0  # type: ignore[union-attr]
        dlon = d if -180.0 <= d < 180.0 else (d + 180.0) % 360.0 - 180.0  # sim.sensors._wrap_deg
        pos: tuple = (_radians(dlon) * geo._r_lon, _radians(lat - geo._lat0) * geo._r_lat,  # type: ignore[union-attr]
                      alt - geo._alt0)  # type: ignore[union-attr]
        odo = self._odom.pop(t, None) if self._odom else None
        if odo is not None and self.config.prefer_odometry:
            pos, vel = odo
        else:
            g = _G0  # units.mG_to_m_s2, then ned_to_enu
            acc = (f[17] * 1e-3 * g, f[16] * 1e-3 * g, -(f[18] * 1e-3 * g))
            L = self.config.dequantize_gain
            if L > 0.0:  # the dequantizing filter (class docstring), per axis
                kf = self._kf
                if kf is None or not (0 < t - kf[0] < 100_000):
                    self._kf = (t, pos, vel, acc)
                else:
                    dt = (t - kf[0]) * 1e-6
                    kp, kv, ka = kf[1], kf[2], kf[3]
                    a0, a1, a2 = 0.5 * (ka[0] + acc[0]), 0.5 * (ka[1] + acc[1]), 0.5 * (ka[2] + acc[2])
                    p0 = kp[0] + kv[0] * dt + 0.5 * a0 * dt * dt
                    p1 = kp[1] + kv[1] * dt + 0.5 * a1 * dt * dt
                    p2 = kp[2] + kv[2] * dt + 0.5 * a2 * dt * dt
                    v0, v1, v2 = kv[0] + a0 * dt, kv[1] + a1 * dt, kv[2] + a2 * dt
                    v0 += L * (vel[0] - v0)
                    v1 += L * (vel[1] - v1)
                    v2 += L * (vel[2] - v2)
                    p0 += L * (pos[0] - p0)
                    p1 += L * (pos[1] - p1)
                    p2 += L * (pos[2] - p2)
                    pos, vel = (p0, p1, p2), (v0, v1, v2)
                    self._kf = (t, pos, vel, acc)
        queue = self._queue
        # samples stamped after this one came from a clock that went back (a hostile or restarted
        # simulator's): dropped, or the oldest-first pick below would hold the estimate behind them
        while queue and queue[-1].t_us > t:
            queue.pop()
        queue.append(_TruthSample(t, pos, vel, q, rates))
        # keep what a delayed read can still need, and a bounded backlog
        delay = self.config.delay_us
        while len(queue) > 2 and queue[1].t_us <= t - delay:
            queue.popleft()
        while len(queue) > 4096:
            queue.popleft()

    def on_odometry(self, msg: Any) -> None:
        """The simulator's ODOMETRY (local NED, float metres): position/velocity without quantization.

        Its origin is the simulator's; ours is the vehicle's first position
        (PX4's), so positions are taken relative to the first ODOMETRY sample.
        It replaces the position/velocity of the truth sample with the same
        ``time_usec``, whichever of the two arrives first.
        """
        self.on_odometry_fields(_odometry_fields(msg))

    def on_odometry_fields(self, f: tuple) -> None:
        """ODOMETRY's payload: time_usec, x, y, z, q[4], vx, vy, vz, ... child_frame_id at 57."""
        if not self.config.prefer_odometry:
            return
        t = int(f[0])
        if f[57] == _BODY_FRD:  # twist in body axes -> NED (quat_to_rotation(q) @ v, numpy's product)
            w, x, y, z = float(f[4]), float(f[5]), float(f[6]), float(f[7])
            _PUT9(self._R, 0, 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                  2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                  2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
            v = self._v
            _PUT3(v, 0, f[8], f[9], f[10])
            v0, v1, v2 = _GET3(_dot(self._R, v))  # (np.dot and @ are the same BLAS gemv here)
        else:
            v0, v1, v2 = float(f[8]), float(f[9]), float(f[10])
        px, py, pz = float(f[2]), float(f[1]), -float(f[3])  # units.ned_to_enu
        o = self._odom_origin
        if o is None:
            o = self._odom_origin = (px, py, pz)
        pos = (px - o[0], py - o[1], pz - o[2])
        vel = (v1, v0, -v2)
        queue = self._queue
        last = queue[-1] if queue else None
        if last is not None and last.t_us == t:
            last.position_m, last.velocity_m_s = pos, vel
            return
        self._odom[t] = (pos, vel)
        if len(self._odom) > 64:  # truth never came for these
            for k in sorted(self._odom)[:-32]:
                del self._odom[k]

    def _pick(self, t_us: int) -> _TruthSample | None:
        target = t_us - self.config.delay_us
        queue = self._queue
        n = len(queue)
        if n:
            last = queue[-1]
            # the newest (no delay), the common case: what the scan below gives when every sample is <= target
            if last.t_us <= target and (n == 1 or (n == 2 and queue[0].t_us <= target)):
                return last
        pick = None
        for s in queue:
            if s.t_us <= target:
                pick = s
            else:
                break
        return pick

    def update(self, t_us: int) -> StateEstimate:
        return self.update_checked(t_us)[0]

    def update_checked(self, t_us: int) -> tuple[StateEstimate, bool]:
        est = self.estimate
        est.t_us = t_us
        pick = self._pick(t_us)
        if pick is None:
            return est, estimate_finite(est)
        pos, vel, q, rates = pick.position_m, pick.velocity_m_s, pick.quaternion, pick.body_rates_rad_s
        if not self._plain:
            cfg, rng = self.config, self.rng
            if cfg.position_noise_m > 0:
                pos = pos + rng.normal(0.0, cfg.position_noise_m, 3)
            if any(cfg.position_bias_std_m):
                pos = pos + self._position_bias(pick.t_us)
            if cfg.velocity_noise_m_s > 0:
                vel = vel + rng.normal(0.0, cfg.velocity_noise_m_s, 3)
            if cfg.attitude_noise_rad > 0:
                d = rng.normal(0.0, cfg.attitude_noise_rad, 3) * 0.5
                q = quat_normalize(quat_multiply(np.asarray(q, dtype=float), np.array([1.0, d[0], d[1], d[2]])))
            if cfg.rate_noise_rad_s > 0:
                rates = rates + rng.normal(0.0, cfg.rate_noise_rad_s, 3)
            est.position_m[:] = pos
            est.velocity_m_s[:] = vel
            est.quaternion[:] = q
            est.euler_rad[:] = quat_to_euler(q)
            est.body_rates_rad_s[:] = rates
            est.attitude_valid = est.position_valid = True
            return est, estimate_finite(est)
        # sim.frames.quat_to_euler on floats
        w, x, y, z = q
        phi = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        sn = 2 * (w * y - z * x)
        theta = math.asin(1.0 if sn > 1.0 else (-1.0 if sn < -1.0 else sn))
        psi = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        p0, p1, p2 = pos
        v0, v1, v2 = vel
        r0, r1, r2 = rates
        buf = self._est16
        if est.position_m.base is buf:  # (the estimate's own buffer, as _new_estimate made it)
            _PUT16(buf, 0, p0, p1, p2, v0, v1, v2, w, x, y, z, phi, theta, psi, r0, r1, r2)
        else:
            est.position_m[:] = pos
            est.velocity_m_s[:] = vel
            est.quaternion[:] = q
            est.euler_rad[:] = (phi, theta, psi)
            est.body_rates_rad_s[:] = rates
        est.attitude_valid = est.position_valid = True
        # finite: numpy's sum of the vectors' dot products is finite when this plain sum of squares is far
        # from overflowing (NaN and inf fail the comparison); only near (or beyond) it ask numpy itself
        ss = (p0 * p0 + p1 * p1 + p2 * p2 + v0 * v0 + v1 * v1 + v2 * v2 + w * w + x * x + y * y + z * z
              + phi * phi + theta * theta + psi * psi + r0 * r0 + r1 * r1 + r2 * r2)
        return est, (True if ss < 1e300 else estimate_finite(est))

    def _position_bias(self, t_us: int) -> np.ndarray:
        """The Gauss-Markov bias at t_us (exact discretisation: b = a b + sqrt(1 - a^2) sigma n)."""
        std = np.asarray(self.config.position_bias_std_m, dtype=float)
        b, t0 = self._bias, self._bias_t
        if b is None:
            b = self.rng.normal(0.0, 1.0, 3) * std
        elif t_us > t0:
            a = math.exp(-(t_us - t0) * 1e-6 / self.config.position_bias_tau_s)
            b = a * b + math.sqrt(1.0 - a * a) * self.rng.normal(0.0, 1.0, 3) * std
        else:
            return b
        self._bias, self._bias_t = b, t_us
        return b


class ComplementaryFilter(Estimator):
    """Mahony attitude filter + GPS/baro-corrected inertial position (see the module text)."""

    def __init__(self, config: EstimatorConfig, rng: np.random.Generator,
                 mag_reference_ned_gauss: tuple[float, float, float] = (0.21506, 0.01021, 0.42974),
                 gravity_m_s2: float = 9.81) -> None:
        super().__init__(config, rng)
        self._mag_ref = units.ned_to_enu(mag_reference_ned_gauss)
        self._mag_ref_heading = math.atan2(self._mag_ref[1], self._mag_ref[0])
        self._g = gravity_m_s2
        self.reset()

    def reset(self) -> None:
        super().reset()
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._bias = np.zeros(3)
        self._p = np.zeros(3)
        self._v = np.zeros(3)
        self._rates = np.zeros(3)
        self._t_imu: int | None = None
        self._t_att0: int | None = None
        self._att_init = False
        self._gps_good_since: int | None = None
        self._baro_ref: float | None = None  # baro altitude at the origin
        self._last_baro_alt: float | None = None
        self._last_mag: np.ndarray | None = None

    def _init_attitude(self, f_body: np.ndarray, m_body: np.ndarray | None) -> None:
        """Roll/pitch from the gravity direction, yaw from the magnetometer (TRIAD-like)."""
        fx, fy, fz = f_body
        phi = math.atan2(fy, fz)
        theta = math.atan2(-fx, math.hypot(fy, fz))
        psi = 0.0
        if m_body is not None:
            from sim.frames import euler_to_rotation

            R0 = euler_to_rotation(phi, theta, 0.0)
            m_w = R0 @ m_body
            psi = self._mag_ref_heading - math.atan2(m_w[1], m_w[0])
        from sim.frames import euler_to_quat

        self._q = euler_to_quat(phi, theta, psi)
        self._att_init = True

    def on_sensor(self, msg: Any) -> None:
        t = int(msg.time_usec)
        bits = int(msg.fields_updated)
        have_acc = (bits & _ACC_BITS) == _ACC_BITS
        have_gyro = (bits & _GYRO_BITS) == _GYRO_BITS
        f = units.frd_to_flu((msg.xacc, msg.yacc, msg.zacc)) if have_acc else None
        if (bits & _MAG_BITS) == _MAG_BITS:
            self._last_mag = units.frd_to_flu((msg.xmag, msg.ymag, msg.zmag))
        if (bits & _BARO_BITS) == _BARO_BITS:
            self._last_baro_alt = float(msg.pressure_alt)
            self._on_baro(self._last_baro_alt)
        if not have_gyro:
            return
        w = units.frd_to_flu((msg.xgyro, msg.ygyro, msg.zgyro))
        if not self._att_init:
            if f is not None:
                self._init_attitude(f, self._last_mag)
                self._t_att0 = t
            self._t_imu = t
            return
        dt = (t - self._t_imu) * 1e-6 if self._t_imu is not None else 0.0
        self._t_imu = t
        if not (0.0 < dt < 0.1):
            return
        cfg = self.config
        R = quat_to_rotation(self._q)
        corr = np.zeros(3)
        if f is not None:
            fn = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
            # only trust the accelerometer's direction near 1 g (not in hard manoeuvres)
            if fn > 1e-3 and abs(fn - self._g) < 0.3 * self._g:
                v_pred = R[2, :]  # world z (up) in body = R^T e_z: the direction of specific force at rest
                corr += cfg.acc_gain * np.cross(f / fn, v_pred)
        if self._last_mag is not None:
            m_w = R @ self._last_mag
            if math.hypot(m_w[0], m_w[1]) > 1e-6:
                # the field's heading in the estimated world frame is off by minus the yaw error:
                # turn the estimate about world z by err (R[2, :] is world z in body axes)
                err = _wrap(self._mag_ref_heading - math.atan2(m_w[1], m_w[0]))
                corr += cfg.mag_gain * err * R[2, :]
        self._bias -= cfg.bias_gain * corr * dt
        omega = w - self._bias + corr
        self._rates = w - self._bias
        dq = np.array([1.0, 0.5 * omega[0] * dt, 0.5 * omega[1] * dt, 0.5 * omega[2] * dt])
        self._q = quat_normalize(quat_multiply(self._q, dq))
        if f is not None and self._geo is not None:
            a_w = quat_to_rotation(self._q) @ f
            a_w[2] -= self._g
            self._p += self._v * dt + 0.5 * a_w * dt * dt
            self._v += a_w * dt

    def _on_baro(self, alt_m: float) -> None:
        if self._geo is None or self._baro_ref is None:
            return
        z_baro = alt_m - self._baro_ref
        self._p[2] += self.config.baro_gain * (z_baro - self._p[2])

    def on_gps(self, msg: Any) -> None:
        cfg = self.config
        # HIL_GPS.time_usec is UTC (PX4 takes it as such): validity timing uses the IMU clock instead
        t = self._t_imu if self._t_imu is not None else 0
        eph_m = msg.eph * 0.01  # PX4 reads HIL_GPS eph/epv as cm
        good = msg.fix_type >= 3 and eph_m < cfg.gps_max_eph_m and msg.satellites_visible >= cfg.gps_min_satellites
        if not good:
            self._gps_good_since = None
            return
        lat, lon, alt = units.degE7_to_deg(msg.lat), units.degE7_to_deg(msg.lon), units.mm_to_m(msg.alt)
        vel = units.ned_to_enu((units.cm_s_to_m_s(msg.vn), units.cm_s_to_m_s(msg.ve), units.cm_s_to_m_s(msg.vd)))
        if self._geo is None:
            self._set_origin(lat, lon, alt)
            self._p[:] = 0.0
            self._v[:] = vel
            self._baro_ref = self._last_baro_alt
        if self._gps_good_since is None:
            self._gps_good_since = t
        p_gps = self._geo.to_local(lat, lon, alt)
        e = p_gps - self._p
        self._p += cfg.gps_position_gain * e
        self._v += cfg.gps_velocity_gain * (vel - self._v) + cfg.gps_pos_to_vel_gain * 0.1 * e
        if self._baro_ref is None and self._last_baro_alt is not None:
            self._baro_ref = self._last_baro_alt - self._p[2]

    def update(self, t_us: int) -> StateEstimate:
        est = self.estimate
        est.t_us = t_us
        cfg = self.config
        est.quaternion[:] = self._q
        est.euler_rad[:] = quat_to_euler(self._q)
        est.body_rates_rad_s[:] = self._rates
        est.position_m[:] = self._p
        est.velocity_m_s[:] = self._v
        est.attitude_valid = self._att_init and self._t_att0 is not None and (
            t_us - self._t_att0 >= cfg.init_time_s * 1e6)
        est.position_valid = est.attitude_valid and self._gps_good_since is not None and (
            t_us - self._gps_good_since >= cfg.init_time_s * 1e6)
        return est


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def make_estimator(config: EstimatorConfig, rng: np.random.Generator, gravity_m_s2: float = 9.81) -> Estimator:
    """The estimator the config names."""
    if config.kind == "groundtruth":
        return GroundTruthEstimator(config, rng)
    return ComplementaryFilter(config, rng, gravity_m_s2=gravity_m_s2)
