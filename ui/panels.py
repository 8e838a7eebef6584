"""The text panels beside the map: plan card, flight, health and the events log.

Each panel is a :class:`~textual.widgets.Static` that redraws itself from the
:class:`~ui.model.ConsoleModel` when :meth:`refresh_from` is called; none keeps state of
its own beyond what it shows, so what is on screen is always the model.
"""

from __future__ import annotations

from rich.table import Table
from rich.text import Text
from textual.widgets import Static

__all__ = ["PlanCard", "FlightPanel", "HealthBar", "EventsLog"]


def _num(v, fmt: str = ".3f", unit: str = "") -> str:
    if v is None:
        return "-"
    try:
        return f"{float(v):{fmt}}{unit}"
    except (TypeError, ValueError):
        return str(v)


def _age(seconds: float | None) -> str:
    if seconds is None:
        return "never"
    return f"{seconds:.0f}s" if seconds < 100 else f"{seconds / 60:.0f}m"

#: The flight panel names the service's modelled tether length when the measured one differs
#: from it by more than this many metres, or one cell if that is more (the two agree within
#: centimetres while the vehicle holds a cell centre; between cells the model uses the cell
#: the vehicle is in).
TETHER_LENGTH_NOTE_M = 0.5


class PlanCard(Static):
    """The plan on screen: its id, numbers, per-element risk and the greedy comparison."""

    def refresh_from(self, model, wall_clock=None) -> None:
        plan = model.plan
        if plan is None:
            self.update(Text("no plan yet", style="dim"))
            return
        t = Text(no_wrap=True, overflow="ellipsis")
        state = plan["state"]
        colour = {"proposed": "bold yellow", "approved": "bold green", "rejected": "bold red",
                  "superseded": "dim", "flown": "green", "aborted": "bold magenta"}.get(state, "")
        t.append("plan ", style="bold")
        t.append(plan["id"], style="bold reverse")
        t.append(f" {state}\n", style=colour)
        t.append(f"utility {plan['utility']:.4f}  reward {plan['reward']:.3f}  risk {plan['risk']:.3f}\n")
        gap = plan.get("gap")
        age = ""
        if wall_clock is not None and plan.get("time") is not None:
            age = f"  age {_age(wall_clock() - plan['time'])}"
        t.append(f"{plan['algorithm']}  gap {_num(gap, '.1%') if gap is not None else '-'}{age}\n", style="dim")
        t.append(f"scene {plan['scene_revision'][:8]}  {len(plan['path'])} cells\n", style="dim")
        if len(plan["path"][0]) == 3:
            zs = [c[2] for c in plan["path"]]
            t.append(f"layers {min(zs)}..{max(zs)}  path z: {' '.join(map(str, zs[:12]))}\n", style="dim")
        total = plan["risk"] or 1.0
        tether = plan.get("tether")
        for row in plan["risk_breakdown"]:
            share = row.get("contribution", 0.0) / total
            bar = "█" * int(round(8 * share))
            value = "" if row.get("kind") == "floor" else f" {_num(row.get('value'), '.2f')} {row.get('unit', '')}"
            if tether and row.get("element") == "tether_length" and tether.get("bound") == "exact":
                value = f" {_num(row.get('value'), '.2f')}/{tether['max_length']:g} m"  # exact: the bound itself
            # 15: the longest element name, tether_contacts, whole
            t.append(f"{row.get('element', '?')[:15]:<15}{row.get('contribution', 0.0):6.3f} ")
            t.append(f"{bar:<8}", style="red" if share > 0.5 else "yellow")
            t.append(f"{value}\n", style="dim")
        # the rows' notes (the 3-D tether's) each once, on a line of their own that the
        # card's width does not cut
        if tether and tether.get("bound") != "exact":  # 3-D: the bound the limit holds, beside the limit
            t.append(bound_line(tether) + "\n", style="yellow")
        else:
            for note in sorted({str(row["note"]) for row in plan["risk_breakdown"] if row.get("note")}):
                t.append(f"{note}\n", style="yellow")
        greedy = model.greedy()
        if greedy:
            d_reward = greedy["reward"] - plan["reward"]
            # what the single best viewpoint would gain (or lose) in reward, for how much
            # more (or less) risk than this plan
            line = f"greedy {len(greedy['path'])} cells: reward {d_reward:+.3f}"
            if greedy.get("risk") is not None:
                line += f" for risk {greedy['risk'] - plan['risk']:+.3f}"
            else:
                line += ", risk n/a"
            t.append(line, style="magenta")
        if plan.get("reason"):
            t.append(f"\n{plan['reason']}", style="italic")
        line = improving_line(model.state, plan)
        if line:
            t.append(f"\n{line}", style="cyan")
        self.update(t)


def bound_line(tether: dict) -> str:
    """A 3-D plan's tether on one short line of the card: the provable bound (with the way
    home, where the route bounds it) against the limit; the risk rows show the estimate."""
    limit = f"{tether['max_length']:g} m"
    if tether.get("bound") == "route" and tether.get("home_bound"):
        home = tether["home_bound"]
        k = home.index(max(home))
        return f"bound {tether['length_bound'][k]:.2f}+home {tether['way_home'][k]:.2f}={home[k]:.2f}/{limit}"
    return f"bound {max(tether['length_bound']):.2f}/{limit} (exact)"


