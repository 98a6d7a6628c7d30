"""Route correction on hand-made roadblock graphs: off-route start, gaps, loops."""
from __future__ import annotations

import pytest

from nuplan_pidimt.features.route import RoadblockGraph, RouteCorrectionConfig, correct_route, fill_gaps, \
    remove_loops, shortest_path

# a - b - c - d - e   (main road), s -> b (side start), p parallel to b with p -> c
GRAPH = RoadblockGraph.from_edges([("a", "b"), ("b", "c"), ("c", "d"), ("d", "e"), ("s", "b"), ("p", "c"),
                                   ("x", "y")])


def test_on_route_start_drops_entries_behind_the_ego():
    assert correct_route(["a", "b", "c", "d"], ["c"], GRAPH) == ["c", "d"]


def test_off_route_start_is_connected_by_bfs():
    # ego in s (not on route); s -> b reaches the route: s is prepended, a (behind) dropped
    assert correct_route(["a", "b", "c", "d"], ["s"], GRAPH) == ["s", "b", "c", "d"]
    # ego in the parallel roadblock p: p -> c
    assert correct_route(["a", "b", "c", "d"], ["p"], GRAPH) == ["p", "c", "d"]


def test_start_candidates_prefer_an_on_route_one():
    assert correct_route(["a", "b", "c"], ["p", "b"], GRAPH) == ["b", "c"]


def test_unreachable_start_is_prepended_not_invented():
    assert correct_route(["a", "b"], ["x"], GRAPH) == ["x", "a", "b"]


def test_gap_is_filled_with_the_shortest_path():
    assert correct_route(["a", "d", "e"], [], GRAPH) == ["a", "b", "c", "d", "e"]
    assert fill_gaps(["a", "c"], GRAPH, max_depth=1) == ["a", "c"]  # path b-c needs 2 edges: kept as a gap
    assert fill_gaps(["a", "c"], GRAPH, max_depth=2) == ["a", "b", "c"]


def test_loops_are_cut():
    assert remove_loops(["a", "b", "c", "b", "d"]) == ["a", "b", "d"]
    assert remove_loops(["a", "b", "a", "b", "c"]) == ["a", "b", "c"]
    assert correct_route(["a", "b", "c", "d", "b", "c", "d", "e"], ["a"], GRAPH) == ["a", "b", "c", "d", "e"]


def test_empty_route_uses_the_ego_roadblock():
    assert correct_route([], ["c"], GRAPH) == ["c"]
    assert correct_route([], [], GRAPH) == []


def test_shortest_path_bfs_order_and_depth():
    assert shortest_path(GRAPH, ["a"], {"e"}, max_depth=4) == ["a", "b", "c", "d", "e"]
    assert shortest_path(GRAPH, ["a"], {"e"}, max_depth=3) is None
    assert shortest_path(GRAPH, ["s", "p"], {"c"}, max_depth=5) == ["p", "c"]  # nearer target wins


def test_config_validation():
    with pytest.raises(ValueError, match="max_search_depth"):
        RouteCorrectionConfig(max_search_depth=0)
