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
