"""Passive clauses C1 (graph), C2 (timing) and C3 (values): judged from what the bench
publishes, with or without commands (no ROS)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from dfls_ros.conformance.model import (
    LAYOUT_REASONS,
    Graph,
    Observation,
    Result,
    Sample,
    Semantics,
    Settings,
    blocked_result,
)
from dfls_ros.interface import BenchInterface, Decoded, Rejection


def passive(obs: Observation, bi: BenchInterface, sem: Semantics, st: Settings) -> list[Result]:
    """C1.1-C3.3 for every topic (unsorted)."""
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
    return out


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
        return blocked_result("C1.2", name, "C1.1", "compatible")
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
        return blocked_result("C1.5", name, block, "0 malformed")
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
        return [blocked_result(c, name, block, lim) for c, lim in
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
        return ([blocked_result("C3.1", name, block, "finite"),
                 blocked_result("C3.2", name, block, "range")]
                + [blocked_result("C3.3", s.name, block) for s in env])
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
