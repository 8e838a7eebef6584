"""Mission service latency: map published -> plan published, and the state rate while planning.

    python -m bench.service_latency [--updates 50] [--worker process|thread] [--algorithm approx]

For the bundled demo-2d scene and a 100x100 2-D scene: the service runs in this process
(its own thread and loop) behind real Zenoh sessions on 127.0.0.1; each update toggles one
obstacle cell away from the start, so every map is new and replans. Prints median and p99
latency (ms) over the updates and the state topic's measured rate against its setting.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from mission import protocol as P
from mission.scenes import load_scene
from mission.testing import MissionClient, ServiceThread, free_tcp_port, service_config
from planner.scene import scene_from_dict


def big_scene(n: int = 100):
    rng = np.random.default_rng(1)
    blocked = rng.random((n, n)) < 0.12
    blocked[:3, :3] = False
    return scene_from_dict({"format": "vantage.scene/1", "resolution": 0.25,
                            "occupancy": ["".join("#" if b else "." for b in row) for row in blocked],
                            "start": [1, 1], "connectivity": 8, "poi": {"position": [12.0, 12.0]}})


def measure(scene, updates: int, worker: str, algorithm: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = service_config(str(Path(tmp) / "j.sqlite"), f"udpin://127.0.0.1:{free_tcp_port()}", worker=worker)
        cfg.planner.algorithm = algorithm
        cfg.vehicle.connect_timeout = 1.0
        with ServiceThread(cfg), MissionClient(cfg.prefix, cfg.zenoh.listen) as c:
            c.wait_service()
            fields, poi, _ = P.scene_to_payload(scene)
            c.publish("poi", P.poi_to_payload(poi))
            time.sleep(0.3)
            blocked = np.array(scene.blocked)
            free = [tuple(x) for x in np.argwhere(~blocked) if sum(x) > 8]
            toggle = free[len(free) // 2]
            latencies = []
            t_start, s_start = time.monotonic(), len(c.states)
            for k in range(updates + 1):
                blocked[toggle] = not blocked[toggle]
                fields["occupancy"] = ["".join("#" if b else "." for b in row) for row in blocked]
                mark = len(c.plans)
                t0 = time.monotonic()
                c.publish("map", P.map_to_payload(fields, binary=blocked.size > 2000))
                plan = c.wait("plan", lambda p: p["state"] == "proposed", 60, since=mark)
                if k > 0:  # the first includes a connect attempt to the (absent) vehicle
                    latencies.append((plan["_received"] - t0) * 1000)
            elapsed = time.monotonic() - t_start
            rate = (len(c.states) - s_start) / elapsed
    lat = sorted(latencies)
    return {"median_ms": statistics.median(lat), "p99_ms": lat[min(len(lat) - 1, int(0.99 * len(lat)))],
            "state_rate": rate, "state_rate_set": cfg.mission.state_rate, "updates": len(lat)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--updates", type=int, default=50)
    ap.add_argument("--worker", default="process", choices=("process", "thread"))
    ap.add_argument("--algorithm", default="approx")
    args = ap.parse_args(argv)
    for name, scene in (("demo-2d", load_scene("demo-2d")), ("100x100", big_scene())):
        r = measure(scene, args.updates, args.worker, args.algorithm)
        print(f"{name:8s} map->plan median {r['median_ms']:7.1f} ms  p99 {r['p99_ms']:7.1f} ms  "
              f"state rate {r['state_rate']:.2f}/s (set {r['state_rate_set']:g}/s)  "
              f"[{r['updates']} updates, {args.worker} worker, {args.algorithm}]", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
