"""``pidimt cache``: build the training feature cache from nuPlan (or synthetic nuPlan-format) scenarios.

Steps (:func:`cache_from_config`):

1. build the devkit worker pool (``worker=sequential | single_machine_thread_pool | ray_distributed``), the
   scenario builder and the scenario filter from the devkit's own hydra configs;
2. enumerate scenarios, sort them by (log, token), sample iterations (:class:`SamplingConfig`);
3. cut the (scenario, iteration) work list into shards of ``shard_size`` and skip shards already finished by an
   earlier run (a plan fingerprint guards against mixing different plans in one directory);
4. build features + targets with the very function the planner uses, in parallel through the devkit's
   ``worker_map`` (one task = one shard; a failed sample is logged with its token and counted, never fatal);
5. write ``manifest.json``: filter, feature config, counts, failures, normalisation statistics, throughput.

Everything below :func:`cache_from_config` is devkit-free (:func:`cache_work_items` takes any ``map_fn``), so the
sharding, resume and failure accounting are tested without nuPlan. The devkit is imported lazily, only here.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import torch
from torch import Tensor

from nuplan_pidimt.config import FeatureConfig
from nuplan_pidimt.schema import validate_batch
from nuplan_pidimt.training.provenance import git_commit, utc_now
from nuplan_pidimt.training.shards import (
    CACHE_VERSION,
    MANIFEST_FORMAT,
    atomic_write_json,
    atomic_write_text,
    evenly_spaced,
    read_shard,
    shard_name,
    write_shard,
)

logger = logging.getLogger(__name__)

SampleFn = Callable[[Any, int, FeatureConfig], Dict[str, Tensor]]


@dataclass(frozen=True)
class SamplingConfig:
    """Which iterations of each scenario become training samples: ``range(start, stop, stride)``."""

    stride: int = 20  # iterations between samples (nuPlan scenarios iterate at 0.1 s: 20 -> one sample per 2 s)
    start: int = 0
    stop: Optional[int] = None  # None -> the scenario's number of iterations
    max_per_scenario: Optional[int] = None  # cap after striding (None -> no cap)

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ValueError(f"SamplingConfig.stride must be >= 1, got {self.stride}")
        if self.start < 0:
            raise ValueError(f"SamplingConfig.start must be >= 0, got {self.start}")
        if self.stop is not None and self.stop <= self.start:
            raise ValueError(f"SamplingConfig.stop={self.stop} must be > start={self.start}")
        if self.max_per_scenario is not None and self.max_per_scenario < 1:
            raise ValueError(f"SamplingConfig.max_per_scenario must be >= 1 or null, got {self.max_per_scenario}")

    def iterations(self, num_iterations: int) -> List[int]:
        stop = num_iterations if self.stop is None else min(self.stop, num_iterations)
        its = list(range(self.start, stop, self.stride))
        return its if self.max_per_scenario is None else its[: self.max_per_scenario]


@dataclass
class WorkItem:
    """One training sample to build: a scenario (any object ``sample_fn`` accepts) at an iteration."""

    token: str
    log_name: str
    iteration: int
    scenario: Any = None


@dataclass
class ShardJob:
    index: int
    items: List[WorkItem]
    path: str
    feature_cfg: FeatureConfig
    sample_fn: SampleFn


@dataclass
class ShardResult:
    index: int
    num_items: int
    num_samples: int
    failures: List[Dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0


def _sidecar(path: Path) -> Path:
    return path.with_suffix(".json")


def build_shard(job: ShardJob) -> ShardResult:
    """Build every sample of one shard (failures caught and recorded) and write the shard + its sidecar."""
    t0 = time.perf_counter()
    samples: List[Dict[str, Tensor]] = []
    tokens: List[str] = []
    iterations: List[int] = []
    failures: List[Dict[str, Any]] = []
    for item in job.items:
        try:
            sample = job.sample_fn(item.scenario, item.iteration, job.feature_cfg)
            batch = {k: v.unsqueeze(0) for k, v in sample.items()}
            validate_batch(batch, job.feature_cfg, require_targets=True)
        except Exception as e:  # noqa: BLE001 - one bad scenario must never kill the run
            failures.append({"token": item.token, "log_name": item.log_name, "iteration": item.iteration,
                             "error": f"{type(e).__name__}: {e}",
                             "where": traceback.format_exc(limit=-2).strip().splitlines()[-3:]})
            logger.warning("cache: scenario %s (log %s) iteration %d failed: %s: %s", item.token, item.log_name,
                           item.iteration, type(e).__name__, e)
            continue
        samples.append({k: v.contiguous() for k, v in sample.items()})
        tokens.append(item.token)
        iterations.append(item.iteration)
    path = Path(job.path)
    write_shard(path, job.index, samples, tokens, iterations)
    result = ShardResult(index=job.index, num_items=len(job.items), num_samples=len(samples), failures=failures,
                         seconds=time.perf_counter() - t0)
    atomic_write_json(_sidecar(path), dataclasses.asdict(result) | {"file": path.name})
    return result


def build_shards(jobs: List[ShardJob]) -> List[ShardResult]:
    """The function mapped by the worker pool (list in, list out, as the devkit's ``worker_map`` wants)."""
    # one torch thread per worker process: the pool provides the parallelism. The setting is process-wide, so it
    # is only touched from a process's main thread (sequential / ray workers), never from pool threads.
    own_thread = threading.current_thread() is threading.main_thread()
    threads = torch.get_num_threads()
    if own_thread:
        torch.set_num_threads(1)
    try:
        return [build_shard(job) for job in jobs]
    finally:
        if own_thread:
            torch.set_num_threads(threads)


def _read_sidecar(path: Path) -> Optional[Dict[str, Any]]:
    """The finished-shard record, or None when the shard must be (re)built."""
    side = _sidecar(path)
    if not (side.exists() and path.exists() and path.stat().st_size > 0):
        return None
    try:
        record = json.loads(side.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or record.get("file") != path.name:
        return None
    return record


def plan_fingerprint(items: Sequence[WorkItem], feature_cfg: FeatureConfig, shard_size: int) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"features": dataclasses.asdict(feature_cfg), "shard_size": shard_size,
                         "version": CACHE_VERSION}, sort_keys=True).encode())
    for it in items:
        h.update(f"{it.log_name}/{it.token}@{it.iteration};".encode())
    return h.hexdigest()[:32]


