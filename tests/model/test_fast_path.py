"""The inference fast path gives the reference path's plans: sample_plans(fast=True) against fast=False on the
shipped checkpoints and a random-weight base network, with and without the collision constraint and the speed
smoothing; and each fast piece against its reference (Mamba, MoE, Mixer encoders, pruned pose pairing,
prepared conditioning)."""
from __future__ import annotations

import copy
import dataclasses
import os
from pathlib import Path

import pytest
import torch

from nuplan_pidimt.checkpoint import build_model, load_checkpoint
from nuplan_pidimt.config import CollisionGuidanceConfig, MoEConfig, SpeedSmoothingConfig, get_preset
from nuplan_pidimt.inference import sample_plans
from nuplan_pidimt.model.encoders import MIXER_CHUNK_ROWS, MixerEncoder
from nuplan_pidimt.model.mamba import Mamba
from nuplan_pidimt.model.moe import HybridMoE
from nuplan_pidimt.model.pidimt import PiDiMT
from nuplan_pidimt.model.testing import randomize_zero_init, tiny_config
from nuplan_pidimt.postprocess import collision
from nuplan_pidimt.postprocess.collision import CollisionGuidance
from nuplan_pidimt.postprocess.pipeline import PostProcessing
from nuplan_pidimt.postprocess.speed_profile import SpeedSmoother
from nuplan_pidimt.schema import random_batch

CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"
PLAN_ATOL = 1e-3  # [m], [rad]: float rounding of the network (~1e-5 m measured) and what the projections make of it


def _model(which: str) -> PiDiMT:
    if which == "base":  # random weights, adaLN-Zero heads filled so that every sub-path matters
        torch.manual_seed(0)
        model = PiDiMT(get_preset("base")).eval()
        randomize_zero_init(model, std=0.05)
        return model
    return build_model(load_checkpoint(CHECKPOINTS / f"pidimt_{which}_synth.pt"))


# torch.compile tests: opt-in
needs_compile = pytest.mark.skipif(os.environ.get("PIDIMT_TEST_COMPILE") != "1",
                                   reason="torch.compile takes minutes on a loaded 2-core CPU; "
                                          "set PIDIMT_TEST_COMPILE=1 to run")


def _plans(model: PiDiMT, batch, fast: bool, constraint: bool, smoothing: bool):
    f = model.cfg.features
    guard = CollisionGuidance(CollisionGuidanceConfig(enabled=True), f) if constraint else None
    smoother = SpeedSmoother(SpeedSmoothingConfig(enabled=True), f) if smoothing else None
    with torch.no_grad():
        return sample_plans(model, batch, generator=torch.Generator().manual_seed(3),
                            post=PostProcessing(collision=guard, smoother=smoother), fast=fast)


@pytest.mark.parametrize("which", ["small_route", "small", "base"])
@pytest.mark.parametrize("constraint,smoothing", [(False, False), (True, True), (True, False), (False, True)])
def test_fast_plans_equal_the_reference_path(which: str, constraint: bool, smoothing: bool) -> None:
    model = _model(which)
    batch = random_batch(model.cfg.features, 2, generator=torch.Generator().manual_seed(11), with_targets=False)
    ref = _plans(model, batch, False, constraint, smoothing)
    fast = _plans(model, batch, True, constraint, smoothing)
    torch.testing.assert_close(fast.trajectories, ref.trajectories, rtol=0.0, atol=PLAN_ATOL)
    torch.testing.assert_close(fast.raw_trajectories, ref.raw_trajectories, rtol=0.0, atol=PLAN_ATOL)
    if constraint:
        torch.testing.assert_close(fast.collision_delay, ref.collision_delay, rtol=0.0, atol=PLAN_ATOL)
    assert float(ref.trajectories.abs().max()) > 1.0  # real plans, not zeros


