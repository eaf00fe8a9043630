"""Plant parameters: ``config/plant.yaml`` -> validated, read-only attribute objects.

The default YAML file is the schema: every parameter has a ``value``, a ``unit`` and a
``meaning``; an override (dict or YAML file of the same nesting) may change values of existing
keys only, so a typo fails loudly instead of being ignored. An override given as a mapping
(``{value: 0.9, unit: "1"}``) must carry the schema's unit. A scenario file is an override file
with the optional top-level ``description`` and ``schedule`` (:mod:`dfls_ros.plant.drift`).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from dfls_ros.paths import config_file
from dfls_ros.plant.drift import (
    DRIFT_GROUPS,
    SCENARIO_KEYS,
    DriftEvent,
    DriftSchedule,
    DriftValues,
    check_range,
    parse_schedule,
)

DEFAULT_FILE = "plant.yaml"

#: Model options: top-level keys holding a name (not a number), with their allowed values and
#: the default. ``thrust_model``: how the plant computes the ducted fan's thrust
#: (:class:`dfls_ros.plant.dfls.DFLSPlant`, docs/plant.md "Thrust relation").
MODEL_OPTIONS: dict[str, tuple[str, ...]] = {"thrust_model": ("fan_speed", "absorbed_power")}


class Section:
    """One read-only group of parameters (attribute access, values in SI)."""

    __slots__ = ("_name", "_values", "_units")

    def __init__(self, name: str, values: dict[str, float], units: dict[str, str]) -> None:
        object.__setattr__(self, "_name", name)
        object.__setattr__(self, "_values", dict(values))
        object.__setattr__(self, "_units", dict(units))

    def __getattr__(self, key: str) -> float:
        try:
            return self._values[key]
        except KeyError:
            raise AttributeError(f"plant parameter '{self._name}.{key}' does not exist") from None

    def __setattr__(self, key: str, value: Any) -> None:
        raise AttributeError("plant parameters are read-only; use overrides when loading")

    def unit(self, key: str) -> str:
        return self._units[key]

    def as_dict(self) -> dict[str, float]:
        return dict(self._values)


class PlantParams:
    """All plant parameters, one :class:`Section` per YAML group (``params.fan.R_tip``)."""

    def __init__(self, tree: Mapping[str, Mapping[str, Mapping[str, Any]]], source: str,
                 schedule: tuple[DriftEvent, ...] = (), description: str = "",
                 thrust_model: str = "fan_speed") -> None:
        if thrust_model not in MODEL_OPTIONS["thrust_model"]:
            raise ValueError(f"thrust_model must be one of {MODEL_OPTIONS['thrust_model']}, "
                             f"got {thrust_model!r}")
        self.thrust_model = thrust_model
        """'fan_speed' (default: BET thrust at the shaft's fan speed) or 'absorbed_power' (the
        paper's section 2.3: the thrust of the fan absorbing the engine's output power)."""
        self.source = source
        self.schedule = tuple(schedule)
        self.description = description
        self._sections: dict[str, Section] = {}
        for sec_name, entries in tree.items():
            values = {k: float(v["value"]) for k, v in entries.items()}
            units = {k: str(v.get("unit", "")) for k, v in entries.items()}
            self._sections[sec_name] = Section(sec_name, values, units)
        self._tree = copy.deepcopy(dict(tree))

    def __getattr__(self, key: str) -> Section:
        sections = self.__dict__.get("_sections", {})
        if key in sections:
            return sections[key]
        raise AttributeError(f"plant parameter group '{key}' does not exist")

    def as_dict(self) -> dict[str, dict[str, float]]:
        """Plain nested {group: {name: value}} (for metadata and hashing)."""
        return {name: sec.as_dict() for name, sec in self._sections.items()}

    def drift_schedule(self) -> DriftSchedule:
        """The drift parameters over scenario time (static values + ``schedule``)."""
        vals = {k: getattr(self, g).as_dict()[k] for g, keys in DRIFT_GROUPS.items()
                for k in keys if g in self._sections}
        return DriftSchedule(DriftValues(**vals), self.schedule)


_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml: ~20x faster
_TREE_CACHE: dict[tuple[str, int, int], Any] = {}


def _read_yaml(path: Path) -> Any:
    try:
        st = path.stat()
        key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
        if key in _TREE_CACHE:  # the base file, read once per process (and per change)
            return copy.deepcopy(_TREE_CACHE[key])
        with open(path, encoding="utf-8") as fh:
            data = yaml.load(fh, Loader=_SAFE_LOADER)
        if len(_TREE_CACHE) >= 16:
            _TREE_CACHE.clear()
        _TREE_CACHE[key] = copy.deepcopy(data)
        return data
    except FileNotFoundError:
        raise ValueError(f"plant parameter file not found: {path}") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"plant parameter file {path} is not valid YAML: {exc}") from None


def _take_options(tree: dict, origin: str, options: dict[str, str]) -> None:
    """Move the model options (:data:`MODEL_OPTIONS`) out of a tree into ``options``."""
    for key, allowed in MODEL_OPTIONS.items():
        if key in tree:
            val = tree.pop(key)
            if val not in allowed:
                raise ValueError(f"{origin}: '{key}' must be one of {', '.join(allowed)}, "
                                 f"got {val!r}")
            options[key] = str(val)


def _apply_overrides(tree: dict, overrides: Mapping[str, Any], origin: str) -> None:
    for group, entries in overrides.items():
        if group in SCENARIO_KEYS or group in MODEL_OPTIONS:
            continue
        if group not in tree:
            raise ValueError(f"{origin}: unknown plant parameter group '{group}' (known: "
                             f"{', '.join(tree)}; scenario keys: {', '.join(SCENARIO_KEYS)})")
        if not isinstance(entries, Mapping):
            raise ValueError(f"{origin}: group '{group}' must be a mapping of parameters")
        for key, val in entries.items():
            if key not in tree[group]:
                raise ValueError(f"{origin}: unknown plant parameter '{group}.{key}' (known: "
                                 f"{', '.join(tree[group])})")
            if isinstance(val, Mapping):
                extra = set(val) - {"value", "unit", "meaning"}
                if extra or "value" not in val:
                    raise ValueError(f"{origin}: '{group}.{key}' as a mapping needs 'value' "
                                     f"(and optionally unit, meaning), got keys {sorted(val)}")
                unit = tree[group][key].get("unit")
                if "unit" in val and str(val["unit"]) != str(unit):
                    raise ValueError(f"{origin}: '{group}.{key}' is in {unit!r}, the override "
                                     f"says {val['unit']!r}")
                val = val["value"]
            elif isinstance(val, (list, tuple)):
                raise ValueError(f"{origin}: '{group}.{key}' = {val!r} must be one number "
                                 f"in {tree[group][key].get('unit')!r}")
            tree[group][key]["value"] = val


def _check_complete(tree: Mapping[str, Any], reference: Mapping[str, Any], origin: str) -> None:
    """A full parameter file other than the shipped one has exactly its groups and keys (a
    missing one would fail deep in the plant, an extra one would be silently unused)."""
    ref = {g: set(e) for g, e in reference.items() if g not in MODEL_OPTIONS}
    have = {g: set(e) for g, e in tree.items()}
    missing = sorted(f"{g}.{k}" for g, keys in ref.items() for k in keys - have.get(g, set()))
    extra = sorted([g for g in have if g not in ref]
                   + [f"{g}.{k}" for g in have if g in ref for k in have[g] - ref[g]])
    if missing or extra:
        what = ([f"missing {', '.join(missing)}"] if missing else []) + (
            [f"unknown {', '.join(extra)}"] if extra else [])
        raise ValueError(f"{origin}: not a complete plant parameter file (compare "
                         f"config/{DEFAULT_FILE}): " + "; ".join(what))


def _validate(tree: Mapping[str, Any], origin: str) -> None:
    if not isinstance(tree, Mapping) or not tree:
        raise ValueError(f"{origin}: expected a mapping of parameter groups")
    for group, entries in tree.items():
        if not isinstance(entries, Mapping):
            raise ValueError(f"{origin}: group '{group}' must be a mapping")
        for key, spec in entries.items():
            if not isinstance(spec, Mapping) or "value" not in spec:
                raise ValueError(f"{origin}: '{group}.{key}' needs a 'value' (and unit, meaning)")
            val = spec["value"]
            if isinstance(val, str):  # PyYAML (YAML 1.1) reads '1.2e-3' without a sign as str
                try:
                    val = spec["value"] = float(val)
                except ValueError:
                    pass
            if isinstance(val, bool) or not isinstance(val, (int, float)):
                raise ValueError(f"{origin}: '{group}.{key}' = {val!r} is not a number")
            if not math.isfinite(float(val)):
                raise ValueError(f"{origin}: '{group}.{key}' = {val!r} is not finite")


def load_plant_params(
    path: str | Path | None = None,
    overrides: Mapping[str, Any] | str | Path | None = None,
    origin: str | None = None,
) -> PlantParams:
    """Load plant parameters.

    Parameters
    ----------
    path
        Full parameter file; default ``config/plant.yaml``.
    overrides
        Dict ``{group: {name: value}}`` or a YAML file of that shape changing existing keys
        (a scenario: also ``description`` and ``schedule``, :mod:`dfls_ros.plant.drift`).
    origin
        Name of a dict's source in error messages (e.g. the file it was read from).

    Raises
    ------
    ValueError
        Missing/invalid file, unknown key, or a non-finite value (the message names it).
    """
    base = Path(path) if path is not None else config_file(DEFAULT_FILE)
    tree = _read_yaml(base)
    options: dict[str, str] = {}
    if isinstance(tree, dict):
        _take_options(tree, str(base), options)
    _validate(tree, str(base))
    default = config_file(DEFAULT_FILE)
    if base.resolve() != default.resolve():
        _check_complete(tree, _read_yaml(default), str(base))
    source = str(base)
    schedule: tuple[DriftEvent, ...] = ()
    description = ""
    name = origin
    origin = source
    if overrides is not None:
        if isinstance(overrides, (str, Path)):
            origin = str(overrides)
            over = _read_yaml(Path(overrides))
            if over is None:
                over = {}
            if not isinstance(over, Mapping):
                raise ValueError(f"{origin}: expected a mapping of parameter groups")
        else:
            origin, over = (name or "overrides"), overrides
        _take_options(dict(over), origin, options)
        _apply_overrides(tree, over, origin)
        _validate(tree, origin)
        schedule = parse_schedule(over.get("schedule"), origin)
        desc = over.get("description", "")
        if not isinstance(desc, str):
            raise ValueError(f"{origin}: 'description' must be a text, got {desc!r}")
        description = desc.strip()
        source += f" + {origin}"
    params = PlantParams(tree, source, schedule, description, **options)
    try:
        check_physical(params)
    except ValueError as exc:
        raise ValueError(f"{origin}: {exc}") from None
    return params


def check_physical(p: PlantParams) -> None:
    """Reject parameter sets that are finite but physically meaningless (clear ValueError)."""
    positive = [
        ("ambient", "p_amb"), ("ambient", "T_amb"), ("ambient", "R_air"), ("manifold", "V_m"),
        ("manifold", "T_m"), ("scavenging", "V_d"), ("scavenging", "eta_del"),
        ("fuel", "tau_film"), ("fuel", "L_th"), ("fuel", "H_u"), ("combustion", "eta_max"),
        ("combustion", "tau_d"), ("crankshaft", "I_engine"), ("transmission", "gear_ratio"),
        ("fan", "R_tip"), ("fan", "I_fan"), ("fan", "rho_air"), ("fan", "area_ratio"),
        ("integration", "h_max"), ("throttle", "d_throttle"),
    ]
    for group, key in positive:
        if getattr(getattr(p, group), key) <= 0.0:
            raise ValueError(f"plant parameter '{group}.{key}' must be > 0")
    if not 0.0 <= p.fuel.X_film < 1.0:
        raise ValueError("plant parameter 'fuel.X_film' must be in [0, 1)")
    if not p.fan.R_hub < p.fan.R_tip:
        raise ValueError("plant parameter 'fan.R_hub' must be below 'fan.R_tip'")
    a = p.actuators
    if not (0.0 <= a.tps_min < a.tps_max <= 100.0):
        raise ValueError("actuator limits need 0 <= tps_min < tps_max <= 100 %")
    if not (0.0 < a.fuel_min < a.fuel_max):
        raise ValueError("actuator limits need 0 < fuel_min < fuel_max")
    if p.ambient.gamma <= 1.0:
        raise ValueError("plant parameter 'ambient.gamma' must be > 1")
    for group, keys in DRIFT_GROUPS.items():
        for key in keys:
            check_range(key, getattr(getattr(p, group), key), f"plant parameter '{group}.{key}'")
