"""World families of the synthetic town generator: every family's towns pass the same validity checks as the
default towns, their measured geometry lies in the family's ranges, same seed -> same map, the held-out ``gen``
split, and the default benchmark's bytes are unchanged (digests computed with the code before families existed).
"""
from __future__ import annotations

import json
import math
import os
import sqlite3
import warnings

import numpy as np
import pytest
import yaml

from nuplan_pidimt.synth import map_model as mm
from nuplan_pidimt.synth.benchmark import generate_benchmark
from nuplan_pidimt.synth.cli import main, parse_split_sizes
from nuplan_pidimt.synth.maps import geometry as geo
from nuplan_pidimt.synth.maps.build import MAPS_JSON_NAME, write_maps
from nuplan_pidimt.synth.maps.families import (FAMILIES, GEN_FAMILIES, TRAIN_FAMILIES, check_families,
                                               default_maps, family_maps, family_town)
from nuplan_pidimt.synth.scenarios import LogConfig
from nuplan_pidimt.synth.tags import CHALLENGE_TYPES

from tests.helpers.synth import tree_digest
# The default towns' checks, run here on every family's towns (pytest collects them with this module's `town`).
from tests.helpers.town_checks import (  # noqa: F401  (collected as tests of this module)
    test_boundaries_consistent_and_shared, test_connectors_meet_their_lanes_end_to_end,
    test_coordinates_in_city_utm_frame, test_drivable_area_covers_lanes_and_connectors_with_margin,
    test_lane_graph_has_no_dead_ends_and_long_routes, test_lanes_and_roadblocks_do_not_overlap,
    test_phases_are_conflict_free_in_opposing_groups, test_polygons_valid_and_fids_unique,
    test_route_search_reaches_every_lane, test_spawn_points_on_their_lanes,
    test_traffic_handedness)

SMALL = LogConfig(duration_s=30.0, warmup_s=2.0, num_scenes=10)
SEEDS = (0, 1)

# Measured geometry each family must stay in: neighbouring junction-arm angles [deg] (4-leg junctions; 3-leg ones
# only their smallest gap), lane widths [m], lanes per direction, speed limits [km/h].
EXPECTED = {
    "grid": dict(arm_deg=(78, 102), width=(3.3, 3.8), lanes=(1, 2), kmh=(40, 57)),
    "arterial": dict(arm_deg=(75, 105), width=(3.4, 3.9), lanes=(1, 4), kmh=(40, 90)),
    "curvy": dict(arm_deg=(65, 115), width=(2.9, 3.5), lanes=(1, 2), kmh=(20, 50)),
    "skewed": dict(arm_deg=(45, 135), width=(3.0, 3.8), lanes=(1, 3), kmh=(30, 60)),
    "junctions": dict(arm_deg=(40, 110), width=(3.1, 3.7), lanes=(1, 2), kmh=(30, 60)),
    "skewed_arterial": dict(arm_deg=(50, 130), width=(3.7, 4.0), lanes=(1, 4), kmh=(50, 110)),
    "twisty_skewed": dict(arm_deg=(40, 140), width=(2.7, 3.0), lanes=(1, 2), kmh=(20, 50)),
}

# sha256 over (relative path, bytes) of every file written, computed with the original generator (git HEAD
# before world families were added): the default maps of seed 0, and a tiny default benchmark.
DEFAULT_MAPS_SEED0_SHA = "2276fe9e5cfdc9bc59266407f18395d6294bba1c75c586f4f5cf1c2335de480a"
TINY_BENCH_SEED1_SHA = "8e4df425b329c2fa17be2289a4c62f3bbe4831caa05deb7452b72f675285e5ca"


_TOWNS = [(f, s) for f in FAMILIES if f != "grid" for s in SEEDS]


@pytest.fixture(scope="module", params=_TOWNS, ids=lambda t: f"{t[0]}-{t[1]}")
def town(request) -> mm.SynthMap:
    family, seed = request.param
    m = family_town(family, mm.LOCATIONS[seed % len(mm.LOCATIONS)], seed)
    m.family = family  # for the checks below
    return m


def _arm_gaps_deg(m: mm.SynthMap, inter: mm.Intersection):
    """Outward arm directions of a junction, from the end headings of its approach lanes; gaps between
    neighbouring arms [deg]."""
    angs = sorted((geo.end_heading(m.lanes[m.roadblocks[rb].lane_fids[0]].baseline) + math.pi) % (2 * math.pi)
                  for rb in inter.approach_roadblock_fids)
    return [math.degrees((angs[(k + 1) % len(angs)] - angs[k]) % (2 * math.pi)) for k in range(len(angs))]


