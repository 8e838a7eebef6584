"""The console's Zenoh side: subscribe to one vehicle's topics, watch the service's
liveliness, send commands as queries (docs/protocol.md).

Zenoh calls back on its own threads; every callback only posts a message to the app
(``App.post_message`` is thread-safe), so the app's state is touched on its own loop only.

Example
-------
>>> source = ZenohSource("vantage/vehicle1/", connect=["tcp/127.0.0.1:7447"])  # doctest: +SKIP
>>> ConsoleApp(sender=source.command, source=source).run()                     # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import threading

from mission import protocol as P
from mission.client import client_session

from .app import Liveliness, Received
from .model import SNAPSHOTS, TOPICS

__all__ = ["ZenohSource"]


class ZenohSource:
    """One Zenoh session for one console.

    Parameters
    ----------
    prefix : str
        ``vantage/<vehicle_id>/`` (with the trailing slash).
    connect : list of str
        Endpoints of the service (its ``zenoh.listen``), e.g. ``tcp/127.0.0.1:7447``.
    mode : str
        ``peer`` or ``client`` (connect to a router).
    console_id : str
        Names this console in commands and in its liveliness token.
    timeout : float
        Seconds to wait for a command's reply.
    security : mission.config.SecurityConfig, optional
        This console's credentials. With them on, the console is a Zenoh client of the
        service over mutual TLS: it hears only what the service's access rules let through
        (no other peer can put ``state`` or declare ``alive/service`` there), its identity
        is its certificate's, and that identity replaces ``console_id``.
    """

    def __init__(self, prefix: str, connect, *, mode: str = "peer", console_id: str = "console",
                 lease_ms: int = 3000, timeout: float = 10.0, security=None):
        self.prefix = prefix if prefix.endswith("/") else prefix + "/"
        self.timeout = timeout
        self.authenticated = security is not None and security.enabled
        self.console_id = security.resolve_identity() if self.authenticated else console_id
        #: What the console shows as "connected as".
        self.connected_as = (f"{self.console_id} (authenticated)" if self.authenticated
                             else f"{self.console_id} (not authenticated)")
        # explicit endpoints only, nothing listened on, no scouting, the service's lease
        # (so a gone service is noticed in seconds)
        self.session = client_session(connect, security if self.authenticated else None, lease_ms=lease_ms,
                                      mode=mode)
        self._handles: list = []
        self._app = None

    def attach(self, app) -> None:
        """Start delivering to ``app`` (called by the app once it is mounted)."""
        import zenoh

        self._app = app
        for topic in TOPICS:
            self._handles.append(self.session.declare_subscriber(self.prefix + topic, self._deliver(topic)))

        def alive(sample) -> None:
            up = sample.kind == zenoh.SampleKind.PUT
            self._post(Liveliness(up))
            if up and self._handles:  # a restarted service: ask what it has in force now
                threading.Thread(target=self._requery, name="console-requery", daemon=True).start()

        self._handles.append(self.session.liveliness().declare_subscriber(
            self.prefix + "alive/service", alive, history=True))
        self._handles.append(self.session.liveliness().declare_token(f"{self.prefix}alive/console/{self.console_id}"))
        self.query_snapshots()

    def query_snapshots(self) -> None:
        """Ask the service for the scene in force and the plans still open (answers
        arrive as :class:`Received` ``scene`` / ``plans``; subscribed first, so nothing
        published meanwhile is missed, and the model drops an answer older than what the
        subscription already brought). Also called when the service's token reappears."""
        for name in SNAPSHOTS:
            self.session.get(self.prefix + name, self._answer(name), timeout=self.timeout)

    def _requery(self) -> None:
        with contextlib.suppress(Exception):  # closing
            self.query_snapshots()

    def _answer(self, name: str):
        def handler(reply) -> None:
            if reply.ok is not None:
                self._post(Received(name, reply.ok.payload.to_bytes()))

        return handler

    def _deliver(self, topic: str):
        def handler(sample) -> None:
            self._post(Received(topic, sample.payload.to_bytes()))

        return handler

    def _post(self, message) -> None:
        app = self._app
        if app is not None:
            with contextlib.suppress(Exception):  # the app is closing
                app.post_message(message)

    def command(self, name: str, plan_id: str | None = None) -> dict:
        """Send one command and return the service's ``vantage.reply/1`` (blocking).

        Raises
        ------
        TimeoutError
            Nobody answered within ``timeout`` (the service is gone).
        """
        payload = P.encode(P.command_to_payload(plan_id, console=self.console_id))
        key = P.command_key(self.prefix, name, self.console_id if self.authenticated else None)
        for reply in self.session.get(key, payload=payload, timeout=self.timeout):
            if reply.ok is not None:
                return P.decode_input("reply", reply.ok.payload.to_bytes())
        raise TimeoutError(f"no reply to {name} within {self.timeout:g} s")

    def close(self) -> None:
        self._app = None
        for handle in reversed(self._handles):
            with contextlib.suppress(Exception):
                handle.undeclare()
        self._handles.clear()
        with contextlib.suppress(Exception):
            self.session.close()
