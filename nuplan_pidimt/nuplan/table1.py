"""``pidimt table``: the Table 1 grid (splits x planners x {NR, R}) through the devkit, and its tables.

Each cell is one ``nuplan run_simulation`` (the devkit's script through :mod:`nuplan_pidimt.nuplan.cli`, in a
subprocess of its own) writing into ``<out>/runs/<split>/<simulation>/<planner>`` (``<simulation>``:
``closed_loop_nonreactive_agents`` / ``closed_loop_reactive_agents``); when it ends, ``cell.json`` records
its settings, the aggregator's ``final_score`` (the CLS), the per-type scores, the scenario count and the
failed simulations. A cell whose ``cell.json`` says ``ok`` for the same settings (overrides, data folders,
checkpoint sha256) is not run again, so an interrupted grid resumes where it stopped; ``--collect-only`` runs
nothing and tabulates what is there.

Splits: ``val14`` (devkit ``nuplan`` builder on ``nuplan-v1.1/splits/val``), ``test14_hard`` and
``test14_random`` (``nuplan_challenge`` on ``nuplan-v1.1/splits/test``), registered with ``pidimt splits
import`` (Test14-random is shipped); ``synth_<split>`` on a synthetic benchmark (``--synth-root``, a
``NUPLAN_DATA_ROOT`` written by ``pidimt synth``, or the embedded one generated on first use). With no data
configured the default grid is the embedded synthetic benchmark's val / test (and gen) splits.

Writes into ``<out>``: ``table1.md`` (rows = planners, columns = split x mode, CLS x 100; the paper's published
rows in a table of their own; per-type breakdown; versions), ``table1.csv`` (measured cells only),
``table1.json`` (measured, published and versions apart), ``table1_types.csv``.

Exit codes: 0 when every cell finished with no failed simulation and consistent scenario counts; 1 otherwise
(the tables are still written, with the problems listed); 2 for usage errors or a missing devkit.
"""
from __future__ import annotations

import argparse
import csv
import datetime
import hashlib
import importlib.util
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from nuplan_pidimt.nuplan import cls_table
from nuplan_pidimt.splits import KNOWN_SPLITS, is_registered, not_imported_message, read_manifest

MODES: Dict[str, Tuple[str, str]] = {
    "nr": ("closed_loop_nonreactive_agents", "NR"),
    "r": ("closed_loop_reactive_agents", "R"),
}
PLANNER_TITLES: Dict[str, str] = {
    "log_future_planner": "Log-replay",
    "idm_planner": "IDM",
    "pdm_closed_planner": "PDM-Closed",
    "pidimt": "Pi-DiMT",
    "pidimt_refine": "Pi-DiMT w/ refine",
}
REAL_SPLITS = ("val14", "test14_hard", "test14_random")
CELL_FILE = "cell.json"

# The seed paper's Table 1 (closed-loop score x 100, NR / R), as printed; "Test14" there is Test14-random.
PUBLISHED_SOURCE = ("Table 1 of \"Physics-informed Diffusion Mamba Transformer for Real-world Driving\" "
                    "(the seed paper), real nuPlan; not measured by this package")
PUBLISHED_NOTE = ("As printed in the paper: its PLUTO Val14 R (76.88) equals its Test14-hard R, and its PlanTF Val14 "
                  "NR (84.27) differs from Diffusion Planner's README (84.72); probably copying errors in the paper. "
                  "* = uses pre-searched reference lines.")
PUBLISHED_ROWS: Dict[str, Tuple[float, ...]] = {  # val14 NR, R, test14_hard NR, R, test14_random NR, R
    "Log-replay": (93.53, 80.32, 85.96, 68.80, 94.03, 75.86),
    "IDM": (75.60, 77.33, 56.15, 62.26, 70.39, 74.42),
    "PDM-Closed": (92.84, 92.12, 65.08, 75.19, 90.05, 91.63),
    "Diffusion Planner": (89.87, 82.80, 75.99, 69.22, 89.19, 82.93),
    "Pi-DiMT": (89.66, 82.95, 77.08, 71.02, 92.45, 87.09),
    "Pi-DiMT w/ refine": (94.08, 91.46, 80.19, 81.69, 95.83, 93.13),
    "PDM-Hybrid": (92.77, 92.11, 65.99, 76.07, 90.10, 91.28),
    "GameFormer": (79.94, 79.78, 68.70, 67.05, 83.88, 82.05),
    "PLUTO": (92.88, 76.88, 80.08, 76.88, 92.23, 90.29),
    "PDM-Open*": (53.53, 54.24, 33.51, 35.83, 52.81, 57.23),
    "UrbanDriver": (68.57, 64.11, 50.40, 49.95, 51.83, 67.15),
    "GameFormer w/o refine": (13.32, 8.69, 7.08, 6.69, 11.36, 9.31),
    "PlanTF": (84.27, 76.95, 69.70, 61.61, 85.62, 79.58),
    "PLUTO w/o refine*": (88.89, 78.11, 70.03, 59.74, 89.90, 78.62),
}
PUBLISHED_COLUMNS = tuple((s, m) for s in REAL_SPLITS for m in ("nr", "r"))
DEVKIT_SEARCHPATH = ("pkg://nuplan.planning.script.config.common", "pkg://nuplan.planning.script.experiments")
# tuplan_garage's planners (pdm_closed_planner, ...) resolve from its own config packages, as its README runs them
TUPLAN_GARAGE_SEARCHPATH = ("pkg://tuplan_garage.planning.script.config.common",
                            "pkg://tuplan_garage.planning.script.config.simulation")
