"""The operator console: a Textual app over a :class:`~ui.model.ConsoleModel`.

The app never talks to the network itself. Data arrives as :class:`Received` and
:class:`Liveliness` messages (posted by ui/client.py from Zenoh's threads, or by tests
directly), and commands leave through ``sender(name, plan_id) -> reply`` (a blocking
callable, run in a thread worker), so the same app runs live and in offline tests.

Safety rules the app keeps:

* approve and reject name the plan id in their confirmation and are sent for the id
  that was on screen when the key was pressed; if another plan replaced it while the
  dialog was open, nothing is sent;
* hold, land and return work from the main screen at any time, each confirmed;
* every reply is logged; a refusal (a stale approval, say) stands out in the log and
  as a notification.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from functools import partial

from textual import on, work
from textual.app import App, ComposeResult, SystemCommand
from textual.binding import Binding
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.css.query import NoMatches
from textual.message import Message
from textual.screen import ModalScreen
from textual.widgets import Button, Footer, Input, Label, Static

from .map_view import LEGEND, MapView
from .model import ConsoleModel
from .panels import EventsLog, FlightPanel, HealthBar, PlanCard

__all__ = ["ConsoleApp", "ConfirmScreen", "HelpScreen", "Received", "Liveliness", "KEYS", "PALETTE"]

#: (key, what it does): the help screen and docs/console.md show this table.
KEYS = (
    ("a", "approve the plan on screen (confirmed; sent for that plan's id)"),
    ("r", "reject the plan on screen (confirmed)"),
    ("h", "hold: stop and hover where the vehicle is (confirmed)"),
    ("l", "land where the vehicle is (confirmed)"),
    ("b", "return along the flown path and land (confirmed)"),
    ("p", "ask the service to plan again"),
    ("x", "abort the mission (confirmed)"),
    ("[ ]", "3-D maps: altitude layer down / up"),
    ("/", "filter the events log (empty: show all)"),
    ("?", "this help"),
    ("q", "quit the console (the mission goes on)"),
)


#: (title, key, action, argument): the console's actions in the command palette (Ctrl+P),
#: each the same action as its key (confirmed where the key is), described as in :data:`KEYS`.
PALETTE = (
    ("Approve plan", "a", "approve", None),
    ("Reject plan", "r", "reject", None),
    ("Hold", "h", "command", "hold"),
    ("Land", "l", "command", "land"),
    ("Return and land", "b", "command", "return"),
    ("Replan", "p", "replan", None),
    ("Abort mission", "x", "command", "abort"),
    ("Layer down", "[", "layer", -1),
    ("Layer up", "]", "layer", 1),
    ("Filter events", "/", "filter", None),
    ("Help", "?", "help", None),
)


class Received(Message):
    """One message of a topic, as bytes off the wire (or a dict in tests)."""

    def __init__(self, topic: str, payload) -> None:
        super().__init__()
        self.topic = topic
        self.payload = payload

    def can_replace(self, message: Message) -> bool:
        # A flood of state or pose collapses into the latest; plans and events never do.
        return (isinstance(message, Received) and message.topic == self.topic
                and self.topic in ("state", "pose"))


class Liveliness(Message):
    """The service's liveliness token appeared or went away."""

    def __init__(self, alive: bool) -> None:
        super().__init__()
        self.alive = alive


class ConfirmScreen(ModalScreen[bool]):
    """Yes or no, keyboard first: ``y``/Enter confirms, ``n``/Escape cancels."""

    BINDINGS = [Binding("y", "answer(True)", "yes"), Binding("n,escape", "answer(False)", "no")]
    DEFAULT_CSS = """
    ConfirmScreen { align: center middle; }
    ConfirmScreen > Vertical { width: 60; max-width: 95%; height: auto; border: thick $warning;
                               background: $panel; padding: 0 1; }
    ConfirmScreen Horizontal { height: auto; align: center middle; }
    ConfirmScreen Button { margin: 0 1; min-width: 10; }
    """

    def __init__(self, question: str) -> None:
        super().__init__()
        self.question = question

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Label(self.question, id="question")
            with Horizontal():
                yield Button("Yes (y)", variant="warning", id="yes")
                yield Button("No (n)", id="no")

    def on_mount(self) -> None:
        self.query_one("#no", Button).focus()

    @on(Button.Pressed)
    def _pressed(self, event: Button.Pressed) -> None:
        self.dismiss(event.button.id == "yes")

    def action_answer(self, yes: bool) -> None:
        self.dismiss(yes)


class HelpScreen(ModalScreen[None]):
    BINDINGS = [Binding("escape,q,question_mark", "app.pop_screen", "close")]
    DEFAULT_CSS = """
    HelpScreen { align: center middle; }
    HelpScreen > Vertical { width: 76; max-width: 98%; height: auto; max-height: 95%;
                            border: thick $accent; background: $panel; padding: 0 1; }
    """

    def compose(self) -> ComposeResult:
        rows = "\n".join(f"[b]{k:>5}[/b]  {text}" for k, text in KEYS)
        with Vertical():
            yield Static("[b]Vantage console keys[/b]  (Escape closes)\n\n" + rows + "\n\n" + LEGEND)


