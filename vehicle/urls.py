"""MAVLink connection URLs in MAVSDK's form, checked in one place.

``udpin://HOST:PORT`` listens, ``udpout://HOST:PORT`` sends, ``tcpin://`` and
``tcpout://`` do the same over TCP, ``serial://DEVICE:BAUD`` is a serial port (MAVSDK
only). :func:`parse_url` checks one; :func:`check_url` is the ground station's check
(before MAVSDK sees the URL) and :func:`pymavlink_url` turns one into the pymavlink
connection string the simulator and the test ground station open.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import UrlError

__all__ = ["MavlinkUrl", "parse_url", "check_url", "pymavlink_url"]

_SCHEMES = ("udpin", "udpout", "tcpin", "tcpout", "serial")
_PYMAVLINK = {"udpin": "udpin", "udpout": "udpout", "tcpin": "tcpin", "tcpout": "tcp"}


@dataclass(frozen=True)
class MavlinkUrl:
    """A checked URL: ``scheme``, ``host`` (the device for serial) and ``port`` (the baud
    rate for serial, ``None`` when a serial URL gives none)."""

    scheme: str
    host: str
    port: int | None


def parse_url(url: str, *, step: str = "connect", schemes=_SCHEMES) -> MavlinkUrl:
    """Check a MAVSDK-style connection URL and split it.

    Parameters
    ----------
    url : str
        E.g. ``udpin://127.0.0.1:14540``.
    step : str
        The step named by the error (``"connect"``, ``"url"``...).
    schemes : tuple of str
        The schemes accepted (by default all of MAVSDK's).

    Raises
    ------
    UrlError
        For an empty URL, an unknown scheme, the deprecated ``udp://``, a missing host
        or port, or ``udpout://0.0.0.0`` (which has nowhere to send).
    """
    scheme, sep, rest = url.partition("://")
    if not sep or scheme not in schemes:
        hint = " (udp:// is deprecated: use udpin:// to listen or udpout:// to send)" if scheme == "udp" else ""
        forms = {
            "udpin": "udpin://HOST:PORT",
            "udpout": "udpout://HOST:PORT",
            "tcpin": "tcpin://HOST:PORT",
            "tcpout": "tcpout://HOST:PORT",
            "serial": "serial://DEVICE:BAUD",
        }
        expected = [forms[s] for s in schemes]
        raise UrlError(
            step,
            f"{url!r} is not a MAVLink URL{hint}; expected {', '.join(expected[:-1])} or {expected[-1]}",
        )
    host, _, port = rest.rpartition(":")
    if scheme == "serial":
        return MavlinkUrl(scheme, host or rest, int(port) if host and port.isdigit() else None)
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UrlError(step, f"{url!r} needs HOST:PORT with a port in 1..65535")
    if scheme == "udpout" and host == "0.0.0.0":
        raise UrlError(step, f"{url!r}: udpout needs a destination address, not 0.0.0.0")
    return MavlinkUrl(scheme, host, int(port))


def check_url(url: str) -> str:
    """Check a MAVSDK connection URL before handing it to MAVSDK; return it.

    Raises
    ------
    UrlError
        As :func:`parse_url` (step ``"connect"``).
    """
    parse_url(url)
    return url


def pymavlink_url(url: str) -> str:
    """A MAVSDK-style URL (``udpin://host:port``, ``udpout://``, ``tcpin://``,
    ``tcpout://``) as the pymavlink connection string for the vehicle's side.

    Raises
    ------
    UrlError
        As :func:`parse_url` (step ``"url"``), also for ``serial://``.
    """
    u = parse_url(url, step="url", schemes=tuple(_PYMAVLINK))
    return f"{_PYMAVLINK[u.scheme]}:{u.host}:{u.port}"
