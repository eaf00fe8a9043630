"""``dfls-conformance``: check a live bench side against the bench interface contract.

The kit plays the controller (no controller may run): it observes every bench->controller
topic, and unless ``--passive`` it sends a fixed, safe command sequence at the contract's
command rate (10 Hz), calls the arming services where the bench has them, and judges each
clause of :mod:`dfls_ros.conformance.clauses`. Commands never exceed ``--max-throttle`` /
``--max-fuel``; the only out-of-limit command is *below* the lower limits (throttle 0, fuel 0:
the clamping check), so a bench that does not clamp gets less than idle, never more.

Exit status: 0 every mandatory clause passes, 1 one fails, 2 bad arguments or contract,
130 interrupted (commands stopped, the bench disarmed and the e-stop topic released first).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from dfls_ros.cli_args import seed as seed_arg
from dfls_ros.conformance import report
from dfls_ros.conformance.clauses import (
    ConformanceError,
    Observation,
    Phase,
    Semantics,
    Settings,
    evaluate,
    mandatory_failures,
)
from dfls_ros.interface import InterfaceError, load_interface

DEFAULT_DOMAIN_ID = 42
#: the fixed sequence's set-points (throttle fraction, fuel kg/s) before the user's caps: a
#: base, a throttle + fuel step (thrust up), a fuel step at that throttle (lambda down)
BASE, THRUST_STEP, FUEL_STEP = (0.10, 0.0013), (0.16, 0.0016), (0.16, 0.0019)


class Interrupted(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C."""


