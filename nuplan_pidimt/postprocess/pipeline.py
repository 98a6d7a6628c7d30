"""The plan post-processing of one planning call, in order: one :class:`PostProcessing`, built once by the planner.

:func:`~nuplan_pidimt.inference.sample_plans` solves for the plans of ego and predicted neighbours and hands them
to the post-processing; its stages, in the order they run:

0. **in-solver collision constraint** (a collision constraint with ``in_solver``): the ego row of every data
   prediction of the solver is delayed along its own path until it clears the predicted neighbours and the
   static objects (:meth:`PostProcessing.solver_hook`, the solver's ``data_fn``);
1. **PHNN guidance** of the ego plan: the model's Port-Hamiltonian module when it has one and it is used
   (:mod:`nuplan_pidimt.physics.phnn`);
2. **speed smoothing**: the ego plan re-timed along its path from the current speed and acceleration, braking
   onsets eased, never slower than the plan (:mod:`nuplan_pidimt.postprocess.speed_profile`);
3. **collision acceptance**: the eased plan is kept for the samples that the collision constraint, with the
   smoother's ``accept_headway_s`` added to its headway, finds clear (braking for an obstacle stays); the others
   keep the un-eased plan after the final collision pass (``after_phnn``)
   (:mod:`nuplan_pidimt.postprocess.collision`);
4. **carriageway projection** of the final ego plan onto the route's lanes (numpy, one scene, in the frame the
   network plans in): the planner runs it after sampling, before the route-frame -> ego-frame conversion
   (:meth:`PostProcessing.project`, :mod:`nuplan_pidimt.postprocess.carriageway`).

Stages 1-3 are :meth:`PostProcessing.__call__` (torch, batched: physical (x, y, cos, sin) plans in the current ego
frame, frame 0 = the current state). A stage whose part is None (or whose config is not ``enabled``) is skipped;
``PostProcessing()`` runs the PHNN guidance alone. No devkit types.

Glossary: B batch, N decoded agents (ego first), T future frames, D scene width.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Mapping, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from nuplan_pidimt.config import CarriagewayConfig, CollisionGuidanceConfig, FeatureConfig, SpeedSmoothingConfig
from nuplan_pidimt.postprocess.carriageway import CarriagewayProjection
from nuplan_pidimt.postprocess.collision import CollisionGuidance
from nuplan_pidimt.postprocess.speed_profile import SpeedSmoother

if TYPE_CHECKING:
    from nuplan_pidimt.features.raw import RawScene
    from nuplan_pidimt.features.route_frame import RouteFrame

DataFn = Callable[[Tensor, Tensor], Tensor]  # the solver's hook on each data prediction: (x0, t) -> x0


@dataclass
class Processed:
    """Stages 1-3's result (physical units, current ego frame)."""

    plans: Tensor  # [B, N, 1 + T, 4] (x, y, cos, sin) of ego (post-processed) + predicted neighbours (as solved)
    a_est: Optional[Tensor]  # [B] PHNN acceleration estimate [m/s^2] (None without PHNN)
    collision_delay: Optional[Tensor]  # [B, T] delay [m] the final collision pass put on the ego plan (None: none)


