"""Feature cache (devkit-free part): shards, failures, resume, plan guard, manifest, corrupt shards."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List

import pytest
import torch

from nuplan_pidimt.model.normalizer import compute_norm_stats
from nuplan_pidimt.training.cache import SamplingConfig, WorkItem, cache_samples, cache_work_items
from nuplan_pidimt.training.shards import ShardDataset, ShardError, read_manifest
from nuplan_pidimt.training.testing import TINY_FEATURES, structured_samples


SAMPLES = structured_samples(10, TINY_FEATURES, seed=0)
CALLS: List[str] = []


def _sample_fn(scenario: Any, iteration: int, cfg: Any) -> Dict[str, torch.Tensor]:
    """A stand-in scenario -> sample function: scenario = index into SAMPLES; index 4 raises."""
    CALLS.append(f"{scenario}@{iteration}")
    if scenario == 4:
        raise KeyError("no lane near the ego")
    return SAMPLES[scenario]


def _items(n: int = 10) -> List[WorkItem]:
    return [WorkItem(token=f"{i:016x}", log_name=f"log_{i % 2}", iteration=0, scenario=i) for i in range(n)]


def _run(cache_dir: Path, items: List[WorkItem], **kw: Any) -> Dict[str, Any]:
    return cache_work_items(items, str(cache_dir), _sample_fn, TINY_FEATURES, lambda fn, jobs: fn(jobs),
                            shard_size=4, progress=False, **kw)


def test_shards_manifest_and_failure_accounting(tmp_path: Path) -> None:
    CALLS.clear()
    manifest = _run(tmp_path, _items())
    assert manifest["counts"] == {"scenarios": 10, "work_items": 10, "samples": 9, "failures": 1, "shards": 3}
    assert [s["num_samples"] for s in manifest["shards"]] == [4, 3, 2]
    (failure,) = manifest["failures"]
    assert failure["token"] == f"{4:016x}" and "KeyError" in failure["error"] and "no lane" in failure["error"]
    lines = (tmp_path / "failures.jsonl").read_text().splitlines()
    assert [json.loads(x)["token"] for x in lines] == [f"{4:016x}"]
    assert manifest["feature_config"]["num_lanes"] == TINY_FEATURES.num_lanes
    assert manifest["last_run"]["samples_per_s_per_worker"] > 0 and read_manifest(tmp_path) == manifest
    ds = ShardDataset(tmp_path)
    assert len(ds) == 9
    ordered = [i for i in range(10) if i != 4]
    for k in (0, 3, 4, 8):  # samples keep the work order, across shard borders, skipping the failure
        assert torch.equal(ds[k]["agents_future"], SAMPLES[ordered[k]]["agents_future"])
    # normalisation statistics of the manifest = compute_norm_stats over the cached samples
    stacked = {key: torch.stack([SAMPLES[i][key] for i in ordered]) for key in SAMPLES[0]}
    expected = compute_norm_stats([stacked])
    for key, vals in expected.items():
        assert manifest["norm_stats"][key] == pytest.approx(vals, rel=1e-5, abs=1e-6), key


def test_rerun_resumes_and_rebuilds_only_missing_shards(tmp_path: Path) -> None:
    CALLS.clear()
    _run(tmp_path, _items())
    assert len(CALLS) == 10
    CALLS.clear()
    again = _run(tmp_path, _items())
    assert CALLS == [] and again["counts"]["samples"] == 9 and again["counts"]["failures"] == 1
    (tmp_path / "shard_00001.pt").unlink()  # an interrupted run: shard 1 never finished
    CALLS.clear()
    third = _run(tmp_path, _items())
    assert CALLS == ["4@0", "5@0", "6@0", "7@0"] and third["last_run"]["items_built"] == 4
    assert len(ShardDataset(tmp_path)) == 9


def test_a_different_plan_in_the_same_directory_is_refused(tmp_path: Path) -> None:
    _run(tmp_path, _items())
    with pytest.raises(ValueError, match="holds a different cache"):
        _run(tmp_path, _items(8))
    manifest = _run(tmp_path, _items(8), overwrite=True)
    assert manifest["counts"]["work_items"] == 8 and len(list(tmp_path.glob("shard_*.pt"))) == 2


def test_corrupt_or_missing_shard_is_named(tmp_path: Path) -> None:
    cache_samples(str(tmp_path), SAMPLES[:8], TINY_FEATURES, shard_size=4)
    shard = tmp_path / "shard_00001.pt"
    shard.write_bytes(b"\x00garbage")
    ds = ShardDataset(tmp_path)
    ds[0]  # shard 0 is fine
    with pytest.raises(ShardError, match=f"{shard}: corrupt shard"):
        ds[5]
    shard.unlink()
    with pytest.raises(ShardError, match=f"{shard}: listed in the manifest but missing"):
        ShardDataset(tmp_path)
    with pytest.raises(ShardError, match="manifest.json: cache manifest not found"):
        ShardDataset(tmp_path / "nowhere")


def test_shard_of_another_feature_config_is_rejected(tmp_path: Path) -> None:
    cache_samples(str(tmp_path), SAMPLES[:4], TINY_FEATURES, shard_size=4)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["feature_config"]["num_lanes"] = TINY_FEATURES.num_lanes + 1
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ShardError, match="lanes.*feature config expects"):
        ShardDataset(tmp_path)[0]


def test_preload_and_mmap_give_the_same_samples(tmp_path: Path) -> None:
    cache_samples(str(tmp_path), SAMPLES[:6], TINY_FEATURES, shard_size=4)
    a, b = ShardDataset(tmp_path, preload=True), ShardDataset(tmp_path, max_open_shards=1)
    for i in range(6):
        for key in SAMPLES[0]:
            assert torch.equal(a[i][key], b[i][key])


def test_sampling_iterations() -> None:
    assert SamplingConfig(stride=20).iterations(150) == [0, 20, 40, 60, 80, 100, 120, 140]
    assert SamplingConfig(stride=50, start=10, stop=120).iterations(150) == [10, 60, 110]
    assert SamplingConfig(stride=10, max_per_scenario=2).iterations(150) == [0, 10]
    with pytest.raises(ValueError, match="stride"):
        SamplingConfig(stride=0)
