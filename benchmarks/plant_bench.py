"""Plant speed as a multiple of real time (issue 2 target: >= 200x at dt = 0.1 s). Prints JSON.

Runs 100 s of bench time (1000 steps of 0.1 s, random input steps every 2 s) several times and
reports the best and median, plus the accuracy check used by the tests (halved internal step).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from dfls_ros.plant import DFLSPlant, load_plant_params


def run(plant: DFLSPlant, steps: int = 1000, dt: float = 0.1) -> tuple[float, np.ndarray]:
    rng = np.random.default_rng(0)
    inputs = [(rng.uniform(5, 90), rng.uniform(0.0011, 0.0055)) for _ in range(steps // 20 + 1)]
    plant.reset((10.0, 0.0012))
    rows = []
    t0 = time.perf_counter()
    for k in range(steps):
        o = plant.step(inputs[k // 20], dt)
        rows.append((o.thrust, o.lambda_, o.engine_speed, o.engine_torque))
    return time.perf_counter() - t0, np.array(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true",
                    help="tiny run (10 s of bench time, once) to check the benchmark works")
    a = ap.parse_args()
    steps, repeats = (100, 1) if a.smoke else (1000, 5)
    params = load_plant_params()
    plant = DFLSPlant(params)
    t_init = time.perf_counter()
    DFLSPlant(params)
    t_init = time.perf_counter() - t_init
    times = [run(plant, steps)[0] for _ in range(repeats)]
    _, coarse = run(plant, steps)
    fine_plant = DFLSPlant(load_plant_params(
        overrides={"integration": {"h_max": params.integration.h_max / 2}}))
    _, fine = run(fine_plant, steps)
    span = fine.max(axis=0) - fine.min(axis=0)
    err = (np.max(np.abs(coarse - fine), axis=0) / span).tolist()
    bench_s = steps * 0.1
    print(json.dumps({
        "smoke": a.smoke,
        "bench_time_s": bench_s,
        "dt_s": 0.1,
        "h_max_s": params.integration.h_max,
        "wall_s_best": min(times),
        "wall_s_median": statistics.median(times),
        "realtime_factor_best": bench_s / min(times),
        "realtime_factor_median": bench_s / statistics.median(times),
        "target_realtime_factor": 200.0,
        "halved_step_max_diff_over_range": dict(zip(
            ["thrust", "lambda", "engine_speed", "engine_torque"], err, strict=True)),
        "startup_s (fan maps)": t_init,
    }, indent=2))


if __name__ == "__main__":
    main()
