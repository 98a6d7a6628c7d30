"""Synthetic generator helpers: the digest of the files written, and a hand-built straight road (no junction)
with its world, ego and cars."""
from __future__ import annotations

import hashlib
import os

import numpy as np

from nuplan_pidimt.synth import map_model as mm
from nuplan_pidimt.synth.benchmark import MANIFEST_NAME
from nuplan_pidimt.synth.maps import families as fam
from nuplan_pidimt.synth.maps import geometry as geo
from nuplan_pidimt.synth.traffic.world import (EGO_HEIGHT_M, EGO_LENGTH_M, EGO_REAR_AXLE_TO_CENTER_M, EGO_WIDTH_M,
                                               DriverParams, Leg, SimVehicle, World)

LIMIT_MPS = 25.0  # speed limit of the straight road [m/s]


def tree_digest(root: str) -> str:
    """sha256 over (relative path, bytes) of every file under ``root`` in sorted order, the manifest of what was
    written excepted (added after the digests in ``tests/synth/test_families.py`` were taken); the synth
    tests' one digest."""
    h = hashlib.sha256()
    for d, _, names in sorted(os.walk(root)):
        for n in sorted(names):
            p = os.path.join(d, n)
            if os.path.relpath(p, root) == MANIFEST_NAME:
                continue
            h.update(os.path.relpath(p, root).encode())
            with open(p, "rb") as f:
                h.update(f.read())
    return h.hexdigest()


def straight_road(length_m: float = 2000.0, lanes: int = 2, width_m: float = 3.5):
    """One roadblock of ``lanes`` parallel straight lanes along +x (no junction); lane fids leftmost first."""
    m = mm.SynthMap("straight", "us-ma-boston", "t", 32619)
    b = fam._Builder(m, width_m, 1.0)
    cl = geo.straight(np.array([0.0, 0.0]), 0.0, length_m, 1.0)
    c_off, b_off = fam._lane_offsets(lanes, width_m, 0.0)
    _, fids = b.roadblock([geo.offset(cl, o) for o in c_off], [geo.offset(cl, o) for o in b_off], LIMIT_MPS)
    return m, fids


def make_world(m):
    """The traffic world on map ``m`` (random generator seeded 0, no light states, no warm-up, no vehicles yet)."""
    return World(m, np.random.default_rng(0), {}, 0)


def add_ego(w, lane, s_m, v_mps, **params):
    """Put the ego (nuPlan's Pacifica) on ``lane`` at station ``s_m`` [m] and speed ``v_mps``; driver ``params``
    override its defaults."""
    p = dict(speed_factor=0.95, headway_s=1.5, min_gap_m=3.0, jerk_max_mps3=2.0, jerk_emergency_mps3=3.5)
    p.update(params)
    ego = SimVehicle(w, 0, "vehicle", EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M, [Leg([lane])], s_m, v_mps,
                     DriverParams(**p), is_ego=True, ref_to_center_m=EGO_REAR_AXLE_TO_CENTER_M)
    w.vehicles.append(ego)
    return ego


def add_car(w, lane, s_m, v_mps, **params):
    """Put a 4.6 m car on ``lane`` at station ``s_m`` [m] and speed ``v_mps`` with driver ``params``."""
    veh = SimVehicle(w, len(w.vehicles), "vehicle", 4.6, 1.9, 1.5, [Leg([lane])], s_m, v_mps,
                     DriverParams(**params))
    w.vehicles.append(veh)
    return veh


def lane_s_m(veh):
    """The station [m] of ``veh`` on its current lane."""
    return veh.occupancy()[0][1]
