"""StateNormalizer and compute_norm_stats: hand-computed statistics, padding re-zeroed, bad stats rejected."""
from __future__ import annotations

import pytest
import torch

from nuplan_pidimt.model.normalizer import STAT_GROUPS, StateNormalizer, compute_norm_stats
from nuplan_pidimt.model.testing import TINY_FEATURES
from nuplan_pidimt.schema import AgentChannel, LaneChannel, random_batch


def _batch(seed=0):
    return random_batch(TINY_FEATURES, 2, generator=torch.Generator().manual_seed(seed), fill=0.6)


def test_state_roundtrip_and_defaults():
    n = StateNormalizer()
    x = torch.tensor([[30.0, -20.0, 0.6, 0.8]])
    torch.testing.assert_close(n.normalize_state(x), torch.tensor([[1.0, -1.0, 0.6, 0.8]]))
    torch.testing.assert_close(n.denormalize_state(n.normalize_state(x)), x)
    stats = n.stats()
    assert sorted(stats) == sorted(f"{g}_{s}" for g in STAT_GROUPS for s in ("mean", "std"))
    assert stats["state_mean"] == [10.0, 0.0, 0.0, 0.0] and stats["state_std"] == [20.0, 20.0, 1.0, 1.0]


def test_padded_rows_stay_zero_and_one_hots_untouched():
    n = StateNormalizer()
    batch = _batch()
    out = n.normalize_inputs(batch)
    pad = ~batch["agents_past_mask"]
    assert torch.equal(out["agents_past"][pad], torch.zeros_like(out["agents_past"][pad]))
    valid = batch["agents_past_mask"]
    ap, apn = batch["agents_past"][valid], out["agents_past"][valid]
    torch.testing.assert_close(apn[:, AgentChannel.X], (ap[:, AgentChannel.X] - 10.0) / 20.0)
    assert torch.equal(apn[:, AgentChannel.VEHICLE:], ap[:, AgentChannel.VEHICLE:])
    lane_pad = ~batch["lanes_mask"]
    assert torch.equal(out["lanes"][lane_pad], torch.zeros_like(out["lanes"][lane_pad]))
    assert torch.equal(out["lanes"][~lane_pad][..., LaneChannel.TL_GREEN:],
                       batch["lanes"][~lane_pad][..., LaneChannel.TL_GREEN:])
    no_limit = ~(batch["lanes_has_speed_limit"] & batch["lanes_mask"])
    assert torch.equal(out["lanes_speed_limit"][no_limit], torch.zeros_like(out["lanes_speed_limit"][no_limit]))


def test_compute_norm_stats_hand_computed():
    batch = _batch()
    # two valid agent frames only, with known x values 2 and 6 -> mean 4, std 2
    batch["agents_past_mask"][:] = False
    batch["agents_past_mask"][0, 0, 0] = True
    batch["agents_past_mask"][1, 0, 0] = True
    batch["agents_past"][0, 0, 0, AgentChannel.X] = 2.0
    batch["agents_past"][1, 0, 0, AgentChannel.X] = 6.0
    batch["agents_past"][:, 0, 0, AgentChannel.VX] = 3.0  # constant channel -> std floored, mean 3
    # speed limits: two lanes with limits 10 and 20, everything else without
    batch["lanes_has_speed_limit"][:] = False
    batch["lanes_mask"][0, :2] = True
    batch["lanes_has_speed_limit"][0, :2] = True
    batch["lanes_speed_limit"][0, :2] = torch.tensor([10.0, 20.0])
    # future targets: x of valid frames 0 and 4 -> mean 2, std 2
    batch["agents_future_mask"][:] = False
    batch["agents_future_mask"][0, 0, :2] = True
    batch["agents_future"][0, 0, :2, 0] = torch.tensor([0.0, 4.0])
    stats = compute_norm_stats([batch])
    assert stats["agents_past_mean"][AgentChannel.X] == pytest.approx(4.0)
    assert stats["agents_past_std"][AgentChannel.X] == pytest.approx(2.0)
    assert stats["agents_past_mean"][AgentChannel.VX] == pytest.approx(3.0)
    assert stats["agents_past_std"][AgentChannel.VX] == pytest.approx(1e-3)
    assert stats["agents_past_mean"][AgentChannel.COS] == 0.0 and stats["agents_past_std"][AgentChannel.COS] == 1.0
    assert stats["agents_past_mean"][AgentChannel.VEHICLE] == 0.0  # one-hot untouched
    assert stats["speed_limit_mean"] == [pytest.approx(15.0)] and stats["speed_limit_std"] == [pytest.approx(5.0)]
    assert stats["state_mean"][0] == pytest.approx(2.0) and stats["state_std"][0] == pytest.approx(2.0)
    assert stats["state_mean"][2:] == [0.0, 0.0] and stats["state_std"][2:] == [1.0, 1.0]
    n = StateNormalizer()
    n.set_stats(stats)  # accepted as a whole
    assert n.stats()["agents_past_mean"][AgentChannel.X] == pytest.approx(4.0)


def test_compute_norm_stats_over_several_batches_equals_pooled():
    b1, b2 = _batch(1), _batch(2)
    cat = {k: torch.cat([b1[k], b2[k]]) for k in b1}
    s_sep, s_cat = compute_norm_stats([b1, b2]), compute_norm_stats([cat])
    for key in s_sep:
        assert s_sep[key] == pytest.approx(s_cat[key], rel=1e-6, abs=1e-6), key


def test_bad_stats_are_rejected():
    n = StateNormalizer()
    with pytest.raises(ValueError, match="unknown"):
        n.set_stats({"velocity_mean": [0.0]})
    with pytest.raises(ValueError, match="needs 4 values"):
        n.set_stats({"state_mean": [0.0, 1.0]})
    with pytest.raises(ValueError, match="> 0"):
        n.set_stats({"state_std": [1.0, 0.0, 1.0, 1.0]})
    with pytest.raises(ValueError, match="no batches"):
        compute_norm_stats([])


def test_stats_are_buffers_in_state_dict():
    n = StateNormalizer()
    n.set_stats({"state_mean": [1.0, 2.0, 0.0, 0.0]})
    m = StateNormalizer()
    m.load_state_dict(n.state_dict())
    assert m.stats()["state_mean"] == [1.0, 2.0, 0.0, 0.0]
    assert "state_mean" in n.state_dict() and "agents_past_std" in n.state_dict()
