"""Route plans for simulated drivers: lane-graph walks with lane changes where the route needs them.

A plan is a list of :class:`~nuplan_pidimt.synth.traffic.world.Leg`; each leg is a graph-connected chain of
lanes and connectors, and leg k+1 starts on a lane beside leg k's last lane (a lane change). A change is
planned when the turn the driver wants is only available from the neighbouring lane ("needed"), or, with a
small probability, voluntarily. Changes are only planned on long, nearly straight lanes, where the simulator's
lateral blend is smooth.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from nuplan_pidimt.synth.map_model import TURN_LEFT, TURN_RIGHT, TURN_STRAIGHT, TURN_UTURN, SynthMap
from nuplan_pidimt.synth.traffic.world import (  # noqa: F401  (re-exported: planning's lane-change rules)
    LANE_CHANGE_MAX_CURVATURE, LANE_CHANGE_MIN_LANE_M, Leg, lane_max_curvature)

def usable_connectors(m: SynthMap, lane_fid: int, light_connectors: set, allow_uturn: bool = False) -> List[int]:
    """Connectors leaving ``lane_fid`` a driver may take (no always-red ones, no U-turns unless allowed)."""
    out = []
    for c in m.lanes[lane_fid].successor_fids:
        conn = m.lane_connectors[c]
        if conn.turn_type == TURN_UTURN and not allow_uturn:
            continue
        if conn.intersection_fid is not None:
            inter = m.intersections.get(conn.intersection_fid)
            if inter is not None and inter.signalised and c not in light_connectors:
                continue
        out.append(c)
    return out


def plan_route(m: SynthMap, start_fid: int, start_s_m: float, min_length_m: float, rng: np.random.Generator,
               light_connectors: set, turn_weights: Optional[Dict[str, float]] = None,
               p_voluntary_change: float = 0.0, p_needed_change: float = 0.5,
               forced_next: Optional[Dict[int, int]] = None, avoid_revisits: bool = False,
               blocked: Optional[Dict[int, Tuple[float, float]]] = None) -> Tuple[List[Leg], Dict[int, float]]:
    """Walk the lane graph from ``start_fid`` until ``min_length_m`` [m] are planned (or a dead end).

    :param forced_next: lane fid -> connector to take when the walk reaches that lane (no change there).
    :param avoid_revisits: never enter a lane the plan already holds while another connector is left (long plans:
        the simulator's paths look other vehicles up by lane, once per lane).
    :param blocked: lane fid -> (start, end) lane-local arc lengths [m] closed by road works: a plan reaching such a
        lane before its works changes to a free lane beside it (from where it enters the lane on; no draw).
    :return: (legs, change_start) where change_start[k] is the lane-local arc length on leg k's last lane from
        which the change to leg k+1 may begin.
    """
    weights = turn_weights or {TURN_STRAIGHT: 1.0, TURN_LEFT: 1.0, TURN_RIGHT: 1.0}
    legs: List[Leg] = [Leg([start_fid])]
    change_start: Dict[int, float] = {}
    length = m.lane_or_connector(start_fid).length_m - start_s_m
    cur = start_fid
    guard = 0
    while length < min_length_m and guard < 200:
        guard += 1
        if cur in m.lane_connectors:
            cur = m.lane_connectors[cur].entry_lane_fid
            legs[-1].fids.append(cur)
            length += m.lanes[cur].length_m
            continue
        if forced_next and cur in forced_next:
            nxt = int(forced_next[cur])
            legs[-1].fids.append(nxt)
            length += m.lane_connectors[nxt].length_m
            cur = nxt
            continue
        lane_s_here = start_s_m if cur == start_fid and len(legs) == 1 and len(legs[0].fids) == 1 else 0.0
        # a lane change (for road works ahead, for a turn, or voluntary) may start a new leg here
        cur, options = _change_lanes(m, rng, cur, lane_s_here, legs, change_start, light_connectors, weights,
                                     p_voluntary_change, p_needed_change, blocked)
        if avoid_revisits:
            seen = {f for leg in legs for f in leg.fids}
            options = [c for c in options if m.lane_connectors[c].entry_lane_fid not in seen] or options
        if not options:
            break
        nxt = _draw_connector(m, rng, options, weights)
        legs[-1].fids.append(nxt)
        length += m.lane_connectors[nxt].length_m
        cur = nxt
    return legs, change_start


def _change_lanes(m: SynthMap, rng: np.random.Generator, cur: int, lane_s_here: float, legs: List[Leg],
                  change_start: Dict[int, float], light_connectors: set, weights: Dict[str, float],
                  p_voluntary_change: float, p_needed_change: float,
                  blocked: Optional[Dict[int, Tuple[float, float]]]) -> Tuple[int, List[int]]:
    """On lane ``cur`` (reached at ``lane_s_here`` [m]): change to the lane beside it for road works ahead, else
    draw a lane change (needed for a turn only the neighbour has, or voluntary); a change appends a leg to
    ``legs`` and its start to ``change_start``.

    :return: (the lane the plan goes on from, the connectors it may take there: after a drawn change those of
        the turns only the new lane has, where there are any).
    """
    options = usable_connectors(m, cur, light_connectors)
    free = _free_lane_before_works(m, cur, lane_s_here, blocked, light_connectors)
    if free is not None:  # road works ahead on this lane: change to the lane beside it as soon as possible
        change_start[len(legs) - 1] = lane_s_here
        legs.append(Leg([free]))
        return free, usable_connectors(m, free, light_connectors)
    lane = m.lanes[cur]
    my_turns = {m.lane_connectors[c].turn_type for c in options}
    change_to = _draw_lane_change(m, rng, cur, lane_s_here, my_turns, light_connectors, weights,
                                  p_voluntary_change, p_needed_change)
    if change_to is None:
        return cur, options
    change_start[len(legs) - 1] = lane_s_here + 0.15 * (lane.length_m - lane_s_here)
    legs.append(Leg([change_to]))
    options = usable_connectors(m, change_to, light_connectors)
    my_turns_new = {m.lane_connectors[c].turn_type for c in options}
    new_only = [c for c in options if m.lane_connectors[c].turn_type in my_turns_new - my_turns]
    return change_to, new_only or options


def _free_lane_before_works(m: SynthMap, cur: int, lane_s_here: float,
                            blocked: Optional[Dict[int, Tuple[float, float]]], light_connectors: set
                            ) -> Optional[int]:
    """The lane beside ``cur`` to change to when road works lie ahead on ``cur`` (lanes that lead on first);
    None when there are none ahead, or no free lane beside it."""
    works = blocked.get(cur) if blocked else None
    if works is None or not lane_s_here < works[0]:
        return None
    free = sorted((f for f in m.adjacent_lanes(cur) if f is not None and f not in blocked),
                  key=lambda f: not usable_connectors(m, f, light_connectors))  # lanes that lead on first
    return free[0] if free else None


def _draw_lane_change(m: SynthMap, rng: np.random.Generator, cur: int, lane_s_here: float, my_turns: set,
                      light_connectors: set, weights: Dict[str, float], p_voluntary_change: float,
                      p_needed_change: float) -> Optional[int]:
    """The lane beside ``cur`` to change to, drawn: with ``p_needed_change`` one offering a wanted turn that
    ``cur`` (turns ``my_turns``) lacks, else with ``p_voluntary_change`` any; None for none (or where a change
    does not fit: short or bent lanes)."""
    lane = m.lanes[cur]
    can_change = (lane.length_m - lane_s_here >= LANE_CHANGE_MIN_LANE_M
                  and lane_max_curvature(m, cur) <= LANE_CHANGE_MAX_CURVATURE)
    neighbours = [f for f in m.adjacent_lanes(cur) if f is not None] if can_change else []
    neighbours = [f for f in neighbours if usable_connectors(m, f, light_connectors)]
    if not neighbours:
        return None
    for nb in neighbours:
        nb_turns = {m.lane_connectors[c].turn_type for c in usable_connectors(m, nb, light_connectors)}
        extra = [t for t in nb_turns - my_turns if weights.get(t, 0.0) > 0]
        if extra and rng.random() < p_needed_change:
            return nb
    if rng.random() < p_voluntary_change:
        return neighbours[int(rng.integers(len(neighbours)))]
    return None


def _draw_connector(m: SynthMap, rng: np.random.Generator, options: List[int], weights: Dict[str, float]) -> int:
    """One of the connectors ``options``, drawn with the weights of their turn types (uniform where all are 0)."""
    w = np.array([weights.get(m.lane_connectors[c].turn_type, 0.0) for c in options], dtype=np.float64)
    if w.sum() <= 0:
        w = np.ones(len(options))
    return int(options[int(rng.choice(len(options), p=w / w.sum()))])


def entry_into_long_lane(m: SynthMap, rng: np.random.Generator, min_length_m: float, max_curvature: float,
                         fastest: bool = False) -> Optional[int]:
    """A connector, drawn from ``rng``, into a lane >= ``min_length_m`` long, bent at most ``max_curvature``
    [1/m], with a lane beside it (on the town's fastest such lanes when ``fastest``), that is entered without a
    light or stop sign (a vehicle started some way before it arrives when planned); straight connectors first, never
    a U-turn. None when the town has no such lane."""
    lanes = [f for f in sorted(m.lanes) if m.lanes[f].length_m >= min_length_m
             and any(a is not None for a in m.adjacent_lanes(f)) and lane_max_curvature(m, f) <= max_curvature]
    if fastest and lanes:
        top = max(m.lanes[f].speed_limit_mps for f in lanes)
        lanes = [f for f in lanes if m.lanes[f].speed_limit_mps >= 0.85 * top]

    def entry(f: int) -> Optional[int]:
        free = sorted((m.lane_connectors[c].turn_type != TURN_STRAIGHT, c) for c in m.lanes[f].predecessor_fids
                      if m.lane_connectors[c].turn_type != TURN_UTURN and not m.lane_connectors[c].stop_sign_fids
                      and not m.intersections[m.lane_connectors[c].intersection_fid].signalised)
        return free[0][1] if free else None

    options = [f for f in lanes if entry(f) is not None]
    if not options:
        return None
    return entry(options[int(rng.integers(len(options)))])


def plan_length_m(m: SynthMap, legs: Sequence[Leg], start_s_m: float) -> float:
    total = -start_s_m
    for leg in legs:
        for k, fid in enumerate(leg.fids):
            if leg is not legs[0] and k == 0:
                continue  # a lane change runs beside the previous lane, not after it
            total += m.lane_or_connector(fid).length_m
    return total
