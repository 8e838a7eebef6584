"""The mission journal: an append-only SQLite file that loses nothing.

Every entry (a scene revision, a plan, a command and its reply, a state transition, a
vehicle event, a refused message) is one row, committed with ``synchronous=FULL`` in
WAL mode before the service acts on it or publishes it, so a ``kill -9`` loses no
entry that was ever published. Entries are strict JSON (RFC 8259: no NaN or Infinity).
Large objects (maps, rewards) are stored once in a ``blobs`` table keyed by their
SHA-256; entries refer to them by hash. Old blobs are pruned (the blobs of the last
``keep_scenes`` scene entries and of an approved plan stay); an entry whose blob was
pruned still reads back, and :meth:`Journal.blob` says the blob was pruned.

A journal is checked (``PRAGMA quick_check``) whenever it is opened; a damaged one
raises :class:`JournalError` with one line saying what is wrong and how to recover
(:func:`recover` copies every readable entry into a new journal). Readers open the file
read-only (``Journal(path, readonly=True)``) and never create or change a file.
docs/reliability.md ("The journal") describes the policy and the failure behaviour.

Example
-------
>>> import tempfile, os
>>> with Journal(os.path.join(tempfile.mkdtemp(), "j.sqlite")) as j:
...     entry = j.append("state", {"to": "idle"})
...     [e["kind"] for e in j.entries()]
['state']
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import shutil
import sqlite3
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import quote

from planner.errors import VantageError

__all__ = ["Journal", "JournalError", "JournalValueError", "BlobPruned", "Recovery", "recover", "strict_json",
           "KEEP_SCENES", "PRUNE_EVERY"]

#: Defaults of ``journal.keep_scenes`` and ``journal.prune_every`` (mission/config.py).
KEEP_SCENES = 20
PRUNE_EVERY = 10

_SQLITE_MAGIC = b"SQLite format 3\x00"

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
CREATE TABLE IF NOT EXISTS gone_blobs (
    hash TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    bytes INTEGER NOT NULL,
    time REAL NOT NULL,
    reason TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS entries_kind ON entries (kind, seq);
"""


class JournalError(VantageError):
    """The journal cannot be used: missing, empty, damaged or not a journal (one line)."""

    exit_code = 2


class JournalValueError(ValueError):
    """An entry or blob that is not strict JSON (a NaN or an infinity), naming where."""


class BlobPruned(KeyError):
    """The blob existed but is gone: pruned by the retention policy, or lost in a recovery."""

    def __init__(self, digest: str, kind: str, reason: str):
        self.digest, self.kind, self.reason = digest, kind, reason
        super().__init__(digest)

    def __str__(self) -> str:
        return f"blob {self.digest} ({self.kind}) was {self.reason}"


def _recover_hint(path) -> str:
    return f"move it aside, or `vantage journal recover {path} NEW` to salvage the readable entries"


def _one_line(text) -> str:
    return " ".join(str(text).split())


