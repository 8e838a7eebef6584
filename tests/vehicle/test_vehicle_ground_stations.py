"""Several ground stations on one simulated vehicle, over real MAVLink on loopback UDP:
one link per ``--url`` (answers on the link a request came on), the ``--gcs-sysid``
guard, MAVLink 2 signing through MAVSDK's raw connection, ``vantage vehicle
hold|land|return`` and what Ctrl-C in ``vantage fly`` says."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mission.scenes import load_scene
from planner.scene import scene_from_dict
from vehicle.link import VehicleLink
from vehicle.signing import load_key, write_key
from vehicle.sim import DEFAULT_PARAMS, PX4_MODES
from vehicle.testing import MavlinkGround, SimProcess, running_sim, sim_pair_urls

ROOT = Path(__file__).resolve().parents[2]
SPEEDUP = 8.0


def small_scene():
    return scene_from_dict({"format": "vantage.scene/1", "resolution": 0.5,
                            "occupancy": ["......", "......", "......"], "start": [0, 0],
                            "tether": {"max_length": 10.0}})


def run(coro, timeout: float = 60.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


def read_all_params(g: MavlinkGround, timeout: float = 10.0) -> dict:
    """PARAM_REQUEST_LIST, then every PARAM_VALUE until all ``param_count`` arrived."""
    g.conn.mav.param_request_list_send(1, 1)
    got, deadline = {}, time.monotonic() + timeout
    while time.monotonic() < deadline:
        p = g.recv("PARAM_VALUE", 0.5)
        if p is not None:
            got[p.param_index] = p
            if len(got) == p.param_count:
                break
    return got


def wait_until(condition, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return False


# -- fast: defaults and key files ----------------------------------------------------------


def test_default_urls_are_px4_sitl_ports_on_loopback():
    from vantage.cli import build_parser
    from vehicle.sim.cli import sim_urls

    parser = build_parser()
    assert sim_urls(parser.parse_args(["sim", "demo-2d"])) == ["udpout://127.0.0.1:14540", "udpout://127.0.0.1:14550"]
    assert parser.parse_args(["fly", "demo-2d"]).url == "udpin://127.0.0.1:14540"
    assert parser.parse_args(["vehicle", "land"]).url == "udpin://127.0.0.1:14540"
    two = parser.parse_args(["sim", "demo-2d", "--url", "udpin://127.0.0.1:1", "--url", "udpout://127.0.0.1:2"])
    assert sim_urls(two) == ["udpin://127.0.0.1:1", "udpout://127.0.0.1:2"]


def test_key_file_round_trip_private_and_bad_files_exit_2(tmp_path, capsys):
    from vantage.cli import main

    path = tmp_path / "key"
    key = write_key(str(path))
    assert load_key(str(path)) == key and len(key) == 32
    assert (path.stat().st_mode & 0o777) == 0o600
    (tmp_path / "bad").write_text("not hex\n")
    assert main(["fly", "demo-2d", "--signing-key", str(tmp_path / "bad")]) == 2
    assert main(["vehicle", "keygen", str(path)]) == 2  # an existing key is kept
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "64 hex digits" in err[0] and "exists" in err[1]
    assert load_key(str(path)) == key


def test_a_forged_packet_with_a_future_timestamp_does_not_block_the_genuine_stream():
    """pymavlink's own check would record the forged timestamp before rejecting the
    signature; ours checks the signature first."""
    import secrets

    from vehicle._mavlink import mav, setup_signing

    class Wire:
        def __init__(self):
            self.data = b""

        def write(self, b):
            self.data += bytes(b)

    def sender(key, timestamp_ahead=0):
        wire = Wire()
        m = mav.MAVLink(wire, srcSystem=245, srcComponent=190)
        setup_signing(m, key, link_id=7)
        m.signing.timestamp += timestamp_ahead
        return m, wire

    def received(wire):
        types = [msg.get_type() for msg in vehicle.parse_buffer(wire.data) or []]
        wire.data = b""
        return types

    key = secrets.token_bytes(32)
    vehicle = mav.MAVLink(None)
    vehicle.robust_parsing = True
    setup_signing(vehicle, key)
    genuine, gw = sender(key)
    forger, fw = sender(secrets.token_bytes(32), timestamp_ahead=10**9)  # wrong key, 3 h ahead
    unsigned_wire = Wire()
    unsigned = mav.MAVLink(unsigned_wire, srcSystem=245, srcComponent=190)
    for m in (genuine, forger, unsigned, genuine):
        m.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
        received_now = received(gw) + received(fw) + received(unsigned_wire)
        assert received_now == (["HEARTBEAT"] if m is genuine else ["BAD_DATA"])
    genuine.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
    packet = gw.data
    assert received(gw) == ["HEARTBEAT"]
    gw.data = packet
    assert received(gw) == ["BAD_DATA"]  # the same packet again is a replay


# -- slow: real MAVLink -----------------------------------------------------------------------


@pytest.mark.slow
def test_fly_with_two_urls_while_a_ground_station_on_the_second_watches(capsys):
    """`vantage fly` on the first link flies the demo plan to the end; a pymavlink ground
    station on the second sees heartbeats, reads every parameter and gets its own
    command acknowledged, and none of the flight's acknowledgements."""
    from vantage.cli import main

    fly_vehicle, fly_ground = sim_pair_urls()
    gcs_vehicle, gcs_ground = sim_pair_urls()
    seen: dict = {}

    def ground_station(g: MavlinkGround, done: threading.Event) -> None:
        g.wait_vehicle(15)
        seen["params"] = read_all_params(g)
        ack = g.command(g.mav.MAV_CMD_REQUEST_MESSAGE, g.mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, timeout=5)
        seen["ack"] = ack.result if ack is not None else None
        beats, acks = 0, []
        while not done.is_set():  # until the flight ends: count heartbeats, keep every ack
            g.heartbeat()
            msg = g.recv("HEARTBEAT", 0.3)
            beats += msg is not None
            while (a := g.recv("COMMAND_ACK", 0.0)) is not None:
                acks.append(a.command)
        seen["beats"], seen["acks"] = beats, acks

    scene = load_scene("demo-2d")
    with MavlinkGround(gcs_ground, system_id=200) as g, \
            SimProcess(scene, fly_vehicle, ["--url", gcs_vehicle, "--speedup", str(SPEEDUP)]) as proc:
        done = threading.Event()
        watcher = threading.Thread(target=ground_station, args=(g, done), daemon=True)
        watcher.start()
        try:
            code = main(["fly", "demo-2d", "--url", fly_ground, "--hold", "0.2", "--speed", "2"])
        finally:
            done.set()
            watcher.join(20)
        status = proc.status()
    out = capsys.readouterr().out
    assert code == 0, out
    assert "landed and disarmed; no collision" in out and not status["armed"]
    assert sorted(seen["params"]) == list(range(len(DEFAULT_PARAMS)))
    assert {p.param_id for p in seen["params"].values()} == set(DEFAULT_PARAMS)
    assert seen["ack"] == 0  # MAV_RESULT_ACCEPTED, on its own link
    assert seen["beats"] >= 3
    flight_commands = {400, 22, 176, 21}  # arm, takeoff, set mode, land: answered to `fly` only
    assert not flight_commands & set(seen["acks"]), seen["acks"]


