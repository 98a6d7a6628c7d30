"""Checkpoint files: one self-describing ``.pt`` that the planner can load alone.

A checkpoint holds everything needed to rebuild the network without the training code:

==================  ==========================================================================================
key                 content
==================  ==========================================================================================
``format``          ``"nuplan_pidimt.checkpoint"`` (a marker; other ``.pt`` files are rejected by name)
``version``         integer format version (:data:`FORMAT_VERSION`)
``model_cfg``       :meth:`nuplan_pidimt.config.ModelConfig.to_dict` (includes the feature config)
``state_dict``      raw weights (and normalisation buffers)
``ema_state_dict``  exponential-moving-average weights, or ``None``
``norm_stats``      the normalisation statistics (``{"<group>_mean": [...], ...}``, JSON-safe)
``provenance``      JSON-safe facts: data manifest, git commit, steps, wall time, ...
``training_state``  optional: optimiser, scheduler, EMA step, RNG states, sampler position (for ``resume``)
==================  ==========================================================================================

Only tensors, dicts, lists, strings and numbers are stored, so ``torch.load(weights_only=True)`` reads it:
loading a checkpoint never executes pickled code. Writes are atomic (temporary file + :func:`os.replace`), so an
interrupted save leaves the previous file intact.

:func:`resolve_checkpoint_path` says which file a planner's ``checkpoint_path`` names (a shipped checkpoint by bare
name, the default shipped one for ``null``).
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, Callable, Dict, List, Mapping, Optional, Tuple, Union

import torch
from torch import Tensor

from nuplan_pidimt.config import ModelConfig

if TYPE_CHECKING:  # pragma: no cover
    from nuplan_pidimt.model.pidimt import PiDiMT

FORMAT_NAME = "nuplan_pidimt.checkpoint"
FORMAT_VERSION = 1
PathLike = Union[str, "os.PathLike[str]"]


class CheckpointError(ValueError):
    """A checkpoint cannot be used; the message names the file and the problem."""

    def __init__(self, path: PathLike, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"checkpoint {self.path}: {problem}")


@dataclass
class Checkpoint:
    """The model-facing content of a checkpoint file (see the module docstring)."""

    model_cfg: ModelConfig
    state_dict: Dict[str, Tensor]
    ema_state_dict: Optional[Dict[str, Tensor]] = None
    norm_stats: Dict[str, List[float]] = field(default_factory=dict)
    provenance: Dict[str, Any] = field(default_factory=dict)
    source_path: Optional[str] = field(default=None, compare=False)  # file it was read from (for error messages)


def _cpu_state(state: Mapping[str, Tensor]) -> Dict[str, Tensor]:
    return {k: v.detach().cpu().clone() if v.device.type != "cpu" else v.detach() for k, v in state.items()}


def atomic_write(path: PathLike, write: Callable[[BinaryIO], None]) -> None:
    """Call ``write(f)`` on a temporary file beside ``path``, fsync, then :func:`os.replace` (atomic on POSIX).

    A crash leaves either the old file or the new one, never a partial file; the temporary is removed on error.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=str(path.parent))
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; checkpoints and caches are shared files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_torch_save(obj: Any, path: PathLike) -> None:
    """``torch.save`` through :func:`atomic_write`."""
    atomic_write(path, lambda f: torch.save(obj, f))


def _plain(obj: Any) -> Any:
    """JSON-safe copy (dicts, lists, str, numbers, None; anything else -> str) so weights_only loading works."""
    return json.loads(json.dumps(obj, default=str))


def save_checkpoint(path: PathLike, ckpt: Checkpoint, training_state: Optional[dict] = None) -> None:
    """Write ``ckpt`` (and optionally the training state needed by ``resume``) atomically to ``path``.

    The model config is stored as a plain dict (:meth:`ModelConfig.to_dict`) so the file loads with
    ``weights_only=True``. Tensors are moved to CPU.
    """
    if not isinstance(ckpt.model_cfg, ModelConfig):
        raise TypeError(f"Checkpoint.model_cfg must be a ModelConfig, got {type(ckpt.model_cfg).__name__}")
    payload: Dict[str, Any] = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "model_cfg": ckpt.model_cfg.to_dict(),
        "state_dict": _cpu_state(ckpt.state_dict),
        "ema_state_dict": None if ckpt.ema_state_dict is None else _cpu_state(ckpt.ema_state_dict),
        "norm_stats": {k: [float(v) for v in vals] for k, vals in ckpt.norm_stats.items()},
        "provenance": _plain(ckpt.provenance),
    }
    if training_state is not None:
        payload["training_state"] = training_state
    atomic_torch_save(payload, path)


