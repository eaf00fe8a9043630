"""Minimal, fast MCAP file writer (chunked, indexed, with summary) for :class:`BagWriter`.

Entry point: :class:`McapFileWriter`.  Same calls as ``mcap.writer.Writer`` (``start``,
``register_schema``, ``register_channel``, ``add_message``, ``add_metadata``, ``flush``,
``finish``) but a message costs one ``struct.pack`` and two ``bytearray`` appends (~1 us instead
of ~9 us with the ``mcap`` package's writer, measured here), which is what lets the recorder
keep up with >= 10 k msg/s.  Chunking is left to the caller: a chunk is written only on
:meth:`McapFileWriter.flush` (or ``finish``).

Layout written (MCAP spec): magic, Header; per chunk a Chunk record (Schema/Channel records
first seen in it, then Message records; compressed, CRC of the uncompressed records) followed
by one MessageIndex record per channel; Metadata records between chunks; DataEnd; summary
(Schema, Channel, Statistics, ChunkIndex, MetadataIndex groups and SummaryOffset records);
Footer with the summary CRC; magic.
"""

from __future__ import annotations

import struct
import zlib
from typing import IO

__all__ = ['McapFileWriter']

MAGIC = b'\x89MCAP0\r\n'
_REC = struct.Struct('<BQ')
_MSG = struct.Struct('<BQHIQQ')        # opcode, length, channel, sequence, log, publish
_U16, _U32, _U64 = struct.Struct('<H'), struct.Struct('<I'), struct.Struct('<Q')
_LOG_OFF = struct.Struct('<QQ')


def _s(text: str) -> bytes:
    b = text.encode('utf-8')
    return _U32.pack(len(b)) + b


def _map(d: dict[str, str]) -> bytes:
    body = b''.join(_s(k) + _s(v) for k, v in d.items())
    return _U32.pack(len(body)) + body


def _record(op: int, content: bytes) -> bytes:
    return _REC.pack(op, len(content)) + content


