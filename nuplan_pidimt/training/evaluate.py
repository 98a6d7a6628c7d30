"""Open-loop evaluation of a checkpoint on a feature cache: ``python -m nuplan_pidimt.training.evaluate``.

Prints (JSON) the diffusion loss, the ego ADE / FDE [m] and the mean ego error at fixed horizons
(``err_m_<predictor>_<t>s``: 0.1 s, the first future frame, then 1, 3 and 5 s) of plans sampled with
:func:`~nuplan_pidimt.inference.sample_plans` over the whole cache, with PHNN guidance as configured in the
checkpoint (what the planner does by default) and without it (the raw diffusion plans), plus two reference
predictors that need no model: constant velocity (ego vx held) and standing still.

    python -m nuplan_pidimt.training.evaluate --checkpoint checkpoints/pidimt_small_synth.pt --cache cache/val
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Dict, List, Optional

import torch

from nuplan_pidimt.schema import EgoChannel


HORIZONS_S = (0.1, 1.0, 3.0, 5.0)  # [s] horizons of the per-horizon ego errors


def evaluate(checkpoint: str, cache_dir: str, batch_size: int = 32, steps: int = 10,
             temperature: Optional[float] = None, use_ema: bool = True, seed: int = 0,
             max_batches: Optional[int] = None) -> Dict[str, Any]:
    from torch.utils.data import DataLoader

    from nuplan_pidimt.checkpoint import build_model, load_checkpoint
    from nuplan_pidimt.diffusion.loss import diffusion_loss
    from nuplan_pidimt.inference import sample_plans
    from nuplan_pidimt.training.shards import ShardDataset
    from nuplan_pidimt.training.trainer import ade_fde, collate

    ckpt = load_checkpoint(checkpoint)
    model = build_model(ckpt, use_ema=use_ema)
    ds = ShardDataset(cache_dir, expect_features=ckpt.model_cfg.features)
    loader = DataLoader(ds, batch_size=batch_size, shuffle=False, collate_fn=collate)
    gen = torch.Generator().manual_seed(seed)
    names = ("guided", "raw", "const_vel", "stand_still")
    sums = {k: torch.zeros(4, dtype=torch.float64) for k in names}
    dt = ckpt.model_cfg.features.future_dt_s
    horizons = [(h, int(round(h / dt)) - 1) for h in HORIZONS_S]  # (horizon [s], its future frame index)
    horizons = [(h, i) for h, i in horizons if i < ckpt.model_cfg.features.future_steps]
    h_idx = [i for _, i in horizons]
    h_sums = {k: torch.zeros(len(h_idx), 2, dtype=torch.float64) for k in names}  # error sum, count
    loss_sum, n = 0.0, 0
    with torch.no_grad():
        for i, batch in enumerate(loader):
            if max_batches is not None and i >= max_batches:
                break
            b = batch["ego_current"].shape[0]
            loss, _ = diffusion_loss(model, batch, 1.0, generator=gen)
            loss_sum, n = loss_sum + float(loss) * b, n + b
            plans = sample_plans(model, batch, steps=steps, temperature=temperature, generator=gen)
            gt, mask = batch["agents_future"][:, 0], batch["agents_future_mask"][:, 0]
            t_s = torch.arange(1, gt.shape[1] + 1, dtype=gt.dtype) * dt  # [T]
            cv = torch.zeros_like(gt)
            cv[..., 0] = batch["ego_current"][:, EgoChannel.VX, None] * t_s
            cv[..., 1] = batch["ego_current"][:, EgoChannel.VY, None] * t_s
            preds = {"guided": plans.ego, "raw": plans.raw_trajectories[:, 0], "const_vel": cv,
                     "stand_still": torch.zeros_like(gt)}
            for k, p in preds.items():
                sums[k] += torch.tensor([float(x) for x in ade_fde(p, gt, mask)], dtype=torch.float64)
                err = (p[:, h_idx, 0:2] - gt[:, h_idx, 0:2]).norm(dim=-1)  # [B, H]
                m = mask[:, h_idx].to(err.dtype)
                h_sums[k] += torch.stack([(err * m).sum(0), m.sum(0)], dim=-1).to(torch.float64)
    out: Dict[str, Any] = {"checkpoint": checkpoint, "cache": cache_dir, "samples": n, "use_ema": use_ema,
                           "steps": steps, "temperature": temperature, "loss": loss_sum / max(n, 1),
                           "phnn_enabled": ckpt.model_cfg.phnn.enabled,
                           "train_steps": ckpt.provenance.get("steps")}
    for k, s in sums.items():
        a_sum, a_n, f_sum, f_n = s.tolist()
        out[f"ade_m_{k}"] = a_sum / max(a_n, 1.0)
        out[f"fde_m_{k}"] = f_sum / max(f_n, 1.0)
        for (h, _), (e_sum, e_n) in zip(horizons, h_sums[k].tolist()):
            out[f"err_m_{k}_{h:g}s"] = e_sum / max(e_n, 1.0)
    return out


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nuplan_pidimt.training.evaluate")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--cache", required=True)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--temperature", type=float, default=None)
    ap.add_argument("--raw-weights", action="store_true", help="evaluate the raw weights instead of the EMA")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    res = evaluate(args.checkpoint, args.cache, args.batch_size, args.steps, args.temperature,
                   use_ema=not args.raw_weights, seed=args.seed)
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
