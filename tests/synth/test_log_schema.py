"""Log DB writer: the devkit ORM's schema, tokens, pickles, timestamps, determinism (no devkit needed)."""
from __future__ import annotations

import math
import pickle
import sqlite3

import numpy as np
import pytest

from nuplan_pidimt.synth.logdb import (CATEGORIES, FRAME_DT_US, EgoLog, LogData, SceneSpec, TagSpec, TrackLog,
                                       make_token, read_log_db, write_log_db)

# Column names and declared types of the devkit ORM (nuplan/database/nuplan_db_orm/*.py, SQLAlchemy on SQLite).
EXPECTED = {
    "category": [("token", "BLOB"), ("name", "VARCHAR(64)"), ("description", "TEXT")],
    "log": [("token", "BLOB"), ("vehicle_name", "VARCHAR(64)"), ("date", "VARCHAR(64)"), ("timestamp", "INTEGER"),
            ("logfile", "VARCHAR(64)"), ("location", "VARCHAR(64)"), ("map_version", "VARCHAR(64)")],
    "camera": [("token", "BLOB"), ("log_token", "BLOB"), ("channel", "VARCHAR(64)"), ("model", "VARCHAR(64)"),
               ("translation", "BLOB"), ("rotation", "BLOB"), ("intrinsic", "BLOB"), ("distortion", "BLOB"),
               ("width", "INTEGER"), ("height", "INTEGER")],
    "ego_pose": [("token", "BLOB"), ("timestamp", "INTEGER")] + [(c, "FLOAT") for c in (
        "x", "y", "z", "qw", "qx", "qy", "qz", "vx", "vy", "vz", "acceleration_x", "acceleration_y",
        "acceleration_z", "angular_rate_x", "angular_rate_y", "angular_rate_z")] + [("epsg", "INTEGER"),
                                                                                    ("log_token", "BLOB")],
    "lidar": [("token", "BLOB"), ("log_token", "BLOB"), ("channel", "VARCHAR(64)"), ("model", "VARCHAR(64)"),
              ("translation", "BLOB"), ("rotation", "BLOB")],
    "track": [("token", "BLOB"), ("category_token", "BLOB"), ("width", "FLOAT"), ("length", "FLOAT"),
              ("height", "FLOAT")],
    "image": [("token", "BLOB"), ("next_token", "BLOB"), ("prev_token", "BLOB"), ("ego_pose_token", "BLOB"),
              ("camera_token", "BLOB"), ("filename_jpg", "VARCHAR(128)"), ("timestamp", "INTEGER")],
    "scene": [("token", "BLOB"), ("log_token", "BLOB"), ("name", "TEXT"), ("goal_ego_pose_token", "BLOB"),
              ("roadblock_ids", "TEXT")],
    "lidar_pc": [("token", "BLOB"), ("next_token", "BLOB"), ("prev_token", "BLOB"), ("ego_pose_token", "BLOB"),
                 ("lidar_token", "BLOB"), ("scene_token", "BLOB"), ("filename", "VARCHAR(128)"),
                 ("timestamp", "INTEGER")],
    "lidar_box": [("token", "BLOB"), ("lidar_pc_token", "BLOB"), ("track_token", "BLOB"), ("next_token", "BLOB"),
                  ("prev_token", "BLOB")] + [(c, "FLOAT") for c in (
                      "x", "y", "z", "width", "length", "height", "vx", "vy", "vz", "yaw", "confidence")],
    "scenario_tag": [("token", "BLOB"), ("lidar_pc_token", "BLOB"), ("type", "TEXT"),
                     ("agent_track_token", "BLOB")],
    "traffic_light_status": [("token", "BLOB"), ("lidar_pc_token", "BLOB"), ("lane_connector_id", "INTEGER"),
                             ("status", "VARCHAR(8)")],
}


def tiny_log(n: int = 40) -> LogData:
    t = np.arange(n) * 0.05
    yaw = 0.3 + 0.01 * t
    ego = EgoLog(x_m=100.0 + 5.0 * t, y_m=200.0 + 0.5 * t, yaw_rad=yaw, vx_mps=np.full(n, 5.0),
                 vy_mps=np.zeros(n), ax_mps2=np.zeros(n), ay_mps2=np.full(n, 0.05), yaw_rate_rps=np.full(n, 0.01))
    car = TrackLog("vehicle", 1.9, 4.6, 1.6, np.arange(5, 30), 120.0 + np.arange(25) * 0.25, np.full(25, 201.0),
                   np.zeros(25), np.full(25, 5.0), np.zeros(25))
    cone = TrackLog("traffic_cone", 0.4, 0.4, 0.7, np.arange(n), np.full(n, 110.0), np.full(n, 195.0),
                    np.zeros(n), np.zeros(n), np.zeros(n))
    scenes = [SceneSpec(f"scene-{k}", 8 * k, 8 * (k + 1), n - 1, ["11", "12"]) for k in range(5)]
    return LogData(log_name="synth_test_log", map_version="us-nv-las-vegas-strip", ego=ego,
                   start_timestamp_us=1_625_000_000_000_000, tracks=[car, cone], scenes=scenes,
                   tags=[TagSpec(20, "following_lane_with_lead", 0), TagSpec(24, "high_magnitude_speed")],
                   lights={77: np.array([0] * 10 + [1] * 10 + [2] * 20)})


@pytest.fixture(scope="module")
def db_path(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("logdb") / "synth_test_log.db")
    write_log_db(path, tiny_log())
    return path


