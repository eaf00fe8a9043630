"""The two ends of the authenticated bench link (no ROS, no sockets, no threads).

:class:`DeviceEndpoint` (the bench electronics, ``bench_device``) and :class:`HostEndpoint`
(``bench_driver``) each own the link's one :class:`~dfls_ros.drivers.protocol.StreamDecoder`,
whose verifier is the endpoint's ``_verify``: session id, HMAC tag, replay window, in that
order, every rejection counted by class in the decoder's stats. They also hold the session
state of the handshake (docs/bench_protocol.md, "Authentication and replay protection"):

    host                                             device
    HELLO(key_id, nonce_h)            session 0  ->
                                      <-  session 0  CHALLENGE(key_id, nonce_h, nonce_d)
    derive keys, switch to session S
    CONFIRM, then SETPOINT, ARM ...   session S  ->  first valid frame of S: switch to S
                                      <-  session S  TELEMETRY, DIAG, ACK ...

Time is injected (``clock_ns``) and so is randomness (``nonce``), so both are tested
in-process and deterministically.
"""

from __future__ import annotations

import secrets
import time
from collections import OrderedDict
from collections.abc import Callable

from dfls_ros.drivers import protocol as proto
from dfls_ros.drivers.link_auth import (
    INSECURE_KEY,
    INSECURE_KEY_ID,
    MAX_PENDING,
    MAX_SEEN_HELLOS,
    MAX_SEQ,
    NONCE_SIZE,
    KeyFileError,
    KeyRing,
    Session,
    compute_tag,
    derive_session,
    handshake_key,
    tags_equal,
)
from dfls_ros.drivers.protocol import FrameType

HOST_TO_DEVICE = (FrameType.SETPOINT, *sorted(proto.REQUEST_TYPES), FrameType.HELLO,
                  FrameType.CONFIRM)
DEVICE_TO_HOST = (FrameType.TELEMETRY, FrameType.DIAG, FrameType.ACK, FrameType.CHALLENGE)
#: frames that move the engine: refused from an unauthenticated session, and dropped when late
MOVING_TYPES = frozenset({FrameType.SETPOINT, FrameType.ARM, FrameType.CLEAR})


class _Endpoint:
    """What both ends share: key ring, sessions, encoding, key reload."""

    def __init__(self, ring: KeyRing, accept_types: tuple[FrameType, ...],
                 clock_ns: Callable[[], int], nonce: Callable[[int], bytes]) -> None:
        self.ring = ring
        self.clock_ns = clock_ns
        self.nonce = nonce
        self.session: Session | None = None
        self.decoder = proto.StreamDecoder(accept_types=accept_types, verifier=self._verify)
        self.counters = {"handshakes": 0, "sessions": 0, "tx_no_session": 0,
                         "key_reloads": 0, "key_reload_errors": 0}
        self.frames_sent = 0
        self.rejected = 0  # frames rejected by the link security so far (all classes)
        self.last_key_error = ""
        self._hs_keys: dict[tuple[int, str], bytes] = {}

    # -------------------------------------------------------------- keys
    def _key(self, key_id: int) -> bytes | None:
        return self.ring.keys.get(key_id)

    def _hs_key(self, key_id: int, direction: str) -> bytes | None:
        key = self._key(key_id)
        if key is None:
            return None
        k = self._hs_keys.get((key_id, direction))
        if k is None:
            k = self._hs_keys[(key_id, direction)] = handshake_key(key, direction)
        return k

    def reload_keys(self) -> bool:
        """Re-read the key file if it changed on disk; True if new keys were loaded. A bad new
        file keeps the old keys (counted in ``key_reload_errors``, message in
        ``last_key_error``)."""
        if not self.ring.changed():
            return False
        assert self.ring.path is not None
        try:
            ring = KeyRing.load(self.ring.path)
        except KeyFileError as exc:
            if str(exc) != self.last_key_error:
                self.counters["key_reload_errors"] += 1
                self.last_key_error = str(exc)
            return False
        self.last_key_error = ""
        self.ring = ring
        self._hs_keys.clear()
        self.counters["key_reloads"] += 1
        self._keys_changed()
        return True

    def _keys_changed(self) -> None:
        if self.session is not None and self.session.keys.key_id not in self.ring.keys:
            self.session = None  # its key was withdrawn

    # -------------------------------------------------------------- tx
    def encode(self, ftype: FrameType, payload: proto.Payload | None = None
               ) -> tuple[int, bytes] | None:
        """(seq, frame) in the current session; None (counted) without a session."""
        s = self.session
        if s is None or s.tx_seq > MAX_SEQ:
            self.counters["tx_no_session"] += 1
            return None
        seq = s.tx_seq
        s.tx_seq += 1
        self.frames_sent += 1
        return seq, proto.encode_frame(ftype, seq, self.clock_ns(), payload, session=s.sid,
                                       key=s.tx_key)

    # -------------------------------------------------------------- rx
    def _check_session_frame(self, sess: Session, seq: int, signed: bytes, tag: bytes
                             ) -> str | tuple[int, bool]:
        if not tags_equal(compute_tag(sess.rx_key, signed), tag):
            return "bad_tag"
        verdict = sess.window.check(seq)
        if isinstance(verdict, str):
            return verdict
        sess.window.commit(seq)
        sess.rx_frames += 1
        return verdict

    def _verify(self, ftype: FrameType, sid: int, seq: int, signed: bytes, tag: bytes,
                body: bytes) -> str | tuple[int, bool]:
        verdict = self._verify_frame(ftype, sid, seq, signed, tag, body)
        if isinstance(verdict, str):
            self.rejected += 1
        return verdict

    def _verify_frame(self, ftype: FrameType, sid: int, seq: int, signed: bytes, tag: bytes,
                      body: bytes) -> str | tuple[int, bool]:
        raise NotImplementedError

    def _check_handshake_frame(self, direction: str, sid: int, signed: bytes, tag: bytes,
                               body: bytes) -> str | None:
        """A HELLO (``h2d``) or CHALLENGE (``d2h``): session 0, a known key id (the body's
        first byte), a valid handshake tag. The rejection class, or None if it verifies."""
        if sid != 0:
            return "bad_handshake"
        hk = self._hs_key(body[0], direction)
        if hk is None:
            return "unknown_key"
        if not tags_equal(compute_tag(hk, signed), tag):
            return "bad_tag"
        return None

    def stats(self) -> dict[str, int]:
        """Decoder counters (framing and rejection classes) and the session counters."""
        out = self.decoder.stats.as_dict()
        out.update(self.counters)
        return out


