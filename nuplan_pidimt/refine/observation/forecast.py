"""Forecasts of the other agents over the refiner's horizon.

Constant velocity by default (PDM-Closed); or lane following: a moving vehicle or bicycle inside a lane that points
its way keeps its speed along that lane's baseline and the lanes that continue it (linked by position: a lane whose
baseline starts where the last one ends, pointing on); or the model's own neighbour predictions, continued at
constant velocity beyond their end. Shapes: A agents, T steps after now (T+1 states incl. now).

On a curve a constant-velocity forecast leaves its lane along the tangent: an oncoming car in the next lane is
forecast straight across the ego's, and every proposal that keeps the lane "collides" with it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, List, Optional

import numpy as np

from nuplan_pidimt.refine.geometry import Path
from nuplan_pidimt.refine.types import AgentsArray, AgentType

if TYPE_CHECKING:  # the scorer's lane index (nuplan_pidimt.refine.scoring imports this module's package)
    from nuplan_pidimt.refine.scoring.lanes import LaneIndex

FORECAST_MODES = ("constant_velocity", "lane_following", "predictions")
LANE_FOLLOWING_TYPES = (AgentType.VEHICLE, AgentType.BICYCLE)
LANE_FOLLOWING_MIN_SPEED_MPS = 1.0  # [m/s] slower agents keep their constant-velocity forecast
LANE_FOLLOWING_MAX_HEADING_ERROR_RAD = np.pi / 6  # agent heading against the lane's travel direction
LANE_LINK_DISTANCE_M = 1.0  # [m] a lane continues another when its baseline starts this close to the other's end
LANE_LINK_MAX_ANGLE_RAD = np.pi / 4  # ... and its first segment turns by at most this from the other's last
LANE_LINK_MAX_LANES = 12  # lanes chained at most per agent
_JOIN_AHEAD_M = 2.0  # [m] the forecast path joins the baseline this far ahead of the agent's projection


@dataclass
class AgentForecast:
    """Agent boxes over time.

    :ivar poses: [A, T+1, 3] x, y, heading of the box centre, row 0 = now.
    :ivar velocities: [A, T+1, 2] global vx, vy [m/s].
    :ivar sizes: [A, 2] length, width [m].
    :ivar is_static: [A] static objects.
    """

    poses: np.ndarray
    velocities: np.ndarray
    sizes: np.ndarray
    is_static: np.ndarray

    @property
    def speeds(self) -> np.ndarray:
        """[A, T+1] speed magnitude [m/s]."""
        return np.linalg.norm(self.velocities, axis=-1)


def _successor(starts: np.ndarray, start_dirs: np.ndarray, path: Path) -> int:
    """Index of the lane that continues ``path`` (its start within LANE_LINK_DISTANCE_M of the end, the straightest
    within LANE_LINK_MAX_ANGLE_RAD), -1 when none does."""
    end = path.xy[-1]
    h = path.heading[-1]
    near = np.flatnonzero(np.sum((starts - end) ** 2, axis=-1) <= LANE_LINK_DISTANCE_M ** 2)
    if len(near) == 0:
        return -1
    align = start_dirs[near] @ np.array([np.cos(h), np.sin(h)])
    ok = align >= np.cos(LANE_LINK_MAX_ANGLE_RAD)
    return int(near[ok][np.argmax(align[ok])]) if ok.any() else -1


def _lane_path_ahead(agent_xy: np.ndarray, lane_idx: int, lanes: "LaneIndex", length_m: float) -> Optional[Path]:
    """The path an agent at ``agent_xy`` in lane ``lane_idx`` drives along it and the lanes that continue it, at
    least ``length_m`` long (continued straight past the last lane); None when the lane has no baseline path."""
    lane = lanes.baseline_path(lane_idx)
    if lane is None:
        return None
    paths: List[Path] = [lane]
    starts, start_dirs = lanes.baseline_starts()
    s_join = float(lane.project(agent_xy[None])[0]) + _JOIN_AHEAD_M
    ahead = lane.length_m - s_join
    while ahead < length_m and len(paths) < LANE_LINK_MAX_LANES:
        nxt = _successor(starts, start_dirs, paths[-1])
        if nxt < 0 or lanes.baseline_path(nxt) is None:
            break
        paths.append(lanes.baseline_path(nxt))
        ahead += paths[-1].length_m
    xy = [agent_xy[None]]
    if s_join < lane.length_m:
        xy.append(lane.trimmed_from(s_join).xy)
    xy.extend(p.xy for p in paths[1:])
    points = np.vstack(xy)
    if len(points) < 2:  # the agent is at the end of a lane nothing continues
        return None
    try:
        return Path(points).extended(length_m)
    except ValueError:
        return None


def _lanes_of(xy: np.ndarray, motion: np.ndarray, lanes: "LaneIndex") -> np.ndarray:
    """[A] index of the lane each of [A, 2] points lies in whose travel direction is closest to its ``motion``
    heading [A] and within LANE_FOLLOWING_MAX_HEADING_ERROR_RAD; -1 where none is. One lane query for all."""
    out = np.full(len(xy), -1)
    pi, li = lanes.containing(xy[:, 0], xy[:, 1])
    if len(li) == 0:
        return out
    dirs = lanes.direction(li, xy[pi, 0], xy[pi, 1])
    align = dirs[:, 0] * np.cos(motion[pi]) + dirs[:, 1] * np.sin(motion[pi])
    for a in np.unique(pi):
        sel = np.flatnonzero(pi == a)  # the lane tree's order, as a single-point query returns it
        best = sel[int(np.argmax(align[sel]))]
        if align[best] >= np.cos(LANE_FOLLOWING_MAX_HEADING_ERROR_RAD):
            out[a] = li[best]
    return out


def _follow_lanes(agents: AgentsArray, lanes: "LaneIndex", t: np.ndarray, poses: np.ndarray,
                  velocities: np.ndarray) -> None:
    """Overwrite, in place, the forecast of every moving vehicle / bicycle that is in a lane pointing the way it
    moves (its velocity's direction: a car backing out of a bay is not sent forward) with its constant-speed drive
    along the lanes ahead (see the module docstring)."""
    speed = np.linalg.norm(agents.states[:, 3:5], axis=-1)
    motion = np.arctan2(agents.states[:, 4], agents.states[:, 3])
    follow = np.flatnonzero(np.isin(agents.types, LANE_FOLLOWING_TYPES) & (speed >= LANE_FOLLOWING_MIN_SPEED_MPS))
    lane_of = _lanes_of(agents.states[follow, :2], motion[follow], lanes)
    for a, lane_idx in zip(follow, lane_of):
        if lane_idx < 0:
            continue
        s = speed[a] * t  # [T+1]
        path = _lane_path_ahead(agents.states[a, :2], int(lane_idx), lanes, float(s[-1]) + 1.0)
        if path is None:
            continue
        poses[a] = path.interpolate(s)
        poses[a, 0] = agents.states[a, :3]
        h = poses[a, :, 2]
        velocities[a] = speed[a] * np.stack([np.cos(h), np.sin(h)], axis=-1)
        velocities[a, 0] = agents.states[a, 3:5]


def forecast_agents(agents: AgentsArray, steps: int, dt_s: float, mode: str = "constant_velocity",
                    lanes: Optional["LaneIndex"] = None) -> AgentForecast:
    """Forecast every agent ``steps`` steps of ``dt_s`` ahead.

    :param mode: one of :data:`FORECAST_MODES`: ``constant_velocity``; ``lane_following`` (needs ``lanes``; agents
        it does not apply to keep constant velocity); ``predictions`` (uses ``agents.predictions`` where given).
        Static objects never move.
    """
    if mode not in FORECAST_MODES:
        raise ValueError(f"forecast_agents: unknown mode {mode!r}, expected one of {FORECAST_MODES}")
    if mode == "lane_following" and lanes is None:
        raise ValueError("forecast_agents: mode 'lane_following' needs the lanes (a LaneIndex)")
    num = len(agents)
    t = np.arange(steps + 1, dtype=np.float64) * dt_s  # [T+1]
    vel = agents.states[:, 3:5].copy()  # [A, 2]
    vel[agents.is_static] = 0.0
    poses = np.empty((num, steps + 1, 3))
    poses[:, :, 0] = agents.states[:, None, 0] + vel[:, None, 0] * t
    poses[:, :, 1] = agents.states[:, None, 1] + vel[:, None, 1] * t
    poses[:, :, 2] = agents.states[:, None, 2]
    velocities = np.repeat(vel[:, None, :], steps + 1, axis=1)
    if mode == "lane_following" and num > 0 and lanes.num_lanes > 0:
        _follow_lanes(agents, lanes, t, poses, velocities)
    if mode == "predictions" and agents.predictions is not None and num > 0:
        pred = agents.predictions  # [A, Tp, 3]
        usable = min(pred.shape[1], steps)
        moving = ~agents.is_static
        poses[moving, 1:usable + 1] = pred[moving, :usable]
        path = poses[moving, :usable + 1]  # [Am, usable+1, 3]
        v = np.diff(path[..., :2], axis=1) / dt_s  # [Am, usable, 2]
        velocities[moving, 1:usable + 1] = v
        velocities[moving, 0] = agents.states[moving, 3:5]
        if usable < steps:  # continue the last predicted velocity
            last = poses[moving, usable]  # [Am, 3]
            last_v = velocities[moving, usable]  # [Am, 2]
            extra = np.arange(1, steps - usable + 1, dtype=np.float64) * dt_s
            poses[moving, usable + 1:, 0] = last[:, None, 0] + last_v[:, None, 0] * extra
            poses[moving, usable + 1:, 1] = last[:, None, 1] + last_v[:, None, 1] * extra
            poses[moving, usable + 1:, 2] = last[:, None, 2]
            velocities[moving, usable + 1:] = last_v[:, None, :]
    return AgentForecast(poses=poses, velocities=velocities, sizes=agents.sizes.copy(),
                         is_static=agents.is_static.copy())
