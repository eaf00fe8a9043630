"""AMPC on the synthetic engine: closed-loop tracking, fallback on injected solver failure,
rejected measurements, config from dicts, the estimator's offset removal."""

from __future__ import annotations

import numpy as np
import pytest

from dfls_ros.control.ampc import AMPC, AMPCConfig, Measurement
from dfls_ros.control.estimator import DisturbanceEstimator, EstimatorSettings
from dfls_ros.control.lpv import EngineLPV, FrozenLPV, PowerMatchedOutput
from dfls_ros.control.synthetic import SyntheticEngine, SyntheticFan, SyntheticPlant
from dfls_ros.units import KGF

U0 = np.array([30.0, 0.0025])


def _controller(**cfg) -> AMPC:
    lpv = EngineLPV(SyntheticEngine(), PowerMatchedOutput(SyntheticFan()))
    return AMPC(AMPCConfig.from_dict(cfg), lpv)


def _meas(o: np.ndarray) -> Measurement:
    return Measurement(engine_torque=o[0], engine_speed=o[1], lambda_=o[2], thrust=o[3])


def _loop(ctl: AMPC, plant: SyntheticPlant, thrust_kgf: float, lam: float, n: int = 120,
          seed: int = 0):
    rng = np.random.default_rng(seed)
    o = plant.reset(U0)
    ctl.reset(U0)
    ref = np.tile([thrust_kgf * KGF, lam], (8, 1))
    out = []
    for _ in range(n):
        noisy = o + np.array([0, 0, rng.normal(0, 0.005 * 0.29), rng.normal(0, 0.375 * KGF)])
        cmd = ctl.step(_meas(noisy), ref)
        assert np.isfinite(cmd.tps) and np.isfinite(cmd.fuel)
        o = plant.step(cmd.u)
        out.append(o.copy())
    return np.array(out)


def test_closed_loop_tracks_setpoint():
    ctl = _controller()
    out = _loop(ctl, SyntheticPlant(), 70.0, 0.95)
    tail = out[-30:]
    assert np.abs(tail[:, 3] / KGF - 70.0).max() < 0.7
    assert np.abs(tail[:, 2] - 0.95).max() < 0.01
    assert ctl.stats["fallbacks"] == 0


def test_estimator_removes_constant_offset():
    """Efficiency 10 % below the model's and a 3 kgf load on the meter: no steady error with
    the estimator, a clear one without (the paper's setting)."""
    plant = SyntheticPlant(thrust_offset=-3.0 * KGF).mismatched(eta0=0.198)
    on = _loop(_controller(), plant, 70.0, 0.95)[-20:]
    off = _loop(_controller(estimator={"enabled": False}), plant, 70.0, 0.95)[-20:]
    assert abs(np.mean(on[:, 3]) / KGF - 70.0) < 0.3
    assert abs(np.mean(on[:, 2]) - 0.95) < 0.003
    assert abs(np.mean(off[:, 3]) / KGF - 70.0) > 2.0


def test_estimator_filter_converges_to_constant_innovation():
    est = DisturbanceEstimator(EstimatorSettings(state_gain=(0.5, 0.5, 0.5),
                                                 output_gain=(0.5, 0.0)))
    for _ in range(60):
        dx, dy = est.update(np.array([1.0, 2.0, 0.01]), np.zeros(3), np.array([5.0, 1.0]),
                            np.array([4.0, 1.0]))
    np.testing.assert_allclose(dx, [1.0, 2.0, 0.01], rtol=1e-9)
    np.testing.assert_allclose(dy, [1.0, 0.0], rtol=1e-9)
    off = DisturbanceEstimator(EstimatorSettings(enabled=False))
    dx, dy = off.update(np.ones(3), np.zeros(3), np.ones(2), np.zeros(2))
    assert not np.any(dx) and not np.any(dy)


def test_fallback_on_injected_solver_failure():
    ctl = _controller()
    plant = SyntheticPlant()
    o = plant.reset(U0)
    ref = np.tile([60 * KGF, 0.95], (8, 1))
    cmd = ctl.step(_meas(o), ref)
    assert not cmd.fallback
    plan = ctl._plan.copy()
    ctl.qp.inject_failures(4)
    cmds = [ctl.step(_meas(o), ref) for _ in range(4)]
    assert all(c.fallback for c in cmds)
    np.testing.assert_allclose(cmds[0].u, plan[1])  # shifted previous plan ...
    np.testing.assert_allclose(cmds[1].u, plan[2])
    np.testing.assert_allclose(cmds[2].u, plan[2])  # ... then hold the last safe input
    assert "hold" in cmds[3].reason
    assert ctl.stats["fallbacks"] == 4 and ctl.stats["solver_failures"] == 4
    assert not ctl.step(_meas(o), ref).fallback  # recovers on the next good solve


