"""The mission service's wire protocol: JSON payloads on Zenoh keys, checked at the border.

Every message is a JSON object with a ``format`` field ``vantage.<kind>/<version>``.
:data:`SCHEMAS` holds one JSON Schema (a small subset, checked by :func:`validate`) per
message; docs/protocol.md quotes them and ``tests/test_mission_protocol.py`` checks that
the two agree. Conversions come in pairs (``*_from_payload`` / ``*_to_payload``), each
tested by a round trip. Nothing here touches Zenoh or the vehicle: this module turns
bytes into checked values and back.

Example
-------
>>> msg = decode_input("poi", b'{"format": "vantage.poi/1", "position": [1.0, 2.0]}')
>>> poi_from_payload(msg).position
(1.0, 2.0)
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import re

import numpy as np

from planner.errors import SceneError, VantageError
from planner.scene import (
    MAX_COORDINATE,
    MAX_REWARD,
    Poi,
    Scene,
    decode_occupancy,
    encode_occupancy,
    scene_from_dict,
    scene_to_dict,
)

from .machine import STATES
from .names import COMMANDS, INPUT_TOPICS, command_key

__all__ = [
    "ProtocolError",
    "VERSION",
    "SCHEMAS",
    "INPUT_TOPICS",
    "COMMANDS",
    "command_key",
    "DEFAULT_MAX_BYTES",
    "validate",
    "decode_input",
    "encode",
    "first_non_finite",
    "check_finite",
    "preview",
    "MAX_DEPTH",
    "MAX_INTEGER_DIGITS",
    "map_from_payload",
    "map_to_payload",
    "poi_from_payload",
    "poi_to_payload",
    "pose_from_payload",
    "pose_to_payload",
    "rewards_from_payload",
    "rewards_to_payload",
    "plan_to_payload",
    "plan_from_payload",
    "upgrade_plan",
    "format_of",
    "VERSIONS",
    "command_from_payload",
    "command_to_payload",
    "reply_to_payload",
    "scene_from_payload",
    "scene_to_payload",
    "scene_revision",
    "current_scene_to_payload",
    "current_scene_from_payload",
    "plans_to_payload",
    "plans_from_payload",
]

VERSION = 1
#: Each message kind's version (:data:`VERSION` unless named): ``plan/2`` says where its
#: start came from (``start_source``, ``home_source``, ``home``), ``state/2`` where the
#: vehicle's home is (``home``). docs/protocol.md has what changed.
VERSIONS = {"plan": 2, "state": 2, "plans": 2}


def format_of(kind: str) -> str:
    """The ``format`` string of a message kind at this version: ``vantage.<kind>/<N>``."""
    return f"vantage.{kind}/{VERSIONS.get(kind, VERSION)}"

#: How the service is protected (docs/security.md): ``off`` on loopback only, ``insecure``
#: open to the network by the operator's --insecure, else the identities' credentials.
SECURITY_MODES = ("off", "insecure", "mtls", "mtls+password", "password")
PLAN_STATES = ("proposed", "approved", "rejected", "superseded", "flown", "aborted")
#: The mission's states: the one list is :data:`mission.machine.STATES`.
MISSION_STATES = STATES
#: Grids larger than this (cells) go as base64 in the service's own ``scene`` messages.
BINARY_CELLS = 10_000
#: Largest accepted payload per input topic, bytes (a 1000 x 1000 grid as base64 fits).
DEFAULT_MAX_BYTES = {"map": 4_000_000, "poi": 16_384, "pose": 16_384, "rewards": 16_000_000, "command": 16_384}
#: Deepest nesting of arrays and objects accepted in a message. The deepest real one (an
#: event carrying a plan's risk breakdown, a 3-D occupancy in a scene) is 6; far deeper
#: JSON only serves to exhaust the parser's and the checker's recursion.
MAX_DEPTH = 32
#: Most digits accepted in one JSON integer: every integer of the protocol (cells, shapes,
#: sequence numbers) fits in 64 bits (19 digits); longer ones cannot be converted to a
#: float (and Python refuses to parse more than 4,300 digits at all).
MAX_INTEGER_DIGITS = 20
#: Characters of a refused payload kept in the journal (its ``preview``).
PREVIEW_CHARS = 200


class ProtocolError(VantageError):
    """A message was refused.

    Parameters
    ----------
    reason : str
        One of ``garbage`` (not JSON), ``truncated`` (JSON cut short), ``oversized``,
        ``wrong_version`` (a known kind at another version), ``wrong_format`` (another
        kind), ``duplicate_key`` (an object names a key twice), ``too_deep`` (nested
        deeper than :data:`MAX_DEPTH`), ``huge_number`` (an integer longer than
        :data:`MAX_INTEGER_DIGITS` digits), ``invalid`` (fails its schema or the scene
        checks); and, for what the service computes, ``non_finite``.
    field : str
        Dotted path of the offending field (``"$"`` for the whole message).
    message : str
        What is wrong, naming the value.
    """

    exit_code = 2

    def __init__(self, reason: str, field: str, message: str):
        self.reason = reason
        self.field = field
        self.message = message
        super().__init__(f"{reason}: {field}: {message}")


# -- schemas --------------------------------------------------------------------------------

_NUM = {"type": "number"}
_VEC = {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 3}
_CELL = {"type": "array", "items": {"type": "integer", "minimum": 0}, "minItems": 2, "maxItems": 3}


def _fmt(kind: str) -> dict:
    return {"const": format_of(kind)}


SCHEMAS: dict[str, dict] = {
    "map": {
        "title": "vantage.map/1: the occupancy grid and the scene settings that come with it",
        "type": "object",
        "required": ["format", "resolution"],
        "additionalProperties": False,
        "properties": {
            "format": _fmt("map"),
            "name": {"type": "string", "maxLength": 200},
            "resolution": {"type": "number", "exclusiveMinimum": 0},
            "origin": _VEC,
            "occupancy": {"type": "array", "minItems": 1, "items": {"type": ["string", "array"]}},
            "occupancy_b64": {"type": "string"},
            "shape": {"type": "array", "items": {"type": "integer", "minimum": 1}, "minItems": 2, "maxItems": 3},
            "start": _CELL,
            "connectivity": {"type": "integer", "enum": [4, 6, 8, 18, 26]},
            "gamma": {"type": "number", "minimum": 0, "maximum": 1},
            "altitude": _NUM,
            "risk": {"type": "object"},
            "reward": {"type": "object"},
            "tether": {"type": "object"},
            "geo": {"type": "object"},
        },
    },
    "poi": {
        "title": "vantage.poi/1: the point of interest (map ENU metres)",
        "type": "object",
        "required": ["format", "position"],
        "additionalProperties": False,
        "properties": {"format": _fmt("poi"), "position": _VEC, "facing": _VEC},
    },
    "pose": {
        "title": "vantage.pose/1: the vehicle's pose from external localisation (map ENU)",
        "type": "object",
        "required": ["format", "position"],
        "additionalProperties": False,
        "properties": {
            "format": _fmt("pose"),
            "position": {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3},
            "yaw": _NUM,
            "time": _NUM,
        },
    },
    "rewards": {
        "title": "vantage.rewards/1: a viewpoint-quality map on the map's grid",
        "type": "object",
        "required": ["format"],
        "additionalProperties": False,
        "properties": {
            "format": _fmt("rewards"),
            "values": {"type": "array", "minItems": 1},
            "values_b64": {"type": "string"},
            "shape": {"type": "array", "items": {"type": "integer", "minimum": 1}, "minItems": 2, "maxItems": 3},
        },
    },
    "command": {
        "title": "vantage.command/1: the payload of a command query (optional for commands without a plan)",
        "type": "object",
        "required": ["format"],
        "additionalProperties": False,
        "properties": {
            "format": _fmt("command"),
            "plan_id": {"type": "string", "maxLength": 64},
            "console": {"type": "string", "maxLength": 100},
        },
    },
    "reply": {
        "title": "vantage.reply/1: the service's answer to a command",
        "type": "object",
        "required": ["format", "command", "ok", "state"],
        "additionalProperties": False,
        "properties": {
            "format": _fmt("reply"),
            "command": {"type": "string", "enum": list(COMMANDS)},
            "ok": {"type": "boolean"},
            "reason": {"type": "string"},
            "state": {"type": "string", "enum": list(MISSION_STATES)},
            "plan_id": {"type": ["string", "null"]},
        },
    },
    "plan": {
        "title": "vantage.plan/2: a proposed plan and what became of it",
        "type": "object",
        "required": ["format", "id", "scene_revision", "state", "path", "points", "reward", "risk",
                     "risk_breakdown", "utility", "algorithm"],
        "additionalProperties": False,
        "properties": {
            "format": _fmt("plan"),
            "id": {"type": "string"},
            "scene_revision": {"type": "string"},
            "state": {"type": "string", "enum": list(PLAN_STATES)},
            "path": {"type": "array", "items": _CELL, "minItems": 1},
            "points": {"type": "array", "items": _VEC, "minItems": 1},
            "reward": _NUM,
            "risk": _NUM,
            "risk_breakdown": {"type": "array", "items": {"type": "object"}},
            "utility": _NUM,
            "algorithm": {"type": "string"},
            "gap": {"type": ["number", "null"]},
            "stats": {"type": "object"},
            "reason": {"type": "string"},
            "time": _NUM,
            "start_source": {
                "description": "where the plan's start came from: the vehicle's position (telemetry, pose) or its "
                               "home's source (--start, vehicle.home, map, pose, gps, journal)",
                "type": ["string", "null"]},
            "home_source": {"description": "the source of the vehicle's home in force (docs/mission.md, The home)",
                            "type": ["string", "null"]},
            "home": {"description": "the vehicle's home in force, map ENU metres",
                     "type": ["array", "null"], "items": _NUM, "minItems": 3, "maxItems": 3},
            "tether": {
                "description": "with a tether: metres at every path vertex: length_bound (never shorter than the "
                               "real taut tether), length_estimate (the risk term's), in 3-D route mode way_home and "
                               "home_bound (bound + way home along the path: what max_length holds); bound says how "
                               "it is bounded (exact 2-D, extruded 3-D, route: laid + route), reserve the way home "
                               "owed at the start (docs/risk-model.md)",
                "type": ["object", "null"],
                "required": ["length_bound", "length_estimate", "max_length", "bound", "reserve"],
                "additionalProperties": False,
                "properties": {
                    "length_bound": {"type": "array", "items": _NUM, "minItems": 1},
                    "length_estimate": {"type": "array", "items": _NUM, "minItems": 1},
                    "way_home": {"type": "array", "items": _NUM, "minItems": 1},
                    "home_bound": {"type": "array", "items": _NUM, "minItems": 1},
                    "max_length": _NUM,
                    "bound": {"type": "string", "enum": ["exact", "extruded", "route"]},
                    "reserve": _NUM,
                },
            },
            "greedy": {
                "type": "object",
                "required": ["path", "reward", "risk", "utility", "risk_breakdown"],
                "additionalProperties": False,
                "properties": {
                    "path": {"type": "array", "items": _CELL, "minItems": 1},
                    "reward": _NUM,
                    "risk": _NUM,
                    "utility": _NUM,
                    "risk_breakdown": {"type": "array", "items": {"type": "object"}},
                },
            },
        },
    },
    "state": {
        "title": "vantage.state/2: the mission state and a vehicle snapshot, at a steady rate",
        "type": "object",
        "required": ["format", "seq", "time", "state", "plan_id", "pending_plan_id", "scene_revision",
                     "vehicle", "rejected"],
        "additionalProperties": False,
        "properties": {
            "format": _fmt("state"),
            "seq": {"type": "integer", "minimum": 0},
            "time": _NUM,
            "state": {"type": "string", "enum": list(MISSION_STATES)},
            "reason": {"type": "string"},
            "plan_id": {"type": ["string", "null"]},
            "pending_plan_id": {"type": ["string", "null"]},
            "scene_revision": {"type": ["string", "null"]},
            "planning": {"type": "boolean"},
            "periodic": {"type": "boolean"},
            "progress": {"type": "array", "items": {"type": "integer"}, "minItems": 2, "maxItems": 2},
            "vehicle": {"type": ["object", "null"]},
            "rejected": {"type": "object"},
            "security": {"type": "string", "enum": list(SECURITY_MODES)},
            "home": {
                "description": "where the vehicle's home is in the map and which source says so; while it is not "
                               "located, why (problem); conflict: a source contradicts the home a flight uses",
                "type": "object",
                "required": ["enu", "cell", "source", "problem", "claims"],
                "additionalProperties": False,
                "properties": {
                    "enu": {"type": ["array", "null"], "items": _NUM, "minItems": 3, "maxItems": 3},
                    "cell": {"type": ["array", "null"], "items": {"type": "integer"}, "minItems": 2, "maxItems": 3},
                    "source": {"type": ["string", "null"]},
                    "problem": {"type": ["string", "null"]},
                    "conflict": {"type": ["string", "null"]},
                    "claims": {"type": "array", "items": {
                        "type": "object", "required": ["source", "enu", "vertical"], "additionalProperties": False,
                        "properties": {"source": {"type": "string"}, "vertical": {"type": "boolean"},
                                       "enu": {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}}}},
                },
            },
            "improving": {
                "description": "the exact planner improving the pending proposal (planner.improve_seconds): "
                               "its last report; null when none runs",
                "type": ["object", "null"],
                "required": ["plan_id", "elapsed_s", "budget_s", "proposal_utility", "utility", "upper_bound",
                             "gap", "nodes"],
                "additionalProperties": False,
                "properties": {
                    "plan_id": {"type": "string"},
                    "elapsed_s": _NUM,
                    "budget_s": _NUM,
                    "proposal_utility": _NUM,
                    "utility": {"type": ["number", "null"]},
                    "upper_bound": {"type": ["number", "null"]},
                    "gap": {"type": ["number", "null"]},
                    "nodes": {"type": "integer", "minimum": 0},
                },
            },
        },
    },
    "current_scene": {
        "title": "vantage.current_scene/1: the scene in force (the last accepted map, poi and rewards)",
        "type": "object",
        "required": ["format", "seq", "revision", "map", "poi", "rewards"],
        "additionalProperties": False,
        "properties": {
            "format": _fmt("current_scene"),
            "seq": {"type": "integer", "minimum": 0},
            "time": _NUM,
            "revision": {"type": ["string", "null"]},
            "map": {"type": ["object", "null"]},
            "poi": {"type": ["object", "null"]},
            "rewards": {"type": ["object", "null"]},
        },
    },
    "plans": {
        "title": "vantage.plans/2: every plan still proposed or approved, for a console that attaches late",
        "type": "object",
        "required": ["format", "plans"],
        "additionalProperties": False,
        "properties": {
            "format": _fmt("plans"),
            "plans": {"type": "array", "items": {"type": "object"}},
        },
    },
    "event": {
        "title": "vantage.event/1: one journal entry, as it is written",
        "type": "object",
        "required": ["format", "seq", "time", "kind", "data"],
        "additionalProperties": False,
        "properties": {
            "format": _fmt("event"),
            "seq": {"type": "integer", "minimum": 1},
            "time": _NUM,
            "kind": {"type": "string"},
            "data": {"type": "object"},
        },
    },
}

_TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
}


def _short(value, n: int = 60) -> str:
    text = json.dumps(value) if not isinstance(value, float) else repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


def validate(value, schema: dict, where: str = "$") -> None:
    """Check ``value`` against ``schema`` (type, const, enum, required, properties,
    additionalProperties, items, minItems, maxItems, minimum, maximum,
    exclusiveMinimum, maxLength).

    Raises
    ------
    ProtocolError
        ``invalid``, naming the first offending field (``$.position[2]``) and value.
    """
    if "const" in schema and value != schema["const"]:
        raise ProtocolError("invalid", where, f"must be {schema['const']!r}, got {_short(value)}")
    kinds = schema.get("type")
    if kinds is not None:
        kinds = [kinds] if isinstance(kinds, str) else kinds
        if not any(_TYPES[k](value) for k in kinds):
            raise ProtocolError("invalid", where, f"must be {' or '.join(kinds)}, got {_short(value)}")
    if "enum" in schema and value not in schema["enum"]:
        raise ProtocolError("invalid", where, f"must be one of {schema['enum']}, got {_short(value)}")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "minimum" in schema and value < schema["minimum"]:
            raise ProtocolError("invalid", where, f"must be >= {schema['minimum']}, got {value!r}")
        if "maximum" in schema and value > schema["maximum"]:
            raise ProtocolError("invalid", where, f"must be <= {schema['maximum']}, got {value!r}")
        if "exclusiveMinimum" in schema and value <= schema["exclusiveMinimum"]:
            raise ProtocolError("invalid", where, f"must be > {schema['exclusiveMinimum']}, got {value!r}")
    if isinstance(value, str) and "maxLength" in schema and len(value) > schema["maxLength"]:
        raise ProtocolError("invalid", where, f"is {len(value)} characters, longer than {schema['maxLength']}")
    if isinstance(value, list):
        if "minItems" in schema and len(value) < schema["minItems"]:
            raise ProtocolError("invalid", where, f"needs at least {schema['minItems']} items, got {_short(value)}")
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            raise ProtocolError("invalid", where, f"allows at most {schema['maxItems']} items, got {_short(value)}")
        if "items" in schema:
            for k, item in enumerate(value):
                validate(item, schema["items"], f"{where}[{k}]")
    if isinstance(value, dict):
        for key in schema.get("required", ()):
            if key not in value:
                raise ProtocolError("invalid", f"{where}.{key}", "is required")
        props = schema.get("properties", {})
        for key, item in value.items():
            if key in props:
                validate(item, props[key], f"{where}.{key}")
            elif schema.get("additionalProperties", True) is False:
                raise ProtocolError("invalid", f"{where}.{key}", f"unknown field; known: {', '.join(props)}")


# -- bytes <-> checked objects ----------------------------------------------------------------


def decode_input(kind: str, raw: bytes, max_bytes: int | None = None) -> dict:
    """Bytes from the wire to a schema-checked message of ``kind``.

    Raises
    ------
    ProtocolError
        With ``reason`` oversized, garbage, truncated, wrong_format, wrong_version or
        invalid.
    """
    limit = DEFAULT_MAX_BYTES.get(kind, 16_384) if max_bytes is None else max_bytes
    if len(raw) > limit:
        raise ProtocolError("oversized", "$", f"{len(raw)} bytes exceed the limit of {limit} for {kind}")
    try:
        text = bytes(raw).decode("utf-8")
    except UnicodeDecodeError as e:
        raise ProtocolError("garbage", "$", f"not UTF-8 text (byte {e.start})") from None
    msg = _loads(text)
    if not isinstance(msg, dict):
        raise ProtocolError("garbage", "$", f"must be a JSON object, got {_short(msg)}")
    fmt = msg.get("format")
    want = format_of(kind)
    if fmt != want:
        if isinstance(fmt, str) and fmt.startswith(f"vantage.{kind}/"):
            raise ProtocolError("wrong_version", "$.format", f"version {fmt!r} is not supported; expected {want!r}")
        raise ProtocolError("wrong_format", "$.format", f"must be {want!r}, got {_short(fmt)}")
    validate(msg, SCHEMAS[kind])
    return msg


def _loads(text: str):
    """Strict JSON: ``json.loads`` refusing duplicate keys, nesting deeper than
    :data:`MAX_DEPTH` and integers longer than :data:`MAX_INTEGER_DIGITS`, each as a
    :class:`ProtocolError` (never a RecursionError or ValueError)."""
    depth = _depth(text)
    if depth > MAX_DEPTH:
        raise ProtocolError("too_deep", "$", f"arrays and objects nested {depth} deep; at most {MAX_DEPTH} allowed")
    calls = [0]
    duplicates: list[tuple[int, str, object, object]] = []

    def pairs_hook(pairs):
        calls[0] += 1
        out = {}
        for key, value in pairs:
            if key in out and not duplicates:
                duplicates.append((calls[0], key, out[key], value))
            out[key] = value
        return out

    def parse_int(digits: str) -> int:
        if len(digits.lstrip("-")) > MAX_INTEGER_DIGITS:
            raise ProtocolError("huge_number", "$", f"an integer of {len(digits.lstrip('-'))} digits "
                                f"({digits[:12]}...); at most {MAX_INTEGER_DIGITS} digits allowed")
        return int(digits)

    try:
        msg = json.loads(text, object_pairs_hook=pairs_hook, parse_int=parse_int)
    except json.JSONDecodeError as e:
        stripped = text.rstrip()
        # cut short: the parser ran out of text (also inside a string it was reading)
        cut = stripped[:1] in ("{", "[") and (e.pos >= len(stripped) or e.msg.startswith("Unterminated string"))
        reason = "truncated" if cut else "garbage"
        raise ProtocolError(reason, "$", f"not valid JSON: {e.msg} at character {e.pos}") from None
    except RecursionError:  # defence in depth: _depth already refused what could recurse
        raise ProtocolError("too_deep", "$", "nested too deep to parse") from None
    except ValueError as e:  # e.g. a number Python will not convert
        raise ProtocolError("garbage", "$", f"not valid JSON: {e}") from None
    if duplicates:
        call, key, first, second = duplicates[0]
        # the object hook runs innermost first: the last call is the outermost object
        where = f"$.{key}" if call == calls[0] and isinstance(msg, dict) else f"$..{key}"
        raise ProtocolError("duplicate_key", where, f"key {key!r} appears more than once (values {_short(first, 30)} "
                            f"and {_short(second, 30)}); each key may appear once")
    return msg


_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)


def _depth(text: str) -> int:
    """How deep arrays and objects nest in JSON ``text`` (brackets inside strings do not
    count), without parsing it."""
    if text.count("[") + text.count("{") <= MAX_DEPTH:
        return 0  # too few brackets to nest too deep
    bare = _STRING.sub('""', text) if '"' in text else text
    codes = np.frombuffer(bare.encode("utf-8", "surrogatepass"), dtype=np.uint8)
    step = ((codes == ord("[")) | (codes == ord("{"))).astype(np.int32)
    step -= (codes == ord("]")) | (codes == ord("}"))
    return int(np.cumsum(step).max(initial=0))


def encode(message: dict) -> bytes:
    """A message as compact UTF-8 JSON bytes; non-finite numbers raise ValueError (strict
    JSON: nothing non-finite ever goes on the wire)."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()


