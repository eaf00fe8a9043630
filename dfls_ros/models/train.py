"""``dfls-train``: generate plant data, train the RBF / MLP / Elman engine networks, report.

Paper section 3.4: 1000 samples (950 training, 50 validation) at 0.1 s, signals normalised to
[-1, 1], Gaussian white noise at 5 dB SNR on the training samples; MAPE of torque, speed and AFR
(Table 2) and prediction / proportional-error plots (Figs. 13-15). Also an independent test set
of fresh trajectories (different seed) that no training step sees.

Writes ``config/models/{rbf,mlp,elman}_engine.npz`` (the default trainer of each network),
``docs/models_report.md`` and ``docs/figures/models_*.png``. ``--json`` prints the MAPE tables.

The trainers used for the committed files are :data:`RBF_SETTINGS`, :data:`MLP_SETTINGS` and
:data:`ELMAN_SETTINGS`; :func:`train_network` is what the reproducibility test calls.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dfls_ros.models.base import EngineModel, mape
from dfls_ros.models.data import DataConfig, EngineDataset, generate_dataset, plant_factory
from dfls_ros.models.elman import ElmanModel
from dfls_ros.models.mlp import MLPModel
from dfls_ros.models.rbf import RBFModel

__all__ = [
    "ELMAN_SETTINGS",
    "MLP_SETTINGS",
    "PAPER_TABLE2",
    "RBF_SETTINGS",
    "evaluate",
    "main",
    "train_network",
]

#: Paper Table 2, MAPE [%] on the validation data: (torque, speed, AFR).
PAPER_TABLE2: dict[str, tuple[float, float, float]] = {
    "mlp": (0.81, 1.08, 0.95),
    "rbf": (0.49, 0.20, 1.13),
    "elman": (1.44, 1.62, 1.92),
}
OUTPUT_LABELS = ("torque", "speed", "afr")

#: Default trainers (these produce the committed model files).
RBF_SETTINGS: dict[str, Any] = dict(
    n_centres=25, r_neighbours=3, width_scale=1.0, output_terms="linear", prior="persistence",
    ridge="gcv", refine=True, max_iter=60, val_fraction=0.15,
)
MLP_SETTINGS: dict[str, Any] = dict(n_hidden=26, method="lm", max_epochs=200, val_fraction=0.15)
ELMAN_SETTINGS: dict[str, Any] = dict(
    n_hidden=12, method="adam", lr=0.01, goal=1e-4, max_epochs=1000, n_chunks=10,
    val_fraction=0.15, patience=100,
)
#: The paper's own settings (reported beside the defaults; not saved).
PAPER_VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "rbf_eq15": ("rbf", dict(RBF_SETTINGS, output_terms="none", prior="none")),
    "mlp_paper_gd": ("mlp", dict(n_hidden=26, method="gd", lr=0.1, goal=1e-4, max_epochs=1000)),
    "elman_paper_gd": ("elman", dict(n_hidden=12, method="gd", lr=0.01, goal=1e-4,
                                     max_epochs=1000, n_chunks=10)),
}
CLASSES: dict[str, type[EngineModel]] = {"rbf": RBFModel, "mlp": MLPModel, "elman": ElmanModel}
DEFAULTS: dict[str, dict[str, Any]] = {
    "rbf": RBF_SETTINGS, "mlp": MLP_SETTINGS, "elman": ELMAN_SETTINGS,
}


def train_network(
    kind: str, ds: EngineDataset, seed: int, settings: dict[str, Any] | None = None,
    progress: Any = None,
) -> EngineModel:
    """Train one network of ``kind`` on the dataset's normalised noisy training samples."""
    cls = CLASSES[kind]
    kw = dict(DEFAULTS[kind] if settings is None else settings)
    meta = {"seed": seed, "data": ds.summary(), "training": {"settings": dict(kw)}}
    return cls.fit(ds.z_train, ds.y_train, ds.in_scaler, ds.out_scaler, seed=seed, meta=meta,
                   progress=progress, **kw)


