"""5-leg and offset (staggered) junctions of the town generator (``TownConfig.five_leg_prob`` / ``stagger_prob``,
the ``junctions`` world family): arms at the drawn angles, split phasing, the offset between the two T-junctions,
side roads on opposite sides, determinism, and the devkit's map API on such a town. The generic validity checks
run on the family's towns in ``tests/synth/test_families.py``."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from nuplan_pidimt.synth import map_model as mm
from nuplan_pidimt.synth.maps import geometry as geo
from nuplan_pidimt.synth.maps.build import MAPS_JSON_NAME, write_maps
from nuplan_pidimt.synth.maps.families import FAMILIES, TRAIN_FAMILIES, TownConfig, build_town, family_town
from nuplan_pidimt.synth.traffic.world import connector_conflicts

from tests.helpers.synth import tree_digest

BLOCK_M = 170.0
STRAIGHT = dict(block_m=(BLOCK_M, BLOCK_M), node_jitter_m=0.0, arm_jitter_deg=0.0, merge_split_prob=0.0,
                midblock_crosswalk_prob=0.0, skew_setback_power=1.5, connect_lane_graph=True)


def _arm_dirs_deg(m: mm.SynthMap, inter: mm.Intersection):
    """Outward arm directions [deg, 0-360) of a junction, from its approach lanes' end headings."""
    return sorted(math.degrees(geo.end_heading(m.lanes[m.roadblocks[rb].lane_fids[0]].baseline) + math.pi) % 360.0
                  for rb in inter.approach_roadblock_fids)


def _gaps(dirs):
    return sorted((dirs[(k + 1) % len(dirs)] - dirs[k]) % 360.0 for k in range(len(dirs)))


@pytest.fixture(scope="module")
def five_leg_town():
    return build_town("us-ma-boston", 2, TownConfig(nx=4, ny=4, five_leg_prob=1.0, **STRAIGHT))


def test_five_leg_junction_has_five_arms_at_the_drawn_angles(five_leg_town):
    m = five_leg_town
    five = [i for i in m.intersections.values() if i.kind == "signalised" and len(i.approach_roadblock_fids) == 5]
    assert len(five) == 2  # the two ends of the one diagonal of a 4 x 4 lattice's inner cell
    origin = np.array([mm.CITY_FRAMES["us-ma-boston"].origin_x_m, mm.CITY_FRAMES["us-ma-boston"].origin_y_m])
    cells = sorted(tuple(np.round((np.array(i.center_xy) - origin) / BLOCK_M).astype(int)) for i in five)
    assert cells in ([(1, 1), (2, 2)], [(1, 2), (2, 1)])
    for inter in five:
        dirs = _arm_dirs_deg(m, inter)
        # the lattice arms at 0, 90, 180, 270 deg and the diagonal bisecting two of them: gaps 45, 45, 90, 90, 90
        np.testing.assert_allclose(_gaps(dirs), [45.0, 45.0, 90.0, 90.0, 90.0], atol=0.5)
        diagonal = next(d for d in dirs if min(d % 90.0, 90.0 - d % 90.0) > 10.0)  # the arm off the lattice axes
        assert min(abs(diagonal - q) for q in (45.0, 135.0, 225.0, 315.0)) < 0.5
        # from the diagonal no movement is straight: two arms at 45 deg, two at 135 deg (left / right each)
        diag_rb = next(rb for rb in inter.approach_roadblock_fids
                       if abs((math.degrees(geo.end_heading(m.lanes[m.roadblocks[rb].lane_fids[0]].baseline))
                               + 180.0 - diagonal + 180.0) % 360.0 - 180.0) < 1.0)
        turns = sorted(m.lane_connectors[c].turn_type for f in m.roadblocks[diag_rb].lane_fids
                       for c in m.lanes[f].successor_fids if m.lane_connectors[c].turn_type != mm.TURN_UTURN)
        assert mm.TURN_STRAIGHT not in turns and turns.count(mm.TURN_LEFT) >= 2 and turns.count(mm.TURN_RIGHT) >= 2


def test_five_leg_split_phasing(five_leg_town):
    m = five_leg_town
    conflicts = connector_conflicts(m)
    for inter in m.intersections.values():
        if len(inter.approach_roadblock_fids) != 5:
            continue
        phases = inter.traffic_light_phases
        assert len(phases) == 5  # the opposite pair: through+right, left+U; then one phase per other arm
        assert sorted(c for p in phases for c in p) == sorted(inter.connector_fids)
        approaches = [{m.lanes[m.lane_connectors[c].exit_lane_fid].roadblock_fid for c in p} for p in phases]
        assert [len(a) for a in approaches] == [2, 2, 1, 1, 1]
        for p in phases[2:]:  # one approach's movements never cross each other
            assert not any(b in conflicts.get(a, ()) for a in p for b in p
                           if m.lane_connectors[a].exit_lane_fid != m.lane_connectors[b].exit_lane_fid)


@pytest.fixture(scope="module")
def offset_town():
    return build_town("us-nv-las-vegas-strip", 5,
                      TownConfig(nx=5, ny=3, stagger_prob=1.0, stagger_offset_m=(60.0, 60.0), **STRAIGHT))


