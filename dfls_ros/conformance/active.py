"""Active clauses C4 (commands), C5 (watchdog), C6 (arming, e-stop) and C7 (smoke): judged
from the applied-input feedback against the kit's command phases (no ROS)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dfls_ros.conformance.model import (
    CLAUSES,
    Observation,
    Phase,
    Result,
    Semantics,
    Settings,
    blocked_result,
    na_result,
)
from dfls_ros.interface import BenchInterface, Decoded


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


@dataclass
class _Trace:
    """The feedback of one active run and the limits every active clause shares."""

    obs: Observation
    sem: Semantics
    t: np.ndarray
    u: np.ndarray
    tol: tuple[float, float]
    phases: dict[str, Phase]
    idle: tuple[float, float]
    slew: tuple[float, float]
    follow_lim: float       # one command period + one feedback period [s]
    wd_lim: float           # the watchdog timeout + one command + one feedback period [s]
    fb: str

    @classmethod
    def of(cls, obs: Observation, bi: BenchInterface, sem: Semantics, st: Settings) -> _Trace:
        t, u = _feedback(obs, sem)
        cmd_period = 1.0 / bi.topic(sem.command_topic).rate_hz
        fb_period = 1.0 / bi.topic(sem.feedback_topic).rate_hz
        return cls(obs, sem, t, u, st.tol, {p.name: p for p in obs.phases},
                   (sem.idle["throttle_cmd"], sem.idle["fuel_flow_cmd"]),
                   (sem.slew_rates["throttle_cmd"], sem.slew_rates["fuel_flow_cmd"]),
                   cmd_period + fb_period, sem.command_timeout_s + cmd_period + fb_period,
                   sem.feedback_topic)

    @property
    def lim_follow(self) -> str:
        return f"<= {1e3 * self.follow_lim:.0f} ms + slew"

    def follow(self, p: Phase, target: Sequence[float] | None = None
               ) -> tuple[float | None, float]:
        """(seconds to reach the target, its limit: one period + the slew from the applied
        inputs at the phase start, at the contract's slowest slew rates)."""
        e = target if target is not None else p.expect
        before = np.nonzero(self.t < p.t0)[0]
        u0 = self.u[before[-1]] if before.size else np.array(self.idle)
        slew_s = max(abs(e[0] - u0[0]) / self.slew[0], abs(e[1] - u0[1]) / self.slew[1])
        return reached(self.t, self.u, p, self.tol, e), self.follow_lim + slew_s

    def reached(self, p: Phase, e: Sequence[float] | None = None) -> float | None:
        return reached(self.t, self.u, p, self.tol, e)

    def held(self, t0: float, t1: float, e: Sequence[float]
             ) -> tuple[int, int, np.ndarray | None]:
        return _held(self.t, self.u, t0, t1, e, self.tol)


def active(obs: Observation, bi: BenchInterface, sem: Semantics,
           st: Settings) -> list[Result]:
    """C4.1-C7.2 (n/a with --passive, blocked if the command sequence could not run)."""
    act = [c for c in CLAUSES.values() if c.active]
    fb = sem.feedback_topic
    if obs.mode == "passive":
        return [na_result(c.id, fb if c.id < "C7" else "", "--passive: no commands sent")
                for c in act]
    if obs.blocked_active:
        return [blocked_result(c.id, fb, obs.blocked_active) for c in act]
    tr = _Trace.of(obs, bi, sem, st)
    return (_c41(tr) + _c42(tr) + _c43(tr) + _watchdog(tr) + _arming(tr)
            + _smoke(obs, bi, tr.phases))


# ------------------------------------------------------------------------------ C4 commands
def _c41(tr: _Trace) -> list[Result]:
    """C4.1: every follow phase's set-point reached within its limit."""
    lat, missed = [], []
    for p in tr.obs.phases:
        if p.kind == "follow":
            d, lim_p = tr.follow(p)
            (missed.append(p.name) if d is None else lat.append((d - lim_p, d, lim_p, p.name)))
    if missed or not lat:
        return [Result("C4.1", tr.fb, "fail", f"not reached in {', '.join(missed) or '-'}",
                       tr.lim_follow, None, "the applied inputs never reached the command")]
    margin, d, lim_p, name = max(lat)
    worst = max(x[1] for x in lat)
    return [Result("C4.1", tr.fb, "pass" if margin <= 0 else "fail",
                   f"max {1e3 * worst:.0f} ms over {len(lat)} steps; "
                   f"tightest {name} {1e3 * d:.0f} of {1e3 * lim_p:.0f} ms", tr.lim_follow,
                   worst)]


def _c42(tr: _Trace) -> list[Result]:
    """C4.2: the below-limits command clamped to the lower limits, or rejected and counted."""
    p = tr.phases.get("clamp")
    if p is None:
        return []
    sem = tr.sem
    lo = (sem.limits["throttle_cmd"][0], sem.limits["fuel_flow_cmd"][0])
    prev = p.info["previous"]
    lim = f"-> {_fmt(lo)} (or held at {_fmt(prev)}, counted)"
    d, lim_p = tr.follow(p, lo)
    t_set = p.t0 + lim_p
    n, off, first = tr.held(t_set, p.t1, lo)
    n2, off2, _ = tr.held(p.t0, p.t1, prev)
    nxt = tr.phases.get("nonfinite")
    counted = _diag_increase(tr.obs, p.t0, p.t1, nxt.t0 if nxt is not None else math.inf)
    if d is not None and d <= lim_p and n and not off:
        return [Result("C4.2", tr.fb, "pass", f"clamped {_fmt(lo)} after {1e3 * d:.0f} ms",
                       lim, d)]
    if n2 and not off2 and counted:
        return [Result("C4.2", tr.fb, "pass", f"rejected ({counted} counted)", lim, 0.0)]
    sel = (tr.t >= t_set) & (tr.t <= p.t1)
    got = first if first is not None else (tr.u[sel][-1:].ravel() if n else None)
    return [Result("C4.2", tr.fb, "fail", f"applied {_fmt(got)} for command "
                   f"{_fmt(p.command)}", lim, None, "neither clamped nor rejected (counted)")]


def _diag_increase(obs: Observation, t0: float, t1: float, t_end: float) -> int:
    """How much the bench's rejection count (/diagnostics ``rejected_messages``) grew from the
    last report before ``t0`` to the first after ``t1``, before ``t_end`` (the sequence waits
    for it, and sends nothing else invalid until ``t_end``)."""
    before = [n for t, n in obs.diag_log if t <= t0]
    after = [n for t, n in obs.diag_log if t1 < t <= t_end]
    if not before or not after:
        return 0
    return max(0, after[0] - before[-1])


def _c43(tr: _Trace) -> list[Result]:
    """C4.3: the applied inputs do not move while NaN/inf commands arrive."""
    p = tr.phases.get("nonfinite")
    if p is None:
        return []
    n, off, first = tr.held(p.t0, p.t1, p.expect)
    ok = n > 0 and off == 0
    return [Result("C4.3", tr.fb, "pass" if ok else "fail",
                   f"{off} of {n} samples moved" + (f" (to {_fmt(first)})" if off else ""),
                   f"held at {_fmt(p.expect)}", float(off))]


# ------------------------------------------------------------------------------ C5 watchdog
def _watchdog(tr: _Trace) -> list[Result]:
    """C5.1 idle after the commands stop; C5.2 the resume; C5.3 NaN/inf do not feed it."""
    out = []
    lim_wd = (f"<= {1e3 * tr.wd_lim:.0f} ms after the last command "
              f"({tr.sem.command_timeout_s:g} s after the first missed one + 1 sample)")
    wd_ok = False
    p = tr.phases.get("stop")
    if p is not None:
        d = tr.reached(p, tr.idle)
        wd_ok = d is not None and d <= tr.wd_lim
        out.append(Result("C5.1", tr.fb, "pass" if wd_ok else "fail",
                          f"idle after {1e3 * d:.0f} ms" if d is not None else
                          f"not idle {p.t1 - p.t0:.2f} s after the last command", lim_wd, d))
    p = tr.phases.get("resume")
    if p is not None:
        out.append(_c52(tr, p, wd_ok))
    p = tr.phases.get("nonfinite_only")
    if p is not None:
        lim = lim_wd.replace("command", "valid command")
        if not wd_ok:
            out.append(blocked_result("C5.3", tr.fb, "C5.1", lim))
        else:
            d = tr.reached(p, tr.idle)
            ok = d is not None and d <= tr.wd_lim
            out.append(Result("C5.3", tr.fb, "pass" if ok else "fail",
                              f"idle after {1e3 * d:.0f} ms" if d is not None else
                              f"not idle {p.t1 - p.t0:.2f} s after the last valid command "
                              "(NaN/inf fed the watchdog?)", lim, d))
    return out


def _c52(tr: _Trace, p: Phase, wd_ok: bool) -> Result:
    """C5.2: after the trip, follow the next command, or (with arming) stay idle until
    ~/arm and follow then."""
    how = tr.sem.resume["with_arming" if tr.obs.arming else "without_arming"]
    if not wd_ok:
        return blocked_result("C5.2", tr.fb, "C5.1", how)
    if how == "follow":
        d, lim_p = tr.follow(p)
        ok = d is not None and d <= lim_p
        return Result("C5.2", tr.fb, "pass" if ok else "fail",
                      f"followed after {1e3 * d:.0f} ms" if d is not None else
                      "did not follow", f"follow, {tr.lim_follow}", d)
    n, off, _ = tr.held(p.t0, p.t1, tr.idle)
    p2 = tr.phases.get("rearm")
    d, lim_p = tr.follow(p2) if p2 is not None else (None, 0.0)
    ok = n > 0 and off == 0 and d is not None and d <= lim_p
    return Result("C5.2", tr.fb, "pass" if ok else "fail",
                  f"{off} of {n} samples moved before ~/arm; followed "
                  + (f"{1e3 * d:.0f} ms after ~/arm" if d is not None else "never"),
                  f"idle until ~/arm, then {tr.lim_follow}", d)


# ------------------------------------------------------------------------------ C6 arming
def _arming(tr: _Trace) -> list[Result]:
    ids = ("C6.1", "C6.2", "C6.3", "C6.4")
    if not tr.obs.arming:
        return [na_result(c, tr.fb, "the bench exposes no arming services "
                              "(bench_semantics.arming)") for c in ids]
    lim_follow = f"<= {1e3 * tr.follow_lim:.0f} ms"
    calls, phases, fb = tr.obs.calls, tr.phases, tr.fb
    out = []
    p = phases.get("unarmed")
    if p is not None:
        n, off, _ = tr.held(p.t0, p.t1, tr.idle)
        armed = calls.get("arm", (False, "not called"))
        ok = n > 0 and off == 0 and armed[0]
        out.append(Result("C6.1", fb, "pass" if ok else "fail",
                          f"{off} of {n} moved before ~/arm; arm: {armed[1]}",
                          "idle until armed; arm accepted", float(off)))
    p = phases.get("estop")
    if p is not None:
        d = tr.reached(p, tr.idle)
        hold = phases.get("estop_latched")
        n, off, _ = tr.held(hold.t0, hold.t1, tr.idle) if hold else (0, 1, None)
        refused = calls.get("arm_while_estop", (True, "not called"))
        ok = (d is not None and d <= tr.follow_lim and n > 0 and off == 0 and not refused[0])
        out.append(Result("C6.2", fb, "pass" if ok else "fail",
                          (f"idle after {1e3 * d:.0f} ms" if d is not None else "not idle")
                          + f"; {off} of {n} moved while latched; arm: {refused[1]}",
                          f"idle {lim_follow}; latched", d))
    p = phases.get("cleared")
    if p is not None:
        cleared = calls.get("clear_estop", (False, "not called"))
        rearmed = calls.get("arm_after_clear", (False, "not called"))
        d, lim_p = tr.follow(p)
        ok = cleared[0] and rearmed[0] and d is not None and d <= lim_p
        out.append(Result("C6.3", fb, "pass" if ok else "fail",
                          f"clear: {cleared[1]}; arm: {rearmed[1]}; followed "
                          + (f"after {1e3 * d:.0f} ms" if d is not None else "never"),
                          f"accepted; follow {lim_follow} + slew", d))
    p = phases.get("estop_topic")
    if p is not None:
        if not tr.obs.estop_topic:
            out.append(Result("C6.4", fb, "fail", "no subscriber on the e-stop topic",
                              "subscribed; idle", None))
        else:
            d = tr.reached(p, tr.idle)
            ok = d is not None and d <= tr.follow_lim
            out.append(Result("C6.4", fb, "pass" if ok else "fail",
                              f"idle after {1e3 * d:.0f} ms" if d is not None else "not idle",
                              f"idle {lim_follow}", d))
    return out


# ------------------------------------------------------------------------------ C7 smoke
def _segment_mean(obs: Observation, topic: str, signal: str, p: Phase,
                  frac: float) -> tuple[float, float, int]:
    """Mean, standard error and count of a signal over the last ``frac`` of a phase."""
    t0 = p.t1 - frac * (p.t1 - p.t0)
    v = np.array([s.out.signals[signal] for s in obs.samples.get(topic, [])
                  if isinstance(s.out, Decoded) and t0 <= s.recv_s <= p.t1], dtype=float)
    if v.size < 3:
        return math.nan, math.nan, int(v.size)
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size)), int(v.size)


def _smoke(obs: Observation, bi: BenchInterface, phases: dict[str, Phase]) -> list[Result]:
    out = []
    for cid, topic, signal, a, b, sign, unit in (
            ("C7.1", bi.topic_of("thrust").name, "thrust", "base", "thrust_step", +1, "N"),
            ("C7.2", bi.topic_of("lambda").name, "lambda", "thrust_step", "fuel_step", -1, "")):
        pa, pb = phases.get(a), phases.get(b)
        if pa is None or pb is None:
            out.append(na_result(cid, topic, "the --max-throttle/--max-fuel limits leave no step"))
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