@pytest.mark.slow
def test_gcs_sysid_lets_mavsdk_fly_and_denies_another_ground_station(capsys):
    """With gcs_sysid 245, MAVSDK (245) arms and takes off; a ground station with system
    id 200 on the second link reads parameters but its arm, take-off, mode change,
    parameter change and mission upload are refused, and it is told so.
    Then `vantage vehicle hold` and `land` finish the flight from the shell."""
    from vantage.cli import main

    link_vehicle, link_ground = sim_pair_urls(vehicle_listens=True)
    other_vehicle, other_ground = sim_pair_urls()
    with MavlinkGround(other_ground, system_id=200) as g, \
            running_sim(small_scene(), [link_vehicle, other_vehicle], speedup=SPEEDUP, gcs_sysid=245) as (sim, _):
        m = g.mav
        g.wait_vehicle(10)
        ack = g.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack is not None and ack.result == m.MAV_RESULT_DENIED
        text = g.recv("STATUSTEXT", 3, lambda s: "200" in s.text)
        assert text is not None and "245" in text.text
        assert not sim.state().armed
        assert len(read_all_params(g)) == len(DEFAULT_PARAMS)  # reading is allowed

        async def mavsdk_takes_off():
            async with VehicleLink() as link:
                await link.connect(link_ground, timeout=10)
                await link.wait_ready(10)
                await link.arm()
                await link.takeoff(1.0)

        run(mavsdk_takes_off())
        assert sim.state().armed and sim.state().in_air
        for command, params in [(m.MAV_CMD_NAV_TAKEOFF, [0, 0, 0, float("nan"), float("nan"), float("nan"), 490.0]),
                                (m.MAV_CMD_NAV_LAND, []),
                                (m.MAV_CMD_DO_SET_MODE, [1, (PX4_MODES["land"] >> 16) & 0xFF,
                                                         (PX4_MODES["land"] >> 24) & 0xFF]),
                                (m.MAV_CMD_COMPONENT_ARM_DISARM, [0, 21196])]:  # forced disarm in the air
            ack = g.command(command, *params)
            assert ack is not None and ack.result == m.MAV_RESULT_DENIED, command
        g.conn.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", 9.0, m.MAV_PARAM_TYPE_REAL32)
        g.conn.mav.mission_count_send(1, 1, 3, 0)
        assert g.recv("MISSION_ACK", 3).type == m.MAV_MISSION_DENIED
        for _ in range(10):
            g.setpoint(3.0, 3.0, -3.0)
        # refused in arrival order: once a setpoint is counted, the PARAM_SET before it was handled
        assert wait_until(lambda: sim.refused >= 8, 5), sim.refused
        state = sim.state()
        assert state.armed and state.in_air and state.mode == "hold"
        assert sim.params["MPC_XY_VEL_MAX"] == DEFAULT_PARAMS["MPC_XY_VEL_MAX"]

        assert main(["vehicle", "hold", "--url", link_ground]) == 0
        assert main(["vehicle", "land", "--url", link_ground]) == 0
        state = sim.state()
        assert not state.armed and not state.in_air
        assert main(["vehicle", "land", "--url", link_ground]) == 0  # already down: nothing to do
    out = capsys.readouterr().out
    assert "holding: armed, in the air" in out
    assert "landed; disarmed" in out and "on the ground and disarmed" in out


