"""Configuration of the simulator itself: rates, ground, initial state, ESC."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from .params import ParamError, require_nonnegative, require_positive

US_PER_S = 1_000_000


def period_us(rate_hz: float, name: str) -> int:
    """Integer period in microseconds of a rate; ParamError when it is not exact."""
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise ParamError(name, "a rate in Hz > 0", rate_hz)
    p = US_PER_S / rate_hz
    if abs(p - round(p)) > 1e-9:
        raise ParamError(name, "a rate whose period is a whole number of microseconds", rate_hz)
    return int(round(p))


@dataclass(frozen=True)
class RatesConfig:
    """Fixed rates; every period must be an integer multiple of the ESC (base) period."""

    esc_hz: float = 8000.0  # motor electrical/mechanical integration and the ESC firmware law
    physics_hz: float = 1000.0  # rigid body (RK4); rotor thrust averaged over the ESC sub-steps
    controller_hz: float = 1000.0  # outer loop (frame controller)

    def __post_init__(self) -> None:
        base = period_us(self.esc_hz, "esc_hz")
        for name in ("physics_hz", "controller_hz"):
            p = period_us(getattr(self, name), name)
            if p % base:
                raise ParamError(name, f"a rate whose period is a multiple of the ESC period ({base} us)",
                                 getattr(self, name))
        if period_us(self.controller_hz, "controller_hz") % period_us(self.physics_hz, "physics_hz"):
            raise ParamError("controller_hz", "a rate whose period is a multiple of the physics period",
                             self.controller_hz)

    @property
    def esc_period_us(self) -> int:
        return period_us(self.esc_hz, "esc_hz")

    @property
    def physics_period_us(self) -> int:
        return period_us(self.physics_hz, "physics_hz")

    @property
    def controller_period_us(self) -> int:
        return period_us(self.controller_hz, "controller_hz")


@dataclass(frozen=True)
class GroundConfig:
    """Flat ground at z = 0 (world z up), as a unilateral constraint.

    While landed the vehicle rests (no penetration, no bounce) until the net
    vertical force lifts it; touching down below ``crash_speed_m_s`` lands it
    (velocity and rates zeroed, roll/pitch levelled by the landing gear), above
    it, or tilting beyond ``max_tilt_deg`` in flight, is a crash and ends the run.
    """

    enabled: bool = True
    crash_speed_m_s: float = 2.0  # vertical impact speed above which touching the ground is a crash
    max_tilt_deg: float = 80.0  # attitude beyond this tilt (from level) is a crash

    def __post_init__(self) -> None:
        require_positive(self, "crash_speed_m_s", "max_tilt_deg")
        if self.max_tilt_deg > 180:
            raise ParamError("max_tilt_deg", "a tilt in (0, 180] degrees", self.max_tilt_deg)


@dataclass(frozen=True)
class InitialState:
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    euler_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)  # phi, theta, psi (ZYX)
    body_rates_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotor_speed_rad_s: float = 0.0  # every rotor starts at this speed (0: resting on the ground)


@dataclass(frozen=True)
class EscConfig:
    """The ESC between the autopilot's output u in [0, 1] and the motor voltage.

    open_loop: V = u * V_bat (PWM duty). speed_loop: omega_ref = u * omega_max and the
    ESC firmware runs the paper's inner loop (controllers.motor_loop) at rates.esc_hz.

    disarmed: what the ESC does while disarmed (u ignored). freewheel: the bridge is
    open, no winding current, the rotor coasts down on propeller drag and bearing
    friction alone (most ESCs' default, e.g. BLHeli with brake-on-stop off). brake: the
    windings are shorted (0 V; the back-EMF drives a braking current) until the rotor
    stops, then released. In both the rotor never reverses (sim.motor.disarmed_step).
    """

    mode: Literal["open_loop", "speed_loop"] = "speed_loop"
    law: Literal["nominal", "robust"] = "robust"  # speed_loop only
    idle_fraction: float = 0.0  # armed idle output (PX4 sends 0 at zero thrust; idle is the ESC's business)
    disarmed: Literal["freewheel", "brake"] = "freewheel"  # disarmed output stage: open windings or brake to rest

    def __post_init__(self) -> None:
        if not (0.0 <= self.idle_fraction < 1.0):
            raise ParamError("idle_fraction", "a fraction in [0, 1)", self.idle_fraction)
        if self.disarmed not in ("freewheel", "brake"):
            raise ParamError("disarmed", "one of freewheel, brake", self.disarmed)


@dataclass(frozen=True)
class SimConfig:
    rates: RatesConfig = field(default_factory=RatesConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    esc: EscConfig = field(default_factory=EscConfig)
