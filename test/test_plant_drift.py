"""Drift and faults of the plant (issue 12 part 1): neutral defaults, each drift against an
oracle the drift code does not compute itself, schedules, validation, the scenario library."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dfls_ros.plant import DFLSPlant, load_plant_params
from dfls_ros.plant.drift import (
    DRIFT_GROUPS,
    DRIFT_RANGES,
    NEUTRAL,
    DriftEvent,
    DriftSchedule,
    DriftValues,
    list_scenarios,
    parse_schedule,
    resolve_scenario,
)
from dfls_ros.plant.engine import TwoStrokeMVEM
from dfls_ros.plant.fan import DUCT_RATIO_COEFF, solve_bemt
from dfls_ros.units import KGF

U_RUN = [(20.0, 0.0020), (35.0, 0.0030), (60.0, 0.0042)]


def plant_of(over: dict) -> DFLSPlant:
    return DFLSPlant(load_plant_params(overrides=over))


@pytest.fixture(scope="module")
def nominal() -> DFLSPlant:
    return DFLSPlant()


@pytest.fixture(scope="module")
def ampc_parts():
    """The controller's config, trained model and nominal fan, loaded once."""
    from dfls_ros.control.ampc import load_ampc_config
    from dfls_ros.models.rbf import RBFModel
    from dfls_ros.paths import config_file
    from dfls_ros.plant.fan import cached_fan

    cfg = load_ampc_config()
    model = RBFModel.load(config_file(cfg.model_file))
    return cfg, model, cached_fan(load_plant_params(config_file(cfg.plant_file)))


def _forced_neutral_drift(plant: DFLSPlant) -> DFLSPlant:
    """The drift code path switched on with every value neutral (events that ramp to the
    neutral value), to compare it bit for bit with the nominal path."""
    events = [DriftEvent(g, k, 0.15, 0.3, NEUTRAL[DriftValues._fields.index(k)])
              for g, keys in DRIFT_GROUPS.items() for k in keys]
    plant.drift = DriftSchedule(NEUTRAL, events)
    return plant


# -- neutral ------------------------------------------------------------------------------
def test_defaults_are_neutral_and_the_nominal_plant_runs_no_drift_code(nominal) -> None:
    params = load_plant_params()
    assert params.drift_schedule().base == NEUTRAL and params.schedule == ()
    assert nominal.drift is None
    explicit = {g: {k: ({"value": NEUTRAL[DriftValues._fields.index(k)],
                         "unit": params.__getattr__(g).unit(k)})
                    for k in keys} for g, keys in DRIFT_GROUPS.items()}
    assert plant_of(explicit).drift is None
    assert set(DRIFT_RANGES) == {k for keys in DRIFT_GROUPS.values() for k in keys}
    # a drift that comes back to neutral (end of a ramp) restores the engine's constants
    fresh, back = TwoStrokeMVEM(params), TwoStrokeMVEM(params)
    back.set_drift(0.9, 10.0, 0.9, 1.1, 0.9)
    back.set_drift()
    assert vars(back) == vars(fresh)


def test_drift_path_at_neutral_values_is_bit_identical(nominal) -> None:
    """Same process, same inputs: the drift path with neutral values gives exactly the nominal
    plant's outputs (steps of several lengths, a clamped input, equilibria and the inverse)."""
    a, b = DFLSPlant(nominal.params), _forced_neutral_drift(DFLSPlant(nominal.params))
    assert a.reset(U_RUN[0]) == b.reset(U_RUN[0])
    rng = np.random.default_rng(3)
    for k in range(25):
        u = (float(rng.uniform(0.0, 95.0)), float(rng.uniform(0.001, 0.0056)))
        dt = (0.1, 0.05, 0.037)[k % 3]
        assert a.step(u, dt) == b.step(u, dt)
    assert a.steady_state(U_RUN[1]) == b.steady_state(U_RUN[1])
    assert a.operating_point(70 * KGF, 0.9) == b.operating_point(70 * KGF, 0.9)
    assert b.measure(700.0, 0.93) == (700.0, 0.93)


def test_dfls_sim_with_the_neutral_drift_path_is_bit_identical(ampc_parts) -> None:
    """The closed loop (AMPC, noise on) through the sensor-error branch of dfls-sim with
    neutral values equals the nominal loop exactly."""
    from dfls_ros.sim import run_closed_loop

    cfg, model, fan = ampc_parts
    kw = dict(duration=1.5, ampc_config=cfg, engine_model=model, fan=fan)
    ref = run_closed_loop("takeoff_preparation", "ampc", **kw)
    got = run_closed_loop("takeoff_preparation", "ampc", **kw,
                          plant_factory=lambda ov: _forced_neutral_drift(DFLSPlant()))
    for name in ("output", "measured", "inputs", "engine"):
        assert np.array_equal(getattr(ref, name), getattr(got, name)), name
    assert "measured_view" not in ref.metrics


