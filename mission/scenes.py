"""Scene files and the bundled scenes: the I/O side of :mod:`planner.scene`."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

from planner.errors import SceneError

if TYPE_CHECKING:
    from planner.scene import Scene

# planner.scene (numpy) is loaded by the functions that parse a scene, not by a listing

__all__ = ["bundled_scenes", "load_scene", "read_scene_text"]


def bundled_scenes() -> dict[str, str]:
    """Names of the scenes shipped in the package, with their one-line descriptions."""
    out = {}
    folder = resources.files("mission") / "data" / "scenes"
    for entry in sorted(folder.iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".json"):
            data = json.loads(entry.read_text())
            out[entry.name[: -len(".json")]] = data.get("description", "")
    return out


def read_scene_text(text: str, *, source: str, max_cells: int | None = None) -> Scene:
    """Parse scene JSON text; errors name ``source``."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise SceneError("scene", f"{source} is not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    name = Path(source).stem if source else ""
    from planner.scene import DEFAULT_MAX_CELLS, scene_from_dict

    return scene_from_dict(data, max_cells=DEFAULT_MAX_CELLS if max_cells is None else max_cells, name=name)


def load_scene(ref: str, *, max_cells: int | None = None) -> Scene:
    """A scene from a file path or a bundled scene's name (see ``vantage scenes``)."""
    path = Path(ref)
    if path.is_file():
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise SceneError("scene", f"cannot read {ref}: {e}") from None
        return read_scene_text(text, source=ref, max_cells=max_cells)
    folder = resources.files("mission") / "data" / "scenes"
    entry = folder / f"{ref}.json"
    if entry.is_file():
        return read_scene_text(entry.read_text(), source=f"{ref}.json", max_cells=max_cells)
    names = ", ".join(bundled_scenes())
    raise SceneError("scene", f"{ref!r} is neither a file nor a bundled scene (bundled: {names})")
