"""Checkpoint files: round trip to identical outputs, weights_only loading, clear errors naming the file."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from nuplan_pidimt.checkpoint import (
    Checkpoint,
    CheckpointError,
    build_model,
    load_checkpoint,
    load_checkpoint_with_state,
    save_checkpoint,
)
from nuplan_pidimt.inference import sample_plans
from nuplan_pidimt.model.pidimt import PiDiMT
from nuplan_pidimt.schema import random_batch
from nuplan_pidimt.training.testing import tiny_model_config


def _checkpoint(seed: int = 0) -> tuple:
    torch.manual_seed(seed)
    cfg = tiny_model_config()
    model = PiDiMT(cfg)
    stats = model.normalization_stats()
    stats["state_mean"] = [5.0, 1.0, 0.0, 0.0]  # non-default statistics must travel with the file
    model.set_normalization(stats)
    ema = {k: v + 0.01 if v.dtype.is_floating_point and "normalizer" not in k else v.clone()
           for k, v in model.state_dict().items()}
    return model, Checkpoint(model_cfg=cfg, state_dict=model.state_dict(), ema_state_dict=ema, norm_stats=stats,
                             provenance={"steps": 7, "note": "unit test", "torch": torch.__version__})


def test_round_trip_gives_identical_plans(tmp_path: Path) -> None:
    model, ckpt = _checkpoint()
    path = tmp_path / "m.pt"
    save_checkpoint(path, ckpt, training_state={"step": 7})
    # the planner's path: weights_only loading (torch.load(weights_only=True) inside)
    loaded, state = load_checkpoint_with_state(path)
    assert state == {"step": 7} and loaded.provenance["steps"] == 7 and loaded.model_cfg == ckpt.model_cfg
    assert loaded.provenance["torch"] == str(torch.__version__)  # non-JSON values stored as strings
    raw = build_model(load_checkpoint(path), use_ema=False)
    ema = build_model(load_checkpoint(path), use_ema=True)
    assert not raw.training and raw.normalization_stats()["state_mean"] == [5.0, 1.0, 0.0, 0.0]
    batch = random_batch(ckpt.model_cfg.features, 3, generator=torch.Generator().manual_seed(1), with_targets=False)
    model.eval()
    ref = sample_plans(model, batch, steps=3, generator=torch.Generator().manual_seed(2)).trajectories
    got = sample_plans(raw, batch, steps=3, generator=torch.Generator().manual_seed(2)).trajectories
    assert torch.equal(ref, got)
    got_ema = sample_plans(ema, batch, steps=3, generator=torch.Generator().manual_seed(2)).trajectories
    assert not torch.equal(ref, got_ema)  # the EMA weights are a different set and are the default
    assert all(torch.equal(v, ckpt.ema_state_dict[k]) for k, v in ema.state_dict().items())


def test_save_is_atomic_and_leaves_no_temporary_files(tmp_path: Path) -> None:
    _, ckpt = _checkpoint()
    path = tmp_path / "sub" / "m.pt"
    save_checkpoint(path, ckpt)
    save_checkpoint(path, ckpt)  # overwrite in place
    assert [p.name for p in path.parent.iterdir()] == ["m.pt"]
    assert load_checkpoint(path).ema_state_dict is not None


@pytest.mark.parametrize("content, problem", [
    (None, "file not found"),
    (b"", "file is empty"),
    (b"not a zip file at all", "corrupt or not a torch checkpoint"),
])
def test_missing_empty_corrupt_files_name_the_file(tmp_path: Path, content: bytes, problem: str) -> None:
    path = tmp_path / "bad.pt"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(CheckpointError, match=problem) as err:
        load_checkpoint(path)
    assert str(path) in str(err.value) and err.value.path == str(path)


def test_truncated_file_is_reported_corrupt(tmp_path: Path) -> None:
    _, ckpt = _checkpoint()
    path = tmp_path / "t.pt"
    save_checkpoint(path, ckpt)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=f"{path}: corrupt"):
        load_checkpoint(path)


def test_foreign_torch_file_and_bad_config_are_rejected(tmp_path: Path) -> None:
    path = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, path)
    with pytest.raises(CheckpointError, match="not a nuplan_pidimt checkpoint"):
        load_checkpoint(path)
    _, ckpt = _checkpoint()
    save_checkpoint(path, ckpt)
    payload = torch.load(path, weights_only=True)
    payload["model_cfg"]["d_modle"] = 3
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=r"incompatible model config: .*d_modle"):
        load_checkpoint(path)


def test_weights_that_do_not_fit_the_config_name_the_keys(tmp_path: Path) -> None:
    _, ckpt = _checkpoint()
    state = dict(ckpt.state_dict)
    dropped = sorted(state)[0]
    del state[dropped]
    state["extra.weight"] = torch.zeros(1)
    path = tmp_path / "m.pt"
    save_checkpoint(path, dataclasses.replace(ckpt, state_dict=state, ema_state_dict=None))
    with pytest.raises(CheckpointError, match="missing keys") as err:
        build_model(load_checkpoint(path))
    assert dropped in str(err.value) and "extra.weight" in str(err.value) and str(path) in str(err.value)
    wider = dataclasses.replace(ckpt.model_cfg, d_model=32, num_heads=2)
    save_checkpoint(path, dataclasses.replace(ckpt, model_cfg=wider))
    with pytest.raises(CheckpointError, match="shape mismatch"):
        build_model(load_checkpoint(path))


@pytest.mark.parametrize("damaged", ["state_dict", "ema_state_dict"])
def test_a_key_missing_from_either_set_of_weights_fails_to_load(tmp_path: Path, damaged: str) -> None:
    """The EMA weights are what the planner loads; a raw state_dict that misses a key is still a damaged file."""
    _, ckpt = _checkpoint()
    weights = dict(getattr(ckpt, damaged))
    dropped = sorted(weights)[3]
    del weights[dropped]
    path = tmp_path / "m.pt"
    save_checkpoint(path, dataclasses.replace(ckpt, **{damaged: weights}))
    with pytest.raises(CheckpointError, match="raw and EMA weights do not match") as err:
        load_checkpoint(path)
    assert dropped in str(err.value) and str(path) in str(err.value)
    # an in-memory Checkpoint (not read from a file) is refused by build_model, whichever weights it would load
    for use_ema in (True, False):
        with pytest.raises(CheckpointError, match=f"weights \\({damaged}\\) do not match.*missing keys"):
            build_model(dataclasses.replace(ckpt, **{damaged: weights}), use_ema=use_ema)


# --- which file a planner's checkpoint_path names (nuplan_pidimt.checkpoint.resolve_checkpoint_path) -------------
def test_checkpoint_path_resolution(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """null -> the default shipped file even with several shipped; a bare shipped name -> that file; a path or an
    unknown bare name -> itself (the loader then names the missing file)."""
    from nuplan_pidimt import checkpoint as ckpt_mod

    shipped = tmp_path / "pkg" / "checkpoints"
    shipped.mkdir(parents=True)
    for name in ("pidimt_small_route_synth.pt", "pidimt_small_synth.pt", "pidimt_small_synth_stage2.pt"):
        (shipped / name).write_bytes(b"x")
    monkeypatch.setattr(ckpt_mod, "shipped_checkpoint_dirs", lambda: [shipped, tmp_path / "root" / "checkpoints"])
    monkeypatch.chdir(tmp_path)
    resolve = ckpt_mod.resolve_checkpoint_path
    assert resolve(None) == resolve("") == shipped / "pidimt_small_route_synth.pt"
    assert resolve("pidimt_small_synth_stage2.pt") == shipped / "pidimt_small_synth_stage2.pt"
    assert resolve("sub/pidimt_small_synth_stage2.pt") == Path("sub/pidimt_small_synth_stage2.pt")
    assert resolve("unknown.pt") == Path("unknown.pt")
    (tmp_path / "local.pt").write_bytes(b"x")
    assert resolve("local.pt") == Path("local.pt")  # a file in the working directory wins
    (shipped / "pidimt_small_route_synth.pt").unlink()
    (shipped / "other.pt").write_bytes(b"x")
    with pytest.raises(FileNotFoundError, match="several checkpoints.*set planner.pidimt.checkpoint_path"):
        resolve(None)
    for f in shipped.glob("*.pt"):
        f.unlink()
    (shipped / "only.pt").write_bytes(b"x")
    assert resolve(None) == shipped / "only.pt"  # the one checkpoint there
    (shipped / "only.pt").unlink()
    with pytest.raises(FileNotFoundError, match="no shipped checkpoint found"):
        resolve(None)


def test_relative_path_is_found_where_the_hydra_run_started(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from nuplan_pidimt import checkpoint as ckpt_mod

    start = tmp_path / "start"
    (start / "runs").mkdir(parents=True)
    (start / "runs" / "m.pt").write_bytes(b"x")
    (tmp_path / "out").mkdir()
    monkeypatch.chdir(tmp_path / "out")  # the devkit's scripts change into their output folder
    monkeypatch.setattr(ckpt_mod, "_hydra_original_cwd", lambda: start)
    assert ckpt_mod.resolve_checkpoint_path("runs/m.pt") == start / "runs" / "m.pt"
    assert ckpt_mod.resolve_checkpoint_path("runs/other.pt") == Path("runs/other.pt")


def test_default_checkpoint_names_are_shipped_files() -> None:
    from nuplan_pidimt.checkpoint import DEFAULT_CHECKPOINT_NAMES, resolve_checkpoint_path, shipped_checkpoint_dirs

    import nuplan_pidimt

    package_dir = shipped_checkpoint_dirs()[0]
    assert package_dir == Path(nuplan_pidimt.__file__).resolve().parent / "checkpoints"
    assert DEFAULT_CHECKPOINT_NAMES and all((package_dir / n).is_file() for n in DEFAULT_CHECKPOINT_NAMES)
    assert resolve_checkpoint_path(None) == package_dir / DEFAULT_CHECKPOINT_NAMES[0]
