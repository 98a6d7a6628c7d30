"""The planner's view of the world as plain dataclasses: the single input of :func:`build_features`.

Everything is in the **global** (map) frame, SI units, numpy arrays. The thin devkit adapters in
:mod:`nuplan_pidimt.nuplan.feature_builder` fill these from a simulation's ``PlannerInput`` or from a scenario at
an iteration; tests fill them by hand. Nothing here knows nuPlan's classes.

Shape glossary: H ego history entries, M objects in a frame, n polyline points.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from nuplan_pidimt.geometry.planar import resample_by_count


class AgentKind(enum.IntEnum):
    """Dynamic agents, in the order of the one-hot of :class:`~nuplan_pidimt.schema.AgentChannel`."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2


class StaticKind(enum.IntEnum):
    """Static objects, in the order of the one-hot of :class:`~nuplan_pidimt.schema.StaticChannel`."""

    CZONE_SIGN = 0
    BARRIER = 1
    TRAFFIC_CONE = 2
    GENERIC = 3


class TrafficLight(enum.IntEnum):
    """Traffic-light status, in the order of the one-hot of :class:`~nuplan_pidimt.schema.LaneChannel`."""

    GREEN = 0
    YELLOW = 1
    RED = 2
    UNKNOWN = 3


def _arr(x: object, shape_tail: Tuple[int, ...], name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1 + len(shape_tail) or tuple(a.shape[1:]) != shape_tail:
        raise ValueError(f"{name} must have shape [n, {', '.join(map(str, shape_tail))}], got {a.shape}"
                         if shape_tail else f"{name} must have shape [n], got {a.shape}")
    return a


@dataclass
class EgoTrack:
    """Ego history, ascending in time; the last entry is the current state. Poses are the rear axle."""

    timestamps_s: np.ndarray  # [H] [s]
    poses: np.ndarray  # [H, 3] x, y [m], heading [rad], global
    velocities: np.ndarray  # [H, 2] vx, vy [m/s] in the body frame of each entry
    accelerations: np.ndarray  # [H, 2] ax, ay [m/s^2] in the body frame of each entry
    steering_rad: np.ndarray  # [H] tire steering angle [rad]
    yaw_rate_radps: np.ndarray  # [H] [rad/s]
    width_m: float = 2.297  # nuPlan's Pacifica
    length_m: float = 5.176

    def __post_init__(self) -> None:
        self.timestamps_s = _arr(self.timestamps_s, (), "EgoTrack.timestamps_s")
        h = self.timestamps_s.shape[0]
        if h < 1:
            raise ValueError("EgoTrack needs at least the current state")
        self.poses = _arr(self.poses, (3,), "EgoTrack.poses")
        self.velocities = _arr(self.velocities, (2,), "EgoTrack.velocities")
        self.accelerations = _arr(self.accelerations, (2,), "EgoTrack.accelerations")
        self.steering_rad = _arr(self.steering_rad, (), "EgoTrack.steering_rad")
        self.yaw_rate_radps = _arr(self.yaw_rate_radps, (), "EgoTrack.yaw_rate_radps")
        for name in ("poses", "velocities", "accelerations", "steering_rad", "yaw_rate_radps"):
            if getattr(self, name).shape[0] != h:
                raise ValueError(f"EgoTrack.{name} has {getattr(self, name).shape[0]} entries, timestamps {h}")
        if h > 1 and not np.all(np.diff(self.timestamps_s) > 0):
            raise ValueError("EgoTrack.timestamps_s must be strictly increasing")

    @property
    def current_pose(self) -> Tuple[float, float, float]:
        x, y, h = self.poses[-1]
        return float(x), float(y), float(h)

    @property
    def current_time_s(self) -> float:
        return float(self.timestamps_s[-1])


@dataclass
class ObjectFrame:
    """Tracked objects of one time step (boxes: centre pose, size), global frame."""

    timestamp_s: float
    tokens: Sequence[str]  # [M] track tokens (stable across frames)
    kinds: np.ndarray  # [M] int, AgentKind (agents) or StaticKind (static objects)
    poses: np.ndarray  # [M, 3] box centre x, y [m], heading [rad]
    velocities: np.ndarray  # [M, 2] vx, vy [m/s], global frame
    sizes: np.ndarray  # [M, 2] width, length [m]

    def __post_init__(self) -> None:
        m = len(self.tokens)
        self.tokens = tuple(str(t) for t in self.tokens)
        self.kinds = np.asarray(self.kinds, dtype=np.int64).reshape(m)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(m, 3)
        self.velocities = np.asarray(self.velocities, dtype=np.float64).reshape(m, 2)
        self.sizes = np.asarray(self.sizes, dtype=np.float64).reshape(m, 2)

    @staticmethod
    def empty(timestamp_s: float) -> "ObjectFrame":
        return ObjectFrame(timestamp_s, (), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)))


