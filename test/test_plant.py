"""Physical plant: the oracles of issue 2 (energy balance, eq. 3, momentum limit, envelope)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dfls_ros.plant import DFLSPlant, load_plant_params
from dfls_ros.plant.engine import normalised_afr
from dfls_ros.units import KGF


@pytest.fixture(scope="module")
def plant() -> DFLSPlant:
    return DFLSPlant()


BOX = [(tps, fuel) for tps in (5.0, 20.0, 45.0, 90.0) for fuel in (0.0011, 0.0030, 0.0055)]
FLOODED = (5.0, 0.0055)  # idle throttle, full fuel: lambda ~0.07, too rich to run


@pytest.mark.parametrize("u", [u for u in BOX if u != FLOODED])
def test_energy_balance_at_equilibrium(plant: DFLSPlant, u) -> None:
    ss = plant.steady_state(u)
    assert ss.engine_speed > plant.params.crankshaft.omega_min * 1.001
    fan_power = plant.fan.power_at_speed(ss.fan_speed)
    assert ss.brake_power == pytest.approx(fan_power, rel=5e-3)


def test_flooded_corner_has_no_running_equilibrium(plant: DFLSPlant) -> None:
    """The one corner of the actuator box where the engine cannot run: it settles at the
    crankshaft's minimum speed with a mixture far too rich to burn."""
    ss = plant.steady_state(FLOODED)
    assert ss.engine_speed <= plant.params.crankshaft.omega_min * 1.001
    assert ss.lambda_ < 0.3 and ss.brake_power < 0.0


@pytest.mark.parametrize("u", BOX)
def test_lambda_is_eq3(plant: DFLSPlant, u) -> None:
    ss = plant.steady_state(u)
    # at equilibrium the delayed fuel equals the injected fuel
    assert ss.lambda_ == pytest.approx(
        normalised_afr(ss.air_flow, ss.fuel_flow, plant.params.fuel.L_th), rel=1e-9)


@pytest.mark.parametrize("fan_speed", [50.0, 150.0, 300.0, 450.0])
def test_thrust_below_ideal_momentum_limit(plant: DFLSPlant, fan_speed: float) -> None:
    f = plant.params.fan
    power = plant.fan.power_at_speed(fan_speed)
    disc = math.pi * f.R_tip**2
    # ideal ducted fan with exit/disc area ratio sigma: T = (4 sigma rho A P^2)^(1/3)
    ideal = (4.0 * f.area_ratio * f.rho_air * disc * power**2) ** (1.0 / 3.0)
    thrust = plant.fan.thrust_at_speed(fan_speed)
    assert 0.0 < thrust < ideal
    assert thrust > 0.6 * ideal  # and not absurdly inefficient (figure of merit)


def test_envelope_corners(plant: DFLSPlant) -> None:
    idle = plant.steady_state((5.0, 0.0011))
    top = plant.steady_state((90.0, 0.0055))
    assert 5.0 < idle.thrust / KGF < 12.0
    assert 135.0 < top.thrust / KGF < 165.0
    hover = max(plant.steady_state((tps, fuel)).thrust
                for tps in (40.0, 60.0) for fuel in (0.0035, 0.0045))
    assert hover / KGF > 100.0  # hover (80 kgf) reachable with margin
    lambdas = [plant.steady_state(u).lambda_ for u in BOX]
    assert min(lambdas) < 0.68 and max(lambdas) > 1.26
    # engine power and speed plausible for a ~48 kW aviation two-stroke
    assert 25e3 < top.brake_power < 55e3
    assert 500.0 < top.engine_speed < 750.0


@pytest.mark.parametrize("t_kgf, lam", [(10.0, 0.82), (80.0, 0.82), (80.0, 1.0), (120.0, 0.9)])
def test_paper_operating_points_are_feasible(plant: DFLSPlant, t_kgf: float, lam: float) -> None:
    """Take-off preparation needs 10 and 80 kgf at lambda 0.82 and 80 kgf at lambda 1."""
    tps, fuel = plant.operating_point(t_kgf * KGF, lam)
    assert 5.0 < tps < 80.0 and 0.0011 < fuel < 0.0055
    ss = plant.steady_state((tps, fuel))
    assert ss.thrust == pytest.approx(t_kgf * KGF, rel=1e-5)
    assert ss.lambda_ == pytest.approx(lam, rel=1e-5)


def test_operating_point_outside_box_raises(plant: DFLSPlant) -> None:
    with pytest.raises(ValueError, match="lambda"):
        plant.operating_point(150.0 * KGF, 1.2)


