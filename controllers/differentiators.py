"""Differentiators for the attitude references (equations.md section 5).

The outer loop needs d/dt sin(k_d) and d/dt k_2,d for k in {phi, theta}; the
references are computed, not measured, so they are differentiated online. Two
differentiators with the same interface, both giving (f, f', f'') estimates
per channel at a fixed step:

- ``LevantDifferentiator``: Levant's 2nd-order robust exact differentiator in
  its non-recursive form (Levant 2003; parameters lambda = (1.1, 2.12, 2.0),
  Levant 2018 "Sliding mode differentiators")

      z0' = -2.0  L^(1/3) [z0 - f]^(2/3) + z1
      z1' = -2.12 L^(2/3) [z0 - f]^(1/3) + z2
      z2' = -1.1  L       [z0 - f]^0

  exact after a finite time when |f'''| <= L, discretised with the
  homogeneous discrete scheme of Livne & Levant (2014): explicit Euler plus
  the Taylor term tau^2/2 z2 in z0, which keeps the asymptotic accuracies
  |z_i - f^(i)| = O(L tau^(3-i)) of the continuous differentiator.
- ``FilteredDifferentiator``: a critically damped linear filter
  w^n/(s + w)^n (n = 3 by default, or 2) realised as a state-variable
  filter, discretised exactly for an input linear between samples:
  z0 = filtered f, z1 = z0', z2 = z1' (a filtered difference of bandwidth
  w, lag n/w).

The outer loop uses ``FilteredDifferentiator`` by default, as a command
filter (it tracks z0, not the raw signal; see gains.DifferentiatorGains for
the measurements behind that choice); ``LevantDifferentiator`` is the option
for noise-free, smooth references.
State lives in Python lists of floats (2 channels at 1 kHz: cheaper than numpy).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from sim.params import ParamError

_LAMBDA0, _LAMBDA1, _LAMBDA2 = 1.1, 2.12, 2.0


class LevantDifferentiator:
    """2nd-order Levant differentiator over ``n`` channels with fixed step ``dt_s``."""

    def __init__(self, n_channels: int, lipschitz_constant: float, dt_s: float) -> None:
        if not (lipschitz_constant > 0 and dt_s > 0):
            raise ParamError("lipschitz_constant/dt_s", "> 0", (lipschitz_constant, dt_s))
        self.n = int(n_channels)
        self.L = float(lipschitz_constant)
        self.dt = float(dt_s)
        self._c0 = _LAMBDA2 * self.L ** (1.0 / 3.0)
        self._c1 = _LAMBDA1 * self.L ** (2.0 / 3.0)
        self._c2 = _LAMBDA0 * self.L
        self.z0 = [0.0] * self.n  # outputs at the last sample: f, f', f''
        self.z1 = [0.0] * self.n
        self.z2 = [0.0] * self.n
        self._s0 = [0.0] * self.n  # state, predicted for the next sample
        self._s1 = [0.0] * self.n
        self._s2 = [0.0] * self.n
        self._started = False

    def reset(self) -> None:
        """Forget the state; the next sample initialises z0 = f, z1 = z2 = 0."""
        for lst in (self.z0, self.z1, self.z2, self._s0, self._s1, self._s2):
            for i in range(self.n):
                lst[i] = 0.0
        self._started = False

    def step(self, f: Sequence[float]) -> None:
        """Take one sample per channel; z0, z1, z2 then hold the estimates of f, f', f'' at it.

        The outputs are the differentiator's state at this sample (formed from
        the samples before it); the sample's error then advances the state to
        the next sample.
        """
        s0, s1, s2 = self._s0, self._s1, self._s2
        z0, z1, z2 = self.z0, self.z1, self.z2
        if not self._started:
            for i in range(self.n):
                s0[i] = float(f[i])
            self._started = True
        dt = self.dt
        c0, c1, c2 = self._c0, self._c1, self._c2
        half_dt2 = 0.5 * dt * dt
        for i in range(self.n):
            a0, a1, a2 = s0[i], s1[i], s2[i]
            z0[i], z1[i], z2[i] = a0, a1, a2
            e = a0 - f[i]
            a = abs(e)
            if a > 0.0:
                sg = 1.0 if e > 0.0 else -1.0
                r = a ** (1.0 / 3.0)
                v0 = -c0 * r * r * sg + a1
                v1 = -c1 * r * sg + a2
                v2 = -c2 * sg
            else:
                v0, v1, v2 = a1, a2, 0.0
            s0[i] = a0 + dt * v0 + half_dt2 * a2
            s1[i] = a1 + dt * v1
            s2[i] = a2 + dt * v2

    def set_dt(self, dt_s: float) -> None:
        """Use ``dt_s`` from the next sample on (a measured, possibly irregular step)."""
        if not dt_s > 0:
            raise ParamError("dt_s", "> 0", dt_s)
        self.dt = float(dt_s)

    def estimates(self) -> np.ndarray:
        """(3, n) array [f, f', f''] (allocates; for tests and logs)."""
        return np.array([self.z0, self.z1, self.z2])


class FilteredDifferentiator:
    """Critically damped linear filter w^n/(s + w)^n (n = 2 or 3) with its derivatives.

    State-variable form: x0 = filtered f, x1 = x0', x2 = x1' (for n = 3 a
    state, continuous; for n = 2 the output w^2 (f - x0) - 2 w x1). Exact
    discretisation for an input linear between samples (first-order hold):
    with a zero-order hold the filter would see f half a step late, an error
    of w^n f' dt / 2 in the top derivative. n = 3 keeps f'' continuous when f
    steps and passes input noise to z2 through one more integrator.
    """

    def __init__(self, n_channels: int, bandwidth_rad_s: float, dt_s: float, order: int = 3) -> None:
        if not (bandwidth_rad_s > 0 and dt_s > 0):
            raise ParamError("bandwidth_rad_s/dt_s", "> 0", (bandwidth_rad_s, dt_s))
        if order not in (2, 3):
            raise ParamError("order", "2 or 3", order)
        self.n = int(n_channels)
        self.w = float(bandwidth_rad_s)
        self.order = order
        self._discretised: dict[int, tuple] = {}  # step in ns -> (phi, g_u, g_du)
        self.set_dt(dt_s)
        self._out2 = (self.w * self.w, 2.0 * self.w)
        self.z0 = [0.0] * self.n
        self.z1 = [0.0] * self.n
        self.z2 = [0.0] * self.n
        self._prev = [0.0] * self.n
        self._started = False

    def set_dt(self, dt_s: float) -> None:
        """Use step ``dt_s`` from the next sample on; discretisations are cached per nanosecond of step."""
        if not dt_s > 0:
            raise ParamError("dt_s", "> 0", dt_s)
        key = int(round(dt_s * 1e9))
        d = self._discretised.get(key)
        if d is None:
            if len(self._discretised) >= 256:  # a jittery clock: keep the cache bounded
                self._discretised.clear()
            d = self._discretised[key] = self._discretise(float(dt_s))
        self.dt = float(dt_s)
        self._phi, self._g_u, self._g_du = d

    def _discretise(self, dt_s: float) -> tuple:
        w, order = self.w, self.order
        coeffs = np.poly(np.full(order, -w))  # (s + w)^n, highest power first
        m = order
        # Augmented state [x_0 .. x_{m-1}, u, u_dot], u linear over the step.
        big = np.zeros((m + 2, m + 2))
        for k in range(m - 1):
            big[k, k + 1] = 1.0
        big[m - 1, :m] = -coeffs[:0:-1]  # -[a_0, a_1, ..., a_{m-1}]
        big[m - 1, m] = w ** m
        big[m, m + 1] = 1.0
        from scipy.linalg import expm  # here: scipy.linalg costs 0.2 s to import, and few runs need it

        E = expm(big * dt_s)
        phi = tuple(tuple(float(v) for v in row[:m]) for row in E[:m])
        g_u = tuple(float(v) for v in E[:m, m])  # from u(k-1)
        g_du = tuple(float(v) / dt_s for v in E[:m, m + 1])  # from (u(k) - u(k-1)) / dt
        return phi, g_u, g_du

    def reset(self, value: Sequence[float] | None = None) -> None:
        """Rest at ``value`` (zero derivatives); None: start at the next sample."""
        for lst in (self.z0, self.z1, self.z2, self._prev):
            for i in range(self.n):
                lst[i] = 0.0
        self._started = value is not None
        if value is not None:
            for i in range(self.n):
                self.z0[i] = self._prev[i] = float(value[i])

    def step(self, f: Sequence[float]) -> None:
        """Take one sample per channel; z0, z1, z2 are the filter's output and its two derivatives at it."""
        z0, z1, z2, prev = self.z0, self.z1, self.z2, self._prev
        if not self._started:
            for i in range(self.n):
                z0[i] = prev[i] = float(f[i])
                z1[i] = z2[i] = 0.0
            self._started = True
        if self.order == 3:
            (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = self._phi
            gu0, gu1, gu2 = self._g_u
            gd0, gd1, gd2 = self._g_du
            for i in range(self.n):
                fp = prev[i]
                df = f[i] - fp
                x0, x1, x2 = z0[i], z1[i], z2[i]
                z0[i] = p00 * x0 + p01 * x1 + p02 * x2 + gu0 * fp + gd0 * df
                z1[i] = p10 * x0 + p11 * x1 + p12 * x2 + gu1 * fp + gd1 * df
                z2[i] = p20 * x0 + p21 * x1 + p22 * x2 + gu2 * fp + gd2 * df
                prev[i] = f[i]
            return
        (p00, p01), (p10, p11) = self._phi
        gu0, gu1 = self._g_u
        gd0, gd1 = self._g_du
        w2, tw = self._out2
        for i in range(self.n):
            fi = f[i]
            fp = prev[i]
            df = fi - fp
            x0, x1 = z0[i], z1[i]
            n0 = p00 * x0 + p01 * x1 + gu0 * fp + gd0 * df
            n1 = p10 * x0 + p11 * x1 + gu1 * fp + gd1 * df
            z0[i], z1[i] = n0, n1
            z2[i] = w2 * (fi - n0) - tw * n1
            prev[i] = fi

    def estimates(self) -> np.ndarray:
        return np.array([self.z0, self.z1, self.z2])


def make_differentiator(kind: str, n_channels: int, dt_s: float, lipschitz_constant: float = 200.0,
                        bandwidth_rad_s: float = 40.0, order: int = 3) -> LevantDifferentiator | FilteredDifferentiator:
    if kind == "levant":
        return LevantDifferentiator(n_channels, lipschitz_constant, dt_s)
    if kind == "filtered":
        return FilteredDifferentiator(n_channels, bandwidth_rad_s, dt_s, order)
    raise ParamError("kind", "one of levant, filtered", kind)