def _read_payload(path: PathLike) -> Dict[str, Any]:
    p = Path(path)
    if not p.exists():
        raise CheckpointError(p, "file not found")
    if p.is_dir():
        raise CheckpointError(p, "is a directory, expected a .pt checkpoint file")
    if p.stat().st_size == 0:
        raise CheckpointError(p, "file is empty (0 bytes; an interrupted copy?)")
    try:
        payload = torch.load(str(p), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for corrupt files
        raise CheckpointError(p, f"corrupt or not a torch checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
        keys = sorted(payload)[:8] if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(p, f"not a nuplan_pidimt checkpoint (no format marker {FORMAT_NAME!r}; found {keys})")
    version = payload.get("version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(p, f"format version {version!r} is not supported (this code reads <= {FORMAT_VERSION})")
    missing = [k for k in ("model_cfg", "state_dict", "norm_stats", "provenance") if k not in payload]
    if missing:
        raise CheckpointError(p, f"missing entries {missing}")
    return payload


def _check_state(path: PathLike, name: str, state: Any) -> Dict[str, Tensor]:
    if not isinstance(state, dict) or not state:
        raise CheckpointError(path, f"{name} is empty or not a dict")
    bad = [k for k, v in state.items() if not isinstance(v, Tensor)]
    if bad:
        raise CheckpointError(path, f"{name} has non-tensor entries {bad[:5]}")
    return state


def _some(keys: List[str], n: int = 10) -> str:
    return f"{keys[:n]}{' ...' if len(keys) > n else ''} ({len(keys)})"


def _mismatch(own: Mapping[str, Tensor], state: Mapping[str, Tensor]) -> List[str]:
    """What keeps ``state`` from strict-loading into a module whose state dict is ``own`` (empty: nothing)."""
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    mis_shaped = sorted(k for k in set(own) & set(state) if tuple(own[k].shape) != tuple(state[k].shape))
    parts = []
    if missing:
        parts.append(f"missing keys {_some(missing)}")
    if unexpected:
        parts.append(f"unexpected keys {_some(unexpected)}")
    if mis_shaped:
        parts.append("shape mismatch " + ", ".join(
            f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}" for k in mis_shaped[:5]))
    return parts


def load_checkpoint_with_state(path: PathLike) -> Tuple[Checkpoint, Optional[Dict[str, Any]]]:
    """Like :func:`load_checkpoint`, also returning the training state (``None`` if the file has none)."""
    payload = _read_payload(path)
    try:
        model_cfg = ModelConfig.from_dict(payload["model_cfg"])
    except (ValueError, TypeError) as e:
        raise CheckpointError(path, f"incompatible model config: {e}") from e
    state_dict = _check_state(path, "state_dict", payload["state_dict"])
    ema = payload.get("ema_state_dict")
    if ema is not None:
        ema = _check_state(path, "ema_state_dict", ema)
        # both sets of weights describe one network: a key in one and not the other is a damaged file, whichever
        # of them a loader would use
        only_raw, only_ema = sorted(set(state_dict) - set(ema)), sorted(set(ema) - set(state_dict))
        if only_raw or only_ema:
            parts = []
            if only_raw:
                parts.append(f"state_dict has keys the ema_state_dict lacks {_some(only_raw)}")
            if only_ema:
                parts.append(f"state_dict misses keys the ema_state_dict has {_some(only_ema)}")
            raise CheckpointError(path, "raw and EMA weights do not match: " + "; ".join(parts))
    norm_stats = payload["norm_stats"]
    if not isinstance(norm_stats, dict):
        raise CheckpointError(path, f"norm_stats must be a dict, got {type(norm_stats).__name__}")
    ckpt = Checkpoint(model_cfg=model_cfg, state_dict=state_dict, ema_state_dict=ema,
                      norm_stats={k: [float(v) for v in vals] for k, vals in norm_stats.items()},
                      provenance=dict(payload["provenance"]), source_path=str(path))
    return ckpt, payload.get("training_state")


def load_checkpoint(path: PathLike) -> Checkpoint:
    """Read a checkpoint with ``torch.load(weights_only=True)`` and validate its structure.

    :raises CheckpointError: file missing, empty, corrupt, not ours, an incompatible model config, or raw and EMA
        weights with different keys.
    """
    return load_checkpoint_with_state(path)[0]


def build_model(ckpt: Checkpoint, use_ema: bool = True, device: Union[str, torch.device] = "cpu",
                path: Optional[PathLike] = None) -> "PiDiMT":
    """Instantiate :class:`~nuplan_pidimt.model.pidimt.PiDiMT` from ``ckpt``, strict-load, eval mode.

    :param use_ema: load the EMA weights when the checkpoint has them (the raw weights otherwise).
    :param path: only used to name the file in errors (defaults to ``ckpt.source_path`` or ``<checkpoint>``).
    :raises CheckpointError: naming missing / unexpected / mis-shaped keys when weights and config disagree; both
        the raw and the EMA weights must fit, whichever is loaded (a damaged file is refused either way).
    """
    from nuplan_pidimt.model.pidimt import PiDiMT  # local: the model package may be heavy to import

    where = path if path is not None else (ckpt.source_path or "<checkpoint>")
    state = ckpt.ema_state_dict if (use_ema and ckpt.ema_state_dict is not None) else ckpt.state_dict
    try:
        model = PiDiMT(ckpt.model_cfg)
    except (ValueError, TypeError) as e:
        raise CheckpointError(where, f"model config cannot build a network: {e}") from e
    own = model.state_dict()
    for name, weights in (("state_dict", ckpt.state_dict), ("ema_state_dict", ckpt.ema_state_dict)):
        parts = _mismatch(own, weights) if weights is not None else []
        if parts:
            which = "" if ckpt.ema_state_dict is None else f" ({name})"
            raise CheckpointError(where, f"weights{which} do not match the model config: " + "; ".join(parts))
    model.load_state_dict(state, strict=True)
    if ckpt.norm_stats:
        try:
            model.set_normalization(ckpt.norm_stats)
        except ValueError as e:
            raise CheckpointError(where, f"invalid norm_stats: {e}") from e
    return model.to(device).eval()


# --- which file a planner loads ----------------------------------------------------------------------------------
CHECKPOINT_DIRS = ("checkpoints",)  # searched package-relative, then at the repository root
DEFAULT_CHECKPOINT_NAMES = ("pidimt_small_route_synth.pt",)  # the default shipped checkpoint (checkpoints/README.md)


def _hydra_original_cwd() -> Optional[Path]:
    """The working directory a hydra run started in (the devkit's scripts change into their output folder)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.cwd) if HydraConfig.initialized() else None
    except Exception:  # noqa: BLE001 - no hydra, or no run: the current directory is the only one
        return None


def shipped_checkpoint_dirs() -> List[Path]:
    """The folders holding shipped checkpoints: ``checkpoints/`` inside the package, then at the repository root."""
    pkg = Path(__file__).resolve().parent
    return [base / sub for base in (pkg, pkg.parent) for sub in CHECKPOINT_DIRS]


def _given_checkpoint(path: str, dirs: List[Path]) -> Path:
    """The file a non-empty ``checkpoint_path`` names (see :func:`resolve_checkpoint_path`)."""
    p = Path(path).expanduser()
    if not p.is_absolute() and not p.is_file():  # relative to where the run started (hydra changes directory)
        cwd = _hydra_original_cwd()
        if cwd is not None and (cwd / p).is_file():
            return cwd / p
    if p.is_file() or p.parent != Path("."):
        return p
    for d in dirs:
        if (d / p.name).is_file():
            return d / p.name
    return p


def _default_checkpoint(dirs: List[Path]) -> Path:
    """The default shipped checkpoint in ``dirs`` (see :func:`resolve_checkpoint_path`)."""
    for d in dirs:
        if not d.is_dir():
            continue
        named = [d / name for name in DEFAULT_CHECKPOINT_NAMES if (d / name).is_file()]
        if named:
            return named[0]
        found = sorted(d.glob("*.pt"))
        if len(found) == 1:
            return found[0]
        if found:
            raise FileNotFoundError(f"several checkpoints in {d} ({[f.name for f in found]}) and none of "
                                    f"{list(DEFAULT_CHECKPOINT_NAMES)}; set planner.pidimt.checkpoint_path")
    raise FileNotFoundError(f"no shipped checkpoint found (searched {[str(d) for d in dirs]}); set "
                            f"planner.pidimt.checkpoint_path")


def resolve_checkpoint_path(path: Optional[str]) -> Path:
    """The checkpoint file a planner loads.

    * ``None`` / empty: the default shipped checkpoint: in :func:`shipped_checkpoint_dirs`, the first of
      ``DEFAULT_CHECKPOINT_NAMES`` present, else the only ``*.pt`` there;
    * a bare file name that is not a file in the working directory (``pidimt_small_synth_stage2.pt``): that
      shipped checkpoint;
    * anything else: the path itself (``~`` expanded; a relative path not found here is looked up in the
      directory a hydra run started in); a missing file is reported by the loader.

    :raises FileNotFoundError: naming the folders searched and what they hold.
    """
    dirs = shipped_checkpoint_dirs()
    return _given_checkpoint(path, dirs) if path else _default_checkpoint(dirs)