def first_non_finite(value, where: str = "$"):
    """The first number in ``value`` (nested dicts, lists, tuples, arrays) that is not
    finite, as ``(field, value)``; None when every number is finite."""
    stack = [(where, value)]
    while stack:
        path, v = stack.pop()
        if isinstance(v, dict):
            stack.extend((f"{path}.{k}", item) for k, item in reversed(list(v.items())))
        elif isinstance(v, (list, tuple)):
            stack.extend((f"{path}[{k}]", item) for k, item in reversed(list(enumerate(v))))
        elif isinstance(v, np.ndarray):
            bad = np.argwhere(~np.isfinite(v)) if v.dtype.kind in "fc" else ()
            if len(bad):
                idx = tuple(int(c) for c in bad[0])
                return f"{path}{list(idx)}", float(v[idx])
        elif isinstance(v, (float, np.floating)) and not math.isfinite(v):
            return path, float(v)
    return None


def check_finite(message, where: str = "$") -> None:
    """Refuse a message holding a non-finite number.

    Raises
    ------
    ProtocolError
        ``non_finite``, naming the field and the value.
    """
    bad = first_non_finite(message, where)
    if bad is not None:
        raise ProtocolError("non_finite", bad[0], f"is {bad[1]!r}; every number must be finite")


def preview(raw: bytes, n: int = PREVIEW_CHARS) -> str:
    """The start of a payload as text, for the journal (undecodable bytes replaced)."""
    text = bytes(raw[: 4 * n]).decode("utf-8", "replace")
    return text if len(text) <= n else text[: n - 3] + "..."


