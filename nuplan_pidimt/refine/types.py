"""Inputs, outputs and named array columns of the refiner. Everything is in the global map frame, SI units.

Shape glossary: N proposals, T time steps (T+1 states incl. the current one), A agents, P path points, L lanes.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import List, Optional, Sequence

import numpy as np
from shapely.geometry.base import BaseGeometry


class EgoIndex(IntEnum):
    """Columns of :attr:`RefineInputs.ego_state` (rear axle; velocities/accelerations in the body frame)."""

    X = 0
    Y = 1
    HEADING = 2
    VX = 3  # [m/s]
    VY = 4  # [m/s]
    AX = 5  # [m/s^2]
    AY = 6  # [m/s^2]
    STEERING_ANGLE = 7  # [rad]
    YAW_RATE = 8  # [rad/s]


class StateIndex(IntEnum):
    """Columns of simulated / output trajectories ``[..., T+1, len(StateIndex)]`` (rear axle)."""

    X = 0
    Y = 1
    HEADING = 2
    VELOCITY = 3  # [m/s] longitudinal, body frame
    ACCELERATION = 4  # [m/s^2] longitudinal, body frame
    STEERING_ANGLE = 5  # [rad]
    STEERING_RATE = 6  # [rad/s]
    YAW_RATE = 7  # [rad/s]
    YAW_ACCEL = 8  # [rad/s^2]


class AgentType(IntEnum):
    """Object classes; everything >= STATIC_OBJECT never moves and counts as a static-object collision."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    STATIC_OBJECT = 3  # generic object, traffic cone, barrier, construction sign


class ProposalKind(IntEnum):
    """What a proposal is built from."""

    CENTERLINE = 0  # centerline (possibly laterally offset) x IDM
    LEARNED_PATH = 1  # learned path (possibly laterally offset) x IDM
    RAW_LEARNED = 2  # the learned trajectory itself
    EMERGENCY_BRAKE = 3  # only as a result kind


@dataclass(frozen=True)
class VehicleDims:
    """Ego footprint. Defaults: the devkit's Pacifica (``get_pacifica_parameters``)."""

    length_m: float = 4.049 + 1.127
    width_m: float = 1.1485 * 2.0
    rear_axle_to_center_m: float = (4.049 + 1.127) / 2.0 - 1.127  # [m] rear axle -> box centre
    wheel_base_m: float = 3.089

    def __post_init__(self) -> None:
        if not (self.length_m > 0 and self.width_m > 0 and self.wheel_base_m > 0):
            raise ValueError(f"VehicleDims must be positive, got {self}")


@dataclass
class AgentsArray:
    """Other objects at the current time.

    :ivar states: [A, 5] x, y, heading, vx, vy (global frame, box centre).
    :ivar sizes: [A, 2] length, width [m].
    :ivar types: [A] :class:`AgentType` values.
    :ivar predictions: optional [A, T, 3] x, y, heading of the box centre at ``dt_s`` spacing after now.
    :ivar ids: optional track ids (only carried along for debugging).
    """

    states: np.ndarray
    sizes: np.ndarray
    types: np.ndarray
    predictions: Optional[np.ndarray] = None
    ids: Optional[Sequence[str]] = None

    def __post_init__(self) -> None:
        self.states = np.asarray(self.states, dtype=np.float64).reshape(-1, 5)
        self.sizes = np.asarray(self.sizes, dtype=np.float64).reshape(-1, 2)
        self.types = np.asarray(self.types, dtype=np.int64).reshape(-1)
        n = len(self.states)
        if len(self.sizes) != n or len(self.types) != n:
            raise ValueError(f"AgentsArray: states {self.states.shape}, sizes {self.sizes.shape} and types "
                             f"{self.types.shape} disagree on the number of agents")
        if self.predictions is not None:
            self.predictions = np.asarray(self.predictions, dtype=np.float64)
            if self.predictions.ndim != 3 or self.predictions.shape[0] != n or self.predictions.shape[2] != 3:
                raise ValueError(f"AgentsArray.predictions must be [A={n}, T, 3], got {self.predictions.shape}")
        if not np.all(np.isfinite(self.states)) or not np.all(self.sizes > 0):
            raise ValueError("AgentsArray: states must be finite and sizes > 0")

    def __len__(self) -> int:
        return len(self.states)

    @property
    def is_static(self) -> np.ndarray:
        """[A] bool: static objects (never move, half-penalty collisions)."""
        return self.types >= AgentType.STATIC_OBJECT

    @classmethod
    def empty(cls) -> "AgentsArray":
        return cls(np.zeros((0, 5)), np.zeros((0, 2)), np.zeros((0,), dtype=np.int64))


@dataclass
class LaneItem:
    """One lane or lane connector: polygon, baseline in travel direction and speed limit.

    :ivar polygon: shapely Polygon.
    :ivar baseline: [K, 2] (or [K, 3]) points in travel direction, K >= 2.
    :ivar speed_limit_mps: NaN when unknown.
    """

    polygon: BaseGeometry
    baseline: np.ndarray
    speed_limit_mps: float = float("nan")
    lane_id: str = ""

    def __post_init__(self) -> None:
        self.baseline = np.asarray(self.baseline, dtype=np.float64)
        if self.baseline.ndim != 2 or self.baseline.shape[0] < 2 or self.baseline.shape[1] < 2:
            raise ValueError(f"LaneItem {self.lane_id!r}: baseline must be [K>=2, 2+], got {self.baseline.shape}")


