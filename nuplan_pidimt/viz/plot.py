"""``pidimt plot control RUN_DIR [RUN_DIR ...]``: the ego's control signals of each run (the paper's Fig. 5).

Writes under ``--out`` (default ``RUN_DIR/control`` of the first run):

* ``control_<scenario_type>_<token>.png`` per chosen scenario: longitudinal acceleration, jerk, steering angle and
  yaw rate over time, one line per run, nuPlan's comfort bounds dashed;
* ``control_summary.png``: over all scenarios of each run, the distributions of |lon. jerk|, |steering rate|,
  |yaw rate| and the lon. acceleration, nuPlan's comfort bounds drawn;
* ``control_timeseries.csv`` (every step of every scenario and run: the numbers behind the figures) and
  ``control_summary.csv`` (per run and scenario: extremes, within nuPlan's bounds).

The signals are defined in :mod:`nuplan_pidimt.viz.control`. A run folder holding several planners' logs counts
as one run per planner (``<label>/<planner>``).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

PLOTS = ("control",)


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="pidimt plot control", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR",
                   help="devkit simulation output folders (each holds simulation_log/)")
    p.add_argument("--label", action="append", default=[],
                   help="a name per RUN_DIR, in order (default: the folder names)")
    p.add_argument("--scenario", action="append", default=[], metavar="TOKEN",
                   help="scenario for the time-series figure (repeatable; default: the first --max-figures "
                        "scenarios every run has)")
    p.add_argument("--max-figures", type=int, default=3, help="time-series figures when --scenario is not given")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: the first RUN_DIR/control)")
    p.add_argument("--dpi", type=int, default=100)
    return p.parse_args(list(argv))


def _labels(run_dirs: Sequence[Path], given: Sequence[str]) -> List[str]:
    from nuplan_pidimt.viz.runs import run_label

    if given and len(given) != len(run_dirs):
        raise SystemExit(f"pidimt plot control: {len(given)} --label for {len(run_dirs)} RUN_DIR")
    labels = list(given) or [run_label(d) for d in run_dirs]
    seen: Dict[str, int] = {}
    out = []
    for lab in labels:  # two runs with the same folder name stay apart
        seen[lab] = seen.get(lab, 0) + 1
        out.append(lab if seen[lab] == 1 else f"{lab}#{seen[lab]}")
    return out


def control_main(argv: Sequence[str]) -> int:
    args = _parse(argv)
    os.environ.setdefault("MPLBACKEND", "Agg")
    from nuplan_pidimt.viz.control import load_series, plot_scenario, plot_summary, summary_rows, \
        write_rows_csv, write_timeseries_csv
    from nuplan_pidimt.viz.runs import find_logs

    labels = _labels(args.run_dirs, args.label)
    runs: List[Tuple[str, Dict[str, Path]]] = []  # (run label, {token: log})
    for d, lab in zip(args.run_dirs, labels):
        logs = find_logs(d)
        if not logs:
            print(f"pidimt plot control: no simulation log under {d}", file=sys.stderr)
            return 1
        planners = sorted({e.planner for e in logs})
        for pl in planners:
            name = lab if len(planners) == 1 else f"{lab}/{pl}"
            runs.append((name, {e.token: e.path for e in logs if e.planner == pl}))
    common = sorted(set.intersection(*[set(t) for _, t in runs]))
    if args.scenario:
        missing = [t for t in args.scenario if t not in common]
        if missing:
            print(f"pidimt plot control: scenario(s) {missing} not in every run", file=sys.stderr)
            return 1
        picked = list(args.scenario)
    else:
        picked = common[:args.max_figures]
    series = []
    for name, tokens in runs:
        for _, path in sorted(tokens.items()):  # in token order
            series.append(load_series(path, name))
    out = args.out or (args.run_dirs[0] / "control")
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for token in picked:
        same = [s for s in series if s.token == token]
        path = out / f"control_{same[0].scenario_type}_{token}.png"
        plot_scenario(same, path, args.dpi)
        written.append(path)
    plot_summary(series, out / "control_summary.png", args.dpi)
    write_timeseries_csv(series, out / "control_timeseries.csv")
    write_rows_csv(summary_rows(series), out / "control_summary.csv")
    written += [out / "control_summary.png", out / "control_timeseries.csv", out / "control_summary.csv"]
    for p in written:
        print(f"wrote {p}")
    print(f"pidimt plot control: {len(runs)} run(s), {len(series)} scenario log(s), {len(common)} scenario(s) in "
          f"every run -> {out}")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: pidimt plot control RUN_DIR [RUN_DIR ...] [--label NAME ...] [--scenario TOKEN] [--out DIR]\n\n"
              "plots:\n  control  ego acceleration, jerk, steering angle, yaw rate per run (+ CSV)")
        return 0
    if argv[0] not in PLOTS:
        print(f"pidimt plot: unknown plot {argv[0]!r} (one of {', '.join(PLOTS)})", file=sys.stderr)
        return 2
    return control_main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
