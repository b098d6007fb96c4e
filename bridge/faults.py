"""Fault injection on a MAVLink link: a pure, seeded model of a bad network (sans-IO).

How it works. ``LinkFaults`` sits in a transport (``bridge.mavlink.proxy``)
between two ends of one link. The transport hands it every unit it carries
(a UDP datagram, or one whole MAVLink frame of a TCP stream) with
``push(data, now_us, direction)`` and sends what ``pop_due(now_us,
direction)`` returns; ``next_due_us()`` is the timer (aioquic's shape). The
model never reads a clock or touches a socket: ``now_us`` is the transport's
clock and every random draw comes from a generator seeded by
``(seed, link name, direction)``, so the same traffic gets the same faults.

Per unit, in this order (``LinkFaultConfig``):

1. **Outage** (``outage_s = (start, end)``) on the *vehicle clock*: the
   newest ``time_usec`` seen in the traffic of either direction (HIL_SENSOR
   on the HIL link, ODOMETRY on the offboard and GCS links; the first uint64
   of both payloads, read from the frame without decoding it,
   ``vehicle_time_us``). Datagram links drop every unit pushed while
   ``start <= vehicle time < end`` (``outage_dropped``). A stream link (TCP)
   cannot lose bytes: it holds everything instead, and since the vehicle
   clock of a lockstep link stops while its frames are held, the hold starts
   when the vehicle clock reaches ``start`` and lasts ``end - start`` of the
   transport's clock (``outage_held``).
2. **Loss** (``loss_fraction``, ``burst_length``): Gilbert-Elliott style, a
   two-state chain over units: in a burst every unit is lost and a burst
   goes on with probability ``1 - 1/burst_length`` (mean length
   ``burst_length``); a burst starts with the probability that makes the
   long-run loss ``loss_fraction``. ``burst_length = 1`` is independent
   (Bernoulli) loss, whose runs of losses average ``1/(1 - loss_fraction)``. Units the transport marks ``protected`` are never lost,
   corrupted, duplicated or reordered (on a lockstep HIL link a lost
   HIL_SENSOR or HIL_ACTUATOR_CONTROLS would stop both ends for good: neither
   PX4 nor the simulator resends).
3. **Corruption** (``corrupt_fraction``): one random byte XORed with a
   random non-zero value; the receiver's CRC check should catch it.
4. **Delay** (``delay_ms`` + uniform ``[0, jitter_ms]``) on the *delay
   clock*: the vehicle clock (``delay_clock="vehicle"``, datagram links: a
   20 ms delay is 20 ms of the vehicle's time however fast the simulation
   runs; while no vehicle time comes for ``STALL_US`` the transport's clock
   moves it on, and before the first one nothing is delayed) or the
   transport's own (``"transport"``, streams: a lockstep link's vehicle
   clock stops while its frames are held). On a datagram link each unit
   draws its own jitter, so units closer together than the jitter may
   overtake each other (as with Linux netem); the mean delay is
   ``delay_ms + jitter_ms / 2``. A stream keeps its order (TCP cannot
   reorder): a frame is never due before the one pushed before it.
5. **Reordering** (``reorder_fraction``): the unit is held back and
   released just after the next unit of its direction (or after
   ``REORDER_HOLD_US`` when none comes).
6. **Duplication** (``duplicate_fraction``): the unit is sent twice.

Every unit costs the same seven draws whatever the configuration, so
turning one fault on does not shift the random pattern of another.
Counters per direction: ``statistics()``.
"""

from __future__ import annotations

import hashlib
import heapq
import math
import random
import struct
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

from sim.params import ParamError

__all__ = [
    "LinkFaultConfig", "FaultsConfig", "LinkFaults", "DirectionStatistics", "MavlinkFramer",
    "vehicle_time_us", "frame_message_id", "VEHICLE_CLOCK_IDS", "REORDER_HOLD_US", "STALL_US", "LINKS",
]

