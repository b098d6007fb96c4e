"""A sans-IO MAVLink 2 connection: bytes in, pymavlink messages out, messages to bytes.

How it works. ``MavlinkConnection`` never touches a socket or a clock (h11's
shape): ``receive_data(data)`` appends bytes to a buffer and frames them;
``next_event()`` / ``events()`` hand out the decoded pymavlink message objects;
``send(msg)`` packs a message with this end's system/component id and sequence
number and returns the bytes for the caller's transport.

Framing is our own, in front of pymavlink's generated ``MAVLink.decode`` (which
unpacks a whole, known-good frame):

1. Bytes before a plausible frame start are garbage: skipped and counted
   (``garbage_bytes``). A plausible start is a marker (0xFD MAVLink 2, 0xFE
   MAVLink 1) followed by a payload length > 0 (MAVLink 2 truncation never
   removes the first payload byte, MAVLink 1 has no message without fields)
   and, for MAVLink 2, incompatibility flags 0 or 1 (signed). A marker that
   fails this is garbage too, skipped without a frame check.
2. At a plausible start, wait for the header, then for the whole frame (its
   length is in the header). Nothing is decoded before the frame's last byte
   has arrived. ``receive_datagram(data)`` (UDP) is the same for one whole
   datagram, whose end is the end of its frames: a start cut off by it is
   rejected at once (``bad_length``) instead of holding back the next datagram.
3. A frame with an over-long payload for its message, a message id the dialect
   does not know (its CRC cannot be checked), or a bad CRC (X.25 with the
   message's CRC_EXTRA, computed here so pymavlink's ``MAV_IGNORE_CRC``
   environment switch cannot turn it off) is counted and the parser **resyncs
   one byte after the marker**: a corrupted length byte or a marker byte inside
   a payload then costs only that frame, never the good frames behind it (the
   MAVLink C parser would swallow them). The price: a genuine frame of a message
   we do not know is rescanned, so its payload bytes count as garbage (and a
   marker byte inside it as another error).
4. Sequence numbers are tracked per (system, component); a gap of ``k`` counts
   ``k`` drops (MAVLink's definition of packet loss).

Decoding. A checked frame becomes the message object pymavlink's
``MAVLink.decode`` gives (``_decode``: same fields, header and buffers; every
message of the dialect is compared in tests/test_lean_step.py) without its
second CRC pass, signature bookkeeping and per-call layout work: ~3 us instead
of 7-13 us. ``send_fields`` / ``send_payload`` frame a payload packed by the
caller (the hot messages of the HIL step) with the bytes ``send`` gives.
``set_lean(decode, skip)`` (the mock autopilot's links) goes further on the way in: a checked frame of
an id in ``decode`` becomes a tuple ``(msgid, payload fields, system, component)`` without any message
object, one in ``skip`` is only counted, with the same statistics as a decoded frame (framing, CRC,
signature checks and sequence tracking unchanged; a run of whole unsigned frames of those ids, a HIL
step, is framed by a short fast loop that hands anything else to the general one).

Cost of garbage. Runs of garbage are skipped by one C-level regular-expression
search for the next plausible start; each plausible start costs one header
check and at most one C-level CRC over at most 263 bytes, then the scan moves
on one byte. So the parser makes at most one frame check per byte received,
whatever the input (``statistics.candidates`` counts them, ``crc_bytes`` the
bytes run through the CRC; tests/test_fuzz_endpoints.py asserts these counts).
Measured on this project's 2-core machine, per byte of 60 KB of garbage:
repeated ``FE 00`` (the flood of issue 8) 1.2-1.5 us before this parser,
0.015 us now (no frame check at all); random bytes 0.005 us; the worst pattern
found (``FE 01`` repeated: a CRC check every 2 bytes) 1.2 us before, 0.37 us
now.

Signing (MAVLink 2 message signing, https://mavlink.io/en/guide/message_signing.html).
With a ``SigningConfig`` (a 32-byte ``SigningKey``, a link id, an optional clock),
every frame we send is signed: incompatibility flag 0x01 and 13 bytes of link
id, 48-bit timestamp (10 us units since 2015-01-01 UTC) and the first 6 bytes
of SHA-256(key + frame + link id + timestamp). Our timestamp is
``max(last + 1, clock)``: monotonic per message, never behind the host clock
when one is given, and raised to the newest valid timestamp received. A CRC-good
frame we receive is then checked before it is decoded, and dropped whole (the
parser moves past it, it is a genuine frame) and counted when it is:

- unsigned, or MAVLink 1 (``unsigned_rejected``), unless its message id is in
  ``accept_unsigned`` (empty by default: nothing is taken unsigned);
- signed with another key, or altered (``bad_signature``; compared in constant
  time);
- a replay (``replayed``): its timestamp is not newer than the last one accepted
  from its stream (system id, component id, link id), or, for a stream not seen
  before, more than one minute behind our own timestamp. The signature is
  checked first, so only a frame signed with our key moves a stream's
  timestamp (pymavlink's own check moves it before comparing signatures, which
  lets one forged frame with a far-future timestamp silence a stream). Stream
  timestamps outlive ``reset()``: a reconnect does not reopen old frames.

A duplicated datagram is a replay, and so is one overtaken by a newer frame of
its stream: with signing, reordering on the link costs the older frames. The
key never appears in a repr, a statistic or an error message;
``load_signing_key`` reads it from a file or ``QUADLINK_SIGNING_KEY`` (the only
I/O here, at configuration time).

Nothing in ``receive_data`` raises on hostile input: every failure is a counter
in ``statistics``. ``send`` raises ``MavlinkLocalError`` when *our* message cannot
be packed (a value out of its field's range): that is a bug on this side.

The dialect is pymavlink's ``v20.common``. Our pymavlink (2.4.50) ships
neither ESC_INFO (290) nor ESC_STATUS (291) from MAVLink's common.xml; they are
defined here, byte-compatible with the MAVLink C headers (CRC_EXTRA 251 and
10), and registered into the dialect's message map so they decode like any
other message.
"""

