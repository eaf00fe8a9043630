"""Every node of the graph takes its parameters in their types, or exits 2 naming the bad one.

rclpy types a parameter by its default: a params file with ``rate_hz: 10`` for a default of
``10.0`` raised InvalidParameterTypeException out of the node's constructor (a traceback), and
so did a text for a number. Now (nodes/common.py ``declare``) an integer is taken for a float,
and a wrong type is a one-line parameter error with exit code 2.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from proc_utils import output, start_process, stop_process

ROOT = Path(__file__).resolve().parents[1]
#: node -> one float parameter of it
FLOAT_PARAMETER = {"engine_sim": "publish_rate_hz", "fan_sim": "lag_s",
                   "reference_profile": "rate_hz", "ampc_controller": "period_s",
                   "sim_clock": "step_s"}


def _run(node: str, params: str, tmp_path: Path, env: dict[str, str]) -> tuple[int, str]:
    f = tmp_path / f"{node}.yaml"
    f.write_text(f"{node}:\n  ros__parameters:\n{params}")
    proc = start_process([sys.executable, "-m", f"dfls_ros.nodes.{node}", "--ros-args",
                          "--params-file", str(f)], env=env, cwd=ROOT)
    try:
        proc.wait(timeout=60)
    finally:
        stop_process(proc)
    return proc.returncode, output(proc)[1]


@pytest.mark.integration
@pytest.mark.parametrize("node", sorted(FLOAT_PARAMETER))
def test_wrong_type_exits_2_naming_it_and_an_integer_is_a_float(node, ros_env, tmp_path):
    name = FLOAT_PARAMETER[node]
    rc, err = _run(node, f"    {name}: fast\n", tmp_path, ros_env)
    assert rc == 2, err
    assert f"{node}: parameter '{name}' must be a number, got 'fast'" in err, err
    assert "Traceback" not in err, err
    # an integer passes the type check: the node then stops at the typo below it instead
    rc, err = _run(node, f"    {name}: 1\n    no_such_parameter: 1\n", tmp_path, ros_env)
    assert rc == 2 and "unknown parameter(s) ['no_such_parameter']" in err, err


def test_typed_parameter_each_kind() -> None:
    """The rule of common.declare for every kind of default: bool, int, float (an integer is
    taken), str and lists (of a kind; an empty default list takes any list)."""
    from dfls_ros.nodes.common import ParameterError, typed_parameter

    ok = [(True, False, False), (3, 7, 7), (0.5, 2, 2.0), (0.5, 2.5, 2.5), ("a", "b", "b"),
          (["x"], ["y", "z"], ["y", "z"]), ([1.0], [2, 3.5], [2.0, 3.5]), ([], [1, "a"], [1, "a"])]
    for default, value, want in ok:
        got = typed_parameter("p", value, default)
        assert got == want and type(got) is type(want), (default, value, got)
    bad = [(True, 1, "a boolean"), (3, 2.5, "an integer"), (3, True, "an integer"),
           (0.5, "x", "a number"), (0.5, True, "a number"), ("a", 1, "a text"),
           (["x"], "xy", "a list of texts"), ([1.0], [1.0, "a"], "a list of numbers")]
    for default, value, want in bad:
        with pytest.raises(ParameterError, match=f"parameter 'p' must be {want}, got"):
            typed_parameter("p", value, default)


@pytest.mark.integration
@pytest.mark.parametrize("node", ["engine_sim", "fan_sim"])
def test_a_negative_seed_is_a_parameter_error(node, ros_env, tmp_path):
    """seed: -1 reached numpy's generator in the constructor (a ValueError traceback)."""
    rc, err = _run(node, "    seed: -1\n", tmp_path, ros_env)
    assert rc == 2 and "seed" in err and "Traceback" not in err, err
