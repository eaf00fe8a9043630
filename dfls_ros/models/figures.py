"""``dfls-train``'s figures: Figs. 13-15 analogues and the controller network's plots (PNG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dfls_ros.models.data import EngineDataset
from dfls_ros.plots import pyplot, save_figure

__all__ = ["controller_figures", "table2_figures"]


def table2_figures(ds: EngineDataset, results: dict[str, dict], fig_dir: Path) -> list[Path]:
    """Figs. 13-15 analogues: validation prediction vs plant (a) and proportional error (b)."""
    plt = pyplot()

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
        save_figure(fig, path)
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
    save_figure(fig, path)
    paths.append(path)
    return paths


def controller_figures(cds: EngineDataset, results: dict[str, dict], lpv: dict | None,
                        fig_dir: Path) -> list[Path]:
    """The controller's RBF on its test set; associated-network Jacobian vs the plant."""
    plt = pyplot()

    fig_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    labels = ("Q_eng(t+1) [N.m]", "n(t+1) [rad/s]", "lambda(t+1) [-]")
    fig, axes = plt.subplots(3, 1, figsize=(11, 7), sharex=True)
    pt = results["controller"]["pred_test"]
    for k, label in enumerate(labels):
        axes[k].plot(cds.p_test_eval[:, k], "k-", lw=1.2, label="plant")
        axes[k].plot(pt[:, k], "r--", lw=0.8, label="controller RBF")
        axes[k].set_ylabel(label)
    axes[0].legend(fontsize=8)
    axes[0].set_title("Controller's RBF on its independent test set (fresh 'ramps' trajectories)")
    axes[-1].set_xlabel("test sample (0.1 s)")
    fig.tight_layout()
    path = fig_dir / "models_controller_test.png"
    save_figure(fig, path)
    paths.append(path)
    if lpv is None:
        return paths
    t = np.asarray(lpv["t"])
    entries = [((0, 0), "dQ(t+1)/dTPS [N.m/%]"), ((0, 1), "dQ(t+1)/dm_fi [N.m/(g/s)]"),
               ((1, 0), "dn(t+1)/dTPS [(rad/s)/%]"), ((1, 1), "dn(t+1)/dm_fi [(rad/s)/(g/s)]"),
               ((2, 0), "dlambda(t+1)/dTPS [1/%]"), ((2, 1), "dlambda(t+1)/dm_fi [1/(g/s)]"),
               ((1, 2), "dn(t+1)/dn(t) [-]")]
    fig, axes = plt.subplots(4, 2, figsize=(12, 11), sharex=True)
    ax = axes.ravel()
    for a, ((i, j), label) in zip(ax, entries, strict=False):
        f = 1e-3 if j == 1 else 1.0        # per kg/s -> per g/s
        a.plot(t, lpv["plant"]["J"][:, i, j] * f, "k-", lw=2, label="plant (finite diff.)")
        a.plot(t, lpv["rbf"]["J"][:, i, j] * f, "b--", lw=1, label="Table-2 RBF (5 dB)")
        a.plot(t, lpv["controller"]["J"][:, i, j] * f, "r-", lw=1, label="controller RBF")
        a.set_ylabel(label, fontsize=8)
    g = lpv["plant"]["G"][:, -1, 0, 0]
    a = ax[-1]
    a.plot(t, g / 9.80665, "k-", lw=2, label="plant")
    for key, st, lab in (("rbf", "b--", "Table-2 RBF"), ("controller", "r-", "controller RBF")):
        a.plot(t, lpv[key]["G8_speed"][:, 0, 0] / 9.80665, st, lw=1, label=f"{lab}, speed C")
    a.plot(t, lpv["controller"]["G8_power"][:, 0, 0] / 9.80665, "m:", lw=1.2,
           label="controller RBF, power C")
    a.set_ylabel("d thrust(t+8)/dTPS [kgf/%]", fontsize=8)
    a.legend(fontsize=7)
    ax[0].legend(fontsize=7)
    for a in axes[-1]:
        a.set_xlabel("time in the take-off closed loop (sl-mpc, seed 0) [s]")
    fig.suptitle("Associated-network Jacobian (eqs. 15.3-15.4) vs the plant along the closed loop")
    fig.tight_layout()
    path = fig_dir / "models_jacobian_closed_loop.png"
    save_figure(fig, path)
    paths.append(path)
    return paths


