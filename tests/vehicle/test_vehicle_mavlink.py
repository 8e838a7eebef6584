"""The one pymavlink import (vehicle/_mavlink.py) and the one URL parser (vehicle/urls.py):
the simulator speaks MAVLink 2 from its first packet without touching the process
environment, and the link, the simulator and the CLI check URLs the same way."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import pytest

from mission.scenes import load_scene
from vehicle.errors import UrlError
from vehicle.sim import SimVehicle
from vehicle.urls import check_url, parse_url, pymavlink_url

#: Real MAVLink, Zenoh or processes: `pytest -m "not slow"` leaves these out.
pytestmark = pytest.mark.slow


def test_importing_the_simulator_leaves_the_environment_alone():
    code = "import os, vehicle.sim, vehicle.testing; print('MAVLINK20' in os.environ)"
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_the_first_packet_is_mavlink2_and_answers_carry_mission_type():
    from vehicle._mavlink import mav

    ground = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        ground.bind(("127.0.0.1", 0))
        ground.settimeout(10)
        port = ground.getsockname()[1]
        with SimVehicle(load_scene("demo-2d"), f"udpout://127.0.0.1:{port}"):
            first, vehicle_addr = ground.recvfrom(4096)
            assert first[0] == 0xFD  # the MAVLink 2 start byte, from the very first packet
            enc = mav.MAVLink(None, srcSystem=245, srcComponent=190)
            ground.sendto(enc.mission_request_list_encode(1, 1, mav.MAV_MISSION_TYPE_FENCE).pack(enc), vehicle_addr)
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                data, _ = ground.recvfrom(4096)
                msg = enc.parse_char(data)
                if msg is not None and msg.get_type() == "MISSION_COUNT":
                    assert msg.mission_type == mav.MAV_MISSION_TYPE_FENCE and msg.count == 0
                    break
            else:
                pytest.fail("no MISSION_COUNT from the vehicle")
    finally:
        ground.close()


@pytest.mark.parametrize("url", ["udp://127.0.0.1:14540", "http://x", "udpin://127.0.0.1", "14540",
                                 "udpout://0.0.0.0:14540", "", "udpin://:14540", "tcpin://h:70000"])
def test_both_sides_refuse_the_same_bad_urls(url):
    for check in (check_url, pymavlink_url):
        with pytest.raises(UrlError) as err:
            check(url)
        assert url in str(err.value) and err.value.exit_code == 2


def test_urls_parse_and_convert():
    assert parse_url("udpin://127.0.0.1:14540") == parse_url("udpin://127.0.0.1:14540", step="url")
    assert (parse_url("tcpout://h:5760").host, parse_url("tcpout://h:5760").port) == ("h", 5760)
    assert pymavlink_url("udpout://127.0.0.1:14540") == "udpout:127.0.0.1:14540"
    assert pymavlink_url("tcpout://127.0.0.1:5760") == "tcp:127.0.0.1:5760"
    assert check_url("serial:///dev/ttyACM0:57600") == "serial:///dev/ttyACM0:57600"
    with pytest.raises(UrlError, match="not a MAVLink URL"):
        pymavlink_url("serial:///dev/ttyACM0:57600")  # MAVSDK's, not the simulator's
    with pytest.raises(UrlError, match="deprecated"):
        pymavlink_url("udp://127.0.0.1:14540")
