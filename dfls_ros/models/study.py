"""What the controller's RBF needs: training noise, excitation and sample count, measured.

``python -m dfls_ros.models.study [--out docs/figures/models_controller_study.json]`` trains the
RBF (same network and trainer as ``dfls-train``: 25 centres, :data:`~dfls_ros.models.trainers.
RBF_SETTINGS`) on a grid of data settings and measures for each model what the AMPC depends on:

* the step-response error of its LPV model against the plant along the take-off closed loop
  (:func:`dfls_ros.models.lpv_check.compare`, 'speed' and 'power' C of eq. (24));
* the AMPC closed loop (``dfls-sim --profile takeoff_preparation --controller ampc``, current
  ``config/ampc.yaml``) over 10 noise seeds, and with the paper's speed row
  (``speed_row: network``, the network's own speed output) for data seed 0;
* the successive-linearisation MPC (the plant's own Jacobian) on the same cost as yardstick;
* the controller variants of ``dfls-sim`` with both committed RBF files (:func:`run_variants`).

The JSON is read by ``dfls-train`` for the report (``docs/models_report.md``). ~20 min;
``--variants-only`` reruns only the variants (~5 min).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dfls_ros.models.trainers import (
    CLASSES,
    CONTROLLER_DATA,
    DEFAULTS,
    PAPER_TABLE2,
    train_network,
)

__all__ = ["NOISE_READINGS", "VARIANTS", "cases", "closed_loop_10", "main", "run_study",
           "run_variants", "table2_markdown", "table2_study"]


def cases() -> list[tuple[str, dict[str, Any], tuple[int, ...]]]:
    """(name, DataConfig overrides on top of the defaults, data seeds) of every case."""
    c = dict(CONTROLLER_DATA)
    snr = dict(c, noise_std=None)
    return [
        ("paper data 1000, 5 dB on targets (Table 2)", {}, (0,)),
        ("paper data 1000, sensor noise 0.005", dict(noise_on="measured", noise_std=0.005), (0,)),
        ("ramps 2000, 5 dB on targets", dict(snr, noise_on="outputs", snr_db=5.0), (0,)),
        ("ramps 2000, 20 dB on targets", dict(snr, noise_on="outputs", snr_db=20.0), (0,)),
        ("ramps 2000, 20 dB on inputs", dict(snr, noise_on="inputs", snr_db=20.0), (0,)),
        ("ramps 2000, sensor noise 0.02", dict(c, noise_std=0.02), (0,)),
        ("ramps 2000, noise-free", dict(c, noise_std=0.0), (0,)),
        ("ramps 1000, sensor noise 0.005", dict(c, n_samples=1000, n_train=950), (0, 1, 2, 3, 4)),
        ("ramps 2000, sensor noise 0.005 (controller)", dict(c), (0, 1, 2, 3, 4)),
        ("ramps 3000, sensor noise 0.005", dict(c, n_samples=3000, n_train=2850), (0, 1, 2, 3, 4)),
    ]


def closed_loop_10(model: Any, controller: str = "ampc", seeds: Sequence[int] = range(10),
                   ampc_config: Any = None, profile: str = "takeoff_preparation") -> dict:
    """Envelope of the error ranges of ``dfls-sim`` over the noise seeds."""
    from dfls_ros.sim import run_closed_loop

    t, lam, div, rmse = [], [], 0, []
    for s in seeds:
        m = run_closed_loop(profile, controller=controller, seed=int(s), engine_model=model,
                            ampc_config=ampc_config).metrics
        t += [m["thrust_rel_err_pct"]["min"], m["thrust_rel_err_pct"]["max"]]
        lam += [m["afr_rel_err_pct"]["min"], m["afr_rel_err_pct"]["max"]]
        div += int(bool(m["diverged"]))
        rmse.append(m["thrust_rmse_kgf"])
    return {"thrust_rel_err_pct": [float(np.nanmin(t)), float(np.nanmax(t))],
            "afr_rel_err_pct": [float(np.nanmin(lam)), float(np.nanmax(lam))],
            "diverged": div, "seeds": len(list(seeds)),
            "thrust_rmse_kgf_max": float(np.nanmax(rmse))}


def run_study(progress: bool = True) -> dict[str, Any]:
    """Run every case (see the module docstring); JSON-ready dict."""
    from dfls_ros.control.ampc import load_ampc_config
    from dfls_ros.models.data import DataConfig, generate_dataset, plant_factory
    from dfls_ros.models.lpv_check import closed_loop_points, compare

    cfg = load_ampc_config()
    cfg_net = dataclasses.replace(cfg, speed_row="network")
    pts = closed_loop_points()
    out: dict[str, Any] = {
        "generated": time.strftime("%Y-%m-%d %H:%M"),
        "ampc_config": {"output_map": cfg.output_map, "speed_row": cfg.speed_row,
                        "n2": cfg.mpc.n2, "nc": cfg.mpc.nc,
                        "thrust_error": getattr(cfg.mpc, "thrust_error", "absolute")},
        "sl_mpc": closed_loop_10(None, "sl-mpc", ampc_config=cfg),
        "cases": [],
    }
    for name, over, seeds in cases():
        for dseed in seeds:
            t0 = time.perf_counter()
            dcfg = DataConfig(**{**dataclasses.asdict(DataConfig()), **over, "seed": dseed})
            ds = generate_dataset(plant_factory, dcfg)
            model = train_network("rbf", ds, dseed)
            lc = compare({"m": model}, pts)["m"]
            row = {"case": name, "data_seed": dseed, "data": over,
                   "G_err_speed": list(lc["G_err"]["speed"]),
                   "G_err_power": list(lc["G_err"]["power"]),
                   "ampc": closed_loop_10(model, ampc_config=cfg)}
            if dseed == seeds[0]:
                row["ampc_network_speed_row"] = closed_loop_10(model, ampc_config=cfg_net)
            row["seconds"] = round(time.perf_counter() - t0, 1)
            out["cases"].append(row)
            if progress:
                a = row["ampc"]
                te, le = a["thrust_rel_err_pct"], a["afr_rel_err_pct"]
                print(f"{name} [data seed {dseed}]: G speed {row['G_err_speed'][1]:.2f} "
                      f"thrust {te[0]:+.2f}..{te[1]:+.2f} AFR {le[0]:+.2f}..{le[1]:+.2f}"
                      f" div {a['diverged']}", file=sys.stderr, flush=True)
    return out


#: dfls-sim controller variants run with both RBF files (names of control.baselines).
VARIANTS = ("ampc", "ampc-speed-network", "ampc-noest", "ampc-power", "ampc-paper",
            "linear-mpc-paper")


def run_variants(model_files: dict[str, Path], progress: bool = True) -> dict[str, Any]:
    """Each controller variant of :data:`VARIANTS` with each model file, and ``sl-mpc``, on
    the take-off profile (10 noise seeds), plus the AMPC and ``sl-mpc`` with Nc = 8 and with
    N2 = 5 (horizon departures from the paper, measured for docs/control_report.md)."""
    from dfls_ros.control.ampc import load_ampc_config
    from dfls_ros.models.rbf import RBFModel

    cfg = load_ampc_config()
    models = {k: RBFModel.load(v) for k, v in model_files.items()}
    out: dict[str, Any] = {"generated": time.strftime("%Y-%m-%d %H:%M"), "rows": []}
    for ctl in VARIANTS:
        for key, m in models.items():
            out["rows"].append({"controller": ctl, "model": key, **closed_loop_10(m, ctl)})
            if progress:
                print(ctl, key, out["rows"][-1]["thrust_rel_err_pct"],
                      out["rows"][-1]["afr_rel_err_pct"], file=sys.stderr, flush=True)
    for name, mpc in (("Nc = 8", {"nc": 8}), ("N2 = 5", {"n2": 5})):
        c = dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, **mpc))
        out["rows"].append({"controller": f"ampc, {name}", "model": "controller",
                            **closed_loop_10(models["controller"], ampc_config=c)})
        out["rows"].append({"controller": f"sl-mpc, {name}", "model": "-",
                            **closed_loop_10(None, "sl-mpc", ampc_config=c)})
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: run the study and write the JSON."""
    from dfls_ros.paths import repo_root

    ap = argparse.ArgumentParser(prog="python -m dfls_ros.models.study", description=__doc__)
    ap.add_argument("--out", type=Path,
                    default=repo_root() / "docs" / "figures" / "models_controller_study.json")
    ap.add_argument("--variants-only", action="store_true",
                    help="only (re)run the controller variants with the committed model files "
                         "and merge them into --out")
    ap.add_argument("--table2", action="store_true",
                    help="only Table 2 redone (table2_study, ~2 min): JSON to "
                         "docs/figures/models_table2.json and its block in docs/models_report.md")
    args = ap.parse_args(argv)
    if args.table2:
        doc = table2_study()
        fig = repo_root() / "docs" / "figures" / "models_table2.json"
        fig.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
        write_block(repo_root() / "docs" / "models_report.md", table2_markdown(doc),
                    after="## MAPE [%] on the 50 validation samples")
        print(fig)
        return 0
    mdir = repo_root() / "config" / "models"
    files = {"controller": mdir / "rbf_engine.npz", "table2": mdir / "rbf_paper_engine.npz"}
    if args.variants_only:
        res = json.loads(args.out.read_text()) if args.out.is_file() else {}
    else:
        res = run_study()
    res["variants"] = run_variants(files)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1))
    print(args.out)
    return 0



