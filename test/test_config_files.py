"""Every shipped config file with one value wrong (each leaf and section x each of
config_fuzz.WRONG_VALUES): its loader accepts it or answers with its own ValueError, never
another exception. (config/ampc.yaml: test_control_ampc; node parameter files:
test_node_parameters.)"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from config_fuzz import unexpected_errors

from dfls_ros.drivers.supervisor import SupervisorConfig
from dfls_ros.interface import BenchInterface, InterfaceError
from dfls_ros.paths import config_dir, config_file
from dfls_ros.plant import load_plant_params
from dfls_ros.profiles import ProfileError, profile_from_dict


def _yaml(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


def test_bench_interface_contract() -> None:
    tree = _yaml(config_file("bench_interface.yaml"))
    assert unexpected_errors(tree, lambda t: BenchInterface(t, "fuzz"), InterfaceError) == []
    with pytest.raises(InterfaceError, match="topics must be a list"):
        BenchInterface(dict(tree, topics=3), "fuzz")
    with pytest.raises(InterfaceError, match="version must be an integer"):
        BenchInterface(dict(tree, version=None), "fuzz")


PROFILES = sorted(p.stem for p in (config_dir() / "profiles").glob("*.yaml"))


@pytest.mark.parametrize("name", PROFILES)
def test_profiles(name: str) -> None:
    tree = _yaml(config_dir() / "profiles" / f"{name}.yaml")
    assert unexpected_errors(tree, lambda t: profile_from_dict(t, "fuzz"), ProfileError) == []


def test_plant_parameter_overrides_and_scenarios(tmp_path: Path) -> None:
    """Three groups of the plant file as overrides of itself (the whole file takes ~9 s), and
    three scenarios (one with a schedule)."""
    plant = _yaml(config_file("plant.yaml"))
    trees = {"plant.yaml": {g: {k: e["value"] for k, e in plant[g].items()}
                            for g in ("ambient", "fan", "actuators")}}
    for n in ("thin_air", "step_thin_air", "hot_altitude_worn"):
        trees[n] = _yaml(config_dir() / "scenarios" / f"{n}.yaml")
    for name, tree in trees.items():
        load_plant_params(overrides=tree)  # unmutated, it loads: each mutant tests its value
        bad = unexpected_errors(tree, lambda t: load_plant_params(overrides=t))
        assert bad == [], (name, bad)


def test_supervisor_limits() -> None:
    from dataclasses import asdict

    tree = asdict(SupervisorConfig())
    assert unexpected_errors(tree, SupervisorConfig.from_mapping) == []
