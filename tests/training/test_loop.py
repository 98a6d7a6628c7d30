"""Trainer: the loss decreases on a tiny learnable cache, resume is bit-exact, schedules / EMA / metrics."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest
import torch

from nuplan_pidimt.checkpoint import CheckpointError, load_checkpoint, load_checkpoint_with_state
from nuplan_pidimt.config import get_preset
from nuplan_pidimt.diffusion.loss import diffusion_loss
from nuplan_pidimt.training.ema import EMA
from nuplan_pidimt.training.schedules import ScheduleConfig, depth_scaled_lr, depth_scaled_warmup, lr_factor, progress
from nuplan_pidimt.training.testing import make_tiny_cache, tiny_model_overrides
from nuplan_pidimt.training.train_config import TrainConfig
from nuplan_pidimt.training.trainer import ResumableDistributedSampler, Trainer, ade_fde, collate


@pytest.fixture(scope="module")
def caches(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("caches")
    make_tiny_cache(str(root / "train"), n=64, shard_size=16, seed=0)
    make_tiny_cache(str(root / "val"), n=16, shard_size=16, seed=1)
    return root


def _cfg(caches: Path, out: Path, **kw: object) -> TrainConfig:
    d = {"output_dir": str(out), "model_overrides": tiny_model_overrides(),
         "data": {"train_cache": str(caches / "train"), "val_cache": str(caches / "val"), "batch_size": 16},
         "schedule": {"warmup_steps": 5, "lr": 3e-3}, "val_max_batches": 1, "progress_bar": False,
         "tensorboard": False, "log_every": 1}
    d.update(kw)
    return TrainConfig.from_dict(d)


def test_loss_decreases_on_a_learnable_cache(caches: Path, tmp_path: Path) -> None:
    trainer = Trainer(_cfg(caches, tmp_path, max_steps=40, ckpt_every=1000, data={
        "train_cache": str(caches / "train"), "batch_size": 16}))
    batch = collate([trainer.train_set[i] for i in range(32)])

    def fixed_loss() -> dict:
        trainer.model.eval()
        with torch.no_grad():
            _, logs = diffusion_loss(trainer.model, batch, 1.0, generator=torch.Generator().manual_seed(5))
        return logs

    before = fixed_loss()
    summary = trainer.fit()
    after = fixed_loss()
    assert summary["steps"] == 40
    # the ego future is a deterministic arc of the ego state: its loss must collapse; the total must drop too
    assert after["diffusion_ego"] < 0.5 * before["diffusion_ego"], (before, after)
    assert after["loss"] < 0.85 * before["loss"], (before, after)


def _train_logs(out: Path) -> dict:
    rows = [json.loads(line) for line in (out / "logs" / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r for r in rows if r["split"] == "train"}


def test_resume_reproduces_the_run_bit_exactly(caches: Path, tmp_path: Path) -> None:
    # 64 samples / batch 16 = 4 steps per epoch: the resume point (step 3) is mid-epoch, and the resumed run
    # crosses an epoch boundary (new permutation, validation) before step 8
    full = Trainer(_cfg(caches, tmp_path / "full", max_steps=8, ckpt_every=3, augment={"probability": 0.5}))
    full.fit()
    resumed = Trainer(_cfg(caches, tmp_path / "resumed", max_steps=8, ckpt_every=3, augment={"probability": 0.5},
                           resume_from=str(tmp_path / "full" / "checkpoints" / "step_0000003.pt")))
    assert resumed.step == 3 and resumed.batch_in_epoch == 3
    resumed.fit()
    a_logs, b_logs = _train_logs(tmp_path / "full"), _train_logs(tmp_path / "resumed")
    assert sorted(b_logs) == [4, 5, 6, 7, 8]
    for step in (4, 5, 8):  # the very next step and later ones: identical losses and gradient norms
        assert a_logs[step]["loss"] == b_logs[step]["loss"]
        assert a_logs[step]["grad_norm"] == b_logs[step]["grad_norm"]
    a, a_state = load_checkpoint_with_state(tmp_path / "full" / "checkpoints" / "last.pt")
    b, b_state = load_checkpoint_with_state(tmp_path / "resumed" / "checkpoints" / "last.pt")
    for k in a.state_dict:
        assert torch.equal(a.state_dict[k], b.state_dict[k]), k
        assert torch.equal(a.ema_state_dict[k], b.ema_state_dict[k]), k
    assert a_state["step"] == b_state["step"] == 8 and a_state["epoch"] == b_state["epoch"] == 2
    exp_avg_a = [s["exp_avg"] for s in a_state["optimizer"]["state"].values()]
    exp_avg_b = [s["exp_avg"] for s in b_state["optimizer"]["state"].values()]
    assert all(torch.equal(x, y) for x, y in zip(exp_avg_a, exp_avg_b))
    assert b.provenance["resumed_from"].endswith("step_0000003.pt")
    assert a.provenance["val_metrics"]["ade_m"] == b.provenance["val_metrics"]["ade_m"]


def test_resume_without_a_checkpoint_names_the_missing_file(caches: Path, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="last.pt: file not found"):
        Trainer(_cfg(caches, tmp_path, max_steps=2, resume=True))


def test_checkpoint_of_a_run_holds_weights_ema_config_stats_provenance(caches: Path, tmp_path: Path) -> None:
    trainer = Trainer(_cfg(caches, tmp_path, max_steps=4, ckpt_every=2))
    trainer.fit()
    ckpt, state = load_checkpoint_with_state(tmp_path / "checkpoints" / "last.pt")
    assert ckpt.model_cfg == trainer.model_cfg and ckpt.model_cfg.features == trainer.train_set.feature_cfg
    assert ckpt.norm_stats == trainer.train_set.manifest["norm_stats"]
    assert set(ckpt.state_dict) == set(ckpt.ema_state_dict)
    prov = ckpt.provenance
    assert prov["steps"] == 4 and prov["train_data"]["fingerprint"] == trainer.train_set.manifest["fingerprint"]
    assert prov["wall_time_s"] >= 0 and {"ade_m", "fde_m", "loss"} <= set(prov["val_metrics"])
    assert state["scheduler"]["last_epoch"] == 4
    assert sorted(p.name for p in (tmp_path / "checkpoints").glob("step_*.pt")) == ["step_0000002.pt",
                                                                                    "step_0000004.pt"]


def test_wall_clock_stop_saves_and_resume_finishes(caches: Path, tmp_path: Path) -> None:
    first = Trainer(_cfg(caches, tmp_path, max_steps=6, ckpt_every=100, max_wall_s=1e-9))
    summary = first.fit()
    assert summary["stopped_early"] and summary["steps"] == 1
    again = Trainer(_cfg(caches, tmp_path, max_steps=6, ckpt_every=100, resume=True))
    assert again.step == 1
    assert again.fit()["steps"] == 6


# --- schedules, depth rules, EMA, sampler, metrics ------------------------------------------------------------
def test_lr_factor_warmup_then_cosine_or_constant() -> None:
    assert lr_factor(0, 100, 10, "cosine", 0.1) == pytest.approx(0.1)
    assert lr_factor(9, 100, 10, "cosine", 0.1) == pytest.approx(1.0)
    assert lr_factor(10, 100, 10, "cosine", 0.1) == pytest.approx(1.0)
    assert lr_factor(55, 100, 10, "cosine", 0.1) == pytest.approx(0.1 + 0.9 * 0.5)  # half-way: cos(pi/2) = 0
    assert lr_factor(100, 100, 10, "cosine", 0.1) == pytest.approx(0.1)
    assert lr_factor(80, 100, 10, "constant", 0.1) == 1.0
    assert progress(25, 100) == 0.25 and progress(200, 100) == 1.0


def test_depth_attenuates_lr_and_extends_warmup() -> None:
    sc = ScheduleConfig(lr=4e-4, warmup_steps=100, depth_ref=3, depth_lr_power=0.5)
    base = get_preset("base")
    deep = dataclasses.replace(base, decoder_depth=12)
    assert depth_scaled_lr(sc, base) == 4e-4 and depth_scaled_warmup(sc, base) == 100
    assert depth_scaled_lr(sc, deep) == pytest.approx(4e-4 * math.sqrt(3 / 12))
    assert depth_scaled_warmup(sc, deep) == 400
    assert depth_scaled_lr(sc, get_preset("small")) == 4e-4  # shallower than the reference: unchanged


def test_ema_follows_the_weights() -> None:
    model = torch.nn.Linear(2, 1)
    ema = EMA(model, decay=0.5, warmup=False)
    with torch.no_grad():
        model.weight.fill_(1.0)
        model.bias.fill_(0.0)
    ema.shadow = {k: torch.zeros_like(v) for k, v in model.state_dict().items()}
    ema.update(model)
    assert torch.allclose(ema.shadow["weight"], torch.full((1, 2), 0.5))
    ema.update(model)
    assert torch.allclose(ema.shadow["weight"], torch.full((1, 2), 0.75))
    assert EMA(model, decay=0.999).current_decay() == pytest.approx(0.1)  # warm-up: (1 + 0) / (10 + 0)


def test_resumable_sampler_skips_exactly_the_consumed_prefix() -> None:
    data = list(range(20))
    full = ResumableDistributedSampler(data, num_replicas=2, rank=1, seed=3, drop_last=True)
    full.set_epoch(4)
    order = list(full)
    part = ResumableDistributedSampler(data, num_replicas=2, rank=1, seed=3, drop_last=True)
    part.set_epoch(4)
    part.set_position(6)
    assert list(part) == order[6:] and len(part) == len(order) - 6


def test_ade_fde_by_hand() -> None:
    pred = torch.zeros(2, 3, 3)
    gt = torch.zeros(2, 3, 3)
    gt[0, :, 0] = torch.tensor([3.0, 0.0, 6.0])  # errors 3, 0, 6
    gt[1, :, 1] = torch.tensor([4.0, 4.0, 4.0])
    mask = torch.tensor([[True, True, True], [True, True, False]])
    ade_sum, ade_n, fde_sum, fde_n = ade_fde(pred, gt, mask)
    assert float(ade_sum) == pytest.approx(3.0 + 4.0) and float(ade_n) == 2
    assert float(fde_sum) == pytest.approx(6.0) and float(fde_n) == 1  # sample 1's last frame is masked


def test_train_config_rejects_unknown_keys_and_bad_values(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown key"):
        TrainConfig.from_dict({"output_dir": str(tmp_path), "learning_rate": 1.0})
    with pytest.raises(ValueError, match="unknown key.*'data'"):
        TrainConfig.from_dict({"output_dir": str(tmp_path), "data": {"batchsize": 2}})
    with pytest.raises(ValueError, match="unknown model field"):
        TrainConfig.from_dict({"output_dir": str(tmp_path), "model_overrides": {"depth": 2}}).model_config()
    cfg = TrainConfig.from_dict({"output_dir": str(tmp_path), "model_overrides": {"moe": {"top_k": 1}},
                                 "residual_scale_depth": True})
    assert cfg.model_config().moe.top_k == 1 and cfg.model_config().residual_scale_depth


def test_pidimt_train_hydra_app_runs_and_resumes(caches: Path, tmp_path: Path) -> None:
    from nuplan_pidimt.cli import main as pidimt

    overrides = json.dumps(tiny_model_overrides()).replace('"', "")
    argv = ["train", f"output_dir={tmp_path}", f"data.train_cache={caches / 'train'}", "data.batch_size=16",
            "progress_bar=false", "tensorboard=false", f"model_overrides={overrides}"]
    assert pidimt(argv + ["max_steps=2"]) == 0
    assert pidimt(argv + ["max_steps=3", "resume=true"]) == 0
    ckpt, state = load_checkpoint_with_state(tmp_path / "checkpoints" / "last.pt")
    assert state["step"] == 3 and ckpt.provenance["resumed_from"].endswith("last.pt")
    assert (tmp_path / "hydra" / "config.yaml").exists()
    assert pidimt(argv + ["max_steps=3", "no_such_key=1"]) != 0


def test_evaluate_reports_guided_raw_and_reference_errors(caches: Path, tmp_path: Path) -> None:
    from nuplan_pidimt.training.evaluate import evaluate
    from nuplan_pidimt.training.shards import ShardDataset

    Trainer(_cfg(caches, tmp_path, max_steps=2)).fit()
    res = evaluate(str(tmp_path / "checkpoints" / "last.pt"), str(caches / "val"), batch_size=8, steps=2)
    ds = ShardDataset(caches / "val")
    gt = torch.stack([ds[i]["agents_future"][0, :, :2] for i in range(len(ds))])  # all frames valid (ego)
    assert res["samples"] == len(ds) == 16
    assert res["ade_m_stand_still"] == pytest.approx(float(gt.norm(dim=-1).mean()), rel=1e-5)
    assert res["fde_m_stand_still"] == pytest.approx(float(gt[:, -1].norm(dim=-1).mean()), rel=1e-5)
    # the structured scenes drive arcs at constant speed: holding vx beats standing still
    assert res["ade_m_const_vel"] < res["ade_m_stand_still"]
    assert {"ade_m_guided", "fde_m_guided", "ade_m_raw", "fde_m_raw", "loss"} <= set(res)
    # per-horizon errors: hand-computed for standing still at the first frame; horizons past the plan are absent
    dt = load_checkpoint(tmp_path / "checkpoints" / "last.pt").model_cfg.features.future_dt_s
    assert res["err_m_stand_still_0.1s"] == pytest.approx(float(gt[:, 0].norm(dim=-1).mean()), rel=1e-5)
    for h in (1.0, 3.0, 5.0):
        k = int(round(h / dt)) - 1
        key = f"err_m_stand_still_{h:g}s"
        if k < gt.shape[1]:
            assert res[key] == pytest.approx(float(gt[:, k].norm(dim=-1).mean()), rel=1e-5)
        else:
            assert key not in res


# --- runs do not mix; SIGTERM saves; a killed save leaves nothing behind ---------------------------------------
def test_fresh_run_into_a_folder_with_checkpoints_is_refused(caches: Path, tmp_path: Path) -> None:
    Trainer(_cfg(caches, tmp_path, max_steps=2, ckpt_every=1)).fit()
    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "checkpoints").iterdir()}
    with pytest.raises(ValueError, match="already holds checkpoints.*resume=true.*new output_dir"):
        Trainer(_cfg(caches, tmp_path, max_steps=3))
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "checkpoints").iterdir()} == before  # untouched
    assert Trainer(_cfg(caches, tmp_path, max_steps=3, resume=True)).step == 2  # resuming it is fine


def test_pruning_keeps_this_runs_newest_steps_not_an_older_runs(caches: Path, tmp_path: Path) -> None:
    """Run A goes to step 6; run B resumes A's step 2 into the same folder (keep 2). B's own steps 4 and 5 must be
    kept: sorting by name kept A's step 6 and deleted B's files as it wrote them."""
    Trainer(_cfg(caches, tmp_path, max_steps=6, ckpt_every=1, keep_checkpoints=10)).fit()
    early = tmp_path / "a_step2.pt"
    early.write_bytes((tmp_path / "checkpoints" / "step_0000002.pt").read_bytes())
    Trainer(_cfg(caches, tmp_path, max_steps=5, ckpt_every=1, keep_checkpoints=2, resume_from=str(early))).fit()
    steps = sorted(p.name for p in (tmp_path / "checkpoints").glob("step_*.pt"))
    assert steps == ["step_0000004.pt", "step_0000005.pt", "step_0000006.pt"]  # A's step 6 is left alone
    for name in ("step_0000004.pt", "step_0000005.pt", "last.pt"):
        ckpt = load_checkpoint(tmp_path / "checkpoints" / name)
        assert ckpt.provenance["resumed_from"] == str(early), name  # B's
    assert load_checkpoint(tmp_path / "checkpoints" / "step_0000006.pt").provenance["resumed_from"] is None


def test_stale_temporaries_of_a_killed_save_are_removed_at_the_next_start(caches: Path, tmp_path: Path) -> None:
    Trainer(_cfg(caches, tmp_path, max_steps=1)).fit()
    ckpt_dir = tmp_path / "checkpoints"
    (ckpt_dir / ".step_0000002.pt.k1ll3d.tmp").write_bytes(b"")  # what a SIGKILL during atomic_write leaves
    (ckpt_dir / ".last.pt.link").write_bytes(b"")
    Trainer(_cfg(caches, tmp_path, max_steps=2, resume=True)).fit()
    assert sorted(p.name for p in ckpt_dir.iterdir() if p.name.startswith(".")) == []


def test_sigterm_saves_a_checkpoint_and_exits_with_the_signals_code(caches: Path, tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """SIGTERM during step 3 (of 50, checkpoints every 100): the step finishes, a checkpoint of step 3 is written,
    `pidimt train` exits with 128 + 15, and resume=true continues from step 3."""
    import os
    import signal

    import nuplan_pidimt.diffusion.loss as loss_mod
    from nuplan_pidimt.cli import main as pidimt

    calls = {"n": 0}
    real = loss_mod.diffusion_loss

    def loss_then_term(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return real(*args, **kwargs)

    monkeypatch.setattr(loss_mod, "diffusion_loss", loss_then_term)

    def ignore(signum, frame):  # type: ignore[no-untyped-def] # the test process survives a SIGTERM nobody handles
        pass

    outer = signal.signal(signal.SIGTERM, ignore)
    overrides = json.dumps(tiny_model_overrides()).replace('"', "")
    argv = ["train", f"output_dir={tmp_path}", f"data.train_cache={caches / 'train'}", "data.batch_size=16",
            "progress_bar=false", "tensorboard=false", f"model_overrides={overrides}", "ckpt_every=100"]
    try:
        assert pidimt(argv + ["max_steps=50"]) == 128 + signal.SIGTERM
        assert signal.getsignal(signal.SIGTERM) is ignore  # fit() puts the previous handler back
    finally:
        signal.signal(signal.SIGTERM, outer)
    _, state = load_checkpoint_with_state(tmp_path / "checkpoints" / "last.pt")
    assert state["step"] == 3 and (tmp_path / "checkpoints" / "step_0000003.pt").is_file()
    calls["n"] = -100
    assert pidimt(argv + ["max_steps=5", "resume=true"]) == 0
    assert load_checkpoint_with_state(tmp_path / "checkpoints" / "last.pt")[1]["step"] == 5