from __future__ import annotations

import binascii
import hashlib
import hmac
import os
import re
import struct
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

__all__ = [
    "mavlink2", "MavlinkConnection", "LinkStatistics", "MavlinkLocalError",
    "MAVLink_esc_info_message", "MAVLink_esc_status_message", "register_extra_messages",
    "MAVLINK_MSG_ID_ESC_INFO", "MAVLINK_MSG_ID_ESC_STATUS",
    "ESC_CONNECTION_TYPE_DSHOT", "ESC_FAILURE_NONE", "ESC_FAILURE_OVER_CURRENT",
    "crc_x25", "SigningKey", "SigningConfig", "SigningKeyError", "load_signing_key", "signing_timestamp",
    "SIGNING_KEY_ENV", "SIGNING_EPOCH_UNIX_S", "SIGNING_NEW_STREAM_WINDOW", "key_file_exposure",
]

MAVLink_message = mavlink2.MAVLink_message
MAVLINK_MSG_ID_ESC_INFO = 290
MAVLINK_MSG_ID_ESC_STATUS = 291
# ESC_CONNECTION_TYPE and ESC_FAILURE_FLAGS (common.xml), absent from our pymavlink.
ESC_CONNECTION_TYPE_DSHOT = 5
ESC_FAILURE_NONE = 0
ESC_FAILURE_OVER_CURRENT = 1

_STX_V2 = 0xFD
_STX_V1 = 0xFE
_HEADER_V2 = 10
_HEADER_V1 = 6
_SIGNATURE_LEN = 13
_IFLAG_SIGNED = 0x01
_HEADER_V2_STRUCT = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, msgid (24 bit)
_CRC_STRUCT = struct.Struct("<H")
_SIGN_HEAD_STRUCT = struct.Struct("<BQ")  # link id, 48-bit timestamp (the first 7 bytes)
# A plausible frame start: a MAVLink 2 marker, a payload length > 0 and incompatibility flags 0 or 1
# (signed), or a MAVLink 1 marker and a length > 0; or such a start cut off by the end of the buffer
# (its header is still to come). Any other marker byte is garbage, skipped in C.
_CANDIDATE = re.compile(rb"\xfd(?:[\x01-\xff](?:[\x00\x01]|\Z)|\Z)|\xfe(?:[\x01-\xff]|\Z)")


class MavlinkLocalError(ValueError):
    """A message of ours could not be packed (our fault, not the peer's)."""


# CRC-16/MCRF4XX: pymavlink's C implementation (fastcrc) when it has one; otherwise the standard
# library's CRC-CCITT (binascii.crc_hqx, also C) on bit-reversed bytes, which is the same CRC
# reflected (MCRF4XX = CCITT with input and output reflected; the init 0xFFFF is its own mirror).
_BITREV = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))
_EXTRA_BYTES = tuple(bytes((b,)) for b in range(256))


def _mcrf4xx_hqx(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    r = binascii.crc_hqx(bytes(data).translate(_BITREV), (_BITREV[crc & 0xFF] << 8) | _BITREV[crc >> 8])
    return (_BITREV[r & 0xFF] << 8) | _BITREV[r >> 8]


_mcrf4xx = getattr(mavlink2, "mcrf4xx", None) or _mcrf4xx_hqx


def crc_x25(data: bytes | bytearray | memoryview, crc_extra: int) -> int:
    """MAVLink's X.25 (CRC-16/MCRF4XX) over ``data`` followed by the CRC_EXTRA byte."""
    return _mcrf4xx(_EXTRA_BYTES[crc_extra & 0xFF], _mcrf4xx(data, 0xFFFF))


# ----------------------------------------------------------------------------- ESC messages
class MAVLink_esc_info_message(MAVLink_message):  # noqa: N801 (pymavlink's naming)
    """ESC_INFO (290): slow-changing ESC information, 4 ESCs per message.

    Fields as MAVLink common.xml: index (first ESC), time_usec [us], counter,
    count (total ESCs), connection_type (ESC_CONNECTION_TYPE), info (online
    bitmask), failure_flags[4] (ESC_FAILURE_FLAGS), error_count[4],
    temperature[4] [cdegC] (INT16_MAX: not supplied).
    """

    id = MAVLINK_MSG_ID_ESC_INFO
    msgname = "ESC_INFO"
    fieldnames = ["index", "time_usec", "counter", "count", "connection_type", "info",
                  "failure_flags", "error_count", "temperature"]
    ordered_fieldnames = ["time_usec", "error_count", "counter", "failure_flags", "temperature",
                          "index", "count", "connection_type", "info"]
    fieldtypes = ["uint8_t", "uint64_t", "uint16_t", "uint8_t", "uint8_t", "uint8_t",
                  "uint16_t", "uint32_t", "int16_t"]
    fielddisplays_by_name: dict[str, str] = {"info": "bitmask", "failure_flags": "bitmask"}
    fieldenums_by_name: dict[str, str] = {"connection_type": "ESC_CONNECTION_TYPE",
                                          "failure_flags": "ESC_FAILURE_FLAGS"}
    fieldunits_by_name: dict[str, str] = {"time_usec": "us", "temperature": "cdegC"}
    native_format = bytearray(b"<QIHHhBBBB")
    orders = [5, 0, 2, 6, 7, 8, 3, 1, 4]
    lengths = [1, 4, 1, 4, 4, 1, 1, 1, 1]
    array_lengths = [0, 4, 0, 4, 4, 0, 0, 0, 0]
    crc_extra = 251
    unpacker = struct.Struct("<Q4IH4H4hBBBB")
    instance_field = None
    instance_offset = -1

    def __init__(self, index: int, time_usec: int, counter: int, count: int, connection_type: int,
                 info: int, failure_flags: Sequence[int], error_count: Sequence[int],
                 temperature: Sequence[int]) -> None:
        MAVLink_message.__init__(self, MAVLink_esc_info_message.id, MAVLink_esc_info_message.msgname)
        self._fieldnames = MAVLink_esc_info_message.fieldnames
        self._instance_field = None
        self._instance_offset = -1
        self.index = index
        self.time_usec = time_usec
        self.counter = counter
        self.count = count
        self.connection_type = connection_type
        self.info = info
        self.failure_flags = failure_flags
        self.error_count = error_count
        self.temperature = temperature

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.time_usec, *self.error_count[:4], self.counter, *self.failure_flags[:4],
            *self.temperature[:4], self.index, self.count, self.connection_type, self.info),
            force_mavlink1=force_mavlink1)


