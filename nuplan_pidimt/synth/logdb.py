"""Writer for nuPlan log databases (SQLite) with the devkit ORM's full schema.

A log is described by plain arrays (:class:`LogData`) and written with the standard library's ``sqlite3`` only.
Every table of ``nuplan/database/nuplan_db_orm`` is created (camera and image stay empty), so both the
scenario builder's raw SQL queries and the ORM (``NuPlanDB``) read the file.

Conventions the devkit (v1.2.2) relies on:

* tokens are 8-byte BLOBs (:func:`make_token`), a function of (log name, table, row index): the same log
  name gives the same tokens, rows of a table never collide and different logs do not in practice;
* ``lidar_pc`` frames every 50 ms (20 Hz), timestamps in microseconds; ``ego_pose`` shares the frame timestamp;
* ``ego_pose`` is the rear axle in the map frame, orientation as a quaternion about z, velocities and
  accelerations in the body frame;
* ``lidar_box`` poses and velocities are in the map frame;
* ``lidar.translation`` / ``lidar.rotation`` are pickled lists (the ORM's ``SimplePickleType``);
* the file is byte-identical for identical input: fixed page size, no journal, no wall-clock value anywhere,
  rows inserted in a fixed order, ``VACUUM`` at the end.
"""
from __future__ import annotations

import hashlib
import math
import os
import pickle
import sqlite3
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

FRAME_DT_S = 0.05  # [s] lidar_pc spacing (20 Hz); the devkit hard-codes 0.05 s per frame
FRAME_DT_US = 50_000  # [us]

#: Category names of ``raw_mapping['global2local']`` in ``nuplan/database/utils/label/utils.py``.
CATEGORIES = ("vehicle", "bicycle", "pedestrian", "traffic_cone", "barrier", "czone_sign", "generic_object")

LIGHT_STATUSES = ("green", "yellow", "red", "unknown")

