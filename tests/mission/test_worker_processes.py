"""No process of the service outlives it: ``vantage serve`` stopped by SIGTERM (systemd's
stop) or killed outright (``kill -9``, the OOM killer) leaves no planning worker behind, so a
ground station whose unit restarts for weeks does not collect idle planners."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mission.stack import free_tcp_port
from vehicle.loopback import free_udp_port

ROOT = Path(__file__).resolve().parents[2]


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, parent pid) of a process, or None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()
    return fields[0], int(fields[1])


def _children(pid: int) -> dict[int, str]:
    """The processes whose parent is ``pid``, with their command lines."""
    out = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (st := _stat(int(entry.name))) is not None and st[1] == pid:
            try:
                out[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
    return out


def _running(pid: int, cmdline: str) -> bool:
    """Whether ``pid`` still runs ``cmdline`` (not a zombie, not a new process on a reused pid)."""
    st = _stat(pid)
    if st is None or st[0] == "Z":
        return False
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode() == cmdline
    except OSError:
        return False


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
@pytest.mark.parametrize("how", ["SIGTERM", "SIGKILL"])
def test_no_planning_worker_outlives_the_service(tmp_path, how):
    out = tmp_path / "serve.out"
    cmd = [sys.executable, "-m", "vantage", "serve", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}",
           "--journal", str(tmp_path / "j.sqlite"), "--vehicle-url", f"udpin://127.0.0.1:{free_udp_port()}",
           "--set", "planner.worker=process", "--set", "vehicle.id=workers"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    kids: dict[int, str] = {}
    with out.open("w") as sink:
        proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=sink, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 300  # a cold kernel cache compiles before the service listens
        while "listening on" not in out.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, out.read_text()
            time.sleep(0.2)
        kids = _children(proc.pid)
        workers = [k for k, line in kids.items() if "multiprocessing" in line and "spawn_main" in line]
        assert workers, kids  # the planning worker is a process of its own

        proc.send_signal(getattr(signal, how))
        proc.wait(60)
        deadline = time.monotonic() + 30
        while any(_running(k, line) for k, line in kids.items()):
            assert time.monotonic() < deadline, {k: line for k, line in kids.items() if _running(k, line)}
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for k, line in kids.items():  # whatever the outcome, nothing started here is left running
            if _running(k, line):
                os.kill(k, signal.SIGKILL)