class MAVLink_esc_status_message(MAVLink_message):  # noqa: N801
    """ESC_STATUS (291): fast ESC telemetry, 4 ESCs per message.

    index (first ESC), time_usec [us], rpm[4] [rpm], voltage[4] [V], current[4] [A].
    """

    id = MAVLINK_MSG_ID_ESC_STATUS
    msgname = "ESC_STATUS"
    fieldnames = ["index", "time_usec", "rpm", "voltage", "current"]
    ordered_fieldnames = ["time_usec", "rpm", "voltage", "current", "index"]
    fieldtypes = ["uint8_t", "uint64_t", "int32_t", "float", "float"]
    fielddisplays_by_name: dict[str, str] = {}
    fieldenums_by_name: dict[str, str] = {}
    fieldunits_by_name: dict[str, str] = {"time_usec": "us", "rpm": "rpm", "voltage": "V", "current": "A"}
    native_format = bytearray(b"<QiffB")
    orders = [4, 0, 1, 2, 3]
    lengths = [1, 4, 4, 4, 1]
    array_lengths = [0, 4, 4, 4, 0]
    crc_extra = 10
    unpacker = struct.Struct("<Q4i4f4fB")
    instance_field = None
    instance_offset = -1

    def __init__(self, index: int, time_usec: int, rpm: Sequence[int], voltage: Sequence[float],
                 current: Sequence[float]) -> None:
        MAVLink_message.__init__(self, MAVLink_esc_status_message.id, MAVLink_esc_status_message.msgname)
        self._fieldnames = MAVLink_esc_status_message.fieldnames
        self._instance_field = None
        self._instance_offset = -1
        self.index = index
        self.time_usec = time_usec
        self.rpm = rpm
        self.voltage = voltage
        self.current = current

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.time_usec, *self.rpm[:4], *self.voltage[:4], *self.current[:4], self.index),
            force_mavlink1=force_mavlink1)


def register_extra_messages(dialect: ModuleType = mavlink2) -> None:
    """Add ESC_INFO / ESC_STATUS to a pymavlink dialect's id map where it lacks them.

    Only fills missing ids, so a future pymavlink that ships them keeps its own.
    """
    for cls in (MAVLink_esc_info_message, MAVLink_esc_status_message):
        dialect.mavlink_map.setdefault(cls.id, cls)


register_extra_messages(mavlink2)


# ----------------------------------------------------------------------------- signing
SIGNING_KEY_ENV = "QUADLINK_SIGNING_KEY"  # 64 hex characters
SIGNING_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z, the signing timestamps' origin
SIGNING_TICKS_PER_S = 100_000  # timestamps count 10 us units
SIGNING_NEW_STREAM_WINDOW = 60 * SIGNING_TICKS_PER_S  # a new stream may lag our timestamp by 1 minute at most
_SIGNING_TS_MAX = (1 << 48) - 1
_SIGNATURE_BYTES = 6


class SigningKeyError(ValueError):
    """A signing key that cannot be used; the message names its source, never its bytes."""


def signing_timestamp(unix_s: float) -> int:
    """The signing timestamp [10 us units since 2015-01-01 UTC] of a Unix time [s]."""
    return max(0, min(_SIGNING_TS_MAX, int((unix_s - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S)))


class SigningKey:
    """A 32-byte MAVLink 2 signing secret. Its repr is redacted; equality is constant-time."""

    __slots__ = ("_secret",)

    def __init__(self, secret: bytes | bytearray) -> None:
        secret = bytes(secret)
        if len(secret) != 32:
            raise SigningKeyError(f"a signing key is 32 bytes, found {len(secret)}")
        if not any(secret):
            # MAVLink's SETUP_SIGNING with an all-zero key means "signing off": never a key
            raise SigningKeyError("an all-zero signing key disables signing in MAVLink; not accepted")
        self._secret = secret

    @classmethod
    def from_hex(cls, text: str) -> "SigningKey":
        text = text.strip()
        if len(text) != 64:
            raise SigningKeyError(f"expected 64 hex characters, found {len(text)} characters")
        try:
            return cls(bytes.fromhex(text))
        except ValueError:
            raise SigningKeyError("expected 64 hex characters (0-9, a-f)") from None

    @property
    def secret(self) -> bytes:
        return self._secret

    def __repr__(self) -> str:
        return "SigningKey(<redacted>)"

    __str__ = __repr__

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SigningKey) and hmac.compare_digest(self._secret, other._secret)

    def __hash__(self) -> int:
        return hash(hashlib.sha256(b"quadlink-key-id" + self._secret).digest())

    def __reduce__(self) -> Any:
        raise TypeError("a SigningKey is not pickled (it would leave the process)")


