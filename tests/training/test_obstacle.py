"""The counterfactual stopped obstacle: hand-computed re-timing and placement, the switch in EgoPerturbation."""
import math

import pytest
import torch

from nuplan_pidimt.config import FeatureConfig
from nuplan_pidimt.schema import AgentChannel as A, FutureChannel as F, StaticChannel as S, random_batch
from nuplan_pidimt.training.augment import AugmentConfig, EgoPerturbation
from nuplan_pidimt.training.obstacle import REAR_OVERHANG_M, braking_arclength, insert_stopped_obstacle


def _batch(num_neighbors=4, predicted=2, speeds=(10.0,)):
    cfg = FeatureConfig(past_frames=6, future_steps=80, num_neighbors=num_neighbors,
                        num_predicted_neighbors=predicted, max_vulnerable_agents=1, num_static_objects=2,
                        num_lanes=4, lane_points=5, num_route_lanes=2)
    b = random_batch(cfg, len(speeds), generator=torch.Generator().manual_seed(0))
    t = torch.arange(1, 81, dtype=torch.float32) * 0.1
    b["agents_past"][:, 1:, :, A.Y] = 30.0  # the random neighbours and objects off the ego's corridor
    b["static_objects"][:, :, S.Y] = 30.0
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


def test_braking_arclength_hand_computed_with_and_without_the_ramp():
    times = torch.tensor([0.5, 1.0, 2.0, 5.5, 8.0], dtype=torch.float64)
    # no ramp: v0 10, a 2.5: 10 t - 1.25 t^2 until 4 s, D = 20 m
    s, d = braking_arclength(torch.tensor([10.0], dtype=torch.float64), torch.tensor([2.5], dtype=torch.float64),
                             0.0, times)
    assert s[0].tolist() == pytest.approx([4.6875, 8.75, 15.0, 20.0, 20.0]) and float(d[0]) == pytest.approx(20.0)
    # ramp 1 s: v0 10, a 2: s(0.5) = 5 - 2 * 0.125 / 6; v1 = 9 at s1 = 10 - 1/3; D = s1 + 81 / 4 at 5.5 s
    # v0 1, a 3: stops inside the ramp at t_s = sqrt(2/3) after D = 2 t_s / 3
    v0 = torch.tensor([10.0, 1.0], dtype=torch.float64)
    s, d = braking_arclength(v0, torch.tensor([2.0, 3.0], dtype=torch.float64), 1.0, times)
    s1 = 10.0 - 1.0 / 3.0
    assert s[0].tolist() == pytest.approx([5.0 - 0.25 / 6.0, s1, s1 + 9.0 - 1.0, s1 + 20.25, s1 + 20.25])
    t_s = math.sqrt(2.0 / 3.0)
    assert float(d[1]) == pytest.approx(2.0 * t_s / 3.0)
    assert s[1].tolist() == pytest.approx([0.5 - 3.0 * 0.125 / 6.0] + [2.0 * t_s / 3.0] * 4)
    # the ramp bounds the jerk of the onset at a / ramp (the step at standstill remains); speed never negative
    fine = torch.arange(1, 81, dtype=torch.float64) * 0.1
    s, _ = braking_arclength(torch.tensor([12.0, 3.0], dtype=torch.float64),
                             torch.tensor([3.5, 3.5], dtype=torch.float64), 1.0, fine)
    x = torch.cat([torch.tensor([[-1.2, 0.0], [-0.3, 0.0]], dtype=torch.float64), s], dim=1)  # at v0 before now
    v = torch.diff(x, dim=1) / 0.1
    jerk = torch.diff(v, n=2, dim=1) / 0.01
    assert float(v.min()) >= -1e-9 and float(jerk[:, :9].abs().max()) <= 3.5 + 0.2  # the first 1.2 s
    step, _ = braking_arclength(torch.tensor([12.0], dtype=torch.float64), torch.tensor([3.5], dtype=torch.float64),
                                0.0, fine)
    v_step = torch.diff(torch.cat([torch.tensor([[-1.2, 0.0]], dtype=torch.float64), step], dim=1), dim=1) / 0.1
    assert float((torch.diff(v_step, n=2, dim=1) / 0.01)[:, :9].abs().max()) > 10.0  # without it: a jerk step