def test_family_turn_radii_are_drivable(town):
    """Kerb turns >= 8 m (the devkit's LQR tracker), crossing turns >= 10 m, straight movements (incl. tapers on
    bends) >= 20 m (10 m in bendy families), lanes >= 30 m or the family's bend radius."""
    cfg = FAMILIES[town.family].config
    bendy = cfg.bend_prob > 0
    floors = {mm.TURN_STRAIGHT: 10.0 if bendy else 20.0, mm.TURN_LEFT: 10.0, mm.TURN_RIGHT: 8.0,
              mm.TURN_UTURN: 3.3}
    for c in town.lane_connectors.values():
        if town.intersections[c.intersection_fid].kind == "carpark_access":
            assert geo.min_radius_m(c.baseline) > 8.0
            continue
        assert geo.min_radius_m(c.baseline) > floors[c.turn_type], (c.fid, c.turn_type)
    lane_floor = min(30.0, cfg.bend_min_radius_m) - 0.5 if bendy else 30.0
    for ln in town.lanes.values():
        assert geo.min_radius_m(ln.baseline) > lane_floor, ln.fid


def test_family_signals_stop_lines_and_crosswalks(town):
    """As the default towns' check, without their fixed junction count (3- and 4-leg junctions here)."""
    for inter in town.intersections.values():
        if inter.kind == "signalised":
            phased = [c for p in inter.traffic_light_phases for c in p]
            assert sorted(phased) == sorted(inter.connector_fids)  # every connector in exactly one phase
            for c in inter.connector_fids:
                for s in town.lane_connectors[c].traffic_light_stop_line_fids:
                    stop = town.stop_polygons[s]
                    assert stop.stop_type == mm.STOP_TRAFFIC_LIGHT and c in stop.connector_fids
                    assert stop.polygon.intersects(town.lane_connectors[c].polygon)
                assert town.lane_connectors[c].traffic_light_stop_line_fids
        else:
            assert not inter.traffic_light_phases
        if inter.kind == "tee":
            signed = [c for c in inter.connector_fids if town.lane_connectors[c].stop_sign_fids]
            assert 2 <= len(signed) < len(inter.connector_fids)
    arms = sum(len(i.approach_roadblock_fids) for i in town.intersections.values() if i.kind == "signalised")
    junction_cw = [cw for cw in town.crosswalks.values() if not all(f in town.lanes for f in cw.crossed_lane_fids)]
    assert len(junction_cw) == arms  # one per arm of every signalised junction
    for cw in town.crosswalks.values():
        assert cw.crossed_lane_fids
        assert all(town.lane_or_connector(f).polygon.intersects(cw.polygon) for f in cw.crossed_lane_fids)


def test_family_geometry_in_range(town):
    exp = EXPECTED[town.family]
    lo, hi = exp["arm_deg"]
    for inter in town.intersections.values():
        if inter.kind not in ("signalised", "tee"):
            continue
        gaps = _arm_gaps_deg(town, inter)
        assert len(gaps) in ((3, 4, 5) if town.family == "junctions" else (3, 4))
        assert min(gaps) >= lo, (inter.fid, gaps)
        if len(gaps) >= 4:
            assert max(gaps) <= hi, (inter.fid, gaps)
    widths = {round(ln.width_m, 6) for ln in town.lanes.values()}
    assert len(widths) == 1 and exp["width"][0] <= widths.pop() <= exp["width"][1]
    counts = [len(rb.lane_fids) for rb in town.roadblocks.values()
              if not any(f in cp.aisle_lane_fids for cp in town.carpark_areas.values() for f in rb.lane_fids)]
    assert exp["lanes"][0] <= min(counts) and max(counts) <= exp["lanes"][1]
    kmh = [ln.speed_limit_mps * 3.6 for ln in town.lanes.values() if ln.speed_limit_mps > 6.0]  # not the aisle
    assert exp["kmh"][0] - 0.5 <= min(kmh) and max(kmh) <= exp["kmh"][1] + 0.5


