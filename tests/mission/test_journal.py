"""The journal under faults: every corruption refused in one line (serve, show, export),
readers that never write, recovery of the readable entries, strict JSON, a restart over an
old journal holding an infinite reward, and bounded blob growth (docs/reliability.md)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mission import protocol as P
from mission.journal import BlobPruned, Journal, JournalError, JournalValueError, recover
from mission.testing import MissionClient, free_tcp_port

ROOT = Path(__file__).resolve().parents[2]
RECOVER_HINT = "vantage journal recover"


# -- building and damaging journals -------------------------------------------------------------


def _map_fields(k: int, n: int = 40) -> dict:
    """A distinct n x n map per ``k`` (one blocked cell moves)."""
    rows = ["." * n for _ in range(n)]
    r, c = divmod(k % (n * n - 2) + 1, n)
    rows[r] = rows[r][:c] + "#" + rows[r][c + 1:]
    return {"format": "vantage.scene/1", "resolution": 0.5, "occupancy": rows}


def _write_journal(path: Path, entries: int = 1500, scenes: int = 12) -> None:
    """A journal of a few pages of everything: scenes with their map blobs among many
    small entries, closed cleanly (no -wal beside it)."""
    with Journal(path, keep_scenes=1000) as j:
        for k in range(entries):
            if k % (entries // scenes) == 0:
                digest = j.put_blob("map", _map_fields(k))
                j.append("scene", {"changed": ["map"], "map": digest, "rewards": None, "poi": None})
            else:
                j.append("state", {"from": "idle", "to": "planning", "reason": f"entry {k} " + "x" * 150})


def _pages(path: Path) -> tuple[int, int]:
    """(page size, page count) from the file's header (https://sqlite.org/fileformat.html)."""
    page = int.from_bytes(path.read_bytes()[16:18], "big")
    return page, path.stat().st_size // page


def _not_sqlite(path):
    path.write_bytes(b"# vantage journal? no: a text file\n" * 200)


