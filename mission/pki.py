"""A deployment's own small PKI: ``vantage security init`` (docs/security.md).

One CA, a certificate for the service (its subject alternative names are the hosts
clients connect to) and one per named identity (its common name is the identity the
service's access rules know it by), each with a ready config file, in a layout meant to be
handed out folder by folder::

    DIR/ca/         ca.pem, ca.key          the CA: keep it off the field machines
    DIR/service/    service.toml, ca.pem, service.pem, service.key [, users.txt]
    DIR/<name>/     vantage.toml, ca.pem, <name>.pem, <name>.key [, password]

Keys are EC P-256, written 0600 in 0700 folders; certificates are public. Uses the
``cryptography`` package (PyCA), the standard Python X.509 library, imported only here.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
import tomllib
from pathlib import Path

from .config import endpoint_parts
from .security import SecurityError, check_identity_name

__all__ = ["init_security", "add_identity", "certificate_common_name"]

_DAYS_CA = 3650


def _crypto():
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:  # pragma: no cover - a dependency of the distribution
        raise SecurityError("the `cryptography` package is not installed: pip install cryptography") from None
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def certificate_common_name(path) -> str:
    """The subject common name of the PEM certificate at ``path``."""
    x509, _, _, _, _, NameOID = _crypto()
    try:
        cert = x509.load_pem_x509_certificate(Path(path).read_bytes())
    except (OSError, ValueError) as e:
        raise SecurityError(f"security.certificate: cannot read a PEM certificate from {str(path)!r}: {e}") from None
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not names:
        raise SecurityError(f"security.certificate: {str(path)!r} has no common name")
    return str(names[0].value)


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _write_public(path: Path, data: bytes) -> None:
    path.write_bytes(data)
    path.chmod(0o644)


def _mkdir_private(path: Path) -> None:
    path.mkdir(mode=0o700, parents=False, exist_ok=True)
    path.chmod(0o700)


def _now():
    return datetime.datetime.now(datetime.UTC)


def _key_pem(key) -> bytes:
    _, _, serialization, _, _, _ = _crypto()
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert) -> bytes:
    _, _, serialization, _, _, _ = _crypto()
    return cert.public_bytes(serialization.Encoding.PEM)


def _make_ca(name: str):
    x509, hashes, _, ec, _, NameOID = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=_DAYS_CA))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False),
                           critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def _make_leaf(ca_key, ca_cert, name: str, hosts=(), days: int = 825):
    x509, hashes, _, ec, ExtendedKeyUsageOID, NameOID = _crypto()
    key = ec.generate_private_key(ec.SECP256R1())
    now = _now()
    alt = []
    for h in hosts:
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            alt.append(x509.DNSName(h))
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
               .issuer_name(ca_cert.subject).public_key(key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5))
               .not_valid_after(now + datetime.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
               .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                     ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                              critical=False)
               # a client's name as a DNS name too: a client certificate never matches a service host
               .add_extension(x509.SubjectAlternativeName(alt or [x509.DNSName(f"{name}.vantage.invalid")]),
                              critical=False))
    return key, builder.sign(ca_key, hashes.SHA256())


def _toml_list(items) -> str:
    return "[" + ", ".join(f'"{i}"' for i in items) + "]"


def _service_toml(listen: str, vehicle_id: str, identities: dict, passwords: bool) -> str:
    lines = ["# The mission service's config, written by `vantage security init` (docs/security.md).",
             "# Paths are relative to this file's folder. Serve with: vantage serve --config service.toml",
             "[zenoh]", f"listen = {_toml_list([listen])}", "", "[vehicle]", f'id = "{vehicle_id}"', "",
             "[security]", 'ca = "ca.pem"', 'certificate = "service.pem"', 'key = "service.key"', "mtls = true"]
    if passwords:
        lines.append('users = "users.txt"')
    lines += ["", "[security.identities]"]
    lines += [f"{name} = {_toml_list(roles)}" for name, roles in identities.items()]
    return "\n".join(lines) + "\n"


def _client_toml(name: str, roles, connect: str, vehicle_id: str, passwords: bool) -> str:
    lines = [f"# {name}'s client config ({', '.join(roles)}), written by `vantage security init`.",
             "# Paths are relative to this file's folder. Use with: vantage console --config vantage.toml",
             "# (also publish, command and ros).", "[zenoh]", 'mode = "client"', f"connect = {_toml_list([connect])}",
             "", "[vehicle]", f'id = "{vehicle_id}"', "", "[security]", 'ca = "ca.pem"',
             f'certificate = "{name}.pem"', f'key = "{name}.key"', f'identity = "{name}"']
    if passwords:
        lines += [f'user = "{name}"', 'password_file = "password"']
    return "\n".join(lines) + "\n"


def _tls_endpoint(listen: str) -> tuple[str, int]:
    """``(host, port)`` of the service's ``--listen`` endpoint, which must be TLS."""
    protocol, host, port = endpoint_parts(listen, "--listen")
    if protocol != "tls":
        raise SecurityError(f"--listen: must be a tls/HOST:PORT endpoint, got {listen!r}")
    return host, port


