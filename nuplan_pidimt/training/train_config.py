"""Typed configuration of ``pidimt train`` (hydra only fills these; see ``config/training/pidimt.yaml``)."""
from __future__ import annotations

import copy
import dataclasses
import os
import typing
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

from nuplan_pidimt.config import DEFAULT_TEMPERATURE, ModelConfig, SerialisationMixin, dataclass_from_dict, get_preset
from nuplan_pidimt.training.augment import AugmentConfig
from nuplan_pidimt.training.schedules import ScheduleConfig


@dataclass(frozen=True)
class DataConfig:
    """Where the training / validation samples come from and how they are batched.

    ``train_cache`` is one ``pidimt cache`` output directory or a list of them (hydra:
    ``data.train_cache=[/cache/a,/cache/b]``): several caches are trained on as their union, in list order, without
    re-caching (:class:`~nuplan_pidimt.training.shards.ConcatShardDataset`); they must share one feature config.
    A list is stored as a list of str (an OmegaConf ``ListConfig`` or a tuple is converted).
    """

    train_cache: Union[str, List[str]] = ""  # `pidimt cache` output dir(s) of the training split
    val_cache: Optional[str] = None  # ... of the validation split (None -> no validation)
    batch_size: int = 32  # per process (global batch = batch_size * WORLD_SIZE)
    num_workers: int = 0  # DataLoader worker processes
    preload: bool = False  # read every shard into RAM once (fast for small caches) instead of memory-mapping
    # several train caches: normalisation statistics from at most this many shards, evenly spaced over the caches'
    # concatenated shard list (None -> every shard: exact statistics of the union; one cache: its manifest's)
    norm_stats_max_shards: Optional[int] = 64

    def __post_init__(self) -> None:
        tc = self.train_cache
        if not isinstance(tc, str):
            if isinstance(tc, (bytes, Mapping)) or not hasattr(tc, "__iter__"):
                raise ValueError(f"data.train_cache must be a directory (str) or a list of directories, got "
                                 f"{type(tc).__name__} {tc!r}")
            entries = list(tc)  # list, tuple, OmegaConf ListConfig
            if not entries:
                raise ValueError("data.train_cache is an empty list; give at least one cache directory")
            bad = [(i, e) for i, e in enumerate(entries) if not isinstance(e, str) or not e]
            if bad:
                raise ValueError(f"data.train_cache entries must be non-empty directory strings; bad entries "
                                 f"(index, value): {[(i, repr(e)) for i, e in bad]}")
            seen: Dict[str, int] = {}
            for i, e in enumerate(entries):
                key = os.path.normpath(os.path.abspath(os.path.expanduser(e)))
                if key in seen:
                    raise ValueError(f"data.train_cache lists the cache {e!r} twice (entries {seen[key]} and {i}); "
                                     f"each cache may appear once")
                seen[key] = i
            object.__setattr__(self, "train_cache", [str(e) for e in entries])
        if self.batch_size < 1:
            raise ValueError(f"data.batch_size must be >= 1, got {self.batch_size}")
        if self.num_workers < 0:
            raise ValueError(f"data.num_workers must be >= 0, got {self.num_workers}")
        if self.norm_stats_max_shards is not None and self.norm_stats_max_shards < 1:
            raise ValueError(f"data.norm_stats_max_shards must be >= 1 or None, got {self.norm_stats_max_shards}")

    @property
    def train_caches(self) -> List[str]:
        """``train_cache`` as a list of directories (one entry for a single cache)."""
        return [self.train_cache] if isinstance(self.train_cache, str) else list(self.train_cache)


