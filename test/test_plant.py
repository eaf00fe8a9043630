"""Physical plant: the oracles of issue 2 (energy balance, eq. 3, momentum limit, envelope),
each checked against something the solver does not compute itself."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from dfls_ros.paths import config_file
from dfls_ros.plant import DFLSPlant, load_plant_params
from dfls_ros.plant.engine import normalised_afr
from dfls_ros.plant.fan import DuctedFan, solve_bemt
from dfls_ros.units import KGF


@pytest.fixture(scope="module")
def plant() -> DFLSPlant:
    return DFLSPlant()


BOX = [(tps, fuel) for tps in (5.0, 20.0, 45.0, 90.0) for fuel in (0.0011, 0.0030, 0.0055)]
FLOODED = (5.0, 0.0055)  # idle throttle, full fuel: lambda ~0.07, too rich to run


RUNNING = [u for u in BOX if u != FLOODED]


@pytest.mark.parametrize("u", RUNNING)
def test_equilibrium_obeys_momentum_power_bound(plant: DFLSPlant, u) -> None:
    """Energy balance from outside the solver: the engine's brake power at the equilibrium must
    pay at least the ideal (momentum-theory) power of the thrust the fan makes there, and not
    absurdly more. Ideal ducted fan (exit/disc area ratio sigma):
    P_ideal = sqrt(T^3 / (4 sigma rho A)); the figure of merit P_ideal / P is < 1."""
    ss = plant.steady_state(u)
    f = plant.params.fan
    assert ss.engine_speed > plant.params.crankshaft.omega_min * 1.001
    p_ideal = math.sqrt(ss.thrust**3 / (4.0 * f.area_ratio * f.rho_air * math.pi * f.R_tip**2))
    figure_of_merit = p_ideal / ss.brake_power
    assert 0.45 < figure_of_merit < 1.0, (u, figure_of_merit)


@pytest.mark.parametrize("u", RUNNING)
def test_equilibrium_is_a_rest_point_of_the_integrator(plant: DFLSPlant, u) -> None:
    """The root of the steady-state solver, integrated for 1 s with the integrator's own
    right-hand side (shaft ODE, manifold filling, fuel film and delay), does not move."""
    start = plant.reset(u)
    end = plant.step(u, 1.0)
    assert end.engine_speed == pytest.approx(start.engine_speed, rel=1e-6)
    assert end.manifold_pressure == pytest.approx(start.manifold_pressure, rel=1e-6)
    assert end.thrust == pytest.approx(start.thrust, rel=1e-6)
    assert end.lambda_ == pytest.approx(start.lambda_, rel=1e-6)


def test_flooded_corner_has_no_running_equilibrium(plant: DFLSPlant) -> None:
    """The one corner of the actuator box where the engine cannot run: it settles at the
    crankshaft's minimum speed with a mixture far too rich to burn."""
    ss = plant.steady_state(FLOODED)
    assert ss.engine_speed <= plant.params.crankshaft.omega_min * 1.001
    assert ss.lambda_ < 0.3 and ss.brake_power < 0.0


def test_eq3_at_a_hand_computed_operating_point(plant: DFLSPlant) -> None:
    """p_m = 60 kPa, omega = 400 rad/s, delayed fuel 2 g/s, config/plant.yaml values, by hand:
    rho_m = 60000 / (287.05 * 300) = 0.696743 kg/m^3; m_as = eta_del rho_m V_d omega / 2 pi
    = 0.82 * 0.696743 * 6.25e-4 * 400 / 2 pi = 0.0227325 kg/s; lambda = m_as / (L_th m_f)
    = 0.0227325 / (14.7 * 0.002) = 0.773213."""
    m_as, lam, _, _ = plant.engine.shaft_terms(60_000.0, 0.002, 400.0)
    assert m_as == pytest.approx(0.0227325, rel=1e-5)
    assert lam == pytest.approx(0.773213, rel=1e-5)
    assert normalised_afr(0.0227325, 0.002, 14.7) == pytest.approx(0.773213, rel=1e-5)


@pytest.mark.parametrize("u", BOX)
def test_lambda_at_equilibrium_is_eq3_from_the_states(plant: DFLSPlant, u) -> None:
    """At equilibrium the delayed fuel equals the injected fuel, so eq. (3) holds with the
    crankcase-pumping air flow written out from the parameters (not the engine's methods)."""
    ss = plant.steady_state(u)
    pp = plant.params
    rho_m = ss.manifold_pressure / (pp.ambient.R_air * pp.manifold.T_m)
    air = pp.scavenging.eta_del * rho_m * pp.scavenging.V_d * ss.engine_speed / (2 * math.pi)
    assert ss.lambda_ == pytest.approx(air / (pp.fuel.L_th * u[1]), rel=1e-9)


IDEAL_TWIST = {"chord_root": 0.08, "chord_tip": 0.08, "cd_0": 0.0, "k_cd": 0.0,
               "alpha_0": 0.0, "cl_max": 1000.0, "theta_tip": 0.03}


@pytest.mark.parametrize("fan_speed", [100.0, 300.0, 450.0])
def test_ideal_twist_rotor_matches_the_analytic_bemt_solution(fan_speed: float) -> None:
    """Constant chord, ideal twist, linear lift, no drag: blade element + momentum theory
    has the closed form (Leishman, eq. 3.63): uniform inflow ratio
    lambda = sigma a / 16 (sqrt(1 + 32 theta_tip / (sigma a)) - 1), sigma = B c / (pi R),
    T = 2 pi rho v_i^2 (R^2 - R_hub^2) with v_i = lambda Omega R, and the torque is induced
    power only, Q Omega = T v_i. Measured agreement 0.03 % (thrust) and 0.05 % (power): the
    solver's exact atan twist and inflow angle vs the closed form's small angles."""
    p = load_plant_params(overrides={"fan": IDEAL_TWIST})
    f = p.fan
    thrust, torque = solve_bemt(p, fan_speed)
    sigma = f.n_blades * f.chord_tip / (math.pi * f.R_tip)
    sa = sigma * f.cl_alpha
    inflow = sa / 16.0 * (math.sqrt(1.0 + 32.0 * f.theta_tip / sa) - 1.0)
    v_i = inflow * fan_speed * f.R_tip
    analytic = 2.0 * math.pi * f.rho_air * v_i**2 * (f.R_tip**2 - f.R_hub**2)
    assert thrust == pytest.approx(analytic, rel=2e-3)
    assert torque * fan_speed == pytest.approx(analytic * v_i, rel=2e-3)
    # the ducted fan applies eq. (7) to it
    fan = DuctedFan(p)
    assert fan.thrust_at_speed(fan_speed) == pytest.approx(
        1.26 * f.area_ratio ** (1 / 3) * analytic, rel=3e-3)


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


def test_full_parameter_file_must_have_every_key(tmp_path) -> None:
    """A full file (not overrides) with a key missing failed deep in the plant with an
    AttributeError (found by a config fuzz); an extra key was silently unused."""
    tree = yaml.safe_load(config_file("plant.yaml").read_text())
    full = tmp_path / "full.yaml"
    full.write_text(yaml.safe_dump(tree))
    assert load_plant_params(full).as_dict() == load_plant_params().as_dict()
    del tree["ambient"]["T_amb"]
    tree["fan"]["R_tipp"] = {"value": 0.5}
    full.write_text(yaml.safe_dump(tree))
    with pytest.raises(ValueError, match=r"missing ambient\.T_amb; unknown fan\.R_tipp"):
        load_plant_params(full)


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
