"""Devkit-free route correction over a plain roadblock graph (PDM-Closed style: tuplan_garage, Dauner et al.).

A nuPlan route is a list of roadblock / roadblock-connector ids (``scene.roadblock_ids``). Logged routes have
three known defects that break route lanes and centerlines:

* **off-route start** - the ego starts in a roadblock that is not on the route (e.g. a parallel roadblock or the
  connector just before the route's first entry);
* **gaps** - two consecutive route entries are not connected (a connector is missing);
* **loops** - a roadblock appears more than once (the route revisits itself).

:func:`correct_route` fixes them with breadth-first searches on a :class:`RoadblockGraph` (successor lists
keyed by id). It never imports the devkit: :mod:`nuplan_pidimt.nuplan.feature_builder` builds the graph from the
map API. The algorithm, in numbered steps:

1. **Start.** If none of the ego's candidate roadblocks is on the route, BFS from each candidate (in the given
   preference order) to the nearest route roadblock within ``max_search_depth`` edges, prepend that path and drop
   the route entries before the one reached. If the ego is on the route, drop the entries before its roadblock.
2. **Gaps.** For consecutive entries ``a, b`` with ``b`` not a successor of ``a``, insert the shortest path
   ``a -> ... -> b`` (at most ``max_search_depth`` edges). When no path exists the gap is kept (the route is
   best-effort, never invented).
3. **Loops.** When an id reappears, the cycle between its two occurrences is removed (keep the first, continue
   after the second).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Set, Tuple


@dataclass(frozen=True)
class RoadblockGraph:
    """Directed roadblock graph: ``successors[id]`` = ids reachable in one step (outgoing edges).

    Ids missing from ``successors`` are treated as dead ends (no outgoing edges known).
    """

    successors: Mapping[str, Tuple[str, ...]] = field(default_factory=dict)

    @staticmethod
    def from_edges(edges: Iterable[Tuple[str, str]]) -> "RoadblockGraph":
        """Build from ``(from_id, to_id)`` pairs (duplicates are merged, order of first appearance kept)."""
        succ: Dict[str, List[str]] = {}
        for a, b in edges:
            lst = succ.setdefault(str(a), [])
            if str(b) not in lst:
                lst.append(str(b))
        return RoadblockGraph({k: tuple(v) for k, v in succ.items()})

    def next_of(self, roadblock_id: str) -> Tuple[str, ...]:
        return tuple(self.successors.get(roadblock_id, ()))


@dataclass(frozen=True)
class RouteCorrectionConfig:
    """Search limits of :func:`correct_route`."""

    max_search_depth: int = 8  # [edges] longest path inserted at the start or into a gap

    def __post_init__(self) -> None:
        if self.max_search_depth < 1:
            raise ValueError(f"RouteCorrectionConfig.max_search_depth must be >= 1, got {self.max_search_depth}")


def shortest_path(graph: RoadblockGraph, sources: Sequence[str], targets: Set[str],
                  max_depth: int) -> Optional[List[str]]:
    """BFS from ``sources`` (in order; ties go to the earlier source) to the nearest id in ``targets``.

    :returns: the path ``[source, ..., target]`` (a single id when a source is a target), or None when no target
        is reachable within ``max_depth`` edges.
    """
    parent: Dict[str, Optional[str]] = {}
    depth: Dict[str, int] = {}
    queue: deque = deque()
    for s in sources:
        if s not in parent:
            parent[s], depth[s] = None, 0
            queue.append(s)
    while queue:
        node = queue.popleft()
        if node in targets:
            path = [node]
            while parent[path[-1]] is not None:
                path.append(parent[path[-1]])  # type: ignore[arg-type]
            return path[::-1]
        if depth[node] >= max_depth:
            continue
        for nxt in graph.next_of(node):
            if nxt not in parent:
                parent[nxt], depth[nxt] = node, depth[node] + 1
                queue.append(nxt)
    return None


def remove_loops(route: Sequence[str]) -> List[str]:
    """Cut every cycle: when an id reappears, drop everything after its first occurrence up to the repeat.

    ``[a, b, c, b, d]`` -> ``[a, b, d]``; ``[a, b, a, b, c]`` -> ``[a, b, c]``.
    """
    out: List[str] = []
    index: Dict[str, int] = {}
    for rid in route:
        if rid in index:
            cut = index[rid]
            for dropped in out[cut + 1:]:
                index.pop(dropped, None)
            del out[cut + 1:]
        else:
            index[rid] = len(out)
            out.append(rid)
    return out


def fill_gaps(route: Sequence[str], graph: RoadblockGraph, max_depth: int) -> List[str]:
    """Insert the shortest connecting path between consecutive, unconnected entries (kept as-is if none)."""
    if not route:
        return []
    out = [route[0]]
    for b in route[1:]:
        a = out[-1]
        if b == a:
            continue  # a duplicated consecutive entry is not a gap
        if b not in graph.next_of(a):
            path = shortest_path(graph, [a], {b}, max_depth)
            if path is not None:
                out.extend(path[1:-1])
        out.append(b)
    return out


def correct_route(route_ids: Sequence[str], start_candidates: Sequence[str], graph: RoadblockGraph,
                  cfg: RouteCorrectionConfig = RouteCorrectionConfig()) -> List[str]:
    """Route correction: fix an off-route start, fill gaps, remove loops (see the module docstring's steps).

    :param route_ids: the scenario's route roadblock / roadblock-connector ids, in driving order.
    :param start_candidates: roadblocks that contain the ego at the current step, most plausible first (e.g.
        ordered by heading alignment); may be empty (then the start is left as given).
    :param graph: successor lists of the roadblocks around the ego and along the route.
    :returns: the corrected route (a new list). Empty input with no candidate gives an empty route.
    """
    route = [str(r) for r in route_ids]
    candidates = [str(c) for c in start_candidates]
    # 3. (first pass) loops: a looping route would make step 1 pick the wrong occurrence
    route = remove_loops(route)

    # 1. start
    if candidates:
        on_route = [c for c in candidates if c in route]
        if on_route:
            route = route[route.index(on_route[0]):]
        elif route:
            path = shortest_path(graph, candidates, set(route), cfg.max_search_depth)
            if path is not None:
                route = path[:-1] + route[route.index(path[-1]):]
            else:
                route = [candidates[0]] + route  # keep the ego's roadblock first; the gap step may connect it
        else:
            route = [candidates[0]]

    # 2. gaps
    route = fill_gaps(route, graph, cfg.max_search_depth)
    # 3. loops (filled gaps may have re-introduced an id)
    return remove_loops(route)
