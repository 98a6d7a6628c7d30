"""Vectorisation on hand-made scenes: frames, nearest-K with the vulnerable cap, resampling, boundaries, masks,
traffic lights, route lanes, targets. No devkit."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nuplan_pidimt.config import FeatureConfig
from nuplan_pidimt.features.builder import build_features, build_targets, collate, select_agents, \
    select_nearest_with_cap
from nuplan_pidimt.features.geometry import match_timestamps, point_polyline_distance
from nuplan_pidimt.geometry.planar import points_to_local, poses_to_global, poses_to_local, resample_by_count, \
    wrap_angle
from nuplan_pidimt.features.raw import AgentKind, EgoTrack, MapLane, ObjectFrame, RawFuture, RawScene, \
    StaticKind, TrafficLight
from nuplan_pidimt.schema import AgentChannel, LaneChannel, StaticChannel, expected_shapes, \
    validate_batch

CFG = FeatureConfig(past_frames=6, past_dt_s=0.1, future_steps=4, future_dt_s=0.1, num_neighbors=3,
                    num_predicted_neighbors=2, max_vulnerable_agents=1, num_static_objects=2, num_lanes=3,
                    lane_points=3, num_route_lanes=2, agent_radius_m=50.0, map_radius_m=30.0)
ORIGIN = (10.0, 5.0, math.pi / 2)  # ego at (10, 5) facing +y: local x = global +y, local y = global -x


def ego_track(dt=0.05, n=11, origin=ORIGIN) -> EgoTrack:
    """Ego driving at 2 m/s along its heading, sampled every dt (20 Hz by default), last = now (t = 10 s)."""
    t = 10.0 - dt * np.arange(n - 1, -1, -1)
    back = 2.0 * (10.0 - t)  # distance behind the current pose
    x = origin[0] - back * math.cos(origin[2])
    y = origin[1] - back * math.sin(origin[2])
    poses = np.stack([x, y, np.full(n, origin[2])], axis=-1)
    return EgoTrack(t, poses, np.tile([2.0, 0.1], (n, 1)), np.tile([0.5, -0.2], (n, 1)), np.full(n, 0.05),
                    np.full(n, 0.01), width_m=2.0, length_m=5.0)


def frame(t, tokens, kinds, xy_global, heading=math.pi / 2, vel=(0.0, 1.0)) -> ObjectFrame:
    m = len(tokens)
    poses = np.concatenate([np.asarray(xy_global, float).reshape(m, 2), np.full((m, 1), heading)], axis=1)
    return ObjectFrame(t, tokens, kinds, poses, np.tile(vel, (m, 1)), np.tile([2.0, 4.0], (m, 1)))


def straight_lane(lane_id, roadblock, x, y0, y1, connector=False, limit=None) -> MapLane:
    """A lane along +y (the ego's forward) at global x, from y0 to y1, 3.5 m wide."""
    ys = np.linspace(y0, y1, 5)
    c = np.stack([np.full(5, x), ys], axis=-1)
    return MapLane(lane_id, roadblock, c, c + [-1.75, 0.0], c + [1.75, 0.0], limit, connector)


def scene(**kw) -> RawScene:
    args = dict(ego=ego_track(), agent_frames=[], static_objects=ObjectFrame.empty(10.0), lanes=[],
                traffic_lights={}, route_roadblock_ids=())
    args.update(kw)
    return RawScene(**args)


# --- geometry --------------------------------------------------------------------------------------------------
def test_frame_transform_of_a_known_pose():
    # ego at (10, 5) facing +y: a point 2 m ahead is global (10, 7); a point 1 m to its left is global (9, 5)
    np.testing.assert_allclose(points_to_local([[10.0, 7.0], [9.0, 5.0]], ORIGIN), [[2.0, 0.0], [0.0, 1.0]],
                               atol=1e-12)
    pose = poses_to_local([[10.0, 7.0, math.pi]], ORIGIN)[0]
    np.testing.assert_allclose(pose, [2.0, 0.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(poses_to_global(poses_to_local([[3.0, -4.0, 0.3]], ORIGIN), ORIGIN),
                               [[3.0, -4.0, 0.3]], atol=1e-12)
    assert wrap_angle(np.array([3 * math.pi / 2]))[0] == pytest.approx(-math.pi / 2)


def test_resampling_by_arc_length_hand_computed():
    # L-shape of length 3 + 4 = 7 -> 8 points one metre apart, across the corner
    out = resample_by_count([[0, 0], [3, 0], [3, 4]], 8)
    np.testing.assert_allclose(out, [[0, 0], [1, 0], [2, 0], [3, 0], [3, 1], [3, 2], [3, 3], [3, 4]], atol=1e-12)
    # duplicate points are ignored; a degenerate line repeats its point
    np.testing.assert_allclose(resample_by_count([[0, 0], [0, 0], [2, 0]], 3), [[0, 0], [1, 0], [2, 0]])
    np.testing.assert_allclose(resample_by_count([[1, 1]], 2), [[1, 1], [1, 1]])
    with pytest.raises(ValueError, match="empty"):
        resample_by_count(np.zeros((0, 2)), 3)


def test_point_polyline_distance_uses_segments():
    assert point_polyline_distance([1.0, 2.0], [[0, 0], [4, 0]]) == pytest.approx(2.0)  # foot inside segment
    assert point_polyline_distance([-3.0, 4.0], [[0, 0], [4, 0]]) == pytest.approx(5.0)  # beyond the end


def test_match_timestamps_picks_the_10hz_grid_from_a_20hz_buffer():
    avail = np.arange(0.0, 1.0001, 0.05)
    idx = match_timestamps(avail, np.array([0.5, 0.8, 1.0, 1.3]), tolerance_s=0.05)
    np.testing.assert_array_equal(idx, [10, 16, 20, -1])


# --- agents ----------------------------------------------------------------------------------------------------
def test_nearest_k_with_vulnerable_cap():
    d = np.array([5.0, 1.0, 2.0, 3.0, 4.0, 60.0])
    vul = np.array([False, True, True, False, True, False])
    # K = 3, cap 1: nearest pedestrian (1), then vehicles 3, 0 (the other pedestrians skipped), ordered by distance
    np.testing.assert_array_equal(select_nearest_with_cap(d, vul, 3, 1, 50.0), [1, 3, 0])
    # K = 5: only 3 non-capped candidates in range -> free slots are filled with the skipped pedestrians
    np.testing.assert_array_equal(select_nearest_with_cap(d, vul, 5, 1, 50.0), [1, 2, 3, 4, 0])
    # the radius drops index 5 even with free slots
    assert 5 not in select_nearest_with_cap(d, vul, 6, 6, 50.0)


def test_agent_features_order_cap_frames_and_masks():
    v, p, b = int(AgentKind.VEHICLE), int(AgentKind.PEDESTRIAN), int(AgentKind.BICYCLE)
    # current frame (t = 10): ped 1 m ahead, bike 2 m ahead, car 3 m ahead, car 20 m ahead, car 80 m (too far)
    ahead = lambda d: (10.0, 5.0 + d)  # noqa: E731  (global xy of a point d metres ahead of the ego)
    now = frame(10.0, ["ped", "bike", "car3", "car20", "far"], [p, b, v, v, v],
                [ahead(1), ahead(2), ahead(3), ahead(20), ahead(80)])
    # history at 20 Hz; "car3" is missing at t = 9.8 and "ped" appears only now
    frames = []
    for t in np.arange(9.5, 9.999, 0.05):
        toks = ["car3", "car20", "bike"] if abs(t - 9.8) > 1e-6 else ["car20", "bike"]
        frames.append(frame(float(t), toks, [v, v, b][-len(toks):] if len(toks) == 2 else [v, v, b],
                            [ahead(3), ahead(20), ahead(2)][-len(toks):] if len(toks) == 2 else
                            [ahead(3), ahead(20), ahead(2)]))
    frames.append(now)
    raw = scene(agent_frames=frames)
    assert select_agents(raw, CFG) == ("ped", "car3", "car20")  # cap 1 vulnerable: bike dropped, far dropped
    f = build_features(raw, CFG)
    ap, m = f["agents_past"], f["agents_past_mask"]
    assert ap.shape == (4, 6, 11) and m.shape == (4, 6)
    # slot 1 = ped: only the current frame is real, the rest masked and zero (no back-fill)
    assert m[1].tolist() == [False] * 5 + [True]
    assert torch.all(ap[1, :5] == 0)
    np.testing.assert_allclose(ap[1, -1, [AgentChannel.X, AgentChannel.Y]].numpy(), [1.0, 0.0], atol=1e-5)
    assert ap[1, -1, AgentChannel.PEDESTRIAN] == 1 and ap[1, -1, AgentChannel.VEHICLE] == 0
    # slot 2 = car3: grid times 9.5, 9.6, ..., 10.0; missing at 9.8 (index 3)
    assert m[2].tolist() == [True, True, True, False, True, True]
    # heading equal to the ego's -> cos 1, sin 0; global velocity (0, 1) = 1 m/s forward
    np.testing.assert_allclose(ap[2, -1, [AgentChannel.COS, AgentChannel.SIN, AgentChannel.VX, AgentChannel.VY]]
                               .numpy(), [1.0, 0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(ap[2, -1, [AgentChannel.WIDTH, AgentChannel.LENGTH]].numpy(), [2.0, 4.0])


def test_free_slots_take_capped_agents_and_padding_is_masked():
    cfg = FeatureConfig(**{**CFG.__dict__, "num_neighbors": 4})
    now = frame(10.0, ["ped", "bike"], [int(AgentKind.PEDESTRIAN), int(AgentKind.BICYCLE)],
                [(10.0, 6.0), (10.0, 7.0)])
    f = build_features(scene(agent_frames=[now]), cfg)
    assert select_agents(scene(agent_frames=[now]), cfg) == ("ped", "bike")
    assert f["agents_past_mask"][1:, -1].tolist() == [True, True, False, False]
    assert torch.all(f["agents_past"][3:] == 0)


def test_ego_row_and_ego_current_are_real_dynamics():
    f = build_features(scene(), CFG)
    ego = f["agents_past"][0]
    assert f["agents_past_mask"][0].all()  # 20 Hz ego history covers the 0.5 s grid
    # 0.1 s steps at 2 m/s straight ahead: x = -1.0, -0.8, ..., 0
    np.testing.assert_allclose(ego[:, AgentChannel.X].numpy(), [-1.0, -0.8, -0.6, -0.4, -0.2, 0.0], atol=1e-5)
    np.testing.assert_allclose(ego[:, AgentChannel.VX].numpy(), 2.0, atol=1e-6)
    np.testing.assert_allclose(ego[:, AgentChannel.VY].numpy(), 0.1, atol=1e-6)
    np.testing.assert_allclose(f["ego_current"].numpy(), [0, 0, 1, 0, 2.0, 0.1, 0.5, -0.2, 0.05, 0.01], atol=1e-6)
    # a 10 Hz buffer with one dropped entry: that grid frame is masked
    track = ego_track(dt=0.1, n=6)
    keep = [0, 1, 3, 4, 5]
    sparse = EgoTrack(track.timestamps_s[keep], track.poses[keep], track.velocities[keep],
                      track.accelerations[keep], track.steering_rad[keep], track.yaw_rate_radps[keep])
    assert build_features(scene(ego=sparse), CFG)["agents_past_mask"][0].tolist() == [True, True, False, True,
                                                                                      True, True]


def test_static_objects_nearest_with_one_hot():
    st = ObjectFrame(10.0, ["cone", "barrier", "sign"],
                     [int(StaticKind.TRAFFIC_CONE), int(StaticKind.BARRIER), int(StaticKind.CZONE_SIGN)],
                     [[10.0, 9.0, 0.0], [10.0, 6.0, 0.0], [10.0, 30.0, 0.0]], np.zeros((3, 2)),
                     [[0.5, 0.5], [1.0, 3.0], [1.0, 1.0]])
    f = build_features(scene(static_objects=st), CFG)
    so = f["static_objects"]
    assert f["static_objects_mask"].tolist() == [True, True]
    np.testing.assert_allclose(so[0, [StaticChannel.X, StaticChannel.Y]].numpy(), [1.0, 0.0], atol=1e-5)
    assert so[0, StaticChannel.BARRIER] == 1 and so[1, StaticChannel.TRAFFIC_CONE] == 1
    # heading 0 globally = -pi/2 in the ego frame
    np.testing.assert_allclose(so[0, [StaticChannel.COS, StaticChannel.SIN]].numpy(), [0.0, -1.0], atol=1e-6)


# --- lanes -----------------------------------------------------------------------------------------------------
def test_lanes_resampled_with_boundary_offsets_and_traffic_lights():
    ego_lane = straight_lane("L1", "rb1", 10.0, 0.0, 20.0, limit=13.0)  # through the ego
    conn = straight_lane("C1", "rbc1", 13.5, 5.0, 30.0, connector=True)  # 3.5 m right, from abeam
    far = straight_lane("Lfar", "rb9", 60.0, 0.0, 10.0)  # 50 m away > map radius 30 m
    other = straight_lane("L2", "rb2", 6.5, 0.0, 20.0)  # 3.5 m left, not on route
    raw = scene(lanes=[far, conn, other, ego_lane], traffic_lights={"C1": TrafficLight.RED, "L1": TrafficLight.GREEN},
                route_roadblock_ids=("rb1", "rbc1"))
    f = build_features(raw, CFG)
    assert f["lanes_mask"].tolist() == [True, True, True]
    ln = f["lanes"]
    # order: L1 (0 m), then L2 and C1 at 3.5 m (tie broken by id: "C1" < "L2")
    # L1 from global y 0..20 = local x -5..15 at local y 0, 3 points -> x = -5, 5, 15
    np.testing.assert_allclose(ln[0, :, LaneChannel.X].numpy(), [-5.0, 5.0, 15.0], atol=1e-5)
    np.testing.assert_allclose(ln[0, :, LaneChannel.DX].numpy(), [10.0, 10.0, 10.0], atol=1e-5)
    # left boundary at global x - 1.75 = local y + 1.75; right = -1.75
    np.testing.assert_allclose(ln[0, :, LaneChannel.LEFT_DY].numpy(), 1.75, atol=1e-5)
    np.testing.assert_allclose(ln[0, :, LaneChannel.RIGHT_DY].numpy(), -1.75, atol=1e-5)
    np.testing.assert_allclose(ln[0, :, LaneChannel.LEFT_DX].numpy(), 0.0, atol=1e-5)
    # lanes ignore traffic-light data (unknown); the connector carries its red light
    assert ln[0, 0, LaneChannel.TL_UNKNOWN] == 1 and ln[0, 0, LaneChannel.TL_GREEN] == 0
    assert ln[1, 0, LaneChannel.TL_RED] == 1 and ln[1, :, LaneChannel.TL_GREEN:].sum() == 3
    np.testing.assert_allclose(ln[1, 0, LaneChannel.Y].numpy(), -3.5, atol=1e-5)
    assert ln[2, 0, LaneChannel.TL_UNKNOWN] == 1
    assert f["lanes_has_speed_limit"].tolist() == [True, False, False]
    np.testing.assert_allclose(f["lanes_speed_limit"].numpy(), [13.0, 0.0, 0.0])
    # route lanes: the lanes on rb1 / rbc1, nearest first
    assert f["route_lanes_mask"].tolist() == [True, True]
    torch.testing.assert_close(f["route_lanes"][0], ln[0])
    torch.testing.assert_close(f["route_lanes"][1], ln[1])


def test_no_lanes_gives_all_masked_and_schema_holds():
    f = build_features(scene(), CFG)
    assert not f["lanes_mask"].any() and not f["route_lanes_mask"].any()
    shapes = expected_shapes(CFG)
    for k, t in f.items():
        assert tuple(t.shape) == shapes[k][0] and t.dtype == shapes[k][1], k
    validate_batch(collate([f, f]), CFG)


def test_non_finite_raw_input_is_named():
    track = ego_track()
    track.velocities[-1, 0] = float("nan")
    with pytest.raises(ValueError, match="agents_past|ego_current"):
        build_features(scene(ego=track), CFG)


# --- targets ---------------------------------------------------------------------------------------------------
def test_targets_ego_and_first_neighbours_in_the_current_frame():
    v = int(AgentKind.VEHICLE)
    now = frame(10.0, ["a", "b", "c"], [v, v, v], [(10.0, 6.0), (10.0, 8.0), (10.0, 9.0)])
    raw = scene(agent_frames=[now])
    fut_t = 10.0 + 0.05 * np.arange(1, 9)  # 20 Hz future for 0.4 s
    ego_fut = np.stack([np.full(8, 10.0), 5.0 + 2.0 * (fut_t - 10.0), np.full(8, math.pi / 2)], axis=-1)
    # "b" (slot 2) vanishes after 0.2 s; "c" is slot 3 = not decoded (N - 1 = 2)
    frames = [frame(float(t), ["a", "b"] if t < 10.25 else ["a"], [v, v] if t < 10.25 else [v],
                    [(10.0, 6.0 + (t - 10.0)), (10.0, 8.0)] if t < 10.25 else [(10.0, 6.0 + (t - 10.0))])
              for t in fut_t]
    tg = build_targets(raw, RawFuture(fut_t, ego_fut, frames), CFG)
    af, m = tg["agents_future"], tg["agents_future_mask"]
    assert af.shape == (3, 4, 3)
    np.testing.assert_allclose(af[0, :, 0].numpy(), [0.2, 0.4, 0.6, 0.8], atol=1e-5)  # ego: 2 m/s ahead
    np.testing.assert_allclose(af[1, :, 0].numpy(), [1.1, 1.2, 1.3, 1.4], atol=1e-5)  # "a" 1 m ahead, 1 m/s
    assert m[2].tolist() == [True, True, False, False]
    assert torch.all(af[2, 2:] == 0)
    validate_batch(collate([{**build_features(raw, CFG), **tg}]), CFG, require_targets=True)


def test_features_package_imports_without_the_devkit():
    import subprocess
    import sys

    code = ("import sys; sys.modules['nuplan'] = None\n"
            "import nuplan_pidimt.features, nuplan_pidimt.features.trajectory, nuplan_pidimt.features.route\n"
            "print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
