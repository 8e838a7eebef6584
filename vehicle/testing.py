"""Helpers for tests that fly the simulated vehicle over real MAVLink on loopback.

* :func:`free_udp_port` - a port nobody on 127.0.0.1 is bound to right now.
* :func:`running_sim` - a :class:`~vehicle.sim.SimVehicle` in a thread, stopped on exit.
* :class:`SimProcess` - the simulator as a separate process (``python -m vehicle.sim``),
  controlled through its stdin, killed on exit whatever happens.
* :func:`sim_pair_urls` - the (vehicle URL, ground-station URL) pair for one port.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator

from planner.scene import Scene, scene_to_dict

from .sim import SimVehicle

__all__ = ["free_udp_port", "sim_pair_urls", "running_sim", "SimProcess"]


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that is free on ``host`` now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def sim_pair_urls(port: int | None = None, host: str = "127.0.0.1") -> tuple[str, str]:
    """``(vehicle_url, ground_url)``: the vehicle sends to the port where the ground
    station listens, as PX4 SITL does with MAVSDK."""
    port = port or free_udp_port(host)
    return f"udpout://{host}:{port}", f"udpin://{host}:{port}"


@contextlib.contextmanager
def running_sim(scene: Scene, url: str | None = None, **options) -> Iterator[tuple[SimVehicle, str]]:
    """Run a simulated vehicle in a background thread; yield ``(sim, ground_url)``.

    ``options`` go to :class:`SimVehicle` (``speedup``, ``faults``, ``params``...).
    The thread is stopped and joined on exit, also after a failure.
    """
    if url is None:
        url, ground = sim_pair_urls()
    else:
        ground = None
    sim = SimVehicle(scene, url, **options)
    sim.start()
    try:
        yield sim, ground
    finally:
        sim.stop()


class SimProcess:
    """The simulator in its own process, for end-to-end tests.

    Parameters
    ----------
    scene : Scene
        Written to a temporary JSON file the process loads.
    url : str
        The vehicle side's URL.
    args : list of str
        More command-line options (``--speedup 4``, ``--fault refuse-arm``...).

    Use as a context manager; on exit the process gets ``quit``, then SIGTERM, then
    SIGKILL, and the temporary file is removed.
    """

    def __init__(self, scene: Scene, url: str, args=(), python: str = sys.executable):
        self.scene = scene
        self.url = url
        self.args = list(args)
        self.python = python
        self.proc: subprocess.Popen | None = None
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        self._tmp: str | None = None

    def start(self, timeout: float = 10.0) -> SimProcess:
        fd, self._tmp = tempfile.mkstemp(suffix=".json", prefix="vantage-scene-")
        with os.fdopen(fd, "w") as f:
            json.dump(scene_to_dict(self.scene), f)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.proc = subprocess.Popen(
            [self.python, "-m", "vehicle.sim", self._tmp, "--url", self.url, *self.args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            env=env,
        )
        threading.Thread(target=self._read, daemon=True).start()
        self.wait_for("simulated vehicle", timeout)
        return self

    def _read(self) -> None:
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.output.append(line)
            self.lines.put(line)

    def wait_for(self, text: str, timeout: float = 10.0) -> str:
        """The next output line containing ``text``.

        Raises
        ------
        TimeoutError
            When none arrives within ``timeout`` seconds (the output so far is quoted).
        """
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no line with {text!r} in {timeout} s; output: {self.output[-20:]}")
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                continue
            if text in line:
                return line

    def command(self, text: str) -> None:
        """Send one run-time command line (``fault link-drop=2``, ``clear all``...)."""
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

    def status(self, timeout: float = 5.0) -> dict:
        """The process's ``status`` reply, decoded."""
        self.command("status")
        return json.loads(self.wait_for('"time"', timeout))

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                self.command("quit")
            try:
                self.proc.wait(3)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
                try:
                    self.proc.wait(3)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
        if self.proc is not None:
            for stream in (self.proc.stdin, self.proc.stdout):
                with contextlib.suppress(Exception):
                    stream.close()
        if self._tmp:
            with contextlib.suppress(OSError):
                os.unlink(self._tmp)
            self._tmp = None

    def __enter__(self) -> SimProcess:
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc) -> None:
        self.stop()
