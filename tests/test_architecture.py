"""The house imports only downward (docs/architecture.md).

planner <- vehicle <- mission <- ui <- bench <- vantage (the CLI): each package may import
itself, the packages below it, and third-party or standard-library modules, never one
above it, and that holds for imports inside functions too. Only vehicle/ speaks MAVLink
(mavsdk, pymavlink), and only a ROS bridge module (one named ``ros_bridge``:
mission/ros_bridge.py) may import rclpy or a ROS 2 message package.

The graph is read from the source with :mod:`ast`, without importing anything: every
``import``/``from ... import`` at any depth (relative ones resolved) and every
``importlib.import_module("...")`` / ``__import__("...")`` with a literal name.
"""

from __future__ import annotations

import ast
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: The layers, lowest first: each may import only itself and the ones before it.
LAYERS = ("planner", "vehicle", "mission", "ui", "bench", "vantage")
#: Our own top-level packages that no layer may import at all.
NEVER = ("tests",)
#: Third-party modules only one room may import: module -> predicate on the importer.
MAVLINK = ("mavsdk", "pymavlink")
ROS = ("rclpy", "rcl_interfaces", "builtin_interfaces", "std_msgs", "std_srvs", "geometry_msgs", "nav_msgs",
       "diagnostic_msgs")


def module_name(path: Path, root: Path = ROOT) -> tuple[str, bool]:
    """``(dotted module name, is a package __init__)`` of a source file under ``root``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    is_package = parts[-1] == "__init__"
    if is_package:
        parts.pop()
    return ".".join(parts), is_package


def imports(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """``(line, absolute module name)`` of every import in the file, at any depth."""
    module, is_package = module_name(path, root)
    package = module if is_package else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            found.append((node.lineno, target))
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if name in ("import_module", "__import__"):
                found.append((node.lineno, node.args[0].value))
    return sorted(found)


def _is_ros_bridge(module: str) -> bool:
    return "ros_bridge" in module.split(".")


def violations(root: Path = ROOT) -> list[str]:
    """One line per forbidden import: ``file:line imports X (why)``."""
    out = []
    for layer in LAYERS:
        allowed = LAYERS[: LAYERS.index(layer) + 1]
        rule = f"{layer} may import only {', '.join(allowed)} and third-party/stdlib modules"
        for path in sorted((root / layer).rglob("*.py")):
            module, _ = module_name(path, root)
            where = path.relative_to(root).as_posix()
            for line, target in imports(path, root):
                top = target.partition(".")[0]
                if (top in LAYERS and top not in allowed) or top in NEVER:
                    out.append(f"{where}:{line} imports {target} ({rule})")
                elif top in MAVLINK and layer != "vehicle":
                    out.append(f"{where}:{line} imports {target} (only vehicle/ may import {', '.join(MAVLINK)})")
                elif top in ROS and not _is_ros_bridge(module):
                    out.append(f"{where}:{line} imports {target} "
                               "(only a ros_bridge module may import rclpy and the ROS 2 messages)")
    return out


def test_every_layer_has_sources():
    """The check is not vacuous: every layer is there and has imports to look at."""
    for layer in LAYERS:
        files = list((ROOT / layer).rglob("*.py"))
        assert files, f"no sources under {layer}/"
        assert any(imports(p) for p in files), f"no imports found under {layer}/"


def test_layers_import_only_downward():
    found = violations()
    assert not found, "imports against the layer order (docs/architecture.md):\n" + "\n".join(found)


def _write(root: Path, rel: str, text: str) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))


@pytest.fixture
def house(tmp_path):
    for layer in LAYERS:
        _write(tmp_path, f"{layer}/__init__.py", "")
    return tmp_path


def test_the_check_sees_back_imports_at_any_depth(house):
    """The checker itself: a function-level import, a relative import that climbs out of
    its package, a dynamic import and a MAVLink import in the wrong room are all found;
    downward, own-package and third-party imports are not."""
    _write(house, "planner/a.py", """\
        import numpy
        from . import b
        from .b import c

        def f():
            import ui.app
            return ui.app
        """)
    _write(house, "planner/sub/__init__.py", "from .x import y\n")
    _write(house, "planner/sub/x.py", """\
        from .. import b
        from ..b import c
        from . import y
        """)
    _write(house, "mission/m.py", """\
        import importlib
        import zenoh
        from planner import scene
        from vehicle.link import VehicleLink

        class S:
            def run(self):
                from pymavlink import mavutil
                return importlib.import_module("vantage.cli")
        """)
    _write(house, "vehicle/v.py", "import mavsdk\nfrom planner.scene import Scene\n")
    _write(house, "ui/u.py", "import rclpy\nfrom mission import protocol\nfrom nav_msgs.msg import Path\n")
    _write(house, "mission/ros_bridge.py", "import rclpy\n")
    assert violations(house) == [
        "planner/a.py:6 imports ui.app (planner may import only planner and third-party/stdlib modules)",
        "mission/m.py:8 imports pymavlink (only vehicle/ may import mavsdk, pymavlink)",
        "mission/m.py:9 imports vantage.cli (mission may import only planner, vehicle, mission and "
        "third-party/stdlib modules)",
        "ui/u.py:1 imports rclpy (only a ros_bridge module may import rclpy and the ROS 2 messages)",
        "ui/u.py:3 imports nav_msgs.msg (only a ros_bridge module may import rclpy and the ROS 2 messages)",
    ]
    assert imports(house / "planner/sub/x.py", house) == [(1, "planner"), (2, "planner.b"), (3, "planner.sub")]
    assert imports(house / "planner/sub/__init__.py", house) == [(1, "planner.sub.x")]
