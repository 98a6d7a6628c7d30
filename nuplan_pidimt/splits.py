"""``pidimt splits``: the per-user registry of benchmark scenario filters (Val14, Test14-hard, Test14-random, ...).

The published split definitions live in other projects (tuplan_garage, planTF, Diffusion Planner), so this
package does not ship them. ``pidimt splits import FILE...`` reads a scenario-filter YAML from the user's own
checkout, checks it, and writes a normalised copy to ``<registry>/scenario_filter/<name>.yaml``. The hydra
search-path plugin (``hydra_plugins/pidimt_searchpath``) puts ``<registry>`` on every hydra app's search path
ahead of this package's configs, so ``scenario_filter=val14`` then works in every devkit script.

``<registry>`` is ``$NUPLAN_PIDIMT_CONFIG_DIR``, else ``$XDG_CONFIG_HOME/nuplan_pidimt``, else
``~/.config/nuplan_pidimt``. Before an import, ``scenario_filter=val14`` / ``test14_hard`` resolve to the
placeholders in ``config_pkg/scenario_filter/``, which fail with the command to run. Test14-random is
parameters only (no token list): the package ships that definition (``config_pkg/scenario_filter/
test14_random.yaml``); importing planTF's file checks it and registers it like the others.

Commands::

    pidimt splits import FILE... [--name NAME] [--log-names resolve|drop]
    pidimt splits list
    pidimt splits remove NAME

Exit codes: 0 on success, 1 when a file is rejected (nothing is written for it), 2 for usage errors.
"""
from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

REGISTRY_ENV = "NUPLAN_PIDIMT_CONFIG_DIR"
MANIFEST_NAME = "splits.json"
FILTER_GROUP = "scenario_filter"
SCENARIO_FILTER_TARGET = "nuplan.planning.scenario_builder.scenario_filter.ScenarioFilter"
NOT_IMPORTED_RESOLVER = "pidimt_split_not_imported"

# nuplan.planning.scenario_builder.scenario_filter.ScenarioFilter (devkit v1.2.2): required fields, then optional
REQUIRED_FIELDS = ("scenario_types", "scenario_tokens", "log_names", "map_names", "num_scenarios_per_type",
                   "limit_total_scenarios", "timestamp_threshold_s", "ego_displacement_minimum_m",
                   "expand_scenarios", "remove_invalid_goals", "shuffle")
OPTIONAL_FIELDS = ("ego_start_speed_threshold", "ego_stop_speed_threshold", "speed_noise_tolerance",
                   "token_set_path", "fraction_in_token_set_threshold", "ego_route_radius")
FIELDS = REQUIRED_FIELDS + OPTIONAL_FIELDS
# the devkit's own scenario_filter options: a registered file of the same name would never be found
DEVKIT_FILTER_NAMES = ("all_scenarios", "closed_loop_few_training_scenario", "few_training_scenarios",
                       "nuplan_challenge_scenarios", "one_continuous_log", "one_hand_picked_scenario",
                       "one_of_each_scenario_type", "one_percent_of_lv_strip_scenarios", "simulation_test_split",
                       "training_scenarios")
TOKEN_RE = re.compile(r"^[0-9a-f]{16}$")
NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
SPLITTER_RE = re.compile(r"^\$\{splitter\.log_splits\.(\w+)\}$")


class SplitError(ValueError):
    """A scenario-filter file that cannot be registered (the message says why and what to do)."""


@dataclass(frozen=True)
class KnownSplit:
    """A benchmark split of Table 1 and what its published definition must contain."""

    name: str
    title: str
    tokens: Optional[int]  # number of scenario tokens (None: parameters only)
    num_types: int
    builder: str  # the devkit scenario builder it runs with
    db_split: str  # the nuPlan folder holding its logs: nuplan-v1.1/splits/<db_split>
    max_scenarios: int  # scenarios a full run simulates at most
    num_scenarios_per_type: Optional[int] = None  # checked when set (parameters-only splits)
    timestamp_threshold_s: Optional[float] = None  # checked when set (parameters-only splits)
    shipped: bool = False  # the package ships the definition itself
    sources: str = ""


