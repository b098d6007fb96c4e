"""Flat-array layouts shared by the compiled frame controllers and the compiled closed loop.

The compiled path (bridge.compiled_loop) passes the typed messages of
controllers.types as float64 arrays; these offsets are their one definition.
n is the rotor count.

MEAS (MEAS_SIZE + n): FrameMeasurement.
REF (REF_SIZE): FlatReference.
CMD (cmd_size(n)): ActuatorCommand (saturated as 0.0 / 1.0).
"""

from __future__ import annotations

from sim.jit import kernel

# FrameMeasurement
M_POS = 0  # position_m (3)
M_VEL = 3  # velocity_m_s (3)
M_EUL = 6  # euler_rad (3)
M_RATES = 9  # body_rates_rad_s (3)
M_FAERO = 12  # aero_force_N (3), world
M_TAERO = 15  # aero_torque_N_m (3), body
M_LANDED = 18  # landed (0/1)
M_HAS_AERO = 19  # 1: aero_force_N / aero_torque_N_m are given (not None); 0: None
M_HAS_ROTOR = 20  # 1: rotor_speed_rad_s is given (not None); 0: None
M_ROTOR = 21  # rotor_speed_rad_s (n)
MEAS_SIZE = 21  # + n

# FlatReference
R_POS = 0  # position_m (3)
R_VEL = 3  # velocity_m_s (3)
R_ACC = 6  # acceleration_m_s2 (3)
R_JERK = 9  # jerk_m_s3 (3)
R_YAW = 12
R_YAW_RATE = 13
R_YAW_ACC = 14
REF_SIZE = 15


# ActuatorCommand: u (n) | U (4) | rotor_speed_ref_rad_s (n) | saturated (n); offsets callable in kernels too
@kernel
def cmd_u(n):
    return 0


@kernel
def cmd_U(n):
    return n


@kernel
def cmd_omega_ref(n):
    return n + 4


@kernel
def cmd_saturated(n):
    return 2 * n + 4


@kernel
def cmd_size(n):
    return 3 * n + 4
