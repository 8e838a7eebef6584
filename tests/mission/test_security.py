"""Security (docs/security.md): identities from Zenoh's own mutual TLS (and passwords),
roles enforced by the access rules the service generates, the authenticated identity in
the journal, and a service that will not open itself to the network unprotected.

Every session here is a real Zenoh session on 127.0.0.1 with TLS on."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time

import pytest

from mission import protocol as P
from mission.client import MissionClient
from mission.config import ConfigError, ConnectError, SecurityConfig, ServiceConfig, load_config
from mission.pki import certificate_common_name, init_security
from mission.security import (
    SecurityError,
    access_control,
    check_exposure,
    is_loopback_endpoint,
    roles_of,
)
from mission.stack import ServiceThread, free_tcp_port

IDENTITIES = {"alice": ["operator"], "tablet": ["observer"], "lidar": ["feeder"],
              "bridge": ["feeder", "operator"]}


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """One deployment's folders, and a second deployment's (another CA)."""
    root = tmp_path_factory.mktemp("security")
    init_security(root / "site", IDENTITIES)
    init_security(root / "other", {"alice": ["operator"]})
    return root


def _client(pki, who, endpoint, prefix="vantage/sim/", site="site"):
    sec = load_config(pki / site / who / "vantage.toml").security
    return MissionClient(prefix, [endpoint], security=sec)


# -- pure parts --------------------------------------------------------------------------------


def test_loopback_endpoints_are_told_from_exposed_ones():
    for ep in ("tcp/127.0.0.1:7447", "tls/127.0.0.5:1", "tcp/[::1]:7447", "tcp/localhost:7447",
               "udp/127.0.0.1:7447#iface=lo"):
        assert is_loopback_endpoint(ep), ep
    for ep in ("tcp/0.0.0.0:7447", "tcp/[::]:7447", "tls/192.168.1.10:7447", "tcp/ground.local:7447"):
        assert not is_loopback_endpoint(ep), ep


def test_exposure_check_refuses_an_open_service_and_names_the_endpoint():
    cfg = ServiceConfig()
    assert check_exposure(cfg) == "off"
    cfg.zenoh.listen = ["tcp/127.0.0.1:7447", "tcp/0.0.0.0:7448"]
    with pytest.raises(SecurityError, match=r"zenoh.listen: 'tcp/0.0.0.0:7448' is reachable beyond this machine"):
        check_exposure(cfg)
    assert check_exposure(cfg, insecure=True) == "insecure"


def test_a_secured_service_must_listen_on_tls_only(pki):
    cfg = load_config(pki / "site" / "service" / "service.toml")
    assert check_exposure(cfg) == "mtls"
    cfg.zenoh.listen = ["tcp/127.0.0.1:7447"]
    with pytest.raises(SecurityError, match=r"'tcp/127.0.0.1:7447' is not a tls/ endpoint"):
        check_exposure(cfg)
    cfg.zenoh.listen = ["tls/127.0.0.1:7447"]
    cfg.security.certificate = cfg.security.key = ""
    with pytest.raises(SecurityError, match=r"needs its own certificate and key"):
        check_exposure(cfg)


def test_access_rules_default_deny_and_tie_commands_to_the_identity():
    acl = access_control("vantage/v/", {"alice": ["operator"], "lidar": ["feeder"]})
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    by_subject = {p["subjects"][0]: set(p["rules"]) for p in acl["policies"]}
    assert {s["id"]: s["cert_common_names"] for s in acl["subjects"]} == {"id-alice": ["alice"],
                                                                         "id-lidar": ["lidar"]}
    # each identity may query only its own command keys
    assert rules["cmd-in-alice"]["key_exprs"] == ["vantage/v/cmd/*/alice"]
    assert "cmd-in-lidar" not in by_subject["id-alice"] and "cmd-in-alice" not in by_subject["id-lidar"]
    # the feeder puts inputs and does not watch; the operator watches and does not feed
    assert "feed-in" in by_subject["id-lidar"] and "watch-in" not in by_subject["id-lidar"]
    assert "watch-in" in by_subject["id-alice"] and "feed-in" not in by_subject["id-alice"]
    # no remote peer may put an output, answer a query or declare the service's token
    for rule in acl["rules"]:
        if "ingress" in rule["flows"]:
            assert not {"declare_queryable", "reply"} & set(rule["messages"]), rule
            if "put" in rule["messages"]:
                assert all(k.split("/")[-1] in ("map", "poi", "pose", "rewards") for k in rule["key_exprs"]), rule
            if "liveliness_token" in rule["messages"]:
                assert all("/alive/console/" in k for k in rule["key_exprs"]), rule
    both = access_control("vantage/v/", {"alice": ["operator"]}, passwords=True)
    assert both["subjects"] == [{"id": "id-alice", "cert_common_names": ["alice"], "usernames": ["alice"]}]


@pytest.mark.parametrize("identities, message", [
    ({"service": ["operator"]}, "'service' is the service's own identity"),
    ({"al ice": ["operator"]}, "identity names are 1-63 letters"),
    ({"alice": ["pilot"]}, "security.identities.alice: unknown role 'pilot'"),
    ({"alice": []}, "security.identities.alice: must be a list of roles"),
])
def test_bad_identity_tables_are_refused_by_name(identities, message):
    with pytest.raises(SecurityError, match=message):
        roles_of(identities)


def test_init_writes_private_keys_and_refuses_to_overwrite(pki, tmp_path):
    site = pki / "site"
    assert stat.S_IMODE(site.stat().st_mode) == 0o700
    for path in [site / "ca" / "ca.key", site / "service" / "service.key",
                 *(site / name / f"{name}.key" for name in IDENTITIES)]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
        assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700, path.parent
    assert certificate_common_name(site / "tablet" / "tablet.pem") == "tablet"
    assert certificate_common_name(site / "service" / "service.pem") == "service"
    cfg = load_config(site / "service" / "service.toml")
    assert {k: list(v) for k, v in cfg.security.identities.items()} == IDENTITIES
    client = load_config(site / "alice" / "vantage.toml")
    assert client.security.resolve_identity() == "alice" and client.zenoh.connect == ["tls/127.0.0.1:7447"]
    assert not (site / "alice" / "ca.key").exists()  # the CA key is never handed out
    with pytest.raises(SecurityError, match="exists and is not an empty folder"):
        init_security(site, {"x": ["observer"]})


def test_security_settings_are_checked_at_load(tmp_path):
    (tmp_path / "a.toml").write_text('[security]\ncertificate = "c.pem"\n')
    with pytest.raises(ConfigError, match=r"security.certificate: set to '.*c.pem' but security.ca is empty"):
        load_config(tmp_path / "a.toml")
    (tmp_path / "b.toml").write_text('[security]\nca = "missing.pem"\n')
    with pytest.raises(ConfigError, match=r"security.ca: no such file '.*missing.pem'"):
        load_config(tmp_path / "b.toml")


# -- real sessions -----------------------------------------------------------------------------


def _secured_service(pki, tmp_path, site="site", passwords=False):
    cfg = load_config(pki / site / "service" / "service.toml")
    cfg.zenoh.listen = [f"tls/127.0.0.1:{free_tcp_port()}"]
    cfg.vehicle.id = "sim"
    cfg.planner.worker = "thread"
    cfg.journal.path = str(tmp_path / "journal.sqlite")
    return ServiceThread(cfg.validate())


def _open_plain(endpoint, **tls):
    import zenoh

    conf = {"mode": "client", "connect": {"endpoints": [endpoint]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    if tls:
        conf["transport"] = {"link": {"tls": tls}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


@pytest.mark.slow
def test_only_a_session_with_this_deployments_credentials_connects(pki, tmp_path):
    import zenoh

    with _secured_service(pki, tmp_path) as svc:
        endpoint = svc.config.zenoh.listen[0]
        with _client(pki, "tablet", endpoint) as ok:  # the control: right CA, right certificate
            ok.wait_service(10)
        with pytest.raises(zenoh.ZError):  # no TLS at all
            _open_plain(endpoint.replace("tls/", "tcp/"))
        with pytest.raises(zenoh.ZError):  # TLS, the right CA, but no client certificate
            _open_plain(endpoint, root_ca_certificate=str(pki / "site" / "ca" / "ca.pem"))
        with pytest.raises(ConnectError, match="is the certificate from the same CA"):  # another CA's
            _client(pki, "alice", endpoint, site="other")
    # a certificate from the CA whose name the service does not know: it connects, and can do nothing
    cfg = load_config(pki / "site" / "service" / "service.toml")
    del cfg.security.identities["bridge"]
    cfg.zenoh.listen = [f"tls/127.0.0.1:{free_tcp_port()}"]
    cfg.planner.worker = "thread"
    cfg.journal.path = str(tmp_path / "j2.sqlite")
    with ServiceThread(cfg.validate()), _client(pki, "bridge", cfg.zenoh.listen[0], cfg.prefix) as stranger:
        with pytest.raises(TimeoutError):
            stranger.wait_service(2)
        with pytest.raises(TimeoutError):
            stranger.command("hold", timeout=2)


@pytest.mark.slow
def test_passwords_are_a_second_factor(tmp_path):
    init_security(tmp_path / "pw", {"alice": ["operator"]}, passwords=True)
    cfg = load_config(tmp_path / "pw" / "service" / "service.toml")
    cfg.zenoh.listen = [f"tls/127.0.0.1:{free_tcp_port()}"]
    cfg.planner.worker = "thread"
    cfg.journal.path = str(tmp_path / "j.sqlite")
    with ServiceThread(cfg.validate()):
        endpoint = cfg.zenoh.listen[0]
        right = load_config(tmp_path / "pw" / "alice" / "vantage.toml").security
        with MissionClient(cfg.prefix, [endpoint], security=right) as client:
            client.wait_service(10)
            assert client.command("hold")["reason"] == "no vehicle link"  # past the rules and the roles
        (tmp_path / "wrong").write_text("not-the-password\n")
        wrong = SecurityConfig(**{**right.__dict__, "password_file": str(tmp_path / "wrong")})
        with pytest.raises(ConnectError):
            MissionClient(cfg.prefix, [endpoint], security=wrong)
        no_password = SecurityConfig(**{**right.__dict__, "user": "", "password_file": ""})
        with pytest.raises(ConnectError):
            MissionClient(cfg.prefix, [endpoint], security=no_password)


def _barrier(client: MissionClient) -> None:
    """Everything this client put before has been routed by the service: a query on the
    same link is answered after it."""
    list(client.session.get(client.prefix + "scene", timeout=5))


def _wait_for(probe, done, timeout: float):
    """``probe()`` once ``done`` of it holds (polled), or TimeoutError with the last value."""
    deadline = time.monotonic() + timeout
    while True:
        value = probe()
        if done(value):
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"still {value!r} after {timeout} s")
        time.sleep(0.05)


@pytest.mark.slow
def test_roles_over_a_real_flight(pki, mission_stack_factory):
    """A feeder feeds, an observer watches and cannot command or feed, an operator
    approves and is journaled by its authenticated identity; nobody else speaks for the
    service."""
    stack = mission_stack_factory(security=str(pki / "site"), identity="bridge", hold_seconds=0.5)
    endpoint, prefix = stack.config.zenoh.listen[0], stack.config.prefix
    with (_client(pki, "tablet", endpoint, prefix) as tablet, _client(pki, "lidar", endpoint, prefix) as lidar,
          _client(pki, "alice", endpoint, prefix) as alice):
        for c in (tablet, lidar, alice):
            c.wait_service(10)
        import zenoh

        live = []
        tablet.session.liveliness().declare_subscriber(prefix + "alive/service",
                                                       lambda s: live.append(s.kind), history=True)
        # the feeder's map is taken; the observer watches the plan it makes
        from mission.stack import scene_messages

        m, poi, _ = scene_messages(stack.scene)
        lidar.publish("poi", poi)
        lidar.publish("map", m)
        plan = tablet.wait_plan("proposed", timeout=60)
        assert stack.client.wait_plan("proposed", timeout=10)["id"] == plan["id"]

        # feeder and observer may not approve: refused, and they are told why
        for who, role in ((lidar, "feeder"), (tablet, "observer")):
            reply = who.command("approve", plan["id"])
            assert not reply["ok"] and f"is {role}; approve needs the operator role" in reply["reason"], reply

        # an observer's input never reaches the service: a garbage pose from the feeder is
        # counted as rejected (the probe works), the observer's, sent first, is not even
        # delivered. The query barrier does not order the service's handling of a put (on a
        # loaded machine the count lagged it), so the feeder's count is waited for.
        tablet.publish("pose", b"\xff not json")
        _barrier(tablet)
        lidar.publish("pose", b"\xff not json")
        _barrier(lidar)
        _wait_for(lambda: stack.service.call(lambda s: dict(s.rejected["pose"])), lambda c: c, 10)
        _barrier(tablet)
        counted = stack.service.call(lambda s: dict(s.rejected["pose"]))
        assert counted == {"garbage": 1}, counted

        # a peer that is not the service cannot publish state or declare alive/service
        fake = {"format": P.format_of("state"), "seq": 10**6, "state": "done"}
        lidar.publish("state", fake)
        alice.session.put(prefix + "state", P.encode(fake))
        token = lidar.session.liveliness().declare_token(prefix + "alive/service")
        _barrier(lidar)
        _barrier(alice)
        n = len(tablet.states)
        tablet.wait("state", lambda s: s.get("periodic"), timeout=10, since=n)
        tablet.wait("state", lambda s: s.get("periodic"), timeout=10, since=len(tablet.states))
        assert all(s["seq"] != 10**6 for s in tablet.states)
        assert all(s.get("security") == "mtls" for s in tablet.states)
        assert live == [zenoh.SampleKind.PUT]  # the service's own token only
        token.undeclare()

        # alice cannot command as anyone else: the rules drop the query, nobody answers
        replies = list(alice.session.get(prefix + "cmd/approve/bridge",
                                         payload=P.encode(P.command_to_payload(plan["id"], console="bridge")),
                                         timeout=2))
        assert not any(r.ok is not None for r in replies)
        # alice approves, claiming in the payload to be someone else: the journal names alice
        replies = list(alice.session.get(prefix + "cmd/approve/alice",
                                         payload=P.encode(P.command_to_payload(plan["id"], console="bridge")),
                                         timeout=10))
        reply = json.loads(replies[0].ok.payload.to_bytes())
        assert reply["ok"], reply
        approved = tablet.wait_plan("approved", timeout=10)
        assert approved["reason"] == "approved by alice"

        # the observer watches the flight, and cannot stop it
        tablet.wait_state("executing", timeout=30)
        for name in ("abort", "land", "hold"):
            r = tablet.command(name)
            assert not r["ok"] and "needs the operator role" in r["reason"], r
        tablet.wait_state("done", timeout=120)

    from mission.journal import Journal

    with Journal(stack.config.journal.path, readonly=True) as j:
        commands = [e["data"] for e in j.entries() if e["kind"] == "command"]
    approves = [c for c in commands if c["command"] == "approve"]
    assert [(c["identity"], c["authenticated"]) for c in approves] == [("lidar", True), ("tablet", True),
                                                                       ("alice", True)]
    assert approves[-1]["console"] == "bridge"  # what the message claimed, kept apart from who sent it
    assert not any(c["identity"] == "bridge" and c["command"] == "approve" for c in commands)


@pytest.mark.slow
def test_serve_refuses_to_listen_beyond_loopback_without_security(tmp_path):
    port = free_tcp_port()
    r = subprocess.run([sys.executable, "-m", "vantage", "serve", "--listen", f"tcp/0.0.0.0:{port}",
                        "--journal", str(tmp_path / "j.sqlite")], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert r.returncode == 2, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"'tcp/0.0.0.0:{port}' is reachable beyond this machine" in lines[0], r.stderr
    assert "--insecure" in lines[0]
    assert not (tmp_path / "j.sqlite").exists()  # refused before anything was opened


@pytest.mark.slow
def test_the_cli_flow_with_security(tmp_path):
    """`vantage security init`, serve, publish, command: the README's commands."""
    port = free_tcp_port()
    site = tmp_path / "site"
    run = [sys.executable, "-m", "vantage"]
    r = subprocess.run([*run, "security", "init", str(site), "--listen", f"tls/127.0.0.1:{port}",
                        "--operator", "alice", "--observer", "tablet", "--feeder", "lidar"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    serve = subprocess.Popen([*run, "serve", "--config", str(site / "service" / "service.toml"),
                              "--journal", str(tmp_path / "j.sqlite")], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        line = serve.stdout.readline()
        assert "security mtls" in line, (line, serve.stderr.read() if serve.poll() is not None else "")
        r = subprocess.run([*run, "publish", "map", "demo-2d", "--config", str(site / "lidar" / "vantage.toml"),
                            "--timeout", "20"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        r = subprocess.run([*run, "command", "replan", "--config", str(site / "tablet" / "vantage.toml"),
                            "--timeout", "20"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 1 and "needs the operator role" in json.loads(r.stdout)["reason"], r
        r = subprocess.run([*run, "command", "replan", "--config", str(site / "alice" / "vantage.toml"),
                            "--timeout", "20"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and json.loads(r.stdout)["ok"], (r.stdout, r.stderr)
        r = subprocess.run([*run, "command", "replan", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "3"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 3 and len(r.stderr.strip().splitlines()) == 1, r
    finally:
        serve.terminate()
        serve.wait(30)
    r = subprocess.run([*run, "journal", "export", str(tmp_path / "j.sqlite")], capture_output=True, text=True,
                       timeout=60)
    commands = [json.loads(x)["data"] for x in r.stdout.splitlines() if json.loads(x)["kind"] == "command"]
    assert [(c["identity"], c["authenticated"]) for c in commands] == [("tablet", True), ("alice", True)]


_README_DRIVER = r"""
import json, os, re, shlex, subprocess, sys, time
lines, journal = json.loads(sys.argv[1]), "site/service/vantage-journal.sqlite"
vantage = [sys.executable, "-m", "vantage"]
background, done = [], []

def plan_id():
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        r = subprocess.run([*vantage, "journal", "export", journal], capture_output=True, text=True)
        for line in r.stdout.splitlines():
            e = json.loads(line)
            if e["kind"] == "plan" and e["data"].get("state") == "proposed":
                return e["data"]["id"]
        time.sleep(0.5)
    raise SystemExit("no plan proposed")

try:
    for line in lines:
        argv = shlex.split(line.rstrip("&").strip())
        assert argv[0] == "vantage", line
        if argv[1] == "console":
            continue  # interactive; the same --config path is tested with a live console
        argv = [plan_id() if a == "PLAN_ID" else a for a in argv[1:]]
        if line.endswith("&"):
            p = subprocess.Popen([*vantage, *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            background.append(p)
            if argv[0] == "serve":  # as a person does: wait until it says it listens (after its log lines)
                seen = [p.stdout.readline() for _ in range(1)]
                while seen[-1] and "listening on" not in seen[-1] and len(seen) < 50:
                    seen.append(p.stdout.readline())
                assert "listening on tls/127.0.0.1:7447" in seen[-1], seen
            continue
        r = subprocess.run([*vantage, *argv], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, (line, r.returncode, r.stdout, r.stderr)
        done.append((argv[0], r.stdout.strip()))
    print(json.dumps(done))
finally:
    for p in reversed(background):
        p.terminate()
        p.wait(30)
"""


@pytest.mark.slow
def test_the_readme_security_commands_work_as_written(tmp_path):
    """The README's "Security" block, line by line with its own ports (tls/127.0.0.1:7447,
    UDP 14540), in a private network namespace (so they are free and nothing leaves)."""
    import re
    import shutil
    from pathlib import Path

    if os.geteuid() != 0 or shutil.which("unshare") is None:
        pytest.skip("needs root and unshare(1) for a private network namespace")
    readme = (Path(__file__).parents[2] / "README.md").read_text()
    block = re.search(r"## Security\n.*?```sh\n(.*?)```", readme, re.S).group(1)
    lines = [re.sub(r"\s+#.*$", "", x).strip() for x in block.strip().splitlines()]
    assert [x.split()[1] for x in lines] == ["security", "sim", "serve", "publish", "publish", "console", "command"]
    driver = tmp_path / "driver.py"
    driver.write_text(_README_DRIVER)
    r = subprocess.run(["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$0" "$@"', sys.executable,
                        str(driver), json.dumps(lines)], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-3000:])
    done = dict(json.loads(r.stdout.strip().splitlines()[-1]))
    reply = json.loads(done["command"])
    assert reply["ok"] and reply["command"] == "approve", reply


@pytest.mark.slow
def test_the_service_flies_over_a_signed_mavlink_link(tmp_path, mission_stack_factory):
    """vehicle.signing_key: the service's link signs every packet (the vehicle drops any
    unsigned one) and flies the mission to the end."""
    from vehicle.signing import write_key

    path = tmp_path / "vehicle.key"
    key = write_key(str(path))
    stack = mission_stack_factory(approval="auto", hold_seconds=0.5, sim_options={"signing_key": key},
                                  settings=[f"vehicle.signing_key={path}"])
    stack.publish_scene()
    stack.client.wait_state("done", timeout=120)
    counters = stack.sim.counters()
    assert counters["packets_unsigned"] == 0 and counters["packets_received"] > 50
    bad = tmp_path / "bad.key"
    bad.write_text("not hex\n")
    cfg = ServiceConfig()
    cfg.vehicle.signing_key = str(bad)
    with pytest.raises(ConfigError, match=r"vehicle.signing_key: .*bad.key"):
        cfg.validate()
