"""DFLS bench wire protocol, version 1: framing, CRC, streaming decoder (no ROS).

This module is the whole contract between the bench electronics (``bench_device``, or one day
the real bench's gateway) and the host driver (``bench_driver``). Layout, rates and the list of
what a real-bench driver author replaces are in docs/bench_protocol.md.

Transport: UDP datagrams on loopback (one frame per datagram), not a serial line through a pty.
Why UDP:

* it is what bench gateways speak (ECU / DAQ boxes on Ethernet), and it crosses network
  namespaces and real hosts unchanged, which the two-host test needs; a pty exists only inside
  one kernel and one mount namespace;
* it never blocks the sender: a lost or late frame shows up as a sequence gap or a watchdog
  trip, which is the failure we have to handle on a real link anyway; a pty's tty layer buffers,
  echoes and applies line discipline unless every termios flag is right (raw mode, no flow
  control) and a full buffer blocks the writer;
* no extra dependency (pyserial) and no device nodes; ``select`` works on the socket.

The framing is nevertheless byte-stream safe (sync word, explicit length, CRC, resync by
scanning), so the same :class:`StreamDecoder` works unchanged on an RS-232/RS-485 line or a TCP
stream: on UDP call :meth:`StreamDecoder.end_of_datagram` after each datagram so that a truncated
datagram is discarded at once instead of waiting for bytes that never come.

Frame (all little-endian, packed, no padding)::

    offset size field
    0      2    sync        0xDF 0x1B
    2      1    version     PROTOCOL_VERSION (2)
    3      1    type        FrameType
    4      2    length      payload length in bytes (must equal the size fixed for ``type``)
    6      4    session     u32 session id (0 in the HELLO / CHALLENGE handshake frames)
    10     4    seq         u32 sequence number, from 0 per session and link direction
    14     8    t_ns        u64 sender CLOCK_MONOTONIC time, ns
    22     n    payload     fixed struct per type (below)
    22+n   16   tag         HMAC-SHA256 over bytes [0, 22+n), truncated to 16 bytes
    38+n   4    crc         CRC-32 over bytes [0, 38+n) (sync .. end of the tag)

The CRC catches transit corruption cheaply (counted as malformed, before any HMAC is computed);
the tag (:mod:`dfls_ros.drivers.link_auth`: session keys, handshake, replay window) is what
makes a frame authentic: anyone can compute a CRC. Both ends validate frames on one path:
:class:`StreamDecoder` with the endpoint's verifier (:mod:`dfls_ros.drivers.link`).

Checksum: CRC-32/ISO-HDLC (the IEEE 802.3 / zlib CRC: poly 0x04C11DB7 reflected, init and
xor-out 0xFFFFFFFF). Chosen over CRC-16/CCITT because for our frame lengths (<= 1712 bits) it has
Hamming distance >= 5 (up to 2974 data bits; CRC-16/CCITT: 4), detects every burst up to 32 bits
and lets only 2^-32 of random corruptions through (CRC-16: 2^-16); it is in the Python standard
library in C (``zlib.crc32``) and in the CRC unit of common bench microcontrollers (e.g. STM32).
UDP's own 16-bit ones'-complement checksum is weaker and optional on loopback, so we do not rely
on it.
"""

from __future__ import annotations

import enum
import math
import struct
import time
import zlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields

from dfls_ros.drivers.link_auth import INSECURE_KEY, TAG_SIZE, compute_tag

PROTOCOL_VERSION = 2
SYNC = b"\xdf\x1b"
HEADER = struct.Struct("<2sBBHIIQ")  # sync, version, type, length, session, seq, t_ns
CRC = struct.Struct("<I")
HEADER_SIZE = HEADER.size  # 22
CRC_SIZE = CRC.size  # 4
U32_MASK = 0xFFFFFFFF
DEFAULT_DEVICE_PORT = 47810
DEFAULT_HOST_PORT = 47811


