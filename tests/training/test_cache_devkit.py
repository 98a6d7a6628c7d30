"""`pidimt cache` end to end with the devkit: synthetic nuPlan-format logs -> shards -> dataset."""
from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("nuplan")

import torch  # noqa: E402

from nuplan_pidimt.schema import validate_batch  # noqa: E402
from nuplan_pidimt.training.cache import main as cache_main  # noqa: E402
from nuplan_pidimt.training.shards import ShardDataset  # noqa: E402
from nuplan_pidimt.training.trainer import collate  # noqa: E402


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from nuplan_pidimt.synth.benchmark import generate_benchmark

    root = tmp_path_factory.mktemp("synth")
    generate_benchmark(str(root), seed=0, split_sizes={"train": 2})
    return root


def _argv(synth: Path, cache_dir: Path, *extra: str) -> list:
    return [f"cache_dir={cache_dir}", f"scenario_builder.data_root={synth}/nuplan-v1.1/splits/train",
            f"scenario_builder.map_root={synth}/maps", f"scenario_builder.sensor_root={synth}/nuplan-v1.1/sensor_blobs",
            f"scenario_filter_yaml={synth}/config/scenario_filter/synth_train.yaml", "sampling.stride=50",
            "shard_size=2", "progress=false", *extra]


@pytest.mark.devkit
def test_pidimt_cache_on_synthetic_scenarios(synth: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NUPLAN_DATA_ROOT", str(synth))
    monkeypatch.setenv("NUPLAN_MAPS_ROOT", str(synth / "maps"))
    seq = tmp_path / "seq"
    assert cache_main(_argv(synth, seq, "worker=sequential")) == 0
    ds = ShardDataset(seq)
    m = ds.manifest
    # 2 scenarios x iterations {0, 50, 100, 150} (151 iterations of 0.1 s), 2 samples per shard
    assert m["counts"] == {"scenarios": 2, "work_items": 8, "samples": 8, "failures": 0, "shards": 4}
    assert m["scenario_filter"]["scenario_tokens"] and m["git_commit"] is not None
    assert m["norm_stats"]["agents_past_std"][0] > 0 and m["last_run"]["samples_per_s_per_worker"] > 0
    batch = collate([ds[i] for i in range(len(ds))])
    validate_batch(batch, ds.feature_cfg, require_targets=True)
    assert bool(batch["agents_future_mask"][:, 0].any())  # the ego has a logged future

    # a second run resumes: nothing to rebuild
    assert cache_main(_argv(synth, seq, "worker=sequential")) == 0
    assert ShardDataset(seq).manifest["last_run"]["items_built"] == 0

    # the thread pool (2 workers) builds the very same samples
    par = tmp_path / "par"
    assert cache_main(_argv(synth, par, "worker=single_machine_thread_pool", "worker.max_workers=2")) == 0
    ds2 = ShardDataset(par)
    assert ds2.manifest["last_run"]["workers"] == 2
    for i in range(len(ds)):
        for key, value in ds[i].items():
            assert torch.equal(value, ds2[i][key]), key
