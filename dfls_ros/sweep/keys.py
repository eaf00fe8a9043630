"""What identifies a run: canonical JSON, content hashes, and a run's AMPC settings mapping.

Every module of the sweep takes these from here (spec, worker, graph, engine, repro), so none of
them has to import another for them.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
from typing import Any

import yaml

__all__ = ["ampc_settings", "canonical", "sha"]


def canonical(obj: Any) -> str:
    """Canonical JSON (sorted keys, no spaces): the text every hash is taken of."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def sha(text: str) -> str:
    """sha256 hex digest of a text."""
    return hashlib.sha256(text.encode()).hexdigest()


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


@functools.lru_cache(maxsize=16)
def _parsed(text: str) -> Any:
    return yaml.safe_load(text) or {}


def ampc_settings(base_text: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The run's AMPC settings mapping: the base file's YAML with the design point merged in
    (the base parsed once per text: a campaign asks for it once per run)."""
    data = _parsed(base_text)
    if not isinstance(data, dict):
        raise ValueError("the base AMPC settings must be a mapping")
    return _merge(copy.deepcopy(data), overrides)
