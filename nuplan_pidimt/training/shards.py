"""The on-disk feature cache: tensor shards + a JSON manifest, and the dataset that reads them.

Layout of a cache directory::

    <cache_dir>/
      manifest.json            # written last: filter, feature config, counts, failures, shards, norm stats
      plan.json                # the work plan fingerprint (lets a re-run resume only the same plan)
      shard_00000.pt           # torch.save({"format", "version", "index", "num_samples", "tensors", ...})
      shard_00000.json         # sidecar written after the .pt: marks the shard finished (+ its failures)
      failures.jsonl           # every failed (scenario token, iteration) with its error

A shard's ``tensors`` are the schema's keys (:mod:`nuplan_pidimt.schema`) stacked along a leading sample axis
``[n, ...]``, plus ``tokens`` / ``iterations`` lists naming each sample's scenario token and iteration. Shards are
read lazily with ``torch.load(mmap=True, weights_only=True)``, so a nuPlan-sized cache never has to fit in RAM.

Several caches (e.g. an old 100-log cache and a new 300-log one) are trained on as their union through
:class:`ConcatShardDataset`; :func:`combined_norm_stats` gives the normalisation statistics of that union.
"""
from __future__ import annotations

import bisect
import dataclasses
import json
import os
from collections import OrderedDict
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Union

import torch
from torch import Tensor
from torch.utils.data import Dataset

from nuplan_pidimt.checkpoint import atomic_torch_save, atomic_write
from nuplan_pidimt.config import FeatureConfig
from nuplan_pidimt.schema import INPUT_KEYS, TARGET_KEYS, expected_shapes

SHARD_FORMAT = "nuplan_pidimt.shard"
MANIFEST_FORMAT = "nuplan_pidimt.cache_manifest"
CACHE_VERSION = 1
SAMPLE_KEYS = INPUT_KEYS + TARGET_KEYS
PathLike = Union[str, "os.PathLike[str]"]


class ShardError(ValueError):
    """A cache file is unusable; the message names the file and the problem."""

    def __init__(self, path: PathLike, problem: str) -> None:
        self.path = str(path)
        super().__init__(f"cache file {self.path}: {problem}")


def shard_name(index: int) -> str:
    return f"shard_{index:05d}.pt"


