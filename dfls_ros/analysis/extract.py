"""Bag -> time-aligned numpy signals, through the bench interface contract.

Entry points: :func:`extract_bag` (a bag directory or ``.mcap`` -> :class:`BagSignals`, with the
run's signals keyed by stamp in :attr:`BagSignals.run`),
:func:`reference_at` (the reference value at given times from preview messages),
:func:`parse_controller_status` (the controller's ``/diagnostics`` entry), :class:`AnalysisError`.

Only :mod:`dfls_ros.interface` knows topic names and fields: signals are found by their contract
names (``thrust``, ``lambda``, ``engine_speed``, ``throttle_cmd``, ``thrust_ref`` ...), and every
message is decoded with :meth:`BenchInterface.decode` / :meth:`BenchInterface.decode_trajectory`.

Time alignment
--------------
* Clock: every signal is placed by its message's own stamp (``header.stamp``; the controller's
  ``control_time_ns`` for its diagnostics), never by the bag's log time, so a bag whose log
  times were delayed or reordered analyses the same. The commands (``Float64MultiArray``, no
  header) are counted from their topic and placed by the controller's diagnostics, which report
  each period's command (``tps_pct``, ``fuel_kg_s``) with its control instant.
* Time origin ``t = 0``: the profile's start, i.e. the stamp on ``/dfls/sim/profile_start``
  (``std_msgs/Header``, latched by ``reference_profile``) when the bag has it, else sim time 0
  for a sim-time run, else the stamp of the first reference preview.
* Reference: the run's profile (from the bag's run metadata: the profile text stored with the
  bag, else the profile of that name) at each time since the start, as ``dfls-bench`` scores
  it; only a bag without a usable profile falls back to the recorded previews (the latest
  preview stamped at or before ``t`` that has a point at or before ``t`` gives its last such
  point; else the first point of the latest preview stamped at or before ``t``).
* Grid (the measured block): the stamps of the thrust measurements, from the first instant at
  which thrust, lambda, the reference and the inputs are all known, to the last thrust sample.
  Every other sampled signal is a zero-order hold (the latest sample stamped at or before the
  grid time; a command is in force after its control instant); NaN before its first sample.
* The run block (:attr:`BagSignals.run`, a :class:`dfls_ros.metrics.RunRecord`) holds the
  truth, the measurements and the controller's periods keyed by stamp, for
  :func:`dfls_ros.metrics.run_metrics`, the function behind ``dfls-bench``'s summary.
* Malformed messages are counted per topic (``TopicStats.decode_errors``) and skipped: the
  contract's guarded decode (:meth:`BenchInterface.decode_checked`), with the recorder's log
  time as the receive time for stamp sanity only (never for placing a sample): a stamp more
  than :data:`MAX_AGE_S` older or :data:`MAX_FUTURE_S` newer than its log time, or more than
  :data:`MAX_REORDER_S` older than the newest stamp accepted on its topic, is a forged or
  stale message, as the launcher's monitor judges it at receive time. Log times shuffled or
  delayed within those bounds analyse the same.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dfls_ros.interface import BenchInterface, Rejection, load_interface, stamp_to_ns
from dfls_ros.metrics import TRUTH_FIELDS, PeriodRecord, RunRecord, parse_period

#: stamp sanity against the log time (receive time; sim time: the tick of publication) [s]
MAX_AGE_S = 5.0
MAX_FUTURE_S = 0.5
#: how far a stamp may fall behind the newest accepted on its topic (reordering in transit) [s]
MAX_REORDER_S = 0.5

__all__ = [
    "AnalysisError",
    "BagSignals",
    "CONTROLLER_STATUS_NAME",
    "DIAGNOSTICS_TOPIC",
    "PROFILE_START_TOPIC",
    "THRUST_TRUTH_TOPIC",
    "TRUTH_TOPIC",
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
#: The simulated bench's truth (not part of the bench contract; absent on a real bench).
TRUTH_TOPIC = "/dfls/sim/truth"
THRUST_TRUTH_TOPIC = "/dfls/sim/thrust_truth"
#: Topics outside the contract that the analysis reads, with their types.
EXTRA_TOPICS = {DIAGNOSTICS_TOPIC: DIAGNOSTICS_TYPE, PROFILE_START_TOPIC: PROFILE_START_TYPE,
                TRUTH_TOPIC: "sensor_msgs/msg/JointState",
                THRUST_TRUTH_TOPIC: "geometry_msgs/msg/WrenchStamped"}
#: MCAP Metadata record with the text of the recorder's parameter files ({path: text}).
PARAMETER_FILES_RECORD = "dfls_parameter_files"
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
    run: RunRecord = field(default_factory=RunRecord)  # by stamp, for run_metrics
    reference_fn: Any = None                # t [s since t0] -> (n, 2) reference
    profile: Any = None                     # the run's Profile, if the bag names a usable one
    profile_note: str = ""                  # where the reference came from
    duration_s: float | None = None         # the run's length (run metadata, else profile)
    sim_time: bool = False                  # recorded in simulated time

    @property
    def has_truth(self) -> bool:
        """True if the bag holds the simulator's truth (true plant outputs)."""
        return bool(self.run.truth)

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


