"""``nuplan run_simulation`` that also records every planner step's runtime, for checking the 1 s deadline.

usage: python submission/step_times.py OUT.jsonl [nuplan run_simulation overrides...]

Runs ``nuplan_pidimt.nuplan.cli.main(["run_simulation", ...])`` unchanged and appends one JSON line per simulation
to ``OUT.jsonl``: ``{"scenario": token, "planner": name, "runtimes_s": [...]}`` with the runtime of every
``compute_trajectory`` call as the simulation measured it. For ``planner=remote_planner`` that is the client's
view (serialisation, gRPC, the server's planning, deserialisation). The devkit's runner report keeps only the
mean, median and standard deviation per simulation; this keeps the maximum too.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, List


def main(argv: List[str]) -> int:
    if not argv or argv[0].startswith("-"):
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    out = Path(argv[0])
    from nuplan_pidimt.nuplan import cli

    run_script = cli.run_script

    def recording_run_script(name: str, overrides: List[str]) -> int:
        # imported here: the command has set the protobuf environment by now (remote_planner needs it)
        import nuplan.planning.script.utils as utils

        save = utils.save_runner_reports

        def save_and_record(reports: Any, output_dir: Path, report_name: str) -> None:
            with out.open("a") as f:
                for r in reports:
                    runtimes = list(r.planner_report.compute_trajectory_runtimes) if r.planner_report else []
                    f.write(json.dumps({"scenario": r.scenario_name, "planner": r.planner_name,
                                        "succeeded": bool(r.succeeded), "runtimes_s": runtimes}) + "\n")
            save(reports, output_dir, report_name)

        utils.save_runner_reports = save_and_record
        try:
            return run_script(name, overrides)
        finally:
            utils.save_runner_reports = save

    cli.run_script = recording_run_script
    return cli.main(["run_simulation"] + argv[1:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
