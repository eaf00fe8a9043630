"""Safety supervisor: arming gate, e-stop latch, watchdogs, clamps, rate limits, trips."""

from __future__ import annotations

import math
import random

import pytest

from dfls_ros.drivers.protocol import DeviceState, Status, TripReason
from dfls_ros.drivers.supervisor import SafetySupervisor, SupervisorConfig

SAFE = (0.05, 0.0011)
US = 1e-6  # one microsecond


def armed_supervisor(t: float = 0.0, **cfg) -> SafetySupervisor:
    sup = SafetySupervisor(SupervisorConfig(**cfg), now=t)
    sup.observe(300.0, 0.9, t)
    ok, why = sup.request_arm(t)
    assert ok and why == TripReason.NONE
    return sup


def run(sup: SafetySupervisor, t0: float, t1: float, dt: float, cmd=None, speed=300.0,
        lam=0.9) -> list[tuple[float, float]]:
    """Step the supervisor from t0 to t1 feeding measurements (and a command each step)."""
    out = []
    n = round((t1 - t0) / dt)
    for k in range(1, n + 1):
        t = t0 + k * dt
        sup.observe(speed, lam, t)
        if cmd is not None:
            sup.command(cmd[0], cmd[1], t)
        out.append(sup.update(t))
    return out


def test_initial_state_is_disarmed_and_safe():
    sup = SafetySupervisor()
    assert sup.state == DeviceState.DISARMED
    assert sup.update(0.1) == SAFE
    assert sup.status_bits() & Status.SAFE_OUTPUT


def test_commands_ignored_until_armed():
    sup = SafetySupervisor()
    sup.observe(300.0, 0.9, 0.0)
    assert not sup.command(0.5, 0.003, 0.01)
    assert sup.update(0.02) == SAFE
    assert sup.counters["commands_ignored"] == 1
    assert sup.request_arm(0.03)[0]
    assert sup.update(0.04) == SAFE  # arming alone does not move anything
    assert sup.command(0.5, 0.003, 0.05)
    out = sup.update(0.5)
    assert out != SAFE


def test_arm_refused_without_fresh_valid_measurements():
    sup = SafetySupervisor()
    assert sup.request_arm(0.0) == (False, TripReason.CHECKS_FAILED)
    sup.observe(300.0, 0.9, 0.0)
    assert sup.request_arm(0.6) == (False, TripReason.CHECKS_FAILED)  # stale (> 0.5 s)
    sup.observe(math.nan, 0.9, 0.7)
    assert sup.request_arm(0.7) == (False, TripReason.CHECKS_FAILED)
    sup.observe(300.0, 0.9, 0.8)
    assert sup.request_arm(0.8) == (True, TripReason.NONE)
    assert sup.counters["arms_refused"] == 3 and sup.counters["arms"] == 1


def test_disarm_forces_safe_at_once_and_stays():
    sup = armed_supervisor()
    run(sup, 0.0, 1.0, 0.01, cmd=(0.6, 0.004))
    assert sup.output == (0.6, 0.004)
    assert sup.request_disarm(1.0)[0]
    assert sup.output == SAFE  # immediately, no rate limit
    assert sup.state == DeviceState.DISARMED and sup.last_trip == TripReason.DISARM_REQUEST
    out = run(sup, 1.0, 2.0, 0.01, cmd=(0.6, 0.004))
    assert all(o == SAFE for o in out)
    assert sup.counters["commands_ignored"] == 100
    # re-arm starts from the safe set-point and slews again
    assert sup.request_arm(2.0)[0]
    assert sup.output == SAFE
    sup.command(0.6, 0.004, 2.0)
    assert sup.update(2.01)[0] == pytest.approx(0.05 + 0.01)


def test_estop_latched_until_clear_then_needs_arm():
    sup = armed_supervisor()
    run(sup, 0.0, 1.0, 0.01, cmd=(0.7, 0.005))
    assert sup.request_estop(1.0)[0]
    assert sup.output == SAFE and sup.state == DeviceState.ESTOP
    assert sup.status_bits() & Status.ESTOP
    assert sup.request_arm(1.1) == (False, TripReason.LATCHED)
    assert sup.request_disarm(1.2)[0] and sup.state == DeviceState.ESTOP  # disarm != clear
    out = run(sup, 1.2, 2.0, 0.01, cmd=(0.7, 0.005))
    assert all(o == SAFE for o in out)
    assert sup.request_clear(2.0)[0]
    assert sup.state == DeviceState.DISARMED  # not armed by clearing
    assert sup.update(2.1) == SAFE
    assert sup.request_arm(2.1)[0]
    assert sup.counters["estops"] == 1 and sup.counters["clears"] == 1


