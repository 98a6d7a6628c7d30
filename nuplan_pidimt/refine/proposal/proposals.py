"""Proposals: {centerline, learned path} x lateral offsets x IDM target speeds, plus the raw learned trajectory.

Shapes: N proposals, T = output steps (T+1 states incl. now).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from nuplan_pidimt.geometry.planar import polyline_length_m, wrap_angle
from nuplan_pidimt.refine.config import RefineConfig
from nuplan_pidimt.refine.geometry import Path
from nuplan_pidimt.refine.observation.occupancy import Occupancy
from nuplan_pidimt.refine.proposal.idm import PathLeadFinder, idm_rollout
from nuplan_pidimt.refine.types import EgoIndex, ProposalKind, VehicleDims


@dataclass
class ProposalSet:
    """All proposals of one step.

    :ivar poses: [N, T+1, 3] reference x, y, heading (rear axle), row 0 = now.
    :ivar velocity: [N, T+1] reference speed [m/s]; :ivar acceleration: [N, T+1] [m/s^2].
    :ivar kinds, path_index, lateral_offsets_m, speed_fractions: [N] descriptors (-1 / NaN for the raw plan).
    :ivar paths: the paths the IDM proposals follow.
    """

    poses: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    kinds: np.ndarray
    path_index: np.ndarray
    lateral_offsets_m: np.ndarray
    speed_fractions: np.ndarray
    paths: List[Path]

    def __len__(self) -> int:
        return len(self.kinds)


def learned_path(ego_state: np.ndarray, learned_trajectory: np.ndarray, min_length_m: float) -> Path:
    """Path through the ego rear axle and the learned poses; a ray along the ego heading when it is too short."""
    xy = np.vstack([ego_state[[EgoIndex.X, EgoIndex.Y]], learned_trajectory[:, :2]])
    length = polyline_length_m(xy)
    h = ego_state[EgoIndex.HEADING]
    if length < min_length_m:
        end = xy[0] + min_length_m * np.array([np.cos(h), np.sin(h)])
        return Path(np.vstack([xy[0], end]))
    return Path(xy)


def raw_learned_reference(ego_state: np.ndarray, learned_trajectory: np.ndarray, steps: int,
                          dt_s: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The learned trajectory as a reference: poses [T+1, 3] (row 0 = ego), speeds and accelerations [T+1].

    Shorter plans are held at their last pose; speeds are finite differences projected on the heading.
    """
    poses = np.empty((steps + 1, 3))
    poses[0] = ego_state[[EgoIndex.X, EgoIndex.Y, EgoIndex.HEADING]]
    k = min(len(learned_trajectory), steps)
    poses[1:k + 1] = learned_trajectory[:k, :3]
    poses[k + 1:] = poses[k]
    d = np.diff(poses[:, :2], axis=0) / dt_s  # [T, 2]
    speed = d[:, 0] * np.cos(poses[1:, 2]) + d[:, 1] * np.sin(poses[1:, 2])
    velocity = np.concatenate([[ego_state[EgoIndex.VX]], speed])
    accel = np.concatenate([np.diff(velocity) / dt_s, [0.0]])
    accel[-1] = accel[-2] if steps > 1 else 0.0
    poses[:, 2] = wrap_angle(poses[:, 2])
    return poses, velocity, accel


def build_proposals(ego_state: np.ndarray, ego_dims: VehicleDims, centerline: Path, speed_limit_mps: float,
                    learned_trajectory: Optional[np.ndarray], occupancy: Occupancy, cfg: RefineConfig) -> ProposalSet:
    """Step 2 of the refiner: build every proposal over the output horizon.

    :param centerline: the route centerline (already starting near the ego).
    :param speed_limit_mps: lane speed limit at the ego (IDM target = fraction x limit).
    :param occupancy: objects over the output horizon (IDM leads, red lights included).
    """
    pc, steps, dt = cfg.proposals, cfg.output_steps, cfg.dt_s
    v0 = float(ego_state[EgoIndex.VX])
    horizon = cfg.output_horizon_s
    front = ego_dims.rear_axle_to_center_m + ego_dims.length_m / 2.0
    # IDM never exceeds max(v0, target): this length is never run off
    needed_m = max(v0, speed_limit_mps) * horizon + front + 10.0
    specs: List[Tuple[int, float, Path]] = []  # (kind, offset, path)
    ego_xy = ego_state[[EgoIndex.X, EgoIndex.Y]]
    s_ego = float(centerline.project(ego_xy[None])[0])
    base = centerline.trimmed_from(s_ego).truncated(needed_m).extended(needed_m)
    use_learned = cfg.mode == "refine" and learned_trajectory is not None
    offsets = pc.centerline_lateral_offsets_m if use_learned else pc.refine_only_lateral_offsets_m
    for off in offsets:
        specs.append((ProposalKind.CENTERLINE, float(off), base.offset(float(off)).resampled(pc.path_resolution_m)))
    if use_learned:
        lp = learned_path(ego_state, learned_trajectory, pc.min_learned_path_length_m).truncated(needed_m) \
            .extended(needed_m)
        for off in pc.learned_lateral_offsets_m:
            specs.append((ProposalKind.LEARNED_PATH, float(off), lp.offset(float(off)).resampled(pc.path_resolution_m)))
    fractions = np.asarray(cfg.idm.target_speed_fractions, dtype=np.float64)
    nf = len(fractions)
    paths = [p for _, _, p in specs]
    path_index = np.repeat(np.arange(len(specs)), nf)
    kinds = np.repeat([k for k, _, _ in specs], nf)
    offsets_arr = np.repeat([o for _, o, _ in specs], nf)
    speed_frac = np.tile(fractions, len(specs))
    lead = PathLeadFinder(paths, path_index, occupancy, ego_dims.width_m, front, pc.path_resolution_m)
    n = len(path_index)
    s, v, a = idm_rollout(np.zeros(n), np.full(n, v0), speed_frac * speed_limit_mps, lead, steps, dt, cfg.idm)
    poses = np.empty((n, steps + 1, 3))
    for p, path in enumerate(paths):
        rows = path_index == p
        poses[rows] = path.interpolate(s[rows])
    if use_learned and pc.include_raw_learned:
        rp, rv, ra = raw_learned_reference(ego_state, learned_trajectory, steps, dt)
        poses = np.concatenate([poses, rp[None]])
        v = np.concatenate([v, rv[None]])
        a = np.concatenate([a, ra[None]])
        kinds = np.concatenate([kinds, [ProposalKind.RAW_LEARNED]])
        path_index = np.concatenate([path_index, [-1]])
        offsets_arr = np.concatenate([offsets_arr, [np.nan]])
        speed_frac = np.concatenate([speed_frac, [np.nan]])
    return ProposalSet(poses=poses, velocity=v, acceleration=a, kinds=kinds.astype(np.int64),
                       path_index=path_index.astype(np.int64), lateral_offsets_m=offsets_arr,
                       speed_fractions=speed_frac, paths=paths)
