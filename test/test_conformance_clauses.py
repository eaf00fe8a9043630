"""dfls-conformance clauses without ROS: made-up observations in, verdicts out.

``clauses.evaluate`` judges what the probe recorded. Here the observation comes from a small
bench model in simulated time (:class:`MiniBench`: applies valid commands after a delay,
clamps, ignores NaN/inf, a 0.5 s watchdog, optional arming and e-stop, thrust and lambda
from the applied inputs), driven by the kit's own command sequence (:func:`_sequence`,
the phases of ``runner.Sequencer.run``). The conforming bench passes every clause, with and
without arming; each break of the model, or of the recorded samples / graph, fails exactly
the clause(s) it should, and nothing else. Every test runs in milliseconds.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest

from dfls_ros.conformance.clauses import (
    CLAUSES,
    Endpoint,
    Graph,
    Observation,
    Phase,
    Result,
    Sample,
    Semantics,
    Settings,
    evaluate,
    mandatory_failures,
)
from dfls_ros.conformance.runner import BASE, FUEL_STEP, THRUST_STEP
from dfls_ros.interface import Decoded, Rejection, load_interface

BI = load_interface()
SEM = Semantics.from_interface(BI)
FB = SEM.feedback_topic
CMD_DT, FB_DT = 0.1, 0.05
IDLE = (SEM.idle["throttle_cmd"], SEM.idle["fuel_flow_cmd"])
LIMITS = (SEM.limits["throttle_cmd"], SEM.limits["fuel_flow_cmd"])
WALL0_NS = 1_700_000_000_000_000_000
NAN = [(math.nan, BASE[1]), (BASE[0], math.inf), (-math.inf, math.nan)]


@dataclasses.dataclass
class MiniBench:
    """A bench side in simulated time. The defaults conform; each flag is one break."""

    arming: bool = True
    delay: float = 0.03            # command -> applied
    timeout: float = 0.5           # watchdog (math.inf: none)
    clamp: bool = True
    reject_limits: bool = False    # reject out-of-limit commands instead (counted if ...)
    count_rejects: bool = True
    nan_feeds_watchdog: bool = False
    nan_idles: bool = False        # a NaN command sends the bench to idle (not ignored)
    follow_unarmed: bool = False
    rearm_needed: bool | None = None  # None: as the contract says (with arming: yes)
    arm_while_estop: bool = False  # ~/arm accepted while e-stopped, and un-latches
    arm_ok_but_latched: bool = False  # ~/arm answers ok while e-stopped (stays latched)
    estop_not_latched: bool = False   # e-stop idles once, the next command is followed
    clear_ok: bool = True
    estop_topic: bool = True
    fuel_cap: float = math.inf     # applied fuel never above this
    thrust_sign: float = 1.0
    lambda_sign: float = -1.0      # lambda ~ throttle / fuel (falls with fuel)

    def __post_init__(self) -> None:
        self.u = IDLE
        self.last_valid = -math.inf
        self.tripped = True
        self.armed = not self.arming
        self.estopped = False
        self.rejects = 0

    # -- inputs ------------------------------------------------------------------------------
    def command(self, t: float, c: tuple[float, float]) -> None:
        if not all(math.isfinite(x) for x in c):
            self.rejects += 1
            if self.nan_feeds_watchdog:
                self.last_valid = t
            if self.nan_idles:
                self.u = IDLE
            return
        lo = (LIMITS[0][0], LIMITS[1][0])
        hi = (LIMITS[0][1], LIMITS[1][1])
        inside = all(a <= x <= b for x, a, b in zip(c, lo, hi, strict=True))
        if not inside and self.reject_limits:
            self.rejects += int(self.count_rejects)
            return
        self.last_valid = t
        self.tripped = False
        if (self.armed or self.follow_unarmed) and (not self.estopped
                                                     or self.estop_not_latched):
            if self.clamp:
                c = tuple(min(max(x, a), b) for x, a, b in zip(c, lo, hi, strict=True))
            self.u = (c[0], min(c[1], self.fuel_cap))

    def _rearm(self) -> bool:
        return self.arming if self.rearm_needed is None else self.rearm_needed

    def call(self, service: str) -> tuple[bool, str]:
        if service == "arm":
            if self.estopped and self.arm_ok_but_latched:
                return True, "ok"
            if self.estopped and not self.arm_while_estop:
                return False, "e-stop latched"
            self.armed, self.estopped = True, False
        elif service == "disarm":
            self.armed, self.u = False, IDLE
        elif service == "estop":
            self.estopped, self.u = True, IDLE
            self.armed = self.armed and self.estop_not_latched
        elif service == "clear_estop":
            if not self.clear_ok:
                return False, "refused"
            self.estopped = False
        return True, "ok"

    def estop_msg(self, on: bool) -> None:
        if on and self.estop_topic:
            self.call("estop")

    def tick(self, t: float) -> None:
        if not self.tripped and t - self.last_valid > self.timeout:
            self.tripped, self.u = True, IDLE
            if self._rearm():
                self.armed = False


def _sequence(arming: bool, s: float = 0.7) -> tuple[list[Phase], list[tuple], dict]:
    """The kit's phases (runner.Sequencer.run) in simulated time, with the events they send:
    (t, "cmd", (thr, fuel)) | (t, "call", key, service) | (t, "estop", bool)."""
    phases: list[Phase] = []
    events: list[tuple] = []
    clock = [0.5]
    last_valid = [None]

    def hold(name, kind, u, seconds, expect=None, t0=None, **info) -> Phase:
        cycle = u if isinstance(u, list) else [u]
        start = clock[0]
        k = 0
        while k * CMD_DT < seconds - 1e-9:
            c = cycle[k % len(cycle)]
            events.append((start + k * CMD_DT, "cmd", c))
            if all(math.isfinite(x) for x in c):
                last_valid[0] = start + k * CMD_DT
            k += 1
        clock[0] = start + seconds
        ph = Phase(name, kind, start if t0 is None else t0, clock[0], cycle[0], expect, info)
        phases.append(ph)
        return ph

    def call(key: str, service: str) -> None:
        events.append((clock[0], "call", key, service))
        clock[0] += 0.01

    if arming:
        call("disarm_first", "disarm")
        hold("unarmed", "unarmed", BASE, 0.4 * s)
        call("arm", "arm")
    hold("base", "follow", BASE, 1.0 * s, BASE)
    hold("thrust_step", "follow", THRUST_STEP, 1.2 * s, THRUST_STEP)
    hold("fuel_step", "follow", FUEL_STEP, 0.8 * s, FUEL_STEP)
    hold("back", "follow", BASE, 0.4 * s, BASE)
    hold("clamp", "clamp", (0.0, 0.0), 0.4 * s, None, previous=BASE)
    hold("count_wait", "hold", BASE, 1.2)  # the kit waits for /diagnostics if not clamped
    hold("settle", "follow", BASE, 0.4 * s, BASE)
    hold("nonfinite", "nonfinite", NAN, 0.3, BASE)
    hold("after_nonfinite", "hold", BASE, 0.2 * s, BASE)
    wd = SEM.command_timeout_s + CMD_DT + FB_DT
    t_last = last_valid[0]
    clock[0] = t_last + wd + 0.5
    phases.append(Phase("stop", "stop", t_last, clock[0], None, IDLE))
    hold("resume", "resume", BASE, (0.5 if arming else 0.4) * s, BASE)
    if arming:
        call("rearm", "arm")
        hold("rearm", "rearm", BASE, 0.4 * s, BASE)
    hold("nonfinite_only", "nonfinite_wd", NAN, wd + 0.5, IDLE, t0=last_valid[0])
    if arming:
        call("rearm_after_nonfinite", "arm")
        hold("after_nonfinite_only", "hold", BASE, 0.3 * s, BASE)
        t0 = clock[0]
        call("estop", "estop")
        hold("estop", "estop", BASE, 0.3 * s, IDLE, t0=t0)
        latched = clock[0]
        hold("estop_latched_a", "estop_latched", BASE, 0.2 * s, IDLE)
        call("arm_while_estop", "arm")
        hold("estop_latched_b", "estop_latched", BASE, 0.2 * s, IDLE)
        phases.append(Phase("estop_latched", "estop_latched", latched, clock[0], BASE, IDLE))
        call("clear_estop", "clear_estop")
        call("arm_after_clear", "arm")
        hold("cleared", "cleared", BASE, 0.4 * s, BASE)
        t0 = clock[0]
        events.append((t0, "estop", True))
        hold("estop_topic", "estop_topic", BASE, 0.4 * s, IDLE, t0=t0)
        events.append((clock[0], "estop", False))
        call("clear_after_topic", "clear_estop")
        call("disarm_last", "disarm")
    return phases, events, {"end": clock[0] + 0.3}


def _readings(u: tuple[float, float], bench: MiniBench, rng: np.random.Generator
              ) -> dict[str, dict[str, float]]:
    thr, fuel = u
    thr, fuel = max(thr, 0.01), max(fuel, 1e-4)  # a bench that does not clamp (0, 0)
    lam = 0.013 * thr / fuel if bench.lambda_sign < 0 else fuel / thr / 0.013
    return {
        "/dfls/engine/shaft": {"engine_speed": 150.0 + 600.0 * thr, "engine_torque": 2.0},
        "/dfls/engine/lambda": {"lambda": lam + 0.002 * rng.standard_normal()},
        "/dfls/engine/manifold_pressure": {"manifold_pressure": 60000.0 + 1e5 * thr},
        FB: {"throttle_actual": thr, "fuel_flow_actual": fuel},
        "/dfls/fan/thrust": {"thrust": bench.thrust_sign * 900.0 * thr
                             + 0.5 * rng.standard_normal()},
    }


def observe(bench: MiniBench | None = None, mode: str = "active",
            mutate: Callable[[Observation], None] | None = None) -> list[Result]:
    """Run the sequence on the bench model, record what the probe would, evaluate."""
    bench = bench or MiniBench()
    rng = np.random.default_rng(7)
    phases, events, info = _sequence(bench.arming) if mode == "active" else ([], [], {
        "end": 5.0})
    queue = sorted(((ev[0] + (bench.delay if ev[1] == "cmd" else 0.0), i, ev)
                    for i, ev in enumerate(events)), key=lambda x: (x[0], x[1]))
    calls: dict[str, tuple[bool, str]] = {}
    samples: dict[str, list[Sample]] = {t.name: [] for t in BI.by_direction(
        "bench_to_controller")}
    diag: list[tuple[float, int]] = []
    q = 0
    n = int(info["end"] / FB_DT)
    for k in range(n):
        ts = k * FB_DT
        while q < len(queue) and queue[q][0] <= ts:
            ev = queue[q][2]
            if ev[1] == "cmd":
                bench.command(ev[0], ev[2])
            elif ev[1] == "call":
                calls[ev[2]] = bench.call(ev[3])
            else:
                bench.estop_msg(ev[2])
            q += 1
        bench.tick(ts)
        if k % 20 == 0:
            diag.append((ts, bench.rejects))
        for name, sig in _readings(bench.u, bench, rng).items():
            stamp = WALL0_NS + int(ts * 1e9)
            samples[name].append(Sample(stamp + 5_000_000, ts + 0.005, stamp,
                                        BI.topic(name).frame_id, Decoded(name, stamp, sig)))
    graph = _graph(bench)
    obs = Observation(mode, samples, graph, dataclasses.replace(graph), phases,
                      bench.arming, bench.arming, calls, diag, "", info["end"])
    if mutate is not None:
        mutate(obs)
    return evaluate(obs, BI, SEM, Settings())


def _graph(bench: MiniBench) -> Graph:
    g = Graph()
    for t in BI.by_direction("bench_to_controller"):
        g.publishers[t.name] = [Endpoint("/bench", t.type, "best_effort", True)]
    cmd = BI.topic(SEM.command_topic)
    g.subscribers[cmd.name] = [Endpoint("/bench", cmd.type, "reliable", True)]
    if bench.arming:
        g.services = {v: ["std_srvs/srv/Trigger"] for k, v in SEM.arming.items()
                      if k != "estop_topic"}
        g.subscribers[SEM.arming["estop_topic"]] = [
            Endpoint("/bench", "std_msgs/msg/Bool", "reliable", True)]
    return g


def fails(results: list[Result]) -> set[tuple[str, str]]:
    return {(r.clause, r.subject) for r in results if r.verdict == "fail"}


def _why(results: list[Result]) -> str:
    return "\n".join(f"{r.clause} {r.subject}: {r.verdict} {r.measured} [{r.limit}] {r.detail}"
                     for r in results if r.verdict != "pass")


# ------------------------------------------------------------------------------ conforming
def test_conforming_bench_with_arming_passes_every_clause() -> None:
    res = observe()
    assert {r.verdict for r in res} == {"pass"}, _why(res)
    assert {r.clause for r in res} == set(CLAUSES)
    assert not mandatory_failures(res)


def test_conforming_bench_without_arming_passes_all_but_c6() -> None:
    res = observe(MiniBench(arming=False))
    assert not fails(res), _why(res)
    assert {r.clause for r in res if r.verdict == "n/a"} == {"C6.1", "C6.2", "C6.3", "C6.4"}
    assert {r.clause for r in res if r.verdict == "pass"} == set(CLAUSES) - {
        "C6.1", "C6.2", "C6.3", "C6.4"}


def test_rejecting_and_counting_out_of_limit_commands_conforms() -> None:
    res = observe(MiniBench(reject_limits=True))
    assert {r.verdict for r in res} == {"pass"}, _why(res)
    c42 = next(r for r in res if r.clause == "C4.2")
    assert "rejected" in c42.measured, c42


def test_passive_and_blocked_active() -> None:
    res = observe(mode="passive")
    assert not fails(res), _why(res)
    act = {c.id for c in CLAUSES.values() if c.active}
    assert {r.clause for r in res if r.verdict == "n/a"} == act

    def block(o: Observation) -> None:
        o.blocked_active = "C1.3"

    res = observe(mutate=block)
    assert {r.clause for r in res if r.verdict == "blocked"} == act
    assert all("C1.3" in r.detail for r in res if r.verdict == "blocked")


# ------------------------------------------------------------------------------ graph (C1)
SHAFT, LAMBDA, PRESSURE, THRUST = ("/dfls/engine/shaft", "/dfls/engine/lambda",
                                   "/dfls/engine/manifold_pressure", "/dfls/fan/thrust")


def _set_pub(topic: str, ep: Endpoint) -> Callable[[Observation], None]:
    def f(o: Observation) -> None:
        o.graph.publishers[topic] = [ep]
    return f


def _samples(topic: str, fn: Callable[[list[Sample]], list[Sample]]
             ) -> Callable[[Observation], None]:
    def f(o: Observation) -> None:
        o.samples[topic] = fn(o.samples[topic])
    return f


def _each(fn: Callable[[Sample], Sample]) -> Callable[[list[Sample]], list[Sample]]:
    return lambda ss: [fn(s) for s in ss]


def _at(i: int, fn: Callable[[Sample], Sample]) -> Callable[[list[Sample]], list[Sample]]:
    return lambda ss: ss[:i] + [fn(ss[i])] + ss[i + 1:]


def _rej(reason: str) -> Callable[[Sample], Sample]:
    return lambda s: dataclasses.replace(s, out=Rejection(s.out.topic, reason, "made up"))


def _sub_cmd(ep: Endpoint | None) -> Callable[[Observation], None]:
    def f(o: Observation) -> None:
        o.graph.subscribers[SEM.command_topic] = [ep] if ep else []
    return f


def _foreign_cmd_pub(o: Observation) -> None:
    o.graph_end.publishers = dict(o.graph_end.publishers)
    o.graph_end.publishers[SEM.command_topic] = [
        Endpoint("/controller", "std_msgs/msg/Float64MultiArray", "reliable", True)]


def _swap(ss: list[Sample]) -> list[Sample]:
    ss = list(ss)
    a, b = ss[40], ss[41]
    ss[40] = dataclasses.replace(a, stamp_ns=b.stamp_ns)
    ss[41] = dataclasses.replace(b, stamp_ns=a.stamp_ns)
    return ss


def _shift(ns: int) -> Callable[[Sample], Sample]:
    return lambda s: dataclasses.replace(s, stamp_ns=s.stamp_ns + ns)


def _scaled(name: str, k: float) -> Callable[[Sample], Sample]:
    def f(s: Sample) -> Sample:
        sig = dict(s.out.signals, **{name: s.out.signals[name] * k})
        return dataclasses.replace(s, out=dataclasses.replace(s.out, signals=sig))
    return f


CMD_TYPE = "std_msgs/msg/Float64MultiArray"
OBSERVATION_BREAKS = {  # id -> (mutation, the (clause, subject) set that must fail)
    "wrong_type": (_set_pub(PRESSURE, Endpoint("/b", "std_msgs/msg/Float64", "be", True)),
                   {("C1.1", PRESSURE)}),
    "no_publisher": (lambda o: o.graph.publishers.pop(LAMBDA), {("C1.1", LAMBDA)}),
    "qos_incompatible": (_set_pub(SHAFT, Endpoint("/b", "sensor_msgs/msg/JointState", "x",
                                                  False, "durability")), {("C1.2", SHAFT)}),
    "no_command_subscriber": (_sub_cmd(None), {("C1.3", SEM.command_topic)}),
    "command_subscriber_wrong_type": (
        _sub_cmd(Endpoint("/b", "std_msgs/msg/Float32MultiArray", "reliable", True)),
        {("C1.3", SEM.command_topic)}),
    "command_subscriber_incompatible": (
        _sub_cmd(Endpoint("/b", CMD_TYPE, "reliable", False, "reliability")),
        {("C1.3", SEM.command_topic)}),
    "publisher_on_command_topic": (_foreign_cmd_pub, {("C1.4", SEM.command_topic)}),
    "bad_length": (_samples(THRUST, _at(30, _rej("bad_length"))), {("C1.5", THRUST)}),
    "half_rate": (_samples(PRESSURE, lambda ss: ss[::2]), {("C2.1", PRESSURE)}),
    "gap": (_samples(PRESSURE, lambda ss: ss[:50] + ss[58:]), {("C2.2", PRESSURE)}),
    "backward_stamp": (_samples(LAMBDA, _swap), {("C2.3", LAMBDA)}),
    "stale": (_samples(SHAFT, _each(_shift(-400_000_000))), {("C2.4", SHAFT)}),
    "future": (_samples(SHAFT, _each(_shift(200_000_000))), {("C2.4", SHAFT)}),
    "wrong_frame": (_samples(THRUST, _at(12, lambda s: dataclasses.replace(
        s, frame_id="base_link"))), {("C2.5", THRUST)}),
    "no_header": (_samples(PRESSURE, _each(lambda s: dataclasses.replace(
        s, stamp_ns=None, frame_id=None))),
        {(c, PRESSURE) for c in ("C2.2", "C2.3", "C2.4", "C2.5")}),
    "few_messages": (_samples(PRESSURE, lambda ss: ss[:5]),
                     {(c, PRESSURE) for c in ("C2.1", "C2.2", "C2.3", "C2.4", "C2.5")}),
    "nonfinite_value": (_samples(LAMBDA, _at(20, _rej("nonfinite"))), {("C3.1", LAMBDA)}),
    "out_of_range": (_samples(THRUST, _at(20, _rej("out_of_range"))), {("C3.2", THRUST)}),
    "rpm_not_rad_s": (_samples(SHAFT, _each(_scaled("engine_speed", 60 / (2 * math.pi)))),
                      {("C3.3", "engine_speed")}),
    "kpa_not_pa": (_samples(PRESSURE, _each(_scaled("manifold_pressure", 1e-3))),
                   {("C3.3", "manifold_pressure")}),
    "no_estop_subscriber": (lambda o: setattr(o, "estop_topic", False), {("C6.4", FB)}),
}


@pytest.mark.parametrize("name", sorted(OBSERVATION_BREAKS))
def test_observation_break_fails_exactly_its_clause(name: str) -> None:
    mutate, want = OBSERVATION_BREAKS[name]
    res = observe(mutate=mutate)
    assert fails(res) == want, _why(res)
    assert {(r.clause, r.subject) for r in mandatory_failures(res)} == want


def test_wrong_type_blocks_the_topics_data_clauses() -> None:
    res = observe(mutate=OBSERVATION_BREAKS["qos_incompatible"][0])
    blocked = {r.clause for r in res if r.verdict == "blocked"}
    assert blocked == {"C1.5", "C2.1", "C2.2", "C2.3", "C2.4", "C2.5", "C3.1", "C3.2", "C3.3"}
    assert all(r.detail == "blocked by C1.2" for r in res if r.verdict == "blocked")


# ------------------------------------------------------------------------------ behaviour
BENCH_BREAKS = {  # id -> (bench model, the clauses that must fail (on the feedback topic))
    "fuel_capped_below_a_step": (MiniBench(fuel_cap=0.0018), {"C4.1"}),
    "follows_too_slowly": (MiniBench(delay=0.3), {"C4.1", "C4.2"}),  # clamping is late too
    "no_clamp": (MiniBench(clamp=False), {"C4.2"}),
    "rejects_without_counting": (MiniBench(reject_limits=True, count_rejects=False),
                                 {"C4.2"}),
    "nan_moves_feedback": (MiniBench(nan_idles=True), {"C4.3"}),
    "no_watchdog": (MiniBench(timeout=math.inf), {"C5.1"}),
    "slow_watchdog": (MiniBench(timeout=0.9), {"C5.1"}),
    "nan_feeds_watchdog": (MiniBench(nan_feeds_watchdog=True), {"C5.3"}),
    "resumes_without_rearm": (MiniBench(rearm_needed=False), {"C5.2"}),
    "no_arming_needs_rearm": (MiniBench(arming=False, rearm_needed=True), {"C5.2"}),
    "follows_unarmed": (MiniBench(follow_unarmed=True), {"C6.1", "C5.2"}),  # also after a trip
    "arm_accepted_while_estopped": (MiniBench(arm_while_estop=True), {"C6.2"}),
    "arm_ok_while_estopped": (MiniBench(arm_ok_but_latched=True), {"C6.2"}),
    # idle only until the next command: on the topic not even seen at a sample (C6.4)
    "estop_not_latched": (MiniBench(estop_not_latched=True), {"C6.2", "C6.4"}),
    "clear_estop_refused": (MiniBench(clear_ok=False), {"C6.3"}),
    "ignores_estop_topic": (MiniBench(estop_topic=False), {"C6.4"}),
    "thrust_wrong_sign": (MiniBench(thrust_sign=-1.0), {"C7.1"}),
    "lambda_wrong_sign": (MiniBench(lambda_sign=1.0), {"C7.2"}),
}


@pytest.mark.parametrize("name", sorted(BENCH_BREAKS))
def test_bench_break_fails_exactly_its_clauses(name: str) -> None:
    bench, want = BENCH_BREAKS[name]
    res = observe(dataclasses.replace(bench))
    assert {c for c, _ in fails(res)} == want, _why(res)
    assert {s for _, s in fails(res)} <= {FB, THRUST, LAMBDA}


def test_no_watchdog_blocks_resume_and_nan_watchdog() -> None:
    res = observe(MiniBench(timeout=math.inf))
    assert {r.clause for r in res if r.verdict == "blocked"} == {"C5.2", "C5.3"}, _why(res)


def test_measured_values_are_the_bench_models() -> None:
    """The numbers in the report: the watchdog idles 0.5 s (+ one sample) after the last
    valid command, also while NaN/inf arrive; a step is followed after the delay."""
    res = {r.clause: r for r in observe() if r.subject == FB}
    assert 0.5 <= res["C5.1"].value <= 0.5 + CMD_DT + FB_DT
    assert 0.5 <= res["C5.3"].value <= 0.5 + CMD_DT + FB_DT
    assert 0.03 <= res["C4.1"].value <= 0.03 + FB_DT + 1e-9