@dataclass
class MapLane:
    """A lane or lane connector: baseline path and boundaries in driving direction, global frame."""

    lane_id: str
    roadblock_id: str  # parent roadblock or roadblock connector
    centerline: np.ndarray  # [n, 2] [m]
    left_boundary: np.ndarray  # [n_l, 2] [m]
    right_boundary: np.ndarray  # [n_r, 2] [m]
    speed_limit_mps: Optional[float] = None  # None when the map has no limit
    is_connector: bool = False

    def __post_init__(self) -> None:
        self.lane_id, self.roadblock_id = str(self.lane_id), str(self.roadblock_id)
        for name in ("centerline", "left_boundary", "right_boundary"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1:
                raise ValueError(f"MapLane {self.lane_id}: {name} must have shape [n >= 1, 2], got {a.shape}")
            setattr(self, name, a)
        if self.speed_limit_mps is not None and not np.isfinite(self.speed_limit_mps):
            self.speed_limit_mps = None
        self._resampled: Dict[int, np.ndarray] = {}
        self._pieces: Dict[float, List["MapLane"]] = {}  # features.builder.lane_pieces, per segment length

    def resampled(self, num_points: int) -> np.ndarray:
        """[3, P, 2] centreline, left, right boundary resampled by arc length in the global frame (cached: arc-length
        resampling commutes with the rigid transform to the ego frame, so it is done once per lane)."""
        out = self._resampled.get(num_points)
        if out is None:
            out = np.stack([resample_by_count(self.centerline, num_points),
                            resample_by_count(self.left_boundary, num_points),
                            resample_by_count(self.right_boundary, num_points)])
            self._resampled[num_points] = out
        return out


@dataclass
class RawScene:
    """Everything :func:`~nuplan_pidimt.features.builder.build_features` needs, at one time step.

    ``agent_frames`` holds the dynamic agents (vehicles, pedestrians, bicycles) of the past and current frames,
    ascending in time (frames are matched to the history grid by timestamp). ``static_objects`` is the current
    frame's static objects. ``traffic_lights`` maps lane-connector ids to their status (absent = unknown).
    ``route_roadblock_ids`` is the corrected route (:func:`nuplan_pidimt.features.route.correct_route`).
    """

    ego: EgoTrack
    agent_frames: List[ObjectFrame]
    static_objects: ObjectFrame
    lanes: List[MapLane]
    traffic_lights: Dict[str, TrafficLight] = field(default_factory=dict)
    route_roadblock_ids: Tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.route_roadblock_ids = tuple(str(r) for r in self.route_roadblock_ids)
        self.traffic_lights = {str(k): TrafficLight(int(v)) for k, v in self.traffic_lights.items()}


@dataclass
class RawFuture:
    """Future ground truth for training targets, global frame (ego rear axle; agent box centres)."""

    ego_timestamps_s: np.ndarray  # [F] [s], after the current time
    ego_poses: np.ndarray  # [F, 3]
    agent_frames: List[ObjectFrame]  # future frames, ascending

    def __post_init__(self) -> None:
        self.ego_timestamps_s = np.asarray(self.ego_timestamps_s, dtype=np.float64).reshape(-1)
        self.ego_poses = np.asarray(self.ego_poses, dtype=np.float64).reshape(-1, 3)
        if self.ego_poses.shape[0] != self.ego_timestamps_s.shape[0]:
            raise ValueError(f"RawFuture: {self.ego_poses.shape[0]} ego poses for "
                             f"{self.ego_timestamps_s.shape[0]} timestamps")
