"""`pidimt bench`: one JSON line with the documented keys (tiny run), scan back-ends' lines."""
from __future__ import annotations

import json

import pytest

from nuplan_pidimt import bench
from nuplan_pidimt.cli import main as cli_main


def test_bench_model_prints_one_json_line(capsys: pytest.CaptureFixture) -> None:
    assert bench.main(["model", "--preset", "small", "--steps", "2", "--repeats", "2", "--warmup", "1"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    assert len(lines) == 1
    rec = json.loads(lines[0])
    for key in ("preset", "params", "steps", "threads", "median_ms", "p90_ms"):
        assert key in rec, key
    assert rec["preset"] == "small" and rec["steps"] == 2 and rec["phnn"] is True
    assert rec["params"] > 100_000 and 0 < rec["median_ms"] <= rec["p90_ms"]
    assert rec["collision"] is False
    assert bench.main(["model", "--preset", "small", "--steps", "2", "--repeats", "2", "--warmup", "1",
                       "--collision"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["collision"] is True
    assert bench.main(["model", "--preset", "small", "--steps", "2", "--repeats", "2", "--warmup", "1",
                       "--collision", "--smoothing"]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["collision"] is True and rec["smoothing"] is True


def test_bench_scan_lines_through_the_cli(capsys: pytest.CaptureFixture) -> None:
    assert cli_main(["bench", "scan", "--preset", "small", "--repeats", "2", "--warmup", "0"]) == 0
    recs = [json.loads(ln) for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    backends = {r["backend"] for r in recs}
    assert "sequential" in backends
    assert {r["mode"] for r in recs} == {"forward", "forward_backward"}
    for r in recs:
        assert r["seq_len"] == 11 and r["median_ms"] > 0
        assert r["max_abs_diff_vs_sequential"] < 1e-4


def test_bench_rejects_bad_arguments(capsys: pytest.CaptureFixture) -> None:
    assert bench.main(["model", "--preset", "small", "--steps", "0"]) == 2
    assert "steps" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench.main(["model", "--preset", "nope"])


def test_bench_model_agents_option_makes_a_crowd(capsys: pytest.CaptureFixture) -> None:
    assert bench.main(["model", "--preset", "small", "--steps", "1", "--repeats", "1", "--warmup", "0",
                       "--collision", "--agents", "300"]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["agents"] == 300 and rec["collision"] is True
    assert bench.main(["model", "--preset", "small", "--steps", "1", "--repeats", "1", "--warmup", "0"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["agents"] < 32  # the preset's scene
    assert bench.main(["model", "--preset", "small", "--agents", "0"]) == 2
    assert "--agents" in capsys.readouterr().err


FAKE_PLANNER = '''
import torch
from torch import nn


class Diffusion_Planner(nn.Module):  # the checkout's entry point: config in, forward(inputs) -> (enc, dec)
    def __init__(self, config):
        super().__init__()
        self.config = config
        self.lin = nn.Linear(config.lane_state_dim, config.hidden_dim)

    def forward(self, inputs):
        enc = {"encoding": self.lin(inputs["lanes"]).mean(2)}
        return enc, {"prediction": torch.zeros(1, 1 + self.config.predicted_neighbor_num, 80, 4)}
'''
FAKE_NORMALIZER = '''
import json


class StateNormalizer:
    @classmethod
    def from_json(cls, args):
        json.load(open(args.normalization_file_path))
        return cls()


class ObservationNormalizer:
    @classmethod
    def from_json(cls, args):
        return cls()

    def __call__(self, data):
        return data
'''


def _fake_checkout(root) -> None:  # type: ignore[no-untyped-def]
    for sub in ("diffusion_planner", "diffusion_planner/model", "diffusion_planner/utils"):
        (root / sub).mkdir(parents=True, exist_ok=True)
        (root / sub / "__init__.py").write_text("")
    (root / "diffusion_planner/model/diffusion_planner.py").write_text(FAKE_PLANNER)
    (root / "diffusion_planner/utils/normalizer.py").write_text(FAKE_NORMALIZER)
    (root / "normalization.json").write_text("{}")


def test_bench_against_prints_both_systems_side_by_side(tmp_path, capsys: pytest.CaptureFixture) -> None:
    """--against PATH imports the checkout's own Diffusion_Planner (here a stand-in of that layout) and times it
    alternately with ours: our line, its line, the ratio line."""
    _fake_checkout(tmp_path)
    assert bench.main(["model", "--preset", "small", "--steps", "10", "--repeats", "2", "--warmup", "1",
                       "--against", str(tmp_path)]) == 0
    ours, theirs, ratio = [json.loads(ln) for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    assert ours["system"] == "pidimt" and ours["path"] == "fast" and ours["steps"] == 10
    assert theirs["system"] == "diffusion_planner" and theirs["checkout"] == str(tmp_path.resolve())
    assert theirs["params"] == 12 * 192 + 192 and theirs["median_ms"] > 0
    assert ratio["ratio_median"] == pytest.approx(ours["median_ms"] / theirs["median_ms"], rel=1e-2)
    assert bench.main(["model", "--preset", "small", "--steps", "5", "--against", str(tmp_path)]) == 2
    assert "10 steps" in capsys.readouterr().err
    assert bench.main(["model", "--preset", "small", "--steps", "10", "--against", str(tmp_path / "nope")]) == 2
    assert "not a Diffusion Planner checkout" in capsys.readouterr().err


def test_bench_profile_reference_and_in_range(capsys: pytest.CaptureFixture) -> None:
    assert bench.main(["profile", "--preset", "small", "--steps", "2", "--repeats", "1", "--warmup", "0",
                       "--collision", "--smoothing"]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for stage in ("encoder", "mamba", "moe", "cross_attn", "phnn", "collision", "smoothing", "rest"):
        assert stage in rec["stages_ms"], stage
    assert rec["path"] == "fast" and 0.95 < sum(rec["share"].values()) < 1.05
    assert bench.main(["model", "--preset", "small", "--steps", "2", "--repeats", "1", "--warmup", "0",
                       "--reference"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["path"] == "reference"
    assert bench.main(["model", "--preset", "small", "--steps", "2", "--repeats", "1", "--warmup", "0",
                       "--collision", "--in-range", "60"]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["in_range"] == 60 and 20 <= rec["agents"] <= 32  # the features keep the nearest 32
    assert bench.main(["model", "--preset", "small", "--in-range", "60", "--agents", "5"]) == 2


def test_bench_model_compare_in_range_prints_both_crowds_and_their_ratio(capsys: pytest.CaptureFixture) -> None:
    assert bench.main(["model", "--preset", "small", "--steps", "2", "--repeats", "2", "--warmup", "0",
                       "--collision", "--in-range", "10", "--compare-in-range", "80"]) == 0
    first, second, ratio = [json.loads(ln) for ln in capsys.readouterr().out.strip().splitlines()]
    assert first["in_range"] == 10 and second["in_range"] == 80 and ratio["in_range"] == [10, 80]
    assert first["agents"] <= 10 and second["agents"] == 32  # the features keep the nearest 32 of 80
    assert ratio["crowd_ratio_median"] == round(second["median_ms"] / first["median_ms"], 3)
    assert ratio["crowd_ratio_cpu_median"] == round(second["cpu_median_ms"] / first["cpu_median_ms"], 3)
    for bad in (["--compare-in-range", "80"], ["--in-range", "10", "--compare-in-range", "80", "--against", "x"]):
        assert bench.main(["model", "--preset", "small", "--steps", "2", *bad]) == 2
        assert "--compare-in-range" in capsys.readouterr().err