KNOWN_SPLITS: Dict[str, KnownSplit] = {
    "val14": KnownSplit("val14", "Val14", 1118, 14, "nuplan", "val", 1118,
                        sources="tuplan_garage .../scenario_filter/val14_split.yaml (also planTF / Diffusion "
                                "Planner val14.yaml)"),
    "test14_hard": KnownSplit("test14_hard", "Test14-hard", 272, 14, "nuplan_challenge", "test", 272,
                              sources="planTF config/scenario_filter/test14-hard.yaml (also Diffusion Planner)"),
    "test14_random": KnownSplit("test14_random", "Test14-random", None, 14, "nuplan_challenge", "test", 280,
                                num_scenarios_per_type=20, timestamp_threshold_s=15.0, shipped=True,
                                sources="planTF config/scenario_filter/test14-random.yaml (parameters only)"),
}


def registry_dir() -> Path:
    """The per-user registry folder (a hydra config root: ``<it>/scenario_filter/<name>.yaml``)."""
    env = os.environ.get(REGISTRY_ENV)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base).expanduser() / "nuplan_pidimt"


def registered_path(name: str, root: Optional[Path] = None) -> Path:
    return (root or registry_dir()) / FILTER_GROUP / f"{name}.yaml"


def is_registered(name: str, root: Optional[Path] = None) -> bool:
    return registered_path(name, root).is_file()


def not_imported_message(name: str) -> str:
    split = KNOWN_SPLITS.get(name)
    title = split.title if split else name
    source = f" (from {split.sources})" if split and split.sources else ""
    return (f"scenario_filter={name}: {title} is not registered on this machine. Register the published "
            f"scenario-filter file{source} from your own checkout with\n"
            f"    pidimt splits import /path/to/<its file>.yaml{'' if split else f' --name {name}'}\n"
            f"(it is written to {registered_path(name)}; set ${REGISTRY_ENV} to use another folder). "
            f"`pidimt splits list` shows what is registered.")


class SplitNotImported(RuntimeError):
    pass


def split_not_imported(name: str = "?", **_: Any) -> None:
    """``_target_`` and resolver of the placeholder filters: always raises with :func:`not_imported_message`."""
    raise SplitNotImported(not_imported_message(str(name)))


def register_resolver() -> None:
    """Register the ``${pidimt_split_not_imported:NAME}`` resolver the placeholders use (idempotent)."""
    from omegaconf import OmegaConf

    if not OmegaConf.has_resolver(NOT_IMPORTED_RESOLVER):
        OmegaConf.register_new_resolver(NOT_IMPORTED_RESOLVER, split_not_imported)


# ----------------------------------------------------------------------------------------------- reading a file
def detect_name(path: Path) -> Optional[str]:
    """The known split a file name refers to (``val14_split.yaml`` -> ``val14``, ``test14-hard.yaml`` ->
    ``test14_hard``), else None."""
    stem = path.name.lower().replace("-", "_")
    for name in ("test14_hard", "test14_random", "val14"):
        if name in stem:
            return name
    return None


def _devkit_log_split(split: str) -> Optional[List[str]]:
    """``log_splits.<split>`` of the devkit's ``splitter/nuplan.yaml`` (None without the devkit)."""
    import importlib.util

    import yaml

    spec = importlib.util.find_spec("nuplan")
    if spec is None or not spec.submodule_search_locations:
        return None
    for base in spec.submodule_search_locations:
        f = Path(base) / "planning" / "script" / "config" / "common" / "splitter" / "nuplan.yaml"
        if f.is_file():
            loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
            data = yaml.load(f.read_text(), Loader=loader) or {}
            logs = (data.get("log_splits") or {}).get(split)
            if logs is None:
                raise SplitError(f"the devkit's splitter ({f}) has no log_splits.{split}")
            return [str(x) for x in logs]
    return None


def _find_interpolations(value: Any, where: str) -> List[Tuple[str, str]]:
    if isinstance(value, str) and "${" in value:
        return [(where, value)]
    if isinstance(value, list):
        return [x for i, v in enumerate(value) for x in _find_interpolations(v, f"{where}[{i}]")]
    if isinstance(value, dict):
        return [x for k, v in value.items() for x in _find_interpolations(v, f"{where}.{k}")]
    return []


