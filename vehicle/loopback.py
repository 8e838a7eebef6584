"""The simulated vehicle on loopback, in this process: what ``vantage demo`` and the
tests fly against.

* :func:`free_udp_port` - a port nobody on 127.0.0.1 is bound to right now.
* :func:`sim_pair_urls` - the (vehicle URL, ground-station URL) pair for one port.
* :func:`running_sim` - a :class:`~vehicle.sim.SimVehicle` in a thread, stopped on exit.

The test kit (:mod:`vehicle.testing`) re-exports them.
"""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Iterator

from planner.scene import Scene

from .sim import SimVehicle

__all__ = ["free_udp_port", "sim_pair_urls", "running_sim"]


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that is free on ``host`` now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def sim_pair_urls(port: int | None = None, host: str = "127.0.0.1", *, vehicle_listens: bool = False):
    """``(vehicle_url, ground_url)`` on one port.

    By default the vehicle sends to the port where the ground station listens, as PX4
    SITL does with MAVSDK. With ``vehicle_listens`` the vehicle listens and the ground
    station sends: MAVSDK's first heartbeat then reaches the vehicle at once, which
    answers at once, so connecting takes milliseconds instead of up to a second.
    """
    port = port or free_udp_port(host)
    if vehicle_listens:
        return f"udpin://{host}:{port}", f"udpout://{host}:{port}"
    return f"udpout://{host}:{port}", f"udpin://{host}:{port}"


@contextlib.contextmanager
def running_sim(scene: Scene, url: str | None = None, **options) -> Iterator[tuple[SimVehicle, str]]:
    """Run a simulated vehicle in a background thread; yield ``(sim, ground_url)``.

    ``options`` go to :class:`SimVehicle` (``speedup``, ``faults``, ``params``...).
    The thread is stopped and joined on exit, also after a failure.
    """
    if url is None:
        url, ground = sim_pair_urls(vehicle_listens=True)
    else:
        ground = None
    sim = SimVehicle(scene, url, **options)
    sim.start()
    try:
        yield sim, ground
    finally:
        sim.stop()
