"""``PiDiMTPlanner``: the nuPlan planner. Glue only - features, sampling and trajectory maths live elsewhere.

Per step (:meth:`PiDiMTPlanner.compute_planner_trajectory`), as numbered steps:

1. on the first step, correct the route against the current ego state (:func:`corrected_route`);
2. extract a :class:`~nuplan_pidimt.features.raw.RawScene` and build the features (the same function as the
   training cache, :func:`~nuplan_pidimt.features.builder.build_features`);
3. sample a plan (:func:`nuplan_pidimt.inference.sample_plans`: DPM-Solver++, temperature, PHNN), seeded from
   ``seed + iteration`` so a run is deterministic;
4. refine it where the mode says so (:class:`PlannerMode`; PDM-style, :mod:`nuplan_pidimt.refine` via
   :mod:`nuplan_pidimt.nuplan.refine_adapter`);
5. convert to global ``EgoState`` s with velocities / accelerations from the poses
   (:func:`~nuplan_pidimt.features.trajectory.plan_dynamics`), first state = the current ego state.

It never kills a simulation: any failure (no lanes in range, empty route, non-finite output, an exception) gives
a stopping trajectory along the current lane (:func:`~nuplan_pidimt.features.trajectory.fallback_plan`), logged
once per reason and counted in the planner report (``fallback_flags`` per step). An ego state it cannot use (a
non-finite position or heading) gives a standstill at the last finite ego pose of the history, counted as
``non-finite ego state``; with no finite pose at all it raises a :class:`PlannerFallback` saying so.

Set-up problems are not fallbacks: a bad setting fails the constructor, and :func:`check_planner_setup` (run by
``nuplan run_simulation`` before any simulation starts) checks the device and loads the checkpoint.
"""
from __future__ import annotations

import enum
import logging
import math
import re
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Dict, List, Mapping, Optional, Set, Tuple, Type

import numpy as np
import torch

from nuplan.common.actor_state.ego_state import EgoState
from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks, Observation
from nuplan.planning.simulation.planner.abstract_planner import AbstractPlanner, PlannerInitialization, \
    PlannerInput
from nuplan.planning.simulation.planner.planner_report import PlannerReport
from nuplan.planning.simulation.trajectory.abstract_trajectory import AbstractTrajectory
from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory

from nuplan_pidimt.checkpoint import resolve_checkpoint_path
from nuplan_pidimt.config import DEFAULT_TEMPERATURE, CarriagewayConfig, CollisionGuidanceConfig, FeatureConfig, \
    SpeedSmoothingConfig, check_bool, check_number
from nuplan_pidimt.features.builder import build_features, collate, lanes_in_range, nearest_lane, scene_frame
from nuplan_pidimt.features.raw import RawScene
from nuplan_pidimt.features.route import RouteCorrectionConfig
from nuplan_pidimt.features.trajectory import fallback_plan, plan_dynamics, steering_angles
from nuplan_pidimt.nuplan.debug_record import PlanDebugRecorder
from nuplan_pidimt.nuplan.feature_builder import corrected_route, raw_scene_from_simulation
from nuplan_pidimt.nuplan.map_reader import MapReader
from nuplan_pidimt.physics.phnn import REST_SPEED_MPS

if TYPE_CHECKING:  # pragma: no cover - imported where a planner refines (see _refine_config)
    from nuplan_pidimt.nuplan.refine_adapter import RefineAdapterConfig
    from nuplan_pidimt.refine.config import RefineConfig

logger = logging.getLogger(__name__)

DEVICE_PATTERN = re.compile(r"auto|cpu|cuda|cuda:[0-9]+")
NON_FINITE_EGO = "non-finite ego state"  # fallback reason of an ego pose with NaN / inf


class PlannerFallback(Exception):
    """A step cannot be planned by the model; the message is the (short, stable) reason."""


