"""libc's socket and clock calls, and two pointer intrinsics, for the nopython loops and steps.

The simulator's and the mock autopilot's compiled steady loops (``sim_fast``, ``autopilot_loop``) wait,
receive and send inside numba code; the compiled steps (``offboard_kernel``, ``autopilot_fast``) view
arrays by address. The calls are bound by name (resolved in the process when a kernel loads), so numba's
disk cache keeps the kernels that use them. The constants are Linux x86-64's; the loops check the platform
before they run.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sim.jit import JIT_ENABLED

__all__ = ["address_table", "POLLIN", "MSG_DONTWAIT", "CLOCK_MONOTONIC", "EINTR", "EAGAIN", "AF_INET", "poll", "recv", "send",
           "recvfrom", "sendto", "clock_gettime", "errno_location", "load_i32", "voidptr", "carray"]

POLLIN = 1
MSG_DONTWAIT = 0x40
CLOCK_MONOTONIC = 1
EINTR = 4
EAGAIN = 11
AF_INET = 2

if JIT_ENABLED:
    from llvmlite import ir
    from numba import carray, types
    from numba.core.extending import intrinsic

    # pointers as intp
    poll = types.ExternalFunction("poll", types.int32(types.intp, types.uint64, types.int32))
    recv = types.ExternalFunction("recv", types.intp(types.int32, types.intp, types.uintp, types.int32))
    send = types.ExternalFunction("send", types.intp(types.int32, types.intp, types.uintp, types.int32))
    recvfrom = types.ExternalFunction("recvfrom", types.intp(types.int32, types.intp, types.uintp, types.int32,
                                                             types.intp, types.intp))
    sendto = types.ExternalFunction("sendto", types.intp(types.int32, types.intp, types.uintp, types.int32,
                                                         types.intp, types.uint32))
    clock_gettime = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.intp))
    errno_location = types.ExternalFunction("__errno_location", types.intp())

    @intrinsic
    def load_i32(typingctx, addr):
        """The int32 at address ``addr`` (errno)."""
        def codegen(context, builder, signature, args):
            return builder.load(builder.inttoptr(args[0], ir.IntType(32).as_pointer()))
        return types.int32(types.intp), codegen

    @intrinsic
    def voidptr(typingctx, addr):
        """The address ``addr`` (int64) as a void pointer, for numba.carray."""
        sig = types.voidptr(types.int64)

        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], ir.IntType(8).as_pointer())

        return sig, codegen
else:  # pragma: no cover - the compiled paths need numba; this keeps their modules importable
    def voidptr(addr):
        raise NotImplementedError("the compiled path needs numba")

    carray = voidptr


def address_table(arrays: Any, dtypes: Any, ndims: Any) -> np.ndarray:
    """(address, rows, columns) of each array, for a kernel that views them with ``carray(voidptr(...))``,
    checked (dtype, dimensions, C order, writable): the caller keeps the arrays alive and the table current.
    A call then converts one table instead of each array (~0.1 us an array)."""
    if not len(arrays) == len(dtypes) == len(ndims):
        raise ValueError(f"{len(arrays)} arrays for {len(dtypes)} dtypes and {len(ndims)} dimensions")
    A = np.zeros(3 * len(arrays), dtype=np.int64)
    for i, (a, dt, nd) in enumerate(zip(arrays, dtypes, ndims)):
        if not (isinstance(a, np.ndarray) and a.dtype == np.dtype(dt) and a.ndim == nd and a.flags.c_contiguous
                and a.flags.writeable):
            raise ValueError(f"array {i}: {getattr(a, 'dtype', type(a))} {getattr(a, 'shape', '')}")
        A[3 * i] = a.ctypes.data
        A[3 * i + 1] = a.shape[0]
        A[3 * i + 2] = a.shape[1] if nd == 2 else 1
    return A