# ------------------------------------------------------------------------ Table 2 redone
#: The readings of the paper's "GWN ... SNR is 5 db" measured side by side (section 3.4 does not
#: say on which signals, nor relative to what power).
NOISE_READINGS: dict[str, str] = {
    "normalised targets": "5 dB on each normalised target, relative to its mean square (the "
                          "committed Table-2 files; MATLAB awgn(x, 5, 'measured') on [-1, 1])",
    "physical targets": "awgn(x, 5) on the targets in physical units (N.m, rad/s, -): MATLAB's "
                        "default assumes 0 dBW signal power, noise std 10^(-5/20) = 0.562",
    "excitation only": "5 dB on the normalised input commands (TPS, fuel) before they reach the "
                       "plant: the data stay exact pairs of what was applied",
    "no noise": "noise-free training data (the model's own error)",
}
TABLE2_WINDOWS = 5
TABLE2_WINDOW_LEN = 50
TABLE2_BEGIN, TABLE2_END = "<!-- table2_study:begin -->", "<!-- table2_study:end -->"


def _windows(n: int, k: int = TABLE2_WINDOWS, w: int = TABLE2_WINDOW_LEN) -> list[int]:
    """Start indices of ``k`` validation windows of ``w`` samples spread evenly over ``n``."""
    return [int(round(i * (n - w) / (k - 1))) for i in range(k)]


