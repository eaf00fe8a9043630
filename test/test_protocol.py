"""Wire protocol v2 framing: layout, tag + CRC, decoder errors, sequence tracking (observer
mode, no verifier), resync, seeded fuzz. Authentication: test_link_security.py."""

from __future__ import annotations

import math
import random
import struct
import zlib

import pytest

from dfls_ros.drivers import protocol as p

FT = p.FrameType
TELEM = p.Telemetry(612.5, 41.25, 0.82, 784.5, 65000.0, 0.355, 0.0031, int(p.Status.ARMED))
SETP = p.Setpoint(0.42, 0.0033)


def frames_of_every_type(seq0: int = 0) -> list[tuple[FT, object]]:
    diag = p.Diag(1, 2, {k: i * 3 for i, k in enumerate(p.DIAG_COUNTERS)})
    ack = p.Ack(17, int(FT.ARM), True, 0, int(p.DeviceState.ARMED))
    return [(FT.TELEMETRY, TELEM), (FT.SETPOINT, SETP), (FT.DIAG, diag), (FT.ACK, ack),
            (FT.ARM, p.EMPTY), (FT.DISARM, p.EMPTY), (FT.ESTOP, p.EMPTY), (FT.CLEAR, p.EMPTY),
            (FT.HELLO, p.Hello(1, bytes(range(16)))),
            (FT.CHALLENGE, p.Challenge(2, bytes(16), bytes(range(16, 32)))),
            (FT.CONFIRM, p.EMPTY)]


def test_crc_is_crc32_iso_hdlc():
    # the standard check value of CRC-32/ISO-HDLC (zlib, IEEE 802.3)
    assert zlib.crc32(b"123456789") == 0xCBF43926


def test_layout_and_sizes():
    import hmac

    key = bytes(range(32))
    data = p.encode_frame(FT.SETPOINT, 0x01020304, 0x1122334455667788, SETP,
                          session=0xA1B2C3D4, key=key)
    assert p.HEADER_SIZE == 22 and p.CRC_SIZE == 4 and p.TRAILER_SIZE == 20
    assert len(data) == 22 + 16 + 16 + 4 == p.frame_size(FT.SETPOINT)
    assert data[0:2] == b"\xdf\x1b"
    assert data[2] == p.PROTOCOL_VERSION == 2
    assert data[3] == FT.SETPOINT == 0x10
    assert struct.unpack_from("<H", data, 4)[0] == 16
    assert struct.unpack_from("<I", data, 6)[0] == 0xA1B2C3D4
    assert struct.unpack_from("<I", data, 10)[0] == 0x01020304
    assert struct.unpack_from("<Q", data, 14)[0] == 0x1122334455667788
    assert struct.unpack_from("<2d", data, 22) == (0.42, 0.0033)
    # tag: HMAC-SHA256 over header + payload, first 16 bytes (computed here independently)
    assert data[38:54] == hmac.new(key, data[:38], "sha256").digest()[:16]
    assert struct.unpack_from("<I", data, 54)[0] == zlib.crc32(data[:54])
    assert p.frame_size(FT.TELEMETRY) == 22 + 60 + 20
    assert p.PAYLOAD_SIZE[FT.TELEMETRY] == 60 and p.PAYLOAD_SIZE[FT.ARM] == 0
    assert p.PAYLOAD_SIZE[FT.HELLO] == 20 and p.PAYLOAD_SIZE[FT.CHALLENGE] == 36
    assert p.MAX_FRAME_SIZE == max(p.frame_size(t) for t in FT)


@pytest.mark.parametrize("ftype,payload", frames_of_every_type())
def test_round_trip_every_type(ftype, payload):
    enc = p.FrameEncoder(clock_ns=lambda: 123456789, first_seq=41)
    seq, data = enc.encode(ftype, payload)
    assert seq == 41 and enc.next_seq == 42
    dec = p.StreamDecoder()
    (frame,) = dec.feed_datagram(data)
    assert frame.type == ftype and frame.seq == 41 and frame.t_ns == 123456789
    assert frame.payload == payload
    assert dec.stats.rx_frames == 1 and dec.stats.crc_errors == 0


def test_encode_rejects_wrong_payload():
    with pytest.raises(TypeError):
        p.encode_frame(FT.SETPOINT, 0, 0, TELEM)
    with pytest.raises(TypeError):
        p.encode_frame(FT.TELEMETRY, 0, 0, None)


def test_nan_payload_survives_framing_but_is_flagged():
    # the protocol carries IEEE doubles verbatim; judging them is the supervisor's job
    data = p.encode_frame(FT.SETPOINT, 0, 0, p.Setpoint(math.nan, math.inf))
    (f,) = p.StreamDecoder().feed(data)
    assert not f.payload.is_finite()


