"""How big the journal grows when many distinct maps are published (docs/reliability.md).

Makes the journal calls the service makes per accepted map (``put_blob("map", ...)``,
then a ``scene`` entry referring to it) for N distinct W x W maps, and prints the file's
size at the end and its largest size on the way (the file plus its ``-wal``)::

    python -m bench.journal_growth --maps 200 --size 300

Run it with an older checkout first on PYTHONPATH to get the "before" figure (its
Journal takes no retention settings; they are then ignored).
"""

from __future__ import annotations

import argparse
import inspect
import os
import tempfile
import time
from pathlib import Path


def distinct_map(k: int, size: int) -> dict:
    """A size x size map in the scene format; map ``k`` has a wall at a place of its own."""
    rows = []
    for r in range(size):
        row = ["."] * size
        if r == k % size:
            for c in range(k // size % size, size, 7):
                row[c] = "#"
        rows.append("".join(row))
    return {"format": "vantage.scene/1", "resolution": 0.5, "occupancy": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--maps", type=int, default=200)
    ap.add_argument("--size", type=int, default=300, help="map side, cells")
    ap.add_argument("--keep-scenes", type=int, default=None, help="journal.keep_scenes (default: the default)")
    ap.add_argument("--prune-every", type=int, default=None, help="journal.prune_every (default: the default)")
    args = ap.parse_args(argv)

    from mission.journal import Journal

    options = {}
    params = inspect.signature(Journal).parameters
    for name in ("keep_scenes", "prune_every"):
        value = getattr(args, name)
        if value is not None and name in params:
            options[name] = value
    folder = Path(tempfile.mkdtemp(prefix="vantage-growth-"))
    path = folder / "journal.sqlite"
    wal = folder / "journal.sqlite-wal"
    peak = 0
    t0 = time.perf_counter()
    with Journal(path, **options) as j:
        for k in range(args.maps):
            digest = j.put_blob("map", distinct_map(k, args.size))
            j.append("scene", {"changed": ["map"], "map": digest, "rewards": None, "poi": None})
            peak = max(peak, path.stat().st_size + (wal.stat().st_size if wal.exists() else 0))
        entries, blobs = len(j.entries("scene")), j.blob_count()
    elapsed = time.perf_counter() - t0
    size = path.stat().st_size
    retention = ", ".join(f"{k}={getattr(j, k)}" for k in ("keep_scenes", "prune_every") if hasattr(j, k))
    one = len(str(distinct_map(0, args.size)["occupancy"]))
    print(f"{args.maps} distinct {args.size}x{args.size} maps (~{one / 1e3:.0f} kB each), "
          f"{retention or 'no retention settings'}: scene entries {entries}, blobs stored {blobs}, "
          f"journal {size / 1e6:.1f} MB at the end, {peak / 1e6:.1f} MB at most (with -wal), {elapsed:.1f} s")
    for p in folder.iterdir():
        os.remove(p)
    folder.rmdir()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
