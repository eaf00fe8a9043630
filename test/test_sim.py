"""dfls-sim: the closed loop on the real plant with the trained RBF model (the paper's
take-off profile must meet the issue's error bounds), the CLI, overrides and disturbances."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dfls_ros.paths import config_dir
from dfls_ros.sim import main, run_closed_loop

MODEL = config_dir() / "models" / "rbf_engine.npz"
needs_model = pytest.mark.skipif(not MODEL.is_file(),
                                 reason=f"trained RBF model {MODEL} not present")


@pytest.fixture(scope="module")
def rbf():
    from dfls_ros.models.rbf import RBFModel

    return RBFModel.load(MODEL)


SEEDS = range(6)


@pytest.fixture(scope="module")
def seed0_run(rbf):
    """The shipped AMPC on the paper's take-off profile, noise seed 0 (~2 s)."""
    return run_closed_loop("takeoff_preparation", "ampc", 0, engine_model=rbf)


@pytest.fixture(scope="module")
def takeoff_runs(rbf, seed0_run):
    """The same for each of SEEDS (~2 s each)."""
    return {s: seed0_run if s == 0 else
            run_closed_loop("takeoff_preparation", "ampc", s, engine_model=rbf) for s in SEEDS}


def _check_run(seed: int, r) -> float:
    """The per-seed bounds of :func:`test_paper_profile_meets_issue_targets_over_seeds`."""
    m = r.metrics
    th, afr = m["thrust_rel_err_pct"], m["afr_rel_err_pct"]
    where = f"seed {seed}: thrust {th}, AFR {afr}"
    assert not m["diverged"], where
    assert -2.0 <= th["min"] and th["max"] <= 2.0, where
    assert -1.5 <= afr["min"] and afr["max"] <= 1.5, where
    assert -0.75 <= afr["min"] and afr["max"] <= 0.75, where
    assert m["thrust_rmse_kgf"] < 0.22 and m["afr_rmse"] < 0.0013, (seed, m)
    assert m["fallbacks"] == 0 and m["constraint_violation_max"] == 0.0, (seed, m)
    assert np.all(np.isfinite(r.inputs))
    return m["thrust_rmse_kgf"]


@needs_model
def test_paper_profile_meets_issue_targets_seed0(seed0_run):
    """The per-seed bounds below on one seed, for ``make test-fast``."""
    _check_run(0, seed0_run)


@needs_model
@pytest.mark.slow
def test_paper_profile_meets_issue_targets_over_seeds(takeoff_runs):
    """The shipped setting (Nc 8, xi 0.25) meets the issue's targets on every seed, and tracks
    as well as it was measured to.

    Seed spread measured with ``dfls_ros.sim`` (seeds 0-19, this controller and network):
    per-seed thrust error min -1.24 +/- 0.08 % (worst -1.44), max +0.90 +/- 0.34 % (worst
    +1.69); AFR -0.37 +/- 0.05 % (worst -0.45) .. +0.41 +/- 0.05 % (worst +0.51); thrust RMSE
    0.165 +/- 0.0095 kgf (worst 0.194), AFR RMSE 0.00105 +/- 0.00006 (worst 0.00117).

    * +/-2 % thrust, +/-1.5 % AFR on each seed: the targets themselves; all 20 seeds meet them
      (thrust headroom 0.31 %, about one sd of the per-seed maximum).
    * AFR within +/-0.75 % on each seed: the 20-seed worst plus about 5 sd.
    * Thrust RMSE < 0.22 kgf on each seed (20-seed mean + 5.8 sd) and < 0.185 kgf averaged
      over the seeds: the sd of a 6-seed mean is about 0.004 kgf, so 0.185 is the 20-seed mean
      + 5 sd; another machine's floating point (different BLAS/libm kernels) perturbs a run
      less than a different noise seed does. This is the sensitive one: xi 0.35 instead of
      0.25 gives 0.189, xi 0.5 gives 0.216, Nc 5 / xi 0.5 gives 0.294 (seeds 0-5), the
      paper's Nc 3 about -3.2 .. +5.2 % thrust error.
    * AFR RMSE < 0.0013 on each seed (20-seed worst + 2 sd, mean + 4 sd).
    """
    rmse = [_check_run(seed, r) for seed, r in takeoff_runs.items()]
    assert np.mean(rmse) < 0.185, rmse


@needs_model
@pytest.mark.slow
def test_linear_mpc_is_worse_than_ampc(rbf, seed0_run):
    """The paper's comparison: the model frozen at idle diverges while the thrust ramps."""
    lin = run_closed_loop("takeoff_preparation", "linear-mpc", 0, engine_model=rbf)
    lin_paper = run_closed_loop("takeoff_preparation", "linear-mpc-paper", 0, engine_model=rbf)
    ampc = seed0_run
    assert lin.metrics["diverged"] and lin_paper.metrics["diverged"]
    assert lin.metrics["thrust_rmse_kgf"] > 10.0 * ampc.metrics["thrust_rmse_kgf"]


@needs_model
def test_hover_disturbance_removed_by_estimator(rbf):
    on = run_closed_loop("hover_hold", "ampc", 0, engine_model=rbf)
    off = run_closed_loop("hover_hold", "ampc-noest", 0, engine_model=rbf)
    sel = (on.t > 14.0) & (on.t < 20.0)  # 6 s into the -4 kgf load
    err_on = np.mean(on.output[sel, 0] - on.reference[sel, 0]) / 9.80665
    err_off = np.mean(off.output[sel, 0] - off.reference[sel, 0]) / 9.80665
    assert abs(err_on) < 0.3
    assert err_off < -2.0


