"""Diffusion Planner's network, timed from a checkout of its repository (``pidimt bench model --against PATH``).

Nothing of Diffusion Planner is copied here: its modules are imported from the checkout at ``PATH`` (the layout
of ZhengYinan-AIR/Diffusion-Planner: ``diffusion_planner/model/diffusion_planner.py``, ``normalization.json``)
and run as its planner runs them in a simulation step: the observation normaliser, then
``Diffusion_Planner.forward`` (encoder, then the decoder's DPM-Solver++ with its default 10 steps), batch 1,
``eval()`` and ``torch.no_grad()``. The network is built at its training script's defaults (``train_predictor.py``:
d = 192, 6 heads, encoder and decoder depth 3, 32 agents over 21 frames, 5 static objects, 70 lanes and 25 route
lanes of 20 points, 10 predicted neighbours, ``x_start`` model) with random weights (its own initialisation), as
ours is in ``pidimt bench model``: the weights do not change the time.

Two libraries it imports for small helpers are stood in for when they are not installed, and the line says so:
``timm`` (``Mlp``: Linear, activation, Linear; ``DropPath``: the identity in eval) and ``mmengine``
(``fileio.get_text``: read a text file). With them installed the real ones are used.
"""
from __future__ import annotations

import importlib
import subprocess
import sys
import types
from pathlib import Path
from typing import Callable, Dict, Tuple

import torch
from torch import nn

# train_predictor.py's defaults (the network of the paper's results)
DP_DEFAULTS: Dict[str, object] = dict(
    future_len=80, time_len=21, agent_state_dim=11, agent_num=32, static_objects_state_dim=10, static_objects_num=5,
    lane_len=20, lane_state_dim=12, lane_num=70, route_len=20, route_state_dim=12, route_num=25,
    encoder_drop_path_rate=0.1, decoder_drop_path_rate=0.1, encoder_depth=3, decoder_depth=3, num_heads=6,
    hidden_dim=192, diffusion_model_type="x_start", predicted_neighbor_num=10, device="cpu", guidance_fn=None)
DP_STEPS = 10  # its decoder calls dpm_sampler with the default diffusion_steps


