"""``nuplan`` console command: the devkit's own hydra scripts with this project's configs on the search path.

``nuplan run_simulation [hydra overrides]`` runs ``nuplan.planning.script.run_simulation``'s ``main`` unchanged;
``planner=pidimt`` resolves through the ``hydra_plugins/pidimt_searchpath`` plugin. Other devkit scripts pass
through the same way (``nuplan run_metric_aggregator ...``, see :data:`SCRIPTS`).

**Embedded default.** With no data configured (no ``NUPLAN_DATA_ROOT`` and no ``scenario_builder`` override),
``run_simulation`` uses the project's synthetic nuPlan-format benchmark: generated on first use into
``$NUPLAN_PIDIMT_CACHE`` (default ``~/.cache/nuplan_pidimt``) as ``synth-<version>-<source hash>-<seed>``,
its val split (``scenario_filter=synth_gen``: the generalisation split of held-out world families, generated on
first use into a folder of its own; also ``synth_train``, ``synth_test``), the
shipped checkpoint, ``planner=pidimt``, ``worker=sequential`` and NR mode unless overridden. The run ends by
printing the closed-loop score (the aggregator's ``final_score`` row: CLS and per-metric means).

**Failures.** Before the script runs, every ``PiDiMTPlanner`` of the composed config is checked
(:func:`preflight_simulation`: its settings, the device, the checkpoint read and built), so a missing, truncated
or foreign checkpoint and ``device=cuda`` without a GPU stop the command before the first simulation. After it,
the devkit's runner report (``runner_report.parquet``, a ``succeeded`` / ``error_message`` row per simulation) is
read: a failed simulation, or no score at all, is an error naming the count and the first reason.

**Submission planner.** ``nuplan run_submission_planner planner=pidimt`` serves the planner over the devkit's
gRPC protocol (leaderboard submissions; :mod:`nuplan_pidimt.nuplan.submission`, ``docs/submission.md``): the
protobuf back-end the devkit's generated code needs is selected before anything imports protobuf (also for
``run_simulation planner=remote_planner``), ``output_dir`` defaults to ``$NUPLAN_EXP_ROOT/submission_planner``,
the planner, maps and port are checked before the server starts, and SIGTERM / SIGINT stop it cleanly (exit 0).

Exit codes: the script's own when it fails; for ``run_simulation`` 1 when a simulation failed or no score was
produced (``run_metric=false`` asks for none), 2 for usage errors, a planner that cannot start (also the
submission planner's start-up checks), or a missing devkit.
"""
from __future__ import annotations

import contextlib
import glob
import importlib
import importlib.util
import os
import sys
import time
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

SCRIPTS: Dict[str, str] = {
    "run_simulation": "nuplan.planning.script.run_simulation",
    "run_metric": "nuplan.planning.script.run_metric",
    "run_metric_aggregator": "nuplan.planning.script.run_metric_aggregator",
    "run_nuboard": "nuplan.planning.script.run_nuboard",
    "run_training": "nuplan.planning.script.run_training",
    "run_submission_planner": "nuplan.planning.script.run_submission_planner",
}
DEVKIT_MISSING = (
    "nuplan: nuplan-devkit is not installed in this Python ({python}).\n"
    "Install it (v1.2.2, with its run-time dependencies) with\n"
    "    pip install 'nuplan_pidimt[nuplan]'   and   pip install --no-deps git+https://github.com/motional/"
    "nuplan-devkit@v1.2.2\n"
    "or from a local checkout: pip install --no-deps -e /path/to/nuplan-devkit (see the README's Install section)."
)
DEFAULT_SYNTH_SEED = 0
DEFAULT_SPLIT = "val"
EMBEDDED_SPLITS = ("train", "val", "test", "gen")  # scenario_filter=synth_<split> with the embedded default
GEN_SPLIT_SIZE = 42  # scenarios of the embedded generalisation split
PLANNER_TARGET = "nuplan_pidimt.nuplan.planner.PiDiMTPlanner"


def _usage() -> str:
    lines = ["usage: nuplan <script> [hydra overrides]", "", "scripts (the devkit's own, with nuplan_pidimt's "
             "configs on hydra's search path):"]
    lines += [f"  {name:<22} {module}" for name, module in SCRIPTS.items()]
    lines += ["", "example: nuplan run_simulation +simulation=closed_loop_nonreactive_agents planner=pidimt "
              "worker=sequential", "With no NUPLAN_DATA_ROOT / scenario_builder override, run_simulation uses the "
              "synthetic benchmark (val split) and the shipped checkpoint."]
    return "\n".join(lines)