def _prepare_dir(cache_dir: Path, fingerprint: str, num_shards: int, overwrite: bool) -> None:
    plan_path = cache_dir / "plan.json"
    cache_dir.mkdir(parents=True, exist_ok=True)
    if plan_path.exists():
        try:
            old = json.loads(plan_path.read_text())
        except ValueError:
            old = {}
        if old.get("fingerprint") != fingerprint:
            if not overwrite:
                raise ValueError(f"cache dir {cache_dir} holds a different cache (plan fingerprint "
                                 f"{old.get('fingerprint')} != {fingerprint}: other scenarios, sampling, shard size "
                                 f"or feature config); pass overwrite=true or choose another cache_dir")
            for p in list(cache_dir.glob("shard_*.pt")) + list(cache_dir.glob("shard_*.json")):
                p.unlink()
            for name in ("manifest.json", "failures.jsonl"):
                if (cache_dir / name).exists():
                    (cache_dir / name).unlink()
    atomic_write_json(plan_path, {"fingerprint": fingerprint, "num_shards": num_shards})


def _progress(total: int, desc: str) -> Any:
    try:
        from tqdm import tqdm
        return tqdm(total=total, desc=desc, unit="sample", dynamic_ncols=True, mininterval=1.0)
    except ImportError:  # pragma: no cover - tqdm ships with the devkit deps
        return None


def norm_stats_from_cache(cache_dir: Path, shard_files: Sequence[str], feature_cfg: FeatureConfig,
                          max_shards: Optional[int] = None) -> Dict[str, List[float]]:
    """:func:`~nuplan_pidimt.model.normalizer.compute_norm_stats` over (evenly spaced) shards of the cache."""
    from nuplan_pidimt.model.normalizer import compute_norm_stats

    return compute_norm_stats(read_shard(cache_dir / f, feature_cfg)["tensors"]
                              for f in evenly_spaced(shard_files, max_shards))


