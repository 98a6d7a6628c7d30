"""Simulated logs: determinism, kinematic plausibility of every track, tags consistent with the situation."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from shapely.geometry import Point

from nuplan_pidimt.synth.logdb import FRAME_DT_S, read_log_db, write_log_db
from nuplan_pidimt.synth.scenarios import LogConfig, simulate_log
from nuplan_pidimt.synth.tags import (CHALLENGE_TYPES, ego_centre, ego_collisions, obb_overlap, track_arrays,
                                      valid_tag_frames)
from nuplan_pidimt.synth.traffic.lights import GREEN, RED, YELLOW, light_schedule

DT = FRAME_DT_S
CFG = LogConfig(duration_s=34.0, warmup_s=3.0, num_scenes=12)
FOCI = ("traversing_pickup_dropoff", "waiting_for_pedestrian_to_cross", "behind_long_vehicle", "changing_lane",
        "starting_left_turn", None)


@pytest.fixture(scope="module")
def maps():
    from nuplan_pidimt.synth.maps.families import default_maps
    return default_maps(0)


@pytest.fixture(scope="module")
def logs(maps, tmp_path_factory):
    out = []
    d = tmp_path_factory.mktemp("logs")
    for k, focus in enumerate(FOCI):
        m = maps[k % len(maps)]
        log, rec, tags = simulate_log(m, f"synth_t_{k}", 1000 + k, CFG, focus=focus)
        path = str(d / f"synth_t_{k}.db")
        write_log_db(path, log)
        out.append((m, log, rec, tags, read_log_db(path)))
    return out


def test_same_seed_same_log(maps, tmp_path):
    a, _, ta = simulate_log(maps[1], "synth_det", 7, CFG)
    b, _, tb = simulate_log(maps[1], "synth_det", 7, CFG)
    np.testing.assert_array_equal(a.ego.x_m, b.ego.x_m)
    assert [(t.frame, t.type) for t in ta] == [(t.frame, t.type) for t in tb]
    write_log_db(str(tmp_path / "a.db"), a)
    write_log_db(str(tmp_path / "b.db"), b)
    assert open(tmp_path / "a.db", "rb").read() == open(tmp_path / "b.db", "rb").read()
    c, _, _ = simulate_log(maps[1], "synth_det", 8, CFG)
    assert not np.array_equal(a.ego.x_m, c.ego.x_m)


def test_ego_kinematics_consistent_and_comfortable(logs):
    for m, _, _, _, db in logs:
        e = db.ego
        # positions agree with the logged body-frame speed along the heading (rear axle, no side slip)
        step = np.hypot(np.diff(e.x_m), np.diff(e.y_m))
        v_mid = 0.5 * (e.vx_mps[1:] + e.vx_mps[:-1])
        assert np.max(np.abs(step / DT - v_mid)) < 0.15
        heading_of_motion = np.arctan2(np.diff(e.y_m), np.diff(e.x_m))
        moving = step > 0.05
        yaw_mid = e.yaw_rad[:-1] + 0.5 * ((np.diff(e.yaw_rad) + np.pi) % (2 * np.pi) - np.pi)
        dh = (heading_of_motion - yaw_mid + np.pi) % (2 * np.pi) - np.pi
        assert np.max(np.abs(dh[moving])) < 0.05
        assert np.all(e.vx_mps >= 0.0) and np.max(e.vx_mps) < 17.0
        assert np.all(e.vy_mps == 0.0)
        # the devkit's comfort bounds (lon accel [-4.05, 2.40], |lat| 4.89, |yaw rate| 0.95, |yaw accel| 1.93)
        assert e.ax_mps2.min() >= -4.05 and e.ax_mps2.max() <= 2.40
        assert np.max(np.abs(e.ay_mps2)) <= 4.89
        assert np.max(np.abs(e.yaw_rate_rps)) <= 0.95
        yaw_acc = np.diff(e.yaw_rate_rps) / DT
        yaw_rate_fd = ((np.diff(e.yaw_rad) + np.pi) % (2 * np.pi) - np.pi) / DT
        assert np.max(np.abs(yaw_rate_fd - 0.5 * (e.yaw_rate_rps[1:] + e.yaw_rate_rps[:-1]))) < 0.05
        assert np.max(np.abs(yaw_acc)) <= 1.93
        jerk = np.diff(e.ax_mps2) / DT
        assert np.max(np.abs(jerk)) <= 4.13  # the devkit bound on |lon jerk| (the expert brakes with <= 3.5)
        assert np.percentile(np.abs(jerk), 99) <= 4.13
        # lateral acceleration and yaw rate agree (a_lat = v * yaw_rate)
        np.testing.assert_allclose(e.ay_mps2, e.vx_mps * e.yaw_rate_rps, atol=1e-9)
        # the ego stays on the drivable surface
        cen = ego_centre(db)
        da = m.drivable_area
        assert all(da.contains(Point(x, y)) for x, y in cen[::20])


def test_every_track_is_kinematically_plausible(logs):
    for _, _, _, _, db in logs:
        for t in db.tracks:
            if t.frames.size < 3:
                continue
            speed = np.hypot(t.vx_mps, t.vy_mps)
            limit = {"vehicle": 17.0, "bicycle": 8.0, "pedestrian": 2.5}.get(t.category, 0.0)
            assert speed.max() <= limit + 1e-9, t.category
            contiguous = np.diff(t.frames) == 1
            step = np.hypot(np.diff(t.x_m), np.diff(t.y_m))[contiguous]
            v_mid = 0.5 * (speed[1:] + speed[:-1])[contiguous]
            tol = 0.5 if t.category == "pedestrian" else 0.3  # pedestrians stop at the kerb within a frame
            assert np.max(np.abs(step / DT - v_mid), initial=0.0) < tol, t.category
            if t.category in ("vehicle", "bicycle"):
                acc = np.diff(speed)[contiguous] / DT
                assert np.max(np.abs(acc), initial=0.0) <= 4.2
                yaw_rate = ((np.diff(t.yaw_rad) + np.pi) % (2 * np.pi) - np.pi)[contiguous] / DT
                assert np.max(np.abs(yaw_rate), initial=0.0) <= 1.2
                # velocity points along the heading
                moving = speed > 0.5
                vel_heading = np.arctan2(t.vy_mps, t.vx_mps)
                err = (vel_heading - t.yaw_rad + np.pi) % (2 * np.pi) - np.pi
                assert np.max(np.abs(err[moving]), initial=0.0) < 1e-6
            elif t.category == "pedestrian":
                yaw_rate = ((np.diff(t.yaw_rad) + np.pi) % (2 * np.pi) - np.pi)[contiguous] / DT
                assert np.max(np.abs(yaw_rate), initial=0.0) <= 1.25
            else:
                assert speed.max() == 0.0 and np.ptp(t.x_m) == 0.0


def test_no_ego_collision_in_tagged_windows(logs):
    hz = int(round(1 / DT))
    for _, _, _, _, db in logs:
        coll = ego_collisions(db)
        for tag in db.tags:
            assert not coll[max(0, tag.frame - 5 * hz): tag.frame + 20 * hz].any()


def _ahead(db, i, max_lon, max_lat=1.8, categories=("vehicle", "bicycle")):
    present, x, y, yaw, sp = track_arrays(db, db.num_frames)
    e = db.ego
    c, s = math.cos(e.yaw_rad[i]), math.sin(e.yaw_rad[i])
    out = []
    for j, t in enumerate(db.tracks):
        if not present[j, i] or t.category not in categories:
            continue
        dx, dy = x[j, i] - e.x_m[i], y[j, i] - e.y_m[i]
        lon, lat = dx * c + dy * s, -dx * s + dy * c
        if 0 < lon < max_lon and abs(lat) < max_lat:
            out.append((j, lon, sp[j, i]))
    return out


@dataclass
class _Tagged:
    """One tag of a written log and what its check reads: the ego's heading change over the next 8 s [rad], the
    dense track arrays and the ego box centres."""

    m: object
    db: object
    tag: object
    hz: int
    turn: float
    present: np.ndarray
    x: np.ndarray
    y: np.ndarray
    cen: np.ndarray

    @property
    def i(self) -> int:
        return self.tag.frame

    @property
    def e(self):
        return self.db.ego

    def vehicles_within_20_m(self) -> int:
        d2 = (self.x[:, self.i] - self.cen[self.i, 0]) ** 2 + (self.y[:, self.i] - self.cen[self.i, 1]) ** 2
        return int(np.sum(self.present[:, self.i] & (d2 < 400.0)))


def _left_turn(c: _Tagged) -> None:
    assert c.turn > 0.6


def _right_turn(c: _Tagged) -> None:
    assert c.turn < -0.6


def _straight_at_light(c: _Tagged) -> None:
    assert abs(c.turn) < 0.5 and c.db.lights


def _high_speed(c: _Tagged) -> None:
    assert c.e.vx_mps[c.i] > 9.0


def _low_speed(c: _Tagged) -> None:
    assert 0.3 < c.e.vx_mps[c.i] < 1.2


def _high_lateral_acceleration(c: _Tagged) -> None:
    assert abs(c.e.ay_mps2[c.i]) >= 1.5


def _stationary_in_traffic(c: _Tagged) -> None:
    assert c.e.vx_mps[c.i] < 0.1
    assert c.vehicles_within_20_m() >= 3


def _near_multiple_vehicles(c: _Tagged) -> None:
    assert c.e.vx_mps[c.i] > 3.0 and c.vehicles_within_20_m() >= 3


def _behind_lead(c: _Tagged) -> None:
    leads = _ahead(c.db, c.i, 40.0)
    assert leads
    if c.tag.type == "behind_long_vehicle":
        assert any(c.db.tracks[j].length_m >= 8.0 for j, _, _ in leads)
    assert c.tag.agent_track in [j for j, _, _ in leads]


def _stopping_with_lead(c: _Tagged) -> None:
    later = c.e.vx_mps[c.i:c.i + 6 * c.hz]
    assert later.min() < 0.3 and c.e.ax_mps2[c.i] < -0.5
    j_stop = c.i + int(np.argmax(later < 0.3))
    assert _ahead(c.db, j_stop, 25.0)


def _waiting_for_pedestrian(c: _Tagged) -> None:
    assert c.e.vx_mps[c.i] < 0.5
    assert _ahead(c.db, c.i, 20.0, 6.0, categories=("pedestrian",))


def _in_car_park(c: _Tagged) -> None:
    assert c.e.vx_mps[c.i] > 0.5
    assert any(cp.polygon.contains(Point(c.e.x_m[c.i], c.e.y_m[c.i])) for cp in c.m.carpark_areas.values())


def _changing_lane(c: _Tagged) -> None:
    # the ego ends up about one lane width to the side of where it would have been
    e, i = c.e, c.i
    j = min(i + 5 * c.hz, c.db.num_frames - 1)
    dx, dy = e.x_m[j] - e.x_m[i], e.y_m[j] - e.y_m[i]
    lat = -dx * math.sin(e.yaw_rad[i]) + dy * math.cos(e.yaw_rad[i])
    assert 2.0 < abs(lat) < 5.5


# what the situation at a tag of each type must show
_TAG_CHECKS = {
    "starting_left_turn": _left_turn,
    "starting_right_turn": _right_turn,
    "starting_straight_traffic_light_intersection_traversal": _straight_at_light,
    "high_magnitude_speed": _high_speed,
    "low_magnitude_speed": _low_speed,
    "high_lateral_acceleration": _high_lateral_acceleration,
    "stationary_in_traffic": _stationary_in_traffic,
    "near_multiple_vehicles": _near_multiple_vehicles,
    "following_lane_with_lead": _behind_lead,
    "behind_long_vehicle": _behind_lead,
    "stopping_with_lead": _stopping_with_lead,
    "waiting_for_pedestrian_to_cross": _waiting_for_pedestrian,
    "traversing_pickup_dropoff": _in_car_park,
    "changing_lane": _changing_lane,
}


def test_tags_consistent_with_the_situation(logs):
    assert set(_TAG_CHECKS) == set(CHALLENGE_TYPES)
    hz = int(round(1 / DT))
    seen = set()
    for m, _, _, _, db in logs:
        e = db.ego
        valid = valid_tag_frames(db, len(db.scenes))
        present, x, y, _, _ = track_arrays(db, db.num_frames)
        cen = ego_centre(db)
        for tag in db.tags:
            i, ty = tag.frame, tag.type
            seen.add(ty)
            assert ty in CHALLENGE_TYPES and valid[i]
            turn = (e.yaw_rad[min(i + 8 * hz, db.num_frames - 1)] - e.yaw_rad[i] + np.pi) % (2 * np.pi) - np.pi
            _TAG_CHECKS[ty](_Tagged(m, db, tag, hz, turn, present, x, y, cen))
    assert len(seen) >= 6, seen


def test_lights_cycle_without_conflicts(maps):
    m = maps[0]
    rng = np.random.default_rng(3)
    lights = light_schedule(m, 2400, 0.05, rng)
    assert lights
    for inter in m.intersections.values():
        if not inter.signalised:
            continue
        phases = inter.traffic_light_phases
        states = np.stack([np.min([lights[c] for c in p], axis=0) for p in phases])
        # at most one phase is not red at any time; every phase goes green -> yellow -> red
        assert np.all(np.sum(states != RED, axis=0) <= 1)
        for row in states:
            change = np.nonzero(np.diff(row))[0]
            for k in change:
                a, b = row[k], row[k + 1]
                assert (a, b) in ((GREEN, YELLOW), (YELLOW, RED), (RED, GREEN))
        for c in inter.connector_fids:
            if c in lights:
                assert set(np.unique(lights[c])) <= {GREEN, YELLOW, RED}


def test_box_overlap_hand_computed():
    z = np.zeros(1)
    # two 4 x 2 boxes, 3.9 m apart along x: overlap; 4.1 m: none; rotated 90 deg at 3.1 m: overlap (2 + 1 > 3.1)
    assert obb_overlap(z, z, z, z + 4, z + 2, z + 3.9, z, z, z + 4, z + 2)[0]
    assert not obb_overlap(z, z, z, z + 4, z + 2, z + 4.1, z, z, z + 4, z + 2)[0]
    assert obb_overlap(z, z, z, z + 4, z + 2, z + 2.9, z, z + np.pi / 2, z + 4, z + 2)[0]
    assert not obb_overlap(z, z, z, z + 4, z + 2, z + 3.1, z, z + np.pi / 2, z + 4, z + 2)[0]