def _profile_of(meta: dict[str, str], files: dict[str, str]) -> tuple[Any, str]:
    """The run's profile from the bag's run metadata: the text stored with the bag (the
    ``profile_file`` entry of the parameter files record), else the profile of that name.
    ``(profile or None, where it came from or why not)``."""
    import yaml

    from dfls_ros.profiles import ProfileError, load_profile, profile_from_dict

    src = meta.get("profile_file", "")
    if src and src in files:
        try:
            return profile_from_dict(yaml.safe_load(files[src]), source=src), \
                f"the profile text stored in the bag ({src})"
        except (ProfileError, yaml.YAMLError, ValueError, TypeError) as exc:
            return None, f"the profile stored in the bag is not valid ({exc})"
    name = meta.get("profile") or meta.get("profile_name")
    if not name:
        return None, "the bag's run metadata names no profile"
    try:
        return load_profile(name), f"profile {name!r} ({name} in the run metadata)"
    except (FileNotFoundError, ProfileError, OSError) as exc:
        return None, f"profile {name!r} of the run metadata is not available ({exc})"


def _first_per_stamp(rows: list[tuple[int, Any]]) -> list[tuple[int, Any]]:
    """Rows sorted by stamp, one per stamp (its first sample in the bag)."""
    seen: dict[int, Any] = {}
    for t, v in rows:
        seen.setdefault(t, v)
    return sorted(seen.items(), key=lambda r: r[0])


def _header_stamp(msg: Any) -> int | None:
    header = getattr(msg, "header", None)
    return stamp_to_ns(header.stamp) if header is not None else None