def cache_work_items(items: Sequence[WorkItem], cache_dir: str, sample_fn: SampleFn, feature_cfg: FeatureConfig,
                     map_fn: Callable[[Callable[[List[ShardJob]], List[ShardResult]], List[ShardJob]],
                                      List[ShardResult]],
                     num_workers: int = 1, shard_size: int = 256, overwrite: bool = False,
                     info: Optional[Mapping[str, Any]] = None, norm_stats_max_shards: Optional[int] = 64,
                     shards_per_worker_per_wave: int = 2, progress: bool = True) -> Dict[str, Any]:
    """Cache ``items`` (ordered; the order defines the shards) into ``cache_dir``; returns the manifest.

    :param map_fn: ``map_fn(build_shards, jobs) -> results`` (the devkit's ``worker_map`` bound to a pool, or any
        equivalent); called once per wave of ``num_workers * shards_per_worker_per_wave`` shards so the progress
        bar moves and an interruption loses at most one wave.
    :param info: extra JSON-safe facts for the manifest (filter, builder, sampling, ...).
    """
    if shard_size < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    root = Path(cache_dir)
    items = list(items)
    num_shards = (len(items) + shard_size - 1) // shard_size
    fingerprint = plan_fingerprint(items, feature_cfg, shard_size)
    _prepare_dir(root, fingerprint, num_shards, overwrite)

    records: Dict[int, Dict[str, Any]] = {}
    pending: List[ShardJob] = []
    for k in range(num_shards):
        path = root / shard_name(k)
        record = _read_sidecar(path)
        if record is not None:
            records[k] = record
        else:
            pending.append(ShardJob(index=k, items=items[k * shard_size:(k + 1) * shard_size], path=str(path),
                                    feature_cfg=feature_cfg, sample_fn=sample_fn))
    if records:
        logger.info("cache: resuming, %d of %d shards already finished", len(records), num_shards)

    # --- build the pending shards in waves through the worker pool ----------------------------------------------
    num_workers = max(1, int(num_workers))
    wave = max(1, num_workers * max(1, shards_per_worker_per_wave))
    todo_items = sum(len(j.items) for j in pending)
    bar = _progress(todo_items, "pidimt cache") if progress and pending else None
    t0 = time.perf_counter()
    done_items = 0
    done_failures = 0
    done_scenarios = len({(it.log_name, it.token) for job in pending for it in job.items})
    for w in range(0, len(pending), wave):
        results = map_fn(build_shards, pending[w:w + wave])
        for r in results:
            records[r.index] = dataclasses.asdict(r) | {"file": shard_name(r.index)}
            done_items += r.num_items
            done_failures += len(r.failures)
        if bar is not None:
            bar.update(sum(r.num_items for r in results))
            bar.set_postfix(failed=done_failures, refresh=False)
    if bar is not None:
        bar.close()
    build_s = time.perf_counter() - t0

    # --- manifest -------------------------------------------------------------------------------------------------
    shards = [{"file": shard_name(k), "num_samples": int(records[k]["num_samples"])} for k in range(num_shards)]
    failures = [f for k in range(num_shards) for f in records[k].get("failures", [])]
    atomic_write_text(root / "failures.jsonl", "".join(json.dumps(f) + "\n" for f in failures))
    non_empty = [s["file"] for s in shards if s["num_samples"] > 0]
    num_samples = sum(s["num_samples"] for s in shards)
    t1 = time.perf_counter()
    norm_stats = norm_stats_from_cache(root, non_empty, feature_cfg, norm_stats_max_shards) if non_empty else None
    stats_s = time.perf_counter() - t1
    rate = done_items / build_s if build_s > 0 and done_items else None
    manifest: Dict[str, Any] = {
        "format": MANIFEST_FORMAT,
        "version": CACHE_VERSION,
        "created": utc_now(),
        "git_commit": git_commit(),
        "fingerprint": fingerprint,
        "feature_config": dataclasses.asdict(feature_cfg),
        "shard_size": shard_size,
        "counts": {
            "scenarios": len({(it.log_name, it.token) for it in items}),
            "work_items": len(items),
            "samples": num_samples,
            "failures": len(failures),
            "shards": num_shards,
        },
        "failures": failures[:1000],  # all of them are in failures.jsonl
        "shards": shards,
        "norm_stats": norm_stats,
        "last_run": {
            "items_built": done_items,
            "failures": done_failures,
            "build_s": round(build_s, 3),
            "norm_stats_s": round(stats_s, 3),
            "workers": num_workers,
            "samples_per_s": None if rate is None else round(rate, 3),
            "samples_per_s_per_worker": None if rate is None else round(rate / num_workers, 3),
            "scenarios_built": done_scenarios,
            "scenarios_per_s_per_worker": None if rate is None else round(done_scenarios / build_s / num_workers, 4),
        },
    }
    manifest.update(dict(info or {}))
    atomic_write_json(root / "manifest.json", manifest)
    msg = (f"cache: {num_samples} samples from {manifest['counts']['scenarios']} scenarios in {num_shards} shards "
           f"at {root}; {len(failures)} failed (see failures.jsonl)")
    if rate is not None:
        msg += (f"; this run built {done_items} samples of {done_scenarios} scenarios in {build_s:.1f} s = "
                f"{rate:.2f} samples/s with {num_workers} worker(s) = {rate / num_workers:.2f} samples/s and "
                f"{done_scenarios / build_s / num_workers:.3f} scenarios/s per worker")
    logger.info(msg)
    print(msg, flush=True)
    return manifest


