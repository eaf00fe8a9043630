"""A little-endian CDR writer: the serialized form of a ROS message, built without its Python
objects (``Publisher.publish`` sends bytes as they are; building and converting a preview or a
status message costs 0.3-0.6 ms in rclpy, its bytes a few tens of us).

Alignment counts from the end of the 4-byte encapsulation header, as XCDR1 does; padding is
zero (the middleware leaves it uninitialised, so the bytes equal what it delivers up to
padding). Used by :meth:`dfls_ros.interface.BenchInterface.encode_trajectory_cdr` and
:func:`dfls_ros.nodes.common.diagnostics_cdr`.
"""

from __future__ import annotations

import struct

_U32 = struct.Struct("<I")
_TIME = struct.Struct("<iI")  # builtin_interfaces Time/Duration: int32 sec, uint32 nanosec


class CdrWriter:
    """Appends CDR primitives to a buffer that starts with the little-endian header."""

    def __init__(self) -> None:
        self.out = bytearray(b"\x00\x01\x00\x00")

    def align(self, k: int) -> None:
        self.out.extend(b"\x00" * (-(len(self.out) - 4) % k))

    def u32(self, v: int) -> None:
        self.align(4)
        self.out.extend(_U32.pack(v))

    def octet(self, v: int) -> None:
        self.out.append(v & 0xFF)

    def string(self, text: str) -> None:
        data = text.encode()
        self.u32(len(data) + 1)
        self.out.extend(data + b"\x00")

    def time_ns(self, t_ns: int) -> None:
        """A builtin_interfaces Time (or Duration) of ``t_ns`` nanoseconds."""
        self.align(4)
        self.out.extend(_TIME.pack(*divmod(int(t_ns), 1_000_000_000)))

    def raw(self, data: bytes, align: int = 1) -> None:
        """Bytes packed by the caller (e.g. a ``struct`` of doubles), aligned first."""
        self.align(align)
        self.out.extend(data)

    def bytes(self) -> bytes:
        return bytes(self.out)