def _tokens(raw_value: Any, where: str) -> Optional[List[Any]]:
    """The token list as written (read with YAML's BaseLoader: a token such as 0123456701234567 stays a string
    instead of becoming an octal int)."""
    if raw_value in (None, "null", "~", ""):
        return None
    if not isinstance(raw_value, list):
        raise SplitError(f"{where}: scenario_tokens must be a list of 16-hex-digit tokens, got {raw_value!r}")
    out: List[Any] = []
    bad = []
    for t in raw_value:
        if isinstance(t, str) and TOKEN_RE.match(t):
            out.append(t)
        elif isinstance(t, list) and len(t) == 2 and all(isinstance(x, str) for x in t) and TOKEN_RE.match(t[1]):
            out.append([t[0], t[1]])  # (log_name, token)
        else:
            bad.append(t)
    if bad:
        raise SplitError(f"{where}: {len(bad)} scenario_tokens entries are not 16-hex-digit tokens (or [log, token] "
                         f"pairs), e.g. {bad[:3]!r}")
    dup = len(out) - len({str(t) for t in out})
    if dup:
        raise SplitError(f"{where}: scenario_tokens lists {dup} token(s) twice")
    return out


def load_filter(path: Path, log_names: str = "resolve") -> Tuple[Dict[str, Any], List[str]]:
    """Read and check one scenario-filter YAML: (normalised filter, notes). Raises :class:`SplitError`."""
    data, raw = _read_filter_yaml(path)
    _check_filter_fields(path, data)
    notes: List[str] = []
    out: Dict[str, Any] = {"_target_": SCENARIO_FILTER_TARGET, "_convert_": "all"}
    for key in FIELDS:
        if key not in data:
            continue
        value = data[key]
        if key == "scenario_tokens":
            value = _tokens(raw.get(key), f"{path}: scenario_tokens")
        elif key == "log_names" and isinstance(value, str):
            value = _splitter_log_names(path, value, log_names, notes)
        else:
            _check_field_type(path, key, value)
        out[key] = value
    left = _find_interpolations(out, "filter")
    if left:
        where, what = left[0]
        raise SplitError(f"{path}: cannot resolve the interpolation {what!r} ({where.split('.', 1)[-1]}); replace it "
                         f"with its value in a copy of the file")
    return out, notes


def _read_filter_yaml(path: Path) -> Tuple[Any, Any]:
    """The file read twice: with YAML's safe loader and with its BaseLoader (every scalar a string)."""
    import yaml

    if not path.is_file():
        raise SplitError(f"{path}: no such file")
    text = path.read_text()
    try:
        data = yaml.safe_load(text)
        raw = yaml.load(text, Loader=yaml.BaseLoader)
    except yaml.YAMLError as exc:
        raise SplitError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    return data, raw


def _check_filter_fields(path: Path, data: Any) -> None:
    """A mapping with the ScenarioFilter ``_target_``, its required fields and no unknown one."""
    if not isinstance(data, dict):
        raise SplitError(f"{path}: not a mapping; a scenario filter is a YAML mapping with "
                         f"_target_: {SCENARIO_FILTER_TARGET}")
    if data.get("_target_") != SCENARIO_FILTER_TARGET:
        raise SplitError(f"{path}: _target_ is {data.get('_target_')!r}, not {SCENARIO_FILTER_TARGET}: is this a "
                         f"devkit scenario-filter file?")
    unknown = sorted(k for k in data if k not in FIELDS and k not in ("_target_", "_convert_"))
    if unknown:
        raise SplitError(f"{path}: unknown ScenarioFilter field(s) {unknown} (devkit v1.2.2 fields: {list(FIELDS)})")
    missing = [k for k in REQUIRED_FIELDS if k not in data]
    if missing:
        raise SplitError(f"{path}: missing ScenarioFilter field(s) {missing}")


def _splitter_log_names(path: Path, value: str, log_names: str, notes: List[str]) -> Optional[List[str]]:
    """``log_names: ${splitter.log_splits.X}`` resolved from the devkit's splitter (``log_names="resolve"``, when
    the devkit is installed) or dropped (None); a note on which is added to ``notes``."""
    m = SPLITTER_RE.match(value.strip())
    if not m:
        raise SplitError(f"{path}: log_names is {value!r}: only a list, null or ${{splitter.log_splits.X}} "
                         f"can be read")
    logs = _devkit_log_split(m.group(1)) if log_names == "resolve" else None
    if logs is None:
        why = "--log-names drop" if log_names != "resolve" else "the devkit is not installed"
        notes.append(f"log_names {value} dropped ({why}): the tokens select the scenarios either way")
    else:
        notes.append(f"log_names {value} resolved from the devkit's splitter: {len(logs)} logs")
    return logs


