"""The conformance clauses and their evaluation (no ROS: observations in, verdicts out).

Every clause has a number, a one-line statement and the place in the contract
(``config/bench_interface.yaml``) it checks. :func:`evaluate` turns what the probe recorded
(:class:`Observation`) into :class:`Result` rows, one per clause and subject (topic or signal):

``pass`` / ``fail``; ``n/a`` (not applicable: ``--passive``, or the bench does not expose
arming); ``blocked`` (a clause it depends on failed, named in ``detail``: e.g. no data of the
declared type, so its rate cannot be measured). Messages are decoded only by
:meth:`dfls_ros.interface.BenchInterface.decode_checked` (in the probe); timing clauses read the
raw header, so a value fault never hides a timing fault and vice versa.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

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


# ------------------------------------------------------------------------------ evaluation
def evaluate(obs: Observation, bi: BenchInterface, sem: Semantics,
             st: Settings | None = None) -> list[Result]:
    """Every clause's verdict from one observation."""
    st = st or Settings()
    out: list[Result] = []
    bench = bi.by_direction("bench_to_controller")
    ok_topic: dict[str, str] = {}  # topic -> "" or the clause blocking its data clauses
    for t in bench:
        r1 = _c11(t.name, t.type, obs.graph)
        r2 = _c12(t.name, obs.graph, r1)
        out += [r1, r2]
        ok_topic[t.name] = ("C1.1" if r1.verdict != "pass" else
                            "C1.2" if r2.verdict != "pass" else "")
    out.append(_c13(bi, sem, obs.graph))
    for t in bi.topics.values():
        if t.direction.startswith("controller_to"):
            out.append(_c14(t.name, obs.graph, obs.graph_end))
    for t in bench:
        samples = obs.samples.get(t.name, [])
        block = ok_topic[t.name]
        out.append(_layout(t.name, samples, block, st))
        out += _timing(t, samples, block, sem, st)
        out += _values(t, samples, block, sem, st)
    out += _active(obs, bi, sem, st)
    order = list(CLAUSES)
    return sorted(out, key=lambda r: order.index(r.clause))  # stable: topics keep their order


def _blocked(cid: str, subject: str, by: str, limit: str = "") -> Result:
    return Result(cid, subject, "blocked", "-", limit, None, f"blocked by {by}")


def _na(cid: str, subject: str, why: str) -> Result:
    return Result(cid, subject, "n/a", "-", "-", None, why)


def _c11(name: str, want: str, g: Graph) -> Result:
    pubs = g.publishers.get(name, [])
    if not pubs:
        return Result("C1.1", name, "fail", "no publisher", want, 0.0)
    types = sorted({p.type for p in pubs})
    ok = types == [want]
    return Result("C1.1", name, "pass" if ok else "fail", ", ".join(types), want,
                  float(len(pubs)), "" if ok else f"published as {', '.join(types)}")


def _c12(name: str, g: Graph, r1: Result) -> Result:
    if r1.verdict != "pass":
        return _blocked("C1.2", name, "C1.1", "compatible")
    bad = [p for p in g.publishers.get(name, []) if not p.compatible]
    qos = "; ".join(sorted({p.qos for p in g.publishers.get(name, [])}))
    if bad:
        return Result("C1.2", name, "fail", qos, "compatible", None,
                      "; ".join(f"{p.node}: {p.reason}" for p in bad))
    return Result("C1.2", name, "pass", qos, "compatible")


def _c13(bi: BenchInterface, sem: Semantics, g: Graph) -> Result:
    name, want = sem.command_topic, bi.topic(sem.command_topic).type
    subs = g.subscribers.get(name, [])
    if not subs:
        return Result("C1.3", name, "fail", "no subscriber", f"{want}, compatible", 0.0)
    wrong = [s for s in subs if s.type != want]
    bad = [s for s in subs if s.type == want and not s.compatible]
    measured = "; ".join(sorted({f"{s.type} {s.qos}" for s in subs}))
    if wrong or bad:
        return Result("C1.3", name, "fail", measured, f"{want}, compatible", None,
                      "; ".join(f"{s.node}: {s.type if s in wrong else s.reason}"
                                for s in wrong + bad))
    return Result("C1.3", name, "pass", measured, f"{want}, compatible", float(len(subs)))


