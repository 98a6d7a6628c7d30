"""What a picture of a simulated scenario needs, as plain numpy (no devkit): the renderer draws only this.

:func:`nuplan_pidimt.viz.extract.scenario_run` fills it from a devkit simulation log. All coordinates are
global map coordinates [m]; poses are (x, y, heading [rad]).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np

# traffic-light states as the devkit's TrafficLightStatusType values
LIGHT_GREEN, LIGHT_YELLOW, LIGHT_RED, LIGHT_UNKNOWN = 0, 1, 2, 3

# agent kinds (coarse: what the picture colours differently)
AGENT_VEHICLE, AGENT_PEDESTRIAN, AGENT_BICYCLE, AGENT_OTHER = 0, 1, 2, 3

Polygon = List[np.ndarray]  # rings: exterior [K, 2] then the holes


@dataclass
class MapGeometry:
    """The map around a scenario: polygons (as rings) and centre lines [K, 2]."""

    drivable: List[Polygon] = field(default_factory=list)
    lanes: List[Polygon] = field(default_factory=list)
    lane_centerlines: List[np.ndarray] = field(default_factory=list)
    connectors: List[Polygon] = field(default_factory=list)
    connector_centerlines: List[np.ndarray] = field(default_factory=list)
    connector_ids: List[str] = field(default_factory=list)  # one per connector centre line
    crosswalks: List[Polygon] = field(default_factory=list)
    stop_lines: List[Polygon] = field(default_factory=list)


@dataclass
class Frame:
    """One simulation step."""

    iteration: int
    time_s: float  # since the scenario start
    ego_pose: np.ndarray  # (3,) rear axle
    ego_corners: np.ndarray  # [4, 2] footprint (front left, rear left, rear right, front right)
    speed_mps: float
    agents_corners: np.ndarray  # [M, 4, 2]
    agents_kind: np.ndarray  # [M] AGENT_*
    plan: np.ndarray  # [T, 2] the planned trajectory (rear axle) the planner returned at this step
    lights: Dict[str, int] = field(default_factory=dict)  # lane connector id -> LIGHT_*
    model_plan: Optional[np.ndarray] = None  # [T, 2] the network's plan before refinement (our planner)
    neighbours: Optional[np.ndarray] = None  # [N, T, 2] decoded neighbour predictions (our planner)
    proposals: Optional[np.ndarray] = None  # [P, T, 2] refinement proposals (pidimt_refine)
    chosen: Optional[int] = None  # the proposal driven (-1: emergency brake)


@dataclass
class ScenarioRun:
    """One scenario under one planner."""

    token: str
    scenario_type: str
    log_name: str
    map_name: str
    planner_name: str
    frames: List[Frame]
    map: MapGeometry
    expert_path: Optional[np.ndarray] = None  # [K, 2] the logged expert's rear axle
    score: Optional[float] = None

    @property
    def ego_path(self) -> np.ndarray:
        """[S, 2] driven rear-axle positions."""
        return np.array([f.ego_pose[:2] for f in self.frames], dtype=np.float64).reshape(-1, 2)

    @property
    def name(self) -> str:
        return f"{self.scenario_type}_{self.token}"


def box_corners(x: float, y: float, heading: float, length: float, width: float) -> np.ndarray:
    """[4, 2] corners of a box centred at (x, y): front left, rear left, rear right, front right."""
    c, s = np.cos(heading), np.sin(heading)
    local = np.array([[length / 2, width / 2], [-length / 2, width / 2], [-length / 2, -width / 2],
                      [length / 2, -width / 2]])
    return np.array([x, y]) + local @ np.array([[c, s], [-s, c]])