def _predict_sets(model: EngineModel, ds: EngineDataset) -> tuple[np.ndarray, np.ndarray]:
    """Predictions on the validation samples and on the test set (after warm-up)."""
    if isinstance(model, ElmanModel):
        # validation follows the training sequence: carry the context through it (clean inputs)
        pv = model.predict(np.vstack([ds.h_train, ds.h_val]))[ds.h_train.shape[0]:]
        w = ds.config.test_warmup
        pt = np.vstack([model.predict(h)[w:] for h in ds.h_test])
    else:
        pv = model.predict(ds.h_val)
        pt = model.predict(ds.h_test_eval)
    return pv, pt


def evaluate(model: EngineModel, ds: EngineDataset) -> dict[str, Any]:
    """MAPE [%] (torque, speed, AFR) on validation and test, plus the predictions."""
    pv, pt = _predict_sets(model, ds)
    span = ds.out_scaler.hi - ds.out_scaler.lo

    def nmae(p: np.ndarray, q: np.ndarray) -> dict[str, float]:
        v = 100.0 * np.mean(np.abs(q - p), axis=0) / span
        return dict(zip(OUTPUT_LABELS, v.tolist(), strict=True))

    return {
        "validation": dict(zip(OUTPUT_LABELS, mape(ds.p_val, pv).tolist(), strict=True)),
        "test": dict(zip(OUTPUT_LABELS, mape(ds.p_test_eval, pt).tolist(), strict=True)),
        "nmae_validation": nmae(ds.p_val, pv),
        "nmae_test": nmae(ds.p_test_eval, pt),
        "pred_val": pv,
        "pred_test": pt,
    }


def persistence(ds: EngineDataset) -> dict[str, Any]:
    """'No change' baseline n(t+1) = n(t), lambda(t+1) = lambda(t) (no torque prediction)."""
    out = {}
    span = ds.out_scaler.hi - ds.out_scaler.lo
    for name, h, p in (("validation", ds.h_val, ds.p_val), ("test", ds.h_test_eval,
                                                             ds.p_test_eval)):
        e = mape(p[:, 1:], h[:, 2:])
        out[name] = {"torque": None, "speed": float(e[0]), "afr": float(e[1])}
        n = 100.0 * np.mean(np.abs(p[:, 1:] - h[:, 2:]), axis=0) / span[1:]
        out[f"nmae_{name}"] = {"torque": None, "speed": float(n[0]), "afr": float(n[1])}
    return out