# -- weather ------------------------------------------------------------------------------
def test_weather_density_ratio_from_p_and_T_at_the_fan(nominal) -> None:
    """Fan thrust at a fixed speed scales with the ideal-gas density ratio (p f) T / (T + dT):
    oracle = the blade-element solution recomputed at that density."""
    pf, dt_k = 0.9, 15.0
    p = plant_of({"weather": {"p_amb_factor": pf, "T_amb_offset": dt_k}})
    T = nominal.params.ambient.T_amb
    ratio = pf * T / (T + dt_k)
    thin = load_plant_params(overrides={"fan": {"rho_air": nominal.params.fan.rho_air * ratio}})
    speed = float(nominal.fan.speed_grid[200])  # a grid speed: the map is the BEMT there
    t_oracle = DUCT_RATIO_COEFF * solve_bemt(thin, speed)[0]
    ss = p.steady_state(U_RUN[1])
    kt_ratio = ss.thrust / nominal.fan.thrust_at_speed(ss.fan_speed)
    assert kt_ratio == pytest.approx(ratio, rel=1e-12)
    p.reset(U_RUN[1])
    assert p.fan.thrust_at_speed(speed) * p._rho_f == pytest.approx(t_oracle, rel=1e-9)


def test_weather_on_the_engine_equals_the_same_air_given_statically(nominal) -> None:
    """Drifted intake = an engine built from parameters with that ambient state (p, T, and
    T_m moved with T): every constant and the hot path agree; the choked throttle flow goes
    with p / sqrt(T) and the delivery-ratio reference density with p / T (ideal gas)."""
    pf, dt_k = 0.887, -11.5
    base = nominal.params
    static = load_plant_params(overrides={
        "ambient": {"p_amb": base.ambient.p_amb * pf, "T_amb": base.ambient.T_amb + dt_k},
        "manifold": {"T_m": base.manifold.T_m + dt_k}})
    e_static, e_drift, e_nom = TwoStrokeMVEM(static), TwoStrokeMVEM(base), TwoStrokeMVEM(base)
    e_drift.set_drift(p_amb_factor=pf, T_amb_offset=dt_k)
    for attr in ("p_amb", "flow_coeff", "k_manifold", "k_port", "rho_amb_vd"):
        assert getattr(e_drift, attr) == pytest.approx(getattr(e_static, attr), rel=1e-13), attr
    for p_m, m_fd, w in ((40e3, 0.002, 300.0), (70e3, 0.004, 550.0)):
        assert e_drift.shaft_terms(p_m, m_fd, w) == pytest.approx(
            e_static.shaft_terms(p_m, m_fd, w), rel=1e-12)
    T = base.ambient.T_amb
    area = e_nom.throttle_area(30.0)
    choked = e_drift.throttle_flow(area, 20e3)[0] / e_nom.throttle_flow(area, 20e3)[0]
    assert choked == pytest.approx(pf / math.sqrt((T + dt_k) / T), rel=1e-12)
    assert e_drift.rho_amb_vd / e_nom.rho_amb_vd == pytest.approx(pf * T / (T + dt_k), rel=1e-12)


def test_thin_air_costs_thrust_and_needs_more_throttle(nominal) -> None:
    thin = plant_of({"weather": {"p_amb_factor": 0.9}})
    assert thin.steady_state(U_RUN[1]).thrust < nominal.steady_state(U_RUN[1]).thrust
    assert thin.operating_point(80 * KGF, 1.0)[0] > nominal.operating_point(80 * KGF, 1.0)[0]


# -- wear ---------------------------------------------------------------------------------
def test_wear_equals_the_worn_parameters_given_statically(nominal) -> None:
    f_eta, f_fr, f_del = 0.92, 1.2, 0.96
    b = nominal.params
    static = TwoStrokeMVEM(load_plant_params(overrides={
        "combustion": {"eta_max": b.combustion.eta_max * f_eta},
        "friction": {"fmep_0": b.friction.fmep_0 * f_fr, "fmep_2": b.friction.fmep_2 * f_fr},
        "scavenging": {"eta_del": b.scavenging.eta_del * f_del}}))
    worn = TwoStrokeMVEM(b)
    worn.set_drift(eta_factor=f_eta, friction_factor=f_fr, delivery_factor=f_del)
    for p_m, m_fd, w in ((40e3, 0.002, 300.0), (70e3, 0.004, 550.0), (95e3, 0.005, 700.0)):
        assert worn.shaft_terms(p_m, m_fd, w) == pytest.approx(
            static.shaft_terms(p_m, m_fd, w), rel=1e-12)
    p = plant_of({"wear": {"eta_factor": f_eta, "friction_factor": f_fr}})
    assert p.steady_state(U_RUN[1]).engine_speed < nominal.steady_state(U_RUN[1]).engine_speed