@pytest.mark.slow
def test_signed_link_flies_and_unsigned_packets_are_dropped(tmp_path):
    """The vehicle and MAVSDK share a key: MAVSDK's packets go out signed through the
    relay and it flies; an unsigned ground station claiming MAVSDK's system id is
    ignored; `vantage vehicle land` with the key lands."""
    from vantage.cli import main

    path = tmp_path / "key"
    key = write_key(str(path))
    vehicle_url, ground_url = sim_pair_urls(vehicle_listens=True)
    with running_sim(small_scene(), vehicle_url, speedup=SPEEDUP, signing_key=key) as (sim, _):

        async def signed_takeoff():
            async with VehicleLink(signing_key=key) as link:
                await link.connect(ground_url, timeout=10)
                await link.wait_ready(10)
                await link.arm()
                await link.takeoff(1.0)
                return link._relay.forwarded, link._relay.received

        forwarded, received = run(signed_takeoff())
        assert forwarded > 5 and received > 20
        assert sim.state().in_air and sim._port.packets_unsigned == 0
        forger = MavlinkGround(ground_url, system_id=245)
        try:
            forger.heartbeat()
            assert forger.command(forger.mav.MAV_CMD_NAV_LAND, timeout=1.5) is None
        finally:
            forger.close()
        assert wait_until(lambda: sim._port.packets_unsigned >= 2, 3)
        assert sim.state().in_air and sim.state().mode == "hold"
        assert main(["vehicle", "land", "--url", ground_url, "--signing-key", str(path)]) == 0
        assert not sim.state().armed and not sim.state().in_air


@pytest.mark.slow
def test_ctrl_c_in_fly_says_what_state_the_vehicle_is_in_and_how_to_land_it():
    vehicle_url, ground_url = sim_pair_urls()
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with running_sim(load_scene("demo-2d"), vehicle_url, speedup=SPEEDUP) as (sim, _):
        proc = subprocess.Popen([sys.executable, "-m", "vantage", "fly", "demo-2d", "--url", ground_url,
                                 "--speed", "0.3"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=env, cwd=ROOT)
        try:
            for line in proc.stdout:
                if line.startswith("waypoint 2/"):
                    break
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        state = sim.state()
    assert proc.returncode == 130, err
    said = [line for line in err.splitlines() if "interrupted" in line]
    assert len(said) == 1, err  # one line: what the vehicle is left doing (no second "interrupted")
    assert "left ARMED, in the air, in mode hold" in said[0]
    assert f"vantage vehicle land --url {ground_url}" in said[0]
    assert state.armed and state.in_air and state.mode == "hold"