class Journal:
    """An append-only journal in one SQLite file.

    Parameters
    ----------
    path : str or Path
        The file; for a writer created with its folder when missing.
    readonly : bool
        Open for reading only (SQLite ``mode=ro``): the file must exist and is never
        changed; :meth:`append` and :meth:`put_blob` are refused.
    keep_scenes : int
        Blobs referenced by the last this many ``scene`` entries are never pruned.
    prune_every : int
        Prune after this many new blobs (a put of a blob already stored does not count).

    Raises
    ------
    JournalError
        The file is missing or empty (readers), not SQLite, damaged (``quick_check``),
        or an SQLite file that is not a journal.

    Entries are dicts ``{"seq", "time", "kind", "data"}``; ``seq`` rises by one per
    entry, ``time`` is Unix seconds. An entry whose stored text does not parse has
    ``data`` None and an ``error``. Thread-safe.

    Attributes
    ----------
    created : bool
        A writer found no file and made a new journal.
    was_empty : bool
        A writer found a 0-byte file where a journal was expected (its history is gone).
    """

    def __init__(self, path, *, readonly: bool = False, keep_scenes: int = KEEP_SCENES,
                 prune_every: int = PRUNE_EVERY):
        self.path = Path(path)
        self.readonly = readonly
        self.keep_scenes = int(keep_scenes)
        self.prune_every = int(prune_every)
        self.created = False
        self.was_empty = False
        self._lock = threading.Lock()
        self._new_blobs = 0
        self._unreferenced: set[str] = set()  # put since the last scene entry: not prunable yet
        self._db = None
        _check_file(self.path, readonly)
        if not readonly:
            self.created = not self.path.exists()
            self.was_empty = not self.created and self.path.stat().st_size == 0
        try:
            if readonly:
                self._db = _connect_readonly(self.path)
                _quick_check(self._db, self.path)
            else:
                self._db = self._connect_writer()
            self._tables = _tables(self._db)
            if (readonly or self._tables) and "entries" not in self._tables:  # a new file has no tables yet
                raise JournalError(f"{self.path} is an SQLite file but not a Vantage journal (no entries table)")
            if not readonly:
                self._db.executescript(_SCHEMA)
                self._tables = _tables(self._db)
        except sqlite3.Error as e:
            self._close_quietly()
            raise _damaged(self.path, e) from None
        except BaseException:
            self._close_quietly()
            raise

    def _connect_writer(self):
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise JournalError(f"cannot create the journal's folder {self.path.parent}: {e.strerror}") from None
        folder = self.path.resolve().parent
        if not os.access(folder, os.W_OK | os.X_OK):
            raise JournalError(f"cannot write journal {self.path}: its folder {str(folder)!r} is not writable "
                               "(SQLite keeps the journal's -wal and -shm files beside it)")
        try:
            db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        except sqlite3.Error as e:
            raise JournalError(f"cannot open journal {self.path}: {e}") from None
        try:
            # the integrity check comes first: nothing is written to a damaged file
            _quick_check(db, self.path)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=FULL")
            db.execute("PRAGMA journal_size_limit=8388608")  # the -wal file shrinks back after a checkpoint
        except BaseException:
            db.close()
            raise
        return db

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _close_quietly(self) -> None:
        if self._db is not None:
            with contextlib.suppress(sqlite3.Error):
                self._db.close()
            self._db = None

    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None

    def _read(self, query: str, params=()) -> list:
        """Rows of a query; a damage found only now is a :class:`JournalError` too."""
        try:
            with self._lock:
                return self._db.execute(query, params).fetchall()
        except sqlite3.DatabaseError as e:
            raise _damaged(self.path, e) from None

    # -- writing ------------------------------------------------------------------------------
    def _writable(self) -> None:
        if self.readonly:
            raise JournalError(f"journal {self.path} is open read-only")

    def append(self, kind: str, data: dict) -> dict:
        """Write one entry and make it durable before returning it.

        Raises
        ------
        JournalValueError
            ``data`` holds a NaN or an infinity (the journal is strict JSON).
        """
        self._writable()
        now = time.time()
        text = _dumps(data, f"journal entry {kind!r}")
        with self._lock:
            cur = self._db.execute("INSERT INTO entries (time, kind, data) VALUES (?, ?, ?)", (now, kind, text))
            seq = cur.lastrowid
            if kind == "scene":
                self._unreferenced.clear()
        return {"seq": seq, "time": now, "kind": kind, "data": json.loads(text)}

    def put_blob(self, kind: str, obj) -> str:
        """Store ``obj`` (JSON-able) once; return its hash (hex SHA-256 of its JSON text).

        Every ``prune_every`` new blobs, blobs no longer needed are pruned (:meth:`prune`).
        """
        self._writable()
        text = _dumps(obj, f"journal blob {kind!r}")
        digest = hashlib.sha256(text.encode()).hexdigest()
        with self._lock:
            cur = self._db.execute("INSERT OR IGNORE INTO blobs (hash, kind, data) VALUES (?, ?, ?)",
                                   (digest, kind, text))
            self._unreferenced.add(digest)
            if cur.rowcount:
                self._db.execute("DELETE FROM gone_blobs WHERE hash = ?", (digest,))
                self._new_blobs += 1
                if self._new_blobs >= self.prune_every:
                    self._prune_locked()
        return digest

    def prune(self) -> int:
        """Delete the blobs no longer needed; return how many went.

        Kept: the blobs referenced by the last ``keep_scenes`` ``scene`` entries, those
        of the scene a plan still ``approved`` (being flown) was planned on, and those
        put since the last ``scene`` entry (about to be referenced). Each pruned blob is
        remembered (hash, kind, size, time) in ``gone_blobs``; no entry is touched.
        """
        self._writable()
        with self._lock:
            return self._prune_locked()

    def _prune_locked(self) -> int:
        self._new_blobs = 0
        db = self._db
        keep = set(self._unreferenced)
        for (text,) in db.execute("SELECT data FROM entries WHERE kind = 'scene' ORDER BY seq DESC LIMIT ?",
                                  (self.keep_scenes,)):
            keep.update(_scene_hashes(text))
        latest: dict[str, str] = {}
        for (text,) in db.execute("SELECT data FROM entries WHERE kind = 'plan_state' ORDER BY seq"):
            d = _loads(text)[0]
            if isinstance(d, dict) and isinstance(d.get("id"), str):
                latest[d["id"]] = d.get("state")
        for plan_id in (p for p, state in latest.items() if state == "approved"):
            needle = json.dumps({"id": plan_id}, separators=(",", ":"))[1:-1]
            row = db.execute("SELECT seq FROM entries WHERE kind = 'plan' AND instr(data, ?) > 0 "
                             "ORDER BY seq DESC LIMIT 1", (needle,)).fetchone()
            if row is None:
                continue
            scene = db.execute("SELECT data FROM entries WHERE kind = 'scene' AND seq < ? ORDER BY seq DESC LIMIT 1",
                               (row[0],)).fetchone()
            if scene is not None:
                keep.update(_scene_hashes(scene[0]))
        keep.discard(None)
        marks = ",".join("?" * len(keep)) or "NULL"
        db.execute("BEGIN IMMEDIATE")
        try:
            db.execute("INSERT OR REPLACE INTO gone_blobs (hash, kind, bytes, time, reason) "
                       f"SELECT hash, kind, length(data), ?, 'pruned' FROM blobs WHERE hash NOT IN ({marks})",
                       (time.time(), *keep))
            gone = db.execute(f"DELETE FROM blobs WHERE hash NOT IN ({marks})", tuple(keep)).rowcount
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise
        return gone

    # -- reading ------------------------------------------------------------------------------
    def blob(self, digest: str):
        """The stored object.

        Raises
        ------
        BlobPruned
            It was pruned (or lost in a recovery); the message says which.
        KeyError
            No blob with this hash was ever stored here.
        """
        rows = self._read("SELECT data FROM blobs WHERE hash = ?", (digest,))
        if rows:
            return _loads(rows[0][0])[0]
        gone = self.blob_gone(digest)
        if gone is not None:
            raise BlobPruned(digest, *gone)
        raise KeyError(digest)

    def blob_gone(self, digest: str) -> tuple[str, str] | None:
        """``(kind, reason)`` of a blob that was pruned or lost, else None."""
        if "gone_blobs" not in self._tables:
            return None
        rows = self._read("SELECT kind, reason FROM gone_blobs WHERE hash = ?", (digest,))
        if not rows:
            return None
        kind, reason = rows[0]
        return kind, ("pruned by the journal's retention policy" if reason == "pruned" else reason)

    def has_blob(self, digest: str) -> bool:
        return bool(self._read("SELECT 1 FROM blobs WHERE hash = ?", (digest,)))

    def blob_count(self) -> int:
        return self._read("SELECT COUNT(*) FROM blobs")[0][0]

    def entries(self, kind: str | None = None, since: int = 0) -> list[dict]:
        """Entries with ``seq > since``, oldest first, optionally of one kind."""
        query = "SELECT seq, time, kind, data FROM entries WHERE seq > ?"
        params: list = [since]
        if kind is not None:
            query += " AND kind = ?"
            params.append(kind)
        return [_entry(*row) for row in self._read(query + " ORDER BY seq", params)]

    def last(self, kind: str) -> dict | None:
        rows = self._read("SELECT seq, time, kind, data FROM entries WHERE kind = ? ORDER BY seq DESC LIMIT 1",
                          (kind,))
        return _entry(*rows[0]) if rows else None