class PlannerMode(str, enum.Enum):
    """What plans: the network, the network refined by the PDM-style rules, or the rules alone.

    The one switch of the refinement: ``model_refine`` runs :class:`~nuplan_pidimt.refine.config.RefineConfig`
    ``mode='refine'`` (the network's plan among the rule proposals), ``refine_only`` runs ``mode='refine_only'``
    (PDM-Closed-style proposals, no network).
    """

    MODEL = "model"
    MODEL_REFINE = "model_refine"
    REFINE_ONLY = "refine_only"

    @property
    def uses_model(self) -> bool:
        """A checkpoint is loaded and sampled."""
        return self is not PlannerMode.REFINE_ONLY

    @property
    def refines(self) -> bool:
        """The PDM-style refinement runs."""
        return self is not PlannerMode.MODEL

    @property
    def refine_mode(self) -> str:
        """The ``RefineConfig.mode`` of this planner mode (``model``: none, the refinement does not run)."""
        return "refine_only" if self is PlannerMode.REFINE_ONLY else "refine"

    @property
    def planner_name(self) -> str:
        """:meth:`PiDiMTPlanner.name` (the devkit's metrics and logs carry it)."""
        return {PlannerMode.MODEL: "PiDiMTPlanner", PlannerMode.MODEL_REFINE: "PiDiMTRefinePlanner",
                PlannerMode.REFINE_ONLY: "PiDiMTRefineOnlyPlanner"}[self]


MODES = tuple(m.value for m in PlannerMode)
# keys of the planner's `refine` block that are gone, with what replaced them (a clear error, not a silent change)
_GONE_REFINE_KEYS = {
    "enabled": "the planner's mode says whether the plan is refined: mode=model (no refinement), model_refine "
               "(the network's plan refined) or refine_only (the rules alone)",
    "mode": "the planner's mode sets it: mode=model_refine for refine, mode=refine_only for refine_only",
    "adapter": "the adapter's settings are the planner's refine_adapter (RefineAdapterConfig fields)",
}