def _c14(name: str, g0: Graph, g1: Graph) -> Result:
    nodes = sorted({p.node for g in (g0, g1) for p in g.publishers.get(name, [])})
    ok = not nodes
    return Result("C1.4", name, "pass" if ok else "fail",
                  "none" if ok else ", ".join(nodes), "none", float(len(nodes)),
                  "" if ok else "publishers other than the kit (a controller running?)")


def _layout(name: str, samples: list[Sample], block: str, st: Settings) -> Result:
    if block:
        return _blocked("C1.5", name, block, "0 malformed")
    if not samples:
        return Result("C1.5", name, "fail", "no messages received", "0 malformed", None)
    bad = [s.out for s in samples if isinstance(s.out, Rejection)
           and s.out.reason in LAYOUT_REASONS]
    return Result("C1.5", name, "fail" if bad else "pass", f"{len(bad)} of {len(samples)}",
                  "0 malformed", float(len(bad)),
                  f"{bad[0].reason}: {bad[0].detail}" if bad else "")


def _timing(t: Any, samples: list[Sample], block: str, sem: Semantics,
            st: Settings) -> list[Result]:
    name, rate = t.name, t.rate_hz
    lim_rate = f"{rate:g} Hz +-{100 * st.rate_tol:.0f} %"
    max_gap = st.max_gap_s if st.max_gap_s is not None else sem.max_stamp_age_s
    lim_gap = f"<= {1e3 * max_gap:.0f} ms"
    lim_age = (f"p{st.age_percentile:g} age <= {1e3 * sem.max_stamp_age_s:.0f} ms, "
               f"future <= {1e3 * sem.max_stamp_future_s:.0f} ms")
    lim_frame = repr(t.frame_id)
    if block:
        return [_blocked(c, name, block, lim) for c, lim in
                (("C2.1", lim_rate), ("C2.2", lim_gap), ("C2.3", "increasing"),
                 ("C2.4", lim_age), ("C2.5", lim_frame))]
    out = []
    n = len(samples)
    if n < st.min_samples:
        few = f"{n} messages"
        return [Result(c, name, "fail", few, lim, float(n), f"fewer than {st.min_samples}")
                for c, lim in (("C2.1", lim_rate), ("C2.2", lim_gap), ("C2.3", "increasing"),
                               ("C2.4", lim_age), ("C2.5", lim_frame))]
    recv = np.array([s.recv_s for s in samples])
    window = recv[-1] - recv[0]
    got = (n - 1) / window if window > 0 else math.inf
    ok = abs(got / rate - 1.0) <= st.rate_tol
    stamps = [s.stamp_ns for s in samples]
    # the stamps' own rate tells a slow bench (both low) from losses on the way (stamps fine)
    span = ((max(stamps) - min(stamps)) * 1e-9 if all(x is not None for x in stamps)
            else 0.0)
    by_stamp = f", stamps {(n - 1) / span:.2f} Hz" if span > 0 else ""
    out.append(Result("C2.1", name, "pass" if ok else "fail", f"{got:.2f} Hz ({n} in "
                      f"{window:.2f} s{by_stamp})", lim_rate, got))
    if any(s is None for s in stamps):
        miss = Result("C2.2", name, "fail", "no header.stamp", lim_gap, None)
        return out + [miss, Result("C2.3", name, "fail", "no header.stamp", "increasing"),
                      Result("C2.4", name, "fail", "no header.stamp", lim_age),
                      Result("C2.5", name, "fail", "no header", lim_frame)]
    s_ns = np.array(stamps, dtype=np.int64)
    d = np.diff(s_ns)
    gap = float(np.max(d)) * 1e-9 if d.size else math.inf
    at = recv[int(np.argmax(d)) + 1] - recv[0] if d.size else 0.0
    ok = gap <= max_gap
    out.append(Result("C2.2", name, "pass" if ok else "fail",
                      f"max {1e3 * gap:.0f} ms ({at:.1f} s in)", lim_gap, gap))
    back = int(np.sum(d <= 0))
    out.append(Result("C2.3", name, "fail" if back else "pass", f"{back} not increasing",
                      "increasing", float(back)))
    ages = (np.array([s.recv_ns for s in samples], dtype=np.int64) - s_ns) * 1e-9
    age = float(np.percentile(ages, st.age_percentile))
    future = float(-np.percentile(ages, 100.0 - st.age_percentile))
    ok = age <= sem.max_stamp_age_s and future <= sem.max_stamp_future_s
    out.append(Result("C2.4", name, "pass" if ok else "fail",
                      f"p50 {1e3 * float(np.median(ages)):.1f} ms, p{st.age_percentile:g} "
                      f"{1e3 * age:.1f} ms, max {1e3 * float(ages.max()):.1f} ms", lim_age, age,
                      "" if ok else "stale" if age > sem.max_stamp_age_s else "future"))
    frames = sorted({s.frame_id or "" for s in samples} - {t.frame_id})
    out.append(Result("C2.5", name, "fail" if frames else "pass",
                      repr(frames[0]) if frames else repr(t.frame_id), lim_frame,
                      float(len(frames))))
    return out


