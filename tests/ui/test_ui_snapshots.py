"""Snapshots of the console's main screen for the demo scene (pytest-textual-snapshot).

Deterministic: a frozen clock (ages 0), no plan age, no timings. After an intended
change of the look: ``pytest tests/ui/test_ui_snapshots.py --snapshot-update`` and commit
the SVGs under tests/ui/__snapshots__/."""

from __future__ import annotations

import pytest

from tests.ui.test_ui_payloads import demo_app


@pytest.mark.parametrize("size", [(80, 24), (160, 48)], ids=["80x24", "160x48"])
def test_main_screen(snap_compare, size):
    assert snap_compare(demo_app(), terminal_size=size)