# ---------------------------------------------------------------------- figures and report
def _figures(ds: EngineDataset, results: dict[str, dict], fig_dir: Path) -> list[Path]:
    """Figs. 13-15 analogues: validation prediction vs plant (a) and proportional error (b)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    t = np.arange(ds.p_val.shape[0])
    names = (("fig13_torque", "Engine torque Q_eng [N.m]"),
             ("fig14_speed", "Engine speed n [rad/s]"),
             ("fig15_afr", "Normalised AFR lambda [-]"))
    styles = {"mlp": ("MLP", "tab:blue", "s"), "rbf": ("RBF", "tab:red", "o"),
              "elman": ("Elman", "tab:green", "^")}
    paths = []
    for k, (fname, label) in enumerate(names):
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
        ax1.plot(t, ds.p_val[:, k], "k-", lw=2, label="plant (MVEM)")
        for kind, (lab, col, mk) in styles.items():
            pv = results[kind]["pred_val"][:, k]
            ax1.plot(t, pv, color=col, marker=mk, ms=3, lw=0.8, ls="--", label=lab)
            pe = 100.0 * (pv - ds.p_val[:, k]) / ds.p_val[:, k]
            ax2.plot(t, pe, color=col, marker=mk, ms=3, lw=0.8, label=lab)
        ax1.set_xlabel("validation sample (0.1 s)")
        ax1.set_ylabel(label)
        ax1.set_title("a) prediction results")
        ax1.legend(fontsize=8)
        ax2.axhline(0.0, color="k", lw=0.5)
        ax2.set_xlabel("validation sample (0.1 s)")
        ax2.set_ylabel("proportional error [%]")
        ax2.set_title("b) PE of prediction results")
        ax2.legend(fontsize=8)
        fig.tight_layout()
        path = fig_dir / f"models_{fname}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    # test-set overview (RBF vs plant)
    fig, axes = plt.subplots(3, 1, figsize=(11, 7), sharex=True)
    pt = results["rbf"]["pred_test"]
    for k, (_, label) in enumerate(names):
        axes[k].plot(ds.p_test_eval[:, k], "k-", lw=1.2, label="plant")
        axes[k].plot(pt[:, k], "r--", lw=0.8, label="RBF")
        axes[k].set_ylabel(label.split(" [")[0])
    axes[0].legend(fontsize=8)
    axes[0].set_title("Independent test set (fresh trajectories, concatenated)")
    axes[-1].set_xlabel("test sample (0.1 s)")
    fig.tight_layout()
    path = fig_dir / "models_test_rbf.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    paths.append(path)
    return paths


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def _table(rows: list[tuple[str, dict, tuple | None]]) -> list[str]:
    lines = ["| network | torque | speed | AFR | paper Table 2 (torque / speed / AFR) |",
             "|---|---|---|---|---|"]
    for name, r, paper in rows:
        ptxt = " / ".join(f"{p:.2f}" for p in paper) if paper else ""
        lines.append(f"| {name} | {_fmt(r['torque'])} | {_fmt(r['speed'])} | {_fmt(r['afr'])} |"
                     f" {ptxt} |")
    return lines


def _write_report(path: Path, ds: EngineDataset, results: dict, timings: dict,
                  sensitivity: list[dict], figures: list[Path], args: argparse.Namespace,
                  files: dict[str, Path]) -> None:
    s = ds.summary()
    cfg = ds.config
    rel = path.parent
    L: list[str] = []
    L.append("# Engine network models: training report")
    L.append("")
    L.append(f"Generated by `dfls-train --seed {args.seed} --snr-db {args.snr_db:g}` "
             "(dfls_ros/models/train.py). Paper: section 3.4, Table 2, Figs. 13-15.")
    L.append("")
    L.append("## Data")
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
                + " N.m / rad/s / - in physical units." if sig else ""))
    L.append("")
    L.append("## MAPE [%] on the 50 validation samples (the paper's Table 2 basis)")
    L.append("")
    rows = [(f"{k.upper() if k != 'elman' else 'Elman'} (default trainer)",
             results[k]["validation"], PAPER_TABLE2[k]) for k in ("mlp", "rbf", "elman")]
    rows += [("RBF, pure eq. (15) LW*phi", results["rbf_eq15"]["validation"], None),
             ("MLP, paper GD lr 0.1", results["mlp_paper_gd"]["validation"], None),
             ("Elman, paper GD lr 0.01", results["elman_paper_gd"]["validation"], None),
             ("persistence n(t+1)=n(t)", results["persistence"]["validation"], None)]
    L += _table(rows)
    L.append("")
    L.append(f"## MAPE [%] on the independent test set ({ds.p_test_eval.shape[0]} samples)")
    L.append("")
    L += _table([(n, results[k]["test"], p) for (n, _, p), k in zip(
        rows, ("mlp", "rbf", "elman", "rbf_eq15", "mlp_paper_gd", "elman_paper_gd",
               "persistence"), strict=True)])
    L.append("")
    L.append("Normalised mean absolute error, 100 mean|p - p_hat| / (max - min of p over the "
             "1000 samples) [%], which unlike MAPE does not blow up where the brake torque is "
             "near zero (idle, decelerations):")
    L.append("")
    names = ("mlp", "rbf", "elman", "rbf_eq15", "mlp_paper_gd", "elman_paper_gd", "persistence")
    L.append("| network | validation torque / speed / AFR | test torque / speed / AFR |")
    L.append("|---|---|---|")
    for (n, _, _), k in zip(rows, names, strict=True):
        v, t = results[k]["nmae_validation"], results[k]["nmae_test"]
        L.append(f"| {n} | {_fmt(v['torque'])} / {_fmt(v['speed'])} / {_fmt(v['afr'])} | "
                 f"{_fmt(t['torque'])} / {_fmt(t['speed'])} / {_fmt(t['afr'])} |")
    L.append("")
    L.append("## Targets")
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
        L.append("- **Torque near zero.** The running envelope includes idle and throttle-down "
                 "transients where the brake torque is 1-5 N.m (torque range in the data "
                 f"{s['p_min'][0]:.2g}..{s['p_max'][0]:.3g} N.m): an absolute error of 1 N.m "
                 "there is 20-100 %, which dominates the torque MAPE; the NMAE table shows the "
                 "error relative to the range.")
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
             f"{timings['variants']:.1f} s. Data generation: {timings['data']:.1f} s.")
    L.append("")
    if sensitivity:
        L.append("## Noise sensitivity (RBF default trainer, same data, other SNR)")
        L.append("")
        L.append("| SNR [dB] | validation torque / speed / AFR | test torque / speed / AFR |")
        L.append("|---|---|---|")
        for row in sensitivity:
            v, t = row["validation"], row["test"]
            L.append(f"| {row['snr_db']:g} | {v['torque']:.2f} / {v['speed']:.2f} / "
                     f"{v['afr']:.2f} | {t['torque']:.2f} / {t['speed']:.2f} / {t['afr']:.2f} |")
        L.append("")
    L.append("## Networks and trainers")
    L.append("")
    L.append(f"- RBF (`rbf_engine.npz`): {json.dumps(RBF_SETTINGS)}; chosen ridge per output "
             f"{results['rbf']['meta'].get('ridge')}, LM "
             f"{results['rbf']['meta'].get('lm_iterations')}"
             f" iterations (best {results['rbf']['meta'].get('lm_best_iteration')}, stop "
             f"{results['rbf']['meta'].get('lm_stop')}).")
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


# ---------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="dfls-train",
        description="Generate plant data, train the RBF/MLP/Elman engine networks, write the "
                    "model files, the report and figures (paper section 3).",
    )
    ap.add_argument("--seed", type=int, default=0, help="data, noise and training seed (0)")
    ap.add_argument("--snr-db", type=float, default=5.0,
                    help="SNR of the training-sample noise in dB (paper 5; 'inf' = none)")
    ap.add_argument("--noise-on", choices=("outputs", "inputs", "both"), default="outputs",
                    help="which normalised training signals get the noise (outputs)")
    ap.add_argument("--out-dir", type=Path, default=None,
                    help="model directory (default config/models; with --quick: not written)")
    ap.add_argument("--report", type=Path, default=None,
                    help="markdown report (default docs/models_report.md; --quick: none)")
    ap.add_argument("--figures-dir", type=Path, default=None,
                    help="figure directory (default: docs/figures next to the report)")
    ap.add_argument("--json", action="store_true", help="print the MAPE tables as JSON")
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: short test set, fewer epochs, no sensitivity sweep, no "
                         "figures; writes models/report only where given explicitly")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``dfls-train``."""
    args = _parser().parse_args(argv)
    from tqdm import tqdm

    from dfls_ros.paths import repo_root

    root = repo_root()
    out_dir = args.out_dir if args.out_dir is not None else (
        None if args.quick else root / "config" / "models")
    report = args.report if args.report is not None else (
        None if args.quick else root / "docs" / "models_report.md")
    fig_dir = args.figures_dir if args.figures_dir is not None else (
        report.parent / "figures" if report is not None else None)

    cfg = DataConfig(seed=args.seed, snr_db=args.snr_db, noise_on=args.noise_on)
    if args.quick:
        cfg.n_test_traj, cfg.test_len = 1, 100
    elman_set = dict(ELMAN_SETTINGS)
    variants = {k: (kind, dict(v)) for k, (kind, v) in PAPER_VARIANTS.items()}
    if args.quick:
        elman_set["max_epochs"] = 150
        variants["mlp_paper_gd"][1]["max_epochs"] = 200
        variants["elman_paper_gd"][1]["max_epochs"] = 100
    steps = ["data", "rbf", "mlp", "elman", *variants] + ([] if args.quick else ["sensitivity"])
    bar = tqdm(total=len(steps), desc="dfls-train", unit="step", disable=args.no_progress,
               file=sys.stderr)
    timings: dict[str, float] = {}
    results: dict[str, dict] = {}

    bar.set_postfix_str("plant data")
    t0 = time.perf_counter()
    ds = generate_dataset(plant_factory, cfg)
    timings["data"] = time.perf_counter() - t0
    bar.update()

    models: dict[str, EngineModel] = {}
    for kind in ("rbf", "mlp", "elman"):
        bar.set_postfix_str(f"training {kind}")
        t0 = time.perf_counter()
        settings = elman_set if kind == "elman" else DEFAULTS[kind]
        m = train_network(kind, ds, args.seed, settings)
        timings[kind] = time.perf_counter() - t0
        models[kind] = m
        results[kind] = evaluate(m, ds)
        results[kind]["meta"] = m.meta.get("training", {})
        m.meta["mape_percent"] = {"validation": results[kind]["validation"],
                                  "test": results[kind]["test"]}
        bar.update()
    timings["total_default"] = timings["rbf"] + timings["mlp"] + timings["elman"]
    t_var = time.perf_counter()
    for name, (kind, settings) in variants.items():
        bar.set_postfix_str(f"training {name}")
        t0 = time.perf_counter()
        m = train_network(kind, ds, args.seed, settings)
        timings[name] = time.perf_counter() - t0
        results[name] = evaluate(m, ds)
        results[name]["meta"] = m.meta.get("training", {})
        bar.update()
    timings["variants"] = time.perf_counter() - t_var
    results["persistence"] = persistence(ds)

    sensitivity: list[dict] = []
    if not args.quick:
        bar.set_postfix_str("noise sensitivity")
        for snr in (5.0, 10.0, 20.0, 30.0, math.inf):
            dcfg = DataConfig(**{**cfg.__dict__, "snr_db": snr})
            d2 = _renoise(ds, dcfg)
            r = evaluate(train_network("rbf", d2, args.seed), d2)
            sensitivity.append({"snr_db": snr, "validation": r["validation"], "test": r["test"]})
        bar.update()
    bar.close()

    files: dict[str, Path] = {}
    if out_dir is not None:
        for kind, m in models.items():
            files[kind] = m.save(Path(out_dir) / f"{kind}_engine.npz")
    figures: list[Path] = []
    if fig_dir is not None and not args.quick:
        figures = _figures(ds, results, Path(fig_dir))
    if report is not None:
        _write_report(Path(report), ds, results, timings, sensitivity, figures, args, files)

    table = {
        "seed": args.seed,
        "snr_db": args.snr_db,
        "noise_on": args.noise_on,
        "paper_table2": {k: dict(zip(OUTPUT_LABELS, v, strict=True))
                         for k, v in PAPER_TABLE2.items()},
        "validation": {k: r["validation"] for k, r in results.items()},
        "test": {k: r["test"] for k, r in results.items()},
        "nmae_validation": {k: r["nmae_validation"] for k, r in results.items()},
        "nmae_test": {k: r["nmae_test"] for k, r in results.items()},
        "train_time_s": {k: round(v, 3) for k, v in timings.items()},
        "sensitivity_rbf": sensitivity,
        "files": {k: str(v) for k, v in files.items()},
    }
    if args.json:
        print(json.dumps(table, indent=2, default=lambda o: None if o is None else str(o)))
    else:
        for split in ("validation", "test"):
            print(f"MAPE [%] on {split}: torque / speed / AFR")
            for k, r in results.items():
                v = r[split]
                print(f"  {k:16s} {_fmt(v['torque']):>6} {_fmt(v['speed']):>6} "
                      f"{_fmt(v['afr']):>6}")
    return 0


def _renoise(ds: EngineDataset, cfg: DataConfig) -> EngineDataset:
    """The same clean data with the training-sample noise redrawn at ``cfg.snr_db``."""
    from dataclasses import replace

    from dfls_ros.models.data import add_noise

    z = ds.in_scaler.transform(ds.h_train)
    y = ds.out_scaler.transform(ds.p_train)
    nrng = np.random.default_rng([cfg.seed, 5])
    if cfg.noise_on in ("outputs", "both"):
        y, _ = add_noise(y, cfg.snr_db, nrng)
    if cfg.noise_on in ("inputs", "both"):
        z, _ = add_noise(z, cfg.snr_db, nrng)
    return replace(ds, config=cfg, z_train=z, y_train=y)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