def extract_bag(
    path: str | Path,
    interface: BenchInterface | None = None,
    label: str | None = None,
    controller_status: str = CONTROLLER_STATUS_NAME,
) -> BagSignals:
    """Read a bag that follows the bench interface contract into :class:`BagSignals`.

    Every signal is placed by its message's own stamp (the bag's log times are not used for
    anything but the topic statistics of header-less topics). A message that does not decode
    is counted (``TopicStats.decode_errors``, a warning) and skipped.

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
        extra = {n: ty for n, ty in EXTRA_TOPICS.items()
                 if n in present and present[n].type in (ty, "")}
        wanted = list(contract) + list(extra)

        classes: dict[str, Any] = {}
        samples: dict[str, list[tuple[int, dict[str, float]]]] = {n: [] for n in contract}
        previews: dict[str, list[Preview]] = {n: [] for n, t in contract.items()
                                              if t.is_trajectory}
        diag: list[tuple[int | None, int, ControllerStatus]] = []
        periods: list[tuple[int, PeriodRecord]] = []
        commands: list[tuple[int, tuple[float, float]]] = []   # control instant -> u
        truth: list[tuple[int, tuple[float, ...]]] = []
        thrust_truth: dict[int, float] = {}
        starts_ns: list[int] = []
        nonfinite_cmds = 0
        stats = {n: TopicStats(n, present[n].type) for n in wanted}
        times_of: dict[str, list[int]] = {n: [] for n in wanted}
        first_error: dict[str, str] = {}
        cmd_name = itf.topic_of("throttle_cmd").name
        newest: dict[str, int] = {}
        try:
            for m in reader.messages(wanted):
                st = stats[m.topic]
                try:
                    cls = classes.get(m.topic)
                    if cls is None:
                        tname = m.type or extra.get(m.topic) or itf.topic(m.topic).type
                        cls = classes[m.topic] = get_message_class(tname, m.topic)
                    msg = deserialize_message(m.data, cls)
                    stamp = _header_stamp(msg)
                    if m.topic == PROFILE_START_TOPIC:
                        stamp = stamp_to_ns(msg.stamp)
                        starts_ns.append(stamp)
                    elif m.topic == TRUTH_TOPIC:  # the checks of dfls-bench's monitor
                        p = tuple(float(v) for v in msg.position)
                        if len(p) < len(TRUTH_FIELDS):
                            raise ValueError(f"{len(p)} values, {len(TRUTH_FIELDS)} expected")
                        if not all(math.isfinite(v) for v in p[:len(TRUTH_FIELDS)]):
                            raise ValueError(f"non-finite truth {p!r}")
                        truth.append((stamp, p))
                    elif m.topic == THRUST_TRUTH_TOPIC:
                        v = float(msg.wrench.force.z)
                        if not math.isfinite(v):
                            raise ValueError(f"non-finite thrust {v!r}")
                        thrust_truth[stamp] = v
                    elif m.topic == DIAGNOSTICS_TOPIC:
                        cs = parse_controller_status(msg, controller_status)
                        per = _period_of(msg, controller_status)
                        stamp = per[0] if per is not None else None
                        if cs is not None:
                            diag.append((stamp, m.log_time_ns, cs))
                        if per is not None:
                            periods.append(per)
                            u = _command_of(msg, controller_status)
                            if u is not None:
                                commands.append((per[0], u))
                    else:  # the contract's guarded decode, as every subscriber uses it
                        dec = itf.decode_checked(
                            m.topic, msg, now_ns=m.log_time_ns,
                            newest_ns=newest.get(m.topic, -1 << 62) - int(MAX_REORDER_S * 1e9),
                            max_age_ns=int(MAX_AGE_S * 1e9),
                            max_future_ns=int(MAX_FUTURE_S * 1e9))
                        if isinstance(dec, Rejection):
                            raise ValueError(f"rejected ({dec.reason}): {dec.detail}")
                        if dec.stamp_ns is not None:
                            newest[m.topic] = max(newest.get(m.topic, dec.stamp_ns),
                                                  dec.stamp_ns)
                        if contract[m.topic].is_trajectory:
                            previews[m.topic].append(Preview(dec.stamp_ns, dec.times,
                                                             dec.values))
                        elif m.topic == cmd_name:  # no stamp: placed by the diagnostics
                            nonfinite_cmds += not all(math.isfinite(v)
                                                      for v in dec.signals.values())
                        elif dec.stamp_ns is None:
                            raise ValueError("no header stamp")
                        else:
                            samples[m.topic].append((dec.stamp_ns, dec.signals))
                except BagError:
                    raise
                except Exception as exc:  # noqa: BLE001 - corrupt payloads raise anything
                    st.decode_errors += 1
                    first_error.setdefault(m.topic, f"{type(exc).__name__}: {exc}")
                    continue
                st.count += 1
                times_of[m.topic].append(stamp if stamp is not None else m.log_time_ns)
        except BagError as exc:
            raise AnalysisError(f"bag {path}: {exc}") from None
        recovery = reader.report.describe() if reader.report.damaged else ""
        run_meta = dict(reader.custom_data)
        run_meta.update(reader.run_metadata)
        stored_files: dict[str, str] = {}
        for name, data in reader.mcap_metadata:
            if name == PARAMETER_FILES_RECORD:
                stored_files.update(data)
    finally:
        reader.close()

    warnings: list[str] = []
    if recovery:
        warnings.append(f"bag {path} is damaged; analysed what was recoverable:\n{recovery}")
    for n, err in first_error.items():
        warnings.append(f"{n}: {stats[n].decode_errors} message(s) could not be decoded "
                        f"and were skipped (first: {err})")

    ref_topic = itf.topic_of("thrust_ref")
    ref_previews = sorted(previews[ref_topic.name], key=lambda p: p.stamp_ns)
    thrust_topic = itf.topic_of("thrust").name
    lambda_topic = itf.topic_of("lambda").name
    for need in (thrust_topic, lambda_topic):
        if not samples[need]:
            raise AnalysisError(f"bag {path}: topic {need} has no decodable message"
                                + (f" ({first_error[need]})" if need in first_error else ""))
    profile, profile_note = _profile_of(run_meta, stored_files)
    if profile is None and (not ref_previews or not any(p.values.size for p in ref_previews)):
        raise AnalysisError(f"bag {path}: topic {ref_topic.name} has no reference point"
                            + (f" ({first_error[ref_topic.name]})"
                               if ref_topic.name in first_error else "")
                            + f" and {profile_note}")
    sim_time = (run_meta.get("mode") == "sim_time"
                or run_meta.get("use_sim_time", "").lower() == "true")
    if starts_ns:
        t0 = max(starts_ns)
        if len(set(starts_ns)) > 1:
            warnings.append(f"{PROFILE_START_TOPIC}: {len(set(starts_ns))} different starts; "
                            "t = 0 at the latest")
    elif sim_time:
        t0 = 0  # lockstep profiles start at sim time 0 (as dfls-bench assumes)
    elif ref_previews:
        t0 = min(p.stamp_ns for p in ref_previews if p.values.size) if any(
            p.values.size for p in ref_previews) else ref_previews[0].stamp_ns
    else:
        t0 = min(t for t, _ in samples[thrust_topic])
    duration = _to_float(run_meta.get("duration_s"))
    duration_s: float | None = duration if math.isfinite(duration) else (
        float(profile.duration_s) if profile is not None else None)
    if profile is None:
        warnings.append(f"reference from the recorded previews: {profile_note}")

    def reference(t_s: np.ndarray) -> np.ndarray:
        """(len(t), 2) [thrust_ref, lambda_ref] at ``t_s`` seconds since the profile start."""
        if profile is not None:
            return profile.values(t_s)
        t_ns = t0 + np.round(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64)
        return reference_at(ref_previews, t_ns)[:, :2]

    # per-topic sample arrays, by stamp
    series: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]] = {}
    for n, rows in samples.items():
        rows = _first_per_stamp(rows)
        if not rows:
            continue
        times = np.array([r[0] for r in rows], dtype=np.int64)
        series[n] = (times, {s.name: np.array([r[1][s.name] for r in rows])
                             for s in contract[n].signals})
    cmd_rows = _first_per_stamp(commands)
    act_topic = itf.topic_of("throttle_actual").name
    inputs_source = ("command" if cmd_rows else "actuators" if act_topic in series else "")
    if inputs_source != "command":
        why = (f"{cmd_name} absent" if cmd_name not in present else
               f"{cmd_name} carries no stamp and no controller diagnostics place its commands")
        warnings.append(why + ": " + (
            f"the metrics' inputs are the measured actuators ({act_topic})"
            if inputs_source else "no inputs in the metrics (no constraint check on TPS/fuel)"))

    thrust_ns = series[thrust_topic][0]
    starts = [series[lambda_topic][0][0], t0]
    if inputs_source == "command":
        cmd_t = np.array([r[0] for r in cmd_rows], dtype=np.int64)
        starts.append(int(cmd_t[0]) + 1)  # a command is in force after its instant
    elif inputs_source:
        starts.append(series[act_topic][0][0])
    on_grid = thrust_ns >= max(starts)
    grid_ns = thrust_ns[on_grid]
    if grid_ns.size == 0:
        raise AnalysisError(f"bag {path}: no thrust sample after thrust, lambda, reference and "
                            "inputs are all known")

    signals: dict[str, np.ndarray] = {}
    for n, (times, vals) in series.items():
        for name, v in vals.items():
            signals[name] = v[on_grid] if n == thrust_topic else _hold(times, v, grid_ns)
    if cmd_rows:  # the command computed at instant t_k is in force after t_k
        u = np.array([r[1] for r in cmd_rows], dtype=float)
        held = _hold(cmd_t, u, grid_ns - 1)
        signals["throttle_cmd"], signals["fuel_flow_cmd"] = held[:, 0] / 100.0, held[:, 1]
    ref = reference((grid_ns - t0) / 1e9)
    signals["thrust_ref"], signals["lambda_ref"] = ref[:, 0], ref[:, 1]
    for tname, plist in previews.items():
        if tname == ref_topic.name:
            continue
        ref = reference_at(sorted(plist, key=lambda p: p.stamp_ns), grid_ns)
        for j, s in enumerate(contract[tname].signals):
            if j < ref.shape[1]:
                signals[s.name] = ref[:, j]
    truth_rows = _first_per_stamp(truth)
    if truth_rows:  # the true outputs on the grid, for the figures
        tt = np.array([r[0] for r in truth_rows], dtype=np.int64)
        tv = np.array([r[1][:len(TRUTH_FIELDS)] for r in truth_rows], dtype=float)
        thr = np.array([thrust_truth.get(int(t), v) for t, v in zip(tt, tv[:, 3],
                                                                    strict=True)])
        signals["thrust_true"] = _hold(tt, thr, grid_ns)
        signals["lambda_true"] = _hold(tt, tv[:, 2], grid_ns)

    # diagnostics (not on the grid: one entry per controller report), in control-time order
    diag.sort(key=lambda d: (d[0] is None, d[0] if d[0] is not None else d[1]))
    d_t = np.array([((ct if ct is not None else lt) - t0) / 1e9 for ct, lt, _ in diag])
    solve_s = np.array([cs.solve_ms / 1e3 for _, _, cs in diag])
    solve_cpu_s = np.array([cs.cpu_ms / 1e3 for _, _, cs in diag])
    ctl_names = sorted({cs.controller for _, _, cs in diag if cs.controller})
    if ctl_names and not (run_meta.get("controller") or run_meta.get("controller_name")):
        run_meta["controller"] = "+".join(ctl_names)
    fallbacks = total_fallbacks([cs.fallbacks for _, _, cs in diag])
    qp: dict[str, int] = {}
    levels: dict[str, int] = {}
    modes: dict[str, int] = {}
    for _, _, cs in diag:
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
        "steps": stats[cmd_name].count if cmd_name in stats else 0,
        "fallbacks": fallbacks,
        "diagnostics": len(diag),
        "qp_status": qp,
        "levels": levels,
        "modes": modes,
    }

    for n, st in stats.items():
        lt = np.sort(np.asarray(times_of[n], dtype=np.int64))
        if lt.size:
            rel = (lt - t0) / 1e9
            st.first_s, st.last_s = float(rel[0]), float(rel[-1])
            st.max_gap_s = float(np.diff(rel).max()) if lt.size > 1 else float("nan")
    for n in itf.topics:
        if n not in stats:
            stats[n] = TopicStats(n, itf.topics[n].type)

    record = RunRecord(
        truth=dict(truth_rows), thrust_truth=thrust_truth,
        thrust_meas={int(t): float(v) for t, v in zip(
            series[thrust_topic][0], series[thrust_topic][1]["thrust"], strict=True)},
        lambda_meas={int(t): float(v) for t, v in zip(
            series[lambda_topic][0], series[lambda_topic][1]["lambda"], strict=True)},
        periods=dict(_first_per_stamp(periods)), commands_nonfinite=int(nonfinite_cmds))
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
        run=record,
        reference_fn=reference,
        profile=profile,
        profile_note=profile_note,
        duration_s=duration_s,
        sim_time=sim_time,
    )


def _controller_values(msg: Any, name: str) -> dict[str, str] | None:
    """Key/values of the controller's status in a DiagnosticArray (matched by name)."""
    for st in getattr(msg, "status", ()):
        if _status_matches(str(getattr(st, "name", "")), name):
            return {str(kv.key): str(kv.value) for kv in getattr(st, "values", ())}
    return None


def _period_of(msg: Any, name: str) -> tuple[int, PeriodRecord] | None:
    values = _controller_values(msg, name)
    return parse_period(values) if values is not None else None


def _command_of(msg: Any, name: str) -> tuple[float, float] | None:
    """The command [TPS %, fuel kg/s] the controller reports it sent in this period."""
    values = _controller_values(msg, name) or {}
    u = (_to_float(values.get("tps_pct")), _to_float(values.get("fuel_kg_s")))
    return u if "tps_pct" in values and "fuel_kg_s" in values else None


def _default_label(path: Path, meta: dict[str, str]) -> str:
    name = path.name[:-5] if path.name.endswith(".mcap") else path.name
    ctl = meta.get("controller") or meta.get("controller_name")
    return f"{ctl} ({name})" if ctl else name

