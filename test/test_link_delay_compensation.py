"""Delay compensation for a lost or late sample (the controller side of a bad bench link):
``AMPC.predicted_measurement`` is the model's next sample, and stepping from it is closer to
the plant than stepping from the sample it replaces (docs/bench_protocol.md, "Timing")."""

from __future__ import annotations

import types

import numpy as np


def test_predicted_measurement_is_closer_to_the_plant_than_the_old_sample():
    from dfls_ros.control.ampc import load_ampc_config
    from dfls_ros.control.baselines import make_controller
    from dfls_ros.plant import DFLSPlant, load_plant_params
    from dfls_ros.plant.trim import steady_state_inputs
    from dfls_ros.profiles import load_profile

    cfg, prof = load_ampc_config(), load_profile("takeoff_preparation")
    plant = DFLSPlant(load_plant_params())
    u0 = steady_state_inputs(plant, *prof.value(0.0))
    out = plant.reset(u=tuple(u0))
    ctl = make_controller("ampc", cfg, x0=np.array([out.engine_torque, out.engine_speed,
                                                    out.lambda_]), u0=u0)
    ctl.reset(u0)
    assert ctl.predicted_measurement() is None  # nothing solved yet
    dt, n2 = cfg.mpc.dt, cfg.mpc.n2
    pred_err, hold_err, prev = [], [], None
    for k in range(160):  # 16 s: the ramp (2-10 s) and the lambda step (15-16 s)
        meas = {"engine_torque": out.engine_torque, "engine_speed": out.engine_speed,
                "lambda_": out.lambda_, "thrust": out.thrust}
        pm = ctl.predicted_measurement()
        if k >= 20 and pm is not None:  # from the ramp on
            truth = np.array([meas["thrust"], meas["lambda_"]])
            pred_err.append(np.abs(np.array([pm["thrust"], pm["lambda_"]]) - truth))
            hold_err.append(np.abs(np.array([prev["thrust"], prev["lambda_"]]) - truth))
        cmd = ctl.step(meas, prof.preview(k * dt, n2, dt))
        assert not cmd.fallback
        prev = meas
        out = plant.step((cmd.tps, cmd.fuel), dt)
    pred_err, hold_err = np.array(pred_err), np.array(hold_err)
    assert len(pred_err) == 140
    # thrust [N] and lambda: the model's next sample is closer than the old one (measured,
    # noise-free: thrust 0.044 N mean vs 5.1 N, lambda 0.00046 vs 0.0012)
    print("mean |error| predicted, held:", pred_err.mean(axis=0), hold_err.mean(axis=0))
    assert np.all(pred_err.mean(axis=0) < 0.6 * hold_err.mean(axis=0)), (
        pred_err.mean(axis=0), hold_err.mean(axis=0))
    assert np.all(np.percentile(pred_err, 95, axis=0) < np.percentile(hold_err, 95, axis=0))
    # after a fallback (a rejected measurement) there is no plan to predict from
    ctl.step({"engine_torque": np.nan, "engine_speed": 1.0, "lambda_": 1.0, "thrust": 1.0},
             prof.preview(0.0, n2, dt))
    assert ctl.predicted_measurement() is None
    ctl.step(meas, prof.preview(16.0, n2, dt))
    assert ctl.predicted_measurement() is not None
    ctl.reset(u0)
    assert ctl.predicted_measurement() is None


def _align_state(applied, sent_u, latest_ns):
    """The controller node's state that ``AmpcController._align`` reads (its decision alone:
    the function under test, called on that state)."""
    from dfls_ros.nodes.ampc_controller import ACTUATORS, SENSORS, AmpcController

    class Model:  # the controller's one-step prediction is available
        adaptation = None

        def predicted_measurement(self):
            return {"engine_torque": 1.0, "engine_speed": 2.0, "lambda_": 1.0, "thrust": 3.0}

    sensors = SENSORS + (ACTUATORS,)
    st = types.SimpleNamespace(
        p={"align_to_samples": True, "lockstep": False}, ctl=Model(), sensors=sensors,
        period_ns=PERIOD, counts={"predicted_periods": 0, "unaligned_periods": 0},
        state_ns=None, deadlines=None,
        applied=np.asarray(applied, float), sent_u=[np.asarray(u, float) for u in sent_u],
        idle=IDLE.copy())
    st._preview = lambda t: (np.zeros((8, 2)), "")
    st._would_predict = lambda *a: AmpcController._would_predict(st, *a)
    st.latest = {t: (latest_ns.get(t, S10), {}, 0) for t in sensors}
    return st


PERIOD = 100_000_000
IDLE, C1 = np.array([5.0, 0.0011]), np.array([9.0, 0.0016])
S10 = 10 * PERIOD + 40_000_000  # period 10's sample (device phase 40 ms)