CLS_PRINTED_RE = re.compile(r"CLS \(final score\): ([0-9.]+)")


class TableError(RuntimeError):
    """A grid that cannot be run as asked (the message says what to change)."""


@dataclass
class SplitRun:
    """How to run one split: the hydra overrides and environment of its cells and the scenario count expected."""

    name: str
    title: str
    overrides: List[str]
    env: Dict[str, str]
    synthetic: bool
    data_dir: str
    max_scenarios: Optional[int] = None  # a full run simulates at most this many
    exact_scenarios: Optional[int] = None  # ... and exactly this many (published splits with a token list)
    searchpath: List[str] = field(default_factory=list)  # config folders added to the devkit's search path
    worker: Optional[str] = None  # the worker override when --worker is not given


@dataclass
class Cell:
    split: SplitRun
    mode: str
    planner: str
    extra: List[str] = field(default_factory=list)
    checkpoint_sha256: Optional[str] = None

    @property
    def label(self) -> str:
        return f"{self.split.name} {MODES[self.mode][1]} {self.planner}"

    def directory(self, out: Path) -> Path:
        # the devkit aggregates only metric files whose path holds the challenge (closed_loop_..._agents) name
        return out / "runs" / self.split.name / MODES[self.mode][0] / self.planner

    def _base(self) -> List[str]:
        paths = list(TUPLAN_GARAGE_SEARCHPATH if self.planner.startswith("pdm_") else ())
        paths += list(DEVKIT_SEARCHPATH) + self.split.searchpath
        ov = [f"+simulation={MODES[self.mode][0]}", f"planner={self.planner}"] + list(self.split.overrides)
        if paths != list(DEVKIT_SEARCHPATH):
            ov.append(f"hydra.searchpath=[{','.join(paths)}]")
        return ov + ([f"worker={self.split.worker}"] if self.split.worker else [])

    def overrides(self, out: Path) -> List[str]:
        return self._base() + [f"output_dir={self.directory(out)}"] + list(self.extra)

    def key(self) -> str:
        """What makes a finished cell reusable: same overrides (bar the output folder), data, checkpoint."""
        ov = self._base() + self.extra
        blob = json.dumps({"overrides": ov, "env": self.split.env, "data": self.split.data_dir,
                           "checkpoint": self.checkpoint_sha256}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------------------------- splits
def is_synthetic_root(root: Optional[str]) -> bool:
    return bool(root) and any((Path(root) / "config" / "scenario_filter").glob("synth_*.yaml"))


def synthetic_splits(root: Path) -> List[str]:
    """``synth_<split>`` names a synthetic benchmark folder defines, train left out (val, test, gen first)."""
    names = [p.stem for p in sorted((root / "config" / "scenario_filter").glob("synth_*.yaml"))
             if (root / "config" / "scenario_builder" / p.name).is_file() and p.stem != "synth_train"]
    order = {"synth_val": 0, "synth_test": 1, "synth_gen": 2}
    return sorted(names, key=lambda n: (order.get(n, 3), n))


def _count_tokens(filter_yaml: Path) -> Optional[int]:
    import yaml

    data = yaml.safe_load(filter_yaml.read_text()) or {}
    tokens = data.get("scenario_tokens")
    return None if tokens is None else len(tokens)


def _db_dir_problem(folder: Path) -> Optional[str]:
    """Why the devkit would find no log in ``folder`` (its log discovery is not recursive), or None."""
    if not folder.is_dir():
        return f"{folder} does not exist"
    if any(folder.glob("*.db")):
        return None
    nested = sorted({str(p.parent) for p in folder.glob("**/*.db")})
    if nested:
        return (f"{folder} holds no .db file itself, but {nested[:3]} do: the devkit's log discovery is not "
                f"recursive, point the data folder at the one holding the .db files")
    return f"{folder} holds no .db file"


def resolve_split(name: str, args: argparse.Namespace, synth_root: Callable[[], Path]) -> SplitRun:
    if name.startswith("synth_"):
        root = synth_root()
        flt = root / "config" / "scenario_filter" / f"{name}.yaml"
        builder = root / "config" / "scenario_builder" / f"{name}.yaml"
        if not (flt.is_file() and builder.is_file()):
            raise TableError(f"split {name!r}: {root} has no config/scenario_{{filter,builder}}/{name}.yaml "
                             f"(its splits: {', '.join(synthetic_splits(root)) or 'none'})")
        env = {"NUPLAN_DATA_ROOT": str(root), "NUPLAN_MAPS_ROOT": str(root / "maps"), "NUPLAN_DATA_STORE": "local"}
        overrides = [f"scenario_builder={name}", f"scenario_filter={name}"]
        return SplitRun(name, f"synthetic {name[len('synth_'):]}", overrides, env, True, str(root),
                        max_scenarios=_count_tokens(flt), searchpath=[f"file://{root / 'config'}"],
                        worker=None if args.worker else "sequential")
    split = KNOWN_SPLITS.get(name)
    if split is None or name not in REAL_SPLITS:
        raise TableError(f"unknown split {name!r}: use {', '.join(REAL_SPLITS)} (real nuPlan) or synth_<split> "
                         f"(synthetic benchmark); run other registered filters with nuplan run_simulation "
                         f"scenario_filter=<name>")
    if not split.shipped and not is_registered(name):
        raise TableError(not_imported_message(name))
    data_root = args.data_root or os.environ.get("NUPLAN_DATA_ROOT")
    if not data_root or is_synthetic_root(data_root):
        raise TableError(f"split {name!r} needs the nuPlan dataset: set NUPLAN_DATA_ROOT (the folder holding "
                         f"nuplan-v1.1/) or pass --data-root")
    folder_arg = args.val_db_dir if split.db_split == "val" else args.test_db_dir
    folder = Path(folder_arg or Path(data_root) / "nuplan-v1.1" / "splits" / split.db_split).expanduser()
    problem = _db_dir_problem(folder)
    if problem:
        flag = "--val-db-dir" if split.db_split == "val" else "--test-db-dir"
        raise TableError(f"split {name!r} ({split.title}): {problem} (set {flag} to the folder of the "
                         f"{split.db_split} logs)")
    maps = args.maps_root or os.environ.get("NUPLAN_MAPS_ROOT") or str(Path(data_root) / "maps")
    env = {"NUPLAN_DATA_ROOT": str(data_root), "NUPLAN_MAPS_ROOT": str(maps)}
    overrides = [f"scenario_builder={split.builder}", f"scenario_builder.data_root={folder}",
                 f"scenario_filter={name}"]
    exact = split.tokens
    if exact is not None and is_registered(name):
        exact = read_manifest().get(name, {}).get("tokens", exact)
    return SplitRun(name, split.title, overrides, env, False, str(folder), max_scenarios=split.max_scenarios,
                    exact_scenarios=exact)


# ----------------------------------------------------------------------------------------------- one cell
def read_cell_result(directory: Path, log_text: str = "") -> Dict[str, Any]:
    """Scores, scenario count and failures of a finished run folder (aggregator parquet + runner report)."""
    import pandas as pd

    parquet = cls_table.find_aggregator_parquet(str(directory))
    scores = cls_table.read_type_scores(parquet)
    if cls_table.FINAL_ROW not in scores:
        raise ValueError(f"{parquet}: no final_score row")
    cls, n = scores[cls_table.FINAL_ROW]
    result: Dict[str, Any] = {"parquet": parquet, "cls": cls, "num_scenarios": n,
                              "per_type": {t: {"score": s, "n": c} for t, (s, c) in scores.items()
                                           if t != cls_table.FINAL_ROW}}
    report = directory / "runner_report.parquet"
    if report.is_file():
        df = pd.read_parquet(report)
        result["simulations"] = int(len(df))
        result["failed_simulations"] = int((~df["succeeded"].astype(bool)).sum()) if "succeeded" in df else 0
        if result["failed_simulations"]:
            col = "error_message" if "error_message" in df.columns else None
            result["failures"] = ([str(x)[:300] for x in df.loc[~df["succeeded"].astype(bool), col]]
                                  if col else [])
    else:
        result["simulations"], result["failed_simulations"] = None, None
    printed = CLS_PRINTED_RE.findall(log_text)
    if printed:
        result["printed_cls"] = float(printed[-1])
    return result


def run_cell_subprocess(overrides: List[str], env: Dict[str, str], cwd: Path, log_path: Path) -> int:
    """``nuplan run_simulation OVERRIDES`` in a subprocess (the devkit's hydra app, once per process)."""
    cmd = [sys.executable, "-m", "nuplan_pidimt.nuplan.cli", "run_simulation"] + overrides
    with open(log_path, "w") as log:
        log.write("$ nuplan run_simulation " + " ".join(_shell_quote(o) for o in overrides) + "\n")
        log.flush()
        return subprocess.call(cmd, cwd=str(cwd), env={**os.environ, **env}, stdout=log, stderr=subprocess.STDOUT)


def _shell_quote(s: str) -> str:
    return s if re.match(r"^[\w@%+=:,./\-]+$", s) else "'" + s.replace("'", "'\"'\"'") + "'"


def load_cell(directory: Path) -> Optional[Dict[str, Any]]:
    try:
        return json.loads((directory / CELL_FILE).read_text())
    except (OSError, ValueError):
        return None


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")
    os.replace(tmp, path)


def run_cell(cell: Cell, out: Path, env: Dict[str, str], runner: Callable[..., int], index: str) -> Dict[str, Any]:
    directory = cell.directory(out)
    previous = load_cell(directory)
    if previous is not None and previous.get("status") == "ok" and previous.get("key") == cell.key():
        print(f"{index} {cell.label}: done before (CLS {100 * previous['cls']:.2f}), not run again", flush=True)
        return previous
    if directory.exists():  # an unfinished, failed or differently-configured run: kept aside, never deleted
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        why = "settings changed" if previous and previous.get("key") != cell.key() else "unfinished or failed"
        aside = directory.with_name(f"{directory.name}.old-{stamp}")
        shutil.move(str(directory), str(aside))
        print(f"{index} {cell.label}: previous run ({why}) moved to {aside}", flush=True)
    directory.mkdir(parents=True)
    log_path = directory / "run.log"
    overrides = cell.overrides(out)
    print(f"{index} {cell.label}: running (log {log_path})", flush=True)
    t0 = time.time()
    code = runner(overrides, {**cell.split.env, **env}, directory, log_path)
    record: Dict[str, Any] = {"split": cell.split.name, "mode": cell.mode, "planner": cell.planner,
                              "key": cell.key(), "overrides": overrides, "env": cell.split.env,
                              "returncode": code, "wall_s": round(time.time() - t0, 1),
                              "finished_at": datetime.datetime.now().isoformat(timespec="seconds"),
                              "checkpoint_sha256": cell.checkpoint_sha256}
    log_text = log_path.read_text(errors="replace") if log_path.is_file() else ""
    if code != 0:
        record.update(status="error", error=f"run_simulation exited with {code}")
    else:
        try:
            record.update(read_cell_result(directory, log_text))
        except (FileNotFoundError, ValueError, KeyError) as exc:
            record.update(status="error", error=str(exc))
        else:
            problems = []
            if record.get("simulations") is None:
                problems.append("no runner_report.parquet")
            if record.get("failed_simulations"):
                problems.append(f"{record['failed_simulations']} of {record['simulations']} simulations failed")
            if "printed_cls" in record and abs(record["printed_cls"] - record["cls"]) > 5e-5:
                problems.append(f"printed CLS {record['printed_cls']} != parquet {record['cls']}")
            record.update(status="failed" if problems else "ok", error="; ".join(problems) or None)
    _write_json(directory / CELL_FILE, record)
    if record["status"] == "ok":
        print(f"{index} {cell.label}: CLS {100 * record['cls']:.2f} ({record['num_scenarios']} scenarios, "
              f"0 failed) in {record['wall_s']:.0f} s", flush=True)
    else:
        tail = "\n".join("    " + line for line in log_text.splitlines()[-15:])
        print(f"{index} {cell.label}: FAILED: {record['error']}\n  last lines of {log_path}:\n{tail}", flush=True)
    return record


def collect_cell(cell: Cell, out: Path) -> Optional[Dict[str, Any]]:
    """A cell's record without running anything: its ``cell.json``, else a finished run found in its folder."""
    directory = cell.directory(out)
    record = load_cell(directory)
    if record is not None:
        if record.get("key") != cell.key():
            record = dict(record, stale=True)
        return record
    try:
        result = read_cell_result(directory)
    except (FileNotFoundError, ValueError, KeyError):
        return None
    status = "ok" if result.get("simulations") is not None and not result.get("failed_simulations") else "failed"
    return dict(result, split=cell.split.name, mode=cell.mode, planner=cell.planner, status=status,
                collected=True, error=None if status == "ok" else "failed or unreported simulations")


# ----------------------------------------------------------------------------------------------- versions
def _git(folder: Path, *args: str) -> Optional[str]:
    try:
        return subprocess.run(["git", "-C", str(folder), *args], capture_output=True, text=True, timeout=20,
                              check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


def _commit(folder: Path) -> Optional[str]:
    head = _git(folder, "rev-parse", "HEAD")
    if head is None:
        return None
    dirty = _git(folder, "status", "--porcelain", "--untracked-files=no")
    return head + ("+dirty" if dirty else "")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def planner_checkpoint(planner: str, extra: Sequence[str]) -> Optional[Path]:
    """The checkpoint a ``config_pkg/planner/<planner>.yaml`` planner loads (None for other planners)."""
    import yaml

    cfg_file = Path(__file__).resolve().parent.parent / "config_pkg" / "planner" / f"{planner}.yaml"
    if not cfg_file.is_file():
        return None
    node = (yaml.safe_load(cfg_file.read_text()) or {}).get(planner) or {}
    if "checkpoint_path" not in node:
        return None
    value = node.get("checkpoint_path")
    for o in extra:
        key, _, v = o.lstrip("+").partition("=")
        if key == f"planner.{planner}.checkpoint_path":
            value = None if v in ("", "null") else v
    from nuplan_pidimt.checkpoint import resolve_checkpoint_path

    return resolve_checkpoint_path(value)


def collect_versions(checkpoints: Dict[str, Dict[str, str]]) -> Dict[str, Any]:
    import nuplan_pidimt

    versions: Dict[str, Any] = {"python": platform.python_version(), "platform": platform.platform(),
                                "nuplan_pidimt": nuplan_pidimt.__version__,
                                "nuplan_pidimt_commit": _commit(Path(nuplan_pidimt.__file__).resolve().parent),
                                "checkpoints": checkpoints}
    try:
        from importlib import metadata

        versions["nuplan_devkit"] = metadata.version("nuplan-devkit")
    except Exception:  # noqa: BLE001 - not installed as a distribution
        versions["nuplan_devkit"] = None
    spec = importlib.util.find_spec("nuplan")
    if spec is not None and spec.submodule_search_locations:
        devkit_dir = Path(list(spec.submodule_search_locations)[0])
        versions["nuplan_devkit_path"] = str(devkit_dir)
        versions["nuplan_devkit_commit"] = _commit(devkit_dir)
    try:
        import torch

        versions["torch"] = torch.__version__
    except ImportError:
        versions["torch"] = None
    return versions


# ----------------------------------------------------------------------------------------------- tables
def _column_title(split: SplitRun, mode: str) -> str:
    return f"{split.title} {MODES[mode][1]}"


def check_counts(splits: Sequence[SplitRun], records: Dict[Tuple[str, str, str], Dict[str, Any]],
                 subset: bool, allow_partial: bool) -> Tuple[List[str], List[str]]:
    """(problems, notes) about each split's scenario counts: equal in every cell, within the split's size, and
    the published size exactly (unless a scenario subset was asked for, or --allow-partial)."""
    problems: List[str] = []
    notes: List[str] = []
    for split in splits:
        counts = {k: r["num_scenarios"] for k, r in records.items() if k[0] == split.name and r.get("status") == "ok"}
        if not counts:
            continue
        distinct = sorted(set(counts.values()))
        if len(distinct) > 1:
            detail = ", ".join(f"{MODES[m][1]} {p}: {n}" for (_, m, p), n in sorted(counts.items()))
            problems.append(f"{split.name}: scenario counts differ between cells ({detail}): not comparable")
        n = distinct[-1]
        if split.max_scenarios is not None and n > split.max_scenarios:
            problems.append(f"{split.name}: {n} scenarios, more than the split's {split.max_scenarios}")
        if split.exact_scenarios is not None and not subset and n != split.exact_scenarios:
            message = f"{split.name}: {n} scenarios, the published split has {split.exact_scenarios}"
            if allow_partial:
                notes.append(message + " (--allow-partial)")
            else:
                problems.append(message + " (missing logs? --allow-partial accepts a partial download)")
    return problems, notes


def format_measured(splits: Sequence[SplitRun], modes: Sequence[str], planners: Sequence[str],
                    records: Dict[Tuple[str, str, str], Dict[str, Any]]) -> str:
    cols = [(s, m) for s in splits for m in modes]
    lines = ["| planner | " + " | ".join(_column_title(s, m) for s, m in cols) + " |",
             "|---|" + "---:|" * len(cols)]
    for p in planners:
        cells = []
        for s, m in cols:
            r = records.get((s.name, m, p))
            if r is None:
                cells.append("-")
            elif r.get("status") == "ok" and not r.get("stale"):
                cells.append(f"{100 * r['cls']:.2f}")
            elif "cls" in r:
                cells.append(f"{100 * r['cls']:.2f} ({'stale' if r.get('stale') else 'failed'})")
            else:
                cells.append("failed")
        lines.append(f"| `{p}` | " + " | ".join(cells) + " |")
    counts = []
    for s, m in cols:
        ns = sorted({r["num_scenarios"] for (sp, mo, _), r in records.items() if sp == s.name and mo == m
                     and "num_scenarios" in r})
        counts.append("/".join(str(n) for n in ns) or "-")
    lines.append("| scenarios | " + " | ".join(counts) + " |")
    return "\n".join(lines)


def format_published(planners: Sequence[str]) -> str:
    ours = {PLANNER_TITLES.get(p) for p in planners}
    titles = [f"{KNOWN_SPLITS[s].title} {MODES[m][1]}" for s, m in PUBLISHED_COLUMNS]
    lines = ["| planner (published) | " + " | ".join(titles) + " |", "|---|" + "---:|" * len(titles)]
    for name, row in PUBLISHED_ROWS.items():
        label = f"**{name}**" if name in ours else name
        lines.append(f"| {label} | " + " | ".join(f"{v:.2f}" for v in row) + " |")
    return "\n".join(lines)


def format_types(splits: Sequence[SplitRun], modes: Sequence[str], planners: Sequence[str],
                 records: Dict[Tuple[str, str, str], Dict[str, Any]]) -> str:
    parts = []
    for s in splits:
        for m in modes:
            runs = []
            for p in planners:
                r = records.get((s.name, m, p))
                if r is None or "per_type" not in r:
                    continue
                scores = {t: (v["score"], v["n"]) for t, v in r["per_type"].items()}
                scores[cls_table.FINAL_ROW] = (r["cls"], r["num_scenarios"])
                runs.append((p, scores))
            if runs:
                parts.append(f"#### {_column_title(s, m)}\n\n{cls_table.format_table(runs)}")
    return "\n\n".join(parts)


def write_outputs(out: Path, splits: Sequence[SplitRun], modes: Sequence[str], planners: Sequence[str],
                  records: Dict[Tuple[str, str, str], Dict[str, Any]], versions: Dict[str, Any],
                  problems: List[str], command: str, subset: List[str]) -> None:
    measured = format_measured(splits, modes, planners, records)
    synthetic = any(s.synthetic for s in splits)
    lines = ["# Table 1: closed-loop score (CLS x 100)", "",
             f"Produced by `{command}` on {datetime.date.today().isoformat()}.", "",
             "## Measured here", "", measured, ""]
    if synthetic:
        lines += ["Synthetic splits are this package's generated worlds: their scores compare planners on the same "
                  "scenarios and are not comparable with the published nuPlan figures below.", ""]
    if subset:
        lines += [f"Scenario subset (overrides passed to every cell): `{' '.join(subset)}`.", ""]
    if problems:
        lines += ["**Problems and notes:**", ""] + [f"- {p}" for p in problems] + [""]
    lines += ["## Published (not measured here)", "", f"Source: {PUBLISHED_SOURCE}. {PUBLISHED_NOTE} "
              "Rows in bold are planners of the measured grid.", "", format_published(planners), "",
              "## Per scenario type", "", format_types(splits, modes, planners, records) or "(no finished cell)", "",
              "## Versions", ""]
    lines += [f"- {k}: `{v}`" for k, v in versions.items() if k not in ("checkpoints", "scenario_counts")]
    for planner, ck in versions.get("checkpoints", {}).items():
        lines.append(f"- checkpoint of `{planner}`: `{ck['path']}` (sha256 `{ck['sha256']}`)")
    for split, n in versions.get("scenario_counts", {}).items():
        lines.append(f"- scenarios of `{split}`: {n}")
    (out / "table1.md").write_text("\n".join(lines) + "\n")

    fields = ["split", "mode", "planner", "cls_x100", "num_scenarios", "simulations", "failed_simulations", "status",
              "parquet"]
    with open(out / "table1.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(fields)
        for s in splits:
            for m in modes:
                for p in planners:
                    r = records.get((s.name, m, p))
                    if r is None:
                        w.writerow([s.name, m, p, "", "", "", "", "missing", ""])
                        continue
                    w.writerow([s.name, m, p, f"{100 * r['cls']:.4f}" if "cls" in r else "",
                                r.get("num_scenarios", ""), r.get("simulations", ""),
                                r.get("failed_simulations", ""), "stale" if r.get("stale") else r.get("status"),
                                r.get("parquet", "")])
    with open(out / "table1_types.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["split", "mode", "planner", "scenario_type", "num_scenarios", "score_x100"])
        for (s, m, p), r in sorted(records.items()):
            for t, v in sorted(r.get("per_type", {}).items()):
                w.writerow([s, m, p, t, v["n"], f"{100 * v['score']:.4f}"])
    measured_json = [{k: v for k, v in r.items() if k != "env"} for _, r in sorted(records.items())]
    published_json = {"source": PUBLISHED_SOURCE, "note": PUBLISHED_NOTE,
                      "columns": [f"{s}_{m}" for s, m in PUBLISHED_COLUMNS],
                      "rows": {k: list(v) for k, v in PUBLISHED_ROWS.items()}}
    _write_json(out / "table1.json", {"command": command, "splits": [s.name for s in splits], "modes": list(modes),
                                      "planners": list(planners), "measured": measured_json,
                                      "published": published_json, "versions": versions, "problems": problems})


# ----------------------------------------------------------------------------------------------- command
def default_planners() -> List[str]:
    planners = ["pidimt", "pidimt_refine", "idm_planner", "log_future_planner"]
    if importlib.util.find_spec("tuplan_garage") is not None:
        planners.insert(2, "pdm_closed_planner")
    return planners


def _csv(value: str) -> List[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pidimt table",
        description="Run (or collect) the Table 1 grid splits x planners x {NR, R} through the devkit and write "
                    "table1.md / .csv / .json. Hydra overrides after `--` go to every cell.")
    p.add_argument("--splits", type=_csv, default=None,
                   help="comma-separated: val14,test14_hard,test14_random (real nuPlan; default when "
                        "NUPLAN_DATA_ROOT / --data-root is set) or synth_val,synth_test,... (default otherwise)")
    p.add_argument("--planners", type=_csv, default=None,
                   help="comma-separated planner configs (default: pidimt,pidimt_refine,idm_planner,"
                        "log_future_planner, and pdm_closed_planner when tuplan_garage is installed)")
    p.add_argument("--modes", type=_csv, default=["nr", "r"], help="nr, r or nr,r (default nr,r)")
    p.add_argument("--out", type=Path, default=Path("table1"), help="output folder (default ./table1)")
    p.add_argument("--worker", default=None,
                   help="devkit worker (e.g. ray_distributed, single_machine_thread_pool); default: the devkit's "
                        "(ray_distributed) on nuPlan, sequential on synthetic splits")
    p.add_argument("--data-root", default=None, help="nuPlan data root (default $NUPLAN_DATA_ROOT)")
    p.add_argument("--maps-root", default=None, help="nuPlan maps root (default $NUPLAN_MAPS_ROOT, else <data>/maps)")
    p.add_argument("--val-db-dir", default=None, help="folder of the val .db files (default "
                   "<data>/nuplan-v1.1/splits/val)")
    p.add_argument("--test-db-dir", default=None, help="folder of the test .db files (default "
                   "<data>/nuplan-v1.1/splits/test)")
    p.add_argument("--synth-root", default=None, help="synthetic benchmark folder (`pidimt synth` output); default: "
                   "$NUPLAN_DATA_ROOT when it is one, else the embedded benchmark (generated on first use)")
    p.add_argument("--collect-only", action="store_true", help="run nothing; tabulate the runs already in --out")
    p.add_argument("--dry-run", action="store_true", help="print each cell's command and exit")
    p.add_argument("--allow-partial", action="store_true",
                   help="accept fewer scenarios than the published split has (a partial download)")
    return p


def _synth_root_resolver(synth_root_arg: Optional[str], env_root: Optional[str]) -> Callable[[], Path]:
    """The synthetic benchmark folder, resolved on first use (generating the embedded one only when needed):
    ``--synth-root``, else ``$NUPLAN_DATA_ROOT`` when it is one, else the embedded benchmark."""
    cache: List[Path] = []

    def synth_root() -> Path:
        if not cache:
            if synth_root_arg:
                cache.append(Path(synth_root_arg).expanduser().resolve())
            elif is_synthetic_root(env_root):
                cache.append(Path(env_root).resolve())
            else:
                from nuplan_pidimt.nuplan.cli import DEFAULT_SYNTH_SEED, synthetic_benchmark

                cache.append(synthetic_benchmark(DEFAULT_SYNTH_SEED))
        return cache[0]

    return synth_root


def _planner_checkpoints(planners: Sequence[str], extra: Sequence[str], collect_only: bool
                         ) -> Dict[str, Dict[str, str]]:
    """Planner -> {path, sha256} of the checkpoint it loads (planners without one left out).

    :raises TableError: when a planner's checkpoint cannot be found (skipped instead with ``collect_only``).
    """
    checkpoints: Dict[str, Dict[str, str]] = {}
    for p in planners:
        try:
            path = planner_checkpoint(p, extra)
        except (FileNotFoundError, ImportError) as exc:
            if collect_only:
                continue
            raise TableError(f"planner {p}: {exc}") from None
        if path is not None:
            checkpoints[p] = {"path": str(path), "sha256": sha256_file(path)}
    return checkpoints


def _run_cells(cells: Sequence[Cell], out: Path, runner: Callable[..., int], collect_only: bool
               ) -> Optional[Tuple[Dict[Tuple[str, str, str], Dict[str, Any]], List[str]]]:
    """Run (or, ``collect_only``, collect) every cell: (records by (split, mode, planner), problems); None when
    interrupted."""
    env = {} if os.environ.get("NUPLAN_EXP_ROOT") else {"NUPLAN_EXP_ROOT": str(out / "runs")}
    records: Dict[Tuple[str, str, str], Dict[str, Any]] = {}
    problems: List[str] = []
    for i, c in enumerate(cells):
        index = f"[{i + 1}/{len(cells)}]"
        if collect_only:
            record = collect_cell(c, out)
            if record is None:
                problems.append(f"{c.label}: no run in {c.directory(out)}")
                continue
        else:
            try:
                record = run_cell(c, out, env, runner, index)
            except KeyboardInterrupt:
                print(f"\npidimt table: interrupted in {c.label}; run the same command again to resume",
                      file=sys.stderr)
                return None
        records[(c.split.name, c.mode, c.planner)] = record
        if record.get("stale"):
            problems.append(f"{c.label}: its run was made with other settings (re-run without --collect-only)")
        elif record.get("status") != "ok":
            problems.append(f"{c.label}: {record.get('error') or record.get('status')}")
    return records, problems


def main(argv: Optional[Sequence[str]] = None, runner: Callable[..., int] = run_cell_subprocess) -> int:
    # 1. the arguments (hydra overrides after `--` go to every cell)
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: List[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    args = build_parser().parse_args(argv)
    modes = [m.lower() for m in args.modes]
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        print(f"pidimt table: --modes takes nr and/or r, got {args.modes}", file=sys.stderr)
        return 2
    if runner is run_cell_subprocess and not args.collect_only and importlib.util.find_spec("nuplan") is None:
        from nuplan_pidimt.nuplan.cli import DEVKIT_MISSING

        print(DEVKIT_MISSING.format(python=sys.executable), file=sys.stderr)
        return 2
    # 2. the splits, planners and their checkpoints: the grid of cells
    env_root = os.environ.get("NUPLAN_DATA_ROOT")
    synth_root = _synth_root_resolver(args.synth_root, env_root)
    real_data = bool(args.data_root) or (bool(env_root) and not is_synthetic_root(env_root))
    user_extra = list(extra)
    if args.worker:
        extra = [f"worker={args.worker}"] + extra
    planners = args.planners or default_planners()
    subset = [o for o in extra if o.lstrip("+").startswith("scenario_filter.")]
    try:
        split_names = args.splits or (list(REAL_SPLITS) if real_data and not args.synth_root
                                      else synthetic_splits(synth_root()))
        splits = [resolve_split(n, args, synth_root) for n in split_names]
        checkpoints = _planner_checkpoints(planners, extra, args.collect_only)
    except TableError as exc:
        print(f"pidimt table: {exc}", file=sys.stderr)
        return 2
    cells = [Cell(s, m, p, list(extra), checkpoints.get(p, {}).get("sha256"))
             for s in splits for m in modes for p in planners]
    out = args.out.expanduser().resolve()
    if args.dry_run:
        for c in cells:
            env = " ".join(f"{k}={v}" for k, v in sorted(c.split.env.items()))
            print(f"{env} nuplan run_simulation " + " ".join(_shell_quote(o) for o in c.overrides(out)))
        return 0
    # 3. run (or collect) every cell
    out.mkdir(parents=True, exist_ok=True)
    ran = _run_cells(cells, out, runner, args.collect_only)
    if ran is None:
        return 130
    records, problems = ran
    # 4. the tables, with the versions and scenario counts they were made with
    count_problems, notes = check_counts(splits, records, bool(subset), args.allow_partial)
    problems += count_problems
    versions = collect_versions(checkpoints)
    versions["scenario_counts"] = {s.name: sorted({r["num_scenarios"] for k, r in records.items()
                                                   if k[0] == s.name and "num_scenarios" in r}) for s in splits}
    command = "pidimt table " + " ".join(_shell_quote(a) for a in argv + (["--"] + user_extra if user_extra else []))
    write_outputs(out, splits, modes, planners, records, versions, problems + notes, command.strip(), subset)
    print(f"\n{format_measured(splits, modes, planners, records)}\n")
    print(f"wrote {out / 'table1.md'}, table1.csv, table1.json, table1_types.csv")
    for p in problems:
        print(f"problem: {p}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
