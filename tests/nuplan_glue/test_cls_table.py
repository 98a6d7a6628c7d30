"""CLS table from aggregator output: per-type rows, final row last, missing runs named."""
from __future__ import annotations

import pytest

from nuplan_pidimt.nuplan.cls_table import find_aggregator_parquet, format_table, main


def test_format_table_rows_and_scale() -> None:
    runs = [("a", {"stopping_with_lead": (0.5, 2), "final_score": (0.75, 4), "changing_lane": (1.0, 2)}),
            ("b", {"stopping_with_lead": (0.25, 2), "final_score": (0.125, 2)})]
    lines = format_table(runs).splitlines()
    assert lines[0] == "| scenario type | n | a | b |"
    assert lines[2] == "| changing_lane | 2 | 100.00 | - |"
    assert lines[3] == "| stopping_with_lead | 2 | 50.00 | 25.00 |"
    assert lines[-1] == "| **final_score** | 2/4 | 75.00 | 12.50 |"


def test_missing_run_is_named(tmp_path, capsys) -> None:
    with pytest.raises(FileNotFoundError, match="no aggregator parquet"):
        find_aggregator_parquet(str(tmp_path))
    assert main([f"x={tmp_path}"]) == 2
    assert "missing run x" in capsys.readouterr().err


def test_reads_an_aggregator_parquet(tmp_path) -> None:
    pd = pytest.importorskip("pandas")
    pytest.importorskip("pyarrow")
    out = tmp_path / "run" / "aggregator_metric"
    out.mkdir(parents=True)
    pd.DataFrame({"scenario": ["tok1", "stopping_with_lead", "final_score"], "log_name": ["l", None, None],
                  "scenario_type": ["stopping_with_lead"] * 2 + ["final_score"], "num_scenarios": [None, 1.0, 1.0],
                  "score": [0.9, 0.9, 0.9]}).to_parquet(out / "closed_loop_weighted_average_metrics_x.parquet")
    assert main([f"r={tmp_path}"]) == 0


def test_cli_finds_only_this_experiments_parquet(tmp_path) -> None:
    from nuplan_pidimt.nuplan.cli import find_aggregator_parquets

    for uid in ("run_a", "run_b"):
        d = tmp_path / "exp" / "simulation" / "closed_loop_nonreactive_agents" / uid / "aggregator_metric"
        d.mkdir(parents=True)
        (d / "x_weighted_average_metrics_1.parquet").write_bytes(b"")
    import os

    os.environ["NUPLAN_EXP_ROOT"] = str(tmp_path)
    try:
        found = find_aggregator_parquets(["experiment_uid=run_b"], since_s=0.0)
        assert [p.parts[-3] for p in found] == ["run_b"]
        assert len(find_aggregator_parquets([], since_s=0.0)) == 2
    finally:
        del os.environ["NUPLAN_EXP_ROOT"]
