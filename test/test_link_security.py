"""Bench link security, in-process (fast): key file rules, handshake, forged / replayed /
old-session / tampered frames rejected and counted by class, the replay window, key rotation
with two valid keys, unauthenticated sessions refused, and the device (BenchDevice with the
real SafetySupervisor) never acting on a rejected frame. Real processes: test_link_proxy.py,
test_bench_device_driver.py."""

from __future__ import annotations

import os
import queue
import random
import socket
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from dfls_ros.drivers import protocol as p
from dfls_ros.drivers.link import DeviceEndpoint, HostEndpoint
from dfls_ros.drivers.link_auth import (
    KeyFileError,
    KeyRing,
    ReplayWindow,
    write_key_file,
)
from dfls_ros.drivers.protocol import DeviceState, FrameType

FT = FrameType
K1, K2 = bytes(range(32)), bytes(range(100, 132))


def _nonces(seed: int):
    rng = random.Random(seed)
    return lambda n: bytes(rng.randrange(256) for _ in range(n))


class Clock:
    def __init__(self) -> None:
        self.t = 1_000_000_000

    def __call__(self) -> int:
        self.t += 1_000_000
        return self.t


def pair(dev_ring=None, host_ring=None, insecure=False, seed=0):
    clk = Clock()
    dev = DeviceEndpoint(dev_ring if dev_ring is not None else KeyRing({1: K1}, 1),
                         insecure_loopback=insecure, clock_ns=clk, nonce=_nonces(seed))
    host = HostEndpoint(host_ring if host_ring is not None else KeyRing({1: K1}, 1),
                        clock_ns=clk, nonce=_nonces(seed + 1))
    return dev, host


def handshake(dev: DeviceEndpoint, host: HostEndpoint) -> None:
    (hello,) = dev.decoder.feed_datagram(host.hello())
    (ch,) = host.decoder.feed_datagram(dev.answer_hello(hello.payload))
    (conf,) = dev.decoder.feed_datagram(host.accept_challenge(ch.payload))
    assert conf.type == FT.CONFIRM and dev.session.sid == host.session.sid


def sp(host: HostEndpoint, thr: float = 0.3) -> bytes:
    return host.encode(FT.SETPOINT, p.Setpoint(thr, 0.002))[1]


def recrc(frame: bytearray) -> bytes:
    """Fix the CRC after tampering: what an attacker does (the CRC is no protection)."""
    frame[-4:] = zlib.crc32(bytes(frame[:-4])).to_bytes(4, "little")
    return bytes(frame)


# ---------------------------------------------------------------------------- key file
def test_key_file_rules(tmp_path: Path):
    f = write_key_file(tmp_path / "k", {3: K1, 1: K2})
    assert (f.stat().st_mode & 0o777) == 0o600
    ring = KeyRing.load(f)
    assert ring.keys == {3: K1, 1: K2} and ring.active == 3 and ring.authenticated
    os.chmod(f, 0o640)
    with pytest.raises(KeyFileError, match="accessible by group/others.*chmod 600"):
        KeyRing.load(f)
    os.chmod(f, 0o604)
    with pytest.raises(KeyFileError, match="group/others"):
        KeyRing.load(f)
    bad = {"0 " + K1.hex(): "key id must be 1..255", "1 abcd": "too short",
           "1 zz": "hexadecimal", f"1 {K1.hex()}\n1 {K2.hex()}": "listed twice",
           "# nothing\n": "no key", f"1 {K1.hex()} extra": "expected"}
    for text, msg in bad.items():
        g = tmp_path / "bad"
        g.write_text(text + "\n")
        os.chmod(g, 0o600)
        with pytest.raises(KeyFileError, match=msg):
            KeyRing.load(g)
    with pytest.raises(KeyFileError, match="No such file"):
        KeyRing.load(tmp_path / "missing")