def test_estop_from_any_state_and_over_a_fault():
    for prep in ("disarmed", "fault"):
        sup = SafetySupervisor()
        sup.observe(300.0, 0.9, 0.0)
        if prep == "fault":
            sup.observe(800.0, 0.9, 0.1)
            assert sup.state == DeviceState.FAULT
        sup.request_estop(0.2)
        assert sup.state == DeviceState.ESTOP and sup.output == SAFE


def test_command_watchdog_microsecond_boundary():
    sup = armed_supervisor()
    sup.command(0.3, 0.002, 0.0)
    sup.observe(300.0, 0.9, 0.5)
    sup.update(0.5)
    assert sup.state == DeviceState.ARMED  # exactly 0.5 s: not yet
    sup.observe(300.0, 0.9, 0.5 + US)
    sup.update(0.5 + US)
    assert sup.state == DeviceState.DISARMED
    assert sup.last_trip == TripReason.COMMAND_TIMEOUT
    assert sup.output == SAFE
    assert sup.counters["watchdog_trips"] == 1
    assert sup.status_bits() & Status.CMD_STALE


def test_watchdog_runs_from_arming_if_no_command_ever_comes():
    sup = armed_supervisor(t=10.0)
    run(sup, 10.0, 10.5, 0.01)
    assert sup.state == DeviceState.ARMED
    run(sup, 10.5, 10.52, 0.01)
    assert sup.state == DeviceState.DISARMED and sup.last_trip == TripReason.COMMAND_TIMEOUT


def test_late_command_does_not_rescue_a_timed_out_link():
    sup = armed_supervisor()
    sup.command(0.3, 0.002, 0.0)
    sup.observe(300.0, 0.9, 0.0)
    # no update() call in between: the command after 0.6 s must still see the timeout
    sup.observe(300.0, 0.9, 0.45)
    assert not sup.command(0.3, 0.002, 0.6)
    assert sup.state == DeviceState.DISARMED
    assert sup.update(0.6) == SAFE


def test_watchdog_hold_mode_resumes_by_itself():
    sup = armed_supervisor(watchdog_action="hold")
    run(sup, 0.0, 1.0, 0.01, cmd=(0.5, 0.003))
    assert sup.output == (0.5, 0.003)
    out = run(sup, 1.0, 1.6, 0.01)  # commands stop
    assert sup.state == DeviceState.ARMED and sup.output == SAFE
    assert out[49] != SAFE and out[51] == SAFE
    assert sup.status_bits() & Status.CMD_STALE and sup.status_bits() & Status.SAFE_OUTPUT
    assert sup.counters["watchdog_trips"] == 1
    run(sup, 1.6, 2.6, 0.01, cmd=(0.5, 0.003))  # commands return: slews up again
    assert sup.output == (0.5, 0.003)
    assert not sup.status_bits() & Status.CMD_STALE


def test_measurement_timeout_faults():
    sup = armed_supervisor()
    sup.command(0.3, 0.002, 0.4)
    sup.update(0.4)
    assert sup.state == DeviceState.ARMED
    sup.command(0.3, 0.002, 0.5 + US)
    assert sup.state == DeviceState.FAULT and sup.last_trip == TripReason.SENSOR_INVALID


def test_range_clamp():
    for i, (cmd, want) in enumerate([((2.0, 1.0), (0.90, 0.0055)),
                                     ((-1.0, -1.0), (0.05, 0.0011)),
                                     ((0.0, 0.0), (0.05, 0.0011)),
                                     ((1e300, 1e-300), (0.90, 0.0011))]):
        t0 = 100.0 * i
        sup = armed_supervisor(t=t0)
        run(sup, t0, t0 + 2.0, 0.01, cmd=cmd)
        assert sup.output == pytest.approx(want)
        assert sup.counters["commands_clamped"] == 200
        assert sup.status_bits() & Status.CLAMPED