@dataclass(frozen=True)
class PiDiMTPlannerConfig:
    """Run-time settings of :class:`PiDiMTPlanner` (the model config travels inside the checkpoint).

    Hydra passes the sub-configs as mappings (or null); :meth:`__post_init__` turns them into their dataclasses,
    validated, so a wrong key or value fails here, before any simulation starts. A switched-off option is None.
    """

    checkpoint_path: Optional[str] = None  # None -> the shipped checkpoint (see resolve_checkpoint_path)
    device: str = "auto"  # auto (CUDA when present) | cpu | cuda | cuda:<i>
    solver_steps: int = 10  # DPM-Solver++ steps per plan
    temperature: float = DEFAULT_TEMPERATURE  # std multiplier of the initial latent (0: deterministic)
    use_phnn: Optional[bool] = None  # None -> on when the checkpoint's model has an enabled PHNN
    phnn_steps: Optional[int] = None  # future frames the PHNN refines (S); None -> the checkpoint's
    phnn_rest_steps: Optional[int] = None  # ... from rest (speed below phnn_rest_speed_mps); None -> S as well
    phnn_rest_speed_mps: float = REST_SPEED_MPS  # [m/s] "at rest" for phnn_rest_steps (the LQR's stopping_velocity)
    phnn_rest_max_travel_m: Optional[float] = None  # [m] ... and only if the plan stays this near (None: any plan)
    phnn_plan_brake_max_travel_m: Optional[float] = None  # [m] a plan this near: PHNN no faster than it brakes (None: off)
    phnn_path_min_turn_radius_m: Optional[float] = None  # [m] PHNN frames on a forward path of this radius (None: ckpt's)
    seed: int = 0  # base seed; step i uses seed + i
    mode: PlannerMode = PlannerMode.MODEL  # model | model_refine | refine_only (hydra gives the value's string)
    # the refinement's settings, RefineConfig fields over its defaults (its `mode` follows `mode`); None -> its
    # defaults in model_refine / refine_only; must be None (or empty) in mode model
    refine: Optional[RefineConfig] = None
    # what the refinement's adapter reads from the map: RefineAdapterConfig fields over its defaults (refine modes)
    refine_adapter: Optional[RefineAdapterConfig] = None
    fallback_decel_mps2: float = 2.0  # [m/s^2] comfortable stop of the fallback trajectory
    smoothing_window: int = 3  # [steps] moving average over finite-difference velocities / accelerations
    route_search_depth: int = 8  # [edges] route correction BFS limit
    num_threads: Optional[int] = None  # torch intra-op threads (None: leave torch's setting alone)
    fast_path: bool = True  # sample_plans' inference fast path (False: the reference path; the same plans)
    torch_compile: bool = False  # the fast path's steps and encoder through torch.compile (compiles on the first steps)
    # keep the network's plan, neighbour predictions and refinement proposals per step in planner.debug_record
    # (the simulation log pickles the planner: `pidimt render` draws them)
    debug_record: bool = False
    # collision constraint on the sampled plan: CollisionGuidanceConfig fields over its defaults with enabled
    # true (on by default; None, {} or enabled: false -> off, None)
    collision_guidance: Optional[CollisionGuidanceConfig] = field(
        default_factory=lambda: CollisionGuidanceConfig(enabled=True))
    # jerk-penalised re-timing of the final plan from the current speed and acceleration: SpeedSmoothingConfig
    # fields over its defaults with enabled true (on by default; None, {} or enabled: false -> off, None)
    speed_smoothing: Optional[SpeedSmoothingConfig] = field(
        default_factory=lambda: SpeedSmoothingConfig(enabled=True))
    # lateral projection of the final plan onto the route's lanes: CarriagewayConfig fields over its defaults with
    # enabled true (off by default; enabled: true or any field -> on)
    carriageway: Optional[CarriagewayConfig] = None

    def __post_init__(self) -> None:
        own = "PiDiMTPlanner"
        for name, cls in (("collision_guidance", CollisionGuidanceConfig), ("speed_smoothing", SpeedSmoothingConfig),
                          ("carriageway", CarriagewayConfig)):
            object.__setattr__(self, name, _sampler_option(name, getattr(self, name), cls))
        object.__setattr__(self, "mode", _planner_mode(self.mode))
        object.__setattr__(self, "refine", _refine_config(self.mode, self.refine))
        object.__setattr__(self, "refine_adapter", _refine_adapter_config(self.mode, self.refine_adapter))
        if not isinstance(self.device, str) or not DEVICE_PATTERN.fullmatch(self.device):
            raise ValueError(f"{own}.device must be auto|cpu|cuda|cuda:<i>, got {self.device!r}")
        if self.checkpoint_path is not None and not isinstance(self.checkpoint_path, str):
            raise ValueError(f"{own}.checkpoint_path must be a path or null, got {self.checkpoint_path!r}")
        check_number(own, "solver_steps", self.solver_steps, 1, integer=True)
        check_number(own, "temperature", self.temperature, 0)
        check_bool(own, "use_phnn", self.use_phnn, optional=True)
        check_number(own, "phnn_steps", self.phnn_steps, 1, integer=True, optional=True)
        check_number(own, "phnn_rest_steps", self.phnn_rest_steps, 1, integer=True, optional=True)
        check_number(own, "phnn_rest_speed_mps", self.phnn_rest_speed_mps, 0, low_open=True)
        check_number(own, "phnn_rest_max_travel_m", self.phnn_rest_max_travel_m, 0, low_open=True, optional=True)
        check_number(own, "phnn_plan_brake_max_travel_m", self.phnn_plan_brake_max_travel_m, 0, low_open=True,
                     optional=True)
        check_number(own, "phnn_path_min_turn_radius_m", self.phnn_path_min_turn_radius_m, 0, low_open=True,
                     optional=True)
        check_bool(own, "debug_record", self.debug_record)
        check_number(own, "seed", self.seed, integer=True)
        check_number(own, "fallback_decel_mps2", self.fallback_decel_mps2, 0, low_open=True)
        check_number(own, "smoothing_window", self.smoothing_window, 1, integer=True)
        check_number(own, "route_search_depth", self.route_search_depth, 1, integer=True)
        check_number(own, "num_threads", self.num_threads, 1, integer=True, optional=True)
        check_bool(own, "fast_path", self.fast_path)
        check_bool(own, "torch_compile", self.torch_compile)
        if self.torch_compile and not self.fast_path:
            raise ValueError(f"{own}.torch_compile compiles the fast path; it needs fast_path=true")

    @property
    def refine_enabled(self) -> bool:
        """The PDM-style refinement runs (``mode`` model_refine or refine_only)."""
        return self.mode.refines