def atomic_write_text(path: PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) atomically (:func:`nuplan_pidimt.checkpoint.atomic_write`)."""
    atomic_write(path, lambda f: f.write(text.encode("utf-8")))


def atomic_write_json(path: PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=False, default=str) + "\n")


def stack_samples(samples: Sequence[Mapping[str, Tensor]]) -> Dict[str, Tensor]:
    """Per-sample dicts (no batch dim) -> one dict of ``[n, ...]`` tensors over :data:`SAMPLE_KEYS`."""
    return {k: torch.stack([s[k] for s in samples]) for k in SAMPLE_KEYS}


def write_shard(path: PathLike, index: int, samples: Sequence[Mapping[str, Tensor]], tokens: Sequence[str],
                iterations: Sequence[int]) -> None:
    """Atomically write one shard of ``len(samples)`` samples (may be 0: every scenario of it failed)."""
    if not (len(samples) == len(tokens) == len(iterations)):
        raise ValueError(f"write_shard: {len(samples)} samples, {len(tokens)} tokens, {len(iterations)} iterations")
    payload = {
        "format": SHARD_FORMAT,
        "version": CACHE_VERSION,
        "index": int(index),
        "num_samples": len(samples),
        "tensors": stack_samples(samples) if samples else {},
        "tokens": [str(t) for t in tokens],
        "iterations": [int(i) for i in iterations],
    }
    atomic_torch_save(payload, path)


def read_shard(path: PathLike, feature_cfg: Optional[FeatureConfig] = None, mmap: bool = True) -> Dict[str, Any]:
    """Load and validate a shard; with ``feature_cfg`` also check every key's per-sample shape and dtype.

    :raises ShardError: missing, empty, corrupt, foreign or mis-shaped file (the message names it).
    """
    p = Path(path)
    if not p.exists():
        raise ShardError(p, "shard file not found (cache incomplete? re-run `pidimt cache` to finish it)")
    if p.stat().st_size == 0:
        raise ShardError(p, "shard file is empty (0 bytes)")
    try:
        payload = torch.load(str(p), map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as e:  # noqa: BLE001 - torch raises many exception types on corrupt input
        raise ShardError(p, f"corrupt shard, cannot be read ({type(e).__name__}: {e}); delete it and re-run "
                            f"`pidimt cache` to rebuild it") from e
    if not isinstance(payload, dict) or payload.get("format") != SHARD_FORMAT:
        raise ShardError(p, f"not a nuplan_pidimt shard (no format marker {SHARD_FORMAT!r})")
    n = payload.get("num_samples")
    tensors = payload.get("tensors")
    if not isinstance(n, int) or not isinstance(tensors, dict):
        raise ShardError(p, "shard lacks num_samples / tensors")
    if n == 0:
        return payload
    missing = [k for k in SAMPLE_KEYS if k not in tensors]
    if missing:
        raise ShardError(p, f"shard lacks keys {missing}")
    shapes = expected_shapes(feature_cfg) if feature_cfg is not None else None
    for key in SAMPLE_KEYS:
        t = tensors[key]
        if not isinstance(t, Tensor) or t.dim() == 0 or t.shape[0] != n:
            raise ShardError(p, f"tensor {key!r} does not hold {n} samples (shape "
                                f"{tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__})")
        if shapes is not None:
            shape, dtype = shapes[key]
            if tuple(t.shape[1:]) != shape or t.dtype != dtype:
                raise ShardError(p, f"tensor {key!r} is {tuple(t.shape[1:])} {t.dtype} per sample, the feature "
                                    f"config expects {shape} {dtype} (cache built with another feature config?)")
    return payload


def read_manifest(cache_dir: PathLike) -> Dict[str, Any]:
    """Load ``<cache_dir>/manifest.json``; :class:`ShardError` naming it when missing or unreadable."""
    path = Path(cache_dir) / "manifest.json"
    if not path.exists():
        raise ShardError(path, "cache manifest not found (is this a `pidimt cache` output directory, and did the "
                               "cache run finish?)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ShardError(path, f"manifest is not valid JSON ({e})") from e
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        raise ShardError(path, f"not a nuplan_pidimt cache manifest (format marker {MANIFEST_FORMAT!r} missing)")
    for key in ("feature_config", "shards"):
        if key not in manifest:
            raise ShardError(path, f"manifest lacks {key!r}")
    return manifest


def manifest_feature_config(manifest: Mapping[str, Any]) -> FeatureConfig:
    return FeatureConfig(**manifest["feature_config"])


class ShardDataset(Dataset):
    """Map-style dataset over a cache directory: item ``i`` -> one sample dict (schema keys, no batch dim).

    Shards are opened lazily (memory-mapped) and kept in a small LRU; ``preload=True`` reads every shard into RAM
    once (fastest for small caches). The sample order is the manifest's shard order, then order within a shard.

    :param expect_features: when given, the cache's feature config must equal it (else ValueError naming both).
    """

    def __init__(self, cache_dir: PathLike, preload: bool = False, max_open_shards: int = 16,
                 expect_features: Optional[FeatureConfig] = None) -> None:
        self.cache_dir = Path(cache_dir)
        self.manifest = read_manifest(self.cache_dir)
        self.feature_cfg = manifest_feature_config(self.manifest)
        if expect_features is not None and expect_features != self.feature_cfg:
            raise ValueError(f"cache {self.cache_dir} was built with feature config {self.feature_cfg}, the model "
                             f"expects {expect_features}; rebuild the cache with the model's feature config")
        self.files: List[Path] = []
        counts: List[int] = []
        for entry in self.manifest["shards"]:
            if int(entry["num_samples"]) <= 0:
                continue
            path = self.cache_dir / entry["file"]
            if not path.exists():
                raise ShardError(path, "listed in the manifest but missing")
            self.files.append(path)
            counts.append(int(entry["num_samples"]))
        self.counts = counts
        self.offsets = [0]
        for c in counts:
            self.offsets.append(self.offsets[-1] + c)
        self.max_open_shards = max(1, int(max_open_shards))
        self._open: "OrderedDict[int, Dict[str, Tensor]]" = OrderedDict()
        self.preloaded = preload
        if preload:
            self.max_open_shards = max(len(self.files), 1)
            for i in range(len(self.files)):
                self._shard(i)

    def __len__(self) -> int:
        return self.offsets[-1]

    def _shard(self, i: int) -> Dict[str, Tensor]:
        if i in self._open:
            self._open.move_to_end(i)
            return self._open[i]
        payload = read_shard(self.files[i], self.feature_cfg, mmap=not self.preloaded)
        if payload["num_samples"] != self.counts[i]:
            raise ShardError(self.files[i], f"holds {payload['num_samples']} samples, the manifest says "
                                            f"{self.counts[i]} (stale manifest? re-run `pidimt cache`)")
        tensors = {k: payload["tensors"][k] for k in SAMPLE_KEYS}  # preloaded: read into RAM (mmap=False)
        self._open[i] = tensors
        while len(self._open) > self.max_open_shards:
            self._open.popitem(last=False)
        return tensors

    def locate(self, index: int) -> "tuple[int, int]":
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"sample index {index} out of range for a cache of {len(self)}")
        shard = bisect.bisect_right(self.offsets, index) - 1
        return shard, index - self.offsets[shard]

    def __getitem__(self, index: int) -> Dict[str, Tensor]:
        shard, j = self.locate(int(index))
        tensors = self._shard(shard)
        return {k: v[j] for k, v in tensors.items()}

    def iter_shards(self) -> Iterator[Dict[str, Tensor]]:
        """Every shard's tensors as one batch-like dict (for statistics)."""
        for i in range(len(self.files)):
            yield self._shard(i)

    def __getstate__(self) -> Dict[str, Any]:  # DataLoader workers re-open their own shards
        state = dict(self.__dict__)
        if not self.preloaded:
            state["_open"] = OrderedDict()
        return state


