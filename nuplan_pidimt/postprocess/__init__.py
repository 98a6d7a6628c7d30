"""Plan post-processing of Pi-DiMT: the stages after (and one inside) the solver, in the order they run.

    pipeline       PostProcessing (the stages in order, built once by the planner), Processed
    collision      CollisionGuidance: delay the ego plan along its own path until it clears what is ahead
                   (in the solver and after the PHNN)
    speed_profile  SpeedSmoother: jerk-penalised re-timing from the current speed and acceleration
    carriageway    CarriagewayProjection: the final ego plan kept on the route's lanes (numpy, route frame)
"""
from __future__ import annotations

from nuplan_pidimt.postprocess.pipeline import PostProcessing, Processed

__all__ = ["PostProcessing", "Processed"]