@pytest.mark.parametrize(
    "bad",
    [
        {"engine_torque": np.nan},
        {"engine_speed": np.inf},
        {"lambda_": 9.0},
        {"thrust": -1e6},
    ],
)
def test_bad_measurement_gives_safe_command(bad):
    ctl = _controller()
    o = SyntheticPlant().reset(U0)
    good = _meas(o)
    ref = np.tile([60 * KGF, 0.95], (8, 1))
    first = ctl.step(good, ref)
    m = {"engine_torque": good.engine_torque, "engine_speed": good.engine_speed,
         "lambda_": good.lambda_, "thrust": good.thrust, **bad}
    cmd = ctl.step(m, ref)
    assert cmd.fallback and "measurement" in cmd.reason
    assert np.all(np.isfinite(cmd.u))
    assert 5.0 <= cmd.tps <= 90.0 and 0.0011 <= cmd.fuel <= 0.0055
    assert ctl.stats["rejected_measurements"] == 1
    assert np.all(np.isfinite(first.u))


def test_bad_reference_and_first_step_without_plan():
    ctl = _controller(u_init=[20.0, 0.002])
    cmd = ctl.step(_meas(SyntheticPlant().reset(U0)), np.full((8, 2), np.nan))
    assert cmd.fallback and cmd.u.tolist() == [20.0, 0.002]


def test_config_from_nested_and_dotted_dicts():
    a = AMPCConfig.from_dict({"mpc": {"n2": 10, "epsilon": 0.7}, "estimator": {"enabled": False}})
    b = AMPCConfig.from_dict({"mpc.n2": 10, "mpc.epsilon": 0.7, "estimator.enabled": False})
    assert a == b and a.mpc.n2 == 10 and not a.estimator.enabled
    with pytest.raises(ValueError, match="unknown"):
        AMPCConfig.from_dict({"mpc": {"bogus": 1}})
    with pytest.raises(ValueError, match="output_map"):
        AMPCConfig.from_dict({"output_map": "torque"})


def test_every_wrong_value_in_the_shipped_config_is_a_value_error_naming_its_key():
    """Each leaf and section of config/ampc.yaml replaced by each of WRONG_VALUES: the config
    loads or raises ValueError, never another exception (a config fuzz found 24 places that
    raised TypeError: a text weight, a number where a pair goes, null for a horizon); a
    wrongly typed value is named by its key."""
    import yaml
    from config_fuzz import unexpected_errors

    from dfls_ros.paths import config_file

    shipped = yaml.safe_load(config_file("ampc.yaml").read_text())
    assert unexpected_errors(shipped, AMPCConfig.from_dict) == []
    with pytest.raises(ValueError, match=r"mpc\.xi must be a number, got 'x'"):
        AMPCConfig.from_dict({"mpc": {"xi": "x"}})
    with pytest.raises(ValueError, match=r"u_init must be a list of 2"):
        AMPCConfig.from_dict({"u_init": 10.0})
    with pytest.raises(ValueError, match=r"adaptation\.noise\.torque must be a number"):
        AMPCConfig.from_dict({"adaptation": {"noise": {"torque": [1, 2]}}})
    with pytest.raises(ValueError, match=r"mpc must be a mapping"):
        AMPCConfig.from_dict({"mpc": 3})
    # numpy scalars and arrays are numbers and lists (what a Python caller may pass)
    cfg = AMPCConfig.from_dict({"mpc": {"n2": np.int64(8), "u_min": np.array([5.0, 0.0011])},
                                "estimator": {"enabled": np.bool_(False)}})
    assert cfg.mpc.n2 == 8 and type(cfg.mpc.n2) is int and cfg.mpc.u_min == (5.0, 0.0011)
    assert cfg.estimator.enabled is False


