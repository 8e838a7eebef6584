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

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

__all__ = ["mav", "mavutil", "mavlink_connection"]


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