# -- map --------------------------------------------------------------------------------------

_MAP_SCENE_FIELDS = ("name", "resolution", "origin", "start", "connectivity", "gamma", "altitude", "risk",
                     "reward", "tether", "geo")


def _occupancy_from_b64(msg: dict, max_cells: int) -> np.ndarray:
    if "shape" not in msg:
        raise ProtocolError("invalid", "$.shape", "is required with occupancy_b64")
    shape = tuple(msg["shape"])
    cells = math.prod(shape)  # Python integers: no int64 wrap-around
    if cells > max_cells:
        raise ProtocolError("invalid", "$.shape", f"{cells} cells exceed the limit of {max_cells}")
    try:
        raw = base64.b64decode(msg["occupancy_b64"], validate=True)
    except ValueError as e:
        raise ProtocolError("invalid", "$.occupancy_b64", f"not base64: {e}") from None
    if len(raw) != cells:
        raise ProtocolError("invalid", "$.occupancy_b64",
                            f"{len(raw)} bytes do not match shape {list(shape)} ({cells} cells)")
    cells = np.frombuffer(raw, dtype=np.uint8)
    if np.any(cells > 1):
        raise ProtocolError("invalid", "$.occupancy_b64", "cells must be 0 (free) or 1 (blocked)")
    return cells.reshape(shape).astype(bool)


