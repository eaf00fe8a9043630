"""dfls_ros is a normal ROS 2 ament_python package: colcon builds it and its scripts run.

Builds the source tree with ``colcon build`` into a temporary build/install space, then, in the
environment that ``source install/setup.bash`` gives (the one ``ros2 run`` uses), checks the
installed layout, that ``dfls_ros`` imports from the install space and finds its config through
the ament index, and runs an installed console script from ``lib/dfls_ros``.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
VENV_BIN = Path(sys.executable).parent

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("colcon_core") is None,
    reason="colcon is not importable (pip install colcon-common-extensions)",
)


def _colcon_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("COLCON_", "AMENT_"))}
    env["PATH"] = f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}"
    env.pop("PYTHONPATH", None)
    return env


def _in_install(install: Path, args: list[str], env: dict[str, str], cwd: Path) -> str:
    """Run ``args`` after sourcing ``install/setup.bash``; return stdout (asserts rc == 0)."""
    cmd = 'source "$0/setup.bash" && exec "$@"'
    res = subprocess.run(
        ["bash", "-c", cmd, str(install), *args],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, f"{args} failed ({res.returncode}):\n{res.stdout}\n{res.stderr}"
    return res.stdout


@pytest.mark.timeout(120)
@pytest.mark.integration
@pytest.mark.slow
def test_colcon_build_and_run_installed_script(tmp_path: Path) -> None:
    colcon = VENV_BIN / "colcon"
    assert colcon.exists(), f"colcon console script not found beside {sys.executable}"
    venv_dir = REPO / ".venv"
    if venv_dir.is_dir() and not (venv_dir / "COLCON_IGNORE").exists():
        # ROS wheels put package.xml files under .venv/share; colcon must not crawl them.
        (venv_dir / "COLCON_IGNORE").touch()
    env = _colcon_env()
    build = subprocess.run(
        [
            str(colcon), "--log-base", str(tmp_path / "log"), "build",
            "--base-paths", str(REPO),
            "--build-base", str(tmp_path / "build"),
            "--install-base", str(tmp_path / "install"),
            "--packages-select", "dfls_ros",
            "--event-handlers", "console_direct-", "console_cohesion+",
        ],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=90,
    )
    assert build.returncode == 0, f"colcon build failed:\n{build.stdout}\n{build.stderr}"

    install = tmp_path / "install"
    prefix = install / "dfls_ros"
    share = prefix / "share" / "dfls_ros"
    assert (share / "package.xml").is_file()
    assert (share / "config" / "bench_interface.yaml").is_file()
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / "dfls_ros"
    assert marker.is_file(), "ament index marker missing: ros2 run would not find dfls_ros"

    # every module of the source tree is installed (a sub-package without __init__.py is not)
    site = next(prefix.glob("lib/python3*/site-packages"))
    missing = sorted(
        str(f.relative_to(REPO))
        for f in (REPO / "dfls_ros").rglob("*.py")
        if "__pycache__" not in f.parts and not (site / f.relative_to(REPO)).is_file()
    )
    assert not missing, f"not installed by colcon (missing __init__.py?): {missing}"

    # run from outside the source tree: the package and its config come from the install space
    probe = (
        "import dfls_ros, dfls_ros.paths as p; "
        "print(dfls_ros.__file__); print(p.config_dir())"
    )
    module_file, config = _in_install(
        install, [sys.executable, "-c", probe], env, tmp_path
    ).split()
    assert Path(module_file).is_relative_to(prefix), module_file
    assert Path(config) == share / "config"

    script = prefix / "lib" / "dfls_ros" / "dfls-plant"
    assert script.is_file(), f"console script not installed where ros2 run looks: {script}"
    out = _in_install(install, [str(script), "--help"], env, tmp_path)
    assert "usage" in out.lower()
