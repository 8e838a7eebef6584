"""The simulator's behaviour on the wire, seen by a bare pymavlink ground station over
loopback UDP: commands and their ACKs, parameters, modes, faults and the .tlog."""

from __future__ import annotations

import threading
import time

import pytest

from planner.scene import scene_from_dict
from vehicle.sim import PX4_MODES, SimVehicle, parse_fault
from vehicle.testing import MavlinkGround, StateSampler, sim_pair_urls

#: Real MAVLink, Zenoh or processes: `pytest -m "not slow"` leaves these out.
pytestmark = pytest.mark.slow

PREARM = 0x10000000


@pytest.fixture(autouse=True)
def no_simulator_left_running():
    """Every test stops the simulator threads it starts."""
    yield
    alive = [t.name for t in threading.enumerate() if t.name.startswith("sim-vehicle")]
    assert alive == []


def scene(max_length: float = 10.0):
    return scene_from_dict({"format": "vantage.scene/1", "resolution": 0.5,
                            "occupancy": ["......", "......", "......"], "start": [0, 0],
                            "tether": {"max_length": max_length}})


class Pair:
    """A simulator thread and a ground station on a fresh port, both closed on exit."""

    def __init__(self, world=None, **options):
        vehicle_url, ground_url = sim_pair_urls()
        self.ground = MavlinkGround(ground_url)
        self.sim = SimVehicle(world or scene(), vehicle_url, **options)

    def __enter__(self):
        try:
            self.sim.start()
            self.ground.wait_vehicle()
        except BaseException:
            self.__exit__()
            raise
        return self.sim, self.ground

    def __exit__(self, *exc):
        self.sim.stop()
        self.ground.close()


#: The simulator's true position and tether length, sampled in a thread.
Sampler = StateSampler


def airborne(g: MavlinkGround, altitude: float = 1.0) -> None:
    m = g.mav
    assert g.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m.MAV_RESULT_ACCEPTED
    assert g.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"),
                     488.0 + altitude).result == m.MAV_RESULT_ACCEPTED
    assert g.recv("LOCAL_POSITION_NED", 10, lambda p: p.z < -altitude + 0.05) is not None


def test_heartbeat_version_and_acks():
    with Pair() as (sim, g):
        m = g.mav
        hb = g.recv("HEARTBEAT")
        assert (hb.type, hb.autopilot) == (m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4)
        assert hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hb.custom_mode == PX4_MODES["hold"] == 50593792
        ack = g.command(m.MAV_CMD_REQUEST_MESSAGE, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert ack.result == m.MAV_RESULT_ACCEPTED
        version = g.recv("AUTOPILOT_VERSION")
        assert version.capabilities & m.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert g.command(31999).result == m.MAV_RESULT_UNSUPPORTED
        assert g.command(m.MAV_CMD_NAV_TAKEOFF).result == m.MAV_RESULT_DENIED  # disarmed
        assert g.recv("STATUSTEXT", 10, lambda s: "disarmed" in s.text) is not None


def test_px4_mode_encoding():
    assert PX4_MODES == {"takeoff": 33816576, "hold": 50593792, "mission": 67371008,
                         "return": 84148224, "land": 100925440, "offboard": 393216}


def all_params(g: MavlinkGround, timeout: float = 10.0) -> dict:
    """PARAM_VALUE by index until every one of ``param_count`` has arrived (or the
    deadline): a condition, not a window that must happen to be long enough."""
    deadline = time.monotonic() + timeout
    got = {}
    while (left := deadline - time.monotonic()) > 0:
        p = g.recv("PARAM_VALUE", left)
        if p is None:
            break
        got[p.param_index] = p
        if len(got) == p.param_count:
            break
    return got


def test_parameters_list_and_set():
    with Pair() as (sim, g):
        # Forget old traffic BEFORE asking: the simulator thread can answer all its
        # parameters before this thread runs again, and draining after the request
        # threw those answers away (the old flake: 1 run in 10, no PARAM_VALUE at all).
        g.drain()
        g.conn.mav.param_request_list_send(1, 1)
        params = all_params(g)
        assert sorted(params) == list(range(len(sim.params)))
        assert all(p.param_count == len(sim.params) for p in params.values())
        names = {p.param_id for p in params.values()}
        assert {"MIS_TAKEOFF_ALT", "MPC_XY_VEL_MAX", "COM_OF_LOSS_T", "COM_DISARM_LAND"} <= names
        g.conn.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 3.25, g.mav.MAV_PARAM_TYPE_REAL32)
        echo = g.recv("PARAM_VALUE", 10, lambda p: p.param_id == "MIS_TAKEOFF_ALT")
        assert echo.param_value == pytest.approx(3.25)
        assert sim.params["MIS_TAKEOFF_ALT"] == pytest.approx(3.25)


