"""Benchmarks, printed as JSON lines (``pidimt bench ...``).

``pidimt bench model --preset NAME --steps N [--threads T] [--repeats R] [--warmup W] [--seed S] [--order K]
[--no-phnn] [--collision] [--smoothing] [--agents N]``
    Times one planning call, :func:`nuplan_pidimt.inference.sample_plans` on a batch of 1 (scene encoder +
    DPM-Solver++ with ``N`` steps (+1 denoise-to-zero call) + PHNN guidance when the preset enables it), on
    :func:`nuplan_pidimt.schema.random_batch` inputs of the schema's shapes, model in eval mode with random
    initial weights. Warm-up calls are excluded. Prints one line::

        {"preset", "params", "steps", "threads", "median_ms", "p90_ms", "cpu_median_ms", "repeats", "phnn",
         "collision", "smoothing", "agents", "order", "torch"}

    ``--agents N`` makes the scene a crowd: ``N`` neighbour agents (the preset's ``num_neighbors`` replaced by
    ``N``), every one of them valid, scattered around the ego as :func:`~nuplan_pidimt.schema.random_batch`
    places them (tens of metres); ``agents`` in the line is the number of valid neighbours. Compare
    ``--collision --agents 30`` with ``--collision --agents 300`` in the same process to see how the collision
    constraint scales with crowds.

    ``median_ms`` / ``p90_ms`` are wall-clock; ``cpu_median_ms`` is the process CPU time of a call summed over
    threads (less sensitive to other processes competing for the cores, but not immune).

``pidimt bench scan [--preset NAME] [--batch B] [--threads T] [--repeats R]``
    Times the Mamba selective-scan back-ends of :mod:`nuplan_pidimt.model.mamba` (forward, and forward +
    backward) at the decoder's shapes (L = decoded agents, D = expand * d_model, N = d_state), one JSON line per
    back-end and mode, with the largest deviation from the sequential reference.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from typing import Callable, Dict, List, Optional

import torch

from nuplan_pidimt.config import PRESETS, get_preset


def _timeit(fn: Callable[[], object], repeats: int, warmup: int) -> Dict[str, float]:
    """Wall-clock median / p90 and the median process CPU time (all threads) per call, in ms."""
    for _ in range(warmup):
        fn()
    times: List[float] = []
    cpu: List[float] = []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
        cpu.append((time.process_time() - c0) * 1000.0)
    times.sort()
    p90 = times[min(len(times) - 1, int(round(0.9 * (len(times) - 1))))]
    return {"median_ms": round(statistics.median(times), 3), "p90_ms": round(p90, 3),
            "cpu_median_ms": round(statistics.median(cpu), 3)}


def _set_threads(threads: Optional[int]) -> int:
    if threads is not None:
        if threads < 1:
            raise ValueError(f"--threads must be >= 1, got {threads}")
        torch.set_num_threads(threads)
    return torch.get_num_threads()


def bench_model(preset: str, steps: int, threads: Optional[int] = None, repeats: int = 20, warmup: int = 3,
                seed: int = 0, order: Optional[int] = None, use_phnn: Optional[bool] = None,
                collision: bool = False, smoothing: bool = False, agents: Optional[int] = None) -> Dict[str, object]:
    """One planning call's latency; see the module docstring. ``collision``: with the collision constraint
    (``CollisionGuidanceConfig`` defaults, as ``planner=pidimt`` runs it) on the random scene; ``smoothing``: with
    the speed smoothing (``SpeedSmoothingConfig`` defaults); ``agents``: a crowd of that many valid neighbours."""
    import dataclasses

    from nuplan_pidimt.config import CollisionGuidanceConfig, SpeedSmoothingConfig
    from nuplan_pidimt.inference import sample_plans
    from nuplan_pidimt.model.pidimt import PiDiMT
    from nuplan_pidimt.physics.collision import CollisionGuidance
    from nuplan_pidimt.physics.speed_profile import SpeedSmoother
    from nuplan_pidimt.schema import random_batch

    if steps < 1 or repeats < 1 or warmup < 0:
        raise ValueError(f"need steps >= 1, repeats >= 1, warmup >= 0; got {steps}, {repeats}, {warmup}")
    if agents is not None and agents < 1:
        raise ValueError(f"--agents must be >= 1, got {agents}")
    n_threads = _set_threads(threads)
    torch.manual_seed(seed)
    cfg = get_preset(preset)
    if agents is not None:
        f = cfg.features
        cfg = dataclasses.replace(cfg, features=dataclasses.replace(
            f, num_neighbors=agents, num_predicted_neighbors=min(f.num_predicted_neighbors, agents),
            max_vulnerable_agents=min(f.max_vulnerable_agents, agents)))
    model = PiDiMT(cfg).eval()
    batch = random_batch(cfg.features, batch_size=1, generator=torch.Generator().manual_seed(seed),
                         with_targets=False)
    if agents is not None:  # the crowd: every agent slot valid over the whole history (ego at the origin)
        crowd = random_batch(cfg.features, batch_size=1, generator=torch.Generator().manual_seed(seed + 2),
                             with_targets=False, fill=1.0)
        batch["agents_past"], batch["agents_past_mask"] = crowd["agents_past"], crowd["agents_past_mask"]
    gen = torch.Generator().manual_seed(seed + 1)
    guard = CollisionGuidance(CollisionGuidanceConfig(enabled=True), cfg.features) if collision else None
    smoother = SpeedSmoother(SpeedSmoothingConfig(enabled=True), cfg.features) if smoothing else None

    def call() -> object:
        return sample_plans(model, batch, steps=steps, generator=gen, order=order, use_phnn=use_phnn,
                            collision=guard, smoother=smoother)

    with torch.no_grad():
        timing = _timeit(call, repeats, warmup)
    return {"preset": preset, "params": sum(p.numel() for p in model.parameters()), "steps": steps,
            "threads": n_threads, **timing, "repeats": repeats,
            "phnn": model.phnn is not None and use_phnn is not False, "collision": collision,
            "smoothing": smoothing,
            "agents": int(batch["agents_past_mask"][0, 1:, -1].sum()),
            "order": cfg.sampler.order if order is None else order, "torch": torch.__version__}


def bench_scan(preset: str = "base", batch: int = 1, threads: Optional[int] = None, repeats: int = 50,
               warmup: int = 5, seed: int = 0) -> List[Dict[str, object]]:
    """Selective-scan back-ends at the decoder's shapes; see the module docstring."""
    from nuplan_pidimt.model import mamba as mamba_mod

    n_threads = _set_threads(threads)
    cfg = get_preset(preset)
    d_inner = cfg.mamba.expand * cfg.d_model
    seq_len = cfg.features.num_decoded_agents
    d_state = cfg.mamba.d_state
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(batch, d_inner, seq_len, generator=g)
    delta = torch.randn(batch, d_inner, seq_len, generator=g)
    a = -torch.rand(d_inner, d_state, generator=g) - 0.5
    b_in = torch.randn(batch, d_state, seq_len, generator=g)
    c_in = torch.randn(batch, d_state, seq_len, generator=g)
    d_skip = torch.randn(d_inner, generator=g)
    z = torch.randn(batch, d_inner, seq_len, generator=g)
    bias = torch.randn(d_inner, generator=g)
    backends = [bk for bk in ("sequential", "parallel") if bk in getattr(mamba_mod, "SCAN_BACKENDS", ())]
    if torch.cuda.is_available() and mamba_mod.cuda_scan_available():
        backends.append("cuda")

    def run(backend: str, requires_grad: bool) -> torch.Tensor:
        dev = "cuda" if backend == "cuda" else "cpu"
        args = [x.to(dev).requires_grad_(requires_grad) for x in (u, delta, a, b_in, c_in, d_skip, z, bias)]
        out = mamba_mod.selective_scan(args[0], args[1], args[2], args[3], args[4], args[5], z=args[6],
                                       delta_bias=args[7], delta_softplus=True, backend=backend)
        if requires_grad:
            out.sum().backward()
        if dev == "cuda":
            torch.cuda.synchronize()
        return out

    with torch.no_grad():
        reference = run("sequential", False)
    lines: List[Dict[str, object]] = []
    for backend in backends:
        with torch.no_grad():
            dev = float((run(backend, False).cpu() - reference).abs().max())
        for mode, grad in (("forward", False), ("forward_backward", True)):
            if grad:
                timing = _timeit(lambda: run(backend, True), repeats, warmup)
            else:
                with torch.no_grad():
                    timing = _timeit(lambda: run(backend, False), repeats, warmup)
            lines.append({"bench": "scan", "backend": backend, "mode": mode, "batch": batch, "d_inner": d_inner,
                          "seq_len": seq_len, "d_state": d_state, "threads": n_threads, **timing,
                          "max_abs_diff_vs_sequential": dev})
    return lines


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pidimt bench", description="Pi-DiMT benchmarks (JSON lines)")
    sub = parser.add_subparsers(dest="what", required=True)
    m = sub.add_parser("model", help="latency of one planning call (batch 1, encoder + sampler + PHNN)")
    m.add_argument("--preset", default="base", choices=sorted(PRESETS))
    m.add_argument("--steps", type=int, default=10)
    m.add_argument("--threads", type=int, default=None)
    m.add_argument("--repeats", type=int, default=20)
    m.add_argument("--warmup", type=int, default=3)
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--order", type=int, default=None, choices=(1, 2, 3), help="DPM-Solver++ order (default: preset)")
    m.add_argument("--no-phnn", action="store_true", help="skip PHNN guidance (to measure its cost)")
    m.add_argument("--collision", action="store_true",
                   help="with the collision constraint (CollisionGuidanceConfig defaults, as planner=pidimt)")
    m.add_argument("--smoothing", action="store_true",
                   help="with the speed smoothing (SpeedSmoothingConfig defaults, as planner=pidimt)")
    m.add_argument("--agents", type=int, default=None,
                   help="a crowd of this many valid neighbour agents (default: the preset's scene, 70%% valid)")
    s = sub.add_parser("scan", help="speed of the Mamba selective-scan back-ends")
    s.add_argument("--preset", default="base", choices=sorted(PRESETS))
    s.add_argument("--batch", type=int, default=1)
    s.add_argument("--threads", type=int, default=None)
    s.add_argument("--repeats", type=int, default=50)
    s.add_argument("--warmup", type=int, default=5)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if args.what == "model":
            print(json.dumps(bench_model(args.preset, args.steps, args.threads, args.repeats, args.warmup,
                                         args.seed, args.order, False if args.no_phnn else None,
                                         args.collision, args.smoothing, args.agents)), flush=True)
        else:
            for line in bench_scan(args.preset, args.batch, args.threads, args.repeats, args.warmup):
                print(json.dumps(line), flush=True)
    except ValueError as exc:
        print(f"pidimt bench: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