class _Mlp(nn.Module):
    """Stand-in for ``timm``'s ``Mlp`` (fc1, activation, dropout, fc2, dropout)."""

    def __init__(self, in_features: int, hidden_features: int = None, out_features: int = None,  # type: ignore
                 act_layer: Callable[[], nn.Module] = nn.GELU, drop: float = 0.0, **_: object) -> None:
        super().__init__()
        hidden_features = hidden_features or in_features
        out_features = out_features or in_features
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = act_layer()
        self.drop1 = nn.Dropout(drop)
        self.fc2 = nn.Linear(hidden_features, out_features)
        self.drop2 = nn.Dropout(drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop2(self.fc2(self.drop1(self.act(self.fc1(x)))))


class _DropPath(nn.Module):
    """Stand-in for ``timm``'s ``DropPath`` in eval mode (the identity)."""

    def __init__(self, drop_prob: float = 0.0, *_: object, **__: object) -> None:
        super().__init__()
        self.drop_prob = drop_prob

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x


def _stand_ins() -> Dict[str, str]:
    """Install stand-ins for ``timm`` / ``mmengine`` where they do not import; {library: version or 'stand-in'}."""
    used: Dict[str, str] = {}
    try:
        from timm.layers import DropPath  # noqa: F401
        from timm.models.layers import Mlp  # noqa: F401
        import timm

        used["timm"] = str(getattr(timm, "__version__", "installed"))
    except Exception:  # noqa: BLE001 - missing, or its own imports (torchvision) missing
        for name in [m for m in sys.modules if m == "timm" or m.startswith("timm.")]:
            del sys.modules[name]
        for name in ("timm", "timm.layers", "timm.models", "timm.models.layers"):
            mod = types.ModuleType(name)
            mod.Mlp, mod.DropPath = _Mlp, _DropPath  # type: ignore[attr-defined]
            sys.modules[name] = mod
        used["timm"] = "stand-in"
    try:
        import mmengine  # noqa: F401

        used["mmengine"] = str(getattr(sys.modules["mmengine"], "__version__", "installed"))
    except Exception:  # noqa: BLE001
        mm, fileio = types.ModuleType("mmengine"), types.ModuleType("mmengine.fileio")
        fileio.get_text = lambda path, **_: Path(path).read_text()  # type: ignore[attr-defined]
        mm.fileio = fileio  # type: ignore[attr-defined]
        sys.modules["mmengine"], sys.modules["mmengine.fileio"] = mm, fileio
        used["mmengine"] = "stand-in"
    return used


def _commit(root: Path) -> str:
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def random_inputs(seed: int = 0, fill: float = 0.7) -> Dict[str, torch.Tensor]:
    """A batch-1 scene in Diffusion Planner's input layout (REFERENCE: its inputs table), physical units, with
    ``fill`` of the agent, static-object, lane and route-lane slots valid and the others all zero (its padding)."""
    c = DP_DEFAULTS
    g = torch.Generator().manual_seed(seed)
    inputs = {
        "ego_current_state": torch.randn(1, 10, generator=g),
        "neighbor_agents_past": torch.randn(1, c["agent_num"], c["time_len"], c["agent_state_dim"], generator=g) * 10,
        "static_objects": torch.randn(1, c["static_objects_num"], c["static_objects_state_dim"], generator=g) * 10,
        "lanes": torch.randn(1, c["lane_num"], c["lane_len"], c["lane_state_dim"], generator=g) * 10,
        "lanes_speed_limit": torch.rand(1, c["lane_num"], 1, generator=g) * 15.0,
        "lanes_has_speed_limit": torch.rand(1, c["lane_num"], 1, generator=g) < 0.5,
        "route_lanes": torch.randn(1, c["route_num"], c["route_len"], c["route_state_dim"], generator=g) * 10,
    }
    for key in ("neighbor_agents_past", "static_objects", "lanes", "route_lanes"):
        keep = torch.rand(inputs[key].shape[1], generator=g) < fill
        inputs[key][0, ~keep] = 0.0
    return inputs


def diffusion_planner_call(path: str, steps: int = DP_STEPS, seed: int = 0, fill: float = 0.7
                           ) -> Tuple[Callable[[], object], Dict[str, object]]:
    """(one network call of the planner's step, facts for the benchmark line) from the checkout at ``path``.

    :raises ValueError: not a checkout of that layout, its modules fail to import, or ``steps`` is not 10.
    """
    root = Path(path).expanduser().resolve()
    if not (root / "diffusion_planner" / "model" / "diffusion_planner.py").is_file() or \
            not (root / "normalization.json").is_file():
        raise ValueError(f"--against {path}: not a Diffusion Planner checkout (expected "
                         f"diffusion_planner/model/diffusion_planner.py and normalization.json under it)")
    if steps != DP_STEPS:
        raise ValueError(f"--against: Diffusion Planner's decoder samples with {DP_STEPS} steps (its dpm_sampler "
                         f"default); run with --steps {DP_STEPS}, got {steps}")
    libs = _stand_ins()
    for name in [m for m in sys.modules if m == "diffusion_planner" or m.startswith("diffusion_planner.")]:
        del sys.modules[name]  # a checkout imported before (another PATH) must not answer for this one
    sys.path.insert(0, str(root))
    try:
        planner_mod = importlib.import_module("diffusion_planner.model.diffusion_planner")
        norm_mod = importlib.import_module("diffusion_planner.utils.normalizer")
    except Exception as e:  # noqa: BLE001 - report any import failure of foreign code as a bad --against
        raise ValueError(f"--against {path}: importing its model failed: {type(e).__name__}: {e}") from e
    finally:
        sys.path.remove(str(root))
    cfg = types.SimpleNamespace(**DP_DEFAULTS, normalization_file_path=str(root / "normalization.json"))
    cfg.state_normalizer = norm_mod.StateNormalizer.from_json(cfg)
    cfg.observation_normalizer = norm_mod.ObservationNormalizer.from_json(cfg)
    torch.manual_seed(seed)
    model = planner_mod.Diffusion_Planner(cfg).eval()
    inputs = random_inputs(seed, fill)

    def call() -> object:
        with torch.no_grad():
            return model(cfg.observation_normalizer(dict(inputs)))  # as its planner's compute_planner_trajectory

    info: Dict[str, object] = {"params": sum(p.numel() for p in model.parameters()), "checkout": str(root),
                               "commit": _commit(root), **libs}
    return call, info


__all__ = ["DP_DEFAULTS", "DP_STEPS", "diffusion_planner_call", "random_inputs"]