class DeviceEndpoint(_Endpoint):
    """The bench side: answers HELLOs, switches to a session on its first valid frame.

    ``ring`` None: no key file. Then only the public insecure key (id 0) opens sessions, and
    they are trusted only with ``insecure_loopback`` (else monitor only: telemetry flows,
    set-points, ARM and CLEAR are refused; the caller checks the addresses are loopback).
    With a key file, key id 0 is always refused, and ``insecure_loopback`` is an error
    (ValueError): the public key must never open a session on a keyed device.

    A HELLO repeating a host nonce seen before (the last :data:`MAX_SEEN_HELLOS`) is refused
    as ``replayed``: replayed HELLOs never push the host's live handshake out of the
    :data:`MAX_PENDING` pending ones.
    """

    def __init__(self, ring: KeyRing | None, insecure_loopback: bool = False,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 nonce: Callable[[int], bytes] = secrets.token_bytes) -> None:
        self.keyed = ring is not None
        if self.keyed and insecure_loopback:
            raise ValueError("insecure_loopback and a key file exclude each other: a keyed "
                             "device never accepts the public key")
        self.insecure_loopback = bool(insecure_loopback)
        super().__init__(ring if ring is not None else KeyRing.insecure(), HOST_TO_DEVICE,
                         clock_ns, nonce)
        self.pending: OrderedDict[int, Session] = OrderedDict()
        self._seen_hellos: OrderedDict[bytes, None] = OrderedDict()

    def _key(self, key_id: int) -> bytes | None:
        if key_id == INSECURE_KEY_ID:
            return None if self.keyed else INSECURE_KEY
        return self.ring.keys.get(key_id) if self.keyed else None

    def _keys_changed(self) -> None:
        super()._keys_changed()
        for sid in [s for s, p in self.pending.items() if self._key(p.keys.key_id) is None]:
            del self.pending[sid]

    @property
    def trusted(self) -> bool:
        """Whether the current session may move the engine."""
        return self.session is not None and self.session.trusted

    def _verify_frame(self, ftype, sid, seq, signed, tag, body):
        if ftype == FrameType.HELLO:
            bad = self._check_handshake_frame("h2d", sid, signed, tag, body)
            if bad is not None:
                return bad
            hello = proto.Hello.unpack(bytes(body))
            seen = bytes([hello.key_id]) + hello.nonce_h
            if seen in self._seen_hellos:
                self._seen_hellos.move_to_end(seen)
                return "replayed"  # authentic, but answered before
            self._seen_hellos[seen] = None
            while len(self._seen_hellos) > MAX_SEEN_HELLOS:
                self._seen_hellos.popitem(last=False)
            return 0, False
        if sid == 0:
            return "no_session"
        cur = self.session
        sess = cur if cur is not None and cur.sid == sid else self.pending.get(sid)
        if sess is None:
            return "old_session"
        verdict = self._check_session_frame(sess, seq, signed, tag)
        if not isinstance(verdict, str) and sess is not cur:
            del self.pending[sid]
            self.session = sess  # the host proved it holds the session key
            self.counters["sessions"] += 1
        return verdict

    def answer_hello(self, hello: proto.Hello) -> bytes | None:
        """The CHALLENGE frame answering a verified HELLO (a pending session is opened)."""
        key = self._key(hello.key_id)
        hk = self._hs_key(hello.key_id, "d2h")
        if key is None or hk is None:
            return None
        nonce_d = self.nonce(NONCE_SIZE)
        keys = derive_session(key, hello.key_id, hello.nonce_h, nonce_d)
        trusted = hello.key_id != INSECURE_KEY_ID or (self.insecure_loopback and not self.keyed)
        self.pending[keys.sid] = Session(keys, trusted, tx_key=keys.d2h, rx_key=keys.h2d)
        while len(self.pending) > MAX_PENDING:
            self.pending.popitem(last=False)
        self.counters["handshakes"] += 1
        return proto.encode_frame(FrameType.CHALLENGE, 0, self.clock_ns(),
                                  proto.Challenge(hello.key_id, hello.nonce_h, nonce_d),
                                  session=0, key=hk)