# -- actuators ----------------------------------------------------------------------------
def test_injector_and_throttle_errors_act_on_the_true_input(nominal) -> None:
    """The faulty actuator's equilibrium is the nominal plant's at the true input
    (gain x fuel + offset, TPS + offset); the output reports the command and the truth."""
    g, o, off = 0.93, -5e-5, 1.5
    p = plant_of({"actuator_error": {"injector_gain": g, "injector_offset": o,
                                     "throttle_offset": off}})
    for tps, fuel in U_RUN:
        got = p.steady_state((tps, fuel))
        want = nominal.steady_state((tps + off, g * fuel + o))
        assert (got.engine_speed, got.thrust, got.lambda_) == pytest.approx(
            (want.engine_speed, want.thrust, want.lambda_), rel=1e-12)
        assert got.fuel_flow == fuel and got.throttle == tps
        assert got.fuel_injected == pytest.approx(g * fuel + o, rel=1e-15)
        assert got.throttle_plate == tps + off
        # eq. (3) on the injected fuel
        assert got.lambda_ == pytest.approx(got.air_flow / (got.fuel_injected * 14.7), rel=1e-9)
    # the plant's inverse returns the command that makes the point
    u = p.operating_point(70 * KGF, 0.9)
    ss = p.steady_state(u)
    assert (ss.thrust, ss.lambda_) == pytest.approx((70 * KGF, 0.9), rel=1e-6)


def test_throttle_lag_time_constant_from_a_step_response(nominal) -> None:
    """TPS step 20 -> 40 %: the plate follows 40 - 20 exp(-t / tau) (a log-linear fit of the
    step response gives tau back); the engine behaves as the nominal plant driven by that
    plate path as its command (fine zero-order hold); long steps converge to fine ones."""
    tau, fuel, h = 0.2, 0.0030, 0.005
    p = plant_of({"actuator_error": {"throttle_tau": tau}})
    p.reset((20.0, fuel))
    q = DFLSPlant(nominal.params)  # the oracle: no drift code, the plate path as command
    q.reset((20.0, fuel))
    ts, plate = [], []
    for k in range(1, 101):
        out = p.step((40.0, fuel), h)
        ref = q.step((40.0 - 20.0 * math.exp(-(k - 0.5) * h / tau), fuel), h)
        ts.append(k * h)
        plate.append(out.throttle_plate)
        assert out.manifold_pressure == pytest.approx(ref.manifold_pressure, rel=2e-3), k
        assert out.engine_speed == pytest.approx(ref.engine_speed, rel=1e-4), k
    ts, plate = np.array(ts), np.array(plate)
    assert plate == pytest.approx(40.0 - 20.0 * np.exp(-ts / tau), rel=1e-12)
    slope = np.polyfit(ts, np.log(40.0 - plate), 1)[0]
    assert -1.0 / slope == pytest.approx(tau, rel=1e-9)
    assert out.fuel_flow == fuel and out.throttle == 40.0  # the ECU reports the command
    coarse = plant_of({"actuator_error": {"throttle_tau": tau}})
    coarse.reset((20.0, fuel))
    for _ in range(5):
        c = coarse.step((40.0, fuel), 0.1)
    assert c.manifold_pressure == pytest.approx(out.manifold_pressure, rel=2e-3)
    assert c.engine_speed == pytest.approx(out.engine_speed, rel=1e-3)


# -- sensors ------------------------------------------------------------------------------
def test_sensor_errors_change_only_the_reading(nominal) -> None:
    p = plant_of({"sensor_error": {"thrust_gain": 1.02, "thrust_bias": 19.6,
                                   "lambda_gain": 0.99, "lambda_bias": 0.02}})
    a = DFLSPlant(nominal.params)
    assert p.reset(U_RUN[0]) == a.reset(U_RUN[0])
    for u in U_RUN:
        assert p.step(u, 0.1) == a.step(u, 0.1)
    assert p.measure(800.0, 0.9) == (1.02 * 800.0 + 19.6, 0.99 * 0.9 + 0.02)


