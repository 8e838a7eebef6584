"""The simulated vehicle's wire: one pymavlink port (UDP or TCP, MAVSDK-style URL),
the faults that lose packets on it, and the telemetry log of both directions."""

from __future__ import annotations

import contextlib
import select
import struct
import time

from .._mavlink import mav, mavlink_connection
from ..urls import pymavlink_url
from .faults import FaultState

__all__ = ["MavlinkPort"]


class MavlinkPort:
    """The vehicle's MAVLink port.

    Parameters
    ----------
    url : str
        MAVSDK-style URL of the vehicle side (``udpout://HOST:PORT``, ``udpin://``...),
        checked here.
    system_id : int
        The vehicle's system id (component 1, the autopilot).
    faults : FaultState
        Decides which packets a link drop or packet loss takes.
    tlog : str, optional
        Path of a telemetry log (pymavlink .tlog format: big-endian microseconds since
        the epoch then the raw packet, both directions).
    """

    def __init__(self, url: str, system_id: int, faults: FaultState, tlog: str | None = None):
        self.url = url
        self.device = pymavlink_url(url)
        self.system_id = system_id
        self._faults = faults
        self._tlog_path = tlog
        self._tlog = None
        self._conn = None
        #: Packets sent, and not sent because of a link drop or packet loss.
        self.packets_sent = 0
        self.packets_lost = 0
        self.packets_received = 0

    @property
    def mav(self):
        """The connection's MAVLink 2 encoder (``*_encode`` methods)."""
        return self._conn.mav

    def open(self) -> None:
        self._conn = mavlink_connection(
            self.device,
            source_system=self.system_id,
            source_component=mav.MAV_COMP_ID_AUTOPILOT1,
            autoreconnect=True,
        )
        self._conn.mav.robust_parsing = True
        if self._tlog_path:
            self._tlog = open(self._tlog_path, "wb")  # noqa: SIM115 - closed in close()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._conn.close()
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    def wait(self, timeout: float) -> None:
        """Wait up to ``timeout`` wall seconds for something to read."""
        fd = getattr(self._conn, "fd", None)
        if fd is None:
            time.sleep(timeout)
            return
        with contextlib.suppress(OSError, ValueError):
            select.select([fd], [], [], timeout)

    def send(self, msg) -> None:
        """Send one message, unless a link drop or packet loss takes it."""
        if self._faults.drops_packet():
            self.packets_lost += 1
            return
        try:
            self._conn.mav.send(msg)
        except OSError:
            return  # nobody listening yet (udpin before a peer, refused TCP)
        self.packets_sent += 1
        self._log(msg)

    def receive(self, most: int = 200):
        """The messages waiting (at most ``most``) that the faults let through, logged."""
        for _ in range(most):
            try:
                msg = self._conn.recv_msg()
            except (OSError, mav.MAVError):
                return
            if msg is None:
                return
            if msg.get_type() == "BAD_DATA" or self._faults.drops_packet():
                continue
            self.packets_received += 1
            self._log(msg)
            yield msg

    def _log(self, msg) -> None:
        if self._tlog is not None:
            buf = msg.get_msgbuf()
            if buf:
                self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))
