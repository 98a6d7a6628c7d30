"""`pidimt probe stopped-car`: the car's placement by hand, the overrun against a direct computation, the CLI."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from nuplan_pidimt.checkpoint import Checkpoint, save_checkpoint
from nuplan_pidimt.inference import sample_plans
from nuplan_pidimt.model.pidimt import PiDiMT
from nuplan_pidimt.probe import main, place_standing_car, probe_stopped_car
from nuplan_pidimt.schema import AgentChannel as A, random_batch
from nuplan_pidimt.training.obstacle import REAR_OVERHANG_M
from nuplan_pidimt.training.shards import ShardDataset
from nuplan_pidimt.training.testing import TINY_FEATURES, make_tiny_cache, tiny_model_config


def _scene(valid_neighbours=(1, 2)):
    b = random_batch(TINY_FEATURES, 1, generator=torch.Generator().manual_seed(0))
    b = {k: v for k, v in b.items() if not k.startswith("agents_future")}
    b["agents_past"][0, 0, -1, [A.X, A.Y, A.LENGTH]] = torch.tensor([3.0, 0.5, 5.0])
    b["agents_past_mask"][0, 1:] = False
    for k in valid_neighbours:
        b["agents_past_mask"][0, k] = True
    return b


def test_the_car_stands_in_the_farthest_valid_slot_gap_ahead_of_the_ego_front():
    b = _scene()
    out = place_standing_car(b, 8.0)
    car = out["agents_past"][0, 2]  # neighbours 1 and 2 valid: slot 2 is taken, slot 1 stays
    want_x = 3.0 + 8.0 + (5.0 - REAR_OVERHANG_M) + 2.4  # ego x + gap + its front + half the car
    assert torch.allclose(car[:, A.X], torch.full((TINY_FEATURES.past_frames,), want_x))
    assert torch.all(car[:, A.Y] == 0.5) and torch.all(car[:, A.VX] == 0.0) and torch.all(car[:, A.COS] == 1.0)
    assert torch.all(car[:, A.LENGTH] == 4.8) and torch.all(car[:, A.VEHICLE] == 1.0)
    assert bool(out["agents_past_mask"][0, 2].all()) and float(out["touch_x_m"][0]) == pytest.approx(11.0)
    assert torch.equal(out["agents_past"][0, 1], b["agents_past"][0, 1])
    assert torch.equal(b["agents_past_mask"][0, 3], torch.zeros_like(b["agents_past_mask"][0, 3]))  # input untouched
    last = place_standing_car(_scene(valid_neighbours=()), 8.0)  # none valid: the last slot
    assert bool(last["agents_past_mask"][0, -1].all()) and not bool(last["agents_past_mask"][0, 1:-1].any())


def _model():
    torch.manual_seed(0)
    return PiDiMT(tiny_model_config()).eval()


def test_overrun_is_the_plans_furthest_x_beyond_the_touch_point(tmp_path: Path):
    make_tiny_cache(str(tmp_path / "cache"), n=12, shard_size=6)
    ds = ShardDataset(tmp_path / "cache")
    model = _model()
    out = probe_stopped_car(model, ds, gaps_m=(8.0,), samples=2, min_speed_mps=2.0, stride=1, seed=3)
    first = out["samples"][0]
    scene = {k: v[None] for k, v in ds[first["sample"]].items() if not k.startswith("agents_future")}
    b = place_standing_car(scene, 8.0)
    with torch.no_grad():
        x = sample_plans(model, {k: v for k, v in b.items() if k != "touch_x_m"}, temperature=0.0).ego[0, :, 0]
    assert first["overrun_8m"] == pytest.approx(float(x.max()) - float(b["touch_x_m"][0]), abs=0.01)
    assert out["summary"]["samples"] == 2 and out["summary"]["short_of_car_8m"].endswith("/2")
    with pytest.raises(ValueError, match="no sample of the cache"):
        probe_stopped_car(model, ds, samples=2, min_speed_mps=100.0)


def test_cli_prints_a_summary_and_refuses_a_missing_cache(tmp_path: Path, capsys):
    make_tiny_cache(str(tmp_path / "cache"), n=6, shard_size=6)
    model = _model()
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, Checkpoint(model_cfg=model.cfg, state_dict=model.state_dict(),
                                     norm_stats=model.normalization_stats()))
    assert main(["stopped-car", "--checkpoint", str(ckpt), "--cache", str(tmp_path / "cache"), "--samples", "1",
                 "--stride", "1", "--min-speed", "2", "--gaps", "8", "15"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(lines[-1])
    assert summary["samples"] == 1 and set(summary) >= {"short_of_car_8m", "short_of_car_15m", "median_overrun_8m"}
    assert main(["stopped-car", "--checkpoint", str(ckpt), "--cache", str(tmp_path / "nothing")]) == 2
    assert "not a directory" in capsys.readouterr().err
    assert main(["stopped-car", "--checkpoint", str(ckpt), "--cache", str(tmp_path / "cache"), "--samples", "1",
                 "--stride", "1", "--min-speed", "2", "--phnn-steps", "1000"]) == 2
    assert "num_steps" in capsys.readouterr().err
    assert main(["stopped-car", "--checkpoint", str(ckpt), "--cache", str(tmp_path / "cache"), "--samples", "1",
                 "--stride", "1", "--min-speed", "2", "--phnn-plan-brake", "-1"]) == 2
    assert "plan_brake_max_travel_m" in capsys.readouterr().err


def _standstill_item(ego_speed_mps: float, lead_x_m: float, lead_speed_mps: float = 0.0):
    b = random_batch(TINY_FEATURES, 1, generator=torch.Generator().manual_seed(1))
    ap = b["agents_past"]
    ap[0, 1:, :, A.Y] = 40.0  # the random neighbours off the corridor
    b["static_objects"][0, :, 1] = 40.0
    ap[0, 0, :] = 0.0
    ap[0, 0, -1, [A.COS, A.VX, A.WIDTH, A.LENGTH, A.VEHICLE]] = torch.tensor([1.0, ego_speed_mps, 2.0, 5.0, 1.0])
    ap[0, 1, :] = 0.0
    ap[0, 1, :, [A.X, A.COS, A.VX, A.WIDTH, A.LENGTH, A.VEHICLE]] = torch.tensor(
        [lead_x_m, 1.0, lead_speed_mps, 2.0, 4.8, 1.0])
    b["agents_past_mask"][0, :2] = True
    return {k: v[0] for k, v in b.items()}


def test_standstill_probe_takes_stopped_egos_behind_a_standing_lead():
    from nuplan_pidimt.probe import probe_standstill

    items = [_standstill_item(2.0, 10.0), _standstill_item(0.0, 10.0), _standstill_item(0.0, 10.0, 3.0),
             _standstill_item(0.0, 40.0), _standstill_item(0.1, 12.0)]
    model = _model()
    out = probe_standstill(model, items, samples=5)
    # moving ego, moving lead and a lead 37.6 m ahead (> 15 m) are skipped
    assert [r["sample"] for r in out["samples"]] == [1, 4]
    row = out["samples"][0]
    assert row["lead_gap_m"] == pytest.approx(10.0 - 2.4, abs=0.01)
    scene = {k: v[None] for k, v in items[1].items() if not k.startswith("agents_future")}
    with torch.no_grad():
        x = sample_plans(model, scene, temperature=0.0).ego[0, :, 0]
    assert row["travel_8s_m"] == pytest.approx(float(x[-1]), abs=0.01)
    assert row["overrun_m"] == pytest.approx(float(x.max()) - (7.6 - (5.0 - REAR_OVERHANG_M)), abs=0.01)
    assert row["travel_1s_m"] == pytest.approx(float(x[9]), abs=0.01)
    assert out["summary"]["samples"] == 2
    with pytest.raises(ValueError, match="behind a standing lead"):
        probe_standstill(model, items[:1])


def test_tracker_reference_speed_reads_the_devkit_lqr_fit_at_its_1s_look_ahead():
    pytest.importorskip("nuplan.planning.simulation.controller.tracker.tracker_utils")
    from nuplan_pidimt.probe import tracker_reference_speed

    t = 0.1 * torch.arange(1, 81, dtype=torch.float64)
    zero = torch.zeros(3)
    cruise = torch.stack([2.0 * t, torch.zeros_like(t), torch.zeros_like(t)], -1)  # 2 m/s throughout
    assert tracker_reference_speed(cruise, zero) == pytest.approx(2.0, abs=1e-3)
    stand = torch.zeros(80, 3)
    assert tracker_reference_speed(stand, zero) == pytest.approx(0.0, abs=1e-9)
    # standing for 2 s, then 1 m/s: the fit reads (almost) nothing at 1 s; standing for 1 s only: it reads the start
    late = torch.stack([(t - 2.0).clamp_min(0.0), torch.zeros_like(t), torch.zeros_like(t)], -1)
    early = torch.stack([(t - 1.0).clamp_min(0.0), torch.zeros_like(t), torch.zeros_like(t)], -1)
    assert abs(tracker_reference_speed(late, zero)) < 0.05 < tracker_reference_speed(early, zero) < 1.0
