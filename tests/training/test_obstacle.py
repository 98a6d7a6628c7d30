"""The counterfactual stopped obstacle: hand-computed re-timing and placement, the switch in EgoPerturbation."""
import math

import pytest
import torch

from nuplan_pidimt.config import FeatureConfig
from nuplan_pidimt.schema import AgentChannel as A, FutureChannel as F, random_batch
from nuplan_pidimt.training.augment import AugmentConfig, EgoPerturbation
from nuplan_pidimt.training.obstacle import REAR_OVERHANG_M, insert_stopped_obstacle


def _batch(num_neighbors=4, predicted=2, speeds=(10.0,)):
    cfg = FeatureConfig(past_frames=6, future_steps=80, num_neighbors=num_neighbors,
                        num_predicted_neighbors=predicted, max_vulnerable_agents=1, num_static_objects=2,
                        num_lanes=4, lane_points=5, num_route_lanes=2)
    b = random_batch(cfg, len(speeds), generator=torch.Generator().manual_seed(0))
    t = torch.arange(1, 81, dtype=torch.float32) * 0.1
    for i, v in enumerate(speeds):  # ego at the origin heading +x at v, its logged future straight on at v
        b["agents_past"][i, 0, :] = 0.0
        b["agents_past"][i, 0, -1, [A.COS, A.VX, A.WIDTH, A.LENGTH, A.VEHICLE]] = torch.tensor([1.0, v, 2.0, 5.0, 1.0])
        b["agents_past_mask"][i, 0] = True
        b["ego_current"][i] = 0.0
        b["ego_current"][i, 2], b["ego_current"][i, 4] = 1.0, v  # cos, vx
        b["agents_future"][i, 0] = 0.0
        b["agents_future"][i, 0, :, 0] = v * t
        b["agents_future_mask"][i, 0] = True
    return b


def test_retimed_stop_and_car_hand_computed():
    b = _batch()
    s = {k: v.clone() for k, v in b.items()}
    applied = insert_stopped_obstacle(s, torch.tensor([2.5]), torch.tensor([2.0]), 0.1, 4.8, 2.0)
    assert applied.tolist() == [True]
    x = s["agents_future"][0, 0, :, 0]
    # v0 10 m/s, a 2.5 m/s^2: s(t) = 10 t - 1.25 t^2 until 4 s, then D = 20 m
    for t_s, want in ((1.0, 8.75), (2.0, 15.0), (3.0, 18.75), (4.0, 20.0), (8.0, 20.0)):
        assert float(x[int(round(t_s * 10)) - 1]) == pytest.approx(want, abs=1e-4)
    assert torch.all(s["agents_future"][0, 0, :, 1] == 0.0) and torch.all(s["agents_future"][0, 0, :, F.HEADING] == 0.0)
    car = s["agents_past"][0, -1]  # the last neighbour slot, every frame
    want_x = 20.0 + (5.0 - REAR_OVERHANG_M) + 2.0 + 2.4
    assert torch.allclose(car[:, A.X], torch.full((6,), want_x)) and torch.all(car[:, A.Y] == 0.0)
    assert torch.all(car[:, A.VX] == 0.0) and torch.all(car[:, A.VEHICLE] == 1.0) and torch.all(car[:, A.COS] == 1.0)
    assert bool(s["agents_past_mask"][0, -1].all())
    # everything else is the logged sample
    for k in ("lanes", "route_lanes", "static_objects", "ego_current"):
        assert torch.equal(s[k], b[k])
    assert torch.equal(s["agents_past"][0, :-1], b["agents_past"][0, :-1])
    assert torch.equal(s["agents_future"][0, 1:], b["agents_future"][0, 1:])  # slot 4 is not decoded here


