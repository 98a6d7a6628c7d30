"""Training on several feature caches at once, their pooled statistics, resume rules, and fine-tuning stats."""
from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Dict, List

import pytest
import torch

from nuplan_pidimt.checkpoint import Checkpoint, CheckpointError, build_model, load_checkpoint_with_state, \
    save_checkpoint
from nuplan_pidimt.model.normalizer import compute_norm_stats
from nuplan_pidimt.training.cache import cache_samples
from nuplan_pidimt.training.shards import ConcatShardDataset, ShardDataset, combined_norm_stats
from nuplan_pidimt.training.testing import TINY_FEATURES, make_tiny_cache, structured_samples, tiny_model_overrides
from nuplan_pidimt.training.train_config import DataConfig, TrainConfig
from nuplan_pidimt.training.trainer import Trainer

N_A, N_B = 40, 24  # samples of cache a (shards 16, 16, 8) and b (shards 8, 8, 8)


@pytest.fixture(scope="module")
def caches(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Caches a and b split one sample list; ``union`` holds all of it in one cache; ``other`` is another scene set."""
    root = tmp_path_factory.mktemp("multi")
    samples = structured_samples(N_A + N_B, seed=3)
    tokens = [f"tok{i:05d}" for i in range(N_A + N_B)]
    cache_samples(str(root / "a"), samples[:N_A], TINY_FEATURES, shard_size=16, tokens=tokens[:N_A])
    cache_samples(str(root / "b"), samples[N_A:], TINY_FEATURES, shard_size=8, tokens=tokens[N_A:])
    cache_samples(str(root / "union"), samples, TINY_FEATURES, shard_size=16, tokens=tokens)
    make_tiny_cache(str(root / "other"), n=32, shard_size=16, seed=11)
    return root


def _cfg(out: Path, train_cache: object, **kw: object) -> TrainConfig:
    d: Dict[str, object] = {"output_dir": str(out), "model_overrides": tiny_model_overrides(),
                            "data": {"train_cache": train_cache, "batch_size": 16},
                            "schedule": {"warmup_steps": 2, "lr": 3e-3}, "progress_bar": False,
                            "tensorboard": False, "log_every": 1, "ckpt_every": 1000}
    d.update(kw)
    return TrainConfig.from_dict(d)


# --- config ------------------------------------------------------------------------------------------------------
def test_train_cache_accepts_one_dir_or_a_list() -> None:
    from omegaconf import OmegaConf

    assert DataConfig(train_cache="/c/a").train_caches == ["/c/a"]
    assert DataConfig(train_cache="/c/a").train_cache == "/c/a"  # one dir stays a str (checkpoints, cards)
    assert DataConfig(train_cache=("/c/a", "/c/b")).train_cache == ["/c/a", "/c/b"]
    listcfg = OmegaConf.create({"x": ["/c/a", "/c/b"]}).x
    cfg = DataConfig(train_cache=listcfg)
    assert type(cfg.train_cache) is list and cfg.train_caches == ["/c/a", "/c/b"]
    tc = TrainConfig.from_dict({"output_dir": "/o", "data": OmegaConf.create({"train_cache": ["/c/a", "/c/b"]})})
    assert tc.data.train_cache == ["/c/a", "/c/b"] and tc.to_dict()["data"]["train_cache"] == ["/c/a", "/c/b"]
    json.dumps(tc.to_dict())  # provenance stays JSON-safe


@pytest.mark.parametrize("value, message", [
    ([], "empty list"),
    (["/c/a", "/c/b", "/c/a/"], "twice"),
    (["/c/a", 3], "non-empty directory strings.*3"),
    (["/c/a", ""], "non-empty directory strings"),
    (7, "must be a directory"),
    ({"a": "/c/a"}, "must be a directory"),
])
def test_train_cache_list_is_validated_early(value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TrainConfig.from_dict({"output_dir": "/o", "data": {"train_cache": value}})


# --- the dataset over several caches ---------------------------------------------------------------------------
def test_concat_dataset_is_the_caches_in_order(caches: Path) -> None:
    a, b = ShardDataset(caches / "a"), ShardDataset(caches / "b")
    both = ConcatShardDataset([caches / "a", caches / "b"])
    assert len(both) == len(a) + len(b) == N_A + N_B and both.feature_cfg == TINY_FEATURES
    for i in (0, 15, 16, N_A - 1):
        assert all(torch.equal(both[i][k], a[i][k]) for k in a[i])
    for j in (0, 7, 8, N_B - 1):
        assert all(torch.equal(both[N_A + j][k], b[j][k]) for k in b[j])
    assert torch.equal(both[-1]["ego_current"], b[N_B - 1]["ego_current"])
    union = ShardDataset(caches / "union")  # the union cache holds the same samples in the same order
    assert all(torch.equal(both[i]["agents_future"], union[i]["agents_future"]) for i in range(len(union)))
    with pytest.raises(IndexError, match="out of range"):
        both[N_A + N_B]


def test_concat_dataset_rejects_caches_of_different_feature_configs(caches: Path, tmp_path: Path) -> None:
    odd = dataclasses.replace(TINY_FEATURES, num_lanes=5)
    make_tiny_cache(str(tmp_path / "odd"), n=8, shard_size=8, cfg=odd)
    with pytest.raises(ValueError) as err:
        ConcatShardDataset([caches / "a", tmp_path / "odd"])
    msg = str(err.value)
    assert str(caches / "a") in msg and str(tmp_path / "odd") in msg and "'num_lanes': (6, 5)" in msg


# --- statistics of the union ---------------------------------------------------------------------------------
def test_combined_stats_equal_the_stats_of_one_cache_holding_the_union(caches: Path) -> None:
    a, b = ShardDataset(caches / "a"), ShardDataset(caches / "b")
    combined = combined_norm_stats([a, b])
    union = ShardDataset(caches / "union").manifest["norm_stats"]  # what `pidimt cache` wrote for the union
    assert set(combined) == set(union)
    for k in union:
        assert combined[k] == pytest.approx(union[k], rel=1e-5, abs=1e-6), k
    # the test can fail: averaging the two manifests (ignoring counts 40 vs 24) gives other numbers
    ma, mb = a.manifest["norm_stats"], b.manifest["norm_stats"]
    naive = [(x + y) / 2 for x, y in zip(ma["agents_past_mean"], mb["agents_past_mean"])]
    assert max(abs(x - y) for x, y in zip(naive, union["agents_past_mean"])) > 1e-3


def test_combined_stats_subsample_shards_evenly_across_caches(caches: Path) -> None:
    a, b = ShardDataset(caches / "a"), ShardDataset(caches / "b")
    # 6 shards (a: 0, 1, 2; b: 0, 1, 2); max 3 -> every 2nd of the concatenated list: a0, a2, b1
    picked = [a._shard(0), a._shard(2), b._shard(1)]
    assert combined_norm_stats([a, b], max_shards=3) == compute_norm_stats(picked)
    assert combined_norm_stats([a, b], max_shards=6) == combined_norm_stats([a, b])


# --- the trainer on several caches ---------------------------------------------------------------------------
def _losses(out: Path) -> Dict[int, float]:
    rows = [json.loads(line) for line in (out / "logs" / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: (r["loss"], r["grad_norm"]) for r in rows if r["split"] == "train"}


def test_trainer_on_two_caches_stats_provenance_and_exact_resume(caches: Path, tmp_path: Path) -> None:
    pair = [str(caches / "a"), str(caches / "b")]
    # 64 samples / 16 = 4 steps per epoch: resume at step 3 (mid-epoch), the resumed run crosses into epoch 1
    full = Trainer(_cfg(tmp_path / "full", pair, max_steps=6, ckpt_every=3))
    assert len(full.train_set) == N_A + N_B and full.steps_per_epoch == 4
    union = ShardDataset(caches / "union").manifest["norm_stats"]
    for k in union:
        assert full.norm_stats[k] == pytest.approx(union[k], rel=1e-5, abs=1e-6), k
    full.fit()
    resumed = Trainer(_cfg(tmp_path / "resumed", pair, max_steps=6,
                           resume_from=str(tmp_path / "full" / "checkpoints" / "step_0000003.pt")))
    assert resumed.step == 3 and resumed.batch_in_epoch == 3
    resumed.fit()
    a_logs, b_logs = _losses(tmp_path / "full"), _losses(tmp_path / "resumed")
    assert sorted(b_logs) == [4, 5, 6] and all(a_logs[s] == b_logs[s] for s in (4, 5, 6))
    ckpt, state = load_checkpoint_with_state(tmp_path / "full" / "checkpoints" / "last.pt")
    prov = ckpt.provenance["train_data"]
    assert isinstance(prov, list) and [p["path"] for p in prov] == pair
    assert [p["fingerprint"] for p in prov] == [ShardDataset(d).manifest["fingerprint"] for d in pair]
    assert [c["samples"] for c in state["train_caches"]] == [N_A, N_B]
    assert ckpt.norm_stats == full.norm_stats


@pytest.mark.parametrize("changed", [["b", "a"], ["a"], ["a", "other"]])
def test_resume_on_another_cache_list_is_refused(caches: Path, tmp_path: Path, changed: List[str]) -> None:
    Trainer(_cfg(tmp_path, [str(caches / "a"), str(caches / "b")], max_steps=1)).fit()
    with pytest.raises(CheckpointError, match="cannot continue on another cache list"):
        Trainer(_cfg(tmp_path, [str(caches / c) for c in changed], max_steps=2, resume=True))


def test_one_cache_keeps_a_dict_in_the_provenance(caches: Path, tmp_path: Path) -> None:
    Trainer(_cfg(tmp_path, [str(caches / "a")], max_steps=1)).fit()  # a one-entry list is one cache
    ckpt, state = load_checkpoint_with_state(tmp_path / "checkpoints" / "last.pt")
    assert isinstance(ckpt.provenance["train_data"], dict)
    assert ckpt.provenance["train_data"]["fingerprint"] == state["train_fingerprint"]
    assert ckpt.norm_stats == ShardDataset(caches / "a").manifest["norm_stats"]
    # the same cache given as a plain str resumes the one-entry-list run
    assert Trainer(_cfg(tmp_path, str(caches / "a"), max_steps=2, resume=True)).step == 1


# --- fine-tuning keeps the checkpoint's statistics ----------------------------------------------------------------
def test_init_from_uses_the_checkpoints_norm_stats(caches: Path, tmp_path: Path,
                                                   caplog: pytest.LogCaptureFixture) -> None:
    Trainer(_cfg(tmp_path / "pre", str(caches / "a"), max_steps=1)).fit()
    pre_path = tmp_path / "pre" / "checkpoints" / "last.pt"
    pre, _ = load_checkpoint_with_state(pre_path)
    other_stats = ShardDataset(caches / "other").manifest["norm_stats"]
    assert pre.norm_stats["agents_past_mean"] != pytest.approx(other_stats["agents_past_mean"], abs=1e-3)
    with caplog.at_level(logging.INFO, logger="nuplan_pidimt.training.trainer"):
        tuned = Trainer(_cfg(tmp_path / "tuned", str(caches / "other"), max_steps=1, init_from=str(pre_path)))
    assert tuned.norm_stats == pre.norm_stats
    got = tuned.model.normalization_stats()
    for k, v in pre.norm_stats.items():
        assert got[k] == pytest.approx(v, rel=1e-6), k
    assert any("using the checkpoint's normalisation statistics" in r.getMessage() for r in caplog.records)
    tuned.fit()
    assert load_checkpoint_with_state(tmp_path / "tuned" / "checkpoints" / "last.pt")[0].norm_stats == pre.norm_stats


def test_init_from_a_checkpoint_without_stats_uses_the_caches(caches: Path, tmp_path: Path,
                                                              caplog: pytest.LogCaptureFixture) -> None:
    Trainer(_cfg(tmp_path / "pre", str(caches / "a"), max_steps=1)).fit()
    pre, _ = load_checkpoint_with_state(tmp_path / "pre" / "checkpoints" / "last.pt")
    bare = tmp_path / "bare.pt"
    save_checkpoint(bare, Checkpoint(model_cfg=pre.model_cfg, state_dict=pre.state_dict, norm_stats={}))
    with caplog.at_level(logging.WARNING, logger="nuplan_pidimt.training.trainer"):
        tuned = Trainer(_cfg(tmp_path / "tuned", str(caches / "other"), max_steps=1, init_from=str(bare)))
    assert tuned.norm_stats == ShardDataset(caches / "other").manifest["norm_stats"]
    assert any("has no normalisation statistics" in r.getMessage() for r in caplog.records)


def test_init_from_adds_the_lead_conditioning_at_zero(caches: Path, tmp_path: Path) -> None:
    """A checkpoint without the lead module fine-tunes into a model with it: the module starts at zero (the same
    outputs as the checkpoint's), any other missing or extra tensor is still refused."""
    from nuplan_pidimt.schema import random_batch

    Trainer(_cfg(tmp_path / "pre", str(caches / "a"), max_steps=1)).fit()
    pre_path = tmp_path / "pre" / "checkpoints" / "last.pt"
    pre, _ = load_checkpoint_with_state(pre_path)
    lead = {**tiny_model_overrides(), "lead_conditioning": True}
    tuned = Trainer(_cfg(tmp_path / "tuned", str(caches / "a"), max_steps=1, init_from=str(pre_path),
                         model_overrides=lead))
    batch = random_batch(TINY_FEATURES, batch_size=2, generator=torch.Generator().manual_seed(0))
    plain = build_model(pre)
    with torch.no_grad():
        tuned.model.eval()
        torch.testing.assert_close(tuned.model.encode(batch).route, plain.encode(batch).route)
    assert all(torch.equal(p, torch.zeros_like(p)) for p in tuned.model.encoder.lead.mlp.fc2.parameters())
    tuned.fit()  # trains and saves with the new module
    assert any(k.startswith("encoder.lead.") for k in
               load_checkpoint_with_state(tmp_path / "tuned" / "checkpoints" / "last.pt")[0].state_dict)
    broken = dict(pre.state_dict)
    broken.pop(next(k for k in broken if k.startswith("encoder.route_out.")))
    bad = tmp_path / "bad.pt"
    save_checkpoint(bad, Checkpoint(model_cfg=pre.model_cfg, state_dict=broken, norm_stats=pre.norm_stats))
    with pytest.raises(CheckpointError, match="do not fit"):
        Trainer(_cfg(tmp_path / "bad", str(caches / "a"), max_steps=1, init_from=str(bad), model_overrides=lead))


# --- the hydra app ------------------------------------------------------------------------------------------------
def test_pidimt_train_on_a_cache_list_runs_and_resumes(caches: Path, tmp_path: Path) -> None:
    from nuplan_pidimt.cli import main as pidimt

    overrides = json.dumps(tiny_model_overrides()).replace('"', "")
    argv = ["train", f"output_dir={tmp_path}", f"data.train_cache=[{caches / 'a'},{caches / 'b'}]",
            "data.batch_size=16", "progress_bar=false", "tensorboard=false", f"model_overrides={overrides}"]
    assert pidimt(argv + ["max_steps=2"]) == 0
    assert pidimt(argv + ["max_steps=3", "resume=true"]) == 0
    ckpt, state = load_checkpoint_with_state(tmp_path / "checkpoints" / "last.pt")
    assert state["step"] == 3 and [c["path"] for c in ckpt.provenance["train_data"]] == [str(caches / "a"),
                                                                                          str(caches / "b")]
    twice = [a if not a.startswith("data.train_cache=") else f"data.train_cache=[{caches / 'a'},{caches / 'a'}]"
             for a in argv]
    assert twice != argv and pidimt(twice + ["max_steps=3"]) != 0  # a cache listed twice: a config error


# --- TrainConfig on the shared dict -> dataclass mapper ---------------------------------------------------------
def test_train_config_from_dict_names_the_section_and_round_trips() -> None:
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['batchsize'\].*in section 'data'"):
        TrainConfig.from_dict({"output_dir": "/o", "data": {"batchsize": 2}})
    with pytest.raises(ValueError, match=r"optim.betas must be two values.*in section 'optim'"):
        TrainConfig.from_dict({"output_dir": "/o", "optim": {"betas": [0.9, 1.5]}})
    with pytest.raises(ValueError, match=r"OptimConfig expects a mapping, got str.*in section 'optim'"):
        TrainConfig.from_dict({"output_dir": "/o", "optim": "adamw"})
    nulls = TrainConfig.from_dict({"output_dir": "/o", "data": None, "model_overrides": None})
    assert nulls.data == DataConfig() and nulls.model_overrides == {}
    cfg = TrainConfig.from_dict({"output_dir": "/o", "optim": {"betas": [0.8, 0.9]},
                                 "data": {"train_cache": ["/c/a", "/c/b"]}, "schedule": {"lr": 1e-3}})
    assert cfg.optim.betas == (0.8, 0.9)  # a tuple from the type hint
    plain = cfg.to_dict()
    assert plain["optim"]["betas"] == [0.8, 0.9] and json.loads(json.dumps(plain)) == plain
    assert TrainConfig.from_dict(plain) == cfg