def _persist(h: np.ndarray, p: np.ndarray, q_prev: np.ndarray) -> np.ndarray:
    """Persistence prediction of p(t+1): [Q(t), n(t), lambda(t)]."""
    return np.column_stack([q_prev, h[:, 2], h[:, 3]])


def _excitation_noise_pairs(cfg: Any, snr_db: float) -> tuple[np.ndarray, np.ndarray]:
    """The Table-2 excitation with 5 dB on its normalised commands, simulated: clean pairs."""
    from dfls_ros.models.data import add_noise, excite, make_pairs, plant_factory, simulate

    rng = np.random.default_rng(cfg.seed)
    plant = plant_factory(cfg.seed)
    u, _ = excite(rng, cfg.n_samples, cfg, plant)
    lo = np.array([cfg.tps_limits[0], cfg.fuel_limits[0]])
    hi = np.array([cfg.tps_limits[1], cfg.fuel_limits[1]])
    z = 2.0 * (u - lo) / (hi - lo) - 1.0
    zn, _ = add_noise(z, snr_db, np.random.default_rng([cfg.seed, 11]))
    un = np.clip(lo + (zn + 1.0) * 0.5 * (hi - lo), lo, hi)
    return make_pairs(simulate(plant_factory(cfg.seed), un, cfg.dt))