def map_from_payload(msg: dict, *, max_cells: int = 1_000_000) -> dict:
    """A checked ``vantage.map/1`` message as scene-format fields (everything but
    ``start`` when the map has none, ``poi`` and ``rewards``).

    The occupancy comes as ``occupancy`` (the scene format's strings or 0/1 lists) or
    as ``occupancy_b64`` + ``shape`` (one byte per cell, row-major). The grid is
    checked by building a scene from it.

    Raises
    ------
    ProtocolError
        ``invalid``, naming the field (scene errors are ``$.<field>``).
    """
    has_text, has_b64 = "occupancy" in msg, "occupancy_b64" in msg
    if has_text == has_b64:
        raise ProtocolError("invalid", "$.occupancy", "give exactly one of occupancy and occupancy_b64")
    fields = {k: msg[k] for k in _MAP_SCENE_FIELDS if k in msg}
    if has_b64:
        blocked = _occupancy_from_b64(msg, max_cells)
        fields["occupancy"] = encode_occupancy(blocked)
    else:
        fields["occupancy"] = msg["occupancy"]
    probe = dict(fields, format="vantage.scene/1")
    if "start" not in probe:
        probe["start"] = _first_free(probe)
    try:
        scene_from_dict(probe, max_cells=max_cells)
    except SceneError as e:
        raise ProtocolError("invalid", f"$.{e.field}", e.message) from None
    return fields


