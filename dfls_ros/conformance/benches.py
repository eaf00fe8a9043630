"""``--launch sim|device``: start the project's own bench side (no controller) for the kit.

The processes are started the way ``dfls-bench`` starts them (:mod:`dfls_ros.launch`): the
simulated bench's ``engine_sim`` + ``fan_sim`` nodes with their configs in real time, or the
device bench (``bench_device`` + ``bench_driver``) through ``dfls-bench``'s own device wiring,
so its link settings (ports, keys) stay the launcher's.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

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
    children: list[launch.Child] = []
    try:
        if kind == "device":
            # _start_device starts bench_device, then bench_driver, and returns both only at
            # the end: each child is recorded as it starts, so a Ctrl-C (or an error) between
            # the two does not leave bench_device running
            with _recording(children):
                return launch._start_device(args, env, run_dir, "", pdir, (5.0, 0.0011))
        overrides = {
            "engine_sim": {"use_sim_time": False, "lockstep": False, "seed": seed},
            "fan_sim": {"use_sim_time": False, "lockstep": False, "seed": seed + 1000},
        }
        for name in launch.BENCH_NODES:
            files = [config_dir() / f"{name}.yaml",
                     launch._write_params(pdir / f"{name}.yaml", name, overrides[name])]
            children.append(launch.start_child(
                name, launch.node_argv(f"dfls_ros.nodes.{name}", files), env, logs))
    except BaseException:  # Ctrl-C too: nothing started is left running
        stop_bench(children)
        raise
    return children


@contextmanager
def _recording(into: list[launch.Child]) -> Iterator[None]:
    """While active, every :func:`dfls_ros.launch.start_child` call (looked up in the launch
    module by ``_start_device``) appends its child to ``into``."""
    original = launch.start_child

    def start_child(*a: Any, **kw: Any) -> launch.Child:
        child = original(*a, **kw)
        into.append(child)
        return child

    launch.start_child = start_child
    try:
        yield
    finally:
        launch.start_child = original


def stop_bench(children: list[launch.Child]) -> list[int | None]:
    """Stop in reverse start order (the device bench: the driver disarms first)."""
    return [launch.stop_child(c) for c in reversed(children)]


def check_alive(children: list[launch.Child]) -> str:
    """'' while every process runs, else which one exited and the tail of its log."""
    for c in children:
        if c.proc.poll() is not None:
            return f"{c.name} exited with code {c.proc.returncode}:\n{c.tail()}"
    return ""
