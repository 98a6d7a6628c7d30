"""Route frame and lane pieces: hand-computed answers on hand-made roads (no devkit)."""
import dataclasses

import numpy as np
import pytest

from nuplan_pidimt.config import FeatureConfig
from nuplan_pidimt.features.builder import build_features, build_targets, lane_pieces, scene_frame, split_polyline
from nuplan_pidimt.features.raw import EgoTrack, ObjectFrame, RawFuture, RawScene
from nuplan_pidimt.features.route_frame import RouteFrame, reference_line
from nuplan_pidimt.schema import AgentChannel, LaneChannel

from tests.helpers.roads import lane, straight


def arc(radius, theta0, theta1, n=400, centre=(0.0, 0.0)):
    t = np.linspace(theta0, theta1, n)
    return np.stack([centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t)], axis=-1)


def ego_at(x, y, h, speed=5.0):
    return EgoTrack(np.array([0.0]), np.array([[x, y, h]]), np.array([[speed, 0.0]]), np.zeros((1, 2)),
                    np.zeros(1), np.zeros(1))


def scene(ego, lanes, route):
    empty = ObjectFrame.empty(0.0)
    return RawScene(ego, [empty], empty, lanes, {}, tuple(route))


def test_straight_route_is_the_ego_frame_shifted_by_the_lateral_offset():
    raw = scene(ego_at(10.0, 1.0, 0.0), [lane("a", "rb1", straight(0, 200, 0.0))], ["rb1"])
    frame = RouteFrame.from_scene(raw)
    sd, ref = frame.points_to_route(np.array([[10.0, 3.0], [-5.0, 0.0]]))
    # ego local (10, 3) is global (20, 4): s = 10 from the ego's projection (10, 0), d = 4
    np.testing.assert_allclose(sd, [[10.0, 4.0], [-5.0, 1.0]], atol=1e-9)
    np.testing.assert_allclose(ref, 0.0, atol=1e-12)
    # the line extends straight past the lane's end (ahead) and its start (behind)
    np.testing.assert_allclose(frame.points_to_route(np.array([[400.0, -1.0]]))[0], [[400.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(frame.points_to_route(np.array([[-80.0, -1.0]]))[0], [[-80.0, 0.0]], atol=1e-6)


def test_curve_maps_to_a_straight_road_and_back():
    radius = 30.0  # left curve around (0, 30), the ego at its start heading +x
    centre = arc(radius, -np.pi / 2, np.pi / 2, centre=(0.0, radius))
    raw = scene(ego_at(0.0, 0.0, 0.0), [lane("a", "rb1", centre)], ["rb1"])
    frame = RouteFrame.from_scene(raw)
    theta = np.array([0.2, 0.6, 1.0])  # along the curve; 2 m to its left (towards the centre)
    pts = np.stack([(radius - 2.0) * np.sin(theta), radius - (radius - 2.0) * np.cos(theta)], axis=-1)
    sd, ref = frame.points_to_route(pts)
    # arc length, to within the polyline's corner effect d * step / (2 R) = 0.033 m
    np.testing.assert_allclose(sd[:, 0], radius * theta, atol=0.04)
    np.testing.assert_allclose(sd[:, 1], 2.0, atol=0.01)
    np.testing.assert_allclose(ref, theta, atol=0.02)
    poses = np.concatenate([pts, (theta + 0.1)[:, None]], axis=-1)
    back = frame.poses_to_ego(frame.poses_to_route(poses))
    np.testing.assert_allclose(back, poses, atol=1e-6)
    # a plan that keeps the lane is (s, 0, 0) in the route frame whatever the curvature
    plan = frame.poses_to_ego(np.stack([radius * theta, np.zeros(3), np.zeros(3)], axis=-1))
    np.testing.assert_allclose(np.linalg.norm(plan[:, :2] - [0.0, radius], axis=1), radius, atol=0.01)


def test_reference_line_follows_the_route_through_the_turn_and_not_the_other_branch():
    a = lane("a", "rb1", straight(-50, 0, 0.0))
    right = lane("c_right", "rbc_r", arc(15.0, np.pi / 2, 0.0, centre=(0.0, -15.0)))  # to (15, -15) heading -y
    ahead = lane("c_ahead", "rbc_s", straight(0, 30, 0.0))
    b = lane("b", "rb2", np.stack([np.full(50, 15.0), np.linspace(-15, -100, 50)], axis=-1))
    raw = scene(ego_at(-20.0, 0.5, 0.0), [a, right, ahead, b], ["rb1", "rbc_r", "rb2"])
    line = reference_line(raw)
    assert np.min(np.linalg.norm(line - [15.0, -60.0], axis=1)) < 0.6  # it turns right and runs down lane b
    assert np.min(np.linalg.norm(line - [25.0, 0.0], axis=1)) > 5.0  # never straight on
    spacing = np.linalg.norm(np.diff(line, axis=0), axis=1)
    assert spacing.max() <= 1.0 + 1e-9


def test_reference_line_starts_in_the_lane_the_route_continues_from():
    left = lane("l", "rb1", straight(-50, 0, 0.0))
    right_lane = lane("r", "rb1", straight(-50, 0, -3.5))
    turn = lane("t", "rbc", arc(12.0, np.pi / 2, 0.0, centre=(0.0, -15.5)))  # from the right lane only
    raw = scene(ego_at(-30.0, 0.0, 0.0), [left, right_lane, turn], ["rb1", "rbc"])
    frame = RouteFrame.from_scene(raw)
    np.testing.assert_allclose(frame.points_to_route(np.zeros((1, 2)))[0], [[0.0, 3.5]], atol=1e-6)


def test_no_route_lane_near_the_ego_gives_the_ego_frame():
    raw = scene(ego_at(5.0, 5.0, 0.3), [lane("a", "rb1", straight(0, 100, 50.0))], ["rb1"])
    frame = RouteFrame.from_scene(raw)
    pts = np.array([[10.0, -2.0], [-30.0, 4.0]])
    np.testing.assert_allclose(frame.points_to_route(pts)[0], pts, atol=1e-9)


def test_split_polyline_and_long_curved_lane_pieces_keep_its_shape():
    radius = 100.0
    centre = arc(radius, 0.0, 3.0, n=600)  # 300 m
    long_lane = lane("x", "rb", centre)
    pieces = lane_pieces(long_lane, 40.0)
    assert [p.lane_id for p in pieces] == [f"x#{k}" for k in range(8)]  # ceil(300 / 40)
    for p, q in zip(pieces[:-1], pieces[1:]):
        np.testing.assert_allclose(p.centerline[-1], q.centerline[0])
    lengths = [np.sum(np.linalg.norm(np.diff(p.centerline, axis=0), axis=1)) for p in pieces]
    np.testing.assert_allclose(lengths, 37.5, atol=0.01)

    def sagitta(points):  # largest distance of the resampled polyline's chord midpoints from the circle
        mid = 0.5 * (points[1:] + points[:-1])
        return np.max(np.abs(np.linalg.norm(mid, axis=1) - radius))

    whole = long_lane.resampled(20)[0]
    cut = np.concatenate([p.resampled(20)[0] for p in pieces])
    assert sagitta(whole) == pytest.approx((300 / 19) ** 2 / (8 * radius), rel=0.02)  # 0.31 m
    assert sagitta(cut) < 0.006  # 2 m chords: 0.0049 m
    assert split_polyline(np.array([[0.0, 0.0], [1.0, 0.0]]), 1)[0].shape == (2, 2)


def test_features_and_targets_in_the_route_frame_on_a_curve():
    radius = 40.0
    cfg = dataclasses.replace(FeatureConfig(), frame="route", lane_segment_m=30.0)
    centre = arc(radius, -np.pi / 2, np.pi, centre=(0.0, radius))
    raw = scene(ego_at(0.0, 0.0, 0.0), [lane("a", "rb1", centre)], ["rb1"])
    feats = build_features(raw, cfg)
    lanes = feats["lanes"][feats["lanes_mask"]].numpy()
    # on the road's own lane every centre point has d = 0 and runs along +s, boundaries at +-1.75
    np.testing.assert_allclose(lanes[..., LaneChannel.Y], 0.0, atol=0.02)
    np.testing.assert_allclose(lanes[..., LaneChannel.DY], 0.0, atol=0.02)
    np.testing.assert_allclose(lanes[..., LaneChannel.LEFT_DY], 1.75, atol=0.02)
    np.testing.assert_allclose(lanes[..., LaneChannel.RIGHT_DY], -1.75, atol=0.02)
    ego = feats["agents_past"][0, -1].numpy()
    np.testing.assert_allclose(ego[[AgentChannel.X, AgentChannel.Y, AgentChannel.COS, AgentChannel.SIN,
                                    AgentChannel.VX, AgentChannel.VY]], [0, 0, 1, 0, 5, 0], atol=0.07)
    # (headings are the 1 m chords': within step / (2 R) = 0.0125 rad of the tangent; 5 m/s * 0.0125 = 0.06)
    theta = np.linspace(0.01, 1.0, cfg.future_steps)  # the expert drives the curve
    future = RawFuture(0.1 * np.arange(1, cfg.future_steps + 1),
                       np.stack([radius * np.sin(theta), radius - radius * np.cos(theta), theta], axis=-1), [])
    poses = build_targets(raw, future, cfg)["agents_future"][0].numpy()
    np.testing.assert_allclose(poses[:, 0], radius * theta, atol=0.02)
    np.testing.assert_allclose(poses[:, 1:], 0.0, atol=0.02)
    frame = scene_frame(raw, cfg)
    np.testing.assert_allclose(frame.poses_to_ego(poses.astype(np.float64))[:, :2], future.ego_poses[:, :2],
                               atol=0.03)
    assert scene_frame(raw, FeatureConfig()) is None


def test_feature_config_rejects_bad_frame_values():
    with pytest.raises(ValueError, match="frame"):
        FeatureConfig(frame="frenet")
    with pytest.raises(ValueError, match="lane_segment_m"):
        FeatureConfig(lane_segment_m=float("nan"))
    with pytest.raises(ValueError, match="route_forward_m"):
        FeatureConfig(route_forward_m=float("inf"))