# -- opening and checking -----------------------------------------------------------------------


def _check_file(path: Path, readonly: bool, header: bool = True) -> None:
    """What can be said before SQLite opens the file: missing, empty, not SQLite."""
    if path.is_dir():
        raise JournalError(f"journal {path} is a folder, not a file")
    if not path.exists():
        if readonly:
            raise JournalError(f"no journal at {path}")
        return
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(len(_SQLITE_MAGIC))
    except OSError as e:
        raise JournalError(f"cannot read journal {path}: {e.strerror}") from None
    if size == 0:
        if readonly:
            raise JournalError(f"journal {path} is empty (0 bytes): it holds no entries")
        return
    if header and head != _SQLITE_MAGIC:
        raise JournalError(f"journal {path} does not start with the SQLite header (not an SQLite file, or its "
                           f"header is damaged): {_recover_hint(path)}")


def _connect_readonly(path: Path):
    """Open ``path`` read-only without creating anything next to it.

    With no ``-wal`` file beside it (no writer, or one that closed cleanly) the file is
    opened ``immutable``: SQLite then creates no ``-shm``/``-wal`` file either, which it
    otherwise does for a WAL journal even in ``mode=ro``. With a ``-wal`` (a live
    service, or one killed) it is opened ``mode=ro`` so the entries still in the WAL are
    read; the files SQLite needs then exist already.
    """
    wal = path.with_name(path.name + "-wal")
    shm = path.with_name(path.name + "-shm")
    if wal.exists() and not shm.exists() and not os.access(path.parent, os.W_OK | os.X_OK):
        raise JournalError(f"cannot read journal {path}: entries are still in {wal.name} (a service running, or "
                           f"stopped uncleanly) and SQLite must create {shm.name} to read them, but the folder "
                           f"{str(path.resolve().parent)!r} is not writable: copy the journal and its -wal "
                           "elsewhere, or run as a user who may write there")
    uri = f"file:{quote(str(path.resolve()))}?mode=ro" + ("" if wal.exists() else "&immutable=1")
    try:
        return sqlite3.connect(uri, uri=True, check_same_thread=False, isolation_level=None)
    except sqlite3.Error as e:
        raise JournalError(f"cannot open journal {path} read-only: {e}") from None


