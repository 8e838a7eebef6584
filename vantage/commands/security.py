"""``vantage security init|add``: a deployment's CA, certificates and config files
(docs/security.md)."""

from __future__ import annotations

__all__ = ["register"]


def register(sub) -> None:
    s = sub.add_parser("security", help="make the certificates and configs of a secured deployment",
                       description="Security for a deployment beyond loopback (docs/security.md): a CA, the "
                       "service's certificate and one certificate and config per named identity.")
    ssub = s.add_subparsers(dest="security_command", metavar="ACTION", required=True)
    i = ssub.add_parser("init", help="a new CA, the service's folder and one folder per identity",
                        description="Write DIR/ca (the CA: keep it off the field machines), DIR/service "
                        "(service.toml: serve with `vantage serve --config DIR/service/service.toml`) and one "
                        "folder per identity (vantage.toml: `vantage console --config DIR/NAME/vantage.toml`). "
                        "Keys are written 0600 in 0700 folders. DIR must not exist or be empty.")
    i.add_argument("dir", metavar="DIR")
    i.add_argument("--operator", action="append", default=[], metavar="NAME",
                   help="an identity that may watch and command (repeatable)")
    i.add_argument("--observer", action="append", default=[], metavar="NAME",
                   help="an identity that may only watch (repeatable)")
    i.add_argument("--feeder", action="append", default=[], metavar="NAME",
                   help="an identity that may publish map, poi, pose and rewards (repeatable)")
    i.add_argument("--identity", action="append", default=[], metavar="NAME=ROLE[+ROLE]",
                   help="an identity with several roles, e.g. bridge=feeder+operator (repeatable)")
    i.add_argument("--listen", default="tls/127.0.0.1:7447", metavar="ENDPOINT",
                   help="the service's TLS endpoint (default tls/127.0.0.1:7447; tls/0.0.0.0:7447 for a field "
                   "network)")
    i.add_argument("--host", action="append", default=[], metavar="NAME_OR_ADDRESS",
                   help="a name or address clients reach the service by, put in its certificate (repeatable; "
                   "localhost, 127.0.0.1 and ::1 are always in); the first goes into the clients' configs")
    i.add_argument("--vehicle-id", default="vehicle1", help="vehicle id of the configs (default vehicle1)")
    i.add_argument("--passwords", action="store_true",
                   help="also give every identity a random password (a second factor: users.txt and password)")
    i.add_argument("--days", type=int, default=825, help="certificate lifetime, days (default 825)")
    i.set_defaults(func=_init)
    a = ssub.add_parser("add", help="one more identity, signed by DIR's CA and added to its service.toml")
    a.add_argument("dir", metavar="DIR")
    a.add_argument("name", metavar="NAME")
    a.add_argument("roles", nargs="+", metavar="ROLE", help="feeder, observer and/or operator")
    a.set_defaults(func=_add)


def _identities(args) -> dict:
    from mission.security import SecurityError

    out: dict[str, list[str]] = {}
    for role in ("operator", "observer", "feeder"):
        for name in getattr(args, role):
            out.setdefault(name, []).append(role)
    for item in args.identity:
        name, sep, roles = item.partition("=")
        if not sep or not roles:
            raise SecurityError(f"--identity: expected NAME=ROLE[+ROLE], got {item!r}")
        out.setdefault(name, []).extend(roles.split("+"))
    return out


def _init(args) -> int:
    from mission.pki import init_security

    folders = init_security(args.dir, _identities(args), listen=args.listen, hosts=args.host,
                            vehicle_id=args.vehicle_id, passwords=args.passwords, days=args.days)
    print(f"wrote a new CA in {args.dir}/ca (keep ca.key off the field machines)")
    print(f"  service: vantage serve --config {folders.pop('service')}/service.toml")
    for name, folder in folders.items():
        print(f"  {name}: give them {folder}/ ; vantage console --config {folder}/vantage.toml")
    return 0


def _add(args) -> int:
    from mission.pki import add_identity

    folder = add_identity(args.dir, args.name, args.roles)
    print(f"{args.name}: wrote {folder}/ ; restart the service to load the new identity")
    return 0
