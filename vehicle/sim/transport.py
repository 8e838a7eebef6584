"""The simulated vehicle's wire: one pymavlink connection per URL (UDP or TCP,
MAVSDK-style), the faults that lose packets on them, optional MAVLink 2 signing, and
the telemetry log of both directions.

Several URLs are several links, as PX4 has (SITL: the offboard API on 14540, a ground
station on 14550): telemetry goes out on every link, an answer only on the link its
request came in on.
"""

from __future__ import annotations

import contextlib
import select
import struct
import time

from .._mavlink import bad_signature, mav, mavlink_connection, setup_signing
from ..urls import pymavlink_url
from .faults import FaultState

__all__ = ["MavlinkPort"]


class MavlinkPort:
    """The vehicle's MAVLink links.

    Parameters
    ----------
    urls : str or list of str
        MAVSDK-style URLs of the vehicle side (``udpout://HOST:PORT``, ``udpin://``...),
        checked here; one link each.
    system_id : int
        The vehicle's system id (component 1, the autopilot).
    faults : FaultState
        Decides which packets a link drop or packet loss takes.
    tlog : str, optional
        Path of a telemetry log (pymavlink .tlog format: big-endian microseconds since
        the epoch then the raw packet, both directions).
    signing_key : bytes, optional
        32-byte MAVLink 2 signing key: every packet sent is signed, and a packet received
        without a valid signature is dropped (counted in ``packets_unsigned``).
    """

    def __init__(self, urls, system_id: int, faults: FaultState, tlog: str | None = None,
                 signing_key: bytes | None = None):
        self.urls = [urls] if isinstance(urls, str) else list(urls)
        if not self.urls:
            raise ValueError("at least one MAVLink URL is needed")
        self.devices = [pymavlink_url(u) for u in self.urls]
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"a MAVLink signing key is 32 bytes, got {len(signing_key)}")
        self.system_id = system_id
        self._faults = faults
        self._tlog_path = tlog
        self._tlog = None
        self._key = signing_key
        self._conns: list = []
        #: Packets sent, and not sent because of a link drop or packet loss.
        self.packets_sent = 0
        self.packets_lost = 0
        self.packets_received = 0
        #: Packets dropped for a missing or wrong signature (signing on).
        self.packets_unsigned = 0

    @property
    def url(self) -> str:
        """The first link's URL."""
        return self.urls[0]

    @property
    def mav(self):
        """The first link's MAVLink 2 encoder (``*_encode`` methods; any link sends
        what it makes)."""
        return self._conns[0].mav

    def open(self) -> None:
        try:
            for k, device in enumerate(self.devices):
                conn = mavlink_connection(
                    device,
                    source_system=self.system_id,
                    source_component=mav.MAV_COMP_ID_AUTOPILOT1,
                    autoreconnect=True,
                )
                conn.mav.robust_parsing = True
                if self._key is not None:
                    setup_signing(conn.mav, self._key, link_id=k)
                self._conns.append(conn)
        except BaseException:
            self.close()
            raise
        if self._tlog_path:
            self._tlog = open(self._tlog_path, "wb")  # noqa: SIM115 - closed in close()

    def close(self) -> None:
        for conn in self._conns:
            with contextlib.suppress(Exception):
                conn.close()
        self._conns = []
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    def wait(self, timeout: float) -> None:
        """Wait up to ``timeout`` wall seconds for something to read on any link."""
        fds = [fd for fd in (getattr(c, "fd", None) for c in self._conns) if fd is not None]
        if not fds:
            time.sleep(timeout)
            return
        with contextlib.suppress(OSError, ValueError):
            select.select(fds, [], [], timeout)

    def send(self, msg, link: int | None = None) -> None:
        """Send one message on ``link`` (an index into ``urls``), or on every link when
        ``None``; a link drop or packet loss may take each copy."""
        conns = self._conns if link is None else self._conns[link : link + 1]
        for conn in conns:
            if self._faults.drops_packet():
                self.packets_lost += 1
                continue
            try:
                conn.mav.send(msg)
            except OSError:
                continue  # nobody listening yet (udpin before a peer, refused TCP)
            self.packets_sent += 1
            self._log(msg)

    def receive(self, most: int = 200):
        """``(link, message)`` for the messages waiting (at most ``most`` per link) that
        the faults (and the signature check) let through, logged."""
        for link, conn in enumerate(self._conns):
            for _ in range(most):
                try:
                    msg = conn.recv_msg()
                except (OSError, mav.MAVError):
                    break
                if msg is None:
                    break
                if msg.get_type() == "BAD_DATA":
                    self.packets_unsigned += bad_signature(msg)
                    continue
                if self._faults.drops_packet():
                    continue
                self.packets_received += 1
                self._log(msg)
                yield link, msg

    def _log(self, msg) -> None:
        if self._tlog is not None:
            buf = msg.get_msgbuf()
            if buf:
                self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))
