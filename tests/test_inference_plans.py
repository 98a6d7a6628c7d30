"""sample_plans: encoder once per call, clamp, seeds, units and headings, PHNN on/off, no_grad / inference_mode."""
from __future__ import annotations


import pytest
import torch

from nuplan_pidimt.inference import sample_plans
from nuplan_pidimt.model.normalizer import StateNormalizer
from nuplan_pidimt.model.pidimt import PiDiMT, current_state

from tests.helpers.sampling import FEAT, StandIn, make_batch, tiny_cfg


@pytest.mark.parametrize("steps", [3, 10, 20])
def test_encoder_once_denoiser_per_step_and_clamp(steps: int) -> None:
    cfg = tiny_cfg(phnn=False)
    model = StandIn(cfg, lambda x, t: 0.5 * x)
    batch = make_batch()
    sample_plans(model, batch, steps=steps, generator=torch.Generator().manual_seed(0))
    assert model.encode_calls == 1
    assert len(model.inputs) == steps + 1  # + denoise-to-zero
    cur = model.normalizer.normalize_state(current_state(batch, cfg))
    assert all(torch.equal(x[:, :, 0], cur) for x in model.inputs)  # every step saw the exact current state


def test_seeded_sampling_is_deterministic_and_seeds_differ() -> None:
    cfg = tiny_cfg(phnn=False)
    model = StandIn(cfg, lambda x, t: 0.5 * x + 0.1)
    batch = make_batch()
    a = sample_plans(model, batch, generator=torch.Generator().manual_seed(11)).trajectories
    b = sample_plans(model, batch, generator=torch.Generator().manual_seed(11)).trajectories
    c = sample_plans(model, batch, generator=torch.Generator().manual_seed(12)).trajectories
    assert torch.equal(a, b) and not torch.equal(a, c)
    # temperature 0: no randomness at all
    z1 = sample_plans(model, batch, temperature=0.0, generator=torch.Generator().manual_seed(1)).trajectories
    z2 = sample_plans(model, batch, temperature=0.0, generator=torch.Generator().manual_seed(2)).trajectories
    assert torch.equal(z1, z2)


def test_physical_units_headings_and_invalid_rows() -> None:
    cfg = tiny_cfg(phnn=False)
    t_frames = FEAT.future_steps
    n = FEAT.num_decoded_agents
    k = torch.arange(1, t_frames + 1, dtype=torch.float32)
    heading = 0.05 * k
    plan = torch.zeros(3, n, 1 + t_frames, 4)
    plan[:, :, 1:, 0] = 2.0 * k
    plan[:, :, 1:, 1] = 0.3 * k
    plan[:, :, 1:, 2], plan[:, :, 1:, 3] = torch.cos(heading), torch.sin(heading)
    normalizer = StateNormalizer()
    plan_n = normalizer.normalize_state(plan)
    model = StandIn(cfg, lambda x, t: plan_n.clone())  # the x0 oracle of a fixed plan
    batch = make_batch()
    out = sample_plans(model, batch, steps=4)
    assert out.trajectories.shape == (3, n, t_frames, 3) and out.ego.shape == (3, t_frames, 3)
    assert torch.equal(out.trajectories, out.raw_trajectories) and out.a_est is None
    valid = out.agent_valid
    assert not bool(valid[0, 2]) and bool(valid[1, 2])
    assert torch.equal(out.trajectories[0, 2], torch.zeros(t_frames, 3))  # invalid row zeroed
    assert torch.allclose(out.trajectories[1, 1, :, 0], 2.0 * k, atol=1e-4)
    assert torch.allclose(out.trajectories[1, 1, :, 1], 0.3 * k, atol=1e-4)
    assert torch.allclose(out.trajectories[1, 1, :, 2], heading, atol=1e-5)


def test_phnn_refines_only_the_ego_segment_and_survives_inference_mode() -> None:
    cfg = tiny_cfg(phnn=True, learned=True)
    t_frames = FEAT.future_steps
    k = torch.arange(0, t_frames + 1, dtype=torch.float32)
    plan = torch.zeros(3, FEAT.num_decoded_agents, 1 + t_frames, 4)
    plan[..., 0] = 1.0 * k  # 10 m/s straight ahead
    plan[..., 2] = 1.0
    torch.manual_seed(0)
    model = StandIn(cfg, lambda x, t: plan_n)
    plan_n = model.normalizer.normalize_state(plan)
    torch.nn.init.normal_(model.phnn.hamiltonian_net[-1].weight, std=0.1)
    batch = make_batch()
    out = sample_plans(model, batch, steps=4)
    assert out.a_est is not None and out.a_est.shape == (3,)
    assert torch.equal(out.trajectories[:, 1:], out.raw_trajectories[:, 1:])  # neighbours untouched
    assert not torch.allclose(out.ego[:, :4], out.raw_trajectories[:, 0, :4])  # ego segment refined
    off = sample_plans(model, batch, steps=4, use_phnn=False)
    assert torch.equal(off.trajectories, off.raw_trajectories)
    with torch.inference_mode():
        out_im = sample_plans(model, batch, steps=4)
    with torch.no_grad():
        out_ng = sample_plans(model, batch, steps=4)
    assert torch.allclose(out_im.trajectories, out.trajectories, atol=1e-6)
    assert torch.allclose(out_ng.trajectories, out.trajectories, atol=1e-6)
    with pytest.raises(ValueError, match="no enabled PHNN"):
        sample_plans(StandIn(tiny_cfg(phnn=False), lambda x, t: x), batch, use_phnn=True)


def test_real_network_encodes_once_and_is_seeded() -> None:
    torch.manual_seed(0)
    model = PiDiMT(tiny_cfg(phnn=True)).eval()
    calls = []
    original = model.encode

    def spy(batch, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(1)
        return original(batch, **kwargs)

    model.encode = spy  # instance attribute shadows the method
    batch = make_batch(5)
    a = sample_plans(model, batch, steps=5, generator=torch.Generator().manual_seed(3))
    assert len(calls) == 1
    b = sample_plans(model, batch, steps=5, generator=torch.Generator().manual_seed(3))
    assert len(calls) == 2
    assert torch.equal(a.trajectories, b.trajectories)
    assert a.trajectories.shape == (3, FEAT.num_decoded_agents, FEAT.future_steps, 3)
    assert bool(torch.isfinite(a.trajectories).all())


def test_bad_arguments_raise() -> None:
    model = StandIn(tiny_cfg(phnn=False), lambda x, t: x)
    with pytest.raises(ValueError, match="steps"):
        sample_plans(model, make_batch(), steps=0)
    with pytest.raises(ValueError, match="temperature"):
        sample_plans(model, make_batch(), temperature=-1.0)