# ---------------------------------------------------------------------------- handshake
def test_handshake_both_nonces_and_replayed_handshake_frames():
    dev, host = pair()
    hello_bytes = host.hello()
    (hello,) = dev.decoder.feed_datagram(hello_bytes)
    ch_bytes = dev.answer_hello(hello.payload)
    (ch,) = host.decoder.feed_datagram(ch_bytes)
    assert ch.payload.nonce_h == hello.payload.nonce_h  # the host's nonce echoed
    conf = host.accept_challenge(ch.payload)
    assert dev.session is None  # not before the host proved it holds the session key
    dev.decoder.feed_datagram(conf)
    sid = dev.session.sid
    # the same HELLO replayed: refused (its nonce was answered before), the running session
    # and the pending handshakes untouched
    assert dev.decoder.feed_datagram(hello_bytes) == [] and dev.decoder.stats.replayed == 1
    assert dev.session.sid == sid and not dev.pending
    # a second answer to the same HELLO (what a device that forgot the nonce would send)
    ch2 = dev.answer_hello(hello.payload)
    assert dev.session.sid == sid
    # a different device nonce: a different session id and keys, so nothing carries over
    assert ch2 != ch_bytes
    # the replayed CHALLENGE (and the second one) is not an answer to an open HELLO
    assert host.decoder.feed_datagram(ch_bytes) == []
    assert host.decoder.feed_datagram(ch2) == []
    assert host.decoder.stats.replayed == 2 and host.session.sid == sid
    # while a new HELLO is open, an old CHALLENGE (answering another nonce) is refused
    fresh = host.hello()
    assert host.decoder.feed_datagram(ch_bytes) == [] and host.decoder.stats.replayed == 3
    (h2,) = dev.decoder.feed_datagram(fresh)
    (c2,) = host.decoder.feed_datagram(dev.answer_hello(h2.payload))
    assert c2.payload.nonce_h == h2.payload.nonce_h
    dev.decoder.feed_datagram(host.accept_challenge(c2.payload))
    assert dev.session.sid == host.session.sid != sid
    # the session works both ways
    assert [f.payload.throttle for f in dev.decoder.feed_datagram(sp(host))] == [0.3]
    tel = dev.encode(FT.TELEMETRY, p.Telemetry(1, 2, 1, 3, 4, 0.05, 0.001, 0))[1]
    assert len(host.decoder.feed_datagram(tel)) == 1


def test_unknown_key_and_insecure_key_refused_by_a_keyed_device():
    dev, _ = pair()
    _, other = pair(host_ring=KeyRing({7: K1}, 7))
    assert dev.decoder.feed_datagram(other.hello()) == []
    _, insecure = pair(host_ring=KeyRing.insecure())
    assert dev.decoder.feed_datagram(insecure.hello()) == []
    assert dev.decoder.stats.unknown_key == 2
    # the right key id but another key: the HELLO's tag fails
    _, wrong = pair(host_ring=KeyRing({1: K2}, 1))
    assert dev.decoder.feed_datagram(wrong.hello()) == []
    assert dev.decoder.stats.bad_tag == 1 and dev.session is None and not dev.pending


