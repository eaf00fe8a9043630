"""ROS 2 message definition text for MCAP schemas (``ros2msg`` encoding).

Entry points: :func:`message_definition` (the full ``ros2msg`` text of a type, built from the
installed ``.msg`` files with all their dependencies), :func:`type_description_hash`
(``RIHS01_<hex>`` from the installed ``.json`` type description) and :func:`find_interface_file`.

Format (the rosbag2 / MCAP ``ros2msg`` convention): the root type's ``.msg`` text first, with no
delimiter; then every dependency, each once, depth first, preceded by a line of 80 ``=`` and a
line ``MSG: pkg/Type``.  The ``.msg`` files are looked up under ``<prefix>/share/<pkg>/msg/`` for
every prefix of ``AMENT_PREFIX_PATH`` and then the running interpreter's prefix (the venv).
"""

from __future__ import annotations

import functools
import json
import os
import re
import sys
from collections.abc import Iterator
from pathlib import Path

__all__ = [
    'DELIMITER',
    'SchemaError',
    'find_interface_file',
    'message_definition',
    'normalize_type_name',
    'type_description_hash',
]

DELIMITER = '=' * 80

#: Built-in field types of the ``.msg`` language (no definition file).
PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring',
})

_NAME = r'[A-Za-z][A-Za-z0-9_]*'
_FULL_RE = re.compile(rf'^({_NAME})/(?:({_NAME})/)?({_NAME})$')
# A field line: optional leading blanks, a type token (pkg/Type, Type, with optional array
# suffix or string bound), blanks, a name.  Comment lines start with '#'.
_FIELD_RE = re.compile(r'^\s*([A-Za-z][A-Za-z0-9_/]*)(?:<=\d+)?(?:\[[^\]]*\])?\s+\S')


class SchemaError(LookupError):
    """A message type name is malformed or its definition file is not installed."""


def normalize_type_name(type_name: str) -> tuple[str, str, str]:
    """Split ``pkg/msg/Type`` or ``pkg/Type`` into ``(pkg, 'msg', Type)``.

    Raises
    ------
    SchemaError
        If ``type_name`` is not a ROS interface name.
    """
    m = _FULL_RE.match(type_name.strip())
    if not m:
        raise SchemaError(f'type_name {type_name!r} is not of the form pkg/msg/Type')
    return m.group(1), m.group(2) or 'msg', m.group(3)


def _prefixes() -> Iterator[Path]:
    seen: set[str] = set()
    for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) + [sys.prefix]:
        if p and p not in seen:
            seen.add(p)
            yield Path(p)


@functools.cache
def find_interface_file(type_name: str, extension: str = '.msg') -> Path:
    """Path of the installed interface file of ``type_name`` (``.msg``, ``.idl`` or ``.json``).

    Raises
    ------
    SchemaError
        If no prefix holds ``share/<pkg>/<ns>/<Type><extension>``.
    """
    pkg, ns, name = normalize_type_name(type_name)
    tried = []
    for prefix in _prefixes():
        path = prefix / 'share' / pkg / ns / f'{name}{extension}'
        if path.is_file():
            return path
        tried.append(str(path))
    raise SchemaError(f'no {extension} definition for {type_name!r}; looked in: {tried}')


def _dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of a ``.msg`` text as ``pkg/Type``, sorted, unique."""
    deps: set[str] = set()
    for line in text.splitlines():
        line = line.split('#', 1)[0]
        m = _FIELD_RE.match(line)
        if not m:
            continue
        token = m.group(1)
        if token in PRIMITIVE_TYPES:
            continue
        if token == 'Header':  # legacy shorthand accepted by rosidl
            deps.add('std_msgs/Header')
        elif '/' in token:
            parts = token.split('/')
            deps.add(f'{parts[0]}/{parts[-1]}')
        else:
            deps.add(f'{package}/{token}')
    return sorted(deps)


@functools.cache
def _read_msg(type_name: str) -> str:
    return find_interface_file(type_name, '.msg').read_text(encoding='utf-8')


@functools.cache
def message_definition(type_name: str) -> str:
    """Full ``ros2msg`` definition text of ``type_name`` (``pkg/msg/Type``).

    Raises
    ------
    SchemaError
        If the type, or one of its dependencies, has no installed ``.msg`` file.
    """
    pkg, _ns, name = normalize_type_name(type_name)
    seen: set[str] = set()

    def append(tname: str, depth: int) -> str:
        if depth > 64:
            raise SchemaError(f'dependency recursion too deep resolving {type_name!r}')
        tpkg = tname.split('/')[0]
        text = _read_msg(tname)
        out = text
        for dep in _dependencies(text, tpkg):
            if dep in seen:
                continue
            seen.add(dep)
            out += f'\n{DELIMITER}\nMSG: {dep}\n' + append(dep, depth + 1)
        return out

    return append(f'{pkg}/{name}', 0)


@functools.cache
def type_description_hash(type_name: str) -> str:
    """``RIHS01_<64 hex>`` hash of ``type_name`` from its installed ``.json``, or ``''``."""
    try:
        path = find_interface_file(type_name, '.json')
        pkg, ns, name = normalize_type_name(type_name)
        full = f'{pkg}/{ns}/{name}'
        for entry in json.loads(path.read_text(encoding='utf-8')).get('type_hashes', []):
            if entry.get('type_name') == full:
                return str(entry.get('hash_string', ''))
    except (SchemaError, OSError, ValueError):
        pass
    return ''
