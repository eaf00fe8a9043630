"""Online adaptation of the AMPC model (dfls_ros.control.adaptation): the RLS and its guards on
synthetic linear-in-parameters problems, the adaptive network on data of a drifted and of the
nominal engine (dead zone, monitor fallback, bounds), freezing in the AMPC, and a short closed
loop on a drifted plant."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dfls_ros.control.adaptation import AdaptationSettings, ModelAdaptation, RLSBlock
from dfls_ros.control.ampc import build_ampc, load_ampc_config
from dfls_ros.metrics import dumps_strict


# ----------------------------------------------------------------------------- RLS block
def _block(**kw) -> RLSBlock:
    args = dict(theta0=np.zeros(5), p0=1.0, forgetting=0.99, max_step=10.0, trace_max=5.0,
                trace_min=1e-3, total=None, r_noise=0.01 ** 2)
    args.update(kw)
    return RLSBlock(**args)


def test_rls_converges_on_linear_in_parameters_problem():
    rng = np.random.default_rng(3)
    true = np.array([0.5, -0.3, 0.2, 0.0, 0.8])
    b = _block()
    for _ in range(400):
        psi = rng.normal(size=5)
        y = true @ psi + 0.01 * rng.normal()
        assert b.update(psi, y - b.theta @ psi) == ""
    np.testing.assert_allclose(b.theta, true, atol=0.01)
    assert b.updates == 400
    assert b.trace < 0.1  # informed in every direction
    assert math.isclose(b.trace, float(np.trace(b.P)), rel_tol=1e-9)  # bookkept exactly


def test_rls_step_and_total_bounds():
    b = _block(max_step=0.05, total=0.2)
    psi = np.array([1.0, 0.0, 0.0, 0.0, 0.0])
    b.update(psi, 100.0)
    assert np.linalg.norm(b.theta - b.theta0) == pytest.approx(0.05, rel=1e-12)
    for _ in range(50):
        b.update(psi, 100.0)
    assert b.change_norm == pytest.approx(0.2, rel=1e-12)
    s = _block(theta0=np.ones(1), max_step=0.01, box=(0.9, 1.1), trace_max=1.0)
    for _ in range(100):
        s.update(np.array([1.0]), -5.0)
    assert float(s.theta[0]) == pytest.approx(0.9)


def test_rls_covariance_bounded_without_excitation():
    """The same regressor for ever (a steady hover with a real bias): forgetting inflates P in
    the unexcited directions; the trace stays at most trace_max and at least trace_min."""
    b = _block(forgetting=0.95, trace_max=2.0, trace_min=0.5)
    psi = np.array([1.0, 1.0, 0.0, 0.0, 0.0])
    traces = []
    for _ in range(2000):
        b.update(psi, 0.02)
        traces.append(b.trace)
    assert max(traces) <= 2.0 + 1e-12 and min(traces) >= 0.5 - 1e-12
    ev = np.linalg.eigvalsh(0.5 * (b.P + b.P.T))
    assert ev.min() > 0 and np.isfinite(ev).all()
    assert b.update(psi, float("nan")) == "non-finite sample"


def test_rls_sample_weight_cap():
    """max_weight: one update corrects at most that share of its a-priori error at psi (plain
    RLS with a wide prior corrects nearly all of it), and P shrinks by the same capped gain:
    the capped update is exactly plain RLS with the measurement noise inflated so that its
    gain is the cap (psi^T P psi falls to (1 - cap) of its value / lambda, not to ~0: a capped
    sample must not leave P overconfident). Scalar and vector forms."""
    lam = 0.99
    for psi in (np.array([1.0, 0.5, 0.0, 0.0, 0.0]), np.array([2.0])):
        kw = {"theta0": np.ones(1), "trace_max": 1.0} if psi.size == 1 else {}
        plain, capped = _block(**kw), _block(max_weight=0.1, **kw)
        s = float(psi @ plain.P @ psi)
        plain.update(psi, 1.0)
        capped.update(psi, 1.0)
        assert float(psi @ (plain.theta - plain.theta0)) > 0.99
        assert float(psi @ (capped.theta - capped.theta0)) == pytest.approx(0.1, rel=1e-9)
        assert float(psi @ plain.P @ psi) < 0.01 * s / lam
        assert float(psi @ capped.P @ psi) == pytest.approx(0.9 * s / lam, rel=1e-9)
        # the same as plain RLS with the noise r' that makes its gain 0.1: s / (lam r' + s)
        inflated = _block(r_noise=(s / 0.1 - s) / lam, **kw)
        inflated.update(psi, 1.0)
        np.testing.assert_allclose(capped.theta, inflated.theta, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(capped.P, inflated.P, rtol=1e-12, atol=1e-15)
        assert capped.trace == pytest.approx(float(np.trace(capped.P)), rel=1e-12)


# ----------------------------------------------------------------------------- network
@pytest.fixture(scope="module")
def parts():
    """The shipped network and the controller's fan (loaded once)."""
    from dfls_ros.models.rbf import RBFModel
    from dfls_ros.paths import config_dir
    from dfls_ros.plant import DuctedFan, load_plant_params

    cfg = load_ampc_config()
    return {"engine_model": RBFModel.load(config_dir() / cfg.model_file),
            "fan": DuctedFan(load_plant_params(config_dir() / cfg.plant_file))}


