"""The training loop of ``pidimt train``: single process on CPU, data-parallel under ``torchrun`` on GPUs.

Per optimiser step (:meth:`Trainer.train_step`):

1. augmentation of the batch (:class:`~nuplan_pidimt.training.augment.EgoPerturbation`, switchable);
2. loss = :func:`~nuplan_pidimt.diffusion.loss.diffusion_loss` with ``progress = step / total_steps`` (anneals
   the MoE gate noise) under autocast (bf16 / fp16 on GPU, off on CPU);
3. backward; gradients averaged across processes (all-reduce) when ``WORLD_SIZE > 1``;
4. gradient-norm clipping, AdamW step, learning-rate schedule (warm-up, cosine / constant, depth rules),
   EMA update.

Every epoch (and at the end) the EMA weights are validated: diffusion loss and open-loop ego ADE / FDE of plans
sampled with :func:`~nuplan_pidimt.inference.sample_plans` (10 DPM-Solver++ steps). Checkpoints (atomic) every
``ckpt_every`` steps and at the end carry the EMA and raw weights, config, normalisation statistics, provenance,
and the full training state (optimiser, scheduler, scaler, EMA, RNG states, sampler epoch and position), so
``resume`` continues bit-exactly on CPU.

Runs do not mix: a fresh run (no ``resume`` / ``resume_from``) into an ``output_dir`` whose ``checkpoints/`` holds
``last.pt`` or ``step_*.pt`` is refused; pruning keeps the newest ``keep_checkpoints`` step files of this run by
step number (files it wrote and the ones up to the step it resumed from; another run's files are left alone);
temporary files of a save that was killed are removed at the next start. SIGTERM stops after the current step
with a checkpoint (``fit`` returns ``signal`` in its summary; ``pidimt train`` then exits with 128 + the signal
number); a second SIGTERM kills at once.

Data parallelism: processes are initialised from the ``torchrun`` environment (``WORLD_SIZE``, ``RANK``,
``LOCAL_RANK``); each reads its part of every epoch through a :class:`ResumableDistributedSampler`; gradients are
all-reduced explicitly after ``backward`` (equivalent to DDP's averaging, and independent of how the loss calls
the model: ``diffusion_loss`` calls ``encode`` / ``denoise`` rather than ``forward``). Rank 0 logs and saves.

Several training caches (``data.train_cache=[a,b]``) are read as their union
(:class:`~nuplan_pidimt.training.shards.ConcatShardDataset`) with statistics pooled over their shards; ``resume``
requires the same cache list (else :class:`~nuplan_pidimt.checkpoint.CheckpointError`). ``init_from``
(fine-tuning) keeps the checkpoint's normalisation statistics.
"""
from __future__ import annotations

import copy
import functools
import json
import logging
import math
import os
import random
import re
import signal
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Set, Tuple

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader, DistributedSampler

from nuplan_pidimt.checkpoint import Checkpoint, CheckpointError, load_checkpoint_with_state, save_checkpoint
from nuplan_pidimt.config import ModelConfig
from nuplan_pidimt.features.builder import collate as features_collate
from nuplan_pidimt.training.augment import EgoPerturbation
from nuplan_pidimt.training.ema import EMA
from nuplan_pidimt.training.provenance import git_commit, peak_rss_mb, utc_now
from nuplan_pidimt.training.schedules import depth_scaled_lr, depth_scaled_warmup, lr_factor, progress
from nuplan_pidimt.training.shards import ConcatShardDataset, ShardDataset, combined_norm_stats
from nuplan_pidimt.training.train_config import TrainConfig

logger = logging.getLogger(__name__)

LossFn = Callable[..., Tuple[Tensor, Dict[str, float]]]
STEP_FILE = re.compile(r"step_(\d+)\.pt")
SampleFn = Callable[..., Any]


# ----------------------------------------------------------------------------------------------------------------
# data order
# ----------------------------------------------------------------------------------------------------------------
class ResumableDistributedSampler(DistributedSampler):
    """:class:`DistributedSampler` (same per-epoch permutation, ``seed + epoch``) that can start mid-epoch.

    ``set_position(k)`` skips the first ``k`` indices of this rank's part of the current epoch, so a resumed run
    sees exactly the samples the interrupted run had not yet consumed, in the same order.
    """

    def __init__(self, dataset: Any, num_replicas: int = 1, rank: int = 0, shuffle: bool = True, seed: int = 0,
                 drop_last: bool = False) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed,
                         drop_last=drop_last)
        self.position = 0

    def set_position(self, position: int) -> None:
        self.position = max(0, int(position))

    def __iter__(self) -> Iterator[int]:
        indices = list(super().__iter__())
        return iter(indices[self.position:])

    def __len__(self) -> int:
        return max(0, self.num_samples - self.position)


#: The loaders' collate: the features' one, keyed by the first sample (other samples' extra keys are left out).
collate = functools.partial(features_collate, same_keys=False)


