"""``vantage serve``, ``demo``, ``publish``, ``command``, ``journal`` and ``scenario``:
the mission service's command line (docs/deployment.md)."""

from __future__ import annotations

import json
import logging
import signal
import sys
import time
import tomllib
from pathlib import Path

from mission import names
from mission.config import ConfigError, ConnectError, ServiceConfig, apply_overrides, load_config, parse_policy
from planner.errors import VantageError

from .common import add_client_args, client_settings, point_option

__all__ = ["register", "run_scenario", "ScenarioError", "demo_console"]


class ScenarioError(VantageError):
    exit_code = 2


def register(sub) -> None:
    s = sub.add_parser("serve", help="run the mission service (Zenoh in, MAVLink out)",
                       description="Run the mission service with the TOML config FILE (docs/deployment.md); "
                       "--set SECTION.FIELD=VALUE overrides any field. Runs until SIGINT/SIGTERM.")
    s.add_argument("--config", metavar="FILE", help="TOML config file (default: every field's default)")
    s.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override a config field, e.g. --set mission.approval=auto (repeatable)")
    s.add_argument("--approve", metavar="POLICY", help="shorthand for --set mission.approval=POLICY")
    s.add_argument("--journal", metavar="PATH", help="shorthand for --set journal.path=PATH")
    s.add_argument("--vehicle-url", metavar="URL", help="shorthand for --set vehicle.url=URL")
    s.add_argument("--listen", metavar="ENDPOINT", help="shorthand for --set zenoh.listen=ENDPOINT")
    s.add_argument("--start", type=point_option(), metavar="X,Y[,Z]",
                   help="the vehicle's home, map ENU metres (on the ground), for this run: it comes before "
                   "vehicle.home and the map's start, and must agree with every other source within a cell "
                   "(docs/mission.md, The home)")
    s.add_argument("--insecure", action="store_true",
                   help="listen beyond loopback with no [security] (anyone who reaches the endpoint can "
                   "command the vehicle); said on stderr and in every state message")
    s.set_defaults(func=_serve)

    d = sub.add_parser("demo", help="the whole system in one process, on the bundled demo scene",
                       description="Start a Zenoh peer, the simulated vehicle, the mission service and a "
                       "publisher of the bundled demo scene. Without --headless the operator console opens on "
                       "it (approve with a, quit with q: the demo stops). With --headless --approve auto the "
                       "mission is flown to the end and a summary printed; exit 0 only when it landed with no "
                       "collision.")
    d.add_argument("--scene", default="demo-2d", help="scene file or bundled name (default demo-2d)")
    d.add_argument("--headless", action="store_true", help="no console: print progress lines only")
    d.add_argument("--approve", default="operator", metavar="POLICY",
                   help="operator (from the console, or over Zenoh when headless), auto, auto-below-risk=X")
    d.add_argument("--speedup", type=float, default=4.0, help="simulator speed-up (default 4)")
    d.add_argument("--hold", type=float, default=1.0, metavar="S", help="seconds at the viewpoint (default 1)")
    d.add_argument("--timeout", type=float, default=120.0, metavar="S", help="give up after S seconds")
    d.set_defaults(func=_demo)

    p = sub.add_parser("publish", help="publish a map, poi, pose or rewards file to a running service")
    p.add_argument("topic", choices=names.INPUT_TOPICS)
    p.add_argument("file", metavar="FILE", help="a message JSON file; for map, poi and rewards also a scene file "
                   "or a bundled scene's name (its map, POI or rewards)")
    add_client_args(p)
    p.set_defaults(func=_publish)

    c = sub.add_parser("command", help="send a command to a running service and print its reply")
    c.add_argument("name", choices=names.COMMANDS)
    c.add_argument("plan_id", nargs="?", help="the plan (approve, reject)")
    add_client_args(c)
    c.set_defaults(func=_command)

    j = sub.add_parser("journal", help="read a service journal")
    jsub = j.add_subparsers(dest="journal_command", metavar="ACTION", required=True)
    js = jsub.add_parser("show", help="one line per entry")
    js.add_argument("path", metavar="JOURNAL")
    js.add_argument("--kind", help="only entries of this kind")
    js.set_defaults(func=_journal_show)
    je = jsub.add_parser("export", help="every entry as JSON lines (blobs inlined with --blobs)")
    je.add_argument("path", metavar="JOURNAL")
    jeo = je.add_mutually_exclusive_group()
    jeo.add_argument("--blobs", action="store_true", help="also export the stored maps and rewards")
    jeo.add_argument("--mcap", metavar="OUT", help="write an MCAP file for Foxglove instead (docs/mission.md)")
    je.set_defaults(func=_journal_export)
    jr = jsub.add_parser("recover", help="copy every readable entry of a damaged journal into a new one",
                         description="Copy every readable entry and blob of the journal SRC (only read) into "
                         "the new journal DST, keeping their sequence numbers; say how many were recovered "
                         "and how many lost (docs/reliability.md).")
    jr.add_argument("src", metavar="SRC", help="the damaged journal")
    jr.add_argument("dst", metavar="DST", help="the new journal (must not exist)")
    jr.set_defaults(func=_journal_recover)

    sc = sub.add_parser("scenario", help="scripted replanning tests against the simulated vehicle")
    scsub = sc.add_subparsers(dest="scenario_command", metavar="ACTION", required=True)
    sr = scsub.add_parser("run", help="run a scenario file; exit 0 when every expectation holds")
    sr.add_argument("file", metavar="FILE", help="scenario TOML (docs/deployment.md)")
    sr.set_defaults(func=_scenario)