class FrameType(enum.IntEnum):
    """Frame types; device->host < 0x10 <= host->device."""

    TELEMETRY = 0x01  # device -> host, fixed rate
    DIAG = 0x02  # device -> host, 1 Hz, supervisor and link counters
    ACK = 0x03  # device -> host, answer to one request frame
    CHALLENGE = 0x04  # device -> host, handshake: answer to HELLO (session 0)
    SETPOINT = 0x10  # host -> device, actuator set-point
    ARM = 0x11  # host -> device requests (empty payload, answered by ACK)
    DISARM = 0x12
    ESTOP = 0x13
    CLEAR = 0x14  # clear a latched e-stop or fault (-> DISARMED)
    HELLO = 0x20  # host -> device, handshake: open a session (session 0)
    CONFIRM = 0x21  # host -> device, first frame of a new session (empty payload)


REQUEST_TYPES = frozenset({FrameType.ARM, FrameType.DISARM, FrameType.ESTOP, FrameType.CLEAR})
HANDSHAKE_TYPES = frozenset({FrameType.HELLO, FrameType.CHALLENGE})  # session 0, long-term key


class DeviceState(enum.IntEnum):
    """Safety supervisor state as carried in ACK/DIAG frames."""

    DISARMED = 0
    ARMED = 1
    ESTOP = 2  # latched until CLEAR
    FAULT = 3  # tripped (over-speed, lambda, invalid sensor), latched until CLEAR


class TripReason(enum.IntEnum):
    """Why the supervisor last left ARMED (or refused something)."""

    NONE = 0
    COMMAND_TIMEOUT = 1  # command watchdog
    OVERSPEED = 2
    LAMBDA_RANGE = 3
    SENSOR_INVALID = 4  # NaN/inf or stale measurement
    ESTOP_REQUEST = 5
    DISARM_REQUEST = 6
    CHECKS_FAILED = 7  # arm refused: a pre-arm check did not pass
    LATCHED = 8  # arm refused: e-stop / fault still latched
    CONDITION_PRESENT = 9  # clear refused: trip condition still present
    NOT_AUTHENTICATED = 10  # refused: the session is not authenticated (no key, monitor only)


class Status(enum.IntFlag):
    """Telemetry status bits (u32)."""

    ARMED = 1 << 0
    ESTOP = 1 << 1
    FAULT = 1 << 2
    SAFE_OUTPUT = 1 << 3  # the actuators are held at the safe set-point
    CMD_STALE = 1 << 4  # no valid command within the command timeout
    CLAMPED = 1 << 5  # last command was clamped to the range limits
    RATE_LIMITED = 1 << 6  # output is being slewed by the rate limits
    OVERSPEED = 1 << 7  # over-speed condition present now
    LAMBDA_RANGE = 1 << 8  # lambda outside its trip range now
    SENSOR_INVALID = 1 << 9  # a measurement is NaN/inf
    OVERRUN = 1 << 10  # device loop missed a period since the last telemetry frame
    LINK_REJECT = 1 << 11  # the link rejected a frame (tag, replay, session) since the last one


@dataclass(frozen=True)
class Telemetry:
    """TELEMETRY payload, SI units (struct ``<7dI``, 60 bytes)."""

    engine_speed: float  # rad/s, crankshaft
    engine_torque: float  # N.m, brake torque Q_eng, eq. (2)
    lambda_: float  # -, normalised AFR, eq. (3)
    thrust: float  # N, force meter
    manifold_pressure: float  # Pa, absolute
    throttle: float  # -, actual throttle fraction 0..1 (TPS/100)
    fuel_flow: float  # kg/s, actual fuel injection
    status: int  # Status bits

    STRUCT = struct.Struct("<7dI")

    def pack(self) -> bytes:
        return self.STRUCT.pack(self.engine_speed, self.engine_torque, self.lambda_, self.thrust,
                                self.manifold_pressure, self.throttle, self.fuel_flow,
                                int(self.status) & U32_MASK)

    @classmethod
    def unpack(cls, data: bytes) -> Telemetry:
        return cls(*cls.STRUCT.unpack(data))


