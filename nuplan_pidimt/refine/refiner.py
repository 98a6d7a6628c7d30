"""PDM-style rule refinement of a learned plan (State Transformer 2's recipe on PDM-Closed), devkit-free.

Every planning step: (1) centerline and speed limit, (2) agent forecasts and occupancy, (3) proposals,
(4) batched LQR + kinematic bicycle simulation, (5) scoring, (6) choice of the best proposal over the output
horizon, with an emergency brake when even the best one collides (at fault) soon.
"""
from __future__ import annotations

import time
from typing import Dict, Optional

import numpy as np
import shapely

from nuplan_pidimt.geometry.planar import arc_lengths, distinct_mask, wrap_angle
from nuplan_pidimt.refine.config import RefineConfig
from nuplan_pidimt.refine.geometry import Path, box_corners, rear_axle_to_center
from nuplan_pidimt.refine.observation.forecast import forecast_agents
from nuplan_pidimt.refine.observation.occupancy import Occupancy
from nuplan_pidimt.refine.proposal.proposals import ProposalSet, build_proposals
from nuplan_pidimt.refine.scoring.lanes import LaneIndex
from nuplan_pidimt.refine.scoring.scorer import ProposalScorer
from nuplan_pidimt.refine.simulation.tracker import simulate
from nuplan_pidimt.refine.types import EgoIndex, ProposalKind, RefineInputs, RefineResult, StateIndex

# Preference among equal scores (RefineConfig.tie_preference): by kind, then within a kind the smallest lateral
# offset, then the proposal order.
_TIE_ORDER = {
    "learned": {ProposalKind.RAW_LEARNED: 0, ProposalKind.LEARNED_PATH: 1, ProposalKind.CENTERLINE: 2},
    "rules": {ProposalKind.CENTERLINE: 0, ProposalKind.LEARNED_PATH: 1, ProposalKind.RAW_LEARNED: 2},
}


def poses_to_states(poses: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray, dt_s: float,
                    wheel_base_m: float) -> np.ndarray:
    """Full states [T+1, len(StateIndex)] of a pose/speed profile; yaw rate and steering by finite differences."""
    out = np.zeros((len(poses), len(StateIndex)))
    out[:, StateIndex.X] = poses[:, 0]
    out[:, StateIndex.Y] = poses[:, 1]
    out[:, StateIndex.HEADING] = wrap_angle(poses[:, 2])
    out[:, StateIndex.VELOCITY] = velocity
    out[:, StateIndex.ACCELERATION] = acceleration
    heading = np.unwrap(poses[:, 2])
    yaw_rate = np.gradient(heading, dt_s) if len(poses) > 1 else np.zeros(1)
    out[:, StateIndex.YAW_RATE] = yaw_rate
    safe_v = np.where(np.abs(velocity) > 0.2, velocity, np.inf)
    steering = np.arctan(wheel_base_m * yaw_rate / safe_v)
    out[:, StateIndex.STEERING_ANGLE] = steering
    out[:, StateIndex.STEERING_RATE] = np.gradient(steering, dt_s) if len(poses) > 1 else 0.0
    out[:, StateIndex.YAW_ACCEL] = np.gradient(yaw_rate, dt_s) if len(poses) > 1 else 0.0
    return out


def emergency_brake_states(path: Path, v0_mps: float, steps: int, dt_s: float, decel_mps2: float,
                           wheel_base_m: float) -> np.ndarray:
    """Constant deceleration to standstill along ``path`` (starting at its arc length 0)."""
    t = np.arange(steps + 1) * dt_s
    v0 = max(v0_mps, 0.0)
    t_stop = v0 / decel_mps2
    tc = np.minimum(t, t_stop)
    s = v0 * tc - 0.5 * decel_mps2 * tc ** 2
    v = np.maximum(v0 - decel_mps2 * t, 0.0)
    a = np.where(t < t_stop, -decel_mps2, 0.0)
    return poses_to_states(path.interpolate(s), v, a, dt_s, wheel_base_m)


def _speed_limit_at(inputs: RefineInputs, s_m: float, unknown_mps: float) -> float:
    """Speed limit [m/s] of the centerline station at arc length ``s_m`` (``unknown_mps`` where NaN)."""
    xy = inputs.centerline[:, :2]
    distinct = distinct_mask(xy, 1e-6)  # as Path keeps them
    stations = arc_lengths(xy[distinct])
    limits = inputs.centerline_speed_limits_mps[distinct]
    k = int(np.clip(np.searchsorted(stations, s_m, side="right") - 1, 0, len(limits) - 1))
    return float(limits[k]) if np.isfinite(limits[k]) else unknown_mps


class Refiner:
    """The refiner with its configuration; ``refiner(inputs)`` runs one planning step."""

    def __init__(self, cfg: Optional[RefineConfig] = None) -> None:
        self.cfg = cfg if cfg is not None else RefineConfig()

    def __call__(self, inputs: RefineInputs) -> RefineResult:
        return refine(inputs, self.cfg)