# -- serve --------------------------------------------------------------------------------------


def build_config(args) -> ServiceConfig:
    cfg = load_config(args.config) if args.config else ServiceConfig()
    overrides = list(args.set)
    for flag, key in (("approve", "mission.approval"), ("journal", "journal.path"),
                      ("vehicle_url", "vehicle.url"), ("listen", "zenoh.listen")):
        value = getattr(args, flag, None)
        if value is not None:
            overrides.append(f"{key}={value}")
    return apply_overrides(cfg, overrides)


def _serve(args) -> int:
    import asyncio

    from mission.service import MissionService
    from mission.systemd import Notifier, watchdog_interval

    cfg = build_config(args)
    notify = Notifier()  # systemd's Type=notify: nothing when NOTIFY_SOCKET is unset

    async def watchdog(interval: float):
        while True:  # from the event loop: a blocked loop misses its pings and systemd restarts it
            notify.send("WATCHDOG=1")
            await asyncio.sleep(interval)

    def on_entry(entry) -> None:
        if entry["kind"] == "state" and isinstance(entry["data"], dict):
            d = entry["data"]
            notify.send(f"STATUS={d.get('to')}" + (f": {d['reason']}" if d.get("reason") else ""))

    async def main():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        def stopping(name: str) -> None:
            logging.getLogger("mission.service").info("%s: stopping (closing everything in reverse order)", name)
            notify.send("STOPPING=1")
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stopping, sig.name)
        service = MissionService(cfg, insecure=args.insecure, home_option=args.start)
        service.observers.append(on_entry)
        runner = asyncio.create_task(service.run(stop))
        await asyncio.wait({runner, asyncio.create_task(service.started.wait())},
                           return_when=asyncio.FIRST_COMPLETED)
        pinger = None
        if service.started.is_set():
            print(f"vantage serve: listening on {', '.join(cfg.zenoh.listen)}, prefix {cfg.prefix}, "
                  f"journal {cfg.journal.path}{' (new)' if service.journal.created else ''}, "
                  f"security {service.security_mode}", flush=True)
            if service.security_mode == "insecure":
                print(f"vantage serve: warning: --insecure: anyone who can reach {', '.join(cfg.zenoh.listen)} can "
                      "feed the scene and command the vehicle", file=sys.stderr, flush=True)
            state = service.machine.state if service.machine is not None else "idle"
            notify.send("READY=1", f"STATUS={state}: listening on {', '.join(cfg.zenoh.listen)}")
            interval = watchdog_interval()
            if interval is not None and notify.enabled:
                pinger = asyncio.create_task(watchdog(interval))
        try:
            await runner
        finally:
            if pinger is not None:
                pinger.cancel()
            notify.close()

    asyncio.run(main())
    # The service has shut down (journal closed, sessions gone). A planning job still running
    # in a worker thread cannot be stopped, and the interpreter would wait for it at exit
    # (up to its budget: a SIGTERM under load waited over a minute): leave now.
    import os

    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


# -- demo ---------------------------------------------------------------------------------------


def demo_console(stack, console_id: str = "demo", **app_options):
    """The operator console (ui/) attached over Zenoh to a running :class:`MissionStack`,
    as a console on another machine would be: it sees the scene and the plans through the
    service only. Closing the app closes its session; the stack is the caller's."""
    from ui.app import ConsoleApp
    from ui.client import ZenohSource
    from ui.model import ConsoleModel

    source = ZenohSource(stack.config.prefix, stack.config.zenoh.listen, console_id=console_id,
                         lease_ms=stack.config.zenoh.lease_ms)
    model = ConsoleModel(clock=time.monotonic, console_id=console_id)
    return ConsoleApp(model, sender=source.command, source=source, **app_options)