class ConsoleApp(App):
    """The console.

    Parameters
    ----------
    model : ConsoleModel, optional
        What is shown (a fresh one by default).
    sender : callable, optional
        ``sender(command, plan_id) -> reply dict`` (``vantage.reply/1``), blocking; it
        raises ``TimeoutError`` when nobody answers. None: commands are only logged.
    source : object, optional
        Something with ``attach(app)`` and ``close()`` that posts :class:`Received` and
        :class:`Liveliness` (ui/client.py's :class:`~ui.client.ZenohSource`).
    tick : float
        Seconds between refreshes of the ages; 0 redraws only on data (tests, snapshots).
    wall_clock : callable, optional
        Unix seconds, for plan ages; None hides ages (snapshots).
    """

    TITLE = "Vantage console"
    CSS = """
    Screen { layout: vertical; }
    #banner { height: 1; background: $error; color: $text; text-style: bold; display: none; padding: 0 1; }
    #banner.shown { display: block; }
    #main { height: 1fr; }
    MapView { border-top: round $primary; border-title-align: left; }
    #side { width: 46; }
    #side.wide { width: 64; }
    PlanCard, FlightPanel { border-top: solid $secondary; height: auto; padding: 0 0; }
    #events-box { height: 4; border-top: solid $secondary; }
    #events-box.tall { height: 10; }
    #filter { display: none; height: 1; border: none; padding: 0; }
    #filter.shown { display: block; }
    HealthBar { height: 1; background: $boost; }
    """

    BINDINGS = [
        Binding("a", "approve", "approve"),
        Binding("r", "reject", "reject"),
        Binding("h", "command('hold')", "hold"),
        Binding("l", "command('land')", "land"),
        Binding("b", "command('return')", "return"),
        Binding("p", "replan", "replan", show=False),
        Binding("x", "command('abort')", "abort", show=False),
        Binding("left_square_bracket", "layer(-1)", "layer-", show=False),
        Binding("right_square_bracket", "layer(1)", "layer+", show=False),
        Binding("slash", "filter", "filter"),
        Binding("question_mark", "help", "help"),
        Binding("q", "quit", "quit"),
    ]

    def __init__(self, model: ConsoleModel | None = None, *, sender: Callable | None = None, source=None,
                 tick: float = 1.0, wall_clock: Callable[[], float] | None = time.time, **kwargs):
        super().__init__(**kwargs)
        self.model = model or ConsoleModel(clock=time.monotonic)
        self.sender = sender
        self.source = source
        self.tick = tick
        self.wall_clock = wall_clock
        self.needle = ""
        self.sent: list[tuple[str, str | None]] = []  # every command sent, in order (tests read it)

    def compose(self) -> ComposeResult:
        yield Static("", id="banner")
        with Horizontal(id="main"):
            yield MapView(self.model, id="map")
            with VerticalScroll(id="side"):
                yield PlanCard(id="plan")
                yield FlightPanel(id="flight")
        with VerticalScroll(id="events-box"):
            yield Input(placeholder="filter events (Enter applies, empty shows all)", id="filter")
            yield EventsLog(id="events")
        yield HealthBar(id="health")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one("#plan").border_title = "plan"
        self.query_one("#flight").border_title = "flight"
        self.query_one("#events-box").border_title = "events"
        self.query_one(MapView).focus()
        self.refresh_panels()
        if self.tick:
            self.set_interval(self.tick, self.refresh_panels)
        if self.source is not None:
            self.source.attach(self)

    def on_unmount(self) -> None:
        if self.source is not None:
            self.source.close()

    def on_resize(self, event) -> None:
        wide = event.size.width >= 140
        self.query_one("#side").set_class(wide, "wide")
        self.query_one("#events-box").set_class(event.size.height >= 36, "tall")

    # -- data in ------------------------------------------------------------------------------

    def on_received(self, message: Received) -> None:
        self.model.apply(message.topic, message.payload)
        self.refresh_panels()

    def on_liveliness(self, message: Liveliness) -> None:
        self.model.set_alive(message.alive)
        self.refresh_panels()

    def feed(self, topic: str, payload) -> None:
        """Apply one message now (tests; live data comes as :class:`Received`)."""
        self.model.apply(topic, payload)
        self.refresh_panels()

    def refresh_panels(self) -> None:
        if not self.screen_stack:
            return
        try:
            self._refresh_panels(self.screen_stack[0])  # the panels live there, under any dialog
        except NoMatches:
            # Bus messages keep arriving while the app composes its screen or tears it
            # down at exit; there is nothing to draw on then.
            return

    def _refresh_panels(self, main) -> None:
        model = self.model
        banner = main.query_one("#banner", Static)
        text = model.banner()
        banner.update(text or "")
        banner.set_class(bool(text), "shown")
        view = main.query_one(MapView)
        view.border_title = view.title()
        view.refresh()
        main.query_one(PlanCard).refresh_from(model, self.wall_clock)
        main.query_one(FlightPanel).refresh_from(model)
        main.query_one(EventsLog).refresh_from(model, self.needle)
        main.query_one("#events-box").border_title = f"events (filter: {self.needle})" if self.needle else "events"
        main.query_one(HealthBar).refresh_from(model)
        box = main.query_one("#events-box", VerticalScroll)
        box.scroll_end(animate=False)

    def get_system_commands(self, screen) -> Iterable[SystemCommand]:
        """Textual's own commands, and on the main screen the console's (:data:`PALETTE`)."""
        yield from super().get_system_commands(screen)
        if not self.screen_stack or screen is not self.screen_stack[0]:
            return  # a dialog is open: answer it first
        help_by_key = {k: text for keys, text in KEYS for k in keys.split()}
        for title, key, action, argument in PALETTE:
            method = getattr(self, f"action_{action}")
            callback = method if argument is None else partial(method, argument)
            yield SystemCommand(f"{title} ({key})", help_by_key[key], callback)

    # -- actions ------------------------------------------------------------------------------

    def action_approve(self) -> None:
        self._confirm_plan("approve")

    def action_reject(self) -> None:
        self._confirm_plan("reject")

    def _confirm_plan(self, command: str) -> None:
        plan = self.model.plan
        if plan is None or plan["state"] != "proposed":
            what = "no plan" if plan is None else f"plan {plan['id']} is {plan['state']}"
            self.notify(f"nothing to {command}: {what}", severity="warning")
            return
        plan_id = plan["id"]
        question = (f"{command.capitalize()} plan {plan_id}?\n"
                    f"utility {plan['utility']:.4f}, reward {plan['reward']:.3f}, risk {plan['risk']:.3f}, "
                    f"{len(plan['path'])} cells")

        def answered(yes: bool | None) -> None:
            if not yes:
                self.model.note("console", f"{command} of {plan_id} cancelled")
                self.refresh_panels()
                return
            current = self.model.plan
            if current is None or current["id"] != plan_id:
                self.model.note("console", f"{command} not sent: plan {plan_id} was replaced while confirming",
                                level="warn")
                self.notify(f"plan {plan_id} was replaced; look again", severity="warning")
                self.refresh_panels()
                return
            self.send_command(command, plan_id)

        self.push_screen(ConfirmScreen(question), answered)

    def action_command(self, command: str) -> None:
        def answered(yes: bool | None) -> None:
            if yes:
                self.send_command(command, None)

        self.push_screen(ConfirmScreen(f"Send {command.upper()} to the vehicle now?"), answered)

    def action_replan(self) -> None:
        self.send_command("replan", None)

    def action_layer(self, step: int) -> None:
        scene = self.model.scene
        view = self.query_one(MapView)
        if scene is None or scene.ndim != 3:
            return
        view.altitude_layer = min(max(view.altitude_layer + step, 0), scene.shape[2] - 1)
        self.refresh_panels()

    def action_filter(self) -> None:
        box = self.query_one("#filter", Input)
        box.add_class("shown")
        box.value = self.needle
        self.call_after_refresh(box.focus)

    @on(Input.Submitted, "#filter")
    def _filter_set(self, event: Input.Submitted) -> None:
        self.needle = event.value.strip()
        event.input.remove_class("shown")
        self.query_one(MapView).focus()
        self.refresh_panels()

    def action_help(self) -> None:
        self.push_screen(HelpScreen())

    # -- commands out -------------------------------------------------------------------------

    def send_command(self, command: str, plan_id: str | None) -> None:
        self.sent.append((command, plan_id))
        target = f" {plan_id}" if plan_id else ""
        self.model.note("command", f"{command}{target} sent by {self.model.console_id}")
        self.refresh_panels()
        if self.sender is not None:
            self._send(command, plan_id)

    @work(thread=True, exclusive=False, group="commands")
    def _send(self, command: str, plan_id: str | None) -> None:
        try:
            reply = self.sender(command, plan_id)
        except Exception as e:  # no answer (timeout, session closed): say so, never crash
            reply = {"command": command, "ok": False, "reason": f"no reply: {e}", "plan_id": plan_id}
        self.call_from_thread(self.show_reply, reply)

    def show_reply(self, reply: dict) -> None:
        """Log a command's reply; a refusal stands out and is notified."""
        command, ok = reply.get("command", "?"), bool(reply.get("ok"))
        target = f" {reply['plan_id']}" if reply.get("plan_id") else ""
        if ok:
            self.model.note("reply", f"{command}{target} accepted (mission {reply.get('state', '?')})")
        else:
            reason = reply.get("reason", "")
            self.model.note("reply", f"{command}{target} REFUSED: {reason}", level="warn")
            self.notify(f"{command} refused: {reason}", severity="error", timeout=8)
        self.refresh_panels()