def refine(inputs: RefineInputs, cfg: Optional[RefineConfig] = None) -> RefineResult:
    """One planning step of the refiner. See the module docstring for the steps.

    :return: the chosen trajectory over ``cfg.output_horizon_s`` plus per-proposal scores and metrics.
    """
    cfg = cfg if cfg is not None else RefineConfig()
    timings: Dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = (now - clock) * 1e3
        clock = now

    ego, dims = inputs.ego_state, inputs.ego_dims
    ego_xy = ego[[EgoIndex.X, EgoIndex.Y]]

    # 1. centerline and the speed limit at the ego
    centerline = Path(inputs.centerline[:, :2], inputs.centerline[:, 2])
    s_ego = float(centerline.project(ego_xy[None])[0])
    speed_limit = _speed_limit_at(inputs, s_ego, cfg.unknown_speed_limit_mps)
    lap("centerline")

    # 2. forecasts and occupancy over the output horizon
    lanes = LaneIndex(inputs.lanes)
    forecast = forecast_agents(inputs.agents, cfg.output_steps, cfg.dt_s, mode=cfg.agent_forecast, lanes=lanes)
    cx, cy = rear_axle_to_center(ego[EgoIndex.X], ego[EgoIndex.Y], ego[EgoIndex.HEADING], dims.rear_axle_to_center_m)
    ego_poly = shapely.polygons(box_corners(cx, cy, ego[EgoIndex.HEADING], dims.length_m, dims.width_m))
    occupancy = Occupancy(forecast, inputs.red_light_polygons, ego_polygon_now=ego_poly)
    lap("observation")

    # 3. proposals
    proposals: ProposalSet = build_proposals(ego, dims, centerline, speed_limit, inputs.learned_trajectory,
                                             occupancy, cfg)
    lap("proposals")

    # 4. simulation of the scored horizon (the whole reference feeds the tracker's profile fit)
    states = simulate(proposals.poses, ego, cfg.proposal_steps, dims.wheel_base_m, cfg.tracker, cfg.motion_model)
    lap("simulation")

    # 5. scores
    scorer = ProposalScorer(occupancy, inputs.drivable_area, lanes, centerline, dims, cfg.dt_s,
                            cfg.scoring, ego_history=inputs.ego_history)
    learned = np.isin(proposals.kinds, (ProposalKind.RAW_LEARNED, ProposalKind.LEARNED_PATH))
    result = scorer.score(states, learned=learned)
    lap("scoring")

    # 6. best proposal, emergency brake, output over the full horizon
    tie_order = _TIE_ORDER[cfg.tie_preference]
    tie = np.array([tie_order[ProposalKind(k)] for k in proposals.kinds])
    offset = np.nan_to_num(np.abs(proposals.lateral_offsets_m), nan=0.0)
    tied = result.scores >= result.scores.max() - cfg.tie_tolerance  # the best, and those within the tolerance
    order = np.lexsort((np.arange(len(tie)), offset, tie, ~tied))
    best = int(order[0])
    kind = ProposalKind(int(proposals.kinds[best]))
    emergency = bool(result.first_at_fault_s[best] <= cfg.emergency_brake_ttc_s)
    if emergency:
        ref = proposals.poses[best]
        seg = np.linalg.norm(np.diff(ref[:, :2], axis=0), axis=1)
        if seg.sum() > 0.5:
            brake_path = Path(ref[:, :2])
        else:
            h = ego[EgoIndex.HEADING]
            brake_path = Path(np.vstack([ego_xy, ego_xy + np.array([np.cos(h), np.sin(h)])]))
        brake_path = brake_path.extended(ego[EgoIndex.VX] ** 2 / (2 * cfg.emergency_decel_mps2) + 1.0)
        trajectory = emergency_brake_states(brake_path, float(ego[EgoIndex.VX]), cfg.output_steps, cfg.dt_s,
                                            cfg.emergency_decel_mps2, dims.wheel_base_m)
        kind, best_index = ProposalKind.EMERGENCY_BRAKE, -1
    else:
        trajectory = poses_to_states(proposals.poses[best], proposals.velocity[best], proposals.acceleration[best],
                                     cfg.dt_s, dims.wheel_base_m)
        best_index = best
    lap("choice")
    timings["total"] = float(sum(timings.values()))
    metrics = dict(result.metrics)
    metrics["first_at_fault_s"] = result.first_at_fault_s
    metrics["progress_m"] = result.progress_m
    return RefineResult(trajectory=trajectory, kind=kind, best_index=best_index, scores=result.scores,
                        proposal_kinds=proposals.kinds, emergency_brake=emergency, metrics=metrics,
                        timings_ms=timings, proposal_lateral_offsets_m=proposals.lateral_offsets_m,
                        proposal_speed_fractions=proposals.speed_fractions, proposal_poses=proposals.poses)
