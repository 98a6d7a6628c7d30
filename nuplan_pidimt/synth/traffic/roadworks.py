"""Road works that close a lane on the ego's way (opt-in: ``LogConfig(road_works=RoadWorks())``, ``pidimt synth
--road-works``).

The ego is started so that it enters a long, nearly straight lane with a free lane beside it early in the
recording; a stretch of that lane is closed:

* **objects** (logged as static tracks, what a planner sees): a taper of traffic cones from the lane's outer edge
  (the side away from the free lane) at the works' start across to the shared lane line, cones along that line to
  the works' end, and a barrier across the closed lane behind the taper;
* **simulation** (``World.blocked``): every path still on that lane where the works start meets a stopped obstacle
  there, and every plan (the ego's and the other drivers') that reaches the lane before the works changes into the
  free lane as soon as it may (:func:`~nuplan_pidimt.synth.traffic.planning.plan_route` ``blocked``). A driver who
  finds no gap waits at the cones and squeezes out when one comes.

Tags are computed as in every log (a lane change for the works is a ``changing_lane``, a queue at them a
``stopping_with_lead`` ...); windows where the ego touches a cone are never tagged.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from nuplan_pidimt.geometry import planar
from nuplan_pidimt.synth.map_model import SynthMap
from nuplan_pidimt.synth.maps import geometry as geo
from nuplan_pidimt.synth.traffic.planning import LANE_CHANGE_MAX_CURVATURE, entry_into_long_lane

Range = Tuple[float, float]
CONE_SIZE_M = (0.4, 0.4, 0.7)  # [m] length, width, height of a traffic cone
BARRIER_SIZE_M = (2.0, 0.6, 1.0)  # [m]
CONE_INSET_M = 0.4  # [m] cone centres lie this far inside the closed lane's edges


@dataclass(frozen=True)
class RoadWorks:
    """Where and how a lane is closed. Lengths [m] are lane-local arc lengths."""

    start_m: Range = (50.0, 80.0)  # the taper starts this far into the closed lane
    taper_m: float = 12.0  # the cones cross the lane over this length
    length_m: Range = (25.0, 50.0)  # closed beyond the taper
    lane_m: float = 155.0  # the closed lane is at least this long
    cone_spacing_m: float = 3.0
    # [s] into the recording, when the ego enters the closed lane (about): a scenario can start before the change
    arrival_s: Range = (5.0, 10.0)

    def __post_init__(self) -> None:
        for name in ("start_m", "length_m", "arrival_s"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi:
                raise ValueError(f"RoadWorks.{name} must be an increasing non-negative range, got {(lo, hi)}")
        if self.start_m[0] < 30.0:
            raise ValueError(f"RoadWorks.start_m must start >= 30 m (room to change lanes), got {self.start_m}")
        if self.taper_m <= 0 or self.cone_spacing_m <= 0:
            raise ValueError("RoadWorks.taper_m and cone_spacing_m must be > 0")
        if self.lane_m < self.start_m[1] + self.taper_m + self.length_m[1] + 10.0:
            raise ValueError(f"RoadWorks.lane_m ({self.lane_m}) must hold start, taper and length (+ 10 m)")


@dataclass
class Closure:
    """One closed stretch: lane ``lane_fid`` from ``start_m`` to ``end_m`` (lane-local), ``free_fid`` beside it,
    entered from connector ``entry_fid``."""

    lane_fid: int
    free_fid: int
    entry_fid: int
    start_m: float
    end_m: float


def choose_closure(m: SynthMap, rng: np.random.Generator, cfg: RoadWorks) -> Optional[Closure]:
    """A closure on a lane entered without light or stop sign, >= ``lane_m`` long, nearly straight (lane changes
    there are smooth) with a lane beside it; None when the town has none."""
    entry = entry_into_long_lane(m, rng, cfg.lane_m, LANE_CHANGE_MAX_CURVATURE)
    if entry is None:
        return None
    lane = m.lane_connectors[entry].entry_lane_fid
    free = [f for f in m.adjacent_lanes(lane) if f is not None]
    start = float(rng.uniform(*cfg.start_m))
    end = start + cfg.taper_m + float(rng.uniform(*cfg.length_m))
    return Closure(lane, free[int(rng.integers(len(free)))], entry, start,
                   min(end, m.lanes[lane].length_m - 10.0))


def works_objects(m: SynthMap, closure: Closure, cfg: RoadWorks) -> List[Tuple[str, Tuple[float, float, float],
                                                                                 float, float, float]]:
    """The static objects of a closure: (category, (length, width, height), x, y, yaw). Cones run from the closed
    lane's outer edge at ``start_m`` to its edge towards the free lane at ``start_m + taper_m`` (a straight taper in
    lane-local coordinates), then along that edge to ``end_m``; a barrier stands across the lane behind the taper."""
    lane = m.lanes[closure.lane_fid]
    towards_free = 1.0 if m.adjacent_lanes(closure.lane_fid)[0] == closure.free_fid else -1.0  # +1: free on the left
    edge = 0.5 * lane.width_m - CONE_INSET_M
    out = []
    s = closure.start_m
    while s <= closure.end_m + 1e-9:
        u = min(1.0, (s - closure.start_m) / cfg.taper_m)
        lateral = towards_free * edge * (2.0 * u - 1.0)  # outer edge -> the free lane's side
        p, h = planar.point_at_arc_length(lane.baseline, s)
        xy = p + lateral * geo.left_normal(h)
        out.append(("traffic_cone", CONE_SIZE_M, float(xy[0]), float(xy[1]), h))
        s += cfg.cone_spacing_m
    p, h = planar.point_at_arc_length(lane.baseline, min(closure.start_m + cfg.taper_m + 2.0, closure.end_m))
    out.append(("barrier", BARRIER_SIZE_M, float(p[0]), float(p[1]), planar.wrap_angle_float(h + 0.5 * math.pi)))
    return out