# The devkit ORM's schema (nuplan_db_orm/*.py, compiled by SQLAlchemy for SQLite), in dependency order.
SCHEMA_SQL = (
    """CREATE TABLE category (
\ttoken BLOB NOT NULL,
\tname VARCHAR(64),
\tdescription TEXT,
\tPRIMARY KEY (token)
)""",
    """CREATE TABLE log (
\ttoken BLOB NOT NULL,
\tvehicle_name VARCHAR(64),
\tdate VARCHAR(64),
\ttimestamp INTEGER,
\tlogfile VARCHAR(64),
\tlocation VARCHAR(64),
\tmap_version VARCHAR(64),
\tPRIMARY KEY (token)
)""",
    """CREATE TABLE camera (
\ttoken BLOB NOT NULL,
\tlog_token BLOB NOT NULL,
\tchannel VARCHAR(64),
\tmodel VARCHAR(64),
\ttranslation BLOB,
\trotation BLOB,
\tintrinsic BLOB,
\tdistortion BLOB,
\twidth INTEGER,
\theight INTEGER,
\tPRIMARY KEY (token),
\tFOREIGN KEY(log_token) REFERENCES log (token)
)""",
    """CREATE TABLE ego_pose (
\ttoken BLOB NOT NULL,
\ttimestamp INTEGER,
\tx FLOAT,
\ty FLOAT,
\tz FLOAT,
\tqw FLOAT,
\tqx FLOAT,
\tqy FLOAT,
\tqz FLOAT,
\tvx FLOAT,
\tvy FLOAT,
\tvz FLOAT,
\tacceleration_x FLOAT,
\tacceleration_y FLOAT,
\tacceleration_z FLOAT,
\tangular_rate_x FLOAT,
\tangular_rate_y FLOAT,
\tangular_rate_z FLOAT,
\tepsg INTEGER,
\tlog_token BLOB NOT NULL,
\tPRIMARY KEY (token),
\tFOREIGN KEY(log_token) REFERENCES log (token)
)""",
    """CREATE TABLE lidar (
\ttoken BLOB NOT NULL,
\tlog_token BLOB NOT NULL,
\tchannel VARCHAR(64),
\tmodel VARCHAR(64),
\ttranslation BLOB,
\trotation BLOB,
\tPRIMARY KEY (token),
\tFOREIGN KEY(log_token) REFERENCES log (token)
)""",
    """CREATE TABLE track (
\ttoken BLOB NOT NULL,
\tcategory_token BLOB NOT NULL,
\twidth FLOAT,
\tlength FLOAT,
\theight FLOAT,
\tPRIMARY KEY (token),
\tFOREIGN KEY(category_token) REFERENCES category (token)
)""",
    """CREATE TABLE image (
\ttoken BLOB NOT NULL,
\tnext_token BLOB,
\tprev_token BLOB,
\tego_pose_token BLOB NOT NULL,
\tcamera_token BLOB NOT NULL,
\tfilename_jpg VARCHAR(128),
\ttimestamp INTEGER,
\tPRIMARY KEY (token),
\tFOREIGN KEY(next_token) REFERENCES image (token),
\tFOREIGN KEY(prev_token) REFERENCES image (token),
\tFOREIGN KEY(ego_pose_token) REFERENCES ego_pose (token),
\tFOREIGN KEY(camera_token) REFERENCES camera (token)
)""",
    """CREATE TABLE scene (
\ttoken BLOB NOT NULL,
\tlog_token BLOB NOT NULL,
\tname TEXT,
\tgoal_ego_pose_token BLOB,
\troadblock_ids TEXT,
\tPRIMARY KEY (token),
\tFOREIGN KEY(log_token) REFERENCES log (token),
\tFOREIGN KEY(goal_ego_pose_token) REFERENCES ego_pose (token)
)""",
    """CREATE TABLE lidar_pc (
\ttoken BLOB NOT NULL,
\tnext_token BLOB,
\tprev_token BLOB,
\tego_pose_token BLOB NOT NULL,
\tlidar_token BLOB NOT NULL,
\tscene_token BLOB NOT NULL,
\tfilename VARCHAR(128),
\ttimestamp INTEGER,
\tPRIMARY KEY (token),
\tFOREIGN KEY(next_token) REFERENCES lidar_pc (token),
\tFOREIGN KEY(prev_token) REFERENCES lidar_pc (token),
\tFOREIGN KEY(ego_pose_token) REFERENCES ego_pose (token),
\tFOREIGN KEY(lidar_token) REFERENCES lidar (token),
\tFOREIGN KEY(scene_token) REFERENCES scene (token)
)""",
    """CREATE TABLE lidar_box (
\ttoken BLOB NOT NULL,
\tlidar_pc_token BLOB NOT NULL,
\ttrack_token BLOB,
\tnext_token BLOB,
\tprev_token BLOB,
\tx FLOAT,
\ty FLOAT,
\tz FLOAT,
\twidth FLOAT,
\tlength FLOAT,
\theight FLOAT,
\tvx FLOAT,
\tvy FLOAT,
\tvz FLOAT,
\tyaw FLOAT,
\tconfidence FLOAT,
\tPRIMARY KEY (token),
\tFOREIGN KEY(lidar_pc_token) REFERENCES lidar_pc (token),
\tFOREIGN KEY(track_token) REFERENCES track (token),
\tFOREIGN KEY(next_token) REFERENCES lidar_box (token),
\tFOREIGN KEY(prev_token) REFERENCES lidar_box (token)
)""",
    """CREATE TABLE scenario_tag (
\ttoken BLOB NOT NULL,
\tlidar_pc_token BLOB NOT NULL,
\ttype TEXT,
\tagent_track_token BLOB NOT NULL,
\tPRIMARY KEY (token),
\tFOREIGN KEY(lidar_pc_token) REFERENCES lidar_pc (token),
\tFOREIGN KEY(agent_track_token) REFERENCES track (token)
)""",
    """CREATE TABLE traffic_light_status (
\ttoken BLOB NOT NULL,
\tlidar_pc_token BLOB NOT NULL,
\tlane_connector_id INTEGER,
\tstatus VARCHAR(8),
\tPRIMARY KEY (token),
\tFOREIGN KEY(lidar_pc_token) REFERENCES lidar_pc (token)
)""",
)

# Indexes on the columns the scenario queries join on (the released nuPlan DBs carry similar ones).
INDEX_SQL = (
    "CREATE INDEX idx_lidar_pc_timestamp ON lidar_pc (timestamp)",
    "CREATE INDEX idx_lidar_pc_scene_token ON lidar_pc (scene_token)",
    "CREATE INDEX idx_lidar_box_lidar_pc_token ON lidar_box (lidar_pc_token)",
    "CREATE INDEX idx_lidar_box_track_token ON lidar_box (track_token)",
    "CREATE INDEX idx_scenario_tag_lidar_pc_token ON scenario_tag (lidar_pc_token)",
    "CREATE INDEX idx_traffic_light_status_lidar_pc_token ON traffic_light_status (lidar_pc_token)",
)