def test_fast_denoise_matches_at_prepared_and_unprepared_times() -> None:
    torch.manual_seed(1)
    model = PiDiMT(tiny_config("base")).eval()
    randomize_zero_init(model, std=0.2)
    f = model.cfg.features
    batch = random_batch(f, 3, generator=torch.Generator().manual_seed(2), with_targets=False)
    x = torch.randn(3, f.num_decoded_agents, 1 + f.future_steps, 4)
    with torch.no_grad():
        ref_ctx, fast_ctx = model.encode(batch), model.encode(batch, fast=True)
        model.prepare_steps(fast_ctx, [0.7, 0.25])
        for t in (0.7, 0.25, 0.5):  # 0.5 was not prepared: computed as the reference does
            tt = torch.full((3,), t)
            torch.testing.assert_close(model.denoise(x, tt, fast_ctx), model.denoise(x, tt, ref_ctx),
                                       rtol=0.0, atol=1e-5)
        mixed = torch.tensor([0.7, 0.25, 0.7])  # samples at different times: no shared prepared entry
        torch.testing.assert_close(model.denoise(x, mixed, fast_ctx), model.denoise(x, mixed, ref_ctx),
                                   rtol=0.0, atol=1e-5)
        many = fast_ctx.repeat_interleave(2)  # several samples per scene keep the fast path
        assert many.fast and many.step_cache is None
        torch.testing.assert_close(model.denoise(x.repeat_interleave(2, 0), torch.full((6,), 0.7), many),
                                   model.denoise(x, torch.full((3,), 0.7), ref_ctx).repeat_interleave(2, 0),
                                   rtol=0.0, atol=1e-5)


@pytest.mark.parametrize("seed", range(3))
def test_mamba_inference_path_equals_forward(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    m = Mamba(32, d_state=8, d_conv=4, expand=2).eval()
    x = torch.randn(3, 11, 32, generator=g)
    mask = torch.rand(3, 11, generator=g) < 0.7
    mask[:, 0] = True
    with torch.no_grad():
        for msk in (mask, None):
            torch.testing.assert_close(m.forward_inference(x, msk), m(x, msk), rtol=0.0, atol=1e-5)


def test_moe_inference_path_equals_forward_and_keeps_the_load_statistics() -> None:
    m = HybridMoE(24, MoEConfig(num_shallow_experts=4, num_deep_experts=1, top_k=2, deep_layers=3)).eval()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 11, 24, generator=g)
    mask = torch.rand(2, 11, generator=g) < 0.7
    with torch.no_grad():
        ref = m(x, mask)
        load = m.last_expert_load.clone()
        fast = m.forward_inference(x, mask)
    torch.testing.assert_close(fast, ref, rtol=0.0, atol=1e-5)
    assert torch.equal(fast[~mask], torch.zeros_like(fast[~mask]))
    assert torch.equal(m.last_expert_load, load)