def _demo(args) -> int:
    from mission.scenes import load_scene
    from mission.stack import MissionStack

    parse_policy(args.approve)
    scene = load_scene(args.scene)
    if not args.headless:
        return _demo_console(args, scene)
    t0 = time.monotonic()
    with MissionStack(scene, approval=args.approve, speedup=args.speedup, hold_seconds=args.hold) as stack:
        client = stack.client
        print(f"demo: service on {stack.config.zenoh.listen[0]}, prefix {stack.config.prefix}, "
              f"simulated vehicle x{args.speedup:g}", flush=True)
        stack.publish_scene()
        seen_events = 0
        asked: set[str] = set()
        deadline = t0 + args.timeout
        final = None
        while time.monotonic() < deadline:
            time.sleep(0.1)
            for e in client.events[seen_events:]:
                line = _event_line(e)
                if line:
                    print(line, flush=True)
            seen_events = len(client.events)
            state = client.states[-1] if client.states else None
            if state is None:
                continue
            pending = state.get("pending_plan_id")
            if pending and pending not in asked and state["state"] == "awaiting_approval":
                asked.add(pending)
                print(f"plan {pending} awaits approval: vantage command approve {pending} "
                      f"--connect {stack.config.zenoh.listen[0]} --prefix {stack.config.prefix}", flush=True)
            if state["state"] in ("done", "failed"):
                final = state
                break
        collisions = stack.sim.state().collisions
        if final is None:
            print(f"demo: did not finish within {args.timeout:g} s", file=sys.stderr)
            return 1
        flown = [p for p in client.plans if p["state"] == "flown"]
        elapsed = time.monotonic() - t0
        print("summary:")
        if flown:
            p = flown[-1]
            print(f"  plan        {p['id']}: {len(p['path'])} cells, {p['algorithm']}, "
                  f"path {' '.join(str(tuple(c)) for c in p['path'])}")
            print(f"  utility     {p['utility']:.4f}")
            print(f"  reward      {p['reward']:.4f}")
            print(f"  risk        {p['risk']:.4f}")
        print(f"  time        {elapsed:.1f} s")
        print(f"  collisions: {'none' if not collisions else '; '.join(str(c) for c in collisions)}")
        print(f"  final state {final['state']}: {final.get('reason', '')}")
        return 0 if final["state"] == "done" and not collisions and flown else 1


def _demo_console(args, scene) -> int:
    """The demo with the console in the foreground: the stack runs in its own threads, the
    console in this one; quitting the console stops the stack (in reverse order)."""
    from mission.stack import MissionStack

    with MissionStack(scene, approval=args.approve, speedup=args.speedup, hold_seconds=args.hold) as stack:
        stack.publish_scene()
        app = demo_console(stack)
        app.run()
        state = stack.client.states[-1]["state"] if stack.client.states else "unknown"
        collisions = stack.sim.state().collisions
    print(f"demo: console closed, mission {state}; collisions: "
          f"{'none' if not collisions else '; '.join(str(c) for c in collisions)}")
    return 0 if not collisions else 1


def _event_line(e: dict) -> str:
    d = e.get("data", {})
    kind = e.get("kind")
    if kind == "state":
        if d.get("from") == d.get("to"):  # the same state for another reason
            return f"state {d.get('to')}: {d.get('reason', '')}"
        return f"state {d.get('from')} -> {d.get('to')}: {d.get('reason', '')}"
    if kind == "plan":
        return f"plan {d['id']} proposed: {len(d['path'])} cells, utility {d['utility']:.4f}, risk {d['risk']:.4f}"
    if kind == "progress":
        return f"waypoint {d['index']}/{d['total']}"
    if kind in ("rejected", "safety_hold", "vehicle_error", "planning_failed"):
        return f"{kind}: {json.dumps(d)}"
    return ""


# -- publish, command ---------------------------------------------------------------------------


def _message_from_file(topic: str, ref: str) -> dict:
    """The message for ``topic`` from a message file, or from a scene (a scene file or a
    bundled scene's name: its map, its POI or its rewards)."""
    from mission import protocol as P

    path = Path(ref)
    if path.is_file():
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise ConfigError(f"cannot read {ref}: {e}") from None
        scene = None
        if isinstance(data, dict) and data.get("format") == "vantage.scene/1":
            from planner.scene import scene_from_dict

            scene = scene_from_dict(data)
    elif topic in ("map", "poi", "rewards"):
        from mission.scenes import load_scene

        scene = load_scene(ref)
    else:
        raise ConfigError(f"cannot read {ref}: no such file")
    if scene is not None:
        fields, poi, rewards = P.scene_to_payload(scene)
        if topic == "map":
            return P.map_to_payload(fields)
        if topic == "poi" and poi is not None:
            return P.poi_to_payload(poi)
        if topic == "rewards" and rewards is not None:
            return P.rewards_to_payload(rewards)
        raise ConfigError(f"{ref}: the scene has no {topic} to publish")
    P.decode_input(topic, P.encode(data))  # refuse locally what the service would refuse
    return data


