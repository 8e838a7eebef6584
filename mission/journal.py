"""The mission journal: an append-only SQLite file that loses nothing.

Every entry (a scene revision, a plan, a command and its reply, a state transition, a
vehicle event, a refused message) is one row, committed with ``synchronous=FULL`` in
WAL mode before the service acts on it or publishes it, so a ``kill -9`` loses no
entry that was ever published. Large objects (maps, rewards) are stored once in a
``blobs`` table keyed by their SHA-256; entries refer to them by hash.

Example
-------
>>> import tempfile, os
>>> with Journal(os.path.join(tempfile.mkdtemp(), "j.sqlite")) as j:
...     entry = j.append("state", {"to": "idle"})
...     [e["kind"] for e in j.entries()]
['state']
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
from pathlib import Path

__all__ = ["Journal"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS entries (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    time REAL NOT NULL,
    kind TEXT NOT NULL,
    data TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS blobs (
    hash TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    data TEXT NOT NULL
);
"""


class Journal:
    """An append-only journal in one SQLite file.

    Parameters
    ----------
    path : str or Path
        The file; created with its folder when missing.

    Entries are dicts ``{"seq", "time", "kind", "data"}``; ``seq`` rises by one per
    entry, ``time`` is Unix seconds. Thread-safe.
    """

    def __init__(self, path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None

    def append(self, kind: str, data: dict) -> dict:
        """Write one entry and make it durable before returning it."""
        now = time.time()
        text = json.dumps(data, separators=(",", ":"), sort_keys=True, default=_default)
        with self._lock:
            cur = self._db.execute("INSERT INTO entries (time, kind, data) VALUES (?, ?, ?)", (now, kind, text))
            seq = cur.lastrowid
        return {"seq": seq, "time": now, "kind": kind, "data": json.loads(text)}

    def put_blob(self, kind: str, obj) -> str:
        """Store ``obj`` (JSON-able) once; return its hash (hex SHA-256)."""
        text = json.dumps(obj, separators=(",", ":"), sort_keys=True, default=_default)
        digest = hashlib.sha256(text.encode()).hexdigest()
        with self._lock:
            self._db.execute("INSERT OR IGNORE INTO blobs (hash, kind, data) VALUES (?, ?, ?)", (digest, kind, text))
        return digest

    def blob(self, digest: str):
        with self._lock:
            row = self._db.execute("SELECT data FROM blobs WHERE hash = ?", (digest,)).fetchone()
        if row is None:
            raise KeyError(digest)
        return json.loads(row[0])

    def blob_count(self) -> int:
        with self._lock:
            return self._db.execute("SELECT COUNT(*) FROM blobs").fetchone()[0]

    def entries(self, kind: str | None = None, since: int = 0) -> list[dict]:
        """Entries with ``seq > since``, oldest first, optionally of one kind."""
        query = "SELECT seq, time, kind, data FROM entries WHERE seq > ?"
        params: list = [since]
        if kind is not None:
            query += " AND kind = ?"
            params.append(kind)
        with self._lock:
            rows = self._db.execute(query + " ORDER BY seq", params).fetchall()
        return [{"seq": s, "time": t, "kind": k, "data": json.loads(d)} for s, t, k, d in rows]

    def last(self, kind: str) -> dict | None:
        with self._lock:
            row = self._db.execute(
                "SELECT seq, time, kind, data FROM entries WHERE kind = ? ORDER BY seq DESC LIMIT 1", (kind,)
            ).fetchone()
        if row is None:
            return None
        return {"seq": row[0], "time": row[1], "kind": row[2], "data": json.loads(row[3])}


def _default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"not JSON-able: {type(obj).__name__}")
