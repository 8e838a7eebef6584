"""``vantage serve`` under systemd: the log on stderr (journald-friendly), ``--version``,
and the ``sd_notify`` readiness, status and watchdog on a real unix datagram socket."""

from __future__ import annotations

import contextlib
import io
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path

import pytest

from mission import protocol as P
from mission.client import MissionClient
from mission.scenes import load_scene
from mission.stack import free_tcp_port
from mission.systemd import Notifier, watchdog_interval
from vantage.logs import configure
from vehicle.loopback import free_udp_port

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def restore_logging():
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


def _receiver(address: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + address[1:] if address.startswith("@") else address)
    s.settimeout(30)
    return s


@pytest.mark.parametrize("kind", ["path", "abstract"])
def test_notifier_writes_datagrams_to_the_notify_socket(tmp_path, kind):
    address = str(tmp_path / "notify") if kind == "path" else f"@vantage-test-{os.getpid()}-{time.monotonic_ns()}"
    with _receiver(address) as rx:
        n = Notifier({"NOTIFY_SOCKET": address})
        assert n.enabled and n.send("READY=1", "STATUS=idle: two\nlines")
        assert rx.recv(4096) == b"READY=1\nSTATUS=idle: two lines"
        n.close()
    assert not Notifier({}).enabled and not Notifier({}).send("READY=1")


def test_watchdog_interval_is_half_of_watchdog_usec_for_this_process():
    assert watchdog_interval({"WATCHDOG_USEC": "3000000"}) == 1.5
    assert watchdog_interval({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())}) == 1.5
    assert watchdog_interval({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid() + 1)}) is None
    assert watchdog_interval({}) is None and watchdog_interval({"WATCHDOG_USEC": "x"}) is None


def test_log_lines_have_no_time_off_a_terminal_and_the_syslog_priority_on_the_journal(tmp_path, restore_logging,
                                                                                        monkeypatch):
    stream = io.StringIO()
    configure("info", stream)
    logging.getLogger("mission.service").info("#1 service_started {}")
    logging.getLogger("mission.service").debug("not shown")
    assert stream.getvalue() == "INFO mission.service: #1 service_started {}\n"

    with open(tmp_path / "journal-stream", "w") as f:  # stderr as systemd's journal stream
        st = os.fstat(f.fileno())
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        configure("warning", f)
        logging.getLogger("mission.service").warning("#2 rejected {}")
        logging.getLogger("mission.service").info("not shown")
    assert (tmp_path / "journal-stream").read_text() == "<4>WARNING mission.service: #2 rejected {}\n"

    master, slave = os.openpty()  # a terminal: a short time first
    with os.fdopen(slave, "w") as tty:
        monkeypatch.delenv("JOURNAL_STREAM")
        configure("info", tty)
        logging.getLogger("x").info("hello")
        tty.flush()
        line = os.read(master, 1000).decode()
    os.close(master)
    stamp, rest = line.split(" ", 1)
    assert len(stamp) == 8 and stamp[2] == ":" and rest.strip() == "INFO x: hello", line


@pytest.mark.slow
def test_version_is_the_installed_distribution():
    proc = subprocess.run([sys.executable, "-m", "vantage", "--version"], capture_output=True, text=True,
                          timeout=60, cwd=ROOT)
    assert proc.returncode == 0 and proc.stdout.strip() == f"vantage {version('vantage')}", proc


@pytest.mark.slow
def test_serve_notifies_ready_status_watchdog_and_logs_each_journal_entry(tmp_path):
    address = str(tmp_path / "notify.sock")
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, NOTIFY_SOCKET=address, WATCHDOG_USEC="600000", PYTHONPATH=str(ROOT))
    env.pop("JOURNAL_STREAM", None)
    err = tmp_path / "serve.err"
    with _receiver(address) as rx, err.open("w") as e:
        proc = subprocess.Popen([sys.executable, "-m", "vantage", "serve", "--listen", endpoint,
                                 "--journal", str(tmp_path / "j.sqlite"), "--vehicle-url",
                                 f"udpin://127.0.0.1:{free_udp_port()}", "--set", "planner.worker=thread",
                                 "--set", "vehicle.id=sdn"], cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
                                stderr=e)
        received: list[str] = []

        def until(pred, timeout=60.0) -> None:
            deadline = time.monotonic() + timeout
            while not pred():
                assert time.monotonic() < deadline, (received, err.read_text())
                rx.settimeout(max(0.1, deadline - time.monotonic()))
                with contextlib.suppress(TimeoutError):
                    received.append(rx.recv(4096).decode())

        try:
            until(lambda: any("READY=1" in m for m in received))
            ready = next(m for m in received if "READY=1" in m)
            assert f"STATUS=idle: listening on {endpoint}" in ready.splitlines(), ready
            # the watchdog: at half of WATCHDOG_USEC (0.3 s), so several within a few seconds
            until(lambda: sum(m == "WATCHDOG=1" for m in received) >= 4)
            # a state change is a STATUS line
            scene = load_scene("demo-2d")
            fields, poi, _ = P.scene_to_payload(scene)
            with MissionClient("vantage/sdn/", [endpoint]) as c:
                c.wait_service(60)
                c.publish("poi", P.poi_to_payload(poi))
                c.publish("map", P.map_to_payload(fields))
                until(lambda: any(m.startswith("STATUS=awaiting_approval") for m in received), 120)
            proc.send_signal(signal.SIGTERM)
            until(lambda: "STOPPING=1" in received)
            assert proc.wait(30) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    lines = err.read_text().splitlines()
    assert lines[0].startswith("INFO mission.service: #1 service_started {"), lines  # no time: not a terminal
    assert any(" state idle -> planning" in line for line in lines), lines
    assert any(" plan " in line and " cells, utility " in line for line in lines), lines
    assert "INFO mission.service: SIGTERM: stopping (closing everything in reverse order)" in lines, lines
    assert all(line.split(" ", 1)[0] in ("INFO", "WARNING") for line in lines), lines


def test_the_documented_systemd_unit_notifies_and_runs_a_command_vantage_accepts():
    from vantage.cli import build_parser

    text = (ROOT / "docs" / "deployment.md").read_text()
    unit = text.split("## systemd", 1)[1].split("```ini", 1)[1].split("```", 1)[0]
    settings = dict(line.split("=", 1) for line in unit.splitlines() if "=" in line and not line.startswith("#"))
    assert settings["Type"] == "notify" and float(settings["WatchdogSec"]) > 0
    argv = settings["ExecStart"].split()
    assert argv[0].endswith("/bin/vantage")
    args = build_parser().parse_args(argv[1:])
    assert args.command == "serve" and args.config == "/etc/vantage/%i.toml"
    pre = settings["ExecStartPre"].split()  # the kernels compiled before the service starts
    assert pre[0] == argv[0] and build_parser().parse_args(pre[1:]).command == "warmup"
    assert settings["Environment"] == f"VANTAGE_CACHE_DIR=/var/cache/{settings['CacheDirectory']}"