def _adaptive(parts, **kw):
    cfg = load_ampc_config()
    ad = dataclasses.replace(cfg.adaptation, enabled=True, **kw)
    return build_ampc(dataclasses.replace(cfg, adaptation=ad), **parts)


HOVER_U = np.array([36.3, 0.00296])


def _data(ad: ModelAdaptation, n: int, torque_gain: float, seed: int, u=HOVER_U,
          noise: float = 1.0):
    """Feed n samples of an engine whose torque is ``torque_gain`` x the offline network's
    (speed from the shaft equation with the nominal fan load), held at u from its settled
    state, measured with the configured sensor noise x ``noise``."""
    from dfls_ros.control.lpv import ShaftRow

    rng = np.random.default_rng(seed)
    s, k = ad.s, ad.shaft._k
    x = np.array([30.0, 510.0, 1.0])
    for i in range(n + 200):
        p = ad.offline.predict(np.array([u[0], u[1], x[1], x[2]]))
        q = p[0] * torque_gain
        x = np.array([q, x[1] + k * (q - ShaftRow.load_torque(ad.shaft, x[1])), p[2]])
        if i < 200:
            continue                                     # settle first
        meas = x + noise * rng.normal(0, [s.noise_of("torque"), s.noise_of("speed"),
                                          s.noise_of("lambda")])
        t = ad.output.inner.output_and_grad(meas)[0][0]
        ad.observe(meas, np.array([t, meas[2]]), u)


def test_steady_hover_on_the_trained_engine_does_not_adapt(parts):
    """Data of the offline model itself plus sensor noise: the dead zone keeps the weights
    (no wind-up, no drift) and P within its bounds over 5 simulated minutes."""
    ad = _adaptive(parts).adaptation
    _data(ad, 3000, 1.0, seed=1)
    for name, p in ad.parts.items():
        assert p.block.updates <= 30, (name, p.block.updates)   # <= 1 % of the samples
        assert p.block.change_norm < 0.1 * (p.block.total or 1.0), name
        assert p.block.trace <= p.block.trace_max + 1e-12
    assert ad.parts["torque"].dead_zone_steps > 2900


def test_biased_engine_is_learnt(parts):
    ad = _adaptive(parts).adaptation
    tq = ad.parts["torque"]
    _data(ad, 100, 0.9, seed=2)
    assert tq.block.updates > 10
    assert tq.err_adapted < 0.3 * tq.err_offline          # the adapted one predicts better
    assert ad.parts["lambda"].block.change_norm < 0.01    # lambda was right: left alone
    assert tq.fallbacks == 0
    assert not np.array_equal(ad.model.weights[0], ad.offline.weights[0])
    np.testing.assert_array_equal(ad.model.weights[1], ad.offline.weights[1])  # speed row