def test_stopped_ego_holds_behind_a_car_and_a_logged_car_in_the_way_blocks_the_insertion():
    b = _batch(speeds=(0.0, 10.0, 10.0))
    car = torch.tensor([0.3, 1.0, 0.0, 0.0, 0.0, 2.0, 4.8, 1.0])  # y, cos, sin, vx, vy, width, length, vehicle
    for i, x in ((1, 25.0), (2, 60.0)):  # a logged car 25 m ahead in the corridor; one 60 m ahead: room
        b["agents_past"][i, 1, :, [A.Y, A.COS, A.SIN, A.VX, A.VY, A.WIDTH, A.LENGTH, A.VEHICLE]] = car
        b["agents_past"][i, 1, :, A.X] = x
        b["agents_past_mask"][i, 1] = True
    s = {k: v.clone() for k, v in b.items()}
    applied = insert_stopped_obstacle(s, torch.tensor([2.0, 2.5, 2.5]), torch.tensor([2.0, 2.0, 2.0]), 0.1,
                                      4.8, 2.0, ramp_s=0.0, min_stop_m=0.0)
    # sample 1: the car's far end at 20 + 3.87 + 2 + 4.8 = 30.67 m (+ 2 m clear) is beyond the logged car's rear
    assert applied.tolist() == [True, False, True]
    assert torch.all(s["agents_future"][0, 0] == 0.0)  # stopped: it holds its pose
    assert float(s["agents_past"][0, -1, -1, A.X]) == pytest.approx((5.0 - REAR_OVERHANG_M) + 2.0 + 2.4, abs=1e-4)
    assert torch.equal(s["agents_future"][1], b["agents_future"][1])


def test_a_standing_logged_lead_is_the_obstacle_hand_computed():
    b = _batch(speeds=(5.0, 0.0, 5.0, 10.0), predicted=2)
    car = torch.tensor([0.3, 1.0, 0.0, 0.0, 2.0, 4.8, 1.0])  # y, cos, sin, vy, width, length, vehicle
    for i, (x, v) in enumerate(((20.0, 0.0), (6.0, 0.1), (15.0, 5.0), (12.0, 0.0))):
        b["agents_past"][i, 1, :, [A.Y, A.COS, A.SIN, A.VY, A.WIDTH, A.LENGTH, A.VEHICLE]] = car
        b["agents_past"][i, 1, :, A.X], b["agents_past"][i, 1, :, A.VX] = x, v
        b["agents_past_mask"][i, 1] = True
    s = {k: v.clone() for k, v in b.items()}
    applied = insert_stopped_obstacle(s, torch.full((4,), 2.5), torch.full((4,), 2.0), 0.1, 4.8, 2.0,
                                      min_stop_m=0.0, logged_lead=True, max_decel_mps2=3.5)
    # 0: stops g = 2 m behind the car's rear at 20 - 2.4 m: after 17.6 - 3.87 - 2 m (a = 25 / (2 D) = 1.07 m/s^2)
    # 1: stopped 6 m behind: holds; 2: the lead moves, and an inserted car (far end 5 + 3.87 + 2 + 4.8 m, + 2 m
    # clear) would not fit before its rear at 12.6 m: left alone;
    # 3: 10 m/s with 12 - 2.4 - 3.87 - 2 = 3.73 m to go needs 13.4 m/s^2 > 3.5: left alone
    assert applied.tolist() == [True, True, False, False]
    stop = 17.6 - (5.0 - REAR_OVERHANG_M) - 2.0
    x = s["agents_future"][0, 0, :, 0]
    assert float(x[-1]) == pytest.approx(stop, abs=1e-3)
    a = 25.0 / (2 * stop)
    k = int(5.0 / a * 10) - 1  # a frame before the stop: 5 t - a t^2 / 2
    assert float(x[k]) == pytest.approx(5.0 * (k + 1) * 0.1 - 0.5 * a * ((k + 1) * 0.1) ** 2, abs=1e-3)
    assert torch.all(s["agents_future"][1, 0] == 0.0)
    for i in (0, 1):  # the lead is decoded (slot 1): it stands at its current pose; no car is inserted
        assert torch.allclose(s["agents_future"][i, 1, :, 0], b["agents_past"][i, 1, -1, A.X].expand(80))
        assert torch.equal(s["agents_past"][i, 2:], b["agents_past"][i, 2:])
    for i in (2, 3):
        assert all(torch.equal(s[key][i], b[key][i]) for key in b)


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
    with pytest.raises(ValueError, match="obstacle_brake_ramp_s"):
        AugmentConfig(obstacle_brake_ramp_s=float("inf"))
    stopped_too = EgoPerturbation(AugmentConfig(probability=0.0, obstacle_probability=1.0, frame="route",
                                                obstacle_min_speed_mps=0.0, obstacle_min_stop_m=0.0))
    three = stopped_too(dict(b), generator=torch.Generator().manual_seed(1))
    assert bool(three["agents_past_mask"][2, -1].all()) and float(three["agents_past"][2, -1, -1, A.VX]) == 0.0
    assert float(three["agents_past"][2, -1, -1, A.X]) > 5.0  # a car stands ahead of the stopped ego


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
