"""``pidimt synth``: write synthetic nuPlan-format scenarios (maps + log DBs + scenario filters).

Example::

    pidimt synth --out /data/synth --seed 0 --split-sizes train=56,val=42,test=42
    # a training set on the training world families, another seed; plus the held-out generalisation split:
    pidimt synth --out /data/synth_div --seed 5 --families grid,arterial,curvy,skewed \\
        --split-sizes train=300,val=0,test=0
    pidimt synth --out /data/synth --split-sizes train=56,val=42,test=42,gen=42   # or: --gen-size 42
    # dense traffic (platoons at 1-2 s headway, braking leads, cut-ins, stop-and-go) in half of the logs:
    pidimt synth --out /data/synth_dense --seed 7 --families arterial,junctions,curvy,skewed --dense-traffic 0.5 \\
        --road-works 0.15 --split-sizes train=300,val=0,test=0
    export NUPLAN_DATA_ROOT=/data/synth NUPLAN_MAPS_ROOT=/data/synth/maps NUPLAN_DATA_STORE=local
    python nuplan/planning/script/run_simulation.py +simulation=closed_loop_nonreactive_agents \\
        planner=idm_planner worker=sequential \\
        'hydra.searchpath=[file:///data/synth/config,pkg://nuplan.planning.script.config.common,pkg://nuplan.planning.script.experiments]' \\
        scenario_builder=synth_val scenario_filter=synth_val

OUT is never emptied: ``pidimt synth`` deletes and overwrites only the files it wrote itself, which it lists (with
their sha256) in ``OUT/pidimt-synth-manifest.json``. A rerun into its own earlier output replaces that output (same
seed, same bytes); a folder holding anything else is refused (exit 2) unless ``--force``, and even then no file it
did not write is touched (one in the way of its output is refused). Exit codes: 0 done, 1 the work failed (an
error while writing, or a split that got no scenario), 2 bad arguments or an output folder it may not write into,
130 interrupted (rerun the same command: the partial output is its own and is replaced).
"""
from __future__ import annotations

import argparse
import sys
import time
from typing import Dict, List, Optional, Tuple

from nuplan_pidimt.synth.benchmark import (ALL_SPLITS, DEFAULT_SPLIT_SIZES, GEN_SPLIT, MANIFEST_NAME, OutputDirError,
                                           generate_benchmark, splits_to_write)
from nuplan_pidimt.synth.maps.families import DEFAULT_FAMILIES, FAMILIES, GEN_FAMILIES, check_families


def parse_split_sizes(text: str) -> Dict[str, int]:
    """``'train=56,val=42,test=42'`` -> dict; raises ``ValueError`` naming the bad item."""
    out: Dict[str, int] = {}
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise ValueError(f"--split-sizes item {item!r} is not NAME=COUNT")
        name, count = item.split("=", 1)
        name = name.strip()
        if name not in ALL_SPLITS:
            raise ValueError(f"--split-sizes: unknown split {name!r} (expected {', '.join(ALL_SPLITS)})")
        try:
            value = int(count)
        except ValueError:
            raise ValueError(f"--split-sizes: count of {name!r} must be an integer, got {count!r}") from None
        if value < 0:
            raise ValueError(f"--split-sizes: count of {name!r} must be >= 0, got {value}")
        out[name] = value
    if not out:
        raise ValueError("--split-sizes is empty")
    return out


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pidimt synth", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, help="output folder (NUPLAN_DATA_ROOT; maps in OUT/maps)")
    parser.add_argument("--seed", type=int, default=0, help="benchmark seed (same seed -> same bytes)")
    parser.add_argument("--logs", type=int, default=None,
                        help="simulate exactly N logs per split and keep every tagged scenario "
                             "(instead of filling --split-sizes)")
    parser.add_argument("--split-sizes", default=None,
                        help="scenarios per split, e.g. train=56,val=42,test=42 (the default); a split left out "
                             "or of size 0 is not written; add gen=N for the held-out generalisation split")
    parser.add_argument("--gen-size", type=int, default=None,
                        help="also write the gen split with N scenarios (same as adding gen=N to --split-sizes)")
    families_help = "; ".join(f"{f.name}{' (held out)' if f.held_out else ''}" for f in FAMILIES.values())
    parser.add_argument("--families", default=",".join(DEFAULT_FAMILIES),
                        help="comma-separated world families of the train/val/test towns (location k gets the "
                             f"k-th, cyclically; default {','.join(DEFAULT_FAMILIES)}). Families: {families_help}")
    parser.add_argument("--gen-families", default=",".join(GEN_FAMILIES),
                        help=f"held-out families of the gen towns (default {','.join(GEN_FAMILIES)})")
    parser.add_argument("--dense-traffic", type=float, default=0.0, metavar="FRACTION",
                        help="fraction of the logs simulated with dense traffic: platoons at 1-2 s headway, braking "
                             "leads, cut-ins, stop-and-go (default 0: the logs as always)")
    parser.add_argument("--road-works", type=float, default=0.0, metavar="FRACTION",
                        help="fraction of the logs whose ego meets a lane closed by road works (cones) and has to "
                             "change lanes (default 0)")
    parser.add_argument("--force", action="store_true",
                        help="write although OUT holds files pidimt synth did not write: they are left as they "
                             "are (one where pidimt synth has to write is refused all the same); only its own "
                             f"earlier output (listed in OUT/{MANIFEST_NAME}) is replaced")
    return parser


