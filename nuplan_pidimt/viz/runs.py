"""Finding things in a devkit simulation output folder (``$NUPLAN_EXP_ROOT/exp/simulation/<mode>/<uid>``).

Layout the devkit writes: ``simulation_log/<planner>/<scenario_type>/<log_name>/<token>/<token>.msgpack.xz``
and, after the metrics, ``aggregator_metric/*.parquet`` (one row per scenario with its ``score``).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

logger = logging.getLogger(__name__)

LOG_SUFFIXES = (".msgpack.xz", ".pkl.xz")


@dataclass(frozen=True)
class LogEntry:
    path: Path
    planner: str
    scenario_type: str
    log_name: str
    token: str


def find_logs(run_dir: Path) -> List[LogEntry]:
    """Every simulation log under ``run_dir`` (its ``simulation_log/`` when present), sorted."""
    run_dir = Path(run_dir)
    root = run_dir / "simulation_log" if (run_dir / "simulation_log").is_dir() else run_dir
    out = []
    for p in sorted(root.rglob("*.xz")):
        if not p.name.endswith(LOG_SUFFIXES):
            continue
        parts = p.relative_to(root).parts
        token = p.name.split(".")[0]
        if len(parts) >= 5:  # planner / type / log / token / file
            out.append(LogEntry(p, parts[-5], parts[-4], parts[-3], token))
        else:
            out.append(LogEntry(p, "", "", "", token))
    return out


def scenario_scores(run_dir: Path) -> Dict[Tuple[str, str], float]:
    """{(planner_name, token): score} from the run's aggregator parquet(s) ({} when the metrics were not run)."""
    files = sorted(Path(run_dir).glob("aggregator_metric/*.parquet"))
    if not files:
        return {}
    import pandas as pd

    scores: Dict[Tuple[str, str], float] = {}
    for f in files:
        df = pd.read_parquet(f)
        if not {"scenario", "log_name", "score"} <= set(df.columns):
            continue
        rows = df[df["log_name"].notna()]  # the per-scenario rows (aggregates have no log name)
        for _, r in rows.iterrows():
            scores[(str(r.get("planner_name", "")), str(r["scenario"]))] = float(r["score"])
    return scores


def score_of(scores: Dict[Tuple[str, str], float], planner_folder: str, token: str) -> Optional[float]:
    """The score of ``token``; the planner is matched by name when the run has several."""
    if (planner_folder, token) in scores:
        return scores[(planner_folder, token)]
    found = [v for (p, t), v in scores.items() if t == token]
    return found[0] if len(found) == 1 else None


def run_label(run_dir: Path) -> str:
    """A short name for a run: its experiment folder (``<uid>``), or the folder name."""
    run_dir = Path(run_dir).resolve()
    return run_dir.name