def test_rate_limits():
    sup = armed_supervisor(throttle_rate_max=0.5, fuel_rate_max=0.002)
    out = run(sup, 0.0, 3.0, 0.01, cmd=(0.90, 0.0055))
    thr = [SAFE[0]] + [o[0] for o in out]
    fu = [SAFE[1]] + [o[1] for o in out]
    for a, b in zip(thr, thr[1:], strict=False):
        assert b - a <= 0.5 * 0.01 + 1e-12
    for a, b in zip(fu, fu[1:], strict=False):
        assert b - a <= 0.002 * 0.01 + 1e-12
    # 0.85 travel at 0.5 /s = 1.7 s; 0.0044 kg/s at 0.002 kg/s^2 = 2.2 s
    k_thr = next(i for i, v in enumerate(thr) if v == 0.90)
    k_fu = next(i for i, v in enumerate(fu) if v == 0.0055)
    assert k_thr == pytest.approx(170, abs=1) and k_fu == pytest.approx(220, abs=1)
    assert sup.counters["rate_limited"] >= 219
    # and down again, also limited
    out = run(sup, 3.0, 3.1, 0.01, cmd=(0.05, 0.0011))
    assert out[-1][0] == pytest.approx(0.90 - 0.05)


def test_nan_and_inf_commands_rejected_and_counted():
    sup = armed_supervisor()
    run(sup, 0.0, 0.5, 0.01, cmd=(0.4, 0.003))
    before = sup.output
    for bad in [(math.nan, 0.003), (0.4, math.inf), (-math.inf, math.nan), ("x", 0.003),
                (None, 0.0)]:
        assert not sup.command(bad[0], bad[1], 0.51)
    assert sup.counters["commands_rejected"] == 5
    assert sup.update(0.52) == before
    # rejected commands do not feed the watchdog
    for k in range(60):
        sup.observe(300.0, 0.9, 0.52 + 0.01 * k)
        sup.command(math.nan, math.nan, 0.52 + 0.01 * k)
        sup.update(0.52 + 0.01 * k)
    assert sup.state == DeviceState.DISARMED and sup.last_trip == TripReason.COMMAND_TIMEOUT


def test_overspeed_trip_latches_and_clears_only_when_gone():
    sup = armed_supervisor()
    run(sup, 0.0, 0.5, 0.01, cmd=(0.5, 0.003))
    sup.observe(751.0, 0.9, 0.51)
    assert sup.state == DeviceState.FAULT and sup.last_trip == TripReason.OVERSPEED
    assert sup.output == SAFE
    assert sup.request_clear(0.52) == (False, TripReason.CONDITION_PRESENT)
    assert sup.request_arm(0.52) == (False, TripReason.LATCHED)
    sup.observe(400.0, 0.9, 0.6)
    assert sup.state == DeviceState.FAULT  # still latched though the speed is back
    assert sup.request_clear(0.6)[0] and sup.state == DeviceState.DISARMED
    assert sup.request_arm(0.6)[0]
    assert sup.counters["overspeed_trips"] == 1 and sup.counters["clears_refused"] == 1


def test_overspeed_while_disarmed_blocks_arming():
    sup = SafetySupervisor()
    sup.observe(760.0, 0.9, 0.0)
    assert sup.state == DeviceState.FAULT
    assert not sup.request_arm(0.0)[0]


def test_lambda_trip_after_delay_only():
    sup = armed_supervisor(lambda_trip_delay=0.2)
    # a 0.15 s lean excursion does not trip
    run(sup, 0.0, 0.3, 0.01, cmd=(0.5, 0.003))
    run(sup, 0.3, 0.45, 0.01, cmd=(0.5, 0.003), lam=1.6)
    run(sup, 0.45, 0.6, 0.01, cmd=(0.5, 0.003))
    assert sup.state == DeviceState.ARMED
    # a rich excursion held for 0.2 s trips
    run(sup, 0.6, 0.79, 0.01, cmd=(0.5, 0.003), lam=0.4)
    assert sup.state == DeviceState.ARMED
    run(sup, 0.79, 0.81, 0.01, cmd=(0.5, 0.003), lam=0.4)
    assert sup.state == DeviceState.FAULT and sup.last_trip == TripReason.LAMBDA_RANGE
    assert sup.output == SAFE and sup.counters["lambda_trips"] == 1
    # lambda is not checked while disarmed (the idle mixture may be anything); clear works
    assert sup.request_clear(0.9)[0]
    sup.observe(300.0, 0.4, 1.0)
    assert sup.state == DeviceState.DISARMED
    assert sup.status_bits() & Status.LAMBDA_RANGE


def test_lambda_trip_waits_until_lambda_was_in_range_once():
    sup = SafetySupervisor(SupervisorConfig(lambda_trip_delay=0.1))
    sup.observe(60.0, 0.33, 0.0)  # e.g. a stalled idle: very rich, outside the range
    assert sup.request_arm(0.0)[0]
    run(sup, 0.0, 1.0, 0.01, cmd=(0.3, 0.002), lam=0.33)
    assert sup.state == DeviceState.ARMED  # warm-up from idle does not trip
    run(sup, 1.0, 1.1, 0.01, cmd=(0.3, 0.002), lam=0.9)
    run(sup, 1.1, 1.25, 0.01, cmd=(0.3, 0.002), lam=0.33)
    assert sup.state == DeviceState.FAULT and sup.last_trip == TripReason.LAMBDA_RANGE