def test_offboard_needs_setpoints_and_times_out_to_hold():
    with Pair(speedup=5.0) as (sim, g):
        m = g.mav
        airborne(g)
        assert g.set_mode(PX4_MODES["offboard"]).result == m.MAV_RESULT_DENIED  # no setpoints yet
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            g.setpoint(0.5, 0.5, -1.0)
            time.sleep(0.05)
        assert g.set_mode(PX4_MODES["offboard"]).result == m.MAV_RESULT_ACCEPTED
        g.drain()  # no more setpoints from here on
        hb = g.recv("HEARTBEAT", 10, lambda h: h.custom_mode == PX4_MODES["hold"])
        assert hb is not None  # the failsafe's hold (after COM_OF_LOSS_T without a setpoint)
        assert g.recv("STATUSTEXT", 10, lambda s: "offboard" in s.text.lower()) is not None


def test_refuse_arm_fault_on_the_wire():
    with Pair(faults=["refuse-arm"]) as (sim, g):
        m = g.mav
        status = g.recv("SYS_STATUS")
        assert status.onboard_control_sensors_present & PREARM
        assert not status.onboard_control_sensors_health & PREARM
        assert g.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m.MAV_RESULT_DENIED
        assert g.recv("STATUSTEXT", 10, lambda s: s.text.startswith("Arming denied")) is not None
        sim.clear("refuse-arm")
        assert g.recv("SYS_STATUS", 10, lambda s: s.onboard_control_sensors_health & PREARM) is not None
        assert g.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m.MAV_RESULT_ACCEPTED


def test_position_loss_stops_position_messages_and_lands():
    with Pair(speedup=5.0) as (sim, g):
        m = g.mav
        airborne(g)
        sim.inject("position-loss")
        # the fault is on once the vehicle says so; what it sent before is dropped
        assert g.recv("GPS_RAW_INT", 5, lambda r: r.fix_type == m.GPS_FIX_TYPE_NO_FIX) is not None
        assert g.collect("LOCAL_POSITION_NED", 0.5) == []  # absence: a window is the test
        assert g.recv("GPS_RAW_INT", 10).fix_type == m.GPS_FIX_TYPE_NO_FIX
        assert g.recv("HEARTBEAT", 10, lambda h: h.custom_mode == PX4_MODES["land"]) is not None
        assert g.set_mode(PX4_MODES["hold"]).result == m.MAV_RESULT_DENIED
        sim.clear("position-loss")
        assert g.recv("LOCAL_POSITION_NED", 10) is not None


def test_low_battery_warns_and_critical_battery_returns():
    with Pair(speedup=5.0) as (sim, g):
        m = g.mav
        airborne(g)
        sim.inject("low-battery=12")
        b = g.recv("BATTERY_STATUS", 10, lambda b: b.battery_remaining == 12)
        assert b is not None and b.charge_state == m.MAV_BATTERY_CHARGE_STATE_LOW
        assert g.recv("STATUSTEXT", 10, lambda s: "Low battery" in s.text) is not None
        sim.inject("low-battery=5")
        assert g.recv("HEARTBEAT", 10, lambda h: h.custom_mode in (PX4_MODES["return"], PX4_MODES["land"]))


