"""Open-loop probes of a trained network: ``pidimt probe stopped-car|standstill --checkpoint C --cache DIR``.

**stopped-car**: on cached samples where the ego moves (``|vx| >= --min-speed``), one neighbour slot becomes a car
standing in the ego's lane (same lateral position as the ego, heading along the frame's x: along the route's
reference line in the route frame, straight ahead in the ego frame) in every history frame, its rear ``gap`` ahead
of the ego's front; the network plans as ``planner=pidimt`` runs it alone (EMA weights, the checkpoint's solver
steps, temperature 0 unless ``--temperature``; no collision constraint, no smoothing). Per
sample and gap it reports the plan's *overrun*: how far the ego's rear axle gets beyond the point where its front
would touch the car's rear (negative: it ends short of the car), and, for reference, the travel of the plan
without the car. A network that follows the ego's own motion rather than the obstacle plans through the car
(docs/design.md, "A probe of why"). Ego front: its length - ``REAR_OVERHANG_M`` ahead of the rear axle.

The slot taken is the farthest valid neighbour's (the last slot when none is valid), so the nearer traffic
stays.

**standstill**: cached samples as they are, where the ego stands (below ``--max-speed``, 0.3 m/s) behind a logged
lead that stands too (the nearest object in the ego's corridor, :func:`nuplan_pidimt.model.lead.corridor_lead`,
below 0.5 m/s, its near face at most ``--max-gap`` ahead of the rear axle). The logged future may move on
(the queue did); the probe asks what the plan does *now*: its travel in the first 1 s, 2 s and in 8 s, and its
overrun beyond the point where the ego's front meets the lead as it stands. Closed loop, a plan that creeps here
is replanned every 0.1 s and the creep adds up into the car. Where nuplan-devkit is installed it also gives the
speed the devkit's LQR tracker would track (``tracker_reference_mps``: its velocity fit of the plan read at its
1 s look-ahead, ``lqr_tracker.yaml``'s settings): the crawl is that speed, not the plan's endpoint.

``--phnn-steps S`` lets the PHNN refine S future frames (the planner's ``phnn_steps``) instead of the checkpoint's;
``--phnn-rest-steps R`` R frames from rest (``phnn_rest_steps``).

Plain torch, no devkit types; prints one JSON line per sample and a summary line.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import torch
from torch import Tensor

from nuplan_pidimt.schema import AgentChannel, EgoChannel
from nuplan_pidimt.training.obstacle import REAR_OVERHANG_M

LQR_DT_S = 0.1  # [s] nuplan-devkit lqr_tracker.yaml: discretization_time
LQR_HORIZON_STEPS = 10  # tracking_horizon
LQR_JERK_PENALTY = 1e-4  # jerk_penalty
LQR_CURVATURE_RATE_PENALTY = 1e-2  # curvature_rate_penalty
CAR_LENGTH_M = 4.8
CAR_WIDTH_M = 2.0


def place_standing_car(batch: Mapping[str, Tensor], gap_m: float, length_m: float = CAR_LENGTH_M,
                       width_m: float = CAR_WIDTH_M) -> Dict[str, Tensor]:
    """A copy of the batch-1 scene ``batch`` with a car standing ``gap_m`` ahead of the ego's front (module
    docstring). :returns: the new batch; ``touch_x_m`` in it is the ego rear-axle x at which its front meets the
    car's rear ([1])."""
    b = {k: v.clone() for k, v in batch.items()}
    ap, mask = b["agents_past"], b["agents_past_mask"]  # [1, A, V, 11], [1, A, V]
    if ap.shape[0] != 1 or ap.shape[1] < 2:
        raise ValueError(f"place_standing_car needs a batch-1 scene with neighbour slots, got agents_past "
                         f"{tuple(ap.shape)}")
    valid = mask[0, 1:, -1].nonzero()
    slot = int(valid[-1]) + 1 if valid.numel() else ap.shape[1] - 1
    ego = ap[0, 0, -1]
    touch_x = ego[AgentChannel.X] + gap_m
    front_m = ego[AgentChannel.LENGTH] - REAR_OVERHANG_M
    ap[0, slot] = 0.0
    ap[0, slot, :, AgentChannel.X] = touch_x + front_m + 0.5 * length_m
    ap[0, slot, :, AgentChannel.Y] = ego[AgentChannel.Y]
    ap[0, slot, :, AgentChannel.COS] = 1.0
    ap[0, slot, :, AgentChannel.LENGTH] = length_m
    ap[0, slot, :, AgentChannel.WIDTH] = width_m
    ap[0, slot, :, AgentChannel.VEHICLE] = 1.0
    mask[0, slot] = True
    b["touch_x_m"] = touch_x.reshape(1)
    return b


