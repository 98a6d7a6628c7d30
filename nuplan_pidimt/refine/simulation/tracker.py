"""The devkit's LQR tracker (``nuplan/planning/simulation/controller/tracker/lqr.py``), batched over proposals.

The reference of a proposal is fixed while it is simulated, so its velocity and curvature profiles are fitted once
(the devkit's regularised least squares of ``tracker_utils``, here as one precomputed linear map for the velocity
and one batched solve for the curvature). Each step then solves the devkit's one-step LQR problems in closed form:

* longitudinal: v_N = v_0 + (N dt) a, a = -(B Q (v_0 - v_ref)) / (B Q B + R)
* lateral (linearised, states [lateral error, heading error, steering angle], input steering rate): the N-step
  affine map x_N = A x_0 + B u + g, u = -(B^T Q B + R)^-1 B^T Q (A x_0 + g)
* a proportional stopping controller when both the reference and the ego speed are below the stopping velocity.

Shapes: N proposals, M = reference displacements (M+1 poses), T simulated steps, H LQR horizon.
"""
from __future__ import annotations

import functools
from typing import Tuple

import numpy as np

from nuplan_pidimt.geometry.planar import wrap_angle
from nuplan_pidimt.refine.config import MotionModelConfig, TrackerConfig
from nuplan_pidimt.refine.simulation.bicycle import propagate_bicycle
from nuplan_pidimt.refine.types import EgoIndex, StateIndex


def _fit_rows(num: int, dt_s: float) -> np.ndarray:
    """[M, M] rows r_k of the devkit's fits: r_k[0] = dt, r_k[1..k] = dt^2, else 0 (tracker_utils A matrices)."""
    rows = np.zeros((num, num))
    rows[:, 0] = dt_s
    rows[:, 1:] = np.tril(np.ones((num, num - 1)), k=-1) * dt_s ** 2
    return rows


@functools.lru_cache(maxsize=8)
def _velocity_fit_map(m: int, dt_s: float, jerk_penalty: float) -> np.ndarray:
    """[M, M] linear map proj -> (v0, a_0..a_{M-2}) of the regularised velocity fit (heading-independent because
    the rows are r_k (x) c_k with |c_k| = 1, so A^T A = sum_k r_k r_k^T)."""
    rows = _fit_rows(m, dt_s)
    jerk = np.zeros((m - 2, m))
    jerk[np.arange(m - 2), np.arange(1, m - 1)] = -1.0
    jerk[np.arange(m - 2), np.arange(2, m)] = 1.0
    gram = rows.T @ rows + jerk_penalty * jerk.T @ jerk
    out = np.linalg.solve(gram, rows.T)
    out.setflags(write=False)
    return out


def fit_velocity_curvature_profiles(poses: np.ndarray, dt_s: float, cfg: TrackerConfig) -> Tuple[np.ndarray,
                                                                                                   np.ndarray]:
    """Velocity and curvature profiles of reference poses (devkit ``get_velocity_curvature_profiles_with_...``).

    The devkit solves min ||y - A x||^2 + ||D x||^2 with pseudo-inverses; both normal matrices are positive
    definite, so solving them gives the same minimiser.

    :param poses: [N, M+1, 3] x, y, heading sampled every ``dt_s``.
    :return: velocity [N, M] [m/s] and curvature [N, M] [1/m].
    """
    n, m1, _ = poses.shape
    m = m1 - 1
    if m < 3:
        raise ValueError(f"fit_velocity_curvature_profiles needs >= 4 poses, got {m1}")
    dxy = np.diff(poses[..., :2], axis=1)  # [N, M, 2]
    dh = wrap_angle(np.diff(poses[..., 2], axis=1))  # [N, M]
    h = poses[:, :-1, 2]
    proj = dxy[..., 0] * np.cos(h) + dxy[..., 1] * np.sin(h)  # [N, M] c_k . dxy_k
    sol = proj @ _velocity_fit_map(m, dt_s, cfg.jerk_penalty).T  # [N, M]: v0, a_0..a_{M-2}
    velocity = sol[:, :1] + np.concatenate([np.zeros((n, 1)), np.cumsum(sol[:, 1:] * dt_s, axis=1)], axis=1)
    # curvature: A = diag(v) R with the same rows R, so (A^T A)[i, j] = sum_{k >= max(i, j)} R[k, i] R[k, j] v_k^2
    # = dt^(2 + [i>0] + [j>0]) S[max(i, j)] with S the reverse cumulative sum of v^2
    v2_tail = np.cumsum((velocity ** 2)[:, ::-1], axis=1)[:, ::-1]  # [N, M]
    idx = np.maximum.outer(np.arange(m), np.arange(m))
    scale = np.full(m, dt_s ** 2)
    scale[0] = dt_s
    lhs = v2_tail[:, idx] * np.outer(scale, scale)  # [N, M, M]
    q = cfg.curvature_rate_penalty * np.ones(m)
    q[0] = cfg.initial_curvature_penalty
    lhs[:, np.arange(m), np.arange(m)] += q
    vdh_tail = np.cumsum((velocity * dh)[:, ::-1], axis=1)[:, ::-1]  # sum_{k >= i} v_k dh_k
    rhs = vdh_tail * scale  # [N, M]
    rhs[:, 0] = dt_s * vdh_tail[:, 0]
    sol = np.linalg.solve(lhs, rhs[..., None])[..., 0]  # [N, M]: kappa0, kappa_rate_0..
    curvature = sol[:, :1] + np.concatenate([np.zeros((n, 1)), np.cumsum(sol[:, 1:] * dt_s, axis=1)], axis=1)
    return velocity, curvature