def test_short_preview_is_held_and_long_one_truncated():
    """A preview shorter than N2 is completed with its last row (not its first, not zeros),
    one (2,) reference is held over the whole horizon, a longer one is cut at N2: each gives
    exactly the command and prediction of the explicit (N2, 2) preview."""
    o = SyntheticPlant().reset(U0)
    n2 = AMPCConfig().mpc.n2
    short = np.array([[70 * KGF, 0.95], [72 * KGF, 0.95], [80 * KGF, 0.97]])  # from ~69 kgf

    def first(ref):
        ctl = _controller()
        ctl.reset(U0)
        cmd = ctl.step(_meas(o), ref)
        assert not cmd.fallback, cmd.reason
        return cmd

    held = first(np.vstack((short, np.repeat(short[-1:], n2 - 3, axis=0))))
    got = first(short)
    np.testing.assert_array_equal(got.u, held.u)
    np.testing.assert_array_equal(got.y_pred, held.y_pred)
    # the comparison can tell: holding the first row instead gives another command (measured
    # 22.8 vs 24.3 % TPS) and a prediction ending ~8 kgf lower
    first_held = first(np.vstack((short, np.repeat(short[:1], n2 - 3, axis=0))))
    assert held.tps - first_held.tps > 0.5
    assert held.y_pred[-1, 0] - first_held.y_pred[-1, 0] > 4.0 * KGF
    one = np.array([60 * KGF, 0.95])
    np.testing.assert_array_equal(first(one).u, first(np.tile(one, (n2, 1))).u)
    long = np.vstack((np.tile(one, (n2, 1)), np.tile([120 * KGF, 1.2], (4, 1))))
    np.testing.assert_array_equal(first(long).u, first(long[:n2]).u)


def test_frozen_model_runs():
    lpv = EngineLPV(SyntheticEngine(), PowerMatchedOutput(SyntheticFan()))
    o = SyntheticPlant().reset(U0)
    frozen = FrozenLPV(lpv.linearise(o[:3], U0))
    ctl = AMPC(AMPCConfig(), frozen)
    cmd = ctl.step(_meas(o), np.array([60 * KGF, 0.95]))
    assert not cmd.fallback and cmd.y_pred.shape == (8, 2)


def test_commands_respect_hard_limits_exactly():
    ctl = _controller()
    plant = SyntheticPlant()
    o = plant.reset(U0)
    for ref_kgf in (400.0, 0.0):  # unreachable up, then down: inputs saturate
        ref = np.tile([ref_kgf * KGF, 1.0], (8, 1))
        for _ in range(30):
            cmd = ctl.step(_meas(o), ref)
            assert 5.0 <= cmd.tps <= 90.0 and 0.0011 <= cmd.fuel <= 0.0055
            o = plant.step(cmd.u)


def test_estimator_gain_schedule_on_speed():
    s = EstimatorSettings(state_gain=(0.0, 0.0, 0.2), state_gain_high=(0.0, 0.0, 0.6),
                          schedule_speed=(250.0, 350.0))
    for n, gain in ((200.0, 0.2), (300.0, 0.4), (500.0, 0.6)):
        est = DisturbanceEstimator(s)
        dx, _ = est.update(np.array([0.0, n, 1.0]), np.array([0.0, n, 0.95]), np.zeros(2),
                           None)
        assert dx[2] == pytest.approx(gain * 0.05)


def test_applied_input_feedback_prevents_windup_at_arming():
    """A disarmed bench holds idle for 4 s while the controller already tracks 70 kgf, then
    applies the commands. Told the applied input (the bench's actuator feedback), the AMPC
    starts from idle and does not overshoot; from its own commands it winds up (commands near
    full throttle while disarmed) and overshoots by a third."""
    idle = np.array([5.0, 0.0011])
    ref = np.tile([70.0 * KGF, 0.95], (8, 1))

    def arm_after_idle(track: bool) -> tuple[np.ndarray, np.ndarray]:
        plant, ctl = SyntheticPlant(), _controller()
        o = plant.reset(idle)
        ctl.reset(idle)
        applied, cmds, out = idle, [], []
        for k in range(120):
            if track:
                ctl.track_applied_input(applied)
            cmd = ctl.step(_meas(o), ref)
            cmds.append(cmd.u)
            applied = idle if k < 40 else cmd.u
            o = plant.step(applied)
            out.append(o.copy())
        return np.array(cmds), np.array(out)

    cmds, out = arm_after_idle(track=True)
    assert cmds[:40, 0].max() < 20.0  # no wind-up while disarmed
    assert out[40:, 3].max() / KGF < 72.0 and abs(out[-1, 3] / KGF - 70.0) < 0.5
    assert 0.68 <= out[40:, 2].min() and out[40:, 2].max() <= 1.26
    cmds, out = arm_after_idle(track=False)
    assert cmds[:40, 0].max() > 60.0 and out[40:, 3].max() / KGF > 85.0