def _given_sample(sample: Dict[str, Tensor], iteration: int, feature_cfg: FeatureConfig) -> Dict[str, Tensor]:
    if isinstance(sample, BaseException):
        raise sample
    return sample


def cache_samples(cache_dir: str, samples: Sequence[Any], feature_cfg: FeatureConfig, shard_size: int = 256,
                  tokens: Optional[Sequence[str]] = None, **kwargs: Any) -> Dict[str, Any]:
    """Cache ready-made samples (dicts of the schema's keys, no batch dim) through the same shard/manifest path.

    An entry that is an exception instance stands for a failing scenario (it is recorded as a failure). Used for
    hand-made caches (tests, ``pidimt bench``) and to re-shard existing data.
    """
    tokens = list(tokens) if tokens is not None else [f"{i:016x}" for i in range(len(samples))]
    items = [WorkItem(token=t, log_name="in_memory", iteration=0, scenario=s) for t, s in zip(tokens, samples)]
    kwargs.setdefault("progress", False)
    return cache_work_items(items, cache_dir, _given_sample, feature_cfg, lambda fn, jobs: fn(jobs),
                            shard_size=shard_size, **kwargs)


# ----------------------------------------------------------------------------------------------------------------
# nuPlan side (devkit imported lazily)
# ----------------------------------------------------------------------------------------------------------------
def build_training_sample(scenario: Any, iteration: int, feature_cfg: FeatureConfig) -> Dict[str, Tensor]:
    """Features + targets of ``scenario`` at ``iteration``: the planner's own feature function.

    Returns one sample (no batch dim) with every key of :mod:`nuplan_pidimt.schema` (inputs and targets).
    """
    from nuplan_pidimt.nuplan.feature_builder import features_from_scenario

    return dict(features_from_scenario(scenario, iteration, feature_cfg, with_targets=True))


def feature_config_from_cfg(cfg: Mapping[str, Any]) -> FeatureConfig:
    """``features`` (overrides of :class:`FeatureConfig`) or ``model_preset`` (its feature config)."""
    from nuplan_pidimt.config import get_preset

    preset = cfg.get("model_preset")
    base = get_preset(preset).features if preset else FeatureConfig()
    overrides = dict(cfg.get("features") or {})
    unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(FeatureConfig)})
    if unknown:
        raise ValueError(f"cache config: unknown feature option(s) {unknown}")
    return dataclasses.replace(base, **overrides) if overrides else base


