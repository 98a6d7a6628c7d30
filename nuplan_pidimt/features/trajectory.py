"""Devkit-free plan post-processing: ego-frame plan -> global poses with consistent velocities/accelerations,
and the planner's safe fallback (decelerate along the current lane).

The planner (:mod:`nuplan_pidimt.nuplan.planner`) only wraps the arrays returned here into devkit ``EgoState``s.
Shape glossary: T future poses, n polyline points.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

from nuplan_pidimt.geometry.planar import poses_to_global, poses_to_local, vectors_to_local, wrap_angle


@dataclass(frozen=True)
class PlanDynamics:
    """Poses and their derivatives on a uniform time grid, index 0 = the current state."""

    poses: np.ndarray  # [T + 1, 3] global x, y [m], heading [rad]
    velocities: np.ndarray  # [T + 1, 2] body-frame vx, vy [m/s]
    accelerations: np.ndarray  # [T + 1, 2] body-frame ax, ay [m/s^2]
    yaw_rates: np.ndarray  # [T + 1] [rad/s]
    yaw_accelerations: np.ndarray  # [T + 1] [rad/s^2]


def _moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average along axis 0 with edge padding (window 1 = identity)."""
    if window <= 1 or x.shape[0] < 2:
        return x
    half = window // 2
    pad = [(half, window - 1 - half)] + [(0, 0)] * (x.ndim - 1)
    xp = np.pad(x, pad, mode="edge")
    c = np.cumsum(xp, axis=0)
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), c], axis=0)
    return (c[window:] - c[:-window]) / window


def plan_dynamics(current_pose: Tuple[float, float, float], plan_local: np.ndarray, dt_s: float,
                  smoothing_window: int = 3) -> PlanDynamics:
    """Global poses of an ego-frame plan and their finite-difference derivatives.

    :param current_pose: the ego rear axle (x, y, heading), global; the plan's frame origin.
    :param plan_local: [T, 3] x, y, heading of the future poses (k = 1..T) in the current ego frame.
    :param dt_s: [s] spacing of the plan.
    :param smoothing_window: centred moving-average window over the velocities and accelerations (1 = off).
    :returns: arrays with T + 1 rows (row 0 = the current pose); velocities and accelerations are the central
        differences of the poses (one-sided at the ends), rotated into each pose's body frame, then smoothed.
    :raises ValueError: on a non-finite or badly shaped plan, or a non-finite current pose.
    """
    if not np.all(np.isfinite(np.asarray(current_pose, dtype=np.float64))):
        raise ValueError(f"current pose has non-finite values: {tuple(current_pose)}")
    plan = np.asarray(plan_local, dtype=np.float64)
    if plan.ndim != 2 or plan.shape[1] != 3 or plan.shape[0] < 1:
        raise ValueError(f"plan must have shape [T, 3], got {plan.shape}")
    if not np.all(np.isfinite(plan)):
        raise ValueError("plan has non-finite values")
    if dt_s <= 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    poses = np.concatenate([np.array([current_pose], dtype=np.float64), poses_to_global(plan, current_pose)])
    poses[0, 2] = wrap_angle(poses[0, 2])
    if poses.shape[0] == 2:  # a single future pose: first-order differences
        v_g = np.repeat((poses[1:, :2] - poses[:1, :2]) / dt_s, 2, axis=0)
        a_g = np.zeros_like(v_g)
        heading = np.unwrap(poses[:, 2])
        yaw_rate = np.repeat((heading[1:] - heading[:1]) / dt_s, 2)
        yaw_acc = np.zeros(2)
    else:
        v_g = np.gradient(poses[:, :2], dt_s, axis=0)
        v_g = _moving_average(v_g, smoothing_window)
        a_g = _moving_average(np.gradient(v_g, dt_s, axis=0), smoothing_window)
        heading = np.unwrap(poses[:, 2])
        yaw_rate = _moving_average(np.gradient(heading, dt_s), smoothing_window)
        yaw_acc = _moving_average(np.gradient(yaw_rate, dt_s), smoothing_window)
    vel = vectors_to_local(v_g, poses[:, 2])  # each vector into its own pose's frame
    acc = vectors_to_local(a_g, poses[:, 2])
    return PlanDynamics(poses=poses, velocities=vel, accelerations=acc, yaw_rates=yaw_rate, yaw_accelerations=yaw_acc)


