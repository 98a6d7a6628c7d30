"""Port-Hamiltonian guidance (PHNN) of the ego plan: paper Sec. III (Eqs. 1-2) and Sec. IV-B (Eqs. 3-6).

Pipeline (one call of :meth:`PortHamiltonianGuidance.forward`)::

    1. a_wavg(t - 1) from the ego history              (Eq. 4)
    2. a_est = MLP(a_wavg(t - 1), scene embedding)     (Fig. 3), Q_nc = m * a_est
    3. S symplectic-style updates of x = (q, p)         (Eq. 6, with Delta t on Q_nc)
    4. re-inject q into the first S future frames of the plan; shift the remainder (no jump)

Port-Hamiltonian structure (Eq. 2 / Eq. 5), ``x_dot = [J(x) - R(x)] grad H(x) + G(x) u`` with::

    x = (q, p),   J = [[0, 1], [-1, 0]]  (skew-symmetric),   R = [[0, 0], [0, r]]  (r = ``dissipation`` >= 0,
    0 by default as in the paper's Eq. 3),   G u = (0, Q_nc),   H(q, p) = p^2 / 2m  (Eq. 3; optionally + H_theta)

so ``q_dot = dH/dp`` and ``p_dot = -dH/dq - r dH/dp + Q_nc``. With H = p^2/2m, dH/dq = 0 (flat road, no
potential) and the dynamics reduce to Eq. 3, ``q_dot = p/m, p_dot = Q_nc``.

Choices where the paper is ambiguous (documented here, alternatives reachable by constructor arguments):

* **Coordinates.** a_est is a scalar (longitudinal) acceleration, so (q, p) are **path coordinates**: q is the
  arc length [m] along the diffusion plan's own path (its x, y polyline, frame 0 = the current position, q0 = 0)
  and p = m * longitudinal speed. The PHNN therefore adjusts the *speed profile* of the first S steps while the
  backbone keeps the *path*: Q_nc always acts along the path direction at the current arc length. Positions are
  read back by walking the polyline (linear between frames, extrapolated along the end segments' direction).
* **Eq. 6 and Delta t.** Printed Eq. 6 adds Q_nc to p without Delta t; since p_dot = Q_nc (Eq. 3) the update
  must be ``p <- p + Delta t * Q_nc``, which we use. The update is symplectic Euler: q first with dH/dp at
  (q_s, p_s), then p with dH/dq at (q_{s+1}, p_s). For the default separable H this is the exact symplectic
  Euler method; for a learned non-separable H_theta it is the explicit "symplectic-style" variant.
  Hence for constant a: ``p_s = p_0 + s dt m a`` and ``q_s = q_0 + dt sum_{j<s} p_j / m``.
* **a_wavg axis (Eq. 4).** Accelerations are finite differences of the ego's history velocities at
  ``past_dt_s``: forward differences ``a_k = (v_{k+1} - v_k) / dt``, so a_wavg(t - 1) averages
  a_{t-1}, ..., a_{t-n} (n = awavg_window_s / past_dt_s) and uses velocities from t - n to the current frame t.
  ``awavg_mode="longitudinal"`` (default) projects each velocity on its frame's heading (a scalar);
  ``"vector"`` feeds the 2-D acceleration vector in the ego frame to the MLP instead. Pairs with an unobserved
  frame are skipped (the mean is over valid pairs; 0 if none).
* **a_est parameterisation.** ``a_est = a_max tanh((a_wavg_long + MLP(...)) / a_max)``: a residual on the
  recent mean acceleration (constant-acceleration prior) with a soft physical bound (``max_accel_mps2``).
* **No reversing.** p is clamped at >= 0 after each update unless ``allow_reverse``: braking stops the car.
* **Remainder** (``PHNNConfig.remainder``). ``"translate"`` (default) moves frames after S rigidly by the
  position offset at S (continuous, robust to a zig-zag early plan, slightly off the path on curves);
  ``"shift"`` slides them along the path by the arc-length offset at S (on the path, but a noisy early plan's
  arc length can push them backwards: measured on the shipped model, see PHNNConfig); ``"keep"`` leaves them as the
  backbone produced them (the paper's literal "only the segment is re-injected"; may jump at S).
* **Headings** of refined frames are the plan's own (cos, sin) interpolated at the new arc length, i.e. the path
  direction there; consistent with the refined positions, which lie on the same path.
* **Kinematic path** (``PHNNConfig.path_min_turn_radius_m``, off by default): the refined frames can be placed
  on the plan's path projected onto what a forward-driving car with a minimum turning radius can follow from
  its current pose (:func:`~nuplan_pidimt.geometry.path.kinematic_path`), instead of the raw path with its first
  frames' position noise.
* q/p masks (paper: "currently all ones") multiply the q and p increments per step; buffers of ones.

Learned Hamiltonian (``PHNNConfig.learned_hamiltonian``): ``H = p^2/2m + H_theta(q, p)``, H_theta a small MLP whose
output layer starts at zero (so training starts from the paper's H). Gradients of H are taken by autograd by
default (``gradient="autograd"``; ``"analytic"`` is the closed form for H = p^2/2m only), which works under
``torch.no_grad()`` (grad is enabled locally) and under ``torch.inference_mode()`` (the integration leaves
inference mode locally and clones its inputs).

Glossary: B batch, T future steps, S = num_steps refined steps, V past frames, D scene width (d_model).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Optional, Tuple

import torch
from torch import Tensor, nn

from nuplan_pidimt.config import FeatureConfig, PHNNConfig, check_number
from nuplan_pidimt.geometry.path import interpolate_path, kinematic_path, path_arclength, unit_vector
from nuplan_pidimt.schema import AgentChannel, FutureChannel


# [m/s] "at rest" for the rest segment (set_rest_steps): nuplan-devkit's LQR tracker's stopping_velocity
REST_SPEED_MPS = 0.2
# [m/s^2] the harshest braking of the backbone's plan the PHNN follows (set_plan_brake); nuplan-devkit's comfort
# bound on the longitudinal acceleration is -4.05
PLAN_BRAKE_MAX_DECEL_MPS2 = 3.0


@dataclass
class PHNNOutput:
    """Result of one guidance call (physical units)."""

    trajectory: Tensor  # [B, 1 + T, 4] refined ego plan (x [m], y [m], cos, sin), frame 0 = current
    a_est: Tensor  # [B] estimated longitudinal acceleration [m/s^2]
    a_wavg: Tensor  # [B] or [B, 2] a_wavg(t - 1) fed to the MLP [m/s^2]
    q: Tensor  # [B, S + 1] arc length along the plan path [m], q[:, 0] = 0 (the S-step segment, also from rest)
    p: Tensor  # [B, S + 1] momentum m * speed [kg m/s]


def longitudinal_speed_history(agents_past: Tensor) -> Tensor:
    """[B, V] ego speed along its heading [m/s] at every history frame: v_k . (cos_k, sin_k)."""
    ego = agents_past[:, 0]  # [B, V, 11]
    v = ego[..., AgentChannel.VX:AgentChannel.VY + 1]
    h = unit_vector(ego[..., AgentChannel.COS:AgentChannel.SIN + 1])
    return (v * h).sum(-1)


def window_mean_accel(agents_past: Tensor, agents_past_mask: Tensor, window_frames: int, dt_s: float,
                      mode: str = "longitudinal") -> Tensor:
    """a_wavg(t - 1) of Eq. 4: mean of the forward-difference accelerations a_{t-1}, ..., a_{t-n} of the ego.

    :param agents_past: [B, A, V, 11]. :param agents_past_mask: [B, A, V] bool.
    :param window_frames: n. :param dt_s: history spacing [s].
    :param mode: ``longitudinal`` ([B], along each frame's heading) or ``vector`` ([B, 2], ego frame).
    :returns: [B] or [B, 2] [m/s^2]; 0 where no valid pair of frames lies in the window.
    """
    v_frames = agents_past.shape[2]
    if window_frames < 1 or window_frames >= v_frames:
        raise ValueError(f"a_wavg window of {window_frames} frames needs 1 <= n < past_frames={v_frames}")
    m = agents_past_mask[:, 0, -(window_frames + 1):]  # [B, n + 1]
    pair = (m[:, 1:] & m[:, :-1]).to(agents_past.dtype)  # [B, n]
    if mode == "longitudinal":
        s = longitudinal_speed_history(agents_past)[:, -(window_frames + 1):]  # [B, n + 1]
        acc = (s[:, 1:] - s[:, :-1]) / dt_s  # [B, n] forward differences
        return (acc * pair).sum(1) / pair.sum(1).clamp_min(1.0)
    if mode == "vector":
        v = agents_past[:, 0, -(window_frames + 1):, AgentChannel.VX:AgentChannel.VY + 1]  # [B, n + 1, 2]
        acc = (v[:, 1:] - v[:, :-1]) / dt_s  # [B, n, 2]
        return (acc * pair.unsqueeze(-1)).sum(1) / pair.sum(1).clamp_min(1.0).unsqueeze(-1)
    raise ValueError(f"a_wavg mode must be longitudinal|vector, got {mode!r}")


def future_accel_target(agents_future_ego: Tensor, future_mask_ego: Tensor, current_xy: Tensor, v0_mps: Tensor,
                        num_steps: int, dt_s: float) -> Tuple[Tensor, Tensor]:
    """Ground-truth mean longitudinal acceleration over the first ``num_steps`` future steps (training target).

    ``a = (v_S - v_0) / (S dt)``: v_0 the current longitudinal speed, v_S the speed at future frame S along its
    heading, by central difference of the future positions (backward difference when S = T).

    :param agents_future_ego: [B, T, 3] (x, y, heading). :param future_mask_ego: [B, T] bool.
    :param current_xy: [B, 2] current position. :param v0_mps: [B] current longitudinal speed.
    :returns: (a [B] [m/s^2], valid [B] bool).
    """
    t_steps = agents_future_ego.shape[1]
    s = num_steps
    if not 1 <= s <= t_steps:
        raise ValueError(f"future_accel_target: num_steps={s} must be in [1, T={t_steps}]")
    pos = torch.cat([current_xy.unsqueeze(1), agents_future_ego[..., FutureChannel.X:FutureChannel.Y + 1]], 1)
    ok = torch.cat([torch.ones_like(future_mask_ego[:, :1]), future_mask_ego], 1)  # [B, 1 + T]
    if s + 1 <= t_steps:
        vel = (pos[:, s + 1] - pos[:, s - 1]) / (2.0 * dt_s)  # [B, 2]
        valid = ok[:, s - 1] & ok[:, s] & ok[:, s + 1]
    else:
        vel = (pos[:, s] - pos[:, s - 1]) / dt_s
        valid = ok[:, s - 1] & ok[:, s]
    hd = agents_future_ego[:, s - 1, FutureChannel.HEADING]
    v_s = vel[:, 0] * torch.cos(hd) + vel[:, 1] * torch.sin(hd)
    return (v_s - v0_mps) / (s * dt_s), valid


def plan_accel(plan: Tensor, v0_mps: Tensor, num_steps: int, dt_s: float) -> Tensor:
    """[B] constant acceleration [m/s^2] that best fits a plan's first ``num_steps`` frames from the current speed.

    Least squares of the plan's arc length c_k at t_k = k dt against ``c = v0 t + a t^2 / 2``:
    ``a = 2 sum_k (c_k - v0 t_k) t_k^2 / sum_k t_k^4`` (k = 1..S).

    :param plan: [B, 1 + T, >= 2] (x, y, ...) with frame 0 = the current position (or the placement path, [B, 1 + T, 2]).
    :param v0_mps: [B].
    """
    if not 1 <= num_steps < plan.shape[1]:
        raise ValueError(f"plan_accel: num_steps={num_steps} must be in [1, T={plan.shape[1] - 1}]")
    c, _ = path_arclength(plan[..., 0:2])  # [B, 1 + T]
    t = torch.arange(1, num_steps + 1, device=plan.device, dtype=plan.dtype) * dt_s  # [S]
    y = c[:, 1:num_steps + 1] - v0_mps.to(plan.dtype).unsqueeze(-1) * t  # [B, S]
    return 2.0 * (y * t * t).sum(-1) / (t ** 4).sum()


class _MLP(nn.Sequential):
    def __init__(self, d_in: int, hidden: int, d_out: int) -> None:
        super().__init__(nn.Linear(d_in, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                         nn.Linear(hidden, d_out))


class PortHamiltonianGuidance(nn.Module):
    """Port-Hamiltonian guidance of the ego plan (see the module docstring).

    :param phnn_cfg: mass, S, Delta t, a_wavg window, MLP width, learned H switch.
    :param feature_cfg: history / future spacing and lengths.
    :param d_model: width of the scene embedding (``SceneContext.pooled``).
    :param awavg_mode: ``longitudinal`` (default) or ``vector`` input to the MLP.
    :param remainder: ``translate``, ``shift`` or ``keep`` for frames after the refined segment; None (default)
        takes ``phnn_cfg.remainder``.
    :param allow_reverse: let p become negative (default False: clamp at 0).
    :param max_accel_mps2: soft bound of |a_est| [m/s^2].
    :param dissipation: r >= 0 of R = diag(0, r) (0 = the paper's model).
    :param gradient: ``autograd`` (default; any H) or ``analytic`` (only H = p^2/2m: dH/dq = 0, dH/dp = p/m).
    """

    _OWNER = "PortHamiltonianGuidance"  # names the fields in validation errors

    def __init__(self, phnn_cfg: PHNNConfig, feature_cfg: FeatureConfig, d_model: int,
                 awavg_mode: str = "longitudinal", remainder: Optional[str] = None, allow_reverse: bool = False,
                 max_accel_mps2: float = 8.0, dissipation: float = 0.0, gradient: str = "autograd") -> None:
        super().__init__()
        if not isinstance(phnn_cfg, PHNNConfig) or not isinstance(feature_cfg, FeatureConfig):
            raise ValueError("PortHamiltonianGuidance needs a PHNNConfig and a FeatureConfig, got "
                             f"{type(phnn_cfg).__name__}, {type(feature_cfg).__name__}")
        if phnn_cfg.num_steps > feature_cfg.future_steps:
            raise ValueError(f"PHNNConfig.num_steps={phnn_cfg.num_steps} exceeds future_steps="
                             f"{feature_cfg.future_steps}")
        if abs(phnn_cfg.step_dt_s - feature_cfg.future_dt_s) > 1e-9:
            raise ValueError(f"PHNNConfig.step_dt_s={phnn_cfg.step_dt_s} must equal FeatureConfig.future_dt_s="
                             f"{feature_cfg.future_dt_s}: each guidance step produces one future frame")
        window = int(round(phnn_cfg.awavg_window_s / feature_cfg.past_dt_s))
        if not 1 <= window < feature_cfg.past_frames:
            raise ValueError(f"awavg_window_s={phnn_cfg.awavg_window_s} s is {window} history steps; needs "
                             f"1 <= n < past_frames={feature_cfg.past_frames}")
        if awavg_mode not in ("longitudinal", "vector"):
            raise ValueError(f"awavg_mode must be longitudinal|vector, got {awavg_mode!r}")
        remainder = phnn_cfg.remainder if remainder is None else remainder
        if remainder not in ("shift", "translate", "keep"):
            raise ValueError(f"remainder must be shift|translate|keep, got {remainder!r}")
        if gradient not in ("autograd", "analytic"):
            raise ValueError(f"gradient must be autograd|analytic, got {gradient!r}")
        if gradient == "analytic" and phnn_cfg.learned_hamiltonian:
            raise ValueError("gradient='analytic' is only valid for H = p^2/2m (learned_hamiltonian=False)")
        if max_accel_mps2 <= 0 or dissipation < 0:
            raise ValueError(f"need max_accel_mps2 > 0 and dissipation >= 0, got {max_accel_mps2}, {dissipation}")
        self.cfg = phnn_cfg
        self.feature_cfg = feature_cfg
        self.d_model = d_model
        self.mass_kg = float(phnn_cfg.mass_kg)
        self.num_steps = int(phnn_cfg.num_steps)  # S
        self.dt_s = float(phnn_cfg.step_dt_s)
        self.window_frames = window
        self.awavg_mode = awavg_mode
        self.remainder = remainder
        self.allow_reverse = allow_reverse
        self.max_accel_mps2 = float(max_accel_mps2)
        self.dissipation = float(dissipation)
        self.gradient = gradient
        n_in = 1 if awavg_mode == "longitudinal" else 2
        self.accel_mlp = _MLP(n_in + d_model, phnn_cfg.hidden_dim, 1)  # Fig. 3: (a_wavg(t-1), scene) -> a_est
        self.hamiltonian_net: Optional[nn.Module] = None
        if phnn_cfg.learned_hamiltonian:
            self.hamiltonian_net = _MLP(2, phnn_cfg.hidden_dim, 1)
            nn.init.zeros_(self.hamiltonian_net[-1].weight)
            self.hamiltonian_net[-1].register_parameter("bias", None)  # a constant in H changes no gradient
        self.register_buffer("q_mask", torch.ones(self.num_steps))  # paper: "currently all ones"
        self.register_buffer("p_mask", torch.ones(self.num_steps))
        self.rest_steps: Optional[int] = None  # set_rest_steps: frames refined from rest (None: always S)
        self.rest_speed_mps = REST_SPEED_MPS
        self.rest_max_travel_m: Optional[float] = None
        self.plan_brake_max_travel_m: Optional[float] = None  # set_plan_brake: bound Q_nc by a stop plan's braking
        self.plan_brake_max_decel_mps2 = PLAN_BRAKE_MAX_DECEL_MPS2
        self.path_min_turn_radius_m: Optional[float] = phnn_cfg.path_min_turn_radius_m  # set_path_min_turn_radius

    def set_num_steps(self, num_steps: int) -> None:
        """Refine ``num_steps`` future frames from now on (run time; the trained weights do not depend on S).

        a_est stays the network's estimate (trained as the mean acceleration over the checkpoint's S): a longer
        segment holds it for longer. Behind a standing lead a stopped ego's a_est is about 0, so the plan stands still
        for the whole segment, which is what the devkit's LQR tracker reads (its reference speed at a 1 s
        look-ahead; docs/design.md, "The PHNN segment and the tracker's look-ahead")."""
        check_number(self._OWNER, "num_steps", num_steps, 1, self.feature_cfg.future_steps, integer=True)
        device = self.q_mask.device
        self.num_steps = int(num_steps)
        self.q_mask = torch.ones(self.num_steps, device=device)
        self.p_mask = torch.ones(self.num_steps, device=device)

    def set_rest_steps(self, rest_steps: Optional[int], rest_speed_mps: float = REST_SPEED_MPS,
                       rest_max_travel_m: Optional[float] = None) -> None:
        """From rest, refine ``rest_steps`` future frames instead of S (None: always S).

        "At rest" is a current longitudinal speed below ``rest_speed_mps`` (default 0.2 m/s, the devkit LQR
        tracker's ``stopping_velocity``: below it the tracker drives the speed to the plan's fitted speed 1 s
        ahead). A moving ego's plan is unchanged; a resting ego's plan moves within ``rest_steps`` frames only as
        a_est moves it, so the backbone's frames after S (which behind a standing lead creep) are not what the
        tracker reads (docs/design.md, "The PHNN segment and the tracker's look-ahead"). With
        ``rest_max_travel_m`` only a resting ego whose backbone plan stays within that distance of it (no frame
        farther) gets the longer segment: a plan that drives off is a start, and keeps S."""
        check_number(self._OWNER, "rest_steps", rest_steps, 1, self.feature_cfg.future_steps, integer=True,
                     optional=True)
        check_number(self._OWNER, "rest_speed_mps", rest_speed_mps, 0, low_open=True)
        check_number(self._OWNER, "rest_max_travel_m", rest_max_travel_m, 0, low_open=True, optional=True)
        self.rest_steps = None if rest_steps is None else int(rest_steps)
        self.rest_speed_mps = float(rest_speed_mps)
        self.rest_max_travel_m = None if rest_max_travel_m is None else float(rest_max_travel_m)

    def set_plan_brake(self, max_travel_m: Optional[float],
                       max_decel_mps2: float = PLAN_BRAKE_MAX_DECEL_MPS2) -> None:
        """Where the backbone plan stays within ``max_travel_m`` of the ego (a stop plan), bound the port force by the
        plan's own braking: ``Q_nc = m min(a_est, max(a_plan, -max_decel_mps2))`` (None: ``Q_nc = m a_est`` always,
        the paper's model).

        a_plan is the least-squares constant acceleration of the placement path's arc length over the first S
        frames from the current speed (:func:`plan_accel`). The PHNN then never re-times a stop plan faster than the
        backbone brakes it, down to a comfortable deceleration (default 3 m/s^2; the devkit's comfort bound is
        4.05): the backbone's first second is noisy, and its harshest braking is not what the tracker should
        follow. A plan that drives on, or a_est below the bound, is unchanged (docs/design.md)."""
        check_number(self._OWNER, "plan_brake_max_travel_m", max_travel_m, 0, low_open=True, optional=True)
        check_number(self._OWNER, "plan_brake_max_decel_mps2", max_decel_mps2, 0, low_open=True)
        self.plan_brake_max_travel_m = None if max_travel_m is None else float(max_travel_m)
        self.plan_brake_max_decel_mps2 = float(max_decel_mps2)

    def set_path_min_turn_radius(self, radius_m: Optional[float]) -> None:
        """Place the refined frames on the plan's path projected onto a forward curve of at least ``radius_m``
        (:func:`~nuplan_pidimt.geometry.path.kinematic_path`; None: on the raw path), overriding the checkpoint's
        ``PHNNConfig.path_min_turn_radius_m`` at run time. The backbone's first frames can step backwards by a few
        tenths of a metre; on the raw path a slow ego's segment walks back along them first (docs/design.md)."""
        check_number(self._OWNER, "path_min_turn_radius_m", radius_m, 0, low_open=True, optional=True)
        self.path_min_turn_radius_m = None if radius_m is None else float(radius_m)

    def placement_path(self, plan: Tensor) -> Tensor:
        """[B, 1 + T, 2] the path the refined frames are placed on: the plan's x, y, or its kinematic projection
        from frame 0's pose (its position and heading: the ego frame's origin, or the ego in the route frame)."""
        xy = plan[..., 0:2]
        radius = self.path_min_turn_radius_m
        return xy if radius is None else kinematic_path(xy, radius, plan[:, 0, 2:4])

    # ------------------------------------------------------------------ 1-2. acceleration estimate
    def a_wavg(self, batch: Mapping[str, Tensor]) -> Tensor:
        """a_wavg(t - 1) (Eq. 4): [B] or [B, 2] per ``awavg_mode``."""
        return window_mean_accel(batch["agents_past"], batch["agents_past_mask"], self.window_frames,
                                 self.feature_cfg.past_dt_s, self.awavg_mode)

    def estimate_accel(self, batch: Mapping[str, Tensor], pooled: Tensor) -> Tuple[Tensor, Tensor]:
        """:returns: (a_est [B] [m/s^2], a_wavg [B] or [B, 2])."""
        a_w = self.a_wavg(batch)  # [B] | [B, 2]
        a_in = a_w.unsqueeze(-1) if a_w.dim() == 1 else a_w  # [B, 1 | 2]
        base = a_in[:, 0]  # longitudinal: itself; vector: its x component = along the current heading
        raw = base + self.accel_mlp(torch.cat([a_in, pooled.to(a_in.dtype)], dim=-1)).squeeze(-1)  # [B]
        a_est = self.max_accel_mps2 * torch.tanh(raw / self.max_accel_mps2)
        return a_est, a_w

    # ------------------------------------------------------------------ Hamiltonian
    def hamiltonian(self, q: Tensor, p: Tensor) -> Tensor:
        """H(q, p) [B] = p^2 / 2m (Eq. 3) (+ H_theta(q, p) when learned)."""
        h = p * p / (2.0 * self.mass_kg)
        if self.hamiltonian_net is not None:
            h = h + self.hamiltonian_net(torch.stack([q, p], dim=-1)).squeeze(-1)
        return h

    def grad_hamiltonian(self, q: Tensor, p: Tensor) -> Tuple[Tensor, Tensor]:
        """(dH/dq, dH/dp), each [B]. Autograd with a graph kept when the caller records gradients."""
        if self.gradient == "analytic":
            return torch.zeros_like(q), p / self.mass_kg
        keep_graph = torch.is_grad_enabled()
        with torch.enable_grad():
            q_in = q if q.requires_grad else q.detach().requires_grad_(True)
            p_in = p if p.requires_grad else p.detach().requires_grad_(True)
            h = self.hamiltonian(q_in, p_in).sum()
            dq, dp = torch.autograd.grad(h, (q_in, p_in), create_graph=keep_graph, allow_unused=True)
        dq = torch.zeros_like(q) if dq is None else dq
        dp = torch.zeros_like(p) if dp is None else dp
        if not keep_graph:
            dq, dp = dq.detach(), dp.detach()
        return dq, dp

    # ------------------------------------------------------------------ 3. symplectic-style updates
    def integrate(self, q0: Tensor, p0: Tensor, q_nc: Tensor, q_mask: Optional[Tensor] = None,
                  p_mask: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
        """S updates of Eq. 6 (with Delta t on Q_nc).

        :param q0: [B] initial arc length [m]. :param p0: [B] initial momentum [kg m/s].
        :param q_nc: [B] or [B, S] non-conservative generalised force [N].
        :param q_mask, p_mask: [S'] or [B, S'] multipliers of the increments (default: the all-ones buffers, S' = S);
            their length is the number of updates S'.
        :returns: (q [B, S' + 1], p [B, S' + 1]).
        """
        if torch.is_inference_mode_enabled() and self.gradient == "autograd":
            # autograd cannot record inference tensors: leave inference mode locally and copy the inputs
            with torch.inference_mode(False):
                return self._integrate(q0.clone(), p0.clone(), q_nc.clone(),
                                       None if q_mask is None else q_mask.clone(),
                                       None if p_mask is None else p_mask.clone(), from_inference=True)
        return self._integrate(q0, p0, q_nc, q_mask, p_mask)

    def _integrate(self, q0: Tensor, p0: Tensor, q_nc: Tensor, q_mask: Optional[Tensor], p_mask: Optional[Tensor],
                   from_inference: bool = False) -> Tuple[Tensor, Tensor]:
        dt = self.dt_s
        qm = self.q_mask if q_mask is None else q_mask
        pm = self.p_mask if p_mask is None else p_mask
        s_steps = qm.shape[-1]  # the masks give the number of updates (S unless given)
        if pm.shape[-1] != s_steps:
            raise ValueError(f"q_mask and p_mask must have the same number of steps, got {qm.shape[-1]}, "
                             f"{pm.shape[-1]}")
        if from_inference:
            qm, pm = qm.clone(), pm.clone()
        qm = qm.expand(q0.shape[0], s_steps) if qm.dim() == 1 else qm
        pm = pm.expand(q0.shape[0], s_steps) if pm.dim() == 1 else pm
        force = q_nc.unsqueeze(-1).expand(-1, s_steps) if q_nc.dim() == 1 else q_nc  # [B, S]
        q, p = q0, p0
        if not self.allow_reverse:
            p = p.clamp_min(0.0)
        qs, ps = [q], [p]
        for s in range(s_steps):
            _, dh_dp = self.grad_hamiltonian(q, p)
            q = q + qm[:, s] * dt * dh_dp  # Eq. 6: q <- q + dt dH/dp    (J row 1)
            dh_dq, dh_dp_new = self.grad_hamiltonian(q, p)  # force at the updated position (symplectic Euler)
            # Eq. 6 with Delta t on the port term: p <- p + dt (-dH/dq - r dH/dp + Q_nc)    (J - R row 2, G u)
            p = p + pm[:, s] * dt * (-dh_dq - self.dissipation * dh_dp_new + force[:, s])
            if not self.allow_reverse:
                p = p.clamp_min(0.0)
            qs.append(q)
            ps.append(p)
        q_out, p_out = torch.stack(qs, dim=1), torch.stack(ps, dim=1)
        if from_inference:
            q_out, p_out = q_out.detach(), p_out.detach()
        return q_out, p_out

    # ------------------------------------------------------------------ 4. re-injection
    def reinject(self, plan: Tensor, q: Tensor, path: Optional[Tensor] = None) -> Tensor:
        """Place the refined arc lengths ``q`` [B, S + 1] on the plan path.

        :param plan: [B, 1 + T, 4] physical ego plan (x, y, cos, sin), frame 0 = current.
        :param path: [B, 1 + T, 2] :meth:`placement_path` of ``plan`` when the caller has it (None: computed here).
        :returns: [B, 1 + T, 4]: frames 1..S at arc lengths q[:, 1:], later frames shifted along the path by
            q_S - c_S (``shift``), translated by the position offset at S (``translate``) or unchanged
            (``keep``); frame 0 unchanged.
        """
        s_steps = q.shape[1] - 1  # S, or the rest segment's length
        xy, cs = plan[..., 0:2], plan[..., 2:4]
        path = self.placement_path(plan) if path is None else path  # where the refined frames are placed
        c, _ = path_arclength(path)  # [B, 1 + T]
        if self.remainder == "shift":
            offset = q[:, -1:] - c[:, s_steps:s_steps + 1]  # [B, 1]
            targets = torch.cat([q[:, 1:], c[:, s_steps + 1:] + offset], dim=1)  # [B, T]
            pts, hdg = interpolate_path(path, cs, targets)
            future = torch.cat([pts, hdg], dim=-1)  # [B, T, 4]
        else:
            pts, hdg = interpolate_path(path, cs, q[:, 1:])  # [B, S, 2] each
            rest = plan[:, s_steps + 1:]  # [B, T - S, 4]
            if self.remainder == "translate":
                delta = pts[:, -1:] - xy[:, s_steps:s_steps + 1]  # [B, 1, 2] position offset at S
                rest = torch.cat([rest[..., 0:2] + delta, rest[..., 2:4]], dim=-1)
            future = torch.cat([torch.cat([pts, hdg], dim=-1), rest], dim=1)
        return torch.cat([plan[:, :1], future], dim=1)

    # ------------------------------------------------------------------ forward
    def forward(self, plan: Tensor, batch: Mapping[str, Tensor], pooled: Tensor,
                a_est: Optional[Tensor] = None) -> PHNNOutput:
        """Refine the ego plan.

        :param plan: [B, 1 + T, 4] physical ego plan (x [m], y [m], cos, sin) from the diffusion backbone, frame 0
            = the current state.
        :param batch: the scene batch (uses ``agents_past``, ``agents_past_mask``).
        :param pooled: [B, D] scene embedding.
        :param a_est: optional [B] override of the estimated acceleration (tests, what-if analysis).
        :returns: :class:`PHNNOutput`.
        """
        b = plan.shape[0]
        t_plus = self.feature_cfg.future_steps + 1
        if plan.dim() != 3 or plan.shape[1:] != (t_plus, 4):
            raise ValueError(f"PHNN plan must be [B, 1 + T = {t_plus}, 4], got {tuple(plan.shape)}")
        if pooled.shape != (b, self.d_model):
            raise ValueError(f"PHNN pooled must be [B={b}, D={self.d_model}], got {tuple(pooled.shape)}")
        est, a_w = self.estimate_accel(batch, pooled)  # [B], [B] | [B, 2]
        if a_est is not None:
            est = a_est.to(plan.dtype).expand(b)
        v0 = longitudinal_speed_history(batch["agents_past"])[:, -1]  # [B] current speed along heading [m/s]
        q0 = torch.zeros_like(v0)  # arc length of the current position
        p0 = self.mass_kg * v0  # p = m v
        travel = (plan[:, 1:, 0:2] - plan[:, :1, 0:2]).norm(dim=-1).amax(dim=1)  # [B] farthest plan frame [m]
        path = self.placement_path(plan)  # [B, 1 + T, 2] once for the brake and both re-injections
        accel = est  # [B] the acceleration of the port force
        if self.plan_brake_max_travel_m is not None:  # a stop plan: no faster than the backbone brakes (set_plan_brake)
            a_plan = plan_accel(path, v0, self.num_steps, self.dt_s)
            a_plan = a_plan.clamp(-self.plan_brake_max_decel_mps2, self.max_accel_mps2)
            stop_plan = travel < self.plan_brake_max_travel_m
            accel = torch.where(stop_plan, torch.minimum(est, a_plan.to(est.dtype)), est)
        q, p = self.integrate(q0, p0, self.mass_kg * accel)  # Q_nc = m a (F = m a)
        trajectory = self.reinject(plan, q.to(plan.dtype), path)
        if self.rest_steps is not None:  # from rest: the longer segment (set_rest_steps)
            at_rest = v0.abs() < self.rest_speed_mps  # [B]
            if self.rest_max_travel_m is not None:  # ... and a plan that stays near (a plan that drives off starts)
                at_rest = at_rest & (travel < self.rest_max_travel_m)
            if bool(at_rest.any()):
                ones = torch.ones(self.rest_steps, device=q0.device, dtype=self.q_mask.dtype)
                q_rest, _ = self.integrate(q0, p0, self.mass_kg * accel, ones, ones)
                rested = self.reinject(plan, q_rest.to(plan.dtype), path)
                trajectory = torch.where(at_rest[:, None, None], rested, trajectory)
        return PHNNOutput(trajectory=trajectory, a_est=est, a_wavg=a_w, q=q, p=p)

    def extra_repr(self) -> str:
        return (f"S={self.num_steps}, dt={self.dt_s}s, m={self.mass_kg}, window={self.window_frames} frames, "
                f"awavg_mode={self.awavg_mode}, remainder={self.remainder}, learned_H="
                f"{self.hamiltonian_net is not None}, gradient={self.gradient}")


__all__ = ["PortHamiltonianGuidance", "PHNNOutput", "window_mean_accel", "future_accel_target", "plan_accel",
           "longitudinal_speed_history"]
