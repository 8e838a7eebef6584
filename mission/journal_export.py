"""A journal as an MCAP file that Foxglove opens (``vantage journal export JOURNAL --mcap OUT``).

One channel per entry kind, topic ``/vantage/<kind>``, message encoding ``json``, each
with a JSON Schema (schema encoding ``jsonschema``): the protocol's schema where the
entry is a protocol message (``plan``, ``reply``; ``command`` is the command payload with
the name and the sender the service adds), else a permissive object schema named
``vantage.journal.<kind>``. Each message is the entry's ``data``, strict JSON (a NaN or
an infinity an older version journaled is written as null), with ``log_time`` and
``publish_time`` the entry's time in nanoseconds and ``sequence`` its journal ``seq``
(the low 32 bits). An entry whose stored text does not parse goes on
``/vantage/unreadable`` as ``{"seq", "kind", "error"}``.

Two derived channels, in Foxglove's own JSON schemas (schema names ``foxglove.*``, as
Foxglove recognises them; map ENU metres, frame ``map``):

- ``/vantage/vehicle/pose`` (``foxglove.PoseInFrame``): the vehicle's position where the
  journal has one (``progress`` entries: each waypoint reached); the plot panel graphs
  ``/vantage/vehicle/pose.pose.position.x`` (``.y``, ``.z``), the 3D panel shows it.
- ``/vantage/plan/path`` (``foxglove.SceneUpdate``): each plan's path as a line strip
  (entity id ``plan``: each plan replaces the last in the 3D panel). A 2-D plan's
  points are drawn at the flight altitude of the scene in force (the map blob's
  ``altitude``, else the default), as the vehicle flies them.

The ``mcap`` package is imported only here, when an MCAP file is asked for.
docs/mission.md ("Reading a journal in Foxglove") says how to open it.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

from planner.errors import ExportError

from .journal import Journal, strict_json
from .protocol import SCHEMAS, ProtocolError, validate

__all__ = ["entry_schema", "export_mcap", "McapExport", "POSE_TOPIC", "PLAN_PATH_TOPIC", "UNREADABLE_TOPIC",
           "FRAME_ID", "topic_of"]

TOPIC_PREFIX = "/vantage/"
POSE_TOPIC = "/vantage/vehicle/pose"
PLAN_PATH_TOPIC = "/vantage/plan/path"
UNREADABLE_TOPIC = "/vantage/unreadable"
#: The frame of the derived channels: the map's ENU frame, metres.
FRAME_ID = "map"


def topic_of(kind: str) -> str:
    return TOPIC_PREFIX + kind


# -- schemas ------------------------------------------------------------------------------------


def _command_entry_schema() -> dict:
    """A ``command`` entry: the payload of the command query (mission.protocol's
    ``command`` schema without ``format``), its name, and who sent it."""
    payload = SCHEMAS["command"]["properties"]
    return {
        "title": "vantage.journal.command: a command as the service received it",
        "type": "object",
        "required": ["command"],
        "additionalProperties": False,
        "properties": {
            "command": {"type": "string"},
            "plan_id": payload["plan_id"],
            "console": payload["console"],
            "identity": {"type": ["string", "null"]},
            "authenticated": {"type": "boolean"},
        },
    }


def _plan_entry_schema() -> dict:
    """A ``plan`` entry: the ``vantage.plan/2`` message plus the seconds it took."""
    plan = SCHEMAS["plan"]
    return {**plan, "properties": {**plan["properties"], "planning_s": {"type": "number", "minimum": 0}}}


def _permissive(kind: str) -> dict:
    return {"title": f"vantage.journal.{kind}: a journal entry's data (docs/mission.md)", "type": "object"}


def entry_schema(kind: str) -> tuple[dict, bool]:
    """The JSON Schema of the entries of ``kind``, and whether it is a protocol
    schema (strict) rather than the permissive object schema."""
    if kind == "plan":
        return _plan_entry_schema(), True
    if kind == "reply":
        return SCHEMAS["reply"], True
    if kind == "command":
        return _command_entry_schema(), True
    return _permissive(kind), False


def _time_schema(description: str) -> dict:
    return {"type": "object", "title": "time", "description": description,
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}


def _xyz(title: str, names: str = "xyz") -> dict:
    return {"title": title, "type": "object", "properties": {c: {"type": "number"} for c in names}}


_POSE = {"title": "foxglove.Pose", "type": "object",
         "properties": {"position": _xyz("foxglove.Vector3"), "orientation": _xyz("foxglove.Quaternion", "xyzw")}}

#: The fields of Foxglove's ``foxglove.PoseInFrame`` that we write.
POSE_IN_FRAME_SCHEMA = {
    "title": "foxglove.PoseInFrame",
    "description": "The vehicle's position (map ENU metres) where the journal has one",
    "type": "object",
    "properties": {"timestamp": _time_schema("when the journal recorded it"), "frame_id": {"type": "string"},
                   "pose": _POSE},
}

_LINE = {
    "title": "foxglove.LinePrimitive", "type": "object",
    "properties": {
        "type": {"type": "integer", "enum": [0, 1, 2]},  # LINE_STRIP, LINE_LOOP, LINE_LIST
        "pose": _POSE, "thickness": {"type": "number"}, "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": _xyz("foxglove.Point3")},
        "color": _xyz("foxglove.Color", "rgba"),
        "colors": {"type": "array", "items": _xyz("foxglove.Color", "rgba")},
        "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}},
    },
}
_PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "triangles", "texts", "models")

#: The fields of Foxglove's ``foxglove.SceneUpdate`` that we write (a line per plan).
SCENE_UPDATE_SCHEMA = {
    "title": "foxglove.SceneUpdate",
    "description": "Each plan's path as a line strip (map ENU metres)",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {
            "title": "foxglove.SceneEntity", "type": "object",
            "properties": {
                "timestamp": _time_schema("when the plan was journaled"),
                "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": _time_schema("0: until replaced"), "frame_locked": {"type": "boolean"},
                "metadata": {"type": "array", "items": {"type": "object", "properties": {
                    "key": {"type": "string"}, "value": {"type": "string"}}}},
                "lines": {"type": "array", "items": _LINE},
                **{name: {"type": "array", "items": {"type": "object"}} for name in _PRIMITIVES},
            },
        }},
    },
}

_UNREADABLE_SCHEMA = {
    "title": "vantage.journal.unreadable: an entry whose stored text does not parse",
    "type": "object", "required": ["seq", "kind", "error"],
    "properties": {"seq": {"type": "integer"}, "kind": {"type": "string"}, "error": {"type": "string"}},
}


# -- derived messages ---------------------------------------------------------------------------


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _point(values, z_default: float):
    """``{"x", "y", "z"}`` of a 2- or 3-number position (a 2-D point at ``z_default``);
    None if it is not one."""
    if not isinstance(values, list) or len(values) not in (2, 3):
        return None
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return None
    x, y, *z = (float(v) for v in values)
    return {"x": x, "y": y, "z": z[0] if z else float(z_default)}


def _vehicle_position(kind: str, data):
    """The vehicle's position an entry journals (map ENU), or None: ``progress`` entries
    (each waypoint reached) are the journal's only measured positions; ``state`` entries
    are transitions and carry none."""
    return data.get("position") if kind == "progress" and isinstance(data, dict) else None


def _pose_message(ns: int, position: dict) -> dict:
    return {"timestamp": _stamp(ns), "frame_id": FRAME_ID,
            "pose": {"position": position, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}


def _plan_line_message(ns: int, plan: dict, altitude: float):
    points = [_point(p, altitude) for p in plan.get("points") or []]
    if not points or any(p is None for p in points):
        return None
    metadata = [{"key": k, "value": str(plan[k])} for k in ("id", "state", "algorithm", "utility", "reward", "risk")
                if k in plan]
    entity = {
        "timestamp": _stamp(ns), "frame_id": FRAME_ID, "id": "plan", "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False, "metadata": metadata,
        "lines": [{"type": 0, "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
                                       "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                   "thickness": 4.0, "scale_invariant": True, "points": points,
                   "color": {"r": 0.2, "g": 0.6, "b": 1.0, "a": 1.0}, "colors": [], "indices": []}],
        **{name: [] for name in _PRIMITIVES},
    }
    return {"deletions": [], "entities": [entity]}


def _map_altitude(journal: Journal, data) -> float | None:
    """The flight altitude of a ``scene`` entry's map blob, if the blob is still there."""
    digest = data.get("map") if isinstance(data, dict) else None
    if not isinstance(digest, str):
        return None
    try:
        fields = journal.blob(digest)
    except KeyError:  # pruned or lost: BlobPruned is a KeyError
        return None
    altitude = fields.get("altitude") if isinstance(fields, dict) else None
    return float(altitude) if isinstance(altitude, (int, float)) and not isinstance(altitude, bool) else None


