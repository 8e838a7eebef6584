"""Who may do what over Zenoh: roles, the access-control rules they become, the TLS and
password settings of a session, and the check that keeps an unprotected service on
loopback (docs/security.md has the threat model).

The design in one paragraph: the service is the hub. It listens on ``tls/...`` endpoints
with mutual TLS, so every peer proves an identity with a certificate from the deployment's
own CA (the certificate's common name is the identity) and, optionally, a password too.
Every Vantage client connects to it in Zenoh ``client`` mode, so everything a client sends
or receives passes the service's access-control rules, which are generated here from the
``[security.identities]`` table: default deny, and per identity only the keys its roles
need. Commands travel on per-identity keys, ``<p>cmd/<name>/<identity>``, and an identity
may only query its own, so the identity the service reads off the key is the authenticated
one, whatever the payload claims. No peer but the service may put ``plan``, ``state``,
``events`` or ``scene``, answer a query, or declare ``alive/service``: the rules refuse
those from every remote peer.
"""

from __future__ import annotations

import ipaddress
import re

from planner.errors import VantageError

from .names import command_key

__all__ = ["SecurityError", "ROLES", "COMMAND_ROLE", "access_control", "link_settings", "is_loopback_endpoint",
           "check_exposure", "check_identity_name", "role_allows", "roles_of"]


class SecurityError(VantageError):
    """A security setting is wrong or missing; names the field and the value."""

    exit_code = 2


#: The roles an identity may hold, and what each may do (docs/security.md).
ROLES = {
    "feeder": "put map, poi, pose and rewards",
    "observer": "subscribe to plan, state, events and scene; query scene and plans",
    "operator": "what an observer may, plus every command: approve, reject, abort, hold, land, return, replan",
}
#: The role a command needs.
COMMAND_ROLE = {name: "operator" for name in ("approve", "reject", "abort", "hold", "land", "return", "replan")}

_INPUTS = ("map", "poi", "pose", "rewards")
_OUTPUTS = ("plan", "state", "events", "scene")
_SNAPSHOTS = ("scene", "plans")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,62}$")