def test_adapted_rows_written_in_place_match_a_full_precompute(parts):
    """The adapted rows go into the model with their fast-path constants (no copy, no
    _precompute per period): the same constants and predictions as a full _precompute of the
    same weights; the offline network is untouched."""
    import copy

    ad = _adaptive(parts).adaptation
    w_off = ad.offline.weights.copy()
    _data(ad, 100, 0.9, seed=2)
    assert ad.parts["torque"].block.updates > 10
    ref = copy.copy(ad.model)
    ref.weights, ref.bias, ref.linear = (ad.model.weights.copy(), ad.model.bias.copy(),
                                         ad.model.linear.copy())
    ref._precompute()
    for name in ("_lw_p", "_jac_p", "_lin_p", "_bias_p"):
        np.testing.assert_allclose(getattr(ad.model, name), getattr(ref, name), rtol=1e-13,
                                   atol=1e-13, err_msg=name)
    h = np.array([36.3, 0.00296, 510.0, 1.0])
    for a, b in zip(ad.model.predict_and_jacobian(h), ref.predict_and_jacobian(h), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(ad.offline.weights, w_off)
    ad.reset()                                   # back to the offline constants
    np.testing.assert_allclose(ad.model._bias_p, ad.offline._bias_p, rtol=1e-13)


def test_dead_zone_filter_starts_from_zero(parts):
    """One sample with a 3-sigma error does not pass the dead zone (sized for the filtered
    noise, 1.25 sigma at 4 stds); a persistent one does within a few samples."""
    tq = _adaptive(parts).adaptation.parts["torque"]
    psi = np.full(tq.block.p, 0.2)
    e = 3.0 * tq.noise
    tq.step(psi, e, e)
    assert tq.last == "idle: dead zone" and tq.block.updates == 0
    for _ in range(4):
        tq.step(psi, e, e)
    assert tq.block.updates > 0


def test_model_residual_widens_the_lambda_dead_zone(parts):
    """model_residual.lambda (the network's validation error, 0.0067) is added to the lambda
    row's dead zone: a sustained 0.005 lambda error (3.4 sensor stds, the network's own
    transient residual) is not learnt; 0.012 is."""
    for err, learnt in ((0.005, False), (0.012, True)):
        lam = _adaptive(parts).adaptation.parts["lambda"]
        e = err / _adaptive(parts).adaptation._oi[2]         # normalised units
        psi = np.array([0.5, 1.0])
        for _ in range(30):
            lam.step(psi, e, e)
        assert (lam.block.updates > 0) is learnt, (err, lam.last)


def test_fan_gain_sample_weight_scales_with_the_thrust(parts):
    """fan_resolution: a force-meter sample at idle (10 kgf, noise 3.7 % of it) corrects
    0.004 / 0.037 ~ 11 % of its error, one at 80 kgf (0.47 %) 85 %; with
    fan_resolution 0 both get max_sample_weight."""
    share = {}
    for res in (0.004, 0.0):
        for kgf in (10.0, 80.0):
            ad = _adaptive(parts, fan_max_step=1.0, fan_resolution=res).adaptation
            th = ad.parts["thrust"]
            psi = kgf * 9.80665 / ad._t_scale
            e = 10.0 * th.noise                      # passes the dead zone at once
            th.step(np.array([psi]), e, e)
            share[res, kgf] = psi * (float(th.block.theta[0]) - 1.0) / e
    rho = {k: 3.68 / (k * 9.80665) for k in (10.0, 80.0)}
    assert share[0.004, 10.0] == pytest.approx(0.004 / rho[10.0], rel=1e-3)   # 0.107
    assert share[0.004, 80.0] == pytest.approx(0.004 / rho[80.0], rel=1e-3)   # 0.853
    assert share[0.0, 10.0] == pytest.approx(0.1) and share[0.0, 80.0] == pytest.approx(0.1)


def test_monitor_falls_back_to_offline(parts):
    """A bad adapted torque row (set by hand, learning too slow to repair it) on data of the
    offline engine: the monitor sees it predict worse and falls back to the offline weights,
    then holds them."""
    ad = _adaptive(parts, max_step=1e-5).adaptation
    tq = ad.parts["torque"]
    tq.block.theta = tq.block.theta0 + 0.3 / math.sqrt(tq.block.p)
    ad._apply()
    _data(ad, 25, 1.0, seed=3)
    assert tq.fallbacks == 1, tq.last
    assert tq.block.change_norm == 0.0
    assert tq.last == "frozen: monitor fallback hold"
    np.testing.assert_array_equal(ad.model.weights[0], ad.offline.weights[0])
    d = ad.diagnostics()
    assert d["adapt_torque_fallbacks"] == 1
    dumps_strict(d)  # strict JSON (None for a missing value)


def test_outside_training_range_freezes(parts):
    ad = _adaptive(parts).adaptation
    _data(ad, 30, 0.9, seed=4, u=np.array([120.0, 0.02]))   # far outside the trained box
    assert ad.frozen_reason == "outside the training range"
    assert ad.parts["torque"].block.updates == 0


@pytest.mark.parametrize("defer", [True, False])
def test_ampc_freezes_adaptation_on_invalid_input_and_fallback(parts, defer):
    """Frozen on an invalid measurement, after a fallback and in one; no pair across a gap.
    Deferred (learn_after_command, the node's learn() after each command) or not: the same
    sequence, except that a period ending in a fallback learns nothing when deferred."""
    ctl = _adaptive(parts, learn_after_command=defer)
    ad = ctl.adaptation
    meas = {"engine_torque": 30.0, "engine_speed": 510.0, "lambda_": 1.0, "thrust": 780.0}
    ref = np.tile([784.5, 1.0], (8, 1))

    def step(m):
        cmd = ctl.step(m, ref)
        ctl.learn()
        return cmd

    ctl.reset(HOVER_U)
    step(meas)
    assert ad.counts["samples"] == 1
    cmd = step({**meas, "engine_speed": float("nan")})
    assert cmd.fallback and ad.frozen_reason == "invalid measurement"
    step(meas)
    assert ad.frozen_reason == "after a controller fallback"
    ctl.qp.inject_failures(1)
    cmd = step(meas)
    assert cmd.fallback and ad.frozen_reason == "controller fallback"
    assert ad.counts["samples"] == (1 if defer else 2) and ad.counts["frozen"] == 3
    step(meas)
    assert ad.frozen_reason == "after a controller fallback"
    step(meas)
    assert ad.frozen_reason == "no previous sample"      # a pair needs two clean periods
    step(meas)
    assert ad.frozen_reason == ""


def test_deferred_learning_runs_after_the_command(parts):
    """learn_after_command: step() returns before the sample is learnt by the network rows
    and the load gain (learn() does it; the thrust gain's float update stays on the path);
    a step without learn() before it learns the pending sample first, so calling learn()
    after each command or not gives the same loop, to the bit (same process)."""
    from dfls_ros.sim import run_closed_loop

    ctl = _adaptive(parts)
    ctl.reset(HOVER_U)
    meas = {"engine_torque": 30.0, "engine_speed": 510.0, "lambda_": 1.0, "thrust": 780.0}
    ctl.step(meas, np.tile([784.5, 1.0], (8, 1)))
    assert ctl.adaptation.counts["samples"] == 0
    assert ctl.adaptation.parts["thrust"].last != "starting"      # judged on the path
    assert ctl.adaptation.parts["torque"].last == "starting"
    ctl.learn()
    assert ctl.adaptation.counts["samples"] == 1 and ctl.learn_cpu_s > 0.0

    class LearnAfter:                      # the node's order: step, publish, learn
        def __init__(self, c):
            self.c, self.stats = c, c.stats

        def reset(self, u0=None):
            self.c.reset(u0)

        def set_reading_noise(self, torque, speed):
            self.c.set_reading_noise(torque, speed)

        def step(self, m, p):
            cmd = self.c.step(m, p)
            self.c.learn()
            return cmd

    out = []
    for wrap in (False, True):
        c = _adaptive(parts)
        res = run_closed_loop("takeoff_preparation", "ampc", 1, 3.0, "thin_air", c.config,
                              controller_obj=LearnAfter(c) if wrap else c)
        out.append((res.inputs, c.adaptation.counts["samples"]))
    np.testing.assert_array_equal(out[0][0], out[1][0])
    assert out[0][1] == out[1][1] - 1 > 20     # the last sample is pending without learn()


def test_settings_validation():
    with pytest.raises(ValueError, match="unknown adaptation settings"):
        AdaptationSettings.from_dict({"forgeting": 0.99})
    with pytest.raises(ValueError, match="forgetting"):
        AdaptationSettings.from_dict({"forgetting": 1.5})
    with pytest.raises(ValueError, match="row_terms"):
        AdaptationSettings.from_dict({"row_terms": {"torque": "all"}})
    with pytest.raises(ValueError, match="noise"):
        AdaptationSettings.from_dict({"noise": {"torque": -1.0}})
    with pytest.raises(ValueError, match="model_residual"):
        AdaptationSettings.from_dict({"model_residual": {"speed": 1.0}})
    with pytest.raises(ValueError, match="max_sample_weight"):
        AdaptationSettings.from_dict({"max_sample_weight": 1.5})
    cfg = load_ampc_config()
    assert cfg.adaptation.enabled is False   # shipped: off (the paper's mode, today's AMPC)


def test_ampc_adaptive_controller_name(parts):
    from dfls_ros.control.baselines import CONTROLLERS, make_controller

    assert "ampc-adaptive" in CONTROLLERS
    assert make_controller("ampc-adaptive", **parts).adaptation is not None
    assert make_controller("ampc", **parts).adaptation is None


# ----------------------------------------------------------------------------- closed loop
@pytest.fixture(scope="module")
def thin_air_runs(parts):
    """A drifted plant (air 10 % thinner), 12 s of the take-off profile, seed 0: the shipped
    AMPC (estimator) and the adaptive one (estimator + adaptation)."""
    from dfls_ros.sim import run_closed_loop

    out = {}
    for name, on in (("estimator", False), ("both", True)):
        cfg = load_ampc_config()
        cfg = dataclasses.replace(cfg, adaptation=dataclasses.replace(cfg.adaptation,
                                                                       enabled=on))
        ctl = build_ampc(cfg, **parts)
        res = run_closed_loop("takeoff_preparation", "ampc", 0, 12.0, "thin_air", cfg,
                              controller_obj=ctl)
        out[name] = (res, ctl)
    return out


def test_nominal_idle_exit_no_noise_learning(parts):
    """Nominal plant, seed 7: its force-meter noise at idle moved the thrust gain by 2 % in one
    sample before the sample-weight cap, the SNR-scaled fan weight and the zero-started
    dead-zone filter (+2.4 % at the idle exit, t = 2.1 s, against +1.69 % without adaptation).
    Now the gain stays within 0.5 % of 1 and the idle exit is no worse than the AMPC without
    adaptation on the same noise (measured: equal, +1.69 %)."""
    from dfls_ros.sim import run_closed_loop

    worst, gains = {}, []
    for on in (False, True):
        ctl = _adaptive(parts) if on else build_ampc(load_ampc_config(), **parts)
        if on:
            orig = ctl.step

            def step(m, p, _o=orig, _c=ctl):
                cmd = _o(m, p)
                gains.append(_c.adaptation.output.gain)
                return cmd

            ctl.step = step
        res = run_closed_loop("takeoff_preparation", "ampc", 7, 4.0, None, ctl.config,
                              controller_obj=ctl)
        e = 100.0 * (res.output[:, 0] - res.reference[:, 0]) / res.reference[:, 0]
        worst[on] = float(np.abs(e[res.t >= 2.0]).max())
    assert max(abs(g - 1.0) for g in gains) < 0.005
    assert worst[True] <= worst[False] + 0.1, worst


def test_drifted_plant_adaptation_tracks_better(thin_air_runs):
    est, _ = thin_air_runs["estimator"]
    both, ctl = thin_air_runs["both"]
    worst = {k: max(abs(v) for v in r.metrics["thrust_rel_err_pct"].values())
             for k, r in (("estimator", est), ("both", both))}
    # measured: estimator only -5.5 %, adaptive -1.2 % (seed 0)
    assert worst["estimator"] > 4.0
    assert worst["both"] < 2.0
    assert not both.metrics["diverged"] and both.metrics["fallbacks"] == 0
    d = ctl.adaptation.diagnostics()
    # the fan is in 10 % thinner air: the thrust gain learnt ~0.9
    assert 0.85 < d["adapt_thrust_gain"] < 0.95
    assert all(d[f"adapt_{p}_fallbacks"] == 0 for p in ("torque", "lambda", "thrust", "load"))


# ----------------------------------------------------------------------------- rest start
def _rest_sample(ad: ModelAdaptation, gain: float, n: float = 188.0) -> np.ndarray:
    """A measured state at rest on a fan whose load is ``gain`` x the controller's."""
    from dfls_ros.control.lpv import ShaftRow

    return np.array([gain * ShaftRow.load_torque(ad.shaft, n), n, 0.82])


def test_rest_start_takes_both_fan_gains_from_the_equilibrium(parts):
    """rest_start: at the first sample (rest) Q / modelled load = the load gain, and for an
    air-density drift the thrust gain; weighted by the readings' precision (exact readings:
    all of it; the ROS engine_sim's 0.2 N.m at a 3.9 N.m idle: 0.004 / 5.1 % ~ 8 %), each
    period's move bounded by fan_max_step, handed over to the estimator (delta_thrust);
    from the second sample on (it confirms the rest point)."""
    gains = {}
    for readings in ({"torque": 0.0, "speed": 0.0}, None):
        ad = _adaptive(parts, rest_noise=readings).adaptation
        x = _rest_sample(ad, 0.9)
        y = np.array([0.9 * ad._thrust_nominal(x), 0.82])
        track = []
        for _ in range(8):
            g0 = ad.output.gain
            ad.observe_thrust(x, y)
            assert abs(ad.output.gain - g0) <= ad.s.fan_max_step + 1e-12
            assert ad.delta_thrust == pytest.approx((ad.output.gain - g0)
                                                    * ad._thrust_nominal(x))
            ad.learn()
            track.append((ad.output.gain, ad.shaft.gain))
        gains[readings is None] = track
        assert ad.rest_ratio == pytest.approx(0.9, rel=1e-12)
        d = ad.diagnostics()
        assert d["adapt_rest_ratio"] == pytest.approx(0.9) and "adapt_rest_weight" in d
    exact, noisy = gains[False], gains[True]
    assert exact[0] == (1.0, 1.0)                         # the second sample confirms,
    assert exact[1] == pytest.approx((0.98, 0.98))        # then 0.02 per period ...
    assert exact[-1] == pytest.approx((0.9, 0.9), abs=1e-9)   # ... to the rest ratio
    q = _rest_sample(_adaptive(parts).adaptation, 0.9)[0]
    w = 0.004 / math.hypot(0.2 / q, 2 * 0.5 / 188.0)
    assert w < 0.1
    # both gains at 1 + w (0.9 - 1) after the second period (then the force meter goes on)
    assert noisy[1] == pytest.approx((1.0 - 0.1 * w, 1.0 - 0.1 * w), abs=1e-12)


def test_rest_start_only_at_the_first_sample_after_a_reset(parts):
    """Not after a freeze (safe state, invalid input: the next sample is no rest point), not
    after a restart keeping the model (forget_sample), not with rest_start off, and not for a
    ratio outside the fan box (no rest, or a drift the box does not allow)."""
    exact = {"torque": 0.0, "speed": 0.0}
    cases = {"freeze": lambda a: a.freeze("safe state"), "forget": lambda a: a.forget_sample(),
             "off": None, "outside": None}
    for name, before in cases.items():
        ad = _adaptive(parts, rest_noise=exact, rest_start=name != "off").adaptation
        if before is not None:
            before(ad)
        x = _rest_sample(ad, 0.6 if name == "outside" else 0.9)
        t = ad._thrust_nominal(x)
        ad.observe_thrust(x, np.array([t, 0.82]))   # the force meter agrees with the model
        ad.learn()
        assert ad.output.gain == 1.0 and ad.shaft.gain == 1.0, name
        assert math.isnan(ad.rest_ratio), name


def test_rest_start_closes_the_start_up_gap_at_altitude(parts):
    """altitude_2000m (air density x0.836), seed 6, the take-off profile's first 3.5 s, dfls-sim's
    exact torque and speed readings: without the rest start the thrust gain stops in the
    force meter's dead zone at idle (0.861 at t = 2 s) and the ramp's first second misses
    -3.1 %; with it the gain is the plant's from t ~ 0.8 s (measured: 0.836, -1.4 %)."""
    from dfls_ros.sim import run_closed_loop

    worst, gain = {}, {}
    for on in (False, True):
        ctl = _adaptive(parts, rest_start=on, rest_noise={"torque": 0.0, "speed": 0.0})
        res = run_closed_loop("takeoff_preparation", "ampc", 6, 3.5, "altitude_2000m",
                              ctl.config, controller_obj=ctl)
        e = 100.0 * (res.output[:, 0] - res.reference[:, 0]) / res.reference[:, 0]
        worst[on] = float(np.abs(e[res.t >= 2.0]).max())
        gain[on] = ctl.adaptation.output.gain
        assert not res.metrics["diverged"] and res.metrics["fallbacks"] == 0
    assert worst[False] > 2.5 and worst[True] < 2.0, worst
    assert gain[True] == pytest.approx(0.836, abs=0.005), gain


def test_rest_thrust_std_keeps_the_thrust_gain_nearer_its_prior(parts):
    """rest_thrust_std (the part of a drift that is no air density, e.g. a blade set): the
    thrust gain's rest weight is fan_resolution / hypot(readings, rest_thrust_std); the load
    gain's stays that of the readings (exact: 1)."""
    ad = _adaptive(parts, rest_noise={"torque": 0.0, "speed": 0.0},
                   rest_thrust_std=0.02).adaptation
    x = _rest_sample(ad, 0.99)
    for _ in range(2):                       # the second sample confirms the rest point
        ad.observe_thrust(x, np.array([ad._thrust_nominal(x), 0.82]))
    assert ad.shaft.gain == pytest.approx(0.99, abs=1e-12)
    assert ad.output.gain == pytest.approx(1.0 - 0.01 * 0.004 / 0.02, abs=1e-12)


def test_rest_start_dropped_when_the_force_meter_disagrees(parts):
    """A first sample that was no rest point (torque 20 % above the load: the shaft
    accelerating), exact readings, at 80 kgf: the thrust gain's rest target (1.2) is checked
    against the force meter through the gain's dead zone and dropped at once (the meter reads
    the offline fan's thrust), so the gain stays where the force meter has it; the load gain
    keeps its own guards (the monitor)."""
    from dfls_ros.control.lpv import ShaftRow

    ad = _adaptive(parts, rest_noise={"torque": 0.0, "speed": 0.0}).adaptation
    n = 490.0
    x = np.array([ShaftRow.load_torque(ad.shaft, n), n, 1.0])
    t = ad._thrust_nominal(x)
    rng = np.random.default_rng(1)
    ad.observe_thrust(np.array([1.2 * x[0], n, 1.0]), np.array([t, 1.0]))
    gains = [ad.output.gain]
    for _ in range(20):
        ad.observe_thrust(x, np.array([t + 3.68 * rng.standard_normal(), 1.0]))
        gains.append(ad.output.gain)
    assert ad.rest_ratio == pytest.approx(1.2) and ad.rest_dropped
    assert ad.diagnostics()["adapt_rest_dropped"] is True
    assert max(abs(g - 1.0) for g in gains) < 0.01, gains


def _off_rest_start(ad: ModelAdaptation, seed: int, first: float = 1.2, n: float = 490.0,
                    periods: int = 50, spool: bool = False) -> list[float]:
    """The controller starts on a bench that is not at rest, at 80 kgf on the offline fan
    (gain 1), with the configured readings' noise (``ad``'s rest noise): the first sample's
    torque is ``first`` x the fan's load. ``spool``: the bench spools down (the torque stays
    there, the shaft follows the shaft equation); else the first torque was a spike and the
    plant sits at its equilibrium after it. The AMPC's order per period (thrust on the path,
    the rest deferred). Returns the load gain after each period."""
    from dfls_ros.control.lpv import ShaftRow

    rng = np.random.default_rng(seed)
    sq, sn = ad.reading_noise["torque"], ad.reading_noise["speed"]
    k = ad.shaft._k
    q_first = first * ShaftRow.load_torque(ad.shaft, n)
    u = np.array([36.3, 0.00296])
    gains = []
    for i in range(periods):
        if i and spool:
            n += k * (q_first - ShaftRow.load_torque(ad.shaft, n))
        q = q_first if i == 0 or spool else ShaftRow.load_torque(ad.shaft, n)
        t = ad._thrust_nominal(np.array([q, n, 1.0]))
        ad.note_reference(np.array([t * (1 + 0.002 * i), 1.0]))   # a restart mid-profile
        x = np.array([q + sq * rng.standard_normal(), n + sn * rng.standard_normal(), 1.0])
        y = np.array([t + 3.68 * rng.standard_normal(), 1.0])
        ad.observe_thrust(x, y)
        ad.defer(x, y, u)
        ad.learn()
        gains.append(ad.shaft.gain)
    return gains


def test_rest_start_rejected_when_the_second_sample_is_no_rest(parts):
    """A bench spooling down (torque 20 % below the fan's load at 80 kgf): at rest the speed
    would move by the torque's change only; it falls with the torque held, so the second
    sample rejects the first as a rest point (exact readings and the ROS engine_sim's: its
    threshold there is 0.02 + 4 x 4.2 %) and no target is set: both gains stay at the
    offline fan's (1) within the learning's noise."""
    for readings in ({"torque": 0.0, "speed": 0.0}, None):
        ad = _adaptive(parts, rest_noise=readings).adaptation
        gains = _off_rest_start(ad, 4, first=0.8, spool=True, periods=3)
        d = ad.diagnostics()
        assert d["adapt_rest_rejected"] is True, readings
        assert not ad._rest_target, readings
        assert max(abs(g - 1.0) for g in gains) < 0.005, (readings, gains)
        assert abs(ad.output.gain - 1.0) < 0.01, readings
    ok = _adaptive(parts, rest_noise={"torque": 0.0, "speed": 0.0}).adaptation
    x = _rest_sample(ok, 0.9, 490.0)
    for _ in range(2):                                   # a true rest point stands
        ok.observe_thrust(x, np.array([0.9 * ok._thrust_nominal(x), 1.0]))
    assert not ok.rest_rejected and ok.rest_residual == 0.0 and ok._rest_target


def test_load_rest_target_checked_by_the_shaft_equation(parts):
    """A first sample that was a torque spike (1.2 x the load at 80 kgf), then the plant at
    its equilibrium on the offline fan: the second sample cannot tell (the torque's path in
    the period is unmeasured), so the load gain's rest target (1.2 exact, 1.137 with the
    engine_sim's noise) is checked against the shaft equation through the load gain's dead
    zone, dropped within a few periods and its moves undone: the gain stays within 6 % and is
    back at 1 (was: 1.137 within 10 periods, exact readings 1.2 for good)."""
    for readings, seed in (({"torque": 0.0, "speed": 0.0}, 0), (None, 0), (None, 1)):
        ad = _adaptive(parts, rest_noise=readings).adaptation
        gains = _off_rest_start(ad, seed)
        assert ad.rest_load_dropped and ad.diagnostics()["adapt_rest_load_dropped"], readings
        assert max(gains) < 1.061, (readings, gains[:12])
        assert abs(gains[-1] - 1.0) < 0.005, (readings, gains[-5:])
        assert not ad.rest_rejected


def test_a_dropped_rest_target_stays_dropped_through_the_idle_window(parts):
    """A blade set at idle (load 0.893; the force meter reads thrust 0.80 of the offline
    fan's, no density drift): the force meter drops the thrust gain's rest target at once;
    the idle window's close must not set it again, so the thrust gain's trajectory is the
    one without a window (bit for bit, same process: it then learns from the force meter
    alone)."""
    from dfls_ros.control.lpv import ShaftRow

    def run(window_s: float) -> list[float]:
        ad = _adaptive(parts, rest_window_s=window_s).adaptation
        rng = np.random.default_rng(2)
        n, gl = 180.0, 0.893
        q = gl * ShaftRow.load_torque(ad.shaft, n)
        tn = ad._thrust_nominal(np.array([q, n, 0.82]))
        k = ad.shaft._k
        out = []
        for i in range(30):
            ad.note_reference(np.array([98.0665 * (1.0 if i < 20 else 1.2), 0.82]))
            qq = q + (0.0 if i == 0 else 1.0 * rng.standard_normal())
            if i:
                n = n + k * (qq - gl * ShaftRow.load_torque(ad.shaft, n))
            x = np.array([qq + 0.2 * rng.standard_normal(), n + 0.5 * rng.standard_normal(),
                          0.82])
            y = np.array([tn * 0.80 + 3.68 * rng.standard_normal(), 0.82])
            ad.observe_thrust(x, y)
            ad.defer(x, y, HOVER_U)
            ad.learn()
            out.append(ad.output.gain)
        assert ad.rest_dropped and math.isfinite(ad.rest_window_ratio) == (window_s > 0)
        return out

    assert run(2.0) == run(0.0)


def test_rest_start_counts_only_real_updates(parts):
    """adapt_load_updates counts the periods the load gain moved: the rest start's periods at
    its target while the idle window is open (d = 0) are no updates."""
    ad = _adaptive(parts).adaptation
    gains = [1.0] + _idle_window(ad, 0.9, 5, n_idle=19)
    moved = sum(1 for a, b in zip(gains, gains[1:], strict=False) if a != b)
    assert 2 <= moved < 10, gains
    assert ad.diagnostics()["adapt_load_updates"] == moved


def _idle_window(ad: ModelAdaptation, gain: float, seed: int, n_idle: int = 19,
                 move_at: int | None = None, jitter: float = 1.0, n_eq: float = 180.0,
                 noise: tuple[float, float] = (0.2, 0.5), accel: float = 0.0,
                 speeds: list[float] | None = None) -> list[float]:
    """An idle hold as the closed loop has it: the plant starts at rest on a fan whose load is
    ``gain`` x the controller's, then the commands jitter (engine torque +/- ``jitter`` N.m
    about the load, the shaft moving by the shaft equation), measured with torque / speed
    noise ``noise``; the reference is held for ``n_idle`` samples after the first and then
    changes (or from ``move_at`` on). ``accel``: a torque excess [N.m] from the second sample
    on (the shaft accelerates). The force meter reads the fan's thrust at that gain. Returns
    the load gain after each period; the measured speeds appended to ``speeds``."""
    from dfls_ros.control.lpv import ShaftRow

    rng = np.random.default_rng(seed)
    k = ad.shaft._k
    n = n_eq
    q_eq = gain * ShaftRow.load_torque(ad.shaft, n_eq)
    gains = []
    for i in range(n_idle + 6):
        q = q_eq if i == 0 else q_eq + accel + jitter * rng.standard_normal()
        if i:
            n = n + k * (q - gain * ShaftRow.load_torque(ad.shaft, n))
        moving = i > n_idle or (move_at is not None and i >= move_at)
        ad.note_reference(np.array([98.0665 * (1.2 if moving else 1.0), 0.82]))
        x = np.array([q + noise[0] * rng.standard_normal(),
                      n + noise[1] * rng.standard_normal(), 0.82])
        if speeds is not None:
            speeds.append(float(x[1]))
        ad.observe_thrust(x, np.array([gain * ad._thrust_nominal(np.array([q, n, 0.82])),
                                       0.82]))
        ad.learn()
        gains.append(ad.shaft.gain)
    return gains


def test_rest_window_averages_the_idle_hold_with_its_standard_error(parts):
    """rest_window_s: with noisy readings (the ROS engine_sim's 0.2 N.m / 0.5 rad/s) the
    rest start gathers the idle hold (19 samples after the first, the plant moving as the
    closed loop moves it) and fits the shaft equation: over 300 seeds the window's estimate
    is unbiased and its scatter is the standard error it reports (within 15 %), the combined
    ratio's error ~2.5 x smaller than the first sample's, and the weight ~3x the first
    sample's (w = fan_resolution / SE); the window closes at the reference change."""
    ad = _adaptive(parts).adaptation
    est, se, first, comb, w = [], [], [], [], []
    for seed in range(300):
        ad.reset()
        _idle_window(ad, 0.9, seed)
        assert ad.rest_samples == 20 and ad._win is None, ad.rest_samples
        est.append(ad.rest_window_ratio)
        se.append(ad.rest_window_se)
        comb.append(ad.rest_ratio)
        w.append(ad.rest_weight)
    ad0 = _adaptive(parts, rest_window_s=0.0).adaptation
    for seed in range(300):                        # the first sample alone (window off)
        ad0.reset()
        _idle_window(ad0, 0.9, seed)
        assert ad0.rest_samples == 1
        first.append(ad0.rest_ratio)
    est, se, comb, first = map(np.asarray, (est, se, comb, first))
    sd = float(est.std())
    print("window: mean", est.mean(), "sd", sd, "se", se.mean(), "| first sd", first.std(),
          "| combined sd", comb.std(), "| weight", np.mean(w), "vs", ad0.rest_weight)
    assert abs(est.mean() - 0.9) < 3 * sd / math.sqrt(est.size)
    assert se.mean() == pytest.approx(sd, rel=0.15)
    assert comb.std() < first.std() / 2.5
    assert np.mean(w) > 2.5 * ad0.rest_weight


def test_rest_window_ends_at_the_first_sign_of_motion(parts):
    """A profile that moves at once (the reference changes at the second sample), a shaft
    that leaves the speed band at once, or a freeze in the window: nothing changes against
    the first sample's rest start (bit for bit; a freeze discards the window); exact
    readings: no window (the first sample is exact)."""
    first = _adaptive(parts, rest_window_s=0.0).adaptation
    ad = _adaptive(parts).adaptation
    for case in ({"move_at": 1}, {"jitter": 40.0}):   # 40 N.m: 10 % of the speed at once
        first.reset()
        ad.reset()
        assert _idle_window(ad, 0.9, 3, **case) == _idle_window(first, 0.9, 3, **case), case
        assert ad.rest_samples == 1 and not ad.diagnostics()["adapt_rest_window_open"], case
    ad.reset()                 # the shaft accelerating (torque 3 N.m above the load): the
    speeds: list[float] = []   # window ends at the first speed outside the band, without it
    _idle_window(ad, 0.9, 3, jitter=0.0, accel=3.0, speeds=speeds)
    out = next(i for i, v in enumerate(speeds) if abs(v - speeds[0]) > 0.05 * speeds[0])
    assert 3 <= out < 15 and ad.rest_samples == out, (out, ad.rest_samples)
    ad.reset()
    x = _rest_sample(ad, 0.9, 180.0)
    ad.observe_thrust(x, np.array([0.9 * ad._thrust_nominal(x), 0.82]))
    assert ad.diagnostics()["adapt_rest_window_open"]
    ad.freeze("safe state")
    assert ad._win is None and ad.rest_samples == 1
    exact = _adaptive(parts, rest_noise={"torque": 0.0, "speed": 0.0}).adaptation
    _idle_window(exact, 0.9, 3, noise=(0.0, 0.0))
    assert exact.rest_samples == 1 and exact.shaft.gain == pytest.approx(0.9, abs=1e-12)


def test_rest_window_updates_both_gains_from_where_they_are(parts):
    """At the window's end each gain gets a measurement update from where it is: towards the
    window's ratio by w = fan_resolution / the window's SE; P shrinks by 1 - w. Not a gain
    whose rest target was dropped: here the force meter drops the thrust gain's (its
    target 1 + 0.08 (0.9 - 1) against the meter's 0.9 at idle), so the window's close sets
    none (:func:`test_a_dropped_rest_target_stays_dropped_through_the_idle_window`)."""
    ad = _adaptive(parts).adaptation
    _idle_window(ad, 0.9, 5, n_idle=19)
    g_w, se_w = ad.rest_window_ratio, ad.rest_window_se
    w = 0.004 / se_w
    assert ad.rest_weight == pytest.approx(w) and 0.15 < w < 0.5
    first = _adaptive(parts, rest_window_s=0.0).adaptation
    _idle_window(first, 0.9, 5, n_idle=19)   # the first sample (and the force meter) only
    assert ad.rest_dropped and not ad.rest_load_dropped and "thrust" not in ad._rest_target
    # a small density drift (0.98) the idle force meter does not contradict: both gains
    ad, first = _adaptive(parts).adaptation, _adaptive(parts, rest_window_s=0.0).adaptation
    _idle_window(ad, 0.98, 5, n_idle=19)
    _idle_window(first, 0.98, 5, n_idle=19)
    assert not ad.rest_dropped and not first.rest_dropped
    g_w, w = ad.rest_window_ratio, 0.004 / ad.rest_window_se
    for gain in (lambda a: a.output.gain, lambda a: a.shaft.gain):
        assert gain(ad) == pytest.approx(gain(first) + w * (g_w - gain(first)), abs=1e-9)
        assert gain(ad) < gain(first) - 0.002, (gain(ad), gain(first))
    g0 = first.shaft.gain
    assert ad.shaft.gain == pytest.approx(g0 + w * (g_w - g0), abs=1e-9)
    assert ad.shaft.gain < g0 - 0.005
    p_first = first.parts["load"].block.P[0, 0]
    assert ad.parts["load"].block.P[0, 0] == pytest.approx(max(
        ad.parts["load"].block.trace_min, (1 - w) * p_first))
