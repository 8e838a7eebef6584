"""The service's configuration: one TOML file, every field typed, defaulted and
documented here (docs/deployment.md is checked against this by the tests).

Sections are dataclasses; each field's ``metadata["doc"]`` says what it means and its
unit. :func:`load_config` reads a file (``tomllib``) and :func:`apply_overrides` takes
``section.field=value`` overrides from the command line.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from planner.errors import VantageError

__all__ = ["ConfigError", "ZenohConfig", "VehicleConfig", "PlannerConfig", "MissionConfig", "JournalConfig",
           "SecurityConfig", "ServiceConfig", "load_config", "apply_overrides", "parse_policy", "zenoh_config_json",
           "open_zenoh_session", "ConnectError", "check_endpoint", "check_key_chunk", "ZENOH_PROTOCOLS"]


class ConfigError(VantageError):
    """A configuration file or override is wrong; names the field and the value."""

    exit_code = 2


def _f(default, doc: str, **kw):
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: json.loads(json.dumps(d)), metadata={"doc": doc}, **kw)
    return field(default=default, metadata={"doc": doc}, **kw)


@dataclass
class ZenohConfig:
    mode: str = _f("peer", "Zenoh session mode: `peer` or `client`")
    listen: list = _f(["tcp/127.0.0.1:7447"], "endpoints this session listens on (explicit; loopback by default)")
    connect: list = _f([], "endpoints this session connects to (routers or other peers)")
    multicast_scouting: bool = _f(False, "multicast scouting (off: peers are found only through explicit endpoints)")
    gossip_scouting: bool = _f(False, "gossip scouting (off by default)")
    lease_ms: int = _f(3000, "transport lease, milliseconds: a hung peer's liveliness token disappears after this")
    prefix: str = _f("", "key prefix of every topic; empty means `vantage/<vehicle_id>/`")


@dataclass
class VehicleConfig:
    id: str = _f("vehicle1", "vehicle id, used in the default key prefix")
    url: str = _f("udpin://127.0.0.1:14540", "MAVSDK connection URL of the vehicle")
    home: list = _f([], "map ENU position (metres) of the vehicle's home; empty: the map's start cell on the ground")
    speed: float = _f(0.5, "speed limit along a plan, metres per second")
    acceptance: float = _f(0.0, "waypoint acceptance radius, metres; 0: 0.3 cells, at most 0.1 m")
    connect_timeout: float = _f(10.0, "seconds to wait for the vehicle to answer and be ready")
    link_timeout: float = _f(1.0, "seconds of telemetry silence (0 < s < 2: a lost link is always reported within 2 s) "
                             "after which the link counts as lost and a flight in progress ends in a hold")
    deviation_limit: float = _f(0.0, "metres off the plan's path that count as leaving it (replan); 0: 2 cells")
    max_speed: float = _f(3.0, "fastest the vehicle can move, m/s: an external pose that jumps further than this "
                          "allows (plus 0.5 m) since the last accepted one is refused as implausible")
    pose_tolerance: float = _f(0.0, "metres an external pose may differ from the vehicle's own telemetry before it "
                               "is refused as implausible; 0: max(2 cells, 1 m)")
    signing_key: str = _f("", "MAVLink 2 signing key file (64 hex digits, `vantage vehicle keygen`); set: every "
                          "packet to and from the vehicle is signed and checked (docs/vehicle.md), empty: unsigned")


@dataclass
class PlannerConfig:
    algorithm: str = _f("approx", "planner name (`vantage plan --help` lists them)")
    worker: str = _f("process", "where planning runs: `process` (a worker process) or `thread`")
    max_cells: int = _f(1_000_000, "largest map accepted, cells")
    risk: dict = _f({}, "risk weights and thresholds (docs/risk-model.md), applied to maps that give none")
    reward: dict = _f({}, "viewpoint-reward tunables (docs/risk-model.md), applied to maps that give none")
    time_limit: float = _f(60.0, "planning budget, seconds per job (0 < s <= 3600): over it `exact` returns its best "
                           "plan so far, any other job is stopped with `planning_failed`")
    max_labels: int = _f(20_000_000, "planning budget of `approx`, search labels (cells x (moves + 1)); a bigger "
                         "search is refused with `planning_failed` before it starts")
    improve_seconds: float = _f(10.0, "seconds (0 to 3600; 0: off) the worker runs `exact` on a proposed plan's scene "
                                "while it awaits the operator; a better plan replaces the proposal (docs/mission.md)")
    improve_margin: float = _f(0.02, "relative utility (0 to 1) by which an unproven `exact` plan must beat the "
                               "proposal to replace it; a proven optimum that is better always does")
    improve_max_cells: int = _f(4096, "largest map (cells) whose proposal is improved; `exact` cannot prove or "
                                "much improve a bigger one in seconds (docs/performance.md), so it is not tried")


@dataclass
class MissionConfig:
    approval: str = _f("operator", "approval policy: `operator`, `auto`, or `auto-below-risk=X` (auto when risk <= X)")
    hold_seconds: float = _f(0.0, "seconds to hold at the viewpoint before returning; 0: hold until a command")
    state_rate: float = _f(5.0, "state topic rate, messages per second")
    low_battery: float = _f(0.25, "battery fraction (0..1) below which the vehicle returns along the flown path "
                            "and lands, whatever the approval policy; 0: never")
    max_bytes: dict = _f({}, "per-topic payload limits in bytes, e.g. {map = 4000000}; missing topics keep defaults")


@dataclass
class JournalConfig:
    path: str = _f("vantage-journal.sqlite", "the journal file (SQLite, append-only, fsync'd)")
    keep_scenes: int = _f(20, "blobs (maps, rewards) of the last this many scene entries are never pruned (1-10000)")
    prune_every: int = _f(10, "prune the blobs no longer kept after this many new ones (1-100000)")


@dataclass
class SecurityConfig:
    ca: str = _f("", "the deployment CA's certificate (PEM); set: security is on (TLS, identities, access rules; "
                 "docs/security.md), empty: off (loopback only)")
    certificate: str = _f("", "this program's certificate (PEM) signed by the CA: the service's, or a client's "
                          "(its common name is the client's identity)")
    key: str = _f("", "the private key (PEM) of `certificate`; keep it readable by its owner only")
    mtls: bool = _f(True, "mutual TLS: every client must present a certificate from the CA (service side)")
    users: str = _f("", "service side: a Zenoh user/password file (`name:password` lines); set: every client "
                    "must also log in, as the identity its certificate names when mtls is on")
    user: str = _f("", "client side: the user name to log in as (with `password_file`)")
    password_file: str = _f("", "client side: a file holding this client's password (one line)")
    identity: str = _f("", "client side: the identity this client commands as; empty: the certificate's common "
                       "name, else `user`")
    identities: dict = _f({}, "service side: every identity and its roles, e.g. {alice = [\"operator\"], "
                          "lidar = [\"feeder\"]}; roles: feeder, observer, operator")

    @property
    def enabled(self) -> bool:
        return bool(self.ca)

    def password(self) -> str:
        try:
            with open(self.password_file) as f:
                return f.readline().strip()
        except OSError as e:
            raise ConfigError(f"security.password_file: cannot read {self.password_file!r}: {e.strerror}") from None

    def resolve_identity(self) -> str:
        """The identity a client commands as: ``identity``, else the certificate's common
        name, else ``user``."""
        if self.identity:
            return self.identity
        if self.certificate:
            from .pki import certificate_common_name

            return certificate_common_name(self.certificate)
        return self.user

    def validate(self) -> None:
        if not self.enabled:
            for name in ("certificate", "key", "users", "user", "password_file"):
                if getattr(self, name):
                    raise ConfigError(f"security.{name}: set to {getattr(self, name)!r} but security.ca is "
                                      "empty: security is on only with the CA's certificate")
            return
        for name in ("ca", "certificate", "key", "users", "password_file"):
            path = getattr(self, name)
            if path and not Path(path).is_file():
                raise ConfigError(f"security.{name}: no such file {path!r}")
        if bool(self.certificate) != bool(self.key):
            raise ConfigError(f"security.certificate and security.key: give both or neither, got "
                              f"{self.certificate!r} and {self.key!r}")
        if bool(self.user) != bool(self.password_file):
            raise ConfigError(f"security.user and security.password_file: give both or neither, got "
                              f"{self.user!r} and {self.password_file!r}")
        from .security import SecurityError, roles_of

        try:  # kept checked and in one shape: name -> list of roles
            self.identities = {name: list(roles) for name, roles in roles_of(self.identities).items()}
        except SecurityError as e:
            raise ConfigError(str(e)) from None


@dataclass
class ServiceConfig:
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    journal: JournalConfig = field(default_factory=JournalConfig)
    security: SecurityConfig = field(default_factory=SecurityConfig)

    @property
    def prefix(self) -> str:
        p = self.zenoh.prefix or f"vantage/{self.vehicle.id}/"
        return p if p.endswith("/") else p + "/"

    def validate(self) -> ServiceConfig:
        if self.zenoh.mode not in ("peer", "client"):
            raise ConfigError(f"zenoh.mode: must be 'peer' or 'client', got {self.zenoh.mode!r}")
        for name in ("listen", "connect"):
            for endpoint in getattr(self.zenoh, name):
                check_endpoint(endpoint, f"zenoh.{name}")
        _check_prefix(self.zenoh.prefix, "zenoh.prefix")
        check_key_chunk(self.vehicle.id, "vehicle.id")
        _check_vehicle_url(self.vehicle.url)
        for where, low, strict, unit in _RANGES:
            section, name = where.split(".")
            _check_range(where, getattr(getattr(self, section), name), low, strict, unit)
        if self.vehicle.home and not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                         and math.isfinite(v) for v in self.vehicle.home):
            raise ConfigError(f"vehicle.home: must be [x, y, z] finite metres or empty, got {self.vehicle.home!r}")
        _check_max_bytes(self.mission.max_bytes)
        if self.planner.worker not in ("process", "thread"):
            raise ConfigError(f"planner.worker: must be 'process' or 'thread', got {self.planner.worker!r}")
        if not self.planner.time_limit <= 3600:
            raise ConfigError(f"planner.time_limit: must be > 0 and <= 3600 seconds, got {self.planner.time_limit!r}")
        if not self.planner.improve_seconds <= 3600:
            raise ConfigError(f"planner.improve_seconds: must be >= 0 and <= 3600 seconds, got "
                              f"{self.planner.improve_seconds!r}")
        if not self.planner.improve_margin <= 1:
            raise ConfigError(f"planner.improve_margin: must be a fraction in [0, 1], got "
                              f"{self.planner.improve_margin!r}")
        parse_policy(self.mission.approval)
        if self.vehicle.home and len(self.vehicle.home) != 3:
            raise ConfigError(f"vehicle.home: must be [x, y, z] metres or empty, got {self.vehicle.home!r}")
        if not 1 <= self.journal.keep_scenes <= 10_000:
            raise ConfigError(f"journal.keep_scenes: must be 1 to 10000 scenes, got {self.journal.keep_scenes!r}")
        if not 1 <= self.journal.prune_every <= 100_000:
            raise ConfigError(f"journal.prune_every: must be 1 to 100000 blobs, got {self.journal.prune_every!r}")
        if not self.vehicle.link_timeout < 2:
            raise ConfigError(f"vehicle.link_timeout: must be > 0 and < 2 seconds, got {self.vehicle.link_timeout!r}")
        if not 0 <= self.mission.low_battery < 1:
            raise ConfigError(f"mission.low_battery: must be a fraction in [0, 1), got {self.mission.low_battery!r}")
        if self.vehicle.signing_key:
            from vehicle.signing import load_key

            try:
                load_key(self.vehicle.signing_key)
            except VantageError as e:
                raise ConfigError(f"vehicle.signing_key: {e}") from None
        self.security.validate()
        return self


#: Every numeric field's lower bound: ``(field, low, strict, unit)``; strict means
#: ``> low``, else ``>= low``. Each must also be finite. Fields with an upper bound too
#: (``vehicle.link_timeout``, ``planner.time_limit``, ``planner.improve_*``, ``mission.low_battery``,
#: ``journal.*``) are checked in :meth:`ServiceConfig.validate`.
_RANGES = (
    ("zenoh.lease_ms", 0, True, "ms"),
    ("vehicle.speed", 0, True, "m/s"),
    ("vehicle.acceptance", 0, False, "m"),
    ("vehicle.connect_timeout", 0, True, "seconds"),
    ("vehicle.link_timeout", 0, True, "seconds"),
    ("vehicle.deviation_limit", 0, False, "m"),
    ("vehicle.max_speed", 0, True, "m/s"),
    ("vehicle.pose_tolerance", 0, False, "m"),
    ("planner.max_cells", 1, False, "cells"),
    ("planner.time_limit", 0, True, "seconds"),
    ("planner.max_labels", 1, False, "labels"),
    ("planner.improve_max_cells", 1, False, "cells"),
    ("planner.improve_seconds", 0, False, "seconds"),
    ("planner.improve_margin", 0, False, "(a fraction)"),
    ("mission.hold_seconds", 0, False, "seconds"),
    ("mission.state_rate", 0, True, "per second"),
)


def _check_range(where: str, value, low, strict: bool, unit: str) -> None:
    if not math.isfinite(value) or not (value > low if strict else value >= low):
        raise ConfigError(f"{where}: must be a finite number {'>' if strict else '>='} {low} {unit}, got {value!r}")


def _check_max_bytes(limits: dict) -> None:
    from .protocol import DEFAULT_MAX_BYTES

    for topic, limit in limits.items():
        if topic not in DEFAULT_MAX_BYTES:
            raise ConfigError(f"mission.max_bytes.{topic}: unknown topic; known: {', '.join(DEFAULT_MAX_BYTES)}")
        if isinstance(limit, bool) or not isinstance(limit, int) or limit <= 0:
            raise ConfigError(f"mission.max_bytes.{topic}: must be a whole number of bytes > 0, got {limit!r}")


def _check_vehicle_url(url: str) -> None:
    from vehicle.errors import UrlError
    from vehicle.urls import parse_url

    try:
        parse_url(url)
    except UrlError as e:
        raise ConfigError(f"vehicle.url: {e.reason}") from None


#: The Zenoh link protocols an endpoint may name.
ZENOH_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")


def check_endpoint(endpoint, where: str) -> str:
    """Check a Zenoh endpoint (``PROTOCOL/HOST:PORT``, optionally ``?metadata`` and
    ``#config``; ``unixsock-stream/PATH``) before Zenoh sees it; return it.

    Raises
    ------
    ConfigError
        Naming ``where`` (``zenoh.listen``, ``--connect``...) and the endpoint: not a
        string, an unknown or missing protocol, no host, or a port outside 1..65535.
    """
    endpoint_parts(endpoint, where)
    return endpoint


def endpoint_parts(endpoint, where: str = "endpoint") -> tuple[str, str, int | None]:
    """``(protocol, host, port)`` of a Zenoh endpoint, checked as :func:`check_endpoint`
    says; the host without an IPv6 address's brackets; for ``unixsock-stream`` the socket
    path and no port."""
    form = f"PROTOCOL/HOST:PORT with PROTOCOL one of {', '.join(ZENOH_PROTOCOLS)}"
    if not isinstance(endpoint, str):
        raise ConfigError(f"{where}: an endpoint must be a string ({form}), got {endpoint!r}")
    protocol, sep, rest = endpoint.partition("/")
    if not sep or protocol not in ZENOH_PROTOCOLS:
        raise ConfigError(f"{where}: {endpoint!r} is not a Zenoh endpoint; expected {form}, "
                          f"e.g. tcp/127.0.0.1:7447")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if protocol == "unixsock-stream":
        if not address:
            raise ConfigError(f"{where}: {endpoint!r} needs a socket path after unixsock-stream/")
        return protocol, address, None
    host, colon, port = address.rpartition(":")
    if not colon or not host or (host.startswith("[") != host.endswith("]")):
        raise ConfigError(f"{where}: {endpoint!r} needs HOST:PORT after {protocol}/ (an IPv6 host in brackets)")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ConfigError(f"{where}: {endpoint!r} has port {port!r}; a port must be a number in 1..65535")
    return protocol, host.removeprefix("[").removesuffix("]"), int(port)


_KEY_FORBIDDEN = "*$?#/"


def check_key_chunk(text, where: str) -> str:
    """Check one Zenoh key chunk (a vehicle id): not empty, none of ``* $ ? # /``."""
    if not isinstance(text, str) or not text or any(c in text for c in _KEY_FORBIDDEN) or text != text.strip():
        raise ConfigError(f"{where}: must be one Zenoh key chunk: not empty, no spaces around it and none of "
                          f"* $ ? # /, got {text!r}")
    return text


def _check_prefix(prefix: str, where: str) -> None:
    """An explicit key prefix: chunks separated by ``/`` (a trailing one allowed)."""
    if prefix:
        for chunk in prefix.removesuffix("/").split("/"):
            check_key_chunk(chunk, f"{where} {prefix!r}: a chunk")


def parse_policy(text: str) -> tuple[str, float | None]:
    """``operator`` | ``auto`` | ``auto-below-risk=X`` -> (kind, threshold)."""
    if text in ("operator", "auto"):
        return text, None
    kind, sep, value = text.partition("=")
    if kind == "auto-below-risk" and sep:
        try:
            return kind, float(value)
        except ValueError:
            pass
    raise ConfigError(f"mission.approval: must be operator, auto or auto-below-risk=X, got {text!r}")


_SECTIONS = {f.name: f.type for f in dataclasses.fields(ServiceConfig)}


def _section_class(name: str):
    return {"zenoh": ZenohConfig, "vehicle": VehicleConfig, "planner": PlannerConfig, "mission": MissionConfig,
            "journal": JournalConfig, "security": SecurityConfig}[name]


def _coerce(where: str, current, value):
    kind = type(current)
    if kind is bool:
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        if isinstance(value, bool):
            return value
    elif kind in (int, float):
        if isinstance(value, str):
            try:
                value = kind(value)
            except ValueError:
                raise ConfigError(f"{where}: must be a number, got {value!r}") from None
        if kind is int and isinstance(value, float) and not (math.isfinite(value) and value.is_integer()):
            raise ConfigError(f"{where}: must be a whole number, got {value!r}")
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return kind(value)
    elif kind is str:
        if isinstance(value, str):
            return value
    elif kind in (list, dict):
        if isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError:
                value = [v for v in value.split(",") if v] if kind is list else value
        if isinstance(value, kind):
            return value
    raise ConfigError(f"{where}: must be {kind.__name__}, got {value!r}")


def config_from_dict(data: dict) -> ServiceConfig:
    cfg = ServiceConfig()
    for section, values in data.items():
        if section not in _SECTIONS:
            raise ConfigError(f"{section}: unknown section; known: {', '.join(_SECTIONS)}")
        if not isinstance(values, dict):
            raise ConfigError(f"{section}: must be a table, got {values!r}")
        obj = getattr(cfg, section)
        known = {f.name for f in dataclasses.fields(obj)}
        for key, value in values.items():
            if key not in known:
                raise ConfigError(f"{section}.{key}: unknown field; known: {', '.join(sorted(known))}")
            setattr(obj, key, _coerce(f"{section}.{key}", getattr(obj, key), value))
    return cfg.validate()


def load_config(path) -> ServiceConfig:
    """Read a TOML config file; relative journal paths are taken from the file's folder."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except OSError as e:
        raise ConfigError(f"cannot read {path}: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path} is not valid TOML: {e}") from None
    # relative paths are the file's folder's: a config and its keys travel together
    for section, name in _PATH_FIELDS:
        values = data.get(section)
        value = values.get(name) if isinstance(values, dict) else None
        if isinstance(value, str) and value and not Path(value).is_absolute():
            values[name] = str(p.parent / value)
    cfg = config_from_dict(data)
    if not Path(cfg.journal.path).is_absolute():
        cfg.journal.path = str(p.parent / cfg.journal.path)
    return cfg


#: Fields holding file paths: a relative one in a config file is taken from the file's folder.
_PATH_FIELDS = (("vehicle", "signing_key"), ("security", "ca"), ("security", "certificate"), ("security", "key"),
                ("security", "users"),
                ("security", "password_file"))


def apply_overrides(cfg: ServiceConfig, overrides) -> ServiceConfig:
    """Apply ``section.field=value`` strings (``--set`` on the command line)."""
    for item in overrides or ():
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot:
            raise ConfigError(f"--set {item!r}: expected SECTION.FIELD=VALUE")
        if section not in _SECTIONS:
            raise ConfigError(f"{section}: unknown section; known: {', '.join(_SECTIONS)}")
        obj = getattr(cfg, section)
        if name not in {f.name for f in dataclasses.fields(obj)}:
            raise ConfigError(f"{key}: unknown field")
        setattr(obj, name, _coerce(key, getattr(obj, name), value))
    return cfg.validate()


def zenoh_config_json(z: ZenohConfig, *, listen=None, connect=None, security: SecurityConfig | None = None,
                      access: dict | None = None) -> str:
    """The JSON5 text of a Zenoh session config with every default we distrust set: the
    one builder of every Vantage session (service, client, console).

    ``listen`` and ``connect`` (lists of endpoints) replace ``z.listen`` and ``z.connect``
    when given. ``security`` (enabled) adds TLS and the password login
    (:func:`mission.security.link_settings`); ``access`` is an ``access_control`` block
    (the service's, :func:`mission.security.access_control`).

    Raises
    ------
    ConfigError
        ``zenoh.mode`` other than ``peer`` or ``client``, or a malformed endpoint
        (:func:`check_endpoint`): bad input, refused before Zenoh sees it.
    """
    if z.mode not in ("peer", "client"):
        raise ConfigError(f"zenoh.mode: must be 'peer' or 'client', got {z.mode!r}")
    listen = list(z.listen if listen is None else listen)
    connect = list(z.connect if connect is None else connect)
    for name, endpoints in (("zenoh.listen", listen), ("zenoh.connect", connect)):
        for endpoint in endpoints:
            check_endpoint(endpoint, name)
    transport = {"link": {"tx": {"lease": int(z.lease_ms)}}}
    if security is not None and security.enabled:
        from .security import link_settings

        extra = link_settings(security, listening=bool(listen))
        transport["link"].update(extra["link"])
        if "auth" in extra:
            transport["auth"] = extra["auth"]
    out = {
        "mode": z.mode,
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": bool(z.multicast_scouting)},
                     "gossip": {"enabled": bool(z.gossip_scouting)}},
        "transport": transport,
    }
    if access is not None:
        out["access_control"] = access
    return json.dumps(out)


class ConnectError(VantageError):
    """Nothing answered, though nothing was wrong with the input: a Zenoh session could not
    be opened (nothing listening, or refused: a wrong certificate, CA or password), or no
    service is alive at the prefix. Exit code 3."""

    exit_code = 3


def open_zenoh_session(z: ZenohConfig | None = None, *, listen=None, connect=None,
                       security: SecurityConfig | None = None, access: dict | None = None):
    """A Zenoh session opened with :func:`zenoh_config_json` of ``z`` (default: a
    loopback peer, scouting off); the caller closes it.

    Raises
    ------
    ConnectError
        A client-mode session (every secured client is one) that could reach no endpoint,
        or was refused by it.
    """
    import zenoh

    z = ZenohConfig() if z is None else z
    text = zenoh_config_json(z, listen=listen, connect=connect, security=security, access=access)
    try:
        return zenoh.open(zenoh.Config.from_json5(text))
    except zenoh.ZError as e:
        targets = ", ".join(z.connect if connect is None else connect) or ", ".join(z.listen if listen is None
                                                                                   else listen)
        why = str(e).split("  at ", 1)[0].strip()
        hint = (" (nothing listening there, or refused: is the certificate from the same CA, the password "
                "right, the identity known to the service?)" if security is not None and security.enabled
                else "")
        raise ConnectError(f"cannot open a Zenoh session to {targets}: {why}{hint}") from None


def documented_fields() -> list[tuple[str, object, str]]:
    """``(section.field, default, doc)`` for every field, for the docs."""
    out = []
    for section in _SECTIONS:
        cls = _section_class(section)
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            out.append((f"{section}.{f.name}", default, f.metadata["doc"]))
    return out