def check_identity_name(name, where: str = "security.identities") -> str:
    """An identity is a certificate common name and a Zenoh key chunk: letters, digits,
    ``.``, ``_``, ``-``; 1 to 63 characters, not starting with punctuation."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise SecurityError(f"{where}: identity names are 1-63 letters, digits, '.', '_' or '-' "
                            f"(not first), got {name!r}")
    if name == "service":
        raise SecurityError(f"{where}: 'service' is the service's own identity and cannot be given a role")
    return name


def roles_of(identities: dict, where: str = "security.identities") -> dict[str, tuple[str, ...]]:
    """``{name: roles}`` checked: known names and roles, at least one role each."""
    if not isinstance(identities, dict):
        raise SecurityError(f"{where}: must be a table of NAME = [ROLES], got {identities!r}")
    out = {}
    for name, roles in identities.items():
        check_identity_name(name, where)
        if isinstance(roles, str):
            roles = [roles]
        if not isinstance(roles, list) or not roles:
            raise SecurityError(f"{where}.{name}: must be a list of roles ({', '.join(ROLES)}), got {roles!r}")
        for r in roles:
            if r not in ROLES:
                raise SecurityError(f"{where}.{name}: unknown role {r!r}; roles: {', '.join(ROLES)}")
        out[name] = tuple(dict.fromkeys(roles))
    return out


def role_allows(roles, command: str) -> bool:
    return COMMAND_ROLE.get(command) in tuple(roles)


def access_control(prefix: str, identities: dict, *, mtls: bool = True, passwords: bool = False) -> dict:
    """The Zenoh ``access_control`` block of the service's session for ``identities``
    (``{name: [roles]}``): default deny; each identity is a subject matched by its
    certificate's common name (``mtls``) and/or its user name (``passwords``; both must
    match when both are on).

    Every identity may query its own command keys (``<p>cmd/*/<name>``: the service then
    answers, refusing what its roles do not allow) and declare its own console token. A
    feeder may put the inputs; an observer and an operator may subscribe to the outputs and
    query the snapshots. Nothing lets a remote peer put an output, declare a queryable or
    declare ``alive/service``: only the service's own session does those.
    """
    if not (mtls or passwords):
        raise SecurityError("security: an identity needs a certificate (security.mtls) or a password "
                            "(security.users); both are off")
    p = prefix
    rules = []
    subjects = []
    policies = []
    watch_in = {"id": "watch-in", "flows": ["ingress"], "permission": "allow",
                "messages": ["declare_subscriber", "query"],
                "key_exprs": [p + k for k in _OUTPUTS + _SNAPSHOTS]}
    watch_out = {"id": "watch-out", "flows": ["egress"], "permission": "allow",
                 "messages": ["put", "delete", "reply", "declare_queryable"],
                 "key_exprs": [p + k for k in _OUTPUTS + _SNAPSHOTS]}
    feed_in = {"id": "feed-in", "flows": ["ingress"], "permission": "allow", "messages": ["put"],
               "key_exprs": [p + k for k in _INPUTS]}
    feed_out = {"id": "feed-out", "flows": ["egress"], "permission": "allow", "messages": ["declare_subscriber"],
                "key_exprs": [p + k for k in _INPUTS]}
    alive_in = {"id": "alive-watch-in", "flows": ["ingress"], "permission": "allow",
                "messages": ["declare_liveliness_subscriber", "liveliness_query"], "key_exprs": [p + "alive/**"]}
    alive_out = {"id": "alive-watch-out", "flows": ["egress"], "permission": "allow",
                 "messages": ["liveliness_token"], "key_exprs": [p + "alive/**"]}
    rules += [watch_in, watch_out, feed_in, feed_out, alive_in, alive_out]
    for name, roles in roles_of(identities).items():
        subject = {"id": f"id-{name}"}
        if mtls:
            subject["cert_common_names"] = [name]
        if passwords:
            subject["usernames"] = [name]
        subjects.append(subject)
        own = [
            {"id": f"cmd-in-{name}", "flows": ["ingress"], "permission": "allow", "messages": ["query"],
             "key_exprs": [command_key(p, "*", name)]},
            {"id": f"cmd-out-{name}", "flows": ["egress"], "permission": "allow",
             "messages": ["reply", "declare_queryable"], "key_exprs": [command_key(p, "*", name)]},
            {"id": f"token-{name}", "flows": ["ingress"], "permission": "allow", "messages": ["liveliness_token"],
             "key_exprs": [f"{p}alive/console/{name}"]},
        ]
        rules += own
        granted = [r["id"] for r in own] + ["alive-watch-in", "alive-watch-out"]
        if "feeder" in roles:
            granted += ["feed-in", "feed-out"]
        if "observer" in roles or "operator" in roles:
            granted += ["watch-in", "watch-out"]
        policies.append({"rules": granted, "subjects": [subject["id"]]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def link_settings(sec, *, listening: bool) -> dict:
    """The ``transport`` settings (TLS, user/password) of a session for the
    :class:`~mission.config.SecurityConfig` ``sec``: the service's (``listening``) or a
    client's. Empty when security is off."""
    if not sec.enabled:
        return {}
    tls = {"root_ca_certificate": sec.ca, "verify_name_on_connect": True, "enable_mtls": bool(sec.mtls)}
    if listening:
        tls.update(listen_private_key=sec.key, listen_certificate=sec.certificate)
    if sec.certificate and sec.key:
        tls.update(connect_private_key=sec.key, connect_certificate=sec.certificate)
    out = {"link": {"tls": tls}}
    auth = {}
    if listening and sec.users:
        auth["dictionary_file"] = sec.users
    if sec.user:
        auth["user"] = sec.user
        auth["password"] = sec.password()
    if auth:
        out["auth"] = {"usrpwd": auth}
    return out


def is_loopback_endpoint(endpoint: str) -> bool:
    """Does this listen endpoint bind loopback only (127.0.0.0/8, ::1, ``localhost``)?
    ``0.0.0.0``, ``[::]``, a name or another address are not."""
    from .config import endpoint_parts

    _, host, _ = endpoint_parts(endpoint, "zenoh.listen")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_exposure(cfg, *, insecure: bool = False) -> str:
    """Refuse a service that would listen beyond loopback with no security configured.

    Returns the security mode to report (``mtls``, ``mtls+password``, ``password``, ``off``
    on loopback, or ``insecure``). With security on, every listen endpoint must be TLS.

    Raises
    ------
    SecurityError
        Non-loopback listening without ``[security]`` and without ``insecure``; or a
        non-TLS listen endpoint with security on.
    """
    sec = cfg.security
    listen = list(cfg.zenoh.listen)
    if sec.enabled:
        if listen and not (sec.certificate and sec.key):
            raise SecurityError("security.certificate and security.key: a secured service listening on "
                                f"{listen[0]!r} needs its own certificate and key (service/service.pem and "
                                "service.key from `vantage security init`)")
        for ep in listen:
            if not ep.startswith("tls/"):
                raise SecurityError(f"zenoh.listen: {ep!r} is not a tls/ endpoint, and [security] is on: every "
                                    "endpoint of a secured service must be TLS (e.g. tls/0.0.0.0:7447)")
        return "mtls+password" if sec.mtls and sec.users else ("mtls" if sec.mtls else "password")
    exposed = [ep for ep in listen if not is_loopback_endpoint(ep)]
    if exposed and not insecure:
        raise SecurityError(f"zenoh.listen: {exposed[0]!r} is reachable beyond this machine and [security] is not "
                            "configured: anyone on the network could command the vehicle. Run `vantage security "
                            "init DIR` and serve with its service.toml, or pass --insecure to accept the risk")
    return "insecure" if exposed else "off"