def init_security(folder, identities: dict, *, listen: str = "tls/127.0.0.1:7447", hosts=(),
                  vehicle_id: str = "vehicle1", passwords: bool = False, days: int = 825) -> dict:
    """Write a new deployment's CA, service and identity folders under ``folder``
    (which must not exist or be empty) and return ``{name: folder}``.

    ``identities`` is ``{name: [roles]}``; ``hosts`` the names and addresses clients
    reach the service by (always with ``localhost``, ``127.0.0.1`` and ``::1``), the first
    one going into the clients' ``connect``.
    """
    from .security import roles_of

    root = Path(folder)
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise SecurityError(f"DIR: {str(root)!r} exists and is not an empty folder; refusing to overwrite keys")
    identities = roles_of(identities, where="identities")
    if not identities:
        raise SecurityError("identities: name at least one (--operator, --observer or --feeder)")
    if not 1 <= days <= 3650:
        raise SecurityError(f"--days: must be 1 to 3650, got {days!r}")
    listen_host, port = _tls_endpoint(listen)
    specific = [listen_host] if listen_host not in ("0.0.0.0", "::", "") else []
    given = list(hosts)
    hosts = list(dict.fromkeys([*given, *specific, "127.0.0.1", "localhost", "::1"]))
    connect_host = hosts[0]
    connect = f"tls/[{connect_host}]:{port}" if ":" in connect_host else f"tls/{connect_host}:{port}"
    root.mkdir(mode=0o700, parents=True, exist_ok=True)
    root.chmod(0o700)
    ca_key, ca_cert = _make_ca(f"vantage CA {secrets.token_hex(4)}")
    ca_pem = _cert_pem(ca_cert)
    _mkdir_private(root / "ca")
    _write_private(root / "ca" / "ca.key", _key_pem(ca_key))
    _write_public(root / "ca" / "ca.pem", ca_pem)

    out = {}
    svc = root / "service"
    _mkdir_private(svc)
    key, cert = _make_leaf(ca_key, ca_cert, "service", hosts, days)
    _write_private(svc / "service.key", _key_pem(key))
    _write_public(svc / "service.pem", _cert_pem(cert))
    _write_public(svc / "ca.pem", ca_pem)
    users = []
    for name, roles in identities.items():
        d = root / name
        _mkdir_private(d)
        key, cert = _make_leaf(ca_key, ca_cert, name, (), days)
        _write_private(d / f"{name}.key", _key_pem(key))
        _write_public(d / f"{name}.pem", _cert_pem(cert))
        _write_public(d / "ca.pem", ca_pem)
        if passwords:
            pw = secrets.token_urlsafe(24)
            _write_private(d / "password", (pw + "\n").encode())
            users.append(f"{name}:{pw}")
        (d / "vantage.toml").write_text(_client_toml(name, roles, connect, vehicle_id, passwords))
        out[name] = d
    if passwords:
        _write_private(svc / "users.txt", ("\n".join(users) + "\n").encode())
    (svc / "service.toml").write_text(_service_toml(listen, vehicle_id, identities, passwords))
    out["service"] = svc
    return out


def add_identity(folder, name: str, roles, *, days: int = 825) -> Path:
    """Sign one more identity with the CA in ``folder/ca`` and add it to the service's
    ``service.toml`` (restart the service to load it). Not with passwords (add the line
    to users.txt by hand)."""
    x509, _, serialization, _, _, _ = _crypto()
    from .security import roles_of

    root = Path(folder)
    check_identity_name(name, where="NAME")
    roles = roles_of({name: list(roles)}, where="--role")[name]
    service_toml = root / "service" / "service.toml"
    if not service_toml.is_file() or not (root / "ca" / "ca.key").is_file():
        raise SecurityError(f"DIR: {str(root)!r} is not a folder written by `vantage security init` "
                            "(no ca/ca.key or service/service.toml)")
    if (root / name).exists():
        raise SecurityError(f"NAME: {name!r} exists already in {str(root)!r}")
    text = service_toml.read_text()
    if (root / "service" / "users.txt").exists():
        raise SecurityError("DIR: this deployment uses passwords: add identities with `vantage security init` "
                            "into a new folder, or by hand (docs/security.md)")
    ca_key = serialization.load_pem_private_key((root / "ca" / "ca.key").read_bytes(), password=None)
    ca_cert = x509.load_pem_x509_certificate((root / "ca" / "ca.pem").read_bytes())
    connect, vehicle_id = "tls/127.0.0.1:7447", "vehicle1"
    for other in root.iterdir():
        client = other / "vantage.toml"
        if client.is_file():
            data = tomllib.loads(client.read_text())
            connect = data.get("zenoh", {}).get("connect", [connect])[0]
            vehicle_id = data.get("vehicle", {}).get("id", vehicle_id)
            break
    d = root / name
    _mkdir_private(d)
    key, cert = _make_leaf(ca_key, ca_cert, name, (), days)
    _write_private(d / f"{name}.key", _key_pem(key))
    _write_public(d / f"{name}.pem", _cert_pem(cert))
    _write_public(d / "ca.pem", (root / "ca" / "ca.pem").read_bytes())
    (d / "vantage.toml").write_text(_client_toml(name, roles, connect, vehicle_id, False))
    service_toml.write_text(text.rstrip("\n") + f"\n{name} = {_toml_list(roles)}\n")
    return d

