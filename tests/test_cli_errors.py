"""Every bad invocation a field team met (issue 13) ends with its documented exit code and
exactly one stderr line naming the value: no traceback, nothing opened first.

Each runs the real command line as a subprocess, in an empty folder: a ``serve`` that
refuses its input must not have created a journal there (it refused before opening
anything). The exit codes are the table in docs/deployment.md."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from mission.stack import free_tcp_port
from vehicle.loopback import free_udp_port

ROOT = Path(__file__).resolve().parents[1]


def _not_sqlite(tmp: Path) -> list[str]:
    (tmp / "notes.sqlite").write_text("field notes, not a journal\n")
    return ["journal", "show", str(tmp / "notes.sqlite")]


def _journal_in_read_only_folder(tmp: Path) -> list[str]:
    """A journal whose service stopped uncleanly (entries still in its -wal, no -shm) in a
    folder this user may not write: SQLite could read it only by creating the -shm."""
    folder = tmp / "ro"
    folder.mkdir()
    code = ("import os, sys; from mission.journal import Journal; j = Journal(sys.argv[1]); "
            "j.append('note', {'a': 1}); os._exit(0)")
    subprocess.run([sys.executable, "-c", code, str(folder / "j.sqlite")], check=True, cwd=ROOT, timeout=60)
    assert (folder / "j.sqlite-wal").exists()
    (folder / "j.sqlite-shm").unlink(missing_ok=True)
    folder.chmod(0o555)
    return ["journal", "show", str(folder / "j.sqlite")]


def _as_unprivileged() -> list[str]:
    """A command prefix under which a read-only folder is read-only: nothing for a normal
    user; for root, setpriv dropping the capabilities that override file permissions."""
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: a read-only folder is writable")
    caps = "-dac_override,-dac_read_search"
    return ["setpriv", f"--inh-caps={caps}", f"--bounding-set={caps}"]


#: (id, argv or a function of the test's folder giving it, exit code, text the line must name)
CASES = [
    ("connect-without-protocol", ["command", "approve", "ID", "--connect", "localhost:7447", "--timeout", "1"], 2,
     "'localhost:7447'"),
    ("connect-unknown-protocol", ["command", "approve", "ID", "--connect", "http/127.0.0.1:7447"], 2,
     "'http/127.0.0.1:7447'"),
    ("listen-port-not-a-number", ["serve", "--set", "zenoh.listen=tcp/127.0.0.1:notaport"], 2, "notaport"),
    ("listen-port-zero", ["serve", "--listen", "tcp/127.0.0.1:0"], 2, "tcp/127.0.0.1:0"),
    ("listen-port-too-big", ["serve", "--listen", "tcp/127.0.0.1:70000"], 2, "70000"),
    ("connect-in-config-override", ["serve", "--set", "zenoh.connect=udp/127.0.0.1"], 2, "udp/127.0.0.1"),
    ("vehicle-id-wildcard", ["serve", "--set", "vehicle.id=a*"], 2, "'a*'"),
    ("vehicle-id-slash", ["serve", "--set", "vehicle.id=a/b"], 2, "'a/b'"),
    ("vehicle-id-empty", ["serve", "--set", "vehicle.id="], 2, "vehicle.id"),
    ("client-vehicle-id", ["command", "hold", "--vehicle-id", "v$1"], 2, "'v$1'"),
    ("journal-not-sqlite", _not_sqlite, 2, "notes.sqlite"),
    ("journal-read-only-folder", _journal_in_read_only_folder, 2, "not writable"),
    ("bench-json-unwritable", ["bench", "--json", "/nonexistent/x.json"], 2, "/nonexistent/x.json"),
    ("serve-vehicle-url", ["serve", "--vehicle-url", "bogus://x"], 2, "'bogus://x'"),
    ("serve-start-not-finite", ["serve", "--start", "nan,1"], 2, "--start: expected X,Y or X,Y,Z finite metres"),
    ("serve-start-one-number", ["serve", "--start", "3"], 2, "'3'"),
    ("console-port-not-a-number", ["console", "--connect", "tcp/127.0.0.1:notaport"], 2, "notaport"),
    ("lease-negative", ["serve", "--set", "zenoh.lease_ms=-5"], 2, "zenoh.lease_ms"),
    ("hold-negative", ["serve", "--set", "mission.hold_seconds=-3"], 2, "mission.hold_seconds"),
    ("connect-timeout-zero", ["serve", "--set", "vehicle.connect_timeout=0"], 2, "vehicle.connect_timeout"),
    ("link-timeout-two", ["serve", "--set", "vehicle.link_timeout=2"], 2, "vehicle.link_timeout"),
    ("link-timeout-zero", ["serve", "--set", "vehicle.link_timeout=0"], 2, "vehicle.link_timeout"),
    ("speed-infinite", ["serve", "--set", "vehicle.speed=inf"], 2, "vehicle.speed"),
    ("max-bytes-zero", ["serve", "--set", "mission.max_bytes={\"map\": 0}"], 2, "mission.max_bytes.map"),
    ("log-level-unknown", ["--log-level", "loud", "scenes"], 2, "'loud'"),
    # nothing answered: exit 3
    ("no-service-command", lambda tmp: ["command", "replan", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}",
                                        "--timeout", "0.5"], 3, "no service alive"),
    ("no-service-publish", lambda tmp: ["publish", "map", "demo-2d", "--connect",
                                        f"tcp/127.0.0.1:{free_tcp_port()}", "--timeout", "0.5"], 3,
     "no service alive"),
    ("no-vehicle-land", lambda tmp: ["vehicle", "land", "--url", f"udpin://127.0.0.1:{free_udp_port()}",
                                     "--timeout", "1"], 3, "no vehicle answered"),
    ("no-vehicle-fly", lambda tmp: ["fly", "demo-2d", "--url", f"udpin://127.0.0.1:{free_udp_port()}",
                                    "--timeout", "1"], 3, "no vehicle answered"),
]


@pytest.mark.slow
@pytest.mark.parametrize("argv, code, named", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_invocation_exits_with_its_code_and_one_line(tmp_path, argv, code, named):
    work = tmp_path / "work"
    work.mkdir()
    prefix = []
    if callable(argv):
        if argv is _journal_in_read_only_folder:
            prefix = _as_unprivileged()
        argv = argv(tmp_path)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([*prefix, sys.executable, "-m", "vantage", *argv], capture_output=True, text=True,
                          timeout=120, cwd=work, env=env)
    lines = proc.stderr.splitlines()
    assert proc.returncode == code, (proc.returncode, proc.stderr[-3000:])
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert named in lines[0], lines[0]
    assert list(work.iterdir()) == [], "the command created files before refusing"  # no journal, no output