def _first_free(fields: dict) -> list[int]:
    try:
        blocked = decode_occupancy(fields["occupancy"])
        free = np.argwhere(~blocked)
        return [int(c) for c in free[0]] if len(free) else [0] * blocked.ndim
    except (ValueError, TypeError, IndexError):
        return [0, 0]


def map_to_payload(fields: dict, *, binary: bool = False) -> dict:
    """Scene-format map fields as a ``vantage.map/1`` message; with ``binary`` the
    occupancy goes as base64 bytes (for large grids)."""
    msg = {"format": format_of("map")}
    msg.update({k: fields[k] for k in _MAP_SCENE_FIELDS if k in fields})
    occ = fields["occupancy"]
    if binary:
        blocked = decode_occupancy(occ)
        msg["shape"] = list(blocked.shape)
        msg["occupancy_b64"] = base64.b64encode(blocked.astype(np.uint8).tobytes()).decode()
    else:
        msg["occupancy"] = occ
    return msg


# -- poi, pose, rewards -------------------------------------------------------------------------


#: Largest |coordinate| of a position (POI, pose), metres: twice the largest map origin
#: (:data:`planner.scene.MAX_COORDINATE`), so no map reaches beyond it. A POI is further
#: checked against the map when the scene is built (one map diagonal from its box).
MAX_POSITION = 2 * MAX_COORDINATE


