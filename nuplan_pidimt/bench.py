"""Benchmarks, printed as JSON lines (``pidimt bench ...``).

``pidimt bench model --preset NAME --steps N [--threads T] [--repeats R] [--warmup W] [--seed S] [--order K]
[--no-phnn] [--collision] [--smoothing] [--agents N | --in-range N] [--checkpoint CKPT]
[--reference | --compile] [--against PATH]``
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
    constraint scales with crowds. ``--checkpoint CKPT`` times that checkpoint's network with its trained weights
    instead (``--preset`` is then ignored): a random-weight network's plans are all alike (adaLN-Zero outputs 0),
    a trained one's run into the crowd as the planner's do.

    ``--in-range N`` times what the planner does in a crowd instead: its whole planning call on
    :func:`crowd_scene` with ``N`` agents within range, the features built from the raw scene (the nearest
    ``num_neighbors`` kept, as in simulation; the network and the constraint see those) and sampled; ``agents``
    is then the number the features kept.

    ``median_ms`` / ``p90_ms`` are wall-clock; ``cpu_median_ms`` is the process CPU time of a call summed over
    threads (less sensitive to other processes competing for the cores, but not immune). ``path`` is ``fast``
    (the inference fast path the planner runs) or, with ``--reference``, ``reference`` (``sample_plans(...,
    fast=False)``: the same plans, the plain code) or, with ``--compile``, ``compiled`` (the fast path with its
    per-step blocks through ``torch.compile``, :meth:`~nuplan_pidimt.model.pidimt.PiDiMT.compile_inference`; the
    warm-up calls compile, tens of seconds to minutes); ``load`` is the 1-minute load average when the line was
    printed.

    ``--against PATH`` also times Diffusion Planner's network from the checkout at ``PATH`` (its own code, imported
    from there, never copied here; :mod:`nuplan_pidimt.bench_against`): random weights at its training defaults
    (d = 192, 3 + 3 layers, 32 agents, 70 lanes, 25 route lanes, 10 predicted neighbours), the observation
    normalisation and ``Diffusion_Planner.forward`` of its planner's step (encoder + 10-step DPM-Solver++),
    batch 1, random inputs with the same fill of valid slots. The two calls alternate in the same process and
    thread setting; it prints our line, its line (``"system": "diffusion_planner"``) and a
    ``{"ratio_median", "ratio_cpu_median"}`` line (ours / theirs).

``pidimt bench profile --preset NAME [--steps N] [--threads T] [--repeats R] [--collision] [--smoothing]
[--agents N | --in-range N] [--checkpoint CKPT] [--reference] [--no-phnn]``
    Where one planning call's time goes: wall ms per call of each stage (the scene encoder; each DiMT sub-path
    kind summed over blocks and solver steps; the blocks' conditioning; the final layer; the PHNN; the collision
    constraint; the speed smoothing; with ``--in-range`` the features) and ``rest`` (the solver's arithmetic,
    the clamp, normalisation, glue), with
    each stage's share. Stages are timed by hooks around the modules, which add a little time of their own.

``pidimt bench scan [--preset NAME] [--batch B] [--threads T] [--repeats R]``
    Times the Mamba selective-scan back-ends of :mod:`nuplan_pidimt.model.mamba` (forward, and forward +
    backward) at the decoder's shapes (L = decoded agents, D = expand * d_model, N = d_state), one JSON line per
    back-end and mode, with the largest deviation from the sequential reference.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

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


def _load() -> Optional[float]:
    """The 1-minute load average (None where the platform has none)."""
    try:
        return round(os.getloadavg()[0], 2)
    except (AttributeError, OSError):
        return None


def crowd_scene(num_agents: int, seed: int = 0, cfg: Optional[Any] = None) -> Any:
    """A synthetic :class:`~nuplan_pidimt.features.raw.RawScene` for ``--in-range``: the ego at the origin driving
    +x at 8 m/s on the middle of five parallel 200 m lanes (3.5 m apart, all on its route) crossed by five others,
    ``num_agents`` agents within 80 m (vehicles, a fifth of them pedestrians) moving at constant velocity over the
    history, a few static objects. Deterministic for a seed."""
    import numpy as np

    from nuplan_pidimt.config import FeatureConfig
    from nuplan_pidimt.features.raw import EgoTrack, MapLane, ObjectFrame, RawScene

    f = cfg if cfg is not None else FeatureConfig()
    rng = np.random.default_rng(seed)
    times = np.arange(-(f.past_frames - 1), 1) * f.past_dt_s  # [V] ascending, 0 = now
    v_ego = 8.0
    ego = EgoTrack(times, np.stack([v_ego * times, np.zeros_like(times), np.zeros_like(times)], axis=1),
                   np.tile([v_ego, 0.0], (times.size, 1)), np.zeros((times.size, 2)), np.zeros(times.size),
                   np.zeros(times.size))
    lanes = []
    xs = np.linspace(-50.0, 150.0, 41)
    for i, y in enumerate(np.arange(-2, 3) * 3.5):
        centre = np.stack([xs, np.full_like(xs, y)], axis=1)
        lanes.append(MapLane(f"along{i}", "rb_along", centre, centre + [0.0, 1.75], centre - [0.0, 1.75], 13.9))
    for i, x in enumerate(np.linspace(-20.0, 100.0, 5)):
        centre = np.stack([np.full_like(xs, x), xs - 50.0], axis=1)
        lanes.append(MapLane(f"cross{i}", f"rb_cross{i}", centre, centre - [1.75, 0.0], centre + [1.75, 0.0], 11.1))
    n = int(num_agents)
    xy = rng.uniform(-80.0, 80.0, (n, 2))
    xy[np.hypot(xy[:, 0], xy[:, 1]) < 6.0] += 10.0  # none on the ego
    heading = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2], n) + rng.normal(0.0, 0.1, n)
    speed = rng.uniform(0.0, 10.0, n)
    kinds = np.where(rng.random(n) < 0.2, 1, 0)
    sizes = np.where(kinds[:, None] == 1, [[0.7, 0.7]], [[2.0, 4.8]])
    vel = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    tokens = [f"agent{i}" for i in range(n)]
    frames = [ObjectFrame(float(t), tokens, kinds, np.concatenate([xy + t * vel, heading[:, None]], axis=1), vel, sizes)
              for t in times]
    static_xy = rng.uniform(-40.0, 60.0, (8, 2))
    static = ObjectFrame(0.0, [f"static{i}" for i in range(8)], np.full(8, 2), np.concatenate(
        [static_xy, np.zeros((8, 1))], axis=1), np.zeros((8, 2)), np.full((8, 2), 0.5))
    return RawScene(ego=ego, agent_frames=frames, static_objects=static, lanes=lanes,
                    route_roadblock_ids=("rb_along",))


def _bench_network(preset: str, checkpoint: Optional[str], agents: Optional[int]) -> Any:
    """The network timed (in eval mode): ``preset`` with random initial weights (drawn from torch's global
    generator), or the ``checkpoint``'s network and weights; with ``agents``, its feature layout holds that many
    neighbours."""
    import dataclasses

    from nuplan_pidimt.model.pidimt import PiDiMT

    trained = None
    if checkpoint is not None:
        from nuplan_pidimt.checkpoint import build_model, load_checkpoint

        trained = build_model(load_checkpoint(checkpoint))
    cfg = get_preset(preset) if trained is None else trained.cfg
    if agents is not None:
        f = cfg.features
        cfg = dataclasses.replace(cfg, features=dataclasses.replace(
            f, num_neighbors=agents, num_predicted_neighbors=min(f.num_predicted_neighbors, agents),
            max_vulnerable_agents=min(f.max_vulnerable_agents, agents)))
    model = PiDiMT(cfg).eval()
    if trained is not None:  # no weight depends on the neighbour count
        model.load_state_dict(trained.state_dict())
        model.set_normalization(trained.normalization_stats())
    return model


def _bench_batch(features: Any, seed: int, agents: Optional[int]) -> Dict[str, Any]:
    """The random scene batch (one sample) of :func:`_planning_call`; with ``agents``, a crowd: every agent slot
    valid over the whole history (ego at the origin)."""
    from nuplan_pidimt.schema import random_batch

    batch = random_batch(features, batch_size=1, generator=torch.Generator().manual_seed(seed), with_targets=False)
    if agents is not None:  # the crowd: every agent slot valid over the whole history (ego at the origin)
        crowd = random_batch(features, batch_size=1, generator=torch.Generator().manual_seed(seed + 2),
                             with_targets=False, fill=1.0)
        batch["agents_past"], batch["agents_past_mask"] = crowd["agents_past"], crowd["agents_past_mask"]
    return batch


def _planning_call(preset: str, steps: int, seed: int = 0, order: Optional[int] = None,
                   use_phnn: Optional[bool] = None, collision: bool = False, smoothing: bool = False,
                   agents: Optional[int] = None, fast: bool = True, checkpoint: Optional[str] = None,
                   in_range: Optional[int] = None, compile_steps: bool = False
                   ) -> Tuple[Callable[[], object], Any, Dict[str, Any]]:
    """(one planning call as a function, the model, the scene batch) for :func:`bench_model` / :func:`bench_profile`;
    with ``checkpoint`` its network and weights (and feature layout, ``agents`` replacing its neighbour count)
    instead of ``preset`` with random initial weights; with ``in_range`` the planner's whole call on
    :func:`crowd_scene`: features built (the nearest ``num_neighbors`` kept), then sampled."""
    from nuplan_pidimt.config import CollisionGuidanceConfig, SpeedSmoothingConfig
    from nuplan_pidimt.inference import sample_plans
    from nuplan_pidimt.postprocess.collision import CollisionGuidance
    from nuplan_pidimt.postprocess.pipeline import PostProcessing
    from nuplan_pidimt.postprocess.speed_profile import SpeedSmoother

    if steps < 1:
        raise ValueError(f"need steps >= 1, got {steps}")
    if agents is not None and agents < 1:
        raise ValueError(f"--agents must be >= 1, got {agents}")
    if in_range is not None and (in_range < 1 or agents is not None):
        raise ValueError(f"--in-range must be >= 1 and excludes --agents, got {in_range}")
    torch.manual_seed(seed)
    model = _bench_network(preset, checkpoint, agents)
    cfg = model.cfg
    if compile_steps:
        if not fast:
            raise ValueError("--compile compiles the fast path's steps; it excludes --reference")
        model.compile_inference()
    batch = _bench_batch(cfg.features, seed, agents)
    gen = torch.Generator().manual_seed(seed + 1)
    guard = CollisionGuidance(CollisionGuidanceConfig(enabled=True), cfg.features) if collision else None
    smoother = SpeedSmoother(SpeedSmoothingConfig(enabled=True), cfg.features) if smoothing else None
    post = PostProcessing(collision=guard, smoother=smoother)

    def call() -> object:
        with torch.no_grad():
            return sample_plans(model, batch, steps=steps, generator=gen, order=order, use_phnn=use_phnn, post=post,
                                fast=fast)

    if in_range is None:
        return call, model, batch
    from nuplan_pidimt.features import builder

    raw = crowd_scene(in_range, seed, cfg.features)

    def planner_call() -> object:  # as the planner's step: features from the raw scene, then the sampler
        features = builder.build_features(raw, cfg.features, builder.scene_frame(raw, cfg.features))
        with torch.no_grad():
            return sample_plans(model, builder.collate([features]), steps=steps, generator=gen, order=order,
                                use_phnn=use_phnn, post=post, fast=fast)

    return planner_call, model, builder.collate([builder.build_features(raw, cfg.features,
                                                                        builder.scene_frame(raw, cfg.features))])


def bench_model(preset: str, steps: int, threads: Optional[int] = None, repeats: int = 20, warmup: int = 3,
                seed: int = 0, order: Optional[int] = None, use_phnn: Optional[bool] = None,
                collision: bool = False, smoothing: bool = False, agents: Optional[int] = None,
                fast: bool = True, against: Optional[str] = None, checkpoint: Optional[str] = None,
                in_range: Optional[int] = None, compile_steps: bool = False,
                compare_in_range: Optional[int] = None) -> List[Dict[str, object]]:
    """One planning call's latency; see the module docstring. ``collision``: with the collision constraint
    (``CollisionGuidanceConfig`` defaults, as ``planner=pidimt`` runs it) on the random scene; ``smoothing``: with
    the speed smoothing (``SpeedSmoothingConfig`` defaults); ``agents``: a crowd of that many valid neighbours;
    ``fast=False``: the reference path; ``against``: a Diffusion Planner checkout timed alternately with ours;
    ``checkpoint``: time that network (its trained weights, so realistic plans for the constraint) instead;
    ``compare_in_range``: with ``in_range``, the same call on a crowd of that many agents in range, timed
    alternately with it (the crowd ratio of the planning call, both calls seeing the same machine state).

    :returns: our line, and with ``against`` Diffusion Planner's line and the ratio line; with
        ``compare_in_range`` the line of the second crowd and the ratio line (second / first).
    """
    if repeats < 1 or warmup < 0:
        raise ValueError(f"need repeats >= 1, warmup >= 0; got {repeats}, {warmup}")
    n_threads = _set_threads(threads)
    if compile_steps and warmup < 1:
        raise ValueError("--compile needs --warmup >= 1 (the first call compiles)")
    if compare_in_range is not None and (in_range is None or against is not None):
        raise ValueError("--compare-in-range needs --in-range and excludes --against")
    call, model, batch = _planning_call(preset, steps, seed, order, use_phnn, collision, smoothing, agents, fast,
                                        checkpoint, in_range, compile_steps)
    other = None
    if compare_in_range is not None:
        other, _, other_batch = _planning_call(preset, steps, seed, order, use_phnn, collision, smoothing, agents,
                                               fast, checkpoint, compare_in_range, compile_steps)
    if against is not None:
        from nuplan_pidimt.bench_against import diffusion_planner_call

        other, other_info = diffusion_planner_call(against, steps=steps, seed=seed)
    if other is None:
        timing = _timeit(call, repeats, warmup)
    else:
        timing, other_timing = _timeit_pair(call, other, repeats, warmup)
    cfg = model.cfg
    ours = {"preset": preset if checkpoint is None else Path(checkpoint).name,
            "params": sum(p.numel() for p in model.parameters()), "steps": steps,
            "threads": n_threads, **timing, "repeats": repeats,
            "phnn": model.phnn is not None and use_phnn is not False, "collision": collision,
            "smoothing": smoothing,
            "agents": int(batch["agents_past_mask"][0, 1:, -1].sum()), "in_range": in_range,
            "order": cfg.sampler.order if order is None else order,
            "path": ("compiled" if compile_steps else "fast") if fast else "reference",
            "torch": torch.__version__, "load": _load()}
    if other is None:
        return [ours]
    if compare_in_range is not None:
        crowd = {**ours, **other_timing, "agents": int(other_batch["agents_past_mask"][0, 1:, -1].sum()),
                 "in_range": compare_in_range, "load": _load()}
        ratio = {"crowd_ratio_median": round(other_timing["median_ms"] / timing["median_ms"], 3),
                 "crowd_ratio_cpu_median": round(other_timing["cpu_median_ms"] / timing["cpu_median_ms"], 3),
                 "in_range": [in_range, compare_in_range]}
        return [ours, crowd, ratio]
    theirs = {"system": "diffusion_planner", **other_info, "steps": steps, "threads": n_threads, **other_timing,
              "repeats": repeats, "torch": torch.__version__, "load": _load()}
    ratio = {"ratio_median": round(timing["median_ms"] / other_timing["median_ms"], 3),
             "ratio_cpu_median": round(timing["cpu_median_ms"] / other_timing["cpu_median_ms"], 3)}
    return [{"system": "pidimt", **ours}, theirs, ratio]


def _timeit_pair(a: Callable[[], object], b: Callable[[], object], repeats: int, warmup: int
                 ) -> Tuple[Dict[str, float], Dict[str, float]]:
    """:func:`_timeit` of two calls alternating (a, b, a, b, ...), so that both see the same machine state."""
    for _ in range(warmup):
        a()
        b()
    samples: Dict[int, Tuple[List[float], List[float]]] = {0: ([], []), 1: ([], [])}
    for _ in range(repeats):
        for i, fn in enumerate((a, b)):
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            samples[i][0].append((time.perf_counter() - t0) * 1000.0)
            samples[i][1].append((time.process_time() - c0) * 1000.0)
    return _summary(*samples[0]), _summary(*samples[1])


def _summary(times: List[float], cpu: List[float]) -> Dict[str, float]:
    times = sorted(times)
    p90 = times[min(len(times) - 1, int(round(0.9 * (len(times) - 1))))]
    return {"median_ms": round(statistics.median(times), 3), "p90_ms": round(p90, 3),
            "cpu_median_ms": round(statistics.median(cpu), 3)}


class _StageTimer:
    """Wall time [s] per stage label of the methods and functions it wraps (``acc``); only the outermost timed
    call counts, so stages do not overlap. :meth:`restore` puts the originals back."""

    def __init__(self) -> None:
        self.acc: Dict[str, float] = {}
        self.timed: List[Tuple[Any, str, Any]] = []  # (object, attribute, original) to restore
        self.depth = 0

    def timer(self, label: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed_fn(*args: Any, **kwargs: Any) -> Any:
            self.depth += 1
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.depth -= 1
                if self.depth == 0:
                    self.acc[label] = self.acc.get(label, 0.0) + time.perf_counter() - t0
        return timed_fn

    def wrap(self, obj: Any, name: str, label: str) -> None:
        """Time attribute ``name`` of ``obj`` (an instance or a module) as ``label``."""
        original = obj.__dict__.get(name)
        self.timed.append((obj, name, original))
        setattr(obj, name, self.timer(label, getattr(obj, name)))

    def wrap_class(self, cls: type, name: str, label: str) -> None:
        """Time method ``name`` of every instance of ``cls`` as ``label``."""
        self.timed.append((cls, name, cls.__dict__[name]))
        setattr(cls, name, self.timer(label, cls.__dict__[name]))

    def restore(self) -> None:
        for obj, name, original in reversed(self.timed):
            if original is None:
                delattr(obj, name)
            else:
                setattr(obj, name, original)


def _time_stages(timer: _StageTimer, model: Any) -> None:
    """Wrap the stages of one planning call: encoder, conditioning, each block path, final layer, PHNN, features,
    collision constraint and speed smoothing."""
    timer.wrap(model, "encode", "encoder")
    for block in model.blocks:
        timer.wrap(block, "modulation", "conditioning")
        for kind, path in zip(block.kinds, block.paths):
            timer.wrap(path, "forward", kind)
            if hasattr(path, "forward_inference"):
                timer.wrap(path, "forward_inference", kind)
    timer.wrap(model, "prepare_steps", "conditioning")
    timer.wrap(model.final, "forward_modulated", "final_layer")
    if model.phnn is not None:
        timer.wrap(model.phnn, "forward", "phnn")
    from nuplan_pidimt.features import builder
    from nuplan_pidimt.postprocess import collision as collision_mod
    from nuplan_pidimt.postprocess import speed_profile

    for name in ("build_features", "scene_frame"):  # --in-range: the features of the raw scene
        timer.wrap(builder, name, "features")
    # per class: the constraint's variant() makes new instances
    timer.wrap_class(collision_mod.CollisionGuidance, "apply", "collision")
    timer.wrap_class(speed_profile.SpeedSmoother, "apply", "smoothing")


def bench_profile(preset: str, steps: int = 10, threads: Optional[int] = None, repeats: int = 10, warmup: int = 2,
                  seed: int = 0, use_phnn: Optional[bool] = None, collision: bool = False, smoothing: bool = False,
                  agents: Optional[int] = None, fast: bool = True, checkpoint: Optional[str] = None,
                  in_range: Optional[int] = None) -> Dict[str, object]:
    """Per-stage wall time of one planning call; see the module docstring."""
    if repeats < 1 or warmup < 0:
        raise ValueError(f"need repeats >= 1, warmup >= 0; got {repeats}, {warmup}")
    n_threads = _set_threads(threads)
    call, model, batch = _planning_call(preset, steps, seed, None, use_phnn, collision, smoothing, agents, fast,
                                        checkpoint, in_range)
    timer = _StageTimer()
    _time_stages(timer, model)
    try:
        for _ in range(warmup):
            call()
        timer.acc.clear()
        t0 = time.perf_counter()
        for _ in range(repeats):
            call()
        total = (time.perf_counter() - t0) / repeats * 1000.0
    finally:
        timer.restore()
    stages = {k: round(v / repeats * 1000.0, 2) for k, v in sorted(timer.acc.items(), key=lambda kv: -kv[1])}
    stages["rest"] = round(total - sum(stages.values()), 2)
    return {"preset": preset if checkpoint is None else Path(checkpoint).name, "steps": steps,
            "threads": n_threads, "repeats": repeats, "collision": collision,
            "smoothing": smoothing, "agents": int(batch["agents_past_mask"][0, 1:, -1].sum()), "in_range": in_range,
            "path": "fast" if fast else "reference", "total_ms": round(total, 2), "stages_ms": stages,
            "share": {k: round(v / total, 3) for k, v in stages.items()}, "torch": torch.__version__,
            "load": _load()}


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
                timing = _timeit(functools.partial(run, backend, True), repeats, warmup)
            else:
                with torch.no_grad():
                    timing = _timeit(functools.partial(run, backend, False), repeats, warmup)
            lines.append({"bench": "scan", "backend": backend, "mode": mode, "batch": batch, "d_inner": d_inner,
                          "seq_len": seq_len, "d_state": d_state, "threads": n_threads, **timing,
                          "max_abs_diff_vs_sequential": dev})
    return lines


def _call_options(p: argparse.ArgumentParser, repeats: int, warmup: int) -> None:
    """The options of one planning call shared by ``bench model`` and ``bench profile``."""
    p.add_argument("--preset", default="base", choices=sorted(PRESETS))
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--repeats", type=int, default=repeats)
    p.add_argument("--warmup", type=int, default=warmup)
    p.add_argument("--no-phnn", action="store_true", help="skip PHNN guidance (to measure its cost)")
    p.add_argument("--collision", action="store_true",
                   help="with the collision constraint (CollisionGuidanceConfig defaults, as planner=pidimt)")
    p.add_argument("--smoothing", action="store_true",
                   help="with the speed smoothing (SpeedSmoothingConfig defaults, as planner=pidimt)")
    p.add_argument("--agents", type=int, default=None,
                   help="a crowd of this many valid neighbour agents (default: the preset's scene, 70%% valid)")
    p.add_argument("--in-range", type=int, default=None,
                   help="the planner's whole call (features + sampling) on a synthetic scene with this many agents "
                        "in range, of which the features keep the nearest num_neighbors")
    p.add_argument("--checkpoint", default=None,
                   help="time this checkpoint's network and weights (realistic plans) instead of --preset")
    p.add_argument("--reference", action="store_true",
                   help="the reference path (sample_plans fast=False; the same plans) instead of the fast path")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pidimt bench", description="Pi-DiMT benchmarks (JSON lines)")
    sub = parser.add_subparsers(dest="what", required=True)
    m = sub.add_parser("model", help="latency of one planning call (batch 1, encoder + sampler + PHNN)")
    _call_options(m, repeats=20, warmup=3)
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--order", type=int, default=None, choices=(1, 2, 3), help="DPM-Solver++ order (default: preset)")
    m.add_argument("--compile", action="store_true",
                   help="the fast path's steps through torch.compile (PiDiMT.compile_inference; warm-up compiles)")
    m.add_argument("--compare-in-range", metavar="N", type=int, default=None,
                   help="with --in-range: also time the call with N agents in range, alternating, and print the "
                        "crowd ratio (N's time / --in-range's)")
    m.add_argument("--against", metavar="PATH", default=None,
                   help="also time Diffusion Planner's network from its checkout at PATH, alternating with ours")
    pr = sub.add_parser("profile", help="where one planning call's time goes, per stage")
    _call_options(pr, repeats=10, warmup=2)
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
            for line in bench_model(args.preset, args.steps, args.threads, args.repeats, args.warmup, args.seed,
                                    args.order, False if args.no_phnn else None, args.collision, args.smoothing,
                                    args.agents, not args.reference, args.against, args.checkpoint,
                                    args.in_range, args.compile, args.compare_in_range):
                print(json.dumps(line), flush=True)
        elif args.what == "profile":
            print(json.dumps(bench_profile(args.preset, args.steps, args.threads, args.repeats, args.warmup,
                                           use_phnn=False if args.no_phnn else None, collision=args.collision,
                                           smoothing=args.smoothing, agents=args.agents,
                                           fast=not args.reference, checkpoint=args.checkpoint,
                                           in_range=args.in_range)), flush=True)
        else:
            for line in bench_scan(args.preset, args.batch, args.threads, args.repeats, args.warmup):
                print(json.dumps(line), flush=True)
    except ValueError as exc:
        print(f"pidimt bench: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