def _sampler_option(name: str, value: Any, cls: Type[Any]) -> Any:
    """``cls(**value)`` with ``enabled`` defaulting to True (an instance of ``cls`` is kept); None when the option
    is off (None, an empty mapping, or ``enabled: false``). A wrong key or value is a ValueError naming the planner
    field."""
    if isinstance(value, cls):
        return value if value.enabled else None
    if value is not None and not isinstance(value, Mapping):
        raise ValueError(f"PiDiMTPlanner.{name} must be a mapping of settings or null, got {value!r}")
    if not value:
        return None
    fields = dict(value)
    fields.setdefault("enabled", True)
    try:
        cfg = cls(**fields)
    except (TypeError, ValueError) as e:
        raise ValueError(f"PiDiMTPlanner.{name}: {e}") from None
    return cfg if cfg.enabled else None


def _planner_mode(value: Any) -> PlannerMode:
    try:
        return PlannerMode(value)
    except ValueError:
        raise ValueError(f"PiDiMTPlanner.mode must be one of {MODES}, got {value!r}") from None


def _refine_settings(mode: PlannerMode, name: str, value: Any, cls: Type[Any]) -> Optional[Dict[str, Any]]:
    """The mapping of a refinement sub-config (None when not given); a given one in mode ``model`` is an error."""
    if value is not None and not isinstance(value, (Mapping, cls)):
        raise ValueError(f"PiDiMTPlanner.{name} must be a mapping of settings or null, got {value!r}")
    if not mode.refines and value:
        raise ValueError(f"PiDiMTPlanner.{name} is set but mode={mode.value} runs no refinement; set "
                         f"mode=model_refine (the network's plan refined) or refine_only, or {name}=null")
    return None if value is None or isinstance(value, cls) else dict(value)


def _refine_config(mode: PlannerMode, value: Any) -> Optional[RefineConfig]:
    """The refinement's :class:`RefineConfig` (None in mode ``model``), its ``mode`` that of the planner mode."""
    from nuplan_pidimt.refine.config import RefineConfig  # only planners that refine import the refinement

    settings = _refine_settings(mode, "refine", value, RefineConfig)
    if not mode.refines:
        return None
    if settings is None and value is not None:  # a RefineConfig
        if value.mode != mode.refine_mode:
            raise ValueError(f"PiDiMTPlanner.refine.mode={value.mode!r} contradicts mode={mode.value} (which "
                             f"runs the refinement's {mode.refine_mode!r})")
        return value
    settings = settings or {}
    gone = sorted(set(settings) & set(_GONE_REFINE_KEYS))
    if gone:
        raise ValueError(f"PiDiMTPlanner.refine.{gone[0]} is no longer a setting: {_GONE_REFINE_KEYS[gone[0]]}")
    try:
        return RefineConfig.from_dict({**settings, "mode": mode.refine_mode})
    except (TypeError, ValueError) as e:
        raise ValueError(f"PiDiMTPlanner.refine: {e}") from None


def _refine_adapter_config(mode: PlannerMode, value: Any) -> Optional[RefineAdapterConfig]:
    """The refinement adapter's :class:`RefineAdapterConfig` (its defaults when not given; None in mode ``model``)."""
    from nuplan_pidimt.nuplan.refine_adapter import RefineAdapterConfig  # only planners that refine import it

    settings = _refine_settings(mode, "refine_adapter", value, RefineAdapterConfig)
    if not mode.refines:
        return None
    if settings is None:
        return value if value is not None else RefineAdapterConfig()
    try:
        return RefineAdapterConfig(**settings)
    except (TypeError, ValueError) as e:
        raise ValueError(f"PiDiMTPlanner.refine_adapter: {e}") from None


@dataclass(frozen=True)
class PiDiMTPlannerReport(PlannerReport):
    """Runtime stats plus per-step fallback flags (1.0 = the step returned the fallback trajectory)."""

    feature_building_runtimes: List[float] = field(default_factory=list)  # [s]
    inference_runtimes: List[float] = field(default_factory=list)  # [s]
    fallback_flags: List[float] = field(default_factory=list)

    def compute_summary_statistics(self) -> Dict[str, float]:
        """The devkit's mean / median / std per field, plus the p90 runtime and the fallback count."""
        summary = super().compute_summary_statistics()
        runtimes = self.compute_trajectory_runtimes
        summary["compute_trajectory_runtimes_p90"] = float(np.percentile(runtimes, 90)) if runtimes else float("nan")
        summary["fallback_count"] = float(np.sum(self.fallback_flags))
        return summary