def test_dfls_sim_gives_the_controller_the_reading_and_scores_the_truth(ampc_parts) -> None:
    from dfls_ros.metrics import tracking_metrics
    from dfls_ros.sim import run_closed_loop

    cfg, model, fan = ampc_parts
    res = run_closed_loop("hover_hold", "ampc", duration=3.0, plant_params="force_meter_bias",
                          ampc_config=cfg, engine_model=model, fan=fan, noise=False)
    assert res.measured[:, 0] == pytest.approx(1.02 * res.output[:, 0] + 19.6133, rel=1e-12)
    assert np.array_equal(res.measured[:, 1], res.output[:, 1])
    truth = tracking_metrics(res.t, res.reference, res.output, res.inputs)
    seen = tracking_metrics(res.t, res.reference, res.measured, res.inputs)
    assert res.metrics["thrust_rel_err_pct"] == truth["thrust_rel_err_pct"]
    assert res.metrics["measured_view"]["thrust_rel_err_pct"] == seen["thrust_rel_err_pct"]
    # the controller closes on the reading, so the true thrust sits low
    assert res.metrics["thrust_rel_err_pct"]["max"] < 0.0


# -- schedules ----------------------------------------------------------------------------
def test_schedule_steps_and_ramps_at_the_right_time() -> None:
    ev = parse_schedule([{"param": "weather.p_amb_factor", "at": 2.0, "over": 4.0, "to": 0.9},
                         {"param": "weather.p_amb_factor", "at": 10.0, "to": 1.1},
                         {"param": "sensor_error.thrust_bias", "at": 1.0, "to": -5.0}], "t")
    s = DriftSchedule(DriftValues(p_amb_factor=0.95), ev)
    pa = [s.at(t).p_amb_factor for t in (-math.inf, 0.0, 2.0, 4.0, 6.0, 9.99, 10.0, 99.0)]
    assert pa == pytest.approx([0.95, 0.95, 0.95, 0.925, 0.9, 0.9, 1.1, 1.1], rel=1e-15)
    assert [s.at(t).thrust_bias for t in (0.999, 1.0)] == [0.0, -5.0]
    assert s.breakpoints() == [1.0, 2.0, 6.0, 10.0]


def test_plant_applies_a_scheduled_step_and_ramp(nominal) -> None:
    """Density x0.9 at 0.5 s (step), then back to x1.0 over 0.4 s from 1.0 s: the fan's
    thrust / nominal at the same speed follows exactly, sample by sample (dt 0.1 s)."""
    p = plant_of({"schedule": [
        {"param": "weather.p_amb_factor", "at": 0.5, "to": 0.9},
        {"param": "weather.p_amb_factor", "at": 1.0, "over": 0.4, "to": 1.0}]})
    p.reset(U_RUN[2])
    want = {0.1: 1.0, 0.4: 1.0, 0.5: 0.9, 0.9: 0.9, 1.0: 0.9, 1.1: 0.925, 1.2: 0.95, 1.3: 0.975,
            1.4: 1.0, 1.5: 1.0}
    for k in range(1, 16):
        out = p.step(U_RUN[2], 0.1)
        t = round(k * 0.1, 6)
        if t in want:
            ratio = out.thrust / nominal.fan.thrust_at_speed(out.fan_speed)
            assert ratio == pytest.approx(want[t], rel=1e-9), t


BAD = [
    ({"weathr": {"p_amb_factor": 0.9}}, "unknown plant parameter group 'weathr'"),
    ({"weather": {"p_factor": 0.9}}, "unknown plant parameter 'weather.p_factor'"),
    ({"weather": {"T_amb_offset": {"value": 5.0, "unit": "C"}}}, "T_amb_offset' is in 'K'"),
    ({"weather": {"T_amb_offset": [5.0]}}, "T_amb_offset' = \\[5.0\\] must be one number"),
    ({"weather": {"T_amb_offset": {"val": 5.0}}}, "T_amb_offset' as a mapping needs 'value'"),
    ({"actuator_error": {"injector_gain": 3.0}}, "injector_gain' = 3.0 is outside"),
    ({"schedule": {"param": "weather.p_amb_factor"}}, "'schedule' must be a list"),
    ({"schedule": [{"param": "fan.theta_tip", "at": 1, "to": 0.2}]},
     "schedule\\[0\\]: 'fan.theta_tip' cannot change during a run"),
    ({"schedule": [{"param": "weather.p_ambient", "at": 1, "to": 0.9}]},
     "unknown drift parameter 'weather.p_ambient'"),
    ({"schedule": [{"param": "weather.p_amb_factor", "at": 1, "to": 0.9, "ovr": 1}]},
     "schedule\\[0\\]: unknown key"),
    ({"schedule": [{"param": "weather.p_amb_factor", "to": 0.9}]}, "missing \\['at'\\]"),
    ({"schedule": [{"param": "weather.p_amb_factor", "at": -1, "to": 0.9}]}, "'at' = -1.0"),
    ({"schedule": [{"param": "weather.p_amb_factor", "at": 1, "over": "x", "to": 0.9}]},
     "'over' = 'x' is not a finite number"),
    ({"schedule": [{"param": "wear.eta_factor", "at": 1, "to": 0.1}]}, "'to' = 0.1 is outside"),
    ({"schedule": [{"param": "wear.eta_factor", "at": 1, "over": 2, "to": 0.9},
                   {"param": "wear.eta_factor", "at": 2, "to": 0.8}]},
     "schedule events of 'wear.eta_factor' overlap"),
    ({"description": ["a"]}, "'description' must be a text"),
]