def _values(t: Any, samples: list[Sample], block: str, sem: Semantics,
            st: Settings) -> list[Result]:
    name = t.name
    env = [s for s in t.signals if s.name in sem.envelope]
    if block:
        return ([_blocked("C3.1", name, block, "finite"), _blocked("C3.2", name, block, "range")]
                + [_blocked("C3.3", s.name, block) for s in env])
    n = len(samples)
    rej: dict[str, list[Rejection]] = {}
    for s in samples:
        if isinstance(s.out, Rejection):
            rej.setdefault(s.out.reason, []).append(s.out)
    out = []
    for cid, reason, lim in (("C3.1", "nonfinite", "finite"), ("C3.2", "out_of_range",
                                                                _ranges(t))):
        bad = rej.get(reason, [])
        if not n:
            out.append(Result(cid, name, "fail", "no messages received", lim))
            continue
        out.append(Result(cid, name, "fail" if bad else "pass", f"{len(bad)} of {n} bad", lim,
                          float(len(bad)), bad[0].detail if bad else ""))
    decoded = [s.out for s in samples if isinstance(s.out, Decoded)]
    for sig in env:
        lo, hi = sem.envelope[sig.name]
        lim = f"{lo:g}..{hi:g} {sig.unit}"
        vals = np.array([d.signals[sig.name] for d in decoded], dtype=float)
        if not vals.size:
            out.append(Result("C3.3", sig.name, "blocked", "no valid messages", lim, None,
                              "blocked by C3.1/C3.2 (no message decoded)"))
            continue
        outside = int(np.sum((vals < lo) | (vals > hi)))
        out.append(Result("C3.3", sig.name, "fail" if outside else "pass",
                          f"{vals.min():.4g}..{vals.max():.4g} ({outside} of {vals.size} "
                          "outside)", lim, float(outside)))
    return out


def _ranges(t: Any) -> str:
    return ", ".join(f"{s.name} {s.range[0]:g}..{s.range[1]:g} {s.unit}" for s in t.signals
                     if s.range is not None) or "none declared"


# ------------------------------------------------------------------------------ active
def _feedback(obs: Observation, sem: Semantics) -> tuple[np.ndarray, np.ndarray]:
    """(receive times [s], applied inputs (n, 2): throttle, fuel) of the valid feedback."""
    thr, fuel = sem.feedback["throttle_cmd"], sem.feedback["fuel_flow_cmd"]
    rows = [(s.recv_s, s.out.signals[thr], s.out.signals[fuel])
            for s in obs.samples.get(sem.feedback_topic, []) if isinstance(s.out, Decoded)]
    a = np.array(rows, dtype=float).reshape(-1, 3)
    return a[:, 0], a[:, 1:]


def _near(u: np.ndarray, e: Sequence[float], tol: Sequence[float]) -> np.ndarray:
    return (np.abs(u[:, 0] - e[0]) <= tol[0]) & (np.abs(u[:, 1] - e[1]) <= tol[1])


def reached(t: np.ndarray, u: np.ndarray, ph: Phase, tol: Sequence[float],
            expect: Sequence[float] | None = None) -> float | None:
    """Seconds from the phase start to the first feedback at ``expect`` (default: the phase's)
    received in the phase; None if never."""
    e = expect if expect is not None else ph.expect
    sel = (t >= ph.t0) & (t <= ph.t1)
    hit = np.nonzero(sel & _near(u, e, tol))[0]
    return float(t[hit[0]] - ph.t0) if hit.size else None


def _held(t: np.ndarray, u: np.ndarray, t0: float, t1: float, e: Sequence[float],
          tol: Sequence[float]) -> tuple[int, int, np.ndarray | None]:
    """(samples in [t0, t1], how many of them are not at ``e``, the first such one)."""
    sel = (t >= t0) & (t <= t1)
    off = sel & ~_near(u, e, tol)
    idx = np.nonzero(off)[0]
    return int(sel.sum()), int(off.sum()), (u[idx[0]] if idx.size else None)