class PostProcessing:
    """The post-processing stages of the module docstring, each a part or None (off).

    :param collision: the collision constraint (stages 0 and 3). :param smoother: the speed smoothing (stage 2).
    :param carriageway: the carriageway projection (stage 4).
    """

    def __init__(self, collision: Optional[CollisionGuidance] = None, smoother: Optional[SpeedSmoother] = None,
                 carriageway: Optional[CarriagewayProjection] = None) -> None:
        self.collision = collision
        self.smoother = smoother
        self.carriageway = carriageway

    @classmethod
    def from_configs(cls, features: FeatureConfig, collision: Optional[CollisionGuidanceConfig] = None,
                     smoothing: Optional[SpeedSmoothingConfig] = None,
                     carriageway: Optional[CarriagewayConfig] = None) -> "PostProcessing":
        """The stages of the configs given (None: that stage off), for plans of ``features``' layout."""
        return cls(collision=None if collision is None else CollisionGuidance(collision, features),
                   smoother=None if smoothing is None else SpeedSmoother(smoothing, features),
                   carriageway=None if carriageway is None else CarriagewayProjection(carriageway, features))

    @property
    def constrained(self) -> bool:
        """The collision constraint is on."""
        return self.collision is not None and self.collision.cfg.enabled

    @property
    def smoothing(self) -> bool:
        """The speed smoothing is on."""
        return self.smoother is not None and self.smoother.cfg.enabled

    # ------------------------------------------------------------------ 0. in the solver
    def solver_hook(self, batch: Mapping[str, Tensor], agent_valid: Tensor, normalizer: Any,
                    clamp: Callable[[Tensor], Tensor], fast: bool = True) -> Optional[DataFn]:
        """Stage 0: the solver's ``data_fn`` (None when the constraint is off or not ``in_solver``).

        :param batch: the physical scene batch. :param agent_valid: [B, N] bool.
        :param normalizer: the model's state normaliser (``normalize_state`` / ``denormalize_state``).
        :param clamp: writes the current state into frame 0 of a normalised [B, N, 1 + T, 4] latent.
        :param fast: :meth:`CollisionGuidance.apply`'s ``fast``.
        """
        if not (self.constrained and self.collision.cfg.in_solver):
            return None
        collision = self.collision

        def constrain(x0: Tensor, t: Tensor) -> Tensor:  # collision constraint on the ego row, physical units
            phys = normalizer.denormalize_state(clamp(x0))
            ego, _ = collision.apply(phys[:, 0], batch, phys[:, 1:], agent_valid[:, 1:], fast=fast)
            return torch.cat([normalizer.normalize_state(ego).unsqueeze(1), x0[:, 1:]], dim=1)

        return constrain

    # ------------------------------------------------------------------ 1-3. after the solver
    def __call__(self, plans: Tensor, batch: Mapping[str, Tensor], agent_valid: Tensor, pooled: Tensor,
                 phnn: Optional[Callable[..., Any]] = None, fast: bool = True) -> Processed:
        """Stages 1-3 on the solver's plans.

        :param plans: [B, N, 1 + T, 4] physical plans (x, y, cos, sin), frame 0 = the current state.
        :param batch: the physical scene batch. :param agent_valid: [B, N] bool.
        :param pooled: [B, D] scene embedding (the PHNN's input).
        :param phnn: the model's :class:`~nuplan_pidimt.physics.phnn.PortHamiltonianGuidance`, or None (stage 1 off).
        :param fast: :meth:`CollisionGuidance.apply`'s ``fast``.
        """
        a_est = None
        # 1. PHNN guidance of the ego (switches grad on itself where needed)
        if phnn is not None:
            out = phnn(plans[:, 0], batch, pooled)
            plans = torch.cat([out.trajectory.unsqueeze(1), plans[:, 1:]], dim=1)
            a_est = out.a_est
        neighbours, neighbours_valid = plans[:, 1:], agent_valid[:, 1:]
        # 2. speed smoothing of the ego plan
        eased = self.smoother.apply(plans[:, 0], batch) if self.smoothing else None
        # 3. collision acceptance: the final collision pass, the eased plan where it runs into nothing
        ego, delay = self.accept(plans[:, 0], eased, batch, neighbours, neighbours_valid, fast=fast)
        return Processed(plans=torch.cat([ego.unsqueeze(1), neighbours], dim=1), a_est=a_est, collision_delay=delay)

    def accept(self, ego: Tensor, eased: Optional[Tensor], batch: Mapping[str, Tensor], neighbours: Tensor,
               neighbours_valid: Tensor, fast: bool = True) -> Tuple[Tensor, Optional[Tensor]]:
        """Stage 3: the eased plan ``eased`` for the samples where it runs into nothing, the un-eased ``ego`` after
        the final collision pass (``after_phnn``) for the others.

        :param ego: [B, 1 + T, 4] ego plan. :param eased: [B, 1 + T, 4] its smoothed version or None.
        :param neighbours: [B, N - 1, 1 + T, 4] predicted neighbours. :param neighbours_valid: [B, N - 1].
        :returns: (ego plan [B, 1 + T, 4], delay [B, T] [m] of the final pass, zero where the eased plan is kept;
            None without a final pass).
        """
        clear = None if eased is None else self._clear(eased, batch, neighbours, neighbours_valid, fast)
        delay = None
        if self.constrained and self.collision.cfg.after_phnn:
            if clear is None or not bool(clear.all()):  # the un-eased plan's pass, unless no sample needs it
                ego, delay = self.collision.apply(ego, batch, neighbours, neighbours_valid, fast=fast)
            else:
                delay = torch.zeros_like(ego[:, 1:, 0])
        if eased is None:
            return ego, delay
        ego = torch.where(clear[:, None, None], eased, ego)
        return ego, None if delay is None else torch.where(clear[:, None], torch.zeros_like(delay), delay)

    def _clear(self, eased: Tensor, batch: Mapping[str, Tensor], neighbours: Tensor, neighbours_valid: Tensor,
               fast: bool) -> Tensor:
        """[B] bool: the samples that keep the eased plan: all without a constraint; with one, those its pass with
        the smoother's ``accept_headway_s`` more headway leaves alone (clear with more headway => clear with the
        constraint's)."""
        if not self.constrained:
            return torch.ones(eased.shape[0], dtype=torch.bool, device=eased.device)
        check = self.collision.variant(headway_s=self.collision.cfg.headway_s + self.smoother.cfg.accept_headway_s)
        _, eased_delay = check.apply(eased, batch, neighbours, neighbours_valid, fast=fast)
        return eased_delay.amax(-1) <= 0.0

    # ------------------------------------------------------------------ 4. on the final ego plan
    def project(self, plan: np.ndarray, raw: "RawScene", frame: Optional["RouteFrame"]) -> np.ndarray:
        """Stage 4: the final ego plan [T, 3] (poses in ``frame``, or in the ego frame when None) kept on the route's
        carriageway (:class:`CarriagewayProjection`); returned as it is without a projection or when not finite."""
        if self.carriageway is None or not np.all(np.isfinite(plan)):
            return plan
        return self.carriageway(plan, raw, frame)


__all__ = ["PostProcessing", "Processed", "DataFn"]