class HostEndpoint(_Endpoint):
    """The host side: opens sessions (HELLO), finishes them on the CHALLENGE (CONFIRM).

    During a switch-over (a new handshake while a session runs, e.g. after a key rotation)
    frames of the previous session are still accepted until the first frame of the new one,
    for at most ``switch_over_s`` (then they are ``old_session``). ``last_current_ns``: time
    of the last verified frame of the *current* session, what tells that the link is alive
    (frames of the previous session do not).
    """

    def __init__(self, ring: KeyRing, clock_ns: Callable[[], int] = time.monotonic_ns,
                 nonce: Callable[[int], bytes] = secrets.token_bytes,
                 switch_over_s: float = 1.0) -> None:
        super().__init__(ring, DEVICE_TO_HOST, clock_ns, nonce)
        self.previous: Session | None = None
        self.previous_until_ns = 0
        self.switch_over_ns = int(switch_over_s * 1e9)
        self.last_current_ns: int | None = None
        self._hello: proto.Hello | None = None

    @property
    def authenticated(self) -> bool:
        return self.ring.authenticated

    def _keys_changed(self) -> None:
        super()._keys_changed()
        if self.previous is not None and self.previous.keys.key_id not in self.ring.keys:
            self.previous = None

    def needs_new_session(self) -> bool:
        """The current session does not use the active key (e.g. after a rotation)."""
        return self.session is None or self.session.keys.key_id != self.ring.active

    def hello(self) -> bytes:
        """A HELLO frame with a fresh nonce under the active key (replaces an open one)."""
        kid = self.ring.active
        self._hello = proto.Hello(kid, self.nonce(NONCE_SIZE))
        self.counters["handshakes"] += 1
        return proto.encode_frame(FrameType.HELLO, 0, self.clock_ns(), self._hello, session=0,
                                  key=self._hs_key(kid, "h2d"))

    def _verify_frame(self, ftype, sid, seq, signed, tag, body):
        if ftype == FrameType.CHALLENGE:
            bad = self._check_handshake_frame("d2h", sid, signed, tag, body)
            if bad is not None:
                return bad
            ch = proto.Challenge.unpack(body)
            if self._hello is None or ch.key_id != self._hello.key_id or \
                    ch.nonce_h != self._hello.nonce_h:
                return "replayed"  # authentic, but not the answer to our open HELLO
            return 0, False
        if sid == 0:
            return "no_session"
        now = self.clock_ns()
        if self.previous is not None and now > self.previous_until_ns:
            self.previous = None  # the switch-over took too long: the old session is over
        cur, prev = self.session, self.previous
        if cur is not None and cur.sid == sid:
            sess = cur
        elif prev is not None and prev.sid == sid:
            sess = prev
        else:
            return "old_session"
        verdict = self._check_session_frame(sess, seq, signed, tag)
        if not isinstance(verdict, str) and sess is cur:
            self.previous = None  # the device has switched: the switch-over is over
            self.last_current_ns = now
        return verdict

    def accept_challenge(self, ch: proto.Challenge) -> bytes | None:
        """Finish the handshake of a verified CHALLENGE: the new session's CONFIRM frame."""
        hello = self._hello
        key = self._key(ch.key_id)
        if hello is None or key is None:
            return None
        keys = derive_session(key, ch.key_id, hello.nonce_h, ch.nonce_d)
        self._hello = None
        if self.session is not None:
            self.previous = self.session
            self.previous_until_ns = self.clock_ns() + self.switch_over_ns
        self.session = Session(keys, True, tx_key=keys.h2d, rx_key=keys.d2h)
        self.counters["sessions"] += 1
        out = self.encode(FrameType.CONFIRM)
        return out[1] if out is not None else None