def _client(args):
    from mission.client import MissionClient

    connect, prefix, security = client_settings(args)
    args.prefix = prefix
    client = MissionClient(prefix, connect, security=security, name="cli")
    try:
        client.wait_service(args.timeout)
    except TimeoutError as e:
        client.close()
        raise ConnectError(str(e)) from None
    return client


def _publish(args) -> int:
    msg = _message_from_file(args.topic, args.file)
    with _client(args) as client:
        client.publish(args.topic, msg)
        time.sleep(0.2)  # let the put leave before the session closes
    print(f"published {args.topic} to {args.prefix}{args.topic}")
    return 0


def _command(args) -> int:
    with _client(args) as client:
        reply = client.command(args.name, args.plan_id, timeout=args.timeout)
    print(json.dumps(reply))
    return 0 if reply["ok"] else 1


# -- journal ------------------------------------------------------------------------------------


def _open_journal(path):
    """A journal opened read-only and checked; missing, empty or damaged is a one-line error."""
    from mission.journal import Journal

    return Journal(path, readonly=True)


def _blob_notes(j, e) -> str:
    """`` [map pruned]`` and the like for a scene entry whose blobs are gone."""
    if e["kind"] != "scene" or not isinstance(e["data"], dict):
        return ""
    notes = []
    for name in ("map", "rewards"):
        digest = e["data"].get(name)
        if isinstance(digest, str) and not j.has_blob(digest):
            gone = j.blob_gone(digest)
            notes.append(f"{name} {'pruned' if gone and 'pruned' in gone[1] else 'lost'}")
    return f" [{', '.join(notes)}]" if notes else ""


def _journal_show(args) -> int:
    with _open_journal(args.path) as j:
        for e in j.entries(args.kind):
            stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(e["time"]))
            text = e["error"] if "error" in e else json.dumps(e["data"], separators=(",", ":"))
            print(f"{e['seq']:6d} {stamp} {e['kind']:<18} {text[:160]}{_blob_notes(j, e)}")
    return 0


def _journal_export(args) -> int:
    """JSON lines, strict (RFC 8259): NaN and infinities an older version journaled go out
    as null, said once on stderr. ``--mcap OUT``: an MCAP file instead (mission/journal_export.py)."""
    from mission.journal import BlobPruned, strict_json

    if args.mcap:
        return _journal_export_mcap(args)
    replaced = 0

    def line(obj) -> str:
        nonlocal replaced
        obj, n = strict_json(obj)
        replaced += n
        return json.dumps(obj, allow_nan=False)

    with _open_journal(args.path) as j:
        for e in j.entries():
            print(line(e))
        if args.blobs:
            hashes = set()
            for e in j.entries("scene"):
                if isinstance(e["data"], dict):
                    hashes.update(h for h in (e["data"].get("map"), e["data"].get("rewards")) if isinstance(h, str))
            for h in sorted(hashes):
                try:
                    print(line({"blob": h, "data": j.blob(h)}))
                except BlobPruned as gone:
                    print(line({"blob": h, "kind": gone.kind, "gone": gone.reason}))
                except KeyError:
                    print(line({"blob": h, "gone": "never stored in this journal"}))
    if replaced:
        print(f"vantage journal export: note: {replaced} non-finite numbers (NaN/Infinity, written by an older "
              "version) exported as null", file=sys.stderr)
    return 0


def _journal_export_mcap(args) -> int:
    from mission.journal_export import export_mcap

    report = export_mcap(args.path, args.mcap)
    if report.replaced:
        print(f"vantage journal export: note: {report.replaced} non-finite numbers (NaN/Infinity, written by an "
              "older version) exported as null", file=sys.stderr)
    if report.loose_kinds:
        print(f"vantage journal export: note: {', '.join(report.loose_kinds)} entries that do not fit the protocol's "
              "schema (an older version's) got a permissive schema", file=sys.stderr)
    print(report.summary(args.path, args.mcap))
    return 0


def _journal_recover(args) -> int:
    from mission.journal import recover

    report = recover(args.src, args.dst)
    print(report.summary(args.src, args.dst))
    return 0