class Sequencer:
    """Runs the command sequence on a :class:`~dfls_ros.conformance.probe.BenchProbe`."""

    def __init__(self, probe: Any, bi: Any, sem: Semantics, args: argparse.Namespace,
                 st: Settings, log: Callable[[str], None]) -> None:
        self.p, self.bi, self.sem, self.args, self.st, self.log = probe, bi, sem, args, st, log
        self.period = 1.0 / bi.topic(sem.command_topic).rate_hz
        self.fb_period = 1.0 / bi.topic(sem.feedback_topic).rate_hz
        self.scale = float(args.phase_scale)
        self.phases: list[Phase] = []
        self.calls: dict[str, tuple[bool, str]] = {}
        self.last_cmd: float | None = None
        self.armed_by_us = False
        self.idle = (sem.idle["throttle_cmd"], sem.idle["fuel_flow_cmd"])

    def cap(self, u: tuple[float, float]) -> tuple[float, float]:
        return min(u[0], self.args.max_throttle), min(u[1], self.args.max_fuel)

    # -- primitives --------------------------------------------------------------------------
    def hold(self, name: str, kind: str, u: tuple[float, float] | list[tuple[float, float]],
             seconds: float, expect: tuple[float, float] | None = None,
             until: Callable[[], bool] | None = None, **info: Any) -> Phase:
        """Publish ``u`` (or cycle through a list) at the command rate for ``seconds``."""
        cycle = u if isinstance(u, list) else [u]
        t0 = time.monotonic()
        ph = Phase(name, kind, t0, t0, cycle[0], expect, info)
        k = 0
        while True:
            now = time.monotonic()
            if now - t0 >= seconds or (until is not None and until()):
                break
            c = cycle[k % len(cycle)]
            self.p.publish_command(*c)
            self.last_cmd = time.monotonic()
            k += 1
            _sleep_until(t0 + k * self.period, t0 + seconds)
        ph.t1 = time.monotonic()
        self.phases.append(ph)
        return ph

    def silent(self, name: str, kind: str, seconds: float, t0: float | None = None,
               expect: tuple[float, float] | None = None,
               until: Callable[[], bool] | None = None) -> Phase:
        """No commands for up to ``seconds`` (from ``t0``, default now)."""
        t0 = time.monotonic() if t0 is None else t0
        while time.monotonic() - t0 < seconds and not (until is not None and until()):
            time.sleep(0.01)
        ph = Phase(name, kind, t0, time.monotonic(), None, expect)
        self.phases.append(ph)
        return ph

    def call(self, key: str, service: str) -> tuple[bool, str]:
        res = self.p.call(service)
        self.calls[key] = res
        if service == "arm" and res[0]:
            self.armed_by_us = True
        if service == "disarm" and res[0]:
            self.armed_by_us = False
        self.log(f"~/{service}: {'ok' if res[0] else 'refused'} ({res[1]})")
        return res

    def at(self, e: tuple[float, float]) -> bool:
        fb = self.p.latest_feedback()
        tol = self.st.tol
        return fb is not None and abs(fb[1] - e[0]) <= tol[0] and abs(fb[2] - e[1]) <= tol[1]

    # -- the sequence ------------------------------------------------------------------------
    def run(self, arming: bool) -> None:
        s, sem = self.scale, self.sem
        base, step, fuel = self.cap(BASE), self.cap(THRUST_STEP), self.cap(FUEL_STEP)
        if arming:
            self.call("disarm_first", "disarm")  # a known state, whatever ran before
            self.log("C6.1: commands before arming")
            self.hold("unarmed", "unarmed", base, 0.4 * s)
            self.call("arm", "arm")
        self.log("C4.1/C7: base, thrust step, fuel step")
        self.hold("base", "follow", base, 1.0 * s, base)
        if step[0] - base[0] >= 0.02 and step[1] >= base[1]:
            self.hold("thrust_step", "follow", step, 1.2 * s, step)
            if fuel[1] - step[1] >= 1e-4:
                self.hold("fuel_step", "follow", fuel, 0.8 * s, fuel)
        self.hold("back", "follow", base, 0.4 * s, base)
        self.log("C4.2: commands below the actuator limits")
        lo = (sem.limits["throttle_cmd"][0], sem.limits["fuel_flow_cmd"][0])
        clamp = self.hold("clamp", "clamp", (0.0, 0.0), 0.4 * s, None, previous=base)
        if not self.at(lo):  # not clamped: rejected? the bench's next /diagnostics counts it
            n0 = len(self.p.diag_log)
            self.hold("count_wait", "hold", base, 1.2,
                      until=lambda: any(t > clamp.t1 for t, _ in self.p.diag_log[n0:]))
        self.hold("settle", "follow", base, 0.4 * s, base)
        self.log("C4.3: NaN/inf commands")
        nan = [(math.nan, base[1]), (base[0], math.inf), (-math.inf, math.nan)]
        self.hold("nonfinite", "nonfinite", nan,
                  min(max(0.3, 0.3 * s), sem.command_timeout_s - 2 * self.period), base)
        self.hold("after_nonfinite", "hold", base, 0.2 * s, base)
        self.log("C5.1: commands stop")
        wd_lim = sem.command_timeout_s + self.period + self.fb_period
        t_last = self.last_cmd if self.last_cmd is not None else time.monotonic()
        idle_seen: list[float] = []

        def idle_for_a_while() -> bool:  # idle, then two more samples' worth of time
            if not idle_seen and self.at(self.idle):
                idle_seen.append(time.monotonic())
            return bool(idle_seen) and time.monotonic() - idle_seen[0] > 2 * self.fb_period

        self.silent("stop", "stop", wd_lim + 0.5, t0=t_last, expect=self.idle,
                    until=idle_for_a_while)
        self.log("C5.2: commands resume")
        self.hold("resume", "resume", base, (0.5 if arming else 0.4) * s, base)
        if arming:
            self.call("rearm", "arm")
            self.hold("rearm", "rearm", base, 0.4 * s, base)
        self.log("C5.3: only NaN/inf commands (they must not feed the watchdog)")
        t_last = self.last_cmd if self.last_cmd is not None else time.monotonic()
        idle_seen.clear()
        self.hold("nonfinite_only", "nonfinite_wd", nan, wd_lim + 0.5, self.idle,
                  until=idle_for_a_while).t0 = t_last
        if arming:
            self.call("rearm_after_nonfinite", "arm")
            self.hold("after_nonfinite_only", "hold", base, 0.3 * s, base)
            self.log("C6.2: e-stop service")
            t0 = time.monotonic()
            self.call("estop", "estop")
            self.hold("estop", "estop", base, 0.3 * s, self.idle).t0 = t0
            latched_t0 = time.monotonic()
            self.hold("estop_latched_a", "estop_latched", base, 0.2 * s, self.idle)
            self.call("arm_while_estop", "arm")
            self.hold("estop_latched_b", "estop_latched", base, 0.2 * s, self.idle)
            self.phases.append(Phase("estop_latched", "estop_latched", latched_t0,
                                     time.monotonic(), base, self.idle))
            self.log("C6.3: clear_estop, arm")
            self.call("clear_estop", "clear_estop")
            self.call("arm_after_clear", "arm")
            self.hold("cleared", "cleared", base, 0.4 * s, base)
            if sem.arming.get("estop_topic"):
                self.log("C6.4: e-stop topic")
                t0 = time.monotonic()
                self.p.publish_estop(True)
                self.hold("estop_topic", "estop_topic", base, 0.4 * s, self.idle).t0 = t0
                self.p.publish_estop(False)
                self.call("clear_after_topic", "clear_estop")
            self.call("disarm_last", "disarm")

    def safe_stop(self) -> None:
        """Stop commanding; release our e-stop; disarm what we armed (bounded, best effort)."""
        try:
            if self.p.estop_raised:
                self.p.publish_estop(False)
            if self.armed_by_us:
                self.p.call("disarm", timeout=2.0)
                self.armed_by_us = False
        except Exception as exc:  # noqa: BLE001 - on the way out: report, do not raise
            self.log(f"while stopping: {exc}")