# Messages whose first payload field (uint64 time_usec) is the vehicle's clock.
MSG_HIL_SENSOR = 107
MSG_ODOMETRY = 331
VEHICLE_CLOCK_IDS = frozenset((MSG_HIL_SENSOR, MSG_ODOMETRY))
REORDER_HOLD_US = 100_000  # a reordered unit waits at most this long for a successor (delay clock)
STALL_US = 50_000  # vehicle-clock delays: after this long without vehicle time, the transport's clock drives
MAX_DELAY_MS = 60_000.0  # a minute: anything longer is a typo (and would hold unbounded memory)
MAX_OUTAGE_S = 86_400.0
LINKS = ("hil_link", "offboard_link", "gcs_link")

_STX2, _STX1 = 0xFD, 0xFE
_U64 = struct.Struct("<Q")


# ----------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class LinkFaultConfig:
    """Faults of one link, both directions alike. Fractions in [0, 1]; times in ms / s of the clocks above."""

    loss_fraction: float = 0.0  # long-run fraction of units lost
    burst_length: float = 1.0  # mean length of a loss burst [units]; 1: independent losses (bursts of 1/(1-q))
    delay_ms: float = 0.0  # fixed one-way latency [ms]
    jitter_ms: float = 0.0  # extra latency, uniform in [0, jitter_ms] [ms] per unit (datagrams may overtake)
    duplicate_fraction: float = 0.0  # units sent twice
    reorder_fraction: float = 0.0  # units swapped with the next one of their direction
    corrupt_fraction: float = 0.0  # units with one byte flipped
    outage_s: tuple[float, float] | None = None  # [start, end) on the vehicle clock [s] (a stream: from
    # start, a hold of end - start on the transport's clock; module docstring)

    def __post_init__(self) -> None:
        for name in ("loss_fraction", "duplicate_fraction", "reorder_fraction", "corrupt_fraction"):
            v = getattr(self, name)
            if not (_is_number(v) and math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ParamError(name, "a fraction in [0, 1]", v)
        for name in ("delay_ms", "jitter_ms"):
            v = getattr(self, name)
            if not (_is_number(v) and math.isfinite(v) and 0.0 <= v <= MAX_DELAY_MS):
                raise ParamError(name, f"a finite time in [0, {MAX_DELAY_MS:g}] ms", v)
        b = self.burst_length
        if not (_is_number(b) and math.isfinite(b) and 1.0 <= b <= 1e6):
            raise ParamError("burst_length", "a mean burst length in datagrams, >= 1 (1: independent losses)", b)
        q = self.loss_fraction
        if b > 1.0 and q < 1.0 and q > b / (1.0 + b):
            raise ParamError("burst_length", f"a burst length >= {q / (1.0 - q):.3g} for loss_fraction {q:g} "
                             "(shorter bursts cannot lose that much)", b)
        if self.outage_s is not None:
            o = self.outage_s
            if not (len(o) == 2 and all(_is_number(x) and math.isfinite(x) for x in o)):
                raise ParamError("outage_s", "[start, end] in seconds of vehicle time, finite", o)
            if not (0.0 <= o[0] < o[1] <= MAX_OUTAGE_S):
                raise ParamError("outage_s", f"0 <= start < end <= {MAX_OUTAGE_S:g} s (vehicle time)", list(o))

    @property
    def active(self) -> bool:
        """Whether this configuration changes anything at all."""
        return any((self.loss_fraction, self.delay_ms, self.jitter_ms, self.duplicate_fraction,
                    self.reorder_fraction, self.corrupt_fraction)) or self.outage_s is not None

    def as_dict(self) -> dict[str, Any]:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v) for f in fields(self)}


@dataclass(frozen=True)
class FaultsConfig:
    """The scenario's ``faults:`` block: one LinkFaultConfig per link (None: a clean link) and the seed.

    ``seed`` None: the scenario's seed. hil_link: simulator <-> autopilot (TCP);
    offboard_link: autopilot <-> companion (UDP 14540); gcs_link: autopilot <->
    ground station (UDP 14550).
    """

    hil_link: LinkFaultConfig | None = None
    offboard_link: LinkFaultConfig | None = None
    gcs_link: LinkFaultConfig | None = None
    seed: int | None = None

    def __post_init__(self) -> None:
        if self.seed is not None and (isinstance(self.seed, bool) or not 0 <= self.seed < 2 ** 63):
            raise ParamError("seed", "an integer >= 0 (or null: the scenario's seed)", self.seed)

    def links(self) -> dict[str, LinkFaultConfig]:
        """The links with faults that change something, by name."""
        out = {}
        for name in LINKS:
            c = getattr(self, name)
            if c is not None and c.active:
                out[name] = c
        return out


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