def _check_position(field: str, values) -> None:
    for k, v in enumerate(values):
        if abs(v) > MAX_POSITION:
            raise ProtocolError("invalid", f"{field}[{k}]", f"must be within +-{MAX_POSITION:g} m, got {v!r}")


def poi_from_payload(msg: dict) -> Poi:
    """A checked ``vantage.poi/1`` message as a :class:`planner.scene.Poi`."""
    facing = msg.get("facing")
    if facing is not None and not any(facing[:2]):
        raise ProtocolError("invalid", "$.facing", f"must be a non-zero horizontal direction, got {facing}")
    _check_position("$.position", msg["position"])
    if facing is not None:
        _check_position("$.facing", facing)
    return Poi(tuple(float(v) for v in msg["position"]), tuple(float(v) for v in facing) if facing else None)


def poi_to_payload(poi: Poi) -> dict:
    msg = {"format": format_of("poi"), "position": [float(v) for v in poi.position]}
    if poi.facing is not None:
        msg["facing"] = [float(v) for v in poi.facing]
    return msg


def pose_from_payload(msg: dict) -> tuple[float, float, float]:
    """A checked ``vantage.pose/1`` message as an ENU position, metres."""
    _check_position("$.position", msg["position"])
    return tuple(float(v) for v in msg["position"])


def pose_to_payload(position, yaw: float | None = None, time: float | None = None) -> dict:
    msg = {"format": format_of("pose"), "position": [float(v) for v in position]}
    if yaw is not None:
        msg["yaw"] = float(yaw)
    if time is not None:
        msg["time"] = float(time)
    return msg