def _sleep_until(t: float, limit: float) -> None:
    time.sleep(max(0.0, min(t, limit) - time.monotonic()))


# ------------------------------------------------------------------------------ the run
def run(args: argparse.Namespace, log: Callable[[str], None]) -> tuple[dict[str, Any], bool]:
    """One conformance run; returns (the report document, every mandatory clause passed)."""
    from dfls_ros.conformance.benches import check_alive, start_bench, stop_bench
    from dfls_ros.conformance.probe import BenchProbe

    bi = load_interface(args.contract)
    sem = Semantics.from_interface(bi)
    st = Settings(rate_tol=args.rate_tol, max_gap_s=args.max_gap,
                  tol=(args.tol_throttle, args.tol_fuel))
    domain = _domain(args)
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    children: list[Any] = []
    tmp = probe = seq = None
    try:
        if args.launch:
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            tmp = tempfile.TemporaryDirectory(prefix="dfls_conformance_")
            log(f"starting the {args.launch} bench on ROS_DOMAIN_ID {domain}")
            children = start_bench(args.launch, env, Path(tmp.name), seed=args.seed)
        probe = BenchProbe(bi, sem, domain)
        seq = Sequencer(probe, bi, sem, args, st, log)
        started = datetime.now(UTC).isoformat(timespec="seconds")
        _discover(probe, children, args.discovery_timeout, log)
        # a bench that has just started (or a kit whose subscriptions have just matched) may
        # stall at first: what arrives in the warm-up is not judged
        time.sleep(args.warmup)
        probe.clear()
        graph = probe.graph()
        arming = bool(sem.arming.get("arm")) and sem.arming["arm"] in graph.services
        estop_topic = bool(graph.subscribers.get(sem.arming.get("estop_topic", ""), []))
        blocked = ""
        if not args.passive:
            blocked = _precondition(bi, sem, graph)
            if blocked:
                log(f"not commanding the bench: {blocked}")
        t_obs = time.monotonic()
        if args.passive or blocked:
            while time.monotonic() - t_obs < args.observe:
                time.sleep(0.05)
        else:
            seq.run(arming)
            while time.monotonic() - t_obs < args.observe:  # at least --observe in all
                time.sleep(0.05)
        dead = check_alive(children)
        if dead:
            log(f"warning: the launched bench died during the run: {dead}")
        time.sleep(0.1)  # the last samples in flight
        with probe.lock:
            probe.recording = False
        graph_end = probe.graph()
        obs = Observation("passive" if args.passive else "active", probe.snapshot(), graph,
                          graph_end, seq.phases, arming, estop_topic, seq.calls,
                          list(probe.diag_log), blocked,
                          time.monotonic() - t_obs)
    finally:  # also on Ctrl-C: stop commanding, release, disarm, stop what we started
        if seq is not None:
            seq.safe_stop()
        if probe is not None:
            probe.close()
        if children:
            stop_bench(children)
        if tmp is not None:
            tmp.cleanup()
    results = evaluate(obs, bi, sem, st)
    meta = _meta(args, bi, st, obs, domain, started, probe.callback_errors)
    return report.document(results, meta), not mandatory_failures(results)


def _discover(probe: Any, children: list[Any], timeout: float,
              log: Callable[[str], None]) -> None:
    """Wait (bounded) until every topic is published, and data flows where the type is the
    declared one (a driver may advertise its topics before its link to the bench is up)."""
    from dfls_ros.conformance.benches import check_alive

    t_start = time.monotonic()
    while not probe.ready() and time.monotonic() < t_start + timeout:
        dead = check_alive(children)
        if dead:
            raise ConformanceError(f"the launched bench died: {dead}")
        time.sleep(0.05)
    if probe.ready():
        log(f"discovered in {time.monotonic() - t_start:.1f} s")
    else:
        log(f"the bench side is incomplete after {timeout:g} s (see C1.x)")