def test_a_late_period_is_predicted_only_while_the_bench_follows_and_nothing_is_new():
    from dfls_ros.nodes.ampc_controller import SENSORS, AmpcController

    mid = S10 + 50_000_000  # period 11's frame lost: only the mid-period sample arrived

    def period_11(applied, sent_u, late_only=None):
        st = _align_state(applied, sent_u, {})
        AmpcController._align(st, 10 * PERIOD, {})  # period 10 steps from its sample
        newest = {t: (S10 + PERIOD if late_only and t != late_only else mid)
                  for t in st.sensors}
        st.latest = {t: (newest[t], {}, 0) for t in st.sensors}
        t, pred = AmpcController._align(st, 11 * PERIOD, {})
        return pred is not None, t

    # the bench applied the last command: the state one period on is predicted
    assert period_11(C1, [IDLE, C1]) == (True, S10 + PERIOD)
    # a disarmed bench reports idle whatever it is sent: no evidence it follows c1
    assert period_11(IDLE, [IDLE, C1])[0] is False
    # one sensor late, the others fresh at the instant: no prediction over the fresh ones
    assert period_11(C1, [IDLE, C1], late_only=SENSORS[0])[0] is False


def test_arrival_stamps_are_not_aligned_to():
    """``stamp_source: arrival`` with ``align_to_samples``: stamps that carry the link's jitter
    are no sample instants, so the period keeps its grid instant (no alignment, no prediction;
    counted ``unaligned_periods``); device stamps on a regular grid are aligned to. Decided
    on the node's measured sample grid (SampleDeadlines, fed as the node's callback does)."""
    import random

    from dfls_ros.drivers.sample_clock import SampleDeadlines
    from dfls_ros.nodes.ampc_controller import AmpcController

    rng = random.Random(3)
    for jitter_ms, aligned in ((20.0, False), (0.3, True)):
        st = _align_state(C1, [IDLE, C1], {})
        st.deadlines = SampleDeadlines(st.sensors)
        for k in range(40):  # 2 s of 20 Hz samples, device phase 40 ms
            stamp = 40_000_000 + k * 50_000_000 + int(rng.uniform(0, jitter_ms) * 1e6)
            for t in st.sensors:
                st.deadlines.observe(t, stamp, stamp + 1_000_000)
                st.latest[t] = (stamp, {}, stamp + 1_000_000)
        t_ns = 20 * PERIOD  # the period after the last sample (stamped 1.99 s + jitter)
        got, pred = AmpcController._align(st, t_ns, {})
        assert pred is None
        assert (got == stamp) is aligned and (got == t_ns) is not aligned, (jitter_ms, got)
        assert st.counts["unaligned_periods"] == (0 if aligned else 1)


def test_a_period_runs_at_the_sample_deadline_only_if_it_will_be_predicted():
    """``AmpcController._maybe_run`` (the node's period trigger, on the node's state): past
    the sample deadline (late_ns) with no sample of the instant and a bench that follows, the
    period runs (the frame is lost: the prediction steps in); with part of the frame there
    (one sensor's sample came) or a bench that does not follow (no prediction: a newer sample
    is better than running early on the old one) it waits, up to max_wait_s (wait_ns); a
    complete set runs it at once."""
    from dfls_ros.nodes.ampc_controller import ACTUATORS, SENSORS, AmpcController

    tick, last = 11 * PERIOD, S10  # the last period stepped from its sample (phase 40 ms)
    mid = S10 + 50_000_000

    def ran(now, stamps, applied=C1):
        st = _align_state(applied, [IDLE, C1], {})
        out = []
        clock = types.SimpleNamespace(now=lambda: types.SimpleNamespace(nanoseconds=now))
        st.latest = {t: (stamps.get(t, mid), {}, 0) for t in st.sensors}
        st.__dict__.update(
            get_clock=lambda: clock, next_tick_ns=tick, state_ns=last,
            late_ns=tick + 70_000_000, wait_ns=tick + 80_000_000, counts={"late_periods": 0},
            run_period=out.append, _schedule=lambda now: None,
            _latest_applied=lambda: np.asarray(applied, float))
        AmpcController._maybe_run(st, late=True)
        return out

    frame = {t: S10 + PERIOD for t in SENSORS + (ACTUATORS,)}
    assert ran(tick + 60_000_000, {}) == []  # before the deadline: wait
    assert ran(tick + 71_000_000, {}) == [tick]  # overdue, nothing came: run (predicted)
    part = {SENSORS[0]: S10 + PERIOD}
    assert ran(tick + 71_000_000, part) == []  # part of the frame came: wait for the rest
    assert ran(tick + 71_000_000, {}, applied=IDLE) == []  # not following: wait
    assert ran(tick + 81_000_000, part) == [tick]  # up to max_wait_s
    assert ran(tick + 45_000_000, frame) == [tick]  # complete: at once