def resolve_device(device: str) -> torch.device:
    """``auto`` -> CUDA when available, else CPU; explicit CUDA without a GPU, or ``cuda:<i>`` with no device
    ``i``, is an error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise RuntimeError(f"PiDiMTPlanner.device={device!r} but CUDA is not available (use device=auto or "
                               f"cpu)")
        count = torch.cuda.device_count()
        index = int(device.split(":", 1)[1]) if ":" in device else 0
        if index >= count:
            raise RuntimeError(f"PiDiMTPlanner.device={device!r} but this machine has {count} CUDA device(s) "
                               f"(cuda:0 .. cuda:{count - 1})")
    return torch.device(device)


def check_planner_setup(**kwargs: Any) -> PiDiMTPlannerConfig:
    """Everything :meth:`PiDiMTPlanner.initialize` could fail on, checked up front (``nuplan run_simulation``
    calls it before the first simulation): the settings, the device, and where a network runs the checkpoint, read
    and built into the network on the CPU (every weight present and of the right shape).

    :raises ValueError / TypeError: a bad setting. :raises RuntimeError: the device does not exist.
    :raises FileNotFoundError, CheckpointError: the checkpoint is missing, truncated, corrupt or does not fit.
    """
    from nuplan_pidimt.checkpoint import build_model, load_checkpoint

    cfg = PiDiMTPlannerConfig(**kwargs)
    if cfg.mode.uses_model:
        resolve_device(cfg.device)
        model = build_model(load_checkpoint(resolve_checkpoint_path(cfg.checkpoint_path)), use_ema=True,
                            device="cpu")
        _configure_phnn(model, cfg)
    return cfg


def _configure_phnn(model: torch.nn.Module, cfg: PiDiMTPlannerConfig) -> None:
    """The PHNN settings (``phnn_steps``, ``phnn_rest_*``, ``phnn_plan_brake_max_travel_m``,
    ``phnn_path_min_turn_radius_m``) on the model's PHNN where it guides the plan; unused (and logged) where
    ``use_phnn`` is false or the checkpoint has no enabled PHNN."""
    from nuplan_pidimt.inference import configure_phnn, phnn_guides

    settings = (cfg.phnn_steps, cfg.phnn_rest_steps, cfg.phnn_plan_brake_max_travel_m, cfg.phnn_path_min_turn_radius_m)
    if all(v is None for v in settings):
        return
    if not phnn_guides(model, cfg.use_phnn):
        logger.info("PiDiMTPlanner: the phnn_* settings are unused: the PHNN does not guide this plan (use_phnn=%s, "
                    "checkpoint without an enabled PHNN or use_phnn false)", cfg.use_phnn)
        return
    configure_phnn(model, cfg.phnn_steps, cfg.phnn_rest_steps, cfg.phnn_rest_speed_mps, cfg.phnn_rest_max_travel_m,
                   cfg.phnn_plan_brake_max_travel_m, cfg.phnn_path_min_turn_radius_m)


class PiDiMTPlanner(AbstractPlanner):
    """Pi-DiMT closed-loop planner (see the module docstring). Arguments are :class:`PiDiMTPlannerConfig`'s."""

    requires_scenario: bool = False

    def __init__(self, **kwargs: Any) -> None:
        # only store the config: ray workers build planners eagerly, everything heavy happens in initialize()
        self._cfg = PiDiMTPlannerConfig(**kwargs)
        self._model: Optional[torch.nn.Module] = None
        self._device = torch.device("cpu")
        self._features_cfg = FeatureConfig()
        self._initialization: Optional[PlannerInitialization] = None
        self._route: Optional[List[str]] = None
        self._map_reader: Optional[MapReader] = None  # the run's one map cache, built in initialize
        self._refiner: Any = None
        self._post: Any = None  # the plan post-processing (nuplan_pidimt.postprocess), built in initialize
        self._logged_reasons: Set[str] = set()
        self._fallback_reasons: Dict[str, int] = {}
        self._feature_building_runtimes: List[float] = []
        self._inference_runtimes: List[float] = []
        self._fallback_flags: List[float] = []
        self._last_finite_pose: Optional[Tuple[float, float, float]] = None
        self.debug_record: Optional[PlanDebugRecorder] = None

    # --- AbstractPlanner ---------------------------------------------------------------------------------------
    def name(self) -> str:
        return PlannerMode(self._cfg.mode).planner_name  # PlannerMode() also reads a log pickled with a str mode

    def observation_type(self) -> Type[Observation]:
        return DetectionsTracks  # type: ignore[return-value]

    def initialize(self, initialization: PlannerInitialization) -> None:
        """Load the checkpoint and pick the device; the route is corrected on the first step (needs the ego)."""
        from nuplan_pidimt.checkpoint import build_model, load_checkpoint

        self._initialization = initialization
        self._route = None
        self._map_reader = MapReader(initialization.map_api)
        self.debug_record = PlanDebugRecorder() if self._cfg.debug_record else None
        if self._cfg.num_threads is not None:
            torch.set_num_threads(self._cfg.num_threads)
        if self._cfg.mode.uses_model:
            self._device = resolve_device(self._cfg.device)
            path = resolve_checkpoint_path(self._cfg.checkpoint_path)
            ckpt = load_checkpoint(path)
            self._model = build_model(ckpt, use_ema=True, device=self._device)
            _configure_phnn(self._model, self._cfg)
            self._features_cfg = self._model.cfg.features  # type: ignore[union-attr]
            if self._cfg.torch_compile:
                self._model.compile_inference()  # type: ignore[union-attr, operator]
            from nuplan_pidimt.postprocess.pipeline import PostProcessing

            # the plan post-processing, built once: collision constraint, speed smoothing, carriageway projection
            self._post = PostProcessing.from_configs(self._features_cfg, collision=self._cfg.collision_guidance,
                                                     smoothing=self._cfg.speed_smoothing,
                                                     carriageway=self._cfg.carriageway)
        if self._cfg.refine_enabled:
            from nuplan_pidimt.nuplan import refine_adapter

            self._refiner = refine_adapter.build_refiner(self._cfg.refine, initialization, self._features_cfg,
                                                         self._map_reader, self._cfg.refine_adapter)

    def compute_planner_trajectory(self, current_input: PlannerInput) -> AbstractTrajectory:
        ego_state = current_input.history.current_state[0]
        if _finite_pose(ego_state) is None:  # nothing can be planned from it: stand still where the ego last was
            return InterpolatedTrajectory(self._unusable_ego_states(current_input, ego_state))
        self._last_finite_pose = _finite_pose(ego_state)
        raw: Optional[RawScene] = None
        try:
            raw = self._raw_scene(current_input, ego_state)
            plan = self._plan(raw, current_input)
            states = self._to_states(ego_state, plan)
            self._fallback_flags.append(0.0)
        except Exception as e:  # noqa: BLE001 - a planner step must never kill the simulation
            reason = str(e) if isinstance(e, PlannerFallback) else f"{type(e).__name__}: {e}"
            states = self._fallback_states(ego_state, raw, reason)
        return InterpolatedTrajectory(states)

    def generate_planner_report(self, clear_stats: bool = True) -> PlannerReport:
        report = PiDiMTPlannerReport(compute_trajectory_runtimes=list(self._compute_trajectory_runtimes),
                                     feature_building_runtimes=list(self._feature_building_runtimes),
                                     inference_runtimes=list(self._inference_runtimes),
                                     fallback_flags=list(self._fallback_flags))
        if clear_stats:
            self._compute_trajectory_runtimes = []
            self._feature_building_runtimes = []
            self._inference_runtimes = []
            self._fallback_flags = []
        return report

    @property
    def fallback_reasons(self) -> Dict[str, int]:
        """{reason: steps} since initialize (reasons are logged once each)."""
        return dict(self._fallback_reasons)

    # --- steps -------------------------------------------------------------------------------------------------
    def _raw_scene(self, current_input: PlannerInput, ego_state: EgoState) -> RawScene:
        assert self._initialization is not None, "PiDiMTPlanner.initialize() was not called"
        t0 = time.perf_counter()
        # 1. route correction on the first step
        if self._route is None:
            self._route = corrected_route(self._initialization.map_api, self._initialization.route_roadblock_ids,
                                          ego_state, RouteCorrectionConfig(self._cfg.route_search_depth))
        # 2. the raw scene (features are built in _plan)
        raw = raw_scene_from_simulation(current_input, self._initialization, self._features_cfg, self._route,
                                        self._map_reader)
        self._feature_building_runtimes.append(time.perf_counter() - t0)
        return raw

    def _plan(self, raw: RawScene, current_input: PlannerInput) -> np.ndarray:
        """[T, 3] ego-frame plan (x, y, heading) of this step."""
        if not raw.route_roadblock_ids:
            raise PlannerFallback("empty route")
        if not lanes_in_range(raw, self._features_cfg):
            raise PlannerFallback("no lanes in range")
        plan: Optional[np.ndarray] = None
        neighbours: Optional[np.ndarray] = None  # for the debug record only
        if self._model is not None:
            from nuplan_pidimt.inference import sample_plans

            t0 = time.perf_counter()
            frame = scene_frame(raw, self._features_cfg)  # None: the model plans in the ego frame
            features = build_features(raw, self._features_cfg, frame)
            batch = {k: v.to(self._device) for k, v in collate([features]).items()}
            self._feature_building_runtimes[-1] += time.perf_counter() - t0
            t0 = time.perf_counter()
            gen = torch.Generator(device="cpu").manual_seed(self._cfg.seed + int(current_input.iteration.index))
            out = sample_plans(self._model, batch, steps=self._cfg.solver_steps, temperature=self._cfg.temperature,
                               generator=gen, use_phnn=self._cfg.use_phnn, post=self._post,
                               fast=self._cfg.fast_path)
            plan = out.ego[0].detach().cpu().numpy().astype(np.float64)
            plan = self._post.project(plan, raw, frame)  # the carriageway projection: keep it on the route's lanes
            if frame is not None:  # route frame (s, d, relative heading) -> ego frame
                plan = frame.poses_to_ego(plan)
            self._inference_runtimes.append(time.perf_counter() - t0)
            if self.debug_record is not None:
                neighbours = out.trajectories[0, 1:][out.agent_valid[0, 1:]].detach().cpu().numpy().astype(np.float64)
                neighbours = frame.poses_to_ego(neighbours) if frame is not None else neighbours
            if not np.all(np.isfinite(plan)):
                raise PlannerFallback("non-finite model output")
        model_plan = plan
        if self._refiner is not None:
            plan = self._refiner.refine(plan, raw, current_input)
            if plan is None or not np.all(np.isfinite(plan)):
                raise PlannerFallback("refinement gave no finite plan")
        if plan is None:
            raise PlannerFallback("no plan (mode has neither model nor refinement)")
        if self.debug_record is not None:
            ego = current_input.history.current_state[0]
            self.debug_record.record(current_input.iteration.index, ego.time_point.time_us,
                                     (ego.rear_axle.x, ego.rear_axle.y, ego.rear_axle.heading), model_plan, neighbours,
                                     self._refiner.last_result if self._refiner is not None else None)
        return plan

    def _to_states(self, ego_state: EgoState, plan: np.ndarray) -> List[EgoState]:
        """Ego-frame plan [T, 3] -> [current state] + T global EgoStates at future_dt_s."""
        dt = self._features_cfg.future_dt_s
        pose = (ego_state.rear_axle.x, ego_state.rear_axle.y, ego_state.rear_axle.heading)
        dyn = plan_dynamics(pose, plan, dt, self._cfg.smoothing_window)
        params = ego_state.car_footprint.vehicle_parameters
        steer = steering_angles(dyn.yaw_rates, dyn.velocities[:, 0], params.wheel_base)
        t0_us = ego_state.time_point.time_us
        states = [ego_state]
        for k in range(1, dyn.poses.shape[0]):
            x, y, h = dyn.poses[k]
            states.append(EgoState.build_from_rear_axle(
                rear_axle_pose=StateSE2(float(x), float(y), float(h)),
                rear_axle_velocity_2d=StateVector2D(float(dyn.velocities[k, 0]), float(dyn.velocities[k, 1])),
                rear_axle_acceleration_2d=StateVector2D(float(dyn.accelerations[k, 0]),
                                                        float(dyn.accelerations[k, 1])),
                tire_steering_angle=float(steer[k]),
                time_point=TimePoint(int(t0_us + round(k * dt * 1e6))),
                vehicle_parameters=params,
                is_in_auto_mode=True,
                angular_vel=float(dyn.yaw_rates[k]),
                angular_accel=float(dyn.yaw_accelerations[k]),
            ))
        return states

    def _count_fallback(self, reason: str) -> None:
        self._fallback_flags.append(1.0)
        key = reason.split(":")[0]
        self._fallback_reasons[key] = self._fallback_reasons.get(key, 0) + 1
        if key not in self._logged_reasons:
            self._logged_reasons.add(key)
            logger.warning("PiDiMTPlanner fallback (logged once per reason): %s", reason)

    def _unusable_ego_states(self, current_input: PlannerInput, ego_state: EgoState) -> List[EgoState]:
        """A standstill at the last finite ego pose (this planner's, else the history's), counted as
        :data:`NON_FINITE_EGO`; no finite pose at all -> :class:`PlannerFallback` naming the problem."""
        axle = ego_state.rear_axle
        self._count_fallback(f"{NON_FINITE_EGO}: rear axle x={axle.x}, y={axle.y}, heading={axle.heading}")
        pose = self._last_finite_pose
        if pose is None:
            for state in reversed(list(current_input.history.ego_states)):
                pose = _finite_pose(state)
                if pose is not None:
                    break
        if pose is None:
            raise PlannerFallback(f"{NON_FINITE_EGO} (rear axle x={axle.x}, y={axle.y}, heading={axle.heading}) "
                                  f"and no earlier finite ego pose to stand still at: cannot plan")
        return self._standstill_states(ego_state, pose)

    def _standstill_states(self, ego_state: EgoState, pose: Tuple[float, float, float]) -> List[EgoState]:
        """[current time] + T states at ``pose`` (global rear axle), at rest."""
        dt, steps = self._features_cfg.future_dt_s, self._features_cfg.future_steps
        params = ego_state.car_footprint.vehicle_parameters
        t0_us = ego_state.time_point.time_us
        return [EgoState.build_from_rear_axle(
            rear_axle_pose=StateSE2(*pose), rear_axle_velocity_2d=StateVector2D(0.0, 0.0),
            rear_axle_acceleration_2d=StateVector2D(0.0, 0.0), tire_steering_angle=0.0,
            time_point=TimePoint(int(t0_us + round(k * dt * 1e6))), vehicle_parameters=params,
            is_in_auto_mode=True, angular_vel=0.0, angular_accel=0.0) for k in range(steps + 1)]

    def _fallback_states(self, ego_state: EgoState, raw: Optional[RawScene], reason: str) -> List[EgoState]:
        """Decelerate along the current lane (or the current heading) at ``fallback_decel_mps2``."""
        self._count_fallback(reason)
        pose = (ego_state.rear_axle.x, ego_state.rear_axle.y, ego_state.rear_axle.heading)
        speed = ego_state.dynamic_car_state.rear_axle_velocity_2d.x
        steps, dt = self._features_cfg.future_steps, self._features_cfg.future_dt_s
        try:
            lane = nearest_lane(raw, self._features_cfg) if raw is not None else None
            plan = fallback_plan(pose, speed, steps, dt, self._cfg.fallback_decel_mps2,
                                 lane.centerline if lane is not None else None)
            return self._to_states(ego_state, plan)
        except Exception as e:  # noqa: BLE001 - last resort: straight stop along the current heading
            logger.warning("PiDiMTPlanner fallback along the lane failed (%s: %s); stopping straight",
                           type(e).__name__, e)
        try:
            return self._to_states(ego_state, fallback_plan(pose, speed, steps, dt, self._cfg.fallback_decel_mps2))
        except Exception as e:  # noqa: BLE001 - the pose itself is finite (checked): stand still on it
            logger.warning("PiDiMTPlanner straight stop failed (%s: %s); standing still", type(e).__name__, e)
            return self._standstill_states(ego_state, pose)


def _finite_pose(state: EgoState) -> Optional[Tuple[float, float, float]]:
    """The rear axle's (x, y, heading) when all three are finite numbers, else None."""
    axle = state.rear_axle
    pose = (float(axle.x), float(axle.y), float(axle.heading))
    return pose if all(math.isfinite(v) for v in pose) else None
