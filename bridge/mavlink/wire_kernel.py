"""MAVLink 2 on the wire, as kernels: the checksum, little-endian fields and the frame.

The per-step frames of the simulator (bridge.mavlink.hil_kernel: HIL_SENSOR,
HIL_GPS and the streams out, HIL_ACTUATOR_CONTROLS in) and of the companion
(bridge.mavlink.offboard's lean step: ODOMETRY, ESC_STATUS, ... in, the
setpoint out) are packed and checked inside compiled kernels, where
``MavlinkConnection``'s Python (struct, bytes) cannot run; these are the
wire-level pieces both compile in, giving the bytes ``send_payload`` gives and
the values the parser decodes (tests/test_wire_kernel.py). Buffers are uint8
arrays; ``f4``/``u4`` a float32 array of one and its uint32 view (the bit
cast). Plain Python when the JIT is off (sim.jit): bytes are read through
``int`` so that numpy's uint8 scalars do not wrap there.

A kernel file that compiles these in must list "bridge/mavlink/wire_kernel.py"
in its ``refresh_cache_on_change`` dependencies: numba caches a kernel by its
own file only.
"""

from __future__ import annotations

import numpy as np

from sim.jit import kernel

__all__ = ["CRC_TABLE", "HEADER_LEN", "crc_x25", "crc_ok", "put_uint", "put_f32", "get_uint", "get_f32",
           "put_frame", "frame_in_place"]

HEADER_LEN = 10  # STX, len, incompat, compat, seq, sysid, compid, msgid (3); then the payload, the CRC (2)


def _crc_table() -> np.ndarray:
    """CRC-16/MCRF4XX (X.25) of one byte from crc 0, per byte value: the table form of its bit steps."""
    t = np.zeros(256, dtype=np.int64)
    for v in range(256):
        tmp = (v ^ (v << 4)) & 0xFF
        t[v] = ((tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return t


# A constant of the kernels (numba freezes global arrays). The table form costs half the bitwise one on a
# 17-byte frame and ~10 % less on ODOMETRY's 245 (one load instead of five shifts and xors a byte).
CRC_TABLE = _crc_table()


@kernel
def crc_x25(b, start, end, crc_extra):
    """MAVLink's CRC-16/MCRF4XX of b[start:end], then the CRC_EXTRA byte (core.crc_x25)."""
    crc = 0xFFFF
    for k in range(start, end):
        crc = (crc >> 8) ^ CRC_TABLE[(int(b[k]) ^ crc) & 0xFF]
    return (crc >> 8) ^ CRC_TABLE[(int(crc_extra) ^ crc) & 0xFF]


@kernel
def crc_ok(b, i, crc_extra):
    """Does the MAVLink 2 frame at b[i] (unsigned; the caller checked that its length b[i + 1] fits in b)
    carry the checksum of its header and payload?"""
    end = i + HEADER_LEN + int(b[i + 1])
    return crc_x25(b, i + 1, end, crc_extra) == (int(b[end]) | (int(b[end + 1]) << 8))


@kernel
def put_uint(b, i, v, nbytes):
    """The low ``nbytes`` bytes of integer ``v`` (two's complement), little-endian, at b[i]; i + nbytes."""
    for k in range(nbytes):
        b[i + k] = (v >> (8 * k)) & 0xFF
    return i + nbytes


@kernel
def put_f32(b, i, x, f4, u4):
    """``x`` as a little-endian float32 at b[i] (rounded to nearest, as struct.pack("<f")); i + 4."""
    f4[0] = x
    return put_uint(b, i, np.int64(u4[0]), 4)


@kernel
def get_uint(b, p, plen, off, nbytes):
    """The unsigned little-endian field of ``nbytes`` at offset ``off`` of the payload b[p:p + plen]
    received (uint64): bytes past ``plen`` are the zeros MAVLink 2 truncated."""
    v = np.uint64(0)
    for k in range(nbytes):
        if off + k < plen:
            v |= np.uint64(b[p + off + k]) << np.uint64(8 * k)
    return v


@kernel
def get_f32(b, p, plen, off, f4, u4):
    """The float32 field at offset ``off`` of the payload b[p:p + plen] (truncated zeros restored), as float64."""
    u4[0] = np.uint32(get_uint(b, p, plen, off, 4))
    return np.float64(f4[0])


@kernel
def frame_in_place(tx, pos, plen, msgid, crc_extra, seq, sysid, compid):
    """Frame the payload already packed at tx[pos + HEADER_LEN:][:plen] as ``MavlinkConnection.send_payload``
    does on an unsigned link: trailing zeros dropped (one byte kept), the header before it, the CRC after;
    the position after the frame."""
    p = pos + HEADER_LEN
    n = plen
    while n > 1 and tx[p + n - 1] == 0:
        n -= 1
    tx[pos] = 0xFD
    tx[pos + 1] = n
    tx[pos + 2] = 0
    tx[pos + 3] = 0
    tx[pos + 4] = seq & 0xFF
    tx[pos + 5] = sysid
    tx[pos + 6] = compid
    tx[pos + 7] = msgid & 0xFF
    tx[pos + 8] = (msgid >> 8) & 0xFF
    tx[pos + 9] = (msgid >> 16) & 0xFF
    end = p + n
    crc = crc_x25(tx, pos + 1, end, crc_extra)
    tx[end] = crc & 0xFF
    tx[end + 1] = crc >> 8
    return end + 2


@kernel
def put_frame(tx, pos, pay, plen, msgid, crc_extra, seq, sysid, compid):
    """The payload pay[:plen] framed at tx[pos] (``frame_in_place``); the position after the frame."""
    p = pos + HEADER_LEN
    for k in range(plen):
        tx[p + k] = pay[k]
    return frame_in_place(tx, pos, plen, msgid, crc_extra, seq, sysid, compid)