# ---------------------------------------------------------------------------- rejections
def test_forged_replayed_old_session_tampered_frames_rejected_by_class():
    dev, host = pair()
    handshake(dev, host)
    st = dev.decoder.stats
    good = sp(host)
    assert len(dev.decoder.feed_datagram(good)) == 1
    # replay of a captured frame
    assert dev.decoder.feed_datagram(good) == [] and st.replayed == 1
    # forged: the running session id and the next seq, tagged with another key
    forged = p.encode_frame(FT.SETPOINT, 99, 1, p.Setpoint(0.9, 0.0055),
                            session=dev.session.sid, key=K2)
    assert dev.decoder.feed_datagram(forged) == [] and st.bad_tag == 1
    # tampered: a payload bit flipped and the CRC recomputed
    t = bytearray(sp(host))
    t[p.HEADER_SIZE] ^= 0x01
    assert dev.decoder.feed_datagram(recrc(t)) == [] and st.bad_tag == 2
    # a transit bit flip (CRC not fixed): malformed, no HMAC computed
    t = bytearray(sp(host))
    t[p.HEADER_SIZE + 3] ^= 0x10
    assert dev.decoder.feed_datagram(bytes(t)) == [] and st.crc_errors == 1
    # re-labelled into another session: the tag covers the session field
    t = bytearray(sp(host))
    t[6] ^= 0x01
    assert dev.decoder.feed_datagram(recrc(t)) == [] and st.old_session == 1
    # session 0 is for the handshake only
    assert dev.decoder.feed_datagram(p.encode_frame(FT.SETPOINT, 0, 1, p.Setpoint(0.9, 0.005))
                                     ) == [] and st.no_session == 1
    # a new session (host restarted): frames of the previous one are old-session frames
    captured = [sp(host) for _ in range(3)]
    dev2_host = HostEndpoint(KeyRing({1: K1}, 1), nonce=_nonces(9))
    handshake(dev, dev2_host)
    for c in captured:
        assert dev.decoder.feed_datagram(c) == []
    assert st.old_session == 4
    # delivered: HELLO, CONFIRM, the first set-point, HELLO and CONFIRM of the new session
    assert st.rx_frames == 5
    assert len(dev.decoder.feed_datagram(sp(dev2_host))) == 1


def test_replay_window_reorder_inside_accepted_once_beyond_rejected():
    w = ReplayWindow(8)
    assert w.check(0) == (0, False)
    w.commit(0)
    assert w.check(5) == (4, False)
    w.commit(5)
    assert w.check(3) == (0, True)  # late, inside the window
    w.commit(3)
    assert w.check(3) == "replayed" and w.check(5) == "replayed"
    w.commit(20)
    assert w.check(12) == "beyond_window" and w.check(13) == (0, True)
    w.commit(100)  # a jump past the window clears the bitmap
    assert w.check(100) == "replayed" and w.check(99) == (0, True)
    # through the decoder: a reordered frame is delivered once, flagged late
    dev, host = pair()
    handshake(dev, host)
    frames = [sp(host, 0.1 * k) for k in range(1, 80)]
    (f,) = dev.decoder.feed_datagram(frames[5])
    assert f.lost_before == 5 and not f.late
    (f,) = dev.decoder.feed_datagram(frames[2])
    assert f.late and dev.decoder.stats.late_frames == 1
    assert dev.decoder.feed_datagram(frames[2]) == []
    dev.decoder.feed_datagram(frames[78])
    assert dev.decoder.feed_datagram(frames[3]) == []
    assert dev.decoder.stats.beyond_window == 1 and dev.decoder.stats.replayed == 1