def _meta(args: argparse.Namespace, bi: Any, st: Settings, obs: Observation, domain: int,
          started: str, callback_errors: Any) -> dict[str, Any]:
    """The report's header: what ran, against which contract, with which settings."""
    return {
        "bench": (f"dfls-conformance --launch {args.launch}" if args.launch
                  else args.bench_name or "bench side on the domain"),
        "contract": _rel(bi.source), "contract_version": bi.version,
        "mode": obs.mode, "domain_id": domain, "started": started,
        "duration_s": round(obs.duration_s, 3), "arming_exposed": obs.arming,
        "settings": {"max_throttle": args.max_throttle, "max_fuel": args.max_fuel,
                     "phase_scale": args.phase_scale, "observe_s": args.observe,
                     "warmup_s": args.warmup,
                     "rate_tol": st.rate_tol, "max_gap_s": st.max_gap_s,
                     "age_percentile": st.age_percentile, "tol_throttle": st.tol[0],
                     "tol_fuel": st.tol[1]},
        "kit_callback_errors": callback_errors,
    }


def _precondition(bi: Any, sem: Semantics, graph: Any) -> str:
    """Why the kit must not command this bench ('' if it may)."""
    foreign = graph.publishers.get(sem.command_topic, [])
    if foreign:
        return (f"C1.4: {sem.command_topic} already has a publisher "
                f"({', '.join(p.node for p in foreign)}); stop the controller first")
    if not graph.subscribers.get(sem.command_topic):
        return f"C1.3: nothing subscribes to {sem.command_topic}"
    want = bi.topic(sem.feedback_topic).type
    if [p.type for p in graph.publishers.get(sem.feedback_topic, [])] [:1] != [want]:
        return f"C1.1: no {want} publisher on {sem.feedback_topic}"
    return ""