@needs_model
def test_cli_json_and_plant_override(tmp_path, rbf):
    over = tmp_path / "mismatch.yaml"
    over.write_text("combustion:\n  eta_max: 0.40\n")
    out = tmp_path / "m.json"
    png = tmp_path / "run.png"
    rc = main(["--profile", "takeoff_preparation", "--controller", "ampc", "--seed", "3",
               "--duration", "6", "--json", str(out), "--plant-params", str(over),
               "--plot", str(png)])
    assert rc == 0
    m = json.loads(out.read_text())
    for key in ("thrust_rel_err_pct", "afr_rel_err_pct", "thrust_rmse_kgf", "afr_rmse",
                "diverged", "step_ms", "fallbacks", "constraint_violation_max"):
        assert key in m
    assert set(m["step_ms"]) == {"p50", "p99", "max"}
    assert m["duration_s"] == 6.0 and not m["diverged"]
    assert png.stat().st_size > 10_000


def test_cli_rejects_unknown_profile(capsys):
    assert main(["--profile", "no_such_profile", "--json", "-"]) == 2
    assert "no_such_profile" in capsys.readouterr().err


def test_cli_rejects_an_impossible_duration_and_a_broken_ampc_file(tmp_path, capsys):
    """--duration 1e12 asked numpy for the run's arrays (a MemoryError traceback), a profile's
    duration_s the same; an AMPC file that is not YAML raised yaml's error: each exit 2."""
    assert main(["--profile", "takeoff_preparation", "--duration", "1e12", "--json", "-"]) == 2
    assert "at most 86400 s" in capsys.readouterr().err
    prof = tmp_path / "long.yaml"
    prof.write_text("thrust_kgf: [[0, 10], [10, 20]]\nlambda: [[0, 0.9]]\n"
                    "duration_s: 1.0e12\n")
    assert main(["--profile", str(prof), "--json", "-"]) == 2
    assert "duration_s' must be positive and at most 86400 s" in capsys.readouterr().err
    bad = tmp_path / "ampc.yaml"
    bad.write_text("mpc: [1, 2\n")
    assert main(["--profile", "takeoff_preparation", "--ampc-config", str(bad), "--json",
                 "-"]) == 2
    assert "is not valid YAML" in capsys.readouterr().err


@pytest.mark.parametrize("module", ["dfls_ros.sim", "dfls_ros.launch", "dfls_ros.models.train",
                                    "dfls_ros.drivers.bench_device",
                                    "dfls_ros.conformance.runner"])
def test_a_negative_seed_is_a_usage_error_of_every_command(module, capsys):
    """``--seed -1`` reached numpy's generator (dfls-train: a traceback; dfls-bench: a node's
    ValueError): now argparse's usage error, exit 2, before anything runs."""
    import importlib

    main_ = importlib.import_module(module).main
    with pytest.raises(SystemExit) as exc:
        main_(["--seed", "-1"])
    assert exc.value.code == 2
    assert "invalid seed -1: an integer >= 0" in capsys.readouterr().err


@needs_model
def test_dfls_sim_tells_the_adaptive_controller_its_readings(tmp_path, rbf):
    """One path for the readings' noise (issue 12's rest start): with the shipped
    config/ampc.yaml (``adaptation.rest_noise`` not given) ``dfls-sim --controller
    ampc-adaptive`` tells the controller its exact torque / speed readings, so its thin-air
    run is the adaptation benchmark's (`both`, same seed: the same loop, to the bit in one
    process; was -1.38 % against the benchmark's -0.71 %, the controller assuming the ROS
    engine_sim's 0.2 N.m / 0.5 rad/s). ``--noise-torque`` / ``--noise-speed`` are told as
    they are; a value in the config wins."""
    import dataclasses
    import importlib.util
    from pathlib import Path

    from dfls_ros.control.ampc import build_ampc, load_ampc_config

    spec = importlib.util.spec_from_file_location(
        "adaptation_bench", Path(__file__).resolve().parents[1] / "benchmarks"
        / "adaptation_bench.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert load_ampc_config().adaptation.rest_noise is None       # the shipped file
    out = tmp_path / "m.json"
    assert main(["--controller", "ampc-adaptive", "--plant-params", "thin_air", "--seed", "0",
                 "--duration", "8", "--json", str(out)]) == 0
    cli = json.loads(out.read_text())["thrust_rel_err_pct"]
    ref = bench.run_one(("both", "thin_air", 0, 8.0))
    assert ref["rest_noise"] == {"torque": 0.0, "speed": 0.0}, ref["rest_noise"]
    assert ref["rest_noise_source"] == {"torque": "bench", "speed": "bench"}
    assert cli["min"] == pytest.approx(ref["thrust_pct"][0], abs=1e-9), (cli, ref["thrust_pct"])
    assert cli["max"] == pytest.approx(ref["thrust_pct"][1], abs=1e-9), (cli, ref["thrust_pct"])
    cfg = bench.variant_config("both")
    for extra, given, want in ((None, None, (0.0, 0.0)),
                               ({"engine_torque": 0.2, "engine_speed": 0.5}, None, (0.2, 0.5)),
                               ({"engine_torque": 0.2}, {"torque": 0.7}, (0.7, 0.0))):
        c = dataclasses.replace(cfg, adaptation=dataclasses.replace(cfg.adaptation,
                                                                    rest_noise=given))
        ctl = build_ampc(c, engine_model=rbf)
        run_closed_loop("takeoff_preparation", "ampc", 0, 0.3, None, c, controller_obj=ctl,
                        extra_noise=extra)
        got = ctl.adaptation.reading_noise
        assert (got["torque"], got["speed"]) == want, (extra, given, got)
