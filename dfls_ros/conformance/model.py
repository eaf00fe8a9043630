"""The conformance clauses' data: the clause table, results, the contract's bench semantics
and what the probe records (no ROS). :mod:`dfls_ros.conformance.clauses` evaluates them."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from dfls_ros.interface import BenchInterface, Decoded, InterfaceError, Rejection

VERDICTS = ("pass", "fail", "n/a", "blocked")
LAYOUT_REASONS = ("malformed", "missing_field", "bad_length", "wrong_names", "empty")


class ConformanceError(ValueError):
    """Bad settings or a contract without the semantics the kit needs (exit code 2)."""


@dataclass(frozen=True)
class Clause:
    id: str
    title: str
    cites: str
    mandatory: bool = True
    active: bool = False  # needs commands: n/a with --passive


def _c(*args: Any, **kw: Any) -> tuple[str, Clause]:
    c = Clause(*args, **kw)
    return c.id, c


CLAUSES: dict[str, Clause] = dict([
    _c("C1.1", "a publisher with the declared message type", "topics[].name, type"),
    _c("C1.2", "publisher QoS compatible with the controller's subscription", "topics[].qos"),
    _c("C1.3", "the bench subscribes to the command topic with the declared type and a QoS "
               "compatible with the controller's publisher", "topics[/dfls/cmd/actuators]"),
    _c("C1.4", "nothing published on the controller's topics by the bench side",
       "topics[].direction (controller_to_*)"),
    _c("C1.5", "messages laid out as declared (fields, array lengths, names)",
       "topics[].signals[].field, joint_names, frame_id"),
    _c("C2.1", "receive rate within the tolerance of the declared rate", "topics[].rate_hz"),
    _c("C2.2", "gaps between consecutive stamps within the controller's staleness limit",
       "bench_semantics.max_stamp_age_s"),
    _c("C2.3", "stamps strictly increasing", "header.stamp"),
    _c("C2.4", "stamps fresh against the host clock (clock-sync caveat: docs/bench_protocol.md)",
       "bench_semantics.max_stamp_age_s, max_stamp_future_s"),
    _c("C2.5", "header.frame_id as declared", "topics[].frame_id"),
    _c("C3.1", "every signal finite", "topics[].signals[]"),
    _c("C3.2", "every signal inside its physical range (SI)", "topics[].signals[].range"),
    _c("C3.3", "SI magnitudes: readings inside the operating envelope",
       "bench_semantics.envelope"),
    _c("C4.1", "applied inputs follow a command within one period",
       "bench_semantics.feedback_topic, feedback; topics[/dfls/cmd/actuators].rate_hz",
       active=True),
    _c("C4.2", "out-of-limit commands clamped to the actuator limits (or rejected, counted)",
       "bench_semantics.limits", active=True),
    _c("C4.3", "NaN/inf commands ignored", "bench_semantics.nonfinite_commands", active=True),
    _c("C5.1", "command watchdog: idle after commands stop, within the timeout",
       "bench_semantics.command_timeout_s, idle", active=True),
    _c("C5.2", "after the watchdog, the bench resumes as declared",
       "bench_semantics.resume_after_timeout", active=True),
    _c("C5.3", "NaN/inf commands do not feed the watchdog: idle within the timeout of the "
               "last valid command while only NaN/inf arrive",
       "bench_semantics.nonfinite_commands, command_timeout_s", active=True),
    _c("C6.1", "arming: commands ignored until armed; arm accepted",
       "bench_semantics.arming.arm", active=True),
    _c("C6.2", "e-stop service: idle within one period, latched (commands ignored, arm refused)",
       "bench_semantics.arming.estop", active=True),
    _c("C6.3", "clear_estop then arm: the bench follows again",
       "bench_semantics.arming.clear_estop", active=True),
    _c("C6.4", "e-stop topic: idle within one period", "bench_semantics.arming.estop_topic",
       active=True),
    _c("C7.1", "closed-loop smoke: thrust rises with a throttle + fuel step",
       "topics[/dfls/fan/thrust]", active=True),
    _c("C7.2", "closed-loop smoke: lambda falls with a fuel step at fixed throttle",
       "topics[/dfls/engine/lambda]", active=True),
])


@dataclass
class Result:
    clause: str
    subject: str
    verdict: str
    measured: str
    limit: str
    value: float | None = None  # the measured number (JSON), where there is one
    detail: str = ""

    def as_dict(self) -> dict[str, Any]:
        c = CLAUSES[self.clause]
        v = self.value if self.value is None or math.isfinite(self.value) else None
        return {"clause": self.clause, "title": c.title, "cites": c.cites,
                "mandatory": c.mandatory, "subject": self.subject, "verdict": self.verdict,
                "measured": self.measured, "limit": self.limit, "value": v,
                "detail": self.detail}


# ------------------------------------------------------------------------------ semantics
@dataclass(frozen=True)
class Semantics:
    """``bench_semantics`` of the contract, validated (SI; throttle as a fraction)."""

    command_topic: str
    feedback_topic: str
    feedback: dict[str, str]            # command signal -> feedback signal
    limits: dict[str, tuple[float, float]]
    idle: dict[str, float]
    slew_rates: dict[str, float]        # slowest slew a bench may have (per s)
    command_timeout_s: float
    resume: dict[str, str]              # without_arming / with_arming -> follow | rearm
    max_stamp_age_s: float
    max_stamp_future_s: float
    envelope: dict[str, tuple[float, float]]
    arming: dict[str, str]              # arm, disarm, estop, clear_estop, estop_topic

    @classmethod
    def from_interface(cls, bi: BenchInterface) -> Semantics:
        s = bi.semantics
        where = f"{bi.source}: bench_semantics"
        if not s:
            raise ConformanceError(f"{where} is missing (the kit needs limits, idle, timeout)")
        try:
            cmd, fb = str(s["command_topic"]), str(s["feedback_topic"])
            bi.topic(cmd), bi.topic(fb)
            feedback = {str(k): str(v) for k, v in s["feedback"].items()}
            cmd_sigs = [x.name for x in bi.topic(cmd).signals]
            fb_sigs = {x.name for x in bi.topic(fb).signals}
            if sorted(feedback) != sorted(cmd_sigs) or not set(feedback.values()) <= fb_sigs:
                raise ConformanceError(f"{where}.feedback must map {cmd_sigs} to signals of {fb}")
            limits = {k: _pair(s["limits"][k], f"limits.{k}") for k in cmd_sigs}
            idle = {k: float(s["idle"][k]) for k in cmd_sigs}
            slew = {k: float(s["slew_rates"][k]) for k in cmd_sigs}
            if not all(math.isfinite(v) and v > 0 for v in slew.values()):
                raise ConformanceError(f"{where}.slew_rates must be > 0")
            for k in cmd_sigs:
                if not limits[k][0] <= idle[k] <= limits[k][1]:
                    raise ConformanceError(f"{where}.idle.{k} is outside its limits")
            envelope = {str(k): _pair(v, f"envelope.{k}") for k, v in
                        (s.get("envelope") or {}).items()}
            for k in envelope:
                bi.topic_of(k)
            resume = {str(k): str(v) for k, v in s["resume_after_timeout"].items()}
            if set(resume) != {"without_arming", "with_arming"} or not set(
                    resume.values()) <= {"follow", "rearm"}:
                raise ConformanceError(f"{where}.resume_after_timeout: without_arming/"
                                       "with_arming -> follow | rearm")
            out = cls(cmd, fb, feedback, limits, idle, slew, float(s["command_timeout_s"]),
                      resume,
                      float(s["max_stamp_age_s"]), float(s["max_stamp_future_s"]), envelope,
                      {str(k): str(v) for k, v in (s.get("arming") or {}).items()})
        except (KeyError, TypeError, AttributeError) as exc:
            raise ConformanceError(f"{where} is incomplete: {exc!r}") from None
        except InterfaceError as exc:
            raise ConformanceError(f"{where}: {exc}") from None
        if not (out.command_timeout_s > 0 and out.max_stamp_age_s > 0
                and out.max_stamp_future_s >= 0):
            raise ConformanceError(f"{where}: timeouts must be > 0")
        return out


def _pair(raw: Any, what: str) -> tuple[float, float]:
    lo, hi = (float(v) for v in raw)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConformanceError(f"bench_semantics.{what} must be finite lo < hi, got {raw!r}")
    return lo, hi


# ------------------------------------------------------------------------------ observations
@dataclass
class Sample:
    """One received message: host wall clock and monotonic receive time, its raw header and
    what :meth:`BenchInterface.decode_checked` made of it."""

    recv_ns: int
    recv_s: float
    stamp_ns: int | None
    frame_id: str | None
    out: Decoded | Rejection


@dataclass
class Endpoint:
    node: str
    type: str
    qos: str
    compatible: bool
    reason: str = ""


@dataclass
class Graph:
    publishers: dict[str, list[Endpoint]] = field(default_factory=dict)   # not the kit's own
    subscribers: dict[str, list[Endpoint]] = field(default_factory=dict)
    services: dict[str, list[str]] = field(default_factory=dict)


@dataclass
class Phase:
    """One step of the command sequence: from ``t0`` (monotonic s: its first command or
    request) to ``t1``; ``expect``: the applied inputs (throttle, fuel) the contract requires
    in it (None: see ``kind``)."""

    name: str
    kind: str
    t0: float
    t1: float
    command: tuple[float, float] | None = None
    expect: tuple[float, float] | None = None
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class Settings:
    rate_tol: float = 0.10         # relative
    max_gap_s: float | None = None  # None: the contract's max_stamp_age_s
    age_percentile: float = 99.0
    tol: tuple[float, float] = (0.0085, 4.4e-5)  # applied-input match (throttle, fuel)
    min_samples: int = 10


@dataclass
class Observation:
    mode: str                       # active | passive
    samples: dict[str, list[Sample]]
    graph: Graph
    graph_end: Graph
    phases: list[Phase] = field(default_factory=list)
    arming: bool = False            # the contract's arming services are on the graph
    estop_topic: bool = False       # the bench subscribes to the e-stop topic
    calls: dict[str, tuple[bool, str]] = field(default_factory=dict)  # service results
    diag_log: list[tuple[float, int]] = field(default_factory=list)  # (t, bench rejections)
    blocked_active: str = ""        # why the command sequence did not run (a clause id...)
    duration_s: float = 0.0


def blocked_result(cid: str, subject: str, by: str, limit: str = "") -> Result:
    return Result(cid, subject, "blocked", "-", limit, None, f"blocked by {by}")


def na_result(cid: str, subject: str, why: str) -> Result:
    return Result(cid, subject, "n/a", "-", "-", None, why)