def test_invalid_measurement_while_armed_faults():
    sup = armed_supervisor()
    sup.command(0.3, 0.002, 0.0)
    sup.observe(300.0, math.nan, 0.01)
    assert sup.state == DeviceState.FAULT and sup.last_trip == TripReason.SENSOR_INVALID
    assert sup.status_bits() & Status.SENSOR_INVALID
    assert sup.update(0.02) == SAFE


def test_clock_going_backwards_does_not_slew():
    sup = armed_supervisor(t=1.0)
    sup.command(0.9, 0.0055, 1.0)
    sup.update(1.0)
    out = sup.update(0.5)
    assert out == SAFE and sup.counters["clock_backwards"] == 1


def test_config_validation():
    with pytest.raises(ValueError, match="throttle_min"):
        SupervisorConfig(throttle_min=0.5, throttle_max=0.4).validate()
    with pytest.raises(ValueError, match="finite"):
        SupervisorConfig(command_timeout=math.nan).validate()
    with pytest.raises(ValueError, match="fuel_safe"):
        SupervisorConfig(fuel_safe=0.01).validate()
    with pytest.raises(ValueError, match="watchdog_action"):
        SupervisorConfig(watchdog_action="ignore").validate()
    with pytest.raises(ValueError, match="unknown supervisor parameter"):
        SupervisorConfig.from_mapping({"comand_timeout": 0.5})
    assert SupervisorConfig.from_mapping({"command_timeout": 0.25}).command_timeout == 0.25


def test_diagnostics_dict():
    sup = armed_supervisor()
    sup.command(math.nan, 0.0, 0.0)
    d = sup.diagnostics(now=0.1)
    assert d["state"] == "ARMED" and d["last_trip"] == "NONE"
    assert d["commands_rejected"] == 1 and d["arms"] == 1
    assert d["command_age"] == math.inf
    for k in ("watchdog_trips", "overspeed_trips", "lambda_trips", "estops", "commands_clamped",
              "rate_limited", "throttle_out", "fuel_out", "status_bits"):
        assert k in d


def test_random_operation_sequences_never_output_nan_or_out_of_limit():
    """Seeded random walks through every input: the output is always finite, in range,
    exactly safe outside ARMED, and obeys the rate limits inside ARMED."""
    rng = random.Random(4242)
    cfg = SupervisorConfig()
    bad_values = [math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, -0.0, 5.0, -5.0]
    n_armed = n_moved = 0
    for _trial in range(40):
        sup = SafetySupervisor(cfg, now=0.0)
        t = 0.0
        prev = sup.output
        for _ in range(500):
            t += rng.choice([US, 1e-3, 0.01, 0.01, 0.05, 0.05, 0.1, 0.6])
            if rng.random() < 0.9:
                speed = rng.choice([300.0] * 30 + [500.0, 700.0, 760.0, math.nan])
                lam = rng.choice([0.9] * 30 + [1.0, 0.65, 1.5, math.inf])
                sup.observe(speed, lam, t)
            if rng.random() < 0.8:
                thr = rng.choice(bad_values) if rng.random() < 0.1 else rng.uniform(-0.2, 1.2)
                fu = rng.choice(bad_values) if rng.random() < 0.1 else rng.uniform(-1e-3, 8e-3)
                sup.command(thr, fu, t)
            if rng.random() < 0.2:
                req = rng.choice(["arm"] * 6 + ["clear"] * 4 + ["disarm", "estop"])
                getattr(sup, f"request_{req}")(t)
            prev_t = sup._t_update
            out = sup.update(t)
            assert all(math.isfinite(v) for v in out)
            assert cfg.throttle_min <= out[0] <= cfg.throttle_max
            assert cfg.fuel_min <= out[1] <= cfg.fuel_max
            if sup.state != DeviceState.ARMED:
                assert out == SAFE
            else:  # ARMED: only ever slewed (arming itself starts from SAFE)
                dt = t - prev_t
                assert abs(out[0] - prev[0]) <= cfg.throttle_rate_max * dt + 1e-12
                assert abs(out[1] - prev[1]) <= cfg.fuel_rate_max * dt + 1e-12
            prev = out
            n_armed += sup.state == DeviceState.ARMED
            n_moved += out != SAFE
    assert n_armed > 2000 and n_moved > 1000, (n_armed, n_moved)  # ARMED really exercised