def probe_stopped_car(model: Any, dataset: Any, gaps_m: Sequence[float] = (8.0, 15.0, 25.0), samples: int = 8,
                      min_speed_mps: float = 4.0, stride: int = 3, seed: int = 0,
                      temperature: float = 0.0) -> Dict[str, Any]:
    """Run the stopped-car probe (module docstring) on up to ``samples`` items of ``dataset`` (every ``stride``-th
    one, ego speed at least ``min_speed_mps``). :returns: ``{"samples": [...], "summary": {...}}``."""
    from nuplan_pidimt.inference import sample_plans

    if samples < 1 or stride < 1:
        raise ValueError(f"need samples >= 1 and stride >= 1, got {samples}, {stride}")
    rows: List[Dict[str, Any]] = []
    for i in range(0, len(dataset), stride):
        item = dataset[i]
        scene = {k: v[None] for k, v in item.items() if not k.startswith("agents_future")}
        v0 = float(scene["ego_current"][0, EgoChannel.VX])
        if v0 < min_speed_mps:
            continue
        ego_x = float(scene["agents_past"][0, 0, -1, AgentChannel.X])

        def plan_x(b: Mapping[str, Tensor]) -> Tensor:
            g = torch.Generator().manual_seed(seed)
            scene_only = {k: v for k, v in b.items() if k != "touch_x_m"}
            return sample_plans(model, scene_only, temperature=temperature, generator=g).ego[0, :, 0]

        with torch.no_grad():
            free = plan_x(scene)
            row: Dict[str, Any] = {"sample": i, "speed_mps": round(v0, 2),
                                   "travel_without_car_m": round(float(free[-1]) - ego_x, 2)}
            for gap in gaps_m:
                b = place_standing_car(scene, float(gap))
                x = plan_x(b)
                row[f"overrun_{gap:g}m"] = round(float(x.max() - b["touch_x_m"][0]), 2)
        rows.append(row)
        if len(rows) >= samples:
            break
    if not rows:
        raise ValueError(f"no sample of the cache has an ego at {min_speed_mps} m/s or more (every {stride}-th "
                         f"of {len(dataset)} looked at)")
    summary: Dict[str, Any] = {"samples": len(rows), "min_speed_mps": min_speed_mps, "temperature": temperature}
    for gap in gaps_m:
        over = torch.tensor([r[f"overrun_{gap:g}m"] for r in rows])
        summary[f"short_of_car_{gap:g}m"] = f"{int((over < 0).sum())}/{len(rows)}"
        summary[f"median_overrun_{gap:g}m"] = round(float(over.median()), 2)
    return {"samples": rows, "summary": summary}


def tracker_reference_speed(plan_xyh: Tensor, current_xyh: Tensor, dt_s: float = LQR_DT_S) -> Optional[float]:
    """The speed [m/s] nuplan-devkit's LQR tracker would track for this plan from now: its least-squares velocity
    fit of the poses (jerk penalty ``LQR_JERK_PENALTY``) read at ``LQR_HORIZON_STEPS * dt_s`` ahead, the settings of
    the devkit's ``lqr_tracker.yaml``. None where the devkit is not installed.

    :param plan_xyh: [T, 3] future poses at ``dt_s`` spacing. :param current_xyh: [3] the current pose."""
    try:
        from nuplan.planning.simulation.controller.tracker.tracker_utils import \
            get_velocity_curvature_profiles_with_derivatives_from_poses
    except ImportError:
        return None
    import numpy as np

    poses = torch.cat([current_xyh[None], plan_xyh], 0).double().numpy()
    velocity, _, _, _ = get_velocity_curvature_profiles_with_derivatives_from_poses(
        discretization_time=dt_s, poses=poses, jerk_penalty=LQR_JERK_PENALTY,
        curvature_rate_penalty=LQR_CURVATURE_RATE_PENALTY)
    return float(np.interp(LQR_HORIZON_STEPS * dt_s, dt_s * np.arange(len(velocity)), velocity))


