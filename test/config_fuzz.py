"""Wrongly typed values in a shipped config file: every leaf (and section) replaced by each of
:data:`WRONG_VALUES`, for the tests that check a loader answers with its own clear error."""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator
from typing import Any

#: values a config file may carry by mistake (YAML: null, text, numbers, lists, mappings)
WRONG_VALUES = (None, "x", "", True, -1, 0, 1e12, float("nan"), float("inf"), [], [1, 2], {},
                {"a": 1})


def leaves(tree: Any, path: tuple = ()) -> Iterator[tuple]:
    """Every key path of a parsed YAML tree, leaves and sections (not the root)."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from leaves(v, (*path, k))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from leaves(v, (*path, i))
    if path:
        yield path


def mutants(tree: Any) -> Iterator[tuple[tuple, Any, Any]]:
    """(path, wrong value, the tree with that value at path), for every path and value."""
    for path in leaves(tree):
        for value in WRONG_VALUES:
            t = copy.deepcopy(tree)
            node = t
            for k in path[:-1]:
                node = node[k]
            node[path[-1]] = value
            yield path, value, t


def unexpected_errors(tree: Any, load: Callable[[Any], Any],
                      allowed: type[BaseException] | tuple = ValueError) -> list[str]:
    """The mutants whose ``load`` raised anything but ``allowed`` (empty: all clean)."""
    bad = []
    for path, value, t in mutants(tree):
        try:
            load(t)
        except allowed:
            pass
        except Exception as exc:  # noqa: BLE001 - what the test reports
            bad.append(f"{'.'.join(map(str, path))} = {value!r}: {type(exc).__name__}: {exc}")
    return bad