# ----------------------------------------------------------------------------- frame peeking
def _frame_length(buf: bytes | bytearray | memoryview, i: int, n: int) -> int | None:
    """Length of the MAVLink frame starting at ``buf[i]`` (a marker), or None if its header is cut off."""
    if buf[i] == _STX2:
        if i + 3 > n:
            return None
        return 12 + buf[i + 1] + (13 if buf[i + 2] & 1 else 0)
    if i + 2 > n:
        return None
    return 8 + buf[i + 1]


def _next_marker(buf: bytes | bytearray, i: int) -> int:
    a, b = buf.find(b"\xfd", i), buf.find(b"\xfe", i)
    if a < 0:
        return b
    return a if b < 0 else min(a, b)


def frame_message_id(frame: bytes | bytearray | memoryview) -> int | None:
    """The message id of one whole MAVLink 1/2 frame (None: not a frame)."""
    n = len(frame)
    if n >= 10 and frame[0] == _STX2:
        return frame[7] | (frame[8] << 8) | (frame[9] << 16)
    if n >= 6 and frame[0] == _STX1:
        return frame[5]
    return None


def vehicle_time_us(data: bytes | bytearray, ids: frozenset[int] = VEHICLE_CLOCK_IDS) -> int | None:
    """The newest ``time_usec`` of the vehicle-clock messages (``ids``) in a run of MAVLink frames.

    A peek, not a parse: the header gives the message id and the payload's
    first 8 bytes are time_usec (MAVLink 2 drops trailing zero bytes, so a
    short payload is zero-padded). The CRC is not checked: a corrupted
    frame may give a wrong time, which is why the model takes it from the
    traffic *before* corrupting it.
    """
    n = len(data)
    i = 0
    best: int | None = None
    while i < n:
        c = data[i]
        if c != _STX2 and c != _STX1:
            i = _next_marker(data, i + 1)
            if i < 0:
                break
            continue
        flen = _frame_length(data, i, n)
        if flen is None:
            break
        if c == _STX2:
            if i + 10 > n:
                break
            mid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            p0 = i + 10
        else:
            if i + 6 > n:
                break
            mid = data[i + 5]
            p0 = i + 6
        if mid in ids:
            plen = min(data[i + 1], 8, max(n - p0, 0))
            raw = bytes(data[p0:p0 + plen]) + b"\x00" * (8 - plen)
            t = _U64.unpack(raw)[0]
            if best is None or t > best:
                best = t
        i += flen
    return best


