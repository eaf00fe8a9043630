"""Bag -> time-aligned numpy signals, through the bench interface contract.

Entry points: :func:`extract_bag` (a bag directory or ``.mcap`` -> :class:`BagSignals`),
:func:`reference_at` (the reference value at given times from preview messages),
:func:`parse_controller_status` (the controller's ``/diagnostics`` entry), :class:`AnalysisError`.

Only :mod:`dfls_ros.interface` knows topic names and fields: signals are found by their contract
names (``thrust``, ``lambda``, ``engine_speed``, ``throttle_cmd``, ``thrust_ref`` ...), and every
message is decoded with :meth:`BenchInterface.decode` / :meth:`BenchInterface.decode_trajectory`.

Time alignment
--------------
* Clock: the bag's log time (receive time on the recorder's clock; simulated time when the graph
  runs on ``/clock``) for every sampled topic, since not every contract type has a header. The
  reference previews are placed by their own absolute point times (``header.stamp +
  time_from_start``), which are on the same clock as the publishers.
* Time origin ``t = 0``: the profile's start, i.e. the stamp on ``/dfls/sim/profile_start``
  (``std_msgs/Header``, latched by ``reference_profile``) when the bag has it, else the stamp of
  the first reference preview. ``t_skip`` of the metrics counts from there; samples before it
  (the graph idling before ``~/start``) are not analysed.
* Grid: the log times of the thrust measurements (the controlled output), from the first instant
  at which thrust, lambda, the reference and the inputs are all known, to the last thrust sample.
* Every other sampled signal is a zero-order hold: the latest sample received at or before the
  grid time (the command in force, the last lambda reading ...); NaN before its first sample.
* Reference: for a grid time ``t``, the latest preview stamped at or before ``t`` that has a point
  at or before ``t`` gives its last such point (so a preview whose first point is at
  ``stamp + dt``, as :meth:`dfls_ros.profiles.Profile.preview` builds them, yields the profile's
  value at ``t`` from the previous preview); when no preview has such a point, the first point of
  the latest preview stamped at or before ``t``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dfls_ros.interface import BenchInterface, load_interface, stamp_to_ns

__all__ = [
    "AnalysisError",
    "BagSignals",
    "CONTROLLER_STATUS_NAME",
    "DIAGNOSTICS_TOPIC",
    "PROFILE_START_TOPIC",
    "ControllerStatus",
    "Preview",
    "TopicStats",
    "extract_bag",
    "parse_controller_status",
    "reference_at",
    "total_fallbacks",
]

_log = logging.getLogger(__name__)

#: ROS-wide diagnostics topic (not part of the bench contract).
DIAGNOSTICS_TOPIC = "/diagnostics"
DIAGNOSTICS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
#: Latched profile start marker of ``reference_profile`` (not part of the bench contract: a bag
#: without it falls back to the first preview's stamp).
PROFILE_START_TOPIC = "/dfls/sim/profile_start"
PROFILE_START_TYPE = "std_msgs/msg/Header"
#: ``DiagnosticStatus.name`` of the controller's entry.
CONTROLLER_STATUS_NAME = "ampc_controller"

#: Signals without which no tracking metric exists (contract signal names).
REQUIRED_SIGNALS = ("thrust", "lambda", "thrust_ref", "lambda_ref")
#: How many older previews to look back through for a point at or before ``t``.
_PREVIEW_LOOKBACK = 8


class AnalysisError(ValueError):
    """A bag cannot be analysed (missing/unreadable, or lacking the contract's topics)."""


# ------------------------------------------------------------------------ diagnostics
@dataclass(frozen=True)
class ControllerStatus:
    """One ``ampc_controller`` diagnostics entry (missing keys -> NaN / -1 / '')."""

    solve_ms: float
    fallbacks: int          # cumulative since the controller started; -1 if absent
    qp_status: str
    level: int              # 0 OK, 1 WARN, 2 ERROR, 3 STALE
    cpu_ms: float = float("nan")   # process CPU time of the step, if reported
    controller: str = ""           # controller name, if reported
    mode: str = ""


def _to_float(text: Any) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return float("nan")


def _to_int(text: Any, default: int = -1) -> int:
    v = _to_float(text)
    return int(v) if math.isfinite(v) else default


def _level(raw: Any) -> int:
    if isinstance(raw, (bytes, bytearray)):
        return raw[0] if raw else 0
    return _to_int(raw, 0)


def _status_matches(name: str, target: str) -> bool:
    n = name.strip()
    # "ampc_controller", "ampc_controller: AMPC" (diagnostic_updater), "/dfls/ampc_controller"
    head = n.split(":", 1)[0].strip()
    return target in (n, head, n.rsplit("/", 1)[-1], head.rsplit("/", 1)[-1])


def parse_controller_status(msg: Any, name: str = CONTROLLER_STATUS_NAME
                            ) -> ControllerStatus | None:
    """The controller's entry of a ``diagnostic_msgs/DiagnosticArray``, parsed by key name.

    The status named ``name`` (also accepted: ``name: ...`` and ``.../name``); failing that, the
    first status that has a ``solve_ms`` key. Keys: ``solve_ms`` [ms], ``fallbacks`` (cumulative
    count), ``qp_status``, ``level`` (else the status' own level), optional ``cpu_ms`` (or
    ``solve_cpu_ms``), ``controller``, ``mode``. None if no entry matches.
    """
    chosen = None
    fallback = None
    for st in getattr(msg, "status", ()):
        values = {str(kv.key): str(kv.value) for kv in getattr(st, "values", ())}
        if _status_matches(str(getattr(st, "name", "")), name):
            chosen = (st, values)
            break
        if fallback is None and "solve_ms" in values:
            fallback = (st, values)
    chosen = chosen or fallback
    if chosen is None:
        return None
    st, values = chosen
    level = _level(values["level"]) if "level" in values else _level(getattr(st, "level", 0))
    return ControllerStatus(
        solve_ms=_to_float(values.get("solve_ms")),
        fallbacks=_to_int(values.get("fallbacks"), -1),
        qp_status=values.get("qp_status", ""),
        level=level,
        cpu_ms=_to_float(values.get("cpu_ms", values.get("solve_cpu_ms"))),
        controller=values.get("controller", ""),
        mode=values.get("mode", ""),
    )


def total_fallbacks(cumulative: Sequence[int]) -> int:
    """Fallbacks over a run from the controller's cumulative counter samples.

    Tolerates a restart (the counter dropping back): increments are summed and a drop counts the
    new value as fresh fallbacks. Samples < 0 (key absent) are ignored.
    """
    c = [int(x) for x in cumulative if x >= 0]
    if not c:
        return 0
    total = c[0]
    for prev, cur in zip(c, c[1:], strict=False):
        total += cur - prev if cur >= prev else cur
    return int(total)


# ------------------------------------------------------------------------ reference
@dataclass
class Preview:
    """One preview message: stamp, absolute point times [ns], values (n, joints)."""

    stamp_ns: int
    times_ns: np.ndarray
    values: np.ndarray


def reference_at(previews: Sequence[Preview], t_ns: np.ndarray) -> np.ndarray:
    """Reference values at times ``t_ns`` from previews (see the module docstring's rule).

    ``previews`` must be sorted by stamp. Returns (len(t_ns), joints); NaN where no preview is
    stamped at or before the time.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    joints = next((p.values.shape[1] for p in previews if p.values.size), 1)
    out = np.full((t_ns.size, joints), np.nan)
    usable = [p for p in previews if p.values.size]
    if not usable:
        return out
    stamps = np.array([p.stamp_ns for p in usable], dtype=np.int64)
    latest = np.searchsorted(stamps, t_ns, side="right") - 1
    for k, (t, i) in enumerate(zip(t_ns, latest, strict=True)):
        if i < 0:
            continue
        for j in range(i, max(-1, i - _PREVIEW_LOOKBACK), -1):
            p = usable[j]
            m = int(np.searchsorted(p.times_ns, t, side="right")) - 1
            if m >= 0:
                out[k] = p.values[m]
                break
        else:
            out[k] = usable[i].values[0]
    return out


# ------------------------------------------------------------------------ bag -> signals
@dataclass
class TopicStats:
    """What a bag holds of one topic."""

    topic: str
    type: str
    count: int = 0
    decode_errors: int = 0
    first_s: float = float("nan")   # relative to t0
    last_s: float = float("nan")
    max_gap_s: float = float("nan")

    @property
    def rate_hz(self) -> float:
        span = self.last_s - self.first_s
        return (self.count - 1) / span if self.count > 1 and span > 0 else float("nan")


@dataclass
class BagSignals:
    """Time-aligned signals of one bag, SI units (throttle as a fraction 0..1).

    ``signals`` maps contract signal names (``thrust`` [N], ``lambda``, ``thrust_ref`` [N],
    ``lambda_ref``, ``engine_speed`` [rad/s], ``engine_torque`` [N.m], ``throttle_actual``,
    ``fuel_flow_actual`` [kg/s], ``throttle_cmd``, ``fuel_flow_cmd`` [kg/s],
    ``manifold_pressure`` [Pa] ...) to arrays on the grid ``t`` [s since ``t0_ns``]; a signal
    whose topic is absent is all-NaN.
    """

    path: Path
    label: str
    t0_ns: int
    t: np.ndarray
    signals: dict[str, np.ndarray]
    inputs_source: str                      # 'command' | 'actuators' | ''
    solve_t: np.ndarray                     # diagnostics times [s since t0]
    solve_s: np.ndarray                     # controller compute time per entry [s]
    solve_cpu_s: np.ndarray                 # its CPU time [s] (NaN if not reported)
    fallbacks: int
    controller_diag: dict[str, Any]
    run_metadata: dict[str, str]
    topics: dict[str, TopicStats]
    recovery: str = ""                      # BagReader's recovery report if damaged
    warnings: list[str] = field(default_factory=list)

    def get(self, name: str) -> np.ndarray:
        """Signal ``name`` on the grid (all NaN if the bag lacks it)."""
        return self.signals.get(name, np.full(self.t.size, np.nan))

    @property
    def reference(self) -> np.ndarray:
        """(N, 2) [thrust_ref N, lambda_ref]."""
        return np.column_stack([self.get("thrust_ref"), self.get("lambda_ref")])

    @property
    def output(self) -> np.ndarray:
        """(N, 2) measured [thrust N, lambda]."""
        return np.column_stack([self.get("thrust"), self.get("lambda")])

    @property
    def inputs(self) -> np.ndarray | None:
        """(N, 2) [TPS %, fuel kg/s] (the commands in force, else the measured actuators)."""
        if self.inputs_source == "command":
            return np.column_stack([100.0 * self.get("throttle_cmd"), self.get("fuel_flow_cmd")])
        if self.inputs_source == "actuators":
            return np.column_stack([100.0 * self.get("throttle_actual"),
                                    self.get("fuel_flow_actual")])
        return None


def _hold(times: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Zero-order hold of samples (times sorted) at grid times; NaN before the first."""
    idx = np.searchsorted(times, grid, side="right") - 1
    out = np.full((grid.size,) + values.shape[1:], np.nan)
    ok = idx >= 0
    out[ok] = values[idx[ok]]
    return out


def _open(path: Path) -> Any:
    from dfls_ros.bag.reader import BagError, BagReader

    try:
        return BagReader(path)
    except BagError as exc:
        raise AnalysisError(f"cannot read bag {path}: {exc}") from None
    except (OSError, ValueError) as exc:
        raise AnalysisError(f"cannot read bag {path}: {type(exc).__name__}: {exc}") from None


def extract_bag(
    path: str | Path,
    interface: BenchInterface | None = None,
    label: str | None = None,
    controller_status: str = CONTROLLER_STATUS_NAME,
) -> BagSignals:
    """Read a bag that follows the bench interface contract into :class:`BagSignals`.

    Raises
    ------
    AnalysisError
        The bag does not exist or nothing is readable (with the reader's explanation), it holds
        none of the contract topics, a contract topic has another type, or the signals needed
        for tracking metrics (thrust, lambda, reference) are missing or empty.
    """
    from rclpy.serialization import deserialize_message

    from dfls_ros.bag.reader import BagError, get_message_class

    path = Path(path)
    itf = interface or load_interface()
    reader = _open(path)
    try:
        present = reader.topics
        contract = {n: t for n, t in itf.topics.items() if n in present}
        if not contract:
            have = ", ".join(sorted(present)) or "no topics"
            raise AnalysisError(
                f"bag {path} holds none of the bench interface topics "
                f"({', '.join(sorted(itf.topics))}); it has: {have}")
        for name, topic in contract.items():
            if present[name].type and present[name].type != topic.type:
                raise AnalysisError(
                    f"bag {path}: topic {name} has type {present[name].type}, the bench "
                    f"interface says {topic.type}")
        missing = sorted({itf.topic_of(s).name for s in REQUIRED_SIGNALS} - set(contract))
        if missing:
            raise AnalysisError(
                f"bag {path} lacks the contract topic(s) {', '.join(missing)} needed for the "
                f"tracking metrics; it has: {', '.join(sorted(present))}")
        has_diag = DIAGNOSTICS_TOPIC in present and present[DIAGNOSTICS_TOPIC].type in (
            DIAGNOSTICS_TYPE, "")
        has_start = PROFILE_START_TOPIC in present and present[PROFILE_START_TOPIC].type in (
            PROFILE_START_TYPE, "")
        wanted = list(contract) + ([DIAGNOSTICS_TOPIC] if has_diag else []) + (
            [PROFILE_START_TOPIC] if has_start else [])
        starts_ns: list[int] = []

        classes: dict[str, Any] = {}
        samples: dict[str, list[tuple[int, dict[str, float]]]] = {n: [] for n in contract}
        previews: dict[str, list[Preview]] = {n: [] for n, t in contract.items()
                                              if t.is_trajectory}
        diag: list[tuple[int, ControllerStatus]] = []
        stats = {n: TopicStats(n, present[n].type) for n in wanted}
        log_times: dict[str, list[int]] = {n: [] for n in wanted}
        first_error: dict[str, str] = {}
        try:
            for m in reader.messages(wanted):
                st = stats[m.topic]
                try:
                    cls = classes.get(m.topic)
                    if cls is None:
                        tname = m.type or {DIAGNOSTICS_TOPIC: DIAGNOSTICS_TYPE,
                                           PROFILE_START_TOPIC: PROFILE_START_TYPE}.get(
                                               m.topic) or itf.topic(m.topic).type
                        cls = classes[m.topic] = get_message_class(tname, m.topic)
                    msg = deserialize_message(m.data, cls)
                    if m.topic == PROFILE_START_TOPIC:
                        starts_ns.append(stamp_to_ns(msg.stamp))
                    elif m.topic == DIAGNOSTICS_TOPIC:
                        cs = parse_controller_status(msg, controller_status)
                        if cs is not None:
                            diag.append((m.log_time_ns, cs))
                    elif contract[m.topic].is_trajectory:
                        stamp, times, vals = itf.decode_trajectory(m.topic, msg)
                        previews[m.topic].append(Preview(stamp, times, vals))
                    else:
                        samples[m.topic].append((m.log_time_ns, itf.decode(m.topic, msg)))
                except BagError:
                    raise
                except Exception as exc:  # noqa: BLE001 - corrupt payloads raise anything
                    st.decode_errors += 1
                    first_error.setdefault(m.topic, f"{type(exc).__name__}: {exc}")
                    continue
                st.count += 1
                log_times[m.topic].append(m.log_time_ns)
        except BagError as exc:
            raise AnalysisError(f"bag {path}: {exc}") from None
        recovery = reader.report.describe() if reader.report.damaged else ""
        run_meta = dict(reader.custom_data)
        run_meta.update(reader.run_metadata)
    finally:
        reader.close()

    warnings: list[str] = []
    if recovery:
        warnings.append(f"bag {path} is damaged; analysed what was recoverable:\n{recovery}")
    for n, err in first_error.items():
        warnings.append(f"{n}: {stats[n].decode_errors} message(s) could not be decoded "
                        f"(first: {err})")

    ref_topic = itf.topic_of("thrust_ref")
    ref_previews = sorted(previews[ref_topic.name], key=lambda p: p.stamp_ns)
    thrust_topic = itf.topic_of("thrust").name
    for need in (thrust_topic, itf.topic_of("lambda").name):
        if not samples[need]:
            raise AnalysisError(f"bag {path}: topic {need} has no decodable message"
                                + (f" ({first_error[need]})" if need in first_error else ""))
    if not ref_previews or not any(p.values.size for p in ref_previews):
        raise AnalysisError(f"bag {path}: topic {ref_topic.name} has no reference point"
                            + (f" ({first_error[ref_topic.name]})"
                               if ref_topic.name in first_error else ""))
    starts_ns = [t for t in starts_ns if t > 0]
    t0 = starts_ns[0] if starts_ns else next(p.stamp_ns for p in ref_previews if p.values.size)
    if len(set(starts_ns)) > 1:
        warnings.append(f"{PROFILE_START_TOPIC}: {len(set(starts_ns))} different starts; "
                        "t = 0 at the first")

    # per-topic sample arrays (log time sorted: the reader yields log-time order)
    series: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]] = {}
    for n, rows in samples.items():
        if not rows:
            continue
        times = np.array([r[0] for r in rows], dtype=np.int64)
        series[n] = (times, {s.name: np.array([r[1][s.name] for r in rows])
                             for s in contract[n].signals})

    cmd_topic = itf.topic_of("throttle_cmd").name
    act_topic = itf.topic_of("throttle_actual").name
    inputs_source = ("command" if cmd_topic in series else
                     "actuators" if act_topic in series else "")
    if inputs_source != "command":
        warnings.append(f"{cmd_topic} absent: " + (
            f"the metrics' inputs are the measured actuators ({act_topic})"
            if inputs_source else "no inputs in the metrics (no constraint check on TPS/fuel)"))

    thrust_ns = series[thrust_topic][0]
    starts = [series[itf.topic_of("lambda").name][0][0], t0]
    if inputs_source:
        starts.append(series[cmd_topic if inputs_source == "command" else act_topic][0][0])
    on_grid = thrust_ns >= max(starts)
    grid_ns = thrust_ns[on_grid]
    if grid_ns.size == 0:
        raise AnalysisError(f"bag {path}: no thrust sample after thrust, lambda, reference and "
                            "inputs are all known")

    signals: dict[str, np.ndarray] = {}
    for n, (times, vals) in series.items():
        for name, v in vals.items():
            signals[name] = v[on_grid] if n == thrust_topic else _hold(times, v, grid_ns)
    for tname, plist in previews.items():
        topic = contract[tname]
        plist = sorted(plist, key=lambda p: p.stamp_ns)
        ref = reference_at(plist, grid_ns)
        for j, s in enumerate(topic.signals):
            if j < ref.shape[1]:
                signals[s.name] = ref[:, j]

    # diagnostics (not on the grid: one entry per controller report)
    d_t = np.array([(lt - t0) / 1e9 for lt, _ in diag])
    solve_s = np.array([cs.solve_ms / 1e3 for _, cs in diag])
    solve_cpu_s = np.array([cs.cpu_ms / 1e3 for _, cs in diag])
    ctl_names = sorted({cs.controller for _, cs in diag if cs.controller})
    if ctl_names and not (run_meta.get("controller") or run_meta.get("controller_name")):
        run_meta["controller"] = "+".join(ctl_names)
    fallbacks = total_fallbacks([cs.fallbacks for _, cs in diag])
    qp: dict[str, int] = {}
    levels: dict[str, int] = {}
    modes: dict[str, int] = {}
    for _, cs in diag:
        if cs.mode:
            modes[cs.mode] = modes.get(cs.mode, 0) + 1
        if cs.qp_status:
            qp[cs.qp_status] = qp.get(cs.qp_status, 0) + 1
        key = {0: "ok", 1: "warn", 2: "error", 3: "stale"}.get(cs.level, str(cs.level))
        levels[key] = levels.get(key, 0) + 1
    if not diag:
        warnings.append(f"no '{controller_status}' entry on {DIAGNOSTICS_TOPIC}: compute times "
                        "are NaN and fallbacks 0")
    controller_diag = {
        "steps": int(series[cmd_topic][0].size) if cmd_topic in series else 0,
        "fallbacks": fallbacks,
        "diagnostics": len(diag),
        "qp_status": qp,
        "levels": levels,
        "modes": modes,
    }

    for n, st in stats.items():
        lt = np.asarray(log_times[n], dtype=np.int64)
        if lt.size:
            rel = (lt - t0) / 1e9
            st.first_s, st.last_s = float(rel[0]), float(rel[-1])
            st.max_gap_s = float(np.diff(rel).max()) if lt.size > 1 else float("nan")
    for n in itf.topics:
        if n not in stats:
            stats[n] = TopicStats(n, itf.topics[n].type)

    return BagSignals(
        path=path,
        label=label or _default_label(path, run_meta),
        t0_ns=int(t0),
        t=(grid_ns - t0) / 1e9,
        signals=signals,
        inputs_source=inputs_source,
        solve_t=d_t,
        solve_s=solve_s,
        solve_cpu_s=solve_cpu_s,
        fallbacks=fallbacks,
        controller_diag=controller_diag,
        run_metadata=run_meta,
        topics=stats,
        recovery=recovery,
        warnings=warnings,
    )


def _default_label(path: Path, meta: dict[str, str]) -> str:
    name = path.name[:-5] if path.name.endswith(".mcap") else path.name
    ctl = meta.get("controller") or meta.get("controller_name")
    return f"{ctl} ({name})" if ctl else name

