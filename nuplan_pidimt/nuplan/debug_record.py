"""Per-step debug record of :class:`~nuplan_pidimt.nuplan.planner.PiDiMTPlanner` (``debug_record: true``).

What a simulation log alone does not hold: the network's own plan before refinement, its decoded neighbour
predictions, and the refinement's proposals with the chosen one. Everything is stored as global-frame positions
(float32 offsets from the ego, see :class:`StepDebug`) so that a reader needs neither the model nor the planner.
The devkit's simulation log pickles the planner object, so the record travels inside
``simulation_log/**/*.msgpack.xz`` and ``pidimt render`` draws it (:func:`nuplan_pidimt.viz.extract.debug_steps`
reads ``planner.debug_record`` by duck typing).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np


def ego_to_global_poses(poses: np.ndarray, pose: Tuple[float, float, float]) -> np.ndarray:
    """Ego-frame poses [..., 3] (x, y, heading) -> global poses, for the ego rear-axle ``pose`` (x, y, heading)."""
    p = np.asarray(poses, dtype=np.float64)
    x0, y0, h0 = pose
    c, s = np.cos(h0), np.sin(h0)
    x = x0 + c * p[..., 0] - s * p[..., 1]
    y = y0 + s * p[..., 0] + c * p[..., 1]
    h = np.arctan2(np.sin(p[..., 2] + h0), np.cos(p[..., 2] + h0))
    return np.stack([x, y, h], axis=-1)


@dataclass
class StepDebug:
    """One planning step. Arrays are global-frame x, y [m] relative to ``origin`` (the ego rear axle at this step,
    float64): float32 offsets keep centimetres where float32 map coordinates would not. ``xy(name)`` gives the
    absolute float64 positions; None where the step had none."""

    iteration: int
    time_us: int
    origin: np.ndarray  # (2,) float64 global x, y of the ego rear axle
    model_plan: Optional[np.ndarray] = None  # [T, 2] the network's plan (before refinement)
    neighbours: Optional[np.ndarray] = None  # [N, T, 2] decoded neighbour predictions (valid rows only)
    proposals: Optional[np.ndarray] = None  # [P, T', 2] refinement proposals (row 0 = now; every PROPOSAL_STRIDE-th)
    chosen: Optional[int] = None  # index into proposals of the one driven (-1: emergency brake)
    proposal_kinds: Optional[np.ndarray] = None  # [P] nuplan_pidimt.refine.types.ProposalKind values
    scores: Optional[np.ndarray] = None  # [P] refinement scores

    def xy(self, name: str) -> Optional[np.ndarray]:
        """Absolute global x, y [..., 2] (float64) of ``model_plan`` / ``neighbours`` / ``proposals``."""
        rel = getattr(self, name)
        origin = getattr(self, "origin", None)  # None: absolute positions
        shift = 0.0 if origin is None else origin
        return None if rel is None else np.asarray(rel, dtype=np.float64)[..., :2] + shift


PROPOSAL_STRIDE = 2  # keep every 2nd proposal pose (0.2 s) and the last: a picture needs no more


class PlanDebugRecorder:
    """The planner appends one :class:`StepDebug` per planned (non-fallback) step; reset at ``initialize``."""

    def __init__(self) -> None:
        self.steps: List[StepDebug] = []

    def record(self, iteration: int, time_us: int, pose: Tuple[float, float, float],
               model_plan: Optional[np.ndarray] = None, neighbours: Optional[np.ndarray] = None,
               refine_result: Optional[object] = None) -> None:
        """``model_plan`` [T, 3] and ``neighbours`` [N, T, 3] in the ego frame of ``pose`` (rear axle, global);
        ``refine_result``: the refiner's :class:`~nuplan_pidimt.refine.types.RefineResult` (global frame)."""
        origin = np.array(pose[:2], dtype=np.float64)

        def rel(global_poses: np.ndarray) -> np.ndarray:
            return (np.asarray(global_poses, dtype=np.float64)[..., :2] - origin).astype(np.float32)

        step = StepDebug(int(iteration), int(time_us), origin)
        if model_plan is not None:
            step.model_plan = rel(ego_to_global_poses(model_plan, pose))
        if neighbours is not None:
            step.neighbours = rel(ego_to_global_poses(neighbours, pose))
        if refine_result is not None:
            poses = getattr(refine_result, "proposal_poses", None)
            if poses is not None and np.size(poses):
                poses = np.asarray(poses)
                keep = sorted(set(range(0, poses.shape[1], PROPOSAL_STRIDE)) | {poses.shape[1] - 1})
                step.proposals = rel(poses[:, keep])
            step.chosen = int(getattr(refine_result, "best_index", -1))
            step.proposal_kinds = np.asarray(getattr(refine_result, "proposal_kinds", []), dtype=np.int8)
            step.scores = np.asarray(getattr(refine_result, "scores", []), dtype=np.float32)
        self.steps.append(step)

    def by_iteration(self) -> Dict[int, StepDebug]:
        return {s.iteration: s for s in self.steps}

    def __len__(self) -> int:
        return len(self.steps)


__all__: Sequence[str] = ("PlanDebugRecorder", "StepDebug", "ego_to_global_poses")
