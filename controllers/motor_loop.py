"""ESC firmware laws: the paper's cascaded speed/current loop per motor (Section 3.2, Theorem 2).

How it works (equations.md section 7, signs restored). Per motor, at the ESC
rate (default 8 kHz), with the nominal motor model (eq. 4, drag
``tau_l = kappa_tau w|w|`` as in ``sim.motor``):

    e_w   = w - r                       r: the smoothed speed reference (below)
    i_ref = (J/K_m) ( (B/J) w + tau_l/J + r_dot - k_w e_w - k0_w I_ew - xi_w2 )
    e_i   = i - i_ref
    V     = L ( (R/L) i + (K_b/L) w + di_ref/dt - k_i e_i - k0_i I_ei - xi_i2 ),  V in [0, V_bat]

``NominalMotorLoop`` has ``xi = 0``; ``RobustMotorLoop`` runs the super-twisting
estimators of Theorem 2 (with the equations.md reading that ``i_ref`` subtracts
``xi_w2``, the disturbance estimate):

    xi_w1' = -l_w1 |xi_w1 - e_w|^(1/2) sgn + xi_w2 + (K_m/J) i - (B/J) w - tau_l/J - r_dot
    xi_w2' = -l_w2 sgn(xi_w1 - e_w)
    xi_i1' = -l_i1 |xi_i1 - e_i|^(1/2) sgn + xi_i2 - (R/L) i - (K_b/L) w + V/L - di_ref/dt
    xi_i2' = -l_i2 sgn(xi_i1 - e_i)

so ``xi_w2 -> delta_w = dw/dt_true - f_w(w, i)`` with ``f_w`` the nominal
``(K_m i - B w - tau_l)/J`` (``speed_model_rad_s2``), and ``xi_i2 -> delta_i``
(``di/dt_true - (V - R i - K_b w)/L``). The estimators take one step per
call over the interval just elapsed: the model terms by the trapezoid rule
(both end samples are measured by then), ``V`` as the voltage actually applied
over that interval (the clipped one, so saturation does not corrupt them), and
the reference terms ``r_dot`` and ``di_ref/dt`` as the actual change of ``r``
and ``i_ref`` over the interval, so ``xi_2`` estimates the plant's delta and
not the law's own discretisation.

Reference derivatives. The frame controller changes ``omega_ref`` only at its
own rate (a staircase at 250 Hz - 1 kHz), which has no usable derivative. The
law therefore tracks ``r``, the output of a critically damped 2nd-order
prefilter of bandwidth ``reference_filter_rad_s`` driven by ``omega_ref``,
discretised exactly for a piecewise-constant input (ZOH, which the staircase
is). The filter state gives ``r``, ``r_dot`` and ``r_ddot`` exactly, with no
differencing. ``di_ref/dt`` is the analytic chain-rule derivative of the
``i_ref`` expression, with ``dw/dt`` from the model (``f_w + xi_w2``, the best
estimate the law has) and the ``d xi_w2/dt`` term left out (it is
``+-l_w2 J/K_m``, about 12 A/s at the default ``l_w2``, a sign-switching
term that would only add chatter to ``V``; the current estimator absorbs it).
On the first call after ``reset()`` the filter starts at the measured speed,
so a law started on a spinning (or stopped) rotor sees no reference jump.

Limits and anti-windup. ``i_ref`` is clamped to +-``current_limit_A`` (the
ESC's current limit, ``MotorParams``), in which case ``di_ref/dt = 0``. ``V`` is
clipped to ``[0, v_bat]`` (no reverse drive; a spinning rotor still brakes
through its back-EMF). Conditional integration: ``I_ei`` stops when ``V`` is
clipped and ``e_i`` would push it further out; when the current cannot follow
(``V`` clipped or ``i_ref`` clamped) in the direction ``e_w`` asks for, ``I_ew``
stops and the prefilter state is moved onto the rotor (``r = w``, ``r_dot`` =
the model's ``dw/dt`` clipped so the filter cannot overshoot), so the law
leaves saturation with ``e_w ~ 0``. Without that, ``e_w`` built up during a
saturated acceleration would decay at the slow speed-loop poles (-10 and
-20 /s): measured, a rotor held at V_bat for 0.3 s then sent to hover stayed
13 rad/s off for over 0.1 s. The super-twisting states keep running (they
estimate the plant, not the control); ``xi_w1`` moves with ``e_w`` when the
prefilter is moved, so the estimator does not read that jump as a disturbance.

Implementation: two of them, checked against each other to 1e-12
(tests/test_compiled_kernels.py; measured bit-identical). ``_MotorLoop.step``
in plain Python float loops over the motors: for n = 4 they are faster than
vectorised numpy (measured with timeit, idle: 17 us nominal / 20 us robust per
call, against 148 us with numpy (4,) arrays, where every ufunc on a 4-vector
costs ~1-3 us whatever it computes and the law needs ~60 of them), but 20-80 us
is still most of the simulator's time at 8 kHz. ``_law_step_kernel`` is the
same law, line for line, on float64 arrays, compiled with numba: 3.5 us per
``step`` call, ~2 us through ``compiled_step``, both mostly numba's call
overhead (bridge.bench). It is the default when numba is installed; ``QUADLINK_NO_JIT=1`` in the
environment (read once, here, at import: ``JIT_ENABLED``) or
``make_motor_loop(..., compiled=False)`` selects the Python one. The kernel is
compiled on first use and cached on disk (``__pycache__``), so the compile
cost is paid once per machine and source version, and ``import numba`` only
when a compiled law is built. The simulator runs a compiled law through
``compiled_step`` (no Python wrapper per ESC tick).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from typing import Callable

import numpy as np

from sim.jit import JIT_ENABLED as _JIT_ENABLED
from sim.params import ParamError, VehicleParams, require_positive

# The one switch for every compiled kernel (sim.jit; the simulator uses its compiled ESC tick only
# with a law that offers ``compiled_step``): QUADLINK_NO_JIT=1 runs everything in plain Python.
# A module attribute here too, so that a caller may switch this law off alone (bridge.bench).
JIT_ENABLED: bool = _JIT_ENABLED


@dataclass(frozen=True)
class MotorLoopGains:
    """Gains of the ESC speed/current law (equations.md sections 7-9), SI units.

    k_omega [1/s], k0_omega [1/s^2]: speed loop PI; closed loop s^2 + k_w s + k0_w.
    k_i [1/s], k0_i [1/s^2]: current loop PI; closed loop s^2 + k_i s + k0_i.
    lambda_omega1 [(rad/s)^(1/2)/s], lambda_omega2 [rad/s^3]: speed super-twisting.
    lambda_i1 [A^(1/2)/s], lambda_i2 [A/s^2]: current super-twisting.
    reference_filter_rad_s [rad/s]: bandwidth of the 2nd-order reference
        prefilter that gives r, r_dot, r_ddot (module docstring).

    Why these defaults (the paper prints k_w = 30, k_i = 1, l_w1 = 10,
    l_w2 = 5, l_i1 = 10, l_i2 = 15 and no k0; ``MotorLoopGains.as_printed()``):

    - k_i = 1000 /s, k0_i = 10 /s^2 (equations.md section 9): the current loop
      must be well above the speed loop (k_w = 30 /s) and above the
      electromechanical mode of the motor (|lambda| ~ 380 rad/s at hover) so
      that i follows i_ref within ~1 ms; the printed k_i = 1 gives a 1 s
      current time constant and the vehicle diverges. 1000 /s is still only
      1/8 of the 8 kHz ESC rate (k_i dt = 0.125), so the discrete loop keeps
      its continuous-time behaviour.
    - k_w = 30 /s (paper), k0_w = 200 /s^2 (chosen): roots -10 and -20, real
      and well damped; the PI only corrects model errors, the reference
      tracking itself comes from the feed-forward r_dot and the prefilter.
    - lambda: Theorem 2 needs l2 > 3 D + 2 D^2/l1^2 with D >= |d delta/dt|, and
      xi_2 can move at most l2 per second. At hover delta_w from 5 % in J_m is
      ~360 rad/s^2 and +20 % in kappa_tau ~1500 rad/s^2; its rate during
      attitude manoeuvres (dw/dt ~ 5e3 rad/s^2) is ~1e4 rad/s^3. The printed
      l_w2 = 5 rad/s^3 would need minutes to reach such a delta. Chosen
      l_w2 = 1e5 (reaches 1500 rad/s^2 in 15 ms, admits D up to ~3e4) with
      l_w1 = 1.5 sqrt(l_w2 / 1.1) ~ 450 (Levant's proportions); l_w1 dt = 0.06
      and the per-step chatter of xi_w2 (l_w2 dt = 12.5 rad/s^2) is 1.5 mA in
      i_ref. The current estimator is kept slow, l_i1 = 200, l_i2 = 2e4 A/s^2:
      the current PI (k_i = 1000) already rejects the fast part of delta_i
      (~10 % of di/dt for L +10 %), and a fast xi_i2 only adds chatter to V
      (measured on a 5.2-perturbed motor with +20 % kappa_tau: speed RMS error
      0.42 rad/s at l_i2 = 2e4, 0.67 rad/s at l_i2 = 5e5, l_i1 = 1000; near
      standstill that chatter, half-clipped at V = 0, also kept a stopped
      rotor turning at ~1 rad/s).
    - reference_filter_rad_s = 300: double pole at -300 rad/s (10-90 % rise
      ~ 11 ms), faster than the attitude loop (60 rad/s) but slow enough that
      a full 0 -> hover step asks for ~5 A of acceleration current, not the
      current limit.
    """

    k_omega: float = 30.0
    k0_omega: float = 200.0
    k_i: float = 1000.0
    k0_i: float = 10.0
    lambda_omega1: float = 450.0
    lambda_omega2: float = 1.0e5
    lambda_i1: float = 200.0
    lambda_i2: float = 2.0e4
    reference_filter_rad_s: float = 300.0

    def __post_init__(self) -> None:
        # Every closed-loop polynomial (paper eq. 45) is s^2 + k s + k0: Hurwitz
        # iff both coefficients are > 0, so positivity is the stability check.
        require_positive(self, *(f.name for f in fields(self)))

    @classmethod
    def as_printed(cls) -> "MotorLoopGains":
        """The paper's printed motor gains (Section 5.2), unstated k0 at 1; k_i = 1 does not fly."""
        return cls(k_omega=30.0, k0_omega=1.0, k_i=1.0, k0_i=1.0, lambda_omega1=10.0,
                   lambda_omega2=5.0, lambda_i1=10.0, lambda_i2=15.0)


def speed_model_rad_s2(omega: float, current: float, nominal: VehicleParams) -> float:
    """Nominal dw/dt = (K_m i - B_m w - kappa_tau w|w|)/J_m [rad/s^2] (eq. 4); delta_w is truth minus this."""
    m = nominal.motor
    return (m.K_m_N_m_A * current - m.B_m_N_m_s_rad * omega
            - nominal.airframe.kappa_tau * omega * abs(omega)) / m.J_m_kg_m2


def current_model_A_s(omega: float, current: float, voltage: float, nominal: VehicleParams) -> float:
    """Nominal di/dt = (V - R i - K_b w)/L [A/s] (eq. 4); delta_i is truth minus this."""
    m = nominal.motor
    return (voltage - m.R_ohm * current - m.K_b_V_s_rad * omega) / m.L_H


# Layout of the compiled law's arrays (``_law_step_kernel``). P: parameters
# and the scalar state; S (rows, n): per-motor state, the rows named after the
# Python implementation's lists; B (2, n): the saturation flags.
(_P_B_J, _P_KT_J, _P_KM_J, _P_J_KM, _P_R_L, _P_KB_L, _P_INV_L, _P_L, _P_I_LIM, _P_W_F, _P_KW, _P_K0W,
 _P_KI, _P_K0I, _P_LW1, _P_LW2, _P_LI1, _P_LI2, _P_ROBUST, _P_A11, _P_A12, _P_A21, _P_A22, _P_DT,
 _P_STARTED, _P_SIZE) = range(26)
(_S_R, _S_RD, _S_U, _S_IW, _S_II, _S_XW1, _S_XW2, _S_XI1, _S_XI2, _S_EWP, _S_FWP, _S_EIP, _S_FIP,
 _S_RP, _S_IRP, _S_RDD, _S_DIREF, _S_CREF, _S_V, _S_SIZE) = range(20)
_B_VSAT, _B_ILIM = 0, 1


class _MotorLoop:
    """Shared implementation; ``robust`` switches the super-twisting estimators on.

    ``compiled``: run the numba kernel (``_law_step_kernel``) instead of the
    Python loops; None takes ``JIT_ENABLED`` (QUADLINK_NO_JIT). Same results
    either way (tests/test_compiled_kernels.py).
    """

    robust: bool = False

    def __init__(self, nominal: VehicleParams, gains: MotorLoopGains, n_motors: int,
                 compiled: bool | None = None) -> None:
        if not isinstance(n_motors, int) or n_motors < 1:
            raise ParamError("n_motors", "an integer >= 1", n_motors)
        self.nominal, self.gains, self.n = nominal, gains, n_motors
        m = nominal.motor
        J, Km, L = m.J_m_kg_m2, m.K_m_N_m_A, m.L_H
        # Model constants, premultiplied once (hot path: no attribute chains).
        self._c = (m.B_m_N_m_s_rad / J, nominal.airframe.kappa_tau / J, Km / J, J / Km,
                   m.R_ohm / L, m.K_b_V_s_rad / L, 1.0 / L, L, m.current_limit_A)
        self._w_f = gains.reference_filter_rad_s
        self._dt_cached = -1.0
        self._phi = (0.0, 0.0, 0.0, 0.0)
        self.compiled = JIT_ENABLED if compiled is None else bool(compiled)
        if self.compiled:
            g = gains
            self._kernel = _compiled_law_kernel()
            P = np.zeros(_P_SIZE)
            P[:_P_W_F] = self._c
            P[_P_W_F:_P_ROBUST + 1] = (self._w_f, g.k_omega, g.k0_omega, g.k_i, g.k0_i, g.lambda_omega1,
                                       g.lambda_omega2, g.lambda_i1, g.lambda_i2, 1.0 if self.robust else 0.0)
            P[_P_DT] = -1.0
            self._P = P
            self._S = np.zeros((_S_SIZE, n_motors))
            self._B = np.zeros((2, n_motors), dtype=np.bool_)
            self._fast_step = functools.partial(self._kernel, self._P, self._S, self._B)
            # Public state: views of the kernel's arrays, updated in place by it.
            self.current_ref_A = self._S[_S_CREF]
            self.voltage_V = self._S[_S_V]
            self.voltage_saturated = self._B[_B_VSAT]
            self.current_limited = self._B[_B_ILIM]
        else:
            # Public state, numpy views for the simulator/log; updated in place.
            self.current_ref_A = np.zeros(n_motors)
            self.voltage_V = np.zeros(n_motors)
            self.voltage_saturated = np.zeros(n_motors, dtype=bool)
            self.current_limited = np.zeros(n_motors, dtype=bool)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        if self.compiled:
            self._S[:] = 0.0
            self._B[:] = False
            self._P[_P_STARTED] = 0.0
            return
        n = self.n
        self._started = False
        self._r = [0.0] * n  # prefilter output r [rad/s]
        self._rd = [0.0] * n  # r_dot [rad/s^2]
        self._u = [0.0] * n  # prefilter input held over the step (last omega_ref)
        self._Iw = [0.0] * n  # integral of e_w [rad]
        self._Ii = [0.0] * n  # integral of e_i [A s]
        self._xw1 = [0.0] * n
        self._xw2 = [0.0] * n
        self._xi1 = [0.0] * n
        self._xi2 = [0.0] * n
        self._ew_prev = [0.0] * n
        self._fw_prev = [0.0] * n  # nominal f_w = dw/dt at the last sample
        self._ei_prev = [0.0] * n
        self._fi_prev = [0.0] * n  # nominal (V - R i - K_b w)/L with the V applied since
        self._r_prev = [0.0] * n  # r and i_ref at the last sample (after any anti-windup move)
        self._iref_prev = [0.0] * n
        self._rdd = [0.0] * n
        self._diref = [0.0] * n
        self.current_ref_A[:] = 0.0
        self.voltage_V[:] = 0.0
        self.voltage_saturated[:] = False
        self.current_limited[:] = False

    @property
    def xi_omega(self) -> np.ndarray:
        """(2, n): xi_w1 (estimate of e_w) [rad/s], xi_w2 (estimate of delta_w) [rad/s^2]."""
        if self.compiled:
            return self._S[_S_XW1:_S_XW2 + 1].copy()
        return np.array([self._xw1, self._xw2])

    @property
    def xi_current(self) -> np.ndarray:
        """(2, n): xi_i1 (estimate of e_i) [A], xi_i2 (estimate of delta_i) [A/s]."""
        if self.compiled:
            return self._S[_S_XI1:_S_XI2 + 1].copy()
        return np.array([self._xi1, self._xi2])

    @property
    def omega_ref_filtered_rad_s(self) -> np.ndarray:
        """(3, n): the prefiltered reference r, r_dot, r_ddot the law tracks."""
        if self.compiled:
            return self._S[[_S_R, _S_RD, _S_RDD]]
        return np.array([self._r, self._rd, self._rdd])

    @property
    def integrals(self) -> np.ndarray:
        """(2, n): I_ew [rad], I_ei [A s]."""
        if self.compiled:
            return self._S[_S_IW:_S_II + 1].copy()
        return np.array([self._Iw, self._Ii])

    @property
    def speed_model_rad_s2(self) -> np.ndarray:
        """(n,) nominal f_w = (K_m i - B w - tau_l)/J at the last sample; delta_w = true dw/dt - this."""
        if self.compiled:
            return self._S[_S_FWP].copy()
        return np.array(self._fw_prev)

    @property
    def current_ref_rate_A_s(self) -> np.ndarray:
        """(n,) the di_ref/dt the law used at the last sample."""
        if self.compiled:
            return self._S[_S_DIREF].copy()
        return np.array(self._diref)

    # ----------------------------------------------------------------- helpers
    def _filter_coefficients(self, dt: float) -> tuple[float, float, float, float]:
        # Exact ZOH transition of y = r - u, v = r_dot for y'' = -w^2 y - 2 w y'
        # (double pole at -w): [[ (1+wt)e, t e ], [ -w^2 t e, (1-wt)e ]], e = exp(-w t).
        if dt != self._dt_cached:
            w = self._w_f
            e = math.exp(-w * dt)
            self._phi = ((1.0 + w * dt) * e, dt * e, -w * w * dt * e, (1.0 - w * dt) * e)
            self._dt_cached = dt
        return self._phi

    # -------------------------------------------------------------------- step
    def step(self, omega_ref: np.ndarray, omega: np.ndarray, current: np.ndarray, v_bat: float,
             dt_s: float) -> np.ndarray:
        """Voltages (n,) in [0, v_bat] [V] for the next ESC period of ``dt_s`` seconds.

        omega_ref (n,) [rad/s] the frame controller's rotor speed references;
        omega (n,) [rad/s], current (n,) [A]: measured at this instant;
        v_bat [V]: battery voltage; dt_s [s]: time since the previous call
        (the ESC period; the first call after reset ignores it).
        """
        if self.compiled:
            wr = np.ascontiguousarray(omega_ref, dtype=np.float64)
            w = np.ascontiguousarray(omega, dtype=np.float64)
            i = np.ascontiguousarray(current, dtype=np.float64)
            n = self.n
            if wr.shape[0] < n or w.shape[0] < n or i.shape[0] < n:  # compiled code does not bounds-check
                raise ValueError(f"omega_ref, omega, current need {n} values each")
            self._set_filter_dt(dt_s)
            self._kernel(self._P, self._S, self._B, wr, w, i, float(v_bat), float(dt_s), self.voltage_V)
            return self.voltage_V.copy()
        g = self.gains
        b_j, kt_j, km_j, j_km, r_l, kb_l, inv_l, L, i_lim = self._c
        a11, a12, a21, a22 = self._filter_coefficients(dt_s)
        w_f = self._w_f
        w2 = w_f * w_f
        kw, k0w, ki, k0i = g.k_omega, g.k0_omega, g.k_i, g.k0_i
        robust = self.robust
        lw1, lw2, li1, li2 = g.lambda_omega1, g.lambda_omega2, g.lambda_i1, g.lambda_i2
        started = self._started
        r_, rd_, u_ = self._r, self._rd, self._u
        Iw_, Ii_ = self._Iw, self._Ii
        xw1_, xw2_, xi1_, xi2_ = self._xw1, self._xw2, self._xi1, self._xi2
        out = self.voltage_V
        cref = self.current_ref_A
        vsat = self.voltage_saturated
        ilim = self.current_limited
        ewp_, fwp_, eip_, fip_ = self._ew_prev, self._fw_prev, self._ei_prev, self._fi_prev
        rp_, irp_ = self._r_prev, self._iref_prev
        inv_dt = 1.0 / dt_s if dt_s > 0.0 else 0.0
        for k in range(self.n):
            w = float(omega[k])
            i = float(current[k])
            uref = float(omega_ref[k])
            if started:
                # Prefilter over the elapsed interval with the input held then.
                y = r_[k] - u_[k]
                v = rd_[k]
                r = u_[k] + a11 * y + a12 * v
                rd = a21 * y + a22 * v
            else:
                r, rd = w, 0.0
            u_[k] = uref
            r_[k], rd_[k] = r, rd
            rdd = w2 * (uref - r) - 2.0 * w_f * rd  # with the new input held from now on
            tl_j = kt_j * w * abs(w)
            fw = km_j * i - b_j * w - tl_j  # nominal dw/dt at this sample
            if robust and started:
                # Speed super-twisting over the elapsed interval: the model term
                # by the trapezoid rule (both end samples are known now), the
                # reference term as the actual change of r.
                s = xw1_[k] - ewp_[k]
                sg = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
                xw1_[k] += (dt_s * (-lw1 * math.sqrt(abs(s)) * sg + xw2_[k] + 0.5 * (fwp_[k] + fw))
                            - (r - rp_[k]))
                xw2_[k] -= dt_s * lw2 * sg

            # Speed loop -> current reference.
            ew = w - r
            xw2 = xw2_[k]
            iref = j_km * (b_j * w + tl_j + rd - kw * ew - k0w * Iw_[k] - xw2)
            wdot = fw + xw2
            if iref > i_lim:
                iref, lim_hi, lim_lo, diref = i_lim, True, False, 0.0
            elif iref < -i_lim:
                iref, lim_hi, lim_lo, diref = -i_lim, False, True, 0.0
            else:
                lim_hi = lim_lo = False
                diref = j_km * ((b_j + 2.0 * kt_j * abs(w)) * wdot + rdd - kw * (wdot - rd) - k0w * ew)
            ei = i - iref
            if robust:
                if started:
                    # Current super-twisting, with the actual change of i_ref over the interval.
                    # (V/L held over the interval, the i and w terms by the trapezoid rule)
                    s = xi1_[k] - eip_[k]
                    sg = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
                    fi = fip_[k] - 0.5 * (r_l * i + kb_l * w)
                    xi1_[k] += dt_s * (-li1 * math.sqrt(abs(s)) * sg + xi2_[k] + fi) - (iref - irp_[k])
                    xi2_[k] -= dt_s * li2 * sg
                else:
                    # estimators start on the measured errors: no start transient
                    xw1_[k] = ew
                    xi1_[k] = ei

            # Current loop -> voltage.
            Vraw = L * (r_l * i + kb_l * w + diref - ki * ei - k0i * Ii_[k] - xi2_[k])
            if Vraw > v_bat:
                V, sat_hi, sat_lo = v_bat, True, False
            elif Vraw < 0.0:
                V, sat_hi, sat_lo = 0.0, False, True
            else:
                V, sat_hi, sat_lo = Vraw, False, False

            # Conditional integration (anti-windup); V rises with -I_ei, i_ref with -I_ew.
            if not ((sat_hi and ei < 0.0) or (sat_lo and ei > 0.0)):
                Ii_[k] += ei * dt_s
            if ((sat_hi or lim_hi) and ew <= 0.0) or ((sat_lo or lim_lo) and ew >= 0.0):
                # The rotor cannot follow r: hold I_ew and pull the prefilter back
                # onto the rotor (reference anti-windup), so that when the limit
                # releases, r leads the rotor from where it is and e_w stays ~0
                # instead of decaying at the slow PI poles (-10, -20 /s). r_dot
                # takes the rotor's model acceleration, clipped to w_f |u - w| so
                # the critically damped filter cannot overshoot the reference.
                cap = w_f * abs(uref - w)
                r_[k] = w
                rd_[k] = cap if wdot > cap else (-cap if wdot < -cap else wdot)
                # e_w jumps to 0 by this move, not by the plant: shift xi_w1 with it
                # so the estimator does not read the jump as a disturbance.
                xw1_[k] -= ew
                ew = 0.0
            else:
                Iw_[k] += ew * dt_s

            # What the estimators' next step needs (rates of the elapsed interval).
            rp_[k] = r_[k]
            irp_[k] = iref
            ewp_[k] = ew
            fwp_[k] = fw
            eip_[k] = ei
            fip_[k] = V * inv_l - 0.5 * (r_l * i + kb_l * w)  # half of the trapezoid, V held
            self._rdd[k] = rdd
            self._diref[k] = diref
            cref[k] = iref
            out[k] = V
            vsat[k] = sat_hi or sat_lo
            ilim[k] = lim_hi or lim_lo
        self._started = True
        return out.copy()

    # ---------------------------------------------------------- compiled path
    def _set_filter_dt(self, dt_s: float) -> None:
        # The prefilter's transition for dt_s, computed here in Python (math.exp)
        # so both implementations use the very same coefficients.
        if dt_s != self._P[_P_DT]:
            self._P[_P_A11:_P_A22 + 1] = self._filter_coefficients(dt_s)
            self._P[_P_DT] = dt_s

    def compiled_step(self, dt_s: float) -> Callable[..., None] | None:
        """The compiled law as ``fn(omega_ref, omega, current, v_bat, dt_s, V_out) -> None``, or None.

        For callers that run the ESC in their own tight loop (sim.simulator):
        the same law and state as ``step`` without its argument checks and
        copy; V_out (n,) float64 receives the voltages [V]. Arrays must be
        float64, 1-D, contiguous. The filter coefficients are set for ``dt_s``
        (another dt still works: the kernel then computes them itself, to
        ~1 ulp). None when this law runs in Python (compiled=False).
        """
        if not self.compiled:
            return None
        self._set_filter_dt(dt_s)
        return self._fast_step


def _law_step_kernel(P: np.ndarray, S: np.ndarray, B: np.ndarray, omega_ref: np.ndarray, omega: np.ndarray,
                     current: np.ndarray, v_bat: float, dt_s: float, V_out: np.ndarray) -> None:
    """``_MotorLoop.step`` on arrays, for numba: same operations in the same order (bit-identical).

    P (_P_SIZE,): constants, gains, robust flag, filter coefficients for P[_P_DT], started flag.
    S (_S_SIZE, n), B (2, n): the state and outputs, updated in place. V_out (n,) [V].
    Keep it in step with the Python implementation above (the tests compare them).
    """
    b_j, kt_j, km_j, j_km = P[_P_B_J], P[_P_KT_J], P[_P_KM_J], P[_P_J_KM]
    r_l, kb_l, inv_l, L, i_lim = P[_P_R_L], P[_P_KB_L], P[_P_INV_L], P[_P_L], P[_P_I_LIM]
    w_f = P[_P_W_F]
    if dt_s != P[_P_DT]:  # a caller changed dt without _set_filter_dt: same formula, in compiled exp
        e = math.exp(-w_f * dt_s)
        P[_P_A11] = (1.0 + w_f * dt_s) * e
        P[_P_A12] = dt_s * e
        P[_P_A21] = -w_f * w_f * dt_s * e
        P[_P_A22] = (1.0 - w_f * dt_s) * e
        P[_P_DT] = dt_s
    a11, a12, a21, a22 = P[_P_A11], P[_P_A12], P[_P_A21], P[_P_A22]
    w2 = w_f * w_f
    kw, k0w, ki, k0i = P[_P_KW], P[_P_K0W], P[_P_KI], P[_P_K0I]
    lw1, lw2, li1, li2 = P[_P_LW1], P[_P_LW2], P[_P_LI1], P[_P_LI2]
    robust = P[_P_ROBUST] != 0.0
    started = P[_P_STARTED] != 0.0
    for k in range(S.shape[1]):  # the law's n motors, as range(self.n) in step
        w = omega[k]
        i = current[k]
        uref = omega_ref[k]
        if started:
            y = S[_S_R, k] - S[_S_U, k]
            v = S[_S_RD, k]
            r = S[_S_U, k] + a11 * y + a12 * v
            rd = a21 * y + a22 * v
        else:
            r, rd = w, 0.0
        S[_S_U, k] = uref
        S[_S_R, k] = r
        S[_S_RD, k] = rd
        rdd = w2 * (uref - r) - 2.0 * w_f * rd
        tl_j = kt_j * w * abs(w)
        fw = km_j * i - b_j * w - tl_j
        if robust and started:
            s = S[_S_XW1, k] - S[_S_EWP, k]
            sg = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
            S[_S_XW1, k] += (dt_s * (-lw1 * math.sqrt(abs(s)) * sg + S[_S_XW2, k] + 0.5 * (S[_S_FWP, k] + fw))
                             - (r - S[_S_RP, k]))
            S[_S_XW2, k] -= dt_s * lw2 * sg

        ew = w - r
        xw2 = S[_S_XW2, k]
        iref = j_km * (b_j * w + tl_j + rd - kw * ew - k0w * S[_S_IW, k] - xw2)
        wdot = fw + xw2
        if iref > i_lim:
            iref, lim_hi, lim_lo, diref = i_lim, True, False, 0.0
        elif iref < -i_lim:
            iref, lim_hi, lim_lo, diref = -i_lim, False, True, 0.0
        else:
            lim_hi = lim_lo = False
            diref = j_km * ((b_j + 2.0 * kt_j * abs(w)) * wdot + rdd - kw * (wdot - rd) - k0w * ew)
        ei = i - iref
        if robust:
            if started:
                s = S[_S_XI1, k] - S[_S_EIP, k]
                sg = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
                fi = S[_S_FIP, k] - 0.5 * (r_l * i + kb_l * w)
                S[_S_XI1, k] += (dt_s * (-li1 * math.sqrt(abs(s)) * sg + S[_S_XI2, k] + fi)
                                 - (iref - S[_S_IRP, k]))
                S[_S_XI2, k] -= dt_s * li2 * sg
            else:
                S[_S_XW1, k] = ew
                S[_S_XI1, k] = ei

        Vraw = L * (r_l * i + kb_l * w + diref - ki * ei - k0i * S[_S_II, k] - S[_S_XI2, k])
        if Vraw > v_bat:
            V, sat_hi, sat_lo = v_bat, True, False
        elif Vraw < 0.0:
            V, sat_hi, sat_lo = 0.0, False, True
        else:
            V, sat_hi, sat_lo = Vraw, False, False

        if not ((sat_hi and ei < 0.0) or (sat_lo and ei > 0.0)):
            S[_S_II, k] += ei * dt_s
        if ((sat_hi or lim_hi) and ew <= 0.0) or ((sat_lo or lim_lo) and ew >= 0.0):
            cap = w_f * abs(uref - w)
            S[_S_R, k] = w
            S[_S_RD, k] = cap if wdot > cap else (-cap if wdot < -cap else wdot)
            S[_S_XW1, k] -= ew
            ew = 0.0
        else:
            S[_S_IW, k] += ew * dt_s

        S[_S_RP, k] = S[_S_R, k]
        S[_S_IRP, k] = iref
        S[_S_EWP, k] = ew
        S[_S_FWP, k] = fw
        S[_S_EIP, k] = ei
        S[_S_FIP, k] = V * inv_l - 0.5 * (r_l * i + kb_l * w)
        S[_S_RDD, k] = rdd
        S[_S_DIREF, k] = diref
        S[_S_CREF, k] = iref
        S[_S_V, k] = V
        V_out[k] = V
        B[_B_VSAT, k] = sat_hi or sat_lo
        B[_B_ILIM, k] = lim_hi or lim_lo
    P[_P_STARTED] = 1.0


_KERNEL = None


def _compiled_law_kernel() -> Callable[..., None]:
    """``_law_step_kernel`` compiled by numba (imported here, on first use); cached on disk."""
    global _KERNEL
    if _KERNEL is None:
        import numba

        _KERNEL = numba.njit(cache=True)(_law_step_kernel)
    return _KERNEL


class NominalMotorLoop(_MotorLoop):
    """Section 3.2: the nominal cascaded PI-like speed/current law (no estimators)."""

    robust = False


class RobustMotorLoop(_MotorLoop):
    """Theorem 2: the same law with super-twisting estimates xi_w2, xi_i2 compensating delta."""

    robust = True


def make_motor_loop(name: str, nominal: VehicleParams, gains: MotorLoopGains | None = None,
                    n_motors: int | None = None, compiled: bool | None = None) -> _MotorLoop:
    """The ESC law by name: "nominal" | "robust"; n_motors defaults to the airframe's rotor count.

    compiled: numba kernel (True) or Python loops (False); None = ``JIT_ENABLED`` (QUADLINK_NO_JIT).
    """
    gains = gains if gains is not None else MotorLoopGains()
    n = n_motors if n_motors is not None else nominal.airframe.n_rotors
    if name == "nominal":
        return NominalMotorLoop(nominal, gains, n, compiled)
    if name == "robust":
        return RobustMotorLoop(nominal, gains, n, compiled)
    raise ParamError("motor_loop", "one of nominal, robust", name)