def _noisy_training(reading: str, h: np.ndarray, p: np.ndarray, ins: Any, outs: Any,
                    seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised (z, y) training samples of ``h, p`` under one reading of 5 dB."""
    from dfls_ros.models.data import add_noise

    z, y = ins.transform(h), outs.transform(p)
    rng = np.random.default_rng([seed, 5])
    if reading == "normalised targets":
        y, _ = add_noise(y, 5.0, rng)
    elif reading == "physical targets":
        y = outs.transform(p + 10.0 ** (-5.0 / 20.0) * rng.standard_normal(p.shape))
    return z, y


def table2_study(seed: int = 0, kinds: Sequence[str] = ("rbf", "mlp", "elman"),
                 progress: bool = True) -> dict[str, Any]:
    """Table 2 redone: validation windows spread over the data + the independent test set,
    the readings of 5 dB side by side, skill against persistence, the torque error's anatomy.

    For each reading and network: :data:`TABLE2_WINDOWS` windows of 50 samples spread over the
    1000-sample trajectory, each validated by a network trained on the other 950 (noise-free
    validation targets); the paper's split (the last 50) is the last window. The test set (4
    fresh trajectories, 1000 samples) is predicted by the network trained on the first 950.
    Skill = 1 - MAPE / MAPE of persistence (p(t+1) = [Q(t), n(t), lambda(t)]) on the same
    samples.
    """
    from dfls_ros.models.base import mape
    from dfls_ros.models.data import DataConfig, generate_dataset, plant_factory

    t_start = time.perf_counter()
    cfg = DataConfig(seed=seed)
    ds = generate_dataset(plant_factory, cfg)
    h_all = np.vstack([ds.h_train, ds.h_val])
    p_all = np.vstack([ds.p_train, ds.p_val])
    ins, outs = ds.in_scaler, ds.out_scaler
    w = cfg.test_warmup
    h_test, p_test = ds.h_test, ds.p_test
    q_prev_test = np.concatenate([p[w - 1:-1, 0] for p in p_test])  # Q(t) of each sample
    pt_eval = np.vstack([p[w:] for p in p_test])
    ht_eval = np.vstack([h[w:] for h in h_test])
    persist_test = mape(pt_eval, _persist(ht_eval, pt_eval, q_prev_test))
    out: dict[str, Any] = {"generated": time.strftime("%Y-%m-%d %H:%M"), "seed": seed,
                           "paper": {k: list(v) for k, v in PAPER_TABLE2.items()},
                           "windows": _windows(len(h_all)), "window_len": TABLE2_WINDOW_LEN,
                           "readings": {}, "persistence_test": persist_test.tolist()}

    def fit(kind: str, z: np.ndarray, y: np.ndarray) -> Any:
        return CLASSES[kind].fit(z, y, ins, outs, seed=seed, **dict(DEFAULTS[kind]))

    def predict(kind: str, m: Any, h_ctx: np.ndarray, h_eval: np.ndarray) -> np.ndarray:
        if kind == "elman":  # carry the context through the preceding samples
            return m.predict(np.vstack([h_ctx, h_eval]))[len(h_ctx):]
        return m.predict(h_eval)

    for reading in NOISE_READINGS:
        if reading == "excitation only":
            h_r, p_r = _excitation_noise_pairs(cfg, 5.0)
            noise = "no noise"
        else:
            h_r, p_r = h_all, p_all
            noise = reading
        rows: dict[str, Any] = {}
        for kind in kinds:
            wins = []
            for s0 in out["windows"]:
                idx = np.r_[0:s0, s0 + TABLE2_WINDOW_LEN:len(h_r)]
                z, y = _noisy_training(noise, h_r[idx], p_r[idx], ins, outs, seed)
                m = fit(kind, z, y)
                sl = slice(s0, s0 + TABLE2_WINDOW_LEN)
                pred = predict(kind, m, h_r[:s0], h_r[sl])
                qp = p_r[s0 - 1:s0 + TABLE2_WINDOW_LEN - 1, 0] if s0 > 0 else np.r_[
                    p_r[0, 0], p_r[:TABLE2_WINDOW_LEN - 1, 0]]
                per = mape(p_r[sl], _persist(h_r[sl], p_r[sl], qp))
                e = mape(p_r[sl], pred)
                wins.append({"start": s0, "mape": e.tolist(), "persistence": per.tolist(),
                             "torque_range": [float(p_r[sl, 0].min()),
                                              float(p_r[sl, 0].max())]})
            z, y = _noisy_training(noise, h_r[:cfg.n_train], p_r[:cfg.n_train], ins, outs, seed)
            m = fit(kind, z, y)
            pt = np.vstack([predict(kind, m, hh[:w], hh[w:]) for hh in h_test])
            e_test = mape(pt_eval, pt)
            last = predict(kind, m, h_r[:cfg.n_train], h_r[cfg.n_train:])
            rows[kind] = {"windows": wins, "test": e_test.tolist(),
                          "paper_window": mape(p_r[cfg.n_train:], last).tolist(),
                          "skill_test": (1.0 - e_test / persist_test).tolist()}
            if kind == "rbf" and reading in ("normalised targets", "no noise"):
                rows[kind]["anatomy"] = _torque_anatomy(h_r[cfg.n_train:], p_r[cfg.n_train:],
                                                        last)
            if progress:
                mw = np.mean([x["mape"] for x in wins], axis=0)
                print(f"table2 {reading} {kind}: windows mean {np.round(mw, 2)} test "
                      f"{np.round(e_test, 2)}", file=sys.stderr, flush=True)
        out["readings"][reading] = rows
    out["seconds"] = round(time.perf_counter() - t_start, 1)
    return out


def _torque_anatomy(h: np.ndarray, p: np.ndarray, pred: np.ndarray) -> dict[str, Any]:
    """Where the torque MAPE of the paper's window comes from: input levels, the segment of
    constant inputs with the largest share, its TPS / lambda and mean error."""
    ape = np.abs(pred[:, 0] - p[:, 0]) / np.abs(p[:, 0])
    key = np.round(h[:, 0], 3)
    seg_start = np.r_[0, np.nonzero(np.diff(key) != 0)[0] + 1]
    seg_end = np.r_[seg_start[1:], len(h)]
    segs = []
    for a, b in zip(seg_start, seg_end, strict=True):
        segs.append({"samples": int(b - a), "tps": float(h[a, 0]),
                     "tps_before": float(h[a - 1, 0]) if a > 0 else None,
                     "lambda_mean": float(np.mean(p[a:b, 2])),
                     "share_pct": float(100.0 * ape[a:b].sum() / ape.sum()),
                     "mean_err_nm": float(np.mean(pred[a:b, 0] - p[a:b, 0]))})
    big = max(segs, key=lambda s: s["share_pct"])
    return {"mape": float(100.0 * ape.mean()), "torque_range": [float(p[:, 0].min()),
                                                               float(p[:, 0].max())],
            "levels": len(segs), "largest": big,
            "mape_without_largest": float(100.0 * np.mean(np.concatenate(
                [ape[a:b] for a, b, s in zip(seg_start, seg_end, segs, strict=True)
                 if s is not big]))) if len(segs) > 1 else None}


def table2_markdown(doc: dict[str, Any]) -> str:
    """The generated Table-2 block of docs/models_report.md; every figure from ``doc``."""
    lab = ("torque", "speed", "AFR")
    k, wl = len(doc["windows"]), doc["window_len"]
    L = [TABLE2_BEGIN, f"## Table 2 redone: {k} validation windows, the readings of 5 dB, "
         "skill against persistence", "",
         f"*Generated by `python -m dfls_ros.models.study --table2` ({doc['generated']}, data "
         f"seed {doc['seed']}, {doc['seconds']:.0f} s); every number in this section comes "
         "from that run.*", "",
         f"Validation: {k} windows of {wl} samples spread over the 1000-sample trajectory "
         f"(starts {', '.join(str(s) for s in doc['windows'])}; the last is the paper's split), "
         "each predicted by a network trained on the other 950 samples; MAPE mean over the "
         "windows and, in brackets, the worst window. Test: the independent 1000 samples, "
         "network trained on the first 950. Skill: 1 - MAPE / MAPE of persistence "
         "(p(t+1) = [Q(t), n(t), lambda(t)]) on the test set: > 0 beats 'no change'.", "",
         "Readings of \"GWN ... SNR is 5 db\" (section 3.4):", ""]
    for r, txt in NOISE_READINGS.items():
        L.append(f"- *{r}*: {txt}.")
    pt = doc["persistence_test"]
    L += ["", "| reading | network | windows torque / speed / AFR [%] | test torque / speed / "
          "AFR [%] | test skill torque / speed / AFR | paper |", "|---|---|---|---|---|---|"]
    for r, rows in doc["readings"].items():
        for kind, row in rows.items():
            mw = np.mean([w["mape"] for w in row["windows"]], axis=0)
            xw = np.max([w["mape"] for w in row["windows"]], axis=0)
            win = " / ".join(f"{a:.2f} ({b:.2f})" for a, b in zip(mw, xw, strict=True))
            te = " / ".join(f"{a:.2f}" for a in row["test"])
            sk = " / ".join(f"{a:+.2f}" for a in row["skill_test"])
            pap = " / ".join(f"{a:.2f}" for a in doc["paper"][kind])
            L.append(f"| {r} | {kind.upper() if kind != 'elman' else 'Elman'} | {win} | {te} | "
                     f"{sk} | {pap} |")
    L += [f"| - | persistence | - | {' / '.join(f'{a:.2f}' for a in pt)} | 0 | - |", ""]
    # which reading reaches the paper's RBF figures
    paper = doc["paper"]["rbf"]
    for i, name in enumerate(lab):
        rb = {r: rows["rbf"] for r, rows in doc["readings"].items() if "rbf" in rows}
        win = [r for r, row in rb.items()
               if np.mean([w["mape"][i] for w in row["windows"]]) <= paper[i]]
        tst = [r for r, row in rb.items() if row["test"][i] <= paper[i]]
        L.append(f"- RBF {name}, the paper's {paper[i]:.2f} %: reached on the window mean with "
                 + (", ".join(f"*{h}*" for h in win) if win else "no reading")
                 + "; on the test set with "
                 + (", ".join(f"*{h}*" for h in tst) if tst else "no reading") + ".")
    an = doc["readings"].get("normalised targets", {}).get("rbf", {}).get("anatomy")
    cl = doc["readings"].get("no noise", {}).get("rbf", {}).get("anatomy")
    if an:
        big = an["largest"]
        L += ["", "**The torque error of the paper's window** (the last 50 samples, RBF, "
              f"*normalised targets*): torque {an['torque_range'][0]:.1f} .. "
              f"{an['torque_range'][1]:.1f} N.m over {an['levels']} input levels, MAPE "
              f"{an['mape']:.2f} %. The level with the largest share, TPS "
              + (f"{big['tps_before']:.1f} -> " if big["tps_before"] is not None else "")
              + f"{big['tps']:.1f} % at lambda {big['lambda_mean']:.2f} ({big['samples']} "
              f"samples), carries {big['share_pct']:.0f} % of the summed percentage error, "
              f"mean error {big['mean_err_nm']:+.1f} N.m; without it the MAPE is "
              + (f"{an['mape_without_largest']:.2f} %." if an["mape_without_largest"]
                 is not None else "n/a.")
              + (f" Trained on noise-free data the same window gives {cl['mape']:.2f} %." if cl
                 else "")
              + " Whether the noise or the model's structure causes it is read off the two "
              "figures: the torque error that remains without any noise is the model's "
              "(Q_eng(t+1) depends on manifold, wall-film and delay states the four inputs do "
              "not carry)."]
    L.append(TABLE2_END)
    return "\n".join(L)


def write_block(path: Path, block: str, begin: str = TABLE2_BEGIN, end: str = TABLE2_END,
                after: str | None = None) -> None:
    """Replace the generated block of ``path`` (or insert it before the heading ``after``)."""
    text = path.read_text() if path.exists() else ""
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + block + rest.split(end, 1)[1]
    elif after and after in text:
        i = text.index(after)
        text = text[:i] + block + "\n\n" + text[i:]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
