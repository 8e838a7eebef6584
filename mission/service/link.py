"""The vehicle link as the service holds it: connecting (retrying until the vehicle
answers), waiting until its telemetry is settled, its events into the journal, and what
the telemetry says of the vehicle (alive, in the air)."""

from __future__ import annotations

import asyncio
import time

from planner.errors import VantageError

#: Seconds to wait after connecting for the vehicle's telemetry to be complete (two
#: heartbeats at PX4's 1 Hz, with a margin).
_SETTLE_S = 3.0
#: Metres above home from which a vehicle counts as possibly in the air, whatever its
#: in-air flag says.
_AIRBORNE_HEIGHT = 0.1


def _above_home(t) -> bool:
    """Higher than its home by the vehicle's own local position (map or no map)."""
    p = t.position_ned
    return p is not None and -p[2] > _AIRBORNE_HEIGHT


def returned_to(flown: list, track: list, point) -> None:
    """The vehicle, on its way back along ``flown``, reached ``point``: the tether's record
    (``track``, every point flown in order) gets it, and the way home still to fly is the
    flown path up to it (a return cut short and a new leg from there must not go back out
    to the old viewpoint first)."""
    track.append(point)
    while flown and flown[-1] != point:
        flown.pop()


async def _wait_until(condition, timeout: float, every: float = 0.05) -> bool:
    """Look at ``condition()`` every ``every`` seconds until it holds (True) or ``timeout``
    seconds have passed (False)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() >= deadline:
            return False
        await asyncio.sleep(every)
    return True


class LinkMixin:
    """The service's vehicle link (part of :class:`~mission.service.MissionService`)."""

    async def _connect_link(self) -> None:
        """Connect to the vehicle (retrying until it answers), wait until its telemetry says
        what the vehicle is doing, and only then hand the link to the rest of the service.

        Right after :meth:`VehicleLink.connect` returns, only the position is known: armed
        and the flight mode come with the next HEARTBEAT (1 Hz), in-air with the next
        EXTENDED_SYS_STATE, and until then the snapshot shows their defaults (disarmed, on
        the ground, mode ``unknown``). Acting on those read an airborne vehicle as landed
        after a restart (no hold commanded) and refused the first flight ("take off
        first"), so nothing reads ``self.link`` before :meth:`_settle` returns.
        """
        if self.link is not None or self._connecting:
            return
        self._connecting = True
        try:
            link = await self._open_link()
            try:
                await self._settle(link)
            except BaseException:
                # Stopping while it settles: close it here, or MAVSDK is destroyed later
                # by the garbage collector on an arbitrary thread and aborts the process.
                await link.close()
                raise
            self.link = link
        finally:
            self._connecting = False
        t = link.telemetry
        self._record("vehicle_connected", {"url": self.config.vehicle.url,
                                           "home_enu": list(self.home_enu) if self.home_enu else None,
                                           "in_air": t.in_air, "armed": t.armed, "mode": t.mode,
                                           "may_be_airborne": self._may_be_airborne()})
        self._update_home()  # the vehicle may say where it is (GPS), or contradict a home
        if self._resuming:
            self._resume_with_vehicle()

    def _resume_with_vehicle(self) -> None:
        """Restarted, and the vehicle now heard: hold if it may be in the air, else idle;
        then plan from where it is."""
        self._resuming = False
        if self._may_be_airborne():
            if self.machine.state != "holding":
                self.machine.move("holding", "resumed after a restart: the vehicle is in the air")
            self._tasks.append(asyncio.create_task(self._ensure_hold(), name="hold"))
        elif self.machine.state == "holding":
            self.machine.move("idle", "resumed after a restart: the vehicle is on the ground")
        if self.scene.map_fields is not None and (self.scene.poi is not None or self.scene.rewards is not None):
            self.request_plan("resumed after a restart")

    async def _open_link(self):
        """A connected link; retries with a growing pause, journaling the first failure
        and the recovery (an absent vehicle must not flood the journal)."""
        pause, failed = 1.0, False
        while True:
            if self._link_factory is not None:
                link = self._link_factory(self.home_enu)
            else:
                from vehicle.link import VehicleLink
                from vehicle.signing import load_key

                key = load_key(self.config.vehicle.signing_key) if self.config.vehicle.signing_key else None
                link = VehicleLink(home_enu=self.home_enu, on_event=self._on_vehicle_event, signing_key=key,
                                   link_timeout=self.config.vehicle.link_timeout)
            try:
                await link.connect(self.config.vehicle.url, timeout=self.config.vehicle.connect_timeout)
                return link
            except BaseException as e:
                await link.close()  # also when cancelled: never leave MAVSDK to the GC
                if not isinstance(e, VantageError):
                    raise
                if not failed:
                    self._record("vehicle_error", {"step": "connect", "error": str(e),
                                                   "retry": "every few seconds until the vehicle answers"})
                failed = True
            await asyncio.sleep(pause)
            pause = min(2 * pause, 15.0)

    async def _settle(self, link) -> None:
        """Wait (a few seconds at most) until the link's snapshot describes the vehicle:
        a heartbeat arrived (mode known, so armed too) and, if the altitude says it is
        off the ground, the vehicle confirms being armed and in the air."""
        def described() -> bool:
            t = link.telemetry
            # the GPS's word (GPS_RAW_INT: the fix and its accuracy; GLOBAL_POSITION_INT: where)
            # comes in messages of its own: a home that a fix may contradict waits for it (a
            # vehicle without a GPS waits out the settle time once, at connection)
            has_fix = t.gps_fix is not None and t.gps_fix >= 3
            gps_said = t.gps_fix is not None and (not has_fix or (t.global_position is not None
                                                                  and t.gps_uncertainty is not None))
            return t.mode != "unknown" and (not _above_home(t) or (t.in_air and t.armed)) and gps_said

        if await _wait_until(described, min(self.config.vehicle.connect_timeout, _SETTLE_S)):
            return
        t = link.telemetry
        if t.mode != "unknown" and (not _above_home(t) or (t.in_air and t.armed)):
            return  # all but a valid GPS position, which may never come (indoors)
        self._record("vehicle_error", {"step": "telemetry", "error": (
            f"incomplete after {_SETTLE_S:g} s: mode {t.mode}, armed {t.armed}, in air {t.in_air}")})

    def _on_vehicle_event(self, event) -> None:
        from vehicle.link import LinkDown, LinkUp, ModeChange, Progress, StatusMessage

        if isinstance(event, Progress):
            point = tuple(event.position_enu)
            if self.machine.state == "executing":
                self.progress = (event.index, event.total)
                self.flown.append(point)
                self.track.append(point)
                self._record("progress", {"plan_id": self.current_plan_id, "index": event.index,
                                          "total": event.total, "position": list(point)})
            elif self.machine.state == "returning":
                returned_to(self.flown, self.track, point)
                self._record("progress", {"plan_id": None, "index": event.index, "total": event.total,
                                          "position": list(point), "returning": True})
            return
        kind = {LinkDown: "link_down", LinkUp: "link_up", ModeChange: "mode", StatusMessage: "vehicle_status"}.get(
            type(event), "vehicle_event")
        data = {"text": event.text}
        if isinstance(event, LinkDown):
            # whatever answers when the link returns (the same vehicle or another), the
            # next plan waits for the operator; commands that need a vehicle are refused
            self.require_operator = True
            data["next_plan"] = "waits for the operator's approval"
        if isinstance(event, StatusMessage):
            data["severity"] = event.severity
        self._record(kind, data)

    def _link_alive(self) -> bool:
        return self.link is not None and self.link.link_alive

    def _airborne(self) -> bool:
        """The vehicle says it is in the air (the link's telemetry is settled)."""
        return self.link is not None and self.link.telemetry.in_air

    def _may_be_airborne(self) -> bool:
        """In the air by its own word or by its altitude above home: the safety side, for
        deciding whether a restarted service must hold and ask."""
        return self._airborne() or (self.link is not None and _above_home(self.link.telemetry))

    def _vehicle_active(self) -> bool:
        """The vehicle may be flying or about to: in the air (or above home), or a flight
        task (take-off, path, hold at the viewpoint, return) running. Armed on the ground
        after a landing is not flying (the autopilot disarms by itself)."""
        task = self._flight_task
        running = task is not None and not task.done()
        return running or self._may_be_airborne()
