"""docs/paper.md and its pictures are what the code computes today (they cannot drift)."""

from __future__ import annotations

import difflib
import subprocess
import sys
from pathlib import Path

import pytest

from mission.data import make_paper_doc

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_paper_doc_is_up_to_date():
    stale = []
    for rel, text in make_paper_doc.render().items():
        path = ROOT / rel
        old = path.read_text() if path.is_file() else ""
        if old != text:
            lines = difflib.unified_diff(old.splitlines(True), text.splitlines(True), rel, "now", n=1)
            diff = "".join(list(lines)[:20])
            stale.append(f"{rel} differs from what the code computes now:\n{diff}")
    assert not stale, ("\n".join(stale) + f"\nRegenerate with `{make_paper_doc.COMMAND}` (the risk model or a planner "
                       "changed the numbers) and commit what it writes.")


def test_paper_doc_shows_every_picture_and_scene():
    text = (ROOT / "docs" / "paper.md").read_text()
    for name in ("paper-corridors", "paper-approx-gap", "paper-narrow-pass"):
        assert f"]({name}.svg)" in text and (ROOT / "docs" / f"{name}.svg").is_file()
        assert f"$ vantage plan {name}" in text


def _block(text: str, command: str) -> list[str]:
    """The lines of the fenced block that starts with ``$ command``."""
    start = text.index(f"$ {command}\n")
    return text[start:].split("```", 1)[0].splitlines()[1:]


@pytest.mark.slow
@pytest.mark.parametrize("command", ["vantage plan paper-corridors", "vantage plan paper-approx-gap",
                                     "vantage plan paper-approx-gap --algorithm exact",
                                     "vantage plan paper-narrow-pass"])
def test_the_numbers_shown_are_what_vantage_plan_prints(command):
    doc = (ROOT / "docs" / "paper.md").read_text()
    proc = subprocess.run([sys.executable, "-m", "vantage", *command.split()[1:]], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    printed = [line for line in proc.stdout.splitlines() if not line.startswith("stats ")]
    assert _block(doc, command) == printed


@pytest.mark.slow
def test_the_pictures_are_what_vantage_plan_exports(tmp_path):
    """docs/paper-narrow-pass.svg is byte for byte `vantage plan paper-narrow-pass --export`."""
    out = tmp_path / "plan.svg"
    proc = subprocess.run([sys.executable, "-m", "vantage", "plan", "paper-narrow-pass", "--export", str(out)],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert out.read_text() == (ROOT / "docs" / "paper-narrow-pass.svg").read_text()
