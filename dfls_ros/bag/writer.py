"""rosbag2-compatible MCAP bag writer.

Entry point: :class:`BagWriter`.  It writes what ``ros2 bag record -s mcap`` (Jazzy) writes: a
bag directory ``<bag>/`` with ``metadata.yaml`` (v9) and ``<bag>_0.mcap`` (``_1``, ``_2`` ... on
split).  Each ``.mcap`` has profile ``ros2``, one ``ros2msg`` schema per type (full definition
text with dependencies, see :mod:`dfls_ros.bag.schema`), one ``cdr`` channel per topic with
channel metadata ``offered_qos_profiles`` (v9 YAML) and ``topic_type_hash``, zstd-compressed
chunks, message indexes, a summary and a ``rosbag2`` Metadata record holding the
``metadata.yaml`` text.  Run information goes into extra MCAP Metadata records.

Loss bound
----------
A chunk is finalised and handed to the OS (``flush()``) when it reaches ``chunk_size`` bytes, or
when its first message is ``chunk_interval`` seconds old in log time *or* in wall (monotonic)
time.  Callers that may go quiet call :meth:`BagWriter.flush_if_due` from a timer.  So if the
process is killed (SIGKILL) at most the last ``chunk_interval`` (default 0.5 s) of data is lost;
everything before it is readable by :class:`dfls_ros.bag.reader.BagReader` (which recovers files
without a summary).  Power loss may lose more: data is not ``fsync``-ed unless ``fsync=True``.
"""

from __future__ import annotations

import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import yaml

from dfls_ros.bag.mcap_io import McapFileWriter
from dfls_ros.bag.metadata import (
    METADATA_FILENAME,
    BagMetadata,
    FileInfo,
    TopicMetadata,
    normalize_qos_profiles,
)
from dfls_ros.bag.schema import SchemaError, message_definition
from dfls_ros.bag.schema import type_description_hash as _lookup_type_hash

__all__ = ['BagError', 'BagWriter', 'cdr_length', 'trim_cdr']

LIBRARY = 'dfls_ros.bag'
#: Default chunk size bound (uncompressed bytes).
DEFAULT_CHUNK_SIZE = 1024 * 1024
#: Default chunk age bound (s) -> at most this much data lost on SIGKILL.
DEFAULT_CHUNK_INTERVAL = 0.5
#: Name of the MCAP Metadata record holding run information.
RUN_METADATA_NAME = 'dfls_run'
_MESSAGE_RECORD_OVERHEAD = 31  # opcode, length, channel id, sequence, two times


class BagError(RuntimeError):
    """A bag cannot be written or read (bad path, unknown topic, nothing recoverable...)."""


_CDR_PRIMITIVE_SIZES = {
    'boolean': 1, 'octet': 1, 'char': 1, 'uint8': 1, 'int8': 1, 'uint16': 2, 'int16': 2,
    'uint32': 4, 'int32': 4, 'uint64': 8, 'int64': 8, 'float': 4, 'double': 8,
    'long double': 8, 'wchar': 2,
}


def _align(off: int, n: int) -> int:
    return off + (-off % n)


def _cdr_field(slot: Any, value: Any, off: int) -> int:
    from rosidl_parser.definition import (
        AbstractSequence,
        AbstractString,
        AbstractWString,
        Array,
        BasicType,
        NamespacedType,
    )
    if isinstance(slot, BasicType):
        n = _CDR_PRIMITIVE_SIZES[slot.typename]
        return _align(off, n) + n
    if isinstance(slot, AbstractWString):
        raise NotImplementedError('wstring')
    if isinstance(slot, AbstractString):
        return _align(off, 4) + 4 + len(value.encode('utf-8')) + 1
    if isinstance(slot, NamespacedType):
        return _cdr_struct(value, off)
    if isinstance(slot, (Array, AbstractSequence)):
        if isinstance(slot, AbstractSequence):
            off = _align(off, 4) + 4
        elem = slot.value_type
        if isinstance(elem, BasicType):
            n = _CDR_PRIMITIVE_SIZES[elem.typename]
            return (_align(off, n) + n * len(value)) if len(value) else off
        for v in value:
            off = _cdr_field(elem, v, off)
        return off
    raise NotImplementedError(type(slot).__name__)