class BatchLQRTracker:
    """Tracks fixed references with the devkit's LQR laws, for N proposals at once.

    :param poses: [N, M+1, 3] reference poses (rear axle), row k at time k * dt.
    """

    def __init__(self, poses: np.ndarray, wheel_base_m: float, cfg: TrackerConfig) -> None:
        self.cfg = cfg
        self.dt = cfg.discretization_time_s
        self.wheel_base_m = wheel_base_m
        self.poses = poses
        self.velocity, self.curvature = fit_velocity_curvature_profiles(poses, self.dt, cfg)  # [N, M]

    def commands(self, k: int, state: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Acceleration and steering-rate commands at step ``k`` for states [N, len(StateIndex)]."""
        cfg, dt, horizon = self.cfg, self.dt, self.cfg.tracking_horizon
        n, m = self.velocity.shape
        rows = np.arange(n)
        ref = self.poses[:, min(k, self.poses.shape[1] - 1)]  # [N, 3]
        ex = state[:, StateIndex.X] - ref[:, 0]
        ey = state[:, StateIndex.Y] - ref[:, 1]
        lat_err = -ex * np.sin(ref[:, 2]) + ey * np.cos(ref[:, 2])
        head_err = wrap_angle(state[:, StateIndex.HEADING] - ref[:, 2])
        v0 = state[:, StateIndex.VELOCITY]
        v_ref = self.velocity[rows, min(k + horizon, m - 1)]
        kappa = self.curvature[:, np.minimum(k + np.arange(horizon), m - 1)]  # [N, H]
        # longitudinal one-step LQR
        b_lon = horizon * dt
        accel = -(b_lon * cfg.q_longitudinal * (v0 - v_ref)) / (b_lon * cfg.q_longitudinal * b_lon
                                                                 + cfg.r_longitudinal)
        # lateral: the H-step affine map x_H = A x_0 + B u + g of S_j = I + c_j E01 + d_j E12 (the devkit's loop),
        # in closed form: products of such matrices only keep the E01, E12 and E02 (= E01 E12) terms.
        vj = v0[:, None] + accel[:, None] * dt * np.arange(horizon)  # [N, H]
        c = vj * dt
        d = vj * dt / self.wheel_base_m
        phi = -vj * kappa * dt  # affine heading-error term of each step
        c_after = np.cumsum(c[:, ::-1], axis=1)[:, ::-1] - c  # sum_{i>j} c_i
        d_after = np.cumsum(d[:, ::-1], axis=1)[:, ::-1] - d
        dc = d * c_after
        x_after = np.cumsum(dc[:, ::-1], axis=1)[:, ::-1] - dc  # sum_{i>i'>j} c_i d_i'
        a01, a12, a02 = c.sum(axis=1), d.sum(axis=1), dc.sum(axis=1)
        b_vec = dt * np.stack([x_after.sum(axis=1), d_after.sum(axis=1), np.full(n, float(horizon))], axis=1)
        g0, g1 = np.sum(phi * c_after, axis=1), phi.sum(axis=1)
        delta = state[:, StateIndex.STEERING_ANGLE]
        err = np.stack([lat_err + a01 * head_err + a02 * delta + g0,
                        wrap_angle(head_err + a12 * delta + g1),
                        wrap_angle(delta)], axis=1)
        q = np.asarray(cfg.q_lateral)
        steer_rate = -np.sum(b_vec * q * err, axis=1) / (np.sum(b_vec * q * b_vec, axis=1) + cfg.r_lateral)
        stop = (v_ref <= cfg.stopping_velocity_mps) & (v0 <= cfg.stopping_velocity_mps)
        accel = np.where(stop, -cfg.stopping_proportional_gain * (v0 - v_ref), accel)
        steer_rate = np.where(stop, 0.0, steer_rate)
        return accel, steer_rate


def initial_states(ego_state: np.ndarray, n: int) -> np.ndarray:
    """[N, len(StateIndex)] copies of the ego state."""
    s = np.zeros(len(StateIndex))
    s[StateIndex.X] = ego_state[EgoIndex.X]
    s[StateIndex.Y] = ego_state[EgoIndex.Y]
    s[StateIndex.HEADING] = ego_state[EgoIndex.HEADING]
    s[StateIndex.VELOCITY] = ego_state[EgoIndex.VX]
    s[StateIndex.ACCELERATION] = ego_state[EgoIndex.AX]
    s[StateIndex.STEERING_ANGLE] = ego_state[EgoIndex.STEERING_ANGLE]
    s[StateIndex.YAW_RATE] = ego_state[EgoIndex.YAW_RATE]
    return np.repeat(s[None], n, axis=0)


def simulate(poses: np.ndarray, ego_state: np.ndarray, steps: int, wheel_base_m: float, tracker_cfg: TrackerConfig,
             motion_cfg: MotionModelConfig) -> np.ndarray:
    """Closed-loop simulation of N references with the LQR tracker + kinematic bicycle (step 4 of the refiner).

    :param poses: [N, M+1, 3] references (the whole horizon is used for the profile fit).
    :return: [N, steps+1, len(StateIndex)] simulated states, row 0 = the ego state.
    """
    tracker = BatchLQRTracker(poses, wheel_base_m, tracker_cfg)
    n = poses.shape[0]
    out = np.empty((n, steps + 1, len(StateIndex)))
    out[:, 0] = initial_states(ego_state, n)
    dt = tracker_cfg.discretization_time_s
    for k in range(steps):
        accel, steer_rate = tracker.commands(k, out[:, k])
        out[:, k + 1] = propagate_bicycle(out[:, k], accel, steer_rate, dt, wheel_base_m, motion_cfg)
    return out
