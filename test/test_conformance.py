"""dfls-conformance (issue 17): the kit against the project's own benches and broken ones.

* the simulated bench (engine_sim + fan_sim) and the device bench (bench_device +
  bench_driver, started through dfls-bench's device wiring) conform: every clause passes
  (arming and e-stop clauses n/a on the simulated bench, which has none);
* deliberately broken bench sides (test/broken_bench.py) fail exactly the clause each break
  violates, and the report names it: one bench with five topic-level breaks on five different
  topics (wrong type, wrong unit scale, stale stamps, NaN on one field, half rate) checked
  passively, one with two behaviour breaks on different clauses (no watchdog, no clamping)
  checked actively, both at once on their own domains, beside a control (no break, rejecting
  and counting out-of-limit commands instead of clamping: conforms);
* Ctrl-C during the command sequence: exit 130, no traceback, the bench left to its watchdog;
* without ROS: the contract's bench semantics are the benches' own limits, the CLI's help and
  argument errors, strict JSON.

Every kit run is short (--phase-scale 0.7, about 7 s of commands); the reference benches run
at the same time, as do the broken ones. Rates and watchdogs are wall-clock: ``realtime``.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from pathlib import Path

import pytest
from domain_lock import acquire_domain
from proc_utils import output, start_process, stop_process, wait_for

from dfls_ros.conformance import report
from dfls_ros.conformance.clauses import CLAUSES, Result, Semantics
from dfls_ros.conformance.runner import main as kit_main
from dfls_ros.interface import load_interface

HERE = Path(__file__).resolve().parent
KIT = Path(sys.executable).parent / "dfls-conformance"
QUICK = ["--phase-scale", "0.7", "--observe", "0.1", "--discovery-timeout", "40"]
RUN_TIMEOUT = 120.0


def _env(domain: int) -> dict[str, str]:
    import os

    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    return env


def _kit(domain: int, report_prefix: Path, *extra: str):
    assert KIT.is_file(), f"{KIT} missing: pip install --no-build-isolation --no-deps -e ."
    return start_process([KIT, "--domain-id", str(domain), "--report", report_prefix, *QUICK,
                          *extra], env=_env(domain))


def _finish(proc, prefix: Path) -> dict:
    """Wait for a kit run; its exit code, stdout, stderr and JSON report."""
    try:
        rc = proc.wait(timeout=RUN_TIMEOUT)
    finally:
        if proc.poll() is None:
            stop_process(proc)
    out, err = output(proc)
    path = prefix.with_name(prefix.name + ".json")
    doc = json.loads(path.read_text(), parse_constant=_no_constant) if path.is_file() else None
    return {"rc": rc, "out": out, "err": err, "doc": doc}


def _no_constant(name: str) -> None:
    raise ValueError(f"non-strict JSON constant {name}")


def _by_verdict(doc: dict, verdict: str) -> set[tuple[str, str]]:
    return {(r["clause"], r["subject"]) for r in doc["results"] if r["verdict"] == verdict}


def _why(run: dict) -> str:
    rows = [f"{r['clause']} {r['subject']}: {r['verdict']} {r['measured']} ({r['detail']})"
            for r in (run["doc"] or {}).get("results", []) if r["verdict"] != "pass"]
    return "\n".join(rows) + f"\nstdout:\n{run['out'][-3000:]}\nstderr:\n{run['err'][-3000:]}"


# ------------------------------------------------------------------------ the reference benches
@pytest.fixture(scope="module")
def reference_runs(tmp_path_factory: pytest.TempPathFactory):
    """The kit against the simulated and the device bench, both at once (own domains)."""
    tmp = tmp_path_factory.mktemp("conformance_ref")
    locks = [acquire_domain(), acquire_domain()]
    procs = {}
    try:
        for kind, lock in zip(("sim", "device"), locks, strict=True):
            prefix = tmp / kind
            # 3 s of warm-up: both benches start at once, and a start-up stall (imports, DDS
            # discovery of the kit) showed as a 0.44 s gap 0.4 s into the default 1 s warm-up
            procs[kind] = (_kit(lock.domain_id, prefix, "--launch", kind, "--warmup", "3.0"),
                           prefix)
        yield {kind: _finish(p, prefix) for kind, (p, prefix) in procs.items()}
    finally:
        for p, _ in procs.values():
            if p.poll() is None:
                stop_process(p)
        for lock in locks:
            lock.release()


@pytest.mark.integration
@pytest.mark.realtime
def test_simulated_bench_conforms(reference_runs) -> None:
    run = reference_runs["sim"]
    assert run["rc"] == 0 and run["doc"] is not None, _why(run)
    doc = run["doc"]
    assert doc["verdict"] == "pass" and doc["mode"] == "active", _why(run)
    na = _by_verdict(doc, "n/a")
    # the simulated bench has no arming: exactly the arming/e-stop clauses are n/a
    assert {c for c, _ in na} == {"C6.1", "C6.2", "C6.3", "C6.4"}, _why(run)
    assert not _by_verdict(doc, "fail") and not _by_verdict(doc, "blocked"), _why(run)
    # every clause outside C6 has a verdict, on every bench topic where it is per topic
    passed = {c for c, _ in _by_verdict(doc, "pass")}
    assert passed == set(CLAUSES) - {"C6.1", "C6.2", "C6.3", "C6.4"}
    assert len([r for r in doc["results"] if r["clause"] == "C2.1"]) == 5
    assert "CONFORMS (" in run["out"] and "C7.1" in run["out"], run["out"]


@pytest.mark.integration
@pytest.mark.realtime
def test_device_bench_conforms(reference_runs) -> None:
    run = reference_runs["device"]
    assert run["rc"] == 0 and run["doc"] is not None, _why(run)
    doc = run["doc"]
    assert doc["verdict"] == "pass" and doc["arming_exposed"] is True, _why(run)
    assert {r["verdict"] for r in doc["results"]} == {"pass"}, _why(run)
    assert {r["clause"] for r in doc["results"]} == set(CLAUSES)
    # the report's numbers: the watchdog idles after its 0.5 s, not before; the e-stop at once
    # (C5.3: the same while only NaN/inf commands arrive: they do not feed the watchdog)
    for clause in ("C5.1", "C5.3"):
        wd = next(r for r in doc["results"] if r["clause"] == clause)
        assert 0.45 <= wd["value"] <= 0.65, wd
    assert "~/arm: refused" in run["err"], run["err"]  # arm while e-stopped (C6.2)


# ------------------------------------------------------------------------ broken bench sides
TOPIC_BREAKS = "wrong_type,unit_scale,stale,nan_field,half_rate"
TOPIC_FAILS = {  # break -> the one (clause, subject) it must fail
    "wrong_type": ("C1.1", "/dfls/engine/manifold_pressure"),
    "unit_scale": ("C3.3", "engine_speed"),
    "stale": ("C2.4", "/dfls/engine/lambda"),
    "nan_field": ("C3.1", "/dfls/fan/thrust"),
    "half_rate": ("C2.1", "/dfls/engine/actuators"),
}
BEHAVIOUR_BREAKS = "no_watchdog,no_clamp"
BEHAVIOUR_FAILS = {"no_watchdog": ("C5.1", "/dfls/engine/actuators"),
                   "no_clamp": ("C4.2", "/dfls/engine/actuators")}


@pytest.mark.integration
@pytest.mark.realtime
def test_broken_benches_fail_exactly_their_clauses(tmp_path: Path) -> None:
    """Plus the control: the same bench without a break, rejecting (and counting) out-of-limit
    commands instead of clamping them (the contract's alternative), conforms."""
    locks = [acquire_domain(), acquire_domain(), acquire_domain()]
    benches, kits = [], {}
    try:
        for lock, argv in zip(locks, (["--break", TOPIC_BREAKS], ["--break", BEHAVIOUR_BREAKS],
                                      ["--reject-limits"]), strict=True):
            benches.append(start_process([sys.executable, HERE / "broken_bench.py", *argv],
                                         env=_env(lock.domain_id)))
        kits["topic"] = (_kit(locks[0].domain_id, tmp_path / "topic", "--passive",
                              "--observe", "3"),
                         tmp_path / "topic")
        kits["behaviour"] = (_kit(locks[1].domain_id, tmp_path / "behaviour"),
                             tmp_path / "behaviour")
        kits["control"] = (_kit(locks[2].domain_id, tmp_path / "control"),
                           tmp_path / "control")
        runs = {k: _finish(p, prefix) for k, (p, prefix) in kits.items()}
    finally:
        for p in benches + [p for p, _ in kits.values()]:
            if p.poll() is None:
                stop_process(p)
        for lock in locks:
            lock.release()

    topic = runs["topic"]
    assert topic["rc"] == 1 and topic["doc"] is not None, _why(topic)
    assert _by_verdict(topic["doc"], "fail") == set(TOPIC_FAILS.values()), _why(topic)
    # what the wrong type hides is blocked (named), not failed; passive: no active clause
    blocked = _by_verdict(topic["doc"], "blocked")
    assert blocked and {s for _, s in blocked} <= {"/dfls/engine/manifold_pressure",
                                                   "manifold_pressure"}, _why(topic)
    assert {c for c, _ in _by_verdict(topic["doc"], "n/a")} == {
        c.id for c in CLAUSES.values() if c.active}
    for clause, subject in TOPIC_FAILS.values():  # the report names each failed clause
        assert f"{clause} {subject}" in topic["out"].splitlines()[-1], topic["out"][-600:]

    beh = runs["behaviour"]
    assert beh["rc"] == 1 and beh["doc"] is not None, _why(beh)
    assert _by_verdict(beh["doc"], "fail") == set(BEHAVIOUR_FAILS.values()), _why(beh)
    # resume semantics, and whether NaN/inf feed the watchdog, cannot be judged without a
    # watchdog trip: blocked by C5.1
    assert _by_verdict(beh["doc"], "blocked") == {("C5.2", "/dfls/engine/actuators"),
                                                  ("C5.3", "/dfls/engine/actuators")}
    for r in beh["doc"]["results"]:
        if r["clause"] in ("C5.2", "C5.3"):
            assert r["detail"] == "blocked by C5.1", r
    c42 = next(r for r in beh["doc"]["results"] if r["clause"] == "C4.2")
    assert "applied (0.0000, 0.00000)" in c42["measured"], c42  # the command, unclamped
    md = (tmp_path / "behaviour.md").read_text()
    assert "| C4.2 |" in md and "**fail**" in md and "DOES NOT CONFORM" in md

    control = runs["control"]
    assert control["rc"] == 0 and control["doc"]["verdict"] == "pass", _why(control)
    c42 = next(r for r in control["doc"]["results"] if r["clause"] == "C4.2")
    assert c42["verdict"] == "pass" and c42["measured"].startswith("rejected ("), c42


@pytest.mark.integration
@pytest.mark.realtime
def test_ctrl_c_stops_cleanly(ros_env: dict[str, str], ros_domain: int, tmp_path: Path) -> None:
    bench = start_process([sys.executable, HERE / "broken_bench.py", "--break", "none"],
                          env=ros_env)
    kit = _kit(ros_domain, tmp_path / "int", "--warmup", "0.2")
    try:
        wait_for(lambda: "first command" in output(bench)[0], 60.0,
                 message=lambda: f"the kit never commanded:\n{output(kit)}")
        assert "watchdog: idle" not in output(bench)[0]  # commanded, not idle yet
        kit.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        rc = kit.wait(timeout=15.0)
        stopped_in = time.monotonic() - t0
        # commands stopped: the bench's own watchdog takes it to idle
        wait_for(lambda: "watchdog: idle" in output(bench)[0], 5.0,
                 message=lambda: f"bench never idled:\n{output(bench)}")
    finally:
        for p in (kit, bench):
            if p.poll() is None:
                stop_process(p)
    out, err = output(kit)
    assert rc == 130, (out, err)
    assert "interrupted" in err and "Traceback" not in err, err
    assert stopped_in < 5.0
    assert not (tmp_path / "int.json").exists()  # no partial report is passed off as one


# ------------------------------------------------------------------------ no ROS
def test_contract_semantics_are_the_benches_limits() -> None:
    """bench_semantics states what the simulated bench and the device's supervisor do."""
    import yaml

    from dfls_ros.drivers.supervisor import SupervisorConfig
    from dfls_ros.paths import config_dir
    from dfls_ros.plant import load_plant_params

    sem = Semantics.from_interface(load_interface())
    act = load_plant_params().actuators  # the simulated bench's clamp (DFLSPlant.clamp)
    sup = SupervisorConfig()
    thr, fuel = sem.limits["throttle_cmd"], sem.limits["fuel_flow_cmd"]
    assert thr == pytest.approx((act.tps_min / 100, act.tps_max / 100))
    assert fuel == pytest.approx((act.fuel_min, act.fuel_max))
    assert thr == pytest.approx((sup.throttle_min, sup.throttle_max))
    assert fuel == pytest.approx((sup.fuel_min, sup.fuel_max))
    assert (sem.idle["throttle_cmd"], sem.idle["fuel_flow_cmd"]) == pytest.approx(
        (sup.throttle_safe, sup.fuel_safe))
    assert sem.command_timeout_s == pytest.approx(sup.command_timeout)
    engine = yaml.safe_load((config_dir() / "engine_sim.yaml").read_text())
    assert sem.command_timeout_s == pytest.approx(
        engine["engine_sim"]["ros__parameters"]["command_timeout_s"])
    assert (sem.slew_rates["throttle_cmd"], sem.slew_rates["fuel_flow_cmd"]) == pytest.approx(
        (sup.throttle_rate_max, sup.fuel_rate_max))
    assert sem.resume == {"without_arming": "follow", "with_arming": "rearm"}
    assert sup.watchdog_action == "disarm"  # what "rearm" means on the device


def test_cli_help_and_argument_errors(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        kit_main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--passive", "--max-throttle", "--max-fuel", "--launch", "Exit status"):
        assert opt in text
    for argv, msg in ((["--max-throttle", "0.95"], "may not exceed"),
                      (["--max-throttle", "0.06"], "leave no room"),
                      (["--observe", "nan"], "--observe must be a positive"),
                      (["--launch", "real"], "invalid choice")):
        with pytest.raises(SystemExit) as exc:
            kit_main(argv)
        assert exc.value.code == 2
        assert msg in capsys.readouterr().err, argv


def test_report_json_is_strict_and_names_failures() -> None:
    results = [Result("C2.1", "/dfls/fan/thrust", "fail", "nan Hz", "20 Hz", math.nan),
               Result("C1.1", "/dfls/fan/thrust", "pass", "t", "t", math.inf)]
    doc = report.document(results, {"mode": "passive"})
    text = report.to_json(doc)
    parsed = json.loads(text, parse_constant=_no_constant)
    assert [r["value"] for r in parsed["results"]] == [None, None]
    assert parsed["verdict"] == "fail" and parsed["mandatory_failures"] == [
        "C2.1 /dfls/fan/thrust"]
    assert report.table(doc).splitlines()[-1].endswith("mandatory failures: C2.1 "
                                                       "/dfls/fan/thrust")