@dataclass(frozen=True)
class OptimConfig:
    """AdamW and gradient clipping; the learning rate itself is in :class:`ScheduleConfig`."""

    weight_decay: float = 0.01
    betas: Tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    grad_clip_norm: float = 5.0  # Diffusion Planner clips at 5; <= 0 disables

    def __post_init__(self) -> None:
        if self.weight_decay < 0:
            raise ValueError(f"optim.weight_decay must be >= 0, got {self.weight_decay}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"optim.betas must be two values in [0, 1), got {self.betas}")


@dataclass(frozen=True)
class TrainConfig(SerialisationMixin):
    output_dir: str = ""
    model_preset: str = "small"
    model_overrides: Dict[str, Any] = field(default_factory=dict)  # nested ModelConfig fields
    residual_scale_depth: Optional[bool] = None  # None -> the preset's; the paper's optional (d)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    ema_decay: float = 0.999
    epochs: int = 10
    max_steps: Optional[int] = None  # overrides epochs when set
    max_wall_s: Optional[float] = None  # stop (with a checkpoint) after this wall time; `resume` continues
    log_every: int = 10  # steps
    ckpt_every: int = 500  # steps (also at the end and when stopping early)
    keep_checkpoints: int = 3  # step_*.pt files kept besides last.pt
    val_every_epochs: int = 1
    val_max_batches: Optional[int] = 20  # None -> the whole validation split
    val_batch_size: Optional[int] = None  # None -> data.batch_size
    val_sample_steps: int = 10  # DPM-Solver++ steps for the open-loop ADE / FDE
    # sampling temperature of the validation plans: the planner's default (hydra's null -> the same)
    val_temperature: Optional[float] = DEFAULT_TEMPERATURE
    val_seed: int = 1234
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    amp: str = "auto"  # auto (bf16 if supported, else fp16, on GPU; off on CPU) | off | bf16 | fp16
    num_threads: Optional[int] = None  # torch CPU threads (None -> torch's default)
    resume: bool = False  # continue from <output_dir>/checkpoints/last.pt
    resume_from: Optional[str] = None  # continue from this checkpoint file instead
    init_from: Optional[str] = None  # start a new run from these weights (fine-tuning)
    progress_bar: bool = True
    tensorboard: bool = True  # TensorBoard event files (JSONL metrics are always written)

    def __post_init__(self) -> None:
        if not self.output_dir:
            raise ValueError("output_dir must be set")
        if self.val_temperature is None:
            object.__setattr__(self, "val_temperature", DEFAULT_TEMPERATURE)
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.epochs < 1 and self.max_steps is None:
            raise ValueError(f"epochs must be >= 1 (or set max_steps), got {self.epochs}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        for name in ("log_every", "ckpt_every", "val_every_epochs", "val_sample_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.amp not in ("auto", "off", "bf16", "fp16"):
            raise ValueError(f"amp must be auto|off|bf16|fp16, got {self.amp!r}")
        if self.resume and self.resume_from:
            raise ValueError("set either resume=true or resume_from=<file>, not both")
        if self.init_from and (self.resume or self.resume_from):
            raise ValueError("init_from starts a new run; it cannot be combined with resume")

    def model_config(self) -> ModelConfig:
        """The preset with ``model_overrides`` merged in (nested) and ``residual_scale_depth`` applied."""
        d = get_preset(self.model_preset).to_dict()
        _deep_update(d, copy.deepcopy(dict(self.model_overrides)), "model_overrides")
        if self.residual_scale_depth is not None:
            d["residual_scale_depth"] = bool(self.residual_scale_depth)
        return ModelConfig.from_dict(d)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        """Build from a plain / OmegaConf mapping (:meth:`SerialisationMixin.from_dict`).

        Hydra's ``null`` for a section or for ``model_overrides`` means its defaults. A ValueError from a section
        (unknown key, bad value) names the section.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"train config must be a mapping, got {type(d).__name__}")
        kwargs = dict(d)
        if kwargs.get("model_overrides", {}) is None:
            kwargs["model_overrides"] = {}
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            sub_cls = hints[f.name]
            if f.name not in kwargs or not (isinstance(sub_cls, type) and dataclasses.is_dataclass(sub_cls)):
                continue
            try:
                kwargs[f.name] = dataclass_from_dict(sub_cls, kwargs[f.name] if kwargs[f.name] is not None else {})
            except ValueError as e:
                raise ValueError(f"train config: {e} (in section {f.name!r})") from e
        try:
            return super().from_dict(kwargs)
        except ValueError as e:
            raise ValueError(f"train config: {e}") from e


def _deep_update(base: Dict[str, Any], new: Mapping[str, Any], where: str) -> None:
    for k, v in new.items():
        if k not in base:
            raise ValueError(f"{where}: unknown model field {k!r}; known: {sorted(base)}")
        if isinstance(base[k], dict) and isinstance(v, Mapping):
            _deep_update(base[k], v, f"{where}.{k}")
        else:
            base[k] = v