def _has(overrides: Sequence[str], *keys: str, sub_keys: bool = True) -> bool:
    """True when an override sets one of ``keys`` (``key=``, ``+key=``, ``++key=``; also ``key.sub=`` when
    ``sub_keys``)."""
    for o in overrides:
        name = o.lstrip("+~").split("=", 1)[0]
        if any(name == k or (sub_keys and name.startswith(k + ".")) for k in keys):
            return True
    return False


def cache_root() -> Path:
    return Path(os.environ.get("NUPLAN_PIDIMT_CACHE", str(Path.home() / ".cache" / "nuplan_pidimt"))).expanduser()


def synth_cache_key() -> str:
    """``<SYNTH_VERSION>-<hash of the generator's sources>``: a changed generator never reuses a stale cache."""
    import hashlib

    from nuplan_pidimt import synth

    h = hashlib.blake2b(digest_size=4)
    root = Path(synth.__file__).parent
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return f"{getattr(synth, 'SYNTH_VERSION', '0')}-{h.hexdigest()}"


def synthetic_benchmark(seed: int = DEFAULT_SYNTH_SEED, split: str = DEFAULT_SPLIT) -> Path:
    """The synthetic benchmark's folder, generated on first use (``nuplan_pidimt.synth.generate_benchmark``).

    ``split="gen"`` gives the generalisation split (held-out world families, :data:`GEN_SPLIT_SIZE` scenarios),
    generated on first use into a folder of its own so that the default benchmark stays quick to make."""
    from nuplan_pidimt import synth

    gen = split == "gen"
    out = cache_root() / (f"synth-{synth_cache_key()}-{seed}" + ("-gen" if gen else ""))
    marker = out / ".complete"
    if not marker.exists():
        generate = getattr(synth, "generate_benchmark", None)
        if generate is None:
            raise RuntimeError("nuplan_pidimt.synth.generate_benchmark is not available in this install")
        what = "generalisation split" if gen else "benchmark"
        print(f"nuplan: generating the synthetic {what} (seed {seed}) into {out} ...", flush=True)
        t0 = time.perf_counter()
        if gen:
            generate(str(out), seed, split_sizes={"gen": GEN_SPLIT_SIZE})
        else:
            generate(str(out), seed)
        marker.write_text(f"generated in {time.perf_counter() - t0:.1f} s\n")
    return out


def embedded_split(overrides: Sequence[str]) -> str:
    """The synthetic split the embedded default runs: ``val``, or ``X`` given ``scenario_filter=synth_X``."""
    for o in overrides:
        key, _, value = o.lstrip("+").partition("=")
        if key == "scenario_filter" and value.startswith("synth_"):
            return value[len("synth_"):]
    return DEFAULT_SPLIT


def _split_filter(root: Path, split: str) -> Tuple[List[str], Optional[str]]:
    """Hydra overrides selecting ``split`` of a synthetic benchmark folder: (overrides, extra search path).

    The generator writes ``config/scenario_builder/synth_<split>.yaml`` and ``config/scenario_filter/
    synth_<split>.yaml``; that ``config`` folder joins the search path. Without them (an older benchmark), the
    devkit's ``nuplan`` builder is pointed at the split and every tagged scenario is used.
    """
    cfg_dir = root / "config"
    builder = cfg_dir / "scenario_builder" / f"synth_{split}.yaml"
    scenario_filter = cfg_dir / "scenario_filter" / f"synth_{split}.yaml"
    if builder.is_file() and scenario_filter.is_file():
        return [f"scenario_builder=synth_{split}", f"scenario_filter=synth_{split}"], str(cfg_dir)
    data = root / "nuplan-v1.1" / "splits" / split
    return ["scenario_builder=nuplan", f"scenario_builder.data_root={data}",
            f"scenario_builder.map_root={root / 'maps'}",
            f"scenario_builder.sensor_root={root / 'nuplan-v1.1' / 'sensor_blobs'}",
            "scenario_filter=all_scenarios", "scenario_filter.expand_scenarios=false"], None