def evenly_spaced(items: Sequence[Any], max_n: Optional[int]) -> List[Any]:
    """At most ``max_n`` of ``items``, evenly spaced (all of them when ``max_n`` is None or not smaller)."""
    items = list(items)
    if max_n is None or len(items) <= max_n:
        return items
    step = len(items) / float(max_n)
    return [items[int(i * step)] for i in range(max_n)]


def _feature_diff(a: FeatureConfig, b: FeatureConfig) -> Dict[str, Any]:
    """Fields where two feature configs differ: ``{name: (a's value, b's value)}``."""
    da, db = dataclasses.asdict(a), dataclasses.asdict(b)
    return {k: (da[k], db.get(k)) for k in da if da[k] != db.get(k)}


class ConcatShardDataset(Dataset):
    """The union of several caches, item ``i`` -> one sample dict; items in cache order (all of cache 0, then 1...).

    Every cache must have been built with the same feature config (a ValueError names both caches and the
    differing fields). Each cache is one :class:`ShardDataset` (own LRU of memory-mapped shards); ``len`` is the
    sum of theirs, so a sampler over it (``seed + epoch`` permutation of ``range(len)``) gives the same data order
    whenever the cache list (order and content) is the same.
    """

    def __init__(self, cache_dirs: Sequence[PathLike], preload: bool = False, max_open_shards: int = 16,
                 expect_features: Optional[FeatureConfig] = None) -> None:
        if isinstance(cache_dirs, (str, os.PathLike)):
            cache_dirs = [cache_dirs]
        if len(cache_dirs) == 0:
            raise ValueError("ConcatShardDataset needs at least one cache directory")
        self.datasets: List[ShardDataset] = [ShardDataset(d, preload=preload, max_open_shards=max_open_shards,
                                                          expect_features=expect_features) for d in cache_dirs]
        first = self.datasets[0]
        for ds in self.datasets[1:]:
            if ds.feature_cfg != first.feature_cfg:
                diff = _feature_diff(first.feature_cfg, ds.feature_cfg)
                raise ValueError(f"caches {first.cache_dir} and {ds.cache_dir} were built with different feature "
                                 f"configs (differing fields, first vs second: {diff}; full configs: "
                                 f"{first.feature_cfg} vs {ds.feature_cfg}); several training caches must share one "
                                 f"feature config")
        self.feature_cfg = first.feature_cfg
        self.cache_dirs = [ds.cache_dir for ds in self.datasets]
        self.manifests = [ds.manifest for ds in self.datasets]
        self.offsets = [0]
        for ds in self.datasets:
            self.offsets.append(self.offsets[-1] + len(ds))

    def __len__(self) -> int:
        return self.offsets[-1]

    def locate(self, index: int) -> "tuple[int, int]":
        """``index`` -> (cache number, index within that cache)."""
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"sample index {index} out of range for {len(self.datasets)} caches of {len(self)} "
                             f"samples in all")
        c = bisect.bisect_right(self.offsets, index) - 1  # skips empty caches (equal offsets)
        return c, index - self.offsets[c]

    def __getitem__(self, index: int) -> Dict[str, Tensor]:
        c, j = self.locate(int(index))
        return self.datasets[c][j]

    def iter_shards(self) -> Iterator[Dict[str, Tensor]]:
        """Every shard of every cache, in cache order (for statistics)."""
        for ds in self.datasets:
            yield from ds.iter_shards()


def combined_norm_stats(datasets: Sequence[ShardDataset], max_shards: Optional[int] = None) -> Dict[str, List[float]]:
    """Normalisation statistics of the union of several caches, from their shards.

    The manifests' ``norm_stats`` hold only means and floored stds (no per-channel valid-row counts), so they
    cannot be pooled exactly; instead :func:`~nuplan_pidimt.model.normalizer.compute_norm_stats` runs over the
    shards of all caches together, i.e. sums and squared sums are pooled over every valid row (count-weighted
    means, pooled variances). With ``max_shards`` set and more shards than that, ``max_shards`` shards evenly
    spaced over the caches' concatenated shard list are used (each cache contributes in proportion to its shard
    count; the way ``pidimt cache`` subsamples one cache).
    """
    from nuplan_pidimt.model.normalizer import compute_norm_stats

    refs = [(ds, i) for ds in datasets for i in range(len(ds.files))]
    if not refs:
        raise ValueError(f"no non-empty shards in caches {[str(ds.cache_dir) for ds in datasets]}")
    return compute_norm_stats(ds._shard(i) for ds, i in evenly_spaced(refs, max_shards))
