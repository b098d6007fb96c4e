"""The lockstep simulator: rigid body, BLDC motors behind their ESCs, wind, sensors.

How it works. The simulator owns an integer microsecond clock. ``advance(us)``
runs whole physics steps (``rates.physics_hz``, default 1 kHz); inside each,
``rates.esc_hz / rates.physics_hz`` ESC ticks (default 8) run the ESC (open-loop
duty, or the closed-loop speed law handed in from ``controllers``) and
integrate every motor with RK4. The rigid body then takes one RK4 step with the
rotor thrust and torques averaged over the ESC ticks (trapezoid in w^2), the
wind force held from the step's start, and the ground as a unilateral
constraint. Sensors sample the state at their own integer periods. Nothing
here reads a wall clock; the same inputs and seed give bit-identical results.

Physics is in pure functions (``dynamics``, ``motor``, ``wind.aero_drag``);
this class only sequences them and holds state. The plant is built from the
*true* parameters (``nominal.perturbed(factors)``); the controllers never see
this object's parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from .config import InitialState, SimConfig
from .dynamics import rigid_body_derivative, rigid_body_rk4
from .frames import euler_to_quat, quat_to_euler, quat_to_rotation
from .geometry import rotor_layout
from .motor import (DISARMED_OUTPUT, ESC_BRAKE, F_CURRENT_LIMITED, F_VOLTAGE_CLIPPED, M_CURRENT, M_SPEED,
                    M_SUM_W, M_SUM_W2, M_VOLTAGE, compiled_esc_tick, disarmed_step, esc_tick_params,
                    motor_constants, motor_rk4)
from .params import VehicleParams


class EscLaw(Protocol):
    """The ESC firmware's speed loop (controllers.motor_loop), run at the ESC rate.

    Optionally also ``compiled_step(dt_s) -> fn | None`` with
    ``fn(omega_ref, omega, current, v_bat, dt_s, V_out) -> None`` the same law
    compiled (float64 arrays, V_out receives the volts); when it returns a
    function the simulator runs its ESC ticks with compiled kernels.
    """

    def reset(self) -> None: ...

    def step(self, omega_ref: np.ndarray, omega: np.ndarray, current: np.ndarray, v_bat: float,
             dt_s: float) -> np.ndarray: ...


class WindModel(Protocol):
    def reset(self, rng: np.random.Generator) -> None: ...

    def velocity(self, t_us: int, position_m: np.ndarray) -> np.ndarray: ...


def impact_message(speed_m_s: float, ground: Any) -> str:
    """The crash reason of a ground impact (also the compiled plant's, sim.plant_kernel)."""
    return f"ground impact at {speed_m_s:.2f} m/s (limit {ground.crash_speed_m_s} m/s)"


def tilt_message(tilt_deg: float, ground: Any) -> str:
    """The crash reason of a tilt past the limit (also the compiled plant's)."""
    return f"tilt {tilt_deg:.0f} deg beyond {ground.max_tilt_deg} deg"


def _vec(n: int) -> np.ndarray:
    return np.zeros(n)


@dataclass(slots=True)
class Truth:
    """Ground truth, in internal frames (world z up, body FLU), SI units.

    Updated in place at the end of every ``advance``; read, don't keep references
    to the arrays across calls if you need a snapshot (copy them).
    """

    t_us: int = 0
    position_m: np.ndarray = field(default_factory=lambda: _vec(3))
    velocity_m_s: np.ndarray = field(default_factory=lambda: _vec(3))
    quaternion: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    euler_rad: np.ndarray = field(default_factory=lambda: _vec(3))
    body_rates_rad_s: np.ndarray = field(default_factory=lambda: _vec(3))
    acceleration_m_s2: np.ndarray = field(default_factory=lambda: _vec(3))  # kinematic p_ddot, world
    angular_acceleration_rad_s2: np.ndarray = field(default_factory=lambda: _vec(3))  # omega_dot, body
    rotor_speed_rad_s: np.ndarray = field(default_factory=lambda: _vec(4))
    motor_current_A: np.ndarray = field(default_factory=lambda: _vec(4))
    motor_voltage_V: np.ndarray = field(default_factory=lambda: _vec(4))
    omega_ref_rad_s: np.ndarray = field(default_factory=lambda: _vec(4))  # ESC speed reference (speed_loop)
    current_ref_A: np.ndarray = field(default_factory=lambda: _vec(4))  # ESC current reference (speed_loop)
    voltage_saturated: np.ndarray = field(default_factory=lambda: np.zeros(4, dtype=bool))
    current_saturated: np.ndarray = field(default_factory=lambda: np.zeros(4, dtype=bool))
    battery_voltage_V: float = 0.0
    battery_current_A: float = 0.0
    wind_velocity_m_s: np.ndarray = field(default_factory=lambda: _vec(3))
    aero_force_N: np.ndarray = field(default_factory=lambda: _vec(3))  # world
    aero_torque_N_m: np.ndarray = field(default_factory=lambda: _vec(3))  # body
    thrust_N: float = 0.0
    landed: bool = True
    crashed: bool = False
    crash_reason: str = ""


class Simulator:
    """Quadrotor (or hex/octo) plant with motors, ESCs, wind and sensors."""

    def __init__(
        self,
        plant: VehicleParams,
        config: SimConfig,
        wind: WindModel,
        aero: Any,
        sensors: Any | None = None,
        esc_law: EscLaw | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        from .wind import aero_drag_components

        self.plant, self.config, self.wind, self.aero = plant, config, wind, aero
        self.sensors, self.esc_law = sensors, esc_law
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._aero_drag = aero_drag_components
        if config.esc.mode == "speed_loop" and esc_law is None:
            raise ValueError("esc.mode speed_loop needs an ESC law (controllers.motor_loop)")
        af, mo = plant.airframe, plant.motor
        self.n = af.n_rotors
        positions, spins = rotor_layout(af)
        self._pos_x = tuple(p[0] for p in positions)
        self._pos_y = tuple(p[1] for p in positions)
        self._spin = spins
        self._kb, self._kt = af.kappa_b, af.kappa_tau
        self._mc = motor_constants(mo, af.kappa_tau)
        self._mass = af.mass_kg
        self._inertia = (af.Ixx_kg_m2, af.Iyy_kg_m2, af.Izz_kg_m2)
        self._g = af.gravity_m_s2
        self._Ir, self._Jm = af.rotor_inertia_kg_m2, mo.J_m_kg_m2
        self._R, self._Kb, self._imax = mo.R_ohm, mo.K_b_V_s_rad, mo.current_limit_A
        self._omega_max = mo.omega_max_rad_s
        self._V_oc, self._R_int = plant.battery.voltage_V, plant.battery.internal_resistance_ohm
        r = config.rates
        self._phys_us = r.physics_period_us
        self._esc_us = r.esc_period_us
        self._n_sub = self._phys_us // self._esc_us
        self._dt_phys = self._phys_us * 1e-6
        self._dt_esc = self._esc_us * 1e-6
        self._speed_loop = config.esc.mode == "speed_loop"
        self._idle = config.esc.idle_fraction
        self._disarmed_output = DISARMED_OUTPUT[config.esc.disarmed]
        self._brake = self._disarmed_output == ESC_BRAKE
        self._cos_max_tilt = math.cos(math.radians(config.ground.max_tilt_deg))
        self.truth = Truth(
            rotor_speed_rad_s=_vec(self.n), motor_current_A=_vec(self.n), motor_voltage_V=_vec(self.n),
            omega_ref_rad_s=_vec(self.n), current_ref_A=_vec(self.n),
            voltage_saturated=np.zeros(self.n, dtype=bool), current_saturated=np.zeros(self.n, dtype=bool),
        )
        self.reset(InitialState())

    # ------------------------------------------------------------------ state
    def reset(self, initial: InitialState) -> None:
        q = euler_to_quat(*initial.euler_rad)
        self._x = [*map(float, initial.position_m), *map(float, initial.velocity_m_s), *map(float, q),
                   *map(float, initial.body_rates_rad_s)]
        w0 = float(initial.rotor_speed_rad_s)
        self._w = [w0] * self.n
        # Start each motor at the current that holds its speed (0 at rest).
        mo = self.plant.motor
        i0 = (mo.B_m_N_m_s_rad * w0 + self._kt * w0 * w0) / mo.K_m_N_m_A
        self._i = [i0] * self.n
        self._V = [self._R * i0 + self._Kb * w0] * self.n
        self._u = [0.0] * self.n
        self._armed = False
        self._t_us = 0
        self._landed = self.config.ground.enabled and self._x[2] <= 0.0
        if self._landed:
            self._x[2] = 0.0
        self._crashed, self._crash_reason = False, ""
        self._v_bat, self._i_bat = self._V_oc, 0.0
        self._deriv = (0.0,) * 13
        self._wind = (0.0, 0.0, 0.0)
        self._f_aero = (0.0, 0.0, 0.0)
        self._t_aero = (0.0, 0.0, 0.0)
        self._thrust = 0.0
        self._vsat = [False] * self.n
        self._isat = [False] * self.n
        self._omega_ref = np.zeros(self.n)
        self._current_ref = np.zeros(self.n)
        self.wind.reset(self.rng)
        if self.esc_law is not None:
            self.esc_law.reset()
        self._samples: list = []
        self._update_truth()

    @property
    def t_us(self) -> int:
        return self._t_us

    @property
    def physics_period_us(self) -> int:
        return self._phys_us

    def set_actuators(self, u: np.ndarray | list[float], armed: bool = True) -> None:
        """ESC inputs, each clamped to [0, 1] (NaN -> 0).

        Disarmed ESCs ignore ``u`` and drive nothing: the motors freewheel (open windings)
        or are braked to a stop, as ``config.esc.disarmed`` says (sim.motor.disarmed_step);
        a rotor never reverses while disarmed.
        """
        if len(u) != self.n:
            raise ValueError(f"expected {self.n} actuator values, got {len(u)}")
        idle = self._idle if armed else 0.0
        out = self._u
        for k in range(self.n):
            v = float(u[k])
            v = 0.0 if not (v == v) or v < 0.0 else (1.0 if v > 1.0 else v)
            out[k] = idle + (1.0 - idle) * v if armed else 0.0
        if self._armed and not armed and self.esc_law is not None:
            self.esc_law.reset()
        self._armed = armed

    def sensor_samples(self) -> list:
        """Sensor samples produced since the last call, in time order."""
        s, self._samples = self._samples, []
        return s

    # --------------------------------------------------------------- stepping
    def advance(self, duration_us: int) -> None:
        """Run ``duration_us`` of simulated time (a whole number of physics steps)."""
        if duration_us % self._phys_us:
            raise ValueError(f"advance({duration_us}) is not a multiple of the physics period {self._phys_us} us")
        for _ in range(duration_us // self._phys_us):
            if self._crashed:
                self._t_us += self._phys_us
                continue
            self._physics_step()
        self._update_truth()

    def _esc_voltages(self) -> list[float]:
        n, vbat = self.n, self._v_bat
        if not self._armed:
            return [0.0] * n
        if self._speed_loop:
            wr = self._omega_ref
            for k in range(n):
                wr[k] = self._u[k] * self._omega_max
            V = self.esc_law.step(wr, np.array(self._w), np.array(self._i), vbat, self._dt_esc)
            cref = getattr(self.esc_law, "current_ref_A", None)
            if cref is not None:
                self._current_ref[:] = cref
            V = [float(v) for v in V]
        else:
            V = [uk * vbat for uk in self._u]
        return V

    def _esc_compiled(self) -> tuple | None:
        """Buffers of the compiled ESC ticks, built on the first physics step; None -> Python ticks.

        Compiled only with a speed-loop ESC law that offers ``compiled_step``
        (controllers.motor_loop with numba, unless QUADLINK_NO_JIT=1); open
        loop and laws without a kernel keep the Python loop below.
        """
        cached = self.__dict__.get("_esc_fast", False)
        if cached is not False:
            return cached
        fast = None
        get = getattr(self.esc_law, "compiled_step", None) if self._speed_loop else None
        fn = get(self._dt_esc) if get is not None else None
        if fn is not None and getattr(self.esc_law, "n", self.n) == self.n:  # compiled code has no bounds checks
            n = self.n
            M = np.zeros((5, n))
            F = np.zeros((2, n), dtype=np.bool_)
            prm = esc_tick_params(self.plant.motor, self._kt, self._dt_esc, self._V_oc, self._R_int)
            # Fixed views, so the per-tick calls pass the same objects (no slicing per tick).
            prm_off = esc_tick_params(self.plant.motor, self._kt, self._dt_esc, self._V_oc, self._R_int,
                                      self._disarmed_output)
            fast = (fn, compiled_esc_tick(), M, F, prm, np.zeros(2), np.zeros(n), M[M_CURRENT], M[M_SPEED],
                    prm_off)
        self._esc_fast = fast
        return fast

    def _esc_ticks_compiled(self, fast: tuple) -> tuple[list[float], list[float]]:
        """The n_sub ESC ticks of one physics step with the compiled law and ``esc_tick``.

        Same sequence and arithmetic as ``_esc_ticks_python``
        (bit-identical); returns the trapezoid sums of w|w| and w per motor.
        Two compiled calls per tick: numba cannot take the law (from
        controllers) as an argument of a cached kernel (recompiled every
        process, and slow to dispatch), and sim does not import controllers.
        """
        law_fn, tick, M, F, prm, bat, V_cmd, i_row, w_row, prm_off = fast
        M[M_CURRENT] = self._i
        M[M_SPEED] = self._w
        M[M_SUM_W2:M_SUM_W + 1] = 0.0
        vbat = self._v_bat
        bat[0], bat[1] = vbat, self._i_bat
        armed, dt = self._armed, self._dt_esc
        if armed:
            wr = self._omega_ref
            for k in range(self.n):
                wr[k] = self._u[k] * self._omega_max
            for _ in range(self._n_sub):
                law_fn(wr, w_row, i_row, vbat, dt, V_cmd)
                vbat = tick(V_cmd, M, F, prm, bat)
        else:
            V_cmd[:] = 0.0  # disarmed ESCs do not run the law; prm_off: freewheel or brake
            for _ in range(self._n_sub):
                tick(V_cmd, M, F, prm_off, bat)
        self._i[:] = i_row.tolist()
        self._w[:] = w_row.tolist()
        self._V[:] = M[M_VOLTAGE].tolist()
        self._vsat[:] = F[F_VOLTAGE_CLIPPED].tolist()
        self._isat[:] = F[F_CURRENT_LIMITED].tolist()
        self._v_bat, self._i_bat = float(bat[0]), float(bat[1])
        if armed:
            cref = getattr(self.esc_law, "current_ref_A", None)
            if cref is not None:
                self._current_ref[:] = cref
        return M[M_SUM_W2].tolist(), M[M_SUM_W].tolist()

    def _esc_ticks_python(self, w: list[float], i: list[float], c: tuple[float, ...],
                          dt: float) -> tuple[list[float], list[float]]:
        """The n_sub ESC ticks in Python (open loop, or a law without a compiled kernel)."""
        n = self.n
        sum_w2 = [0.0] * n
        sum_w = [0.0] * n
        p_bat = 0.0
        R_ohm, Kb, imax = self._R, self._Kb, self._imax
        armed, brake = self._armed, self._brake
        for _ in range(self._n_sub):
            V = self._esc_voltages() if armed else None
            vbat = self._v_bat
            p_bat = 0.0
            for k in range(n):
                ik, wk = i[k], w[k]
                if armed:
                    v = V[k]
                    vs = False
                    if v > vbat:
                        v, vs = vbat, True
                    elif v < 0.0:
                        v, vs = 0.0, True
                    # ESC current limit: do not let the winding current grow past the limit.
                    cs = False
                    if ik >= imax and v > R_ohm * ik + Kb * wk:
                        v, cs = R_ohm * ik + Kb * wk, True
                    i_new, w_new = motor_rk4(ik, wk, v, dt, c)
                else:  # open windings or braked to rest: no applied voltage, never reverses
                    v, vs, cs = 0.0, False, False
                    i_new, w_new = disarmed_step(ik, wk, dt, c, brake)
                sum_w2[k] += 0.5 * (wk * abs(wk) + w_new * abs(w_new))
                sum_w[k] += 0.5 * (wk + w_new)
                i[k], w[k] = i_new, w_new
                self._V[k] = v
                self._vsat[k], self._isat[k] = vs, cs
                # Ideal ESC: battery power equals motor terminal power (PWM average).
                p_bat += v * i_new
            self._i_bat = max(p_bat, 0.0) / vbat if vbat > 0 else 0.0
            self._v_bat = max(self._V_oc - self._R_int * self._i_bat, 0.0)
        return sum_w2, sum_w

    def _physics_step(self) -> None:
        n = self.n
        x = self._x
        t_us = self._t_us
        pos = np.array(x[0:3])
        # Wind and aerodynamic drag, held over the step (they vary on a much slower scale).
        wv = self.wind.velocity(t_us, pos)
        R = quat_to_rotation(x[6:10])
        fx, fy, fz, ax, ay, az = self._aero_drag(x[3:6], R, wv, self.aero)
        self._wind = (float(wv[0]), float(wv[1]), float(wv[2]))
        self._f_aero = (fx, fy, fz)
        self._t_aero = (ax, ay, az)

        # ESC ticks: ESC law, current limit, motor RK4; trapezoid averages of w^2 and w.
        w, i, c, dt = self._w, self._i, self._mc, self._dt_esc
        w_start = list(w)
        fast = self._esc_compiled()
        if fast is not None:
            sum_w2, sum_w = self._esc_ticks_compiled(fast)
        else:
            sum_w2, sum_w = self._esc_ticks_python(w, i, c, dt)
        inv = 1.0 / self._n_sub
        kb, kt, Jm_dt = self._kb, self._kt, self._Jm / self._dt_phys
        thrust = 0.0
        tx = ty = tz = 0.0
        h_r = 0.0
        for k in range(n):
            fk = kb * sum_w2[k] * inv
            thrust += fk
            tx += self._pos_y[k] * fk
            ty -= self._pos_x[k] * fk
            s = self._spin[k]
            # Reaction on the frame: propeller drag plus the torque that accelerates the rotor.
            tz -= s * (kt * sum_w2[k] * inv + Jm_dt * (w[k] - w_start[k]))
            h_r += s * sum_w[k] * inv
        h_r *= self._Ir
        self._thrust = thrust
        torque = (tx + self._t_aero[0], ty + self._t_aero[1], tz + self._t_aero[2])
        force = self._f_aero
        args = (thrust, torque, force, h_r, self._mass, self._inertia, self._g)

        if self._landed:
            bz = 1.0 - 2.0 * (x[7] * x[7] + x[8] * x[8])
            if thrust * bz + force[2] - self._mass * self._g > 0.0:
                self._landed = False
        if self._landed:
            self._deriv = (0.0,) * 13
        else:
            x = rigid_body_rk4(x, self._dt_phys, *args)
            self._deriv = rigid_body_derivative(x, *args)
            self._check_ground(x)
            self._x = x
        self._t_us = t_us + self._phys_us
        if self.sensors is not None:
            self._update_sensors()

    def _check_ground(self, x: list[float]) -> None:
        g = self.config.ground
        if g.enabled and x[2] < 0.0:
            impact = -x[5]
            if impact > g.crash_speed_m_s:
                self._crash(impact_message(impact, g))
            x[2] = 0.0
            x[3] = x[4] = x[5] = 0.0
            x[10] = x[11] = x[12] = 0.0
            # The landing gear levels the frame; yaw is kept.
            psi = quat_to_euler(x[6:10])[2]
            x[6:10] = [float(v) for v in euler_to_quat(0.0, 0.0, psi)]
            self._landed = True
            self._deriv = (0.0,) * 13
        bz = 1.0 - 2.0 * (x[7] * x[7] + x[8] * x[8])
        if not self._crashed and bz < self._cos_max_tilt:
            tilt = math.degrees(math.acos(max(-1.0, min(1.0, bz))))
            self._crash(tilt_message(tilt, g))

    def _crash(self, reason: str) -> None:
        self._crashed, self._crash_reason = True, reason

    def _update_sensors(self) -> None:
        x, d = self._x, self._deriv
        self.sensors.update(
            self._t_us, np.array(x[0:3]), np.array(x[3:6]), np.array(x[6:10]), np.array(x[10:13]),
            np.array(d[3:6]),
        )
        self._samples.extend(self.sensors.drain())

    def _update_truth(self) -> None:
        tr, x, d = self.truth, self._x, self._deriv
        tr.t_us = self._t_us
        tr.position_m[:] = x[0:3]
        tr.velocity_m_s[:] = x[3:6]
        tr.quaternion[:] = x[6:10]
        tr.euler_rad[:] = quat_to_euler(tr.quaternion)
        tr.body_rates_rad_s[:] = x[10:13]
        tr.acceleration_m_s2[:] = d[3:6]
        tr.angular_acceleration_rad_s2[:] = d[10:13]
        tr.rotor_speed_rad_s[:] = self._w
        tr.motor_current_A[:] = self._i
        tr.motor_voltage_V[:] = self._V
        tr.omega_ref_rad_s[:] = self._omega_ref if self._speed_loop else np.nan
        tr.current_ref_A[:] = self._current_ref if self._speed_loop else np.nan
        tr.voltage_saturated[:] = self._vsat
        tr.current_saturated[:] = self._isat
        tr.battery_voltage_V = self._v_bat
        tr.battery_current_A = self._i_bat
        tr.wind_velocity_m_s[:] = self._wind
        tr.aero_force_N[:] = self._f_aero
        tr.aero_torque_N_m[:] = self._t_aero
        tr.thrust_N = self._thrust
        tr.landed = self._landed
        tr.crashed = self._crashed
        tr.crash_reason = self._crash_reason