def _fmt(u: Sequence[float] | None) -> str:
    return "-" if u is None else f"({u[0]:.4f}, {u[1]:.5f})"


def _active(obs: Observation, bi: BenchInterface, sem: Semantics,
            st: Settings) -> list[Result]:
    act = [c for c in CLAUSES.values() if c.active]
    fb = sem.feedback_topic
    if obs.mode == "passive":
        return [_na(c.id, fb if c.id < "C7" else "", "--passive: no commands sent")
                for c in act]
    if obs.blocked_active:
        return [_blocked(c.id, fb, obs.blocked_active) for c in act]
    t, u = _feedback(obs, sem)
    tol = st.tol
    cmd_period = 1.0 / bi.topic(sem.command_topic).rate_hz
    fb_period = 1.0 / bi.topic(fb).rate_hz
    follow_lim = cmd_period + fb_period
    idle = (sem.idle["throttle_cmd"], sem.idle["fuel_flow_cmd"])
    phases = {p.name: p for p in obs.phases}
    out: list[Result] = []
    slew = (sem.slew_rates["throttle_cmd"], sem.slew_rates["fuel_flow_cmd"])

    def follow(p: Phase, target: Sequence[float] | None = None
               ) -> tuple[float | None, float]:
        """(seconds to reach the target, its limit: one period + the slew from the applied
        inputs at the phase start, at the contract's slowest slew rates)."""
        e = target if target is not None else p.expect
        before = np.nonzero(t < p.t0)[0]
        u0 = u[before[-1]] if before.size else np.array(idle)
        slew_s = max(abs(e[0] - u0[0]) / slew[0], abs(e[1] - u0[1]) / slew[1])
        return reached(t, u, p, tol, e), follow_lim + slew_s

    lim_follow = f"<= {1e3 * follow_lim:.0f} ms + slew"

    # C4.1 follow
    lat, missed = [], []
    for p in obs.phases:
        if p.kind == "follow":
            d, lim_p = follow(p)
            (missed.append(p.name) if d is None else lat.append((d - lim_p, d, lim_p, p.name)))
    if missed or not lat:
        out.append(Result("C4.1", fb, "fail", f"not reached in {', '.join(missed) or '-'}",
                          lim_follow, None, "the applied inputs never reached the command"))
    else:
        margin, d, lim_p, name = max(lat)
        out.append(Result("C4.1", fb, "pass" if margin <= 0 else "fail",
                          f"max {1e3 * max(x[1] for x in lat):.0f} ms over {len(lat)} steps; "
                          f"tightest {name} {1e3 * d:.0f} of {1e3 * lim_p:.0f} ms", lim_follow,
                          max(x[1] for x in lat)))

    # C4.2 clamp (or reject, counted)
    p = phases.get("clamp")
    lo = (sem.limits["throttle_cmd"][0], sem.limits["fuel_flow_cmd"][0])
    if p is not None:
        prev = p.info["previous"]
        lim = f"-> {_fmt(lo)} (or held at {_fmt(prev)}, counted)"
        d, lim_p = follow(p, lo)
        t_set = p.t0 + lim_p
        n, off, first = _held(t, u, t_set, p.t1, lo, tol)
        n2, off2, _ = _held(t, u, p.t0, p.t1, prev, tol)
        nxt = phases.get("nonfinite")
        counted = _diag_increase(obs, p.t0, p.t1, nxt.t0 if nxt is not None else math.inf)
        if d is not None and d <= lim_p and n and not off:
            out.append(Result("C4.2", fb, "pass", f"clamped {_fmt(lo)} after {1e3 * d:.0f} ms",
                              lim, d))
        elif n2 and not off2 and counted:
            out.append(Result("C4.2", fb, "pass", f"rejected ({counted} counted)", lim, 0.0))
        else:
            got = first if first is not None else (u[(t >= t_set) & (t <= p.t1)][-1:]
                                                   .ravel() if n else None)
            out.append(Result("C4.2", fb, "fail", f"applied {_fmt(got)} for command "
                              f"{_fmt(p.command)}", lim, None,
                              "neither clamped nor rejected (counted)"))
    # C4.3 NaN/inf ignored
    p = phases.get("nonfinite")
    if p is not None:
        n, off, first = _held(t, u, p.t0, p.t1, p.expect, tol)
        ok = n > 0 and off == 0
        out.append(Result("C4.3", fb, "pass" if ok else "fail",
                          f"{off} of {n} samples moved" + (f" (to {_fmt(first)})" if off else ""),
                          f"held at {_fmt(p.expect)}", float(off)))

    # C5.1 watchdog
    p = phases.get("stop")
    wd_lim = sem.command_timeout_s + cmd_period + fb_period
    lim_wd = (f"<= {1e3 * wd_lim:.0f} ms after the last command ({sem.command_timeout_s:g} s "
              "after the first missed one + 1 sample)")
    wd_ok = False
    if p is not None:
        d = reached(t, u, p, tol, idle)
        wd_ok = d is not None and d <= wd_lim
        out.append(Result("C5.1", fb, "pass" if wd_ok else "fail",
                          f"idle after {1e3 * d:.0f} ms" if d is not None else
                          f"not idle {p.t1 - p.t0:.2f} s after the last command", lim_wd, d))
    # C5.2 resume
    p, p2 = phases.get("resume"), phases.get("rearm")
    if p is not None:
        how = sem.resume["with_arming" if obs.arming else "without_arming"]
        if not wd_ok:
            out.append(_blocked("C5.2", fb, "C5.1", how))
        elif how == "follow":
            d, lim_p = follow(p)
            ok = d is not None and d <= lim_p
            out.append(Result("C5.2", fb, "pass" if ok else "fail",
                              f"followed after {1e3 * d:.0f} ms" if d is not None else
                              "did not follow", f"follow, {lim_follow}", d))
        else:
            n, off, first = _held(t, u, p.t0, p.t1, idle, tol)
            d, lim_p = follow(p2) if p2 is not None else (None, 0.0)
            ok = n > 0 and off == 0 and d is not None and d <= lim_p
            out.append(Result("C5.2", fb, "pass" if ok else "fail",
                              f"{off} of {n} samples moved before ~/arm; followed "
                              + (f"{1e3 * d:.0f} ms after ~/arm" if d is not None else "never"),
                              f"idle until ~/arm, then {lim_follow}", d))
    # C5.3 NaN/inf do not feed the watchdog
    p = phases.get("nonfinite_only")
    if p is not None:
        if not wd_ok:
            out.append(_blocked("C5.3", fb, "C5.1", lim_wd))
        else:
            d = reached(t, u, p, tol, idle)
            ok = d is not None and d <= wd_lim
            out.append(Result("C5.3", fb, "pass" if ok else "fail",
                              f"idle after {1e3 * d:.0f} ms" if d is not None else
                              f"not idle {p.t1 - p.t0:.2f} s after the last valid command "
                              "(NaN/inf fed the watchdog?)", lim_wd.replace("command", "valid "
                                                                            "command"), d))
    # C6 arming and e-stop
    out += _arming(obs, t, u, phases, idle, follow_lim, follow, fb, tol)
    # C7 smoke
    out += _smoke(obs, bi, phases)
    return out


