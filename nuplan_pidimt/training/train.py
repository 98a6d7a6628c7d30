"""``pidimt train``: train Pi-DiMT on a feature cache (hydra app over ``config/training/pidimt.yaml``).

Examples::

    pidimt train output_dir=runs/small data.train_cache=cache/train data.val_cache=cache/val
    pidimt train output_dir=runs/small ... resume=true              # continue after an interruption

A fresh run into an ``output_dir`` that already holds checkpoints is refused (resume=true, or a new folder).
SIGTERM saves a checkpoint after the current step and exits with 143 (128 + 15).
    torchrun --nproc_per_node=8 -m nuplan_pidimt.training.train output_dir=... model_preset=base
"""
from __future__ import annotations

import logging
import sys
from typing import Any, List, Optional

from nuplan_pidimt.training.train_config import TrainConfig

logger = logging.getLogger(__name__)


def train_from_config(cfg: Any) -> dict:
    """Build a :class:`TrainConfig` from a hydra / OmegaConf (or plain) mapping and run the trainer."""
    from omegaconf import DictConfig, OmegaConf

    from nuplan_pidimt.training.trainer import Trainer, cleanup_distributed

    raw = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    raw.pop("hydra", None)
    train_cfg = TrainConfig.from_dict(raw)
    try:
        return Trainer(train_cfg).fit()
    finally:
        cleanup_distributed()


def main(argv: Optional[List[str]] = None) -> int:
    """``pidimt train [hydra overrides]``."""
    from nuplan_pidimt.training.hydra_app import run_hydra_app

    def task(cfg: Any) -> int:
        summary = train_from_config(cfg)
        if summary.get("signal"):  # stopped by SIGTERM (checkpoint saved): the shell's code for that signal
            return 128 + int(summary["signal"])
        return 0 if summary["steps"] > 0 else 1

    return run_hydra_app("pidimt", list(argv if argv is not None else []), task, prog="pidimt train")


if __name__ == "__main__":  # torchrun -m nuplan_pidimt.training.train ...
    sys.exit(main(sys.argv[1:]))