def test_car_in_a_decoded_slot_stands_still_and_bend_is_followed():
    b = _batch(num_neighbors=2, predicted=2)
    t = torch.arange(1, 81, dtype=torch.float64) * 0.1
    r = 50.0  # the logged future on a left bend of radius 50 m at 10 m/s
    ang = 10.0 * t / r
    b["agents_future"][0, 0, :, 0] = (r * torch.sin(ang)).float()
    b["agents_future"][0, 0, :, 1] = (r * (1 - torch.cos(ang))).float()
    b["agents_future"][0, 0, :, F.HEADING] = ang.float()
    s = {k: v.clone() for k, v in b.items()}
    insert_stopped_obstacle(s, torch.tensor([2.5]), torch.tensor([2.0]), 0.1, 4.8, 2.0)
    end = s["agents_future"][0, 0, -1]
    assert float(end[F.HEADING]) == pytest.approx(20.0 / r, abs=2e-3)  # stopped after 20 m of the bend
    assert float(end[0]) == pytest.approx(r * math.sin(20.0 / r), abs=0.02)
    fut = s["agents_future"][0, 2]  # slot 2 is decoded: its future is the car standing
    car = s["agents_past"][0, 2, -1]
    assert torch.allclose(fut[:, 0], car[A.X].expand(80)) and bool(s["agents_future_mask"][0, 2].all())
    arc = 20.0 + (5.0 - REAR_OVERHANG_M) + 2.0 + 2.4
    assert float(torch.atan2(car[A.SIN], car[A.COS])) == pytest.approx(arc / r, abs=2e-3)


def test_left_alone_when_the_expert_stops_sooner_or_barely_moves():
    b = _batch(speeds=(10.0, 1.2))
    b["agents_future"][0, 0, :, 0] = b["agents_future"][0, 0, :, 0].clamp(max=12.0)  # the expert stops after 12 m
    s = {k: v.clone() for k, v in b.items()}
    applied = insert_stopped_obstacle(s, torch.tensor([1.0, 1.0]), torch.tensor([2.0, 2.0]), 0.1, 4.8, 2.0)
    assert applied.tolist() == [False, False]  # D = 50 m > 12 m; 1.2 m/s: D = 0.72 m < 1 m
    for k in b:
        assert torch.equal(s[k], b[k])


def test_switch_in_the_augmentation_is_off_by_default_and_reproducible():
    b = _batch(speeds=(10.0, 8.0, 0.0))
    off = EgoPerturbation(AugmentConfig(probability=0.0, frame="route"))
    out = off(dict(b), generator=torch.Generator().manual_seed(1))
    assert all(torch.equal(out[k], b[k]) for k in b)
    aug = EgoPerturbation(AugmentConfig(probability=0.0, obstacle_probability=1.0, frame="route"))
    one = aug(dict(b), generator=torch.Generator().manual_seed(1))
    two = aug(dict(b), generator=torch.Generator().manual_seed(1))
    assert all(torch.equal(one[k], two[k]) for k in b)
    moved = [not torch.equal(one["agents_future"][i, 0], b["agents_future"][i, 0]) for i in range(3)]
    assert moved == [True, True, False]  # the stopped ego is not eligible
    assert torch.equal(b["agents_future"], _batch(speeds=(10.0, 8.0, 0.0))["agents_future"])  # input untouched
    with pytest.raises(ValueError, match="obstacle_decel_max_mps2"):
        AugmentConfig(obstacle_decel_min_mps2=3.0, obstacle_decel_max_mps2=2.0)
    with pytest.raises(ValueError, match="obstacle_probability"):
        AugmentConfig(obstacle_probability=float("nan"))


def test_training_yaml_lists_every_augmentation_field_at_its_default():
    """`pidimt train augment.X=...` needs X in the packaged config (hydra's struct mode refuses unknown keys)."""
    import dataclasses
    from pathlib import Path

    from omegaconf import OmegaConf

    import nuplan_pidimt

    yaml = Path(nuplan_pidimt.__file__).parent / "config_pkg" / "training" / "pidimt.yaml"
    block = OmegaConf.to_container(OmegaConf.load(yaml).augment)
    defaults = {f.name: f.default for f in dataclasses.fields(AugmentConfig) if f.name != "frame"}
    assert set(block) >= set(defaults), sorted(set(defaults) - set(block))
    for name, value in defaults.items():
        assert block[name] == value, name
