"""Typed configuration of the PDM-style rule refinement (:mod:`nuplan_pidimt.refine`).

Every number the refiner uses lives here, with its unit in the name or the comment. The defaults are the facts of
PDM-Closed (Dauner et al., CoRL 2023), State Transformer 2's refinement recipe, and the nuPlan devkit v1.2.2: the
two-stage controller (``simulation/controller/tracker/lqr.py``, ``motion_model/kinematic_bicycle.py`` and
``config/simulation/ego_controller/tracker/lqr_tracker.yaml``) and the closed-loop metric YAMLs
(``config/common/simulation_metric/{low,high}_level/*.yaml``).

:func:`RefineConfig.from_dict` (:class:`~nuplan_pidimt.config.SerialisationMixin`) builds the nested dataclasses
from a plain mapping (e.g. ``config/refine/default.yaml``) and names unknown keys; every dataclass validates itself
in ``__post_init__``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Optional, Tuple

from nuplan_pidimt.config import SerialisationMixin

REFINE_MODES = ("refine", "refine_only")
TIE_PREFERENCES = ("learned", "rules")
AGENT_FORECASTS = ("constant_velocity", "lane_following")


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


@dataclass(frozen=True)
class IDMConfig:
    """Intelligent driver model of the longitudinal proposals (PDM-Closed's values)."""

    target_speed_fractions: Tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)  # x lane speed limit
    min_gap_m: float = 1.0  # [m] s0, gap to the leading object at standstill
    headway_s: float = 1.5  # [s] T, desired time headway
    accel_max_mps2: float = 1.5  # [m/s^2] a, maximum acceleration
    decel_max_mps2: float = 3.0  # [m/s^2] b, comfortable deceleration (also the clip of the IDM output)
    exponent: float = 4.0  # delta, acceleration exponent

    def __post_init__(self) -> None:
        _check(len(self.target_speed_fractions) >= 1, "IDMConfig.target_speed_fractions must not be empty")
        _check(all(f > 0 for f in self.target_speed_fractions),
               f"IDMConfig.target_speed_fractions must be > 0, got {self.target_speed_fractions}")
        for name in ("min_gap_m", "headway_s", "accel_max_mps2", "decel_max_mps2", "exponent"):
            _check(getattr(self, name) > 0, f"IDMConfig.{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class TrackerConfig:
    """LQR tracker of the devkit's two-stage controller (``lqr_tracker.yaml``)."""

    q_longitudinal: float = 10.0  # velocity tracking cost gain
    r_longitudinal: float = 1.0  # acceleration tracking cost gain
    q_lateral: Tuple[float, float, float] = (1.0, 10.0, 0.0)  # [lateral_error, heading_error, steering_angle]
    r_lateral: float = 1.0  # steering rate cost gain
    discretization_time_s: float = 0.1  # [s] LQR discretisation
    tracking_horizon: int = 10  # LQR look-ahead steps
    jerk_penalty: float = 1e-4  # velocity profile fit regulariser
    curvature_rate_penalty: float = 1e-2  # curvature profile fit regulariser
    initial_curvature_penalty: float = 1e-10  # devkit's INITIAL_CURVATURE_PENALTY
    stopping_proportional_gain: float = 0.5  # P gain of the stopping controller
    stopping_velocity_mps: float = 0.2  # [m/s] below this (reference and ego) the P controller is used

    def __post_init__(self) -> None:
        _check(len(self.q_lateral) == 3, f"TrackerConfig.q_lateral needs 3 gains, got {self.q_lateral}")
        _check(self.q_longitudinal >= 0 and all(q >= 0 for q in self.q_lateral),
               f"TrackerConfig Q gains must be >= 0, got {self.q_longitudinal}, {self.q_lateral}")
        _check(self.r_longitudinal > 0 and self.r_lateral > 0,
               f"TrackerConfig R gains must be > 0, got {self.r_longitudinal}, {self.r_lateral}")
        _check(self.discretization_time_s > 0, f"TrackerConfig.discretization_time_s must be > 0, "
                                               f"got {self.discretization_time_s}")
        _check(self.tracking_horizon > 1, f"TrackerConfig.tracking_horizon must be > 1, got {self.tracking_horizon}")
        for name in ("jerk_penalty", "curvature_rate_penalty", "initial_curvature_penalty",
                     "stopping_proportional_gain", "stopping_velocity_mps"):
            _check(getattr(self, name) > 0, f"TrackerConfig.{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class MotionModelConfig:
    """Kinematic bicycle model of the devkit's two-stage controller (``KinematicBicycleModel`` defaults)."""

    max_steering_angle_rad: float = math.pi / 3  # [rad]
    accel_time_constant_s: float = 0.2  # [s] first-order lag of the acceleration command
    steering_angle_time_constant_s: float = 0.05  # [s] first-order lag of the steering angle

    def __post_init__(self) -> None:
        _check(0 < self.max_steering_angle_rad < math.pi / 2,
               f"MotionModelConfig.max_steering_angle_rad must be in (0, pi/2), got {self.max_steering_angle_rad}")
        _check(self.accel_time_constant_s >= 0 and self.steering_angle_time_constant_s >= 0,
               "MotionModelConfig time constants must be >= 0")


@dataclass(frozen=True)
class ProposalConfig:
    """Which proposals are built (PDM-Closed / State Transformer 2)."""

    centerline_lateral_offsets_m: Tuple[float, ...] = (0.0,)  # [m] refine mode: centerline only
    refine_only_lateral_offsets_m: Tuple[float, ...] = (-1.0, 0.0, 1.0)  # [m] refine-only (PDM-Closed)
    learned_lateral_offsets_m: Tuple[float, ...] = (-1.0, 0.0, 1.0)  # [m] left is +
    include_raw_learned: bool = True  # the diffusion trajectory itself is a proposal
    path_resolution_m: float = 0.5  # [m] spacing of path stations (IDM occupancy, projections)
    min_learned_path_length_m: float = 2.0  # [m] shorter learned paths are replaced by the ego heading ray

    def __post_init__(self) -> None:
        _check(len(self.centerline_lateral_offsets_m) >= 1 and len(self.refine_only_lateral_offsets_m) >= 1,
               "ProposalConfig centerline offsets must not be empty")
        for name in ("path_resolution_m", "min_learned_path_length_m"):
            _check(getattr(self, name) > 0, f"ProposalConfig.{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class ComfortConfig:
    """Comfort bounds of ``ego_is_comfortable`` (the devkit's low-level metric YAMLs)."""

    min_lon_accel_mps2: float = -4.05  # [m/s^2]
    max_lon_accel_mps2: float = 2.40  # [m/s^2]
    max_abs_lat_accel_mps2: float = 4.89  # [m/s^2]
    max_abs_jerk_mps3: float = 8.37  # [m/s^3] magnitude
    max_abs_lon_jerk_mps3: float = 4.13  # [m/s^3]
    max_abs_yaw_accel_radps2: float = 1.93  # [rad/s^2]
    max_abs_yaw_rate_radps: float = 0.95  # [rad/s]
    accel_window: int = 8  # Savitzky-Golay window of the acceleration smoothing (devkit: 8)
    derivative_window: int = 15  # Savitzky-Golay window of jerk / yaw rate / yaw acceleration (devkit: 15)
    poly_order: int = 2
    yaw_window: int = 5  # window of yaw rate / yaw acceleration (devkit approximate_derivatives default)
    yaw_accel_poly_order: int = 3  # devkit ego_yaw_acceleration: poly_order 3, deriv 2
    # [s] of the driven past (RefineInputs.ego_history) put before every proposal when its comfort is checked, as
    # the devkit checks the whole driven trajectory: a proposal whose acceleration or yaw rate jumps away from what
    # the ego was doing fails comfort at the junction. Bounds are checked from now on only. 0 = PDM-Closed (the
    # proposal alone); also 0 in effect when the inputs carry no history.
    history_s: float = 0.0

    def __post_init__(self) -> None:
        _check(self.history_s >= 0, f"ComfortConfig.history_s must be >= 0, got {self.history_s}")
        _check(self.min_lon_accel_mps2 < 0 < self.max_lon_accel_mps2,
               f"ComfortConfig needs min_lon_accel < 0 < max_lon_accel, got {self.min_lon_accel_mps2}, "
               f"{self.max_lon_accel_mps2}")
        _check(self.poly_order >= 1 and self.accel_window > self.poly_order and
               self.derivative_window > self.poly_order,
               f"ComfortConfig windows must exceed poly_order={self.poly_order}")

    def history_steps(self, dt_s: float) -> int:
        """Rows of driven past (at ``dt_s`` spacing) the comfort check puts before each proposal."""
        return int(round(self.history_s / dt_s))


@dataclass(frozen=True)
class ScoringConfig:
    """Multiplicative gates x weighted metrics (PDM-Closed, plus State Transformer 2's speed-limit gate)."""

    # multiplicative: no at-fault collision
    agent_collision_multiplier: float = 0.0  # vehicles, pedestrians, bicycles
    static_collision_multiplier: float = 0.5  # static objects (devkit: 1 allowed -> 1 - 1/2)
    red_light_collision_multiplier: float = 0.0  # red-light lane connectors on the route
    stopped_speed_threshold_mps: float = 5e-2  # [m/s] ego / track "stopped" for collision classification
    behind_angle_deg: float = 150.0  # agent behind ego if its relative bearing exceeds this
    # multiplicative: drivable area
    drivable_area_tolerance_m: float = 0.3  # [m] corner distance to the drivable area tolerated (devkit)
    # multiplicative: driving direction
    direction_compliance_threshold_m: float = 2.0  # [m] against traffic up to this -> 1
    direction_violation_threshold_m: float = 6.0  # [m] up to this -> 0.5, beyond -> 0
    direction_horizon_s: float = 1.0  # [s] window of the progress sum
    # multiplicative: speed limit (State Transformer 2)
    use_speed_limit: bool = True
    max_overspeed_mps: float = 2.23  # [m/s] devkit max_overspeed_value_threshold
    # weighted
    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    comfort_weight: float = 2.0
    progress_distance_threshold_m: float = 0.1  # [m] below this best progress, progress is not normalised
    ttc_threshold_s: float = 0.95  # [s] devkit least_min_ttc
    ttc_stopped_speed_mps: float = 5e-3  # [m/s] devkit: TTC undefined for a stopped ego
    ttc_step_stride: int = 1  # check ego projections at every stride-th step of 0.1 s up to ttc_threshold_s
    # multiplicative: a learned proposal (raw plan or learned path) whose simulated lateral acceleration |v * yaw
    # rate| exceeds this anywhere in the scored horizon scores 0. The kinematic bicycle has no tyre limit, so a
    # learned path that hooks back (a U-turn of a few metres at speed) is "tracked" in simulation and can win; no
    # car corners like that. None = off (PDM-Closed: every proposal is built along the centerline at IDM speeds).
    learned_max_lat_accel_mps2: Optional[float] = None
    comfort: ComfortConfig = field(default_factory=ComfortConfig)

    def __post_init__(self) -> None:
        for name in ("agent_collision_multiplier", "static_collision_multiplier", "red_light_collision_multiplier"):
            _check(0.0 <= getattr(self, name) <= 1.0, f"ScoringConfig.{name} must be in [0, 1]")
        _check(0 < self.direction_compliance_threshold_m < self.direction_violation_threshold_m,
               "ScoringConfig needs 0 < direction_compliance_threshold_m < direction_violation_threshold_m")
        _check(min(self.progress_weight, self.ttc_weight, self.comfort_weight) >= 0 and
               self.progress_weight + self.ttc_weight + self.comfort_weight > 0,
               "ScoringConfig weights must be >= 0 and not all 0")
        for name in ("direction_horizon_s", "max_overspeed_mps", "ttc_threshold_s"):
            _check(getattr(self, name) > 0, f"ScoringConfig.{name} must be > 0, got {getattr(self, name)}")
        _check(self.ttc_step_stride >= 1, f"ScoringConfig.ttc_step_stride must be >= 1, got {self.ttc_step_stride}")
        _check(self.drivable_area_tolerance_m >= 0, "ScoringConfig.drivable_area_tolerance_m must be >= 0")
        _check(self.learned_max_lat_accel_mps2 is None or
               (math.isfinite(self.learned_max_lat_accel_mps2) and self.learned_max_lat_accel_mps2 > 0),
               f"ScoringConfig.learned_max_lat_accel_mps2 must be None or a finite number > 0, "
               f"got {self.learned_max_lat_accel_mps2}")


@dataclass(frozen=True)
class RefineConfig(SerialisationMixin):
    """The whole refiner. ``mode='refine'`` uses the learned trajectory; ``'refine_only'`` is PDM-Closed-style.

    Agents are forecast at constant velocity (PDM-Closed) unless ``agent_forecast`` says otherwise. In the planner,
    ``mode`` follows the planner's mode (``PiDiMTPlannerConfig.mode``: ``model_refine`` -> ``refine``,
    ``refine_only`` -> ``refine_only``).
    """

    mode: str = "refine"
    dt_s: float = 0.1  # [s] step of proposals, simulation and output
    proposal_horizon_s: float = 4.0  # [s] simulated and scored
    output_horizon_s: float = 8.0  # [s] returned trajectory
    unknown_speed_limit_mps: float = 15.0  # [m/s] lanes without a limit
    emergency_brake_ttc_s: float = 2.0  # [s] brake when the best proposal hits (at fault) within this time
    emergency_decel_mps2: float = 4.0  # [m/s^2] deceleration of the emergency-brake trajectory
    # among proposals of equal score: "learned" = the raw learned plan, then its path, then the centerline (the raw
    # plan "wins" every tie); "rules" = the centerline first, then the learned path, then the raw plan
    tie_preference: str = "learned"
    # proposals within this of the best score count as tied (then tie_preference, then the smallest lateral offset
    # decides): a learned-path offset that buys 0.1 % more progress does not replace the plan it offsets; 0 = exact
    tie_tolerance: float = 0.0
    # how the other agents move over the horizon: "constant_velocity" (PDM-Closed) or "lane_following" (moving
    # vehicles and bicycles keep their speed along their lane and the lanes that continue it; see
    # nuplan_pidimt.refine.observation.forecast)
    agent_forecast: str = "constant_velocity"
    idm: IDMConfig = field(default_factory=IDMConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    motion_model: MotionModelConfig = field(default_factory=MotionModelConfig)
    proposals: ProposalConfig = field(default_factory=ProposalConfig)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)

    def __post_init__(self) -> None:
        _check(self.mode in REFINE_MODES, f"RefineConfig.mode must be one of {REFINE_MODES}, got {self.mode!r}")
        _check(self.tie_preference in TIE_PREFERENCES,
               f"RefineConfig.tie_preference must be one of {TIE_PREFERENCES}, got {self.tie_preference!r}")
        _check(self.agent_forecast in AGENT_FORECASTS,
               f"RefineConfig.agent_forecast must be one of {AGENT_FORECASTS}, got {self.agent_forecast!r}")
        _check(0.0 <= self.tie_tolerance < 1.0,
               f"RefineConfig.tie_tolerance must be in [0, 1), got {self.tie_tolerance}")
        _check(self.dt_s > 0, f"RefineConfig.dt_s must be > 0, got {self.dt_s}")
        _check(abs(self.tracker.discretization_time_s - self.dt_s) < 1e-9,
               f"RefineConfig.dt_s={self.dt_s} must equal tracker.discretization_time_s="
               f"{self.tracker.discretization_time_s} (the batched tracker steps on the proposal grid)")
        _check(self.proposal_horizon_s >= 2 * self.dt_s, f"RefineConfig.proposal_horizon_s too short: "
                                                         f"{self.proposal_horizon_s}")
        _check(self.output_horizon_s >= self.proposal_horizon_s,
               f"RefineConfig.output_horizon_s={self.output_horizon_s} must be >= proposal_horizon_s="
               f"{self.proposal_horizon_s}")
        for name in ("proposal_horizon_s", "output_horizon_s"):
            steps = getattr(self, name) / self.dt_s
            _check(abs(steps - round(steps)) < 1e-6, f"RefineConfig.{name}={getattr(self, name)} must be a "
                                                     f"multiple of dt_s={self.dt_s}")
        for name in ("unknown_speed_limit_mps", "emergency_brake_ttc_s", "emergency_decel_mps2"):
            _check(getattr(self, name) > 0, f"RefineConfig.{name} must be > 0, got {getattr(self, name)}")

    @property
    def proposal_steps(self) -> int:
        """Simulated steps after the current state (40 for 4 s at 0.1 s)."""
        return int(round(self.proposal_horizon_s / self.dt_s))

    @property
    def output_steps(self) -> int:
        """Output steps after the current state (80 for 8 s at 0.1 s)."""
        return int(round(self.output_horizon_s / self.dt_s))


def load_refine_config(path: str) -> RefineConfig:
    """Read a YAML file (e.g. ``config/refine/default.yaml``) into a :class:`RefineConfig`.

    A top-level ``refine:`` key is unwrapped if present.
    """
    import yaml

    with open(path, "r", encoding="utf-8") as f:
        data = yaml.safe_load(f) or {}
    if isinstance(data, Mapping) and set(data) == {"refine"}:
        data = data["refine"]
    return RefineConfig.from_dict(data)