def _quick_check(db, path: Path) -> None:
    rows = db.execute("PRAGMA quick_check").fetchall()
    if rows != [("ok",)]:
        more = f" (and {len(rows) - 1} more problems)" if len(rows) > 1 else ""
        raise JournalError(f"journal {path} is damaged (quick_check: {_one_line(rows[0][0])}{more}): "
                           f"{_recover_hint(path)}")


def _damaged(path: Path, e: Exception) -> JournalError:
    return JournalError(f"journal {path} is damaged ({_one_line(e)}): {_recover_hint(path)}")


def _tables(db) -> set[str]:
    return {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}


# -- strict JSON --------------------------------------------------------------------------------


def _dumps(obj, where: str) -> str:
    try:
        return json.dumps(obj, separators=(",", ":"), sort_keys=True, default=_default, allow_nan=False)
    except ValueError:
        at, value = _first_non_finite(obj, "$")
        raise JournalValueError(f"{where}: {at} is {value!r}: the journal holds strict JSON "
                                "(no NaN or Infinity)") from None


def _first_non_finite(obj, at: str):
    import numpy as np

    if isinstance(obj, (np.ndarray, np.generic)):
        obj = obj.tolist()
    if isinstance(obj, float):
        return (at, obj) if not math.isfinite(obj) else None
    if isinstance(obj, dict):
        items = ((f"{at}.{k}", v) for k, v in obj.items())
    elif isinstance(obj, (list, tuple)):
        items = ((f"{at}[{i}]", v) for i, v in enumerate(obj))
    else:
        return None
    for sub_at, v in items:
        found = _first_non_finite(v, sub_at)
        if found:
            return found
    return None