@pytest.mark.parametrize("spec, percent", [("low-battery", 12), ("low-battery=18", 18), ("low-battery=3", 3)])
def test_low_battery_fault_is_the_percentage_in_sys_status_and_battery_status(spec, percent):
    # what the service reads: SYS_STATUS and BATTERY_STATUS battery_remaining, percent
    with Pair() as (sim, g):
        m = g.mav
        full = g.recv("SYS_STATUS", 10)
        assert full.battery_remaining == 100
        sim.inject(spec)
        status = g.recv("SYS_STATUS", 5, lambda s: s.battery_remaining != 100)
        assert status.battery_remaining == percent
        battery = g.recv("BATTERY_STATUS", 5, lambda b: b.battery_remaining == percent)
        assert battery is not None
        low, critical = sim.params["BAT_LOW_THR"] * 100, sim.params["BAT_CRIT_THR"] * 100
        expected = (m.MAV_BATTERY_CHARGE_STATE_CRITICAL if percent < critical else
                    m.MAV_BATTERY_CHARGE_STATE_LOW if percent < low else m.MAV_BATTERY_CHARGE_STATE_OK)
        assert battery.charge_state == expected
        assert status.voltage_battery < full.voltage_battery
        assert sim.state().battery == pytest.approx(percent / 100)
        if percent < critical:  # too low to take off
            assert g.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m.MAV_RESULT_DENIED
        sim.clear("low-battery")
        assert g.recv("SYS_STATUS", 5, lambda s: s.battery_remaining == 100) is not None


def test_link_drop_silences_both_directions_then_recovers():
    with Pair() as (sim, g):
        m = g.mav
        sim.inject("link-drop=3.0")
        deadline = time.monotonic() + 5
        while "link-drop" not in sim.state().faults and time.monotonic() < deadline:
            time.sleep(0.01)
        assert "link-drop" in sim.state().faults
        assert g.collect("ATTITUDE", 0.5) == []  # absence: a window is the test
        assert g.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=0.3) is None
        assert "link-drop" in sim.state().faults  # so the command was sent during the drop
        assert g.recv("ATTITUDE", 10) is not None  # the link comes back by itself
        assert not sim.state().armed  # the command sent during the drop never arrived


def test_packet_loss_drops_about_the_given_share():
    with Pair(faults=["packet-loss=30"], seed=7) as (sim, g):
        g.drain()
        sent0, lost0 = sim.packets_sent, sim.packets_lost
        got = 0
        # a sample of a fixed size (about 3 s of traffic when idle), however slow the machine
        started = time.monotonic()
        while sim.packets_sent + sim.packets_lost - sent0 - lost0 < 200 and time.monotonic() < started + 30:
            got += g.recv("ATTITUDE", 0.1) is not None
        elapsed = time.monotonic() - started
        sent, lost = sim.packets_sent - sent0, sim.packets_lost - lost0
    assert sent + lost >= 200  # about 70 a second when the machine is idle
    assert 0.15 < lost / (sent + lost) < 0.45
    # ATTITUDE goes out at most every 0.1 s: of at most 10 * elapsed + 1, about 70 % arrive
    assert 2 <= got <= 0.9 * (10 * elapsed + 1)


def test_fault_specs():
    assert parse_fault("link-drop=3@10").delay == 10
    assert parse_fault("low-battery").value is None
    for bad in ("link-drop", "packet-loss=200", "warp-drive", "low-battery=x", "low-battery=101"):
        with pytest.raises(ValueError):
            parse_fault(bad)


