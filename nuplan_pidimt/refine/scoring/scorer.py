"""Scores of simulated proposals: multiplicative gates x weighted metrics (PDM-Closed; State Transformer 2 adds the
speed-limit gate).

score = no_at_fault_collision * drivable_area * driving_direction * speed_limit * lateral_feasibility
        * (w_p progress + w_t ttc + w_c comfort) / (w_p + w_t + w_c)

The at-fault rules are the devkit's (``no_ego_at_fault_collisions.py``): a collision is counted once per object at
its first time step; ego stopped -> not at fault; object stopped (or static) -> at fault; object behind the ego
(bearing > 150 deg) -> not at fault (rear-ended); the object touching the ego's front bumper -> at fault; otherwise
(lateral) at fault only when the ego straddles lanes or leaves the drivable area.
Shapes: N proposals, T+1 states, O objects.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from nuplan_pidimt.geometry.planar import wrap_angle
from nuplan_pidimt.refine.config import ScoringConfig
from nuplan_pidimt.refine.geometry import Path, box_corners, rear_axle_to_center
from nuplan_pidimt.refine.observation.occupancy import ObjectKind, Occupancy
from nuplan_pidimt.refine.scoring.comfort import is_comfortable
from nuplan_pidimt.refine.scoring.lanes import LaneIndex
from nuplan_pidimt.refine.types import StateIndex, VehicleDims

METRIC_NAMES = ("no_at_fault_collision", "drivable_area", "driving_direction", "speed_limit", "lateral_feasibility",
                "progress", "ttc", "comfort")


@dataclass
class ScoreResult:
    """:ivar scores: [N]; :ivar metrics: name -> [N]; :ivar first_at_fault_s: [N] time of the first at-fault
    collision after now (inf if none); :ivar progress_m: [N] raw progress along the centerline;
    :ivar num_collisions: [N] objects touched, at fault or not."""

    scores: np.ndarray
    metrics: Dict[str, np.ndarray]
    first_at_fault_s: np.ndarray
    progress_m: np.ndarray
    num_collisions: np.ndarray


class ProposalScorer:
    """Scores N simulated trajectories against one scene.

    :param drivable_area: union of drivable polygons (prepared here).
    :param centerline: the route centerline (progress is measured along it).
    :param ego_history: optional [H, len(StateIndex)] driven past states (see :func:`is_comfortable`).
    """

    def __init__(self, occupancy: Occupancy, drivable_area: BaseGeometry, lanes: LaneIndex, centerline: Path,
                 ego_dims: VehicleDims, dt_s: float, cfg: ScoringConfig,
                 ego_history: Optional[np.ndarray] = None) -> None:
        self.occ, self.area, self.lanes, self.centerline = occupancy, drivable_area, lanes, centerline
        self.ego_history = ego_history  # [H, len(StateIndex)] driven past, for the comfort junction check
        shapely.prepare(self.area)
        self.dims, self.dt, self.cfg = ego_dims, dt_s, cfg

    # ------------------------------------------------------------------ helpers
    def _bearing_behind(self, ego_x, ego_y, ego_h, obj_xy) -> np.ndarray:
        """True where the object centre lies behind the ego (relative bearing > behind_angle_deg)."""
        ang = np.arctan2(obj_xy[:, 1] - ego_y, obj_xy[:, 0] - ego_x)
        return np.abs(wrap_angle(ang - ego_h)) > np.deg2rad(self.cfg.behind_angle_deg)

    def _off_drivable(self, corners: np.ndarray) -> np.ndarray:
        """[..., 4, 2] corners -> [...] True where any corner is farther than the tolerance from the area."""
        flat = corners.reshape(-1, 2)
        inside = shapely.contains_xy(self.area, flat[:, 0], flat[:, 1])
        out = np.flatnonzero(~inside)
        if len(out) and self.cfg.drivable_area_tolerance_m > 0:
            near = shapely.dwithin(self.area, shapely.points(flat[out]), self.cfg.drivable_area_tolerance_m)
            inside[out[near]] = True
        return ~inside.reshape(corners.shape[:-1]).all(axis=-1)

    def _multiple_lanes(self, corners: np.ndarray) -> np.ndarray:
        """[M, 4, 2] corners -> [M] True where no single lane contains all four corners."""
        m = len(corners)
        if self.lanes.num_lanes == 0:
            return np.zeros(m, dtype=bool)
        flat = corners.reshape(-1, 2)
        pi, li = self.lanes.containing(flat[:, 0], flat[:, 1])
        counts = np.zeros((m, self.lanes.num_lanes), dtype=np.int64)
        np.add.at(counts, (pi // 4, li), 1)
        return ~(counts >= 4).any(axis=1)

    # ------------------------------------------------------------------ main
    def _lateral_feasibility(self, states: np.ndarray, learned: Optional[np.ndarray]) -> np.ndarray:
        """[N] 0.0 for a learned proposal whose simulated |v * yaw rate| exceeds the bound after now, else 1.0."""
        bound = self.cfg.learned_max_lat_accel_mps2
        out = np.ones(states.shape[0])
        if bound is None or learned is None:
            return out
        lat = np.abs(states[:, 1:, StateIndex.VELOCITY] * states[:, 1:, StateIndex.YAW_RATE])  # [N, T]
        out[np.asarray(learned, dtype=bool) & (lat.max(axis=1, initial=0.0) > bound)] = 0.0
        return out

    def score(self, states: np.ndarray, learned: Optional[np.ndarray] = None) -> ScoreResult:
        """Score simulated states [N, T+1, len(StateIndex)] (rear axle); ``learned`` [N] marks the learned
        proposals (the lateral-feasibility gate, ``ScoringConfig.learned_max_lat_accel_mps2``, applies to them)."""
        cfg, dims, dt = self.cfg, self.dims, self.dt
        n, t1, _ = states.shape
        x, y, h = states[..., StateIndex.X], states[..., StateIndex.Y], states[..., StateIndex.HEADING]
        v = states[..., StateIndex.VELOCITY]
        cx, cy = rear_axle_to_center(x, y, h, dims.rear_axle_to_center_m)
        corners = box_corners(cx, cy, h, dims.length_m, dims.width_m)  # [N, T+1, 4, 2]
        polys = shapely.polygons(corners)  # [N, T+1]

        # 1. at-fault collisions (objects already touching the ego now are ignored)
        times = np.tile(np.arange(t1), n)
        qi, obj = self.occ.query(polys.reshape(-1), times)
        pn, pt = qi // t1, qi % t1
        ignored = np.zeros(self.occ.num_objects, dtype=bool)
        ignored[obj[pt == 0]] = True
        keep = ~ignored[obj]
        pn, pt, obj = pn[keep], pt[keep], obj[keep]
        order = np.lexsort((pt, obj, pn))
        pn, pt, obj = pn[order], pt[order], obj[order]
        first = np.ones(len(pn), dtype=bool)
        first[1:] = (pn[1:] != pn[:-1]) | (obj[1:] != obj[:-1])
        pn, pt, obj = pn[first], pt[first], obj[first]
        num_collisions = np.bincount(pn, minlength=n)
        first_hit = np.full((n, self.occ.num_objects), np.iinfo(np.int64).max)
        first_hit[pn, obj] = pt
        kind = self.occ.kinds[obj]
        ego_stopped = np.abs(v[pn, pt]) <= cfg.stopped_speed_threshold_mps
        obj_stopped = (kind != ObjectKind.AGENT) | (self.occ.speeds[obj, np.minimum(pt, self.occ.num_steps - 1)]
                                                    <= cfg.stopped_speed_threshold_mps)
        obj_xy = self.occ.poses[obj, np.minimum(pt, self.occ.num_steps - 1), :2]
        behind = self._bearing_behind(x[pn, pt], y[pn, pt], h[pn, pt], obj_xy)
        if len(pn):
            front_line = shapely.linestrings(corners[pn, pt][:, [0, 3]])
            front = shapely.intersects(front_line, self.occ.polygon_at(obj, pt))
        else:
            front = np.zeros(0, dtype=bool)
        at_fault = ~ego_stopped & (obj_stopped | (~behind & front))
        lateral = ~ego_stopped & ~obj_stopped & ~behind & ~front
        if lateral.any():
            c = corners[pn[lateral], pt[lateral]]
            at_fault[lateral] = self._multiple_lanes(c) | self._off_drivable(c)
        collision = np.ones(n)
        for k, mult in ((ObjectKind.AGENT, cfg.agent_collision_multiplier),
                        (ObjectKind.STATIC, cfg.static_collision_multiplier),
                        (ObjectKind.RED_LIGHT, cfg.red_light_collision_multiplier)):
            count = np.bincount(pn[at_fault & (kind == k)], minlength=n)
            collision *= np.maximum(0.0, 1.0 - count * (1.0 - mult))
        first_at_fault = np.full(n, np.inf)
        if at_fault.any():
            np.minimum.at(first_at_fault, pn[at_fault], pt[at_fault] * dt)

        # 2. drivable area
        drivable = (~self._off_drivable(corners).any(axis=1)).astype(np.float64)

        # 3. driving direction and 4. speed limit, from the lane containing the box centre
        direction, speed_limit = np.ones(n), np.ones(n)
        if self.lanes.num_lanes:
            fx, fy, fh = cx.reshape(-1), cy.reshape(-1), h.reshape(-1)
            pi, li = self.lanes.containing(fx, fy)
            lane_dir = self.lanes.direction(li, fx[pi], fy[pi])  # [pairs, 2]
            align = lane_dir[:, 0] * np.cos(fh[pi]) + lane_dir[:, 1] * np.sin(fh[pi])
            best_align = np.full(n * t1, -np.inf)
            np.maximum.at(best_align, pi, align)
            chosen = align >= best_align[pi] - 1e-12
            dirs = np.zeros((n * t1, 2))
            limits = np.full(n * t1, np.nan)
            dirs[pi[chosen]] = lane_dir[chosen]
            limits[pi[chosen]] = self.lanes.speed_limits[li[chosen]]
            dirs = dirs.reshape(n, t1, 2)
            step = np.diff(np.stack([cx, cy], axis=-1), axis=1)  # [N, T, 2]
            prog = np.concatenate([np.zeros((n, 1)), np.sum(step * dirs[:, 1:], axis=-1)], axis=1)  # [N, T+1]
            win = max(int(round(cfg.direction_horizon_s / dt)), 1)
            csum = np.concatenate([np.zeros((n, 1)), np.cumsum(prog, axis=1)], axis=1)
            idx = np.arange(t1)
            window_sum = csum[:, idx + 1] - csum[:, np.maximum(idx - win, 0)]
            worst = np.maximum(0.0, -window_sum.min(axis=1))
            direction = np.where(worst < cfg.direction_compliance_threshold_m, 1.0,
                                 np.where(worst < cfg.direction_violation_threshold_m, 0.5, 0.0))
            if cfg.use_speed_limit:
                over = np.maximum(0.0, np.abs(v) - limits.reshape(n, t1))
                over = np.where(np.isfinite(over), over, 0.0)
                loss = over[:, 1:].sum(axis=1) * dt / (cfg.max_overspeed_mps * max((t1 - 1) * dt, dt))
                speed_limit = np.maximum(0.0, 1.0 - loss)

        # 5. progress along the centerline
        s0 = self.centerline.project(np.stack([x[:, 0], y[:, 0]], axis=-1))
        s1 = self.centerline.project(np.stack([x[:, -1], y[:, -1]], axis=-1))
        raw_progress = np.maximum(s1 - s0, 0.0)

        # 6. time to collision (constant-velocity projection of the ego, objects on their forecasts)
        ttc = self._ttc(cx, cy, h, v, corners, first_hit, ignored)
        ttc = np.where(np.isfinite(first_at_fault), 0.0, ttc)

        # 7. comfort
        comfort = is_comfortable(states, dt, dims.rear_axle_to_center_m, cfg.comfort, self.ego_history)

        feasible = self._lateral_feasibility(states, learned)
        multiplicative = collision * drivable * direction * (speed_limit if cfg.use_speed_limit else 1.0) * feasible
        valid = multiplicative > 0
        best_progress = raw_progress[valid].max() if valid.any() else 0.0
        if best_progress > cfg.progress_distance_threshold_m:
            progress = np.clip(raw_progress / best_progress, 0.0, 1.0)
        else:
            progress = np.ones(n)
        w = cfg.progress_weight + cfg.ttc_weight + cfg.comfort_weight
        weighted = (cfg.progress_weight * progress + cfg.ttc_weight * ttc + cfg.comfort_weight * comfort) / w
        scores = multiplicative * weighted
        metrics = {"no_at_fault_collision": collision, "drivable_area": drivable, "driving_direction": direction,
                   "speed_limit": speed_limit, "lateral_feasibility": feasible, "progress": progress, "ttc": ttc,
                   "comfort": comfort}
        return ScoreResult(scores=scores, metrics=metrics, first_at_fault_s=first_at_fault, progress_m=raw_progress,
                           num_collisions=num_collisions)

    def _ttc(self, cx: np.ndarray, cy: np.ndarray, h: np.ndarray, v: np.ndarray, corners: np.ndarray,
             first_hit: np.ndarray, ignored: np.ndarray) -> np.ndarray:
        """[N] 1.0 unless a projected ego box meets a (not behind, not yet collided) object within the threshold."""
        cfg, dt = self.cfg, self.dt
        n, t1 = cx.shape
        k_max = int(np.floor(cfg.ttc_threshold_s / dt + 1e-9))
        ks = np.arange(cfg.ttc_step_stride, k_max + 1, cfg.ttc_step_stride)
        if len(ks) == 0 or self.occ.num_objects == 0:
            return np.ones(n)
        moving = np.abs(v) > cfg.ttc_stopped_speed_mps  # [N, T+1]
        nn, tt = np.nonzero(moving)
        if len(nn) == 0:
            return np.ones(n)
        # a) candidates from the box swept over the whole projection (a superset of every projected box)
        unit = np.stack([np.cos(h[nn, tt]), np.sin(h[nn, tt])], axis=-1)  # [M, 2]
        reach = v[nn, tt] * ks[-1] * dt  # [M] signed
        base = corners[nn, tt]  # [M, 4, 2] FL, RL, RR, FR
        swept = base.copy()
        swept[:, [0, 3]] += (np.maximum(reach, 0.0)[:, None] * unit)[:, None, :]
        swept[:, [1, 2]] += (np.minimum(reach, 0.0)[:, None] * unit)[:, None, :]
        ci, obj, gt, geom = self.occ.query_candidates(shapely.polygons(swept))
        keep = (self.occ.kinds[obj] != ObjectKind.RED_LIGHT) & ~ignored[obj]
        ci, obj, gt, geom = ci[keep], obj[keep], gt[keep], geom[keep]
        # b) (candidate, k) pairs at the object's time: moving objects at t + k, static ones at every k
        static = gt < 0
        k_moving = gt[~static] - tt[ci[~static]]
        ok = np.isin(k_moving, ks)
        pair_c = np.concatenate([ci[~static][ok], np.repeat(ci[static], len(ks))])
        pair_k = np.concatenate([k_moving[ok], np.tile(ks, int(static.sum()))])
        pair_o = np.concatenate([obj[~static][ok], np.repeat(obj[static], len(ks))])
        pair_g = np.concatenate([geom[~static][ok], np.repeat(geom[static], len(ks))])
        if len(pair_c) == 0:
            return np.ones(n)
        # c) exact test of the projected ego box against the object's box at that time
        shift = (v[nn[pair_c], tt[pair_c]] * pair_k * dt)[:, None] * unit[pair_c]  # [pairs, 2]
        proj = base[pair_c] + shift[:, None, :]
        hit = shapely.intersects(shapely.polygons(proj), pair_g)
        qi, obj = np.flatnonzero(hit), pair_o[hit]
        m_idx = pair_c[hit]
        if len(qi) == 0:
            return np.ones(n)
        pn, pt = nn[m_idx], tt[m_idx]
        keep = (self.occ.kinds[obj] != ObjectKind.RED_LIGHT) & ~ignored[obj] & (first_hit[pn, obj] > pt)
        pn, pt, obj = pn[keep], pt[keep], obj[keep]
        if len(pn):
            obj_xy = self.occ.poses[obj, np.minimum(pt, self.occ.num_steps - 1), :2]
            ego_x = cx[pn, pt] - self.dims.rear_axle_to_center_m * np.cos(h[pn, pt])
            ego_y = cy[pn, pt] - self.dims.rear_axle_to_center_m * np.sin(h[pn, pt])
            ahead = ~self._bearing_behind(ego_x, ego_y, h[pn, pt], obj_xy)
            pn = pn[ahead]
        out = np.ones(n)
        out[np.unique(pn)] = 0.0
        return out
