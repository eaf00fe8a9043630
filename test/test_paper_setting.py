"""The paper's setting (issue 13): PAPER_SETTING equals the paper's section-4 values, the
absorbed-power plant against an independent oracle, the OSQP time-limit counter, and a short
closed loop of the paper's controller on the paper's plant."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from dfls_ros.control.ampc import load_ampc_config
from dfls_ros.control.baselines import DEPARTURES, PAPER_SETTING, make_controller, variant_config
from dfls_ros.paths import config_file
from dfls_ros.plant import DFLSPlant, load_plant_params
from dfls_ros.plant.fan import DUCT_RATIO_COEFF, solve_bemt
from dfls_ros.units import KGF

# The paper, section 4.3: "N1 = 1, N2 = 8, Nc = 3, epsilon = 0.8, and xi = 0.5"; eq. (16) weighs
# both outputs and both input moves alike; "the throttle position is constrained between 5%
# and 90%, and the fuel injection rate is between 0.0011 and 0.0055 kg/s. The thrust of the
# DFLS is constrained between 0 and 150 kgf, and the normalized AFR is between 0.68 and 1.26";
# sampling interval 0.1 s (section 3.4).
PAPER = {"dt": 0.1, "n1": 1, "n2": 8, "nc": 3, "epsilon": 0.8, "xi": 0.5,
         "output_weights": (1.0, 1.0), "input_weights": (1.0, 1.0),
         "u_min": (5.0, 0.0011), "u_max": (90.0, 0.0055),
         "y_min": (0.0, 0.68), "y_max": (150.0 * KGF, 1.26)}


@pytest.fixture(scope="module")
def shipped():
    return load_ampc_config()


@pytest.fixture(scope="module")
def parts(shipped):
    """The controller's network and fan, loaded once (keyword arguments of the builders)."""
    from dfls_ros.models.rbf import RBFModel
    from dfls_ros.paths import config_dir
    from dfls_ros.plant.fan import cached_fan

    return {"engine_model": RBFModel.load(config_dir() / shipped.model_file),
            "fan": cached_fan(load_plant_params())}


@pytest.mark.parametrize("name", ["ampc-paper", "linear-mpc-paper"])
def test_paper_setting_is_the_papers(shipped, parts, name):
    # a config that departs from the paper everywhere eq. (16) has a knob: nothing may leak
    far = variant_config(shipped, {"mpc": {"nc": 7, "xi": 0.1, "epsilon": 2.0, "n2": 10,
                                           "input_weights": (1.0, 9.0),
                                           "output_weights": (3.0, 1.0),
                                           "thrust_error": "relative", "tail": "ramp",
                                           "reference": "preview"},
                                   "estimator": {"enabled": True}})
    x0, u0 = np.array([4.0, 190.0, 0.82]), np.array([8.0, 0.0012])
    ctl = make_controller(name, far, x0=x0, u0=u0, **parts)
    m = ctl.config.mpc
    for key, want in PAPER.items():
        got = getattr(m, key)
        assert np.allclose(np.asarray(got, float), np.asarray(want, float), rtol=1e-12), key
    assert m.thrust_error == "absolute" and m.tail == "hold" and tuple(m.move_steps) == ()
    assert m.reference == "hold"  # the reading of eq. (16)'s r(j) the paper's figures match
    assert ctl.config.output_map == "power" and ctl.config.speed_row == "network"
    assert not ctl.config.estimator.enabled and not ctl.config.adaptation.enabled
    assert ctl.qp.nv == PAPER["nc"] * 2 + 4  # the QP really has Nc = 3 moves


def test_departures_each_revert_one_knob_to_the_papers(shipped):
    assert len(DEPARTURES) == 8
    paper = variant_config(shipped, PAPER_SETTING)
    for label, ov in DEPARTURES.items():
        cfg = variant_config(shipped, ov)
        changed = [f for f in ("output_map", "speed_row") if getattr(cfg, f) != getattr(
            shipped, f)]
        changed += [f"mpc.{k}" for k in vars(cfg.mpc) if getattr(cfg.mpc, k) != getattr(
            shipped.mpc, k)]
        changed += [f"estimator.{k}" for k in vars(cfg.estimator)
                    if getattr(cfg.estimator, k) != getattr(shipped.estimator, k)]
        assert len(changed) == 1, (label, changed)  # the shipped setting departs there ...
        f = changed[0]
        obj_p, obj_c = (paper, cfg) if "." not in f else (
            getattr(paper, f.split(".")[0]), getattr(cfg, f.split(".")[0]))
        key = f.split(".")[-1]
        assert getattr(obj_c, key) == getattr(obj_p, key), label  # ... reverted to the paper


