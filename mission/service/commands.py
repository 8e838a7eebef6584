"""Commands: decoded and checked at the border, done (or refused with the reason),
journaled both ways and answered; approval and rejection of plans.

docs/mission.md ("Commands in each state") has the table :meth:`CommandsMixin._do_command`
implements.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging

from .. import protocol as P
from ..machine import AIRBORNE_STATES
from ..security import COMMAND_ROLE, role_allows

log = logging.getLogger("mission.service")

#: Seconds a command query waits for the loop's answer before it is told the service is busy.
_COMMAND_REPLY_S = 10.0


class CommandsMixin:
    """The service's commands (part of :class:`~mission.service.MissionService`)."""

    def _query_handler(self, name: str):
        base = P.command_key(self.prefix, name, "")  # <p>cmd/<name>/, then the identity

        def handler(query) -> None:
            # Every query gets a reply, whatever it holds and whatever happens on the loop.
            try:
                raw = query.payload.to_bytes() if query.payload is not None else b""
                key = str(query.key_expr)
                identity = key[len(base):] if key.startswith(base) else None
                fut = asyncio.run_coroutine_threadsafe(
                    self.command(name, raw, str(query.parameters), identity=identity), self._loop)
                reply = fut.result(_COMMAND_REPLY_S)
            except concurrent.futures.TimeoutError:
                reply = P.reply_to_payload(name, False, self.machine.state,
                                           f"service busy: no answer within {_COMMAND_REPLY_S:g} s; "
                                           "the command may still take effect (see events)")
            except Exception as e:
                reply = P.reply_to_payload(name, False, self.machine.state, f"service error: {e!r}")
            try:
                payload = P.encode(reply)
            except (TypeError, ValueError) as e:
                payload = P.encode(P.reply_to_payload(name, False, self.machine.state, f"service error: {e!r}"))
            query.reply(query.key_expr, payload)

        return handler

    async def command(self, name: str, raw: bytes = b"", parameters: str = "", identity: str | None = None) -> dict:
        """Run one command and return its reply payload (journaled both ways). Never
        raises: a malformed command is refused (journaled as ``rejected`` with a preview of
        the payload, counted, and answered).

        ``identity`` is the last chunk of the key the query came on
        (``<p>cmd/<name>/<identity>``). With security on it is authenticated (the access
        rules let each identity query only its own keys) and its roles decide; off, it is
        only what the sender says, as is the payload's ``console``.
        """
        try:
            cmd = P.command_from_payload(name, raw, parameters)
        except P.ProtocolError as e:
            return self._refuse_command(name, e, raw)
        except Exception as e:  # a bug must not leave a query unanswered; journal it
            log.exception("command %s", name)
            return self._refuse_command(name, P.ProtocolError("invalid", "$", f"internal error: {e!r}"), raw)
        sec = self.config.security
        cmd["identity"] = identity if identity is not None else cmd.get("console")
        cmd["authenticated"] = bool(sec.enabled and identity is not None)
        self._record("command", cmd)
        forbidden = self._forbidden(name, identity) if sec.enabled else ""
        if forbidden:
            reply = P.reply_to_payload(name, False, self.machine.state, forbidden, cmd.get("plan_id"))
            self._record("reply", reply)
            return reply
        try:
            ok, reason = self._do_command(cmd)
        except Exception as e:
            log.exception("command %s", name)
            ok, reason = False, f"service error: {e!r}"
        reply = P.reply_to_payload(name, ok, self.machine.state, reason, cmd.get("plan_id"))
        self._record("reply", reply)
        return reply

    def _forbidden(self, name: str, identity: str | None) -> str:
        """Why ``identity`` may not give command ``name`` ('' if it may)."""
        roles = self.config.security.identities.get(identity) if identity else None
        if not roles:
            return f"forbidden: {identity!r} is not an identity of this service"
        if role_allows(roles, name):
            return ""
        return (f"forbidden: {identity} is {' and '.join(roles)}; {name} needs the {COMMAND_ROLE[name]} role")

    def _refuse_command(self, name: str, error: P.ProtocolError, raw: bytes) -> dict:
        self._reject("command", error, len(raw), raw, command=name)
        reply = P.reply_to_payload(name, False, self.machine.state, str(error))
        self._record("reply", reply)
        return reply

    def _do_command(self, cmd: dict) -> tuple[bool, str]:
        """Run a command; ``(True, '')`` when it took effect, else ``(False, why)``."""
        name = cmd["command"]
        if name in ("approve", "reject"):
            return self._decide(cmd)
        if name == "replan":
            return self._replan_command()
        if name == "hold":
            return self._hold_command()
        if name in ("land", "return", "abort"):
            return self._ending_command(name)
        return False, f"unknown command {name}"

    def _decide(self, cmd: dict) -> tuple[bool, str]:
        """``approve`` or ``reject`` the plan awaiting approval."""
        state = self.machine.state
        problem = self._check_pending(cmd.get("plan_id"))
        if problem:
            return False, problem
        if state in ("returning", "landing"):
            return False, f"the mission is {state}"
        if cmd["command"] == "approve":
            by = cmd.get("identity") or "an operator"
            problem = self._approve(cmd["plan_id"], by=by if cmd["authenticated"] else f"{by} (not authenticated)")
            return not problem, problem
        self.pending_plan_id = None
        self._stop_improvement(f"plan {cmd['plan_id']} rejected")
        self._set_plan_state(cmd["plan_id"], "rejected", "rejected by the operator")
        if state in ("awaiting_approval", "planning"):
            self.machine.move("holding" if self._airborne() else "idle", "plan rejected")
        return True, ""

    def _replan_command(self) -> tuple[bool, str]:
        state = self.machine.state
        if self.scene.map_fields is None:
            return False, "no map yet"
        if state in ("returning", "landing") or self._ending:
            return False, f"the mission is {self._ending or state}"
        if not self.home.located or self._home_conflict:
            return False, f"no home: {self._home_conflict or self.home.problem}"
        self.request_plan("replan command")
        return True, ""

    def _hold_command(self) -> tuple[bool, str]:
        if not self._link_alive():
            return False, "no vehicle link"
        if not self._airborne():
            return False, "the vehicle is not in the air"
        self._safety_hold("hold command")
        return True, ""

    def _ending_command(self, name: str) -> tuple[bool, str]:
        """``land``, ``return`` or ``abort``: end the flight (or, on the ground, the plan)."""
        state = self.machine.state
        ending = self._ending or (state if state in ("returning", "landing") else None)
        if ending == "landing":
            return False, "already landing"
        if ending == "returning" and name != "land":
            return False, "already returning (land to land where the vehicle is)"
        active = self._vehicle_active()
        if not self._link_alive() and (name != "abort" or active or state in AIRBORNE_STATES):
            return False, "no vehicle link"
        if not active:
            if name != "abort":
                return False, "the vehicle is not in the air"
            self._drop_pending(name)
            if state not in ("idle", "done"):
                self._to_safe_state("abort command on the ground")
            return True, ""
        self._drop_pending(name)
        self._abort_current(f"interrupted by the {name} command")
        # armed but not yet in the air (taking off): nothing was flown; land at once
        land_only = name == "land" or not self._may_be_airborne()
        self._ending = "landing" if land_only else "returning"
        self._start_flight(self._finish(land_only=land_only, reason=f"{name} command"))
        return True, ""

    def _check_pending(self, plan_id) -> str:
        if not plan_id:
            return "plan_id is required"
        if plan_id == self.pending_plan_id:
            return ""
        if plan_id not in self.plans:
            return f"unknown plan {plan_id}"
        state = self.plans[plan_id]["state"]
        newer = f"; the plan awaiting approval is {self.pending_plan_id}" if self.pending_plan_id else ""
        return f"stale plan {plan_id}: it is {state}{newer}"

    def _drop_pending(self, by: str) -> None:
        if self.pending_plan_id is not None:  # say so on `plan`, or a console shows it proposed forever
            dropped, self.pending_plan_id = self.pending_plan_id, None
            self._stop_improvement(f"plan {dropped} dropped by the {by} command")
            self._set_plan_state(dropped, "rejected", f"dropped by the {by} command")

    def _flight_blocker(self) -> str:
        """Why a plan cannot be flown now ('' if it can): the state, the link, the battery."""
        state = self.machine.state
        if self._ending or state in ("returning", "landing"):
            return f"the mission is {self._ending or state}"
        if state != "executing" and not self.machine.can("executing"):
            return f"the mission is {state}; replan first"
        if not self.home.located:
            return f"no home: {self.home.problem}"
        if self._home_conflict:
            return f"home conflict: {self._home_conflict}"
        if self.link is None and not self._connecting:
            return "no vehicle link"
        if self.link is not None and not self.link.link_alive:
            return "no vehicle link"
        level = self._battery_low()
        if level is not None:
            return (f"battery at {100 * level:.0f} %, below the low-battery threshold of "
                    f"{100 * self.config.mission.low_battery:.0f} %")
        return ""

    def _abort_current(self, reason: str) -> None:
        """The plan being flown will not reach its end: say so on ``plan`` (``aborted``),
        or every console shows it approved for ever."""
        plan_id = self.current_plan_id
        if plan_id is not None and self.plans.get(plan_id, {}).get("state") == "approved":
            self._set_plan_state(plan_id, "aborted", reason)

    def _approve(self, plan_id: str, by: str, policy: bool = False) -> str:
        """Approve and fly ``plan_id``; returns '' or why it cannot be flown now (then the
        plan stays pending and, approved by policy, waits for the operator)."""
        problem = self._flight_blocker()
        if problem:
            if policy:
                self.require_operator = True
                self._record("approval_withheld", {"plan_id": plan_id, "reason": problem})
                if self.machine.state in ("planning", "holding"):
                    self.machine.move("awaiting_approval", f"plan {plan_id} needs approval: {problem}")
                else:
                    self._publish_state()
            return problem
        self.pending_plan_id = None
        self._stop_improvement(f"plan {plan_id} approved by {by}")  # an approved plan is never swapped
        if self.current_plan_id and self.plans[self.current_plan_id]["state"] == "approved":
            self._set_plan_state(self.current_plan_id, "superseded", f"replaced by {plan_id}")
        self.current_plan_id = plan_id
        self.require_operator = False
        self._set_plan_state(plan_id, "approved", f"approved by {by}")
        self.progress = (0, len(self.plan_objects[plan_id].cells))
        self._start_flight(self._fly(plan_id))
        return ""