def probe_standstill(model: Any, dataset: Any, samples: int = 16, max_speed_mps: float = 0.3,
                     max_gap_m: float = 15.0, stride: int = 1, seed: int = 0,
                     temperature: float = 0.0) -> Dict[str, Any]:
    """Run the standstill probe (module docstring) on up to ``samples`` items of ``dataset``.

    :returns: ``{"samples": [...], "summary": {...}}``; travel and overrun along the frame's x [m]; the tracker's
        reference speed [m/s] where the devkit is installed."""
    from nuplan_pidimt.inference import sample_plans
    from nuplan_pidimt.model.lead import corridor_lead

    if samples < 1 or stride < 1:
        raise ValueError(f"need samples >= 1 and stride >= 1, got {samples}, {stride}")
    dt_s = model.cfg.features.future_dt_s
    one_s, two_s = int(round(1.0 / dt_s)), int(round(2.0 / dt_s))
    rows: List[Dict[str, Any]] = []
    for i in range(0, len(dataset), stride):
        item = dataset[i]
        scene = {k: v[None] for k, v in item.items() if not k.startswith("agents_future")}
        ego = scene["agents_past"][0, 0, -1]
        v0 = float(torch.hypot(ego[AgentChannel.VX], ego[AgentChannel.VY]))
        lead = corridor_lead(scene)
        gap = float(lead.gap_m[0])
        if v0 >= max_speed_mps or not bool(lead.present[0]) or abs(float(lead.speed_mps[0])) >= 0.5 \
                or gap > max_gap_m:
            continue
        with torch.no_grad():
            plan = sample_plans(model, scene, temperature=temperature,
                                generator=torch.Generator().manual_seed(seed)).ego[0]  # [T, 3]
        x = plan[:, 0]
        ego_x = float(ego[AgentChannel.X])
        touch_x = ego_x + gap - (float(ego[AgentChannel.LENGTH]) - REAR_OVERHANG_M)
        row = {"sample": i, "speed_mps": round(v0, 2), "lead_gap_m": round(gap, 2),
               "travel_1s_m": round(float(x[one_s - 1]) - ego_x, 2),
               "travel_2s_m": round(float(x[two_s - 1]) - ego_x, 2),
               "travel_8s_m": round(float(x[-1]) - ego_x, 2),
               "overrun_m": round(float(x.max()) - touch_x, 2)}
        current = torch.stack([ego[AgentChannel.X], ego[AgentChannel.Y],
                               torch.atan2(ego[AgentChannel.SIN], ego[AgentChannel.COS])])
        reference = tracker_reference_speed(plan, current, dt_s)
        if reference is not None:
            row["tracker_reference_mps"] = round(reference, 3)
        rows.append(row)
        if len(rows) >= samples:
            break
    if not rows:
        raise ValueError(f"no sample of the cache has an ego below {max_speed_mps} m/s behind a standing lead "
                         f"within {max_gap_m} m (every {stride}-th of {len(dataset)} looked at)")
    travel8 = torch.tensor([r["travel_8s_m"] for r in rows])
    summary = {"samples": len(rows), "temperature": temperature,
               "median_travel_1s_m": round(float(torch.tensor([r["travel_1s_m"] for r in rows]).median()), 2),
               "median_travel_2s_m": round(float(torch.tensor([r["travel_2s_m"] for r in rows]).median()), 2),
               "median_travel_8s_m": round(float(travel8.median()), 2),
               "holds_within_0.5m": f"{int((travel8 < 0.5).sum())}/{len(rows)}",
               "reaches_the_lead": f"{sum(r['overrun_m'] >= 0 for r in rows)}/{len(rows)}"}
    if all("tracker_reference_mps" in r for r in rows):
        ref = torch.tensor([r["tracker_reference_mps"] for r in rows])
        summary["median_tracker_reference_mps"] = round(float(ref.median()), 3)
        summary["tracker_reference_above_0.05mps"] = f"{int((ref > 0.05).sum())}/{len(rows)}"
    return {"samples": rows, "summary": summary}