def _rel(path: str) -> str:
    try:
        return str(Path(path).resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def _domain(args: argparse.Namespace) -> int:
    raw = args.domain_id if args.domain_id is not None else os.environ.get(
        "ROS_DOMAIN_ID", DEFAULT_DOMAIN_ID)
    try:
        d = int(raw)
    except ValueError:
        raise ConformanceError(f"ROS_DOMAIN_ID must be an integer, got {raw!r}") from None
    if not 0 <= d <= 232:
        raise ConformanceError(f"ROS domain id must be 0..232, got {d}")
    return d


# ------------------------------------------------------------------------------ CLI
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="dfls-conformance",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Check a live bench side (simulated bench, device bench or a real bench "
                    "driver) against the bench interface contract, config/bench_interface.yaml, "
                    "clause by clause. Run it with NO controller on the domain: the kit plays "
                    "the controller.",
        epilog="Commands: a fixed sequence at 10 Hz inside --max-throttle/--max-fuel "
               "(defaults 0.25, 0.003 kg/s); the clamping check sends throttle 0 / fuel 0, "
               "below the limits. --passive sends nothing (topic, timing and signal clauses "
               "only).\nExit status: 0 conforms, 1 a mandatory clause failed, 2 bad arguments, "
               "130 interrupted (commands stopped, the bench disarmed).\n"
               "Clauses and a passing report: docs/bench_driver.md.")
    ap.add_argument("--domain-id", type=int,
                    help=f"ROS_DOMAIN_ID of the bench (default: $ROS_DOMAIN_ID or "
                         f"{DEFAULT_DOMAIN_ID})")
    ap.add_argument("--passive", action="store_true",
                    help="read-only: send no commands, call no services")
    ap.add_argument("--max-throttle", type=float, default=0.25,
                    help="highest throttle fraction the kit commands (default 0.25)")
    ap.add_argument("--max-fuel", type=float, default=0.003,
                    help="highest fuel flow the kit commands [kg/s] (default 0.003)")
    ap.add_argument("--observe", type=float, default=5.0,
                    help="observation time [s] (passive; active: at least this, default 5)")
    ap.add_argument("--phase-scale", type=float, default=1.0,
                    help="scale of the command sequence's phase durations (default 1; the "
                         "whole active sequence is about 8 s at 1)")
    ap.add_argument("--warmup", type=float, default=1.0,
                    help="after discovery, wait this long before judging anything [s] "
                         "(default 1)")
    ap.add_argument("--discovery-timeout", type=float, default=15.0,
                    help="wait this long for the bench's topics to appear [s] (default 15)")
    ap.add_argument("--report", default="conformance_report", metavar="PREFIX",
                    help="write PREFIX.json and PREFIX.md (default conformance_report)")
    ap.add_argument("--no-report", action="store_true", help="no report files (table only)")
    ap.add_argument("--launch", choices=("sim", "device"),
                    help="first start the project's own simulated or device bench on the domain "
                         "(a reference run; stopped at the end)")
    ap.add_argument("--seed", type=seed_arg, default=0, help="--launch: sensor noise seed")
    ap.add_argument("--bench-name", default="", help="what is under test, for the report")
    ap.add_argument("--contract", help="contract file (default config/bench_interface.yaml)")
    tol = ap.add_argument_group("tolerances")
    tol.add_argument("--rate-tol", type=float, default=0.10,
                     help="C2.1: relative rate tolerance (default 0.10)")
    tol.add_argument("--max-gap", type=float,
                     help="C2.2: largest stamp gap [s] (default: the contract's "
                          "max_stamp_age_s, the controller's staleness limit)")
    tol.add_argument("--tol-throttle", type=float, default=0.0085,
                     help="applied throttle matches a command within this (default 0.0085, "
                          "1 %% of the limit span)")
    tol.add_argument("--tol-fuel", type=float, default=4.4e-5,
                     help="applied fuel matches within this [kg/s] (default 4.4e-5)")
    return ap


def _check_args(args: argparse.Namespace, ap: argparse.ArgumentParser) -> None:
    def positive(name: str) -> None:
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            ap.error(f"--{name.replace('_', '-')} must be a positive number, got {v}")

    for name in ("observe", "phase_scale", "discovery_timeout", "rate_tol", "tol_throttle",
                 "tol_fuel", "max_throttle", "max_fuel"):
        positive(name)
    if args.max_gap is not None:
        positive("max_gap")
    if not (math.isfinite(args.warmup) and 0 <= args.warmup <= 60):
        ap.error(f"--warmup must be 0..60 s, got {args.warmup}")
    if args.phase_scale > 10:
        ap.error("--phase-scale must be <= 10")
    if args.passive:
        return
    try:
        sem = Semantics.from_interface(load_interface(args.contract))
    except (ConformanceError, InterfaceError) as exc:
        ap.error(str(exc))
    idle_t, idle_f = sem.idle["throttle_cmd"], sem.idle["fuel_flow_cmd"]
    need_t, need_f = idle_t + 3 * args.tol_throttle, idle_f + 3 * args.tol_fuel
    if args.max_throttle < need_t or args.max_fuel < need_f:
        ap.error(f"--max-throttle {args.max_throttle:g} / --max-fuel {args.max_fuel:g} leave no "
                 f"room above idle ({idle_t:g}, {idle_f:g}) to see the bench follow: need at "
                 f"least {need_t:.4g} and {need_f:.4g} (or use --passive)")
    hi_t, hi_f = sem.limits["throttle_cmd"][1], sem.limits["fuel_flow_cmd"][1]
    if args.max_throttle > hi_t or args.max_fuel > hi_f:
        ap.error(f"--max-throttle/--max-fuel may not exceed the actuator limits ({hi_t:g}, "
                 f"{hi_f:g})")


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    _check_args(args, ap)

    def log(msg: str) -> None:
        print(f"dfls-conformance: {msg}", file=sys.stderr, flush=True)

    def on_term(_sig: int, _frame: Any) -> None:
        raise Interrupted()

    signal.signal(signal.SIGTERM, on_term)
    try:
        doc, ok = run(args, log)
    except KeyboardInterrupt:
        log("interrupted: commands stopped (what the kit armed is disarmed, its e-stop "
            "released); no report written")
        return 130
    except (ConformanceError, InterfaceError) as exc:
        log(str(exc))
        return 2
    except Exception as exc:  # noqa: BLE001 - launch errors, rclpy failures: one clear line
        from dfls_ros.launch import LaunchError

        if isinstance(exc, (LaunchError, OSError)):
            log(f"error: {exc}")
            return 2
        raise
    sys.stdout.write(report.table(doc))
    sys.stdout.flush()
    if not args.no_report:
        prefix = Path(args.report)
        if prefix.parent != Path(""):
            prefix.parent.mkdir(parents=True, exist_ok=True)
        prefix.with_name(prefix.name + ".json").write_text(report.to_json(doc))
        prefix.with_name(prefix.name + ".md").write_text(report.to_markdown(doc))
        log(f"reports: {prefix}.json, {prefix}.md")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