def _path_poses(path_xy: np.ndarray, s_query: np.ndarray) -> np.ndarray:
    """Poses [len(s), 3] at arc lengths ``s_query`` along a polyline, extended straight beyond its end."""
    pts = np.asarray(path_xy, dtype=np.float64)
    seg = np.diff(pts, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    keep = seg_len > 1e-6
    seg, seg_len = seg[keep], seg_len[keep]
    if seg.shape[0] == 0:
        raise ValueError("fallback path has zero length")
    starts = np.concatenate([[0.0], np.cumsum(seg_len)[:-1]])
    base = np.concatenate([pts[:1], pts[:1] + np.cumsum(seg, axis=0)])[:-1]
    total = starts[-1] + seg_len[-1]
    out = np.zeros((s_query.shape[0], 3))
    for i, s in enumerate(s_query):
        j = int(np.clip(np.searchsorted(starts, s, side="right") - 1, 0, seg.shape[0] - 1))
        if s >= total:
            j = seg.shape[0] - 1
        u = seg[j] / seg_len[j]
        p = base[j] + u * (s - starts[j])
        out[i] = (p[0], p[1], np.arctan2(u[1], u[0]))
    return out


def fallback_plan(current_pose: Tuple[float, float, float], speed_mps: float, steps: int, dt_s: float,
                  decel_mps2: float = 2.0, lane_centerline: Optional[np.ndarray] = None) -> np.ndarray:
    """A safe stopping plan [T, 3] in the **current ego frame**: decelerate at ``decel_mps2`` to a standstill.

    With a lane centreline (global [n, 2], driving direction), the ego follows it from the point nearest to the
    ego (the centreline is then the path, a straight extension beyond its end); without one it keeps its
    current heading. The distance travelled is ``s(t) = v t - decel t^2 / 2`` until ``t = v / decel``.

    :raises ValueError: on a non-finite current pose (nothing to stop from) or bad ``steps`` / ``dt_s`` /
        ``decel_mps2``; a non-finite speed counts as standstill.
    """
    if not (steps >= 1 and dt_s > 0 and decel_mps2 > 0 and np.isfinite(dt_s) and np.isfinite(decel_mps2)):
        raise ValueError(f"fallback_plan needs steps >= 1, finite dt_s > 0 and decel_mps2 > 0; got {steps}, {dt_s}, "
                         f"{decel_mps2}")
    if not np.all(np.isfinite(np.asarray(current_pose, dtype=np.float64))):
        raise ValueError(f"fallback_plan needs a finite current pose, got {tuple(current_pose)}")
    v0 = max(0.0, float(speed_mps)) if np.isfinite(speed_mps) else 0.0
    t = dt_s * np.arange(1, steps + 1)
    t_stop = v0 / decel_mps2
    tc = np.minimum(t, t_stop)
    s = v0 * tc - 0.5 * decel_mps2 * tc * tc  # [m]
    x0, y0, h0 = current_pose
    path_ok = lane_centerline is not None and np.asarray(lane_centerline).reshape(-1, 2).shape[0] >= 2
    if path_ok:
        line = np.asarray(lane_centerline, dtype=np.float64).reshape(-1, 2)
        # project the ego onto the centreline (nearest vertex, refined on the adjacent segment)
        local = vectors_to_local(line - np.array([x0, y0]), h0)
        j = int(np.argmin(np.linalg.norm(local, axis=1)))
        path = np.concatenate([np.array([[x0, y0]]), line[j + 1:]], axis=0) if j + 1 < line.shape[0] else None
        if path is not None and np.linalg.norm(path[1] - path[0]) > 1e-6:
            d = path[1] - path[0]
            if np.cos(np.arctan2(d[1], d[0]) - h0) > 0.0:  # the lane points roughly our way
                glob = _path_poses(path, s)
                return _to_local(glob, current_pose, s)
    glob = np.stack([x0 + s * np.cos(h0), y0 + s * np.sin(h0), np.full_like(s, h0)], axis=-1)
    return _to_local(glob, current_pose, s)


def _to_local(glob: np.ndarray, origin: Tuple[float, float, float], s: np.ndarray) -> np.ndarray:
    """Global poses -> ego frame; poses that have not moved keep heading 0 and, once stopped, the heading of the
    last moving pose is held (no spin in place)."""
    local = poses_to_local(glob, origin)
    last = 0.0
    for i in range(local.shape[0]):
        moved = s[i] > 1e-9 and (i == 0 or s[i] - s[i - 1] > 1e-9)
        if moved:
            last = local[i, 2]
        else:
            local[i, 2] = last
    return local


def steering_angles(yaw_rates_radps: np.ndarray, speeds_mps: np.ndarray, wheel_base_m: float,
                    min_speed_mps: float = 0.5, max_steering_rad: float = 0.6) -> np.ndarray:
    """Kinematic-bicycle tire angles consistent with the plan: ``delta = atan(L * yaw_rate / v)``.

    Zero below ``min_speed_mps`` (the curvature is undefined at standstill); clipped to +-``max_steering_rad``.
    """
    v = np.asarray(speeds_mps, dtype=np.float64)
    w = np.asarray(yaw_rates_radps, dtype=np.float64)
    fast = np.abs(v) >= min_speed_mps
    delta = np.where(fast, np.arctan(wheel_base_m * w / np.where(fast, v, 1.0)), 0.0)
    return np.clip(delta, -max_steering_rad, max_steering_rad)
