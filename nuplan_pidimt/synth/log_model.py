"""What one simulated log is made of beyond its arrays: the interface between the log simulator and the tagger.

:class:`LogConfig` sizes a log (read by :func:`~nuplan_pidimt.synth.scenarios.simulate_log` and by
:func:`~nuplan_pidimt.synth.tags.find_tags`); :class:`SimRecord` holds what the simulator saw per recorded frame,
which the tagger reads (and partly fills, see :func:`~nuplan_pidimt.synth.tags.annotate_geometry`). Kept apart
from both so that neither imports the other's module.

Glossary: N recorded frames (20 Hz), V vehicles, P pedestrians.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional, Tuple

import numpy as np

from nuplan_pidimt.synth.traffic.dense import DenseInfo, DenseTraffic
from nuplan_pidimt.synth.traffic.roadworks import Closure, RoadWorks

SCENARIO_OFFSET_S = -3.0  # [s] scenario start relative to its tag (nuplan_scenario_mapping)
SCENARIO_DURATION_S = 15.0  # [s]
HISTORY_MARGIN_S = 2.0  # [s] needed before a scenario's start
FUTURE_MARGIN_S = 8.0  # [s] needed after a scenario's end


@dataclass(frozen=True)
class LogConfig:
    """Size and density of one simulated log."""

    duration_s: float = 60.0  # [s] recorded length
    warmup_s: float = 5.0  # [s] simulated before recording starts (lets traffic settle)
    num_scenes: int = 20
    traffic_radius_m: float = 130.0  # [m] traffic is only simulated near the ego's route / the ego
    sensor_range_m: float = 120.0  # [m] objects are logged only while this close to the ego
    vehicle_density_per_km: float = 14.0  # vehicles per km of lane at the start
    inflow_rate_hz: float = 0.03  # per entry lane and second
    long_vehicle_prob: float = 0.12
    bicycle_prob: float = 0.06
    pedestrians_per_crosswalk: Tuple[int, int] = (0, 2)
    parked_fraction: float = 0.6
    static_objects: Tuple[int, int] = (2, 6)
    lead_vehicles_on_route: Tuple[int, int] = (0, 3)
    tag_spacing_s: float = 4.0  # [s] minimal spacing of two tags of one type
    dense: Optional[DenseTraffic] = None  # dense traffic (platoons, braking leads, cut-ins); None: as always
    road_works: Optional[RoadWorks] = None  # a lane closed by road works on the ego's way; None: as always

    def __post_init__(self) -> None:
        if self.num_scenes < 5:
            raise ValueError(f"LogConfig.num_scenes must be >= 5 (devkit starts scenarios in scenes ranked "
                             f">= 3 and < count - 1), got {self.num_scenes}")
        need = HISTORY_MARGIN_S + SCENARIO_DURATION_S + FUTURE_MARGIN_S
        if self.duration_s < need + 2.0:
            raise ValueError(f"LogConfig.duration_s must be >= {need + 2.0} s to hold one scenario with its "
                             f"margins, got {self.duration_s}")
        if self.warmup_s < 0:
            raise ValueError(f"LogConfig.warmup_s must be >= 0, got {self.warmup_s}")
        if self.dense is not None and not isinstance(self.dense, DenseTraffic):
            raise ValueError(f"LogConfig.dense must be a DenseTraffic or None, got {type(self.dense).__name__}")
        if self.road_works is not None and not isinstance(self.road_works, RoadWorks):
            raise ValueError(f"LogConfig.road_works must be a RoadWorks or None, got {type(self.road_works).__name__}")


@dataclass
class SimRecord:
    """What the tagger needs beyond the log arrays (all per recorded frame)."""

    ego_fid: np.ndarray  # (N,) lane / connector fid of the ego
    ego_reason: np.ndarray  # (N,) binding constraint code
    ego_lane_change_frames: List[int]
    ego_connector_entries: List[Tuple[int, int]]  # (frame, connector fid) when the ego's front entered it
    vehicle_present: np.ndarray  # (V, N) bool
    vehicle_xy: np.ndarray  # (V, N, 2)
    vehicle_yaw: np.ndarray  # (V, N)
    vehicle_speed: np.ndarray  # (V, N)
    vehicle_fids: List[List[Tuple[int, float]]]  # per frame: unused placeholder
    vehicle_lead: np.ndarray  # (N,) index into tracks of the ego's leader (-1 none)
    vehicle_lead_gap: np.ndarray  # (N,) [m]
    ped_on_crosswalk: np.ndarray  # (P, N) bool
    ped_crosswalk: List[int]
    ego_crosswalk_ahead: np.ndarray  # (N,) crosswalk fid within 10 m ahead of the ego's front (-1 none)
    collisions: np.ndarray  # (N,) bool: ego footprint overlaps another object
    track_of_vehicle: List[int]  # vehicle index -> index into LogData.tracks
    track_of_ped: List[int]
    dense: Optional[DenseInfo] = None  # what dense traffic placed (vehicle indices), when the log has it
    # (frame the change began, vehicle index, gap left in front of the ego [m], ego speed [m/s]) of every cut-in
    cut_ins: List[Tuple[int, int, float, float]] = field(default_factory=list)
    road_works: Optional[Closure] = None  # the lane closed by road works, when the log has them
    # (N,) bool: the constant-velocity time to collision is short here (set by tags.find_tags)
    ttc_violations: Optional[np.ndarray] = None