def embedded_default(overrides: List[str]) -> Tuple[List[str], Dict[str, str]]:
    """Overrides and environment of the embedded default (see the module docstring); unchanged when data is
    configured."""
    if os.environ.get("NUPLAN_DATA_ROOT") or _has(overrides, "scenario_builder"):
        return overrides, {}
    split = embedded_split(overrides)
    if split not in EMBEDDED_SPLITS:
        raise ValueError(f"nuplan: scenario_filter=synth_{split} is not a split of the embedded benchmark; "
                         f"expected one of {['synth_' + s for s in EMBEDDED_SPLITS]}")
    root = synthetic_benchmark(DEFAULT_SYNTH_SEED, split)
    env = {"NUPLAN_DATA_ROOT": str(root), "NUPLAN_MAPS_ROOT": str(root / "maps"), "NUPLAN_DATA_STORE": "local"}
    if not os.environ.get("NUPLAN_EXP_ROOT"):
        env["NUPLAN_EXP_ROOT"] = str(cache_root() / "exp")
    extra, search_dir = _split_filter(root, split)
    out = list(extra)
    if search_dir is not None and not _has(overrides, "hydra.searchpath"):
        out.append("hydra.searchpath=[pkg://nuplan.planning.script.config.common,"
                   f"pkg://nuplan.planning.script.experiments,file://{search_dir}]")
    if not _has(overrides, "planner", sub_keys=False):
        out.append("planner=pidimt")
    if not _has(overrides, "worker", sub_keys=False):
        out.append("worker=sequential")
    if not _has(overrides, "simulation", "observation", sub_keys=False):
        out.append("+simulation=closed_loop_nonreactive_agents")
    return out + list(overrides), env


def find_aggregator_parquets(overrides: Sequence[str], since_s: float) -> List[Path]:
    """Aggregator parquets written by this run: under ``output_dir`` when overridden, else those under
    ``$NUPLAN_EXP_ROOT`` modified after ``since_s`` (and inside the ``experiment_uid`` folder when one is set)."""
    roots: List[str] = []
    for o in overrides:
        if o.startswith("output_dir="):
            roots.append(o.split("=", 1)[1])
    if not roots:
        roots.append(os.environ.get("NUPLAN_EXP_ROOT", str(Path.home() / "nuplan" / "exp")))
    # with experiment_uid set, only that experiment's folder counts (runs sharing NUPLAN_EXP_ROOT stay apart)
    uid = next((o.split("=", 1)[1] for o in overrides if o.lstrip("+").startswith("experiment_uid=")), None)
    found: List[Path] = []
    for r in roots:
        for p in glob.glob(os.path.join(r, "**", "aggregator_metric", "*.parquet"), recursive=True):
            if os.path.getmtime(p) < since_s - 1.0:
                continue
            if uid is not None and uid not in Path(p).parts:
                continue
            found.append(Path(p))
    return sorted(found, key=lambda p: os.path.getmtime(p))


def summarize_aggregator(path: Path) -> str:
    """The ``final_score`` row of one aggregator parquet: CLS and the per-metric means, one per line."""
    import pandas as pd

    df = pd.read_parquet(path)
    rows = df[df["scenario"] == "final_score"] if "scenario" in df.columns else df.iloc[0:0]
    if rows.empty:
        return f"{path.name}: no final_score row"
    row = rows.iloc[0]
    skip = {"scenario", "log_name", "scenario_type", "planner_name", "aggregator_type", "score"}
    n = row["num_scenarios"] if "num_scenarios" in row else float("nan")
    n_text = str(int(n)) if n == n else "?"  # NaN != NaN
    lines = [f"{path.name}", f"  planner: {row.get('planner_name', '?')}   scenarios: {n_text}",
             f"  CLS (final score): {float(row['score']):.4f}"]
    for col in df.columns:
        if col in skip or col == "num_scenarios":
            continue
        try:
            lines.append(f"  {col:<45} {float(row[col]):.4f}")
        except (TypeError, ValueError):
            continue
    return "\n".join(lines)


def summarize_runner_report(path: Path) -> str:
    """Planner runtimes and failures from the devkit's ``runner_report.parquet`` (one row per simulation).

    The devkit stores per-simulation summaries only, so the figures are the median over simulations of each
    simulation's median / p90 per-step runtime (p90 comes from :class:`PiDiMTPlannerReport`).
    """
    import numpy as np
    import pandas as pd

    df = pd.read_parquet(path)
    lines = [f"{path.name}: {len(df)} simulations, {int((~df['succeeded']).sum())} failed"]
    for col, label in (("compute_trajectory_runtimes_median", "per-step runtime median"),
                       ("compute_trajectory_runtimes_p90", "per-step runtime p90"),
                       ("feature_building_runtimes_median", "feature building median"),
                       ("inference_runtimes_median", "inference median")):
        if col in df.columns:
            lines.append(f"  {label:<28} {1e3 * float(np.nanmedian(df[col].to_numpy(dtype=float))):8.1f} ms "
                         f"(median over simulations)")
    if "fallback_count" in df.columns:
        lines.append(f"  fallback steps               {int(np.nansum(df['fallback_count'].to_numpy(dtype=float)))}")
    return "\n".join(lines)


