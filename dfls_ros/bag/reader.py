"""rosbag2 (MCAP) bag reader with recovery of truncated and corrupt files.

Entry points: :class:`BagReader` (open a bag directory or one ``.mcap``; iterate
:class:`BagMessage` tuples ``(topic, type, log_time_ns, publish_time_ns, data)`` in log-time
order; :meth:`BagReader.read_messages` deserialises with rclpy), :class:`RecoveryReport`,
:class:`BagError`.

Reading strategy, per ``.mcap`` file:

1. *Intact* file (magic at both ends, footer, summary with a valid CRC): the chunk list comes
   from the summary's ChunkIndex records, schemas/channels/statistics from the summary.  A chunk
   that fails to decompress or fails its CRC while iterating is skipped and reported.
2. *Damaged* file (no summary: the writer was killed, or the file was cut or overwritten): a
   linear scan of the data section from the start, record by record, checking every chunk (size,
   decompression, CRC).  The scan stops at the first bad or incomplete record; everything before
   it is recovered and :attr:`BagReader.report` says how many messages and what log-time span.

The MCAP records are parsed here with :mod:`struct` (the ``mcap`` package's readers stop at the
first error, which is not what recovery needs).
"""

from __future__ import annotations

import heapq
import importlib
import logging
import re
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from dfls_ros.bag.metadata import (
    METADATA_FILENAME,
    BagMetadata,
    FileInfo,
    MetadataError,
    TopicMetadata,
    normalize_qos_profiles,
)
from dfls_ros.bag.writer import RUN_METADATA_NAME, BagError, BagWriter

__all__ = ['BagError', 'BagMessage', 'BagReader', 'DeserializedMessage', 'FileReport',
           'RecoveryReport', 'TopicInfo', 'get_message_class', 'recover_bag']

_log = logging.getLogger(__name__)

MAGIC = b'\x89MCAP0\r\n'
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, \
    0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX = 0x07, 0x08, 0x09, 0x0A
OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = 0x0B, 0x0C, \
    0x0D, 0x0E, 0x0F
_OPNAMES = {1: 'Header', 2: 'Footer', 3: 'Schema', 4: 'Channel', 5: 'Message', 6: 'Chunk',
            7: 'MessageIndex', 8: 'ChunkIndex', 9: 'Attachment', 10: 'AttachmentIndex',
            11: 'Statistics', 12: 'Metadata', 13: 'MetadataIndex', 14: 'SummaryOffset',
            15: 'DataEnd'}
_REC = struct.Struct('<BQ')
_U16 = struct.Struct('<H')
_U32 = struct.Struct('<I')
_U64 = struct.Struct('<Q')
_MSG = struct.Struct('<HIQQ')
_CHUNK_HEAD = struct.Struct('<QQQI')
_FOOTER = struct.Struct('<BQQQI')
_FOOTER_LEN = _FOOTER.size  # 29


class BagMessage(NamedTuple):
    """One recorded message: serialized CDR ``data`` as received."""

    topic: str
    type: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


class DeserializedMessage(NamedTuple):
    """One recorded message deserialised to its rclpy class."""

    topic: str
    msg: Any
    log_time_ns: int
    publish_time_ns: int


@dataclass
class TopicInfo:
    """A topic of the bag: type, publishers' QoS (v9 maps), hash and readable message count."""

    name: str
    type: str
    offered_qos_profiles: list[dict[str, Any]] = field(default_factory=list)
    type_description_hash: str = ''
    message_count: int = 0
    serialization_format: str = 'cdr'


