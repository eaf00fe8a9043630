"""Bench link security (no ROS): key file, session handshake, HMAC tags, replay window.

Both ends of the bench link (``bench_device`` and ``bench_driver``) go through the same
:class:`LinkSecurity` object inside the one :class:`~dfls_ros.drivers.protocol.StreamDecoder`
path: CRC first (transit corruption, counted as malformed), then the session id, then the
HMAC-SHA256 tag, then the sliding replay window. Design, threat model and what real firmware
must implement: docs/bench_protocol.md ("Authentication and replay protection").

* **Keys**: a pre-shared 32-byte (or longer) key per key id, from a key file (one ``<id> <hex>``
  line per key, the first is the one used to start sessions; every listed key is accepted, so
  two keys are valid during a rotation). The file must not be group- or world-accessible.
  Key id 0 is reserved for the public insecure-loopback key (no authentication).
* **Handshake** (host-driven, both sides contribute a 16-byte random nonce): HELLO (host,
  ``nonce_h``) -> CHALLENGE (device, echoes ``nonce_h``, adds ``nonce_d``) -> the host's first
  frame in the new session (CONFIRM). Both handshake frames are tagged with a direction-labelled
  key derived from the long-term key; the session keys (one per direction) and the 32-bit
  session id are derived from the key and both nonces. The device switches to a session only
  when a frame tagged with its session key arrives, so a replayed HELLO cannot hijack or break
  the running session.
* **Replay window**: per session and direction, sequence numbers start at 0; a frame is
  accepted once (a 64-frame bitmap behind the highest accepted number, as in IPsec, RFC 4303);
  duplicates and frames older than the window are rejected and counted.
"""

from __future__ import annotations

import errno
import hmac
import os
import secrets
import stat
import struct
from dataclasses import dataclass, field
from pathlib import Path

TAG_SIZE = 16  # bytes of HMAC-SHA256 kept (128 bits)
NONCE_SIZE = 16
MIN_KEY_BYTES = 16
INSECURE_KEY_ID = 0
#: the public key of insecure-loopback sessions: integrity against accidents, no authentication
INSECURE_KEY = b"dfls bench link: insecure loopback, public key, no authentication"
WINDOW = 64  # replay window, frames
MAX_PENDING = 4  # handshakes the device keeps open at once (a replayed HELLO flood is bounded)
#: host nonces the device remembers: a HELLO repeating one is refused (``replayed``), so replayed
#: HELLOs cannot push a live handshake out of the pending ones
MAX_SEEN_HELLOS = 1024
MAX_KEY_FILE_BYTES = 1 << 16  # a key file is a few lines
MAX_SEQ = 0xFFFFFFFF  # the sender refuses to send past this: a new session is needed

_LABEL_HS = {"h2d": b"dfls-link v2 handshake host->device",
             "d2h": b"dfls-link v2 handshake device->host"}
_LABEL_SESSION = {"h2d": b"dfls-link v2 session host->device",
                  "d2h": b"dfls-link v2 session device->host"}
_LABEL_SID = b"dfls-link v2 session id"


class KeyFileError(ValueError):
    """The key file is missing, unreadable, too open or malformed (message says which)."""


def compute_tag(key: bytes, data: bytes | memoryview) -> bytes:
    """HMAC-SHA256 of ``data`` under ``key``, truncated to :data:`TAG_SIZE` bytes."""
    return hmac.digest(key, data, "sha256")[:TAG_SIZE]


def tags_equal(a: bytes | memoryview, b: bytes | memoryview) -> bool:
    """Constant-time tag comparison."""
    return hmac.compare_digest(bytes(a), bytes(b))


def handshake_key(key: bytes, direction: str) -> bytes:
    """Key of the HELLO (``h2d``) or CHALLENGE (``d2h``) tags, from the long-term key."""
    return hmac.digest(key, _LABEL_HS[direction], "sha256")


@dataclass(frozen=True)
class SessionKeys:
    sid: int  # u32, never 0
    key_id: int
    h2d: bytes  # tags host -> device frames
    d2h: bytes  # tags device -> host frames


def derive_session(key: bytes, key_id: int, nonce_h: bytes, nonce_d: bytes) -> SessionKeys:
    """Session id and per-direction keys from the long-term key and both nonces."""
    salt = bytes([key_id & 0xFF]) + nonce_h + nonce_d
    sid = struct.unpack("<I", hmac.digest(key, _LABEL_SID + salt, "sha256")[:4])[0] or 1
    return SessionKeys(sid, key_id, hmac.digest(key, _LABEL_SESSION["h2d"] + salt, "sha256"),
                       hmac.digest(key, _LABEL_SESSION["d2h"] + salt, "sha256"))