# -- scenarios ----------------------------------------------------------------------------------

_EXPECT = {
    "replanned": ("plan", lambda m: m["state"] == "proposed"),
    "held": ("event", lambda m: m["kind"] == "safety_hold"),
    "plan_approved": ("plan", lambda m: m["state"] == "approved"),
    "landed": ("state", lambda m: m["state"] == "done"),
    "executing": ("state", lambda m: m["state"] == "executing"),
    "awaiting_approval": ("state", lambda m: m["state"] == "awaiting_approval"),
    "failed": ("state", lambda m: m["state"] == "failed"),
}


def _scenario(args) -> int:
    try:
        spec = tomllib.loads(Path(args.file).read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ScenarioError(f"cannot read scenario {args.file}: {e}") from None
    results = run_scenario(spec, base=Path(args.file).parent)
    failed = [r for r in results if not r[1]]
    for text, ok in results:
        print(f"{'ok  ' if ok else 'FAIL'} {text}")
    print(f"{len(results) - len(failed)} of {len(results)} steps held")
    return 1 if failed else 0


def run_scenario(spec: dict, base: Path = Path("."), out=None) -> list[tuple[str, bool]]:
    """Run a scenario (docs/deployment.md): returns ``(step, held)`` per step; stops
    at the first expectation that fails."""
    import numpy as np

    from mission import protocol as P
    from mission.scenes import load_scene
    from mission.stack import MissionStack
    from planner.scene import encode_occupancy

    scene = load_scene(str(base / spec["scene"]) if (base / spec.get("scene", "")).is_file() else spec["scene"])
    results = []
    with MissionStack(scene, approval=spec.get("approve", "operator"), speedup=float(spec.get("speedup", 4)),
                      hold_seconds=float(spec.get("hold", 1.0))) as stack:
        client = stack.client
        marks = {"plan": 0, "state": 0, "event": 0}  # where expectations start looking
        blocked = np.array(scene.blocked)
        for k, step in enumerate(spec.get("steps", [])):
            label = f"step {k + 1}: " + ", ".join(f"{a}={b}" for a, b in step.items())
            if "publish" in step:
                what = step["publish"]
                if what == "scene":
                    stack.publish_scene()
                elif what == "map":
                    for cell in step.get("block", []):
                        blocked[tuple(cell)] = True
                    for cell in step.get("free", []):
                        blocked[tuple(cell)] = False
                    fields, _, _ = P.scene_to_payload(scene)
                    fields["occupancy"] = encode_occupancy(blocked)
                    client.publish("map", P.map_to_payload(fields))
                elif what == "poi":
                    client.publish("poi", {"format": "vantage.poi/1", "position": step["position"],
                                           **({"facing": step["facing"]} if "facing" in step else {})})
                elif what == "pose":
                    client.publish("pose", {"format": "vantage.pose/1", "position": step["position"]})
                elif what == "raw":
                    client.publish(step["topic"], step["payload"].encode())
                else:
                    raise ScenarioError(f"{label}: unknown publish {what!r}")
                results.append((label, True))
            elif "command" in step:
                plan_id = step.get("plan_id")
                if plan_id == "latest" or (plan_id is None and step["command"] in ("approve", "reject")):
                    latest = [p for p in client.plans if p["state"] == "proposed"]
                    plan_id = latest[-1]["id"] if latest else None
                reply = client.command(step["command"], plan_id)
                ok = reply["ok"] == step.get("ok", True)
                results.append((f"{label} -> {reply.get('reason') or 'ok'}", ok))
            elif "expect" in step:
                name = step["expect"]
                if name not in _EXPECT:
                    raise ScenarioError(f"{label}: unknown expectation; known: {', '.join(_EXPECT)}")
                kind, pred = _EXPECT[name]
                within = float(step.get("within", 30))
                if step.get("not"):
                    time.sleep(within)
                    target = {"plan": client.plans, "state": client.states, "event": client.events}[kind]
                    ok = not any(pred(m) for m in target[marks[kind]:])
                else:
                    try:
                        client.wait(kind, pred, within, since=marks[kind])
                        ok = True
                    except TimeoutError:
                        ok = False
                results.append((label, ok))
                if not ok:
                    break
            elif "wait" in step:
                time.sleep(float(step["wait"]))
                results.append((label, True))
            else:
                raise ScenarioError(f"{label}: a step needs publish, command, expect or wait")
            if "expect" not in step:  # expectations look from the last action on
                marks = {"plan": len(client.plans), "state": len(client.states), "event": len(client.events)}
            if out:
                out(results[-1])
    return results