def _first_reason(error: Any) -> str:
    """The last non-empty line of a devkit ``error_message`` (a traceback): the exception and its message."""
    lines = [line.strip() for line in str(error or "").splitlines() if line.strip()]
    return lines[-1] if lines else "(no error message)"


def runner_failures(path: Path) -> Tuple[int, int, Optional[str]]:
    """(failed, total, first failure as ``scenario: reason``) of a devkit ``runner_report.parquet``."""
    import pandas as pd

    df = pd.read_parquet(path)
    if "succeeded" not in df.columns:
        return 0, len(df), None
    failed = df[~df["succeeded"].astype(bool)]
    if failed.empty:
        return 0, len(df), None
    row = failed.iloc[0]
    scenario = row["scenario_name"] if "scenario_name" in failed.columns else "?"
    return len(failed), len(df), f"{scenario}: {_first_reason(row.get('error_message'))}"


def find_runner_reports(overrides: Sequence[str], since_s: float) -> List[Path]:
    """``runner_report.parquet`` files written by this run (the same places as :func:`find_aggregator_parquets`)."""
    roots = [o.split("=", 1)[1] for o in overrides if o.startswith("output_dir=")]
    if not roots:
        roots.append(os.environ.get("NUPLAN_EXP_ROOT", str(Path.home() / "nuplan" / "exp")))
    uid = next((o.split("=", 1)[1] for o in overrides if o.lstrip("+").startswith("experiment_uid=")), None)
    found = []
    for r in roots:
        for p in glob.glob(os.path.join(r, "**", "runner_report.parquet"), recursive=True):
            if os.path.getmtime(p) >= since_s - 1.0 and (uid is None or uid in Path(p).parts):
                found.append(Path(p))
    return sorted(found, key=lambda p: os.path.getmtime(p))


@contextlib.contextmanager
def recording_runner_reports() -> Iterator[List[Path]]:
    """While active, the paths of the runner reports the devkit saves (``save_runner_reports``) are appended to
    the yielded list."""
    saved: List[Path] = []
    try:
        utils = importlib.import_module("nuplan.planning.script.utils")
    except ImportError:  # pragma: no cover - checked by main() before
        yield saved
        return
    original = utils.save_runner_reports

    def record(reports: Any, output_dir: Path, report_name: str) -> None:
        original(reports, output_dir, report_name)
        saved.append(Path(output_dir) / report_name)

    utils.save_runner_reports = record
    try:
        yield saved
    finally:
        utils.save_runner_reports = original


def _simulation_config_dir() -> Optional[Path]:
    """The devkit's ``config/simulation`` folder (as ``run_simulation`` finds it), without importing the script."""
    if os.environ.get("NUPLAN_HYDRA_CONFIG_PATH"):
        return None  # a custom config tree: left to the devkit
    spec = importlib.util.find_spec("nuplan.planning.script")
    if spec is None or not spec.submodule_search_locations:
        return None
    path = Path(list(spec.submodule_search_locations)[0]) / "config" / "simulation"
    return path if path.is_dir() else None


def preflight_simulation(overrides: Sequence[str]) -> Optional[str]:
    """Check every ``PiDiMTPlanner`` of the simulation config ``overrides`` compose to, before any simulation
    (:func:`nuplan_pidimt.nuplan.planner.check_planner_setup`: settings, device, checkpoint). Returns the
    problem (naming the planner) or None. A config that does not compose is left to the devkit to report."""
    config_dir = _simulation_config_dir()
    if config_dir is None:
        return None
    try:
        from hydra import compose, initialize_config_dir
        from omegaconf import OmegaConf

        with initialize_config_dir(config_dir=str(config_dir), version_base=None):
            cfg = compose("default_simulation", overrides=[o for o in overrides if not o.startswith("-")])
        planners = OmegaConf.to_container(cfg.planner, resolve=True) if "planner" in cfg else {}
    except Exception:  # noqa: BLE001 - the devkit itself reports what is wrong with the overrides
        return None
    from nuplan_pidimt.nuplan.planner import check_planner_setup

    for name, node in (planners or {}).items():
        if not isinstance(node, dict) or node.get("_target_") != PLANNER_TARGET:
            continue
        kwargs = {k: v for k, v in node.items() if not k.startswith("_")}
        try:
            check_planner_setup(**kwargs)
        except Exception as e:  # noqa: BLE001 - whatever initialize() would fail on, reported up front
            return f"planner.{name} cannot run ({type(e).__name__}): {e}"
    return None


