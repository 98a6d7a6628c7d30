"""``pidimt render RUN_DIR [--scenario TOKEN ...|--failed] [--out DIR]``: pictures of simulated scenarios.

Per scenario (any planner's devkit simulation log) it writes, under ``OUT/<planner>/<scenario_type>_<token>/``:

* ``overview.png``: the whole run: map, the driven path against the expert's, the ego and its plan at the chosen
  steps;
* ``step_NNNN.png`` per chosen step: the following view (map, traffic lights, agents, ego, plan; for our planner
  with ``debug_record: true`` also the decoded neighbour predictions and the refinement proposals, chosen marked);
* ``run.gif``: every step (or every ``--gif-every``-th) at 10 Hz;
* ``render.json``: the scenario, the files and the world extent (xmin, xmax, ymin, ymax) of every image.

``--failed`` picks the scenarios whose score (the run's ``aggregator_metric`` parquet) is below ``--threshold``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

DEFAULT_THRESHOLD = 0.5


def chosen_steps(n_frames: int, steps: Optional[Sequence[int]], every_s: float, dt_s: float = 0.1) -> List[int]:
    """Frame indices to draw as PNGs: ``steps`` (clipped, negative = from the end) or every ``every_s`` seconds
    plus the last frame."""
    if n_frames <= 0:
        return []
    if steps:
        idx = [s if s >= 0 else n_frames + s for s in steps]
        return sorted({min(max(i, 0), n_frames - 1) for i in idx})
    stride = max(1, int(round(every_s / dt_s)))
    return sorted(set(range(0, n_frames, stride)) | {n_frames - 1})


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="pidimt render", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=Path, help="a devkit simulation output folder (holds simulation_log/)")
    sel = p.add_mutually_exclusive_group()
    sel.add_argument("--scenario", action="append", default=[], metavar="TOKEN",
                     help="scenario token to render (repeatable; default: every scenario of the run)")
    sel.add_argument("--failed", action="store_true", help="render the scenarios scored below --threshold")
    p.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD,
                   help=f"score below which --failed renders a scenario (default {DEFAULT_THRESHOLD})")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: RUN_DIR/render)")
    p.add_argument("--steps", type=str, default=None,
                   help="comma-separated simulation steps for the PNGs (default: every --every-s s and the last)")
    p.add_argument("--every-s", type=float, default=5.0, help="PNG spacing when --steps is not given [s]")
    p.add_argument("--no-gif", action="store_true", help="PNGs only")
    p.add_argument("--gif-every", type=int, default=1, help="GIF: every n-th step (default 1: all)")
    p.add_argument("--size", type=int, default=640, help="image side [px] (default 640)")
    p.add_argument("--gif-size", type=int, default=480, help="GIF side [px] (default 480)")
    p.add_argument("--radius", type=float, default=40.0, help="half side of the following view [m] (default 40)")
    p.add_argument("--no-expert", action="store_true", help="do not read the expert from the log DB")
    p.add_argument("--limit", type=int, default=None, help="render at most this many scenarios")
    return p.parse_args(list(argv))


def render_log(log_path: Path, out_dir: Path, score: Optional[float] = None, steps: Optional[Sequence[int]] = None,
               every_s: float = 5.0, gif: bool = True, gif_every: int = 1, size_px: int = 640, gif_size_px: int = 480,
               radius_m: float = 40.0, with_expert: bool = True, log: object = None) -> Dict[str, object]:
    """Render one simulation log into ``out_dir``; returns what ``render.json`` holds."""
    from nuplan_pidimt.viz.draw import SceneRenderer, write_gif, write_png
    from nuplan_pidimt.viz.extract import load_log, scenario_run

    run = scenario_run(log if log is not None else load_log(log_path), score=score, with_expert=with_expert)
    out_dir.mkdir(parents=True, exist_ok=True)
    dt = float(run.frames[1].time_s - run.frames[0].time_s) if len(run.frames) > 1 else 0.1
    picks = chosen_steps(len(run.frames), steps, every_s, dt or 0.1)
    images: List[Dict[str, object]] = []
    r = SceneRenderer(run, size_px=size_px, radius_m=radius_m)
    img, ext = r.overview_image(picks)
    write_png(img, str(out_dir / "overview.png"))
    images.append({"file": "overview.png", "kind": "overview", "steps": [run.frames[k].iteration for k in picks],
                   "extent": list(ext), "size": [img.shape[1], img.shape[0]]})
    for k in picks:
        img, ext = r.frame_image(k)
        name = f"step_{run.frames[k].iteration:04d}.png"
        write_png(img, str(out_dir / name))
        images.append({"file": name, "kind": "step", "step": run.frames[k].iteration, "extent": list(ext),
                       "size": [img.shape[1], img.shape[0]]})
    if gif and run.frames:
        g = SceneRenderer(run, size_px=gif_size_px, radius_m=radius_m, legend=False)  # a legend: +60% per frame
        ks = list(range(0, len(run.frames), max(1, gif_every)))
        frames, extents = [], []
        for k in ks:
            img, ext = g.frame_image(k)
            frames.append(img)
            extents.append(list(ext))
        write_gif(frames, str(out_dir / "run.gif"), fps=1.0 / (dt * max(1, gif_every)) if dt > 0 else 10.0)
        images.append({"file": "run.gif", "kind": "gif", "steps": [run.frames[k].iteration for k in ks],
                       "extents": extents, "size": [gif_size_px, gif_size_px]})
    info: Dict[str, object] = {"log": str(log_path), "token": run.token, "scenario_type": run.scenario_type,
                               "log_name": run.log_name, "map": run.map_name, "planner": run.planner_name,
                               "score": run.score, "steps": len(run.frames),
                               "debug_record": any(f.neighbours is not None or f.proposals is not None
                                                   for f in run.frames),
                               "expert": run.expert_path is not None, "images": images}
    (out_dir / "render.json").write_text(json.dumps(info, indent=1))
    return info


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = _parse(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("MPLBACKEND", "Agg")
    from nuplan_pidimt.viz.runs import find_logs, scenario_scores, score_of

    logs = find_logs(args.run_dir)
    if not logs:
        print(f"pidimt render: no simulation log (*.msgpack.xz / *.pkl.xz) under {args.run_dir}", file=sys.stderr)
        return 1
    scores = scenario_scores(args.run_dir)
    if args.scenario:
        wanted = set(args.scenario)
        logs = [e for e in logs if e.token in wanted]
        missing = wanted - {e.token for e in logs}
        if missing:
            print(f"pidimt render: no log for scenario(s) {sorted(missing)} under {args.run_dir}", file=sys.stderr)
            return 1
    elif args.failed:
        if not scores:
            print(f"pidimt render: --failed needs the run's scores ({args.run_dir}/aggregator_metric/*.parquet); "
                  "run the simulation with its metrics", file=sys.stderr)
            return 1
        logs = [e for e in logs if (s := score_of(scores, e.planner, e.token)) is not None and s < args.threshold]
        print(f"{len(logs)} scenario(s) scored below {args.threshold}")
    if args.limit is not None:
        logs = logs[:args.limit]
    steps = [int(s) for s in args.steps.split(",") if s.strip()] if args.steps else None
    out = args.out or (args.run_dir / "render")
    for e in logs:
        t0 = time.perf_counter()
        dest = out / (e.planner or "planner") / f"{e.scenario_type or 'scenario'}_{e.token}"
        info = render_log(e.path, dest, score_of(scores, e.planner, e.token), steps, args.every_s, not args.no_gif,
                          args.gif_every, args.size, args.gif_size, args.radius, not args.no_expert)
        n = len(info["images"])  # type: ignore[arg-type]
        print(f"wrote {dest} ({n} images, {info['steps']} steps, {time.perf_counter() - t0:.1f} s)")
    print(f"pidimt render: {len(logs)} scenario(s) -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