def test_adaptation_off_is_todays_controller_bit_for_bit():
    """Online adaptation off (the shipped setting, or no ``adaptation`` key at all) is the
    controller as it was before adaptation existed (the plain EngineLPV), bit for bit in this
    process; so is adaptation *on* while it cannot learn (an infinite dead zone, or no part
    enabled): the adaptive model at its offline parameters, the gain wrappers at 1 and the
    estimator hand-over of zero changes add no rounding. Closed loop on a drifted plant, so
    the estimator works and the data would be informative."""
    import dataclasses

    from dfls_ros.control.ampc import build_ampc, load_ampc_config
    from dfls_ros.control.lpv import ShaftRow, make_output_map
    from dfls_ros.models.rbf import RBFModel
    from dfls_ros.paths import config_dir
    from dfls_ros.plant import DFLSPlant, DuctedFan, load_plant_params
    from dfls_ros.plant.drift import resolve_scenario

    cfg = load_ampc_config()
    assert not cfg.adaptation.enabled
    # no OSQP wall-clock time limit: a solve preempted for 50 ms on a loaded host would
    # fall back, and the runs would differ for a reason that is not the one tested here
    cfg = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, time_budget=0.0))
    model = RBFModel.load(config_dir() / cfg.model_file)
    params = load_plant_params(config_dir() / cfg.plant_file)
    fan = DuctedFan(params)
    gear = float(params.transmission.gear_ratio)
    shaft = ShaftRow(fan, gear, float(params.crankshaft.I_engine)
                     + float(params.fan.I_fan) / gear ** 2, cfg.mpc.dt)
    by_hand = AMPC(cfg, EngineLPV(model, make_output_map(cfg.output_map, fan, 1.0 / gear),
                                  shaft))
    no_key = AMPCConfig.from_dict({**{k: v for k, v in load_yaml_config().items()
                                      if k != "adaptation"}, "mpc.time_budget": 0.0})

    def on(**kw):
        return dataclasses.replace(cfg, adaptation=dataclasses.replace(
            cfg.adaptation, enabled=True, **kw))

    ctls = {"by_hand": by_hand,
            "shipped": build_ampc(cfg, engine_model=model, fan=fan),
            "no_key": build_ampc(no_key, engine_model=model, fan=fan),
            # no learning: the dead zone stops the updates, and the rest start (a one-shot
            # estimate at the first sample, not gated by the dead zone) is off
            "on_no_learning": build_ampc(on(dead_zone=1e12, rest_start=False),
                                         engine_model=model, fan=fan),
            "on_no_parts": build_ampc(on(engine=False, fan_thrust=False, fan_load=False),
                                      engine_model=model, fan=fan)}
    assert ctls["shipped"].adaptation is None and ctls["no_key"].adaptation is None
    assert ctls["on_no_learning"].adaptation is not None
    runs = {}
    for name, ctl in ctls.items():
        plant = DFLSPlant(load_plant_params(overrides=resolve_scenario("thin_air")))
        u0 = np.array([9.8, 0.00113])
        o = plant.reset(tuple(u0))
        ctl.reset(u0)
        rng = np.random.default_rng(5)
        seq = []
        for k in range(60):
            ref = np.tile([(10.0 + k) * KGF, 0.82], (8, 1))
            m = {"engine_torque": o.engine_torque, "engine_speed": o.engine_speed,
                 "lambda_": o.lambda_ + rng.normal(0, 0.00145),
                 "thrust": o.thrust + rng.normal(0, 3.68)}
            cmd = ctl.step(m, ref)
            seq.append(np.concatenate(([cmd.tps, cmd.fuel], cmd.y_pred.ravel())))
            o = plant.step((cmd.tps, cmd.fuel), 0.1)
        runs[name] = np.array(seq)
    for name, seq in runs.items():
        np.testing.assert_array_equal(seq, runs["by_hand"], err_msg=name)
    ctls["on_no_learning"].learn()   # the last period's update (learn_after_command)
    assert ctls["on_no_learning"].adaptation.counts["samples"] == 60
    assert all(p.block.updates == 0 for p in ctls["on_no_learning"].adaptation.parts.values())


def load_yaml_config() -> dict:
    import yaml

    from dfls_ros.paths import config_file

    return yaml.safe_load(config_file("ampc.yaml").read_text())