def strict_json(obj):
    """``obj`` with every NaN and infinity replaced by None, and how many there were
    (for data an older version wrote before the journal was strict)."""
    count = 0

    def walk(o):
        nonlocal count
        if isinstance(o, float) and not math.isfinite(o):
            count += 1
            return None
        if isinstance(o, dict):
            return {k: walk(v) for k, v in o.items()}
        if isinstance(o, list):
            return [walk(v) for v in o]
        return o

    return walk(obj), count


def _loads(text):
    """(object, error): a stored text parsed; old journals may hold ``Infinity``/``NaN``
    (read as floats); a text that does not parse gives (None, reason)."""
    try:
        return json.loads(text), None
    except (ValueError, TypeError) as e:
        return None, f"unreadable data: {_one_line(e)}"


def _entry(seq, t, kind, text) -> dict:
    data, error = _loads(text)
    entry = {"seq": seq, "time": t, "kind": kind, "data": data}
    if error:
        entry["error"] = error
    return entry


def _scene_hashes(text) -> list:
    d = _loads(text)[0]
    return [d.get("map"), d.get("rewards")] if isinstance(d, dict) else []


def _default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"not JSON-able: {type(obj).__name__}")


# -- recovery -----------------------------------------------------------------------------------


@dataclasses.dataclass
class Recovery:
    """What :func:`recover` salvaged. ``lost`` counts the sequence numbers between 1 and
    the highest the damaged journal had given that could not be read."""

    entries: int
    lost: int
    lost_ranges: list
    blobs: int
    blobs_lost: int

    def summary(self, src, dst) -> str:
        ranges = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in self.lost_ranges[:8])
        more = ", ..." if len(self.lost_ranges) > 8 else ""
        lost = f" (seq {ranges}{more})" if self.lost else ""
        return (f"recovered {self.entries} entries, lost {self.lost}{lost}; {self.blobs} blobs recovered, "
                f"{self.blobs_lost} lost; from {src} into {dst}")


_CHUNK = 256