def test_step_response_settles(plant: DFLSPlant) -> None:
    plant.reset((10.0, 0.0012))
    final = plant.steady_state((30.0, 0.0033))
    start = plant.output().thrust
    t63 = None
    for k in range(1, 201):
        out = plant.step((30.0, 0.0033), 0.05)
        if t63 is None and out.thrust - start >= 0.632 * (final.thrust - start):
            t63 = k * 0.05
    assert out.thrust == pytest.approx(final.thrust, rel=2e-3)
    assert out.lambda_ == pytest.approx(final.lambda_, rel=2e-3)
    assert t63 is not None and 0.3 < t63 < 3.0  # documented in docs/plant.md


def test_reset_is_an_equilibrium(plant: DFLSPlant) -> None:
    start = plant.reset((40.0, 0.0035))
    out = plant.step((40.0, 0.0035), 1.0)
    assert out.thrust == pytest.approx(start.thrust, rel=1e-6)
    assert out.engine_speed == pytest.approx(start.engine_speed, rel=1e-6)


def _trajectory(h_max: float) -> np.ndarray:
    p = DFLSPlant(load_plant_params(overrides={"integration": {"h_max": h_max}}))
    p.reset((10.0, 0.0012))
    rng = np.random.default_rng(1)
    inputs = [(rng.uniform(5, 90), rng.uniform(0.0011, 0.0055)) for _ in range(15)]
    rows = []
    for k in range(300):
        o = p.step(inputs[k // 20], 0.1)
        rows.append((o.thrust, o.lambda_, o.engine_speed, o.engine_torque))
    return np.array(rows)


def test_integrator_converges() -> None:
    """Halving the internal step changes outputs by < 0.1 % of each signal's range."""
    h = load_plant_params().integration.h_max
    coarse, fine = _trajectory(h), _trajectory(h / 2.0)
    span = fine.max(axis=0) - fine.min(axis=0)
    assert np.all(np.max(np.abs(coarse - fine), axis=0) / span < 1e-3)


def test_deterministic() -> None:
    p = load_plant_params()
    assert np.array_equal(_trajectory(p.integration.h_max), _trajectory(p.integration.h_max))


def test_state_snapshot_round_trip(plant: DFLSPlant) -> None:
    plant.reset((30.0, 0.003))
    snap = plant.get_state()
    a = plant.step((50.0, 0.004), 0.1)
    plant.set_state(snap)
    b = plant.step((50.0, 0.004), 0.1)
    assert a == b


@pytest.mark.parametrize("u", [(math.nan, 0.002), (20.0, math.inf), (20.0,), "ab"])
def test_bad_input_raises(plant: DFLSPlant, u) -> None:
    with pytest.raises(ValueError):
        plant.step(u, 0.1)


def test_bad_dt_raises(plant: DFLSPlant) -> None:
    for dt in (0.0, -0.1, math.nan):
        with pytest.raises(ValueError, match="dt"):
            plant.step((20.0, 0.002), dt)


def test_out_of_range_input_is_clamped_and_reported(plant: DFLSPlant) -> None:
    plant.reset((20.0, 0.002))
    out = plant.step((120.0, 0.0001), 0.1)
    assert out.clamped and out.throttle == 90.0 and out.fuel_flow == 0.0011
    assert not plant.step((50.0, 0.003), 0.1).clamped


@pytest.mark.parametrize("over, match", [
    ({"fan": {"R_tip": math.nan}}, "fan.R_tip"),
    ({"fan": {"R_tipp": 0.5}}, "fan.R_tipp"),
    ({"engine": {"x": 1.0}}, "engine"),
    ({"fuel": {"L_th": -1.0}}, "fuel.L_th"),
    ({"fuel": {"H_u": "lots"}}, "fuel.H_u"),
])
def test_bad_parameters_raise(over, match) -> None:
    with pytest.raises(ValueError, match=match):
        load_plant_params(overrides=over)


def test_bad_parameter_file(tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("fan: [1, 2\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_plant_params(overrides=bad)
    with pytest.raises(ValueError, match="not found"):
        load_plant_params(overrides=tmp_path / "missing.yaml")


def test_hot_path_matches_documented_submodels(plant: DFLSPlant) -> None:
    """engine.shaft_terms (the fused fast path) equals the composition of the sub-models."""
    e = plant.engine
    rng = np.random.default_rng(3)
    for _ in range(50):
        p_m, fuel, w = rng.uniform(2e4, 1.01e5), rng.uniform(0.001, 0.006), rng.uniform(60, 800)
        m_as, lam, p_ind, p_fric = e.shaft_terms(p_m, fuel, w)
        assert m_as == pytest.approx(e.delivered_air(p_m, w), rel=1e-12)
        assert lam == pytest.approx(normalised_afr(m_as, fuel, e.l_th), rel=1e-12)
        dr = e.delivery_ratio(m_as, w)
        assert p_ind == pytest.approx(e.indicated_power(fuel, lam, w, dr), rel=1e-12, abs=1e-9)
        assert p_fric == pytest.approx(e.friction_power(w, p_m), rel=1e-12)