@dataclass(frozen=True)
class Setpoint:
    """SETPOINT payload (struct ``<2d``, 16 bytes)."""

    throttle: float  # -, throttle fraction 0..1 (TPS/100)
    fuel_flow: float  # kg/s

    STRUCT = struct.Struct("<2d")

    def pack(self) -> bytes:
        return self.STRUCT.pack(self.throttle, self.fuel_flow)

    @classmethod
    def unpack(cls, data: bytes) -> Setpoint:
        return cls(*cls.STRUCT.unpack(data))

    def is_finite(self) -> bool:
        return math.isfinite(self.throttle) and math.isfinite(self.fuel_flow)


@dataclass(frozen=True)
class Ack:
    """ACK payload (struct ``<IBBHI``, 12 bytes): answer to the request frame ``acked_seq``."""

    acked_seq: int  # seq of the request frame answered
    request: int  # FrameType of that request
    accepted: bool
    reason: int  # TripReason explaining a refusal (NONE if accepted)
    state: int  # DeviceState after handling the request

    STRUCT = struct.Struct("<IBBHI")

    def pack(self) -> bytes:
        return self.STRUCT.pack(self.acked_seq & U32_MASK, int(self.request),
                                1 if self.accepted else 0, int(self.reason), int(self.state))

    @classmethod
    def unpack(cls, data: bytes) -> Ack:
        seq, req, acc, reason, state = cls.STRUCT.unpack(data)
        return cls(seq, req, bool(acc), reason, state)


#: DIAG counters, in wire order (u32 each, wrapping).
DIAG_COUNTERS: tuple[str, ...] = (
    "rx_frames", "crc_errors", "bad_version", "bad_length", "unknown_type", "resyncs",
    "garbage_bytes", "truncated", "seq_gaps", "frames_lost", "stale_frames", "seq_resets",
    "commands_accepted", "commands_rejected", "commands_ignored", "commands_clamped",
    "rate_limited", "watchdog_trips", "overspeed_trips", "lambda_trips", "sensor_trips",
    "estops", "arms", "arms_refused", "overruns", "tx_frames", "disarms", "clears",
    "clears_refused", "measurements_invalid", "plant_errors", "tx_errors",
    "foreign_datagrams",
    # link security (protocol v2): rejection classes, then sessions
    "bad_tag", "unknown_key", "no_session", "old_session", "replayed", "beyond_window",
    "bad_handshake", "late_frames", "late_dropped", "unauthenticated_commands", "handshakes",
    "sessions", "tx_no_session", "key_reloads", "key_reload_errors",
)


@dataclass(frozen=True)
class Diag:
    """DIAG payload: state u8, last_trip u8, reserved u16, then ``DIAG_COUNTERS`` as u32."""

    state: int
    last_trip: int
    counters: dict[str, int] = field(default_factory=dict)

    STRUCT = struct.Struct("<BBH" + "I" * len(DIAG_COUNTERS))

    def pack(self) -> bytes:
        vals = [int(self.counters.get(k, 0)) & U32_MASK for k in DIAG_COUNTERS]
        return self.STRUCT.pack(int(self.state), int(self.last_trip), 0, *vals)

    @classmethod
    def unpack(cls, data: bytes) -> Diag:
        state, trip, _res, *vals = cls.STRUCT.unpack(data)
        return cls(state, trip, dict(zip(DIAG_COUNTERS, vals, strict=True)))


@dataclass(frozen=True)
class Hello:
    """HELLO payload (struct ``<B3x16s``, 20 bytes): the key id and the host's nonce."""

    key_id: int
    nonce_h: bytes

    STRUCT = struct.Struct("<B3x16s")

    def pack(self) -> bytes:
        return self.STRUCT.pack(self.key_id, self.nonce_h)

    @classmethod
    def unpack(cls, data: bytes) -> Hello:
        return cls(*cls.STRUCT.unpack(data))