def test_bad_crc_rejected():
    data = bytearray(p.encode_frame(FT.SETPOINT, 0, 0, SETP))
    data[-1] ^= 0x01
    dec = p.StreamDecoder()
    assert dec.feed_datagram(bytes(data)) == []
    assert dec.stats.crc_errors == 1
    data = bytearray(p.encode_frame(FT.SETPOINT, 0, 0, SETP))
    data[24] ^= 0x80  # payload bit
    assert dec.feed_datagram(bytes(data)) == []
    assert dec.stats.crc_errors == 2 and dec.stats.rx_frames == 0


def test_unknown_version_rejected():
    dec = p.StreamDecoder()
    for version in (1, 3):  # v1 (unauthenticated) frames are refused too
        data = p.encode_frame(FT.SETPOINT, 0, 0, SETP, version=version)
        assert dec.feed_datagram(data) == []
    assert dec.stats.bad_version == 2


def test_wrong_length_and_unknown_type_rejected():
    good = p.encode_frame(FT.SETPOINT, 0, 0, SETP)
    body = good[:4] + struct.pack("<H", 15) + good[6:-5]  # claims 15 bytes
    bad_len = body + struct.pack("<I", zlib.crc32(body))
    dec = p.StreamDecoder()
    assert dec.feed_datagram(bad_len) == []
    assert dec.stats.bad_length == 1
    body = good[:3] + b"\x7f" + good[4:-4]
    bad_type = body + struct.pack("<I", zlib.crc32(body))
    assert dec.feed_datagram(bad_type) == []
    assert dec.stats.unknown_type == 1
    # accept_types: a device refuses frames a device never receives
    dev = p.StreamDecoder(accept_types=[FT.SETPOINT, FT.ARM])
    assert dev.feed_datagram(p.encode_frame(FT.TELEMETRY, 0, 0, TELEM)) == []
    assert dev.stats.unknown_type == 1
    assert len(dev.feed_datagram(good)) == 1


def test_sequence_gap_duplicate_reorder_restart_wrap():
    dec = p.StreamDecoder(reorder_window=8)

    def send(seq, t):
        return dec.feed(p.encode_frame(FT.SETPOINT, seq, t, SETP))

    assert [f.seq for f in send(0, 100)] == [0]
    assert [f.seq for f in send(1, 200)] == [1]
    (f,) = send(5, 300)
    assert f.lost_before == 3
    assert dec.stats.seq_gaps == 1 and dec.stats.frames_lost == 3
    assert send(5, 300) == []  # duplicate
    assert send(3, 250) == []  # late, reordered
    assert dec.stats.stale_frames == 2
    (f,) = send(2, 400)  # sender restarted (newer time, lower seq)
    assert f.lost_before == 0 and dec.stats.seq_resets == 1
    (f,) = send(1000, 500)
    assert f.lost_before == 997
    assert send(7, 450) != []  # far backwards: a restart even with older time
    assert dec.stats.seq_resets == 2
    dec.reset_sequence()
    assert [f.seq for f in send(p.U32_MASK, 600)] == [p.U32_MASK]
    (f,) = send(0, 700)  # wrap-around is not a gap
    assert f.lost_before == 0 and dec.stats.seq_gaps == 2


def test_resync_after_garbage_and_split_frames():
    rng = random.Random(7)
    enc = p.FrameEncoder(clock_ns=lambda: 5)
    frames = [enc.encode(FT.SETPOINT, p.Setpoint(0.1 + i / 100, 0.002))[1] for i in range(20)]
    garbage = [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40))) for _ in frames]
    garbage[3] = b"\xdf\x1b\x02\x10\x10\x00"  # a fake header in the garbage
    garbage[4] = b"\xdf" * 5
    garbage[5] = b"\xdf\x1b" + frames[0][2:30]  # a truncated copy of a frame
    stream = b"".join(g + f for g, f in zip(garbage, frames, strict=True))
    # fed one byte at a time (serial-line style)
    dec = p.StreamDecoder()
    out = []
    for i in range(len(stream)):
        out += dec.feed(stream[i:i + 1])
    assert [f.seq for f in out] == list(range(20))
    assert dec.stats.resyncs >= 15 and dec.stats.garbage_bytes > 0
    # fed in random chunks
    dec = p.StreamDecoder()
    out, i = [], 0
    while i < len(stream):
        n = rng.randrange(1, 100)
        out += dec.feed(stream[i:i + n])
        i += n
    assert [f.payload.throttle for f in out] == [0.1 + i / 100 for i in range(20)]


def test_truncated_datagram_discarded_next_datagram_decoded():
    dec = p.StreamDecoder()
    a = p.encode_frame(FT.SETPOINT, 0, 1, SETP)
    b = p.encode_frame(FT.SETPOINT, 1, 2, p.Setpoint(0.5, 0.004))
    assert dec.feed_datagram(a[:25]) == []
    assert dec.stats.truncated == 1 and dec.buffered == 0
    (f,) = dec.feed_datagram(b)
    assert f.payload.throttle == 0.5


