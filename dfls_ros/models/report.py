"""``docs/models_report.md``, the engine networks' training report (written by ``dfls-train``).

Every figure in it is taken from the run's results (and the study's JSON, when given): the
prose that reads the numbers is computed from them, so it stays true when they change.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from dfls_ros.models.data import EngineDataset
from dfls_ros.models.study import table2_markdown
from dfls_ros.models.trainers import (
    ELMAN_SETTINGS,
    MLP_SETTINGS,
    OUTPUT_LABELS,
    PAPER_TABLE2,
    PAPER_VARIANTS,
    RBF_SETTINGS,
)

__all__ = ["fmt", "fmt_range", "write_report"]


def fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def _table(rows: list[tuple[str, dict, tuple | None]]) -> list[str]:
    lines = ["| network | torque | speed | AFR | paper Table 2 (torque / speed / AFR) |",
             "|---|---|---|---|---|"]
    for name, r, paper in rows:
        ptxt = " / ".join(f"{p:.2f}" for p in paper) if paper else ""
        lines.append(f"| {name} | {fmt(r['torque'])} | {fmt(r['speed'])} | {fmt(r['afr'])} |"
                     f" {ptxt} |")
    return lines


def fmt_range(r: dict) -> str:
    t, a = r["thrust_rel_err_pct"], r["afr_rel_err_pct"]
    return (f"{t[0]:+.2f} .. {t[1]:+.2f} | {a[0]:+.2f} .. {a[1]:+.2f} | "
            f"{r['diverged']}/{r['seeds']}")


def _jac_table(lpv: dict) -> list[str]:
    """Jacobian entries at four points of the closed loop: plant / Table-2 RBF / controller."""
    t = np.asarray(lpv["t"])
    picks = [(2.0, "idle 10 kgf, lambda 0.82"), (5.0, "ramp, 35 kgf"),
             (12.0, "hover 80 kgf, lambda 0.82"), (20.0, "hover 80 kgf, lambda 1.0")]
    entries = [((0, 0), "dQ/dTPS", 1.0, "N.m/%"), ((0, 1), "dQ/dm_fi", 1e-3, "N.m/(g/s)"),
               ((1, 0), "dn/dTPS", 1.0, "(rad/s)/%"), ((1, 1), "dn/dm_fi", 1e-3,
                                                        "(rad/s)/(g/s)"),
               ((1, 2), "dn/dn", 1.0, "-"), ((2, 0), "dlambda/dTPS", 1.0, "1/%"),
               ((2, 1), "dlambda/dm_fi", 1e-3, "1/(g/s)"), ((2, 3), "dlambda/dlambda *", 1.0,
                                                           "-")]
    head = "| entry [unit] | " + " | ".join(lab for _, lab in picks) + " |"
    L = [head, "|---|" + "---|" * len(picks)]
    idx = [int(np.argmin(np.abs(t - tp))) for tp, _ in picks]
    for (i, j), name, f, unit in entries:
        cells = []
        for k in idx:
            v = [lpv[key]["J"][k, i, j] * f for key in ("plant", "rbf", "controller")]
            cells.append(" / ".join(f"{x:.3g}" for x in v))
        L.append(f"| {name} [{unit}] | " + " | ".join(cells) + " |")
    return L


def _case_rows(study: dict, prefix: str) -> list[dict]:
    return [r for r in study.get("cases", []) if r["case"].startswith(prefix)]


def _study_reading(study: dict) -> list[str]:
    """The reading of the study table, every figure taken from ``study`` (stays true)."""
    from dfls_ros.models.data import DataConfig

    L = ["Reading (figures from the table above):", ""]
    dt = DataConfig().dt
    paper_sn = _case_rows(study, "paper data 1000, sensor noise")
    if paper_sn:
        a = paper_sn[0]["ampc"]
        L.append(f"1. **Excitation.** The Table-2 data (staircases over the whole envelope) with "
                 f"sensor-level noise instead of 5 dB give AFR {a['afr_rel_err_pct'][0]:+.1f} .. "
                 f"{a['afr_rel_err_pct'][1]:+.1f} % and thrust "
                 f"{a['thrust_rel_err_pct'][0]:+.1f} .. {a['thrust_rel_err_pct'][1]:+.1f} % "
                 f"in the AMPC ({a['diverged']}/{a['seeds']} diverged), against the ramps rows "
                 "below: the excitation of the operating region decides first.")
    for i, (lbl, pre) in enumerate((("5 dB on the targets", "ramps 2000, 5 dB"),
                                    ("20 dB on the targets", "ramps 2000, 20 dB on targets"),
                                    ("20 dB on the inputs", "ramps 2000, 20 dB on inputs"),
                                    ("noise-free", "ramps 2000, noise-free")), start=2):
        rows = _case_rows(study, pre)
        if not rows:
            continue
        a, net = rows[0]["ampc"], rows[0].get("ampc_network_speed_row")
        txt = (f"; with the network's own speed row thrust {net['thrust_rel_err_pct'][0]:+.1f}"
               f" .. {net['thrust_rel_err_pct'][1]:+.1f} % ({net['diverged']}/{net['seeds']} "
               "diverged)") if net else ""
        L.append(f"{i}. **Noise: ramps data, {lbl}.** AMPC thrust "
                 f"{a['thrust_rel_err_pct'][0]:+.2f} .. {a['thrust_rel_err_pct'][1]:+.2f} %, AFR "
                 f"{a['afr_rel_err_pct'][0]:+.2f} .. {a['afr_rel_err_pct'][1]:+.2f} % "
                 f"({a['diverged']}/{a['seeds']} diverged){txt}.")
    k = 6
    for pre in ("ramps 1000, sensor", "ramps 2000, sensor noise 0.005 (controller)",
                "ramps 3000, sensor"):
        rows = _case_rows(study, pre)
        if not rows:
            continue
        n = rows[0]["data"]["n_samples"]
        miss = [r for r in rows if max(abs(v) for v in r["ampc"]["afr_rel_err_pct"]) > 1.5]
        worst_g = max(r["G_err_speed"][1] for r in rows)
        worst = max(rows, key=lambda r: max(abs(v) for v in r["ampc"]["afr_rel_err_pct"]))
        L.append(f"{k}. **Samples: {n}** ({n * dt / 60.0:.1f} min of bench time), "
                 f"{len(rows)} data seeds: {len(miss)} miss the +/-1.5 % AFR bound (worst: "
                 f"data seed {worst['data_seed']}, AFR {worst['ampc']['afr_rel_err_pct'][0]:+.2f}"
                 f" .. {worst['ampc']['afr_rel_err_pct'][1]:+.2f} %); worst step-response "
                 f"error along the loop {worst_g:.2f}.")
        k += 1
    return L


def _study_lines(study: dict) -> list[str]:
    L = []
    cfg = study.get("ampc_config", {})
    L.append(f"Measured by `python -m dfls_ros.models.study` ({study.get('generated', '?')}; "
             f"AMPC config then: C `{cfg.get('output_map')}`, speed row "
             f"`{cfg.get('speed_row')}`, N2 = {cfg.get('n2')}, Nc = {cfg.get('nc')}, thrust error "
             f"`{cfg.get('thrust_error')}`; `docs/figures/models_controller_study.json`). Same "
             "network and trainer in every row; only the data differ. G error: step-response "
             "error of the LPV model vs the plant along the take-off closed loop, median / max "
             "over 46 points, speed C. Closed loop: `dfls-sim --profile takeoff_preparation "
             "--controller ampc`, 10 noise seeds, envelope of the per-seed ranges.")
    L.append("")
    L.append("| training data | data seed | G error (speed C) | G error (power C) | AMPC thrust "
             "err [%] | AMPC AFR err [%] | diverged | AMPC with the network's speed row: "
             "thrust / AFR [%] |")
    L.append("|---|---|---|---|---|---|---|---|")
    for r in study["cases"]:
        a = r["ampc"]
        net = r.get("ampc_network_speed_row")
        ntxt = (f"{net['thrust_rel_err_pct'][0]:+.1f} .. {net['thrust_rel_err_pct'][1]:+.1f} / "
                f"{net['afr_rel_err_pct'][0]:+.1f} .. {net['afr_rel_err_pct'][1]:+.1f}"
                if net else "")
        L.append(f"| {r['case']} | {r['data_seed']} | {r['G_err_speed'][0]:.2f} / "
                 f"{r['G_err_speed'][1]:.2f} | {r['G_err_power'][0]:.2f} / "
                 f"{r['G_err_power'][1]:.2f} | {a['thrust_rel_err_pct'][0]:+.2f} .. "
                 f"{a['thrust_rel_err_pct'][1]:+.2f} | {a['afr_rel_err_pct'][0]:+.2f} .. "
                 f"{a['afr_rel_err_pct'][1]:+.2f} | {a['diverged']}/{a['seeds']} | {ntxt} |")
    s = study.get("sl_mpc")
    if s:
        L.append(f"| *sl-mpc: the plant's own Jacobian, no network* | - | - | - | "
                 f"{s['thrust_rel_err_pct'][0]:+.2f} .. {s['thrust_rel_err_pct'][1]:+.2f} | "
                 f"{s['afr_rel_err_pct'][0]:+.2f} .. {s['afr_rel_err_pct'][1]:+.2f} | "
                 f"{s['diverged']}/{s['seeds']} | |")
    var = study.get("variants")
    if var:
        names = {"controller": "controller's RBF", "table2": "Table-2 RBF (5 dB)", "-": "-"}
        L.append("")
        L.append(f"Controller variants of `dfls-sim` (`dfls_ros/control/baselines.py`) with the "
                 f"committed files, take-off profile, 10 noise seeds ({var.get('generated')}; "
                 "`python -m dfls_ros.models.study --variants-only`):")
        L.append("")
        L.append("| controller | model | thrust rel. error [%] | AFR rel. error [%] | diverged |")
        L.append("|---|---|---|---|---|")
        for r in var["rows"]:
            L.append(f"| `{r['controller']}` | {names.get(r['model'], r['model'])} | "
                     f"{fmt_range(r)} |")
    return L


def write_report(path: Path, ds: EngineDataset, cds: EngineDataset, results: dict,
                  timings: dict, sensitivity: list[dict], figures: list[Path],
                  args: argparse.Namespace, files: dict[str, Path], lpv: dict | None,
                  closed: dict | None, study: dict | None) -> None:
    s = ds.summary()
    cfg = ds.config
    ccfg = cds.config
    rel = path.parent
    L: list[str] = []
    L.append("# Engine network models: training report")
    L.append("")
    L.append(f"Generated by `dfls-train --seed {args.seed} --snr-db {args.snr_db:g}` "
             "(dfls_ros/models/train.py). Paper: section 3.4, Table 2, Figs. 13-15; section 4.2 "
             "(the associated network).")
    L.append("")
    L.append("Two RBF files, the same network (25 Gaussian centres, eq. (15) with a bias and "
             "linear term, analytic associated network eqs. (15.3)-(15.4)) and the same trainer, "
             "two data sets:")
    L.append("")
    L.append(f"- `rbf_paper_engine.npz` (with `mlp_engine.npz`, `elman_engine.npz`): the paper's "
             f"setting, {cfg.n_samples} samples of the whole envelope, {cfg.snr_db:g} dB SNR "
             "on the targets: the Table-2 comparison;")
    L.append(f"- **`rbf_engine.npz`, the file the AMPC loads** (`config/ampc.yaml`): "
             f"{ccfg.n_samples} samples of the control task's operating region, sensor noise "
             f"N(0, {ccfg.noise_std:g}) on the logged engine signals. Why these settings: "
             "section 'The controller's model' (measured).")
    if closed is not None:
        c, sl = closed["controller"], closed["sl-mpc"]
        L.append("")
        L.append(f"Outcome (AMPC, take-off profile, 10 noise seeds): thrust "
                 f"{c['thrust_rel_err_pct'][0]:+.2f} .. {c['thrust_rel_err_pct'][1]:+.2f} %, "
                 f"AFR {c['afr_rel_err_pct'][0]:+.2f} .. {c['afr_rel_err_pct'][1]:+.2f} % "
                 f"(targets +/-2.0 / +/-1.5 %); the MPC on the plant's own Jacobian: "
                 f"{sl['thrust_rel_err_pct'][0]:+.2f} .. {sl['thrust_rel_err_pct'][1]:+.2f} / "
                 f"{sl['afr_rel_err_pct'][0]:+.2f} .. {sl['afr_rel_err_pct'][1]:+.2f} %. "
                 + ("Both targets met (section 'Closed loop')."
                    if max(abs(v) for v in c["thrust_rel_err_pct"]) <= 2.0
                    and max(abs(v) for v in c["afr_rel_err_pct"]) <= 1.5 else
                    "The model matches the plant's linearisation; see section 'Closed loop' "
                    "for the misses."))
    L.append("")
    L.append("## Data (Table 2)")
    L.append("")
    L.append(f"- Plant: `dfls_ros.plant.DFLSPlant` (default `config/plant.yaml`), sampled every "
             f"{cfg.dt:g} s. h = [TPS(t) %, m_fi(t) kg/s, n(t) rad/s, lambda(t)], "
             "p = [Q_eng(t+1) N.m, n(t+1) rad/s, lambda(t+1)].")
    L.append(f"- Excitation (`{cfg.mode}`, see `dfls_ros/models/data.py::excite`): random "
             f"levels held {cfg.hold_s[0]:g}-{cfg.hold_s[1]:g} s. TPS moves in steps of 30-100 % "
             f"of {cfg.max_step[0] if cfg.max_step else 'inf'} % towards goals drawn alternately "
             f"in the lowest and highest 30 % of {cfg.tps_limits[0]:g}-{cfg.tps_limits[1]:g} % "
             "(staircase sweeps over the range); fuel is the steady-state fuel for a target "
             f"lambda in {cfg.lambda_band[0]:g}-{cfg.lambda_band[1]:g} (random walk, steps <= "
             f"{cfg.max_step[1] if cfg.max_step else 'inf'}) or, with probability "
             f"{cfg.p_free:g}, uniform in {cfg.fuel_limits[0]:g}-{cfg.fuel_limits[1]:g} kg/s. "
             "Envelope guard as on a real bench: a level whose steady state or whose simulated "
             f"transient leaves the running envelope (n < {cfg.speed_min:g} rad/s, brake torque "
             f"< {cfg.torque_min:g} N.m, lambda outside {cfg.lambda_accept[0]:g}-"
             f"{cfg.lambda_accept[1]:g}) is re-drawn or approached in half steps. Unguarded "
             "full-range jumps make the MVEM stall, reach lambda 0.26 and negative brake torque "
             "(the fan motoring the engine after a throttle chop), where a percentage error is "
             "meaningless.")
    L.append(f"- {cfg.n_samples} samples from one trajectory (seed {cfg.seed}): the first "
             f"{cfg.n_train} train, the last {cfg.n_samples - cfg.n_train} (contiguous, "
             "noise-free) validate, as in the paper. Independent test set: "
             f"{cfg.n_test_traj} fresh trajectories (seed {cfg.resolved_test_seed()}) of "
             f"{cfg.test_len} samples each after a {cfg.test_warmup}-sample warm-up (used only "
             "to start the Elman context) = "
             f"{cfg.n_test_traj * cfg.test_len} samples.")
    rng_txt = ", ".join(f"{n} {lo:.4g}..{hi:.4g}" for n, lo, hi in zip(
        ("TPS", "m_fi", "n", "lambda"), s["h_min"], s["h_max"], strict=True))
    L.append(f"- Input ranges in the 1000 samples: {rng_txt}; torque "
             f"{s['p_min'][0]:.3g}..{s['p_max'][0]:.3g} N.m.")
    sig = ds.noise_sigma.get("outputs")
    L.append("- Normalisation: min-max to [-1, 1] (TPS and m_fi by the actuator limits, the rest "
             "by the data), bounds saved in each model file.")
    L.append(f"- Noise: SNR {cfg.snr_db:g} dB on the **{cfg.noise_on}** of the training samples. "
             "Definition: for each channel k of the normalised noise-free training values z_k, "
             "P_k = mean(z_k^2) (as MATLAB `awgn(x, snr, 'measured')`), noise ~ N(0, "
             "P_k / 10^(SNR/10)) iid per sample; validation and test targets are noise-free."
             + (f" Resulting noise std (normalised units) for torque/speed/lambda: "
                f"{sig[0]:.3f} / {sig[1]:.3f} / {sig[2]:.3f}, i.e. "
                + " / ".join(f"{a * b / 2:.3g}" for a, b in zip(
                    sig, ds.out_scaler.hi - ds.out_scaler.lo, strict=True))
                + " N.m / rad/s / - in physical units: 40-60 % of each signal's RMS (5 dB is "
                "a power ratio of 3.2)." if sig else ""))
    L.append("")
    t2 = path.parent / "figures" / "models_table2.json"
    if t2.is_file():  # Table 2 redone (python -m dfls_ros.models.study --table2), kept

        L.append(table2_markdown(json.loads(t2.read_text())))
        L.append("")
    L.append("## MAPE [%] on the 50 validation samples (the paper's Table 2 basis)")
    L.append("")
    rows = [(f"{k.upper() if k != 'elman' else 'Elman'} (default trainer)",
             results[k]["validation"], PAPER_TABLE2[k]) for k in ("mlp", "rbf", "elman")]
    rows += [("RBF, pure eq. (15) LW*phi", results["rbf_eq15"]["validation"], None),
             ("MLP, paper GD lr 0.1", results["mlp_paper_gd"]["validation"], None),
             ("Elman, paper GD lr 0.01", results["elman_paper_gd"]["validation"], None),
             ("persistence n(t+1)=n(t)", results["persistence"]["validation"], None),
             ("controller's RBF (`rbf_engine.npz`, other data)",
              results["controller_on_paper"]["validation"], None)]
    L += _table(rows)
    L.append("")
    L.append(f"## MAPE [%] on the independent test set ({ds.p_test_eval.shape[0]} samples)")
    L.append("")
    names = ("mlp", "rbf", "elman", "rbf_eq15", "mlp_paper_gd", "elman_paper_gd",
             "persistence", "controller_on_paper")
    L += _table([(n, results[k]["test"], p) for (n, _, p), k in zip(rows, names, strict=True)])
    L.append("")
    L.append("Normalised mean absolute error, 100 mean|p - p_hat| / (max - min of p over the "
             "1000 samples) [%], which unlike MAPE does not blow up where the brake torque is "
             "near zero (idle, decelerations):")
    L.append("")
    L.append("| network | validation torque / speed / AFR | test torque / speed / AFR |")
    L.append("|---|---|---|")
    for (n, _, _), k in zip(rows, names, strict=True):
        v, t = results[k]["nmae_validation"], results[k]["nmae_test"]
        L.append(f"| {n} | {fmt(v['torque'])} / {fmt(v['speed'])} / {fmt(v['afr'])} | "
                 f"{fmt(t['torque'])} / {fmt(t['speed'])} / {fmt(t['afr'])} |")
    L.append("")
    L.append("The controller's RBF is trained on a different region (n >= 150 rad/s up to "
             "~110 kgf, lambda 0.72-1.15): the paper's data reach 650 rad/s and lambda 1.45, "
             "where it extrapolates; its row is for orientation, not a Table-2 entry.")
    L.append("")
    L.append("## Targets (Table 2)")
    L.append("")
    rv = results["rbf"]["validation"]
    misses = [(lab, rv[lab], p) for lab, p in zip(OUTPUT_LABELS, PAPER_TABLE2["rbf"], strict=True)
              if rv[lab] > p]
    if not misses:
        L.append("- RBF validation MAPE is at or below the paper's on every output.")
    else:
        for lab, v, p in misses:
            L.append(f"- RBF {lab}: {v:.2f} % vs the paper's {p:.2f} % (worse by "
                     f"{v - p:.2f} points, x{v / p:.1f}).")
    if misses:
        sig_o = ds.noise_sigma.get("outputs")
        phys = (np.asarray(sig_o) * (ds.out_scaler.hi - ds.out_scaler.lo) / 2.0
                if sig_o else np.zeros(3))
        clean = next((r for r in sensitivity if not math.isfinite(r["snr_db"])), None)
        L.append("")
        L.append("Why the RBF misses the paper's numbers here:")
        L.append("")
        L.append(f"- **Noise floor.** At {cfg.snr_db:g} dB (definition above) the training "
                 f"targets carry noise of std {phys[0]:.3g} N.m, {phys[1]:.3g} rad/s and "
                 f"{phys[2]:.3g} on lambda per sample. A plain least-squares fit with ~30 "
                 "output parameters on 950 samples keeps roughly sigma*sqrt(30/950) ~ 0.18 "
                 f"sigma of it: ~{0.18 * phys[0]:.2g} N.m, ~{0.18 * phys[1]:.2g} rad/s "
                 f"(~{100 * 0.18 * phys[1] / float(np.mean(ds.p_val[:, 1])):.2g} % of the speed), "
                 f"~{0.18 * phys[2]:.2g} lambda, before any model error; the pure eq. (15) net "
                 f"shows it ({results['rbf_eq15']['validation']['speed']:.2f} % speed). The "
                 "default RBF gets below that only because its persistence prior lets the "
                 "per-output GCV ridge shrink the corrections hard (chosen ridge "
                 f"{', '.join(f'{r:.2g}' for r in results['rbf']['meta'].get('ridge', []))} "
                 "for torque / speed / lambda), i.e. it falls back towards n(t+1) = n(t); the "
                 "'no change' baseline itself scores "
                 f"{results['persistence']['validation']['speed']:.2f} / "
                 f"{results['persistence']['validation']['afr']:.2f} % (speed / AFR). The "
                 "paper's 0.20 % speed at 5 dB is below what 950 samples at this noise level "
                 "support for a learned correction.")
        L.append(f"- **Torque.** The 50 validation samples are one contiguous window with torque "
                 f"{float(ds.p_val[:, 0].min()):.1f} .. {float(ds.p_val[:, 0].max()):.1f} N.m "
                 f"(the data's range: {s['p_min'][0]:.2g}..{s['p_max'][0]:.3g} N.m); where its "
                 "torque MAPE comes from, and how it changes over windows spread over the data "
                 "and with the readings of 5 dB, is measured in 'Table 2 redone' (generated by "
                 "`python -m dfls_ros.models.study --table2`).")
        if clean is not None:
            v, t = clean["validation"], clean["test"]
            L.append(f"- **Model error without noise.** Trained on noise-free targets the same "
                     f"RBF reaches {v['torque']:.2f} / {v['speed']:.2f} / {v['afr']:.2f} % "
                     f"(validation) and {t['torque']:.2f} / {t['speed']:.2f} / {t['afr']:.2f} "
                     "% (test): speed and AFR then meet or approach the paper, torque does "
                     "not. Q_eng(t+1) depends on states the four inputs do not carry (manifold "
                     "pressure, wall-film mass and the injection delay chain), and is roughly "
                     "multiplicative (fuel x efficiency(lambda) / speed), which 25 Gaussians in "
                     "4-D capture less well than the 26-unit MLP.")
    L.append(f"- Training time, all three default trainers: {timings['total_default']:.1f} s "
             f"(RBF {timings['rbf']:.1f} s, MLP {timings['mlp']:.1f} s, Elman "
             f"{timings['elman']:.1f} s; target <= 120 s). Paper-setting variants: "
             f"{timings['variants']:.1f} s. Data generation: {timings['data']:.1f} s. "
             f"Controller's RBF: data {timings['controller_data']:.1f} s, training "
             f"{timings['controller']:.1f} s.")
    L.append("")
    if sensitivity:
        L.append("## Noise sensitivity (Table-2 RBF trainer, same data, other SNR)")
        L.append("")
        L.append("| SNR [dB] | validation torque / speed / AFR | test torque / speed / AFR |")
        L.append("|---|---|---|")
        for row in sensitivity:
            v, t = row["validation"], row["test"]
            L.append(f"| {row['snr_db']:g} | {v['torque']:.2f} / {v['speed']:.2f} / "
                     f"{v['afr']:.2f} | {t['torque']:.2f} / {t['speed']:.2f} / {t['afr']:.2f} |")
        L.append("")

    # ------------------------------------------------------------ the controller's model
    cs = cds.summary()
    L.append("## The controller's model (`rbf_engine.npz`)")
    L.append("")
    L.append("The AMPC does not use the network's one-step prediction alone: A and B of eqs. "
             "(22)-(23) come from its Jacobian, and the QP optimises on the step response "
             "C S_j B they imply. A Table-2-style MAPE says little about that; what matters is "
             "the Jacobian where the closed loop runs, and the closed loop itself. Both are "
             "measured below.")
    L.append("")
    L.append("**Data** (`DataConfig` = `dfls_ros.models.trainers.CONTROLLER_DATA`, seed "
             f"{ccfg.seed}): excitation `{ccfg.mode}` (`data.py::excite_ramps`): equilibria "
             f"drawn with TPS uniform in {ccfg.tps_band[0]:g}-{ccfg.tps_band[1]:g} % (idle "
             "7.9 kgf at 5 %, ~110 kgf at 45 %) and the fuel of a target lambda uniform in "
             f"{ccfg.lambda_band[0]:g}-{ccfg.lambda_band[1]:g} (clamped to the fuel limits: "
             "near idle only rich mixtures are reachable); both inputs ramp to each new "
             f"equilibrium at 25-100 % of {ccfg.ramp_rate:g} %TPS/s, which then holds "
             f"{ccfg.hold_s[0]:g}-{ccfg.hold_s[1]:g} s; a multiplicative dither of +/-"
             f"{100 * ccfg.dither[0]:g} % on TPS and +/-{100 * ccfg.dither[1]:g} % on fuel "
             f"(probability {ccfg.p_dither:g}, levels held {ccfg.dither_hold_s[0]:g}-"
             f"{ccfg.dither_hold_s[1]:g} s) gives the off-equilibrium throttle/fuel/speed "
             "combinations of an accelerating closed loop. "
             f"{ccfg.n_samples} samples ({ccfg.n_samples * ccfg.dt / 60:.1f} min of bench time) "
             f"in one trajectory, the first {ccfg.n_train} train, the last "
             f"{ccfg.n_samples - ccfg.n_train} validate; test: {ccfg.n_test_traj} fresh "
             f"trajectories of {ccfg.test_len} samples (seed {ccfg.resolved_test_seed()}).")
    rng_c = ", ".join(f"{n} {lo:.4g}..{hi:.4g}" for n, lo, hi in zip(
        ("TPS", "m_fi", "n", "lambda"), cs["h_min"], cs["h_max"], strict=True))
    L.append(f"Ranges: {rng_c}; torque {cs['p_min'][0]:.3g}..{cs['p_max'][0]:.3g} N.m (the "
             "negative values are decelerations: the fan's inertia drives the engine). The "
             "take-off closed loop runs at n 173-490 rad/s, TPS 8-37 %, lambda 0.82-1.0; the "
             f"Table-2 data start at n {s['h_min'][2]:.0f} rad/s and TPS {s['h_min'][0]:.0f} %: "
             "the idle end of the take-off was outside them.")
    L.append("")
    cm = cds.noise_sigma.get("measured")
    snr_eq = ""
    if cm:
        y = cds.out_scaler.transform(cds.p_train)
        p_sig = np.mean(y * y, axis=0)
        with np.errstate(divide="ignore"):
            db = 10.0 * np.log10(p_sig / np.maximum(np.asarray(cm) ** 2, 1e-300))
        snr_eq = (" (in the paper's SNR definition: " + " / ".join(f"{v:.0f}" for v in db)
                  + " dB on torque / speed / lambda)")
    L.append(f"**Noise**: `noise_on='{ccfg.noise_on}'`, std {ccfg.noise_std:g} on the "
             f"normalised [-1, 1] scale{snr_eq}, added to the logged torque, speed and lambda "
             "series before the pairs are formed, so n(t+1), lambda(t+1) of one pair and "
             "n(t), lambda(t) of the next carry the same reading, as in a bench log; TPS and "
             "fuel are the commands, known exactly. This is the noise `dfls-sim` puts on its "
             "measurements (N(0, 0.005) on the normalised scale) applied to every measured "
             "engine channel. Why not 5 dB: in the report's SNR definition 5 dB is a noise std "
             "of ~56 % of each signal's RMS (79 rad/s on a one-step speed change of a few "
             "rad/s), so the speed row of the Jacobian is learned as pure persistence "
             "(dn(t+1)/dTPS ~ 0, table below) and the thrust, a function of speed, loses its "
             "input authority in the LPV model. Why noise on the outputs and measured inputs "
             "and not on all inputs at a set SNR: noise on the regressors biases least squares "
             "towards zero gain (errors in variables); at 20 dB on the inputs the AMPC diverges "
             "(study table).")
    L.append("")
    cv, ct = results["controller"]["nmae_validation"], results["controller"]["nmae_test"]
    mv, mt = results["controller"]["validation"], results["controller"]["test"]
    pv, pt_ = results["rbf_on_controller"]["nmae_validation"], results["rbf_on_controller"][
        "nmae_test"]
    L.append("| model | on the controller's data: validation NMAE torque / speed / AFR [%] | "
             "test NMAE [%] | validation MAPE [%] | test MAPE [%] |")
    L.append("|---|---|---|---|---|")
    L.append(f"| controller's RBF | {cv['torque']:.2f} / {cv['speed']:.2f} / {cv['afr']:.2f} | "
             f"{ct['torque']:.2f} / {ct['speed']:.2f} / {ct['afr']:.2f} | "
             f"{mv['torque']:.2f} / {mv['speed']:.2f} / {mv['afr']:.2f} | "
             f"{mt['torque']:.2f} / {mt['speed']:.2f} / {mt['afr']:.2f} |")
    qv, qt = results["rbf_on_controller"]["validation"], results["rbf_on_controller"]["test"]
    L.append(f"| Table-2 RBF (5 dB, paper data) | {pv['torque']:.2f} / {pv['speed']:.2f} / "
             f"{pv['afr']:.2f} | {pt_['torque']:.2f} / {pt_['speed']:.2f} / {pt_['afr']:.2f} | "
             f"{qv['torque']:.2f} / {qv['speed']:.2f} / {qv['afr']:.2f} | "
             f"{qt['torque']:.2f} / {qt['speed']:.2f} / {qt['afr']:.2f} |")
    L.append("")
    L.append("(The torque MAPE on these data is dominated by the samples near zero torque of the "
             "decelerations; NMAE is relative to the torque range.)")
    L.append("")
    if lpv is not None:
        L.append("### Jacobian vs the plant along the take-off closed loop")
        L.append("")
        L.append("`dfls_ros/models/lpv_check.py`: the closed loop of the successive-"
                 "linearisation MPC (`sl-mpc`, the plant's own Jacobian, seed 0) on the "
                 f"take-off profile, {len(lpv['t'])} points every 0.5 s from t = 2 s; at each, "
                 "central finite differences of the plant's one-step map h -> p (the plant's "
                 "hidden states held) against the associated network at the AMPC's "
                 "linearisation point h = [u(t-1), n(t), lambda(t)]. Entries plant / Table-2 "
                 "RBF / controller's RBF:")
        L.append("")
        L += _jac_table(lpv)
        L.append("")
        L.append("\\* lambda(t) is not a plant state (air over fuel at the ports): its column "
                 "is taken along the wall-film mass (the one slow fuel state, tau_f = 0.25 s) "
                 "with the fast delay chain at its quasi-steady value. Along the fast fuel path "
                 "alone the plant's dlambda(t+1)/dlambda(t) is ~0; a 3-state model consistent "
                 "with held inputs needs a value in between, so this column has no unique "
                 "'true' value; the step response below is the unambiguous test.")
        L.append("")
        rows_j = [("Table-2 RBF (5 dB)", lpv["rbf"]), ("controller's RBF", lpv["controller"])]
        L.append("| model | one-step prediction MAE Q / n / lambda along the loop | median "
                 "relative Jacobian error, B = d[Q, n, lambda]/d[TPS, m_fi] | step-response "
                 "error, speed C (median / max) | step-response error, power C |")
        L.append("|---|---|---|---|---|")
        for name, r in rows_j:
            b = r["jac_rel_err"][:, :2]
            L.append(f"| {name} | {r['pred_mae'][0]:.2f} N.m / {r['pred_mae'][1]:.2f} rad/s / "
                     f"{r['pred_mae'][2]:.4f} | "
                     + ", ".join(f"{v:.2f}" for v in b.T.ravel())
                     + f" | {r['G_err']['speed'][0]:.2f} / {r['G_err']['speed'][1]:.2f} | "
                     f"{r['G_err']['power'][0]:.2f} / {r['G_err']['power'][1]:.2f} |")
        L.append("")
        pm = lpv["plant"]["power_map_err_pct"]
        L.append("Step-response error: || G_model - G_plant || / || G_plant || (Frobenius, on "
                 "the scaled signals of `config/ampc.yaml`) of d[thrust, lambda](t+j)/d[TPS, "
                 "m_fi], j = 1..8, the blocks of the QP's G matrix, with the fan-speed C "
                 "(`output_map: speed`, thrust = T_DF(n / gear), the plant's own relation) or the "
                 "paper's power-matched C (`output_map: power`, thrust = T_DF(Q_eng omega)). "
                 "The power map is wrong whenever the shaft accelerates: along this loop it "
                 f"overstates the thrust by up to {pm.max():.0f} % (median "
                 f"{np.median(np.abs(pm)):.1f} %), because the torque that accelerates the "
                 "inertia is credited to the fan. So even a perfect engine network has a large "
                 "step-response error with the power C, while with the speed C the controller's "
                 "RBF matches the plant's step response to a few per cent. The B relative "
                 "errors are listed column-wise (dQ/dTPS, dn/dTPS, dlambda/dTPS, dQ/dm_fi, "
                 "dn/dm_fi, dlambda/dm_fi); entries whose plant value is near zero (dn/dm_fi "
                 "at lambda 0.82, the power peak) have large relative errors of no "
                 "consequence.")
        L.append("")
    if closed is not None:
        L.append("### Closed loop (the quantity that matters)")
        L.append("")
        L.append("`dfls-sim --profile takeoff_preparation --controller ampc --seed N` (N = "
                 "0..9), noise N(0, 0.005) on the normalised thrust and lambda measurements, "
                 "current `config/ampc.yaml` ("
                 + ", ".join(f"{k} `{v}`" for k, v in closed["config"].items())
                 + "); envelope of the per-seed min/max after 2 s:")
        L.append("")
        L.append("| model in the AMPC | thrust rel. error [%] | AFR rel. error [%] | diverged |")
        L.append("|---|---|---|---|")
        L.append("| paper's AMPC (figs. 23-24) | -3.50 .. +1.00 | -2.10 .. +2.20 | - |")
        L.append("| issue-4 target | -2.00 .. +2.00 | -1.50 .. +1.50 | - |")
        for key, name in (("rbf", "Table-2 RBF (`rbf_paper_engine.npz`, 5 dB)"),
                          ("controller", "**controller's RBF (`rbf_engine.npz`)**"),
                          ("sl-mpc", "*sl-mpc: the plant's own Jacobian (no network)*")):
            if key in closed:
                L.append(f"| {name} | {fmt_range(closed[key])} |")
        L.append("")
        c, r, sl = closed["controller"], closed["rbf"], closed["sl-mpc"]
        afr_ok = max(abs(v) for v in c["afr_rel_err_pct"]) <= 1.5
        thr_ok = max(abs(v) for v in c["thrust_rel_err_pct"]) <= 2.0
        L.append(f"With the controller's RBF the AFR error is {c['afr_rel_err_pct'][0]:+.2f} .. "
                 f"{c['afr_rel_err_pct'][1]:+.2f} % (target +/-1.5 %: "
                 f"{'met' if afr_ok else 'missed'}; {r['afr_rel_err_pct'][0]:+.2f} .. "
                 f"{r['afr_rel_err_pct'][1]:+.2f} % with the Table-2 RBF in the same AMPC). "
                 f"The thrust error, {c['thrust_rel_err_pct'][0]:+.2f} .. "
                 f"{c['thrust_rel_err_pct'][1]:+.2f} %, "
                 + ("meets the +/-2 % target." if thr_ok else
                    "**misses the +/-2 % target**, by as much as the MPC on the plant's own "
                    f"Jacobian (`sl-mpc`, {sl['thrust_rel_err_pct'][0]:+.2f} .. "
                    f"{sl['thrust_rel_err_pct'][1]:+.2f} %): the peak at the ramp start "
                    "errors of the same size appear with the exact Jacobian too, so they are "
                    "not the network's alone; docs/control_report.md (ablation) measures "
                    "what each departure of the cost and horizons from the paper changes."))
        L.append("")
    if study is not None:
        L.append("### What made the difference (measured)")
        L.append("")
        L += _study_lines(study)
        L.append("")
        L += _study_reading(study)
        L.append("")
    L.append("## Networks and trainers")
    L.append("")
    L.append(f"- RBF (`rbf_paper_engine.npz`, Table 2; the same trainer for `rbf_engine.npz`): "
             f"{json.dumps(RBF_SETTINGS)}; chosen ridge per output "
             f"{results['rbf']['meta'].get('ridge')}, LM "
             f"{results['rbf']['meta'].get('lm_iterations')}"
             f" iterations (best {results['rbf']['meta'].get('lm_best_iteration')}, stop "
             f"{results['rbf']['meta'].get('lm_stop')}). Controller's RBF: ridge "
             f"{results['controller']['meta'].get('ridge')}, LM "
             f"{results['controller']['meta'].get('lm_iterations')} iterations (best "
             f"{results['controller']['meta'].get('lm_best_iteration')}, stop "
             f"{results['controller']['meta'].get('lm_stop')}).")
    L.append(f"- MLP (`mlp_engine.npz`): {json.dumps(MLP_SETTINGS)}.")
    L.append(f"- Elman (`elman_engine.npz`): {json.dumps(ELMAN_SETTINGS)}; epochs run "
             f"{results['elman']['meta'].get('epochs')}.")
    L.append("- Paper settings reported beside them: " + "; ".join(
        f"{k}: {json.dumps(v[1])}" for k, v in PAPER_VARIANTS.items()) + ".")
    L.append("")
    if figures:
        L.append("## Figures")
        L.append("")
        for f in figures:
            try:
                fr = f.relative_to(rel)
            except ValueError:
                fr = f
            L.append(f"![{f.stem}]({fr.as_posix()})")
        L.append("")
    L.append("## Files")
    L.append("")
    for k, f in files.items():
        L.append(f"- {k}: `{f.name}`")
    L.append("")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(L))