@dataclass(frozen=True)
class SigningConfig:
    """How one link signs and checks frames (module docstring, "Signing").

    ``link_id``: ours, in every signature (0..255; one per link of a system).
    ``initial_timestamp``: the lowest timestamp we sign with [10 us since 2015]
    (a stored one, per the spec); ``clock``: the host's Unix time [s] (e.g.
    ``time.time``) so our timestamp never falls behind real time; None for the
    counter alone (tests, deterministic runs). ``accept_unsigned``: message ids
    taken unsigned (PX4 v1.17 takes RADIO_STATUS, ADSB_VEHICLE, COLLISION); none
    by default.
    """

    key: SigningKey
    link_id: int = 0
    initial_timestamp: int = 0
    clock: Callable[[], float] | None = None
    accept_unsigned: frozenset[int] = frozenset()

    def __post_init__(self) -> None:
        if not isinstance(self.key, SigningKey):
            raise TypeError("SigningConfig.key: expected a SigningKey")
        if not (isinstance(self.link_id, int) and 0 <= self.link_id <= 255):
            raise ValueError(f"link_id: expected 0..255, found {self.link_id!r}")
        if not (isinstance(self.initial_timestamp, int) and 0 <= self.initial_timestamp <= _SIGNING_TS_MAX):
            raise ValueError("initial_timestamp: expected 0 .. 2**48 - 1 (10 us units since 2015-01-01)")
        object.__setattr__(self, "accept_unsigned", frozenset(int(x) for x in self.accept_unsigned))


def load_signing_key(path: str | os.PathLike[str] | None = None,
                     environ: Mapping[str, str] | None = None) -> SigningKey | None:
    """The signing key from ``path`` (32 raw bytes, or 64 hex characters) or else from the environment
    variable ``QUADLINK_SIGNING_KEY`` (64 hex characters); None when neither is given.

    Raises ``SigningKeyError`` (naming the file or the variable, never the key) for a file that cannot
    be read or a value that is not a key. Never from the command line or a scenario: both end up in
    logs, shell histories and process listings.
    """
    if path is not None and str(path) != "":
        p = Path(path)
        try:
            data = p.read_bytes()
        except OSError as e:
            raise SigningKeyError(f"signing key file {p}: {e.strerror or e}") from None
        try:
            if len(data) == 32:
                return SigningKey(data)
            try:
                text = data.decode("ascii")
            except UnicodeDecodeError:
                raise SigningKeyError(f"expected 32 raw bytes or 64 hex characters, found {len(data)} bytes") \
                    from None
            return SigningKey.from_hex(text)
        except SigningKeyError as e:
            raise SigningKeyError(f"signing key file {p}: {e}") from None
    env = os.environ if environ is None else environ
    value = env.get(SIGNING_KEY_ENV, "")
    if not value.strip():
        return None
    try:
        return SigningKey.from_hex(value)
    except SigningKeyError as e:
        raise SigningKeyError(f"{SIGNING_KEY_ENV}: {e}") from None


def key_file_exposure(path: str | os.PathLike[str]) -> str | None:
    """A warning when a key file can be read by other users (as ssh warns of its keys); None otherwise."""
    try:
        mode = Path(path).stat().st_mode
    except OSError:
        return None
    if mode & 0o077:
        return f"signing key file {path} is accessible by other users (mode {mode & 0o777:o}); chmod 600 it"
    return None


# ----------------------------------------------------------------------------- statistics
@dataclass(slots=True)
class LinkStatistics:
    """Counters of one link end; ``as_dict()`` is what run summaries print."""

    bytes_in: int = 0
    bytes_out: int = 0
    frames_in: int = 0  # good frames decoded
    frames_out: int = 0
    messages_in: dict[str, int] = field(default_factory=dict)  # per message type
    messages_out: dict[str, int] = field(default_factory=dict)
    garbage_bytes: int = 0  # bytes outside any frame
    bad_crc: int = 0
    bad_length: int = 0  # payload longer than its message, or a malformed header
    unknown_id: int = 0  # frame starts with a message id the dialect does not know
    decode_errors: int = 0  # CRC-good frames pymavlink still refused
    drops: int = 0  # sum of sequence-number gaps, per (system, component)
    candidates: int = 0  # start markers whose header was examined (parser work: at most one per byte in)
    crc_bytes: int = 0  # bytes run through the CRC for candidates (parser work: at most 263 per candidate)
    # signing (only when the link signs): CRC-good frames dropped before decoding, and the accepted ones
    unsigned_rejected: int = 0  # unsigned (or MAVLink 1) on a signed link
    bad_signature: int = 0  # signed with another key, or altered
    replayed: int = 0  # timestamp not newer than its stream's last, or a new stream > 1 min behind ours
    signed_in: int = 0  # frames whose signature and timestamp were accepted

    @property
    def errors(self) -> int:
        return self.bad_crc + self.bad_length + self.unknown_id + self.decode_errors

    def as_dict(self) -> dict[str, Any]:
        return {
            "bytes_in": self.bytes_in, "bytes_out": self.bytes_out,
            "frames_in": self.frames_in, "frames_out": self.frames_out,
            "messages_in": dict(sorted(self.messages_in.items())),
            "messages_out": dict(sorted(self.messages_out.items())),
            "garbage_bytes": self.garbage_bytes, "bad_crc": self.bad_crc,
            "bad_length": self.bad_length, "unknown_id": self.unknown_id,
            "decode_errors": self.decode_errors, "drops": self.drops,
            "candidates": self.candidates, "crc_bytes": self.crc_bytes,
            "unsigned_rejected": self.unsigned_rejected, "bad_signature": self.bad_signature,
            "replayed": self.replayed, "signed_in": self.signed_in,
        }