def _cdr_struct(msg: Any, off: int) -> int:
    slots = type(msg).SLOT_TYPES
    if not slots:
        return off + 1  # rosidl's structure_needs_at_least_one_member
    for name, slot in zip(msg.get_fields_and_field_types(), slots, strict=True):
        off = _cdr_field(slot, getattr(msg, name), off)
    return off


def cdr_length(msg: Any) -> int:
    """Exact XCDR1 length (bytes, with the 4-byte encapsulation header) of an rclpy message.

    Raises ``NotImplementedError`` for types this walker does not size (``wstring``).
    """
    return 4 + _cdr_struct(msg, 0)


def trim_cdr(data: bytes, msg: Any) -> bytes:
    """Drop stale bytes that ``rclpy.serialization.serialize_message`` leaves after the CDR.

    rclpy (Fast CDR) returns its whole buffer, which can hold tens of bytes past the end of the
    content; strict readers (``rosbags``) reject more than 3 such bytes.  The true length comes
    from walking ``msg`` (:func:`cdr_length`); ``data`` is returned unchanged if it cannot be
    sized.
    """
    try:
        n = cdr_length(msg)
    except (NotImplementedError, KeyError, AttributeError, ValueError, ImportError):
        return data
    return data[:n] if n <= len(data) else data


@dataclass
class _Topic:
    meta: TopicMetadata
    definition: str
    schema_encoding: str
    channel_id: int = -1          # in the current file
    count: int = 0                # messages written


def _qos_yaml(profiles: list[dict[str, Any]]) -> str:
    return yaml.safe_dump(profiles, sort_keys=False, default_flow_style=False) if profiles \
        else ''