def _check_field_type(path: Path, key: str, value: Any) -> None:
    """Name lists are lists of strings, flags booleans, ``num_scenarios_per_type`` an integer (each or null)."""
    if key in ("scenario_types", "log_names", "map_names") and value is not None:
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise SplitError(f"{path}: {key} must be a list of names or null, got {value!r}")
    elif key in ("expand_scenarios", "remove_invalid_goals", "shuffle") and value is not None:
        if not isinstance(value, bool):
            raise SplitError(f"{path}: {key} must be true/false, got {value!r}")
    elif key == "num_scenarios_per_type" and value is not None and not isinstance(value, int):
        raise SplitError(f"{path}: num_scenarios_per_type must be an integer or null, got {value!r}")


def check_known(name: str, flt: Dict[str, Any], path: Path) -> None:
    """The published split's counts and parameters (:data:`KNOWN_SPLITS`); raises :class:`SplitError`."""
    split = KNOWN_SPLITS.get(name)
    if split is None:
        return
    hint = " (register a different filter under another name with --name)"
    types = flt.get("scenario_types") or []
    if len(types) != split.num_types:
        raise SplitError(f"{path}: {split.title} has {split.num_types} scenario types, this file {len(types)}{hint}")
    tokens = flt.get("scenario_tokens")
    if split.tokens is None:
        if tokens:
            raise SplitError(f"{path}: {split.title} is parameters only, this file lists {len(tokens)} tokens{hint}")
        for key in ("num_scenarios_per_type", "timestamp_threshold_s"):
            want = getattr(split, key)
            if want is not None and flt.get(key) != want:
                raise SplitError(f"{path}: {split.title} has {key}: {want:g}, this file {flt.get(key)!r}{hint}")
        if flt.get("shuffle"):
            raise SplitError(f"{path}: {split.title} does not shuffle, this file has shuffle: true{hint}")
    elif len(tokens or []) != split.tokens:
        raise SplitError(f"{path}: {split.title} has {split.tokens} scenario tokens, this file "
                         f"{len(tokens or [])}{hint}")


# ----------------------------------------------------------------------------------------------- writing
class _Quoted(str):
    pass


def _dump(flt: Dict[str, Any]) -> str:
    import yaml

    class Dumper(yaml.SafeDumper):
        pass

    Dumper.add_representer(_Quoted, lambda d, s: d.represent_scalar("tag:yaml.org,2002:str", str(s), style="'"))

    def quote(v: Any) -> Any:  # every name / token quoted: hydra's YAML reads 1234e5678... as a float
        if isinstance(v, list):
            return [quote(x) for x in v]
        return _Quoted(v) if isinstance(v, str) else v

    body = {k: (quote(v) if isinstance(v, list) else v) for k, v in flt.items()}
    return yaml.dump(body, Dumper=Dumper, sort_keys=False, default_flow_style=False, width=1000)


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_manifest(root: Optional[Path] = None) -> Dict[str, Any]:
    f = (root or registry_dir()) / MANIFEST_NAME
    try:
        return json.loads(f.read_text())
    except (OSError, ValueError):
        return {}


