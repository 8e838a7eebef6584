"""systemd's service notifications (``sd_notify``), written directly to the unix datagram
socket systemd names in ``NOTIFY_SOCKET``: no library, and nothing at all when the
variable is unset (not run by systemd with ``Type=notify``).

``READY=1`` once the service listens, ``STATUS=...`` on state changes, ``WATCHDOG=1``
every half of ``WATCHDOG_USEC`` (systemd's ``WatchdogSec=``), ``STOPPING=1`` on the way
out. A socket path starting with ``@`` is a Linux abstract socket.
"""

from __future__ import annotations

import os
import socket

__all__ = ["Notifier", "watchdog_interval"]


def watchdog_interval(environ=os.environ) -> float | None:
    """Seconds between ``WATCHDOG=1`` pings: half of ``WATCHDOG_USEC``, or ``None`` when
    systemd asks for none (unset, not a positive number, or ``WATCHDOG_PID`` naming
    another process)."""
    pid = environ.get("WATCHDOG_PID")
    if pid and pid.strip() != str(os.getpid()):
        return None
    try:
        usec = int(environ.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    return usec / 2e6 if usec > 0 else None


class Notifier:
    """Sends notifications to ``NOTIFY_SOCKET`` (read once, at construction).

    Sending never raises: a notification systemd cannot take must not stop the service
    (``send`` returns False instead).
    """

    def __init__(self, environ=os.environ):
        path = environ.get("NOTIFY_SOCKET", "")
        self.address = None
        if path.startswith("@"):
            self.address = "\0" + path[1:]  # abstract namespace
        elif path.startswith("/"):
            self.address = path
        self._sock = None
        if self.address is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, *assignments: str) -> bool:
        """Send ``VAR=value`` lines in one datagram, e.g. ``send("READY=1", "STATUS=idle")``."""
        if self._sock is None:
            return False
        text = "\n".join(a.replace("\n", " ") for a in assignments)
        try:
            self._sock.sendto(text.encode(), self.address)
        except OSError:
            return False
        return True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
