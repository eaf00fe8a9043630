"""``dfls-plant``: the offline plant demo (no ROS).

Prints the steady-state envelope over the TPS x fuel box and a step response, optionally draws
the envelope figure used in ``docs/plant.md``.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from dfls_ros.plant.dfls import DFLSPlant
from dfls_ros.plant.params import load_plant_params
from dfls_ros.plots import pyplot, save_figure
from dfls_ros.units import KGF, rad_s_to_rpm

TPS_GRID = (5.0, 10.0, 15.0, 20.0, 30.0, 45.0, 60.0, 75.0, 90.0)
FUEL_GRID = (0.0011, 0.0018, 0.0025, 0.0033, 0.0040, 0.0048, 0.0055)


def envelope(plant: DFLSPlant, tps_grid=TPS_GRID, fuel_grid=FUEL_GRID) -> dict[str, np.ndarray]:
    """Steady-state thrust [N], lambda, speed [rad/s], brake power [W] over the input box."""
    shape = (len(tps_grid), len(fuel_grid))
    out = {k: np.zeros(shape) for k in ("thrust", "lambda", "speed", "power")}
    for i, tps in enumerate(tps_grid):
        for j, fuel in enumerate(fuel_grid):
            ss = plant.steady_state((tps, fuel))
            out["thrust"][i, j] = ss.thrust
            out["lambda"][i, j] = ss.lambda_
            out["speed"][i, j] = ss.engine_speed
            out["power"][i, j] = ss.brake_power
    return out


def plot_envelope(plant: DFLSPlant, path: str) -> None:
    """Contour figure of thrust [kgf] and lambda over TPS [%] x fuel [g/s] (edge units)."""
    plt = pyplot()

    tps = np.linspace(5.0, 90.0, 24)
    fuel = np.linspace(0.0011, 0.0055, 20)
    env = envelope(plant, tps, fuel)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    for ax, key, label, levels in (
        (axes[0], "thrust", "thrust T_DF [kgf]", [5, 10, 20, 40, 60, 80, 100, 120, 140, 160]),
        (axes[1], "lambda", "normalised AFR lambda [-]", [0.5, 0.6, 0.68, 0.82, 1.0, 1.1, 1.26,
                                                           1.4, 1.6]),
    ):
        data = env[key] / KGF if key == "thrust" else env[key]
        cs = ax.contourf(fuel * 1e3, tps, data, levels=40, cmap="viridis")
        cl = ax.contour(fuel * 1e3, tps, data, levels=levels, colors="w", linewidths=0.8)
        ax.clabel(cl, fmt="%g", fontsize=8)
        fig.colorbar(cs, ax=ax, label=label)
        ax.set_xlabel("fuel injection m_fi [g/s]")
        ax.set_ylabel("throttle TPS [%]")
        ax.set_title(f"steady-state {label}")
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="dfls-plant",
        description="Offline DFLS plant demo: steady-state envelope and a step response "
                    "(SI inside; printed in kgf, rpm, %% at this edge).")
    parser.add_argument("--plant-params", help="YAML file overriding config/plant.yaml values")
    parser.add_argument("--figure", help="write the steady-state envelope figure (PNG) here")
    parser.add_argument("--json", action="store_true", help="print the envelope as JSON")
    parser.add_argument("--step", nargs=4, type=float, metavar=("TPS0", "FUEL0", "TPS1", "FUEL1"),
                        default=(10.0, 0.0012, 30.0, 0.0033),
                        help="step response from (TPS0 %%, FUEL0 kg/s) to (TPS1, FUEL1)")
    args = parser.parse_args(argv)
    try:
        plant = DFLSPlant(load_plant_params(overrides=args.plant_params))
    except ValueError as exc:
        print(f"dfls-plant: {exc}", file=sys.stderr)
        return 2
    env = envelope(plant)
    if args.json:
        print(json.dumps({"tps_pct": list(TPS_GRID), "fuel_kg_s": list(FUEL_GRID),
                          "thrust_kgf": (env["thrust"] / KGF).round(2).tolist(),
                          "lambda": env["lambda"].round(3).tolist()}))
    else:
        print("steady-state thrust [kgf] / lambda; rows TPS [%], columns fuel [g/s]")
        print("TPS  " + "".join(f"{f * 1e3:>12.2f}" for f in FUEL_GRID))
        for i, tps in enumerate(TPS_GRID):
            cells = "".join(f"{env['thrust'][i, j] / KGF:7.1f}/{env['lambda'][i, j]:4.2f}"
                            for j in range(len(FUEL_GRID)))
            print(f"{tps:4.0f} {cells}")
        u0, u1 = tuple(args.step[:2]), tuple(args.step[2:])
        plant.reset(u0)
        print(f"\nstep {u0} -> {u1} at t=0 (every 0.5 s):")
        for k in range(1, 61):
            out = plant.step(u1, 0.1)
            if k % 5 == 0:
                print(f"t={out.t:4.1f}s thrust={out.thrust / KGF:6.1f} kgf "
                      f"lambda={out.lambda_:5.3f} n={rad_s_to_rpm(out.engine_speed):6.0f} rpm "
                      f"Q={out.engine_torque:5.1f} N.m")
    if args.figure:
        plot_envelope(plant, args.figure)
        print(f"envelope figure: {args.figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
