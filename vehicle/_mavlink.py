"""The one place that imports pymavlink, and the one that picks MAVLink 2.

pymavlink starts every connection in MAVLink 1 (with the dialect of the
``MAVLINK20`` environment variable at the time ``mavutil`` is imported) and
switches to 2 only after it receives a v2 packet, so a vehicle that speaks first
would send v1 packets without extension fields (``mission_type``). Rather than set
``MAVLINK20`` in the process environment before the import, :func:`mavlink_connection`
gives each connection a MAVLink 2 encoder of the ``common`` dialect at once, the
same switch pymavlink makes itself when it first hears a v2 packet (its
``auto_mavlink_version``), which then has nothing left to switch.

Everything else in vehicle/ imports :data:`mav` (the v2 ``common`` dialect module, for
constants and message classes) and :func:`mavlink_connection` from here.
"""

from __future__ import annotations

import hashlib
import time
import types

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

__all__ = ["mav", "mavutil", "mavlink_connection", "setup_signing"]


def mavlink_connection(device: str, *, source_system: int, source_component: int, **options):
    """A pymavlink connection on ``device`` (a pymavlink connection string such as
    ``udpin:127.0.0.1:14540``) that speaks MAVLink 2 from its first packet.

    ``options`` go to :func:`pymavlink.mavutil.mavlink_connection` (``autoreconnect``...).
    """
    conn = mavutil.mavlink_connection(
        device, source_system=source_system, source_component=source_component, dialect="common", **options
    )
    conn.mav = mav.MAVLink(conn, srcSystem=source_system, srcComponent=source_component)
    conn.mav.robust_parsing = conn.robust_parsing
    conn.WIRE_PROTOCOL_VERSION = mav.WIRE_PROTOCOL_VERSION  # "2.0": nothing to switch later
    return conn


def bad_signature(msg) -> bool:
    """Whether a received message is a packet :func:`setup_signing` refused (pymavlink
    hands it over as BAD_DATA naming the signature)."""
    return msg.get_type() == "BAD_DATA" and "signature" in str(getattr(msg, "reason", ""))


def setup_signing(m, key: bytes, link_id: int = 0) -> None:
    """Sign everything MAVLink object ``m`` (a connection's ``.mav``) sends with ``key``,
    and accept only packets with a valid signature (unsigned ones become BAD_DATA).

    pymavlink's own check records a packet's timestamp for its stream before it checks
    the signature, so a single forged packet with a timestamp far ahead makes every
    genuine packet of that stream look replayed; the check installed here verifies the
    signature first and only then the timestamp.
    """
    m.signing.secret_key = key
    m.signing.sign_outgoing = True
    m.signing.allow_unsigned_callback = None
    m.signing.link_id = link_id
    m.signing.timestamp = int((max(time.time(), 1420070400) - 1420070400) * 100_000)  # 10 us since 2015
    m.check_signature = types.MethodType(_check_signature, m)


def _check_signature(self, msgbuf, srcSystem: int, srcComponent: int) -> bool:
    h = hashlib.sha256()
    h.update(self.signing.secret_key)
    h.update(msgbuf[:-6])
    if h.digest()[:6] != bytes(msgbuf[-6:]):
        return False
    tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
    timestamp = tlow + (thigh << 32)
    stream = (msgbuf[-13], srcSystem, srcComponent)
    last = self.signing.stream_timestamps.get(stream)
    if last is not None and timestamp <= last:
        return False  # replayed
    if last is None and timestamp + 6_000_000 < self.signing.timestamp:
        return False  # a new stream more than a minute behind our clock
    self.signing.stream_timestamps[stream] = timestamp
    self.signing.timestamp = max(self.signing.timestamp, timestamp)
    return True