@dataclass(frozen=True)
class Challenge:
    """CHALLENGE payload (struct ``<B3x16s16s``, 36 bytes): key id, the host's nonce echoed,
    the device's nonce."""

    key_id: int
    nonce_h: bytes
    nonce_d: bytes

    STRUCT = struct.Struct("<B3x16s16s")

    def pack(self) -> bytes:
        return self.STRUCT.pack(self.key_id, self.nonce_h, self.nonce_d)

    @classmethod
    def unpack(cls, data: bytes) -> Challenge:
        return cls(*cls.STRUCT.unpack(data))


class Empty:
    """Payload of the request frames and CONFIRM (length 0)."""

    STRUCT = struct.Struct("")

    def pack(self) -> bytes:
        return b""

    @classmethod
    def unpack(cls, data: bytes) -> Empty:
        return EMPTY

    def __repr__(self) -> str:
        return "Empty()"


EMPTY = Empty()
Payload = Telemetry | Setpoint | Ack | Diag | Hello | Challenge | Empty

PAYLOAD_CLASS: dict[FrameType, type] = {
    FrameType.TELEMETRY: Telemetry,
    FrameType.DIAG: Diag,
    FrameType.ACK: Ack,
    FrameType.CHALLENGE: Challenge,
    FrameType.SETPOINT: Setpoint,
    FrameType.ARM: Empty,
    FrameType.DISARM: Empty,
    FrameType.ESTOP: Empty,
    FrameType.CLEAR: Empty,
    FrameType.HELLO: Hello,
    FrameType.CONFIRM: Empty,
}
PAYLOAD_SIZE: dict[int, int] = {int(t): c.STRUCT.size for t, c in PAYLOAD_CLASS.items()}
TRAILER_SIZE = TAG_SIZE + CRC_SIZE  # 20
MAX_FRAME_SIZE = HEADER_SIZE + max(PAYLOAD_SIZE.values()) + TRAILER_SIZE


def frame_size(ftype: FrameType) -> int:
    """Total bytes of a frame of ``ftype`` on the wire."""
    return HEADER_SIZE + PAYLOAD_SIZE[int(ftype)] + TRAILER_SIZE


@dataclass(frozen=True)
class Frame:
    """A decoded frame: CRC-checked, and verified (tag, session, window) if the decoder has a
    verifier."""

    type: FrameType
    seq: int
    t_ns: int  # sender CLOCK_MONOTONIC, ns
    payload: Payload
    lost_before: int = 0  # frames missing in the sequence just before this one
    version: int = PROTOCOL_VERSION
    session: int = 0
    late: bool = False  # older than a frame already accepted (reordered, inside the window)


def encode_frame(ftype: FrameType, seq: int, t_ns: int, payload: Payload | None = None,
                 version: int = PROTOCOL_VERSION, *, session: int = 0,
                 key: bytes = INSECURE_KEY) -> bytes:
    """Serialise one frame (header + payload + tag under ``key`` + CRC-32)."""
    ftype = FrameType(ftype)
    cls = PAYLOAD_CLASS[ftype]
    if payload is None:
        payload = EMPTY
    if not isinstance(payload, cls):
        raise TypeError(f"{ftype.name} frame needs a {cls.__name__} payload, got {payload!r}")
    body = payload.pack()
    head = HEADER.pack(SYNC, version & 0xFF, int(ftype), len(body), session & U32_MASK,
                       seq & U32_MASK, int(t_ns) & 0xFFFFFFFFFFFFFFFF)
    data = head + body
    data += compute_tag(key, data)
    return data + CRC.pack(zlib.crc32(data) & U32_MASK)


