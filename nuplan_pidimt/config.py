"""Typed configuration for Pi-DiMT: features, network, diffusion, sampler and physics guidance.

Every hyper-parameter of the project lives in one of these dataclasses; hydra only instantiates them.
Each dataclass validates itself in ``__post_init__`` and names the bad value in its error.

Glossary (paper symbol -> field):
    V  -> FeatureConfig.past_frames          (history length, current frame included)
    K  -> FeatureConfig.num_neighbors        (neighbour agents in the scene encoder)
    d  -> ModelConfig.d_model                (hidden width, 192 in the paper)
    H  -> ModelConfig.num_heads              (attention heads, 6 in the paper)
    S  -> PHNNConfig.num_steps               (symplectic-style guidance updates, Eq. 6)
    alpha -> DiffusionConfig.ego_loss_weight (loss = neighbours + alpha * ego)

Presets: ``base`` is the paper's network; ``small`` trains on a 2-core CPU; the ablation presets are the rows of
Tables 2 and 3 of the paper. See :func:`get_preset` and :data:`PRESETS`.

Config classes with a dict form (:class:`ModelConfig`, the refinement's and the training's) share
:class:`SerialisationMixin`.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Tuple, Type, TypeVar

# Sub-path kinds a DiMT block can contain, in the order given by ModelConfig.block_order.
SUBPATH_KINDS = ("mamba", "self_attn", "gated_mlp", "cross_attn", "moe", "mlp")
FRAMES = ("ego", "route")  # FeatureConfig.frame
# Std multiplier of the initial latent's future frames with which plans are sampled by default: the planner's
# PiDiMTPlannerConfig.temperature and training-time validation (TrainConfig.val_temperature). 0: deterministic
# plans, the better closed loop with the shipped checkpoints (docs/results.md); Diffusion Planner samples at 0.5.
DEFAULT_TEMPERATURE = 0.0

_C = TypeVar("_C", bound="SerialisationMixin")


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def check_number(owner: str, name: str, value: Any, low: Optional[float] = None, high: Optional[float] = None, *,
                 low_open: bool = False, high_open: bool = False, integer: bool = False,
                 optional: bool = False) -> None:
    """``owner.name`` must be a real number in ``[low, high]`` (``(`` / ``)`` where ``low_open`` / ``high_open``;
    either end may be None), else a ValueError naming the field, the range and the value.

    Never a bool, a string, NaN or +-inf (``x < 0``-style checks are false for NaN); an integer (``int`` or a
    numpy integer, not ``1.5`` nor ``2.0``) when ``integer``; None is allowed when ``optional``.
    """
    if value is None and optional:
        return
    if integer:
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    else:
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        parts = []
        if low is not None:
            parts.append(f"{'>' if low_open else '>='} {low:g}")
        if high is not None:
            parts.append(f"{'<' if high_open else '<='} {high:g}")
        kind = "an integer" if integer else "a finite number"
        rng = (" " + " and ".join(parts)) if parts else ""
        raise ValueError(f"{owner}.{name} must be {kind}{rng}{' or None' if optional else ''}, got {value!r}")


def check_bool(owner: str, name: str, value: Any, optional: bool = False) -> None:
    """``owner.name`` must be ``True`` or ``False`` (or None when ``optional``): ``"yes"``, ``1`` are refused."""
    if not (isinstance(value, bool) or (optional and value is None)):
        raise ValueError(f"{owner}.{name} must be true or false{' or None' if optional else ''}, got {value!r}")


class SerialisationMixin:
    """``to_dict`` / ``from_dict`` of a (nested) config dataclass: plain dicts and lists in (YAML, JSON, a
    checkpoint, hydra) and out. A class whose mapping needs more than field-by-field conversion (hydra's ``null``
    for a section, say) overrides :meth:`from_dict` and calls this one."""

    def to_dict(self) -> Dict[str, Any]:
        """Plain nested dict (JSON/YAML-safe: tuples become lists); inverse of :meth:`from_dict`."""
        return to_plain(self)

    @classmethod
    def from_dict(cls: Type[_C], d: Mapping[str, Any]) -> _C:
        """Build from a nested mapping (:func:`dataclass_from_dict`); unknown keys raise a ValueError naming them."""
        return dataclass_from_dict(cls, d)


@dataclass(frozen=True)
class FeatureConfig:
    """What the feature builder produces and the model consumes. Shared by training cache and simulation.

    All counts are maxima: fewer real elements are padded and masked (see :mod:`nuplan_pidimt.schema`).
    """

    past_frames: int = 21  # V: frames of history incl. the current one
    past_dt_s: float = 0.1  # [s] spacing of history frames
    future_steps: int = 80  # T: future poses predicted
    future_dt_s: float = 0.1  # [s] spacing of future poses
    num_neighbors: int = 32  # K: neighbour agents given to the encoder (nearest first)
    num_predicted_neighbors: int = 10  # neighbours diffused jointly with the ego (the K nearest first)
    max_vulnerable_agents: int = 10  # pedestrians + bicycles among the K unless slots remain free
    num_static_objects: int = 5
    num_lanes: int = 70  # lanes + lane connectors, nearest first
    lane_points: int = 20  # points per lane polyline after arc-length resampling
    num_route_lanes: int = 25
    agent_radius_m: float = 100.0  # [m] neighbours beyond this are dropped
    map_radius_m: float = 100.0  # [m] lanes queried within this radius of the ego
    unknown_speed_limit_mps: float = 15.0  # [m/s] used by rule components when a lane has no limit
    # Lanes longer than this are split into pieces of equal length (each its own lane slot) before resampling to
    # lane_points, so a 300 m curved lane keeps its shape; None = one slot per lane, whatever its length (paper).
    lane_segment_m: Optional[float] = None
    # Frame of every position: "ego" (the current rear axle, the paper's) or "route" (s along the route's
    # reference line from the ego's projection, d to its left; nuplan_pidimt.features.route_frame).
    frame: str = "ego"
    route_back_m: float = 60.0  # [m] reference line behind the ego (frame = "route")
    route_forward_m: float = 300.0  # [m] reference line ahead of the ego (frame = "route")
    route_step_m: float = 1.0  # [m] station spacing of the reference line (frame = "route")

    def __post_init__(self) -> None:
        for name in ("past_frames", "future_steps", "num_neighbors", "num_static_objects", "num_lanes",
                     "lane_points", "num_route_lanes"):
            _check(getattr(self, name) >= 1, f"FeatureConfig.{name} must be >= 1, got {getattr(self, name)}")
        _check(self.past_frames >= 6, f"FeatureConfig.past_frames must cover >= 0.5 s for PHNN's a_wavg, "
                                      f"got {self.past_frames}")
        _check(0 <= self.num_predicted_neighbors <= self.num_neighbors,
               f"FeatureConfig.num_predicted_neighbors={self.num_predicted_neighbors} must be in "
               f"[0, num_neighbors={self.num_neighbors}]")
        _check(self.lane_points >= 2, f"FeatureConfig.lane_points must be >= 2, got {self.lane_points}")
        for name in ("past_dt_s", "future_dt_s", "agent_radius_m", "map_radius_m", "route_back_m",
                     "route_forward_m", "route_step_m"):
            v = getattr(self, name)
            _check(math.isfinite(v) and v > 0, f"FeatureConfig.{name} must be a finite number > 0, got {v}")
        _check(self.lane_segment_m is None or (math.isfinite(self.lane_segment_m) and self.lane_segment_m > 0),
               f"FeatureConfig.lane_segment_m must be None or a finite number > 0, got {self.lane_segment_m}")
        _check(self.frame in FRAMES, f"FeatureConfig.frame must be one of {FRAMES}, got {self.frame!r}")

    @property
    def num_agents(self) -> int:
        """Agents in the encoder: ego + K neighbours."""
        return 1 + self.num_neighbors

    @property
    def num_decoded_agents(self) -> int:
        """Tokens of the diffusion decoder: ego + predicted neighbours."""
        return 1 + self.num_predicted_neighbors

    @property
    def history_s(self) -> float:
        return (self.past_frames - 1) * self.past_dt_s

    @property
    def horizon_s(self) -> float:
        return self.future_steps * self.future_dt_s


@dataclass(frozen=True)
class MambaConfig:
    """Selective state-space block, parameter names as ``mamba_ssm.Mamba``."""

    d_state: int = 16
    d_conv: int = 4
    expand: int = 2
    dt_rank: int = 0  # 0 -> "auto" = ceil(d_model / 16), as mamba_ssm
    scan_backend: str = "auto"  # auto | sequential | cuda

    def __post_init__(self) -> None:
        for name in ("d_state", "d_conv", "expand"):
            check_number("MambaConfig", name, getattr(self, name), 1, integer=True)
        check_number("MambaConfig", "dt_rank", self.dt_rank, 0, integer=True)
        _check(self.scan_backend in ("auto", "sequential", "cuda"),
               f"MambaConfig.scan_backend must be auto|sequential|cuda, got {self.scan_backend!r}")


@dataclass(frozen=True)
class MoEConfig:
    """Hybrid mixture of experts: top-k routed shallow experts + always-on deep experts (averaged)."""

    num_shallow_experts: int = 4
    num_deep_experts: int = 1
    top_k: int = 2
    shallow_hidden_ratio: float = 1.0  # hidden width / d_model of a shallow (1 hidden layer) expert: "shallow" and
    # narrow; 2.0 costs base 3-5 ms more per 10-step planning call on a 2-core CPU (measured: 80.2-82.4 vs 77.0 ms)
    deep_hidden_ratio: float = 2.0  # hidden width / d_model of each layer of a deep expert
    deep_layers: int = 2  # hidden layers of a deep expert
    gate_noise_std: float = 1.0  # std of Gaussian noise on gate logits at training progress 0; 0 at the end
    dispatch: str = "auto"  # auto (index on CPU, dense on GPU) | index | dense

    def __post_init__(self) -> None:
        check_number("MoEConfig", "num_shallow_experts", self.num_shallow_experts, 1, integer=True)
        check_number("MoEConfig", "num_deep_experts", self.num_deep_experts, 0, integer=True)
        check_number("MoEConfig", "top_k", self.top_k, integer=True)
        _check(1 <= self.top_k <= self.num_shallow_experts,
               f"MoEConfig.top_k={self.top_k} must be in [1, num_shallow_experts={self.num_shallow_experts}]")
        check_number("MoEConfig", "deep_layers", self.deep_layers, 1, integer=True)
        for name in ("shallow_hidden_ratio", "deep_hidden_ratio"):
            check_number("MoEConfig", name, getattr(self, name), 0, low_open=True)
        check_number("MoEConfig", "gate_noise_std", self.gate_noise_std, 0)
        _check(self.dispatch in ("auto", "index", "dense"),
               f"MoEConfig.dispatch must be auto|index|dense, got {self.dispatch!r}")


@dataclass(frozen=True)
class DiffusionConfig:
    """Continuous-time VP-SDE, beta(t) = beta_min + t * (beta_max - beta_min), t in [t_min, 1]."""

    beta_min: float = 0.1
    beta_max: float = 20.0
    t_min: float = 1e-3
    objective: str = "x0"  # x0 | eps (scaled noise)
    t_schedule: str = "uniform"  # uniform | logit_normal
    ego_loss_weight: float = 1.0  # alpha in loss = neighbours + alpha * ego

    def __post_init__(self) -> None:
        check_number("DiffusionConfig", "beta_min", self.beta_min, 0, low_open=True)
        check_number("DiffusionConfig", "beta_max", self.beta_max, 0, low_open=True)
        _check(0 < self.beta_min < self.beta_max, f"DiffusionConfig needs 0 < beta_min < beta_max, "
                                                  f"got {self.beta_min}, {self.beta_max}")
        check_number("DiffusionConfig", "t_min", self.t_min, 0, 1, low_open=True, high_open=True)
        _check(self.objective in ("x0", "eps"), f"DiffusionConfig.objective must be x0|eps, got {self.objective!r}")
        _check(self.t_schedule in ("uniform", "logit_normal"),
               f"DiffusionConfig.t_schedule must be uniform|logit_normal, got {self.t_schedule!r}")
        check_number("DiffusionConfig", "ego_loss_weight", self.ego_loss_weight, 0)


@dataclass(frozen=True)
class SamplerConfig:
    """DPM-Solver++ defaults; ``steps`` and ``temperature`` are also call arguments of the sampler.

    ``temperature`` is the model's own default, used only where :func:`nuplan_pidimt.inference.sample_plans` gets
    none (``pidimt bench``, ``training.evaluate`` without ``--temperature``); checkpoints store it. The planner
    and training-time validation sample at :data:`DEFAULT_TEMPERATURE` unless told otherwise.
    """

    steps: int = 10
    order: int = 2
    temperature: float = 0.5  # std multiplier of the initial latent over future frames (Diffusion Planner's)
    spacing: str = "logSNR"  # logSNR | time_uniform

    def __post_init__(self) -> None:
        check_number("SamplerConfig", "steps", self.steps, 1, integer=True)
        _check(not isinstance(self.order, bool) and self.order in (1, 2, 3),
               f"SamplerConfig.order must be 1, 2 or 3, got {self.order!r}")
        check_number("SamplerConfig", "temperature", self.temperature, 0)
        _check(self.spacing in ("logSNR", "time_uniform"),
               f"SamplerConfig.spacing must be logSNR|time_uniform, got {self.spacing!r}")


@dataclass(frozen=True)
class CollisionGuidanceConfig:
    """Collision-avoidance constraint on the sampled ego plan (:mod:`nuplan_pidimt.postprocess.collision`).

    A run-time sampler option, not part of the network: the checkpoint does not carry it. The defaults are the
    values measured best on the synthetic val split (README "Results"); ``planner=pidimt`` turns it on. Every
    obstacle is a row of circles (the ego box and each agent / static box), and a plan frame in conflict with an
    obstacle ahead of it is delayed along the plan's own path by the exact distance that clears it; the delays are
    spread back to the current time as a constant-deceleration profile and carried forward, so the path is kept and
    only the timing changes (never faster than the network's plan, never backwards).
    """

    enabled: bool = False
    margin_m: float = 1.0  # [m] longitudinal clearance added to the sum of the two circles' radii
    headway_s: float = 0.0  # [s] plus this time at the ego's current speed (IDM's v * T term)
    horizon_s: float = 5.0  # [s] plan frames up to this time are checked
    in_solver: bool = True  # apply to every data prediction of the solver (the network denoises the delayed plan)
    after_phnn: bool = True  # apply once more to the final plan (PHNN re-times the first S frames)
    iterations: int = 2  # projection passes per application (a delay on a curve moves the circles)
    standstill_m: float = 0.5  # [m] a re-timed plan moving less than this in total stops exactly at its pose
    delay_exponent: float = 2.0  # delay D at t_j is spread as D (t / t_j)^p: 2 constant deceleration, 3 constant jerk
    max_accel_mps2: Optional[float] = 2.0  # [m/s^2] cap arc length at v0 t + a t^2 / 2 (None: no cap)
    circles_per_box: int = 3  # circles along each box's length
    ego_rear_axle_to_center_m: float = 1.461  # [m] plan poses are the rear axle; nuPlan's Pacifica
    constant_velocity_others: bool = True  # agents beyond the decoded ones move at their current velocity
    constant_velocity_decoded: bool = True  # the decoded neighbours also get a constant-velocity copy
    static_objects: bool = True  # static objects are obstacles too
    # obstacles left alone as behind the ego: "centre" (their centre behind the ego's centre now) or "rear"
    # (entirely behind the ego's rear now: vehicles alongside count and can be yielded to when they cut in)
    skip_behind: str = "centre"

    def __post_init__(self) -> None:
        own = "CollisionGuidanceConfig"
        for name in ("enabled", "in_solver", "after_phnn", "constant_velocity_others", "constant_velocity_decoded",
                     "static_objects"):
            check_bool(own, name, getattr(self, name))
        for name in ("margin_m", "headway_s", "standstill_m", "ego_rear_axle_to_center_m"):
            check_number(own, name, getattr(self, name), 0)
        _check(self.skip_behind in ("centre", "rear"),
               f"CollisionGuidanceConfig.skip_behind must be centre|rear, got {self.skip_behind!r}")
        check_number(own, "horizon_s", self.horizon_s, 0, low_open=True)
        check_number(own, "max_accel_mps2", self.max_accel_mps2, 0, low_open=True, optional=True)
        check_number(own, "delay_exponent", self.delay_exponent, 1)
        check_number(own, "iterations", self.iterations, 1, integer=True)
        check_number(own, "circles_per_box", self.circles_per_box, 1, integer=True)


@dataclass(frozen=True)
class SpeedSmoothingConfig:
    """Jerk-penalised re-timing of the final ego plan from the current speed and acceleration
    (:mod:`nuplan_pidimt.postprocess.speed_profile`).

    A run-time sampler option like :class:`CollisionGuidanceConfig` (the checkpoint does not carry it); the
    defaults are the values measured best on the synthetic val split (README "Results"). The path is
    kept; the plan's arc length over time is replaced by the closest profile that starts at the ego's current speed
    and acceleration, with a jerk penalty that is heavier during the first ``onset_s``: braking onsets are eased
    (the plan is never slower than the network's). It runs after the PHNN; with the collision constraint on, the
    eased plan is used only where the constraint's final pass, with ``accept_headway_s`` more headway, finds
    nothing in its way, and the un-eased plan's constrained version otherwise.
    """

    enabled: bool = False
    onset_s: float = 1.0  # [s] jerk intervals starting before this time get onset_jerk_weight
    onset_jerk_weight: float = 30.0  # [s^6] weight of jerk^2 [(m/s^3)^2] against position error^2 [m^2], onset
    jerk_weight: float = 10.0  # [s^6] the same weight after onset_s
    onset_max_jerk_mps3: Optional[float] = None  # [m/s^3] hard bound on |jerk| before onset_s (None: none)
    bound_iterations: int = 4  # active-set passes pinning frames outside the arc-length bounds (and steep jerks)
    standstill_m: float = 0.5  # [m] plans moving less than this in total are left as they are (exact stops)
    never_slower: bool = True  # never behind the plan's own arc length: eases braking onsets, never slows starts
    # with the collision constraint on, the eased plan is kept only where the constraint's final pass, with this
    # much more time headway [s] at the current speed, finds nothing in its way (else the un-eased plan is used)
    accept_headway_s: float = 1.0

    def __post_init__(self) -> None:
        own = "SpeedSmoothingConfig"
        check_bool(own, "enabled", self.enabled)
        check_bool(own, "never_slower", self.never_slower)
        for name in ("onset_s", "standstill_m", "accept_headway_s"):
            check_number(own, name, getattr(self, name), 0)
        for name in ("onset_jerk_weight", "jerk_weight"):
            check_number(own, name, getattr(self, name), 0, low_open=True)
        check_number(own, "onset_max_jerk_mps3", self.onset_max_jerk_mps3, 0, low_open=True, optional=True)
        check_number(own, "bound_iterations", self.bound_iterations, 1, integer=True)


@dataclass(frozen=True)
class CarriagewayConfig:
    """Lateral projection of the final ego plan onto the route's carriageway
    (:mod:`nuplan_pidimt.postprocess.carriageway`).

    A run-time option like :class:`SpeedSmoothingConfig`: at every station of the plan the rear axle is kept
    between the outermost right and left boundaries of the route's lanes there, half the ego's width plus
    ``edge_margin_m`` inside them. A plan inside those bounds is returned unchanged (lane changes across the route's
    lanes included); an ego that is already beyond a bound is brought back over ``reentry_m`` (or ``reentry_s`` at
    its speed, whichever is longer); an ego more than ``max_excess_m`` beyond them (off the route: a car park, a
    pick-up bay) is left alone.
    """

    enabled: bool = False
    edge_margin_m: float = 0.1  # [m] kept between the ego's side and the outermost route-lane boundary
    reentry_m: float = 20.0  # [m] shortest distance over which an ego beyond a bound is brought back inside
    reentry_s: float = 3.0  # [s] ... or this long at its current speed, whichever is longer
    max_excess_m: float = 2.0  # [m] an ego farther than this beyond the bounds is not on the route: no projection
    station_step_m: float = 1.0  # [m] spacing of the stations at which the bounds are evaluated

    def __post_init__(self) -> None:
        own = "CarriagewayConfig"
        check_bool(own, "enabled", self.enabled)
        for name in ("edge_margin_m", "reentry_m", "reentry_s", "max_excess_m"):
            check_number(own, name, getattr(self, name), 0)
        check_number(own, "station_step_m", self.station_step_m, 0, low_open=True)


@dataclass(frozen=True)
class PHNNConfig:
    """Port-Hamiltonian guidance (paper Sec. IV-B, Eqs. 2-6)."""

    enabled: bool = True
    mass_kg: float = 1.0  # m in H = p^2 / 2m; a_est -> Q_nc = m * a_est (the scale cancels for H = p^2/2m)
    num_steps: int = 10  # S symplectic-style updates = length of the refined (anchored) forecast segment
    step_dt_s: float = 0.1  # [s] Delta t of Eq. 6
    awavg_window_s: float = 0.5  # [s] window of a_wavg (Eq. 4)
    hidden_dim: int = 128
    learned_hamiltonian: bool = False  # replace H = p^2/2m by a learned H_theta(q, p) (gradients by autograd)
    accel_loss_weight: float = 1.0  # weight of the a_est loss against the future ground-truth acceleration
    recon_loss_weight: float = 1.0  # weight of the refined segment's reconstruction loss
    # Let the PHNN losses' gradients reach the backbone through the plan's path (the positions the refined arc
    # lengths are placed on). Off by default: with it on, the reconstruction term rewards a straight first path
    # segment and the backbone learned to put its first future frame near the 1 s position (measured: ego error
    # at 0.1 s 5.2 m against 0.6 m at 0.2 s, and plans that fold back where the PHNN walks past that frame; see
    # checkpoints/README.md). Off, the PHNN terms train the acceleration estimate and, through the scene
    # embedding, the encoder; the backbone's path is trained by the diffusion loss alone.
    path_gradient: bool = False
    # Kinematic projection of the path the refined frames are placed on [m]: a car leaves its current pose
    # tangent to its heading and turns no tighter than this radius R, so on the path's initial part (the frames
    # before the first one at x >= R, ego frame) x is made non-decreasing and |y| is clamped to the circle bound
    # R - sqrt(R^2 - x^2). None: the backbone's path as it is (its first frames carry its position noise).
    path_min_turn_radius_m: Optional[float] = None
    # Frames after the refined segment: "translate" (rigid shift by the position offset at S), "shift" (slide
    # along the plan's own path by the arc-length offset) or "keep" (unchanged; may jump at S). "translate" is
    # the default because "shift" follows the arc length of a noisy early plan and moved 56 % of the shipped
    # model's validation plans backwards (ego ADE 8.8 m vs 3.5 m with "translate"; see checkpoints/README.md).
    remainder: str = "translate"

    def __post_init__(self) -> None:
        for name in ("enabled", "learned_hamiltonian", "path_gradient"):
            check_bool("PHNNConfig", name, getattr(self, name))
        for name in ("mass_kg", "step_dt_s", "awavg_window_s"):
            check_number("PHNNConfig", name, getattr(self, name), 0, low_open=True)
        for name in ("num_steps", "hidden_dim"):
            check_number("PHNNConfig", name, getattr(self, name), 1, integer=True)
        for name in ("accel_loss_weight", "recon_loss_weight"):
            check_number("PHNNConfig", name, getattr(self, name), 0)
        check_number("PHNNConfig", "path_min_turn_radius_m", self.path_min_turn_radius_m, 0, low_open=True,
                     optional=True)
        _check(self.remainder in ("translate", "shift", "keep"),
               f"PHNNConfig.remainder must be translate|shift|keep, got {self.remainder!r}")


@dataclass(frozen=True)
class ModelConfig(SerialisationMixin):
    """The whole Pi-DiMT network. ``block_order`` lists the sub-paths of every DiMT block, in order."""

    features: FeatureConfig = field(default_factory=FeatureConfig)
    d_model: int = 192  # d
    num_heads: int = 6  # H
    encoder_depth: int = 3  # fusion encoder self-attention blocks
    mixer_depth: int = 3  # Mixer blocks in each modality encoder
    decoder_depth: int = 3  # DiMT blocks
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    block_order: Tuple[str, ...] = ("mamba", "self_attn", "gated_mlp", "cross_attn", "moe")
    residual_scale_depth: bool = False  # scale deeper blocks' residual branches by 1/sqrt(layer index + 1)
    # Training only: probability per sample that the scene encoder sees the ego without its kinematic state
    # (past frames, current velocity, ego_current dynamics), PlanTF's "state dropout" against the copycat
    # shortcut of imitation planners. Evaluation and the planner always see the full state; PHNN always reads
    # the true history (its a_wavg and initial momentum are physics, not a learned shortcut).
    ego_state_dropout: float = 0.0
    # False: the scene encoder never sees the ego's kinematic state (its past frames, current velocity and the
    # ego_current dynamics), in training and in planning, as Diffusion Planner's network (which reads the ego's
    # current pose only): the plan's speed must come from the scene, not from extrapolating the ego's own motion.
    # The decoder's current-state frame (the pose) and PHNN's physics (the true history) are unchanged.
    ego_kinematics: bool = True
    # Add the lead conditioning (nuplan_pidimt.model.lead: the nearest object in the ego's corridor ahead, now
    # and in 1 and 2 s at constant velocity) to the condition y. Off in the paper's presets.
    lead_conditioning: bool = False
    mamba: MambaConfig = field(default_factory=MambaConfig)
    moe: MoEConfig = field(default_factory=MoEConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    phnn: PHNNConfig = field(default_factory=PHNNConfig)

    def __post_init__(self) -> None:
        check_number("ModelConfig", "d_model", self.d_model, 8, integer=True)
        check_number("ModelConfig", "num_heads", self.num_heads, 1, integer=True)
        _check(self.d_model % self.num_heads == 0,
               f"ModelConfig.d_model={self.d_model} must be divisible by num_heads={self.num_heads}")
        for name in ("encoder_depth", "mixer_depth", "decoder_depth"):
            check_number("ModelConfig", name, getattr(self, name), 1, integer=True)
        check_number("ModelConfig", "mlp_ratio", self.mlp_ratio, 0, low_open=True)
        check_number("ModelConfig", "dropout", self.dropout, 0, 1, high_open=True)
        check_bool("ModelConfig", "residual_scale_depth", self.residual_scale_depth)
        _check(len(self.block_order) >= 1, "ModelConfig.block_order must not be empty")
        bad = [k for k in self.block_order if k not in SUBPATH_KINDS]
        _check(not bad, f"ModelConfig.block_order has unknown sub-path(s) {bad}; known: {SUBPATH_KINDS}")
        _check("cross_attn" in self.block_order, "ModelConfig.block_order must contain 'cross_attn' "
                                                 "(the decoder's only view of the scene)")
        check_number("ModelConfig", "ego_state_dropout", self.ego_state_dropout, 0, 1)
        check_bool("ModelConfig", "lead_conditioning", self.lead_conditioning)
        check_bool("ModelConfig", "ego_kinematics", self.ego_kinematics)

    @property
    def uses_mamba(self) -> bool:
        return "mamba" in self.block_order

    @property
    def uses_moe(self) -> bool:
        return "moe" in self.block_order


def to_plain(value: Any) -> Any:
    """Nested dataclasses / dicts / tuples -> plain dicts and lists (JSON- and YAML-safe)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    if isinstance(value, dict):
        return {k: to_plain(v) for k, v in value.items()}
    if isinstance(value, (tuple, list)):
        return [to_plain(v) for v in value]
    return value


def dataclass_from_dict(cls: Any, d: Any) -> Any:
    """Build the (nested) config dataclass ``cls`` from a plain mapping, e.g. read from YAML or a checkpoint.

    Fields typed as a dataclass are built recursively (an instance is kept as it is); lists become tuples where
    the field is typed ``Tuple``. Unknown keys raise a ValueError naming them and the known ones; each dataclass
    then validates its values in ``__post_init__``.
    """
    if isinstance(d, cls):
        return d
    if not isinstance(d, Mapping):
        raise ValueError(f"{cls.__name__} expects a mapping, got {type(d).__name__}")
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown key(s) {unknown}; known: {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    kwargs: Dict[str, Any] = {}
    for key, value in d.items():
        hint = hints[key]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            kwargs[key] = dataclass_from_dict(hint, value)
        elif typing.get_origin(hint) is tuple and isinstance(value, list):
            kwargs[key] = tuple(value)
        else:
            kwargs[key] = value
    return cls(**kwargs)


def _replace(cfg: ModelConfig, **changes: Any) -> ModelConfig:
    return dataclasses.replace(cfg, **changes)


_BASE = ModelConfig()
_SMALL = ModelConfig(
    d_model=64,
    num_heads=4,
    encoder_depth=2,
    mixer_depth=2,
    decoder_depth=2,
    mlp_ratio=2.0,
    moe=MoEConfig(num_shallow_experts=4, num_deep_experts=1, top_k=2, shallow_hidden_ratio=2.0,
                  deep_hidden_ratio=2.0, deep_layers=2),
    phnn=PHNNConfig(hidden_dim=64),
)

# The route-frame feature layout (FeatureConfig.frame, lane_segment_m): the scene and the plan in the curvilinear
# frame of the route's reference line, long lanes cut into 30 m pieces. Same parameters as the ego-frame preset.
ROUTE_FEATURES = FeatureConfig(frame="route", lane_segment_m=30.0)

_NO_PHNN = dataclasses.replace(_BASE.phnn, enabled=False)

# Table 2 / Table 3 rows of the paper as block orders (all on the base network); each network has one name.
PRESETS: Dict[str, ModelConfig] = {
    "base": _BASE,
    "small": _SMALL,
    "base_route": _replace(_BASE, features=ROUTE_FEATURES),
    "small_route": _replace(_SMALL, features=ROUTE_FEATURES),
    # Table 2 (ablation study): DiT, + MoE, Mamba first + MoE (DiMT); `base` = + PHNN (Pi-DiMT). dit_moe and
    # dimt_moe are also Table 3's SA-CA-MoE and Mamba-SA-CA-MoE orders, dimt_moe is also `base` without PHNN.
    "dit": _replace(_BASE, block_order=("self_attn", "gated_mlp", "cross_attn", "mlp"), phnn=_NO_PHNN),
    "dit_moe": _replace(_BASE, block_order=("self_attn", "gated_mlp", "cross_attn", "moe"), phnn=_NO_PHNN),
    "dimt_moe": _replace(_BASE, phnn=_NO_PHNN),
    # Table 3 (block orders, PHNN off as in the table), the orders not named above
    "order_sa_mamba_ca_moe": _replace(_BASE, block_order=("self_attn", "mamba", "gated_mlp", "cross_attn", "moe"),
                                      phnn=_NO_PHNN),
    "order_sa_ca_mamba_moe": _replace(_BASE, block_order=("self_attn", "gated_mlp", "cross_attn", "mamba", "moe"),
                                      phnn=_NO_PHNN),
    # single switches (PHNN off: dimt_moe)
    "no_moe": _replace(_BASE, block_order=("mamba", "self_attn", "gated_mlp", "cross_attn", "mlp")),
    "no_mamba": _replace(_BASE, block_order=("self_attn", "gated_mlp", "cross_attn", "moe")),
}


def get_preset(name: str, **overrides: Any) -> ModelConfig:
    """Return a named preset, optionally with top-level fields replaced.

    :raises ValueError: naming the unknown preset and the known ones.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown model preset {name!r}; known presets: {sorted(PRESETS)}")
    cfg = PRESETS[name]
    return dataclasses.replace(cfg, **overrides) if overrides else cfg
