"""Ego-state perturbation: quintic boundary conditions, rigid re-centring, untouched samples, padding."""
from __future__ import annotations

import math

import pytest
import torch

from nuplan_pidimt.schema import AgentChannel, EgoChannel, validate_batch
from nuplan_pidimt.training.augment import AugmentConfig, EgoPerturbation, eval_quintic, quintic_coefficients
from nuplan_pidimt.training.testing import TINY_FEATURES, structured_samples
from nuplan_pidimt.training.trainer import collate


CFG = AugmentConfig(probability=1.0, refit_horizon_s=2.0, future_dt_s=TINY_FEATURES.future_dt_s)


def _batch(n: int = 6) -> dict:
    return collate(structured_samples(n, TINY_FEATURES, seed=3))


def test_quintic_meets_both_boundary_conditions() -> None:
    p0, v0, a0 = torch.tensor([1.0]), torch.tensor([2.0]), torch.tensor([-0.5])
    p1, v1, a1 = torch.tensor([9.0]), torch.tensor([4.0]), torch.tensor([0.3])
    coef = quintic_coefficients(p0, v0, a0, p1, v1, a1, 2.0)
    t = torch.tensor([0.0, 2.0], dtype=torch.float64)
    pos, vel = eval_quintic(coef, t)
    acc = coef[..., 2:] @ torch.stack([torch.tensor([2.0, 6 * x, 12 * x ** 2, 20 * x ** 3]) for x in t], -1).double()
    assert pos[0].tolist() == pytest.approx([1.0, 9.0])
    assert vel[0].tolist() == pytest.approx([2.0, 4.0])
    assert acc[0].tolist() == pytest.approx([-0.5, 0.3])


def test_probability_zero_or_disabled_is_the_identity() -> None:
    batch = _batch()
    for cfg in (AugmentConfig(probability=0.0), AugmentConfig(enabled=False)):
        out = EgoPerturbation(cfg)(batch, generator=torch.Generator().manual_seed(0))
        assert all(torch.equal(out[k], batch[k]) for k in batch)


def test_slow_egos_are_never_perturbed_and_others_are() -> None:
    batch = _batch()
    batch["ego_current"][:3, EgoChannel.VX] = 1.0  # below min_speed_mps = 2
    out = EgoPerturbation(CFG)(batch, generator=torch.Generator().manual_seed(0))
    for k in batch:
        assert torch.equal(out[k][:3], batch[k][:3]), k
    assert not torch.equal(out["agents_future"][3:], batch["agents_future"][3:])


def test_scene_is_re_centred_rigidly_into_the_perturbed_frame() -> None:
    batch = _batch()
    aug = EgoPerturbation(CFG)
    gen = torch.Generator().manual_seed(7)
    _, noise = aug.draw(6, torch.Generator().manual_seed(7))
    out = aug(batch, generator=gen)
    validate_batch(out, TINY_FEATURES, require_targets=True)
    dx, dy, yaw = noise[:, 0], noise[:, 1], noise[:, 2]
    for i in range(6):
        c, s = math.cos(float(yaw[i])), math.sin(float(yaw[i]))
        # a neighbour's current position: p' = R(-yaw) (p - d)
        if batch["agents_past_mask"][i, 1, -1]:
            x, y = batch["agents_past"][i, 1, -1, 0:2].tolist()
            x, y = x - float(dx[i]), y - float(dy[i])
            exp = [c * x + s * y, -s * x + c * y]
            assert out["agents_past"][i, 1, -1, 0:2].tolist() == pytest.approx(exp, abs=1e-4)
        # distances between lane points are preserved (rigid transform)
        if batch["lanes_mask"][i, 0]:
            d_in = (batch["lanes"][i, 0, 0, 0:2] - batch["lanes"][i, 0, -1, 0:2]).norm()
            d_out = (out["lanes"][i, 0, 0, 0:2] - out["lanes"][i, 0, -1, 0:2]).norm()
            assert float(d_out) == pytest.approx(float(d_in), abs=1e-4)
        # the ego's current frame is the new origin, with the perturbed body velocity
        assert out["agents_past"][i, 0, -1, 0:4].tolist() == [0.0, 0.0, 1.0, 0.0]
        assert out["ego_current"][i, 0:4].tolist() == [0.0, 0.0, 1.0, 0.0]
        vx = float(batch["ego_current"][i, EgoChannel.VX] + noise[i, 3])
        assert float(out["ego_current"][i, EgoChannel.VX]) == pytest.approx(vx, abs=1e-5)
        assert float(out["agents_past"][i, 0, -1, AgentChannel.VX]) == pytest.approx(vx, abs=1e-5)
        # beyond the refit horizon the ego future is the logged one, only re-centred
        n = CFG.refit_steps
        x, y = (batch["agents_future"][i, 0, n + 1, 0:2] - noise[i, 0:2]).tolist()
        assert out["agents_future"][i, 0, n + 1, 0:2].tolist() == pytest.approx([c * x + s * y, -s * x + c * y],
                                                                                 abs=1e-4)
        # the refit is continuous with the logged future at the horizon (same point, re-centred)
        x, y = (batch["agents_future"][i, 0, n - 1, 0:2] - noise[i, 0:2]).tolist()
        assert out["agents_future"][i, 0, n - 1, 0:2].tolist() == pytest.approx([c * x + s * y, -s * x + c * y],
                                                                                 abs=1e-3)
    # the first refitted frame starts near the origin, moving along +x at about the perturbed speed
    first = out["agents_future"][:, 0, 0, 0:2]
    speeds = batch["ego_current"][:, EgoChannel.VX] + noise[:, 3]
    assert torch.allclose(first[:, 0], speeds * CFG.future_dt_s, atol=0.05)