# ----------------------------------------------------------------------------------------------------------------
# logging
# ----------------------------------------------------------------------------------------------------------------
class MetricLogger:
    """TensorBoard scalars (when ``torch.utils.tensorboard`` works) plus an always-written ``metrics.jsonl``."""

    def __init__(self, log_dir: Path, tensorboard: bool = True) -> None:
        log_dir.mkdir(parents=True, exist_ok=True)
        self.jsonl = open(log_dir / "metrics.jsonl", "a")
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.tb = SummaryWriter(log_dir=str(log_dir / "tensorboard"))
            except Exception as e:  # noqa: BLE001 - tensorboard missing or broken: JSONL only
                logger.info("tensorboard unavailable (%s); logging to metrics.jsonl only", e)

    def log(self, step: int, split: str, values: Mapping[str, float]) -> None:
        clean = {k: float(v) for k, v in values.items() if isinstance(v, (int, float)) and math.isfinite(float(v))}
        self.jsonl.write(json.dumps({"step": step, "split": split, "time": time.time(), **clean}) + "\n")
        self.jsonl.flush()
        if self.tb is not None:
            for k, v in clean.items():
                self.tb.add_scalar(f"{split}/{k}", v, step)

    def close(self) -> None:
        self.jsonl.close()
        if self.tb is not None:
            self.tb.close()


# ----------------------------------------------------------------------------------------------------------------
# distributed helpers
# ----------------------------------------------------------------------------------------------------------------
def init_distributed() -> Tuple[int, int, int]:
    """(rank, world_size, local_rank); initialises the process group when ``WORLD_SIZE > 1`` (torchrun)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, 0
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend=backend)
    return dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0"))


def allreduce_gradients(params: List[nn.Parameter], world: int) -> None:
    """Average gradients across processes (missing gradients count as zeros, consistently on every rank)."""
    if world <= 1:
        return
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat.div_(world)
    offset = 0
    for p, g in zip(params, grads):
        n = g.numel()
        chunk = flat[offset:offset + n].view_as(g)
        if p.grad is None:
            p.grad = chunk.clone()
        else:
            p.grad.copy_(chunk)
        offset += n


def broadcast_module(module: nn.Module, world: int) -> None:
    if world <= 1:
        return
    for t in list(module.parameters()) + list(module.buffers()):
        dist.broadcast(t.data, src=0)


# ----------------------------------------------------------------------------------------------------------------
# RNG state (weights_only-safe representation)
# ----------------------------------------------------------------------------------------------------------------
def rng_state(generators: Mapping[str, torch.Generator]) -> Dict[str, Any]:
    np_state = np.random.get_state()
    state: Dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"name": np_state[0], "keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": _py_state_to_plain(random.getstate()),
        "generators": {k: g.get_state() for k, g in generators.items()},
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any], generators: Mapping[str, torch.Generator]) -> None:
    torch.set_rng_state(state["torch"])
    npst = state["numpy"]
    np.random.set_state((npst["name"], npst["keys"].numpy().astype(np.uint32), npst["pos"], npst["has_gauss"],
                         npst["cached_gaussian"]))
    random.setstate(_py_state_from_plain(state["python"]))
    for k, g in generators.items():
        if k in state["generators"]:
            g.set_state(state["generators"][k])
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


def _py_state_to_plain(st: Any) -> Dict[str, Any]:
    version, internal, gauss = st
    return {"version": version, "internal": list(internal), "gauss": gauss}


def _py_state_from_plain(d: Mapping[str, Any]) -> Any:
    return (d["version"], tuple(d["internal"]), d["gauss"])


# ----------------------------------------------------------------------------------------------------------------
# metrics
# ----------------------------------------------------------------------------------------------------------------
def ade_fde(pred: Tensor, gt: Tensor, mask: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Sums and counts for open-loop displacement errors of ego plans.

    :param pred: [B, T, >=2] predicted x, y [m]; :param gt: [B, T, >=2] logged x, y [m]; :param mask: [B, T] bool.
    :returns: (sum of per-sample ADE, samples with >= 1 valid frame, sum of FDE at the last frame, samples whose
        last frame is valid). ADE of a sample = mean L2 error [m] over its valid frames.
    """
    err = (pred[..., 0:2] - gt[..., 0:2]).norm(dim=-1)  # [B, T]
    m = mask.to(err.dtype)
    n_valid = m.sum(-1)
    has = n_valid > 0
    ade = (err * m).sum(-1) / n_valid.clamp_min(1.0)
    last = mask[:, -1]
    return ade[has].sum(), has.sum().to(err.dtype), err[:, -1][last].sum(), last.sum().to(err.dtype)


# ----------------------------------------------------------------------------------------------------------------
# the trainer
# ----------------------------------------------------------------------------------------------------------------
@dataclass
class _FitRun:
    """The bookkeeping of one :meth:`Trainer.fit` call: metric logger, progress bar, global batch size, where the
    wall clock stood at its start (``seg_start`` [s] of ``time.perf_counter``, ``wall_at_start`` [s] trained
    before), the current logging window, whether it stopped early and the last step saved."""

    metrics: Optional[MetricLogger]
    bar: Any
    global_bs: int
    seg_start: float
    wall_at_start: float
    window_t: float
    window_steps: int = 0
    stopped_early: bool = False
    last_saved: int = -1


