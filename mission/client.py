"""The product's client of a mission service over Zenoh: what a console, ``vantage
publish`` and ``vantage command`` do (docs/protocol.md, "Talking to the service").

* :func:`zenoh_session` - a Zenoh peer listening and/or connecting on explicit endpoints,
  scouting off.
* :class:`MissionClient` - publish inputs, send commands and wait for their replies,
  collect every ``plan``, ``state`` and ``events`` message.

The test kit (:mod:`mission.testing`) re-exports both.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Callable

from . import protocol as P
from .config import SecurityConfig, ZenohConfig, open_zenoh_session

__all__ = ["zenoh_session", "client_session", "MissionClient"]


def zenoh_session(listen=(), connect=()):
    """A Zenoh peer on loopback with scouting off (close it when done)."""
    return open_zenoh_session(listen=list(listen), connect=list(connect))


def client_session(connect, security: SecurityConfig | None = None, *, listen=(), lease_ms: int = 3000,
                   mode: str = "peer"):
    """The Zenoh session of a Vantage client (console, ``publish``, ``command``, ``ros``).

    Without security: a peer (``mode``) on the given endpoints, scouting off. With security
    on: always a Zenoh *client* of the service over TLS with this client's certificate
    (and password), listening on nothing, so that everything it sends and hears passes
    the service's access rules (docs/security.md); it fails at once (ConnectError) when
    the service refuses it or is not there.
    """
    if security is not None and security.enabled:
        return open_zenoh_session(ZenohConfig(mode="client", lease_ms=lease_ms), listen=[], connect=list(connect),
                                  security=security)
    return open_zenoh_session(ZenohConfig(mode=mode, lease_ms=lease_ms), listen=list(listen), connect=list(connect))


class MissionClient:
    """A console's view of one service: inputs out, commands with replies, and every
    ``plan``, ``state`` and ``events`` message collected in arrival order.

    Parameters
    ----------
    prefix : str
        The service's key prefix (``vantage/<vehicle_id>/``).
    connect : list of str
        Endpoints to connect to (the service's ``zenoh.listen``).
    security : SecurityConfig, optional
        This client's credentials (``[security]`` of its config file); with them on,
        commands go on ``<p>cmd/<name>/<identity>``, the only keys the service lets this
        identity query.
    name : str
        What this client calls itself in commands when security is off.
    collect : bool
        ``False``: collect nothing (the lists stay empty). A long-running client, such as
        the ROS 2 bridge, subscribes on :attr:`session` to what it needs instead of
        keeping every message for ever.
    """

    def __init__(self, prefix: str, connect, listen=(), security: SecurityConfig | None = None,
                 name: str = "client", *, collect: bool = True):
        self.prefix = prefix
        self.security = security if security is not None and security.enabled else None
        self.identity = self.security.resolve_identity() if self.security else name
        self.authenticated = self.security is not None
        self.session = client_session(connect, self.security, listen=listen)
        self.plans: list[dict] = []
        self.states: list[dict] = []
        self.events: list[dict] = []
        self._cond = threading.Condition()
        self._subs = [
            self.session.declare_subscriber(prefix + name, self._collector(target))
            for name, target in (("plan", self.plans), ("state", self.states), ("events", self.events))
        ] if collect else []

    def _collector(self, target: list):
        def handler(sample) -> None:
            try:
                msg = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            msg["_received"] = time.monotonic()
            with self._cond:
                target.append(msg)
                self._cond.notify_all()

        return handler

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()

    def __enter__(self) -> MissionClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_service(self, timeout: float = 10.0) -> None:
        """Until the service's liveliness token is visible (the link is up)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            replies = list(self.session.liveliness().get(self.prefix + "alive/service", timeout=0.5))
            if any(r.ok is not None for r in replies):
                return
            time.sleep(0.1)
        raise TimeoutError(f"no service alive at {self.prefix} within {timeout} s")

    def publish(self, topic: str, message) -> None:
        """Put a message (dict, or raw bytes for fault tests) on an input topic."""
        import zenoh

        payload = message if isinstance(message, (bytes, bytearray)) else P.encode(message)
        # Block rather than drop when the queue is full: put's default drops, and a map
        # or a POI silently lost is a scene that never changed.
        self.session.put(self.prefix + topic, bytes(payload), encoding=zenoh.Encoding.APPLICATION_JSON,
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def command(self, name: str, plan_id: str | None = None, timeout: float = 10.0) -> dict:
        """Send a command query; return the service's reply (raises TimeoutError)."""
        payload = P.encode(P.command_to_payload(plan_id, console=self.identity))
        key = P.command_key(self.prefix, name, self.identity if self.authenticated else None)
        for reply in self.session.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        raise TimeoutError(f"no reply to {name} within {timeout} s")

    def wait(self, kind: str, predicate: Callable[[dict], bool], timeout: float = 10.0, since: int = 0) -> dict:
        """The first ``plans``/``states``/``events`` message from index ``since`` on
        that satisfies ``predicate``; raises TimeoutError quoting the last few."""
        target = {"plan": self.plans, "state": self.states, "event": self.events}[kind]
        deadline = time.monotonic() + timeout
        k = since
        with self._cond:
            while True:
                while k < len(target):
                    if predicate(target[k]):
                        return target[k]
                    k += 1
                left = deadline - time.monotonic()
                if left <= 0:
                    tail = [{kk: v for kk, v in m.items() if kk in ("kind", "data", "state", "reason", "id")}
                            for m in target[-6:]]
                    raise TimeoutError(f"no matching {kind} within {timeout} s; last: {tail}")
                self._cond.wait(min(left, 0.2))

    def wait_state(self, state: str, timeout: float = 10.0, since: int = 0) -> dict:
        return self.wait("state", lambda m: m["state"] == state, timeout, since)

    def wait_event(self, kind: str, timeout: float = 10.0, since: int = 0, predicate=None) -> dict:
        return self.wait("event", lambda m: m["kind"] == kind and (predicate is None or predicate(m)), timeout,
                         since)

    def wait_plan(self, state: str = "proposed", timeout: float = 10.0, since: int = 0) -> dict:
        return self.wait("plan", lambda m: m["state"] == state, timeout, since)
