"""Offline event model of the device bench's timing through a bad link (issue 15; no ROS).

Not a benchmark (``make benchmarks`` does not run it): the analysis behind
docs/bench_protocol.md, "Tracking through a bad link". It replays, on a simulated clock, what
the real-time device bench does in one run of the paper's profile:

* the device (``bench_device``): ticks every 50 ms on its own grid (a phase against the host's
  0.1 s control grid); each tick takes the set-points received since the last one through the
  real :class:`SafetySupervisor` (rate limits), steps the real plant 50 ms and sends TELEMETRY;
* the link: per datagram loss, uniform jitter, reordering (held back 60 ms), both ways;
* the driver: drops late (reordered) frames, stamps a sample with its arrival or, with
  ``--stamp device``, with its sample instant (``SampleClock``);
* the controller node's period rules: instants on the 0.1 s grid, a period runs when a sample
  stamped at or after its instant has arrived, or ``max_wait`` (80 ms) after it with the newest
  sample; applied-input feedback; ``--align`` = ``align_to_samples`` (the reference from the
  sample's stamp; a late period with no sample newer than the last state's mid-period one steps
  from ``AMPC.predicted_measurement``); ``--guard``: the sample deadline, a late period at it
  only if it will step from the prediction (``would_predict``, the node's ``_would_predict``
  rule: one trigger for the deadline and the prediction); the real AMPC; ``--copies`` SETPOINT
  frames per command.

Scored like test_link_proxy.py scores the real run: the thrust and lambda samples at their
stamps against the reference (``dfls_ros.metrics.run_metrics``). Prints JSON.

    python benchmarks/link_timing_model.py --runs 24            # the variants of the docs
    python benchmarks/link_timing_model.py --runs 8 --loss 0 --jitter 0 --reorder 0
    python benchmarks/link_timing_model.py --runs 24 --paired --variant "all (device stamps + \
        align + 3 copies)" [--guard 0.002]                      # the sample deadline, A/B
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import random
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dfls_ros.control.ampc import load_ampc_config  # noqa: E402
from dfls_ros.control.baselines import make_controller  # noqa: E402
from dfls_ros.drivers.sample_clock import SampleClock, SampleGrid  # noqa: E402
from dfls_ros.drivers.supervisor import SafetySupervisor, SupervisorConfig  # noqa: E402
from dfls_ros.metrics import RunRecord, run_metrics  # noqa: E402
from dfls_ros.plant import DFLSPlant, load_plant_params  # noqa: E402
from dfls_ros.plant.trim import steady_state_inputs  # noqa: E402
from dfls_ros.profiles import load_profile  # noqa: E402

P, TICK = 0.1, 0.05  # control period, device tick [s]
FOLLOW_TOL = np.array([0.01, 1e-6])  # applied input = the last command [TPS %, kg/s]
VARIANTS = {  # name -> (stamp, align, copies): before, each fix alone, all
    "before (arrival stamps, grid reference, 2 copies)": ("arrival", False, 2),
    "device stamps only": ("device", False, 2),
    "align_to_samples only": ("arrival", True, 2),
    "3 copies only": ("arrival", False, 3),
    "device stamps + align, 2 copies": ("device", True, 2),
    "all (device stamps + align + 3 copies)": ("device", True, 3),
}


def run(phase: float, seed: int, stamp: str = "device", align: bool = True, copies: int = 3,
        loss: float = 0.11, jitter: float = 0.02, reorder: float = 0.02, base: float = 3e-4,
        max_wait: float = 0.08, compute: float = 2.2e-3, hop: float = 1.2e-3,
        settle: float = 3.0, duration: float = 25.0, arm_at: float | None = None,
        cfg=None, mode: str = "follow", guard: float | None = None,
        paired: bool = False) -> dict:
    """One run; ``phase`` [s] of the device's tick grid against the control grid. The loss
    default 0.11 is the proxy's 10 % plus its 1 % corruption (a corrupt frame is lost).
    ``arm_at`` [s]: the bench idles disarmed until then (None: armed and settled from the
    start); ``mode``: "follow" predicts only while the applied input is one of the last two
    commands (the node), "cmd" always; ``guard`` [s]: the node's ``sample_deadline_guard_s``
    (a late period runs once the sample the measured grid expects is overdue; None: the fixed
    max_wait only); ``paired``: one random stream per direction (the telemetry's faults then
    do not depend on when the set-points are sent: variants compared on the same faults)."""
    rng = random.Random(seed)
    ev: list = []
    order = [0]

    def push(t: float, kind: str, data=None) -> None:
        order[0] += 1
        heapq.heappush(ev, (t, order[0], kind, data))

    prof = load_profile("takeoff_preparation")
    cfg = cfg if cfg is not None else load_ampc_config()
    start = settle  # the profile's start on the host clock; the bench settles before it
    plant = DFLSPlant(load_plant_params())
    u0 = steady_state_inputs(plant, *prof.value(0.0))
    sup = SafetySupervisor(SupervisorConfig(), now=0.0)
    if arm_at is None:  # armed and settled at the profile's start value
        out = plant.reset(u=tuple(u0))
        sup.observe(out.engine_speed, out.lambda_, 0.0)
        sup.request_arm(0.0)
        sup.command(u0[0] / 100.0, u0[1], 0.0)
        sup._output = sup._target  # noqa: SLF001 - at the trimmed input, not slewing to it
    else:  # as dfls-bench: idling disarmed, the controller already running, armed later
        out = plant.reset(u=(100.0 * sup.output[0], sup.output[1]))
        sup.observe(out.engine_speed, out.lambda_, 0.0)
        push(arm_at, "arm")
    ctl = make_controller("ampc", cfg, x0=np.array([out.engine_torque, out.engine_speed,
                                                    out.lambda_]), u0=u0)
    ctl.reset(u0)

    streams = {"d2h": random.Random(seed * 7 + 1), "h2d": random.Random(seed * 7 + 2)} \
        if paired else {"d2h": rng, "h2d": rng}

    def link(t: float, direction: str = "d2h") -> float | None:
        rng = streams[direction]
        if rng.random() < loss:
            return None
        return t + base + rng.uniform(0.0, jitter) + (0.06 if rng.random() < reorder else 0.0)

    end = start + duration + 0.3
    for n in range(int(end / TICK) + 2):
        push(phase + n * TICK, "tick")
    t = 0.007
    while t < end:  # the node's 20 ms timer (max_wait)
        push(t, "timer")
        t += P / 5
    clock = SampleClock()
    grid = SampleGrid() if guard is not None and align else None
    late_at = math.inf

    def schedule(tick: float) -> float:  # the node's _schedule: max_wait, or the deadline
        late = tick + max_wait
        d = grid.deadline_ns(int(round(tick * 1e9)), int(guard * 1e9)) \
            if grid is not None else None
        if d is not None and d * 1e-9 < late:
            late = max(tick, d * 1e-9)
            push(late, "deadline")
        return late

    idle = np.array(cfg.mpc.u_min, dtype=float)

    def would_predict(st: float, tick: float, applied: np.ndarray) -> bool:
        """The node's _would_predict (one message per frame here: the frame's stamp): the
        period at ``tick`` steps from the prediction. Gates both the deadline and _align."""
        if state is None:
            return False
        last = state[0]
        follows = mode == "cmd" or any(
            bool(np.all(np.abs(applied - u) <= FOLLOW_TOL))
            and not bool(np.all(np.abs(idle - u) <= FOLLOW_TOL)) for u in sent[-2:])
        return follows and st < tick <= last + 2 * P and st <= last + 0.6 * P

    seq_tx = hi_rx = hi_cmd = -1
    seq_cmd = 0
    latest = next_tick = state = None
    sent: list = []  # the last two commands
    thrust, lam = {}, {}
    counts = {"periods": 0, "late_periods": 0, "predicted_periods": 0,
              "deadline_periods": 0, "deadline_unpredicted": 0}  # late, before max_wait
    while ev:
        now, _, kind, data = heapq.heappop(ev)
        if now > end:
            break
        if kind == "tick":
            thr, fu = sup.update(now)
            out = plant.step(u=(100.0 * thr, fu), dt=TICK)
            sup.observe(out.engine_speed, out.lambda_, now)
            sup.update(now)
            seq_tx += 1
            ta = link(now)
            if ta is not None:
                push(ta, "telemetry", (seq_tx, now, out))
            continue
        if kind == "arm":
            sup.request_arm(now)
            continue
        if kind == "setpoint":
            s, th, fu = data
            if s > hi_cmd:  # a late (reordered) set-point is never applied
                hi_cmd = s
                sup.command(th, fu, now)
            continue
        if kind == "telemetry":
            seq, t_dev, o = data
            if seq <= hi_rx:
                continue  # late: not republished
            hi_rx = seq
            ns = int(round(now * 1e9))
            st = now if stamp == "arrival" else (ns - clock.excess_ns(int(t_dev * 1e9), ns)) * 1e-9
            key = int(round(st * 1e9))
            thrust[key], lam[key] = o.thrust, o.lambda_
            push(now + hop, "sample", (st, o))
            continue
        if kind == "sample":
            latest = data
            if grid is not None:
                grid.observe(int(round(data[0] * 1e9)), int(round(now * 1e9)))

        if next_tick is None:
            next_tick = (math.floor(now / P + 1e-9) + 1) * P
            late_at = schedule(next_tick)
            continue
        if now < next_tick or latest is None:
            continue
        complete = latest[0] >= next_tick - 1e-9
        # the node's _maybe_run: at max_wait, or at the deadline if the period will predict
        if not (complete or (kind in ("timer", "deadline") and (
                now >= next_tick + max_wait - 1e-9 or now >= late_at - 1e-9 and align
                and would_predict(latest[0], next_tick, np.array([latest[1].throttle,
                                                                  latest[1].fuel_flow]))))):
            continue
        tick, (st, o) = next_tick, latest
        next_tick = (math.floor(now / P + 1e-9) + 1) * P
        late_at = schedule(next_tick)
        counts["periods"] += 1
        counts["late_periods"] += not complete
        early = not complete and now < tick + max_wait - 1e-9
        meas = {"engine_torque": o.engine_torque, "engine_speed": o.engine_speed,
                "lambda_": o.lambda_, "thrust": o.thrust}
        t_ref, predicted = tick, None
        applied = np.array([o.throttle, o.fuel_flow])  # TPS %, kg/s
        if align:  # the node's _align (dfls_ros/nodes/ampc_controller.py)
            will_predict = would_predict(st, tick, applied)
            last, state, t_ref = state, (st, st), st
            if will_predict:
                predicted = ctl.predicted_measurement()
                if predicted is not None:
                    state = (last[0] + P, st)
                    t_ref = state[0]
                    counts["predicted_periods"] += 1
        counts["deadline_periods"] += early
        counts["deadline_unpredicted"] += early and predicted is None
        if predicted is not None:
            meas = predicted
        else:
            ctl.track_applied_input(applied)
        cmd = ctl.step(meas, prof.values(t_ref - start + P * np.arange(1, cfg.mpc.n2 + 1)))
        sent = [*sent[-1:], np.array([cmd.tps, cmd.fuel])]
        for _ in range(copies):
            seq_cmd += 1
            ta = link(now + compute + 5e-4, "h2d")
            if ta is not None:
                push(ta, "setpoint", (seq_cmd, cmd.tps / 100.0, cmd.fuel))
    m = run_metrics(RunRecord(thrust_meas=thrust, lambda_meas=lam), prof.values,
                    int(round(start * 1e9)), duration, sim_time=False)
    return {"phase_ms": round(phase * 1e3, 1), "thrust_pct": [
        round(m["thrust_rel_err_pct"]["min"], 2), round(m["thrust_rel_err_pct"]["max"], 2)],
        "afr_pct": [round(m["afr_rel_err_pct"]["min"], 2),
                    round(m["afr_rel_err_pct"]["max"], 2)], **counts}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=24, help="runs per variant (random phases)")
    ap.add_argument("--loss", type=float, default=0.11)
    ap.add_argument("--jitter", type=float, default=0.02)
    ap.add_argument("--reorder", type=float, default=0.02)
    ap.add_argument("--variant", action="append", choices=list(VARIANTS),
                    help="only these (default: all)")
    ap.add_argument("--guard", type=float, default=None,
                    help="sample_deadline_guard_s for the aligned variants (default: none)")
    ap.add_argument("--paired", action="store_true",
                    help="one random stream per direction (variants on the same faults)")
    args = ap.parse_args(argv)
    cfg = load_ampc_config()
    res = {}
    for name in args.variant or list(VARIANTS):
        stamp, align, copies = VARIANTS[name]
        rows = [run(random.Random(100 + i).uniform(0.0, TICK), 100 + i, stamp, align, copies,
                    args.loss, args.jitter, args.reorder, cfg=cfg, guard=args.guard,
                    paired=args.paired)
                for i in range(args.runs)]
        tmin = sorted(r["thrust_pct"][0] for r in rows)
        amin = sorted(r["afr_pct"][0] for r in rows)
        res[name] = {
            "thrust_min_pct": {"worst": tmin[0], "median": tmin[len(tmin) // 2]},
            "thrust_max_pct_worst": max(r["thrust_pct"][1] for r in rows),
            "afr_min_pct": {"worst": amin[0], "median": amin[len(amin) // 2]},
            "afr_max_pct_worst": max(r["afr_pct"][1] for r in rows),
            "runs_meeting_target": sum(
                r["thrust_pct"][0] >= -2 and r["thrust_pct"][1] <= 2 and r["afr_pct"][0] >= -1.5
                and r["afr_pct"][1] <= 1.5 for r in rows),
            "runs": args.runs}
        print(name, json.dumps(res[name]), file=sys.stderr, flush=True)
    print(json.dumps({"faults": {"loss": args.loss, "jitter_s": args.jitter,
                                 "reorder": args.reorder}, "variants": res}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