def _diag_increase(obs: Observation, t0: float, t1: float, t_end: float) -> int:
    """How much the bench's rejection count (/diagnostics ``rejected_messages``) grew from the
    last report before ``t0`` to the first after ``t1``, before ``t_end`` (the sequence waits
    for it, and sends nothing else invalid until ``t_end``)."""
    before = [n for t, n in obs.diag_log if t <= t0]
    after = [n for t, n in obs.diag_log if t1 < t <= t_end]
    if not before or not after:
        return 0
    return max(0, after[0] - before[-1])


def _arming(obs: Observation, t: np.ndarray, u: np.ndarray, phases: Mapping[str, Phase],
            idle: tuple[float, float], follow_lim: float,
            follow: Callable[[Phase], tuple[float | None, float]], fb: str,
            tol: Sequence[float]) -> list[Result]:
    lim_follow = f"<= {1e3 * follow_lim:.0f} ms"
    ids = ("C6.1", "C6.2", "C6.3", "C6.4")
    if not obs.arming:
        return [_na(c, fb, "the bench exposes no arming services "
                           "(bench_semantics.arming)") for c in ids]
    out = []
    calls = obs.calls
    p = phases.get("unarmed")
    if p is not None:
        n, off, first = _held(t, u, p.t0, p.t1, idle, tol)
        armed = calls.get("arm", (False, "not called"))
        ok = n > 0 and off == 0 and armed[0]
        out.append(Result("C6.1", fb, "pass" if ok else "fail",
                          f"{off} of {n} moved before ~/arm; arm: {armed[1]}",
                          "idle until armed; arm accepted", float(off)))
    p = phases.get("estop")
    if p is not None:
        d = reached(t, u, p, tol, idle)
        hold = phases.get("estop_latched")
        n, off, _ = _held(t, u, hold.t0, hold.t1, idle, tol) if hold else (0, 1, None)
        refused = calls.get("arm_while_estop", (True, "not called"))
        ok = (d is not None and d <= follow_lim and n > 0 and off == 0 and not refused[0])
        out.append(Result("C6.2", fb, "pass" if ok else "fail",
                          (f"idle after {1e3 * d:.0f} ms" if d is not None else "not idle")
                          + f"; {off} of {n} moved while latched; arm: {refused[1]}",
                          f"idle {lim_follow}; latched", d))
    p = phases.get("cleared")
    if p is not None:
        cleared = calls.get("clear_estop", (False, "not called"))
        rearmed = calls.get("arm_after_clear", (False, "not called"))
        d, lim_p = follow(p)
        ok = cleared[0] and rearmed[0] and d is not None and d <= lim_p
        out.append(Result("C6.3", fb, "pass" if ok else "fail",
                          f"clear: {cleared[1]}; arm: {rearmed[1]}; followed "
                          + (f"after {1e3 * d:.0f} ms" if d is not None else "never"),
                          f"accepted; follow {lim_follow} + slew", d))
    p = phases.get("estop_topic")
    if p is not None:
        if not obs.estop_topic:
            out.append(Result("C6.4", fb, "fail", "no subscriber on the e-stop topic",
                              "subscribed; idle", None))
        else:
            d = reached(t, u, p, tol, idle)
            ok = d is not None and d <= follow_lim
            out.append(Result("C6.4", fb, "pass" if ok else "fail",
                              f"idle after {1e3 * d:.0f} ms" if d is not None else "not idle",
                              f"idle {lim_follow}", d))
    return out