def test_fuzz_tampering_never_yields_a_frame():
    """Random bit flips in a valid session frame with the CRC recomputed (the attacker's
    tampering): every one is rejected, none is delivered."""
    rng = random.Random(77)
    dev, host = pair()
    handshake(dev, host)
    for _ in range(2000):
        t = bytearray(sp(host, rng.random()))
        for bit in rng.sample(range(8 * (len(t) - 4)), rng.randint(1, 8)):
            t[bit // 8] ^= 1 << (bit % 8)
        assert dev.decoder.feed_datagram(recrc(t)) == []
    st = dev.decoder.stats
    assert st.rx_frames == 2  # HELLO and CONFIRM: no tampered frame
    # flips in the header hit the framing checks (version, type, length, sync) or the
    # session id; the rest the tag
    assert st.bad_tag > 500 and st.old_session > 100 and st.bad_version + st.bad_length > 100


# ---------------------------------------------------------------------------- rotation
def test_key_rotation_two_keys_valid_during_the_switch_over(tmp_path: Path):
    dkey, hkey = tmp_path / "device.key", tmp_path / "host.key"
    write_key_file(dkey, {1: K1})
    write_key_file(hkey, {1: K1})
    dev, host = pair(KeyRing.load(dkey), KeyRing.load(hkey))
    handshake(dev, host)
    s1 = dev.session.sid
    old_tel = dev.encode(FT.TELEMETRY, p.Telemetry(1, 2, 1, 3, 4, 0.05, 0.001, 0))[1]
    # 1. the device learns key 2 (both valid); its session on key 1 goes on
    write_key_file(dkey, {1: K1, 2: K2})
    assert dev.reload_keys() and dev.session.sid == s1 and not dev.reload_keys()
    # 2. the host switches to key 2: a new handshake, while frames of session 1 still count
    write_key_file(hkey, {2: K2, 1: K1})
    assert host.reload_keys() and host.needs_new_session()
    (hello,) = dev.decoder.feed_datagram(host.hello())
    assert hello.payload.key_id == 2
    (ch,) = host.decoder.feed_datagram(dev.answer_hello(hello.payload))
    conf = host.accept_challenge(ch.payload)
    assert len(host.decoder.feed_datagram(old_tel)) == 1  # in flight: still accepted
    dev.decoder.feed_datagram(conf)
    assert dev.session.keys.key_id == 2 and dev.session.sid != s1
    new_tel = dev.encode(FT.TELEMETRY, p.Telemetry(1, 2, 1, 3, 4, 0.05, 0.001, 0))[1]
    assert len(host.decoder.feed_datagram(new_tel)) == 1
    assert host.previous is None  # switch-over done: session 1 is over
    assert host.decoder.feed_datagram(old_tel) == []
    assert host.decoder.stats.old_session == 1
    # 3. key 1 withdrawn from the device: session 2 unaffected; key 1 HELLOs now refused
    write_key_file(dkey, {2: K2})
    assert dev.reload_keys() and dev.session.keys.key_id == 2
    _, old_host = pair(host_ring=KeyRing({1: K1}, 1))
    assert dev.decoder.feed_datagram(old_host.hello()) == []
    assert dev.decoder.stats.unknown_key == 1
    # a bad edit of the key file keeps the keys in use (counted)
    os.chmod(dkey, 0o644)
    assert not dev.reload_keys() and dev.counters["key_reload_errors"] == 1
    assert "group/others" in dev.last_key_error and dev.session.keys.key_id == 2
    # withdrawing the session's own key ends the session
    write_key_file(dkey, {3: K1})
    assert dev.reload_keys() and dev.session is None


# ---------------------------------------------------------------------------- the device
class _Out:
    engine_speed, engine_torque, lambda_, thrust, manifold_pressure = 300.0, 20.0, 0.9, 3e2, 9e4

    def __init__(self, u):
        self.throttle, self.fuel_flow = u


class _Plant:
    def reset(self, u):
        return _Out(u)

    def step(self, u, dt):
        return _Out(u)


def _device(link):
    from dfls_ros.drivers.bench_device import BenchDevice
    from dfls_ros.drivers.supervisor import SafetySupervisor

    sent = []
    dev = BenchDevice(_Plant(), SafetySupervisor(now=0.0), lambda d, a: sent.append((d, a)),
                      ("127.0.0.1", 9), 20.0, now=0.0, link=link)
    return dev, sent


HOST = ("127.0.0.1", 5555)


def test_device_acts_only_on_authentic_fresh_frames():
    link, host = pair()
    dev, sent = _device(link)

    def deliver(data: bytes, now: float) -> None:
        dev.handle_datagram(data, HOST, now)
        for d, _ in sent:
            for f in host.decoder.feed_datagram(d):
                if f.type == FT.CHALLENGE:
                    dev.handle_datagram(host.accept_challenge(f.payload), HOST, now)
        sent.clear()

    deliver(host.hello(), 0.0)
    assert dev.link.trusted
    # a forged ARM (another key) and a forged CLEAR: nothing happens, no ACK
    for ftype in (FT.ARM, FT.CLEAR):
        dev.handle_datagram(p.encode_frame(ftype, 50, 1, session=link.session.sid, key=K2),
                            HOST, 0.01)
    assert dev.sup.state == DeviceState.DISARMED and sent == []
    assert dev.diag().counters["bad_tag"] == 2
    # the real ARM
    arm = host.encode(FT.ARM)[1]
    dev.handle_datagram(arm, HOST, 0.02)
    assert dev.sup.state == DeviceState.ARMED
    setp = sp(host, 0.4)
    dev.handle_datagram(setp, HOST, 0.03)
    assert dev.sup.counters["commands_accepted"] == 1
    # a DISARM, then the captured ARM and set-point replayed: not acted on, counted
    dev.handle_datagram(host.encode(FT.DISARM)[1], HOST, 0.04)
    dev.handle_datagram(arm, HOST, 0.05)
    dev.handle_datagram(setp, HOST, 0.06)
    assert dev.sup.state == DeviceState.DISARMED
    assert dev.sup.counters["commands_accepted"] == 1
    assert dev.diag().counters["replayed"] == 2
    # a late (reordered) ARM, sent before a DISARM that overtook it: dropped, not acted on
    assert host.encode(FT.ARM) is not None
    late_arm = host.encode(FT.ARM)[1]
    dev.handle_datagram(host.encode(FT.DISARM)[1], HOST, 0.07)
    dev.handle_datagram(late_arm, HOST, 0.08)
    assert dev.sup.state == DeviceState.DISARMED and dev.counters["late_dropped"] == 1
    # a late ESTOP is still acted on (the safe side)
    late_estop = host.encode(FT.ESTOP)[1]
    dev.handle_datagram(host.encode(FT.DISARM)[1], HOST, 0.09)
    dev.handle_datagram(late_estop, HOST, 0.10)
    assert dev.sup.state == DeviceState.ESTOP
    # the rejection shows in the next telemetry frame's status and in DIAG
    tel = dev.tick(0.15)
    assert tel.status & p.Status.LINK_REJECT
    assert not dev.tick(0.2).status & p.Status.LINK_REJECT
    d = p.Diag.unpack(dev.diag().pack()).counters  # over the wire format
    assert d["bad_tag"] == 2 and d["replayed"] == 2 and d["late_dropped"] == 1
    assert d["sessions"] == 1 and d["handshakes"] == 1


@pytest.mark.parametrize("insecure", [False, True])
def test_unkeyed_device_monitor_only_unless_insecure_loopback(insecure):
    _, host = pair(host_ring=KeyRing.insecure())
    link = DeviceEndpoint(None, insecure_loopback=insecure, nonce=_nonces(3))
    dev, sent = _device(link)
    dev.handle_datagram(host.hello(), HOST, 0.0)
    (ch,) = [f for d, _ in sent for f in host.decoder.feed_datagram(d)]
    sent.clear()
    dev.handle_datagram(host.accept_challenge(ch.payload), HOST, 0.0)
    assert link.session is not None and link.trusted == insecure
    seq, arm = host.encode(FT.ARM)
    dev.handle_datagram(arm, HOST, 0.01)
    (ack,) = [f for d, _ in sent for f in host.decoder.feed_datagram(d)]
    assert ack.payload.acked_seq == seq and ack.payload.accepted == insecure
    dev.handle_datagram(sp(host), HOST, 0.02)
    if insecure:
        assert dev.sup.state == DeviceState.ARMED
        assert dev.sup.counters["commands_accepted"] == 1
    else:
        assert ack.payload.reason == p.TripReason.NOT_AUTHENTICATED
        assert dev.sup.state == DeviceState.DISARMED
        assert dev.counters["unauthenticated_commands"] == 2
        assert dev.tick(0.05).throttle == pytest.approx(0.05)  # telemetry still flows


# ---------------------------------------------------------------------------- review fixes
def test_replayed_hellos_do_not_evict_the_live_handshake():
    """An attacker replays old HELLOs (answered before) during a switch-over: refused as
    replayed, so the host's pending handshake survives and its CONFIRM switches the device."""
    dev, host = pair()
    captured = []
    for _ in range(4):  # HELLOs the device answered (their CHALLENGEs lost)
        captured.append(host.hello())
        (h,) = dev.decoder.feed_datagram(captured[-1])
        dev.answer_hello(h.payload)
    handshake(dev, host)
    s1 = dev.session.sid
    (h2,) = dev.decoder.feed_datagram(host.hello())  # switch-over: a new handshake
    (c2,) = host.decoder.feed_datagram(dev.answer_hello(h2.payload))
    confirm = host.accept_challenge(c2.payload)
    for old in captured:  # replayed while the CONFIRM is in flight
        assert dev.decoder.feed_datagram(old) == []
    assert dev.decoder.stats.replayed == 4 and dev.session.sid == s1
    assert len(dev.decoder.feed_datagram(confirm)) == 1
    assert dev.session.sid == host.session.sid != s1
    (arm,) = dev.decoder.feed_datagram(host.encode(FT.ARM)[1])  # commands reach the device
    assert arm.type == FT.ARM


def test_previous_session_ends_after_the_switch_over_time_and_is_not_liveness():
    clk = Clock()
    dev = DeviceEndpoint(KeyRing({1: K1}, 1), clock_ns=clk, nonce=_nonces(5))
    host = HostEndpoint(KeyRing({1: K1}, 1), clock_ns=clk, nonce=_nonces(6), switch_over_s=0.5)
    handshake(dev, host)

    def tel() -> bytes:
        return dev.encode(FT.TELEMETRY, p.Telemetry(1, 2, 1, 3, 4, 0.05, 0.001, 0))[1]

    assert len(host.decoder.feed_datagram(tel())) == 1
    alive = host.last_current_ns
    assert alive is not None
    (h2,) = dev.decoder.feed_datagram(host.hello())
    (c2,) = host.decoder.feed_datagram(dev.answer_hello(h2.payload))
    host.accept_challenge(c2.payload)  # its CONFIRM is lost: the device stays in S1
    assert len(host.decoder.feed_datagram(tel())) == 1  # previous session, within 0.5 s
    assert host.last_current_ns == alive  # ... but it does not keep the link alive
    clk.t += 600_000_000
    assert host.decoder.feed_datagram(tel()) == [] and host.previous is None
    assert host.decoder.stats.old_session == 1


def test_keyed_device_refuses_insecure_loopback_and_the_public_key(tmp_path, capsys):
    from dfls_ros.drivers import bench_device

    with pytest.raises(ValueError, match="exclude each other"):
        DeviceEndpoint(KeyRing({1: K1}, 1), insecure_loopback=True)
    dev, _ = pair()
    dev.insecure_loopback = True  # even so, a keyed device never takes the public key
    _, insecure = pair(host_ring=KeyRing.insecure())
    assert dev.decoder.feed_datagram(insecure.hello()) == []
    assert dev.decoder.stats.unknown_key == 1 and not dev.pending
    key = write_key_file(tmp_path / "k")
    rc = bench_device.main(["--port", "0", "--key-file", str(key), "--insecure-loopback",
                            "--duration", "0.01"])
    assert rc == 2 and "exclude each other" in capsys.readouterr().err


def test_key_file_opened_once_no_symlink_no_foreign_owner(tmp_path: Path):
    real = write_key_file(tmp_path / "real.key", {1: K1})
    link = tmp_path / "link.key"
    link.symlink_to(real)
    with pytest.raises(KeyFileError, match="symbolic link"):
        KeyRing.load(link)
    fifo = tmp_path / "fifo.key"
    os.mkfifo(fifo, 0o600)
    with pytest.raises(KeyFileError, match="not a regular file"):
        KeyRing.load(fifo)  # and does not block on open
    if os.geteuid() == 0:  # root can give the file away: another user's key file is refused
        os.chown(real, 65534, 65534)
        with pytest.raises(KeyFileError, match="owned by uid 65534"):
            KeyRing.load(real)


class ManualClock:
    def __init__(self) -> None:
        self.t = 1_000_000_000

    def __call__(self) -> int:
        return self.t


class UdpDevice:
    """The device end of the link in the test thread: a DeviceEndpoint on a real UDP socket."""

    def __init__(self, ring: KeyRing, clock_ns=None, seed: int = 11) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(5.0)
        self.port = self.sock.getsockname()[1]
        kw = {"clock_ns": clock_ns} if clock_ns is not None else {}
        self.ep = DeviceEndpoint(ring, nonce=_nonces(seed), **kw)
        self.to: tuple[str, int] | None = None

    def recv(self) -> tuple[bytes, list[p.Frame]]:
        data, _ = self.sock.recvfrom(65535)
        return data, self.ep.decoder.feed_datagram(data)

    def handshake(self, deliver_confirm: bool = True) -> None:
        _, (hello,) = self.recv()
        assert hello.type == FT.HELLO
        self.sock.sendto(self.ep.answer_hello(hello.payload), self.to)
        data, _ = self.sock.recvfrom(65535)  # the CONFIRM (not fed unless delivered)
        if deliver_confirm:
            (conf,) = self.ep.decoder.feed_datagram(data)
            assert conf.type == FT.CONFIRM

    def send(self, ftype: FrameType, payload) -> None:
        self.sock.sendto(self.ep.encode(ftype, payload)[1], self.to)

    def answer(self, state: int, reason: int, accepted: bool = False) -> FrameType:
        """Receive one request and ACK it with the given (possibly unknown) codes."""
        _, (req,) = self.recv()
        self.send(FT.ACK, p.Ack(req.seq, int(req.type), accepted, reason, state))
        return req.type


TEL = p.Telemetry(1, 2, 1, 3, 4, 0.05, 0.001, 0)


def test_driver_link_rehandshakes_when_the_device_never_takes_the_new_session(tmp_path):
    """The split link: the host switched to S2 but the device stays in S1 (its pending S2 was
    evicted). S1 telemetry is accepted for the switch-over only and does not count as the link
    being alive, so the driver re-handshakes and commands reach the device again. Also: a
    request without a session returns at once (one attempt, no waiting)."""
    from dfls_ros.drivers.bench_driver import DeviceLink, DriverParams

    clk = ManualClock()
    dev = UdpDevice(KeyRing({1: K1, 2: K2}, 1), clk)
    hkey = write_key_file(tmp_path / "host.key", {1: K1})
    tels: queue.Queue = queue.Queue()
    params = DriverParams(device_port=dev.port, local_port=0, handshake_interval=1.0,
                          request_timeout=0.3, request_retries=2)
    link = DeviceLink(params, tels.put, lambda f: None, KeyRing.load(hkey), clock_ns=clk)
    dev.to = ("127.0.0.1", link.local_port)
    try:
        assert link.request(FT.ARM) is None  # no session yet
        assert link.endpoint.counters["tx_no_session"] == 1  # not 1 + retries attempts
        link.maintain()
        dev.handshake()
        s1 = dev.ep.session.sid
        dev.send(FT.TELEMETRY, TEL)
        assert tels.get(timeout=5).session == s1
        write_key_file(hkey, {2: K2, 1: K1})  # rotation: the switch-over handshake
        clk.t += 1_100_000_000
        link.maintain()
        dev.handshake(deliver_confirm=False)
        dev.ep.pending.clear()  # what replayed HELLOs did to the device before the fix
        clk.t += 500_000_000
        dev.send(FT.TELEMETRY, TEL)  # S1, still accepted during the switch-over
        assert tels.get(timeout=5).session == s1
        clk.t += 600_000_000
        link.maintain()  # nothing of S2 for a handshake interval: a new handshake
        dev.handshake()
        assert dev.ep.session.sid == link.session_id != s1
        with ThreadPoolExecutor(1) as pool:
            fut = pool.submit(link.request, FT.ARM)
            assert dev.answer(int(DeviceState.ARMED), 0, True) == FT.ARM
            assert fut.result(timeout=10).accepted
    finally:
        link.close()
        dev.sock.close()


def test_driver_estop_without_session_and_unknown_ack_codes(tmp_path, ros_domain):
    """The driver node in-process: an e-stop that cannot be sent is counted and makes the link
    status ERROR until an e-stop is acknowledged; ACKs with state / reason codes this driver
    does not know give a clear answer, not an exception in the service callback."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.parameter import Parameter
    from std_msgs.msg import Bool
    from std_srvs.srv import Trigger

    from dfls_ros.drivers.bench_driver import BenchDriver

    key = write_key_file(tmp_path / "link.key", {1: K1})
    dev = UdpDevice(KeyRing({1: K1}, 1))
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = None
    try:
        node = BenchDriver(context=ctx, parameter_overrides=[
            Parameter("device_port", value=dev.port), Parameter("local_port", value=0),
            Parameter("key_file", value=str(key)), Parameter("request_timeout", value=5.0),
            Parameter("request_retries", value=0), Parameter("handshake_interval", value=60.0)])
        assert node.ring is not None and node.key_error is None
        node.trigger_configure()  # the first HELLO, not answered yet
        dev.to = ("127.0.0.1", node._link.local_port)
        node._on_estop_topic(Bool(data=True))
        estop = node._srv(FT.ESTOP)
        assert not estop(Trigger.Request(), Trigger.Response()).success
        assert node.stats["estop_not_delivered"] == 2
        (st, *_) = node.diagnostics_status()
        assert st.level == DiagnosticStatus.ERROR and "e-stop not delivered" in st.message
        assert {kv.key: kv.value for kv in st.values}["estop_not_delivered"] == "2"
        dev.handshake()
        (st, *_) = node.diagnostics_status()  # a session now, the e-stop still undelivered
        assert st.level == DiagnosticStatus.ERROR and "e-stop not delivered" in st.message
        with ThreadPoolExecutor(1) as pool:
            fut = pool.submit(node._srv(FT.DISARM), Trigger.Request(), Trigger.Response())
            assert dev.answer(state=99, reason=77) == FT.DISARM
            res = fut.result(timeout=10)
            assert not res.success and "unknown(99)" in res.message and "unknown(77)" in \
                res.message
            fut = pool.submit(node._disarm_device, "test")
            dev.answer(state=99, reason=0, accepted=True)
            fut.result(timeout=10)  # no exception
            fut = pool.submit(estop, Trigger.Request(), Trigger.Response())
            assert dev.answer(int(DeviceState.ESTOP), 0, True) == FT.ESTOP
            assert fut.result(timeout=10).success
        (st, *_) = node.diagnostics_status()
        assert "e-stop not delivered" not in st.message  # acknowledged since
    finally:
        if node is not None:
            node.shutdown_link("test")
            node.destroy_node()
        rclpy.shutdown(context=ctx)
        dev.sock.close()


def test_driver_params_take_the_loaded_key_file(tmp_path):
    """validate() reuses the key file loaded at start-up (read once), or its error."""
    from dfls_ros.drivers.bench_driver import DriverParams

    key = write_key_file(tmp_path / "link.key", {1: K1})
    ring = KeyRing.load(key)
    key.unlink()  # a second read would now fail
    DriverParams(key_file=str(key)).validate(ring)
    with pytest.raises(ValueError, match="No such file"):
        DriverParams(key_file=str(key)).validate()
    with pytest.raises(ValueError, match="too open"):
        DriverParams(key_file=str(key)).validate(KeyFileError("too open"))


def test_run_link_key_in_a_private_temp_directory(tmp_path, monkeypatch):
    """dfls-bench --bench device: the run's key is not in the run directory (next to the bag)
    but in a 0700 temp directory, removed at the end."""
    import stat
    import tempfile

    from dfls_ros import launch

    sys_tmp = tmp_path / "tmp"  # the system temp directory, inside tmp_path for the test
    sys_tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(sys_tmp))
    key = launch.make_link_key()
    try:
        assert key.parent.parent == sys_tmp and key.name == "link.key"
        assert stat.S_IMODE(key.parent.stat().st_mode) == 0o700
        assert stat.S_IMODE(key.stat().st_mode) == 0o600 and KeyRing.load(key).authenticated
    finally:
        launch.remove_link_keys()
    assert not key.parent.exists()