@pytest.mark.parametrize("over,match", BAD)
def test_bad_scenario_files_name_the_file_and_the_key(tmp_path, over, match) -> None:
    import yaml

    path = tmp_path / "bad_scenario.yaml"
    path.write_text(yaml.safe_dump(over))
    with pytest.raises(ValueError, match=match) as err:
        load_plant_params(overrides=path)
    assert str(path) in str(err.value)


def test_dfls_sim_cli_names_the_bad_file(tmp_path, capsys) -> None:
    from dfls_ros.sim import main

    path = tmp_path / "typo.yaml"
    path.write_text("wear:\n  eta_factr: 0.9\n")
    assert main(["--plant-params", str(path), "--duration", "0.3"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "wear.eta_factr" in err
    assert main(["--plant-params", "no_such_scenario", "--duration", "0.3"]) == 2
    assert "thin_air" in capsys.readouterr().err  # the library is listed


# -- the scenario library -----------------------------------------------------------------
SCENARIOS = list_scenarios()


def test_library_has_the_scenarios_the_issue_asks_for() -> None:
    assert len(SCENARIOS) >= 10
    for needed in ("hot_day", "cold_day", "altitude_1000m", "pitch_down", "injector_lean",
                   "throttle_lag", "worn_engine", "force_meter_bias", "lambda_sensor_bias"):
        assert needed in SCENARIOS
    scheduled = [n for n in SCENARIOS if load_plant_params(
        overrides=resolve_scenario(n)).schedule]
    assert len(scheduled) >= 3
    from dfls_ros.sweep.spec import build_campaign

    runs = build_campaign({"scenarios": "library", "seeds": 1}).runs
    assert [r["scenario"] for r in runs] == ["nominal", *SCENARIOS]


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_loads_and_runs_a_short_dfls_sim(ampc_parts, nominal, name) -> None:
    from dfls_ros.sim import run_closed_loop

    params = load_plant_params(overrides=resolve_scenario(name))
    assert len(params.description) > 20
    sched = params.drift_schedule()
    changes_fan = params.fan.as_dict() != nominal.params.fan.as_dict()
    assert changes_fan or not sched.neutral  # it departs from the nominal plant
    if params.schedule:  # the schedule ends somewhere else than it starts
        assert sched.at(math.inf) != sched.at(-math.inf)
    cfg, model, fan = ampc_parts
    res = run_closed_loop("hover_hold", "ampc", duration=0.3, plant_params=name,
                          ampc_config=cfg, engine_model=model, fan=fan)
    assert np.all(np.isfinite(res.output)) and np.all(np.isfinite(res.inputs))
    assert ("measured_view" in res.metrics) == sched.has_sensor_error


def test_the_device_bench_reads_its_plant_file_as_overrides() -> None:
    """``bench_device --plant-params`` (what dfls-bench --bench device passes: a scenario or
    an override file) loaded the file as a full parameter file and refused every scenario;
    now the same overrides as engine_sim and dfls-sim, schedule included."""
    from dfls_ros.drivers.bench_device import _make_plant
    from dfls_ros.paths import config_dir

    for name in ("thin_air", "step_thin_air"):
        f = config_dir() / "scenarios" / f"{name}.yaml"
        plant = _make_plant(str(f), 0)
        assert plant.params.as_dict() == load_plant_params(overrides=f).as_dict()
        assert plant.params.schedule == load_plant_params(overrides=f).schedule
    assert _make_plant(None, 0).params.as_dict() == load_plant_params().as_dict()