def test_padding_stays_zero_after_augmentation() -> None:
    batch = _batch()
    batch["lanes_mask"][:, -1] = False
    batch["lanes"][:, -1] = 0.0
    batch["agents_past_mask"][:, -1] = False
    batch["agents_past"][:, -1] = 0.0
    out = EgoPerturbation(CFG)(batch, generator=torch.Generator().manual_seed(1))
    assert torch.count_nonzero(out["lanes"][:, -1]) == 0
    assert torch.count_nonzero(out["agents_past"][:, -1]) == 0


def test_draws_do_not_depend_on_the_data() -> None:
    aug = EgoPerturbation(CFG)
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    b = _batch()
    slow = _batch()
    slow["ego_current"][:, EgoChannel.VX] = 0.0
    aug(b, generator=g1)
    aug(slow, generator=g2)
    assert torch.equal(g1.get_state(), g2.get_state())


def test_route_frame_perturbs_the_ego_in_its_own_frame_and_keeps_the_scene() -> None:
    batch = _batch()
    x0, y0, yaw0 = 0.0, 1.5, 0.2  # the ego's current pose in the route frame (not the origin)
    now = batch["agents_past"][:, 0, -1]
    now[:, AgentChannel.X], now[:, AgentChannel.Y] = x0, y0
    now[:, AgentChannel.COS], now[:, AgentChannel.SIN] = math.cos(yaw0), math.sin(yaw0)
    cfg = AugmentConfig(probability=1.0, refit_horizon_s=2.0, future_dt_s=TINY_FEATURES.future_dt_s, frame="route")
    aug = EgoPerturbation(cfg)
    _, noise = aug.draw(6, torch.Generator().manual_seed(5))
    out = aug(batch, generator=torch.Generator().manual_seed(5))
    validate_batch(out, TINY_FEATURES, require_targets=True)
    for key in ("lanes", "route_lanes", "static_objects"):
        assert torch.equal(out[key], batch[key]), key
    assert torch.equal(out["agents_past"][:, 1:], batch["agents_past"][:, 1:])  # neighbours stay
    assert torch.equal(out["agents_past"][:, 0, :-1], batch["agents_past"][:, 0, :-1])  # the ego's history too
    for i in range(6):
        dx, dy, dyaw = (float(v) for v in noise[i, :3])
        c, s = math.cos(yaw0), math.sin(yaw0)  # the offset is drawn in the ego's frame: p = p0 + R(yaw0) (dx, dy)
        got = out["agents_past"][i, 0, -1]
        assert float(got[AgentChannel.X]) == pytest.approx(x0 + c * dx - s * dy, abs=1e-5)
        assert float(got[AgentChannel.Y]) == pytest.approx(y0 + s * dx + c * dy, abs=1e-5)
        assert math.atan2(float(got[AgentChannel.SIN]), float(got[AgentChannel.COS])) == pytest.approx(
            yaw0 + dyaw, abs=1e-5)
        # the refitted future starts from there: frame 1 lies within one step of travel of the new position
        first = out["agents_future"][i, 0, 0, :2]
        speed = float(out["ego_current"][i, EgoChannel.VX])
        assert float(torch.linalg.norm(first - got[AgentChannel.X:AgentChannel.Y + 1])) <= abs(speed) * 0.1 + 0.1
    with pytest.raises(ValueError, match="frame"):
        AugmentConfig(frame="frenet")