def test_tlog_records_both_directions_for_replay(tmp_path):
    from pymavlink import mavutil  # only to read the log back, as a replay tool does

    path = tmp_path / "flight.tlog"
    with Pair(tlog=str(path)) as (sim, g):
        # the ACK is logged before it is sent, the request when it arrived: both are in
        ack = g.command(g.mav.MAV_CMD_REQUEST_MESSAGE, g.mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert ack is not None
    log = mavutil.mavlink_connection(str(path), dialect="common")
    kinds = set()
    while (msg := log.recv_match()) is not None:
        kinds.add((msg.get_type(), msg.get_srcSystem()))
    log.close()
    assert ("HEARTBEAT", 1) in kinds and ("COMMAND_ACK", 1) in kinds
    assert ("COMMAND_LONG", 245) in kinds  # what the ground station sent


# -- disarming after a landing, as PX4's land detector does -------------------------------

ARMED = 128  # MAV_MODE_FLAG_SAFETY_ARMED


def until(g: MavlinkGround, kind: str, condition, timeout: float, setpoint=None):
    """The first ``kind`` message meeting ``condition`` within ``timeout`` s, streaming
    ``setpoint`` (north, east, down) at 20 Hz meanwhile when given; ``None`` if none."""
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        if setpoint is not None:
            g.setpoint(*setpoint)
        msg = g.recv(kind, min(left, 0.05), condition)
        if msg is not None:
            return msg
    return None


def offboard_to(g: MavlinkGround, north: float, east: float, down: float) -> None:
    """Fly to a point in offboard mode (streaming setpoints until it is there)."""
    for _ in range(6):
        g.setpoint(north, east, down)
        time.sleep(0.05)
    assert g.set_mode(PX4_MODES["offboard"]).result == g.mav.MAV_RESULT_ACCEPTED
    near = lambda p: abs(p.x - north) + abs(p.y - east) + abs(p.z - down) < 0.1  # noqa: E731
    assert until(g, "LOCAL_POSITION_NED", near, 20, (north, east, down)) is not None


def land_command(sim, g):
    assert g.command(g.mav.MAV_CMD_NAV_LAND).result == g.mav.MAV_RESULT_ACCEPTED


def return_command(sim, g):
    offboard_to(g, 1.0, 0.5, -1.0)
    assert g.command(g.mav.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == g.mav.MAV_RESULT_ACCEPTED


def offboard_flight_ending_on_the_ground(sim, g):
    offboard_to(g, 0.5, 0.5, -1.0)
    return (0.5, 0.5, 0.0)  # the ground station keeps streaming this setpoint


def hold_after_touchdown(sim, g):
    land_command(sim, g)
    on_ground = lambda s: s.landed_state == g.mav.MAV_LANDED_STATE_ON_GROUND  # noqa: E731
    assert g.recv("EXTENDED_SYS_STATE", 20, on_ground) is not None
    assert g.set_mode(PX4_MODES["hold"]).result == g.mav.MAV_RESULT_ACCEPTED


def return_after_touchdown(sim, g):
    offboard_to(g, 1.0, 0.5, -1.0)  # away from home, where a return would have to fly
    hold_after_touchdown(sim, g)
    assert g.command(g.mav.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == g.mav.MAV_RESULT_ACCEPTED


def critical_battery_failsafe(sim, g):
    sim.inject("low-battery=5")


def position_loss_failsafe(sim, g):
    sim.inject("position-loss")


@pytest.mark.parametrize("sequence", [land_command, return_command, offboard_flight_ending_on_the_ground,
                                      hold_after_touchdown, return_after_touchdown,
                                      critical_battery_failsafe, position_loss_failsafe],
                         ids=lambda f: f.__name__)
def test_the_vehicle_disarms_after_every_landing(sequence):
    with Pair(speedup=5.0) as (sim, g):
        m = g.mav
        airborne(g)
        g.drain()  # forget the heartbeats from before arming
        setpoint = sequence(sim, g)
        on_ground = lambda s: s.landed_state == m.MAV_LANDED_STATE_ON_GROUND  # noqa: E731
        assert until(g, "EXTENDED_SYS_STATE", on_ground, 30, setpoint) is not None
        touchdown = time.monotonic()
        # COM_DISARM_LAND is 2 s: 0.4 wall s at speed-up 5
        hb = until(g, "HEARTBEAT", lambda h: not h.base_mode & ARMED, 5, setpoint)
        assert hb is not None, f"still armed {time.monotonic() - touchdown:.1f} s after touchdown"
        g.drain()
        assert not g.recv("HEARTBEAT", 10).base_mode & ARMED
        assert g.recv("EXTENDED_SYS_STATE", 10).landed_state == m.MAV_LANDED_STATE_ON_GROUND
        s = sim.state()
        assert not s.armed and not s.in_air and s.position_enu[2] == pytest.approx(0.0, abs=1e-6)


def test_return_on_the_ground_does_not_take_off_again():
    # COM_DISARM_LAND 5 s (1 wall s here) leaves time to see a climb if there were one
    with Pair(speedup=5.0, params={"COM_DISARM_LAND": 5.0}) as (sim, g), Sampler(sim) as track:
        airborne(g)
        g.drain()
        offboard_to(g, 1.0, 0.5, -1.0)  # away from home, where a return would have to fly
        hold_after_touchdown(sim, g)
        mark = len(track.states)
        assert g.command(g.mav.MAV_CMD_NAV_RETURN_TO_LAUNCH).result == g.mav.MAV_RESULT_ACCEPTED
        assert until(g, "HEARTBEAT", lambda h: not h.base_mode & ARMED, 10) is not None
        after = track.states[mark:]
    assert after and all(not s.in_air and s.position_enu[2] == 0.0 for s in after)
    assert after[-1].position_enu[:2] == pytest.approx((0.5, 1.0), abs=0.1)  # where it landed


def test_com_disarm_land_zero_keeps_the_vehicle_armed_after_landing():
    with Pair(speedup=5.0, params={"COM_DISARM_LAND": 0.0}) as (sim, g):
        airborne(g)
        land_command(sim, g)
        on_ground = lambda s: s.landed_state == g.mav.MAV_LANDED_STATE_ON_GROUND  # noqa: E731
        assert g.recv("EXTENDED_SYS_STATE", 20, on_ground) is not None
        g.drain()
        # absence: 1 wall s is 5 simulated s, 2.5 times the default delay
        assert all(h.base_mode & ARMED for h in g.collect("HEARTBEAT", 1.0))
        assert sim.state().armed and not sim.state().in_air


# -- the tether is 3-D: its length includes the height ------------------------------------


def tether_reports(g: MavlinkGround, name: str) -> list[float]:
    return [m.value for m in g._backlog if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == name]


def test_a_takeoff_far_above_the_tether_stops_at_its_length():
    # altitude 150 typed for 1.5 m, on a 6 m tether: the tether stops the climb at 6 m
    with Pair(scene(max_length=6.0), speedup=5.0) as (sim, g), Sampler(sim) as track:
        m = g.mav
        assert g.command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == m.MAV_RESULT_ACCEPTED
        g.drain()
        assert g.command(m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"),
                         488.0 + 150).result == m.MAV_RESULT_ACCEPTED
        limit = g.recv("NAMED_VALUE_FLOAT", 30, lambda v: v.name == "TETH_LIM" and v.value == 1)
        assert limit is not None
        assert g.recv("STATUSTEXT", 5, lambda t: "Tether at maximum length" in t.text) is not None
        # keep pushing up for 5 simulated s: the vehicle stays where the tether holds it
        until(g, "LOCAL_POSITION_NED", lambda p: False, 1.0)
        heights = [-p.z for p in g._backlog if p.get_type() == "LOCAL_POSITION_NED"]
        lengths = tether_reports(g, "TETH_LEN")
        s = sim.state()
    assert s.tether_at_limit and s.mode == "takeoff"  # it never gets to 150 m
    assert s.position_enu[2] == pytest.approx(6.0, abs=0.01)
    assert max(heights) <= 6.0 + 1e-3 and max(heights) > 5.9
    assert max(lengths) <= 6.0 + 1e-3 and lengths[-1] == pytest.approx(6.0, abs=0.01)
    assert max(t.position_enu[2] for t in track.states) <= 6.0 + 1e-9
    assert max(t.tether_length for t in track.states) <= 6.0 + 1e-9


def test_the_tether_length_includes_the_height_and_limits_the_reach():
    # 1.5 m up on a 2 m tether, the reach north is sqrt(2^2 - 1.5^2) = 1.32 m
    reach = (2.0**2 - 1.5**2) ** 0.5
    with Pair(scene(max_length=2.0), speedup=5.0) as (sim, g), Sampler(sim) as track:
        airborne(g, 1.5)
        g.drain()
        here = sim.state()
        assert here.tether_length == pytest.approx(abs(here.position_enu[2]), abs=0.01)  # straight up
        for _ in range(6):
            g.setpoint(2.5, 0.0, -1.5)  # 2.5 m north: beyond the reach at this height
            time.sleep(0.05)
        assert g.set_mode(PX4_MODES["offboard"]).result == g.mav.MAV_RESULT_ACCEPTED
        limit = until(g, "NAMED_VALUE_FLOAT", lambda v: v.name == "TETH_LIM" and v.value == 1, 30,
                      (2.5, 0.0, -1.5))
        assert limit is not None
        until(g, "LOCAL_POSITION_NED", lambda p: False, 1.0, (2.5, 0.0, -1.5))  # keep pulling
        lengths = tether_reports(g, "TETH_LEN")
        s = sim.state()
    x, y, z = s.position_enu
    assert s.tether_at_limit and s.collisions == ()
    assert y == pytest.approx(reach, abs=0.05) and z == pytest.approx(1.5, abs=0.05)
    assert s.tether_length == pytest.approx(2.0, abs=0.005)
    # recomputed here from the anchor at home (0, 0, 0)
    assert (x**2 + y**2 + z**2) ** 0.5 == pytest.approx(2.0, abs=0.005)
    assert max(lengths) <= 2.0 + 1e-3
    assert max(sum(v * v for v in t.position_enu) ** 0.5 for t in track.states) <= 2.0 + 1e-9