@dataclass
class FileReport:
    """What could be read of one ``.mcap`` file."""

    path: Path
    size: int = 0
    intact: bool = True
    problem: str = ''
    note: str = ''
    readable_bytes: int = 0
    messages: int = 0
    first_log_ns: int | None = None
    last_log_ns: int | None = None
    skipped_chunks: list[str] = field(default_factory=list)

    @property
    def damaged(self) -> bool:
        """True if the file lost data (no summary, or chunks skipped)."""
        return not self.intact or bool(self.skipped_chunks)

    def describe(self) -> str:
        """One human-readable line."""
        span = ''
        if self.first_log_ns is not None and self.last_log_ns is not None:
            span = (f', log time {self.first_log_ns / 1e9:.3f} .. {self.last_log_ns / 1e9:.3f} s'
                    f' ({(self.last_log_ns - self.first_log_ns) / 1e9:.3f} s)')
        if not self.damaged:
            note = f' ({self.note})' if self.note else ''
            return f'{self.path.name}: intact, {self.messages} messages{span}{note}'
        parts = [f'{self.path.name}: DAMAGED']
        if self.problem:
            parts.append(self.problem)
        if not self.intact:
            parts.append(f'recovered {self.messages} messages from the first '
                         f'{self.readable_bytes} of {self.size} bytes{span}')
        for s in self.skipped_chunks:
            parts.append(f'skipped {s}')
        return '; '.join(parts)


@dataclass
class RecoveryReport:
    """Per-file outcome of opening (and iterating) a bag."""

    files: list[FileReport] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)   # bag-level (missing metadata, files)

    @property
    def damaged(self) -> bool:
        """True if anything was lost or missing."""
        return bool(self.problems) or any(f.damaged for f in self.files)

    @property
    def messages(self) -> int:
        """Messages known to be readable."""
        return sum(f.messages for f in self.files)

    def describe(self) -> str:
        """Multi-line human-readable summary."""
        lines = list(self.problems) + [f.describe() for f in self.files]
        return '\n'.join(lines)