def _segment_mean(obs: Observation, topic: str, signal: str, p: Phase,
                  frac: float) -> tuple[float, float, int]:
    """Mean, standard error and count of a signal over the last ``frac`` of a phase."""
    t0 = p.t1 - frac * (p.t1 - p.t0)
    v = np.array([s.out.signals[signal] for s in obs.samples.get(topic, [])
                  if isinstance(s.out, Decoded) and t0 <= s.recv_s <= p.t1], dtype=float)
    if v.size < 3:
        return math.nan, math.nan, int(v.size)
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size)), int(v.size)


def _smoke(obs: Observation, bi: BenchInterface, phases: Mapping[str, Phase]) -> list[Result]:
    out = []
    for cid, topic, signal, a, b, sign, unit in (
            ("C7.1", bi.topic_of("thrust").name, "thrust", "base", "thrust_step", +1, "N"),
            ("C7.2", bi.topic_of("lambda").name, "lambda", "thrust_step", "fuel_step", -1, "")):
        pa, pb = phases.get(a), phases.get(b)
        if pa is None or pb is None:
            out.append(_na(cid, topic, "the --max-throttle/--max-fuel limits leave no step"))
            continue
        ma, sa, na = _segment_mean(obs, topic, signal, pa, 0.5)
        mb, sb, nb = _segment_mean(obs, topic, signal, pb, 0.5)
        delta = mb - ma
        noise = 3.0 * math.hypot(sa, sb)
        lim = f"{'>' if sign > 0 else '<'} 0, |delta| > 3 sigma"
        if not (math.isfinite(delta) and math.isfinite(noise)):
            out.append(Result(cid, topic, "fail", f"too few valid samples ({na}, {nb})", lim))
            continue
        ok = sign * delta > 0 and abs(delta) > noise
        out.append(Result(cid, topic, "pass" if ok else "fail",
                          f"{delta:+.4g} {unit} (3 sigma {noise:.2g})".replace("  ", " "), lim,
                          delta, f"{signal} {ma:.4g} -> {mb:.4g}"))
    return out


def mandatory_failures(results: Sequence[Result]) -> list[Result]:
    return [r for r in results if r.verdict == "fail" and CLAUSES[r.clause].mandatory]