def finish_simulation(code: int, overrides: Sequence[str], start_s: float, reports: Sequence[Path]) -> int:
    """After ``run_simulation``: print the score and runtimes; the exit code (see the module docstring)."""
    if code != 0:
        print(f"nuplan: run_simulation failed (exit code {code}); see the log above", file=sys.stderr)
        return code
    parquets = find_aggregator_parquets(overrides, start_s)
    if parquets:
        print("\n=== closed-loop score (devkit aggregator) ===")
        for p in parquets:
            print(summarize_aggregator(p))
    report: Optional[Path] = next((p for p in reversed(list(reports)) if p.is_file()), None)
    if report is None:
        found = find_runner_reports(overrides, start_s)
        report = found[-1] if found else None
    if report is not None:
        print(summarize_runner_report(report))
        failed, total, first = runner_failures(report)
        if failed:
            print(f"nuplan: {failed} of {total} simulations failed; first: {first} (full tracebacks in the log "
                  f"above and in {report})", file=sys.stderr)
            return 1
    if not parquets:
        if any(o.lstrip("+").lower() in ("run_metric=false", "run_metric=0") for o in overrides):
            print("nuplan: no score (run_metric=false)")
            return 0
        where = "no runner report found either" if report is None else "the simulations succeeded"
        print(f"nuplan: no score was produced: no aggregator parquet found for this run ({where}; "
              f"run_metric=false turns metrics off on purpose)", file=sys.stderr)
        return 1
    return 0


def run_script(name: str, overrides: List[str]) -> int:
    """Run a devkit hydra script's ``main`` with ``overrides`` as its command line; returns its exit code."""
    module = importlib.import_module(SCRIPTS[name])
    argv_saved = sys.argv
    sys.argv = [module.__file__ or name] + list(overrides)
    try:
        module.main()
    except SystemExit as e:  # hydra exits on errors (and argparse on --help)
        return int(e.code) if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = argv_saved
    return 0


def run_submission_planner(overrides: List[str]) -> int:
    """``nuplan run_submission_planner``: start-up checks, then the devkit's script until SIGTERM / SIGINT."""
    from nuplan_pidimt.nuplan import submission

    try:
        import nuplan.planning.script  # noqa: F401
    except ImportError:
        print(DEVKIT_MISSING.format(python=sys.executable), file=sys.stderr)
        return 2
    overrides = submission.submission_overrides(overrides, os.environ)
    if not any(o in submission.INFO_FLAGS for o in overrides):
        problem = submission.preflight_submission(overrides, _simulation_config_dir())
        if problem is not None:
            print(f"nuplan: {problem}\nnuplan: the submission planner was not started", file=sys.stderr)
            return 2
    with submission.clean_shutdown():
        return run_script(submission.SCRIPT, overrides)


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, overrides = argv[0], argv[1:]
    if name not in SCRIPTS:
        print(f"nuplan: unknown script {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    from nuplan_pidimt.nuplan import submission

    os.environ.update(submission.protobuf_environment(name, overrides, os.environ))  # before protobuf is imported
    if name == submission.SCRIPT:
        return run_submission_planner(overrides)
    try:
        import nuplan.planning.script  # noqa: F401
    except ImportError:
        print(DEVKIT_MISSING.format(python=sys.executable), file=sys.stderr)
        return 2
    env: Dict[str, str] = {}
    if name == "run_simulation":
        try:
            overrides, env = embedded_default(overrides)
        except ValueError as e:
            print(str(e), file=sys.stderr)
            return 2
    os.environ.update(env)
    simulating = name == "run_simulation" and not any(o in ("--help", "-h", "--cfg", "-c", "--info")
                                                      for o in overrides)
    if simulating:
        problem = preflight_simulation(overrides)
        if problem is not None:
            print(f"nuplan: {problem}\nnuplan: no simulation was started", file=sys.stderr)
            return 2
    start = time.time()
    with recording_runner_reports() as reports:
        code = run_script(name, overrides)
    if simulating:
        return finish_simulation(code, overrides, start, reports)
    return code


if __name__ == "__main__":
    sys.exit(main())