# ---------------------------------------------------------------------- record parsing
def _str(buf: memoryview | bytes, off: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    if off + n > len(buf):
        raise ValueError('string runs past record end')
    return bytes(buf[off:off + n]).decode('utf-8'), off + n


def _bytes(buf: memoryview | bytes, off: int, size: struct.Struct = _U32) -> tuple[bytes, int]:
    (n,) = size.unpack_from(buf, off)
    off += size.size
    if off + n > len(buf):
        raise ValueError('byte array runs past record end')
    return bytes(buf[off:off + n]), off + n


def _str_map(buf: memoryview | bytes, off: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    end = off + n
    if end > len(buf):
        raise ValueError('map runs past record end')
    out = {}
    while off < end:
        k, off = _str(buf, off)
        v, off = _str(buf, off)
        out[k] = v
    return out, end


def _u16_u64_map(buf: memoryview | bytes, off: int) -> tuple[dict[int, int], int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    end = off + n
    out = {}
    while off < end:
        (k,) = _U16.unpack_from(buf, off)
        (v,) = _U64.unpack_from(buf, off + 2)
        out[k] = v
        off += 10
    return out, end


@dataclass
class _Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class _Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass
class _ChunkRef:
    file: int
    offset: int            # of the Chunk record (opcode byte)
    length: int            # whole record, opcode + length + content
    start_ns: int
    end_ns: int
    messages: int | None = None   # known after verification


def _parse_schema(c: memoryview) -> _Schema:
    (sid,) = _U16.unpack_from(c, 0)
    name, off = _str(c, 2)
    enc, off = _str(c, off)
    data, _ = _bytes(c, off)
    return _Schema(sid, name, enc, data)


def _parse_channel(c: memoryview) -> _Channel:
    cid, sid = struct.unpack_from('<HH', c, 0)
    topic, off = _str(c, 4)
    enc, off = _str(c, off)
    meta, _ = _str_map(c, off)
    return _Channel(cid, sid, topic, enc, meta)


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == '':
        return data
    if compression == 'zstd':
        import zstandard
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == 'lz4':
        try:
            import lz4.frame
        except ImportError:
            raise ValueError('chunk is lz4-compressed and the lz4 package is missing') from None
        return lz4.frame.decompress(data)
    raise ValueError(f'unknown chunk compression {compression!r}')


def _chunk_records(content: memoryview) -> bytes:
    """Decompressed, CRC-checked records of a Chunk record's content; raises ValueError."""
    if len(content) < _CHUNK_HEAD.size + 4:
        raise ValueError('chunk header incomplete')
    _start, _end, usize, crc = _CHUNK_HEAD.unpack_from(content, 0)
    compression, off = _str(content, _CHUNK_HEAD.size)
    data, _ = _bytes(content, off, _U64)
    try:
        records = _decompress(compression, data, usize)
    except ValueError:
        raise
    except Exception as exc:  # noqa: BLE001 - zstd errors have their own class
        raise ValueError(f'{compression} decompression failed: {exc}') from None
    if len(records) != usize:
        raise ValueError(f'decompressed size {len(records)} != {usize}')
    if crc and zlib.crc32(records) != crc:
        raise ValueError('CRC mismatch')
    return records


def _iter_records(buf: bytes) -> Iterator[tuple[int, memoryview]]:
    mv = memoryview(buf)
    off, n = 0, len(buf)
    while off < n:
        if off + 9 > n:
            raise ValueError('record header incomplete inside chunk')
        op, length = _REC.unpack_from(mv, off)
        off += 9
        if off + length > n:
            raise ValueError(f'{_OPNAMES.get(op, hex(op))} record runs past chunk end')
        yield op, mv[off:off + length]
        off += length


# ---------------------------------------------------------------------- one file
class _McapFile:
    """Index of one ``.mcap`` file: schemas, channels, chunk list, metadata, report."""

    def __init__(self, path: Path, index: int) -> None:
        self.path = path
        self.index = index
        self.schemas: dict[int, _Schema] = {}
        self.channels: dict[int, _Channel] = {}
        self.chunks: list[_ChunkRef] = []
        self.loose: list[tuple[int, int, int, int, bytes]] = []   # unchunked messages
        self.metadata: list[tuple[str, dict[str, str]]] = []
        self.channel_counts: dict[int, int] = {}
        self.profile = ''
        try:
            self._fh = open(path, 'rb')  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise BagError(f'cannot open {path}: {exc}') from None
        self._fh.seek(0, 2)
        self.size = self._fh.tell()
        self.report = FileReport(path=path, size=self.size)
        self._fh.seek(0)
        head = self._fh.read(8)
        if head != MAGIC:
            raise BagError(f'{path} is not an MCAP file (bad magic {head[:8]!r}, '
                           f'{self.size} bytes)')
        if not self._load_summary():
            self._scan()
            self.report.intact = not self.report.problem

    def close(self) -> None:
        self._fh.close()

    def _read(self, offset: int, n: int) -> bytes:
        self._fh.seek(offset)
        return self._fh.read(n)

    # -- intact path
    def _register(self, op: int, c: memoryview) -> None:
        """A Schema or Channel record: add it (a later record with the same id replaces it)."""
        if op == OP_SCHEMA:
            s = _parse_schema(c)
            self.schemas[s.id] = s
        else:
            ch = _parse_channel(c)
            self.channels[ch.id] = ch

    def _load_summary(self) -> bool:
        size = self.size
        if size < 8 + 9 + _FOOTER_LEN + 8:
            self.report.problem = 'file too short to hold a footer'
            return False
        tail = self._read(size - 8 - _FOOTER_LEN, _FOOTER_LEN + 8)
        if tail[-8:] != MAGIC:
            self.report.problem = 'no end magic (file truncated or writer killed)'
            return False
        op, length, summary_start, summary_offset_start, crc = _FOOTER.unpack_from(tail, 0)
        if op != OP_FOOTER or length != 20:
            self.report.problem = 'footer record is corrupt'
            return False
        footer_off = size - 8 - _FOOTER_LEN
        if summary_start == 0:
            return False  # valid file without summary: scan (not damage)
        if not 8 <= summary_start <= footer_off:
            self.report.problem = 'footer points outside the file'
            return False
        summary = self._read(summary_start, footer_off - summary_start)
        if crc:
            calc = zlib.crc32(tail[:_FOOTER_LEN - 4], zlib.crc32(summary))
            if calc != crc:
                self.report.problem = 'summary CRC mismatch'
                return False
        stats_counts: dict[int, int] | None = None
        try:
            for op, c in _iter_records(summary):
                if op in (OP_SCHEMA, OP_CHANNEL):
                    self._register(op, c)
                elif op == OP_CHUNK_INDEX:
                    start, end, coff, clen = struct.unpack_from('<QQQQ', c, 0)
                    self.chunks.append(_ChunkRef(self.index, coff, clen, start, end))
                elif op == OP_STATISTICS:
                    (count,) = _U64.unpack_from(c, 0)
                    first, last = struct.unpack_from('<QQ', c, 8 + 2 + 4 * 4)
                    stats_counts, _ = _u16_u64_map(c, 8 + 2 + 16 + 16)
                    self.report.messages = count
                    if count:
                        self.report.first_log_ns, self.report.last_log_ns = first, last
                elif op == OP_METADATA_INDEX:
                    moff, mlen = struct.unpack_from('<QQ', c, 0)
                    self._read_metadata_at(moff, mlen)
        except (ValueError, struct.error) as exc:
            self.report.problem = f'summary is corrupt ({exc})'
            self.schemas.clear()
            self.channels.clear()
            self.chunks.clear()
            self.metadata.clear()
            return False
        if stats_counts is None or (not self.chunks and self.report.messages):
            # no statistics, or unchunked messages: scan the data section to learn them.
            self.schemas.clear()
            self.channels.clear()
            self.chunks.clear()
            self.metadata.clear()
            return False
        self.channel_counts = dict(stats_counts)
        self.report.readable_bytes = size
        head = self._read(8, 9)
        if len(head) == 9 and head[0] == OP_HEADER:
            (hl,) = _U64.unpack_from(head, 1)
            try:
                self.profile, _ = _str(self._read(17, min(hl, 4096)), 0)
            except (ValueError, struct.error):
                pass
        return True

    def _read_metadata_at(self, offset: int, length: int) -> None:
        rec = self._read(offset, length)
        if len(rec) < 9 or rec[0] != OP_METADATA:
            raise ValueError(f'metadata index points at no Metadata record (offset {offset})')
        c = memoryview(rec)[9:]
        name, off = _str(c, 0)
        data, _ = _str_map(c, off)
        self.metadata.append((name, data))

    # -- damaged path
    def _scan(self) -> None:
        """Linear scan; stops at the first bad record (sets report.problem)."""
        fh, size = self._fh, self.size
        off = 8
        rep = self.report
        rep.messages = 0
        counts: dict[int, int] = {}
        first = last = None
        clean_end = False
        while True:
            if off == size:
                rep.problem = rep.problem or (
                    f'file ends at byte {size} without DataEnd/summary (writer did not finish)')
                break
            if off + 9 > size:
                rep.problem = f'incomplete record header at byte {off} (file truncated)'
                break
            fh.seek(off)
            op, length = _REC.unpack(fh.read(9))
            name = _OPNAMES.get(op)
            if name is None and op < 0x80:
                rep.problem = f'invalid record opcode 0x{op:02x} at byte {off} (corrupt data)'
                break
            if off + 9 + length > size:
                rep.problem = (f'{name or hex(op)} record at byte {off} needs {length} bytes, '
                               f'only {size - off - 9} left (file truncated)')
                break
            if op in (OP_DATA_END, OP_FOOTER):
                clean_end = True
                off += 9 + length
                break
            try:
                if op == OP_CHUNK:
                    content = memoryview(fh.read(length))
                    start, end = struct.unpack_from('<QQ', content, 0)
                    ref = _ChunkRef(self.index, off, 9 + length, start, end, 0)
                    records = _chunk_records(content)
                    for iop, c in _iter_records(records):
                        if iop == OP_MESSAGE:
                            cid, _seq, lt, _pt = _MSG.unpack_from(c, 0)
                            if cid not in self.channels:
                                raise ValueError(f'message on unknown channel {cid}')
                            counts[cid] = counts.get(cid, 0) + 1
                            ref.messages += 1
                            first = lt if first is None else min(first, lt)
                            last = lt if last is None else max(last, lt)
                        elif iop in (OP_SCHEMA, OP_CHANNEL):
                            self._register(iop, c)
                    self.chunks.append(ref)
                elif op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_METADATA, OP_HEADER):
                    c = memoryview(fh.read(length))
                    if op in (OP_SCHEMA, OP_CHANNEL):
                        self._register(op, c)
                    elif op == OP_MESSAGE:
                        cid, seq, lt, pt = _MSG.unpack_from(c, 0)
                        if cid not in self.channels:
                            raise ValueError(f'message on unknown channel {cid}')
                        self.loose.append((lt, pt, cid, seq, bytes(c[_MSG.size:])))
                        counts[cid] = counts.get(cid, 0) + 1
                        first = lt if first is None else min(first, lt)
                        last = lt if last is None else max(last, lt)
                    elif op == OP_METADATA:
                        mname, moff = _str(c, 0)
                        mdata, _ = _str_map(c, moff)
                        self.metadata.append((mname, mdata))
                    else:
                        self.profile, _ = _str(c, 0)
            except (ValueError, struct.error) as exc:
                rep.problem = f'{name} record at byte {off} is corrupt ({exc})'
                break
            off += 9 + length
        rep.readable_bytes = off
        rep.messages = sum(counts.values())
        rep.first_log_ns, rep.last_log_ns = first, last
        if clean_end:
            if rep.problem:
                rep.note = (f'summary unusable: {rep.problem}; index rebuilt by scanning, '
                            'no message lost')
            rep.problem = ''
        self.channel_counts = counts

    # -- reading
    def chunk_messages(self, ref: _ChunkRef) -> list[tuple[int, int, int, int, bytes]]:
        """``(log, publish, channel, sequence, data)`` of one chunk; raises ValueError."""
        rec = self._read(ref.offset, ref.length)
        if len(rec) != ref.length or rec[0] != OP_CHUNK:
            raise ValueError(f'no Chunk record at byte {ref.offset}')
        records = _chunk_records(memoryview(rec)[9:])
        out = []
        unpack = _MSG.unpack_from
        for op, c in _iter_records(records):
            if op == OP_MESSAGE:
                cid, seq, lt, pt = unpack(c, 0)
                out.append((lt, pt, cid, seq, bytes(c[22:])))
            elif op == OP_CHANNEL:
                ch = _parse_channel(c)
                self.channels.setdefault(ch.id, ch)
            elif op == OP_SCHEMA:
                s = _parse_schema(c)
                self.schemas.setdefault(s.id, s)
        return out

    def rosbag2_metadata(self) -> BagMetadata | None:
        """The ``rosbag2`` Metadata record's ``metadata.yaml``, if present and valid."""
        for name, data in self.metadata:
            if name == 'rosbag2' and 'serialized_metadata' in data:
                try:
                    return BagMetadata.from_yaml(data['serialized_metadata'])
                except MetadataError:
                    return None
        return None


def _file_sort_key(p: Path) -> tuple[int, str]:
    m = re.search(r'_(\d+)\.mcap$', p.name)
    return (int(m.group(1)) if m else 0, p.name)


def get_message_class(type_name: str, topic: str = '') -> Any:
    """rclpy message class of ``pkg/msg/Type``.

    Uses ``rosidl_runtime_py.utilities.get_message`` when installed, else imports
    ``pkg.msg`` directly (same result for installed interface packages).

    Raises
    ------
    BagError
        If the type is malformed or not installed.
    """
    try:
        from rosidl_runtime_py.utilities import get_message
    except ImportError:
        get_message = None
    where = f' of topic {topic}' if topic else ''
    try:
        if get_message is not None:
            return get_message(type_name)
        parts = type_name.split('/')
        if len(parts) == 2:
            parts = [parts[0], 'msg', parts[1]]
        if len(parts) != 3 or not all(parts):
            raise ValueError(f'{type_name!r} is not pkg/msg/Type')
        module = importlib.import_module(f'{parts[0]}.{parts[1]}')
        return getattr(module, parts[2])
    except (AttributeError, ImportError, ValueError) as exc:
        raise BagError(f'type {type_name!r}{where} is not installed: {exc}') from None


# ---------------------------------------------------------------------- bag
class BagReader:
    """Read a rosbag2 MCAP bag (directory with ``metadata.yaml``) or a single ``.mcap`` file.

    Parameters
    ----------
    path
        Bag directory or ``.mcap`` file.

    Raises
    ------
    BagError
        If the path does not exist, holds no MCAP file, or nothing at all is readable.

    Notes
    -----
    Damage never raises once something is readable: check :attr:`report` (``report.damaged``,
    ``report.describe()``).  A warning is logged on open when files are damaged.
    Counts in :attr:`topics` are what the files hold (recovered counts for damaged files);
    :attr:`metadata` is ``metadata.yaml`` as written (or rebuilt from the files if missing).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.report = RecoveryReport()
        self._files: list[_McapFile] = []
        self._yaml: BagMetadata | None = None
        if not self.path.exists():
            raise BagError(f'bag {self.path} does not exist')
        paths = self._resolve_files()
        errors = []
        for p in paths:
            try:
                f = _McapFile(p, len(self._files))
            except BagError as exc:
                errors.append(str(exc))
                self.report.problems.append(f'{p.name}: unreadable: {exc}')
                continue
            self._files.append(f)
            self.report.files.append(f.report)
        if not self._files:
            raise BagError(f'bag {self.path}: nothing is readable: ' + '; '.join(errors))
        if self.report.damaged and self.message_count == 0 and not any(
                f.report.intact for f in self._files):
            raise BagError(f'bag {self.path}: nothing is readable:\n{self.report.describe()}')
        self._build_topics()
        if self.report.damaged:
            _log.warning('bag %s is damaged; reading what is recoverable:\n%s',
                         self.path, self.report.describe())

    # -- opening
    def _resolve_files(self) -> list[Path]:
        p = self.path
        if p.is_file():
            if p.name == METADATA_FILENAME:
                self.path = p = p.parent
            else:
                return [p]
        meta_path = p / METADATA_FILENAME
        if meta_path.is_file():
            try:
                self._yaml = BagMetadata.load(p)
            except MetadataError as exc:
                self.report.problems.append(f'metadata.yaml unusable ({exc}); using the .mcap '
                                            'files found in the directory')
        else:
            self.report.problems.append(
                'metadata.yaml missing (the recorder did not finish); using the .mcap files '
                'found in the directory')
        if self._yaml is not None:
            if self._yaml.storage_identifier not in ('mcap', ''):
                raise BagError(f'bag {p}: storage {self._yaml.storage_identifier!r} is not '
                               'supported (only mcap)')
            files = [p / Path(r).name for r in self._yaml.relative_file_paths]
            missing = [f.name for f in files if not f.is_file()]
            if missing:
                self.report.problems.append(f'files listed in metadata.yaml are missing: '
                                            f'{missing}')
            files = [f for f in files if f.is_file()]
            extra = sorted(set(p.glob('*.mcap')) - set(files), key=_file_sort_key)
            if extra and (missing or not files):
                files += extra
            if files:
                return files
        files = sorted(p.glob('*.mcap'), key=_file_sort_key)
        if not files:
            raise BagError(f'bag {p} holds no .mcap file')
        return files

    def _build_topics(self) -> None:
        topics: dict[str, TopicInfo] = {}
        ymeta = self._yaml
        if ymeta is None:
            ymeta = next((m for f in reversed(self._files)
                          if (m := f.rosbag2_metadata()) is not None), None)
        ytopics = {t.name: t for t in (ymeta.topics if ymeta else [])}
        for f in self._files:
            for cid, ch in f.channels.items():
                schema = f.schemas.get(ch.schema_id)
                yt = ytopics.get(ch.topic)
                tname = schema.name if schema else (yt.type if yt else '')
                info = topics.get(ch.topic)
                if info is None:
                    qos: list[dict[str, Any]] = []
                    try:
                        qos = normalize_qos_profiles(ch.metadata.get('offered_qos_profiles'))
                    except MetadataError:
                        pass
                    if not qos and yt is not None:
                        qos = yt.offered_qos_profiles
                    info = TopicInfo(
                        name=ch.topic, type=tname, offered_qos_profiles=qos,
                        type_description_hash=ch.metadata.get('topic_type_hash')
                        or (yt.type_description_hash if yt else ''),
                        serialization_format=ch.message_encoding or 'cdr')
                    topics[ch.topic] = info
                info.message_count += f.channel_counts.get(cid, 0)
        self._topics = topics
        self._meta_source = ymeta

    # -- properties
    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Topics by name, with readable message counts."""
        return self._topics

    @property
    def files(self) -> list[Path]:
        """The ``.mcap`` files opened."""
        return [f.path for f in self._files]

    @property
    def message_count(self) -> int:
        """Messages known to be readable."""
        return sum(f.report.messages for f in self._files)

    @property
    def start_time_ns(self) -> int:
        """First log time (ns), 0 if empty."""
        t = [f.report.first_log_ns for f in self._files if f.report.first_log_ns is not None]
        return min(t) if t else 0

    @property
    def end_time_ns(self) -> int:
        """Last log time (ns), 0 if empty."""
        t = [f.report.last_log_ns for f in self._files if f.report.last_log_ns is not None]
        return max(t) if t else 0

    @property
    def duration_ns(self) -> int:
        """Last minus first log time (ns)."""
        return self.end_time_ns - self.start_time_ns

    @property
    def mcap_metadata(self) -> list[tuple[str, dict[str, str]]]:
        """All MCAP Metadata records ``(name, map)`` of all files, in file order."""
        return [m for f in self._files for m in f.metadata]

    @property
    def run_metadata(self) -> dict[str, str]:
        """The ``dfls_run`` Metadata record (run information), merged over files."""
        out: dict[str, str] = {}
        for name, data in self.mcap_metadata:
            if name == RUN_METADATA_NAME:
                out.update(data)
        return out

    @property
    def custom_data(self) -> dict[str, str]:
        """``custom_data`` of metadata.yaml (or of the embedded copy / run record)."""
        if self._meta_source is not None and self._meta_source.custom_data:
            return dict(self._meta_source.custom_data)
        return self.run_metadata

    @property
    def metadata(self) -> BagMetadata:
        """``metadata.yaml`` as written; rebuilt from the files when missing or damaged."""
        if self._yaml is not None and not self.report.damaged:
            return self._yaml
        topics = [TopicMetadata(name=t.name, type=t.type,
                                serialization_format=t.serialization_format,
                                offered_qos_profiles=t.offered_qos_profiles,
                                type_description_hash=t.type_description_hash,
                                message_count=t.message_count) for t in self._topics.values()]
        files = []
        for f in self._files:
            r = f.report
            st = r.first_log_ns or 0
            files.append(FileInfo(path=f.path.name, starting_time_ns=st,
                                  duration_ns=(r.last_log_ns or st) - st,
                                  message_count=r.messages))
        return BagMetadata(
            starting_time_ns=self.start_time_ns, duration_ns=self.duration_ns,
            message_count=self.message_count, topics=topics,
            relative_file_paths=[f.path for f in files], files=files,
            custom_data=self.custom_data)

    # -- iteration
    def messages(
        self,
        topics: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[BagMessage]:
        """Messages in log-time order (ties: file order), optionally filtered.

        ``topics``: names to keep (None: all); ``start_ns``/``end_ns``: inclusive log-time
        bounds.  Corrupt chunks met on the way are skipped, logged and added to :attr:`report`.
        """
        want = set(topics) if topics is not None else None
        lo = -1 if start_ns is None else start_ns
        hi = 2**64 if end_ns is None else end_ns
        chunks = sorted(
            (c for f in self._files for c in f.chunks if c.end_ns >= lo and c.start_ns <= hi),
            key=lambda c: (c.start_ns, c.file, c.offset))
        # per-file channel -> (topic, type) or None if filtered out
        chan_maps: list[dict[int, tuple[str, str] | None]] = [{} for _ in self._files]

        def resolve(fi: int, cid: int) -> tuple[str, str] | None:
            m = chan_maps[fi]
            if cid in m:
                return m[cid]
            ch = self._files[fi].channels.get(cid)
            val = None
            if ch is not None and (want is None or ch.topic in want):
                info = self._topics.get(ch.topic)
                val = (ch.topic, info.type if info else '')
            m[cid] = val
            return val

        heap: list[tuple[int, int, int, int, int, bytes]] = []
        counter = 0
        for f in self._files:
            for lt, pt, cid, _seq, data in f.loose:
                heap.append((lt, f.index, counter, pt, cid, data))
                counter += 1
        heapq.heapify(heap)
        i, n = 0, len(chunks)
        while True:
            while i < n and (not heap or chunks[i].start_ns <= heap[0][0]):
                ref = chunks[i]
                i += 1
                f = self._files[ref.file]
                try:
                    msgs = f.chunk_messages(ref)
                except (ValueError, struct.error, OSError) as exc:
                    what = f'chunk at byte {ref.offset} ({exc})'
                    if what not in f.report.skipped_chunks:
                        f.report.skipped_chunks.append(what)
                        _log.error('bag %s: %s: skipping corrupt %s', self.path, f.path.name,
                                   what)
                    continue
                for lt, pt, cid, _seq, data in msgs:
                    heapq.heappush(heap, (lt, ref.file, counter, pt, cid, data))
                    counter += 1
            if not heap:
                return
            lt, fi, _c, pt, cid, data = heapq.heappop(heap)
            if lt < lo or lt > hi:
                continue
            tt = resolve(fi, cid)
            if tt is not None:
                yield BagMessage(tt[0], tt[1], lt, pt, data)

    def __iter__(self) -> Iterator[BagMessage]:
        return self.messages()

    def read_messages(
        self,
        topics: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[DeserializedMessage]:
        """Like :meth:`messages`, deserialised with ``rclpy.serialization``.

        Raises
        ------
        BagError
            If a topic's type is not installed (``rosidl_runtime_py`` cannot import it).
        """
        from rclpy.serialization import deserialize_message

        classes: dict[str, Any] = {}
        for m in self.messages(topics, start_ns, end_ns):
            cls = classes.get(m.type)
            if cls is None:
                cls = classes[m.type] = get_message_class(m.type, m.topic)
            yield DeserializedMessage(m.topic, deserialize_message(m.data, cls), m.log_time_ns,
                                      m.publish_time_ns)

    def verify(self) -> RecoveryReport:
        """Read every chunk once (decompress + CRC) so :attr:`report` is complete."""
        for _ in self.messages():
            pass
        return self.report

    def schema_text(self, type_name: str) -> str:
        """The embedded definition text of ``type_name`` ('' if none)."""
        for f in self._files:
            for s in f.schemas.values():
                if s.name == type_name:
                    return s.data.decode('utf-8', 'replace')
        return ''

    def close(self) -> None:
        """Close the files."""
        for f in self._files:
            f.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def recover_bag(src: str | Path, dst: str | Path) -> BagMetadata:
    """Rewrite whatever is readable of bag ``src`` as a complete, indexed bag ``dst``.

    For bags of a killed recorder (no summary, no ``metadata.yaml``), so that tools that need
    both (``rosbags``, ``ros2 bag``) open them.  Topics keep their type, QoS, hash and
    definition; run metadata is copied; a ``dfls_recovery`` Metadata record holds the report.
    Raises :class:`BagError` if nothing is readable or ``dst`` exists.
    """
    with BagReader(src) as r:
        w = BagWriter(dst, custom_data=r.custom_data, run_metadata=r.run_metadata)
        try:
            for t in r.topics.values():
                w.add_topic(t.name, t.type, t.offered_qos_profiles,
                            t.type_description_hash or None, r.schema_text(t.type) or None)
            for m in r.messages():
                w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
            for name, data in r.mcap_metadata:
                if name not in ('rosbag2', RUN_METADATA_NAME):
                    w.add_metadata(name, data)
            w.add_metadata('dfls_recovery', {'source': str(src), 'report': r.report.describe()})
        finally:
            meta = w.close()
    return meta