def rewards_from_payload(msg: dict) -> np.ndarray:
    """A checked ``vantage.rewards/1`` message as a float array (values finite, >= 0 and
    <= :data:`planner.scene.MAX_REWARD`).

    ``values`` holds nested lists; ``values_b64`` + ``shape`` float32 little-endian,
    row-major. The shape is checked against the map when the scene is built.
    """
    if ("values" in msg) == ("values_b64" in msg):
        raise ProtocolError("invalid", "$.values", "give exactly one of values and values_b64")
    if "values_b64" in msg:
        if "shape" not in msg:
            raise ProtocolError("invalid", "$.shape", "is required with values_b64")
        n = math.prod(msg["shape"])  # Python integers: no int64 wrap-around
        if 4 * n > DEFAULT_MAX_BYTES["rewards"]:
            raise ProtocolError("invalid", "$.shape", f"{n} cells cannot fit in a rewards message")
        try:
            raw = base64.b64decode(msg["values_b64"], validate=True)
        except ValueError as e:
            raise ProtocolError("invalid", "$.values_b64", f"not base64: {e}") from None
        if len(raw) != 4 * n:
            raise ProtocolError("invalid", "$.values_b64", f"{len(raw)} bytes do not match shape {msg['shape']}")
        values = np.frombuffer(raw, dtype="<f4").astype(np.float64).reshape(msg["shape"])
    else:
        try:
            values = np.array(msg["values"], dtype=np.float64)
        except (ValueError, TypeError):
            raise ProtocolError("invalid", "$.values", "must be nested lists of numbers of equal lengths") from None
        if values.ndim not in (2, 3):
            raise ProtocolError("invalid", "$.values", f"must be 2-D or 3-D, got {values.ndim}-D")
    bad = ~np.isfinite(values) | (values < 0) | (values > MAX_REWARD)
    if bad.any():
        where = [int(c) for c in np.argwhere(bad)[0]]
        raise ProtocolError("invalid", "$.values", f"cell {where} is {float(values[tuple(where)])!r}; must be finite, "
                            f">= 0 and <= {MAX_REWARD:g} (so no plan's reward can overflow)")
    return values


def rewards_to_payload(values, *, binary: bool = False) -> dict:
    values = np.asarray(values, dtype=np.float64)
    msg = {"format": format_of("rewards")}
    if binary:
        msg["shape"] = list(values.shape)
        msg["values_b64"] = base64.b64encode(values.astype("<f4").tobytes()).decode()
    else:
        msg["values"] = values.tolist()
    return msg


# -- scenes -------------------------------------------------------------------------------------


def scene_from_payload(map_fields: dict, *, start, poi: Poi | None = None, rewards=None,
                       contacts=None, max_cells: int = 1_000_000) -> Scene:
    """The scene in force: map fields, the vehicle's cell, the POI and the rewards.

    Raises
    ------
    SceneError
        When they do not fit together (rewards of another shape, start blocked...).
    """
    data = dict(map_fields, format="vantage.scene/1", start=[int(c) for c in start])
    if poi is not None:
        data["poi"] = {"position": list(poi.position)}
        if poi.facing is not None:
            data["poi"]["facing"] = list(poi.facing)
    if rewards is not None:
        data["rewards"] = np.asarray(rewards).tolist()
    if contacts is not None and data.get("tether") is not None:
        data["tether"] = dict(data["tether"], contacts=[list(c) for c in contacts])
    return scene_from_dict(data, max_cells=max_cells)


def scene_to_payload(scene: Scene) -> tuple[dict, Poi | None, np.ndarray | None]:
    """The inverse of :func:`scene_from_payload`: ``(map_fields, poi, rewards)``, the
    map fields including ``start``."""
    data = scene_to_dict(scene)
    data.pop("format")
    poi = scene.poi
    data.pop("poi", None)
    rewards = np.asarray(scene.rewards) if scene.rewards is not None else None
    data.pop("rewards", None)
    data.pop("description", None)
    return data, poi, rewards


