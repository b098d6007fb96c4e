"""The MAVLink 2 wire as kernels (bridge.mavlink.wire_kernel) is the wire the Python link speaks.

Protocol rules stated here:
- a frame is STX 0xFD, the payload's length, no flags, seq, sysid, compid, the 24-bit msgid little-endian,
  the payload without its trailing zeros (one byte kept when it is all zeros) and the CRC-16/MCRF4XX of
  everything after STX followed by the message's CRC_EXTRA: ``put_frame`` / ``frame_in_place`` give the
  bytes of ``MavlinkConnection.send_payload`` and ``crc_x25`` the checksum of ``core.crc_x25``;
- fields are little-endian; a field read past a truncated payload is zero (MAVLink 2 truncation);
- float32 fields are rounded to nearest, as ``struct.pack("<f")``.
Holds compiled and as plain Python (QUADLINK_NO_JIT=1).
"""

from __future__ import annotations

import struct

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.mavlink import wire_kernel as W
from bridge.mavlink.core import MavlinkConnection, crc_x25, mavlink2

# Messages the simulator and the companion frame per step, with a short, a long and a 24-bit id among them.
_CLASSES = [mavlink2.mavlink_map[i] for i in (0, 82, 93, 107, 113, 115, 139, 245, 291, 331, 339)]
_JUNK = 0xA5  # what the output buffer holds before: a byte the frame does not write shows up


def _payloads(size: int):
    """Random payloads of ``size`` bytes: any bytes, a random head then zeros (truncated), all zeros."""
    any_bytes = st.binary(min_size=size, max_size=size)
    zero_tail = st.tuples(st.integers(0, size), any_bytes).map(lambda t: t[1][:t[0]] + bytes(size - t[0]))
    return st.one_of(any_bytes, zero_tail, st.just(bytes(size)))


@st.composite
def _dialect_frames(draw):
    cls = draw(st.sampled_from(_CLASSES))
    return cls, draw(_payloads(cls.unpacker.size))


def _reference(msgid, extra, payload, seq, sysid, compid) -> bytes:
    conn = MavlinkConnection(sysid, compid)
    conn.mav.seq = seq & 0xFF
    return conn.send_payload(msgid, extra, payload, "X")


def _frames_both_ways(msgid, extra, payload, seq, sysid, compid, pos):
    """(put_frame's bytes, frame_in_place's bytes, the buffer after put_frame) at offset ``pos``."""
    plen = len(payload)
    pay = np.frombuffer(payload, dtype=np.uint8).copy()
    tx = np.full(pos + W.HEADER_LEN + plen + 2 + 8, _JUNK, dtype=np.uint8)
    end = W.put_frame(tx, pos, pay, plen, msgid, extra, seq, sysid, compid)
    a = tx[pos:end].tobytes()
    before_and_after = tx.copy()
    tx2 = np.full_like(tx, _JUNK)
    tx2[pos + W.HEADER_LEN:pos + W.HEADER_LEN + plen] = pay
    end2 = W.frame_in_place(tx2, pos, plen, msgid, extra, seq, sysid, compid)
    assert end2 == end
    return a, tx2[pos:end2].tobytes(), before_and_after


@settings(max_examples=300, deadline=None)
@given(_dialect_frames(), st.integers(0, 511), st.integers(0, 255), st.integers(0, 255), st.integers(0, 40))
def test_a_dialect_payload_is_framed_as_send_payload_frames_it(msg, seq, sysid, compid, pos):
    cls, payload = msg
    want = _reference(cls.id, cls.crc_extra, payload, seq, sysid, compid)
    got, in_place, tx = _frames_both_ways(cls.id, cls.crc_extra, payload, seq, sysid, compid, pos)
    assert got == want
    assert in_place == want
    assert (tx[:pos] == _JUNK).all()  # nothing written before the frame
    if not any(payload):
        assert want[1] == 1 and len(want) == W.HEADER_LEN + 1 + 2  # all zeros: one byte kept


@settings(max_examples=200, deadline=None)
@given(st.integers(0, (1 << 24) - 1), st.integers(0, 255), st.binary(min_size=1, max_size=255),
       st.integers(0, 255), st.integers(0, 255), st.integers(0, 255))