class MavlinkFramer:
    """Cuts a byte stream (TCP) into whole MAVLink frames, byte-exact: joining the output gives the input.

    Bytes that are not a frame start are passed on as their own units (a
    run of garbage up to the next marker). No CRC check: a proxy forwards,
    the receiver judges. ``feed(data)`` returns the complete units so far;
    an incomplete frame stays buffered (``pending``).
    """

    def __init__(self, max_buffer: int = 1 << 20) -> None:
        self._buf = bytearray()
        self.max_buffer = max_buffer

    @property
    def pending(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        out: list[bytes] = []
        i, n = 0, len(buf)
        while i < n:
            c = buf[i]
            if c != _STX2 and c != _STX1:
                j = _next_marker(buf, i + 1)
                j = n if j < 0 else j
                out.append(bytes(buf[i:j]))
                i = j
                continue
            flen = _frame_length(buf, i, n)
            if flen is None or i + flen > n:
                break
            out.append(bytes(buf[i:i + flen]))
            i += flen
        del buf[:i]
        if len(buf) > self.max_buffer:  # never happens with MAVLink (<= 280 bytes a frame); bounded anyway
            out.append(bytes(buf))
            buf.clear()
        return out

    def flush(self) -> bytes:
        """Whatever is buffered (an incomplete frame at the end of the stream)."""
        data = bytes(self._buf)
        self._buf.clear()
        return data


# ----------------------------------------------------------------------------- the model
@dataclass(slots=True)
class DirectionStatistics:
    """What the model did to one direction of a link (units: datagrams, or frames on TCP)."""

    received: int = 0  # units pushed
    sent: int = 0  # units handed back by pop_due (duplicates included)
    dropped: int = 0  # lost (the loss model)
    outage_dropped: int = 0  # lost in the outage (datagram links)
    outage_held: int = 0  # held through the outage (stream links)
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    delayed: int = 0  # units given a delay > 0
    discarded: int = 0  # in flight when the transport's connection closed
    protected: int = 0  # units exempt from loss/corruption/duplication/reordering (transport's choice)
    bursts: int = 0  # loss bursts started
    bytes_received: int = 0
    bytes_sent: int = 0
    delay_total_us: int = 0
    delay_max_us: int = 0

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {k: getattr(self, k) for k in self.__slots__}  # type: ignore[attr-defined]
        d["delay_mean_ms"] = self.delay_total_us / self.delayed * 1e-3 if self.delayed else 0.0
        d["delay_max_ms"] = self.delay_max_us * 1e-3
        del d["delay_total_us"], d["delay_max_us"]
        return d


def _derive_seed(seed: int, *parts: str) -> int:
    h = hashlib.sha256(("/".join([str(int(seed)), *parts])).encode()).digest()
    return int.from_bytes(h[:8], "little")


class _Direction:
    __slots__ = ("rng", "queue", "seq", "last_due", "in_burst", "held", "held_due", "stats")

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)
        self.queue: list[tuple[int, int, bytes]] = []  # heap of (due, push order, data)
        self.seq = 0
        self.last_due = -(1 << 62)
        self.in_burst = False
        self.held: bytes | None = None  # a reordered unit waiting for its successor
        self.held_due = 0
        self.stats = DirectionStatistics()