class BagWriter:
    """Write a rosbag2 (MCAP) bag directory.

    Parameters
    ----------
    path
        Bag directory to create (must not exist, or be empty, unless ``overwrite``).
    max_bag_size
        Split to a new ``.mcap`` once the current one reaches this many bytes (0: never).  The
        check happens after each chunk, so files overshoot by at most one chunk.
    max_bag_duration
        Split once the current file spans this many seconds of log time (0: never).
    chunk_size
        Finalise a chunk at this many uncompressed bytes.
    chunk_interval
        Finalise a chunk when its first message is this old (s), in log or wall time.
    compression
        ``'zstd'`` (default), ``'lz4'`` or ``''``/``'none'``.
    custom_data
        String map for ``metadata.yaml`` ``custom_data``; also written to every ``.mcap`` as a
        Metadata record named ``dfls_run`` together with ``run_metadata``.
    run_metadata
        Extra run information (profile, controller, parameter files, git revision, seed...).
    file_metadata
        More MCAP Metadata records ``{name: {key: value}}`` written into every file (e.g. the
        text of the parameter files of the run).
    overwrite
        Remove an existing bag at ``path`` (only its ``.mcap`` files and ``metadata.yaml``).
    fsync
        ``os.fsync`` after every chunk (power-loss safety, costs I/O).

    Notes
    -----
    Thread safe: every public method takes one lock.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        max_bag_size: int = 0,
        max_bag_duration: float = 0.0,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        chunk_interval: float = DEFAULT_CHUNK_INTERVAL,
        compression: str = 'zstd',
        custom_data: dict[str, str] | None = None,
        run_metadata: dict[str, str] | None = None,
        file_metadata: dict[str, dict[str, str]] | None = None,
        overwrite: bool = False,
        fsync: bool = False,
    ) -> None:
        if max_bag_size < 0:
            raise ValueError(f'max_bag_size must be >= 0 bytes, got {max_bag_size}')
        if max_bag_duration < 0:
            raise ValueError(f'max_bag_duration must be >= 0 s, got {max_bag_duration}')
        if chunk_size <= 0:
            raise ValueError(f'chunk_size must be > 0 bytes, got {chunk_size}')
        if chunk_interval <= 0:
            raise ValueError(f'chunk_interval must be > 0 s, got {chunk_interval}')
        comp = (compression or '').lower()
        if comp == 'none':
            comp = ''
        if comp not in ('', 'zstd', 'lz4'):
            raise ValueError(f"compression must be 'zstd', 'lz4' or '', got {compression!r}")
        self._compression = comp

        self.path = Path(path)
        self._prepare_dir(overwrite)
        self._max_bag_size = int(max_bag_size)
        self._max_bag_duration_ns = int(max_bag_duration * 1e9)
        self._chunk_size = int(chunk_size)
        self._chunk_interval_ns = int(chunk_interval * 1e9)
        self._fsync = fsync
        self.custom_data = {str(k): str(v) for k, v in (custom_data or {}).items()}
        self.run_metadata = {str(k): str(v) for k, v in (run_metadata or {}).items()}
        self.file_metadata = {str(n): {str(k): str(v) for k, v in d.items()}
                              for n, d in (file_metadata or {}).items()}
        self._lock = threading.Lock()  # never taken re-entrantly
        self._topics: dict[str, _Topic] = {}
        self._files: list[FileInfo] = []
        self._file_index = -1
        self._stream: IO[bytes] | None = None
        self._mcap: McapFileWriter | None = None
        self._schemas: dict[str, int] = {}     # type -> schema id, current file
        self._closed = False
        self._count = 0
        self._file_start_ns: int | None = None
        # current chunk
        self._chunk_bytes = 0
        self._chunk_msgs = 0
        self._chunk_first_log = 0
        self._chunk_open_mono = 0
        self._open_file()

    # ------------------------------------------------------------------ setup
    def _prepare_dir(self, overwrite: bool) -> None:
        p = self.path
        if p.exists() and not p.is_dir():
            raise BagError(f'bag path {p} exists and is not a directory')
        if p.is_dir() and any(p.iterdir()):
            if not overwrite:
                raise BagError(f'bag directory {p} already exists and is not empty '
                               '(choose another output or pass overwrite)')
            for f in list(p.glob('*.mcap')) + [p / METADATA_FILENAME]:
                if f.is_file():
                    f.unlink()
            leftovers = [x.name for x in p.iterdir()]
            if leftovers:
                raise BagError(f'bag directory {p} holds other files {leftovers}; not removing')
        p.mkdir(parents=True, exist_ok=True)

    @property
    def file_paths(self) -> list[Path]:
        """Paths of the ``.mcap`` files written so far."""
        return [self.path / f.path for f in self._files]

    def _open_file(self) -> None:
        self._file_index += 1
        name = f'{self.path.name}_{self._file_index}.mcap'
        self._stream = open(self.path / name, 'wb')  # noqa: SIM115 - closed in _close_file
        self._mcap = McapFileWriter(self._stream, compression=self._compression)
        self._mcap.start(profile='ros2', library=LIBRARY)
        self._files.append(FileInfo(path=name))
        self._schemas = {}
        self._file_start_ns = None
        if self.custom_data or self.run_metadata:
            self._mcap.add_metadata(RUN_METADATA_NAME, {**self.run_metadata, **self.custom_data})
        for name, data in self.file_metadata.items():
            self._mcap.add_metadata(name, data)
        for topic in self._topics.values():
            self._register_channel(topic)
        self._mcap.flush()

    def _register_channel(self, topic: _Topic) -> None:
        assert self._mcap is not None
        schema_id = self._schemas.get(topic.meta.type)
        if schema_id is None:
            schema_id = self._mcap.register_schema(
                name=topic.meta.type, encoding=topic.schema_encoding,
                data=topic.definition.encode('utf-8'))
            self._schemas[topic.meta.type] = schema_id
        topic.channel_id = self._mcap.register_channel(
            topic=topic.meta.name, message_encoding='cdr', schema_id=schema_id,
            metadata={
                'offered_qos_profiles': _qos_yaml(topic.meta.offered_qos_profiles),
                'topic_type_hash': topic.meta.type_description_hash,
            })

    # ------------------------------------------------------------------ topics
    def add_topic(
        self,
        name: str,
        type_name: str,
        offered_qos_profiles: list[dict[str, Any]] | None = None,
        type_description_hash: str | None = None,
        definition: str | None = None,
    ) -> None:
        """Declare a topic (idempotent for the same type).

        Parameters
        ----------
        name, type_name
            Topic name (``/a/b``) and type (``pkg/msg/Type``).
        offered_qos_profiles
            The publishers' QoS as v9 maps (:func:`dfls_ros.bag.metadata.qos_dict`).  Fixed at
            declaration (as rosbag2 does): readers such as ``rosbags`` match each file's channel
            metadata against ``metadata.yaml``, so the two must stay identical.
        type_description_hash
            ``RIHS01_...``; looked up from the installed ``.json`` when ``None``.
        definition
            ``ros2msg`` text; built from the installed ``.msg`` files when ``None``.  A type
            with no installed definition gets an empty schema (as rosbag2 does).

        Raises
        ------
        BagError
            If ``name`` is already declared with another type.
        """
        with self._lock:
            self._check_open()
            existing = self._topics.get(name)
            if existing is not None:
                if existing.meta.type != type_name:
                    raise BagError(f'topic {name} already declared with type '
                                   f'{existing.meta.type}, not {type_name}')
                return
            encoding = 'ros2msg'
            if definition is None:
                try:
                    definition = message_definition(type_name)
                except SchemaError:
                    definition, encoding = '', 'unknown'
            if type_description_hash is None:
                type_description_hash = _lookup_type_hash(type_name)
            topic = _Topic(
                meta=TopicMetadata(
                    name=name, type=type_name,
                    offered_qos_profiles=normalize_qos_profiles(offered_qos_profiles or []),
                    type_description_hash=type_description_hash or ''),
                definition=definition, schema_encoding=encoding)
            self._topics[name] = topic
            self._register_channel(topic)

    @property
    def topics(self) -> dict[str, TopicMetadata]:
        """Declared topics with their running message counts."""
        with self._lock:
            return {t.name: t for t in self._current_metadata().topics}

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._count

    # ------------------------------------------------------------------ writing
    def write(
        self,
        topic: str,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int = 0,
    ) -> None:
        """Append one serialized (CDR) message of a declared topic.

        ``log_time_ns`` is the receive time (ns), ``publish_time_ns`` the send time (defaults
        to ``log_time_ns``), ``sequence`` an optional publisher counter (mod 2**32).
        """
        with self._lock:
            t = self._topics.get(topic)
            mcap = self._mcap
            if t is None or mcap is None:
                self._check_open()
                raise BagError(f'topic {topic!r} was not declared with add_topic()')
            if self._file_start_ns is None:
                self._file_start_ns = log_time_ns
            elif (self._max_bag_duration_ns
                    and log_time_ns - self._file_start_ns >= self._max_bag_duration_ns):
                self._split()
                self._file_start_ns = log_time_ns
                mcap = self._mcap
            n = self._chunk_msgs
            if n == 0:
                self._chunk_first_log = log_time_ns
                self._chunk_open_mono = time.monotonic_ns()
            mcap.add_message(t.channel_id, log_time_ns, data,
                             log_time_ns if publish_time_ns is None else publish_time_ns,
                             sequence & 0xFFFFFFFF)
            self._chunk_msgs = n + 1
            self._chunk_bytes += len(data) + _MESSAGE_RECORD_OVERHEAD
            t.count += 1
            self._count += 1
            if (self._chunk_bytes >= self._chunk_size
                    or log_time_ns - self._chunk_first_log >= self._chunk_interval_ns
                    or (not n & 63 and time.monotonic_ns() - self._chunk_open_mono
                        >= self._chunk_interval_ns)):
                self._finish_chunk()

    def write_message(self, topic: str, msg: Any, log_time_ns: int,
                      publish_time_ns: int | None = None) -> None:
        """Serialize an rclpy message (declaring its topic if needed) and :meth:`write` it."""
        from rclpy.serialization import serialize_message

        if topic not in self._topics:
            cls = type(msg)
            mod = cls.__module__.split('.')
            self.add_topic(topic, f'{mod[0]}/{mod[1]}/{cls.__name__}')
        data = trim_cdr(serialize_message(msg), msg)
        self.write(topic, data, log_time_ns, publish_time_ns)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write an MCAP Metadata record (string map) into the current file."""
        with self._lock:
            self._check_open()
            assert self._mcap is not None
            self._mcap.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def flush_if_due(self) -> bool:
        """Finalise the open chunk if it is ``chunk_interval`` old (wall time); call ~5 Hz."""
        with self._lock:
            if self._closed or self._chunk_msgs == 0:
                return False
            if time.monotonic_ns() - self._chunk_open_mono >= self._chunk_interval_ns:
                self._finish_chunk()
                return True
            return False

    def flush(self) -> None:
        """Finalise the open chunk and hand everything to the OS now."""
        with self._lock:
            if not self._closed:
                self._finish_chunk()

    def _finish_chunk(self) -> None:
        assert self._mcap is not None and self._stream is not None
        self._mcap.flush()  # finalises chunk + message indexes, flushes the stream
        if self._fsync:
            import os
            os.fsync(self._stream.fileno())
        self._chunk_msgs = 0
        self._chunk_bytes = 0
        if self._max_bag_size and self._stream.tell() >= self._max_bag_size:
            self._split()

    def _split(self) -> None:
        self._close_file()
        self._open_file()

    # ------------------------------------------------------------------ closing
    def _update_file_info(self) -> None:
        if self._mcap is None:
            return
        info = self._files[-1]
        info.message_count = self._mcap.message_count
        rng = self._mcap.time_range()
        info.starting_time_ns, info.duration_ns = (rng[0], rng[1] - rng[0]) if rng else (0, 0)

    def _current_metadata(self) -> BagMetadata:
        self._update_file_info()
        topics = []
        for t in self._topics.values():
            meta = TopicMetadata(**vars(t.meta))
            meta.message_count = t.count
            topics.append(meta)
        files = [FileInfo(**vars(f)) for f in self._files]
        used = [f for f in files if f.message_count]
        start = min((f.starting_time_ns for f in used), default=0)
        end = max((f.starting_time_ns + f.duration_ns for f in used), default=0)
        return BagMetadata(
            starting_time_ns=start,
            duration_ns=end - start,
            message_count=self._count,
            topics=topics,
            relative_file_paths=[f.path for f in files],
            files=files,
            custom_data=dict(self.custom_data),
        )

    @property
    def metadata(self) -> BagMetadata:
        """The bag's metadata as it stands now (what :meth:`close` writes)."""
        with self._lock:
            return self._current_metadata()

    def _close_file(self) -> None:
        assert self._mcap is not None and self._stream is not None
        self._update_file_info()
        self._mcap.flush()
        self._mcap.add_metadata('rosbag2', {
            'serialized_metadata': self._current_metadata().to_yaml()})
        self._mcap.finish()
        self._stream.flush()
        if self._fsync:
            import os
            os.fsync(self._stream.fileno())
        self._stream.close()
        self._mcap = None
        self._stream = None
        self._chunk_msgs = 0
        self._chunk_bytes = 0

    def close(self) -> BagMetadata:
        """Finalise the current file (summary, index) and write ``metadata.yaml``.

        Idempotent; returns the final metadata.
        """
        with self._lock:
            if self._closed:
                return self._current_metadata()
            self._close_file()
            self._closed = True
            meta = self._current_metadata()
            meta.write(self.path)
            return meta

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f'bag {self.path} is closed')

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def remove(self) -> None:
        """Close and delete the bag directory (for aborted runs and tests)."""
        self.close()
        shutil.rmtree(self.path, ignore_errors=True)
