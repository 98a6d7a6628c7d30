"""`pidimt splits`: registering the published benchmark filters, their checks, and hydra finding them."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import yaml

from nuplan_pidimt import splits
from nuplan_pidimt.splits import SplitError, register

BENCH = Path(__file__).resolve().parents[2] / "shared" / "benchmarks"
FILES = {"val14": BENCH / "val14_split.tuplan_garage.yaml", "test14_hard": BENCH / "test14-hard.planTF.yaml",
         "test14_random": BENCH / "test14-random.planTF.yaml"}
needs_files = pytest.mark.skipif(not all(f.is_file() for f in FILES.values()),
                                 reason=f"published split files not in {BENCH}")
PACKAGE_FILTERS = Path(splits.__file__).resolve().parent / "config_pkg" / "scenario_filter"


@pytest.fixture
def registry(tmp_path, monkeypatch):
    root = tmp_path / "registry"
    monkeypatch.setenv(splits.REGISTRY_ENV, str(root))
    return root


def _raw_tokens(path: Path):
    return yaml.load(path.read_text(), Loader=yaml.BaseLoader)["scenario_tokens"]


@needs_files
def test_import_the_three_published_files(registry, capsys) -> None:
    assert splits.main(["import"] + [str(f) for f in FILES.values()]) == 0
    out = capsys.readouterr().out
    assert "scenario_filter=val14: 1118 scenario tokens" in out
    assert "scenario_filter=test14_hard: 272 scenario tokens" in out
    assert "scenario_filter=test14_random: parameters only" in out
    assert str(registry / "scenario_filter") in out
    for name in FILES:
        assert (registry / "scenario_filter" / f"{name}.yaml").is_file()
    val = yaml.safe_load((registry / "scenario_filter" / "val14.yaml").read_text())
    assert val["scenario_tokens"] == _raw_tokens(FILES["val14"]) and len(val["scenario_tokens"]) == 1118
    assert "${" not in str(val["log_names"])  # the splitter interpolation is resolved or dropped
    assert val["num_scenarios_per_type"] == 100 and val["timestamp_threshold_s"] == 15
    hard = yaml.safe_load((registry / "scenario_filter" / "test14_hard.yaml").read_text())
    assert hard["scenario_tokens"] == _raw_tokens(FILES["test14_hard"]) and len(hard["scenario_tokens"]) == 272
    rnd = yaml.safe_load((registry / "scenario_filter" / "test14_random.yaml").read_text())
    assert rnd["scenario_tokens"] is None and rnd["num_scenarios_per_type"] == 20 and rnd["shuffle"] is False
    assert rnd["timestamp_threshold_s"] == 15 and len(rnd["scenario_types"]) == 14
    manifest = splits.read_manifest()
    assert manifest["val14"]["tokens"] == 1118 and manifest["test14_hard"]["tokens"] == 272
    assert manifest["test14_random"]["tokens"] is None
    assert splits.main(["list"]) == 0
    listing = capsys.readouterr().out
    assert "val14          registered: 1118 tokens" in listing


@needs_files
def test_written_tokens_survive_hydras_yaml(registry, tmp_path) -> None:
    """Every token is quoted: OmegaConf reads an unquoted 1234e5678... as a float, 0123... as an int."""
    omegaconf = pytest.importorskip("omegaconf")
    src = yaml.safe_load(FILES["test14_hard"].read_text())
    tokens = ["1234567812345678", "0123456701234567", "12345678e1234567"] + _raw_tokens(FILES["test14_hard"])[3:]
    text = FILES["test14_hard"].read_text()
    for old, new in zip(_raw_tokens(FILES["test14_hard"])[:3], tokens[:3]):
        text = text.replace(f'"{old}"', new).replace(f"- {old}\n", f"- {new}\n")
    f = tmp_path / "test14-hard.yaml"
    f.write_text(text)
    assert len(src["scenario_tokens"]) == 272
    register(f)
    loaded = omegaconf.OmegaConf.load(registry / "scenario_filter" / "test14_hard.yaml")
    assert list(loaded.scenario_tokens) == tokens


def test_shipped_test14_random_matches_the_published_parameters(registry) -> None:
    flt, _ = splits.load_filter(PACKAGE_FILTERS / "test14_random.yaml")
    splits.check_known("test14_random", flt, PACKAGE_FILTERS / "test14_random.yaml")
    if FILES["test14_random"].is_file():
        published, _ = splits.load_filter(FILES["test14_random"])
        assert sorted(published["scenario_types"]) == sorted(flt["scenario_types"])
        for key in splits.REQUIRED_FIELDS:
            if key != "scenario_types":
                assert published[key] == flt[key], key


def test_the_package_ships_no_token_list() -> None:
    for f in PACKAGE_FILTERS.glob("*.yaml"):
        data = yaml.safe_load(f.read_text())
        assert not data.get("scenario_tokens"), f


@pytest.mark.parametrize("text, match", [
    ("a: [1, 2\n", "not valid YAML"),
    ("- 1\n- 2\n", "not a mapping"),
    ("_target_: some.Other\nscenario_types: null\n", "is this a devkit scenario-filter file"),
])
def test_bad_files_are_rejected(registry, tmp_path, text, match) -> None:
    f = tmp_path / "val14.yaml"
    f.write_text(text)
    with pytest.raises(SplitError, match=match):
        register(f)
    assert not (registry / "scenario_filter" / "val14.yaml").exists()


def _filter_text(**changes) -> str:
    base = yaml.safe_load((PACKAGE_FILTERS / "test14_random.yaml").read_text())
    base.update(changes)
    return yaml.safe_dump(base, sort_keys=False)


def test_unknown_field_missing_field_bad_token(registry, tmp_path) -> None:
    f = tmp_path / "mine.yaml"
    f.write_text(_filter_text(colour="red"))
    with pytest.raises(SplitError, match="unknown ScenarioFilter field.*colour"):
        register(f, name="mine")
    data = yaml.safe_load(_filter_text())
    del data["shuffle"]
    f.write_text(yaml.safe_dump(data))
    with pytest.raises(SplitError, match="missing ScenarioFilter field.*shuffle"):
        register(f, name="mine")
    f.write_text(_filter_text(scenario_tokens=["abc", "0123456789abcdef"]))
    with pytest.raises(SplitError, match="not 16-hex-digit tokens"):
        register(f, name="mine")
    f.write_text(_filter_text(scenario_tokens=["0123456789abcdef"] * 2))
    with pytest.raises(SplitError, match="twice"):
        register(f, name="mine")
    f.write_text(_filter_text(map_names="${oc.env:MAPS}"))
    with pytest.raises(SplitError, match="map_names must be a list"):
        register(f, name="mine")
    f.write_text(_filter_text(log_names="${foo.bar}"))
    with pytest.raises(SplitError, match="log_names"):
        register(f, name="mine")


def test_names(registry, tmp_path, capsys) -> None:
    f = tmp_path / "my_filter.yaml"
    f.write_text(_filter_text(scenario_tokens=["0123456789abcdef"], num_scenarios_per_type=None))
    with pytest.raises(SplitError, match="give the name to register it under with --name"):
        register(f)
    with pytest.raises(SplitError, match="lower-case"):
        register(f, name="My-Filter")
    with pytest.raises(SplitError, match="devkit's own"):
        register(f, name="all_scenarios")
    assert splits.main(["import", str(f), "--name", "one_token"]) == 0
    assert "one_token: 1 scenario tokens" in capsys.readouterr().out
    assert splits.is_registered("one_token")
    assert splits.main(["import", str(f)]) == 1
    assert "rejected" in capsys.readouterr().err
    assert splits.main(["remove", "one_token"]) == 0 and not splits.is_registered("one_token")
    assert splits.main(["remove", "one_token"]) == 1


@needs_files
def test_counts_of_known_splits_are_checked(registry, tmp_path) -> None:
    text = FILES["val14"].read_text()
    first = _raw_tokens(FILES["val14"])[0]
    f = tmp_path / "val14_split.yaml"
    f.write_text(text.replace(f"  - '{first}'\n", "", 1))
    with pytest.raises(SplitError, match="Val14 has 1118 scenario tokens, this file 1117"):
        register(f)
    with pytest.raises(SplitError, match="Test14-hard has 272"):
        register(FILES["val14"], name="test14_hard")
    with pytest.raises(SplitError, match="parameters only"):
        register(FILES["test14_hard"], name="test14_random")
    f2 = tmp_path / "test14-random.yaml"
    f2.write_text(FILES["test14_random"].read_text().replace("num_scenarios_per_type: 20", "num_scenarios_per_type: 5"))
    with pytest.raises(SplitError, match="num_scenarios_per_type: 20"):
        register(f2)
    # the same tokens under a name of the user's own are fine
    assert register(f, name="val14_minus_one")["tokens"] == 1117


@needs_files
def test_log_names_drop(registry) -> None:
    entry = register(FILES["val14"], log_names="drop")
    assert entry["log_names"] is None and "dropped" in entry["notes"][0]
    assert yaml.safe_load(splits.registered_path("val14").read_text())["log_names"] is None


# ----------------------------------------------------------------------------------------------- with the devkit
def _compose_filter(name: str):
    """The devkit's simulation config with ``scenario_filter=<name>``, as every devkit script composes it."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    import nuplan.planning.script as script

    cfg_dir = os.path.join(os.path.dirname(script.__file__), "config", "simulation")
    with initialize_config_dir(config_dir=cfg_dir, version_base=None):
        cfg = compose("default_simulation", overrides=[f"scenario_filter={name}", "planner=idm_planner",
                                                       "+simulation=closed_loop_nonreactive_agents"])
    return OmegaConf.to_container(cfg.scenario_filter, resolve=True)