TABLES = ("category", "log", "camera", "ego_pose", "lidar", "track", "image", "scene", "lidar_pc", "lidar_box",
          "scenario_tag", "traffic_light_status")


_TOKEN_MULT = 0x9E3779B97F4A7C15  # odd: index -> index * mult is a bijection modulo 2^64
_BASE_CACHE: Dict[Tuple[str, str], int] = {}


def make_token(log_name: str, table: str, index: int) -> bytes:
    """Deterministic 8-byte token of row ``index`` of ``table`` in log ``log_name``.

    ``blake2b(log/table) + index * golden`` modulo 2^64, big-endian: distinct rows of one table never collide,
    other tables and logs get unrelated bases.
    """
    key = (log_name, table)
    base = _BASE_CACHE.get(key)
    if base is None:
        base = int.from_bytes(hashlib.blake2b(f"{log_name}/{table}".encode(), digest_size=8).digest(), "big")
        if len(_BASE_CACHE) > 4096:
            _BASE_CACHE.clear()
        _BASE_CACHE[key] = base
    return ((base + index * _TOKEN_MULT) & 0xFFFFFFFFFFFFFFFF).to_bytes(8, "big")


@dataclass
class EgoLog:
    """Ego rear-axle states, one row per frame (N frames). Velocities/accelerations in the body frame."""

    x_m: np.ndarray  # (N,) map frame
    y_m: np.ndarray  # (N,)
    yaw_rad: np.ndarray  # (N,)
    vx_mps: np.ndarray  # (N,) body-frame longitudinal speed [m/s]
    vy_mps: np.ndarray  # (N,) body-frame lateral speed [m/s]
    ax_mps2: np.ndarray  # (N,) body-frame longitudinal acceleration [m/s^2]
    ay_mps2: np.ndarray  # (N,) body-frame lateral acceleration [m/s^2]
    yaw_rate_rps: np.ndarray  # (N,) [rad/s]

    def __len__(self) -> int:
        return int(self.x_m.shape[0])


@dataclass
class TrackLog:
    """One tracked object: its category, box size and the frames it is observed in (map frame)."""

    category: str
    width_m: float
    length_m: float
    height_m: float
    frames: np.ndarray  # (M,) int, strictly increasing frame indices
    x_m: np.ndarray  # (M,) box centre
    y_m: np.ndarray  # (M,)
    yaw_rad: np.ndarray  # (M,)
    vx_mps: np.ndarray  # (M,) map-frame velocity [m/s]
    vy_mps: np.ndarray  # (M,)

    def __post_init__(self) -> None:
        if self.category not in CATEGORIES:
            raise ValueError(f"TrackLog.category must be one of {CATEGORIES}, got {self.category!r}")
        m = int(np.asarray(self.frames).shape[0])
        for name in ("x_m", "y_m", "yaw_rad", "vx_mps", "vy_mps"):
            if int(np.asarray(getattr(self, name)).shape[0]) != m:
                raise ValueError(f"TrackLog.{name} has {np.asarray(getattr(self, name)).shape[0]} rows, "
                                 f"frames has {m}")
        if m > 1 and np.any(np.diff(self.frames) <= 0):
            raise ValueError("TrackLog.frames must be strictly increasing")


@dataclass
class SceneSpec:
    """A scene: frames ``[start_frame, end_frame)``, a goal frame and the route's roadblock ids."""

    name: str
    start_frame: int
    end_frame: int
    goal_frame: Optional[int]
    roadblock_ids: Sequence[str]


@dataclass
class TagSpec:
    """A scenario tag on one frame; ``agent_track`` indexes :attr:`LogData.tracks` (-1: none)."""

    frame: int
    type: str
    agent_track: int = -1


