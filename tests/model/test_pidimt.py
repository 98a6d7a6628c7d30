"""PiDiMT network: shapes for every preset, padding invariance, adaLN-Zero identity, conditioning, no nuplan."""
from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from nuplan_pidimt.config import PRESETS
from nuplan_pidimt.model import PiDiMT, SceneContext, current_state
from nuplan_pidimt.model.dimt import DiMTBlock
from nuplan_pidimt.model.testing import randomize_zero_init, tiny_config
from nuplan_pidimt.schema import AgentChannel, EgoChannel, random_batch

pytestmark = pytest.mark.filterwarnings("ignore:PHNN enabled")


def _model(preset="small", seed=0, randomize=True, **kw):
    torch.manual_seed(seed)
    model = PiDiMT(tiny_config(preset, **kw)).eval()
    if randomize:
        randomize_zero_init(model, seed=seed)
    return model


def _batch(model, b=2, seed=0, fill=0.6):
    batch = random_batch(model.cfg.features, b, generator=torch.Generator().manual_seed(seed), fill=fill,
                         with_targets=False)
    # make sure there is padding of every kind, and some valid elements of every kind
    batch["agents_past_mask"][:, 1, -1] = True
    batch["agents_past_mask"][:, 2, :] = False  # decoded neighbour 2 is padding
    batch["agents_past_mask"][:, 1, 0] = False  # an unobserved past frame of a valid agent
    for key in ("static_objects_mask", "lanes_mask", "route_lanes_mask"):
        batch[key][:, 0], batch[key][:, -1] = True, False
    batch["lanes_has_speed_limit"][:, 0] = False
    from nuplan_pidimt.schema import zero_invalid
    return zero_invalid(batch)