def test_stream_truncated_frame_followed_by_valid_frame():
    dec = p.StreamDecoder()
    a = p.encode_frame(FT.TELEMETRY, 0, 1, TELEM)
    b = p.encode_frame(FT.SETPOINT, 1, 2, SETP)
    c = p.encode_frame(FT.SETPOINT, 2, 3, SETP)
    # stream transport, no datagram boundary: the cut frame claims 102 bytes, so the decoder
    # must see 102 before it can reject it; then it rescans and finds both following frames
    assert dec.feed(a[:40] + b) == []
    out = dec.feed(c)
    assert [f.seq for f in out] == [1, 2]
    assert dec.stats.crc_errors == 1
    # an idle line (inter-byte timeout) flushes a partial frame instead
    dec2 = p.StreamDecoder()
    assert dec2.feed(a[:40]) == []
    dec2.end_of_datagram()
    assert [f.seq for f in dec2.feed(b)] == [1]


# ---------------------------------------------------------------------------- fuzz
def _valid_stream(rng: random.Random, n: int) -> list[bytes]:
    enc = p.FrameEncoder(clock_ns=lambda: rng.randrange(1 << 40))
    out = []
    for _ in range(n):
        ftype, payload = rng.choice(frames_of_every_type())
        out.append(enc.encode(ftype, payload)[1])
    return out


def test_fuzz_random_bytes_never_crash_never_frame():
    rng = random.Random(1234)
    dec = p.StreamDecoder()
    n_frames = 0
    for _ in range(3000):
        blob = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 200)))
        if rng.random() < 0.3:  # sprinkle sync words and valid-looking headers
            blob = b"\xdf\x1b\x02" + bytes([rng.choice(list(p.FrameType))]) + blob
        if rng.random() < 0.5:
            n_frames += len(dec.feed_datagram(blob))
        else:
            n_frames += len(dec.feed(blob))
        assert dec.buffered <= p.MAX_FRAME_SIZE
    assert n_frames == 0
    assert dec.stats.rx_frames == 0


def test_fuzz_truncated_frames_never_yield():
    rng = random.Random(99)
    dec = p.StreamDecoder()
    for data in _valid_stream(rng, 500):
        for cut in sorted(rng.sample(range(len(data)), min(6, len(data)))):
            assert dec.feed_datagram(data[:cut]) == []
    assert dec.stats.rx_frames == 0


@pytest.mark.parametrize("max_flips", [1, 3, 4])
def test_fuzz_bit_flips_detected(max_flips):
    # CRC-32 has Hamming distance >= 5 at these lengths: every 1..4-bit error is detected
    rng = random.Random(2024 + max_flips)
    dec = p.StreamDecoder()
    for data in _valid_stream(rng, 2000):
        bad = bytearray(data)
        for bit in rng.sample(range(8 * len(bad)), rng.randint(1, max_flips)):
            bad[bit // 8] ^= 1 << (bit % 8)
        assert dec.feed_datagram(bytes(bad)) == []
        dec.reset_sequence()
    assert dec.stats.rx_frames == 0


def test_fuzz_mixed_stream_yields_exactly_the_valid_frames():
    """Valid frames interleaved with corrupt copies, truncations and garbage, fed as a byte
    stream in random chunks: exactly the valid frames come out, in order; nothing else."""
    rng = random.Random(31337)
    enc = p.FrameEncoder(clock_ns=lambda: 1)
    stream = bytearray()
    expected = []
    for _ in range(3000):
        sp = p.Setpoint(rng.random(), rng.random() * 0.01)
        seq, good = enc.encode(FT.SETPOINT, sp)
        kind = rng.randrange(4)
        if kind == 0:  # corrupt copy (bit flips), sent instead of the frame
            bad = bytearray(good)
            for bit in rng.sample(range(8 * len(bad)), rng.randint(1, 16)):
                bad[bit // 8] ^= 1 << (bit % 8)
            stream += bad
        elif kind == 1:  # truncated
            stream += good[: rng.randrange(1, len(good))]
        else:
            stream += good
            expected.append((seq, sp))
        if rng.random() < 0.3:
            stream += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 30)))
    dec = p.StreamDecoder()
    got = []
    i = 0
    while i < len(stream):
        n = rng.randrange(1, 300)
        got += dec.feed(bytes(stream[i:i + n]))
        i += n
    assert [(f.seq, f.payload) for f in got] == expected
    assert all(f.type == FT.SETPOINT for f in got)
    st = dec.stats
    assert st.seq_gaps > 0
    assert st.frames_lost == got[-1].seq - got[0].seq + 1 - len(got)
