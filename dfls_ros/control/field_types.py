"""Settings values checked against their dataclass field types, before any range check.

The settings classes (:class:`~dfls_ros.control.qp.MPCSettings`, the estimator's, the
adaptation's, :class:`~dfls_ros.control.ampc.AMPCConfig`) validate ranges and consistency; a value
of the wrong *type* (a text where a weight goes, a number where a pair goes, ``null`` for a
horizon) used to fail inside that validation as a TypeError. :func:`typed_fields` gives every
such value one clear ValueError naming the key and the expected type, and converts the YAML
forms to the field's (``[a, b]`` -> ``(a, b)``, ``8`` -> ``8.0`` for a float).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["typed_fields"]


def typed_fields(cls: type, values: Mapping[str, Any], where: str) -> dict[str, Any]:
    """``values`` with each known field's value checked against (and converted to) the type
    annotation of ``cls``'s field; unknown keys pass unchanged (the class's ``from_dict``
    names them). Raises ValueError ``"<where>.<key> must be <type>, got <value>"``."""
    if not isinstance(values, Mapping):
        raise ValueError(f"{where} must be a mapping of settings, got {values!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    out = dict(values)
    for key, value in values.items():
        if key in names:
            out[key] = _convert(value, hints[key], f"{where}.{key}" if where else str(key))
    return out


def _describe(hint: Any) -> str:
    if hint is type(None):
        return "null"
    if isinstance(hint, type):
        return {float: "a number", int: "an integer", bool: "true or false",
                str: "a text"}.get(hint, f"a mapping of {hint.__name__} settings")
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0])}"
        return f"a list of {len(args)} ({', '.join(_describe(a) for a in args)})"
    if origin is dict:
        return f"a mapping to {_describe(args[1])}"
    return str(hint)


def _convert(value: Any, hint: Any, name: str) -> Any:
    def bad() -> ValueError:
        return ValueError(f"{name} must be {_describe(hint)}, got {value!r}")

    if hint is Any:
        return value
    if hint is type(None):
        if value is None:
            return None
        raise bad()
    if dataclasses.is_dataclass(hint):  # a nested settings section: its own from_dict
        if value is None or isinstance(value, Mapping):
            return value
        raise bad()
    if hint is bool:
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        raise bad()
    if isinstance(value, (bool, np.bool_)) and hint in (int, float):
        raise bad()
    if hint is int:
        if isinstance(value, numbers.Integral):
            return int(value)
        if isinstance(value, numbers.Real) and float(value).is_integer():
            return int(value)
        raise bad()
    if hint is float:
        if not isinstance(value, numbers.Real) or math.isnan(value):
            raise bad()
        return float(value)
    if hint is str:
        if isinstance(value, str):
            return value
        raise bad()
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        if len(options) == 1:  # optional: the one type's own message (names inner keys)
            return _convert(value, options[0], name)
        for option in options:
            try:
                return _convert(value, option, name)
            except ValueError:
                continue
        raise bad()
    if origin is tuple:
        if isinstance(value, np.ndarray):
            value = value.tolist() if value.ndim else value.item()
        if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence):
            raise bad()
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{name}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise bad()
        return tuple(_convert(v, a, f"{name}[{i}]") for i, (v, a) in enumerate(
            zip(value, args, strict=True)))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise bad()
        return {_convert(k, args[0], name): _convert(v, args[1], f"{name}.{k}")
                for k, v in value.items()}
    return value  # a type this check does not know: the class validates it
