"""Agent forecasts: constant velocity and lane following, on hand-made lanes with hand-computed answers."""
from __future__ import annotations

import numpy as np
import pytest
import shapely

from nuplan_pidimt.refine.observation.forecast import forecast_agents
from nuplan_pidimt.refine.scoring.lanes import LaneIndex
from nuplan_pidimt.refine.types import AgentsArray, AgentType, LaneItem

DT = 0.1
RADIUS_M = 50.0


def arc_lane(theta0: float, theta1: float, lane_id: str, radius_m: float = RADIUS_M) -> LaneItem:
    """A counter-clockwise arc lane of the given radius around the origin, 3.5 m wide."""
    theta = np.linspace(theta0, theta1, 200)
    baseline = radius_m * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    polygon = shapely.LineString(baseline).buffer(1.75, cap_style="flat")
    return LaneItem(polygon, baseline, 15.0, lane_id)


def agent_on_arc(theta: float, speed_mps: float, kind: AgentType = AgentType.VEHICLE, reverse: bool = False,
                 backing: bool = False):
    """An agent on the arc at angle ``theta``, heading along it (counter-clockwise; clockwise when ``reverse``);
    ``backing``: it moves against its heading."""
    x, y = RADIUS_M * np.cos(theta), RADIUS_M * np.sin(theta)
    h = theta + (-np.pi / 2 if reverse else np.pi / 2)
    v = -speed_mps if backing else speed_mps
    return AgentsArray(np.array([[x, y, h, v * np.cos(h), v * np.sin(h)]]), np.array([[4.8, 2.0]]),
                       np.array([kind]))


def radius_at(forecast, step: int) -> float:
    return float(np.hypot(*forecast.poses[0, step, :2]))


def test_constant_velocity_leaves_a_curved_lane_along_the_tangent():
    # 10 m/s for 3 s from the arc: sqrt(50^2 + 30^2) = 58.31 m from the centre
    f = forecast_agents(agent_on_arc(0.0, 10.0), 30, DT)
    assert radius_at(f, 30) == pytest.approx(np.hypot(RADIUS_M, 30.0), abs=1e-9)


def test_lane_following_stays_on_the_arc_at_the_agents_speed():
    lanes = LaneIndex([arc_lane(-0.2, 1.5, "arc")])
    f = forecast_agents(agent_on_arc(0.0, 10.0), 30, DT, mode="lane_following", lanes=lanes)
    # on the circle (the 2 m join chord and the 200-point polyline sag: centimetres), 30 m along it at 3 s
    for step in (10, 20, 30):
        assert radius_at(f, step) == pytest.approx(RADIUS_M, abs=0.05)
    angle = np.arctan2(f.poses[0, 30, 1], f.poses[0, 30, 0])
    assert angle * RADIUS_M == pytest.approx(30.0, abs=0.1)
    # heading along the arc, speed kept, row 0 untouched
    assert f.poses[0, 30, 2] == pytest.approx(angle + np.pi / 2, abs=0.02)
    assert np.allclose(f.speeds[0], 10.0)
    assert np.allclose(f.poses[0, 0], agent_on_arc(0.0, 10.0).states[0, :3])


def test_lane_following_continues_into_the_lane_that_starts_where_its_lane_ends():
    # the agent's lane ends after 0.3 rad (15 m); the next one continues the arc; a third starts there too but turns
    # away at 90 degrees and is not taken
    first, second = arc_lane(-0.2, 0.3, "first"), arc_lane(0.3, 1.5, "second")
    end = first.baseline[-1]
    side = LaneItem(shapely.LineString([end, end + [50.0, 0.0]]).buffer(1.75, cap_style="flat"),
                    np.array([end, end + [50.0, 0.0]]), 15.0, "side")
    f = forecast_agents(agent_on_arc(0.0, 10.0), 40, DT, mode="lane_following",
                        lanes=LaneIndex([first, side, second]))
    assert radius_at(f, 40) == pytest.approx(RADIUS_M, abs=0.05)  # 40 m along: 25 m into the second lane


