"""Pi-DiMT network: scene encoder (once per planning call) + DiMT denoiser (once per solver step).

The network knows nothing of the diffusion process (DiT's split): :meth:`PiDiMT.denoise` maps a normalised
state ``x_t`` and a time ``t`` to an output of the same shape; the diffusion code decides whether that is an
x0 or a scaled-noise prediction.

Decoder tokens: one per decoded agent (N = 1 + num_predicted_neighbors: ego first, neighbours nearest first),
each carrying its (1 + T) x 4 state (frame 0 = current state; x, y, cos, sin normalised) flattened and
projected to d, plus an ego / neighbour embedding. Ego and neighbours are diffused jointly.

Conditioning vector (paper Sec. IV-A/IV-C; one y modulates every block)::

    y = route encoding + timestep embedding (+ Linear(pooled scene state), default on)

The paper's Sec. IV-C says "route encoder output plus timestep embedding" while Sec. IV-A says y is "derived
from agent states, scene layout and route intent"; we add the pooled scene state (masked mean of the memory)
by default to honour both, and ``PiDiMT(cfg, condition_on_scene=False)`` gives the IV-C-only reading.

Invalid decoded agents (``SceneContext.agent_valid`` False: current state unobserved) are masked out of
self-attention and Mamba, not routed by the MoE, and their outputs are zeroed.

Inference fast path (what the planner's sampler runs; :func:`nuplan_pidimt.inference.sample_plans` with
``fast=True``): ``encode(batch, fast=True)`` gives a context whose solver steps skip the work that does not
change across them. :meth:`PiDiMT.prepare_steps` computes the conditioning vector y and every block's adaLN
modulation (and the final layer's) for all the solver's times at once, one GEMM per block instead of one per
block and step; the attention biases of the token and memory masks are built once; the blocks run
:meth:`~nuplan_pidimt.model.dimt.DiMTBlock.forward_inference` (Mamba and MoE inference paths). A step whose
time was not prepared computes its conditioning as the reference does. The reference path (``fast=False``,
training, and every call that does not ask) is unchanged; the two give the same outputs to float rounding
(``tests/model/test_fast_path.py``).

Glossary: B batch, N decoded agents, T future steps, M memory tokens, d width, S solver times.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Mapping, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor, nn

from nuplan_pidimt.config import FeatureConfig, ModelConfig
from nuplan_pidimt.model.dimt import DiMTBlock, FinalLayer
from nuplan_pidimt.model.encoders import SceneEncoder
from nuplan_pidimt.model.layers import attention_bias, masked_mean
from nuplan_pidimt.model.normalizer import StateNormalizer
from nuplan_pidimt.schema import STATE_DIM, AgentChannel, validate_batch


@dataclass
class SceneContext:
    """Output of :meth:`PiDiMT.encode`; computed ONCE per sample call and reused by every solver step.

    Treat it as read-only: ``memory_kv`` caches projections of ``memory`` (build a new context, or set
    ``memory_kv=None``, if you change ``memory``).
    """

    memory: Tensor  # [B, M, d] fused scene tokens (agents, static, lanes) followed by route-lane tokens
    memory_mask: Tensor  # [B, M] bool, True = valid key
    route: Tensor  # [B, d] route encoding
    pooled: Tensor  # [B, d] pooled scene state (masked mean of memory), used in y and by PHNN
    agent_valid: Tensor  # [B, N] bool current-state validity of decoded agents
    # Per-block cross-attention keys / values of ``memory`` ([2, B, H, M, hd] or None), filled by encode() so
    # that solver steps do not re-project the memory. Optional: denoise() recomputes them when absent.
    memory_kv: Optional[List[Optional[Tensor]]] = None
    # Inference fast path (module docstring): denoise() runs the blocks' inference paths, with the attention
    # biases built once and, for the times PiDiMT.prepare_steps was given, the precomputed conditioning.
    fast: bool = False
    # {t: (per-block modulation [B, 3 n d] list, final-layer modulation [B, 2 d])}, filled by prepare_steps
    step_cache: Optional[Dict[float, Tuple[List[Tensor], Tensor]]] = None
    token_bias: Optional[Tensor] = None  # [B, 1, 1, N] attention_bias(agent_valid), fast path
    memory_bias: Optional[Tensor] = None  # [B, 1, 1, M] attention_bias(memory_mask), fast path

    def repeat_interleave(self, repeats: int) -> "SceneContext":
        """Each sample repeated ``repeats`` times along the batch (several samples per scene); prepared
        conditioning is dropped (call ``prepare_steps`` again)."""
        kv = None
        if self.memory_kv is not None:
            kv = [None if t is None else t.repeat_interleave(repeats, dim=1) for t in self.memory_kv]
        bias = [None if t is None else t.repeat_interleave(repeats, dim=0) for t in (self.token_bias, self.memory_bias)]
        return SceneContext(memory=self.memory.repeat_interleave(repeats, dim=0),
                            memory_mask=self.memory_mask.repeat_interleave(repeats, dim=0),
                            route=self.route.repeat_interleave(repeats, dim=0),
                            pooled=self.pooled.repeat_interleave(repeats, dim=0),
                            agent_valid=self.agent_valid.repeat_interleave(repeats, dim=0), memory_kv=kv,
                            fast=self.fast, token_bias=bias[0], memory_bias=bias[1])


def current_state(batch: Mapping[str, Tensor], cfg: Union[ModelConfig, FeatureConfig]) -> Tensor:
    """[B, N, 4] physical current (x [m], y [m], cos, sin) of the decoded agents (agents_past[:, :N, -1]).

    Rows of agents invalid now are zero (the batch's padding).
    """
    features = cfg.features if isinstance(cfg, ModelConfig) else cfg
    n = features.num_decoded_agents
    return batch["agents_past"][:, :n, -1, AgentChannel.X:AgentChannel.SIN + 1]


def timestep_embedding(t: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Sinusoidal embedding [B, dim] of continuous t in (0, 1] (scaled by 1000, as DiT's integer steps)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = (t.float() * 1000.0)[:, None] * freqs[None]  # [B, half]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


class TimestepEmbedder(nn.Module):
    """t [B] -> [B, d]: sinusoidal features then ``Linear -> SiLU -> Linear``."""

    def __init__(self, d_model: int, freq_dim: int = 256) -> None:
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, d_model), nn.SiLU(), nn.Linear(d_model, d_model))

    def forward(self, t: Tensor) -> Tensor:
        return self.mlp(timestep_embedding(t, self.freq_dim))


def _build_phnn(cfg: ModelConfig) -> Optional[nn.Module]:
    """Port-Hamiltonian guidance module if enabled (imported here to keep model import light)."""
    if not cfg.phnn.enabled:
        return None
    from nuplan_pidimt.physics.phnn import PortHamiltonianGuidance  # physics imports model config only

    # H = p^2 / 2m has the closed-form gradient (0, p / m): the same numbers as autograd (tests/physics), without
    # 2 S autograd calls per plan (about 3 ms of a 10-step base call on a 2-core CPU); a learned H needs autograd
    gradient = "autograd" if cfg.phnn.learned_hamiltonian else "analytic"
    return PortHamiltonianGuidance(cfg.phnn, cfg.features, cfg.d_model, gradient=gradient)


class PiDiMT(nn.Module):
    """The Pi-DiMT network; see the module docstring.

    :param cfg: the model config (a preset from :func:`nuplan_pidimt.config.get_preset` or its variants).
    :param condition_on_scene: add the pooled scene state to the conditioning vector y (default True).
    """

    # state-dict prefixes of modules whose output starts at zero: ``init_from`` a checkpoint without them starts
    # them at their initialisation, so the fine-tuned network starts as the one it came from
    ZERO_START_PREFIXES = ("encoder.lead.",)

    def __init__(self, cfg: ModelConfig, condition_on_scene: bool = True) -> None:
        super().__init__()
        if not isinstance(cfg, ModelConfig):
            raise ValueError(f"PiDiMT needs a ModelConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.condition_on_scene = condition_on_scene
        d, f = cfg.d_model, cfg.features
        self.num_agents = f.num_decoded_agents  # N
        self.token_dim = (1 + f.future_steps) * STATE_DIM  # (1 + T) x 4
        self.normalizer = StateNormalizer()
        self.encoder = SceneEncoder(cfg)
        self.scene_proj = nn.Linear(d, d)  # pooled scene state -> y term
        self.t_embedder = TimestepEmbedder(d)
        self.token_in = nn.Linear(self.token_dim, d)
        self.agent_emb = nn.Embedding(2, d)  # 0 = ego, 1 = neighbour
        self.blocks = nn.ModuleList(DiMTBlock(cfg, i) for i in range(cfg.decoder_depth))
        self.final = FinalLayer(d, self.token_dim)
        self.register_buffer("_agent_kind", torch.tensor([0] + [1] * (self.num_agents - 1)), persistent=False)
        self.phnn: Optional[nn.Module] = _build_phnn(cfg)
        self._compiled_core: Optional[object] = None  # compile_inference(): torch.compile of _blocks_inference
        self._compiled_encoder: Optional[object] = None  # compile_inference(): torch.compile of the encoder's fast path

    # --- normalisation -----------------------------------------------------------------------------------------
    def set_normalization(self, stats: Mapping[str, Sequence[float]]) -> None:
        """Overwrite normalisation statistics (keys of :mod:`nuplan_pidimt.model.normalizer`)."""
        self.normalizer.set_stats(stats)

    def normalization_stats(self) -> Dict[str, List[float]]:
        return self.normalizer.stats()

    # --- encoder -----------------------------------------------------------------------------------------------
    def encode(self, batch: Mapping[str, Tensor], fast: bool = False) -> SceneContext:
        """Encode a scene batch in PHYSICAL units (:mod:`nuplan_pidimt.schema`) into a :class:`SceneContext`.

        :param fast: a context for the inference fast path (module docstring; use it without autograd): the
            encoder's inference path (the same encodings) and the attention biases built once.
        """
        validate_batch(batch, self.cfg.features, require_targets=False)
        norm = self.normalizer.normalize_inputs(batch)
        encoder = self._compiled_encoder if (fast and self._compiled_encoder is not None) else self.encoder
        memory, memory_mask, route, agent_valid = encoder(dict(batch), norm, fast=fast)  # [B, M, d], ...
        pooled = masked_mean(memory, memory_mask, dim=1)  # [B, d]
        memory_kv = [block.precompute_memory(memory) for block in self.blocks]  # once per sample call
        valid = agent_valid[:, :self.num_agents]
        ctx = SceneContext(memory=memory, memory_mask=memory_mask, route=route, pooled=pooled, agent_valid=valid,
                           memory_kv=memory_kv, fast=fast)
        if fast:
            ctx.token_bias = attention_bias(valid, memory.dtype)
            ctx.memory_bias = attention_bias(memory_mask, memory.dtype)
        return ctx

    def prepare_steps(self, ctx: SceneContext, times: Sequence[float]) -> SceneContext:
        """Precompute the conditioning of the solver times ``times`` for a fast context (module docstring).

        For every time t (as the solver passes it: a [B] tensor of ``ctx``'s dtype filled with t) the blocks'
        modulation of y(t) and the final layer's, all times in one GEMM per block. ``denoise`` uses them when its
        ``t`` is one of these times (every sample the same), and computes its own otherwise.

        :returns: ``ctx`` (modified in place: ``fast`` set, ``step_cache`` filled).
        """
        b, d = ctx.route.shape
        dtype = ctx.route.dtype
        keys = [float(torch.tensor(float(t), dtype=dtype)) for t in times]  # t as the solver's [B] tensor holds it
        if not keys:
            return ctx
        s = len(keys)
        t_all = torch.tensor(keys, dtype=dtype, device=ctx.route.device).repeat_interleave(b)  # [S B]
        y = ctx.route.repeat(s, 1) + self.t_embedder(t_all)  # [S B, d], as condition(): route + t embedding
        if self.condition_on_scene:
            y = y + self.scene_proj(ctx.pooled).repeat(s, 1)
        block_mods = [block.modulation(y).view(s, b, -1) for block in self.blocks]  # [S, B, 3 n d] each
        final_mods = self.final.adaLN_modulation(y).view(s, b, -1)  # [S, B, 2 d]
        ctx.fast = True
        ctx.step_cache = {key: ([m[i] for m in block_mods], final_mods[i]) for i, key in enumerate(keys)}
        return ctx

    # --- denoiser ----------------------------------------------------------------------------------------------
    def condition(self, t: Tensor, ctx: SceneContext) -> Tensor:
        """Conditioning vector y [B, d] = route + timestep embedding (+ pooled scene state)."""
        y = ctx.route + self.t_embedder(t)
        if self.condition_on_scene:
            y = y + self.scene_proj(ctx.pooled)
        return y

    def denoise(self, x_t: Tensor, t: Tensor, ctx: SceneContext) -> Tensor:
        """:param x_t: [B, N, 1 + T, 4] normalised diffusion state. :param t: [B] times in (0, 1].

        :returns: [B, N, 1 + T, 4] network output (zero for invalid agents).
        """
        b = x_t.shape[0]
        expected = (b, self.num_agents, self.token_dim // STATE_DIM, STATE_DIM)
        if tuple(x_t.shape) != expected:
            raise ValueError(f"denoise: x_t has shape {tuple(x_t.shape)}, expected [B, N, 1 + T, 4] = {expected}")
        if t.shape != (b,):
            raise ValueError(f"denoise: t must have shape [B] = ({b},), got {tuple(t.shape)}")
        if ctx.agent_valid.shape != (b, self.num_agents):
            raise ValueError(f"denoise: context batch {tuple(ctx.agent_valid.shape)} does not match x_t batch {b}; "
                             f"use SceneContext.repeat_interleave for several samples per scene")
        valid = ctx.agent_valid  # [B, N]
        vf = valid.to(x_t.dtype)
        tokens = self.token_in(x_t.reshape(b, self.num_agents, -1) * vf[..., None])  # [B, N, d]
        tokens = tokens + self.agent_emb(self._agent_kind)[None]  # ego / neighbour embedding
        if ctx.fast:
            return self._denoise_inference(tokens, t, ctx, vf).view(x_t.shape)
        y = self.condition(t, ctx)  # [B, d]
        kvs = ctx.memory_kv if ctx.memory_kv is not None else [None] * len(self.blocks)
        if len(kvs) != len(self.blocks):
            raise ValueError(f"denoise: context has {len(kvs)} cached memory projections, model has "
                             f"{len(self.blocks)} blocks")
        token_bias = attention_bias(valid, tokens.dtype)  # [B, 1, 1, N], shared by every block
        memory_bias = attention_bias(ctx.memory_mask, tokens.dtype)  # [B, 1, 1, M]
        for block, kv in zip(self.blocks, kvs):
            tokens = block(tokens, y, ctx.memory, ctx.memory_mask, token_mask=valid, memory_kv=kv,
                           token_bias=token_bias, memory_bias=memory_bias)  # [B, N, d]
        out = self.final(tokens, y) * vf[..., None]  # [B, N, (1 + T) 4]
        return out.view(x_t.shape)

    def _denoise_inference(self, tokens: Tensor, t: Tensor, ctx: SceneContext, vf: Tensor) -> Tensor:
        """The blocks and final layer of :meth:`denoise` on a fast context: [B, N, d] tokens -> [B, N, (1 + T) 4]."""
        cached = None
        if ctx.step_cache:
            times = t.tolist()
            if all(v == times[0] for v in times):
                cached = ctx.step_cache.get(times[0])
        if cached is None:  # a time prepare_steps was not given: the reference's conditioning
            y = self.condition(t, ctx)  # [B, d]
            block_mods, final_mods = [block.modulation(y) for block in self.blocks], self.final.adaLN_modulation(y)
        else:
            block_mods, final_mods = cached
        kvs = ctx.memory_kv if ctx.memory_kv is not None else [block.precompute_memory(ctx.memory)
                                                                for block in self.blocks]
        if len(kvs) != len(self.blocks):
            raise ValueError(f"denoise: context has {len(kvs)} cached memory projections, model has "
                             f"{len(self.blocks)} blocks")
        token_bias = ctx.token_bias if ctx.token_bias is not None else attention_bias(ctx.agent_valid, tokens.dtype)
        memory_bias = ctx.memory_bias if ctx.memory_bias is not None else attention_bias(ctx.memory_mask,
                                                                                         tokens.dtype)
        core = self._compiled_core if self._compiled_core is not None else self._blocks_inference
        return core(tokens, vf, list(block_mods), final_mods, list(kvs), ctx.agent_valid, token_bias, memory_bias)

    def _blocks_inference(self, tokens: Tensor, vf: Tensor, block_mods: List[Tensor], final_mods: Tensor,
                          kvs: List[Tensor], agent_valid: Tensor, token_bias: Tensor, memory_bias: Tensor) -> Tensor:
        """The DiMT blocks and the final layer of one fast step, tensors in, tensor out ([B, N, (1 + T) 4])."""
        for block, kv, mods in zip(self.blocks, kvs, block_mods):
            tokens = block.forward_inference(tokens, mods, kv, agent_valid, token_bias, memory_bias)  # [B, N, d]
        return self.final.forward_modulated(tokens, final_mods) * vf[..., None]  # [B, N, (1 + T) 4]

    def compile_inference(self, enabled: bool = True, **compile_kwargs: object) -> None:
        """Run the fast path's per-step blocks and the scene encoder's fast path through ``torch.compile``
        (optional; off by default).

        On CPU it fuses the many small operations of a batch-1 step and of the encoder's Mixer and fusion layers
        (needs a C++ compiler; the first calls of each new shape compile, tens of seconds). Same function to float
        rounding (``tests/model/test_fast_path.py``).
        ``enabled=False`` goes back to eager. Extra keyword arguments go to ``torch.compile`` (default
        ``dynamic=False`` for the steps, ``dynamic=None`` for the encoder, whose numbers of valid agents and lanes
        change from scene to scene).
        """
        if not enabled:
            self._compiled_core = None
            self._compiled_encoder = None
            return
        core_kwargs = {"dynamic": False, **compile_kwargs}  # a step's shapes are fixed by the model
        # the encoder gathers the valid agents and lanes (graph breaks at ``nonzero``): their counts change from
        # scene to scene, so after the first change those sizes are compiled as dynamic (``dynamic=None``)
        # instead of one graph per count (with dynamo's recompile limit, then eager)
        encoder_kwargs = {"dynamic": None, **compile_kwargs}
        self._compiled_core = torch.compile(self._blocks_inference, **core_kwargs)
        # the bound method, not the module: a compiled module would register as a submodule (its weights twice
        # in state_dict)
        self._compiled_encoder = torch.compile(self.encoder.forward, **encoder_kwargs)

    def forward(self, x_t: Tensor, t: Tensor, ctx: SceneContext) -> Tensor:
        """Alias of :meth:`denoise` (``model(x_t, t, ctx)``)."""
        return self.denoise(x_t, t, ctx)

    def num_parameters(self, include_phnn: bool = True) -> int:
        n = sum(p.numel() for p in self.parameters())
        if not include_phnn and self.phnn is not None:
            n -= sum(p.numel() for p in self.phnn.parameters())
        return n