def _x_t(model, b=2, seed=1):
    f = model.cfg.features
    return torch.randn(b, f.num_decoded_agents, 1 + f.future_steps, 4, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_shapes_for_every_preset(preset):
    model = _model(preset)
    cfg = model.cfg
    assert cfg.block_order == PRESETS[preset].block_order
    batch = _batch(model)
    with torch.no_grad():
        ctx = model.encode(batch)
        out = model.denoise(_x_t(model), torch.tensor([0.3, 0.9]), ctx)
    f = cfg.features
    m = f.num_agents + f.num_static_objects + f.num_lanes + f.num_route_lanes
    assert ctx.memory.shape == (2, m, cfg.d_model) and ctx.memory_mask.shape == (2, m)
    assert ctx.route.shape == (2, cfg.d_model) and ctx.pooled.shape == (2, cfg.d_model)
    assert ctx.agent_valid.shape == (2, f.num_decoded_agents)
    assert out.shape == (2, f.num_decoded_agents, 1 + f.future_steps, 4)
    assert torch.isfinite(out).all()
    assert torch.equal(ctx.agent_valid, batch["agents_past_mask"][:, :f.num_decoded_agents, -1])
    assert torch.equal(out[~ctx.agent_valid], torch.zeros_like(out[~ctx.agent_valid]))
    assert float(out[ctx.agent_valid].abs().max()) > 0
    kinds = [k for blk in model.blocks for k in blk.kinds]
    assert kinds == list(cfg.block_order) * cfg.decoder_depth


def test_padding_changes_no_valid_output():
    model = _model()
    batch = _batch(model)
    x_t, t = _x_t(model), torch.tensor([0.2, 0.7])
    with torch.no_grad():
        ctx = model.encode(batch)
        ref = model.denoise(x_t, t, ctx)
    g = torch.Generator().manual_seed(7)
    pert = {k: v.clone() for k, v in batch.items()}
    agent_frames = ~pert["agents_past_mask"]  # padded agents and unobserved frames of valid agents
    pert["agents_past"][agent_frames] = torch.randn(int(agent_frames.sum()), 11, generator=g) * 50
    for key, mask_key in (("static_objects", "static_objects_mask"), ("lanes", "lanes_mask"),
                          ("route_lanes", "route_lanes_mask")):
        pad = ~pert[mask_key]
        shape = pert[key][pad].shape
        pert[key][pad] = torch.randn(shape, generator=g) * 50
    no_limit = ~pert["lanes_has_speed_limit"]
    pert["lanes_speed_limit"][no_limit] = 99.0  # values of lanes without a limit are ignored
    x_t2 = x_t.clone()
    invalid = ~ctx.agent_valid
    x_t2[invalid] = torch.randn(x_t2[invalid].shape, generator=g) * 50
    with torch.no_grad():
        ctx2 = model.encode(pert)
        out = model.denoise(x_t2, t, ctx2)
    assert torch.equal(ctx2.memory_mask, ctx.memory_mask)
    torch.testing.assert_close(ctx2.memory[ctx.memory_mask], ctx.memory[ctx.memory_mask], atol=1e-5, rtol=0)
    torch.testing.assert_close(ctx2.route, ctx.route, atol=1e-5, rtol=0)
    torch.testing.assert_close(out[ctx.agent_valid], ref[ctx.agent_valid], atol=1e-5, rtol=0)
    assert torch.equal(out[invalid], torch.zeros_like(out[invalid]))


def test_valid_inputs_do_change_outputs():
    """Counterpart of the padding test: ego history, ego dynamics, neighbours, lanes and route all matter."""
    model = _model()
    batch = _batch(model)
    x_t, t = _x_t(model), torch.tensor([0.5, 0.5])
    with torch.no_grad():
        ref = model.denoise(x_t, t, model.encode(batch))

        def changed(mutate):
            b2 = {k: v.clone() for k, v in batch.items()}
            mutate(b2)
            out = model.denoise(x_t, t, model.encode(b2))
            return float((out[0, 0] - ref[0, 0]).abs().max()) > 1e-5

        assert changed(lambda b: b["agents_past"][:, 0, 0, AgentChannel.VX].add_(3.0))  # ego history frame 0
        assert changed(lambda b: b["ego_current"][:, EgoChannel.AX].add_(2.0))  # ego dynamics input
        assert changed(lambda b: b["agents_past"][:, 1, -1, AgentChannel.X].add_(5.0))  # a valid neighbour
        assert changed(lambda b: b["lanes"][:, 0, :, 0].add_(5.0))  # a valid lane
        assert changed(lambda b: b["route_lanes"][:, 0, :, 1].add_(5.0))  # a valid route lane
        assert changed(lambda b: b["lanes_has_speed_limit"][:, 0].fill_(True))  # unknown-limit token vs limit


def test_timestep_and_agent_coupling_matter():
    model = _model()
    batch = _batch(model)
    x_t = _x_t(model)
    with torch.no_grad():
        ctx = model.encode(batch)
        a = model.denoise(x_t, torch.tensor([0.2, 0.2]), ctx)
        b = model.denoise(x_t, torch.tensor([0.8, 0.8]), ctx)
        assert not torch.allclose(a, b, atol=1e-5)
        x2 = x_t.clone()
        x2[:, 1] += 1.0  # a valid neighbour's state influences the ego token (self-attention / Mamba)
        c = model.denoise(x2, torch.tensor([0.2, 0.2]), ctx)
        assert not torch.allclose(a[:, 0], c[:, 0], atol=1e-5)


def test_adaln_zero_blocks_are_identity_at_init():
    cfg = tiny_config("small")
    torch.manual_seed(0)
    model = PiDiMT(cfg).eval()
    for i in range(cfg.decoder_depth):
        block = DiMTBlock(cfg, i)
        x, y = torch.randn(2, 4, cfg.d_model), torch.randn(2, cfg.d_model)
        memory, mm = torch.randn(2, 6, cfg.d_model), torch.ones(2, 6, dtype=torch.bool)
        assert torch.equal(block(x, y, memory, mm, torch.ones(2, 4, dtype=torch.bool)), x)
    batch = _batch(model)
    with torch.no_grad():
        out = model.denoise(_x_t(model), torch.tensor([0.5, 0.5]), model.encode(batch))
    assert torch.equal(out, torch.zeros_like(out))  # zero-initialised final layer


def test_cached_memory_projection_and_repeat_interleave():
    model = _model()
    batch = _batch(model)
    x_t, t = _x_t(model), torch.tensor([0.4, 0.6])
    with torch.no_grad():
        ctx = model.encode(batch)
        cached = model.denoise(x_t, t, ctx)
        uncached = model.denoise(x_t, t, SceneContext(ctx.memory, ctx.memory_mask, ctx.route, ctx.pooled,
                                                      ctx.agent_valid))
        torch.testing.assert_close(cached, uncached, atol=1e-6, rtol=0)
        rep = ctx.repeat_interleave(3)
        out = model.denoise(x_t.repeat_interleave(3, 0), t.repeat_interleave(3), rep)
        torch.testing.assert_close(out[::3], cached, atol=1e-5, rtol=0)
        torch.testing.assert_close(out[2::3], cached, atol=1e-5, rtol=0)


def test_condition_on_scene_switch():
    model = _model()
    assert model.condition_on_scene
    torch.manual_seed(0)
    off = PiDiMT(model.cfg, condition_on_scene=False).eval()
    off.load_state_dict(model.state_dict())
    batch = _batch(model)
    t = torch.tensor([0.3, 0.3])
    with torch.no_grad():
        ctx = model.encode(batch)
        torch.testing.assert_close(off.condition(t, ctx), ctx.route + model.t_embedder(t))
        assert not torch.allclose(model.condition(t, ctx), off.condition(t, ctx))


def test_state_dict_roundtrip_and_normalization_travel():
    model = _model()
    stats = model.normalization_stats()
    stats["state_mean"] = [5.0, 1.0, 0.0, 0.0]
    model.set_normalization(stats)
    fresh = PiDiMT(model.cfg).eval()
    fresh.load_state_dict(model.state_dict())
    assert fresh.normalization_stats()["state_mean"] == [5.0, 1.0, 0.0, 0.0]
    batch = _batch(model)
    x_t, t = _x_t(model), torch.tensor([0.5, 0.5])
    with torch.no_grad():
        assert torch.equal(fresh.denoise(x_t, t, fresh.encode(batch)), model.denoise(x_t, t, model.encode(batch)))


def test_bad_inputs_raise_clear_errors():
    model = _model()
    batch = _batch(model)
    with torch.no_grad():
        ctx = model.encode(batch)
        with pytest.raises(ValueError, match="x_t"):
            model.denoise(torch.zeros(2, 3, 4, 4), torch.ones(2), ctx)
        with pytest.raises(ValueError, match=r"t must have shape"):
            model.denoise(_x_t(model), torch.ones(3), ctx)
        bad = dict(batch)
        del bad["lanes"]
        with pytest.raises(ValueError, match="lanes"):
            model.encode(bad)


def test_current_state_helper():
    model = _model()
    batch = _batch(model)
    n = model.cfg.features.num_decoded_agents
    cs = current_state(batch, model.cfg)
    assert cs.shape == (2, n, 4)
    assert torch.equal(cs, batch["agents_past"][:, :n, -1, :4])
    assert torch.equal(current_state(batch, model.cfg.features), cs)


def test_phnn_built_when_enabled_and_available():
    model = _model("base")
    assert model.cfg.phnn.enabled
    try:
        import nuplan_pidimt.physics.phnn  # noqa: F401
    except ImportError:
        assert model.phnn is None
    else:
        assert model.phnn is not None
    assert _model("dimt_moe").phnn is None


def test_training_mode_backward_reaches_all_parameters():
    model = _model().train()
    from nuplan_pidimt.model import set_training_progress
    set_training_progress(model, 0.5)
    batch = _batch(model)
    out = model.denoise(_x_t(model), torch.tensor([0.3, 0.6]), model.encode(batch))
    out.square().sum().backward()
    phnn = set() if model.phnn is None else {id(p) for p in model.phnn.parameters()}
    no_grad = [n for n, p in model.named_parameters()
               if id(p) not in phnn and (p.grad is None or float(p.grad.abs().sum()) == 0)]
    assert no_grad == []


def test_model_package_imports_no_nuplan():
    code = ("import sys, nuplan_pidimt.model, nuplan_pidimt.model.pidimt, nuplan_pidimt.model.testing; "
            "bad = [m for m in sys.modules if m == 'nuplan' or m.startswith('nuplan.')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_residual_scale_depth_scales_the_residual_branch():
    cfg = tiny_config("small", block_order=("cross_attn",))
    scaled_cfg = tiny_config("small", block_order=("cross_attn",), residual_scale_depth=True)
    torch.manual_seed(0)
    plain = DiMTBlock(cfg, layer_idx=3)
    scaled = DiMTBlock(scaled_cfg, layer_idx=3)
    randomize_zero_init(plain)
    scaled.load_state_dict(plain.state_dict())
    x, y = torch.randn(2, 4, cfg.d_model), torch.randn(2, cfg.d_model)
    memory, mm = torch.randn(2, 6, cfg.d_model), torch.ones(2, 6, dtype=torch.bool)
    with torch.no_grad():
        d_plain = plain(x, y, memory, mm) - x
        d_scaled = scaled(x, y, memory, mm) - x
    assert float(d_plain.abs().max()) > 1e-3
    torch.testing.assert_close(d_scaled, d_plain / 2.0, atol=1e-6, rtol=1e-5)  # 1 / sqrt(3 + 1)


def test_mamba_ablation_removes_exactly_the_mamba_subpaths():
    """base - no_mamba = depth x (Mamba block + its adaLN share); hand-computed for d = 32, N = 4."""
    full, ablated = _model("base", randomize=False), _model("no_mamba", randomize=False)
    d, e, n, r, k = 32, 64, 4, 2, 4  # d_model, d_inner, d_state, dt_rank = ceil(32 / 16), d_conv
    mamba = d * 2 * e + (e * k + e) + e * (r + 2 * n) + (r * e + e) + e * n + e + e * d  # = 7616
    adaln_share = 3 * d * d + 3 * d  # rows of the single modulation head that serve this sub-path
    assert mamba == 7616
    assert full.num_parameters() - ablated.num_parameters() == 2 * (mamba + adaln_share)


def test_ego_state_dropout_hides_the_ego_state_in_training_only():
    """p = 1: the encoder ignores the ego's history, velocity and dynamics (but not the scene); eval: it reads
    them; p = 0.5: every sample is encoded either exactly as with the full state or exactly as dropped."""
    import dataclasses

    model = _model(ego_state_dropout=1.0)
    batch = _batch(model, b=16, fill=0.9)
    batch["agents_past_mask"][:, 0, :] = True  # a fully observed ego history

    def memory(m, b):
        with torch.no_grad():
            return m.encode(b).memory

    def mutated(mutate):
        b2 = {k: v.clone() for k, v in batch.items()}
        mutate(b2)
        return b2

    ego_changes = [lambda b: b["agents_past"][:, 0, 0, AgentChannel.VX].add_(3.0),  # ego history frame 0
                   lambda b: b["agents_past"][:, 0, -1, AgentChannel.VX].add_(3.0),  # ego current velocity
                   lambda b: b["ego_current"][:, EgoChannel.AX].add_(2.0)]  # ego dynamics input
    model.train()
    dropped = memory(model, batch)
    for mutate in ego_changes:
        torch.testing.assert_close(memory(model, mutated(mutate)), dropped, rtol=0, atol=1e-6)
    neighbour = memory(model, mutated(lambda b: b["agents_past"][:, 1, -1, AgentChannel.X].add_(5.0)))
    assert float((neighbour - dropped).abs().max()) > 1e-4
    model.eval()
    full = memory(model, batch)
    for mutate in ego_changes:
        assert float((memory(model, mutated(mutate)) - full).abs().amax()) > 1e-4
    assert float((full - dropped).abs().amax()) > 1e-4

    half = PiDiMT(dataclasses.replace(model.cfg, ego_state_dropout=0.5))
    half.load_state_dict(model.state_dict())
    half.train()
    torch.manual_seed(3)
    mixed = memory(half, batch)
    as_full = [bool(torch.allclose(mixed[i], full[i], atol=1e-6)) for i in range(16)]
    as_dropped = [bool(torch.allclose(mixed[i], dropped[i], atol=1e-6)) for i in range(16)]
    assert all(f != d for f, d in zip(as_full, as_dropped))  # each sample exactly one of the two
    assert 0 < sum(as_dropped) < 16


def test_without_ego_kinematics_the_network_plans_the_same_whatever_the_egos_motion():
    """ego_kinematics = False: in training and in eval the encoder ignores the ego's history, velocity and
    dynamics (as dropout p = 1 does in training), so the network's plans (before PHNN, which reads the true
    history) do not change with them; the scene still matters; the paper's default reads them."""
    import dataclasses

    from nuplan_pidimt.inference import sample_plans

    model = _model(ego_kinematics=False)
    dropout = PiDiMT(dataclasses.replace(model.cfg, ego_kinematics=True, ego_state_dropout=1.0))
    dropout.load_state_dict(model.state_dict())
    batch = _batch(model, b=4, fill=0.9)
    batch["agents_past_mask"][:, 0, :] = True

    def mutated(mutate):
        b2 = {k: v.clone() for k, v in batch.items()}
        mutate(b2)
        return b2

    def raw(m, b):
        with torch.no_grad():
            return sample_plans(m, b, temperature=0.0).raw_trajectories

    moving = mutated(lambda b: (b["agents_past"][:, 0, :, AgentChannel.VX].add_(4.0),
                                b["ego_current"][:, EgoChannel.VX].add_(4.0),
                                b["ego_current"][:, EgoChannel.AX].add_(1.5)))
    model.eval()
    torch.testing.assert_close(raw(model, moving), raw(model, batch), rtol=0, atol=1e-5)
    assert float((raw(model, mutated(lambda b: b["agents_past"][:, 1, -1, AgentChannel.X].add_(5.0)))
                  - raw(model, batch)).abs().max()) > 1e-4
    for m in (model, dropout):
        m.train()
    with torch.no_grad():
        torch.testing.assert_close(model.encode(batch).memory, dropout.encode(batch).memory, rtol=0, atol=1e-6)
    full = _model()
    full.eval()
    assert float((raw(full, moving) - raw(full, batch)).abs().max()) > 1e-4
    with pytest.raises(ValueError, match="ego_kinematics"):
        tiny_config(ego_kinematics="no")


def test_ego_state_dropout_is_validated():
    with pytest.raises(ValueError, match="ego_state_dropout"):
        tiny_config(ego_state_dropout=1.5)
