"""Data-parallel training under torchrun (2 CPU processes, gloo): same code path as multi-GPU DDP."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from nuplan_pidimt.checkpoint import load_checkpoint
from nuplan_pidimt.training.testing import make_tiny_cache

SCRIPT = textwrap.dedent("""
    import hashlib, json, sys
    import torch
    import torch.distributed as dist
    from nuplan_pidimt.training.testing import tiny_model_overrides
    from nuplan_pidimt.training.train_config import TrainConfig
    from nuplan_pidimt.training.trainer import Trainer, cleanup_distributed
    torch.set_num_threads(1)
    cache, out = sys.argv[1], sys.argv[2]
    cfg = TrainConfig.from_dict({"output_dir": out, "model_overrides": tiny_model_overrides(),
        "data": {"train_cache": cache, "val_cache": cache, "batch_size": 8}, "max_steps": 3, "ckpt_every": 100,
        "val_max_batches": None, "progress_bar": False, "tensorboard": False, "log_every": 1})
    tr = Trainer(cfg)
    summary = tr.fit()
    flat = torch.cat([p.detach().reshape(-1) for p in tr.model.parameters()])
    digest = hashlib.sha256(flat.numpy().tobytes()).hexdigest()
    digests = [None] * tr.world
    dist.all_gather_object(digests, digest)
    if tr.rank == 0:
        json.dump({"digests": digests, "world": tr.world, "steps": summary["steps"], "val": summary["val"]},
                  open(out + "/ddp.json", "w"))
    cleanup_distributed()
""")


def test_two_process_data_parallel_keeps_replicas_identical(tmp_path: Path) -> None:
    make_tiny_cache(str(tmp_path / "cache"), n=32, shard_size=16)
    script = tmp_path / "ddp_script.py"
    script.write_text(SCRIPT)
    out = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone",
                           str(script), str(tmp_path / "cache"), str(out)], capture_output=True, text=True,
                          timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((out / "ddp.json").read_text())
    assert report["world"] == 2 and report["steps"] == 3
    assert report["digests"][0] == report["digests"][1]  # gradients averaged: replicas never diverge
    ckpt = load_checkpoint(out / "checkpoints" / "last.pt")
    assert ckpt.provenance["world_size"] == 2 and ckpt.provenance["samples_seen"] == 3 * 8 * 2
    assert report["val"]["samples"] == 32  # both ranks' validation parts summed