def test_any_id_and_payload_is_framed_as_send_payload_frames_it(msgid, extra, payload, seq, sysid, compid):
    want = _reference(msgid, extra, payload, seq, sysid, compid)
    got, in_place, _ = _frames_both_ways(msgid, extra, payload, seq, sysid, compid, 3)
    assert got == want and in_place == want


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=1, max_size=300), st.integers(0, 255), st.data())
def test_the_checksum_is_mcrf4xx_with_crc_extra(data, extra, draw):
    start = draw.draw(st.integers(0, len(data) - 1))
    end = draw.draw(st.integers(start, len(data)))
    want = crc_x25(data[start:end], extra)
    assert W.crc_x25(np.frombuffer(data, dtype=np.uint8), start, end, extra) == want
    assert W.crc_x25(data, start, end, extra) == want  # the companion scans the datagram's bytes object


@settings(max_examples=200, deadline=None)
@given(_dialect_frames(), st.integers(0, 255), st.integers(0, 31), st.binary(max_size=5))
def test_a_frame_checks_and_any_flipped_bit_fails_the_check(msg, seq, bit, before):
    cls, payload = msg
    frame = _reference(cls.id, cls.crc_extra, payload, seq, 1, 1)
    datagram = before + frame
    i = len(before)
    assert W.crc_ok(datagram, i, cls.crc_extra)
    assert W.crc_ok(np.frombuffer(datagram, dtype=np.uint8), i, cls.crc_extra)
    assert not W.crc_ok(datagram, i, (cls.crc_extra + 1) & 0xFF)  # another message's checksum
    flipped = bytearray(datagram)
    k = i + 2 + bit % (len(frame) - 2)  # past STX and length: the bytes the checksum covers, and itself
    flipped[k] ^= 1 << (bit % 8)
    assert not W.crc_ok(bytes(flipped), i, cls.crc_extra)


@settings(max_examples=200, deadline=None)
@given(_dialect_frames(), st.data())
def test_fields_read_from_a_truncated_frame_are_the_sent_ones(msg, draw):
    cls, payload = msg
    frame = _reference(cls.id, cls.crc_extra, payload, 0, 1, 1)
    plen = frame[1]
    assert frame[W.HEADER_LEN:W.HEADER_LEN + plen] + bytes(len(payload) - plen) == payload
    b = np.frombuffer(frame, dtype=np.uint8)
    n = draw.draw(st.sampled_from([1, 2, 4, 8]).filter(lambda n: n <= len(payload)))
    off = draw.draw(st.integers(0, len(payload) - n))
    want = int.from_bytes(payload[off:off + n], "little")
    assert int(W.get_uint(b, W.HEADER_LEN, plen, off, n)) == want
    assert int(W.get_uint(frame, W.HEADER_LEN, plen, off, n)) == want
    if n == 4:
        f4 = np.zeros(1, dtype=np.float32)
        x = W.get_f32(b, W.HEADER_LEN, plen, off, f4, f4.view(np.uint32))
        assert struct.pack("<d", x) == struct.pack("<d", struct.unpack("<f", payload[off:off + 4])[0])  # NaNs too


@settings(max_examples=300, deadline=None)
@given(st.sampled_from([1, 2, 4, 8]), st.data(), st.floats(-3.4e38, 3.4e38), st.integers(0, 7))
def test_fields_are_written_little_endian(n, draw, x, i):
    # signed or unsigned of n bytes, as an int64 (what the kernels' callers pass: uint64 times are < 2**63)
    v = draw.draw(st.integers(-(1 << (8 * n - 1)), min((1 << (8 * n)) - 1, (1 << 63) - 1)))
    b = np.full(20, _JUNK, dtype=np.uint8)
    assert W.put_uint(b, i, v, n) == i + n
    assert b[i:i + n].tobytes() == (v & ((1 << (8 * n)) - 1)).to_bytes(n, "little")
    assert (b[:i] == _JUNK).all() and (b[i + n:] == _JUNK).all()
    f4 = np.zeros(1, dtype=np.float32)
    assert W.put_f32(b, i, x, f4, f4.view(np.uint32)) == i + 4
    assert b[i:i + 4].tobytes() == struct.pack("<f", x)


def test_the_table_is_the_bitwise_checksum_of_one_byte():
    for v in range(256):
        crc = 0
        tmp = (v ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        assert W.CRC_TABLE[v] == ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
