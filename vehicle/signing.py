"""MAVLink 2 message signing for the vehicle link: the key file, and the relay that
signs what MAVSDK sends and checks what it receives.

MAVSDK 4 does not sign (no option, no API; its C++ core has none), but it can hand
its MAVLink bytes to the application and take received bytes from it (a ``raw://``
connection: ``Mavsdk.subscribe_raw_bytes_to_be_sent`` and
``Mavsdk.pass_received_raw_bytes``). :class:`SigningRelay` sits there, inside the
ground station's process: every packet MAVSDK sends is decoded with pymavlink and
sent signed on the real connection; every packet received is passed to MAVSDK only
when its signature is valid. No unsigned byte leaves the process.

The key is 32 bytes, kept in a file as 64 hex digits (``vantage vehicle keygen``), the
same on the vehicle (``vantage sim --signing-key``) and the ground station
(``vantage fly --signing-key``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import select
import threading

from .errors import KeyFileError

__all__ = ["load_key", "write_key", "SigningRelay"]

log = logging.getLogger(__name__)


def load_key(path: str) -> bytes:
    """The 32-byte key in ``path`` (64 hex digits, surrounding white space ignored).

    Raises
    ------
    KeyFileError
        The file cannot be read or does not hold 64 hex digits.
    """
    try:
        with open(path) as f:
            text = f.read().strip()
    except (OSError, UnicodeDecodeError) as e:
        raise KeyFileError("signing key", f"cannot read {path!r}: {e}") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise KeyFileError("signing key", f"{path!r} must hold 64 hex digits (a 32-byte key)")
    return key


def write_key(path: str) -> bytes:
    """Write a fresh random key to ``path`` (created readable by its owner only; an
    existing file is not overwritten); return it.

    Raises
    ------
    KeyFileError
        The file exists or cannot be created.
    """
    key = secrets.token_bytes(32)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as e:
        raise KeyFileError("keygen", f"cannot create {path!r}: {e}") from None
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key


class SigningRelay:
    """MAVSDK's MAVLink, signed: the ground station's end of a signed link.

    Parameters
    ----------
    mavsdk : mavsdk.mavsdk.Mavsdk
        The (synchronous) MAVSDK instance, with a ``raw://`` connection added.
    url : str
        The real connection, in MAVSDK's form (``udpin://``, ``udpout://``, ``tcpin://``,
        ``tcpout://``, ``serial://DEVICE:BAUD``).
    key : bytes
        The 32-byte signing key.

    :meth:`start` opens the connection and the receiving thread; :meth:`close` ends
    both. ``forwarded``, ``received`` and ``rejected`` count packets (sent signed,
    passed to MAVSDK, dropped for a missing or wrong signature).
    """

    def __init__(self, mavsdk, url: str, key: bytes):
        from ._mavlink import mav
        from .urls import parse_url, pymavlink_url

        if len(key) != 32:
            raise KeyFileError("signing key", f"a MAVLink signing key is 32 bytes, got {len(key)}")
        u = parse_url(url)
        if u.scheme == "serial":
            self._device, self._options = u.host, {"baud": u.port or 57600}
        else:
            self._device, self._options = pymavlink_url(url), {}
        self._sdk = mavsdk
        self._key = key
        self._parser = mav.MAVLink(None)  # decodes MAVSDK's own (unsigned) bytes
        self._parser.robust_parsing = True
        self._conn = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subscription = None
        self.forwarded = self.received = self.rejected = self.undecodable = 0

    def start(self) -> SigningRelay:
        """Open the connection, start taking MAVSDK's bytes and feeding it received ones.

        Raises
        ------
        OSError
            The connection cannot be opened (port in use, no such device).
        """
        from ._mavlink import mavlink_connection, setup_signing

        self._conn = mavlink_connection(self._device, source_system=245, source_component=190, **self._options)
        self._conn.mav.robust_parsing = True
        setup_signing(self._conn.mav, self._key, link_id=secrets.randbelow(256))
        self._subscription = self._sdk.subscribe_raw_bytes_to_be_sent(self._outgoing)
        self._thread = threading.Thread(target=self._incoming, name="mavlink-signing-relay", daemon=True)
        self._thread.start()
        return self

    def _outgoing(self, data: bytes) -> None:
        """MAVSDK's thread: decode, sign with the sender's ids, send."""
        with self._lock:
            if self._conn is None or self._stop.is_set():
                return
            try:
                msgs = self._parser.parse_buffer(data) or []
            except Exception:  # a packet pymavlink cannot decode is not sent unsigned
                msgs = []
            for msg in msgs:
                if msg.get_type() == "BAD_DATA":
                    self.undecodable += 1
                    log.debug("not forwarded (cannot decode): %s", getattr(msg, "reason", ""))
                    continue
                self._conn.mav.srcSystem = msg.get_srcSystem()
                self._conn.mav.srcComponent = msg.get_srcComponent()
                with contextlib.suppress(OSError):
                    self._conn.mav.send(msg)
                    self.forwarded += 1

    def _incoming(self) -> None:
        from ._mavlink import bad_signature

        conn = self._conn
        while not self._stop.is_set():
            fd = getattr(conn, "fd", None)
            if fd is not None:
                with contextlib.suppress(OSError, ValueError):
                    select.select([fd], [], [], 0.1)
            with self._lock:
                if self._stop.is_set():
                    return
                batch = []
                for _ in range(200):
                    try:
                        msg = conn.recv_msg()
                    except Exception:
                        break
                    if msg is None:
                        break
                    if msg.get_type() == "BAD_DATA":
                        self.rejected += bad_signature(msg)
                        continue
                    batch.append(bytes(msg.get_msgbuf()))
            for buf in batch:
                self.received += 1
                self._sdk.pass_received_raw_bytes(buf)
            if fd is None and not batch:
                self._stop.wait(0.01)

    def close(self) -> None:
        """Stop relaying and close the connection; idempotent."""
        self._stop.set()
        if self._subscription is not None:
            with contextlib.suppress(Exception):
                self._sdk.unsubscribe_raw_bytes_to_be_sent(self._subscription)
            self._subscription = None
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)
        with self._lock:
            if self._conn is not None:
                with contextlib.suppress(Exception):
                    self._conn.close()
                self._conn = None