@dataclass
class LogData:
    """Everything one log DB holds."""

    log_name: str
    map_version: str  # map location, e.g. 'us-nv-las-vegas-strip' (the devkit opens the map by this name)
    ego: EgoLog
    start_timestamp_us: int
    tracks: List[TrackLog] = field(default_factory=list)
    scenes: List[SceneSpec] = field(default_factory=list)
    tags: List[TagSpec] = field(default_factory=list)
    #: connector fid -> (N,) array of indices into LIGHT_STATUSES, one per frame
    lights: Dict[int, np.ndarray] = field(default_factory=dict)
    vehicle_name: str = "synth-0"
    epsg: int = 32611
    location: Optional[str] = None

    @property
    def num_frames(self) -> int:
        return len(self.ego)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first inconsistency."""
        n = self.num_frames
        if n < 2:
            raise ValueError(f"log {self.log_name}: needs >= 2 frames, got {n}")
        self._validate_scenes(n)
        self._validate_frame_refs(n)

    def _validate_scenes(self, n: int) -> None:
        """The scenes cover the ``n`` frames without overlap; their goal frames lie inside."""
        if not self.scenes:
            raise ValueError(f"log {self.log_name}: needs >= 1 scene")
        covered = np.zeros(n, dtype=bool)
        for scene in self.scenes:
            if not 0 <= scene.start_frame < scene.end_frame <= n:
                raise ValueError(f"log {self.log_name}: scene {scene.name} frames [{scene.start_frame}, "
                                 f"{scene.end_frame}) outside [0, {n})")
            if covered[scene.start_frame:scene.end_frame].any():
                raise ValueError(f"log {self.log_name}: scene {scene.name} overlaps another scene")
            covered[scene.start_frame:scene.end_frame] = True
            if scene.goal_frame is not None and not 0 <= scene.goal_frame < n:
                raise ValueError(f"log {self.log_name}: scene {scene.name} goal frame {scene.goal_frame} "
                                 f"outside [0, {n})")
        if not covered.all():
            raise ValueError(f"log {self.log_name}: frame {int(np.argmin(covered))} belongs to no scene")

    def _validate_frame_refs(self, n: int) -> None:
        """Tags, light states and tracks refer to frames (and tracks) that exist."""
        for tag in self.tags:
            if not 0 <= tag.frame < n:
                raise ValueError(f"log {self.log_name}: tag {tag.type} frame {tag.frame} outside [0, {n})")
            if not -1 <= tag.agent_track < len(self.tracks):
                raise ValueError(f"log {self.log_name}: tag {tag.type} agent_track {tag.agent_track} invalid")
        for fid, states in self.lights.items():
            if int(np.asarray(states).shape[0]) != n:
                raise ValueError(f"log {self.log_name}: light {fid} has {np.asarray(states).shape[0]} states, "
                                 f"expected {n}")
        for i, track in enumerate(self.tracks):
            if track.frames.size and (track.frames[0] < 0 or track.frames[-1] >= n):
                raise ValueError(f"log {self.log_name}: track {i} frames outside [0, {n})")


def _quaternion_z(yaw_rad: np.ndarray) -> np.ndarray:
    """(N,) yaw -> (N, 4) quaternion (w, x, y, z) of a rotation about z."""
    half = 0.5 * np.asarray(yaw_rad, dtype=np.float64)
    q = np.zeros((half.shape[0], 4))
    q[:, 0] = np.cos(half)
    q[:, 3] = np.sin(half)
    return q


def write_log_db(path: str, log: LogData) -> str:
    """Write ``log`` to the SQLite file ``path`` (replaced if it exists); returns ``path``.

    :raises ValueError: if ``log`` is inconsistent (see :meth:`LogData.validate`).
    """
    log.validate()
    name = log.log_name
    n = log.num_frames
    tmp = path + ".tmp"
    if os.path.exists(tmp):
        os.remove(tmp)
    con = sqlite3.connect(tmp)
    try:
        con.execute("PRAGMA page_size = 4096")
        con.execute("PRAGMA journal_mode = OFF")
        con.execute("PRAGMA synchronous = OFF")
        for sql in SCHEMA_SQL:
            con.execute(sql)

        def tok(table: str, i: int) -> bytes:
            return make_token(name, table, i)

        log_token = tok("log", 0)
        cat_tokens = {c: tok("category", i) for i, c in enumerate(CATEGORIES)}
        con.executemany("INSERT INTO category VALUES (?, ?, ?)",
                        [(cat_tokens[c], c, f"synthetic {c}") for c in CATEGORIES])
        con.execute("INSERT INTO log VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (log_token, log.vehicle_name, name[:10], int(log.start_timestamp_us), name,
                     log.location or log.map_version, log.map_version))
        lidar_token = tok("lidar", 0)
        con.execute("INSERT INTO lidar VALUES (?, ?, ?, ?, ?, ?)",
                    (lidar_token, log_token, "MergedPointCloud", "synthetic",
                     pickle.dumps([0.0, 0.0, 0.0], protocol=4), pickle.dumps([1.0, 0.0, 0.0, 0.0], protocol=4)))

        # ego_pose + lidar_pc, one per frame
        ts = int(log.start_timestamp_us) + FRAME_DT_US * np.arange(n, dtype=np.int64)
        ego = log.ego
        q = _quaternion_z(ego.yaw_rad)
        ep_tokens = [tok("ego_pose", i) for i in range(n)]
        con.executemany(
            "INSERT INTO ego_pose VALUES (?, ?, ?, ?, 0.0, ?, ?, ?, ?, ?, ?, 0.0, ?, ?, 0.0, 0.0, 0.0, ?, ?, ?)",
            [(ep_tokens[i], int(ts[i]), float(ego.x_m[i]), float(ego.y_m[i]), float(q[i, 0]), float(q[i, 1]),
              float(q[i, 2]), float(q[i, 3]), float(ego.vx_mps[i]), float(ego.vy_mps[i]), float(ego.ax_mps2[i]),
              float(ego.ay_mps2[i]), float(ego.yaw_rate_rps[i]), int(log.epsg), log_token) for i in range(n)])

        scene_tokens = []
        frame_scene = np.zeros(n, dtype=np.int64)
        scene_rows = []
        for k, scene in enumerate(log.scenes):
            st = tok("scene", k)
            scene_tokens.append(st)
            frame_scene[scene.start_frame:scene.end_frame] = k
            goal = ep_tokens[scene.goal_frame] if scene.goal_frame is not None else None
            scene_rows.append((st, log_token, scene.name, goal, " ".join(str(r) for r in scene.roadblock_ids)))
        con.executemany("INSERT INTO scene VALUES (?, ?, ?, ?, ?)", scene_rows)

        pc_tokens = [tok("lidar_pc", i) for i in range(n)]
        con.executemany(
            "INSERT INTO lidar_pc VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            [(pc_tokens[i], pc_tokens[i + 1] if i + 1 < n else None, pc_tokens[i - 1] if i > 0 else None,
              ep_tokens[i], lidar_token, scene_tokens[frame_scene[i]],
              f"{name}/MergedPointCloud/{pc_tokens[i].hex()}.pcd", int(ts[i])) for i in range(n)])

        # tracks and their boxes
        track_tokens = [tok("track", j) for j in range(len(log.tracks))]
        con.executemany("INSERT INTO track VALUES (?, ?, ?, ?, ?)",
                        [(track_tokens[j], cat_tokens[t.category], float(t.width_m), float(t.length_m),
                          float(t.height_m)) for j, t in enumerate(log.tracks)])
        box_rows = []
        box_index = 0
        for j, t in enumerate(log.tracks):
            m = int(t.frames.shape[0])
            tokens = [tok("lidar_box", box_index + i) for i in range(m)]
            box_index += m
            z = 0.5 * float(t.height_m)
            for i in range(m):
                box_rows.append((tokens[i], pc_tokens[int(t.frames[i])], track_tokens[j],
                                 tokens[i + 1] if i + 1 < m else None, tokens[i - 1] if i > 0 else None,
                                 float(t.x_m[i]), float(t.y_m[i]), z, float(t.width_m), float(t.length_m),
                                 float(t.height_m), float(t.vx_mps[i]), float(t.vy_mps[i]), 0.0,
                                 float(t.yaw_rad[i]), 1.0))
        con.executemany("INSERT INTO lidar_box VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", box_rows)

        # scenario tags: agent_track_token is NOT NULL in the ORM; untargeted tags point at the first track (or
        # a dedicated empty track token when the log has none, which no query joins on).
        fallback_track = track_tokens[0] if track_tokens else tok("track", -1)
        con.executemany("INSERT INTO scenario_tag VALUES (?, ?, ?, ?)",
                        [(tok("scenario_tag", k), pc_tokens[tag.frame], tag.type,
                          track_tokens[tag.agent_track] if tag.agent_track >= 0 else fallback_track)
                         for k, tag in enumerate(log.tags)])

        light_rows = []
        k = 0
        fids = sorted(int(f) for f in log.lights)
        for i in range(n):
            for fid in fids:
                light_rows.append((tok("traffic_light_status", k), pc_tokens[i], fid,
                                   LIGHT_STATUSES[int(log.lights[fid][i])]))
                k += 1
        con.executemany("INSERT INTO traffic_light_status VALUES (?, ?, ?, ?)", light_rows)

        for sql in INDEX_SQL:
            con.execute(sql)
        con.commit()
        con.execute("VACUUM")
    finally:
        con.close()
    os.replace(tmp, path)
    return path


def yaw_from_quaternion(qw: float, qz: float) -> float:
    """Inverse of the z-rotation quaternion written in ``ego_pose`` (for readers and tests)."""
    yaw = 2.0 * math.atan2(qz, qw)
    return (yaw + math.pi) % (2.0 * math.pi) - math.pi


def read_log_db(path: str) -> LogData:
    """Read a log DB written by :func:`write_log_db` back into a :class:`LogData` (for checks and tests).

    Ego and tracks come back as arrays; scenes, tags and lights as written (tag ``agent_track`` indexes the
    returned tracks, -1 when it points at no track).
    """
    con = sqlite3.connect(path)
    try:
        (log_token, name, map_version, vehicle, location, ts0) = con.execute(
            "SELECT token, logfile, map_version, vehicle_name, location, timestamp FROM log").fetchone()
        pcs = con.execute("SELECT lp.token, lp.timestamp, lp.scene_token, ep.x, ep.y, ep.qw, ep.qz, ep.vx, ep.vy, "
                          "ep.acceleration_x, ep.acceleration_y, ep.angular_rate_z, ep.epsg FROM lidar_pc AS lp "
                          "INNER JOIN ego_pose AS ep ON ep.token = lp.ego_pose_token ORDER BY lp.timestamp").fetchall()
        index = {row[0]: i for i, row in enumerate(pcs)}
        arr = np.array([row[3:12] for row in pcs], dtype=np.float64)
        yaw = np.array([yaw_from_quaternion(qw, qz) for qw, qz in zip(arr[:, 2], arr[:, 3])])
        ego = EgoLog(arr[:, 0], arr[:, 1], yaw, arr[:, 4], arr[:, 5], arr[:, 6], arr[:, 7], arr[:, 8])
        ep_index = {row[0]: i for i, row in enumerate(con.execute(
            "SELECT ep.token FROM lidar_pc AS lp INNER JOIN ego_pose AS ep ON ep.token = lp.ego_pose_token "
            "ORDER BY lp.timestamp").fetchall())}
        tracks: List[TrackLog] = []
        track_index: Dict[bytes, int] = {}
        for tok, cat, w, l, h in con.execute("SELECT t.token, c.name, t.width, t.length, t.height FROM track AS t "
                                             "INNER JOIN category AS c ON c.token = t.category_token "
                                             "ORDER BY t.rowid").fetchall():
            rows = con.execute("SELECT lidar_pc_token, x, y, yaw, vx, vy FROM lidar_box WHERE track_token = ?",
                               (tok,)).fetchall()
            rows.sort(key=lambda r: index[r[0]])
            frames = np.array([index[r[0]] for r in rows], dtype=np.int64)
            a = np.array([r[1:] for r in rows], dtype=np.float64).reshape(-1, 5)
            track_index[tok] = len(tracks)
            tracks.append(TrackLog(cat, w, l, h, frames, a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4]))
        scenes = []
        scene_rows = con.execute("SELECT token, name, goal_ego_pose_token, roadblock_ids FROM scene "
                                 "ORDER BY rowid").fetchall()
        frame_scene = [row[2] for row in pcs]
        for tok, sname, goal, rbs in scene_rows:
            frames = [i for i, s in enumerate(frame_scene) if s == tok]
            scenes.append(SceneSpec(sname, min(frames), max(frames) + 1, ep_index.get(goal),
                                    rbs.split() if rbs else []))
        tags = [TagSpec(index[pc], typ, track_index.get(agent, -1)) for pc, typ, agent in con.execute(
            "SELECT lidar_pc_token, type, agent_track_token FROM scenario_tag ORDER BY rowid").fetchall()]
        lights: Dict[int, np.ndarray] = {}
        n = len(pcs)
        for pc, fid, status in con.execute("SELECT lidar_pc_token, lane_connector_id, status "
                                           "FROM traffic_light_status").fetchall():
            lights.setdefault(int(fid), np.zeros(n, dtype=np.int8))[index[pc]] = LIGHT_STATUSES.index(status)
        epsg = int(pcs[0][12]) if pcs else 0
    finally:
        con.close()
    return LogData(log_name=name, map_version=map_version, ego=ego, start_timestamp_us=int(ts0), tracks=tracks,
                   scenes=scenes, tags=tags, lights=lights, vehicle_name=vehicle, epsg=epsg, location=location)