def _checked_arguments(args: argparse.Namespace) -> Tuple[Optional[Dict[str, int]], Tuple[str, ...], Tuple[str, ...]]:
    """(split sizes or None, families, gen families) of the parsed ``args``.

    :raises ValueError: naming the flag whose value is bad.
    """
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    sizes = parse_split_sizes(args.split_sizes) if args.split_sizes else None
    if args.logs is not None and args.logs < 1:
        raise ValueError(f"--logs must be >= 1, got {args.logs}")
    if args.gen_size is not None:
        if args.gen_size < 0:
            raise ValueError(f"--gen-size must be >= 0, got {args.gen_size}")
        sizes = dict(DEFAULT_SPLIT_SIZES if sizes is None else sizes)
        sizes[GEN_SPLIT] = args.gen_size
    for flag, value in (("--dense-traffic", args.dense_traffic), ("--road-works", args.road_works)):
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{flag} must be a fraction in [0, 1], got {value}")
    families = check_families([f.strip() for f in args.families.split(",") if f.strip()], held_out=False)
    gen_families = check_families([f.strip() for f in args.gen_families.split(",") if f.strip()],
                                  held_out=True)
    try:
        splits_to_write(sizes)
    except ValueError as err:
        raise ValueError(f"--split-sizes: {err}") from None
    return sizes, families, gen_families


def _report(args: argparse.Namespace, results, dt: float) -> int:
    """Print what each split got; exit code 1 when a split got no scenario, else 0."""
    empty = []
    for name, res in results.items():
        counts = res.counts()
        covered = sum(1 for c in counts.values() if c > 0)
        dense = f", {len(res.dense_logs)} with dense traffic" if args.dense_traffic > 0 else ""
        dense += f", {len(res.road_works_logs)} with road works" if args.road_works > 0 else ""
        print(f"{name}: {len(res.scenarios)} scenarios from {len(res.logs)} logs "
              f"({res.logs_simulated} simulated{dense}), {covered}/{len(counts)} types")
        if not res.scenarios:
            empty.append(name)
    if empty:
        print(f"pidimt synth: failed: no scenario in split {', '.join(empty)} (its scenario filter selects "
              "nothing); simulate more logs (--logs) or ask for other sizes", file=sys.stderr)
        return 1
    print(f"wrote {args.out} in {dt:.1f} s")
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    args = _parser().parse_args(argv)
    try:
        sizes, families, gen_families = _checked_arguments(args)
    except ValueError as err:
        print(f"pidimt synth: {err}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        results = generate_benchmark(args.out, seed=args.seed, split_sizes=sizes, logs=args.logs,
                                     families=families, gen_families=gen_families, force=args.force,
                                     dense_traffic=args.dense_traffic, road_works=args.road_works)
    except OutputDirError as err:
        print(f"pidimt synth: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"pidimt synth: failed writing {args.out}: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"pidimt synth: interrupted; {args.out} holds a partial output (rerun the same command to replace "
              "it)", file=sys.stderr)
        return 130
    return _report(args, results, time.perf_counter() - t0)


if __name__ == "__main__":
    sys.exit(main())