def test_families_draw_their_variety():
    """Over a few towns each family shows what it is for (bends, skew, 3-leg junctions, wide fast roads)."""
    def towns(family, n=3):
        return [family_town(family, mm.LOCATIONS[s % 4], s) for s in range(n)]

    for family in ("curvy", "twisty_skewed"):
        ms = towns(family)
        lanes = [ln for m in ms for ln in m.lanes.values()]
        assert min(geo.min_radius_m(ln.baseline) for ln in lanes) < 25.0  # tight bends
        assert max(ln.length_m for ln in lanes if geo.min_radius_m(ln.baseline) < 100.0) > 250.0  # long curved
    for family in ("skewed", "twisty_skewed"):
        gaps = [g for m in towns(family) for i in m.intersections.values() if i.kind == "signalised"
                for g in _arm_gaps_deg(m, i)]
        assert min(gaps) < 70.0 and max(gaps) > 110.0
        arms = [len(i.approach_roadblock_fids) for m in towns(family, 6) for i in m.intersections.values()
                if i.kind == "signalised"]
        assert 3 in arms and 4 in arms  # 3-leg signalised junctions
    fast = [ln.speed_limit_mps for m in towns("skewed_arterial") for ln in m.lanes.values()]
    assert max(fast) * 3.6 > 105.0
    wide = [len(rb.lane_fids) for m in towns("arterial") + towns("skewed_arterial") for rb in m.roadblocks.values()]
    assert max(wide) == 4
    tapers = [sum(i.kind == "taper" for i in m.intersections.values()) for m in towns("arterial")]
    grid_tapers = [sum(i.kind == "taper" for i in m.intersections.values()) for m in default_maps(0)]
    assert np.mean(tapers) > 2 * np.mean(grid_tapers)  # lane drops / merges / splits more frequent


def test_family_same_seed_same_map_bytes(tmp_path):
    for family in ("curvy", "twisty_skewed"):
        roots = []
        for k, seed in enumerate((5, 5, 6)):
            root = str(tmp_path / f"{family}-{k}")
            write_maps(root, [family_town(family, "us-ma-boston", seed)])
            roots.append(tree_digest(root))
        assert roots[0] == roots[1] and roots[0] != roots[2]


def test_family_registry_and_checks():
    assert set(TRAIN_FAMILIES).isdisjoint(GEN_FAMILIES) and GEN_FAMILIES and "grid" in TRAIN_FAMILIES
    assert all(FAMILIES[f].held_out for f in GEN_FAMILIES)
    assert check_families(["curvy", "grid"], held_out=False) == ("curvy", "grid")
    with pytest.raises(ValueError, match="unknown world family"):
        check_families(["loopy"], held_out=False)
    with pytest.raises(ValueError, match="held out"):
        check_families(["twisty_skewed"], held_out=False)
    with pytest.raises(ValueError, match="training family"):
        check_families(["curvy"], held_out=True)
    maps = family_maps(2, ("curvy", "arterial"))
    assert [m.name.split("-")[0] for m in maps] == ["curvy", "arterial", "curvy", "arterial"]


def test_default_maps_bytes_unchanged(tmp_path):
    root = str(tmp_path / "m")
    write_maps(root, default_maps(0))
    assert tree_digest(root) == DEFAULT_MAPS_SEED0_SHA
    root2 = str(tmp_path / "m2")
    write_maps(root2, family_maps(0, ("grid",)))
    assert tree_digest(root2) == DEFAULT_MAPS_SEED0_SHA


def test_default_benchmark_bytes_unchanged(tmp_path):
    out = str(tmp_path / "b")
    generate_benchmark(out, seed=1, split_sizes={"val": 2}, log_config=SMALL, workers=1)
    assert tree_digest(out) == TINY_BENCH_SEED1_SHA
    assert not os.path.exists(os.path.join(out, "maps_gen"))


@pytest.fixture(scope="module")
def gen_bench(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("gen_bench"))
    res = generate_benchmark(out, seed=4, split_sizes={"val": 1, "gen": 3}, log_config=SMALL, workers=1,
                             families=("curvy", "skewed"))
    return out, res