class Trainer:
    """Builds model, data, optimiser from a :class:`TrainConfig`; :meth:`fit` trains (and resumes).

    :param loss_fn: ``loss_fn(model, batch, progress, generator=) -> (loss, logs)`` (default: diffusion_loss).
    :param sample_fn: ``sample_fn(model, batch, steps=, temperature=, generator=) -> PlanOutput``
        (default: :func:`nuplan_pidimt.inference.sample_plans`).
    :param model_factory: ``ModelConfig -> nn.Module`` (default: PiDiMT); the module needs ``set_normalization``.
    """

    def __init__(self, cfg: TrainConfig, loss_fn: Optional[LossFn] = None, sample_fn: Optional[SampleFn] = None,
                 model_factory: Optional[Callable[[ModelConfig], nn.Module]] = None) -> None:
        self.cfg = cfg
        self.rank, self.world, self.local_rank = init_distributed()
        self.is_main = self.rank == 0
        self.device = self._pick_device(cfg.device)
        if cfg.num_threads:
            torch.set_num_threads(int(cfg.num_threads))
        self.out_dir = Path(cfg.output_dir)
        self.ckpt_dir = self.out_dir / "checkpoints"
        if not (cfg.resume or cfg.resume_from):
            self._refuse_existing_run()
        if self.is_main:
            self._remove_stale_temporaries()
        self._written_steps: Set[int] = set()  # step files this run wrote
        self._history_step = 0  # step files up to this one are the history this run continues (resume)
        self._stop_signal: Optional[int] = None  # set by the SIGTERM handler during fit()
        if loss_fn is None:
            from nuplan_pidimt.diffusion.loss import diffusion_loss as loss_fn
        if sample_fn is None:
            from nuplan_pidimt.inference import sample_plans as sample_fn
        if model_factory is None:
            from nuplan_pidimt.model.pidimt import PiDiMT as model_factory
        self.loss_fn, self.sample_fn = loss_fn, sample_fn

        # 1. seeds (identical on every rank: identical initial weights; data differs through the sampler)
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed % (2 ** 32))
        random.seed(cfg.seed)

        # 2. data
        self._setup_data()
        model_cfg = self.model_cfg

        # 3. model, normalisation statistics (fine-tuning keeps the statistics the init_from weights were trained
        #    with: new ones would silently change what every layer sees)
        self._setup_model(model_factory)

        # 4. optimiser, schedule (paper Sec. IV: lr attenuated with depth, longer warm-up when deeper)
        self._setup_optimizer()

        # 5. augmentation and RNGs owned by the run (their states are checkpointed)
        aug_cfg = replace(cfg.augment, future_dt_s=model_cfg.features.future_dt_s, frame=model_cfg.features.frame)
        self.augment = EgoPerturbation(aug_cfg) if aug_cfg.enabled else None
        gen_device = self.device if self.device.type == "cuda" else torch.device("cpu")
        self.loss_gen = torch.Generator(device=gen_device).manual_seed(cfg.seed * 1000 + 1 + self.rank)
        self.aug_gen = torch.Generator().manual_seed(cfg.seed * 1000 + 2 + self.rank)
        self.loader_gen = torch.Generator().manual_seed(cfg.seed * 1000 + 3)

        # 6. progress counters
        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0
        self.wall_s = 0.0  # accumulated over resumed segments
        self.samples_seen = 0
        self.last_val: Dict[str, float] = {}
        self.val_history: List[Dict[str, float]] = []
        self.resumed_from: Optional[str] = None
        resume_path = cfg.resume_from or (str(self.ckpt_dir / "last.pt") if cfg.resume else None)
        if resume_path:
            self._resume(resume_path)

    # --- setup helpers -------------------------------------------------------------------------------------------
    def _setup_data(self) -> None:
        """The training set (one cache, or the union of several), the validation set, the sampler and the step
        counts; ``model_cfg`` with the training cache's feature config."""
        cfg = self.cfg
        model_cfg = cfg.model_config()
        caches = cfg.data.train_caches
        # one cache: a ShardDataset (as before); several: their union in list order (same feature config)
        self.train_set: Any = (ShardDataset(caches[0], preload=cfg.data.preload) if len(caches) == 1
                               else ConcatShardDataset(caches, preload=cfg.data.preload))
        self.train_sets: List[ShardDataset] = (list(self.train_set.datasets) if len(caches) > 1
                                               else [self.train_set])
        if len(caches) > 1 and self.is_main:
            logger.info("training on the union of %d caches (%d samples): %s", len(caches), len(self.train_set),
                        ", ".join(f"{ds.cache_dir} ({len(ds)})" for ds in self.train_sets))
        if self.train_set.feature_cfg != model_cfg.features:
            logger.info("using the training cache's feature config %s (the preset's was %s)",
                        self.train_set.feature_cfg, model_cfg.features)
            model_cfg = replace(model_cfg, features=self.train_set.feature_cfg)
        self.model_cfg = model_cfg
        self.val_set = None
        if cfg.data.val_cache:
            self.val_set = ShardDataset(cfg.data.val_cache, preload=cfg.data.preload,
                                        expect_features=model_cfg.features)
        if len(self.train_set) < cfg.data.batch_size * self.world:
            raise ValueError(f"training cache(s) {cfg.data.train_cache} hold {len(self.train_set)} samples, fewer "
                             f"than one global batch ({cfg.data.batch_size} x {self.world} processes)")
        self.sampler = ResumableDistributedSampler(self.train_set, num_replicas=self.world, rank=self.rank,
                                                   shuffle=True, seed=cfg.seed, drop_last=True)
        self.steps_per_epoch = self.sampler.num_samples // cfg.data.batch_size
        self.total_steps = int(cfg.max_steps) if cfg.max_steps is not None else cfg.epochs * self.steps_per_epoch

    def _setup_model(self, model_factory: Callable[[ModelConfig], nn.Module]) -> None:
        """The model (initial weights from torch's seeded generator, or ``init_from``'s), its normalisation
        statistics, the EMA and the evaluation copy."""
        cfg = self.cfg
        init_ckpt = load_checkpoint_with_state(cfg.init_from)[0] if cfg.init_from else None
        self.norm_stats = self._norm_stats(init_ckpt)
        self.model = model_factory(self.model_cfg)
        self.model.set_normalization(self.norm_stats)
        if init_ckpt is not None:
            self._init_weights(init_ckpt)
        self.model.to(self.device)
        broadcast_module(self.model, self.world)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.ema = EMA(self.model, decay=cfg.ema_decay)
        self.eval_model = copy.deepcopy(self.model).eval()
        for p in self.eval_model.parameters():
            p.requires_grad_(False)

    def _setup_optimizer(self) -> None:
        """AdamW (no weight decay on biases and norms) at the depth-scaled peak lr, its schedule, mixed
        precision."""
        cfg = self.cfg
        self.peak_lr = depth_scaled_lr(cfg.schedule, self.model_cfg)
        self.warmup_steps = depth_scaled_warmup(cfg.schedule, self.model_cfg)
        decay, no_decay = [], []
        for name, p in self.model.named_parameters():
            if p.requires_grad:
                (no_decay if p.dim() <= 1 or name.endswith(".bias") else decay).append(p)
        groups = [{"params": decay, "weight_decay": cfg.optim.weight_decay},
                  {"params": no_decay, "weight_decay": 0.0}]
        self.optimizer = torch.optim.AdamW(groups, lr=self.peak_lr, betas=tuple(cfg.optim.betas), eps=cfg.optim.eps)
        sched = cfg.schedule
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_factor(s, self.total_steps, self.warmup_steps, sched.schedule,
                                                sched.min_lr_ratio))
        self.amp_dtype = self._amp_dtype(cfg.amp)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp_dtype == torch.float16)

    def _step_files(self) -> List[Tuple[int, Path]]:
        """(step, path) of the ``step_<n>.pt`` files in the checkpoint folder, by step number."""
        found = []
        for f in self.ckpt_dir.glob("step_*.pt"):
            m = STEP_FILE.fullmatch(f.name)
            if m:
                found.append((int(m.group(1)), f))
        return sorted(found)

    def _refuse_existing_run(self) -> None:
        """A fresh run must not write into another run's checkpoints (it would overwrite ``last.pt`` and
        same-numbered step files, and pruning would mix the two runs)."""
        existing = [f.name for _, f in self._step_files()] + (["last.pt"] if (self.ckpt_dir / "last.pt").exists()
                                                              else [])
        if existing:
            shown = existing[:5] + (["..."] if len(existing) > 5 else [])
            raise ValueError(f"output_dir {self.out_dir} already holds checkpoints of a run ({', '.join(shown)} in "
                             f"{self.ckpt_dir}): continue that run with resume=true, or train into a new "
                             f"output_dir (a fresh run here would overwrite them)")

    def _remove_stale_temporaries(self) -> None:
        """Temporary files of a save that was killed (``.<name>.<random>.tmp`` from atomic_write, the
        ``.last.pt.link`` of the last.pt update): never a checkpoint, so removed."""
        if not self.ckpt_dir.is_dir():
            return
        for f in list(self.ckpt_dir.glob(".*.tmp")) + list(self.ckpt_dir.glob(".last.pt.link")):
            try:
                f.unlink()
                logger.info("removed %s, left by an interrupted checkpoint save", f)
            except FileNotFoundError:  # pragma: no cover - removed meanwhile
                pass

    def _pick_device(self, name: str) -> torch.device:
        if name == "auto":
            if torch.cuda.is_available():
                return torch.device("cuda", self.local_rank)
            return torch.device("cpu")
        dev = torch.device(name)
        if dev.type == "cuda" and dev.index is None:
            dev = torch.device("cuda", self.local_rank)
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        return dev

    def _amp_dtype(self, amp: str) -> Optional[torch.dtype]:
        if self.device.type != "cuda" or amp == "off":
            return None
        if amp == "fp16":
            return torch.float16
        if amp == "bf16" or torch.cuda.is_bf16_supported():
            return torch.bfloat16
        return torch.float16

    def _norm_stats(self, init_ckpt: Optional[Checkpoint] = None) -> Dict[str, List[float]]:
        """The run's normalisation statistics.

        ``init_from`` checkpoint with statistics: those (fine-tuning must not change the inputs' scaling under
        the pre-trained weights). Else one cache: its manifest's (computed from the shards when it has none);
        several caches: pooled over their shards (:func:`~nuplan_pidimt.training.shards.combined_norm_stats`;
        the manifests hold no counts, so their means / stds cannot be pooled exactly).
        """
        if init_ckpt is not None:
            if init_ckpt.norm_stats:
                if self.is_main:
                    logger.info("init_from %s: using the checkpoint's normalisation statistics (the weights were "
                                "trained with them), not the training cache's", init_ckpt.source_path)
                return {k: [float(x) for x in v] for k, v in init_ckpt.norm_stats.items()}
            logger.warning("init_from %s has no normalisation statistics; using the training cache's",
                           init_ckpt.source_path)
        if len(self.train_sets) > 1:
            t0 = time.perf_counter()
            stats = combined_norm_stats(self.train_sets, self.cfg.data.norm_stats_max_shards)
            if self.is_main:
                logger.info("normalisation statistics of the %d training caches pooled over their shards "
                            "(max %s shards) in %.1f s", len(self.train_sets), self.cfg.data.norm_stats_max_shards,
                            time.perf_counter() - t0)
            return stats
        stats = self.train_set.manifest.get("norm_stats")
        if stats:
            return {k: [float(x) for x in v] for k, v in stats.items()}
        from nuplan_pidimt.model.normalizer import compute_norm_stats
        logger.info("training cache manifest has no norm_stats; computing them from the cache")
        return compute_norm_stats(self.train_set.iter_shards())

    def _init_weights(self, ckpt: Checkpoint) -> None:
        """Load ``init_from`` weights (EMA when present).

        The normaliser then holds ``self.norm_stats``: the checkpoint's own statistics when it has them
        (:meth:`_norm_stats`), else the training cache's.
        """
        state = ckpt.ema_state_dict or ckpt.state_dict
        own = self.model.state_dict()
        # modules that start at zero output (the lead conditioning) may be absent: they start from their init
        new_ok = tuple(getattr(self.model, "ZERO_START_PREFIXES", ()))
        missing = [k for k in own if k not in state]
        if missing and new_ok and all(k.startswith(new_ok) for k in missing):
            state = {**own, **state}
            logger.info("init_from %s: %d tensors absent from it start at their initialisation (%s)",
                        ckpt.source_path, len(missing), ", ".join(sorted({k.rsplit(".", 2)[0] for k in missing})))
        try:
            self.model.load_state_dict(state, strict=True)
        except RuntimeError as e:
            raise CheckpointError(str(ckpt.source_path), f"init_from weights do not fit the configured model: "
                                                         f"{e}") from e
        self.model.set_normalization(self.norm_stats)

    # --- one optimiser step --------------------------------------------------------------------------------------
    def _to_device(self, batch: Mapping[str, Tensor]) -> Dict[str, Tensor]:
        nb = self.device.type == "cuda"
        return {k: v.to(self.device, non_blocking=nb) for k, v in batch.items()}

    def train_step(self, batch: Mapping[str, Tensor]) -> Dict[str, float]:
        self.model.train()
        if self.augment is not None:
            batch = self.augment(dict(batch), generator=self.aug_gen)
        batch = self._to_device(batch)
        prog = progress(self.step, self.total_steps)
        with torch.autocast(device_type=self.device.type, dtype=self.amp_dtype or torch.float32,
                            enabled=self.amp_dtype is not None):
            loss, logs = self.loss_fn(self.model, batch, prog, generator=self.loss_gen)
        if not torch.isfinite(loss.detach()):
            raise FloatingPointError(f"non-finite training loss {float(loss)} at step {self.step} ({logs})")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        allreduce_gradients(self.params, self.world)
        self.scaler.unscale_(self.optimizer)
        clip = self.cfg.optim.grad_clip_norm
        if clip > 0:
            grad_norm = torch.nn.utils.clip_grad_norm_(self.params, clip)
        else:
            grad_norm = torch.norm(torch.stack([p.grad.norm() for p in self.params if p.grad is not None]))
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        self.ema.update(self.model)
        self.step += 1
        out = {k: float(v) for k, v in logs.items() if isinstance(v, (int, float))}
        out.update({"loss": float(loss.detach()), "grad_norm": float(grad_norm), "progress": prog,
                    "lr": self.optimizer.param_groups[0]["lr"]})
        return out

    # --- validation ----------------------------------------------------------------------------------------------
    @torch.no_grad()
    def validate(self) -> Dict[str, float]:
        """EMA weights on the validation split: diffusion loss, ego ADE / FDE [m] of sampled plans.

        ``ade_m`` / ``fde_m``: the plans as the planner outputs them (PHNN guidance as configured);
        ``ade_raw_m`` / ``fde_raw_m``: the diffusion plans before guidance.
        """
        if self.val_set is None:
            return {}
        cfg = self.cfg
        self.ema.copy_to(self.eval_model)
        model = self.eval_model.eval()
        bs = cfg.val_batch_size or cfg.data.batch_size
        sampler = DistributedSampler(self.val_set, num_replicas=self.world, rank=self.rank, shuffle=False)
        loader = DataLoader(self.val_set, batch_size=bs, sampler=sampler, collate_fn=collate,
                            num_workers=cfg.data.num_workers, generator=torch.Generator().manual_seed(0))
        gen_device = self.device if self.device.type == "cuda" else torch.device("cpu")
        gen = torch.Generator(device=gen_device).manual_seed(cfg.val_seed + self.rank)
        sums = torch.zeros(10, dtype=torch.float64)  # loss*n, n, (ade_sum, ade_n, fde_sum, fde_n) x {plan, raw}
        devices = [self.device.index or 0] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):  # validation never perturbs the training RNG stream
            for i, batch in enumerate(loader):
                if cfg.val_max_batches is not None and i >= cfg.val_max_batches:
                    break
                batch = self._to_device(batch)
                b = batch["ego_current"].shape[0]
                with torch.autocast(device_type=self.device.type, dtype=self.amp_dtype or torch.float32,
                                    enabled=self.amp_dtype is not None):
                    loss, _ = self.loss_fn(model, batch, 1.0, generator=gen)
                plans = self.sample_fn(model, batch, steps=cfg.val_sample_steps, temperature=cfg.val_temperature,
                                       generator=gen)
                gt, gt_mask = batch["agents_future"][:, 0].float(), batch["agents_future_mask"][:, 0]
                guided = ade_fde(plans.ego.float(), gt, gt_mask)  # what the planner outputs (PHNN as configured)
                raw = ade_fde(plans.raw_trajectories[:, 0].float(), gt, gt_mask)  # the diffusion plan itself
                sums += torch.tensor([float(loss) * b, b] + [float(x) for x in guided + raw], dtype=torch.float64)
        if self.world > 1:
            sums_dev = sums.to(self.device)
            dist.all_reduce(sums_dev)
            sums = sums_dev.cpu()
        s = sums.tolist()
        metrics = {"loss": s[0] / max(s[1], 1.0), "ade_m": s[2] / max(s[3], 1.0), "fde_m": s[4] / max(s[5], 1.0),
                   "ade_raw_m": s[6] / max(s[7], 1.0), "fde_raw_m": s[8] / max(s[9], 1.0), "samples": s[1]}
        self.last_val = metrics
        self.val_history.append({"step": self.step, "epoch": self.epoch, **metrics})
        return metrics

    # --- checkpoints ---------------------------------------------------------------------------------------------
    def provenance(self) -> Dict[str, Any]:
        def cache_info(ds: Optional[ShardDataset]) -> Optional[Dict[str, Any]]:
            if ds is None:
                return None
            m = ds.manifest
            return {"path": str(ds.cache_dir), "fingerprint": m.get("fingerprint"), "counts": m.get("counts"),
                    "git_commit": m.get("git_commit"), "scenario_filter": m.get("scenario_filter"),
                    "scenario_builder": m.get("scenario_builder"), "sampling": m.get("sampling")}

        return {
            "created": utc_now(),
            "git_commit": git_commit(),
            "torch": str(torch.__version__),
            "device": str(self.device),
            "world_size": self.world,
            "steps": self.step,
            "total_steps": self.total_steps,
            "epochs_completed": self.epoch,
            "samples_seen": self.samples_seen,
            "wall_time_s": round(self.wall_s, 1),
            # one cache: its info (a dict, as before); several: a list of them in training order
            "train_data": (cache_info(self.train_sets[0]) if len(self.train_sets) == 1
                           else [cache_info(ds) for ds in self.train_sets]),
            "val_data": cache_info(self.val_set),
            "val_metrics": self.last_val,
            "val_history": self.val_history[-50:],
            "train_config": self.cfg.to_dict(),
            "peak_lr": self.peak_lr,
            "warmup_steps": self.warmup_steps,
            "resumed_from": self.resumed_from,
        }

    def training_state(self) -> Dict[str, Any]:
        return {
            "step": self.step,
            "epoch": self.epoch,
            "batch_in_epoch": self.batch_in_epoch,
            "wall_s": self.wall_s,
            "samples_seen": self.samples_seen,
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "ema_num_updates": self.ema.num_updates,
            "rng": rng_state({"loss": self.loss_gen, "aug": self.aug_gen, "loader": self.loader_gen}),
            "world_size": self.world,
            "seed": self.cfg.seed,
            "batch_size": self.cfg.data.batch_size,
            "train_fingerprint": self.train_sets[0].manifest.get("fingerprint"),  # the first cache's (as before)
            "train_caches": self._train_identity(),
            "last_val": self.last_val,
            "val_history": self.val_history,
        }

    def save(self, path: Optional[Path] = None) -> Path:
        """Write ``step_<n>.pt`` (+ ``last.pt``) on rank 0; returns the path."""
        if self.world > 1:  # every rank's RNG state differs; rank 0's is saved (resume with the same world size)
            dist.barrier()
        target = Path(path) if path is not None else self.ckpt_dir / f"step_{self.step:07d}.pt"
        if self.is_main:
            ckpt = Checkpoint(model_cfg=self.model_cfg, state_dict=self.model.state_dict(),
                              ema_state_dict=self.ema.state_dict(), norm_stats=self.norm_stats,
                              provenance=self.provenance())
            save_checkpoint(target, ckpt, training_state=self.training_state())
            if path is None:
                self._written_steps.add(self.step)
                last = self.ckpt_dir / "last.pt"
                tmp = self.ckpt_dir / ".last.pt.link"
                if tmp.exists():
                    tmp.unlink()
                os.link(target, tmp)
                os.replace(tmp, last)
                self._prune()
        if self.world > 1:
            dist.barrier()
        return target

    def _prune(self) -> None:
        """Keep this run's newest ``keep_checkpoints`` step files by step number (files it wrote, and those up to
        the step it resumed from); files of another run (e.g. one that went further before this one resumed from
        an earlier checkpoint) are neither counted nor deleted."""
        mine = [(n, f) for n, f in self._step_files() if n in self._written_steps or n <= self._history_step]
        for _, f in mine[:-max(1, self.cfg.keep_checkpoints)]:
            f.unlink()

    def _resume(self, path: str) -> None:
        ckpt, state = load_checkpoint_with_state(path)
        if state is None:
            raise CheckpointError(path, "has no training state (weights only); use init_from= to fine-tune from it")
        if ckpt.model_cfg != self.model_cfg:
            raise CheckpointError(path, f"was trained with another model config; resume needs the same one "
                                        f"(file: {ckpt.model_cfg}, configured: {self.model_cfg})")
        if state.get("world_size", 1) != self.world or state.get("batch_size") != self.cfg.data.batch_size:
            logger.warning("resuming with world_size %s / batch_size %s (checkpoint: %s / %s): the data order "
                           "continues approximately, not exactly", self.world, self.cfg.data.batch_size,
                           state.get("world_size"), state.get("batch_size"))
        self._check_resume_data(path, state)
        self.model.load_state_dict(ckpt.state_dict, strict=True)
        self.norm_stats = ckpt.norm_stats or self.norm_stats
        self.ema.load_state_dict(ckpt.ema_state_dict or ckpt.state_dict, state.get("ema_num_updates", 0))
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        self.step = int(state["step"])
        self._history_step = self.step
        later = [f.name for n, f in self._step_files() if n > self.step]
        if later and self.is_main:
            logger.warning("%s holds step files beyond the resumed step %d (%s): another run's, left alone and "
                           "overwritten where this run saves the same step", self.ckpt_dir, self.step, later)
        self.epoch = int(state["epoch"])
        self.batch_in_epoch = int(state["batch_in_epoch"])
        self.wall_s = float(state.get("wall_s", 0.0))
        self.samples_seen = int(state.get("samples_seen", 0))
        self.last_val = dict(state.get("last_val") or {})
        self.val_history = list(state.get("val_history") or [])
        set_rng_state(state["rng"], {"loss": self.loss_gen, "aug": self.aug_gen, "loader": self.loader_gen})
        self.resumed_from = str(path)
        if self.is_main:
            logger.info("resumed from %s at step %d (epoch %d, batch %d of %d)", path, self.step, self.epoch,
                        self.batch_in_epoch, self.steps_per_epoch)

    def _train_identity(self) -> List[Dict[str, Any]]:
        """What the data order depends on, per training cache: path, fingerprint, sample count."""
        return [{"path": str(ds.cache_dir), "fingerprint": ds.manifest.get("fingerprint"), "samples": len(ds)}
                for ds in self.train_sets]

    def _check_resume_data(self, path: str, state: Mapping[str, Any]) -> None:
        """The data-order state (sampler epoch and position over the caches' union) only continues on the same
        cache list. Several caches on either side and any change of their number, order, fingerprints or sample
        counts -> CheckpointError (paths may differ: caches may move). One cache on both sides with another
        fingerprint -> a warning, as before multi-cache training existed."""
        now = self._train_identity()
        saved = state.get("train_caches")
        if saved is None:  # a checkpoint from before multi-cache training: one cache, its fingerprint only
            saved = [{"path": None, "fingerprint": state.get("train_fingerprint"), "samples": None}]
        if len(saved) == 1 and len(now) == 1:
            if saved[0].get("fingerprint") != now[0]["fingerprint"]:
                logger.warning("resuming on a different training cache (fingerprint %s, checkpoint %s)",
                               now[0]["fingerprint"], saved[0].get("fingerprint"))
            return

        def key(c: Mapping[str, Any]) -> Tuple[Any, Any]:
            return c.get("fingerprint"), c.get("samples")

        if len(saved) != len(now) or any(key(a) != key(b) for a, b in zip(saved, now)):
            def fmt(cs: List[Mapping[str, Any]]) -> List[str]:
                return [f"{c.get('path')} (fingerprint {c.get('fingerprint')}, {c.get('samples')} samples)"
                        for c in cs]

            raise CheckpointError(path, f"was trained on the training cache list {fmt(saved)}, configured is "
                                        f"{fmt(now)}: the data order (sampler epoch / position over the caches' "
                                        f"union) cannot continue on another cache list. Resume with the "
                                        f"checkpoint's data.train_cache list (same order), or start a new run "
                                        f"from its weights with init_from=")

    # --- the loop ------------------------------------------------------------------------------------------------
    def _epoch_loader(self) -> DataLoader:
        self.sampler.set_epoch(self.epoch)
        self.sampler.set_position(self.batch_in_epoch * self.cfg.data.batch_size)
        return DataLoader(self.train_set, batch_size=self.cfg.data.batch_size, sampler=self.sampler,
                          collate_fn=collate, num_workers=self.cfg.data.num_workers, drop_last=True,
                          pin_memory=self.device.type == "cuda", generator=self.loader_gen,
                          persistent_workers=False)

    def fit(self) -> Dict[str, Any]:
        """Train until ``total_steps`` (or ``max_wall_s``); returns a summary (final val metrics, timings)."""
        cfg = self.cfg
        metrics = MetricLogger(self.out_dir / "logs", tensorboard=cfg.tensorboard) if self.is_main else None
        run = _FitRun(metrics, self._progress_bar(), cfg.data.batch_size * self.world, time.perf_counter(),
                      self.wall_s, time.perf_counter())
        self._stop_signal = None
        previous = self._install_stop_handler()
        try:
            while self.step < self.total_steps and not run.stopped_early:
                for batch in self._epoch_loader():
                    if self._fit_step(batch, run):
                        break
            if not run.stopped_early:
                self._log_val(metrics)
            self.wall_s = run.wall_at_start + (time.perf_counter() - run.seg_start)
            if run.last_saved != self.step:
                self.save()
        finally:
            self._restore_stop_handler(previous)
            if run.bar is not None:
                run.bar.close()
            if metrics is not None:
                metrics.close()
        summary = {"steps": self.step, "total_steps": self.total_steps, "epochs": self.epoch,
                   "wall_time_s": self.wall_s, "stopped_early": run.stopped_early, "val": self.last_val,
                   "peak_rss_mb": peak_rss_mb(), "checkpoint": str(self.ckpt_dir / "last.pt"),
                   "signal": self._stop_signal}
        if self.is_main:
            logger.info("training finished: %s", summary)
            why = ""
            if self._stop_signal is not None:
                why = f" (stopped by {signal.Signals(self._stop_signal).name}; resume=true continues)"
            elif run.stopped_early:
                why = " (stopped at max_wall_s; resume=true continues)"
            print(f"pidimt train: step {self.step}/{self.total_steps}, wall {self.wall_s:.0f} s, "
                  f"val {self.last_val}, checkpoint {self.ckpt_dir / 'last.pt'}" + why, flush=True)
        return summary

    def _progress_bar(self) -> Any:
        """A tqdm bar on the main process when ``progress_bar`` is set (and tqdm installed), else None."""
        if self.is_main and self.cfg.progress_bar:
            try:
                from tqdm import tqdm
                return tqdm(total=self.total_steps, initial=self.step, desc="pidimt train", unit="step",
                            dynamic_ncols=True, mininterval=2.0)
            except ImportError:  # pragma: no cover
                return None
        return None

    def _fit_step(self, batch: Dict[str, Tensor], run: "_FitRun") -> bool:
        """One optimiser step of :meth:`fit` and what follows it (logs, end of epoch, checkpoint, stop checks).

        :return: whether training stops here (``total_steps`` reached or stopped early).
        """
        cfg = self.cfg
        logs = self.train_step(batch)
        self.batch_in_epoch += 1
        self.samples_seen += run.global_bs
        run.window_steps += 1
        self.wall_s = run.wall_at_start + (time.perf_counter() - run.seg_start)
        if self.step % cfg.log_every == 0 or self.step == self.total_steps:
            self._log_train(logs, run)
        if run.bar is not None:
            run.bar.update(1)
        if self.batch_in_epoch >= self.steps_per_epoch:  # epoch complete (the loader is exhausted)
            self.epoch += 1
            self.batch_in_epoch = 0
            if self.epoch % cfg.val_every_epochs == 0 and self.step < self.total_steps:
                self._log_val(run.metrics)
        if self.step % cfg.ckpt_every == 0 and self.step < self.total_steps:
            self.save()
            run.last_saved = self.step
        self._check_stop(run)
        return self.step >= self.total_steps or run.stopped_early

    def _log_train(self, logs: Dict[str, Any], run: "_FitRun") -> None:
        """Log the step's training metrics (with the throughput since the last log) and show them on the bar."""
        dt = time.perf_counter() - run.window_t
        logs["samples_per_s"] = run.window_steps * run.global_bs / max(dt, 1e-9)
        logs["epoch"] = self.epoch
        if run.metrics is not None:
            run.metrics.log(self.step, "train", logs)
        if run.bar is not None:
            run.bar.set_postfix(loss=f"{logs['loss']:.4f}", sps=f"{logs['samples_per_s']:.1f}", refresh=False)
        run.window_t, run.window_steps = time.perf_counter(), 0

    def _check_stop(self, run: "_FitRun") -> None:
        """Stop early at ``max_wall_s`` or on a stop signal (on any rank)."""
        cfg = self.cfg
        if cfg.max_wall_s is not None and self.wall_s >= cfg.max_wall_s:
            run.stopped_early = self.step < self.total_steps
        if self._stop_requested():
            run.stopped_early = True
            if self._stop_signal is None:  # another rank was signalled
                self._stop_signal = int(signal.SIGTERM)

    # --- stopping on SIGTERM -------------------------------------------------------------------------------------
    def _install_stop_handler(self) -> Any:
        """SIGTERM -> stop after the current step with a checkpoint; the handler then steps aside, so a second
        SIGTERM acts as before it (kills). Only from the main thread (signal handlers live there)."""
        if threading.current_thread() is not threading.main_thread():
            return None
        previous = signal.getsignal(signal.SIGTERM)

        def on_term(signum: int, frame: Any) -> None:
            self._stop_signal = signum
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
            logger.warning("received %s: saving a checkpoint after this step, then stopping (again to kill now)",
                           signal.Signals(signum).name)

        signal.signal(signal.SIGTERM, on_term)
        return previous

    @staticmethod
    def _restore_stop_handler(previous: Any) -> None:
        if previous is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, previous)

    def _stop_requested(self) -> bool:
        """A stop signal on this process (or, under torchrun, on any: every rank stops at the same step)."""
        if self.world <= 1:
            return self._stop_signal is not None
        flag = torch.tensor([1.0 if self._stop_signal is not None else 0.0], device=self.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item() > 0)

    def _log_val(self, metrics: Optional[MetricLogger]) -> None:
        if self.val_set is None:
            return
        t0 = time.perf_counter()
        val = self.validate()
        val["seconds"] = time.perf_counter() - t0
        if metrics is not None:
            metrics.log(self.step, "val", val)
        if self.is_main:
            logger.info("validation at step %d (epoch %d): %s", self.step, self.epoch, val)


def cleanup_distributed() -> None:
    """Tear the process group down once every rank is done with its collectives.

    Without the barrier a fast rank can destroy its gloo context while a peer still talks to it, and the peer
    aborts ("terminate called without an active exception"; seen in CI).
    """
    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()
