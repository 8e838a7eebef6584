"""The mission service (``vantage serve``): Zenoh scene in, replanning on change,
approval, flight out. docs/mission.md describes the behaviour, docs/protocol.md the wire.

The rooms, each a module:

* :mod:`~mission.service.core` - :class:`MissionService`: the life cycle, the journal and
  the publications, the inputs, the restart; it wires the others together.
* :mod:`~mission.service.scene` - the scene in force (:class:`~.scene.SceneState`: the
  map's fields and its Scene, built once per map; the POI; the rewards) and the thread
  that checks ``map``, ``poi`` and ``rewards`` messages before they are committed.
* :mod:`~mission.service.safety` - the modelled tether (:class:`TetherTrack`), the path
  and route checks, pose plausibility, the battery and deviation watch, the safety hold.
* :mod:`~mission.service.planning` - :func:`plan_job` (runs in the worker, with the
  viewpoint-quality cache), the worker and its budget (:class:`~.planning.PlanningWorker`)
  and the service's planning loop.
* :mod:`~mission.service.commands` - commands decoded, checked, done or refused, answered;
  approval and rejection.
* :mod:`~mission.service.flight` - the flight as the service sequences it (take-off, path,
  hold, return along the flown path, landing).
* :mod:`~mission.service.link` - the vehicle link: connecting, settling, its events.
* :mod:`~mission.service.resume` - reading the journal back after a restart.

Objects own the state that separates cleanly (``SceneState``, ``PlanningWorker``,
``TetherTrack``, what :func:`~.resume.read_back` returns); the parts that act on the
mission as a whole (commands, flight, safety, planning loop, link) are mixins of
:class:`MissionService`, as they share its state machine, plans and vehicle link.
"""

from .core import MissionService
from .planning import _QUALITY_CACHE as _QUALITY_CACHE  # the tests empty it
from .planning import plan_job
from .safety import TetherTrack
from .safety import _cells_between as _cells_between  # the tests check it
from .scene import derive_scene

_derive_scene = derive_scene  # its name before the split; the tests check it

__all__ = ["MissionService", "TetherTrack", "plan_job"]