def test_gen_split_layout(gen_bench):
    out, res = gen_bench
    assert set(res) == {"val", "gen"} and len(res["gen"].scenarios) == 3
    gen_json = json.load(open(os.path.join(out, "maps_gen", MAPS_JSON_NAME + ".json")))
    train_json = json.load(open(os.path.join(out, "maps", MAPS_JSON_NAME + ".json")))
    assert sorted(gen_json) == sorted(mm.LOCATIONS)
    assert all(gen_json[loc]["version"] != train_json[loc]["version"] for loc in mm.LOCATIONS)
    dbs = sorted(f[:-3] for f in os.listdir(os.path.join(out, "nuplan-v1.1", "splits", "gen")))
    assert dbs == sorted(res["gen"].logs)
    for log_name in dbs:
        con = sqlite3.connect(os.path.join(out, "nuplan-v1.1", "splits", "gen", log_name + ".db"))
        (map_version,) = con.execute("SELECT map_version FROM log").fetchone()
        assert map_version in gen_json
    flt = yaml.safe_load(open(os.path.join(out, "config", "scenario_filter", "synth_gen.yaml")))
    assert flt["scenario_types"] == list(CHALLENGE_TYPES) and sorted(flt["log_names"]) == dbs
    builder = yaml.safe_load(open(os.path.join(out, "config", "scenario_builder", "synth_gen.yaml")))
    assert builder["data_root"].endswith("nuplan-v1.1/splits/gen")
    assert builder["map_root"].endswith("/maps_gen")
    summary = json.load(open(os.path.join(out, "benchmark.json")))
    assert summary["splits"]["gen"]["num_scenarios"] == 3
    assert summary["families"] == ["curvy", "skewed"] and summary["gen_families"] == list(GEN_FAMILIES)
    assert sorted(summary["maps"]["gen"].values()) == sorted(GEN_FAMILIES * 2)


def test_gen_split_deterministic_and_stale_gen_removed(gen_bench, tmp_path):
    out, _ = gen_bench
    b = str(tmp_path / "b")
    generate_benchmark(b, seed=4, split_sizes={"val": 1, "gen": 3}, log_config=SMALL, workers=1,
                       families=("curvy", "skewed"))
    assert tree_digest(out) == tree_digest(b)
    generate_benchmark(b, seed=4, split_sizes={"val": 1}, log_config=SMALL, workers=1)  # no gen this time
    assert not os.path.exists(os.path.join(b, "maps_gen"))
    assert not os.path.exists(os.path.join(b, "config", "scenario_filter", "synth_gen.yaml"))


def test_cli_families_and_gen_arguments(tmp_path, capsys):
    assert parse_split_sizes("train=3,gen=42") == {"train": 3, "gen": 42}
    assert main(["--out", str(tmp_path / "x"), "--families", "twisty_skewed"]) == 2
    assert "held out" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "x"), "--families", "curvy", "--gen-families", "grid"]) == 2
    assert "training family" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "x"), "--gen-size", "-1"]) == 2
    with pytest.raises(ValueError, match="held out"):
        generate_benchmark(str(tmp_path / "y"), split_sizes={"val": 1}, families=("skewed_arterial",))


@pytest.mark.devkit
def test_devkit_loads_gen_map(tmp_path):
    """The devkit's map API opens a held-out family's town and finds its lanes, junctions and drivable area."""
    pytest.importorskip("nuplan")
    from nuplan.common.actor_state.state_representation import Point2D
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer as L
    from nuplan.common.maps.nuplan_map.map_factory import NuPlanMapFactory, get_maps_db

    towns = family_maps(3, GEN_FAMILIES, town_seeds=[31, 32, 33, 34])
    root = str(tmp_path / "maps_gen")
    write_maps(root, towns)
    for town in towns[:len(GEN_FAMILIES)]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            db = get_maps_db(root, MAPS_JSON_NAME)
            api = NuPlanMapFactory(db).build_map_from_name(town.location)
            api.initialize_all_layers()
        for fid, lane in town.lanes.items():
            got = api.get_map_object(str(fid), L.LANE)
            assert got is not None and len(got.outgoing_edges) == len(lane.successor_fids)
        for sp in town.spawn_points[::97]:
            p = Point2D(sp.x_m, sp.y_m)
            assert api.is_in_layer(p, L.DRIVABLE_AREA)
            lane = api.get_one_map_object(p, L.LANE)
            assert lane is not None and int(lane.id) == sp.lane_fid
            assert lane.outgoing_edges  # routes extend
        for inter in town.intersections.values():
            assert api.get_map_object(str(inter.fid), L.INTERSECTION) is not None
        for fid, conn in town.lane_connectors.items():
            got = api.get_map_object(str(fid), L.LANE_CONNECTOR)
            assert got is not None and int(got.outgoing_edges[0].id) == conn.entry_lane_fid
