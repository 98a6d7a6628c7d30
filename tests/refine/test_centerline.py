"""Route centerline: lane-level shortest path restricted to the route roadblocks, and its discretisation."""
from __future__ import annotations

import numpy as np
import pytest

from nuplan_pidimt.refine.observation.centerline import LaneGraph, LaneNode, build_centerline, route_lane_search


def line(x0, x1, y=0.0):
    return np.array([[x0, y], [x1, y]])


def graph():
    """Roadblocks A -> B -> C (route) and D (off route). A has lanes a1, a2; B: b1 (short via a1), b2 (long);
    b1 -> c1, b2 -> c1, a2 -> d1 (off route), a1 -> b2 too."""
    g = LaneGraph()
    g.add(LaneNode("a1", "A", ("b1", "b2"), 10.0, line(0, 10), 10.0))
    g.add(LaneNode("a2", "A", ("d1",), 10.0, line(0, 10, 3.5), 10.0))
    g.add(LaneNode("b1", "B", ("c1",), 20.0, line(10, 30), 12.0))
    g.add(LaneNode("b2", "B", ("c1",), 35.0, line(10, 30, 1.0), 12.0))
    g.add(LaneNode("c1", "C", (), 15.0, line(30, 45), float("nan")))
    g.add(LaneNode("d1", "D", (), 50.0, line(10, 60, 3.5), 10.0))
    return g


def test_shortest_route_path_to_the_deepest_roadblock():
    assert route_lane_search(graph(), ["a1"], ["A", "B", "C"]) == ["a1", "b1", "c1"]


def test_off_route_branches_are_ignored_and_depth_beats_cost():
    # from a2 the only successor leaves the route: the deepest reachable roadblock is A itself
    assert route_lane_search(graph(), ["a2"], ["A", "B", "C"]) == ["a2"]
    # with both starts, the one that reaches C wins although a2 alone costs 0
    assert route_lane_search(graph(), ["a2", "a1"], ["A", "B", "C"]) == ["a1", "b1", "c1"]


def test_max_roadblocks_limits_the_depth():
    assert route_lane_search(graph(), ["a1"], ["A", "B", "C"], max_roadblocks=1) == ["a1", "b1"]


def test_start_not_on_route_is_an_error():
    with pytest.raises(ValueError, match="start lanes"):
        route_lane_search(graph(), ["d1"], ["A", "B", "C"])


def test_build_centerline_concatenates_and_resamples():
    poses, limits = build_centerline(graph(), ["a1", "b1", "c1"], resolution_m=0.5, unknown_speed_limit_mps=15.0)
    assert poses.shape == (91, 3)  # 45 m at 0.5 m
    np.testing.assert_allclose(poses[:, 0], np.linspace(0, 45, 91))
    np.testing.assert_allclose(poses[:, 1:], 0.0, atol=1e-12)
    assert limits[0] == 10.0 and limits[40] == 12.0 and limits[-1] == 15.0  # x = 0, 20, 45


def test_start_lane_prefers_close_and_aligned():
    from nuplan_pidimt.refine.observation.centerline import start_lane

    g = graph()
    assert start_lane(g, 5.0, 0.2, 0.0, candidates=["a1", "a2"]) == "a1"
    assert start_lane(g, 5.0, 3.3, 0.0, candidates=["a1", "a2"]) == "a2"
    # a reversed lane at the same place loses on heading
    g.add(LaneNode("r1", "A", (), 10.0, line(10, 0, 0.0), 10.0))
    assert start_lane(g, 5.0, 0.0, np.pi, candidates=["a1", "r1"]) == "r1"


def test_lanes_containing_uses_polygons():
    from shapely.geometry import box

    from nuplan_pidimt.refine.observation.centerline import lanes_containing

    g = graph()
    g.lanes["a1"].polygon = box(0, -1.75, 10, 1.75)
    g.lanes["a2"].polygon = box(0, 1.75, 10, 5.25)
    assert lanes_containing(g, 5.0, 0.0) == ["a1"]
    assert sorted(lanes_containing(g, 5.0, 1.75)) == ["a1", "a2"]  # on the shared border: both
    assert lanes_containing(g, 50.0, 0.0) == []
