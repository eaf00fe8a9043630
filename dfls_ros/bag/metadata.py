"""rosbag2 ``metadata.yaml`` (version 9) writer and reader.

Entry points: :class:`BagMetadata` (``to_yaml`` / ``from_yaml`` / ``write`` / ``load``),
:class:`TopicMetadata`, :class:`FileInfo`, :func:`qos_dict`, :func:`normalize_qos_profiles`.

The layout follows rosbag2 Jazzy: one top-level key ``rosbag2_bagfile_information`` whose keys
come in rosbag2's order.  ``offered_qos_profiles`` is (v9) a YAML sequence of maps with string
enums; older bags (v<9) hold one YAML string with integer enums, which :func:`from_yaml`
normalises to the v9 form.  Times are integer nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

__all__ = [
    'DURABILITY_NAMES',
    'HISTORY_NAMES',
    'LIVELINESS_NAMES',
    'METADATA_FILENAME',
    'RELIABILITY_NAMES',
    'BagMetadata',
    'FileInfo',
    'MetadataError',
    'TopicMetadata',
    'duration_dict',
    'normalize_qos_profiles',
    'qos_dict',
]

METADATA_FILENAME = 'metadata.yaml'
VERSION = 9
#: rmw "infinite" duration (INT64_MAX ns) as rosbag2 writes it.
INFINITE_NS = 2**63 - 1

# rmw enum values (rmw/types.h) -> the v9 strings.
HISTORY_NAMES = {0: 'system_default', 1: 'keep_last', 2: 'keep_all', 3: 'unknown'}
RELIABILITY_NAMES = {0: 'system_default', 1: 'reliable', 2: 'best_effort', 3: 'unknown',
                4: 'best_available'}
DURABILITY_NAMES = {0: 'system_default', 1: 'transient_local', 2: 'volatile', 3: 'unknown',
               4: 'best_available'}
LIVELINESS_NAMES = {0: 'system_default', 1: 'automatic', 2: 'manual_by_node', 3: 'manual_by_topic',
               4: 'unknown', 5: 'best_available'}


class MetadataError(ValueError):
    """``metadata.yaml`` is missing a key, has a bad value or an unsupported version."""


def duration_dict(ns: int) -> dict[str, int]:
    """``{sec, nsec}`` of a duration in ns (rmw convention, ``nsec`` in [0, 1e9))."""
    ns = int(ns)
    return {'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}


def qos_dict(
    *,
    history: str = 'keep_last',
    depth: int = 10,
    reliability: str = 'reliable',
    durability: str = 'volatile',
    deadline_ns: int = 0,
    lifespan_ns: int = 0,
    liveliness: str = 'automatic',
    liveliness_lease_duration_ns: int = 0,
    avoid_ros_namespace_conventions: bool = False,
) -> dict[str, Any]:
    """One v9 ``offered_qos_profiles`` entry (durations in ns, 0 = unspecified)."""
    return {
        'history': history,
        'depth': int(depth),
        'reliability': reliability,
        'durability': durability,
        'deadline': duration_dict(deadline_ns),
        'lifespan': duration_dict(lifespan_ns),
        'liveliness': liveliness,
        'liveliness_lease_duration': duration_dict(liveliness_lease_duration_ns),
        'avoid_ros_namespace_conventions': bool(avoid_ros_namespace_conventions),
    }


def _enum(value: Any, table: dict[int, str]) -> str:
    if isinstance(value, bool):
        return 'unknown'
    if isinstance(value, int):
        return table.get(value, 'unknown')
    value = str(value).strip().lower()
    return value if value in table.values() else 'unknown'


def _dur(value: Any) -> dict[str, int]:
    if isinstance(value, dict):
        return {'sec': int(value.get('sec', 0)), 'nsec': int(value.get('nsec', 0))}
    return {'sec': 0, 'nsec': 0}


def normalize_qos_profiles(value: Any) -> list[dict[str, Any]]:
    """v9 list of QoS maps from any rosbag2 form (list of maps, or a YAML string, v<9)."""
    if value is None or value == '':
        return []
    if isinstance(value, str):
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise MetadataError(f'offered_qos_profiles is not valid YAML: {exc}') from None
        if value is None:
            return []
    if isinstance(value, dict):
        value = [value]
    if not isinstance(value, list):
        raise MetadataError(f'offered_qos_profiles must be a list, got {type(value).__name__}')
    out = []
    for item in value:
        if not isinstance(item, dict):
            raise MetadataError(f'offered_qos_profiles entry is not a map: {item!r}')
        out.append({
            'history': _enum(item.get('history', 3), HISTORY_NAMES),
            'depth': int(item.get('depth', 0)),
            'reliability': _enum(item.get('reliability', 3), RELIABILITY_NAMES),
            'durability': _enum(item.get('durability', 3), DURABILITY_NAMES),
            'deadline': _dur(item.get('deadline')),
            'lifespan': _dur(item.get('lifespan')),
            'liveliness': _enum(item.get('liveliness', 4), LIVELINESS_NAMES),
            'liveliness_lease_duration': _dur(item.get('liveliness_lease_duration')),
            'avoid_ros_namespace_conventions': bool(
                item.get('avoid_ros_namespace_conventions', False)),
        })
    return out


@dataclass
class TopicMetadata:
    """One entry of ``topics_with_message_count``."""

    name: str
    type: str
    serialization_format: str = 'cdr'
    offered_qos_profiles: list[dict[str, Any]] = field(default_factory=list)
    type_description_hash: str = ''
    message_count: int = 0

    def to_dict(self) -> dict[str, Any]:
        """The rosbag2 map ``{topic_metadata: {...}, message_count: N}``."""
        return {
            'topic_metadata': {
                'name': self.name,
                'type': self.type,
                'serialization_format': self.serialization_format,
                'offered_qos_profiles': [dict(q) for q in self.offered_qos_profiles],
                'type_description_hash': self.type_description_hash,
            },
            'message_count': int(self.message_count),
        }


@dataclass
class FileInfo:
    """One entry of ``files``: a storage file, its first log time and span (ns)."""

    path: str
    starting_time_ns: int = 0
    duration_ns: int = 0
    message_count: int = 0

    def to_dict(self) -> dict[str, Any]:
        """The rosbag2 map of one ``files`` entry."""
        return {
            'path': self.path,
            'starting_time': {'nanoseconds_since_epoch': int(self.starting_time_ns)},
            'duration': {'nanoseconds': int(self.duration_ns)},
            'message_count': int(self.message_count),
        }


@dataclass
class BagMetadata:
    """Content of ``metadata.yaml`` (rosbag2 ``BagMetadata``), times in ns.

    ``duration_ns`` is last log time minus first log time (rosbag2 convention, so a bag with one
    message has duration 0).
    """

    starting_time_ns: int = 0
    duration_ns: int = 0
    message_count: int = 0
    topics: list[TopicMetadata] = field(default_factory=list)
    relative_file_paths: list[str] = field(default_factory=list)
    files: list[FileInfo] = field(default_factory=list)
    custom_data: dict[str, str] = field(default_factory=dict)
    version: int = VERSION
    storage_identifier: str = 'mcap'
    compression_format: str = ''
    compression_mode: str = ''
    ros_distro: str = 'jazzy'

    @property
    def end_time_ns(self) -> int:
        """Last log time (ns)."""
        return self.starting_time_ns + self.duration_ns

    def topic(self, name: str) -> TopicMetadata | None:
        """The entry of topic ``name``, or ``None``."""
        return next((t for t in self.topics if t.name == name), None)

    def to_dict(self) -> dict[str, Any]:
        """The full document, keys in rosbag2's order."""
        return {'rosbag2_bagfile_information': {
            'version': int(self.version),
            'storage_identifier': self.storage_identifier,
            'duration': {'nanoseconds': int(self.duration_ns)},
            'starting_time': {'nanoseconds_since_epoch': int(self.starting_time_ns)},
            'message_count': int(self.message_count),
            'topics_with_message_count': [t.to_dict() for t in self.topics],
            'compression_format': self.compression_format,
            'compression_mode': self.compression_mode,
            'relative_file_paths': list(self.relative_file_paths),
            'files': [f.to_dict() for f in self.files],
            'custom_data': {str(k): str(v) for k, v in self.custom_data.items()},
            'ros_distro': self.ros_distro,
        }}

    def to_yaml(self) -> str:
        """YAML text of :meth:`to_dict`."""
        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=False,
                              allow_unicode=True, width=1000)

    def write(self, bag_dir: str | Path) -> Path:
        """Write ``<bag_dir>/metadata.yaml`` atomically (temp file + rename); returns its path."""
        path = Path(bag_dir) / METADATA_FILENAME
        tmp = path.with_name(path.name + '.tmp')
        tmp.write_text(self.to_yaml(), encoding='utf-8')
        tmp.replace(path)
        return path

    @classmethod
    def from_yaml(cls, text: str) -> BagMetadata:
        """Parse a rosbag2 ``metadata.yaml`` text (versions 1..9).

        Raises
        ------
        MetadataError
            On invalid YAML, a missing required key or a version above 9.
        """
        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise MetadataError(f'metadata.yaml is not valid YAML: {exc}') from None
        if not isinstance(doc, dict) or 'rosbag2_bagfile_information' not in doc:
            raise MetadataError('metadata.yaml has no rosbag2_bagfile_information key')
        info = doc['rosbag2_bagfile_information']
        try:
            version = int(info['version'])
            if version > VERSION:
                raise MetadataError(f'metadata.yaml version {version} is newer than {VERSION}')
            topics = []
            for entry in info.get('topics_with_message_count') or []:
                tm = entry['topic_metadata']
                topics.append(TopicMetadata(
                    name=str(tm['name']),
                    type=str(tm['type']),
                    serialization_format=str(tm.get('serialization_format', 'cdr')),
                    offered_qos_profiles=normalize_qos_profiles(tm.get('offered_qos_profiles')),
                    type_description_hash=str(tm.get('type_description_hash') or ''),
                    message_count=int(entry.get('message_count', 0)),
                ))
            files = [
                FileInfo(
                    path=str(f['path']),
                    starting_time_ns=int(f['starting_time']['nanoseconds_since_epoch']),
                    duration_ns=int(f['duration']['nanoseconds']),
                    message_count=int(f['message_count']),
                )
                for f in info.get('files') or []
            ]
            return cls(
                version=version,
                storage_identifier=str(info.get('storage_identifier', '')),
                duration_ns=int(info['duration']['nanoseconds']),
                starting_time_ns=int(info['starting_time']['nanoseconds_since_epoch']),
                message_count=int(info['message_count']),
                topics=topics,
                compression_format=str(info.get('compression_format') or ''),
                compression_mode=str(info.get('compression_mode') or ''),
                relative_file_paths=[str(p) for p in info.get('relative_file_paths') or []],
                files=files,
                custom_data={str(k): str(v) for k, v in (info.get('custom_data') or {}).items()},
                ros_distro=str(info.get('ros_distro') or ''),
            )
        except KeyError as exc:
            raise MetadataError(f'metadata.yaml is missing key {exc}') from None
        except (TypeError, ValueError, AttributeError) as exc:
            if isinstance(exc, MetadataError):
                raise
            raise MetadataError(f'metadata.yaml has an invalid value: {exc}') from None

    @classmethod
    def load(cls, bag_dir: str | Path) -> BagMetadata:
        """Read ``<bag_dir>/metadata.yaml`` (or the given file path)."""
        path = Path(bag_dir)
        if path.is_dir():
            path = path / METADATA_FILENAME
        try:
            text = path.read_text(encoding='utf-8')
        except OSError as exc:
            raise MetadataError(f'cannot read {path}: {exc}') from None
        except UnicodeDecodeError as exc:
            raise MetadataError(f'{path} is not UTF-8 text: {exc}') from None
        return cls.from_yaml(text)
