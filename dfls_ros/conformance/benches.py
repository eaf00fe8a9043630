"""``--launch sim|device``: start the project's own bench side (no controller) for the kit.

The processes are started the way ``dfls-bench`` starts them (:mod:`dfls_ros.launch`): the
simulated bench's ``engine_sim`` + ``fan_sim`` nodes with their configs in real time, or the
device bench (``bench_device`` + ``bench_driver``) through ``dfls-bench``'s own device wiring,
so its link settings (ports, keys) stay the launcher's.
"""

from __future__ import annotations

from pathlib import Path

from dfls_ros import launch
from dfls_ros.paths import config_dir

KINDS = ("sim", "device")


def start_bench(kind: str, env: dict[str, str], run_dir: Path, seed: int = 0
                ) -> list[launch.Child]:
    """Start the bench side ``kind``; logs and params under ``run_dir``. Raises
    :class:`dfls_ros.launch.LaunchError` if it cannot."""
    if kind not in KINDS:
        raise launch.LaunchError(f"--launch must be one of {KINDS}, got {kind!r}")
    args = launch.build_parser().parse_args(["--bench", kind, "--seed", str(seed),
                                             "--no-record", "--no-progress"])
    logs, pdir = run_dir / "logs", run_dir / "params"
    logs.mkdir(parents=True, exist_ok=True)
    pdir.mkdir(parents=True, exist_ok=True)
    if kind == "device":
        return launch._start_device(args, env, run_dir, "", pdir, (5.0, 0.0011))
    overrides = {
        "engine_sim": {"use_sim_time": False, "lockstep": False, "seed": seed},
        "fan_sim": {"use_sim_time": False, "lockstep": False, "seed": seed + 1000},
    }
    children = []
    try:
        for name in launch.BENCH_NODES:
            files = [config_dir() / f"{name}.yaml",
                     launch._write_params(pdir / f"{name}.yaml", name, overrides[name])]
            children.append(launch.start_child(
                name, launch.node_argv(f"dfls_ros.nodes.{name}", files), env, logs))
    except BaseException:  # Ctrl-C too: nothing started is left running
        stop_bench(children)
        raise
    return children


def stop_bench(children: list[launch.Child]) -> list[int | None]:
    """Stop in reverse start order (the device bench: the driver disarms first)."""
    return [launch.stop_child(c) for c in reversed(children)]


def check_alive(children: list[launch.Child]) -> str:
    """'' while every process runs, else which one exited and the tail of its log."""
    for c in children:
        if c.proc.poll() is not None:
            return f"{c.name} exited with code {c.proc.returncode}:\n{c.tail()}"
    return ""
