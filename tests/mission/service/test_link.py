"""The service's record of the flight (:mod:`mission.service.link`): the way out, which the
way home retraces, and the tether's record of every point flown."""

from __future__ import annotations

from mission.service.link import returned_to


def test_a_return_cut_short_leaves_the_way_out_up_to_where_the_vehicle_is():
    out = [(0.0, 0.0, 1.5), (1.0, 0.0, 1.5), (2.0, 0.0, 1.5), (3.0, 0.0, 1.5)]
    flown, track = list(out), list(out)
    returned_to(flown, track, (3.0, 0.0, 1.5))  # the way back starts where the way out ended
    returned_to(flown, track, (2.0, 0.0, 1.5))
    assert flown == out[:3]
    assert track == [*out, (3.0, 0.0, 1.5), (2.0, 0.0, 1.5)]  # the tether went out and came back
    # a new leg from there: the way home is it, reversed, then the rest of the old way out
    flown.append((2.0, 1.0, 1.5))
    assert list(reversed(flown)) == [(2.0, 1.0, 1.5), *reversed(out[:3])]


def test_home_reached_leaves_no_way_out():
    flown, track = [(0.0, 0.0, 1.5), (1.0, 0.0, 1.5)], []
    returned_to(flown, track, (0.5, -0.5, 1.5))  # above home: not a point of the way out
    assert flown == [] and track == [(0.5, -0.5, 1.5)]