class LinkFaults:
    """The fault model of one link (see the module docstring). Pure: no clock, no socket, seeded.

    ``directions``: the names of the link's two directions (each has its own
    queue, random stream and counters). ``stream``: the link is a byte stream
    (TCP): an outage holds instead of dropping.
    """

    def __init__(self, config: LinkFaultConfig, seed: int = 0, *, name: str = "link",
                 directions: Sequence[str] = ("a_to_b", "b_to_a"), stream: bool = False,
                 clock_ids: frozenset[int] = VEHICLE_CLOCK_IDS, delay_clock: str = "transport",
                 stall_us: int = STALL_US) -> None:
        if len(set(directions)) != len(directions) or not directions:
            raise ValueError(f"directions: distinct names expected, found {list(directions)!r}")
        self.config, self.name, self.stream, self.clock_ids = config, name, stream, clock_ids
        self.seed = int(seed)
        self._dirs = {d: _Direction(_derive_seed(seed, name, d)) for d in directions}
        q, b = config.loss_fraction, config.burst_length
        if b <= 1.0 or q >= 1.0:
            self._p_stay = self._p_enter = q  # independent losses (or all lost)
        else:
            self._p_stay = 1.0 - 1.0 / b  # a burst goes on: mean length b
            self._p_enter = q * (1.0 - self._p_stay) / (1.0 - q)  # so that the long-run loss is q
        self._delay_us = int(round(config.delay_ms * 1000))
        self._jitter_us = config.jitter_ms * 1000.0
        o = config.outage_s
        self._outage_us = None if o is None else (int(round(o[0] * 1e6)), int(round(o[1] * 1e6)))
        self.vehicle_us: int | None = None  # the newest vehicle time seen in the traffic
        if delay_clock not in ("vehicle", "transport"):
            raise ValueError(f"delay_clock: expected vehicle | transport, found {delay_clock!r}")
        self.delay_clock = delay_clock
        self._stall_us = int(stall_us)
        if stream and delay_clock != "transport":
            raise ValueError("a stream link holds on the transport's clock (its vehicle clock stops while held)")
        self._model_us = 0  # the delay clock (vehicle mode): monotonic, see clock_us
        self._idle_from_us: int | None = None  # transport time from which the clock runs on by itself
        self._hold_until: int | None = None  # stream outage: transport time when the hold ends
        self.outage_started_vehicle_us: int | None = None
        self.outage_ended_vehicle_us: int | None = None
        self._outage_done = False

    @property
    def directions(self) -> tuple[str, ...]:
        return tuple(self._dirs)

    def clock_us(self, now_us: int) -> int:
        """The delay clock at transport time ``now_us``.

        ``transport``: ``now_us`` itself. ``vehicle``: a clock that advances as
        the vehicle time seen in the traffic does; while none comes for
        ``stall_us`` (a paused simulator, a startup gate, no stream yet) it
        moves on with the transport's clock, so held units still leave, and it
        never goes back. Before any vehicle time it stands at 0 and nothing is
        delayed (a stream that starts only once asked for must not wait for
        itself).
        """
        if self.delay_clock == "transport":
            return now_us
        if self._idle_from_us is not None and now_us > self._idle_from_us:
            self._model_us += now_us - self._idle_from_us
            self._idle_from_us = now_us
        return self._model_us

    def _transport_time(self, clock_us: int) -> int:
        """The transport time at which the delay clock reaches ``clock_us`` if no vehicle time comes."""
        if self.delay_clock == "transport":
            return clock_us
        if self._idle_from_us is None:
            return 0
        return self._idle_from_us + max(0, clock_us - self._model_us)

    def in_outage(self) -> bool:
        """Whether the link is in its outage now (vehicle clock; a stream's hold)."""
        if self._outage_us is None or self.vehicle_us is None:
            return False
        if self.stream:
            return self._hold_until is not None
        return self._outage_us[0] <= self.vehicle_us < self._outage_us[1]

    def _update_clock(self, data: bytes, now_us: int) -> None:
        t = vehicle_time_us(data, self.clock_ids)
        if t is not None and (self.vehicle_us is None or t > self.vehicle_us):
            if self.delay_clock == "vehicle":
                self.clock_us(now_us)  # commit the time it ran on by itself
                self._model_us += t if self.vehicle_us is None else t - self.vehicle_us
                self._idle_from_us = now_us + self._stall_us
            self.vehicle_us = t
        if self._outage_us is None or self.vehicle_us is None:
            return
        start, end = self._outage_us
        v = self.vehicle_us
        if self.stream:
            if not self._outage_done and self._hold_until is None and v >= start:
                self._hold_until = now_us + (end - start)
                self.outage_started_vehicle_us = v
        elif self.outage_started_vehicle_us is None and start <= v < end:
            self.outage_started_vehicle_us = v
        elif self.outage_started_vehicle_us is not None and self.outage_ended_vehicle_us is None and v >= end:
            self.outage_ended_vehicle_us = v

    def push(self, data: bytes, now_us: int, direction: str, *, protected: bool = False) -> None:
        """One unit (datagram or frame) from the transport, at ``now_us`` of its clock.

        ``protected``: the unit may be delayed or held, never lost, corrupted, duplicated or reordered.
        """
        d = self._dirs[direction]
        st = d.stats
        st.received += 1
        st.bytes_received += len(data)
        cfg = self.config
        rng = d.rng
        # the same seven draws for every unit (module docstring)
        u_loss, u_corrupt, u_jitter, u_reorder, u_dup = (rng.random(), rng.random(), rng.random(),
                                                         rng.random(), rng.random())
        pos_draw, xor_draw = rng.random(), rng.randrange(1, 256)
        self._update_clock(data, now_us)
        # 1. outage (datagram links drop; a stream's hold is applied with the delay below)
        if not self.stream and self.in_outage():
            st.outage_dropped += 1
            return
        if protected:
            st.protected += 1
        else:
            # 2. loss: the chain moves on at every unit it judges, so a burst is a run of lost units
            lost = u_loss < (self._p_stay if d.in_burst else self._p_enter)
            if lost and not d.in_burst:
                st.bursts += 1
            d.in_burst = lost
            if lost:
                st.dropped += 1
                return
            # 3. corruption
            if u_corrupt < cfg.corrupt_fraction and data:
                b = bytearray(data)
                b[int(pos_draw * len(b))] ^= xor_draw
                data = bytes(b)
                st.corrupted += 1
        # 4. delay, order kept within the direction (on the delay clock; none before it runs)
        clock = self.clock_us(now_us)
        due = clock
        if self.delay_clock == "transport" or self._idle_from_us is not None:
            due += self._delay_us + (int(u_jitter * self._jitter_us) if self._jitter_us > 0 else 0)
        if self._hold_until is not None:
            due = max(due, self._hold_until)
            st.outage_held += 1
        if self.stream:
            due = max(due, d.last_due)  # a stream keeps its order
        d.last_due = due
        if due > clock:
            st.delayed += 1
            st.delay_total_us += due - clock
            st.delay_max_us = max(st.delay_max_us, due - clock)
        duplicate = not protected and u_dup < cfg.duplicate_fraction
        if duplicate:
            st.duplicated += 1
        # 5. reordering: a held unit goes right after this one
        if d.held is not None:
            self._queue(d, due, data)
            if duplicate:
                self._queue(d, due, data)
            self._queue(d, due, d.held)
            d.held = None
            return
        if not protected and u_reorder < cfg.reorder_fraction:
            st.reordered += 1
            d.held = data
            d.held_due = due + REORDER_HOLD_US
            if duplicate:
                self._queue(d, due, data)  # the copy goes on time, the original after the next unit
            return
        self._queue(d, due, data)
        if duplicate:
            self._queue(d, due, data)

    @staticmethod
    def _queue(d: _Direction, due: int, data: bytes) -> None:
        heapq.heappush(d.queue, (due, d.seq, data))  # the push order breaks ties: FIFO at equal times
        d.seq += 1

    def pop_due(self, now_us: int, direction: str) -> list[bytes]:
        """The units of ``direction`` due at ``now_us`` (transport clock), in order."""
        d = self._dirs[direction]
        if self._hold_until is not None and now_us >= self._hold_until:
            self._hold_until = None
            self._outage_done = True
            self.outage_ended_vehicle_us = self.vehicle_us
        out: list[bytes] = []
        q = d.queue
        clock = self.clock_us(now_us)
        while q and q[0][0] <= clock:
            out.append(heapq.heappop(q)[2])
        if d.held is not None and clock >= d.held_due:
            out.append(d.held)
            d.held = None
        if out:
            st = d.stats
            st.sent += len(out)
            st.bytes_sent += sum(len(x) for x in out)
        return out

    def next_due_us(self) -> int | None:
        """Transport time of the next unit due in any direction (None: nothing queued).

        On the vehicle clock: when it would be due if no more vehicle time came
        (traffic may release it sooner; the transport wakes on that anyway).
        """
        t: int | None = None
        for d in self._dirs.values():
            if d.queue:
                t = d.queue[0][0] if t is None else min(t, d.queue[0][0])
            if d.held is not None:
                t = d.held_due if t is None else min(t, d.held_due)
        if t is not None:
            t = self._transport_time(t)
        if self._hold_until is not None:
            t = self._hold_until if t is None else min(t, self._hold_until)
        return t

    def discard(self) -> int:
        """Forget every unit in flight (the transport's connection closed under them); returns how many."""
        n = 0
        for d in self._dirs.values():
            k = len(d.queue) + (d.held is not None)
            d.queue.clear()
            d.held = None
            d.stats.discarded += k
            n += k
        return n

    def queued(self, direction: str | None = None) -> int:
        """Units waiting (in one direction, or all)."""
        ds = [self._dirs[direction]] if direction is not None else list(self._dirs.values())
        return sum(len(d.queue) + (d.held is not None) for d in ds)

    def statistics(self) -> dict[str, Any]:
        """The configuration, the vehicle-clock outage as it happened, and the counters per direction."""
        def s(us: int | None) -> float | None:
            return None if us is None else us * 1e-6

        return {"link": self.name, "seed": self.seed, "stream": self.stream, "delay_clock": self.delay_clock,
                "config": self.config.as_dict(),
                "vehicle_time_s": s(self.vehicle_us),
                "outage": None if self._outage_us is None else {
                    "configured_s": list(self.config.outage_s or ()),
                    "started_vehicle_s": s(self.outage_started_vehicle_us),
                    "ended_vehicle_s": s(self.outage_ended_vehicle_us)},
                "directions": {name: d.stats.as_dict() for name, d in self._dirs.items()}}