def test_offset_junction_pairs_at_the_drawn_offset(offset_town):
    m = offset_town
    tees = [i for i in m.intersections.values() if i.kind == "tee"]
    # 8 border T-junctions of a 5 x 3 lattice + two of its three inner junctions, split in two; the last one stays
    # a signalised 4-way junction (a town keeps at least one)
    assert len(tees) == 8 + 4
    assert [len(i.approach_roadblock_fids) for i in m.intersections.values() if i.kind == "signalised"] == [4]
    pairs = [(a, b) for a in tees for b in tees if a.fid < b.fid
             and abs(math.dist(a.center_xy, b.center_xy) - 60.0) < 1e-6]
    assert len(pairs) == 2
    for a, b in pairs:
        d = np.subtract(b.center_xy, a.center_xy)
        assert min(abs(d[0]), abs(d[1])) < 1e-6  # along one lattice axis
        stems = []
        for inter in (a, b):
            assert len(inter.approach_roadblock_fids) == 3
            signed = [rb for rb in inter.approach_roadblock_fids
                      if any(m.lane_connectors[c].stop_sign_fids for f in m.roadblocks[rb].lane_fids
                             for c in m.lanes[f].successor_fids)]
            assert len(signed) == 1  # the side road stops, the through road does not
            stems.append(geo.unit(geo.end_heading(m.lanes[m.roadblocks[signed[0]].lane_fids[0]].baseline) + math.pi))
        axis = d / np.linalg.norm(d)
        # across the through road (slanted towards the neighbour junctions, which may be offset themselves: the
        # side roads run from 30 m off the lattice line to the neighbours' halves, atan((30 + 30) / 280) = 12 deg)
        assert abs(np.dot(stems[0], axis)) < math.sin(math.radians(13.0))
        assert abs(np.dot(stems[1], axis)) < math.sin(math.radians(13.0))
        assert np.dot(stems[0], stems[1]) < -0.9  # on opposite sides: a staggered crossing
        # the link road: a lane leaving one junction that ends at the other, as long as the offset less set-backs
        link = [ln for ln in m.lanes.values()
                if math.dist(ln.baseline[0], a.center_xy) < 40.0 and math.dist(ln.baseline[-1], b.center_xy) < 40.0]
        assert link and all(5.0 < ln.length_m < 60.0 for ln in link)
        # crossing the through road from one side road to the other: turn, link, turn
        start = m.roadblocks[next(rb for rb in a.approach_roadblock_fids if rb in m.roadblocks and any(
            m.lane_connectors[c].stop_sign_fids for f in m.roadblocks[rb].lane_fids
            for c in m.lanes[f].successor_fids))].lane_fids[0]
        assert any(m.route_lanes(start, ln.fid) for ln in link)


def test_junction_knobs_validated_and_default_draws_nothing():
    with pytest.raises(ValueError, match="stagger_offset_m"):
        TownConfig(stagger_offset_m=(30.0, 40.0))
    with pytest.raises(ValueError, match="five_leg_prob"):
        TownConfig(five_leg_prob=1.5)
    with pytest.raises(ValueError, match="drop_inner_edge_prob"):
        TownConfig(drop_inner_edge_prob=0.3, stagger_prob=0.5)
    assert "junctions" in TRAIN_FAMILIES and not FAMILIES["junctions"].held_out
    m = build_town("us-ma-boston", 2, TownConfig(nx=4, ny=4, **STRAIGHT))
    assert max(len(i.approach_roadblock_fids) for i in m.intersections.values()) == 4


def test_junctions_family_same_seed_same_bytes(tmp_path):
    roots = []
    for k, seed in enumerate((3, 3, 4)):
        root = str(tmp_path / f"j{k}")
        write_maps(root, [family_town("junctions", "sg-one-north", seed)])
        roots.append(tree_digest(root))
    assert roots[0] == roots[1] != roots[2]


@pytest.mark.devkit
def test_devkit_opens_five_leg_and_offset_junctions(tmp_path, five_leg_town, offset_town):
    pytest.importorskip("nuplan")
    from nuplan.common.actor_state.state_representation import Point2D
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer as L
    from nuplan.common.maps.nuplan_map.map_factory import NuPlanMapFactory, get_maps_db

    root = str(tmp_path / "maps")
    write_maps(root, [five_leg_town, offset_town])
    for town in (five_leg_town, offset_town):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            api = NuPlanMapFactory(get_maps_db(root, MAPS_JSON_NAME)).build_map_from_name(town.location)
            api.initialize_all_layers()
        for inter in town.intersections.values():
            got = api.get_map_object(str(inter.fid), L.INTERSECTION)
            assert got is not None
            assert api.is_in_layer(Point2D(*inter.center_xy), L.DRIVABLE_AREA)
        for fid, conn in town.lane_connectors.items():
            got = api.get_map_object(str(fid), L.LANE_CONNECTOR)
            assert got is not None and int(got.outgoing_edges[0].id) == conn.entry_lane_fid
            assert int(got.incoming_edges[0].id) == conn.exit_lane_fid
        for sp in town.spawn_points[::53]:
            lane = api.get_one_map_object(Point2D(sp.x_m, sp.y_m), L.LANE)
            assert lane is not None and int(lane.id) == sp.lane_fid