def register(path: Path, name: Optional[str] = None, log_names: str = "resolve",
             root: Optional[Path] = None) -> Dict[str, Any]:
    """Check ``path`` and write it to the registry as ``name``; returns its manifest entry."""
    path = Path(path).expanduser().resolve()
    root = root or registry_dir()
    name = name or detect_name(path)
    if name is None:
        raise SplitError(f"{path}: not a known split by its file name (val14, test14-hard, test14-random); give the "
                         f"name to register it under with --name")
    if not NAME_RE.match(name):
        raise SplitError(f"--name {name!r}: use lower-case letters, digits and '_' (a hydra option name)")
    if name in DEVKIT_FILTER_NAMES:
        raise SplitError(f"--name {name!r} is one of the devkit's own scenario filters, which hydra finds first")
    flt, notes = load_filter(path, log_names=log_names)
    check_known(name, flt, path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    tokens = flt.get("scenario_tokens")
    entry = {"name": name, "source": str(path), "source_sha256": digest,
             "imported_at": datetime.datetime.now().isoformat(timespec="seconds"),
             "tokens": None if tokens is None else len(tokens), "scenario_types": len(flt.get("scenario_types") or []),
             "log_names": None if flt.get("log_names") is None else len(flt["log_names"]), "notes": notes}
    split = KNOWN_SPLITS.get(name)
    header = [f"# Registered by `pidimt splits import` on {entry['imported_at']}: scenario_filter={name}"
              + (f" ({split.title})" if split else ""),
              f"# from {path}", f"# (sha256 {digest}). Re-import to change it; do not edit by hand."]
    header += [f"# {n}" for n in notes]
    _atomic_write(registered_path(name, root), "\n".join(header) + "\n" + _dump(flt))
    manifest = read_manifest(root)
    manifest[name] = entry
    _atomic_write(root / MANIFEST_NAME, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return entry


def remove(name: str, root: Optional[Path] = None) -> bool:
    root = root or registry_dir()
    f = registered_path(name, root)
    manifest = read_manifest(root)
    found = f.is_file() or name in manifest
    if f.is_file():
        f.unlink()
    if name in manifest:
        del manifest[name]
        _atomic_write(root / MANIFEST_NAME, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return found


def describe(root: Optional[Path] = None) -> List[str]:
    root = root or registry_dir()
    manifest = read_manifest(root)
    lines = [f"registry: {root / FILTER_GROUP} (on hydra's search path through hydra_plugins/pidimt_searchpath)"]
    names = list(KNOWN_SPLITS) + sorted(n for n in manifest if n not in KNOWN_SPLITS)
    extra = sorted(p.stem for p in (root / FILTER_GROUP).glob("*.yaml") if p.stem not in names)
    for name in names + extra:
        entry = manifest.get(name)
        split = KNOWN_SPLITS.get(name)
        if is_registered(name, root):
            what = (f"{entry['tokens']} tokens" if entry and entry.get("tokens") is not None else "parameters only")
            src = f" from {entry['source']}" if entry else ""
            lines.append(f"  {name:<14} registered: {what}{src}")
        elif split and split.shipped:
            lines.append(f"  {name:<14} shipped definition (parameters only); import planTF's file to check it")
        else:
            lines.append(f"  {name:<14} NOT registered: pidimt splits import /path/to/"
                         f"{'<' + split.sources.split()[0] + ' file>' if split else '<file>'}.yaml")
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="pidimt splits", description="The per-user registry of benchmark "
                                     "scenario filters (scenario_filter=val14 / test14_hard / test14_random).")
    sub = parser.add_subparsers(dest="command")
    p_imp = sub.add_parser("import", help="check scenario-filter YAMLs and register them")
    p_imp.add_argument("files", nargs="+", type=Path)
    p_imp.add_argument("--name", help="register under this name (default: the known split its file name names)")
    p_imp.add_argument("--log-names", choices=("resolve", "drop"), default="resolve",
                       help="${splitter.log_splits.X}: resolve from the devkit's splitter (default) or drop")
    sub.add_parser("list", help="what is registered, and where")
    p_rm = sub.add_parser("remove", help="unregister a split")
    p_rm.add_argument("name")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.command is None:
        parser.print_help()
        return 2
    if args.command == "list":
        print("\n".join(describe()))
        return 0
    if args.command == "remove":
        if remove(args.name):
            print(f"removed scenario_filter={args.name} from {registry_dir() / FILTER_GROUP}")
            return 0
        print(f"pidimt splits: {args.name!r} is not registered", file=sys.stderr)
        return 1
    if args.name and len(args.files) > 1:
        print("pidimt splits import: --name takes one file", file=sys.stderr)
        return 2
    code = 0
    for f in args.files:
        try:
            entry = register(f, name=args.name, log_names=args.log_names)
        except SplitError as exc:
            print(f"pidimt splits import: rejected {exc}", file=sys.stderr)
            code = 1
            continue
        what = f"{entry['tokens']} scenario tokens" if entry["tokens"] is not None else "parameters only"
        print(f"registered scenario_filter={entry['name']}: {what}, {entry['scenario_types']} scenario types -> "
              f"{registered_path(entry['name'])}")
        for n in entry["notes"]:
            print(f"  note: {n}")
    if code == 0:
        print("use it in any devkit script: scenario_filter=<name> (e.g. nuplan run_simulation scenario_filter=val14 "
              "...), or `pidimt table`")
    return code


if __name__ == "__main__":
    sys.exit(main())
