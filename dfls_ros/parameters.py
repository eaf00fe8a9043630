"""Parameter values in their declared types: the rule every node and the bench driver share.

rclpy types a parameter by its default and raises its own exception for a file's value of
another type (``rate_hz: 10`` for a default of ``10.0`` included). The nodes declare their
parameters with dynamic typing and let :func:`typed_parameter` judge the value: an integer is
taken for a float, a wrong type is a :class:`ParameterError` naming the parameter (the node
exits 2 with one line, not a traceback). No ROS import: usable by any driver.
"""

from __future__ import annotations

from typing import Any

__all__ = ["ParameterError", "typed_parameter"]


class ParameterError(ValueError):
    """A node parameter is missing, of the wrong type or out of range (message names it)."""


_KIND = {bool: "boolean", int: "integer", float: "number", str: "text"}
_ARTICLE = {"integer": "an"}


def typed_parameter(name: str, value: Any, default: Any) -> Any:
    """``value`` as the type of ``default`` (bool, int, float, str or a list of them; an
    integer is accepted for a float); ParameterError naming ``name`` otherwise."""
    def is_a(v: Any, like: Any) -> bool:
        if isinstance(like, bool):
            return isinstance(v, bool)
        if isinstance(like, int):
            return isinstance(v, int) and not isinstance(v, bool)
        if isinstance(like, float):
            return isinstance(v, (int, float)) and not isinstance(v, bool)
        if isinstance(like, str):
            return isinstance(v, str)
        return True

    def as_type(v: Any, like: Any) -> Any:
        return float(v) if isinstance(like, float) else v

    if isinstance(default, (list, tuple)):
        like = default[0] if default else None
        ok = (not isinstance(value, (str, bytes)) and hasattr(value, "__len__")
              and all(is_a(v, like) for v in value))
        if ok:
            return [as_type(v, like) for v in value]
        want = f"a list of {_KIND[type(like)]}s" if type(like) in _KIND else "a list"
    else:
        if is_a(value, default):
            return as_type(value, default)
        kind = _KIND.get(type(default), type(default).__name__)
        want = f"{_ARTICLE.get(kind, 'a')} {kind}"
    raise ParameterError(f"parameter '{name}' must be {want}, got {value!r}")