def improving_line(state: dict | None, plan: dict) -> str | None:
    """The exact planner improving ``plan`` (the state's ``improving``), in one line: its
    best so far against the plan, the gap it has proven, the time of its budget."""
    imp = (state or {}).get("improving")
    if not imp or imp.get("plan_id") != plan.get("id"):
        return None
    line = "exact improving:"
    base = imp.get("proposal_utility") or 0.0
    if imp.get("utility") is not None and base > 0:
        line += f" best {100 * (imp['utility'] / base - 1):+.1f}%,"
    line += f" gap {_num(imp.get('gap'), '.1%')}," if imp.get("gap") is not None else " starting,"
    return line + f" {imp.get('elapsed_s', 0.0):.0f}/{imp.get('budget_s', 0.0):.0f} s"


class FlightPanel(Static):
    """Mission state and the vehicle snapshot of the latest state message."""

    def refresh_from(self, model) -> None:
        state = model.state
        if state is None:
            self.update(Text("no state yet", style="dim"))
            return
        v = model.vehicle
        t = Text(no_wrap=True, overflow="ellipsis")
        t.append(f"{state['state']}", style="bold reverse")
        if state.get("planning"):
            t.append(" planning…", style="yellow")
        if state.get("reason"):
            t.append(f" {state['reason']}", style="dim")
        t.append("\n")
        if not v:
            t.append("no vehicle link\n", style="yellow")
        else:
            pos, vel = v.get("position"), v.get("velocity")
            speed = None if not vel else sum(c * c for c in vel) ** 0.5
            t.append(f"mode {v.get('mode', '-')}  {'ARMED' if v.get('armed') else 'disarmed'}"
                     f"{'  in air' if v.get('in_air') else ''}\n", style="bold" if v.get("armed") else "")
            t.append(f"alt {_num(pos[2] if pos and len(pos) > 2 else None, '.2f', ' m')}  "
                     f"speed {_num(speed, '.2f', ' m/s')}  batt {_num(v.get('battery'), '.0%')}\n")
            link = v.get("link_alive")
            t.append("link ", style="")
            t.append("ok" if link else "LOST", style="green" if link else "bold red")
            measured = v.get("tether_contacts")
            count = "-" if measured is None else measured
            t.append(f"  tether {_num(v.get('tether_length'), '.2f', ' m')} / {count} cp"
                     f"{'  AT LIMIT' if v.get('tether_at_limit') else ''}")
            modelled = v.get("tether_contacts_modelled")
            if modelled is not None and len(modelled) != measured:  # the service's model disagrees: say so
                t.append(f" (model {len(modelled)})", style="yellow")
            m_len, length = v.get("tether_length_modelled"), v.get("tether_length")
            cell = model.scene.resolution if model.scene is not None else 0.0
            if m_len is not None and length is not None and abs(m_len - length) > max(TETHER_LENGTH_NOTE_M, cell):
                t.append(f" (model {m_len:.2f} m)", style="yellow")
            t.append("\n")
        k, n = (state.get("progress") or [0, 0])[:2]
        t.append(f"waypoint {k} of {n}")
        rejected = {topic: sum(c.values()) for topic, c in (state.get("rejected") or {}).items() if c}
        if rejected:
            t.append("\nrejected " + " ".join(f"{k}:{v}" for k, v in rejected.items()), style="bold red")
        self.update(t)


class HealthBar(Static):
    """One line: service liveliness and the age of each topic; the banner above it."""

    TOPICS = ("state", "plan", "events", "map", "poi", "pose")

    def refresh_from(self, model) -> None:
        t = Text(no_wrap=True, overflow="ellipsis")
        alive = model.service_alive
        t.append("service ", style="bold")
        t.append({True: "up", False: "GONE", None: "?"}[alive],
                 style={True: "green", False: "bold red", None: "yellow"}[alive])
        security = (model.state or {}).get("security")
        if security == "insecure":
            t.append("  INSECURE", style="bold white on dark_red")
        if model.connected_as:
            t.append(f"  as {model.connected_as}", style="bold" if "not authenticated" not in model.connected_as
                     else "yellow")
        for topic in self.TOPICS:
            age = model.age(topic)
            style = "dim" if age is None else ("red" if topic == "state" and age > 2 else "")
            t.append(f"  {topic} {_age(age)}", style=style)
        self.update(t)


class EventsLog(Static):
    """The service's events (newest last), filtered by a substring; faults in red,
    rejected messages and refused commands in yellow."""

    def refresh_from(self, model, needle: str = "", lines: int = 200) -> None:
        rows = model.log_lines(needle)[-lines:]
        table = Table.grid(padding=(0, 1))
        table.add_column(no_wrap=True, style="dim")
        table.add_column(no_wrap=True, overflow="ellipsis")
        if not rows:
            table.add_row("", Text("no events" + (f" matching {needle!r}" if needle else ""), style="dim"))
        for row in rows:
            style = {"fault": "bold white on dark_red", "warn": "bold yellow"}.get(row.level, "")
            table.add_row(row.kind[:17], Text(row.text, style=style))  # the longest kind is 17
        self.update(table)
