"""``vantage journal export JOURNAL --mcap OUT`` (issue 13): a journal made with the Journal
API, exported, and read back with the mcap package's own reader: channels, schemas, counts
per topic, times, and every message decoded as JSON and checked against its channel's
schema (mission.protocol.validate)."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from mission import protocol as P
from mission.journal import Journal
from mission.journal_export import PLAN_PATH_TOPIC, POSE_TOPIC, UNREADABLE_TOPIC
from mission.scenes import load_scene
from planner import plan_scene
from vantage.cli import main

ROOT = Path(__file__).resolve().parents[2]
ALTITUDE = 2.25  # not the default: the plan's line must take the map blob's altitude


def _journal(path: Path) -> dict:
    """A journal with the kinds a short mission writes (a real plan of demo-2d), plus
    what an older version left: a NaN, an entry that does not parse, a reply without
    ``format``. Returns the plan message and the flown positions."""
    scene = load_scene("demo-2d")
    fields, poi, _ = P.scene_to_payload(scene)
    plan = P.plan_to_payload(plan_scene(scene, "approx"), plan_id="p1", scene_revision="r1", time=1.0)
    flown = [[0.5, 0.5, ALTITUDE], [1.0, 0.75, ALTITUDE]]
    with Journal(path) as j:
        j.append("service_started", {"prefix": "vantage/", "approval": "manual"})
        digest = j.put_blob("map", {**fields, "altitude": ALTITUDE})
        j.append("scene", {"changed": ["map"], "map": digest, "rewards": None,
                           "poi": P.poi_to_payload(poi) if poi else None})
        j.append("state", {"from": "idle", "to": "planning", "reason": "new scene", "plan_id": None,
                           "pending_plan_id": None})
        j.append("plan", {**plan, "planning_s": 0.25})
        j.append("plan_state", {"id": "p1", "state": "approved", "reason": ""})
        j.append("command", {"command": "approve", "plan_id": "p1", "identity": None, "authenticated": False})
        j.append("reply", P.reply_to_payload("approve", True, "executing", plan_id="p1"))
        for k, position in enumerate(flown, start=1):
            j.append("progress", {"plan_id": "p1", "index": k, "total": len(flown), "position": position})
    db = sqlite3.connect(path)  # what an older version wrote, as it wrote it
    with db:
        db.execute("INSERT INTO entries (time, kind, data) VALUES (?, ?, ?)",
                   (2e9, "planning_failed", '{"reason": "x", "risk": NaN}'))
        db.execute("INSERT INTO entries (time, kind, data) VALUES (?, ?, ?)", (2e9 + 1, "event", "{not json"))
        db.execute("INSERT INTO entries (time, kind, data) VALUES (?, ?, ?)",
                   (2e9 + 2, "reply", '{"command": "land", "ok": true}'))
    db.close()
    return {"plan": plan, "flown": flown}


def _not_strict(constant: str):
    raise AssertionError(f"{constant} in an exported message: not strict JSON")


def _read(path: Path):
    from mcap.reader import make_reader

    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        messages = [(channel.topic, schema, message) for schema, channel, message in reader.iter_messages()]
    return summary, messages


def test_export_mcap_channels_schemas_counts_times(tmp_path, capsys):
    made = _journal(tmp_path / "j.sqlite")
    out = tmp_path / "mission.mcap"
    assert main(["journal", "export", str(tmp_path / "j.sqlite"), "--mcap", str(out)]) == 0
    captured = capsys.readouterr()
    notes = captured.err.splitlines()
    assert len(notes) == 2 and "1 non-finite" in notes[0] and "reply entries" in notes[1], captured.err
    assert out.stat().st_mode & 0o777 != 0o600  # an ordinary file, not mkstemp's private one

    with Journal(tmp_path / "j.sqlite", readonly=True) as j:
        entries = j.entries()
    summary, messages = _read(out)

    # one channel per kind (unreadable entries apart), plus the two derived ones
    kinds = Counter(e["kind"] for e in entries if "error" not in e)
    expected = {f"/vantage/{k}": n for k, n in kinds.items()}
    expected.update({UNREADABLE_TOPIC: 1, POSE_TOPIC: len(made["flown"]), PLAN_PATH_TOPIC: 1})
    assert Counter(topic for topic, _, _ in messages) == expected
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == set(expected)
    assert all(c.message_encoding == "json" for c in topics.values())
    assert summary.statistics.message_count == sum(expected.values())
    counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
    assert counts == expected

    schemas = {topic: summary.schemas[c.schema_id] for topic, c in topics.items()}
    assert all(s.encoding == "jsonschema" for s in schemas.values())
    assert schemas["/vantage/plan"].name == "vantage.plan/2"
    assert schemas["/vantage/state"].name == "vantage.journal.state"
    assert schemas["/vantage/reply"].name == "vantage.journal.reply"  # an old entry does not fit vantage.reply/1
    assert schemas[POSE_TOPIC].name == "foxglove.PoseInFrame"
    assert schemas[PLAN_PATH_TOPIC].name == "foxglove.SceneUpdate"
    plan_schema = json.loads(schemas["/vantage/plan"].data)
    assert {k: v for k, v in plan_schema.items() if k != "properties"} == \
        {k: v for k, v in P.SCHEMAS["plan"].items() if k != "properties"}
    assert set(plan_schema["properties"]) == {*P.SCHEMAS["plan"]["properties"], "planning_s"}

    # every message: strict JSON that fits its channel's schema, at its entry's time
    by_seq = {e["seq"]: e for e in entries}
    for topic, schema, message in messages:
        assert message.log_time == message.publish_time
        entry = by_seq[message.sequence]
        assert message.log_time == round(entry["time"] * 1e9)
        text = message.data.decode()
        decoded = json.loads(text, parse_constant=_not_strict)
        P.validate(decoded, json.loads(schema.data), topic)
        if topic == f"/vantage/{entry['kind']}":
            nan_as_null = {"risk": None} if entry["kind"] == "planning_failed" else {}
            assert decoded == {**entry["data"], **nan_as_null}
    assert [m.log_time for _, _, m in messages] == sorted(m.log_time for _, _, m in messages)

    plan = next(json.loads(m.data) for t, _, m in messages if t == "/vantage/plan")
    P.validate({k: v for k, v in plan.items() if k != "planning_s"}, P.SCHEMAS["plan"])
    poses = [json.loads(m.data) for t, _, m in messages if t == POSE_TOPIC]
    assert [[p["pose"]["position"][c] for c in "xyz"] for p in poses] == made["flown"]
    assert all(p["frame_id"] == "map" and p["pose"]["orientation"]["w"] == 1.0 for p in poses)
    stamp = poses[0]["timestamp"]
    pose_time = next(m.log_time for t, _, m in messages if t == POSE_TOPIC)
    assert stamp["sec"] * 10**9 + stamp["nsec"] == pose_time
    (line,) = json.loads(next(m.data for t, _, m in messages if t == PLAN_PATH_TOPIC))["entities"][0]["lines"]
    assert [[p["x"], p["y"]] for p in line["points"]] == made["plan"]["points"]
    assert {p["z"] for p in line["points"]} == {ALTITUDE}  # a 2-D plan flown at the map's altitude
    unreadable = json.loads(next(m.data for t, _, m in messages if t == UNREADABLE_TOPIC))
    assert unreadable["kind"] == "event" and "unreadable" in unreadable["error"]


def test_export_mcap_leaves_the_json_lines_export_alone(tmp_path, capsys):
    _journal(tmp_path / "j.sqlite")
    assert main(["journal", "export", str(tmp_path / "j.sqlite")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 12 and all(json.loads(line)["seq"] for line in lines)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["j.sqlite"]


def test_export_mcap_refuses_its_own_journal_and_leaves_nothing_behind(tmp_path, capsys):
    path = tmp_path / "j.sqlite"
    _journal(path)
    before = path.read_bytes()
    assert main(["journal", "export", str(path), "--mcap", str(path)]) == 2
    assert "is the journal being exported" in capsys.readouterr().err
    assert path.read_bytes() == before
    assert main(["journal", "export", str(tmp_path / "missing.sqlite"), "--mcap", str(tmp_path / "o.mcap")]) == 2
    assert "no journal at" in capsys.readouterr().err
    with pytest.raises(SystemExit) as refused:  # argparse: the blobs go with the JSON lines only
        main(["journal", "export", str(path), "--mcap", str(tmp_path / "o.mcap"), "--blobs"])
    assert refused.value.code == 2 and "not allowed with" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["j.sqlite"]  # no partial or temporary file


@pytest.mark.slow
def test_bad_output_path_is_one_line_before_the_journal_is_read(tmp_path):
    """The journal does not exist either: the error names the output, so it was checked first."""
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    for out, needle in ((tmp_path / "no-such-folder" / "o.mcap", "no folder"),
                        (a_file / "o.mcap", "not a folder"), (tmp_path, "it is a folder")):
        proc = subprocess.run([sys.executable, "-m", "vantage", "journal", "export", str(tmp_path / "missing"),
                               "--mcap", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=60)
        lines = proc.stderr.splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert f"cannot write {out}" in lines[0] and needle in lines[0], lines[0]