class FrameEncoder:
    """Stamps frames of one link direction with a running sequence number and monotonic time
    (one session and key; the link endpoints of :mod:`dfls_ros.drivers.link` keep one per
    session)."""

    def __init__(self, clock_ns: Callable[[], int] = time.monotonic_ns, first_seq: int = 0,
                 session: int = 0, key: bytes = INSECURE_KEY):
        self._clock_ns = clock_ns
        self._seq = first_seq & U32_MASK
        self.session = session
        self.key = key
        self.frames_sent = 0

    @property
    def next_seq(self) -> int:
        return self._seq

    def encode(self, ftype: FrameType, payload: Payload | None = None) -> tuple[int, bytes]:
        """Return (seq used, frame bytes); the sequence advances by one."""
        seq = self._seq
        data = encode_frame(ftype, seq, self._clock_ns(), payload, session=self.session,
                            key=self.key)
        self._seq = (seq + 1) & U32_MASK
        self.frames_sent += 1
        return seq, data


@dataclass
class DecoderStats:
    """Counters of a :class:`StreamDecoder` (monotonic, never reset by errors)."""

    rx_bytes: int = 0
    rx_frames: int = 0  # valid frames delivered
    crc_errors: int = 0
    bad_version: int = 0
    bad_length: int = 0  # length field does not match the frame type
    unknown_type: int = 0
    resyncs: int = 0  # times garbage was skipped to find the next sync word
    garbage_bytes: int = 0
    truncated: int = 0  # partial frames discarded at the end of a datagram
    seq_gaps: int = 0  # gap events
    frames_lost: int = 0  # total missing sequence numbers
    stale_frames: int = 0  # (no verifier) duplicate / reordered frames dropped
    seq_resets: int = 0  # (no verifier) sender restarted its sequence or session
    # with a verifier (link security): the rejection classes, then late accepted frames
    bad_tag: int = 0  # tag does not verify (wrong key, forged, tampered with a valid CRC)
    unknown_key: int = 0  # handshake names a key id this end does not hold
    no_session: int = 0  # session frame while no session is established (session 0)
    old_session: int = 0  # frame of another (previous or unknown) session
    replayed: int = 0  # sequence number already accepted (duplicate or replay)
    beyond_window: int = 0  # older than the replay window
    bad_handshake: int = 0  # handshake frame that does not answer ours / wrong session field
    late_frames: int = 0  # accepted out of order (inside the window)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class StreamDecoder:
    """Incremental decoder for one link direction: bytes in, valid frames out.

    Never raises on input. Scans for the sync word, checks version, type and length before
    waiting for the rest of the frame (so a corrupt length cannot stall it), checks the CRC and
    on any failure drops one byte and rescans (so a real frame starting inside a corrupt one is
    still found).

    With a ``verifier`` (the link endpoints; :mod:`dfls_ros.drivers.link`) every CRC-valid
    frame is then handed to ``verifier(type, session, seq, signed, tag, body)``, which checks
    the session, the HMAC tag and the replay window and returns either the name of a
    rejection counter (the frame is dropped and counted) or ``(frames lost before it, late)``.

    Without a verifier (observers: sniffers, the fault proxy, tests) tags are not checked and
    sequence numbers are tracked per session: a forward jump counts a gap and the missing
    frames; a duplicate or a reordered older frame (back by at most ``reorder_window`` and not
    newer in sender time) is dropped as stale; any other backward jump or a new session id is
    a sender restart (accepted).
    """

    def __init__(self, accept_types: Iterable[FrameType] | None = None,
                 reorder_window: int = 64,
                 verifier: Callable[..., str | tuple[int, bool]] | None = None):
        self.stats = DecoderStats()
        self._verifier = verifier
        self._last_session = 0
        self._buf = bytearray()
        self._accept = None if accept_types is None else frozenset(int(t) for t in accept_types)
        self._window = int(reorder_window)
        self._last_seq: int | None = None
        self._last_t_ns = 0

    def reset_sequence(self) -> None:
        """Forget the sequence history (e.g. after reconnecting)."""
        self._last_session = 0
        self._last_seq = None
        self._last_t_ns = 0

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def end_of_datagram(self) -> None:
        """Discard a partial frame left over at the end of a datagram (datagram transports)."""
        if self._buf:
            if self._buf.startswith(SYNC):
                self.stats.truncated += 1
            else:
                self.stats.garbage_bytes += len(self._buf)
                self.stats.resyncs += 1
            self._buf.clear()

    def feed_datagram(self, data: bytes) -> list[Frame]:
        """Decode one whole datagram (``feed`` + ``end_of_datagram``)."""
        frames = self.feed(data)
        self.end_of_datagram()
        return frames

    def feed(self, data: bytes) -> list[Frame]:
        """Append bytes and return every complete valid frame found, in order."""
        st = self.stats
        st.rx_bytes += len(data)
        buf = self._buf
        buf += data
        out: list[Frame] = []
        while buf:
            idx = buf.find(SYNC)
            if idx < 0:
                # keep a trailing first sync byte: it may be the start of the next frame
                keep = 1 if buf[-1] == SYNC[0] else 0
                n = len(buf) - keep
                if n:
                    st.garbage_bytes += n
                    st.resyncs += 1
                    del buf[:n]
                break
            if idx:
                st.garbage_bytes += idx
                st.resyncs += 1
                del buf[:idx]
            if len(buf) < HEADER_SIZE:
                break
            _sync, version, ftype, length, session, seq, t_ns = HEADER.unpack_from(buf, 0)
            if version != PROTOCOL_VERSION:
                st.bad_version += 1
                del buf[:1]
                continue
            expected = PAYLOAD_SIZE.get(ftype)
            if expected is None or (self._accept is not None and ftype not in self._accept):
                st.unknown_type += 1
                del buf[:1]
                continue
            if length != expected:
                st.bad_length += 1
                del buf[:1]
                continue
            end = HEADER_SIZE + length
            signed_end = end + TAG_SIZE
            total = signed_end + CRC_SIZE
            if len(buf) < total:
                break
            (crc,) = CRC.unpack_from(buf, signed_end)
            if zlib.crc32(memoryview(buf)[:signed_end]) & U32_MASK != crc:
                st.crc_errors += 1
                del buf[:1]
                continue
            ft = FrameType(ftype)
            body = bytes(buf[HEADER_SIZE:end])
            late = False
            if self._verifier is not None:
                verdict = self._verifier(ft, session, seq, bytes(buf[:end]),
                                         bytes(buf[end:signed_end]), body)
                del buf[:total]  # a well-formed frame (valid CRC): skip it whole
                if isinstance(verdict, str):
                    setattr(st, verdict, getattr(st, verdict) + 1)
                    continue
                lost, late = verdict
                if lost:
                    st.seq_gaps += 1
                    st.frames_lost += lost
                if late:
                    st.late_frames += 1
            else:
                del buf[:total]
                lost = self._track(session, seq, t_ns)
                if lost < 0:
                    continue
            payload = PAYLOAD_CLASS[ft].unpack(body)
            st.rx_frames += 1
            out.append(Frame(ft, seq, t_ns, payload, lost, version, session, late))
        return out

    def _track(self, session: int, seq: int, t_ns: int) -> int:
        """Update the sequence state; return frames lost before ``seq``, or -1 to drop it."""
        st = self.stats
        if session != self._last_session:
            if self._last_seq is not None:
                st.seq_resets += 1
            self._last_session = session
            self._last_seq, self._last_t_ns = seq, t_ns
            return 0
        last = self._last_seq
        if last is None:
            self._last_seq, self._last_t_ns = seq, t_ns
            return 0
        diff = (seq - last) & U32_MASK
        if diff == 0 or (diff >= 1 << 31 and (1 << 32) - diff <= self._window
                         and t_ns <= self._last_t_ns):
            st.stale_frames += 1
            return -1
        lost = 0
        if diff < 1 << 31:
            lost = diff - 1
            if lost:
                st.seq_gaps += 1
                st.frames_lost += lost
        else:
            st.seq_resets += 1
        self._last_seq, self._last_t_ns = seq, t_ns
        return lost
