"""The tree's architecture, checked from the source: no import circles, no ROS below the nodes.

Both rules read every ``import`` statement, function-level ones included: a circle dodged by
importing inside a function is still a circle (two modules that cannot be read apart).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "dfls_ros"
#: the plain-numpy layers (physics, models, control): no ROS, no node code
ROS_FREE = ("dfls_ros.plant", "dfls_ros.models", "dfls_ros.control")
ROS_PACKAGES = ("rclpy", "rcl_interfaces", "rosidl_runtime_py", "rosbag2_py",
                "ament_index_python", "std_msgs", "sensor_msgs", "geometry_msgs",
                "diagnostic_msgs", "rosgraph_msgs", "builtin_interfaces", "lifecycle_msgs",
                "std_srvs", "trajectory_msgs", "dfls_ros.nodes", "dfls_ros.live")


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PACKAGE.rglob("*.py")):
        name = ".".join(p.relative_to(ROOT).with_suffix("").parts)
        out[name.removesuffix(".__init__")] = p
    return out


def _imports(path: Path) -> set[str]:
    """Every module name an import statement of the file names (absolute imports only)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the package's modules it imports (a package's ``__init__`` is not followed
    into its submodules: importing ``dfls_ros.models`` is an edge to the package only)."""
    return {m: {n for n in _imports(p) if n in modules and n != m} for m, p in modules.items()}


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def test_circles_finds_a_circle_dodged_by_a_function_level_import() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert circles(graph) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_the_package_has_no_import_circle() -> None:
    found = circles(import_graph(_modules()))
    assert found == [], f"import circles (move what both need into a module of its own): {found}"


@pytest.mark.parametrize("layer", ROS_FREE)
def test_physics_models_and_control_import_no_ros(layer: str) -> None:
    bad = {}
    for m, p in _modules().items():
        if m == layer or m.startswith(layer + "."):
            hits = sorted(n for n in _imports(p)
                          if any(n == r or n.startswith(r + ".") for r in ROS_PACKAGES))
            if hits:
                bad[m] = hits
    assert bad == {}, f"ROS imports below the nodes: {bad}"


def test_importing_those_layers_loads_no_ros_at_run_time() -> None:
    """The import statements above are direct ones; this imports every module of the plain
    layers in a fresh interpreter and checks that nothing of ROS came along indirectly."""
    import subprocess
    import sys

    mods = [m for m in _modules() if any(m == layer or m.startswith(layer + ".")
                                         for layer in ROS_FREE)]
    code = ("import importlib, sys\n"
            f"for m in {mods!r}:\n    importlib.import_module(m)\n"
            f"roots = {tuple(r.split('.')[0] for r in ROS_PACKAGES if '.' not in r)!r}\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in roots"
            " or m.startswith(('dfls_ros.nodes', 'dfls_ros.live')))\n"
            "print(' '.join(bad))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"ROS modules loaded: {out.stdout[:400]}"