def test_mixer_encoder_inference_path_gives_the_same_encodings_in_chunks() -> None:
    torch.manual_seed(0)
    enc = MixerEncoder(8, 21, 32, depth=2, dropout=0.0).eval()
    n = 3 * (MIXER_CHUNK_ROWS // 21) + 5  # several chunks
    g = torch.Generator().manual_seed(1)
    x = torch.randn(n, 21, 8, generator=g)
    rows = torch.rand(n, 21, generator=g) < 0.8
    elements = torch.rand(n, generator=g) < 0.9
    with torch.no_grad():
        torch.testing.assert_close(enc(x, rows, elements, fast=True), enc(x, rows, elements), rtol=0.0, atol=1e-5)


def test_crowd_encodings_of_the_fast_context() -> None:
    cfg = get_preset("small")
    cfg = dataclasses.replace(cfg, features=dataclasses.replace(cfg.features, num_neighbors=150))
    torch.manual_seed(0)
    model = PiDiMT(cfg).eval()
    batch = random_batch(cfg.features, 1, generator=torch.Generator().manual_seed(0), with_targets=False, fill=0.9)
    with torch.no_grad():
        ref, fast = model.encode(batch), model.encode(batch, fast=True)
    torch.testing.assert_close(fast.memory, ref.memory, rtol=0.0, atol=1e-5)
    torch.testing.assert_close(fast.route, ref.route, rtol=0.0, atol=1e-5)
    assert torch.equal(fast.memory_mask, ref.memory_mask)


@pytest.mark.parametrize("seed", range(4))
def test_pruned_pose_pairing_is_the_full_pairing(seed: int) -> None:
    """path_bounds(prune=True) computes only the triples a box-level test keeps: the same conflicts, the same
    bounds to float rounding (its projections are per triple, the full pairing's one product per pose)."""
    g = torch.Generator().manual_seed(seed)
    b, k, f, j, c = 2, 12, 13, 60, 3  # 168,480 circle pairs: above _PRUNE_MIN_PAIRS
    step = torch.rand(b, f, 1, generator=g) * 2.0
    heading = torch.cumsum(torch.randn(b, f, generator=g) * 0.1, dim=1)
    ego_h = torch.stack([heading.cos(), heading.sin()], dim=-1)  # [B, F, 2]
    centre = torch.cumsum(step * ego_h, dim=1)
    ego_c, ego_r = collision.box_circles(centre, ego_h, torch.full((b, f), 2.0), torch.full((b, f), 5.0), c)
    arc = torch.cat([torch.zeros(b, 1), torch.cumsum(step[:, 1:, 0], dim=1)], dim=1)
    obs_xy = torch.randn(b, 1, j, 2, generator=g) * 8.0 + torch.tensor([10.0, 0.0])
    obs_xy = obs_xy + torch.randn(b, 1, j, 2, generator=g) * torch.arange(1, k + 1)[None, :, None, None] * 0.2
    ang = torch.rand(b, k, j, generator=g) * 6.283
    obs_h = torch.stack([ang.cos(), ang.sin()], dim=-1)
    size = torch.rand(b, 1, j, generator=g)
    obs_c, obs_r = collision.box_circles(obs_xy, obs_h, 0.5 + size.expand(b, k, j) * 1.5,
                                         1.0 + size.expand(b, k, j) * 4.0, c)
    obs_valid = torch.rand(b, k, j, generator=g) < 0.9
    margin = torch.tensor([1.0, 2.5])
    args = (ego_c, ego_r[:, 0], ego_h, arc, obs_c, obs_r[:, 0], obs_valid, margin)
    full_bound, full_conflict = collision.path_bounds(*args, prune=False)
    bound, conflict = collision.path_bounds(*args, prune=True)
    assert torch.equal(conflict, full_conflict)
    assert torch.equal(torch.isinf(bound), torch.isinf(full_bound))  # the same triples blocked
    torch.testing.assert_close(bound, full_bound, rtol=0.0, atol=1e-5)
    assert bool(torch.isfinite(full_bound).any()) and bool(full_conflict.any())  # the scene has blocks


@needs_compile
def test_compiled_steps_give_the_plans_of_the_eager_fast_path() -> None:
    torch.manual_seed(0)
    model = PiDiMT(tiny_config("base")).eval()
    randomize_zero_init(model, std=0.2)
    batch = random_batch(model.cfg.features, 2, generator=torch.Generator().manual_seed(0), with_targets=False)
    eager = _plans(model, batch, True, True, True)
    model.compile_inference()
    compiled = _plans(model, batch, True, True, True)
    model.compile_inference(False)
    torch.testing.assert_close(compiled.trajectories, eager.trajectories, rtol=0.0, atol=PLAN_ATOL)


def test_compile_inference_leaves_the_state_dict_alone() -> None:
    # torch.compile is lazy: nothing compiles here; the compiled encoder must not register as a submodule
    model = PiDiMT(tiny_config("small")).eval()
    keys = list(model.state_dict())
    model.compile_inference()
    assert list(model.state_dict()) == keys
    model.compile_inference(False)
    assert list(model.state_dict()) == keys


@needs_compile
def test_compiled_encoder_follows_changing_counts_of_valid_agents() -> None:
    # in a simulation the number of valid neighbours changes from step to step: the compiled call must keep
    # giving the eager plans, without compiling once per count into dynamo's recompile limit
    from torch._dynamo.utils import counters

    torch.manual_seed(0)
    model = PiDiMT(tiny_config("small")).eval()
    randomize_zero_init(model, std=0.2)
    eager_model = copy.deepcopy(model)  # the same weights, never compiled
    counters.clear()
    model.compile_inference()
    for k, valid in enumerate((3, 5, 7, 2, 6)):
        batch = random_batch(model.cfg.features, 1, generator=torch.Generator().manual_seed(k), with_targets=False)
        batch["agents_past_mask"][:, valid:] = False
        compiled = _plans(model, batch, True, False, False)
        eager = _plans(eager_model, batch, True, False, False)
        torch.testing.assert_close(compiled.trajectories, eager.trajectories, rtol=0.0, atol=PLAN_ATOL)
    assert counters["frames"]["total"] == counters["frames"]["ok"], dict(counters["frames"])  # no limit hit
    model.compile_inference(False)