def _probe_parser(sub: Any, name: str, help_: str, samples: int, stride: int) -> argparse.ArgumentParser:
    """A probe's sub-parser with the options every probe has (checkpoint, cache, sampling, threads)."""
    s = sub.add_parser(name, help=help_)
    s.add_argument("--checkpoint", default=None, help="checkpoint file or shipped name (default: the shipped one)")
    s.add_argument("--cache", required=True, help="a feature cache built with the checkpoint's feature config")
    s.add_argument("--samples", type=int, default=samples)
    s.add_argument("--stride", type=int, default=stride, help="look at every n-th cached sample")
    s.add_argument("--temperature", type=float, default=0.0,
                   help="initial-noise std multiplier (default 0, as planner=pidimt samples)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--threads", type=int, default=1)
    s.add_argument("--phnn-steps", type=int, default=None,
                   help="future frames the PHNN refines (the planner's phnn_steps; default: the checkpoint's)")
    s.add_argument("--phnn-rest-steps", type=int, default=None,
                   help="... from rest, below 0.2 m/s (the planner's phnn_rest_steps; default: as --phnn-steps)")
    s.add_argument("--phnn-rest-max-travel", type=float, default=None,
                   help="[m] ... only where the plan stays this near (the planner's phnn_rest_max_travel_m)")
    s.add_argument("--phnn-plan-brake", type=float, default=None, metavar="MAX_TRAVEL_M",
                   help="[m] a plan this near bounds the PHNN by its braking (the planner's "
                        "phnn_plan_brake_max_travel_m)")
    s.add_argument("--phnn-path-radius", type=float, default=None, metavar="RADIUS_M",
                   help="[m] the PHNN's frames on a forward path of this radius (the planner's "
                        "phnn_path_min_turn_radius_m)")
    return s


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pidimt probe", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="probe", required=True)
    s = _probe_parser(sub, "stopped-car", "a car made to stand in the lane: does the plan end short of it?", 8, 3)
    s.add_argument("--gaps", type=float, nargs="+", default=[8.0, 15.0, 25.0], help="[m] ego front to the car")
    s.add_argument("--min-speed", type=float, default=4.0, help="[m/s] egos at least this fast")
    q = _probe_parser(sub, "standstill", "a stopped ego behind a standing lead: does the plan hold or creep?", 16, 1)
    q.add_argument("--max-speed", type=float, default=0.3, help="[m/s] egos slower than this")
    q.add_argument("--max-gap", type=float, default=15.0, help="[m] rear axle to the lead's near face")
    return p


def main(argv: Optional[List[str]] = None) -> int:
    args = _parser().parse_args(argv)
    from nuplan_pidimt.checkpoint import CheckpointError, build_model, load_checkpoint, resolve_checkpoint_path
    from nuplan_pidimt.inference import configure_phnn
    from nuplan_pidimt.training.shards import ShardDataset, ShardError

    torch.set_num_threads(max(1, args.threads))
    try:
        path = resolve_checkpoint_path(args.checkpoint)
        model = build_model(load_checkpoint(path), path=path)
        configure_phnn(model, args.phnn_steps, args.phnn_rest_steps, rest_max_travel_m=args.phnn_rest_max_travel,
                       plan_brake_max_travel_m=args.phnn_plan_brake,
                       path_min_turn_radius_m=args.phnn_path_radius)
        if not Path(args.cache).is_dir():
            raise ValueError(f"--cache {args.cache}: not a directory")
        dataset = ShardDataset(args.cache, expect_features=model.cfg.features)
        if args.probe == "stopped-car":
            out = probe_stopped_car(model, dataset, args.gaps, args.samples, args.min_speed, args.stride, args.seed,
                                    args.temperature)
        else:
            out = probe_standstill(model, dataset, args.samples, args.max_speed, args.max_gap, args.stride,
                                   args.seed, args.temperature)
    except (CheckpointError, ShardError, FileNotFoundError, ValueError) as e:
        print(f"pidimt probe: {e}", file=sys.stderr)
        return 2
    for row in out["samples"]:
        print(json.dumps(row))
    print(json.dumps({"checkpoint": str(path), **out["summary"]}))
    return 0


__all__ = ["place_standing_car", "probe_standstill", "probe_stopped_car", "tracker_reference_speed"]