def _truncated(path):
    size = path.stat().st_size
    with path.open("r+b") as f:
        f.truncate(size // 2)


def _garbage_header(path):
    with path.open("r+b") as f:
        f.write(os.urandom(100))


def _zeroed_pages(path):
    page, count = _pages(path)
    with path.open("r+b") as f:  # ten pages in the middle: entries, not the first page
        f.seek(page * (count // 3))
        f.write(b"\0" * page * 10)


def _empty(path):
    path.write_bytes(b"")


def _missing(path):
    path.unlink()


CORRUPTIONS = {
    "not_sqlite": (_not_sqlite, "does not start with the SQLite header"),
    "truncated": (_truncated, "is damaged"),
    "garbage_header": (_garbage_header, "does not start with the SQLite header"),
    "zeroed_pages": (_zeroed_pages, "is damaged"),
}


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pristine") / "journal.sqlite"
    _write_journal(path)
    return path


def _damaged(pristine: Path, folder: Path, how: str) -> Path:
    path = folder / "journal.sqlite"
    shutil.copyfile(pristine, path)
    {**{k: v[0] for k, v in CORRUPTIONS.items()}, "empty": _empty, "missing": _missing}[how](path)
    return path


def _cli(*args, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vantage", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def _one_error_line(proc, *needles) -> str:
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _snapshot(folder: Path) -> dict:
    """Every file in ``folder``: its bytes and mtime."""
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


# -- readers: show and export -------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("how", [*CORRUPTIONS, "empty", "missing"])
def test_readers_refuse_every_corruption_in_one_line(tmp_path, pristine, how):
    path = _damaged(pristine, tmp_path, how)
    before = _snapshot(tmp_path)
    expected = {"empty": (f"journal {path} is empty",), "missing": (f"no journal at {path}",)}.get(
        how, (CORRUPTIONS.get(how, ("", ""))[1], RECOVER_HINT, "move it aside"))
    for action in ("show", "export"):
        proc = _cli("journal", action, path)
        _one_error_line(proc, *expected)
        assert proc.stdout == ""
    assert _snapshot(tmp_path) == before, "a reader changed or created a file"


@pytest.mark.slow
def test_readers_open_read_only_and_leave_no_file_behind(tmp_path, pristine):
    path = tmp_path / "journal.sqlite"
    shutil.copyfile(pristine, path)
    before = _snapshot(tmp_path)
    show = _cli("journal", "show", path)
    export = _cli("journal", "export", "--blobs", path)
    assert show.returncode == 0 and export.returncode == 0, show.stderr + export.stderr
    assert len(show.stdout.splitlines()) == 1500
    lines = [json.loads(line) for line in export.stdout.splitlines()]
    assert [e["seq"] for e in lines if "seq" in e] == list(range(1, 1501))
    assert sum("blob" in e for e in lines) == 12
    assert _snapshot(tmp_path) == before  # same bytes, same mtime, no -wal/-shm/-journal
    with Journal(path, readonly=True) as j:
        with pytest.raises(JournalError, match="read-only"):
            j.append("state", {"to": "idle"})
        # what SQLite itself says: the connection cannot write
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            j._db.execute("INSERT INTO entries (time, kind, data) VALUES (0, 'x', '{}')")


@contextlib.contextmanager
def _read_only_mount(folder: Path):
    """``folder`` seen through a read-only bind mount (root ignores permission bits)."""
    view = folder.parent / (folder.name + "-ro")
    view.mkdir()
    if subprocess.run(["mount", "--bind", str(folder), str(view)], capture_output=True).returncode != 0:
        view.rmdir()
        pytest.skip("no bind mounts here (needs CAP_SYS_ADMIN)")
    try:
        subprocess.run(["mount", "-o", "remount,bind,ro", str(view)], check=True, capture_output=True)
        assert subprocess.run(["touch", str(view / "probe")], capture_output=True).returncode != 0
        yield view
    finally:
        subprocess.run(["umount", str(view)], capture_output=True)
        view.rmdir()


@pytest.mark.slow
def test_readers_work_on_a_read_only_file_system_with_and_without_a_live_writer(tmp_path, pristine):
    folder = tmp_path / "journals"
    folder.mkdir()
    shutil.copyfile(pristine, folder / "journal.sqlite")
    with _read_only_mount(folder) as view:
        before = _snapshot(folder)
        proc = _cli("journal", "export", view / "journal.sqlite")
        assert proc.returncode == 0, proc.stderr
        assert len(proc.stdout.splitlines()) == 1500
        assert _snapshot(folder) == before
        # a service still writing it: its -wal holds entries not yet in the main file
        with Journal(folder / "journal.sqlite") as writer:
            writer.append("state", {"from": "planning", "to": "idle", "reason": "still in the WAL"})
            proc = _cli("journal", "show", view / "journal.sqlite")
            assert proc.returncode == 0, proc.stderr
            assert "still in the WAL" in proc.stdout.splitlines()[-1]


# -- vantage serve --------------------------------------------------------------------------------


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _serve(tmp_path: Path, journal: Path, vehicle_id: str = "jt"):
    """``vantage serve`` as a subprocess (killed on exit): (process, endpoint, prefix, out, err)."""
    port = free_tcp_port()
    out, err = tmp_path / "serve.out", tmp_path / "serve.err"
    cmd = [sys.executable, "-m", "vantage", "serve", "--journal", str(journal),
           "--listen", f"tcp/127.0.0.1:{port}", "--vehicle-url", f"udpin://127.0.0.1:{_free_udp_port()}",
           "--set", "planner.worker=thread", "--set", f"vehicle.id={vehicle_id}"]
    with out.open("w") as o, err.open("w") as e:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=o, stderr=e)
    try:
        yield proc, f"tcp/127.0.0.1:{port}", f"vantage/{vehicle_id}/", out, err
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.mark.slow
@pytest.mark.parametrize("how", list(CORRUPTIONS))
def test_serve_refuses_a_damaged_journal_with_one_line_and_touches_nothing(tmp_path, pristine, how):
    path = _damaged(pristine, tmp_path, how)
    before = _snapshot(tmp_path)
    with _serve(tmp_path, path) as (proc, _, _, out, err):
        proc.wait(120)
        stderr = err.read_text()
        assert proc.returncode == 2, stderr
        lines = stderr.splitlines()
        assert len(lines) == 1 and "Traceback" not in stderr, stderr
        assert lines[0].startswith("vantage serve: error: journal ")
        assert CORRUPTIONS[how][1] in lines[0] and RECOVER_HINT in lines[0] and "move it aside" in lines[0]
        assert "listening" not in out.read_text()  # refused before Zenoh, the planner or the vehicle
    after = _snapshot(tmp_path)
    after.pop("serve.out"), after.pop("serve.err")
    assert after == before, "serve wrote to a damaged journal"


@pytest.mark.slow
def test_serve_on_an_empty_journal_says_so_and_journals_it_first(tmp_path):
    path = tmp_path / "journal.sqlite"
    path.write_bytes(b"")
    with _serve(tmp_path, path) as (proc, endpoint, prefix, out, err), MissionClient(prefix, [endpoint]) as c:
        c.wait_service(60)
        c.wait_state("idle", timeout=20)
        assert f"the journal at {path} was empty (0 bytes)" in err.read_text()
        assert "Traceback" not in err.read_text()
        with Journal(path, readonly=True) as j:
            kinds = [e["kind"] for e in j.entries()]
        assert kinds[:2] == ["journal_empty", "service_started"], kinds
        assert proc.poll() is None


@pytest.mark.slow
def test_serve_on_a_missing_journal_starts_a_new_one_and_says_so(tmp_path):
    path = tmp_path / "sub" / "journal.sqlite"
    with _serve(tmp_path, path) as (proc, endpoint, prefix, out, err), MissionClient(prefix, [endpoint]) as c:
        c.wait_service(60)
        deadline = time.monotonic() + 20
        while "listening" not in out.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert f"journal {path} (new)" in out.read_text()
        stderr = err.read_text()  # the log: one line per journal entry, nothing alarming
        assert "INFO mission.service: #1 service_started " in stderr, stderr
        assert "WARNING" not in stderr and "Traceback" not in stderr, stderr


# -- resume over an old journal -------------------------------------------------------------------


def _old_plan(reward) -> dict:
    return {"format": "vantage.plan/1", "id": "p-old", "scene_revision": "r1", "state": "proposed",
            "path": [[0, 0], [0, 1]], "points": [[0.25, 0.25], [0.25, 0.75]], "reward": reward, "risk": 0.1,
            "risk_breakdown": [], "utility": reward, "algorithm": "approx", "gap": None, "stats": {},
            "planning_s": 0.1}


def _old_journal(path: Path) -> None:
    """A journal as the previous version wrote it: its schema (no gone_blobs, no index) and
    an infinite reward journaled as the non-standard ``Infinity``."""
    from mission.scenes import load_scene

    fields, poi, _ = P.scene_to_payload(load_scene("demo-2d"))
    map_text = json.dumps(fields, separators=(",", ":"), sort_keys=True)
    import hashlib

    digest = hashlib.sha256(map_text.encode()).hexdigest()
    db = sqlite3.connect(path, isolation_level=None)
    db.executescript("""
        CREATE TABLE entries (seq INTEGER PRIMARY KEY AUTOINCREMENT, time REAL NOT NULL, kind TEXT NOT NULL,
                              data TEXT NOT NULL);
        CREATE TABLE blobs (hash TEXT PRIMARY KEY, kind TEXT NOT NULL, data TEXT NOT NULL);
        PRAGMA journal_mode=WAL;
    """)
    db.execute("INSERT INTO blobs VALUES (?, 'map', ?)", (digest, map_text))
    rows = [
        ("service_started", {"prefix": "vantage/jt/", "approval": "operator", "algorithm": "approx", "journal": ""}),
        ("scene", {"changed": ["map", "poi"], "map": digest, "rewards": None, "poi": P.poi_to_payload(poi)}),
        ("state", {"from": "idle", "to": "planning", "reason": "map", "plan_id": None, "pending_plan_id": None}),
        ("planning", {"scene_revision": "r1", "reason": "map", "start": [0, 0]}),
        ("plan", _old_plan(math.inf)),
        ("state", {"from": "planning", "to": "awaiting_approval", "reason": "plan p-old", "plan_id": None,
                   "pending_plan_id": "p-old"}),
    ]
    for kind, data in rows:  # json.dumps' default: allow_nan=True, as the old writer had it
        db.execute("INSERT INTO entries (time, kind, data) VALUES (?, ?, ?)",
                   (time.time(), kind, json.dumps(data, separators=(",", ":"), sort_keys=True)))
    db.close()


def test_the_old_plan_fails_only_on_its_infinite_reward():
    """Read back as the restart does: a ``plan/1`` upgraded to this version first."""
    P.plan_from_payload(P.upgrade_plan({k: v for k, v in _old_plan(1.5).items() if k != "planning_s"}))
    with pytest.raises(P.ProtocolError, match="reward"):
        P.plan_from_payload(P.upgrade_plan({k: v for k, v in _old_plan(math.inf).items() if k != "planning_s"}))


@pytest.mark.slow
def test_serve_restarts_over_an_old_journal_holding_an_infinite_reward(tmp_path):
    path = tmp_path / "journal.sqlite"
    _old_journal(path)
    assert "Infinity" in path.read_bytes().decode("latin-1")
    with _serve(tmp_path, path) as (proc, endpoint, prefix, out, err), MissionClient(prefix, [endpoint]) as c:
        c.wait_service(60)
        c.wait_state("idle", timeout=30)  # on the ground (no take-off journaled): idle
        # the journaled scene is in force; the state stream and the queryables answer
        replies = [r.ok for r in c.session.get(prefix + "scene", timeout=5) if r.ok is not None]
        scene = json.loads(bytes(replies[0].payload.to_bytes()))
        assert scene["map"]["occupancy"] and scene["poi"]
        assert c.command("replan")["ok"] is not None
        assert proc.poll() is None, err.read_text()
        with Journal(path, readonly=True) as j:
            entries = j.entries()
        warnings = [e["data"] for e in entries if e["kind"] == "resume_warning"]
        assert warnings == [{"seq": 5, "kind": "plan", "skipped": "plan p-old",
                             "reason": "invalid: $.reward: must be number, got inf"}], warnings
        kinds = [e["kind"] for e in entries]
        assert kinds.index("resume_warning") < kinds.index("resume")
        assert "Traceback" not in err.read_text()


@pytest.mark.slow
def test_export_of_an_old_journal_is_strict_json_and_says_what_it_replaced(tmp_path):
    path = tmp_path / "journal.sqlite"
    _old_journal(path)
    proc = _cli("journal", "export", "--blobs", path)
    assert proc.returncode == 0, proc.stderr

    def refuse(constant):
        raise ValueError(f"not RFC 8259: {constant}")

    lines = [json.loads(line, parse_constant=refuse) for line in proc.stdout.splitlines()]
    plan = next(e for e in lines if e.get("kind") == "plan")
    assert plan["data"]["reward"] is None and plan["data"]["utility"] is None
    assert proc.stderr.splitlines() == ["vantage journal export: note: 2 non-finite numbers (NaN/Infinity, "
                                        "written by an older version) exported as null"]
    show = _cli("journal", "show", path)
    assert show.returncode == 0 and len(show.stdout.splitlines()) == 6, show.stderr


# -- strict appends -------------------------------------------------------------------------------


def test_append_and_put_blob_refuse_non_finite_numbers_naming_where(tmp_path):
    with Journal(tmp_path / "j.sqlite") as j:
        with pytest.raises(JournalValueError, match=r"'plan': \$\.reward is inf"):
            j.append("plan", {"id": "p1", "reward": math.inf})
        with pytest.raises(JournalValueError, match=r"\$\.stats\.gap is nan"):
            j.append("plan", {"stats": {"gap": np.float64("nan")}})
        with pytest.raises(JournalValueError, match=r"'rewards': \$\[1\]\[0\] is -inf"):
            j.put_blob("rewards", np.array([[1.0, 2.0], [-np.inf, 0.0]]))
        assert j.entries() == [] and j.blob_count() == 0
        j.append("plan", {"reward": 1e308})
    text = (tmp_path / "j.sqlite").read_bytes()
    assert b"Infinity" not in text and b"NaN" not in text


# -- recover --------------------------------------------------------------------------------------


def _original(pristine: Path) -> dict:
    with Journal(pristine, readonly=True) as j:
        return {e["seq"]: e for e in j.entries()}


@pytest.mark.slow
@pytest.mark.parametrize("how", ["zeroed_pages", "truncated", "garbage_header"])
def test_recover_salvages_the_readable_entries_into_a_new_journal(tmp_path, pristine, how):
    src = _damaged(pristine, tmp_path, how)
    src_bytes = src.read_bytes()
    dst = tmp_path / "recovered.sqlite"
    proc = _cli("journal", "recover", src, dst)
    assert proc.returncode == 0, proc.stderr
    assert src.read_bytes() == src_bytes, "recover wrote to its source"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["journal.sqlite", "recovered.sqlite"]
    original = _original(pristine)
    with Journal(dst, readonly=True) as j:
        got = j.entries()
        blobs = j.blob_count()
        missing = [s["data"]["map"] for s in got if s["kind"] == "scene" and not j.has_blob(s["data"]["map"])]
        assert all("lost" in j.blob_gone(h)[1] for h in missing)
    *salvaged, note = got
    assert note["kind"] == "journal_recovered" and note["seq"] == 1501
    n, lost = note["data"]["entries"], note["data"]["lost"]
    assert proc.stdout.startswith(f"recovered {n} entries, lost {lost}")
    assert len(salvaged) == n and n + lost == 1500
    for e in salvaged:  # the same entries, with their sequence numbers
        assert e == original[e["seq"]]
    if how == "zeroed_pages":
        assert 0 < lost < 1500 and note["data"]["lost_ranges"]
        assert 0 < blobs <= 12 and note["data"]["blobs_lost"] == len(missing)
    elif how == "truncated":  # the second half of the file is gone: the last entries with it
        assert 0 < lost < 1500 and note["data"]["lost_ranges"][-1][1] == 1500
    else:  # only the header was damaged: everything is back
        assert lost == 0 and blobs == 12
    assert blobs == note["data"]["blobs"]
    with Journal(dst) as j:  # the new journal is a journal: the service can go on with it
        assert j.append("state", {"to": "idle"})["seq"] == 1502


@pytest.mark.slow
def test_recover_refuses_what_it_cannot_read_and_an_existing_destination(tmp_path, pristine):
    src = _damaged(pristine, tmp_path, "not_sqlite")
    _one_error_line(_cli("journal", "recover", src, tmp_path / "new.sqlite"), "nothing can be salvaged")
    ok = tmp_path / "ok.sqlite"
    shutil.copyfile(pristine, ok)
    _one_error_line(_cli("journal", "recover", ok, src), "exists")
    _one_error_line(_cli("journal", "recover", tmp_path / "none.sqlite", tmp_path / "new.sqlite"), "no journal at")
    assert not (tmp_path / "new.sqlite").exists()


def test_recover_in_process_counts_lost_blobs(tmp_path, pristine):
    src = tmp_path / "journal.sqlite"
    shutil.copyfile(pristine, src)
    db = sqlite3.connect(src)  # a blob row lost, as a damaged page would lose it
    with db:
        db.execute("DELETE FROM blobs WHERE rowid = 3")
    db.close()
    report = recover(src, tmp_path / "new.sqlite")
    assert (report.entries, report.lost, report.blobs, report.blobs_lost) == (1500, 0, 11, 1)
    with Journal(tmp_path / "new.sqlite", readonly=True) as j:
        scenes = j.entries("scene")
        gone = [s for s in scenes if not j.has_blob(s["data"]["map"])]
        assert len(gone) == 1
        with pytest.raises(BlobPruned, match="lost when the journal was recovered"):
            j.blob(gone[0]["data"]["map"])


# -- bounded growth -------------------------------------------------------------------------------


@pytest.mark.slow
def test_blobs_are_stored_once_and_pruned_while_every_entry_stays(tmp_path):
    path = tmp_path / "j.sqlite"
    with Journal(path, keep_scenes=3, prune_every=2) as j:
        first = j.put_blob("map", _map_fields(0))
        assert j.put_blob("map", _map_fields(0)) == first and j.blob_count() == 1
        j.append("scene", {"changed": ["map"], "map": first, "rewards": None, "poi": None})
        # a plan approved (being flown) on the first scene keeps that scene's map
        j.append("plan", {"id": "p1", "state": "proposed"})
        j.append("plan_state", {"id": "p1", "state": "approved", "reason": ""})
        hashes = [first]
        for k in range(1, 40):
            hashes.append(j.put_blob("map", _map_fields(k)))
            j.append("scene", {"changed": ["map"], "map": hashes[-1], "rewards": None, "poi": None})
            assert j.blob_count() <= 3 + 2 + 1
        assert [e["data"]["map"] for e in j.entries("scene")] == hashes  # no entry lost
        for digest in hashes[-3:] + [first]:
            assert j.blob(digest)["occupancy"]
        with pytest.raises(BlobPruned, match="pruned by the journal's retention policy"):
            j.blob(hashes[10])
        j.append("plan_state", {"id": "p1", "state": "flown", "reason": ""})
        j.prune()
        with pytest.raises(BlobPruned):
            j.blob(first)
        again = j.put_blob("map", _map_fields(10))  # published again: stored again
        assert again == hashes[10] and j.blob(again)["occupancy"]
    show = _cli("journal", "show", "--kind", "scene", path)
    assert show.returncode == 0
    assert sum("[map pruned]" in line for line in show.stdout.splitlines()) == 40 - 4
    export = [json.loads(line) for line in _cli("journal", "export", "--blobs", path).stdout.splitlines()]
    gone = [e for e in export if "gone" in e]
    assert len(gone) == 40 - 4 and all("pruned" in e["gone"] for e in gone)


def test_journal_size_stays_bounded_under_many_distinct_maps(tmp_path):
    sizes = {}
    for label, keep in (("unbounded", 10_000), ("pruned", 5)):
        path = tmp_path / f"{label}.sqlite"
        with Journal(path, keep_scenes=keep, prune_every=5) as j:
            for k in range(150):
                digest = j.put_blob("map", _map_fields(k, n=120))
                j.append("scene", {"changed": ["map"], "map": digest, "rewards": None, "poi": None})
            assert len(j.entries("scene")) == 150
        sizes[label] = path.stat().st_size
    one_map = len(json.dumps(_map_fields(0, n=120)))
    assert sizes["unbounded"] > 150 * one_map
    assert sizes["pruned"] < 20 * one_map, sizes


@pytest.mark.slow
def test_the_service_prunes_old_maps_and_resumes_on_the_last_one(tmp_path):
    from mission.testing import ServiceThread, service_config

    path = tmp_path / "journal.sqlite"
    cfg = service_config(str(path), f"udpin://127.0.0.1:{_free_udp_port()}", vehicle_id="prune")
    cfg.journal.keep_scenes, cfg.journal.prune_every = 2, 2
    published = []
    with ServiceThread(cfg), MissionClient(cfg.prefix, cfg.zenoh.listen) as c:
        c.wait_service(30)
        for k in range(12):
            mark = len(c.events)
            published.append(_map_fields(k, n=12))
            c.publish("map", P.map_to_payload(published[-1]))
            c.wait_event("scene", timeout=20, since=mark)
        with Journal(path, readonly=True) as j:
            scenes = j.entries("scene")
            assert len(scenes) == 12 and j.blob_count() <= 2 + 2
            assert j.blob(scenes[-1]["data"]["map"])["occupancy"] == published[-1]["occupancy"]
            with pytest.raises(BlobPruned):
                j.blob(scenes[0]["data"]["map"])
    with ServiceThread(cfg), MissionClient(cfg.prefix, cfg.zenoh.listen) as c:
        c.wait_service(30)
        replies = [r.ok for r in c.session.get(cfg.prefix + "scene", timeout=5) if r.ok is not None]
        scene = json.loads(bytes(replies[0].payload.to_bytes()))
        assert scene["map"]["occupancy"] == published[-1]["occupancy"]
    with Journal(path, readonly=True) as j:
        assert not [e for e in j.entries() if e["kind"] == "resume_warning"]


@pytest.mark.slow
def test_resume_skips_a_lost_map_and_unreadable_entries_and_holds_when_it_may_be_airborne(tmp_path):
    from mission.testing import ServiceThread, service_config

    path = tmp_path / "journal.sqlite"
    db = sqlite3.connect(path, isolation_level=None)
    db.executescript("""
        CREATE TABLE entries (seq INTEGER PRIMARY KEY AUTOINCREMENT, time REAL NOT NULL, kind TEXT NOT NULL,
                              data TEXT NOT NULL);
        CREATE TABLE blobs (hash TEXT PRIMARY KEY, kind TEXT NOT NULL, data TEXT NOT NULL);
    """)
    for kind, text in [("scene", '{"changed":["map"],"map":"' + "0" * 64 + '","poi":null,"rewards":null}'),
                       ("takeoff", '{"altitude":1.5}'),
                       ("progress", '{"index":1,"total":3,"position":[1.0,NaN,1.5],"plan_id":"p1"}'),
                       ("plan", '{"id": "p1", "reward": '),  # cut short
                       ("state", '{"from":"approved","to":"executing","reason":"go"}')]:
        db.execute("INSERT INTO entries (time, kind, data) VALUES (?, ?, ?)", (time.time(), kind, text))
    db.close()
    cfg = service_config(str(path), f"udpin://127.0.0.1:{_free_udp_port()}", vehicle_id="skip")
    with ServiceThread(cfg), MissionClient(cfg.prefix, cfg.zenoh.listen) as c:
        c.wait_service(30)
        c.wait_state("holding", timeout=20)  # the last state was airborne: hold and ask
    with Journal(path, readonly=True) as j:
        warnings = {e["data"]["seq"]: e["data"] for e in j.entries("resume_warning")}
    assert sorted(warnings) == [1, 3, 4], warnings
    assert warnings[1]["reason"] == f"'{'0' * 64}' is missing from the journal"
    assert warnings[1]["skipped"] == "the last scene: the service starts with no scene"
    assert warnings[3]["reason"] == "ValueError: position (1.0, nan, 1.5) is not three finite numbers"
    assert warnings[4]["reason"].startswith("unreadable data: Expecting value")
