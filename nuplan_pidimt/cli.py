"""`pidimt` command: one entry point, sub-commands implemented in their own modules.

Each sub-command module exposes ``main(argv: List[str]) -> int`` and is imported only when used, so that
``pidimt synth`` or ``pidimt bench`` never pay for (or need) the devkit.
"""
from __future__ import annotations

import importlib
import sys
from typing import List, Optional

SUBCOMMANDS = {
    "synth": ("nuplan_pidimt.synth.cli", "write synthetic nuPlan-format scenarios (maps + log DBs)"),
    "cache": ("nuplan_pidimt.training.cache", "build the training feature cache (hydra app)"),
    "train": ("nuplan_pidimt.training.train", "train Pi-DiMT on a feature cache (hydra app)"),
    "bench": ("nuplan_pidimt.bench", "benchmarks: `pidimt bench model --preset base --steps 10`"),
    "render": ("nuplan_pidimt.viz.render", "pictures of simulated scenarios: `pidimt render RUN_DIR --failed`"),
    "plot": ("nuplan_pidimt.viz.plot", "plots of runs: `pidimt plot control RUN_DIR [RUN_DIR ...]`"),
    "splits": ("nuplan_pidimt.splits", "register benchmark scenario filters: `pidimt splits import val14_split.yaml`"),
    "table": ("nuplan_pidimt.nuplan.table1", "run / collect the Table 1 grid (splits x planners x NR, R)"),
    "probe": ("nuplan_pidimt.probe", "open-loop probes: `pidimt probe stopped-car --checkpoint C --cache DIR`"),
}


def _usage() -> str:
    lines = ["usage: pidimt <command> [args]", "", "commands:"]
    lines += [f"  {name:<8} {help_}" for name, (_, help_) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"pidimt: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