def scene_revision(scene: Scene) -> str:
    """A content hash of a scene (16 hex digits): equal scenes have equal revisions."""
    text = json.dumps(scene_to_dict(scene), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def current_scene_to_payload(map_fields: dict | None, poi: Poi | None, rewards, *, seq: int,
                             time: float | None = None) -> dict:
    """The scene in force as a ``vantage.current_scene/1`` message: the ``map``, ``poi``
    and ``rewards`` messages the service accepted (each null when it has none; large grids
    as base64) and ``revision``, a content hash of the three.

    ``seq`` rises with every accepted change, so a consumer can drop an older answer
    that arrives after a newer publication.
    """
    m = None
    if map_fields is not None:
        occ = decode_occupancy(map_fields["occupancy"])
        m = map_to_payload(map_fields, binary=occ.size > BINARY_CELLS)
    r = None
    if rewards is not None:
        r = rewards_to_payload(rewards, binary=np.size(rewards) > BINARY_CELLS)
    p = poi_to_payload(poi) if poi is not None else None
    revision = None
    if m is not None:
        h = hashlib.sha256(encode({"map": m, "poi": p, "rewards": r}))
        revision = h.hexdigest()[:16]
    msg = {"format": format_of("current_scene"), "seq": int(seq), "revision": revision, "map": m,
           "poi": p, "rewards": r}
    if time is not None:
        msg["time"] = float(time)
    return msg


def current_scene_from_payload(msg: dict) -> tuple[dict | None, Poi | None, np.ndarray | None]:
    """A checked ``vantage.current_scene/1`` message as ``(map_fields, poi, rewards)``;
    each inner message is checked against its own schema.

    Raises
    ------
    ProtocolError
        ``invalid``, naming the field (``$.map.resolution``).
    """
    out = []
    for key, kind, convert in (("map", "map", map_from_payload), ("poi", "poi", poi_from_payload),
                               ("rewards", "rewards", rewards_from_payload)):
        inner = msg[key]
        if inner is None:
            out.append(None)
            continue
        validate(inner, SCHEMAS[kind], f"$.{key}")
        try:
            out.append(convert(inner))
        except ProtocolError as e:
            raise ProtocolError(e.reason, "$." + key + e.field[1:], e.message) from None
    return tuple(out)


def plans_to_payload(plans) -> dict:
    """Plan messages (``vantage.plan/2``) as one ``vantage.plans/2`` answer."""
    return {"format": format_of("plans"), "plans": list(plans)}


def plans_from_payload(msg: dict) -> list[dict]:
    """The plan messages of a checked ``vantage.plans/2`` answer, each checked."""
    for k, plan in enumerate(msg["plans"]):
        validate(plan, SCHEMAS["plan"], f"$.plans[{k}]")
    return list(msg["plans"])


# -- plans, commands, replies -------------------------------------------------------------------


def plan_to_payload(plan, *, plan_id: str, scene_revision: str, state: str = "proposed", time: float | None = None,
                    reason: str | None = None, greedy=None, start_source: str | None = None,
                    home_source: str | None = None, home=None) -> dict:
    """A :class:`planner.Plan` as a ``vantage.plan/2`` message; ``greedy`` (a Plan, from
    :func:`planner.greedy_plan` on the same problem) goes in as the comparison;
    ``start_source``, ``home_source`` and ``home`` (map ENU metres) say where the
    plan's start came from (docs/mission.md, "The home")."""
    d = plan.to_dict()
    msg = {
        "format": format_of("plan"),
        "id": plan_id,
        "scene_revision": scene_revision,
        "state": state,
        "path": d["path"],
        "points": d["points"],
        "reward": d["reward"],
        "risk": d["risk"],
        "risk_breakdown": d["risk_breakdown"],
        "utility": d["utility"],
        "algorithm": d["algorithm"],
        "gap": _finite_or_none(d["stats"].get("gap")),
        # informational: what is not a finite scalar is left out (strict JSON)
        "stats": {k: v for k, v in d["stats"].items() if isinstance(v, (int, str, bool, type(None)))
                  or isinstance(v, float) and math.isfinite(v)},
    }
    if time is not None:
        msg["time"] = float(time)
    if reason:
        msg["reason"] = reason
    msg["start_source"] = start_source
    msg["home_source"] = home_source
    msg["home"] = None if home is None else [float(v) for v in home]
    msg["tether"] = d.get("tether")
    if greedy is not None and all(math.isfinite(v) for v in (greedy.reward, greedy.risk, greedy.utility)):
        g = greedy.to_dict()
        msg["greedy"] = {k: g[k] for k in ("path", "reward", "risk", "utility", "risk_breakdown")}
    return msg


def _finite_or_none(value):
    if isinstance(value, (int, float)) and not isinstance(value, bool) and not math.isfinite(value):
        return None
    return value


def upgrade_plan(msg: dict) -> dict:
    """A journaled plan of an earlier version as this version's message (a ``plan/1``
    does not say where its start came from: ``start_source`` None)."""
    if isinstance(msg, dict) and msg.get("format") == "vantage.plan/1":
        msg = dict(msg, format=format_of("plan"))
        for key in ("start_source", "home_source", "home", "tether"):
            msg.setdefault(key, None)
    return msg


def plan_from_payload(msg: dict):
    """A ``vantage.plan/2`` message back as a :class:`planner.Plan` (plus its id,
    revision and state as attributes of the returned tuple)."""
    from planner.base import Plan

    validate(msg, SCHEMAS["plan"])
    plan = Plan(
        cells=[tuple(c) for c in msg["path"]],
        points=np.array(msg["points"], dtype=np.float64),
        reward=float(msg["reward"]),
        risk=float(msg["risk"]),
        utility=float(msg["utility"]),
        breakdown=list(msg["risk_breakdown"]),
        algorithm=msg["algorithm"],
        stats=dict(msg.get("stats", {})),
        tether=msg.get("tether"),
    )
    return plan, msg["id"], msg["scene_revision"], msg["state"]


def command_from_payload(name: str, raw: bytes | None, parameters: str = "") -> dict:
    """A command query: the name from the key, ``plan_id`` from the payload or from
    the selector's parameters (``?plan_id=...``)."""
    if name not in COMMANDS:
        raise ProtocolError("invalid", "$.command", f"unknown command {name!r}; known: {', '.join(COMMANDS)}")
    msg = {"format": format_of("command")}
    if raw:
        msg = decode_input("command", raw)
    for part in (parameters or "").split(";"):
        key, _, value = part.partition("=")
        if key == "plan_id" and value and "plan_id" not in msg:
            validate(value, SCHEMAS["command"]["properties"]["plan_id"], "$.plan_id")
            msg["plan_id"] = value
    return {"command": name, **{k: v for k, v in msg.items() if k != "format"}}


def command_to_payload(plan_id: str | None = None, console: str | None = None) -> dict:
    msg = {"format": format_of("command")}
    if plan_id is not None:
        msg["plan_id"] = plan_id
    if console is not None:
        msg["console"] = console
    return msg


def reply_to_payload(command: str, ok: bool, state: str, reason: str = "", plan_id: str | None = None) -> dict:
    msg = {"format": format_of("reply"), "command": command, "ok": bool(ok), "state": state,
           "plan_id": plan_id}
    if reason:
        msg["reason"] = reason
    return msg
