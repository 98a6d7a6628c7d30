"""Planner YAMLs: one top-level key with `_target_`, packaged (wheel) copies == repo-level config/planner files,
and the hydra search-path plugin points at the package that holds them. No devkit needed."""
from __future__ import annotations

from pathlib import Path

import pytest

import nuplan_pidimt

yaml = pytest.importorskip("yaml")

PKG_PLANNERS = Path(nuplan_pidimt.__file__).parent / "config_pkg" / "planner"
REPO_PLANNERS = Path(__file__).resolve().parents[1] / "config" / "planner"
NAMES = ("pidimt", "pidimt_refine", "pdm_style_refine_only")


@pytest.mark.parametrize("name", NAMES)
def test_planner_yaml_shape(name):
    y = yaml.safe_load((PKG_PLANNERS / f"{name}.yaml").read_text())
    assert list(y) == [name]
    node = y[name]
    assert node["_target_"] == "nuplan_pidimt.nuplan.planner.PiDiMTPlanner"
    for key in ("checkpoint_path", "device", "solver_steps", "temperature", "use_phnn", "seed", "refine"):
        assert key in node, key
    assert "model_cfg" not in node and "features" not in node  # the model config lives in the checkpoint
    assert (node["refine"] is None) == (name == "pidimt")


@pytest.mark.parametrize("name", NAMES)
def test_repo_config_matches_the_packaged_copy(name):
    repo = REPO_PLANNERS / f"{name}.yaml"
    if not repo.exists():
        pytest.skip("not a source checkout")
    assert repo.read_text() == (PKG_PLANNERS / f"{name}.yaml").read_text()


def test_search_path_plugin_targets_the_config_package(tmp_path, monkeypatch):
    pytest.importorskip("hydra")
    monkeypatch.setenv("NUPLAN_PIDIMT_CONFIG_DIR", str(tmp_path / "none"))  # no split registry (tests/test_splits.py)
    from hydra.core.config_search_path import ConfigSearchPath  # noqa: F401
    from hydra._internal.config_search_path_impl import ConfigSearchPathImpl

    from hydra_plugins.pidimt_searchpath.pidimt_searchpath import CONFIG_PACKAGE, PiDiMTSearchPathPlugin

    sp = ConfigSearchPathImpl()
    PiDiMTSearchPathPlugin().manipulate_search_path(sp)
    PiDiMTSearchPathPlugin().manipulate_search_path(sp)  # idempotent
    assert [e.path for e in sp.get_path()] == [CONFIG_PACKAGE]
    assert CONFIG_PACKAGE == "pkg://nuplan_pidimt.config_pkg"
    assert (Path(nuplan_pidimt.__file__).parent / "config_pkg" / "__init__.py").exists()
