"""Float kernels that give exactly what CPython and numpy/OpenBLAS give.

The compiled ports of Python reference code (controllers.px4_pid_kernel,
controllers.px4_mixer_kernel, bridge.mavlink.hil_kernel) must reproduce the
reference bit for bit, and three of the operations that reference runs are
not plain IEEE products and sums:

- ``a @ b`` on numpy 2- to 4-vectors is OpenBLAS ``ddot``, whose short-vector
  loop is a chain of fused multiply-adds from 0 (measured on this machine's
  numpy/OpenBLAS, contiguous and strided: ``fma(a2, b2, fma(a1, b1, fma(a0, b0,
  0)))``): ``dot2/3/4`` do that with ``llvm.fma`` (compiled) or an exact
  rational fma (plain Python before 3.13, which has ``math.fma``).
- ``math.hypot`` is CPython's own correctly rounded ``vector_norm``, not libm's
  hypot (which differs in the last bit for ~0.5 % of inputs): ``hypot`` ports
  it, the 3.11 (Veltkamp-split) or the 3.12+ (fma) version as the interpreter has.
- Python's ``min``/``max`` keep the first argument unless the second is
  strictly smaller/larger, and ``np.clip`` keeps NaN: ``pmin``, ``pmax``, ``clip``.
"""

from __future__ import annotations

import math
import sys
from fractions import Fraction

from .jit import JIT_ENABLED, kernel

# ----------------------------------------------------------------- fused multiply-add
if JIT_ENABLED:
    from llvmlite import ir as _ir
    from numba.core import types as _nbtypes
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _llvm_fma(typingctx, a, b, c):
        sig = _nbtypes.float64(_nbtypes.float64, _nbtypes.float64, _nbtypes.float64)

        def codegen(context, builder, signature, args):
            d = _ir.DoubleType()
            fn = builder.module.declare_intrinsic("llvm.fma", [d, d, d])
            return builder.call(fn, args)

        return sig, codegen

    @kernel
    def fma(a: float, b: float, c: float) -> float:
        """a b + c rounded once (IEEE fused multiply-add)."""
        return _llvm_fma(a, b, c)

elif hasattr(math, "fma"):  # Python 3.13+
    fma = math.fma
else:
    def fma(a: float, b: float, c: float) -> float:
        """a b + c rounded once: exact rational arithmetic, one correctly rounded conversion."""
        if math.isfinite(a) and math.isfinite(b) and math.isfinite(c):
            return float(Fraction(a) * Fraction(b) + Fraction(c))
        return a * b + c

# CPython's math.hypot (Modules/mathmodule.c vector_norm): 3.10/3.11 square with a
# Veltkamp split, 3.12+ with an fma.
_HYPOT_FMA = sys.version_info >= (3, 12)
_T27 = 134217729.0  # 2^27 + 1
_DBL_MIN = 2.2250738585072014e-308


@kernel
def hypot(a: float, b: float) -> float:
    """math.hypot(a, b) exactly as CPython computes it."""
    a = abs(a)
    b = abs(b)
    mx = b if b > a else a
    if math.isinf(a) or math.isinf(b):
        return math.inf
    if a != a or b != b:
        return math.nan
    if mx == 0.0:
        return mx
    max_e = math.frexp(mx)[1]
    csum = 1.0
    frac1 = 0.0
    frac2 = 0.0
    frac3 = 0.0
    if _HYPOT_FMA:
        post = 1.0
        if max_e < -1023:
            a = a / _DBL_MIN
            b = b / _DBL_MIN
            mx = mx / _DBL_MIN
            post = _DBL_MIN
            max_e = math.frexp(mx)[1]
        scale = math.ldexp(1.0, -max_e)
        for k in range(2):
            x = (a if k == 0 else b) * scale
            ph = x * x
            pl = fma(x, x, -ph)
            s = csum + ph
            sl = (csum - s) + ph
            csum = s
            frac1 += pl
            frac2 += sl
        h = math.sqrt(csum - 1.0 + (frac1 + frac2))
        ph = -h * h
        pl = fma(-h, h, -ph)
        s = csum + ph
        sl = (csum - s) + ph
        csum = s
        frac1 += pl
        frac2 += sl
        x = csum - 1.0 + (frac1 + frac2)
        h += x / (2.0 * h)
        return post * (h / scale)
    if max_e >= -1023:
        scale = math.ldexp(1.0, -max_e)
        for k in range(2):
            x = (a if k == 0 else b) * scale
            t = x * _T27
            hi = t - (t - x)
            lo = x - hi
            x = hi * hi
            old = csum
            csum += x
            frac1 += (old - csum) + x
            x = 2.0 * hi * lo
            old = csum
            csum += x
            frac2 += (old - csum) + x
            frac3 += lo * lo
        h = math.sqrt(csum - 1.0 + (frac1 + frac2 + frac3))
        x = h
        t = x * _T27
        hi = t - (t - x)
        lo = x - hi
        x = -hi * hi
        old = csum
        csum += x
        frac1 += (old - csum) + x
        x = -2.0 * hi * lo
        old = csum
        csum += x
        frac2 += (old - csum) + x
        x = -lo * lo
        old = csum
        csum += x
        frac3 += (old - csum) + x
        x = csum - 1.0 + (frac1 + frac2 + frac3)
        return (h + x / (2.0 * h)) / scale
    for k in range(2):
        x = (a if k == 0 else b) / mx
        x = x * x
        old = csum
        csum += x
        frac1 += (old - csum) + x
    return mx * math.sqrt(csum - 1.0 + frac1)


# ------------------------------------------------------------ small-vector helpers
@kernel
def dot2(a0: float, a1: float, b0: float, b1: float) -> float:
    return fma(a1, b1, fma(a0, b0, 0.0))


@kernel
def dot3(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float) -> float:
    return fma(a2, b2, fma(a1, b1, fma(a0, b0, 0.0)))


@kernel
def dot4(a0: float, a1: float, a2: float, a3: float, b0: float, b1: float, b2: float, b3: float) -> float:
    return fma(a3, b3, fma(a2, b2, fma(a1, b1, fma(a0, b0, 0.0))))


@kernel
def pmin(a: float, b: float) -> float:
    """Python's min(a, b)."""
    return b if b < a else a


@kernel
def pmax(a: float, b: float) -> float:
    """Python's max(a, b)."""
    return b if b > a else a


@kernel
def clip(x: float, lo: float, hi: float) -> float:
    """np.clip on a float (NaN stays NaN)."""
    if x != x:
        return x
    x = x if x > lo else lo
    return x if x < hi else hi
