"""`pidimt synth` / generate_benchmark: layout, scenario-filter YAMLs, determinism, argument errors."""
from __future__ import annotations

import json
import os
import sqlite3

import pytest
import yaml

from nuplan_pidimt.synth.benchmark import generate_benchmark
from nuplan_pidimt.synth.cli import main, parse_split_sizes
from nuplan_pidimt.synth.scenarios import LogConfig
from nuplan_pidimt.synth.tags import CHALLENGE_TYPES

SMALL = LogConfig(duration_s=30.0, warmup_s=2.0, num_scenes=10)


def _files(root):
    out = {}
    for d, _, names in os.walk(root):
        for n in names:
            p = os.path.join(d, n)
            with open(p, "rb") as f:
                out[os.path.relpath(p, root)] = f.read()
    return out


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    a = str(tmp_path_factory.mktemp("bench_a"))
    res = generate_benchmark(a, seed=3, split_sizes={"val": 3, "test": 2}, log_config=SMALL, workers=1)
    return a, res


def test_layout_and_filters(bench):
    out, res = bench
    assert os.path.isfile(os.path.join(out, "maps", "nuplan-maps-v1.0.json"))
    assert os.path.isdir(os.path.join(out, "nuplan-v1.1", "sensor_blobs"))
    for split, want in (("val", 3), ("test", 2)):
        r = res[split]
        assert len(r.scenarios) == want
        dbs = sorted(f[:-3] for f in os.listdir(os.path.join(out, "nuplan-v1.1", "splits", split)))
        assert dbs == sorted(r.logs)
        text = open(os.path.join(out, "config", "scenario_filter", f"synth_{split}.yaml")).read()
        cfg = yaml.safe_load(text)
        assert cfg["_target_"] == "nuplan.planning.scenario_builder.scenario_filter.ScenarioFilter"
        assert cfg["scenario_types"] == list(CHALLENGE_TYPES)
        assert all(isinstance(t, str) and len(t) == 16 for t in cfg["scenario_tokens"])  # quoted hex strings
        assert sorted(cfg["log_names"]) == sorted(r.logs)
        for t in cfg["scenario_tokens"]:
            assert f"'{t}'" in text
        # each token is a lidar_pc of its log carrying the tag of the declared type
        for log_name, token, ty in r.scenarios:
            con = sqlite3.connect(os.path.join(out, "nuplan-v1.1", "splits", split, log_name + ".db"))
            types = [row[0] for row in con.execute(
                "SELECT st.type FROM scenario_tag AS st WHERE st.lidar_pc_token = ?", (bytes.fromhex(token),))]
            assert types == [ty]
            (map_version,) = con.execute("SELECT map_version FROM log").fetchone()
            loc_json = json.load(open(os.path.join(out, "maps", "nuplan-maps-v1.0.json")))
            assert map_version in loc_json
        builder = yaml.safe_load(open(os.path.join(out, "config", "scenario_builder", f"synth_{split}.yaml")))
        assert builder["data_root"].endswith(f"nuplan-v1.1/splits/{split}")
    summary = json.load(open(os.path.join(out, "benchmark.json")))
    assert summary["splits"]["val"]["num_scenarios"] == 3


def test_same_seed_same_bytes(bench, tmp_path):
    out, _ = bench
    b = str(tmp_path / "b")
    generate_benchmark(b, seed=3, split_sizes={"val": 3, "test": 2}, log_config=SMALL, workers=1)
    fa, fb = _files(out), _files(b)
    assert sorted(fa) == sorted(fb)
    different = [k for k in fa if fa[k] != fb[k]]
    assert different == []


def test_cli_arguments(tmp_path, capsys):
    assert parse_split_sizes("train=5, val=2,test=0") == {"train": 5, "val": 2, "test": 0}
    for bad, msg in (("train5", "NAME=COUNT"), ("dev=3", "unknown split"), ("val=x", "integer"),
                     ("val=-1", ">= 0"), ("", "empty")):
        with pytest.raises(ValueError, match=msg):
            parse_split_sizes(bad)
    assert main(["--out", str(tmp_path / "x"), "--split-sizes", "val=two"]) == 2
    assert "integer" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "x"), "--logs", "0"]) == 2
    with pytest.raises(ValueError, match="unknown split"):
        generate_benchmark(str(tmp_path / "y"), split_sizes={"dev": 1})