# -- writing ------------------------------------------------------------------------------------


class McapExport:
    """What :func:`export_mcap` wrote: messages per topic, non-finite numbers replaced
    by null, and the kinds whose protocol schema some entry did not fit (written with
    the permissive schema instead)."""

    def __init__(self):
        self.messages: dict[str, int] = {}
        self.replaced = 0
        self.loose_kinds: list[str] = []

    def summary(self, src, dst) -> str:
        total = sum(self.messages.values())
        return f"wrote {total} messages on {len(self.messages)} topics from {src} to {dst}"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _open_output(out: Path, journal_path: Path):
    """A temporary file beside ``out`` (renamed onto it when the export is done)."""
    if out.is_dir():
        raise ExportError(f"cannot write {out}: it is a folder")
    with contextlib.suppress(OSError):
        for own in (journal_path, journal_path.with_name(journal_path.name + "-wal")):
            if own.exists() and out.exists() and out.samefile(own):
                raise ExportError(f"cannot write {out}: it is the journal being exported")
    folder = out.parent if str(out.parent) else Path(".")
    if not folder.is_dir():
        raise ExportError(f"cannot write {out}: {'no folder' if not folder.exists() else 'not a folder:'} {folder}")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", dir=folder)
    except OSError as e:
        raise ExportError(f"cannot write {out}: folder {folder}: {e.strerror or e}") from None
    return os.fdopen(fd, "wb"), Path(tmp)


