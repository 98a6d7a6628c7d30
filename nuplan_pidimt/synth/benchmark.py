"""The synthetic benchmark: maps + train / val / test log DBs + devkit scenario-filter YAMLs.

Layout written under ``out_dir`` (point the devkit at it with ``NUPLAN_DATA_ROOT=out_dir`` and
``NUPLAN_MAPS_ROOT=out_dir/maps``)::

    maps/nuplan-maps-v1.0.json, maps/<location>/<version>/map.gpkg     (S1's map writer)
    nuplan-v1.1/splits/{train,val,test}/<log_name>.db
    nuplan-v1.1/sensor_blobs/                                           (empty: box observations only)
    config/scenario_filter/synth_{train,val,test}.yaml                  (explicit scenario tokens + types + logs)
    config/scenario_builder/synth_{train,val,test}.yaml                 (NuPlanScenarioBuilder on that split)
    benchmark.json                                                       (what was generated, per split and type)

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

Each split is filled log by log (one seed per log, derived from the benchmark seed and the split name) until
every one of the 14 challenge types has ``ceil(size / 14)`` scenarios or the log budget is spent; a log is
written only if it contributes a scenario. Output is a pure function of the arguments: same seed, same bytes.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

from nuplan_pidimt.synth.logdb import make_token, write_log_db
from nuplan_pidimt.synth.scenarios import LogConfig, simulate_log
from nuplan_pidimt.synth.tags import CHALLENGE_TYPES

SPLITS = ("train", "val", "test")
GEN_SPLIT = "gen"  # the generalisation split: held-out world families, written only when asked for
ALL_SPLITS = SPLITS + (GEN_SPLIT,)
GEN_MAPS_SUBDIR = "maps_gen"
DEFAULT_SPLIT_SIZES = {"train": 56, "val": 42, "test": 42}
DATA_SUBDIR = os.path.join("nuplan-v1.1", "splits")
MAX_FOCUS_MISSES = 6  # a type no focused log produced this often is given up for the split
START_TIMESTAMP_US = 1_625_000_000_000_000  # [us] 2021-06-29, the era of the real nuPlan logs


@dataclass
class SplitResult:
    """What one split holds: log names and the chosen scenarios (log name, lidar_pc token hex, type)."""

    name: str
    logs: List[str] = field(default_factory=list)
    scenarios: List[Tuple[str, str, str]] = field(default_factory=list)
    logs_simulated: int = 0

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


def _write_maps(maps_dir: str, maps) -> None:
    from nuplan_pidimt.synth.maps.build import write_maps
    write_maps(maps_dir, maps)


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


def _fill_split(split: str, size: Optional[int], num_logs: Optional[int], seed: int, maps, out_split_dir: str,
                log_config: LogConfig, max_logs: int, log_offset: int, pool, map_base: int = 0) -> SplitResult:
    """Simulate logs for one split and keep those that contribute scenarios (on ``maps``, which are the workers'
    maps ``map_base ..``)."""
    res = SplitResult(split)
    quota = None if size is None else int(math.ceil(size / len(CHALLENGE_TYPES)))
    counts = {t: 0 for t in CHALLENGE_TYPES}
    misses: Dict[str, int] = {}
    budget = num_logs if num_logs is not None else max_logs

    def done() -> bool:
        return size is not None and (sum(counts.values()) >= size or all(
            counts[t] >= quota or misses.get(t, 0) >= MAX_FOCUS_MISSES for t in CHALLENGE_TYPES))

    i = 0
    while i < budget and not done():
        batch = list(range(i, min(budget, i + FOCUS_BATCH)))
        i = batch[-1] + 1
        # aim each log at one of the types furthest from their quota
        open_types = [] if quota is None else sorted(
            (t for t in CHALLENGE_TYPES if counts[t] < quota and misses.get(t, 0) < MAX_FOCUS_MISSES),
            key=lambda t: (counts[t], CHALLENGE_TYPES.index(t)))
        jobs = []
        for k, li in enumerate(batch):
            log_name = f"synth_{split}_s{seed}_{li:04d}"
            focus = open_types[k % len(open_types)] if open_types else None
            jobs.append((map_base + (li + log_offset) % len(maps), log_name, derive_seed(seed, split, li),
                         START_TIMESTAMP_US + (log_offset + li) * 3_600_000_000, focus,
                         os.path.join(out_split_dir, log_name + ".db.part"), log_config))
        outputs = list(pool.map(_simulate_and_write, jobs)) if pool is not None else \
            [_simulate_and_write(j) for j in jobs]
        for job, (log_name, tags) in zip(jobs, outputs):
            focus, part = job[4], job[5]
            res.logs_simulated += 1
            if focus is not None and not any(t.type == focus for t in tags):
                misses[focus] = misses.get(focus, 0) + 1
            chosen = []
            per_log_type: Dict[str, int] = {}
            for tag in tags:
                if tag.type not in counts:
                    continue
                if quota is not None:
                    if done() or counts[tag.type] >= quota or per_log_type.get(tag.type, 0) >= 1:
                        continue
                counts[tag.type] += 1
                per_log_type[tag.type] = per_log_type.get(tag.type, 0) + 1
                chosen.append(tag)
            if not chosen:
                os.remove(part)
                continue
            os.replace(part, os.path.join(out_split_dir, log_name + ".db"))
            res.logs.append(log_name)
            for tag in chosen:
                res.scenarios.append((log_name, make_token(log_name, "lidar_pc", tag.frame).hex(), tag.type))
    return res


def generate_benchmark(out_dir: str, seed: int = 0, split_sizes: Optional[Dict[str, int]] = None,
                       logs: Optional[int] = None, log_config: Optional[LogConfig] = None,
                       max_logs_per_split: int = 400, write_map_files: bool = True,
                       workers: Optional[int] = None, families: Optional[Sequence[str]] = None,
                       gen_families: Optional[Sequence[str]] = None) -> Dict[str, SplitResult]:
    """Write the whole benchmark into ``out_dir`` (its ``nuplan-v1.1`` and ``config`` folders are replaced).

    :param split_sizes: scenarios per split (default :data:`DEFAULT_SPLIT_SIZES`); a split of size 0 is skipped.
        ``"gen"`` (:data:`GEN_SPLIT`) is only written when given here.
    :param families: world families of the train / val / test towns (default ``("grid",)``: the original towns);
        held-out families are refused.
    :param gen_families: held-out world families of the gen towns (default: all of them).
    :param logs: if given, simulate exactly this many logs per split and keep every tagged scenario instead.
    :param max_logs_per_split: log budget when filling ``split_sizes``.
    :param workers: processes simulating logs (default: up to 2 of the CPUs); the output does not depend on it.
    :return: split name -> :class:`SplitResult`.
    :raises ValueError: on an unknown split name or a negative size.
    """
    from nuplan_pidimt.synth.maps.families import DEFAULT_FAMILIES, GEN_FAMILIES, check_families
    sizes = dict(DEFAULT_SPLIT_SIZES if split_sizes is None else split_sizes)
    for name, size in sizes.items():
        if name not in ALL_SPLITS:
            raise ValueError(f"unknown split {name!r}; expected some of {ALL_SPLITS}")
        if int(size) < 0:
            raise ValueError(f"split size must be >= 0, got {name}={size}")
    if logs is not None and logs < 1:
        raise ValueError(f"logs must be >= 1, got {logs}")
    fams = check_families(DEFAULT_FAMILIES if families is None else families, held_out=False)
    gen_fams = check_families(GEN_FAMILIES if gen_families is None else gen_families, held_out=True)
    with_gen = GEN_SPLIT in sizes and (logs is not None or int(sizes[GEN_SPLIT]) > 0)
    cfg = log_config or LogConfig()
    maps = _build_maps(seed, fams)
    gen_maps = _build_gen_maps(seed, gen_fams) if with_gen else []
    os.makedirs(out_dir, exist_ok=True)
    if write_map_files:
        _write_maps(os.path.join(out_dir, "maps"), maps)
    gen_maps_dir = os.path.join(out_dir, GEN_MAPS_SUBDIR)
    if os.path.isdir(gen_maps_dir):
        shutil.rmtree(gen_maps_dir)  # stale towns of an earlier gen split
    if with_gen and write_map_files:
        _write_maps(gen_maps_dir, gen_maps)
    data_dir = os.path.join(out_dir, "nuplan-v1.1")
    if os.path.isdir(os.path.join(data_dir, "splits")):
        shutil.rmtree(os.path.join(data_dir, "splits"))
    os.makedirs(os.path.join(data_dir, "sensor_blobs"), exist_ok=True)
    for sub in ("scenario_filter", "scenario_builder"):
        os.makedirs(os.path.join(out_dir, "config", sub), exist_ok=True)
        stale = os.path.join(out_dir, "config", sub, f"synth_{GEN_SPLIT}.yaml")
        if os.path.isfile(stale):
            os.remove(stale)
    results: Dict[str, SplitResult] = {}
    all_maps = list(maps) + list(gen_maps)
    n_workers = min(2, os.cpu_count() or 1) if workers is None else int(workers)
    pool = None
    if n_workers > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        ctx = multiprocessing.get_context("fork") if hasattr(os, "fork") else multiprocessing.get_context()
        pool = ProcessPoolExecutor(n_workers, mp_context=ctx, initializer=_init_worker, initargs=(all_maps,))
    else:
        _init_worker(all_maps)
    try:
        _run_splits(out_dir, sizes, logs, seed, maps, cfg, max_logs_per_split, pool, results, gen_maps)
    finally:
        if pool is not None:
            pool.shutdown()
    families_info = None
    if fams != DEFAULT_FAMILIES or with_gen:
        families_info = {"families": list(fams), "maps": {"train": {m.location: _family_of(m, fams) for m in maps}}}
        if with_gen:
            families_info["gen_families"] = list(gen_fams)
            families_info["maps"]["gen"] = {m.location: _family_of(m, gen_fams) for m in gen_maps}
    _write_summary(out_dir, seed, results, families_info)
    return results


def _family_of(m, families: Sequence[str]) -> str:
    from nuplan_pidimt.synth.map_model import LOCATIONS
    return families[LOCATIONS.index(m.location) % len(families)]


def _run_splits(out_dir, sizes, logs, seed, maps, cfg, max_logs_per_split, pool, results, gen_maps=()) -> None:
    offset = 0
    for split in ALL_SPLITS:
        if split not in sizes or (logs is None and int(sizes[split]) == 0):
            continue
        split_dir = os.path.join(out_dir, DATA_SUBDIR, split)
        os.makedirs(split_dir, exist_ok=True)
        split_maps, base = (gen_maps, len(maps)) if split == GEN_SPLIT else (maps, 0)
        res = _fill_split(split, None if logs is not None else int(sizes[split]), logs, seed, split_maps, split_dir,
                          cfg, max_logs_per_split, offset, pool, map_base=base)
        offset += res.logs_simulated
        results[split] = res
        with open(os.path.join(out_dir, "config", "scenario_filter", f"synth_{split}.yaml"), "w") as f:
            f.write(scenario_filter_yaml(res, CHALLENGE_TYPES))
        with open(os.path.join(out_dir, "config", "scenario_builder", f"synth_{split}.yaml"), "w") as f:
            f.write(scenario_builder_yaml(split))


def _write_summary(out_dir: str, seed: int, results: Dict[str, SplitResult],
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
    with open(os.path.join(out_dir, "benchmark.json"), "w") as f:
        json.dump(summary, f, indent=1, sort_keys=True)
        f.write("\n")