def test_lane_following_continues_straight_past_the_last_lane():
    lane = arc_lane(-0.2, 0.3, "short")  # 15 m ahead of the agent, then nothing
    f = forecast_agents(agent_on_arc(0.0, 10.0), 30, DT, mode="lane_following", lanes=LaneIndex([lane]))
    end, h = lane.baseline[-1], 0.3 + np.pi / 2
    expected = end + (30.0 - RADIUS_M * 0.3) * np.array([np.cos(h), np.sin(h)])
    assert np.allclose(f.poses[0, 30, :2], expected, atol=0.1)


@pytest.mark.parametrize("agents", [agent_on_arc(0.0, 10.0, reverse=True),  # against the lane
                                    agent_on_arc(0.0, 3.0, backing=True),  # facing along it, moving back
                                    agent_on_arc(0.0, 10.0, kind=AgentType.PEDESTRIAN),
                                    agent_on_arc(0.0, 0.5)])  # below the minimum speed
def test_lane_following_leaves_other_agents_at_constant_velocity(agents):
    lanes = LaneIndex([arc_lane(-0.2, 1.5, "arc")])
    follow = forecast_agents(agents, 30, DT, mode="lane_following", lanes=lanes)
    constant = forecast_agents(agents, 30, DT)
    assert np.array_equal(follow.poses, constant.poses) and np.array_equal(follow.velocities, constant.velocities)


def test_lane_following_without_lanes_is_refused_and_unknown_modes_named():
    with pytest.raises(ValueError, match="needs the lanes"):
        forecast_agents(agent_on_arc(0.0, 10.0), 10, DT, mode="lane_following")
    with pytest.raises(ValueError, match="unknown mode 'curvy'"):
        forecast_agents(agent_on_arc(0.0, 10.0), 10, DT, mode="curvy")


def _overlapping_connectors():
    """A junction's two connectors from one lane end (the origin, heading +x): straight on for 30 m, and a left
    turn of radius 15 m (centre (0, 15)) that leaves tangentially, so the two overlap over their first metres."""
    straight = np.array([[0.0, 0.0], [30.0, 0.0]])
    theta = np.linspace(-np.pi / 2, 0.0, 200)
    left = np.stack([15.0 * np.cos(theta), 15.0 + 15.0 * np.sin(theta)], axis=-1)
    return LaneIndex([LaneItem(shapely.LineString(b).buffer(1.75, cap_style="flat"), b, 15.0, name)
                      for b, name in ((left, "left"), (straight, "straight"))])


def _vehicle(x, y, heading, speed):
    return AgentsArray(np.array([[x, y, heading, speed * np.cos(heading), speed * np.sin(heading)]]),
                       np.array([[4.8, 2.0]]), np.array([AgentType.VEHICLE]))


def test_lane_following_on_overlapping_connectors_takes_the_one_the_vehicle_drives():
    lanes = _overlapping_connectors()
    # 1 m in, heading straight: in both connectors (the turn's direction there is 1/15 rad off): straight on,
    # 16 m along it at 2 s
    f = forecast_agents(_vehicle(1.0, 0.0, 0.0, 8.0), 20, DT, mode="lane_following", lanes=lanes)
    assert np.allclose(f.poses[0, 20, :2], [17.0, 0.0], atol=0.05)
    # 20 degrees into the turn (x = 15 sin 20°, y = 15 (1 - cos 20°): 0.9 m off the straight connector's axis,
    # inside both), heading along the turn: it stays on the arc, 8 m further at 1 s (8 / 15 rad)
    a = np.deg2rad(20.0)
    f = forecast_agents(_vehicle(15.0 * np.sin(a), 15.0 * (1 - np.cos(a)), a, 8.0), 10, DT, mode="lane_following",
                        lanes=lanes)
    b = a + 8.0 / 15.0
    assert np.allclose(f.poses[0, 10, :2], [15.0 * np.sin(b), 15.0 * (1 - np.cos(b))], atol=0.3)
    assert np.hypot(f.poses[0, 10, 0], f.poses[0, 10, 1] - 15.0) == pytest.approx(15.0, abs=0.1)  # on the arc
