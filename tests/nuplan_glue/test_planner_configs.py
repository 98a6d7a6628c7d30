"""Planner YAMLs: each one composes (hydra's compose API, as ``nuplan run_simulation planner=<name>`` does) from the
shared run-time base ``planner_base/pidimt.yaml`` plus what it lists, into the :class:`PiDiMTPlannerConfig` it is
meant to build; the base is the dataclass's defaults; the repo-level ``config/`` files are links to the packaged
ones; the hydra search-path plugin points at the package. Composing needs hydra only; building the dataclass needs
the devkit (the planner module imports it)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, Optional

import pytest

import nuplan_pidimt

yaml = pytest.importorskip("yaml")

CONFIG_PKG = Path(nuplan_pidimt.__file__).parent / "config_pkg"
PKG_PLANNERS = CONFIG_PKG / "planner"
BASE = CONFIG_PKG / "planner_base" / "pidimt.yaml"
REPO_CONFIG = Path(__file__).resolve().parents[2] / "config"
NAMES = ("pidimt", "pidimt_refine", "pdm_style_refine_only")
TARGET = "nuplan_pidimt.nuplan.planner.PiDiMTPlanner"
# fields the base leaves out, so that `+planner.<name>.<field>=...` (README, docs/render.md) adds them
UNLISTED = {"debug_record", "refine_adapter"}


def _compose(name: str, tmp_path: Path, overrides: tuple = ()) -> Dict[str, Any]:
    """``planner=<name>`` composed by hydra with the package on the search path, as a plain dict."""
    pytest.importorskip("hydra")
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    primary = tmp_path / "primary"
    primary.mkdir(exist_ok=True)
    (primary / "app.yaml").write_text("defaults:\n  - planner: null\n  - _self_\n"
                                      "hydra:\n  searchpath:\n    - pkg://nuplan_pidimt.config_pkg\n")
    with initialize_config_dir(config_dir=str(primary), version_base=None):
        cfg = compose("app", overrides=[f"planner={name}", *overrides])
    planners = OmegaConf.to_container(cfg.planner, resolve=True)
    assert list(planners) == [name]  # one planner, under its own key (the devkit builds every planner in the group)
    return planners[name]


def _kwargs(node: Dict[str, Any]) -> Dict[str, Any]:
    return {k: v for k, v in node.items() if not k.startswith("_")}


@pytest.fixture(autouse=True)
def _no_split_registry(tmp_path, monkeypatch):
    monkeypatch.setenv("NUPLAN_PIDIMT_CONFIG_DIR", str(tmp_path / "none"))  # no split registry (tests/test_splits.py)


@pytest.mark.parametrize("name", NAMES)
def test_planner_yaml_is_the_base_plus_what_differs(name, tmp_path):
    leaf = yaml.safe_load((PKG_PLANNERS / f"{name}.yaml").read_text())
    assert leaf["defaults"] == [f"/planner_base/pidimt@{name}", "_self_"]
    assert list(leaf) == ["defaults", name]
    base = yaml.safe_load(BASE.read_text())
    listed = leaf[name]
    assert set(listed) <= set(base), set(listed) - set(base)  # a leaf sets only run-time keys of the base
    # every key a leaf lists differs from the base, but for the network it runs (read by the Table 1 kit)
    same = {k for k, v in listed.items() if base[k] == v} - {"checkpoint_path"}
    assert not same, same
    assert not any(isinstance(base[k], dict) and isinstance(v, dict) for k, v in listed.items())  # no deep merge
    composed = _compose(name, tmp_path)
    assert composed == {**base, **listed}
    assert composed["_target_"] == TARGET and "model_cfg" not in composed and "features" not in composed


def test_base_yaml_is_the_planner_config_defaults():
    pytest.importorskip("nuplan")
    import dataclasses

    from nuplan_pidimt.nuplan.planner import PiDiMTPlannerConfig

    base = yaml.safe_load(BASE.read_text())
    assert base["_target_"] == TARGET and base["_convert_"] == "all"
    fields = {f.name for f in dataclasses.fields(PiDiMTPlannerConfig)}
    assert set(_kwargs(base)) == fields - UNLISTED
    assert PiDiMTPlannerConfig(**_kwargs(base)) == PiDiMTPlannerConfig()


def _expected(name: str) -> Any:
    from nuplan_pidimt.nuplan.planner import PiDiMTPlannerConfig, PlannerMode
    from nuplan_pidimt.refine.config import ComfortConfig, ProposalConfig, RefineConfig, ScoringConfig

    if name == "pidimt":  # the network's plan, collision constraint and speed smoothing on, temperature 0, PHNN rest
        return PiDiMTPlannerConfig(phnn_rest_steps=20, phnn_rest_max_travel_m=10.0, phnn_path_min_turn_radius_m=5.0,
                                   phnn_plan_brake_max_travel_m=10.0)
    if name == "pidimt_refine":
        refine = RefineConfig(mode="refine", tie_preference="rules", tie_tolerance=0.02,
                              agent_forecast="lane_following",
                              scoring=ScoringConfig(learned_max_lat_accel_mps2=7.0,
                                                    comfort=ComfortConfig(history_s=1.0)),
                              proposals=ProposalConfig(centerline_lateral_offsets_m=(-1.0, 0.0, 1.0)))
        return PiDiMTPlannerConfig(checkpoint_path="pidimt_small_synth_stage2.pt", temperature=0.5,
                                   mode=PlannerMode.MODEL_REFINE, refine=refine, collision_guidance=None,
                                   speed_smoothing=None)
    return PiDiMTPlannerConfig(mode=PlannerMode.REFINE_ONLY,
                               refine=RefineConfig(mode="refine_only", agent_forecast="lane_following"))


@pytest.mark.parametrize("name", NAMES)
def test_composed_planner_yaml_builds_the_intended_config(name, tmp_path):
    pytest.importorskip("nuplan")
    from nuplan_pidimt.nuplan.planner import PiDiMTPlannerConfig

    cfg = PiDiMTPlannerConfig(**_kwargs(_compose(name, tmp_path)))
    assert cfg == _expected(name)
    assert cfg.collision_guidance == (PiDiMTPlannerConfig().collision_guidance if name == "pidimt" else
                                      cfg.collision_guidance)


def test_documented_overrides_compose_and_build(tmp_path):
    """Overrides from README.md / docs/*.md keep working on the composed YAMLs."""
    pytest.importorskip("nuplan")
    from nuplan_pidimt.nuplan.planner import PiDiMTPlannerConfig

    def build(name: str, *overrides: str) -> Any:
        return PiDiMTPlannerConfig(**_kwargs(_compose(name, tmp_path, overrides)))

    assert build("pidimt", "planner.pidimt.num_threads=1").num_threads == 1
    off = build("pidimt", "planner.pidimt.collision_guidance=null", "planner.pidimt.speed_smoothing=null")
    assert off.collision_guidance is None and off.speed_smoothing is None
    assert build("pidimt", "planner.pidimt.carriageway={enabled:true}").carriageway.enabled
    assert build("pidimt", "planner.pidimt.device=cuda").device == "cuda"
    assert build("pidimt", "planner.pidimt.checkpoint_path=pidimt_small_synth.pt").checkpoint_path == \
        "pidimt_small_synth.pt"
    assert build("pidimt", "+planner.pidimt.speed_smoothing.accept_headway_s=0").speed_smoothing.accept_headway_s \
        == 0.0
    cfg = build("pidimt", "+planner.pidimt.collision_guidance.in_solver=false",
                "+planner.pidimt.collision_guidance.margin_m=0.5")
    assert not cfg.collision_guidance.in_solver and cfg.collision_guidance.margin_m == 0.5
    assert build("pidimt", "+planner.pidimt.debug_record=true").debug_record
    assert build("pidimt", "planner.pidimt.use_phnn=false", "planner.pidimt.temperature=0.5").temperature == 0.5
    assert build("pidimt_refine", "planner.pidimt_refine.num_threads=1").num_threads == 1
    published = build("pidimt_refine", "planner.pidimt_refine.refine.proposals.centerline_lateral_offsets_m=[0.0]",
                      "planner.pidimt_refine.refine.tie_preference=learned",
                      "planner.pidimt_refine.refine.scoring.comfort.history_s=0.0",
                      "planner.pidimt_refine.refine.tie_tolerance=0.0",
                      "planner.pidimt_refine.refine.agent_forecast=constant_velocity",
                      "planner.pidimt_refine.refine.scoring.learned_max_lat_accel_mps2=null")
    from nuplan_pidimt.refine.config import RefineConfig

    assert published.refine == RefineConfig()  # the published rules: RefineConfig's defaults
    assert build("pidimt_refine", "+planner.pidimt_refine.debug_record=true").debug_record
    assert build("pdm_style_refine_only", "planner.pdm_style_refine_only.checkpoint_path=x.pt",
                 "planner.pdm_style_refine_only.solver_steps=2").refine == RefineConfig(
        mode="refine_only", agent_forecast="lane_following")
    pdm_closed = build("pdm_style_refine_only", "planner.pdm_style_refine_only.refine.agent_forecast=constant_velocity")
    assert pdm_closed.refine == RefineConfig(mode="refine_only")  # PDM-Closed's constant-velocity forecast


def test_devkit_simulation_config_builds_the_same_planners(tmp_path):
    """The devkit's own default_simulation composes the same planner nodes (as `nuplan run_simulation` does)."""
    pytest.importorskip("nuplan")
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from nuplan_pidimt.nuplan.cli import _simulation_config_dir

    config_dir = _simulation_config_dir()
    if config_dir is None:
        pytest.skip("the devkit's simulation configs are not installed")
    for name in NAMES:
        with initialize_config_dir(config_dir=str(config_dir), version_base=None):
            cfg = compose("default_simulation", overrides=["+simulation=closed_loop_nonreactive_agents",
                                                            f"planner={name}"])
        assert OmegaConf.to_container(cfg.planner, resolve=True) == {name: _compose(name, tmp_path)}


@pytest.mark.parametrize("name", NAMES)
def test_model_planners_name_an_existing_checkpoint(name, tmp_path):
    from nuplan_pidimt.checkpoint import resolve_checkpoint_path

    node = _compose(name, tmp_path)
    if node["mode"] != "refine_only":
        assert resolve_checkpoint_path(node["checkpoint_path"]).is_file(), name
    leaf = yaml.safe_load((PKG_PLANNERS / f"{name}.yaml").read_text())[name]
    assert ("checkpoint_path" in leaf) == (node["mode"] != "refine_only")  # what the Table 1 kit records


def _link_target(path: Path) -> Optional[Path]:
    return (path.parent / os.readlink(path)).resolve() if path.is_symlink() else None


@pytest.mark.parametrize("rel", [f"planner/{n}.yaml" for n in NAMES] + ["planner_base/pidimt.yaml",
                                                                        "refine/default.yaml"])
def test_repo_config_is_the_packaged_file(rel):
    repo = REPO_CONFIG / rel
    if not REPO_CONFIG.is_dir():
        pytest.skip("not a source checkout")
    assert repo.exists(), rel
    assert repo.read_text() == (CONFIG_PKG / rel).read_text()
    target = _link_target(repo)
    assert target is None or target == (CONFIG_PKG / rel).resolve()


def test_search_path_plugin_targets_the_config_package():
    pytest.importorskip("hydra")
    from hydra._internal.config_search_path_impl import ConfigSearchPathImpl

    from hydra_plugins.pidimt_searchpath.pidimt_searchpath import CONFIG_PACKAGE, PiDiMTSearchPathPlugin

    sp = ConfigSearchPathImpl()
    PiDiMTSearchPathPlugin().manipulate_search_path(sp)
    PiDiMTSearchPathPlugin().manipulate_search_path(sp)  # idempotent
    assert [e.path for e in sp.get_path()] == [CONFIG_PACKAGE]
    assert CONFIG_PACKAGE == "pkg://nuplan_pidimt.config_pkg"
    assert (CONFIG_PKG / "__init__.py").exists()