def recover(src, dst) -> Recovery:
    """Copy every readable entry and blob of the (damaged) journal ``src`` into a new
    journal ``dst``, keeping their sequence numbers, and append a ``journal_recovered``
    entry saying what was lost. ``src`` is only read.

    Raises
    ------
    JournalError
        ``src`` is missing, empty or not an SQLite file at all; ``dst`` exists.
    """
    src, dst = Path(src), Path(dst)
    _check_file(src, readonly=True, header=False)  # missing or empty: nothing to salvage
    if dst.exists() or dst.is_symlink():
        raise JournalError(f"{dst} exists: recover writes a new journal; give a path that does not exist")
    dst.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".vantage-recover-", dir=dst.parent) as scratch:
        db = _open_for_salvage(src, Path(scratch))
        try:
            rows, upper = _salvage_entries(db)
            blobs = _salvage_blobs(db)
            gone = _try(db, "SELECT hash, kind, bytes, time, reason FROM gone_blobs") or []
        finally:
            db.close()
    if not rows and not blobs:
        raise JournalError(f"journal {src}: nothing readable (not a journal, or damaged beyond its entries)")
    # a row SQLite still reads from a half-overwritten page can hold garbage: it counts as lost
    rows = {seq: row for seq, row in rows.items() if _sound(*row)}
    seqs = sorted(rows)
    upper = max(upper, seqs[-1] if seqs else 0)
    lost_ranges = _missing_ranges(seqs, upper)
    referenced = set()
    for seq in seqs:
        if rows[seq][1] == "scene":
            referenced.update(h for h in _scene_hashes(rows[seq][2]) if isinstance(h, str))
    known_gone = {g[0] for g in gone}
    lost_blobs = sorted(referenced - set(blobs) - known_gone)
    with Journal(dst) as j, j._lock:
        db = j._db
        db.execute("BEGIN")
        db.executemany("INSERT INTO entries (seq, time, kind, data) VALUES (?, ?, ?, ?)",
                       ((seq, *rows[seq]) for seq in seqs))
        db.executemany("INSERT INTO blobs (hash, kind, data) VALUES (?, ?, ?)",
                       ((h, kind, text) for h, (kind, text) in blobs.items()))
        db.executemany("INSERT OR IGNORE INTO gone_blobs (hash, kind, bytes, time, reason) VALUES (?, ?, ?, ?, ?)",
                       gone)
        now = time.time()
        db.executemany("INSERT OR IGNORE INTO gone_blobs (hash, kind, bytes, time, reason) VALUES (?, ?, 0, ?, ?)",
                       ((h, "unknown", now, "lost when the journal was recovered") for h in lost_blobs))
        # the lost entries' numbers are not given again
        if not db.execute("UPDATE sqlite_sequence SET seq = max(seq, ?) WHERE name = 'entries'", (upper,)).rowcount:
            db.execute("INSERT INTO sqlite_sequence (name, seq) VALUES ('entries', ?)", (upper,))
        db.execute("COMMIT")
    report = Recovery(entries=len(seqs), lost=sum(b - a + 1 for a, b in lost_ranges), lost_ranges=lost_ranges,
                      blobs=len(blobs), blobs_lost=len(lost_blobs))
    with Journal(dst) as j:
        j.append("journal_recovered", {"source": str(src), "entries": report.entries, "lost": report.lost,
                                       "lost_ranges": [list(r) for r in lost_ranges[:1000]],
                                       "blobs": report.blobs, "blobs_lost": report.blobs_lost})
    return report


def _open_for_salvage(src: Path, scratch: Path):
    """``src`` opened read-only for salvage; a damaged 100-byte SQLite header is
    rebuilt in a copy under ``scratch`` (the original is never written)."""
    if _has_magic(src):
        db = _connect_readonly(src)
        db.execute("PRAGMA writable_schema=ON")  # read a truncated file up to its end instead of refusing it
        if _try(db, "SELECT name FROM sqlite_master") is not None:
            return db
        db.close()
    copy = scratch / "journal.sqlite"
    shutil.copyfile(src, copy)
    wal = src.with_name(src.name + "-wal")
    if wal.exists():
        shutil.copyfile(wal, copy.with_name(copy.name + "-wal"))
    if not _rebuild_header(copy, wal=wal.exists()):
        raise JournalError(f"journal {src}: its SQLite header and first page are unreadable; nothing can be salvaged")
    db = _connect_readonly(copy)
    db.execute("PRAGMA writable_schema=ON")
    if _try(db, "SELECT name FROM sqlite_master") is None:
        db.close()
        raise JournalError(f"journal {src}: its first page (the table of tables) is unreadable; "
                           "nothing can be salvaged")
    return db


def _has_magic(path: Path) -> bool:
    with path.open("rb") as f:
        return f.read(len(_SQLITE_MAGIC)) == _SQLITE_MAGIC


#: Page sizes to try when the header that gives it is damaged, likeliest first.
_PAGE_SIZES = (4096, 1024, 2048, 8192, 16384, 32768, 65536, 512)


