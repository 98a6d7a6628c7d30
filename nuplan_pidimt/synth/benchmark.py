"""The synthetic benchmark: maps + train / val / test log DBs + devkit scenario-filter YAMLs.

Layout written under ``out_dir`` (point the devkit at it with ``NUPLAN_DATA_ROOT=out_dir`` and
``NUPLAN_MAPS_ROOT=out_dir/maps``)::

    maps/nuplan-maps-v1.0.json, maps/<location>/<version>/map.gpkg     (S1's map writer)
    nuplan-v1.1/splits/{train,val,test}/<log_name>.db
    nuplan-v1.1/sensor_blobs/                                           (empty: box observations only)
    config/scenario_filter/synth_{train,val,test}.yaml                  (explicit scenario tokens + types + logs)
    config/scenario_builder/synth_{train,val,test}.yaml                 (NuPlanScenarioBuilder on that split)
    benchmark.json                                                       (what was generated, per split and type)
    pidimt-synth-manifest.json                                           (every file / folder written, sha256)

and, only when the ``gen`` split is asked for (``split_sizes={..., "gen": n}``)::

    maps_gen/nuplan-maps-v1.0.json, maps_gen/<location>/<version>/map.gpkg   (towns of the held-out families)
    nuplan-v1.1/splits/gen/<log_name>.db
    config/scenario_filter/synth_gen.yaml, config/scenario_builder/synth_gen.yaml  (map_root: maps_gen)

World families (:data:`nuplan_pidimt.synth.maps.families.FAMILIES`): train / val / test are drawn on the towns
of ``families`` (default ``("grid",)``, the original town; location k gets ``families[k % len]``); the ``gen``
split on towns of ``gen_families`` (default: all held-out families), which are never drawn for the other splits.
The devkit resolves a map by location, so the gen towns live in their own maps root; its scenario-builder YAML
points there (for tools reading ``$NUPLAN_MAPS_ROOT`` instead, set it to ``<out>/maps_gen`` for gen). With the
default families and no gen split the output is byte-identical to the generator before families existed.

Dense traffic (``dense_traffic=F``, ``pidimt synth --dense-traffic F``): a fraction F of the logs (each log decided
by a hash of the benchmark seed, the split and its index, so the choice does not depend on anything else) is
simulated with :class:`~nuplan_pidimt.synth.traffic.dense.DenseTraffic` (platoons at 1-2 s headway, braking leads,
cut-ins, stop-and-go); ``benchmark.json`` then lists them under ``dense_traffic``. Road works (``road_works=F``,
``--road-works F``) likewise: the ego of a fraction F of the logs meets a lane closed by cones
(:class:`~nuplan_pidimt.synth.traffic.roadworks.RoadWorks`), listed under ``road_works``. F = 0 (the default) writes
the same bytes as before.

Each split is filled log by log (one seed per log, derived from the benchmark seed and the split name) until
every one of the 14 challenge types has ``ceil(size / 14)`` scenarios or the log budget is spent; a log is
written only if it contributes a scenario. Output is a pure function of the arguments: same seed, same bytes.

The generator never deletes or overwrites a file it did not write. The manifest (:data:`MANIFEST_NAME`) lists
every file it wrote (path and sha256) and every folder it created; it is written *before* each file is created
(the entry without a hash until the file is complete), so an interrupted run's partial output is known too. A new
run into ``out_dir`` removes the files of the manifest that still have their recorded bytes (and the folders it
created, once empty) and writes afresh. Any other file in ``out_dir`` (empty folders do not count), a file changed
since it was written, or a link is refused with :class:`OutputDirError` before anything is written, unless
``force=True``: then such files are left as they are, and only when one sits where the generator has to write
(or a link leads out of ``out_dir`` on the way there) it is refused all the same.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import posixpath
import re
from dataclasses import dataclass, field, replace
from typing import Dict, Iterable, List, Optional, Pattern, Sequence, Set, Tuple

from nuplan_pidimt.synth.logdb import make_token, write_log_db
from nuplan_pidimt.synth.scenarios import LogConfig, simulate_log
from nuplan_pidimt.synth.traffic.dense import DenseTraffic
from nuplan_pidimt.synth.traffic.roadworks import RoadWorks
from nuplan_pidimt.synth.tags import CHALLENGE_TYPES

SPLITS = ("train", "val", "test")
GEN_SPLIT = "gen"  # the generalisation split: held-out world families, written only when asked for
ALL_SPLITS = SPLITS + (GEN_SPLIT,)
GEN_MAPS_SUBDIR = "maps_gen"
DEFAULT_SPLIT_SIZES = {"train": 56, "val": 42, "test": 42}
DATA_SUBDIR = os.path.join("nuplan-v1.1", "splits")
MAX_FOCUS_MISSES = 6  # a type no focused log produced this often is given up for the split
START_TIMESTAMP_US = 1_625_000_000_000_000  # [us] 2021-06-29, the era of the real nuPlan logs
MANIFEST_NAME = "pidimt-synth-manifest.json"  # in out_dir: what this generator wrote there
MANIFEST_FORMAT = "pidimt-synth-manifest"
# what the writers leave beside a file they were killed writing (temporary file + rename; sqlite journals)
_TEMP_SUFFIXES = (".tmp", ".tmp-journal", "-journal")
FOREIGN_LIMIT = 20  # the scan for files not ours stops after this many (a real dataset may hold millions)


class OutputDirError(Exception):
    """``out_dir`` cannot be written safely: it holds files this generator did not write (or would have to
    overwrite one), or it is not a writable folder. Raised before anything in it is changed."""


@dataclass
class SplitResult:
    """What one split holds: log names and the chosen scenarios (log name, lidar_pc token hex, type)."""

    name: str
    logs: List[str] = field(default_factory=list)
    scenarios: List[Tuple[str, str, str]] = field(default_factory=list)
    logs_simulated: int = 0
    dense_logs: List[str] = field(default_factory=list)  # the kept logs simulated with dense traffic
    road_works_logs: List[str] = field(default_factory=list)  # the kept logs set up with road works

    def counts(self) -> Dict[str, int]:
        out = {t: 0 for t in CHALLENGE_TYPES}
        for _, _, t in self.scenarios:
            out[t] = out.get(t, 0) + 1
        return out


def derive_seed(seed: int, *parts: object) -> int:
    """A 63-bit seed from the benchmark seed and labels (stable across Python versions and platforms)."""
    h = hashlib.blake2b(("/".join([str(seed)] + [str(p) for p in parts])).encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") >> 1


def _build_maps(seed: int, families: Optional[Sequence[str]] = None):
    from nuplan_pidimt.synth.maps.families import DEFAULT_FAMILIES, default_maps, family_maps
    if families is None or tuple(families) == DEFAULT_FAMILIES:
        return default_maps(seed)
    return family_maps(seed, families)


def _build_gen_maps(seed: int, families: Sequence[str]):
    """Towns of the held-out families; town seeds of their own (never those of a train / val / test town)."""
    from nuplan_pidimt.synth.map_model import LOCATIONS
    from nuplan_pidimt.synth.maps.families import family_maps
    seeds = [derive_seed(seed, GEN_SPLIT, "town", k) & 0x7FFFFFFF for k in range(len(LOCATIONS))]
    maps = family_maps(seed, families, town_seeds=seeds)
    for m in maps:
        m.version = f"synth-gen-{seeds[LOCATIONS.index(m.location)]}"
    return maps


def _map_files(maps_subdir: str, maps) -> List[str]:
    """The files :func:`~nuplan_pidimt.synth.maps.build.write_maps` writes into ``<out>/<maps_subdir>``."""
    from nuplan_pidimt.synth.map_model import LOCATIONS
    from nuplan_pidimt.synth.maps.build import MAPS_JSON_NAME, STUB_VERSION
    versions = {m.location: m.version for m in maps}
    return [f"{maps_subdir}/{loc}/{versions.get(loc, STUB_VERSION)}/map.gpkg" for loc in LOCATIONS] + \
        [f"{maps_subdir}/{MAPS_JSON_NAME}.json"]


def _write_maps(out: "_OutputDir", maps_subdir: str, maps) -> None:
    from nuplan_pidimt.synth.maps.build import write_maps
    files = _map_files(maps_subdir, maps)
    out.claim(files)
    written = write_maps(out.path(maps_subdir), maps)
    unclaimed = [p for p in written.values() if os.path.relpath(p, out.root).replace(os.sep, "/") not in files]
    if unclaimed:  # a map writer out of step with _map_files: its files would be taken as foreign next time
        raise RuntimeError(f"write_maps wrote files not in the manifest: {unclaimed}")
    out.done(files)


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _safe_rel(rel: object) -> bool:
    return (isinstance(rel, str) and bool(rel) and not rel.startswith("/") and "\\" not in rel
            and posixpath.normpath(rel) == rel and ".." not in rel.split("/"))


def _show(paths: Sequence[str], limit: int = 5, at_least: bool = False) -> str:
    more = f" and {'at least ' if at_least else ''}{len(paths) - limit} more" if len(paths) > limit else ""
    return ", ".join(paths[:limit]) + more


class _OutputDir:
    """What this generator wrote under ``root``: ``files`` (relative POSIX path -> sha256, or None while it is
    being written) and ``dirs`` (folders it created); kept on disk in the manifest, written ahead of each file."""

    def __init__(self, root: str):
        self.root = root
        self.files: Dict[str, Optional[str]] = {}
        self.dirs: Set[str] = set()
        self.changed: List[str] = []  # listed in the manifest, but not (or no longer) the bytes written there
        self.had_manifest = False

    def path(self, rel: str) -> str:
        return os.path.join(self.root, *rel.split("/"))

    def _plain_inside(self, rel: str) -> bool:
        """A regular file (no link) reached without following any link."""
        p = self.path(rel)
        return (not os.path.islink(p) and os.path.isfile(p)
                and os.path.realpath(p) == os.path.join(os.path.realpath(self.root), *rel.split("/")))

    def _read_manifest(self, rel: str) -> Tuple[Dict[str, Optional[str]], List[str]]:
        p = self.path(rel)
        try:
            if os.path.islink(p) or not os.path.isfile(p):
                raise ValueError("not a regular file")
            with open(p) as f:
                data = json.load(f)
            files, dirs = data["files"], data["dirs"]
            if data.get("format") != MANIFEST_FORMAT or not isinstance(files, dict) or not isinstance(dirs, list):
                raise ValueError("not a manifest")
            if not all(_safe_rel(k) and (v is None or isinstance(v, str)) for k, v in files.items()) or \
                    not all(_safe_rel(d) for d in dirs):
                raise ValueError("bad entries")
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise OutputDirError(f"{p} is not a manifest written by pidimt synth ({err}); refusing to overwrite "
                                 "it: move it away or choose another output folder") from None
        return files, dirs

    def load(self) -> None:
        """Read the manifest (and a newer temporary one a killed run left) and check its files are still ours."""
        if os.path.lexists(self.root) and not os.path.isdir(self.root):
            raise OutputDirError(f"{self.root} exists and is not a folder")
        if not os.path.isdir(self.root):
            return
        for rel in (MANIFEST_NAME, MANIFEST_NAME + ".tmp"):
            if not os.path.lexists(self.path(rel)):
                continue
            self.had_manifest = True
            files, dirs = self._read_manifest(rel)
            for k, v in files.items():  # union; an entry still being written in either is taken as such
                self.files[k] = None if (k in self.files and self.files[k] != v) else v
            self.dirs.update(dirs)
        for rel in sorted(self.files):
            sha = self.files[rel]
            if sha is None:  # being written when the run stopped: the writers' temporaries are ours too
                for suffix in _TEMP_SUFFIXES:
                    if self._plain_inside(rel + suffix):
                        self.files[rel + suffix] = None
            if not os.path.lexists(self.path(rel)):
                del self.files[rel]
            elif not self._plain_inside(rel) or (sha is not None and _sha256(self.path(rel)) != sha):
                del self.files[rel]
                self.changed.append(rel)
        self.dirs = {d for d in self.dirs if os.path.isdir(self.path(d)) and not os.path.islink(self.path(d))}

    def foreign(self, limit: int = FOREIGN_LIMIT) -> List[str]:
        """Up to ``limit`` files (and links) under ``root`` this generator did not write, or changed since."""
        out: List[str] = []
        if not os.path.isdir(self.root):
            return out
        for d, dirnames, filenames in os.walk(self.root):
            dirnames.sort()
            rel_d = os.path.relpath(d, self.root).replace(os.sep, "/")
            rel_d = "" if rel_d == "." else rel_d + "/"
            for name in sorted(filenames) + [n for n in dirnames if os.path.islink(os.path.join(d, n))]:
                rel = rel_d + name
                if rel in self.files or rel in (MANIFEST_NAME, MANIFEST_NAME + ".tmp"):
                    continue
                out.append(rel)
                if len(out) >= limit:
                    return out
        return out

    def conflicts(self, files: Iterable[str], dirs: Iterable[str],
                  patterns: Iterable[Tuple[str, Pattern]]) -> List[str]:
        """Paths not ours that writing ``files`` / creating ``dirs`` would overwrite or follow (files named like
        ``patterns`` ``(folder, regex)`` count as written)."""
        bad: Set[str] = set()
        need_dirs: Set[str] = set()
        for rel in files:
            for suffix in ("",) + _TEMP_SUFFIXES:
                if os.path.lexists(self.path(rel + suffix)) and rel + suffix not in self.files:
                    bad.add(rel + suffix)
            need_dirs.add(posixpath.dirname(rel))
        for rel in list(need_dirs) + list(dirs):
            parts = [p for p in rel.split("/") if p]
            for i in range(len(parts)):
                sub = "/".join(parts[:i + 1])
                p = self.path(sub)
                if os.path.lexists(p) and (os.path.islink(p) or not os.path.isdir(p)):
                    bad.add(sub)
                    break
        for folder, regex in patterns:
            p = self.path(folder)
            if os.path.isdir(p) and not os.path.islink(p) and folder not in bad:
                bad.update(f"{folder}/{n}" for n in os.listdir(p)
                           if regex.fullmatch(n) and f"{folder}/{n}" not in self.files)
        return sorted(bad)

    def flush(self, complete: bool = False) -> None:
        """Write the manifest (temporary file + rename)."""
        data = {"format": MANIFEST_FORMAT, "version": 1, "complete": bool(complete),
                "generator": "nuplan_pidimt.synth (pidimt synth)", "dirs": sorted(self.dirs),
                "files": {k: self.files[k] for k in sorted(self.files)}}
        tmp = self.path(MANIFEST_NAME + ".tmp")
        with open(tmp, "w") as f:
            json.dump(data, f, indent=1, sort_keys=True)
            f.write("\n")
        os.replace(tmp, self.path(MANIFEST_NAME))

    def remove_own(self, keep_under: Optional[str] = None) -> None:
        """Delete the files this generator wrote (but those under folder ``keep_under``), then the folders it
        created that are empty now."""
        for rel in sorted(self.files):
            if keep_under is not None and rel.startswith(keep_under + "/"):
                continue
            if os.path.lexists(self.path(rel)):
                os.remove(self.path(rel))
            del self.files[rel]
        for rel in sorted(self.dirs, key=lambda d: (-d.count("/"), d)):
            try:
                os.rmdir(self.path(rel))
            except OSError:
                continue  # not empty: holds files kept above, or another program's
            self.dirs.discard(rel)
        self.flush()

    def claim(self, files: Iterable[str] = (), dirs: Iterable[str] = ()) -> None:
        """Record ``files`` (to be written) and the folders they need, write the manifest, create the folders.

        :raises OutputDirError: when a file is there already (not ours) or a folder on the way is not one.
        """
        new_dirs: List[str] = []
        files = list(files)
        for rel in [posixpath.dirname(f) for f in files] + list(dirs):
            parts = [p for p in rel.split("/") if p]
            for i in range(len(parts)):
                sub = "/".join(parts[:i + 1])
                p = self.path(sub)
                if os.path.lexists(p):
                    if os.path.islink(p) or not os.path.isdir(p):
                        raise OutputDirError(f"{p} is not a folder pidimt synth made (refusing to write into it)")
                elif sub not in new_dirs:
                    new_dirs.append(sub)
        for rel in files:
            if rel not in self.files and os.path.lexists(self.path(rel)):
                raise OutputDirError(f"{self.path(rel)} exists and pidimt synth did not write it (refusing to "
                                     "overwrite it)")
        self.dirs.update(new_dirs)
        for rel in files:
            self.files.setdefault(rel, None)
        self.flush()
        for sub in new_dirs:
            os.makedirs(self.path(sub), exist_ok=True)

    def done(self, files: Iterable[str]) -> None:
        """``files`` are complete: record their sha256."""
        for rel in files:
            self.files[rel] = _sha256(self.path(rel))
        self.flush()


def _yaml_list(items: Sequence[str], indent: str = "  ") -> str:
    if not items:
        return " []\n"
    return "\n" + "".join(f"{indent}- '{x}'\n" for x in items)


def scenario_filter_yaml(result: SplitResult, types: Sequence[str]) -> str:
    """The devkit's ScenarioFilter config selecting exactly the split's scenarios (tokens quoted)."""
    tokens = [tok for _, tok, _ in result.scenarios]
    return (
        "# Generated by `pidimt synth`: the scenarios of the synthetic '" + result.name + "' split.\n"
        "_target_: nuplan.planning.scenario_builder.scenario_filter.ScenarioFilter\n"
        "_convert_: 'all'\n"
        "scenario_types:" + _yaml_list(list(types)) +
        "scenario_tokens:" + _yaml_list(tokens) +
        "log_names:" + _yaml_list(result.logs) +
        "map_names: null\n"
        "num_scenarios_per_type: null\n"
        "limit_total_scenarios: null\n"
        "timestamp_threshold_s: null\n"
        "ego_displacement_minimum_m: null\n"
        "ego_start_speed_threshold: null\n"
        "ego_stop_speed_threshold: null\n"
        "speed_noise_tolerance: null\n"
        "expand_scenarios: false\n"
        "remove_invalid_goals: true\n"
        "shuffle: false\n"
    )


def scenario_builder_yaml(split: str) -> str:
    """A NuPlanScenarioBuilder config reading the split from ``$NUPLAN_DATA_ROOT`` / ``$NUPLAN_MAPS_ROOT``
    (the gen split: maps from ``$NUPLAN_DATA_ROOT/maps_gen``)."""
    if split == GEN_SPLIT:
        head = ("# Generated by `pidimt synth`: NUPLAN_DATA_ROOT=<out dir>; the held-out towns are in "
                f"<out dir>/{GEN_MAPS_SUBDIR}.\n")
        map_root = f"map_root: ${{oc.env:NUPLAN_DATA_ROOT}}/{GEN_MAPS_SUBDIR}\n"
    else:
        head = "# Generated by `pidimt synth`: NUPLAN_DATA_ROOT=<out dir>, NUPLAN_MAPS_ROOT=<out dir>/maps.\n"
        map_root = "map_root: ${oc.env:NUPLAN_MAPS_ROOT}\n"
    return (
        head +
        "_target_: nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder.NuPlanScenarioBuilder\n"
        "_convert_: 'all'\n"
        f"data_root: ${{oc.env:NUPLAN_DATA_ROOT}}/nuplan-v1.1/splits/{split}\n" +
        map_root +
        "sensor_root: ${oc.env:NUPLAN_DATA_ROOT}/nuplan-v1.1/sensor_blobs\n"
        "db_files: null\n"
        "map_version: nuplan-maps-v1.0\n"
        "include_cameras: false\n"
        "max_workers: null\n"
        "verbose: ${verbose}\n"
        "defaults:\n"
        "  - vehicle_parameters: nuplan_vehicle_parameters\n"
        "  - scenario_mapping: nuplan_scenario_mapping\n"
    )


FOCUS_BATCH = 4  # logs planned together (fixed, so that the output does not depend on the worker count)
_WORKER_MAPS: list = []


def _init_worker(maps) -> None:
    _WORKER_MAPS[:] = list(maps)


def _simulate_and_write(job: Tuple[int, str, int, int, Optional[str], str, LogConfig]):
    """Worker: simulate one log and write it to ``<path>.part``; returns (log name, tags)."""
    map_index, log_name, log_seed, start_us, focus, part_path, cfg = job
    log, _, tags = simulate_log(_WORKER_MAPS[map_index], log_name, log_seed, cfg, start_us, focus=focus)
    write_log_db(part_path, log)
    return log_name, tags


def log_has(seed: int, split: str, index: int, fraction: float, feature: str) -> bool:
    """Whether log ``index`` of ``split`` gets an opt-in ``feature`` that a fraction ``fraction`` of the logs get
    (a hash of the benchmark seed, split, index and feature: independent of everything else)."""
    if fraction <= 0.0:
        return False
    return derive_seed(seed, split, index, feature) / 2.0 ** 63 < fraction


def is_dense_log(seed: int, split: str, index: int, fraction: float) -> bool:
    """Whether log ``index`` of ``split`` gets dense traffic, for a benchmark with ``dense_traffic=fraction``."""
    return log_has(seed, split, index, fraction, "dense")


def _log_config_for(seed: int, split: str, index: int, log_config: LogConfig, dense_traffic: float,
                    road_works: float) -> LogConfig:
    """``log_config`` of log ``index`` of ``split``, with dense traffic and road works where the log gets them."""
    cfg = log_config
    if is_dense_log(seed, split, index, dense_traffic):
        cfg = replace(cfg, dense=log_config.dense or DenseTraffic())
    if log_has(seed, split, index, road_works, "road_works"):
        cfg = replace(cfg, road_works=log_config.road_works or RoadWorks())
    return cfg


class _SplitQuota:
    """The scenarios chosen for one split so far: ``ceil(size / 14)`` per type at most, one per type and log (with
    no ``size``, every tag of every log is kept), and how often a log aimed at a type missed it."""

    def __init__(self, split: str, size: Optional[int]) -> None:
        self.size = size
        self.res = SplitResult(split)
        self.quota = None if size is None else int(math.ceil(size / len(CHALLENGE_TYPES)))
        self.counts = {t: 0 for t in CHALLENGE_TYPES}
        self.misses: Dict[str, int] = {}

    def done(self) -> bool:
        """The split has its size, or every type its quota or too many misses."""
        return self.size is not None and (sum(self.counts.values()) >= self.size or all(
            self.counts[t] >= self.quota or self.misses.get(t, 0) >= MAX_FOCUS_MISSES for t in CHALLENGE_TYPES))

    def open_types(self) -> List[str]:
        """The types still short of their quota (and not given up), furthest from it first."""
        if self.quota is None:
            return []
        return sorted((t for t in CHALLENGE_TYPES if self.counts[t] < self.quota
                       and self.misses.get(t, 0) < MAX_FOCUS_MISSES),
                      key=lambda t: (self.counts[t], CHALLENGE_TYPES.index(t)))

    def choose(self, focus: Optional[str], tags) -> list:
        """Count one simulated log (and a miss when it has no tag of its ``focus``) and choose its tags that the
        split still takes."""
        self.res.logs_simulated += 1
        if focus is not None and not any(t.type == focus for t in tags):
            self.misses[focus] = self.misses.get(focus, 0) + 1
        chosen = []
        per_log_type: Dict[str, int] = {}
        for tag in tags:
            if tag.type not in self.counts:
                continue
            if self.quota is not None:
                if self.done() or self.counts[tag.type] >= self.quota or per_log_type.get(tag.type, 0) >= 1:
                    continue
            self.counts[tag.type] += 1
            per_log_type[tag.type] = per_log_type.get(tag.type, 0) + 1
            chosen.append(tag)
        return chosen

    def keep(self, log_name: str, cfg: LogConfig, chosen: list) -> None:
        """Add a kept log (simulated with ``cfg``) and its ``chosen`` tags to the split."""
        res = self.res
        res.logs.append(log_name)
        if cfg.dense is not None:
            res.dense_logs.append(log_name)
        if cfg.road_works is not None:
            res.road_works_logs.append(log_name)
        for tag in chosen:
            res.scenarios.append((log_name, make_token(log_name, "lidar_pc", tag.frame).hex(), tag.type))


def _fill_split(split: str, size: Optional[int], num_logs: Optional[int], seed: int, maps, out: "_OutputDir",
                split_rel: str, log_config: LogConfig, max_logs: int, log_offset: int, pool,
                map_base: int = 0, dense_traffic: float = 0.0, road_works: float = 0.0) -> SplitResult:
    """Simulate logs for one split into ``<out>/<split_rel>`` and keep those that contribute scenarios (on
    ``maps``, which are the workers' maps ``map_base ..``); a fraction ``dense_traffic`` of them with dense
    traffic."""
    quota = _SplitQuota(split, size)
    budget = num_logs if num_logs is not None else max_logs
    i = 0
    while i < budget and not quota.done():
        batch = list(range(i, min(budget, i + FOCUS_BATCH)))
        i = batch[-1] + 1
        # 1. aim each log at one of the types furthest from their quota
        open_types = quota.open_types()
        jobs = []
        for k, li in enumerate(batch):
            log_name = f"synth_{split}_s{seed}_{li:04d}"
            focus = open_types[k % len(open_types)] if open_types else None
            cfg = _log_config_for(seed, split, li, log_config, dense_traffic, road_works)
            jobs.append((map_base + (li + log_offset) % len(maps), log_name, derive_seed(seed, split, li),
                         START_TIMESTAMP_US + (log_offset + li) * 3_600_000_000, focus,
                         out.path(f"{split_rel}/{log_name}.db.part"), cfg))
        # 2. simulate the batch (the workers write each log to <name>.db.part)
        out.claim([f"{split_rel}/{j[1]}{ext}" for j in jobs for ext in (".db.part", ".db")])
        outputs = list(pool.map(_simulate_and_write, jobs)) if pool is not None else \
            [_simulate_and_write(j) for j in jobs]
        # 3. keep (rename to <name>.db) the logs that contribute scenarios, delete the others
        kept = []
        for job, (log_name, tags) in zip(jobs, outputs):
            chosen = quota.choose(job[4], tags)
            del out.files[f"{split_rel}/{log_name}.db.part"]
            if not chosen:
                os.remove(job[5])
                del out.files[f"{split_rel}/{log_name}.db"]
                continue
            os.replace(job[5], out.path(f"{split_rel}/{log_name}.db"))
            kept.append(f"{split_rel}/{log_name}.db")
            quota.keep(log_name, job[6], chosen)
        out.done(kept)
    return quota.res


def splits_to_write(split_sizes: Optional[Dict[str, int]] = None) -> List[str]:
    """The splits a benchmark of ``split_sizes`` writes (those of size > 0, in :data:`ALL_SPLITS` order).

    :raises ValueError: on an unknown split name, a negative size, or when no split is left to write.
    """
    sizes = dict(DEFAULT_SPLIT_SIZES if split_sizes is None else split_sizes)
    for name, size in sizes.items():
        if name not in ALL_SPLITS:
            raise ValueError(f"unknown split {name!r}; expected some of {ALL_SPLITS}")
        if int(size) < 0:
            raise ValueError(f"split size must be >= 0, got {name}={size}")
    out = [s for s in ALL_SPLITS if int(sizes.get(s, 0)) > 0]
    if not out:
        raise ValueError("nothing to write: every split has size 0 (give at least one split a size > 0, e.g. "
                         "train=56,val=42,test=42)")
    return out


def generate_benchmark(out_dir: str, seed: int = 0, split_sizes: Optional[Dict[str, int]] = None,
                       logs: Optional[int] = None, log_config: Optional[LogConfig] = None,
                       max_logs_per_split: int = 400, write_map_files: bool = True,
                       workers: Optional[int] = None, families: Optional[Sequence[str]] = None,
                       gen_families: Optional[Sequence[str]] = None, force: bool = False,
                       dense_traffic: float = 0.0, road_works: float = 0.0) -> Dict[str, SplitResult]:
    """Write the whole benchmark into ``out_dir``, replacing what an earlier run wrote there (see the module
    docstring: files this generator did not write are never deleted or overwritten).

    :param split_sizes: scenarios per split (default :data:`DEFAULT_SPLIT_SIZES`); a split of size 0 is skipped
        (with ``logs`` too). ``"gen"`` (:data:`GEN_SPLIT`) is only written when given here.
    :param families: world families of the train / val / test towns (default ``("grid",)``: the original towns);
        held-out families are refused.
    :param gen_families: held-out world families of the gen towns (default: all of them).
    :param logs: if given, simulate exactly this many logs per split and keep every tagged scenario instead.
    :param max_logs_per_split: log budget when filling ``split_sizes``.
    :param workers: processes simulating logs (default: up to 2 of the CPUs); the output does not depend on it.
    :param force: write although ``out_dir`` holds files this generator did not write (they are left alone).
    :param dense_traffic: fraction of the logs (of every split written) simulated with dense traffic (see the
        module docstring); 0 writes what the generator always wrote.
    :param road_works: fraction of the logs whose ego meets a lane closed by road works (see the module docstring);
        0 writes what the generator always wrote.
    :return: split name -> :class:`SplitResult`.
    :raises ValueError: on an unknown split name, a negative size or seed, or when no split has a size > 0.
    :raises OutputDirError: before anything is written, when ``out_dir`` holds files this generator did not write
        (unless ``force``), when it would have to overwrite one (even with ``force``), or is not writable.
    """
    from nuplan_pidimt.synth.maps.families import DEFAULT_FAMILIES, GEN_FAMILIES, check_families
    # 1. the arguments
    sizes = dict(DEFAULT_SPLIT_SIZES if split_sizes is None else split_sizes)
    to_write = splits_to_write(sizes)
    _check_benchmark_arguments(seed, logs, dense_traffic, road_works)
    dense_traffic, road_works = float(dense_traffic), float(road_works)
    fams = check_families(DEFAULT_FAMILIES if families is None else families, held_out=False)
    gen_fams = check_families(GEN_FAMILIES if gen_families is None else gen_families, held_out=True)
    with_gen = GEN_SPLIT in to_write
    cfg = log_config or LogConfig()
    # 2. the output folder: files not ours are refused before anything is written
    out = _OutputDir(out_dir)
    out.load()
    if not force:
        foreign = out.foreign(FOREIGN_LIMIT)
        if foreign:
            raise OutputDirError(_foreign_message(out, foreign))
    # 3. the towns; nothing in the way of what will be written; the earlier run's files (and nothing else) removed
    maps = _build_maps(seed, fams)
    gen_maps = _build_gen_maps(seed, gen_fams) if with_gen else []
    _refuse_conflicts(out, to_write, seed, maps, gen_maps if with_gen else None, write_map_files)
    try:
        os.makedirs(out_dir, exist_ok=True)
        out.flush()  # also shows that the folder is writable, before anything is removed
    except OSError as err:
        raise OutputDirError(f"cannot write to {out_dir}: {err.strerror or err}") from None
    out.remove_own(keep_under=None if write_map_files else "maps")  # the earlier run's files, and nothing else
    # 4. the maps roots and folders
    if write_map_files:
        _write_maps(out, "maps", maps)
    if with_gen and write_map_files:
        _write_maps(out, GEN_MAPS_SUBDIR, gen_maps)
    out.claim(dirs=["nuplan-v1.1/sensor_blobs", "config/scenario_filter", "config/scenario_builder"])
    # 5. the splits' logs and configs, simulated by a pool of workers
    results: Dict[str, SplitResult] = {}
    pool = _worker_pool(list(maps) + list(gen_maps), workers)
    try:
        _run_splits(out, to_write, sizes, logs, seed, maps, cfg, max_logs_per_split, pool, results, gen_maps,
                    dense_traffic, road_works)
    finally:
        if pool is not None:
            pool.shutdown()
    # 6. the summary
    extras = _summary_extras(fams, gen_fams if with_gen else None, maps, gen_maps, results, dense_traffic,
                             road_works)
    _write_summary(out, seed, results, extras)
    out.flush(complete=True)
    return results


def _check_benchmark_arguments(seed: int, logs: Optional[int], dense_traffic: float, road_works: float) -> None:
    """:raises ValueError: on a seed that is not an integer >= 0, ``logs`` < 1 or a fraction outside [0, 1]."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if logs is not None and logs < 1:
        raise ValueError(f"logs must be >= 1, got {logs}")
    for name, value in (("dense_traffic", dense_traffic), ("road_works", road_works)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= float(value) <= 1.0:
            raise ValueError(f"{name} must be a fraction in [0, 1], got {value!r}")


def _refuse_conflicts(out: _OutputDir, to_write: Sequence[str], seed: int, maps, gen_maps,
                      write_map_files: bool) -> None:
    """:raises OutputDirError: when a file not ours sits where the benchmark (its configs, summary, maps roots -
    the gen one unless ``gen_maps`` is None - and log DBs) would be written."""
    planned = [f"config/{sub}/synth_{split}.yaml" for split in to_write
               for sub in ("scenario_filter", "scenario_builder")] + ["benchmark.json"]
    if write_map_files:
        planned += _map_files("maps", maps)
    if gen_maps is not None and write_map_files:
        planned += _map_files(GEN_MAPS_SUBDIR, gen_maps)
    split_dirs = [f"{DATA_SUBDIR.replace(os.sep, '/')}/{split}" for split in to_write]
    conflicts = out.conflicts(
        planned, split_dirs + ["nuplan-v1.1/sensor_blobs", "config/scenario_filter", "config/scenario_builder"],
        [(d, re.compile(rf"synth_{split}_s{seed}_\d{{4,}}\.db(\.part)?(\.tmp)?(-journal)?"))
         for d, split in zip(split_dirs, to_write)])
    if conflicts:
        raise OutputDirError(f"refusing to write into {out.root}: it would overwrite (or write through) "
                             f"{_show(conflicts)}, which pidimt synth did not write (not listed in its "
                             f"{MANIFEST_NAME}, or changed since). Move them away or choose another output "
                             "folder (--force never overwrites such files).")


def _worker_pool(all_maps: list, workers: Optional[int]):
    """A pool of ``workers`` processes (default: up to 2 of the CPUs) holding ``all_maps``; None for one worker
    (the maps are then this process's)."""
    n_workers = min(2, os.cpu_count() or 1) if workers is None else int(workers)
    if n_workers > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        ctx = multiprocessing.get_context("fork") if hasattr(os, "fork") else multiprocessing.get_context()
        return ProcessPoolExecutor(n_workers, mp_context=ctx, initializer=_init_worker, initargs=(all_maps,))
    _init_worker(all_maps)
    return None


def _summary_extras(fams: Sequence[str], gen_fams: Optional[Sequence[str]], maps, gen_maps,
                    results: Dict[str, SplitResult], dense_traffic: float, road_works: float
                    ) -> Optional[Dict[str, object]]:
    """What ``benchmark.json`` holds beyond the default benchmark's keys: the families and their towns (when not
    the default ones, or with the gen split: ``gen_fams`` not None), the dense-traffic and road-works logs (when
    asked for); None when nothing (the default file stays as it was)."""
    from nuplan_pidimt.synth.maps.families import DEFAULT_FAMILIES
    families_info = None
    if fams != DEFAULT_FAMILIES or gen_fams is not None:
        families_info = {"families": list(fams), "maps": {"train": {m.location: _family_of(m, fams) for m in maps}}}
        if gen_fams is not None:
            families_info["gen_families"] = list(gen_fams)
            families_info["maps"]["gen"] = {m.location: _family_of(m, gen_fams) for m in gen_maps}
    if dense_traffic > 0.0:  # absent otherwise (the default file stays as it was)
        families_info = dict(families_info or {})
        families_info["dense_traffic"] = {"fraction": dense_traffic,
                                          "logs": {name: r.dense_logs for name, r in results.items()}}
    if road_works > 0.0:
        families_info = dict(families_info or {})
        families_info["road_works"] = {"fraction": road_works,
                                       "logs": {name: r.road_works_logs for name, r in results.items()}}
    return families_info


def _foreign_message(out: _OutputDir, foreign: List[str]) -> str:
    changed = [f for f in foreign if f in out.changed]
    msg = (f"refusing to write into {out.root}: it holds files pidimt synth did not write"
           f"{' (or changed since)' if changed else ''}: {_show(foreign, at_least=len(foreign) >= FOREIGN_LIMIT)}"
           ". It never deletes or overwrites "
           "those. Choose a new or empty output folder, or pass --force "
           "(force=True) to write beside them: then only pidimt synth's own earlier files are replaced.")
    if not out.had_manifest and "benchmark.json" in foreign:
        msg += (f" (If this is the output of an older pidimt synth, which wrote no {MANIFEST_NAME}, delete it "
                "yourself.)")
    return msg


def _family_of(m, families: Sequence[str]) -> str:
    from nuplan_pidimt.synth.map_model import LOCATIONS
    return families[LOCATIONS.index(m.location) % len(families)]


def _run_splits(out: _OutputDir, to_write, sizes, logs, seed, maps, cfg, max_logs_per_split, pool, results,
                gen_maps=(), dense_traffic: float = 0.0, road_works: float = 0.0) -> None:
    offset = 0
    for split in to_write:
        split_rel = f"{DATA_SUBDIR.replace(os.sep, '/')}/{split}"
        out.claim(dirs=[split_rel])
        split_maps, base = (gen_maps, len(maps)) if split == GEN_SPLIT else (maps, 0)
        res = _fill_split(split, None if logs is not None else int(sizes[split]), logs, seed, split_maps, out,
                          split_rel, cfg, max_logs_per_split, offset, pool, map_base=base,
                          dense_traffic=dense_traffic, road_works=road_works)
        offset += res.logs_simulated
        results[split] = res
        files = [f"config/scenario_filter/synth_{split}.yaml", f"config/scenario_builder/synth_{split}.yaml"]
        out.claim(files)
        with open(out.path(files[0]), "w") as f:
            f.write(scenario_filter_yaml(res, CHALLENGE_TYPES))
        with open(out.path(files[1]), "w") as f:
            f.write(scenario_builder_yaml(split))
        out.done(files)


def _write_summary(out: _OutputDir, seed: int, results: Dict[str, SplitResult],
                   families_info: Optional[Dict[str, object]] = None) -> None:
    summary: Dict[str, object] = {
        "seed": seed,
        "splits": {name: {"logs": r.logs, "logs_simulated": r.logs_simulated, "num_scenarios": len(r.scenarios),
                          "per_type": r.counts(),
                          "scenarios": [{"log": l, "token": t, "type": ty} for l, t, ty in r.scenarios]}
                   for name, r in results.items()},
    }
    if families_info:  # absent for the default benchmark (its bytes stay as they were)
        summary.update(families_info)
    out.claim(["benchmark.json"])
    with open(out.path("benchmark.json"), "w") as f:
        json.dump(summary, f, indent=1, sort_keys=True)
        f.write("\n")
    out.done(["benchmark.json"])