def test_all_orm_tables_and_columns(db_path):
    con = sqlite3.connect(db_path)
    tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert tables == set(EXPECTED)
    for table, cols in EXPECTED.items():
        info = con.execute(f"PRAGMA table_info({table})").fetchall()
        assert [(r[1], r[2]) for r in info] == cols, table
        assert [r[1] for r in info if r[5]] == ["token"], f"{table} primary key"
    assert con.execute("SELECT COUNT(*) FROM camera").fetchone()[0] == 0
    assert con.execute("SELECT COUNT(*) FROM image").fetchone()[0] == 0


def test_tokens_are_8_byte_blobs_and_deterministic(db_path):
    con = sqlite3.connect(db_path)
    for table in ("log", "ego_pose", "lidar_pc", "lidar_box", "track", "scene", "scenario_tag", "category"):
        for (tok,) in con.execute(f"SELECT token FROM {table}"):
            assert isinstance(tok, bytes) and len(tok) == 8
    first = con.execute("SELECT token FROM lidar_pc ORDER BY timestamp").fetchone()[0]
    assert first == make_token("synth_test_log", "lidar_pc", 0)
    n_tok = con.execute("SELECT COUNT(DISTINCT token) FROM lidar_box").fetchone()[0]
    assert n_tok == 25 + 40


def test_frames_links_and_pickles(db_path):
    con = sqlite3.connect(db_path)
    rows = con.execute("SELECT token, next_token, prev_token, timestamp, ego_pose_token FROM lidar_pc "
                       "ORDER BY timestamp").fetchall()
    ts = np.array([r[3] for r in rows])
    assert np.all(np.diff(ts) == FRAME_DT_US)
    assert rows[0][2] is None and rows[-1][1] is None
    for a, b in zip(rows[:-1], rows[1:]):
        assert a[1] == b[0] and b[2] == a[0]
    ep_ts = dict(con.execute("SELECT token, timestamp FROM ego_pose"))
    assert all(ep_ts[r[4]] == r[3] for r in rows)
    trans, rot, channel = con.execute("SELECT translation, rotation, channel FROM lidar").fetchone()
    assert pickle.loads(trans) == [0.0, 0.0, 0.0] and pickle.loads(rot) == [1.0, 0.0, 0.0, 0.0]
    assert channel == "MergedPointCloud"
    names = {r[0] for r in con.execute("SELECT name FROM category")}
    assert names == set(CATEGORIES)
    # lidar_box chain of one track follows time
    boxes = con.execute("SELECT lb.token, lb.next_token, lb.prev_token FROM lidar_box AS lb INNER JOIN lidar_pc "
                        "AS lp ON lp.token = lb.lidar_pc_token WHERE lb.track_token = ? ORDER BY lp.timestamp",
                        (make_token("synth_test_log", "track", 0),)).fetchall()
    assert len(boxes) == 25 and boxes[0][2] is None and boxes[-1][1] is None
    assert all(a[1] == b[0] for a, b in zip(boxes[:-1], boxes[1:]))


def test_ego_quaternion_scene_and_light_values(db_path):
    con = sqlite3.connect(db_path)
    qw, qx, qy, qz, vx, epsg = con.execute("SELECT qw, qx, qy, qz, vx, epsg FROM ego_pose ORDER BY timestamp"
                                           ).fetchone()
    assert qx == 0.0 and qy == 0.0
    assert math.isclose(2 * math.atan2(qz, qw), 0.3, abs_tol=1e-12)
    assert vx == 5.0 and epsg == 32611
    names, rbs = zip(*con.execute("SELECT name, roadblock_ids FROM scene ORDER BY name"))
    assert len(names) == 5 and set(rbs) == {"11 12"}
    (map_version,) = con.execute("SELECT map_version FROM log").fetchone()
    assert map_version == "us-nv-las-vegas-strip"
    statuses = [r[0] for r in con.execute("SELECT tl.status FROM traffic_light_status AS tl INNER JOIN lidar_pc AS "
                                          "lp ON lp.token = tl.lidar_pc_token ORDER BY lp.timestamp")]
    assert statuses == ["green"] * 10 + ["yellow"] * 10 + ["red"] * 20
    assert {r[0] for r in con.execute("SELECT lane_connector_id FROM traffic_light_status")} == {77}


def test_round_trip(db_path):
    src = tiny_log()
    back = read_log_db(db_path)
    np.testing.assert_allclose(back.ego.x_m, src.ego.x_m)
    np.testing.assert_allclose(back.ego.yaw_rad, src.ego.yaw_rad, atol=1e-12)
    assert [t.category for t in back.tracks] == ["vehicle", "traffic_cone"]
    np.testing.assert_array_equal(back.tracks[0].frames, src.tracks[0].frames)
    assert [(t.frame, t.type, t.agent_track) for t in back.tags] == [(20, "following_lane_with_lead", 0),
                                                                   (24, "high_magnitude_speed", 0)]
    assert [s.goal_frame for s in back.scenes] == [39] * 5


def test_byte_identical(tmp_path):
    a, b = str(tmp_path / "a.db"), str(tmp_path / "b.db")
    write_log_db(a, tiny_log())
    write_log_db(b, tiny_log())
    assert open(a, "rb").read() == open(b, "rb").read()


def test_bad_input_is_named():
    log = tiny_log()
    log.scenes[1] = SceneSpec("overlap", 4, 16, None, [])
    with pytest.raises(ValueError, match="overlaps"):
        log.validate()
    with pytest.raises(ValueError, match="category"):
        TrackLog("truck", 1, 1, 1, np.arange(2), np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2))
    log = tiny_log()
    log.tags.append(TagSpec(99, "x"))
    with pytest.raises(ValueError, match="tag x frame 99"):
        log.validate()
