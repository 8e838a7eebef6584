"""Mission service latency: map published -> plan published, and the state rate while planning.

    python -m bench.service_latency [--updates 50] [--worker process|thread] [--algorithm approx]
                                    [--idle 3] [--stages] [--tls off|on|both] [--improve on|off|both]

For the bundled demo-2d scene and a 100x100 2-D scene: the service runs in this process
(its own thread and loop) behind real Zenoh sessions on 127.0.0.1. Each update blocks a
different free cell away from the start (the previous one is freed again), so every map
is new: nothing cached from an earlier update can answer it. Prints median and p99
latency (ms) over the updates; then the same for ``replan`` commands on an unchanged map
(query sent -> plan received), where the worker's cached viewpoint quality is reused.

State rate: only the steady-rate messages count (``periodic`` true; a transition sends an
extra one, which is not the rate). It is measured twice, from the receive times: idle
(``--idle`` seconds with nothing to plan) and during the updates (published back to back,
so the service is planning most of the time; the share of periodic messages that say
``planning`` is printed). For each: messages per second over the window, and the gaps
between consecutive periodic messages (median, p99, max, ms). The rate holds when it is
within 10% of ``mission.state_rate`` while planning (issue 5's target).

``--improve both`` measures each scene with the anytime improvement off
(``planner.improve_seconds = 0``) and on (its default), alternating rounds, and the ratio of
the medians (issue 14: the time to the first plan unchanged); then demo-2d published once to
a fresh service with 60 s of improvement, three times: when the first proposal came, when
exact's better plan replaced it, and the gap proven by 10 s.

``--tls on`` runs the service secured as ``vantage security init`` makes it (mutual TLS,
access rules; docs/security.md) with the client a feeder and operator; ``--tls both``
measures each scene with TLS off and on, alternating rounds of the updates so that both
see the same machine load, and prints the ratio of the medians.

``--stages`` also splits the latency by the journal's timestamps: publish -> scene entry
(decode, validation, map blob), scene -> planning entry (the planning scene, its revision),
planning -> plan entry (hand-off to the worker and back; the worker's own time apart),
plan entry -> received.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from mission import protocol as P
from mission.client import MissionClient
from mission.scenes import load_scene
from mission.stack import ServiceThread, free_tcp_port, service_config
from planner.scene import encode_occupancy, scene_from_dict


def big_scene(n: int = 100):
    rng = np.random.default_rng(1)
    blocked = rng.random((n, n)) < 0.12
    blocked[:3, :3] = False
    return scene_from_dict({"format": "vantage.scene/1", "resolution": 0.25,
                            "occupancy": encode_occupancy(blocked),
                            "start": [1, 1], "connectivity": 8, "poi": {"position": [12.0, 12.0]}})


def _pct(values, q: float) -> float:
    v = sorted(values)
    return v[min(len(v) - 1, int(q * len(v)))]


def state_rate(states: list[dict]) -> dict:
    """Rate and inter-arrival gaps of the periodic ``state`` messages in ``states``."""
    periodic = [s for s in states if s.get("periodic")]
    t = [s["_received"] for s in periodic]
    gaps = np.diff(t) * 1000 if len(t) > 1 else np.array([0.0])
    span = t[-1] - t[0] if len(t) > 1 else float("nan")
    return {"rate": (len(t) - 1) / span if len(t) > 1 else float("nan"), "messages": len(t),
            "extra": len(states) - len(periodic), "gap_median_ms": float(np.median(gaps)),
            "gap_p99_ms": float(_pct(gaps, 0.99)), "gap_max_ms": float(gaps.max()),
            "planning_share": sum(bool(s.get("planning")) for s in periodic) / max(1, len(periodic))}


def _secured(cfg, tmp: str):
    """``cfg`` secured as ``vantage security init`` would, and the client's credentials."""
    from mission.config import load_config
    from mission.pki import init_security

    site = Path(tmp) / "site"
    init_security(site, {"bench": ["feeder", "operator"]})
    cfg.security = load_config(site / "service" / "service.toml").security
    cfg.zenoh.listen = [f"tls/127.0.0.1:{free_tcp_port()}"]
    return load_config(site / "bench" / "vantage.toml").security


