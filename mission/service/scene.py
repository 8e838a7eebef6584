"""The scene in force and the inputs that change it (``map``, ``poi``, ``rewards``).

:class:`SceneState` owns the map (the fields it came in, for the journal and the
``scene`` topic; the Scene built from them once per map, for everything else), the
point of interest and the rewards. :class:`SceneInputs` checks the messages that
change them in a thread of their own, one at a time and in the order they arrived; only
the commit (:meth:`SceneState.commit`: journal, then the service publishes and replans)
runs on the loop. A bad message changes nothing.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import functools
import logging

import numpy as np

from planner.errors import SceneError

from .. import protocol as P

log = logging.getLogger("mission.service")

#: Input topics that change the scene: checked off the loop, in the order they arrived.
_SCENE_TOPICS = ("map", "poi", "rewards")
#: Bytes of map, POI and rewards messages that may wait to be checked; more are refused
#: (``busy``): a flood must not fill the memory while the checker works through it.
_SCENE_BACKLOG_BYTES = 64_000_000


class SceneState:
    """The scene in force: the map, the point of interest and the rewards.

    The map is kept in two forms. ``map_fields`` are the fields as received (with the
    service's risk and reward tunables), which the journal stores and the ``scene`` topic
    publishes; :attr:`base` is the Scene built from them, once per map, which every check,
    conversion and plan derives from (:meth:`derive`) instead of parsing the map again (a
    1000 x 1000 map takes about 0.3 s to parse). Setting ``map_fields`` drops the built
    Scene, so the two forms never disagree.
    """

    def __init__(self):
        self._map_fields: dict | None = None
        self._base = None
        self._at_home = None
        self.map_hash: str | None = None
        self.poi = None
        self.rewards: np.ndarray | None = None

    @property
    def map_fields(self) -> dict | None:
        """The map in force as received (None before the first map)."""
        return self._map_fields

    @map_fields.setter
    def map_fields(self, fields: dict | None) -> None:
        self._map_fields = fields
        self._base = None
        self._at_home = None

    @property
    def base(self):
        """The map in force as a Scene (its own start, no POI or rewards), built once per
        map: the checks and conversions that need it share this one. Do not modify it."""
        if self._base is None:
            self._base = build_base(self._map_fields)
        return self._base

    def set_map(self, fields: dict, digest: str | None, base=None) -> None:
        """Make ``fields`` (journal blob ``digest``) the map in force; ``base`` is its
        Scene when it was built already (by the checker, or by the resume)."""
        self.map_fields, self.map_hash = fields, digest
        if base is not None:
            self._base = base

    def derive(self, *, start=None, poi=None, rewards=None, contacts=None, bound_contacts=None, reserve=None,
               anchor=None, max_cells: int):
        """The map in force with this start, POI, rewards and tether shape
        (:func:`derive_scene`)."""
        return derive_scene(self.base, self._map_fields, start=start, poi=poi, rewards=rewards, contacts=contacts,
                            bound_contacts=bound_contacts, reserve=reserve, anchor=anchor, max_cells=max_cells)

    def at_home(self, cell):
        """The map in force with the vehicle's home ``cell`` as its start (and the
        tether's anchor, when the map names none): the scene that the tether track and
        the flown path are laid on. Built once per map and home."""
        cell = tuple(int(c) for c in cell)
        key = (self.map_hash, id(self._base), cell)
        if self._at_home is None or self._at_home[0] != key:
            self._at_home = (key, self.derive(start=cell, max_cells=10**9))
        return self._at_home[1]

    def snapshot(self) -> dict:
        """What the checker thread needs of the scene in force (it reads nothing else)."""
        return {"map_fields": self._map_fields, "base": self.base if self._map_fields is not None else None,
                "poi": self.poi, "rewards": self.rewards}

    def commit(self, journal, record, map_fields=None, poi=None, rewards=None, *, base=None, drop_rewards=False,
               drop_poi: str = "") -> list[str]:
        """Make a checked update (:func:`check_scene_input`) the scene in force: store the
        map and rewards in the ``journal`` and ``record`` the ``scene`` entry (and a
        ``poi_dropped`` before it). Returns what changed (``map``, ``poi``, ``rewards``);
        nothing is recorded when nothing did."""
        new_rewards = rewards if rewards is not None else (None if drop_rewards else self.rewards)
        changed = []
        if drop_poi and self.poi is not None:
            record("poi_dropped", {"reason": drop_poi, "poi": P.poi_to_payload(self.poi)})
            self.poi = None
            changed.append("poi")
        if map_fields is not None:
            digest = journal.put_blob("map", map_fields)
            if digest != self.map_hash:
                changed.append("map")
            self.set_map(map_fields, digest, base)
        if poi is not None:
            if poi != self.poi:
                changed.append("poi")
            self.poi = poi
        if rewards is not None or (new_rewards is None and self.rewards is not None):
            if rewards is not None:
                changed.append("rewards")
            self.rewards = new_rewards
        if not changed:
            return changed
        rewards_hash = journal.put_blob("rewards", self.rewards.tolist()) if self.rewards is not None else None
        record("scene", {
            "changed": changed, "map": self.map_hash, "rewards": rewards_hash,
            "poi": P.poi_to_payload(self.poi) if self.poi is not None else None,
        })
        return changed


class SceneInputs:
    """Map, POI and rewards messages waiting to be checked, and the thread that checks them.

    Parameters
    ----------
    scene : SceneState
    config : ServiceConfig
    accept : callable
        ``accept(**update)``, on the loop, for each good message (the keyword arguments of
        :meth:`SceneState.commit`).
    reject : callable
        ``reject(topic, error, size)``, on the loop, for each bad one.
    tasks, closers : list
        The service's tasks (cancelled at shutdown) and closers, to which the checking task
        and the checker thread are added when the first message arrives.
    """

    def __init__(self, scene: SceneState, config, accept, reject, tasks: list, closers: list):
        self.scene = scene
        self.config = config
        self._accept = accept
        self._reject = reject
        self._tasks = tasks
        self._closers = closers
        self._queue: asyncio.Queue | None = None  # waiting to be checked, in order
        self._bytes = 0
        self._checker = None  # the thread that decodes and checks them

    def put(self, topic: str, raw: bytes) -> None:
        """Queue a map, POI or rewards message (on the loop).

        Raises
        ------
        ProtocolError
            ``busy`` when too many bytes of earlier messages still wait.
        """
        if self._bytes + len(raw) > _SCENE_BACKLOG_BYTES:
            raise P.ProtocolError("busy", "$", f"{self._bytes} bytes of earlier map, poi and rewards "
                                               f"messages are still being checked (limit {_SCENE_BACKLOG_BYTES})")
        if self._queue is None:
            self._queue = asyncio.Queue()
            self._tasks.append(asyncio.create_task(self._check_loop(), name="scene-inputs"))
        self._bytes += len(raw)
        self._queue.put_nowait((topic, raw))

    async def _check_loop(self) -> None:
        """Check the messages one at a time, in the order they arrived, in a thread (a 4 MB
        map takes about a second to decode and check), then make each good one the scene
        in force here on the loop. Nothing changes on a bad one."""
        if self._checker is None:
            checker = self._checker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="vantage-inputs")
            self._closers.append(lambda: checker.shutdown(wait=False, cancel_futures=True))
        loop = asyncio.get_running_loop()
        while True:
            topic, raw = await self._queue.get()
            try:
                check = functools.partial(check_scene_input, topic, raw, self.config, **self.scene.snapshot())
                update = await loop.run_in_executor(self._checker, check)
                self._accept(**update)
            except P.ProtocolError as e:
                self._reject(topic, e, len(raw))
            except Exception as e:  # a bug must not stop the service; journal it
                log.exception("input %s", topic)
                self._reject(topic, P.ProtocolError("invalid", "$", f"internal error: {e!r}"), len(raw))
            finally:
                self._bytes -= len(raw)


def check_scene_input(topic: str, raw: bytes, config, *, map_fields, base, poi, rewards) -> dict:
    """Decode one map, POI or rewards message and check the scene it makes with the rest
    of the scene in force (given: this runs in the checker thread and reads nothing of
    the service's state). Returns the keyword arguments of :meth:`SceneState.commit`.

    Raises
    ------
    ProtocolError
        Naming the field; a scene that does not fit together is ``invalid``.
    """
    msg = P.decode_input(topic, raw, config.mission.max_bytes.get(topic))
    max_cells = config.planner.max_cells
    update = {}
    if topic == "map":
        map_fields, base, poi, rewards = _check_map(msg, config, poi, rewards, update)
    elif topic == "poi":
        poi = update["poi"] = P.poi_from_payload(msg)
    else:
        rewards = update["rewards"] = P.rewards_from_payload(msg)
    if base is not None:
        try:
            derive_scene(base, map_fields, poi=poi, rewards=rewards, max_cells=max_cells)
        except SceneError as e:
            raise P.ProtocolError("invalid", f"$.{e.field}", e.message) from None
    return update


def _check_map(msg: dict, config, poi, rewards, update: dict):
    """The map step of :func:`check_scene_input`: the new map's fields and Scene, and the
    POI and rewards in force that still belong with it (those that do not are dropped,
    and ``update`` says so). Returns ``(map_fields, base, poi, rewards)``."""
    fields = P.map_from_payload(msg, max_cells=config.planner.max_cells)
    for key, value in (("risk", config.planner.risk), ("reward", config.planner.reward)):
        if value and key not in fields:
            fields[key] = value
    try:
        base = build_base(fields)
    except SceneError as e:
        raise P.ProtocolError("invalid", f"$.{e.field}", e.message) from None
    update.update(map_fields=fields, base=base)
    if rewards is not None and np.shape(rewards) != base.shape:
        rewards = None  # the old rewards belong to another grid
        update["drop_rewards"] = True
    if poi is not None:
        try:
            derive_scene(base, fields, poi=poi, max_cells=config.planner.max_cells)
        except SceneError as e:
            if not e.field.startswith("poi"):
                raise P.ProtocolError("invalid", f"$.{e.field}", e.message) from None
            # the POI in force belongs to another map (one far away, say): the new
            # map is not refused for it, the POI is dropped and the journal says why
            poi = None
            update["drop_poi"] = f"the point of interest in force does not fit the new map: {e}"
    return fields, base, poi, rewards


def build_base(fields: dict):
    """The map ``fields`` as a Scene from the map's own start, without POI or rewards (the
    one parse of a map; :func:`derive_scene` makes the rest from it). A map without a
    start gets its first free cell here only because a Scene needs one: nothing is
    planned from it (the service plans from the vehicle's located home,
    :mod:`mission.service.home`).

    Raises
    ------
    SceneError
        When the map is not a scene.
    """
    return P.scene_from_payload(fields, start=map_start(fields), max_cells=10**9)


def derive_scene(base, fields: dict, *, start=None, poi=None, rewards=None, contacts=None, bound_contacts=None,
                 reserve=None, anchor=None, max_cells: int):
    """The scene :func:`mission.protocol.scene_from_payload` builds from the map ``fields``
    with this start, POI, rewards and tether contacts, made from the map's ``base`` scene
    (:attr:`SceneState.base`) without parsing the map again; checked the same way. A map
    without a tether anchor has it at ``anchor`` (the vehicle's home: the reel stays
    where the vehicle took off when it replans from elsewhere), else at ``start``.

    Raises
    ------
    SceneError
        When they do not fit together (rewards of another shape, start blocked...).
    """
    start = tuple(int(c) for c in (base.start if start is None else start))
    tether = base.tether
    if tether is not None:
        # a map without an anchor has the tether tied at the vehicle's start (scene format)
        if (fields.get("tether") or {}).get("anchor") is not None:
            anchor = tether.anchor
        elif anchor is None:
            anchor = start
        changes = {"anchor": tuple(anchor)}
        if contacts is not None:  # the shape replayed to here: its bounding curve and way home with it (3-D)
            changes["contacts"] = tuple(tuple(int(v) for v in c) for c in contacts)
            changes["bound_contacts"] = tuple(tuple(int(v) for v in c) for c in (bound_contacts or ()))
            changes["reserve"] = float(reserve or 0.0)
        tether = dataclasses.replace(tether, **changes)
    values = None if rewards is None else np.asarray(rewards, dtype=np.float64)
    scene = dataclasses.replace(base, start=start, poi=poi, rewards=values, tether=tether)
    return scene.validate(max_cells=max_cells)


def map_start(fields: dict) -> list[int]:
    """The map's own start cell: its ``start``, else its first free cell."""
    return list(fields["start"]) if "start" in fields else P._first_free(fields)