# ------------------------------------------------------------------------ absorbed power
@pytest.fixture(scope="module")
def plants():
    fs = DFLSPlant(load_plant_params())
    ap = DFLSPlant(load_plant_params(overrides=config_file("plant_paper.yaml")))
    return fs, ap


def _oracle_thrust(params, power: float) -> float:
    """Thrust of the fan absorbing ``power``: the blade-element solution itself (no maps),
    its speed found by bisection on the BET power Omega Q(Omega)."""
    def excess(w: float) -> float:
        return w * solve_bemt(params, w)[1] - power

    w = brentq(excess, 20.0, 600.0, xtol=1e-6)
    return DUCT_RATIO_COEFF * params.fan.area_ratio ** (1 / 3) * solve_bemt(params, w)[0]


def test_absorbed_power_thrust_against_an_independent_oracle(plants):
    fs, ap = plants
    assert fs.thrust_model == "fan_speed" and ap.thrust_model == "absorbed_power"
    ap.reset((10.0, 0.0015))
    fs.reset((10.0, 0.0015))
    outs = []
    for u in ((45.0, 0.0032), (45.0, 0.0032), (12.0, 0.0014)):  # accelerate, then cut
        o_ap, o_fs = ap.step(u, 0.1), fs.step(u, 0.1)
        # same shaft dynamics: the thrust relation does not act back on the engine
        assert o_ap.engine_speed == o_fs.engine_speed
        assert o_ap.engine_torque == o_fs.engine_torque
        outs.append((o_ap, o_fs))
    for o_ap, _ in outs:
        want = _oracle_thrust(ap.params, o_ap.engine_torque * o_ap.engine_speed)
        # measured: map interpolation vs the exact BET, < 0.05 %
        assert o_ap.thrust == pytest.approx(want, rel=2e-3)
    # accelerating: the engine's output exceeds the fan's absorption -> more thrust than at
    # the fan speed; decelerating (TPS cut): less
    assert outs[0][0].thrust > 1.5 * outs[0][1].thrust
    assert outs[2][0].thrust < outs[2][1].thrust


@pytest.mark.parametrize("u", [(5.0, 0.0011), (30.0, 0.0025), (70.0, 0.0045)])
def test_absorbed_power_equals_fan_speed_at_equilibrium(plants, u):
    fs, ap = plants
    a, b = ap.steady_state(u), fs.steady_state(u)
    assert a.engine_speed == b.engine_speed
    assert a.thrust == pytest.approx(b.thrust, rel=1e-6)