def measure(scene, updates: int, worker: str, algorithm: str, idle: float = 3.0, tls: bool = False,
            improve_seconds: float | None = None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = service_config(str(Path(tmp) / "j.sqlite"), f"udpin://127.0.0.1:{free_tcp_port()}", worker=worker)
        cfg.planner.algorithm = algorithm
        if improve_seconds is not None:
            cfg.planner.improve_seconds = improve_seconds
        cfg.vehicle.connect_timeout = 1.0
        client_security = _secured(cfg, tmp) if tls else None
        with ServiceThread(cfg), MissionClient(cfg.prefix, cfg.zenoh.listen, security=client_security) as c:
            c.wait_service()
            fields, poi, _ = P.scene_to_payload(scene)
            c.publish("poi", P.poi_to_payload(poi))
            time.sleep(1.5)  # past the first (failing) connect attempt to the absent vehicle
            s0 = len(c.states)
            time.sleep(idle)
            idle_rate = state_rate(c.states[s0:])
            blocked = np.array(scene.blocked)
            free = [tuple(x) for x in np.argwhere(~blocked) if sum(x) > 8]
            step = max(1, len(free) // (updates + 1))
            latencies, stages = [], []
            s_start = len(c.states)
            for k in range(updates + 1):
                cell = free[(k * step) % len(free)]
                blocked[cell] = True
                fields["occupancy"] = encode_occupancy(blocked)
                blocked[cell] = False
                payload = P.map_to_payload(fields, binary=blocked.size > 2000)
                mark, mark_events = len(c.plans), len(c.events)
                t0, wall0 = time.monotonic(), time.time()
                c.publish("map", payload)
                plan = c.wait("plan", lambda p: p["state"] == "proposed", 60, since=mark)
                if k == 0:  # the first map also builds the start-up caches
                    continue
                latencies.append((plan["_received"] - t0) * 1000)
                c.wait_event("plan", timeout=5, since=mark_events)
                first = {}
                for e in c.events[mark_events:]:
                    first.setdefault(e["kind"], e)
                received = wall0 + (plan["_received"] - t0)
                worker_s = first["plan"]["data"]["stats"].get("service_planning_s", 0.0)
                stages.append((first["scene"]["time"] - wall0, first["planning"]["time"] - first["scene"]["time"],
                               first["plan"]["time"] - first["planning"]["time"] - worker_s, worker_s,
                               received - first["plan"]["time"]))
            planning_rate = state_rate(c.states[s_start:])
            # the same map again (a `replan` command; likewise a vehicle that left its plan):
            # the worker's cached viewpoint quality answers the line-of-sight part
            replans = []
            for _ in range(max(5, updates // 2)):
                mark = len(c.plans)
                t0 = time.monotonic()
                assert c.command("replan")["ok"]
                plan = c.wait("plan", lambda p: p["state"] == "proposed", 60, since=mark)
                replans.append((plan["_received"] - t0) * 1000)
    return {"median_ms": statistics.median(latencies), "p99_ms": _pct(latencies, 0.99), "updates": len(latencies),
            "latencies": latencies, "replan_list": replans,
            "replan_median_ms": statistics.median(replans), "replan_p99_ms": _pct(replans, 0.99),
            "replans": len(replans),
            "idle": idle_rate, "planning": planning_rate, "state_rate_set": cfg.mission.state_rate,
            "stages_ms": {name: float(np.median(col) * 1000) for name, col in zip(
                ("publish->scene", "scene->planning", "hand-off", "worker", "plan->received"), np.array(stages).T)}}


def _rate_line(label: str, r: dict, target: float) -> str:
    return (f"  state {label:8s} {r['rate']:5.2f}/s ({(r['rate'] / target - 1) * 100:+5.1f}%), gaps median "
            f"{r['gap_median_ms']:6.1f} p99 {r['gap_p99_ms']:6.1f} max {r['gap_max_ms']:6.1f} ms, "
            f"{r['messages']} periodic + {r['extra']} at transitions, {r['planning_share'] * 100:3.0f}% planning")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--updates", type=int, default=50)
    ap.add_argument("--worker", default="process", choices=("process", "thread"))
    ap.add_argument("--algorithm", default="approx")
    ap.add_argument("--idle", type=float, default=3.0, help="seconds of idle state messages to compare with")
    ap.add_argument("--stages", action="store_true", help="also print where the latency goes")
    ap.add_argument("--tls", choices=("off", "on", "both"), default="off",
                    help="the service secured with mutual TLS and access rules; both: off and on, compared")
    ap.add_argument("--improve", choices=("on", "off", "both"), default="on",
                    help="the anytime improvement (planner.improve_seconds, default 10 s) on or off; both: compared, "
                    "and the time the demo-2d proposal takes to reach exact's answer")
    args = ap.parse_args(argv)
    if args.tls == "both":
        return _compare(args, "TLS", lambda on: {"tls": on})
    if args.improve == "both":
        _compare(args, "improvement", lambda on: {"improve_seconds": None if on else 0.0, "tls": args.tls == "on"})
        return _to_optimum(args)
    for name, scene in (("demo-2d", load_scene("demo-2d")), ("100x100", big_scene())):
        r = measure(scene, args.updates, args.worker, args.algorithm, args.idle, tls=args.tls == "on",
                    improve_seconds=0.0 if args.improve == "off" else None)
        target = r["state_rate_set"]
        holds = abs(r["planning"]["rate"] / target - 1) <= 0.10
        print(f"{name:8s} map->plan median {r['median_ms']:7.1f} ms  p99 {r['p99_ms']:7.1f} ms  "
              f"[{r['updates']} updates, {args.worker} worker, {args.algorithm}]", flush=True)
        print(f"  replan (same map) median {r['replan_median_ms']:7.1f} ms  p99 {r['replan_p99_ms']:7.1f} ms  "
              f"[{r['replans']} replan commands]")
        print(_rate_line("idle", r["idle"], target))
        print(_rate_line("planning", r["planning"], target)
              + f"  -> {'holds' if holds else 'DOES NOT hold'} within 10% of {target:g}/s", flush=True)
        if args.stages:
            print("  stages (median ms): " + ", ".join(f"{k} {v:.1f}" for k, v in r["stages_ms"].items()))
    return 0


def _compare(args, what: str, options, rounds: int = 3) -> int:
    """``what`` off and on (``options(on)``: :func:`measure`'s keywords), in alternating
    rounds of ``updates / rounds`` each, so that both see the same load; the medians of
    every latency measured."""
    for name, scene in (("demo-2d", load_scene("demo-2d")), ("100x100", big_scene())):
        per = max(5, args.updates // rounds)
        got = {False: ([], []), True: ([], [])}
        for _ in range(rounds):
            for on in (False, True):
                r = measure(scene, per, args.worker, args.algorithm, idle=0.5, **options(on))
                got[on][0].extend(r["latencies"])
                got[on][1].extend(r["replan_list"])
        off, on = (statistics.median(got[t][0]) for t in (False, True))
        roff, ron = (statistics.median(got[t][1]) for t in (False, True))
        print(f"{name:8s} map->plan median: {what} off {off:7.1f} ms, on {on:7.1f} ms, ratio {on / off:5.2f}  "
              f"[{len(got[False][0])}+{len(got[True][0])} updates, {args.worker} worker]", flush=True)
        print(f"  replan (same map) median: {what} off {roff:7.1f} ms, on {ron:7.1f} ms, ratio {ron / roff:5.2f}  "
              f"[{len(got[False][1])}+{len(got[True][1])} replans]", flush=True)
    return 0


def _to_optimum(args, budget: float = 60.0, runs: int = 3) -> int:
    """demo-2d published once to a fresh service with ``budget`` seconds of improvement:
    the time from the map to the first proposal (approx's), to the replacement (exact's,
    if it comes within the budget), and the gap the search had proven by 10 s."""
    scene = load_scene("demo-2d")
    rows = []
    for _ in range(runs):
        with tempfile.TemporaryDirectory() as tmp:
            cfg = service_config(str(Path(tmp) / "j.sqlite"), f"udpin://127.0.0.1:{free_tcp_port()}",
                                 worker=args.worker)
            cfg.planner.improve_seconds = budget
            cfg.vehicle.connect_timeout = 1.0
            with ServiceThread(cfg), MissionClient(cfg.prefix, cfg.zenoh.listen) as c:
                c.wait_service()
                fields, poi, _ = P.scene_to_payload(scene)
                c.publish("poi", P.poi_to_payload(poi))
                time.sleep(1.5)
                t0 = time.monotonic()
                c.publish("map", P.map_to_payload(fields))
                first = c.wait("plan", lambda p: p["state"] == "proposed", 60)
                t_first = first["_received"] - t0
                first_id = first["id"]
                try:
                    better = c.wait("plan", lambda p, old=first_id: p["state"] == "proposed" and p["id"] != old,
                                    budget + 15)
                except TimeoutError:  # none came within the budget
                    better = None
                reports = [s["improving"] for s in c.states if s.get("improving") and s["_received"] - t0 <= 10.0
                           and s["improving"].get("gap") is not None]
                gap_10 = reports[-1]["gap"] if reports else None
                if better is not None and better["stats"].get("proven") and better["_received"] - t0 <= 10.0:
                    gap_10 = 0.0  # proven by then (the search reports no progress once it is done)
                rows.append((t_first, better["_received"] - t0 if better else None,
                             better["utility"] / first["utility"] - 1 if better else None,
                             bool(better and better["stats"].get("proven")), gap_10))
    for t_first, t_better, gain, proven, gap_10 in rows:
        line = f"demo-2d  first proposal {1000 * t_first:7.1f} ms; "
        if t_better is None:
            line += f"no replacement within {budget:g} s"
        else:
            how = "proven" if proven else "unproven"
            line += f"replaced after {t_better:5.1f} s (utility {100 * gain:+.2f}%, {how})"
        line += f"; gap at 10 s {'-' if gap_10 is None else f'{100 * gap_10:.1f}%'}"
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