class McapFileWriter:
    """Write one MCAP file to a binary stream (see the module docstring)."""

    def __init__(self, stream: IO[bytes], compression: str = 'zstd', level: int = 3) -> None:
        if compression not in ('', 'zstd', 'lz4'):
            raise ValueError(f"compression must be 'zstd', 'lz4' or '', got {compression!r}")
        self._fh = stream
        self._compression = compression
        if compression == 'zstd':
            import zstandard
            self._compress = zstandard.ZstdCompressor(level=level).compress
        elif compression == 'lz4':
            import lz4.frame
            self._compress = lz4.frame.compress
        else:
            self._compress = bytes
        self._pos = 0
        self._schemas: list[bytes] = []       # Schema record contents, for the summary
        self._channels: list[bytes] = []
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._channel_counts: dict[int, int] = {}
        self._count = 0
        self._start = 0
        self._end = 0
        self._chunks = 0
        self._metadata = 0
        # open chunk
        self._buf = bytearray()
        self._index: dict[int, list[tuple[int, int]]] = {}
        self._cmsgs = 0
        self._cstart = 0
        self._cend = 0

    def _write(self, data: bytes) -> None:
        self._fh.write(data)
        self._pos += len(data)

    def start(self, profile: str = 'ros2', library: str = '') -> None:
        """Write the magic and the Header record."""
        self._write(MAGIC + _record(0x01, _s(profile) + _s(library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """New schema id (1, 2, ...); its record goes into the next chunk and the summary."""
        sid = len(self._schemas) + 1
        content = _U16.pack(sid) + _s(name) + _s(encoding) + _U32.pack(len(data)) + data
        self._schemas.append(content)
        self._buf += _record(0x03, content)
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str]) -> int:
        """New channel id (1, 2, ...); its record goes into the next chunk and the summary."""
        cid = len(self._channels) + 1
        content = (_U16.pack(cid) + _U16.pack(schema_id) + _s(topic) + _s(message_encoding)
                   + _map(metadata))
        self._channels.append(content)
        self._buf += _record(0x04, content)
        return cid

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int,
                    sequence: int = 0) -> None:
        """Append a Message record to the open chunk."""
        buf = self._buf
        idx = self._index.get(channel_id)
        if idx is None:
            idx = self._index[channel_id] = []
        idx.append((log_time, len(buf)))
        buf += _MSG.pack(0x05, 22 + len(data), channel_id, sequence, log_time, publish_time)
        buf += data
        if self._cmsgs == 0:
            self._cstart = self._cend = log_time
        elif log_time < self._cstart:
            self._cstart = log_time
        elif log_time > self._cend:
            self._cend = log_time
        self._cmsgs += 1

    @property
    def message_count(self) -> int:
        """Messages added so far (written chunks and the open one)."""
        return self._count + self._cmsgs

    def time_range(self) -> tuple[int, int] | None:
        """(first, last) log time of the messages added so far, or None."""
        if self._count and self._cmsgs:
            return min(self._start, self._cstart), max(self._end, self._cend)
        if self._count:
            return self._start, self._end
        if self._cmsgs:
            return self._cstart, self._cend
        return None

    @property
    def chunk_bytes(self) -> int:
        """Uncompressed size of the open chunk."""
        return len(self._buf)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a Metadata record now (between chunks) and index it."""
        rec = _record(0x0C, _s(name) + _map(data))
        self._metadata_indexes.append(_U64.pack(self._pos) + _U64.pack(len(rec)) + _s(name))
        self._write(rec)
        self._metadata += 1

    def _finish_chunk(self) -> None:
        if self._cmsgs == 0:
            return
        records = bytes(self._buf)
        comp = self._compress(records)
        chunk_start = self._pos
        content = (_U64.pack(self._cstart) + _U64.pack(self._cend) + _U64.pack(len(records))
                   + _U32.pack(zlib.crc32(records)) + _s(self._compression)
                   + _U64.pack(len(comp)))
        head = _REC.pack(0x06, len(content) + len(comp)) + content
        self._write(head)
        self._write(comp)
        chunk_len = self._pos - chunk_start
        mi_start = self._pos
        offsets = bytearray()
        parts = []
        pos = mi_start
        counts = self._channel_counts
        for cid in sorted(self._index):
            entries = self._index[cid]
            entries.sort()
            body = b''.join(_LOG_OFF.pack(t, o) for t, o in entries)
            rec = _record(0x07, _U16.pack(cid) + _U32.pack(len(body)) + body)
            offsets += _U16.pack(cid) + _U64.pack(pos)
            parts.append(rec)
            pos += len(rec)
            counts[cid] = counts.get(cid, 0) + len(entries)
        self._write(b''.join(parts))
        self._chunk_indexes.append(
            _U64.pack(self._cstart) + _U64.pack(self._cend) + _U64.pack(chunk_start)
            + _U64.pack(chunk_len) + _U32.pack(len(offsets)) + bytes(offsets)
            + _U64.pack(pos - mi_start) + _s(self._compression) + _U64.pack(len(comp))
            + _U64.pack(len(records)))
        if self._count == 0:
            self._start, self._end = self._cstart, self._cend
        else:
            self._start = min(self._start, self._cstart)
            self._end = max(self._end, self._cend)
        self._count += self._cmsgs
        self._chunks += 1
        self._buf = bytearray()
        self._index = {}
        self._cmsgs = 0

    def flush(self) -> None:
        """Write the open chunk (if it has messages) and flush the stream to the OS."""
        self._finish_chunk()
        self._fh.flush()

    def finish(self) -> None:
        """Write the last chunk, DataEnd, the summary and the footer; flush the stream."""
        self._finish_chunk()
        if self._buf:   # schema/channel records never followed by a message
            self._write(bytes(self._buf))
            self._buf = bytearray()
        self._write(_record(0x0F, _U32.pack(0)))
        summary_start = self._pos
        summary = bytearray()
        groups = []

        def group(op: int, contents: list[bytes]) -> None:
            if not contents:
                return
            start = summary_start + len(summary)
            for c in contents:
                summary.extend(_record(op, c))
            groups.append((op, start, summary_start + len(summary) - start))

        group(0x03, self._schemas)
        group(0x04, self._channels)
        counts = b''.join(_U16.pack(k) + _U64.pack(v)
                          for k, v in sorted(self._channel_counts.items()))
        stats = (_U64.pack(self._count) + _U16.pack(len(self._schemas))
                 + _U32.pack(len(self._channels)) + _U32.pack(0) + _U32.pack(self._metadata)
                 + _U32.pack(self._chunks) + _U64.pack(self._start) + _U64.pack(self._end)
                 + _U32.pack(len(counts)) + counts)
        group(0x0B, [stats])
        group(0x08, self._chunk_indexes)
        group(0x0D, self._metadata_indexes)
        offset_start = summary_start + len(summary)
        for op, start, length in groups:
            summary.extend(_record(0x0E, bytes([op]) + _U64.pack(start) + _U64.pack(length)))
        footer_head = _REC.pack(0x02, 20) + _U64.pack(summary_start) + _U64.pack(offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._write(bytes(summary) + footer_head + _U32.pack(crc) + MAGIC)
        self._fh.flush()
