"""The simulated vehicle in a process of its own (``python -m vehicle.sim``), as PX4's
SITL runs its simulator: its clocks (the 50 Hz physics, the telemetry rates, the offboard
failsafe's timer) then share no interpreter with the ground side, so a busy service, a
planner or a console slows a flight down instead of starving the vehicle of setpoints.
``vantage demo``, :class:`mission.stack.MissionStack` and the tests fly against it.

:class:`SimProcess` starts it, reads its run-time answers (a ``state`` line per request,
matched by id) and stops it, whatever happens: ``quit`` on its stdin, then SIGTERM, then
SIGKILL.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from planner.scene import Scene, scene_to_dict

from .core import SimState
from .physics import Collision

__all__ = ["SimProcess"]

#: Options of :class:`~vehicle.sim.core.SimVehicle` a process takes, and their flags.
_FLAGS = {"speedup": "--speedup", "seed": "--seed", "system_id": "--sysid", "gcs_sysid": "--gcs-sysid",
          "tlog": "--tlog"}


class SimProcess:
    """The simulator as a separate process.

    Parameters
    ----------
    scene : Scene
        The world; written to a temporary JSON file the process loads.
    url : str or list of str
        The vehicle side's MAVLink URL(s).
    args : list of str
        More command-line options, verbatim (``--fault refuse-arm``...).
    **options
        The :class:`~vehicle.sim.core.SimVehicle` options it forwards: ``speedup``,
        ``seed``, ``system_id``, ``gcs_sysid``, ``tlog``, ``start`` (map ENU metres),
        ``faults`` (specs), ``params`` (name -> value) and ``signing_key`` (32 bytes).

    Use as a context manager, or :meth:`start` and :meth:`stop`.
    """

    def __init__(self, scene: Scene, url, args=(), python: str = sys.executable, **options):
        unknown = set(options) - set(_FLAGS) - {"start", "faults", "params", "signing_key"}
        if unknown:
            raise TypeError(f"SimProcess does not take {', '.join(sorted(unknown))}")
        self.scene = scene
        self.urls = [url] if isinstance(url, str) else list(url)
        self.url = self.urls[0]
        self.args = list(args)
        self.options = options
        self.python = python
        self.proc: subprocess.Popen | None = None
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        self.home_enu: tuple[float, float, float] | None = None
        self._tmp = tempfile.TemporaryDirectory(prefix="vantage-sim-")
        self._ids = itertools.count(1)
        self._answers: dict[str, dict] = {}
        self._answered = threading.Condition()

    # -- life cycle -------------------------------------------------------------------
    def _command_line(self) -> list[str]:
        folder = Path(self._tmp.name)
        scene_file = folder / "scene.json"
        scene_file.write_text(json.dumps(scene_to_dict(self.scene)))
        cmd = [self.python, "-m", "vehicle.sim", str(scene_file)]
        for url in self.urls:
            cmd += ["--url", url]
        o = self.options
        for key, flag in _FLAGS.items():
            if o.get(key) is not None:
                cmd += [flag, str(o[key])]
        if o.get("start") is not None:
            cmd += ["--start", ",".join(repr(float(v)) for v in o["start"])]
        for fault in o.get("faults") or ():
            cmd += ["--fault", str(fault)]
        for name, value in (o.get("params") or {}).items():
            cmd += ["--param", f"{name}={float(value)!r}"]
        if o.get("signing_key") is not None:
            key = folder / "signing.key"
            key.write_text(bytes(o["signing_key"]).hex())
            cmd += ["--signing-key", str(key)]
        return cmd + self.args

    def start(self, timeout: float = 30.0) -> SimProcess:
        """Start the process and wait (at most ``timeout`` s) for its first line.

        Raises
        ------
        RuntimeError
            The process ended or said nothing in time (its output is quoted).
        """
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.proc = subprocess.Popen(self._command_line(), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1, env=env)
        threading.Thread(target=self._read, name="sim-process-output", daemon=True).start()
        try:
            self.wait_for("simulated vehicle", timeout)
        except TimeoutError as e:
            self.stop()
            raise RuntimeError(f"the simulated vehicle did not start: {e}") from None
        self.home_enu = tuple(float(v) for v in self._ask(timeout)["home_enu"])
        return self

    def _read(self) -> None:
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            if line.startswith("state "):
                try:
                    answer = json.loads(line[6:])
                except ValueError:  # not an answer after all: keep it as output, keep reading
                    answer = None
                if isinstance(answer, dict) and "id" in answer:
                    with self._answered:
                        self._answers[str(answer.pop("id"))] = answer
                        self._answered.notify_all()
                    continue
            self.output.append(line)
            self.lines.put(line)
        with self._answered:  # the process is gone: nobody waits for an answer
            self._answered.notify_all()

    def stop(self) -> None:
        """Stop the process (``quit``, then SIGTERM, then SIGKILL) and remove its files."""
        p = self.proc
        if p is not None and p.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                self.command("quit")
            for signal_it in (None, p.terminate, p.kill):
                if signal_it is not None:
                    signal_it()
                try:
                    p.wait(3)
                    break
                except subprocess.TimeoutExpired:
                    continue
        if p is not None:
            for stream in (p.stdin, p.stdout):
                with contextlib.suppress(Exception):
                    stream.close()
        with contextlib.suppress(OSError):
            self._tmp.cleanup()

    def __enter__(self) -> SimProcess:
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- talking to it ----------------------------------------------------------------
    def command(self, text: str) -> None:
        """Send one run-time command line (``fault link-drop=2``, ``clear all``...)."""
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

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

    def _ask(self, timeout: float) -> dict:
        ident = str(next(self._ids))
        self.command(f"state {ident}")
        deadline = time.monotonic() + timeout
        with self._answered:
            while ident not in self._answers:
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise TimeoutError(f"the simulated vehicle did not answer within {timeout} s "
                                       f"(exit code {self.proc.poll()}); output: {self.output[-10:]}")
                self._answered.wait(min(left, 0.2))
            return self._answers.pop(ident)

    def state(self, timeout: float = 10.0) -> SimState:
        """The vehicle's true state now (as :meth:`~vehicle.sim.core.SimVehicle.state`)."""
        d = self._ask(timeout)
        d.pop("counters")
        d.pop("home_enu")
        d["collisions"] = tuple(Collision(c["time"], tuple(c["cell"]), tuple(c["position_enu"]))
                                for c in d["collisions"])
        for key in ("position_enu", "velocity_enu", "cell", "faults"):
            d[key] = tuple(d[key])
        return SimState(**d)

    def counters(self, timeout: float = 10.0) -> dict:
        """Its link counters: ``packets_received``, ``packets_unsigned`` (dropped for a bad
        signature) and ``refused`` (by the ``gcs_sysid`` guard)."""
        return self._ask(timeout)["counters"]

    def inject(self, fault: str) -> None:
        """Start a fault now (``NAME[=V]``, as ``--fault``); in force when this returns
        (the process answers its commands in order)."""
        self.command(f"fault {fault}")
        self._ask(10.0)

    def clear(self, name: str) -> None:
        """End a fault (``NAME`` or ``all``); ended when this returns."""
        self.command(f"clear {name}")
        self._ask(10.0)

    def status(self, timeout: float = 5.0) -> dict:
        """The process's ``status`` reply, decoded (the run-time command's own format)."""
        self.command("status")
        return json.loads(self.wait_for('"time"', timeout))
