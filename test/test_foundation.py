"""Package foundation: runtime paths, the interface table generator, and the README's copy."""

from __future__ import annotations

from pathlib import Path

import pytest

from dfls_ros import __version__, interface_table, paths

REPO = Path(__file__).resolve().parent.parent


def test_version_matches_package_xml() -> None:
    assert f"<version>{__version__}</version>" in (REPO / "package.xml").read_text()


def test_config_dir_prefers_source_tree() -> None:
    assert paths.config_dir() == REPO / "config"
    assert paths.repo_root() == REPO
    assert paths.config_file("bench_interface.yaml") == REPO / "config" / "bench_interface.yaml"


def test_config_file_errors_name_the_problem() -> None:
    with pytest.raises(FileNotFoundError, match="no_such_file.yaml"):
        paths.config_file("no_such_file.yaml")
    with pytest.raises(ValueError, match="relative"):
        paths.config_file("/etc/passwd")
    with pytest.raises(ValueError, match="relative"):
        paths.config_file("../package.xml")


def test_bags_dir_default_and_override(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("DFLS_BAGS_DIR", raising=False)
    assert paths.bags_dir() == REPO / "bags"
    monkeypatch.setenv("DFLS_BAGS_DIR", str(tmp_path))
    assert paths.bags_dir() == tmp_path


_SPEC = {
    "topics": [
        {
            "name": "/a",
            "type": "std_msgs/msg/Float64",
            "direction": "bench_to_controller",
            "rate_hz": 20.0,
            "qos": "sensor",
            "signals": [
                {"name": "x", "field": "data", "unit": "N", "meaning": "a | b"},
                {"name": "y", "field": "data", "unit": "1", "meaning": "second"},
            ],
        }
    ]
}


def test_render_one_row_per_signal_and_escapes_pipes() -> None:
    table = interface_table.render(_SPEC).splitlines()
    assert len(table) == 2 + 2
    assert table[2].startswith("| `/a` | `std_msgs/msg/Float64` | bench_to_controller | 20.0 |")
    assert "a \\| b" in table[2]
    assert table[3].startswith("|  |  |  |  |  | `y` |")


def test_render_rejects_stray_keys_from_unquoted_yaml() -> None:
    bad = {"topics": [{"name": "/a", "signals": [{"name": "x", "meaning": "m", "eq. (2)": None}]}]}
    with pytest.raises(ValueError, match=r"eq\. \(2\)"):
        interface_table.render(bad)


def test_splice_replaces_only_the_marked_block() -> None:
    doc = f"head\n{interface_table.BEGIN}\nold\n{interface_table.END}\ntail\n"
    new = interface_table.splice(doc, "T\n")
    assert new == f"head\n{interface_table.BEGIN}\nT\n{interface_table.END}\ntail\n"
    with pytest.raises(ValueError, match="markers"):
        interface_table.splice("no markers", "T\n")


def test_readme_interface_table_is_current() -> None:
    """README's table is generated from config/bench_interface.yaml and must match it."""
    assert interface_table.main(["--check", str(REPO / "README.md")]) == 0