@dataclass
class RefineInputs:
    """Everything the refiner needs for one planning step (global map frame, SI units).

    :ivar ego_state: [9] see :class:`EgoIndex` (rear axle).
    :ivar centerline: [P, 3] x, y, heading of the route centerline ahead, P >= 2.
    :ivar centerline_speed_limits_mps: [P], NaN where unknown.
    :ivar drivable_area: union of drivable polygons near the ego.
    :ivar lanes: lanes and lane connectors near the ego (driving direction, speed limits, multiple-lane test).
    :ivar red_light_polygons: red-light lane connectors on the route; they act as static obstacles.
    :ivar learned_trajectory: [T, 3] the diffusion plan at ``dt_s`` after now (None in refine-only mode).
    :ivar ego_history: optional [H, len(StateIndex)] the driven past at ``dt_s`` spacing, oldest first, ending one
        step before now (rear axle); used by the comfort check (``ComfortConfig.history_s``).
    """

    ego_state: np.ndarray
    centerline: np.ndarray
    agents: AgentsArray
    drivable_area: BaseGeometry
    ego_dims: VehicleDims = field(default_factory=VehicleDims)
    centerline_speed_limits_mps: Optional[np.ndarray] = None
    lanes: List[LaneItem] = field(default_factory=list)
    red_light_polygons: List[BaseGeometry] = field(default_factory=list)
    learned_trajectory: Optional[np.ndarray] = None
    time_s: float = 0.0
    ego_history: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        self.ego_state = np.asarray(self.ego_state, dtype=np.float64).reshape(-1)
        if self.ego_state.shape != (len(EgoIndex),) or not np.all(np.isfinite(self.ego_state)):
            raise ValueError(f"RefineInputs.ego_state must be {len(EgoIndex)} finite values "
                             f"(x, y, heading, vx, vy, ax, ay, steering, yaw_rate), got {self.ego_state}")
        self.centerline = np.asarray(self.centerline, dtype=np.float64)
        if self.centerline.ndim != 2 or self.centerline.shape[1] != 3 or len(self.centerline) < 2:
            raise ValueError(f"RefineInputs.centerline must be [P>=2, 3], got {self.centerline.shape}")
        if self.centerline_speed_limits_mps is None:
            self.centerline_speed_limits_mps = np.full(len(self.centerline), np.nan)
        self.centerline_speed_limits_mps = np.asarray(self.centerline_speed_limits_mps, dtype=np.float64)
        if self.centerline_speed_limits_mps.shape != (len(self.centerline),):
            raise ValueError(f"RefineInputs.centerline_speed_limits_mps must be [{len(self.centerline)}], got "
                             f"{self.centerline_speed_limits_mps.shape}")
        if self.learned_trajectory is not None:
            self.learned_trajectory = np.asarray(self.learned_trajectory, dtype=np.float64)
            if (self.learned_trajectory.ndim != 2 or self.learned_trajectory.shape[1] < 3
                    or len(self.learned_trajectory) < 2):
                raise ValueError(f"RefineInputs.learned_trajectory must be [T>=2, 3], got "
                                 f"{self.learned_trajectory.shape}")
            self.learned_trajectory = self.learned_trajectory[:, :3]
        if self.ego_history is not None:
            self.ego_history = np.asarray(self.ego_history, dtype=np.float64)
            if self.ego_history.ndim != 2 or self.ego_history.shape[1] != len(StateIndex):
                raise ValueError(f"RefineInputs.ego_history must be [H, {len(StateIndex)}] (StateIndex columns), got "
                                 f"{self.ego_history.shape}")
            if not np.all(np.isfinite(self.ego_history)):
                raise ValueError("RefineInputs.ego_history must be finite")


@dataclass
class RefineResult:
    """What :func:`nuplan_pidimt.refine.refine` returns.

    :ivar trajectory: [T_out+1, len(StateIndex)] states from now over the output horizon (row 0 = now).
    :ivar kind: :class:`ProposalKind` of the chosen output.
    :ivar best_index: index of the chosen proposal (-1 for the emergency brake).
    :ivar scores: [N] final score per proposal.
    :ivar proposal_kinds: [N] :class:`ProposalKind` per proposal.
    :ivar emergency_brake: True when the emergency brake replaced the best proposal.
    :ivar metrics: per-metric arrays [N] (names as in :mod:`nuplan_pidimt.refine.scoring`).
    :ivar proposal_lateral_offsets_m, proposal_speed_fractions: [N] (NaN for the raw learned plan).
    :ivar proposal_poses: [N, T+1, 3] the proposals' reference poses (x, y, heading, row 0 = now), for pictures.
    """

    trajectory: np.ndarray
    kind: ProposalKind
    best_index: int
    scores: np.ndarray
    proposal_kinds: np.ndarray
    emergency_brake: bool
    metrics: dict = field(default_factory=dict)
    timings_ms: dict = field(default_factory=dict)
    proposal_lateral_offsets_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    proposal_speed_fractions: np.ndarray = field(default_factory=lambda: np.zeros(0))
    proposal_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))
