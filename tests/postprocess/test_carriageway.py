"""Carriageway projection: hand-computed bounds and projections on hand-made roads (no devkit)."""
import numpy as np
import pytest

from nuplan_pidimt.config import CarriagewayConfig, FeatureConfig
from nuplan_pidimt.features.raw import EgoTrack, ObjectFrame, RawScene
from nuplan_pidimt.features.route_frame import RouteFrame
from nuplan_pidimt.postprocess.carriageway import Bounds, CarriagewayProjection, carriageway_bounds, lane_bounds, \
    project_path

from tests.helpers.roads import lane, straight  # the hand-made roads of the route-frame tests

CC = CarriagewayConfig(enabled=True)  # edge margin 0.1 m
INSET = 2.297 / 2 + 0.1  # half the Pacifica's width + the margin


def scene(x, y, lanes, route, speed=5.0):
    ego = EgoTrack(np.array([0.0]), np.array([[x, y, 0.0]]), np.array([[speed, 0.0]]), np.zeros((1, 2)),
                   np.zeros(1), np.zeros(1))
    empty = ObjectFrame.empty(0.0)
    return RawScene(ego, [empty], empty, lanes, {}, tuple(route))


def sd_line(s0, s1, d, n=20):
    return np.stack([np.linspace(s0, s1, n), np.full(n, float(d))], axis=-1)


def test_lane_bounds_are_the_outermost_boundaries_of_the_lanes_covering_each_station():
    grid = np.arange(0.0, 151.0, 1.0)
    a = (sd_line(0, 100, 1.75), sd_line(0, 100, -1.75))  # lane at d = 0, s in [0, 100]
    b = (sd_line(50, 150, 5.25), sd_line(50, 150, 1.75))  # lane to its left, s in [50, 150]
    lo, hi = lane_bounds([a, b], grid)
    np.testing.assert_allclose(lo[:50], -1.75)
    np.testing.assert_allclose(hi[:50], 1.75)
    np.testing.assert_allclose(lo[50:101], -1.75)  # both lanes: the right one's right edge ...
    np.testing.assert_allclose(hi[50:101], 5.25)  # ... and the left one's left edge
    np.testing.assert_allclose(lo[101:], 1.75)
    np.testing.assert_allclose(hi[101:], 5.25)
    lo, hi = lane_bounds([a], np.array([-1.0, 101.0]))
    assert np.isnan(lo).all() and np.isnan(hi).all()  # no lane covers these stations


def flat_bounds(lo, hi, s_max=200.0):
    s = np.arange(0.0, s_max + 1.0)
    return Bounds(s, np.full(s.shape, lo), np.full(s.shape, hi))


def test_a_plan_inside_the_bounds_is_left_alone():
    plan = np.stack([np.arange(1.0, 81.0), np.linspace(0.0, 3.0, 80), np.zeros(80)], axis=-1)
    assert project_path(plan, 0.0, 10.0, flat_bounds(-0.5, 4.0), CC) is None


def test_a_drifting_plan_is_clipped_and_its_heading_follows_the_clipped_path():
    s = np.arange(1.0, 101.0)
    slope = 0.05
    plan = np.stack([s, slope * s, np.full(100, np.arctan(slope))], axis=-1)  # d reaches 4.0 at s = 80
    out = project_path(plan, 0.0, 10.0, flat_bounds(-0.5, 4.0), CC)
    np.testing.assert_allclose(out[:79], plan[:79])  # s <= 79: inside, unchanged
    np.testing.assert_allclose(out[80:, 1], 4.0)  # beyond: on the bound ...
    np.testing.assert_allclose(out[81:-1, 2], 0.0, atol=1e-12)  # ... running along it (slope 0)
    np.testing.assert_allclose(out[:, 0], s)  # stations (and so the timing) unchanged


def test_an_ego_beyond_a_bound_is_brought_back_over_the_reentry_distance():
    plan = np.stack([np.arange(1.0, 41.0), np.full(40, 5.0), np.zeros(40)], axis=-1)
    out = project_path(plan, 5.0, 0.0, flat_bounds(-0.5, 4.0), CC)  # 1 m beyond hi; speed 0 -> L = 20 m
    s = plan[:, 0]
    np.testing.assert_allclose(out[:, 1], 4.0 + np.clip(1.0 - s / 20.0, 0.0, 1.0), atol=1e-12)
    fast = project_path(plan, 5.0, 10.0, flat_bounds(-0.5, 4.0), CC)  # 10 m/s x 3 s = 30 m > 20 m
    np.testing.assert_allclose(fast[:, 1], 4.0 + np.clip(1.0 - s / 30.0, 0.0, 1.0), atol=1e-12)


def test_an_ego_far_off_the_route_lanes_or_without_lanes_is_left_alone():
    plan = np.stack([np.arange(1.0, 41.0), np.full(40, 7.0), np.zeros(40)], axis=-1)
    assert project_path(plan, 7.0, 5.0, flat_bounds(-0.5, 4.0), CC) is None  # 3 m beyond > max_excess_m
    s = np.arange(0.0, 50.0)
    nan = Bounds(s, np.full(50, np.nan), np.full(50, np.nan))
    assert project_path(plan, 0.0, 5.0, nan, CC) is None


def test_bounds_of_a_scene_on_a_two_lane_road():
    # two lanes of one roadblock at y = 0 and y = 3.5, a lane of another roadblock at y = 7 (not on the route)
    lanes = [lane("a", "rb1", straight(0, 300, 0.0)), lane("b", "rb1", straight(0, 300, 3.5)),
             lane("x", "rb9", straight(0, 300, 7.0))]
    raw = scene(50.0, 0.0, lanes, ["rb1"])
    frame = RouteFrame.from_scene(raw)
    b = carriageway_bounds(raw, frame, FeatureConfig(), CC, 100.0)
    np.testing.assert_allclose(b.lo, -1.75 + INSET, atol=1e-6)
    np.testing.assert_allclose(b.hi, 5.25 - INSET, atol=1e-6)


@pytest.mark.parametrize("ego_frame", [True, False])
def test_projection_of_a_plan_running_off_the_road_in_either_frame(ego_frame):
    lanes = [lane("a", "rb1", straight(0, 300, 0.0)), lane("b", "rb1", straight(0, 300, 3.5))]
    raw = scene(50.0, 0.0, lanes, ["rb1"])
    proj = CarriagewayProjection(CC, FeatureConfig(frame="ego" if ego_frame else "route"))
    x = np.arange(1.0, 81.0)
    plan = np.stack([x, -0.05 * x, np.full(80, -np.arctan(0.05))], axis=-1)  # drifts right off the road
    out = proj(plan, raw, None if ego_frame else RouteFrame.from_scene(raw))
    # on a straight road along +x the ego frame and the route frame coincide (the ego is on the line)
    low = -1.75 + INSET
    inside = plan[:, 1] >= low
    np.testing.assert_allclose(out[inside, :2], plan[inside, :2], atol=1e-9)
    last = np.flatnonzero(inside)[-1]  # its heading turns towards the clipped frame after it
    np.testing.assert_allclose(out[:last, 2], plan[:last, 2], atol=1e-9)
    np.testing.assert_allclose(out[~inside, 1], low, atol=1e-9)
    np.testing.assert_allclose(out[:, 0], x, atol=1e-9)
    assert proj.steps_projected == 1


def test_config_refuses_non_numbers():
    with pytest.raises(ValueError, match="edge_margin_m"):
        CarriagewayConfig(edge_margin_m=float("nan"))
    with pytest.raises(ValueError, match="station_step_m"):
        CarriagewayConfig(station_step_m=0.0)