def test_thrust_model_validation(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("thrust_model: fan_power\n")
    with pytest.raises(ValueError, match="thrust_model.*fan_speed, absorbed_power"):
        load_plant_params(overrides=bad)
    assert load_plant_params().thrust_model == "fan_speed"
    assert load_plant_params(overrides={"thrust_model": "absorbed_power"}).thrust_model == \
        "absorbed_power"


# ------------------------------------------------------------------------ OSQP time limit
def test_time_limit_from_the_period_budget_and_its_counter(shipped, parts):
    from dfls_ros.sim import run_closed_loop

    # offline and in sim time no wall-clock limit (results must not depend on the host's
    # load); the controller node sets the budget in real time (solver_time_budget)
    assert shipped.mpc.time_limit == 0.0 and shipped.mpc.solver_time_limit == 0.0
    half = variant_config(shipped, {"mpc": {"time_budget": 0.5}})
    assert half.mpc.solver_time_limit == pytest.approx(0.5 * 0.1)  # inside the period
    with pytest.raises(ValueError, match="time_budget"):
        variant_config(shipped, {"mpc": {"time_budget": 1.5}})
    # a limit no solve can meet: every solve hits it, is refused and falls back
    tiny = variant_config(shipped, {"mpc": {"time_limit": 1e-9}})
    ctl = make_controller("ampc", tiny, **parts)
    r = run_closed_loop("takeoff_preparation", seed=0, duration=1.0, ampc_config=tiny,
                        controller_obj=ctl)
    assert ctl.qp.solves == 10 and ctl.qp.time_limit_hits == 10
    assert r.metrics["fallbacks"] == 10
    assert np.all(np.isfinite(r.inputs))
    # the shipped setting: no limit, so no hit whatever the load
    ctl = make_controller("ampc", shipped, **parts)
    run_closed_loop("takeoff_preparation", seed=0, duration=1.0, ampc_config=shipped,
                    controller_obj=ctl)
    assert ctl.qp.solves == 10 and ctl.qp.time_limit_hits == 0


# ------------------------------------------------------------------ paper's closed loop
def test_paper_controller_on_the_paper_plant_short(parts):
    """The paper's controller on the paper's plant through the start of the ramp (8 s, seed 0):
    no divergence, thrust and AFR inside the paper's ranges widened by 1 point; on our plant the
    same controller lags (the power C credits the fan with the shaft's acceleration)."""
    from dfls_ros.sim import run_closed_loop

    r = run_closed_loop("takeoff_preparation", "ampc-paper", seed=0, duration=8.0,
                        plant_params=config_file("plant_paper.yaml"), **parts)
    m = r.metrics
    assert not m["diverged"] and m["fallbacks"] == 0
    assert -4.5 < m["thrust_rel_err_pct"]["min"] and m["thrust_rel_err_pct"]["max"] < 2.0
    assert -3.1 < m["afr_rel_err_pct"]["min"] and m["afr_rel_err_pct"]["max"] < 3.2
    ours = run_closed_loop("takeoff_preparation", "ampc-paper", seed=0, duration=5.0, **parts)
    assert ours.metrics["thrust_rel_err_pct"]["min"] < -10.0
    assert math.isfinite(ours.metrics["thrust_rmse_kgf"])


def test_held_reference_sees_only_the_next_set_point(shipped, parts):
    """``reference: hold``: the controller acts on r(k+1) alone (a ramp's future changes
    nothing); ``preview`` (shipped) looks ahead (the same ramp moves the command)."""
    x0, u0 = np.array([4.0, 173.3, 0.82]), np.array([8.23, 0.001185])
    meas = {"engine_torque": 4.0, "engine_speed": 173.3, "lambda_": 0.82, "thrust": 10 * KGF}
    n2 = shipped.mpc.n2
    flat = np.tile([10.0 * KGF, 0.82], (n2, 1))
    ramp = flat.copy()
    ramp[1:, 0] += np.arange(1, n2) * 1.0 * KGF  # r(k+1) unchanged, then rising 1 kgf/sample

    def first_command(reference, preview):
        cfg = variant_config(shipped, {"mpc": {"reference": reference}})
        ctl = make_controller("ampc", cfg, x0=x0, u0=u0, **parts)
        ctl.reset(u0)
        c = ctl.step(meas, preview)
        return np.array([c.tps, c.fuel])

    held_flat, held_ramp = first_command("hold", flat), first_command("hold", ramp)
    np.testing.assert_allclose(held_ramp, held_flat, rtol=0, atol=1e-12)
    look_flat, look_ramp = first_command("preview", flat), first_command("preview", ramp)
    np.testing.assert_allclose(look_flat, held_flat, rtol=0, atol=1e-12)  # flat: the same
    assert look_ramp[0] > look_flat[0] + 0.1  # TPS % up for the coming ramp
    with pytest.raises(ValueError, match="reference must be"):
        variant_config(shipped, {"mpc": {"reference": "future"}})


def test_a_reset_controller_equals_a_fresh_one(shipped, parts):
    """AMPC.reset -> CondensedQP.reset forgets OSQP's own warm start too, so a controller reused
    over runs (the benchmarks do) gives a fresh one's commands. Measured: equal to ~1e-12 of the
    input range; with OSQP still warm from the previous run TPS differs by 0.03 % within 3 s."""
    from dfls_ros.sim import run_closed_loop

    def inputs(ctl, seed):
        return run_closed_loop("takeoff_preparation", seed=seed, duration=3.0,
                               ampc_config=shipped, controller_obj=ctl, **parts).inputs

    fresh = inputs(make_controller("ampc", shipped, **parts), 0)
    ctl = make_controller("ampc", shipped, **parts)
    inputs(ctl, 1)
    again = inputs(ctl, 0)
    np.testing.assert_allclose(again[:, 0], fresh[:, 0], rtol=0, atol=1e-8)  # TPS %
    np.testing.assert_allclose(again[:, 1], fresh[:, 1], rtol=0, atol=1e-13)  # kg/s