# --------------------------------------------------------------------------- key file
@dataclass
class KeyRing:
    """The keys of one key file: ``keys[id]``, ``active`` (the id that starts sessions)."""

    keys: dict[int, bytes]
    active: int
    path: Path | None = None
    stamp: tuple[int, ...] | None = None  # (mtime_ns, size, inode, mode) of the loaded file

    @classmethod
    def insecure(cls) -> KeyRing:
        return cls({INSECURE_KEY_ID: INSECURE_KEY}, INSECURE_KEY_ID)

    @property
    def authenticated(self) -> bool:
        return self.active != INSECURE_KEY_ID

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> KeyRing:
        """Read and check a key file; :class:`KeyFileError` with a clear message if bad."""
        path = Path(path)
        # one open file, checked and read through its descriptor: no stat-then-open race (a
        # symlink or file swapped in between cannot smuggle in an open or foreign file)
        flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
        try:
            fd = os.open(path, flags)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise KeyFileError(f"key file {path} is a symbolic link; refusing it (name "
                                   f"the file itself)") from None
            raise KeyFileError(f"key file {path}: {exc.strerror or exc}") from None
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                raise KeyFileError(f"key file {path}: not a regular file")
            if st.st_mode & 0o077:
                raise KeyFileError(
                    f"key file {path} is accessible by group/others (mode "
                    f"{stat.S_IMODE(st.st_mode):04o}); refusing it: chmod 600 {path}")
            if st.st_uid != os.geteuid():
                raise KeyFileError(f"key file {path} is owned by uid {st.st_uid}, not by this "
                                   f"user ({os.geteuid()}); refusing it")
            try:
                raw_bytes = b""
                while chunk := os.read(fd, 65536):
                    raw_bytes += chunk
                    if len(raw_bytes) > MAX_KEY_FILE_BYTES:
                        raise KeyFileError(f"key file {path}: larger than "
                                           f"{MAX_KEY_FILE_BYTES} bytes")
                text = raw_bytes.decode("ascii")
            except (OSError, UnicodeDecodeError) as exc:
                raise KeyFileError(f"key file {path}: cannot read: {exc}") from None
        finally:
            os.close(fd)
        keys: dict[int, bytes] = {}
        order: list[int] = []
        for n, raw in enumerate(text.splitlines(), 1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split()
            if len(parts) != 2:
                raise KeyFileError(f"key file {path}:{n}: expected '<key id> <hex key>'")
            try:
                kid = int(parts[0])
                key = bytes.fromhex(parts[1])
            except ValueError:
                raise KeyFileError(f"key file {path}:{n}: key id must be an integer and the "
                                   f"key hexadecimal") from None
            if not 1 <= kid <= 255:
                raise KeyFileError(f"key file {path}:{n}: key id must be 1..255 "
                                   f"(0 is the public insecure key), got {kid}")
            if len(key) < MIN_KEY_BYTES:
                raise KeyFileError(f"key file {path}:{n}: key too short ({len(key)} bytes; "
                                   f"at least {MIN_KEY_BYTES}, 32 recommended)")
            if kid in keys:
                raise KeyFileError(f"key file {path}:{n}: key id {kid} listed twice")
            keys[kid] = key
            order.append(kid)
        if not keys:
            raise KeyFileError(f"key file {path}: no key in it")
        return cls(keys, order[0], path, _stamp(st))

    def changed(self) -> bool:
        """Whether the file on disk differs from what was loaded (cheap ``stat``)."""
        if self.path is None:
            return False
        try:
            st = self.path.stat()
        except OSError:
            return False
        return _stamp(st) != self.stamp


def _stamp(st: os.stat_result) -> tuple[int, ...]:
    return (st.st_mtime_ns, st.st_size, st.st_ino, st.st_mode)


def write_key_file(path: str | os.PathLike[str], keys: dict[int, bytes] | None = None) -> Path:
    """Create (or replace, atomically) a 0600 key file; a fresh random key 1 if ``keys`` is None.
    The first key of ``keys`` becomes the active one."""
    path = Path(path)
    keys = keys if keys is not None else {1: secrets.token_bytes(32)}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "w", encoding="ascii") as fh:
            fh.write("# dfls bench link keys: '<id> <hex>' per line, the first starts sessions\n")
            for kid, key in keys.items():
                fh.write(f"{kid} {key.hex()}\n")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


# --------------------------------------------------------------------------- replay window
class ReplayWindow:
    """Sliding window over sequence numbers of one session direction (RFC 4303 style)."""

    def __init__(self, size: int = WINDOW) -> None:
        self.size = size
        self.top = -1  # highest accepted seq (-1: none yet; sessions start at 0)
        self.bits = 0  # bit d set: seq top - d was accepted

    def check(self, seq: int) -> str | tuple[int, bool]:
        """``'replayed'`` / ``'beyond_window'``, or (frames lost before ``seq``, late?)."""
        if seq > self.top:
            return seq - self.top - 1, False
        d = self.top - seq
        if d >= self.size:
            return "beyond_window"
        if self.bits >> d & 1:
            return "replayed"
        return 0, True

    def commit(self, seq: int) -> None:
        if seq > self.top:
            shift = seq - self.top
            self.bits = ((self.bits << shift) | 1) & ((1 << self.size) - 1) if shift < \
                self.size else 1
            self.top = seq
        else:
            self.bits |= 1 << (self.top - seq)


@dataclass
class Session:
    """One established (or pending) session as seen by one end."""

    keys: SessionKeys
    trusted: bool  # False: insecure session of an unkeyed device (monitor only)
    tx_key: bytes
    rx_key: bytes
    window: ReplayWindow = field(default_factory=ReplayWindow)
    tx_seq: int = 0
    rx_frames: int = 0

    @property
    def sid(self) -> int:
        return self.keys.sid


#: rejection classes counted by the decoder (besides the framing ones of protocol.DecoderStats)
REJECT_CLASSES = ("bad_tag", "unknown_key", "no_session", "old_session", "replayed",
                  "beyond_window", "bad_handshake")
