"""The mission service: Zenoh scene in, replanning on change, approval, flight out."""

# private names the tests reach, re-exported where they were before the split
from .core import _QUALITY_CACHE as _QUALITY_CACHE
from .core import MissionService, TetherTrack, plan_job
from .core import _cells_between as _cells_between
from .core import _derive_scene as _derive_scene

__all__ = ["MissionService", "TetherTrack", "plan_job"]