def export_mcap(journal_path, out) -> McapExport:
    """Write the journal at ``journal_path`` (opened read-only) as the MCAP file ``out``,
    whole or not at all.

    The output is checked first: a folder that does not exist or cannot be written is an
    :class:`~planner.errors.ExportError` before the journal is opened.

    Raises
    ------
    ExportError
        ``out`` cannot be written (its folder is missing or read-only, it is a folder,
        or it is the journal itself).
    JournalError
        The journal is missing, empty or damaged.
    """
    journal_path, out = Path(journal_path), Path(out)
    stream, tmp = _open_output(out, journal_path)
    try:
        with stream, Journal(journal_path, readonly=True) as journal:
            report = _write(journal, stream)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's file is private; an export is an ordinary file
        os.replace(tmp, out)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise ExportError(f"cannot write {out}: {e.strerror or e}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return report


def _write(journal: Journal, stream) -> McapExport:
    from mcap.writer import Writer

    from planner.scene import DEFAULT_ALTITUDE

    report = McapExport()
    entries = journal.entries()
    cleaned = []
    for e in entries:
        data, n = strict_json(e["data"])
        report.replaced += n
        cleaned.append(data)

    # a kind keeps its protocol schema only if every entry of it fits
    schemas: dict[str, tuple[str, dict]] = {}
    for e, data in zip(entries, cleaned):
        kind = e["kind"]
        if "error" in e or kind in report.loose_kinds:
            continue
        schema, strict = entry_schema(kind)
        name = schema["title"].split(":")[0]
        if strict:
            try:
                validate(data, schema)
            except ProtocolError:
                report.loose_kinds.append(kind)
                schema, name = _permissive(kind), f"vantage.journal.{kind}"
                schemas[kind] = (name, schema)
        schemas.setdefault(kind, (name, schema))

    writer = Writer(stream)
    writer.start(profile="", library="vantage journal export")
    channels: dict[str, int] = {}

    def put(topic: str, schema: tuple[str, dict], ns: int, seq: int, message: dict) -> None:
        if topic not in channels:
            name, body = schema
            schema_id = writer.register_schema(name=name, encoding="jsonschema",
                                               data=json.dumps(body, allow_nan=False).encode())
            channels[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_id)
        data = json.dumps(message, allow_nan=False, separators=(",", ":")).encode()
        writer.add_message(channels[topic], log_time=ns, data=data, publish_time=ns, sequence=seq & 0xFFFFFFFF)
        report.messages[topic] = report.messages.get(topic, 0) + 1

    altitude = DEFAULT_ALTITUDE
    for e, data in zip(entries, cleaned):
        kind, seq = e["kind"], e["seq"]
        ns = max(0, round(e["time"] * 1e9))
        if "error" in e:
            unreadable = {"seq": seq, "kind": kind, "error": e["error"]}
            put(UNREADABLE_TOPIC, ("vantage.journal.unreadable", _UNREADABLE_SCHEMA), ns, seq, unreadable)
            continue
        if not isinstance(data, dict):  # the journal writes objects; anything else goes on as one
            data = {"value": data}
        put(topic_of(kind), schemas[kind], ns, seq, data)
        if kind == "scene":
            altitude = _map_altitude(journal, data) or DEFAULT_ALTITUDE
        position = _point(_vehicle_position(kind, data), 0.0)
        if position is not None:
            put(POSE_TOPIC, ("foxglove.PoseInFrame", POSE_IN_FRAME_SCHEMA), ns, seq, _pose_message(ns, position))
        if kind == "plan":
            line = _plan_line_message(ns, data, altitude)
            if line is not None:
                put(PLAN_PATH_TOPIC, ("foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA), ns, seq, line)
    writer.finish()
    return report