@pytest.mark.devkit
def test_unregistered_split_fails_with_the_import_command(registry) -> None:
    pytest.importorskip("nuplan")
    from hydra.utils import instantiate

    with pytest.raises(Exception, match=r"Val14 is not registered(.|\n)*pidimt splits import"):
        _compose_filter("val14")
    with pytest.raises(Exception, match="Test14-hard is not registered"):
        instantiate({"_target_": "nuplan_pidimt.splits.split_not_imported", "name": "test14_hard"})
    assert _compose_filter("test14_random")["num_scenarios_per_type"] == 20  # shipped


@pytest.mark.devkit
@needs_files
def test_registered_splits_compose_and_the_builder_accepts_them(registry, tmp_path_factory) -> None:
    pytest.importorskip("nuplan")
    from hydra.utils import instantiate
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder import NuPlanScenarioBuilder
    from nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_utils import ScenarioMapping
    from nuplan.planning.scenario_builder.scenario_filter import ScenarioFilter
    from nuplan.planning.utils.multithreading.worker_sequential import Sequential

    from nuplan_pidimt.synth.benchmark import generate_benchmark
    from nuplan_pidimt.synth.scenarios import LogConfig
    from nuplan_pidimt.synth.tags import CHALLENGE_TYPES

    for f in FILES.values():
        register(f)
    assert len(_compose_filter("val14")["scenario_tokens"]) == 1118
    assert len(_compose_filter("test14_hard")["scenario_tokens"]) == 272

    out = str(tmp_path_factory.mktemp("synth_splits"))
    generate_benchmark(out, seed=3, split_sizes={"val": 3}, workers=1,
                       log_config=LogConfig(duration_s=30.0, warmup_s=2.0, num_scenes=10))
    builder = NuPlanScenarioBuilder(
        data_root=os.path.join(out, "nuplan-v1.1", "splits", "val"), map_root=os.path.join(out, "maps"),
        sensor_root=os.path.join(out, "nuplan-v1.1", "sensor_blobs"), db_files=None, map_version="nuplan-maps-v1.0",
        scenario_mapping=ScenarioMapping({t: (15.0, -3.0) for t in CHALLENGE_TYPES}, subsample_ratio_override=0.5),
        verbose=False)
    found = {}
    for name in FILES:
        flt = instantiate(yaml.safe_load(splits.registered_path(name).read_text()))
        assert isinstance(flt, ScenarioFilter)
        found[name] = builder.get_scenarios(flt, Sequential())
    assert found["val14"] == [] and found["test14_hard"] == []  # real nuPlan tokens: none in synthetic logs
    assert 0 < len(found["test14_random"]) <= 280


def test_search_path_plugin_puts_the_registry_before_the_package(registry) -> None:
    pytest.importorskip("hydra")
    from hydra._internal.config_search_path_impl import ConfigSearchPathImpl

    from hydra_plugins.pidimt_searchpath.pidimt_searchpath import CONFIG_PACKAGE, PiDiMTSearchPathPlugin

    sp = ConfigSearchPathImpl()
    PiDiMTSearchPathPlugin().manipulate_search_path(sp)
    assert [e.path for e in sp.get_path()] == [CONFIG_PACKAGE]  # no registry folder yet: nothing for hydra to warn
    (registry / "scenario_filter").mkdir(parents=True)
    sp = ConfigSearchPathImpl()
    PiDiMTSearchPathPlugin().manipulate_search_path(sp)
    PiDiMTSearchPathPlugin().manipulate_search_path(sp)  # idempotent
    assert [e.path for e in sp.get_path()] == [f"file://{registry}", CONFIG_PACKAGE]