def _stopped_batch(n: int = 6) -> dict:
    """Egos stopped at the origin (heading +x) whose logged futures stay there."""
    batch = _batch(n)
    batch["ego_current"][:, EgoChannel.VX:EgoChannel.AY + 1] = 0.0
    batch["agents_past"][:, 0, -1, AgentChannel.VX:AgentChannel.VY + 1] = 0.0
    batch["agents_future"][:, 0] = 0.0
    batch["agents_future_mask"][:, 0] = True
    return batch


def test_approach_places_a_stopped_ego_behind_its_stop_and_brakes_into_it() -> None:
    """The approach perturbation (hand-computed): d = v_add * T / 2 behind, v_add more speed; in the perturbed frame
    the refitted future is the quintic p(t) = v_add T (tau - tau^3 + tau^4 / 2), tau = t / T, which rises
    monotonically to the logged stop at d and stays there."""
    cfg = AugmentConfig(probability=0.0, approach_probability=1.0, refit_horizon_s=2.0,
                        future_dt_s=TINY_FEATURES.future_dt_s)
    aug = EgoPerturbation(cfg)
    batch = _stopped_batch()
    g = torch.Generator().manual_seed(7)
    aug.draw(6, g)  # the plain perturbation's draws come first
    _, noise = aug.draw_approach(6, g)
    out = aug(batch, generator=torch.Generator().manual_seed(7))
    validate_batch(out, TINY_FEATURES, require_targets=True)
    dt, n = cfg.future_dt_s, cfg.refit_steps
    for i in range(6):
        v_add = float(out["ego_current"][i, EgoChannel.VX])
        assert 0.5 <= v_add <= 2.5 and v_add == pytest.approx(float(noise[i, 3]))
        d = 0.5 * v_add * 2.0
        x = out["agents_future"][i, 0, :, 0]
        tau = torch.arange(1, n + 1, dtype=torch.float64) * dt / 2.0
        expected = v_add * 2.0 * (tau - tau ** 3 + 0.5 * tau ** 4)
        torch.testing.assert_close(x[:n].double(), expected, rtol=0.0, atol=1e-4)
        assert float(x[n - 1]) == pytest.approx(d, abs=1e-4) and bool((x[n:] - d).abs().max() < 1e-4)
        assert bool((x[1:] - x[:-1] >= -1e-6).all())  # never backwards
        assert float(out["agents_future"][i, 0, :, 1].abs().max()) < 1e-5  # straight along the heading
    # moving egos are left to the plain perturbation (here probability 0: unchanged)
    moving = _batch()
    moving["ego_current"][:, EgoChannel.VX] = 5.0
    same = aug(moving, generator=torch.Generator().manual_seed(7))
    assert all(torch.equal(same[k], moving[k]) for k in moving)


def test_approach_draws_do_not_depend_on_the_data_and_bad_values_are_refused() -> None:
    cfg = AugmentConfig(probability=0.5, approach_probability=0.5, future_dt_s=TINY_FEATURES.future_dt_s)
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    EgoPerturbation(cfg)(_batch(), generator=g1)
    EgoPerturbation(cfg)(_stopped_batch(), generator=g2)
    assert torch.equal(g1.get_state(), g2.get_state())
    for bad in ({"approach_probability": float("nan")}, {"approach_probability": 1.5},
                {"approach_speed_max_mps": float("inf")}, {"approach_speed_max_mps": 0.2},
                {"probability": float("nan")}, {"y_range_m": float("nan")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            AugmentConfig(**bad)
