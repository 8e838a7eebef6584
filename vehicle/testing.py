"""Helpers for tests that fly the simulated vehicle over real MAVLink on loopback.

* :func:`free_udp_port` - a port nobody on 127.0.0.1 is bound to right now.
* :func:`sim_pair_urls` - the (vehicle URL, ground-station URL) pair for one port.
* :func:`running_sim` - a :class:`~vehicle.sim.SimVehicle` in a thread, stopped on exit.
  (These three are the product's, from :mod:`vehicle.loopback`: ``vantage demo`` uses them.)
* :class:`SimProcess` - the simulator as a separate process (``python -m vehicle.sim``),
  controlled through its stdin, killed on exit whatever happens.
* :class:`MavlinkGround` - a bare pymavlink ground station, to test the simulator's
  wire behaviour without MAVSDK.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time

from planner.scene import Scene, scene_to_dict

from .loopback import free_udp_port, running_sim, sim_pair_urls

__all__ = ["free_udp_port", "sim_pair_urls", "running_sim", "SimProcess", "MavlinkGround", "StateSampler"]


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


class MavlinkGround:
    """A minimal pymavlink ground station (by default system 245, component 190, as
    MAVSDK) on a MAVSDK-style URL (``udpin://`` listens). Close it with :meth:`close`
    or ``with``."""

    def __init__(self, url: str, system_id: int = 245):
        from ._mavlink import mav, mavlink_connection
        from .urls import pymavlink_url

        self.mav = mav  # the dialect module, for constants
        self._backlog: list = []
        self.conn = mavlink_connection(pymavlink_url(url), source_system=system_id, source_component=190)

    def __enter__(self) -> MavlinkGround:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.conn.close()

    def _read(self, timeout: float):
        msg = self.conn.recv_match(blocking=True, timeout=timeout)
        if msg is not None and msg.get_type() != "BAD_DATA":
            self._backlog.append(msg)
            return msg
        return None

    def recv(self, kind: str, timeout: float = 3.0, condition=None):
        """The first not yet returned message of type ``kind`` (matching ``condition``),
        including ones read while waiting for something else; ``None`` after
        ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while True:
            for k, msg in enumerate(self._backlog):
                if msg.get_type() == kind and (condition is None or condition(msg)):
                    del self._backlog[k]
                    return msg
            if len(self._backlog) > 2000:
                del self._backlog[:1000]
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._read(min(left, 0.1))

    def drain(self) -> None:
        """Forget every message received so far (and any waiting in the socket)."""
        while self.conn.recv_match(blocking=False) is not None:
            pass
        self._backlog.clear()

    def collect(self, kind: str, seconds: float) -> list:
        """Every message of type ``kind`` arriving during the next ``seconds``.

        It forgets everything received before it is called, so it is for checking that
        nothing arrives in a window; to see the answer to a request, use :meth:`recv`
        (with a condition) after sending it, never this after sending it."""
        self.drain()
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self._read(0.05)
        out = [m for m in self._backlog if m.get_type() == kind]
        self._backlog.clear()
        return out

    def wait_vehicle(self, timeout: float = 5.0):
        """Wait for the vehicle's heartbeat (it also learns our address from ours)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.heartbeat()
            hb = self.recv("HEARTBEAT", 0.3)
            if hb is not None:
                return hb
        raise TimeoutError("no HEARTBEAT from the vehicle")

    def heartbeat(self) -> None:
        m = self.mav
        self.conn.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE)

    def command(self, command: int, *params: float, timeout: float = 2.0):
        """Send COMMAND_LONG (missing params NaN, as MAVSDK does); return the
        COMMAND_ACK, or ``None`` when none arrives."""
        p = list(params) + [float("nan")] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, command, 0, *p)
        return self.recv("COMMAND_ACK", timeout, lambda a: a.command == command)

    def set_mode(self, custom_mode: int, timeout: float = 2.0):
        """DO_SET_MODE with a PX4 custom mode; return the ACK."""
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return self.command(self.mav.MAV_CMD_DO_SET_MODE, 1, main, sub, timeout=timeout)

    def setpoint(self, north: float, east: float, down: float, yaw: float = 0.0) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED (position and yaw)."""
        self.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, self.mav.MAV_FRAME_LOCAL_NED, 2552, north, east, down, 0, 0, 0, 0, 0, 0, yaw, 0
        )


class StateSampler:
    """The in-process simulator's true state (``sim.state()``), sampled in a thread every
    ``period`` seconds while the ``with`` block runs: an oracle apart from what the
    vehicle reports on the wire and from its own collision check."""

    def __init__(self, sim, period: float = 0.005):
        self.sim, self.period, self.states = sim, period, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.states.append(self.sim.state())
            time.sleep(self.period)

    def __enter__(self) -> StateSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2)