def cache_from_config(cfg: Any) -> Dict[str, Any]:
    """Run the whole cache job described by the hydra config ``cfg`` (see ``config/training/cache.yaml``)."""
    from nuplan.planning.script.builders.scenario_building_builder import build_scenario_builder
    from nuplan.planning.script.builders.scenario_filter_builder import build_scenario_filter
    from nuplan.planning.script.builders.worker_pool_builder import build_worker
    from nuplan.planning.utils.multithreading.worker_utils import worker_map
    from omegaconf import OmegaConf

    if not cfg.get("cache_dir"):
        raise ValueError("cache_dir must be set (e.g. cache_dir=/data/pidimt_cache/train)")
    feature_cfg = feature_config_from_cfg(OmegaConf.to_container(cfg, resolve=True))
    sampling = SamplingConfig(**OmegaConf.to_container(cfg.sampling, resolve=True))
    filter_cfg = cfg.scenario_filter
    if cfg.get("scenario_filter_yaml"):
        path = Path(str(cfg.scenario_filter_yaml))
        if not path.exists():
            raise ValueError(f"scenario_filter_yaml {path} not found")
        filter_cfg = OmegaConf.load(path)
        if "_target_" not in filter_cfg:  # a filter group file may nest under its group name
            filter_cfg = filter_cfg.get("scenario_filter", filter_cfg)

    worker = build_worker(cfg)
    t0 = time.perf_counter()
    builder = build_scenario_builder(cfg)
    scenarios = builder.get_scenarios(build_scenario_filter(filter_cfg), worker)
    scenarios = sorted(scenarios, key=lambda s: (s.log_name, s.token))
    items = [WorkItem(token=s.token, log_name=s.log_name, iteration=i, scenario=s)
             for s in scenarios for i in sampling.iterations(s.get_number_of_iterations())]
    enumerate_s = time.perf_counter() - t0
    logger.info("cache: %d scenarios -> %d samples (enumerated in %.1f s)", len(scenarios), len(items), enumerate_s)
    if not items:
        raise ValueError("the scenario filter selected no scenarios (check scenario_builder.data_root, the filter, "
                         "and that the logs hold the filtered scenario types)")

    def map_fn(fn: Callable[[List[ShardJob]], List[ShardResult]], jobs: List[ShardJob]) -> List[ShardResult]:
        return worker_map(worker, fn, jobs)

    info = {
        "scenario_filter": OmegaConf.to_container(filter_cfg, resolve=True),
        "scenario_builder": {k: v for k, v in OmegaConf.to_container(cfg.scenario_builder, resolve=True).items()
                             if k in ("_target_", "data_root", "map_root", "map_version", "db_files")},
        "sampling": dataclasses.asdict(sampling),
        "worker": OmegaConf.to_container(cfg.worker, resolve=True),
        "enumerate_s": round(enumerate_s, 3),
    }
    try:
        return cache_work_items(items, str(cfg.cache_dir), build_training_sample, feature_cfg, map_fn,
                                num_workers=worker.number_of_threads, shard_size=int(cfg.shard_size),
                                overwrite=bool(cfg.overwrite), info=info,
                                norm_stats_max_shards=cfg.get("norm_stats_max_shards"),
                                shards_per_worker_per_wave=int(cfg.get("shards_per_worker_per_wave", 2)),
                                progress=bool(cfg.get("progress", True)))
    finally:
        _shutdown_ray()


def _shutdown_ray() -> None:
    try:
        import ray
    except ImportError:  # pragma: no cover
        return
    if ray.is_initialized():
        ray.shutdown()


def main(argv: Optional[List[str]] = None) -> int:
    """``pidimt cache [overrides]``, e.g. ``cache_dir=... scenario_builder.data_root=... worker=ray_distributed``."""
    from nuplan_pidimt.training.hydra_app import run_hydra_app

    def task(cfg: Any) -> int:
        manifest = cache_from_config(cfg)
        return 0 if manifest["counts"]["samples"] > 0 else 1

    return run_hydra_app("cache", list(argv or []), task, prog="pidimt cache")


if __name__ == "__main__":  # pragma: no cover
    import sys

    sys.exit(main(sys.argv[1:]))