_MAVLinkHeader = mavlink2.MAVLink_header


def _decode_plan(cls: Any) -> tuple:
    """How ``MAVLink.decode`` turns ``cls.unpacker``'s items into ``cls(*args)``: (cls, payload size, no
    arrays?, per argument the item index (or (first item, count)), the arguments that are strings)."""
    orders, lengths = cls.orders, cls.lengths
    size = cls.unpacker.size
    zero = cls.unpacker.unpack(bytes(size))
    if sum(lengths) == len(lengths):
        slots: tuple = tuple(orders)
        simple = True
        kinds = [zero[j] for j in slots]
    else:
        simple = False
        sl = []
        for order in orders:
            n = lengths[order]
            tip = sum(lengths[:order])
            sl.append((tip, 1 if (n == 1 or isinstance(zero[tip], bytes)) else n))
        slots = tuple(sl)
        kinds = [zero[a] if n == 1 else None for a, n in slots]
    chars = tuple(k for k, v in enumerate(kinds) if isinstance(v, bytes))
    return cls, size, simple, slots, chars


# ----------------------------------------------------------------------------- connection
class MavlinkConnection:
    """One end of a MAVLink 2 link, without I/O.

    ``system_id``/``component_id`` go into every frame we send; ``mav`` is the
    pymavlink ``MAVLink`` object, handy for its ``*_encode`` constructors
    (``conn.send(conn.mav.heartbeat_encode(...))``). ``signing``: sign what we
    send and take only validly signed frames (module docstring, "Signing").
    """

    def __init__(self, system_id: int, component_id: int, dialect: ModuleType = mavlink2,
                 signing: SigningConfig | None = None) -> None:
        if not (0 <= system_id <= 255 and 0 <= component_id <= 255):
            raise ValueError(f"system/component id out of 0..255: {system_id}, {component_id}")
        register_extra_messages(dialect)
        self.system_id, self.component_id = system_id, component_id
        self.dialect = dialect
        self.mav = dialect.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        # Frames are decoded by a second MAVLink object that never holds the key: signatures are checked
        # here (_verify), before decoding, and pymavlink's own check must not run (see "Signing").
        self._rx = dialect.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.signing = signing
        self._sign_ts = 0  # our signing timestamp: the last one sent or accepted
        self._streams: dict[tuple[int, int, int], int] = {}  # (system, component, link id) -> last timestamp
        if signing is not None:
            sg = self.mav.signing
            sg.secret_key = signing.key.secret
            sg.link_id = signing.link_id
            sg.sign_outgoing = True
            self._sign_ts = signing.initial_timestamp
            if signing.clock is not None:
                self._sign_ts = max(self._sign_ts, signing_timestamp(signing.clock()))
        self._map: dict[int, Any] = dialect.mavlink_map
        self._buf = bytearray()
        self._events: deque[Any] = deque()
        self._last_seq: dict[tuple[int, int], int] = {}
        self._info: dict[int, tuple[int, bytes]] = {}  # msgid -> (largest payload, CRC_EXTRA byte)
        self._plans: dict[int, tuple] = {}  # msgid -> how its payload's items become the constructor's arguments
        self._lean: dict[int, tuple] | None = None  # set_lean: msgid -> (unpack_from, unpack, size, name, keep, crc)
        self.statistics = LinkStatistics()

    def set_lean(self, decode: Sequence[int] = (), skip: Sequence[int] = ()) -> None:
        """Light decoding for a hot link (the mock autopilot's HIL step). A checked frame (framing, CRC,
        signature, statistics and sequence tracking exactly as for any frame) of an id in ``decode``
        becomes the event ``(msgid, fields, system_id, component_id)`` instead of a pymavlink message:
        ``fields`` the tuple ``cls.unpacker`` gives for its payload (wire order, arrays spread out,
        MAVLink 2's truncated zeros restored), with no message object built; one of an id in ``skip``
        is counted and dropped (no event). Other ids are decoded as before. ``set_lean()`` turns it off.
        """
        lean: dict[int, tuple] = {}
        for keep, ids in ((False, skip), (True, decode)):
            for msgid in ids:
                cls = self._map[msgid]
                u = cls.unpacker
                lean[msgid] = (u.unpack_from, u.unpack, u.size, cls.msgname, keep, _EXTRA_BYTES[cls.crc_extra & 0xFF])
        self._lean = lean or None

    # ------------------------------------------------------------------ receiving
    def receive_data(self, data: bytes | bytearray | memoryview) -> None:
        """Feed bytes from the peer; complete frames become events. Never raises on bad input."""
        if not data:
            return
        self.statistics.bytes_in += len(data)
        if self._lean is not None and type(data) is bytes and not self._buf and self.signing is None:
            data = self._lean_chunk(data)
            if not data:
                return
        self._buf += data
        try:
            self._parse()
        except Exception:  # pragma: no cover - defensive: a parser bug must not kill the link
            self.statistics.decode_errors += 1
            self._buf.clear()

    def receive_datagram(self, data: bytes | bytearray | memoryview) -> None:
        """Feed one whole datagram (UDP): MAVLink never splits a frame across datagrams, so what does
        not complete a frame by the datagram's end is rejected and counted now, instead of waiting
        for bytes of the next datagram (where a hostile tail would hold good frames back)."""
        if self._buf:
            self._buf.clear()  # cannot happen between datagrams; never join two of them
        self.statistics.bytes_in += len(data)
        if not data:
            return
        if self._lean is not None and type(data) is bytes and self.signing is None:
            data = self._lean_chunk(data)
            if not data:
                return
        self._buf += data
        try:
            self._parse(final=True)
        except Exception:  # pragma: no cover - defensive: a parser bug must not kill the link
            self.statistics.decode_errors += 1
        self._buf.clear()

    def _lean_chunk(self, data: bytes) -> bytes:
        """set_lean with nothing pending: the lean run straight on a received chunk (no copy into the
        buffer); what it leaves, for the buffer and the parser as always (from that frame on, the same
        work). Empty when the run took it all (or failed: counted as a decode error)."""
        try:
            i = self._lean_run(data, len(data), self._lean)
        except Exception:  # pragma: no cover - defensive: a parser bug must not kill the link
            self.statistics.decode_errors += 1
            return b""
        return data[i:] if i else data

    def next_event(self) -> Any | None:
        """The oldest decoded message, or None when there is none."""
        return self._events.popleft() if self._events else None

    def events(self) -> Iterator[Any]:
        """Drain every decoded message, oldest first."""
        ev = self._events
        while ev:
            yield ev.popleft()

    @property
    def pending_bytes(self) -> int:
        """Bytes of an incomplete frame waiting for the rest."""
        return len(self._buf)

    @property
    def signing_timestamp(self) -> int:
        """Our signing timestamp [10 us units since 2015-01-01]: the last sent or accepted (0: no signing)."""
        return self._sign_ts

    def reset(self) -> None:
        """Forget partial input, queued events and sequence history (a new peer); keep statistics and the
        signing streams' timestamps (replay protection outlives a reconnect)."""
        self._buf.clear()
        self._events.clear()
        self._last_seq.clear()

    def _frame_info(self, msgid: int) -> tuple[int, bytes] | None:
        """(largest payload, CRC_EXTRA as one byte) of a known message id; None for an unknown one.

        Known ids are cached (a few hundred); unknown ones are not, so hostile ids
        cannot grow the cache.
        """
        info = self._info.get(msgid)
        if info is None:
            cls = self._map.get(msgid)
            if cls is None:
                return None
            info = self._info[msgid] = (cls.unpacker.size, _EXTRA_BYTES[cls.crc_extra & 0xFF])
        return info

    def _parse(self, final: bool = False) -> None:
        """Frame what is buffered. ``final``: no more bytes will follow (the end of a datagram), so a
        frame start whose frame does not fit is rejected (``bad_length``) and the scan goes on."""
        buf = self._buf
        n = len(buf)
        i = 0
        lean = self._lean
        signing = self.signing
        if lean is not None and signing is None:
            i = self._lean_run(buf, n, lean)
            if i == n:  # (the usual: the whole chunk was such frames, counted there; nothing else to count)
                if i:
                    buf.clear()
                return
        st = self.statistics
        search, crc16, infos = _CANDIDATE.search, _mcrf4xx, self._info
        candidates = crc_bytes = garbage = bad_length = unknown = bad_crc = 0
        while i < n:
            b = buf[i]
            avail = n - i
            if b == _STX_V2:
                plausible = avail < 3 or (buf[i + 1] != 0 and buf[i + 2] <= _IFLAG_SIGNED)
            elif b == _STX_V1:
                plausible = avail < 2 or buf[i + 1] != 0
            else:
                plausible = False
            if not plausible:
                # the next plausible frame start: the next byte if it is one (cheaper than a search),
                # else found in C; every byte before it is garbage, including start markers whose
                # next header bytes rule a frame out (_CANDIDATE)
                j = i + 1
                if j < n:
                    c, left = buf[j], n - j
                    if not ((c == _STX_V1 and (left < 2 or buf[j + 1] != 0)) or (c == _STX_V2 and (
                            left < 3 or (buf[j + 1] != 0 and buf[j + 2] <= _IFLAG_SIGNED)))):
                        found = search(buf, j)
                        j = n if found is None else found.start()
                garbage += j - i
                i = j
                continue
            if b == _STX_V2:
                hlen = _HEADER_V2
                if avail >= hlen:
                    plen = buf[i + 1]
                    flen = _HEADER_V2 + plen + 2 + (_SIGNATURE_LEN if buf[i + 2] & _IFLAG_SIGNED else 0)
                    msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
            else:
                hlen = _HEADER_V1
                if avail >= hlen:
                    plen = buf[i + 1]
                    flen = _HEADER_V1 + plen + 2
                    msgid = buf[i + 5]
            if avail < hlen or avail < flen:
                if not final:
                    break  # wait for the frame's last byte
                bad_length += 1  # the datagram ends inside it: no more bytes will come
                i += 1
                continue
            candidates += 1
            info = infos.get(msgid)
            if info is None:
                info = self._frame_info(msgid)
                if info is None:
                    unknown += 1
                    i += 1
                    continue
            if plen > info[0]:
                bad_length += 1
                i += 1
                continue
            crc_end = i + hlen + plen
            crc_bytes += crc_end - i
            if (buf[crc_end] | (buf[crc_end + 1] << 8)) != crc16(info[1], crc16(buf[i + 1:crc_end], 0xFFFF)):
                bad_crc += 1
                i += 1
                continue
            if signing is not None and not self._verify(buf, i, flen, b == _STX_V2, msgid):
                i += flen  # a genuine frame (its CRC is good), refused whole: nothing to resync on inside
                continue
            if lean is not None:
                spec = lean.get(msgid)
                if spec is not None:  # set_lean: the payload's tuple (or nothing), accounted as _account_in does
                    if b == _STX_V2:
                        seq, sysid, compid = buf[i + 4], buf[i + 5], buf[i + 6]
                    else:
                        seq, sysid, compid = buf[i + 2], buf[i + 3], buf[i + 4]
                    if spec[4]:
                        size = spec[2]
                        if plen == size:
                            fields = spec[0](buf, i + hlen)
                        else:
                            fields = spec[1](bytes(buf[i + hlen:crc_end]) + bytes(size - plen))
                    i += flen
                    self.count_frame_in(seq, sysid, compid, spec[3])
                    if spec[4]:
                        self._events.append((msgid, fields, sysid, compid))
                    continue
            try:
                msg = self._decode(buf, i, hlen, plen, flen, msgid)
            except Exception:
                st.decode_errors += 1
                i += 1
                continue
            i += flen
            self._account_in(msg)
            self._events.append(msg)
        st.candidates += candidates
        st.crc_bytes += crc_bytes
        st.garbage_bytes += garbage
        st.bad_length += bad_length
        st.unknown_id += unknown
        st.bad_crc += bad_crc
        if i:
            del buf[:i]

    def _lean_run(self, buf: bytes | bytearray, n: int, lean: dict[int, tuple]) -> int:
        """set_lean's fast run: whole unsigned MAVLink 2 frames of lean ids back to back from buf[0] (a HIL
        step; the buffer, or a chunk received while nothing is pending), each checked and counted exactly
        as _parse's loop does (count_frame_in, inlined with the peer's last sequence number kept in a local
        over the run; candidates, crc_bytes and frames_in added here); the offset of the first byte that is
        anything else (garbage, a cut-off or bad frame, another id, a signed frame), which _parse's loop
        then takes."""
        st = self.statistics
        last_seq, mi, events = self._last_seq, st.messages_in, self._events
        header, crc16 = _HEADER_V2_STRUCT.unpack_from, _mcrf4xx
        i = frames = crc_bytes = 0
        key = seq0 = None  # the (system, component) of the run's last frame, and its sequence number
        sys0 = comp0 = -1
        while n - i > 12:
            stx, plen, iflags, _c, seq, sysid, compid, lo, hi = header(buf, i)
            mid = lo | (hi << 16)
            spec = lean.get(mid)
            if stx != 0xFD or iflags or not plen or spec is None or plen > spec[2]:
                break
            crc_end = i + 10 + plen
            if crc_end + 2 > n or (buf[crc_end] | (buf[crc_end + 1] << 8)) != crc16(spec[5], crc16(
                    buf[i + 1:crc_end], 0xFFFF)):
                break
            frames += 1
            crc_bytes += 10 + plen
            name = spec[3]
            mi[name] = mi.get(name, 0) + 1
            if sysid != sys0 or compid != comp0:
                if key is not None:
                    last_seq[key] = seq0
                key = (sysid, compid)
                sys0, comp0 = sysid, compid
                seq0 = last_seq.get(key)
            if seq0 is not None:
                gap = (seq - seq0 - 1) & 0xFF
                if gap and gap != 255:
                    st.drops += gap
            seq0 = seq
            if spec[4]:
                size = spec[2]
                events.append((mid, spec[0](buf, i + 10) if plen == size else
                               spec[1](bytes(buf[i + 10:crc_end]) + bytes(size - plen)), sysid, compid))
            i = crc_end + 2
        if frames:
            last_seq[key] = seq0
            st.candidates += frames
            st.crc_bytes += crc_bytes
            st.frames_in += frames
        return i

    def _decode(self, buf: bytearray, i: int, hlen: int, plen: int, flen: int, msgid: int) -> Any:
        """pymavlink's ``MAVLink.decode`` of the checked frame ``buf[i:i + flen]``, without what the parser
        has already done (framing, the CRC, the signature): the same message object (its fields, header,
        ``_msgbuf``, ``_payload``, ``_crc``; tests/test_lean_step.py compares every message of the
        dialect) at a third of the cost. ``plen`` <= the message's size (checked by the caller)."""
        plan = self._plans.get(msgid)
        if plan is None:
            plan = self._plans[msgid] = _decode_plan(self._map[msgid])
        cls, size, simple, slots, chars = plan
        frame = buf[i:i + flen]
        start = hlen + plen
        payload = bytes(frame[hlen:start])
        if plen < size:
            payload += bytes(size - plen)  # MAVLink 2 truncated the trailing zeros
        t = cls.unpacker.unpack(payload)
        if simple:
            args = [t[j] for j in slots]
        else:
            args = [t[a] if n == 1 else list(t[a:a + n]) for a, n in slots]
        for k in chars:
            args[k] = args[k].rstrip(b"\x00")
        m = cls(*args)
        if frame[0] == _STX_V2:
            iflags, cflags, seq, sysid, compid = frame[2], frame[3], frame[4], frame[5], frame[6]
        else:
            iflags = cflags = 0
            seq, sysid, compid = frame[2], frame[3], frame[4]
        m._signed = False  # the decoder holds no key (signatures are checked in _verify)
        m._msgbuf = frame
        m._payload = frame[6:start]  # (sic: pymavlink's slice, from 6 whatever the header length)
        m._crc = frame[start] | (frame[start + 1] << 8)
        m._header = _MAVLinkHeader(msgid, iflags, cflags, plen, seq, sysid, compid)
        return m

    def _verify(self, buf: bytearray, i: int, flen: int, v2: bool, msgid: int) -> bool:
        """Signing checks of the CRC-good frame ``buf[i:i + flen]``; False (counted) to drop it."""
        signing, st = self.signing, self.statistics
        assert signing is not None
        if not v2 or not (buf[i + 2] & _IFLAG_SIGNED):
            if msgid in signing.accept_unsigned:
                return True
            st.unsigned_rejected += 1
            return False
        end = i + flen
        digest = hashlib.sha256(signing.key.secret + buf[i:end - _SIGNATURE_BYTES]).digest()
        if not hmac.compare_digest(digest[:_SIGNATURE_BYTES], bytes(buf[end - _SIGNATURE_BYTES:end])):
            st.bad_signature += 1
            return False
        sig = end - _SIGNATURE_LEN
        ts = int.from_bytes(buf[sig + 1:sig + 7], "little")
        stream = (buf[i + 5], buf[i + 6], buf[sig])  # (system, component, link id)
        last = self._streams.get(stream)
        if last is None:
            local = self._sign_ts
            if signing.clock is not None:
                local = max(local, signing_timestamp(signing.clock()))
            if ts + SIGNING_NEW_STREAM_WINDOW < local:
                st.replayed += 1  # a new stream from the past: a recording of an earlier session
                return False
        elif ts <= last:
            st.replayed += 1
            return False
        self._streams[stream] = ts
        if ts > self._sign_ts:
            self._sign_ts = ts  # the spec: our timestamp follows the newest valid one received
        st.signed_in += 1
        return True

    def _account_in(self, msg: Any) -> None:
        self.count_frame_in(msg.get_seq(), msg.get_srcSystem(), msg.get_srcComponent(), msg.get_type())

    def count_frame_in(self, seq: int, sysid: int, compid: int, name: str) -> None:
        """Count a decoded frame: its type, and the frames lost before it in the sender's sequence."""
        st = self.statistics
        st.frames_in += 1
        st.messages_in[name] = st.messages_in.get(name, 0) + 1
        key = (sysid, compid)
        last = self._last_seq.get(key)
        if last is not None:
            gap = (seq - last - 1) & 0xFF
            # 255 is a repeated sequence number (a duplicate), not 255 lost frames.
            if gap and gap != 255:
                st.drops += gap
        self._last_seq[key] = seq

    def account_frame(self, size: int, seq: int, sysid: int, compid: int, name: str) -> None:
        """Count a whole frame of ``size`` bytes that the caller framed, checked and decoded itself (an
        endpoint's compiled fast path, bridge.mavlink.hil_kernel) as ``receive_data`` counts it."""
        st = self.statistics
        st.bytes_in += size
        st.candidates += 1
        st.crc_bytes += size - 2
        self.count_frame_in(seq, sysid, compid, name)

    # ------------------------------------------------------------------ sending
    def send_fields(self, cls: Any, *fields: Any) -> bytes:
        """``send(cls(...))`` without the message object: ``fields`` in ``cls.unpacker``'s (wire) order,
        arrays spread out. The same bytes as ``send`` (tests/test_lean_step.py), at a fraction of its
        cost, for the messages sent every step (HIL_SENSOR, ODOMETRY, ...)."""
        try:
            payload = cls.unpacker.pack(*fields)
        except struct.error as e:
            raise MavlinkLocalError(f"cannot pack {cls.msgname}: {e}") from e
        return self.send_payload(cls.id, cls.crc_extra, payload, cls.msgname)

    def send_payload(self, msgid: int, crc_extra: int, payload: bytes, name: str) -> bytes:
        """Frame a packed payload as ``send`` does: MAVLink 2, trailing zeros dropped (at least one byte
        kept), our ids and sequence number, CRC with ``crc_extra``, signed when the link signs."""
        mav = self.mav
        body = payload.rstrip(b"\x00") or payload[:1]
        signing = self.signing
        head = _HEADER_V2_STRUCT.pack(_STX_V2, len(body), _IFLAG_SIGNED if signing is not None else 0, 0, mav.seq,
                                      mav.srcSystem, mav.srcComponent, msgid & 0xFFFF, msgid >> 16)
        frame = head + body
        crc = _mcrf4xx(_EXTRA_BYTES[crc_extra & 0xFF], _mcrf4xx(frame[1:], 0xFFFF))
        frame += _CRC_STRUCT.pack(crc)
        if signing is not None:
            ts = self._sign_ts + 1
            if signing.clock is not None:
                c = signing_timestamp(signing.clock())
                if c > ts:
                    ts = c
            self._sign_ts = ts
            mav.signing.timestamp = ts + 1  # as pymavlink leaves it after signing a frame
            frame += _SIGN_HEAD_STRUCT.pack(signing.link_id, ts)[:7]
            frame += hashlib.sha256(signing.key.secret + frame).digest()[:_SIGNATURE_BYTES]
        mav.seq = (mav.seq + 1) & 0xFF
        st = self.statistics
        st.frames_out += 1
        st.bytes_out += len(frame)
        st.messages_out[name] = st.messages_out.get(name, 0) + 1
        return frame

    def send(self, msg: Any) -> bytes:
        """Pack ``msg`` (a pymavlink message) with our ids and the next sequence number (signed when the
        link signs: timestamp ``max(last + 1, clock)``)."""
        mav = self.mav
        signing = self.signing
        if signing is not None:
            ts = self._sign_ts + 1
            if signing.clock is not None:
                c = signing_timestamp(signing.clock())
                if c > ts:
                    ts = c
            self._sign_ts = mav.signing.timestamp = ts
        try:
            data = msg.pack(mav)
        except (struct.error, TypeError, ValueError, IndexError) as e:
            raise MavlinkLocalError(f"cannot pack {msg.get_type()}: {e}") from e
        mav.seq = (mav.seq + 1) & 0xFF
        st = self.statistics
        st.frames_out += 1
        st.bytes_out += len(data)
        name = msg.msgname
        st.messages_out[name] = st.messages_out.get(name, 0) + 1
        return data