def _rebuild_header(path: Path, *, wal: bool) -> bool:
    """Write a fresh 100-byte SQLite header (https://sqlite.org/fileformat.html) over a
    damaged one: the page size is the one at which page 1 and page 2 both start like
    b-tree pages. False when none fits."""
    size = path.stat().st_size
    with path.open("r+b") as f:
        for page_size in _PAGE_SIZES:
            if size % page_size or size < page_size:
                continue
            f.seek(100)
            first = f.read(1)
            f.seek(page_size)
            second = f.read(1) or b"\x0d"
            if first in (b"\x05", b"\x0d") and second in (b"\x02", b"\x05", b"\x0a", b"\x0d", b"\x00"):
                break
        else:
            return False
        version = 2 if wal else 1
        header = bytearray(100)
        header[0:16] = _SQLITE_MAGIC
        header[16:18] = (1 if page_size == 65536 else page_size).to_bytes(2, "big")
        header[18], header[19], header[20], header[21], header[22], header[23] = version, version, 0, 64, 32, 32
        header[24:28] = (1).to_bytes(4, "big")  # change counter
        header[28:32] = (size // page_size).to_bytes(4, "big")
        header[40:44] = (1).to_bytes(4, "big")  # schema cookie
        header[44:48] = (4).to_bytes(4, "big")  # schema format
        header[56:60] = (1).to_bytes(4, "big")  # UTF-8
        header[92:96] = (1).to_bytes(4, "big")  # valid for change counter 1
        major, minor, patch = sqlite3.sqlite_version_info
        header[96:100] = (major * 1_000_000 + minor * 1000 + patch).to_bytes(4, "big")
        f.seek(0)
        f.write(bytes(header))
    return True


def _try(db, query, params=()):
    try:
        return db.execute(query, params).fetchall()
    except sqlite3.DatabaseError:
        return None


def _salvage_entries(db) -> tuple[dict, int]:
    """``{seq: (time, kind, data)}`` of every readable entry, and the highest seq the
    journal says it gave (0 when that is unreadable too)."""
    highest = [r[0][0] for r in (_try(db, "SELECT seq FROM sqlite_sequence WHERE name = 'entries'"),
                                 _try(db, "SELECT max(seq) FROM entries")) if r and r[0][0] is not None]
    upper = max(highest, default=0)
    rows = {}
    everything = _try(db, "SELECT seq, time, kind, data FROM entries ORDER BY seq")
    if everything is not None:
        return {s: (t, k, d) for s, t, k, d in everything}, upper
    if not upper:  # nowhere to stop: read on until the first damaged page
        with contextlib.suppress(sqlite3.DatabaseError):
            for s, t, k, d in db.execute("SELECT seq, time, kind, data FROM entries ORDER BY seq"):
                rows[s] = (t, k, d)
        return rows, max(rows, default=0)
    for lo in range(0, upper, _CHUNK):
        chunk = _try(db, "SELECT seq, time, kind, data FROM entries WHERE seq > ? AND seq <= ?", (lo, lo + _CHUNK))
        if chunk is None:  # one by one: a lookup avoids the damaged pages it does not need
            chunk = []
            for seq in range(lo + 1, lo + _CHUNK + 1):
                chunk += _try(db, "SELECT seq, time, kind, data FROM entries WHERE seq = ?", (seq,)) or []
        rows.update((s, (t, k, d)) for s, t, k, d in chunk)
    return rows, upper


def _sound(t, kind, text) -> bool:
    """An entry row as the journal writes them: a time, a kind, JSON data (an older
    version's ``Infinity`` included)."""
    return (isinstance(t, (int, float)) and math.isfinite(t) and isinstance(kind, str) and kind.isprintable()
            and isinstance(text, str) and _loads(text)[1] is None)


def _salvage_blobs(db) -> dict:
    """``{hash: (kind, text)}`` of every readable blob whose text still matches its hash."""
    found = {}
    everything = _try(db, "SELECT hash, kind, data FROM blobs")
    if everything is None:
        top = (_try(db, "SELECT max(rowid) FROM blobs") or [[None]])[0][0] or 0
        everything = []
        for rowid in range(1, top + 1):
            everything += _try(db, "SELECT hash, kind, data FROM blobs WHERE rowid = ?", (rowid,)) or []
    for digest, kind, text in everything:
        if isinstance(text, str) and hashlib.sha256(text.encode()).hexdigest() == digest:
            found[digest] = (kind, text)
    return found


def _missing_ranges(seqs: list[int], upper: int) -> list[tuple[int, int]]:
    out, expected = [], 1
    for s in [*seqs, upper + 1]:
        if s > expected:
            out.append((expected, s - 1))
        expected = s + 1
    return out
