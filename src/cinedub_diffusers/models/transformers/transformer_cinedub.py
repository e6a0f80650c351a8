# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""CineDub diffusion transformer: the released stable-audio-tools DiT, ported the diffusers way.

The model, its block, attention module and processor, and the prepared (step-invariant) conditions of one call; the
conditions dataclass and the condition embedder are in `conditioning_cinedub.py`. Shapes are given for the released
size (1536 wide, 24 blocks, 10 s = 250 latent frames).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F
from diffusers.configuration_utils import ConfigMixin, register_to_config
from diffusers.hooks import (
    FasterCacheConfig,
    FirstBlockCacheConfig,
    MagCacheConfig,
    PyramidAttentionBroadcastConfig,
    SeaCacheConfig,
    TaylorSeerCacheConfig,
    TextKVCacheConfig,
)

# The two private diffusers names below have no public equivalent in diffusers 0.42.1 (the block registry of the
# block-level caches; whether group offloading is on): tests/test_private_diffusers_api.py fails if they change.
from diffusers.hooks._helpers import TransformerBlockMetadata, TransformerBlockRegistry
from diffusers.hooks.group_offloading import _is_group_offload_enabled
from diffusers.loaders import PeftAdapterMixin
from diffusers.models.attention import AttentionMixin, AttentionModuleMixin, FeedForward
from diffusers.models.attention_dispatch import dispatch_attention_fn
from diffusers.models.cache_utils import CacheMixin
from diffusers.models.modeling_utils import ModelMixin
from diffusers.utils import BaseOutput, apply_lora_scale
from diffusers.utils.accelerate_utils import apply_forward_hook

from .conditioning_cinedub import CineDubConditionEmbedder, CineDubConditions, FrameFeatures

# ----------------------------------------------------------------------------------------------------------------------
# Small pure functions
# ----------------------------------------------------------------------------------------------------------------------


def _mlp(in_features: int, hidden_features: int, out_features: int, bias: bool) -> nn.Sequential:
    """Linear -> SiLU -> Linear, the projection used by every released condition embedder."""
    return nn.Sequential(
        nn.Linear(in_features, hidden_features, bias=bias),
        nn.SiLU(),
        nn.Linear(hidden_features, out_features, bias=bias),
    )


def rotary_frequencies(seq_len: int, rotary_dim: int, device: torch.device, base: float = 10000.0) -> torch.Tensor:
    """Rotary angles `[seq_len, rotary_dim]` (NeoX layout: the half-dim frequencies repeated twice), float32."""
    inv_freq = 1.0 / (base ** (torch.arange(0, rotary_dim, 2, device=device).float() / rotary_dim))
    positions = torch.arange(seq_len, device=device, dtype=torch.float32)
    freqs = torch.outer(positions, inv_freq)
    return torch.cat((freqs, freqs), dim=-1)


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.unflatten(-1, (2, -1)).unbind(-2)
    return torch.cat((-x2, x1), dim=-1)


def apply_partial_rotary(x: torch.Tensor, freqs: torch.Tensor) -> torch.Tensor:
    """Rotate the first `freqs.shape[-1]` channels of each head in float32; `x` is `[B, S, heads, head_dim]`."""
    rotary_dim = freqs.shape[-1]
    x_rot, x_pass = x[..., :rotary_dim].float(), x[..., rotary_dim:]
    freqs = freqs[:, None, :]  # [S, 1, rotary_dim], broadcast over heads
    x_rot = x_rot * freqs.cos() + _rotate_half(x_rot) * freqs.sin()
    return torch.cat((x_rot.to(x.dtype), x_pass), dim=-1)


# ----------------------------------------------------------------------------------------------------------------------
# Attention
# ----------------------------------------------------------------------------------------------------------------------


class CrossAttentionKV(NamedTuple):
    """Prepared keys / values `[B', L, heads, head_dim]` of one cross-attention's context.

    `rows` is the `LongTensor` of batch rows they belong to, or `None` for every row; the other rows have an all-zero
    value (the CFG null context), so their attention output is exactly zero.
    """

    key: torch.Tensor
    value: torch.Tensor
    rows: torch.Tensor | None


def context_kv(attn: CineDubAttention, context: torch.Tensor) -> CrossAttentionKV:
    """Project `context` `[B, L, D]` to the keys / values of `attn`, keeping only rows with a non-zero value."""
    key, value = (t.unflatten(-1, (attn.heads, -1)) for t in attn.project_context(context))
    active = value.flatten(1).ne(0).any(dim=1)
    if bool(active.all()):
        return CrossAttentionKV(key, value, None)
    rows = active.nonzero().flatten()
    return CrossAttentionKV(key.index_select(0, rows), value.index_select(0, rows), rows)


@dataclass
class CineDubPreparedConditions:
    r"""
    The terms of the forward that depend on the conditions alone, computed once per call by
    [`CineDubTransformer1DModel.prepare_conditions`] and passed to the forward in place of the conditions.

    Args:
        global_tokens (`torch.Tensor` of shape `(batch_size, embed_dim)`):
            `global_proj(global_embeds)`, before the time embedding is added.
        adaln (`torch.Tensor` of shape `(batch_size, num_prepended + frames, 6 * embed_dim)`):
            The sync-driven adaLN modulation; the prepended positions take that of a zero input.
        reference_tokens (`torch.Tensor` of shape `(batch_size, reference_frames, embed_dim)`, *optional*):
            The projected reference latents, prepended before the global token.
        audio_context (`torch.Tensor` of shape `(batch_size, audio_tokens, embed_dim)`, *optional*):
            The projected audio context (audio and transcript tokens in the shared-branch layout); `None` when
            `context_kv` holds its keys and values.
        transcript_context (`torch.Tensor` of shape `(batch_size, transcript_tokens, embed_dim)`, *optional*):
            The projected transcript context; `None` in the shared-branch layout or with `context_kv`.
        context_kv (`list[tuple[CrossAttentionKV, CrossAttentionKV | None]]`, *optional*):
            Per block, the audio and transcript cross-attention keys / values, kept only for rows whose context is
            not all zero (the CFG null rows then skip their cross-attention); `None` when the blocks project their
            contexts themselves (gradients enabled, group offloading, or a non-default attention processor).
    """

    global_tokens: torch.Tensor
    adaln: torch.Tensor
    reference_tokens: torch.Tensor | None = None
    audio_context: torch.Tensor | None = None
    transcript_context: torch.Tensor | None = None
    context_kv: list[tuple[CrossAttentionKV, CrossAttentionKV | None]] | None = None

    @property
    def batch_size(self) -> int:
        return self.global_tokens.shape[0]

    @property
    def num_prepended(self) -> int:
        """Tokens before the latent frames: the reference tokens, then the global token."""
        return 1 + (0 if self.reference_tokens is None else self.reference_tokens.shape[1])


class CineDubAttnProcessor:
    """Scaled dot-product attention through `dispatch_attention_fn`; partial rotary on self-attention only.

    No mask: the released DiT attends to every token, zero and padded ones included. After
    `fuse_qkv_projections()` self-attention runs one `to_qkv` matmul and cross-attention one `to_kv`.
    """

    _attention_backend = None
    _parallel_config = None

    def __call__(
        self,
        attn: CineDubAttention,
        hidden_states: torch.Tensor,
        encoder_hidden_states: torch.Tensor | None = None,
        rotary_emb: torch.Tensor | None = None,
        context_kv: CrossAttentionKV | None = None,
    ) -> torch.Tensor:
        if context_kv is not None:  # cross-attention on prepared context keys / values
            return self._cached_cross_attention(attn, hidden_states, context_kv)
        if attn.fused_projections and not attn.is_cross_attention:
            query, key, value = attn.to_qkv(hidden_states).chunk(3, dim=-1)
        else:
            query = attn.to_q(hidden_states)
            key, value = attn.project_context(hidden_states if encoder_hidden_states is None else encoder_hidden_states)
        query = query.unflatten(-1, (attn.heads, -1))  # [B, S, heads, head_dim]
        key = key.unflatten(-1, (attn.heads, -1))
        value = value.unflatten(-1, (attn.heads, -1))
        if rotary_emb is not None:
            query = apply_partial_rotary(query, rotary_emb)
            key = apply_partial_rotary(key, rotary_emb)
        hidden_states = dispatch_attention_fn(
            query,
            key,
            value,
            backend=self._attention_backend,
            parallel_config=self._parallel_config if encoder_hidden_states is None else None,
        )
        hidden_states = hidden_states.flatten(2, 3).type_as(query)
        hidden_states = attn.to_out[0](hidden_states)
        return attn.to_out[1](hidden_states)

    def _cached_cross_attention(
        self, attn: CineDubAttention, hidden_states: torch.Tensor, context_kv: CrossAttentionKV
    ) -> torch.Tensor:
        """Cross-attention of the rows in `context_kv.rows` on their prepared keys / values.

        The other rows have an all-zero value (the CFG null context): their attention output is exactly zero whatever
        the query, so only their output projection of zero is computed (nothing at all for a bias-free `nn.Linear`).
        """
        rows = context_kv.rows
        query = attn.to_q(hidden_states if rows is None else hidden_states.index_select(0, rows))
        attended = dispatch_attention_fn(
            query.unflatten(-1, (attn.heads, -1)),
            context_kv.key,
            context_kv.value,
            backend=self._attention_backend,
        )
        attended = attended.flatten(2, 3).type_as(query)
        if rows is None:
            return attn.to_out[1](attn.to_out[0](attended))
        to_out = attn.to_out[0]
        if type(to_out) is nn.Linear and to_out.bias is None and not hasattr(to_out, "_diffusers_hook"):
            out = torch.zeros_like(hidden_states, dtype=attended.dtype)
            return attn.to_out[1](out.index_copy_(0, rows, to_out(attended)))
        # an adapter, a hook or a bias on `to_out`: project the whole batch, zero attention rows included
        full = torch.zeros_like(hidden_states, dtype=attended.dtype).index_copy_(0, rows, attended)
        return attn.to_out[1](to_out(full))


class CineDubAttention(nn.Module, AttentionModuleMixin):
    """Multi-head attention with separate bias-free `to_q`, `to_k`, `to_v`, `to_out` (LoRA and backend friendly).

    `fuse_projections()` (called by the model's `fuse_qkv_projections()`) adds a `to_qkv` (self-attention) or
    `to_kv` (cross-attention) holding the concatenated weights; `unfuse_projections()` removes it.
    """

    _default_processor_cls = CineDubAttnProcessor
    _available_processors = [CineDubAttnProcessor]
    use_bias = False  # read by `AttentionModuleMixin.fuse_projections`

    def __init__(self, dim: int, heads: int, context_dim: int | None = None, processor=None):
        super().__init__()
        self.heads = heads
        self.is_cross_attention = context_dim is not None
        context_dim = dim if context_dim is None else context_dim
        self.to_q = nn.Linear(dim, dim, bias=False)
        self.to_k = nn.Linear(context_dim, dim, bias=False)
        self.to_v = nn.Linear(context_dim, dim, bias=False)
        self.to_out = nn.ModuleList([nn.Linear(dim, dim, bias=False), nn.Dropout(0.0)])
        self.set_processor(processor if processor is not None else self._default_processor_cls())

    def fuse_projections(self) -> None:
        """Fuse the projections; refused while an unmerged LoRA adapter sits on them (the fused copy would drop it)."""
        for name in ("to_q", "to_k", "to_v"):
            layer = getattr(self, name)
            if not isinstance(layer, nn.Linear) and not getattr(layer, "merged", False):
                raise ValueError(
                    f"cannot fuse QKV projections while `{name}` carries an unmerged LoRA adapter; call "
                    "`fuse_lora()` (or `unload_lora()`) first"
                )
        super().fuse_projections()

    def project_context(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values `[B, L, dim]` of `context` (one `to_kv` matmul after `fuse_projections()`)."""
        if self.fused_projections and self.is_cross_attention:
            key, value = self.to_kv(context).chunk(2, dim=-1)
            return key, value
        return self.to_k(context), self.to_v(context)

    def forward(
        self,
        hidden_states: torch.Tensor,
        encoder_hidden_states: torch.Tensor | None = None,
        rotary_emb: torch.Tensor | None = None,
        context_kv: CrossAttentionKV | None = None,
    ) -> torch.Tensor:
        if context_kv is None:
            return self.processor(self, hidden_states, encoder_hidden_states, rotary_emb)
        return self.processor(self, hidden_states, encoder_hidden_states, rotary_emb, context_kv=context_kv)


# ----------------------------------------------------------------------------------------------------------------------
# Block and model
# ----------------------------------------------------------------------------------------------------------------------


class CineDubTransformerBlock(nn.Module):
    """adaLN self-attention, audio cross-attention, transcript cross-attention, adaLN SwiGLU feed-forward.

    The modulation `scale_shift_table + adaln` is chunked into (scale, shift, gate) for attention, then for the
    feed-forward; each gated branch is scaled by `sigmoid(1 - gate)`. The cross-attentions are neither modulated nor
    gated. With `shared_cross_attention` one cross-attention reads the concatenated audio and transcript tokens.
    """

    def __init__(self, dim: int, num_attention_heads: int, ff_mult: float, shared_cross_attention: bool = False):
        super().__init__()
        self.scale_shift_table = nn.Parameter(torch.randn(6 * dim) / dim**0.5)
        self.self_attn_norm = nn.LayerNorm(dim, eps=1e-5, bias=False)
        self.self_attn = CineDubAttention(dim, num_attention_heads)
        self.audio_cross_attn_norm = nn.LayerNorm(dim, eps=1e-5, bias=False)
        self.audio_cross_attn = CineDubAttention(dim, num_attention_heads, context_dim=dim)
        if shared_cross_attention:
            self.transcript_cross_attn_norm = self.transcript_cross_attn = None
        else:
            self.transcript_cross_attn_norm = nn.LayerNorm(dim, eps=1e-5, bias=False)
            self.transcript_cross_attn = CineDubAttention(dim, num_attention_heads, context_dim=dim)
        self.ff_norm = nn.LayerNorm(dim, eps=1e-5, bias=False)
        self.ff = FeedForward(dim, mult=ff_mult, activation_fn="swiglu", bias=True)

    def forward(
        self,
        hidden_states: torch.Tensor,  # [B, L + T, D]
        adaln: torch.Tensor,  # [B, L + T, 6 D]
        rotary_emb: torch.Tensor,  # [L + T, rotary_dim]
        audio_context: torch.Tensor | None,  # [B, Lc, D]; None when `audio_kv` is given
        transcript_context: torch.Tensor | None,  # [B, Lt, D], None in the shared-branch layout or with `transcript_kv`
        audio_kv: CrossAttentionKV | None = None,  # keys / values of `audio_context` (prepare_conditions)
        transcript_kv: CrossAttentionKV | None = None,
    ) -> torch.Tensor:
        modulation = self.scale_shift_table + adaln
        scale_sa, shift_sa, gate_sa, scale_ff, shift_ff, gate_ff = modulation.chunk(6, dim=-1)

        norm_hidden = self.self_attn_norm(hidden_states) * (1 + scale_sa) + shift_sa
        hidden_states = hidden_states + self.self_attn(norm_hidden, rotary_emb=rotary_emb) * torch.sigmoid(1 - gate_sa)

        hidden_states = hidden_states + self.audio_cross_attn(
            self.audio_cross_attn_norm(hidden_states), audio_context, context_kv=audio_kv
        )
        if self.transcript_cross_attn is not None:
            hidden_states = hidden_states + self.transcript_cross_attn(
                self.transcript_cross_attn_norm(hidden_states), transcript_context, context_kv=transcript_kv
            )

        norm_hidden = self.ff_norm(hidden_states) * (1 + scale_ff) + shift_ff
        return hidden_states + self.ff(norm_hidden) * torch.sigmoid(1 - gate_ff)


# The block-level caches (FirstBlockCache, MagCache, SeaCache) find a block's input and output through this entry.
TransformerBlockRegistry.register(
    CineDubTransformerBlock,
    TransformerBlockMetadata(return_hidden_states_index=0, return_encoder_hidden_states_index=None),
)


def _sea_cache_latents(module: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> list[torch.Tensor]:
    """SeaCache's indicator input: each row's latents `[C, T]` as a `[C, T, 1, 1]` clip (its filter runs over time)."""
    hidden_states = kwargs["hidden_states"] if "hidden_states" in kwargs else args[0]  # [B, C, T]
    return [row[:, :, None, None] for row in hidden_states]


_SUPPORTED_CACHES = (
    FirstBlockCacheConfig,
    MagCacheConfig,
    PyramidAttentionBroadcastConfig,
    TaylorSeerCacheConfig,
    SeaCacheConfig,
)
_UNSUPPORTED_CACHES = {
    FasterCacheConfig: "it splits the tensor inputs it finds by name as an [uncond; cond] batch (CineDub batches CFG "
    "as [cond; null] inside its conditions dataclass) and filters outputs in 2-D image frequencies (see the class "
    "docstring)",
    TextKVCacheConfig: "it hooks only NucleusMoE-Image blocks, so on CineDub it would silently do nothing",
}


@dataclass
class CineDubTransformerOutput(BaseOutput):
    """`sample`: the v-prediction `[B, C, T]`."""

    sample: torch.Tensor


class CineDubTransformer1DModel(ModelMixin, ConfigMixin, PeftAdapterMixin, AttentionMixin, CacheMixin):
    r"""
    The CineDub diffusion transformer (v-prediction on VAE latents), with its condition embedder.

    Defaults are the released model's sizes (about 1.4 B parameters). The compute dtype is the dtype of
    `hidden_states`, so `enable_layerwise_casting(storage_dtype=torch.float8_e4m3fn, compute_dtype=torch.bfloat16)`
    on a bfloat16 model runs with bfloat16 inputs. `fuse_qkv_projections()` fuses self-attention Q/K/V and
    cross-attention K/V. A timestep loop calls [`~CineDubTransformer1DModel.prepare_conditions`] once and passes its
    [`CineDubPreparedConditions`] to every forward: what the forward computes from the conditions alone (context
    projections, cross-attention keys / values, global and reference tokens, adaLN) then runs once per call.

    Caches (`enable_cache`) that work on this model, each inside `with model.cache_context(name, ...)` around every
    denoiser call (one context per trajectory; the CFG pair is one batched call):
        - `FirstBlockCacheConfig(threshold=...)`: skips blocks 2..N when block 1's residual barely changed.
        - `MagCacheConfig(mag_ratios=..., num_inference_steps=...)`: skips all blocks by residual magnitude ratios
          (calibrate them once with `MagCacheConfig(calibrate=True)`).
        - `PyramidAttentionBroadcastConfig(..., current_timestep_callback=...)`: reuses self-attention
          (`spatial_*`) and cross-attention (`cross_*`) outputs; the callback and ranges are in your timestep units.
        - `TaylorSeerCacheConfig(...)`: Taylor-extrapolates attention outputs (or, `use_lite_mode`, the output
          projection) between full steps.
        - `SeaCacheConfig(...)`: needs `cache_context(name, step_index=i, num_inference_steps=n, sigma=s)` with `s`
          in [0, 1] (`sigma / (1 + sigma)` has the same signal-to-noise ratio); the latents are its indicator.
    `FasterCacheConfig` raises a `ValueError`: on its skipped steps it keeps the second half of the batch of the
    forward's tensor keyword arguments it finds by name (`hidden_states`, `timestep`, `encoder_hidden_states`, ...)
    as the conditional rows, which assumes an [uncond; cond] batch (CineDub's CFG batch is [cond; null]) and cannot
    reach the condition batch inside [`CineDubConditions`] or [`CineDubPreparedConditions`]; and it estimates the
    unconditional output from a low / high frequency split by `torch.fft.fft2` over the last two axes of image or
    video latents (`tensor_format` BCHW, BCFHW or BFCHW), which a 1-D `(batch_size, channels, frames)` audio latent
    does not have. `TextKVCacheConfig` raises a `ValueError` too: it hooks only NucleusMoE-Image blocks.

    Args:
        in_channels (`int`, defaults to 64):
            Latent channels of the VAE.
        embed_dim (`int`, defaults to 1536):
            Width of the transformer.
        num_layers (`int`, defaults to 24):
            Number of blocks.
        num_attention_heads (`int`, defaults to 24):
            Heads per attention (head dim 64).
        cond_dim (`int`, defaults to 1024):
            Width of every conditioner output.
        ff_mult (`float`, defaults to 4.0):
            SwiGLU expansion.
        timestep_features_dim (`int`, defaults to 256):
            Fourier features of the model time.
        audio_prompt_embed_dim (`int`, defaults to 768):
            Sound-prompt encoder width (flan-t5-base).
        audio_prompt_max_length (`int`, defaults to 128):
            Sound-prompt tokens.
        transcript_embed_dim (`int`, defaults to 1152):
            Transcript encoder width (T5Gemma).
        transcript_max_length (`int`, defaults to 196):
            Transcript tokens.
        clip_embed_dim (`int`, defaults to 1024):
            CLIP frame width (must equal `cond_dim`).
        clip_max_frames (`int`, defaults to 80):
            CLIP frames of the window (8 per second x 10 s).
        sync_embed_dim (`int`, defaults to 768):
            Synchformer token width.
        sync_frame_rate (`int`, defaults to 24):
            Synchformer tokens per second; they are resampled to the latent rate.
        sample_frames (`int`, defaults to 250):
            Latent frames of the window (25 per second x 10 s).
        latent_frame_rate (`int`, defaults to 25):
            Latent frames per second.
        seconds_max (`float`, defaults to 512.0):
            Upper clamp of the seconds embedders.
        shared_cross_attention (`bool`, defaults to `False`):
            The paper's "shared branch" ablation (one cross-attention over the concatenated audio and transcript
            tokens); off in the released model.
        transcript_position_embedding (`bool`, defaults to `False`):
            An absolute position embedding on the transcript tokens, for a transcript encoder whose states carry no
            word order (synth-tiny's random one); off in the released model, whose T5Gemma states carry it.
    """

    _supports_gradient_checkpointing = True
    _no_split_modules = ["CineDubTransformerBlock"]
    _repeated_blocks = ["CineDubTransformerBlock"]
    _skip_layerwise_casting_patterns = ["condition_embedder", "norm"]

    @register_to_config
    def __init__(
        self,
        in_channels: int = 64,
        embed_dim: int = 1536,
        num_layers: int = 24,
        num_attention_heads: int = 24,
        cond_dim: int = 1024,
        ff_mult: float = 4.0,
        timestep_features_dim: int = 256,
        audio_prompt_embed_dim: int = 768,
        audio_prompt_max_length: int = 128,
        transcript_embed_dim: int = 1152,
        transcript_max_length: int = 196,
        clip_embed_dim: int = 1024,
        clip_max_frames: int = 80,
        sync_embed_dim: int = 768,
        sync_frame_rate: int = 24,
        sample_frames: int = 250,
        latent_frame_rate: int = 25,
        seconds_max: float = 512.0,
        shared_cross_attention: bool = False,
        transcript_position_embedding: bool = False,
    ):
        super().__init__()
        if embed_dim % num_attention_heads:
            raise ValueError(
                f"embed_dim ({embed_dim}) must be divisible by num_attention_heads ({num_attention_heads})"
            )
        head_dim = embed_dim // num_attention_heads
        self.rotary_dim = max(head_dim // 2, 32)  # the released partial rotary width
        if self.rotary_dim > head_dim:
            raise ValueError(
                f"head dim {head_dim} (embed_dim / num_attention_heads) must be at least 32: the released rotary "
                f"embedding rotates max(head_dim // 2, 32) = {self.rotary_dim} channels of each head"
            )

        self.condition_embedder = CineDubConditionEmbedder(
            cond_dim=cond_dim,
            audio_prompt_embed_dim=audio_prompt_embed_dim,
            audio_prompt_max_length=audio_prompt_max_length,
            transcript_embed_dim=transcript_embed_dim,
            transcript_max_length=transcript_max_length,
            clip_embed_dim=clip_embed_dim,
            clip_max_frames=clip_max_frames,
            sync_embed_dim=sync_embed_dim,
            sync_frame_rate=sync_frame_rate,
            latent_frame_rate=latent_frame_rate,
            sample_frames=sample_frames,
            seconds_max=seconds_max,
            transcript_position_embedding=transcript_position_embedding,
        )

        # Model time: Fourier features (cos | sin) of t in [0, 1], then an MLP.
        self.time_proj_weight = nn.Parameter(torch.randn(timestep_features_dim // 2, 1))
        self.time_embedding = _mlp(timestep_features_dim, embed_dim, embed_dim, bias=True)

        # Condition projections into the transformer width (bias-free, so zero conditions project to zero).
        self.audio_context_proj = _mlp(cond_dim, embed_dim, embed_dim, bias=False)
        self.transcript_context_proj = _mlp(cond_dim, embed_dim, embed_dim, bias=False)
        self.global_proj = _mlp(2 * cond_dim, embed_dim, embed_dim, bias=False)
        self.sync_proj = _mlp(cond_dim, embed_dim, embed_dim, bias=False)
        self.reference_proj = _mlp(in_channels, embed_dim, embed_dim, bias=False)
        self.adaln_proj = nn.Sequential(nn.Linear(embed_dim, embed_dim), nn.SiLU(), nn.Linear(embed_dim, 6 * embed_dim))

        self.pre_conv = nn.Conv1d(in_channels, in_channels, 1, bias=False)
        self.proj_in = nn.Linear(in_channels, embed_dim, bias=False)
        self.transformer_blocks = nn.ModuleList(
            [
                CineDubTransformerBlock(embed_dim, num_attention_heads, ff_mult, shared_cross_attention)
                for _ in range(num_layers)
            ]
        )
        self.proj_out = nn.Linear(embed_dim, in_channels, bias=False)
        self.post_conv = nn.Conv1d(in_channels, in_channels, 1, bias=False)

        self.gradient_checkpointing = False

    def embed_conditions(
        self,
        audio_prompt_embeds: torch.Tensor | None = None,
        audio_prompt_attention_mask: torch.Tensor | None = None,
        transcript_embeds: torch.Tensor | None = None,
        transcript_attention_mask: torch.Tensor | None = None,
        clip_embeds: FrameFeatures | None = None,
        sync_embeds: FrameFeatures | None = None,
        seconds_start: torch.Tensor | float | None = None,
        seconds_total: torch.Tensor | float | None = None,
        reference_latents: torch.Tensor | None = None,
        audio_prompt_is_null: torch.Tensor | None = None,
        transcript_is_null: torch.Tensor | None = None,
    ) -> CineDubConditions:
        r"""
        Embed raw encoder outputs exactly as the released conditioners do; call once per pipeline call.

        A padded `(batch_size, frames, dim)` frame tensor counts every row as `frames` long (all-zero frames become
        the mask token); pass a list to give each row its own length, as the released batch collation does.

        Args:
            audio_prompt_embeds (`torch.Tensor` of shape `(batch_size, tokens, audio_prompt_embed_dim)`, *optional*):
                Sound-prompt (T5) states; `None` when no row has a sound prompt.
            audio_prompt_attention_mask (`torch.Tensor` of shape `(batch_size, tokens)`, *optional*):
                Tokenizer mask; masked positions become zero tokens.
            transcript_embeds (`torch.Tensor` of shape `(batch_size, tokens, transcript_embed_dim)`, *optional*):
                Transcript (T5Gemma) states; `None` when no row has a transcript.
            transcript_attention_mask (`torch.Tensor` of shape `(batch_size, tokens)`, *optional*):
                Tokenizer mask of the transcript.
            clip_embeds (`torch.Tensor` of shape `(batch_size, frames, clip_embed_dim)`, or `list[torch.Tensor]`):
                CLIP frames, 8 per second; a list holds one `(frames_i, clip_embed_dim)` per row.
            sync_embeds (`torch.Tensor` of shape `(batch_size, frames, sync_embed_dim)`, or `list[torch.Tensor]`):
                Synchformer tokens, 24 per second; a list holds one `(frames_i, sync_embed_dim)` per row.
            seconds_start (`torch.Tensor` of shape `(batch_size,)` or `float`, *optional*, defaults to 0):
                Start of the clip in seconds.
            seconds_total (`torch.Tensor` of shape `(batch_size,)` or `float`):
                Seconds of the clip (the released pipeline uses `min(duration, 10)`).
            reference_latents (`torch.Tensor` of shape `(batch_size, in_channels, reference_frames)`, *optional*):
                VAE latents of the packed reference voice.
            audio_prompt_is_null (`torch.Tensor` of shape `(batch_size,)`, *optional*):
                Bool, rows that take `audio_meta_token` (their embeds are ignored).
            transcript_is_null (`torch.Tensor` of shape `(batch_size,)`, *optional*):
                Bool, rows that take `transcript_meta_token`.

        Returns:
            [`CineDubConditions`]
        """
        return self.condition_embedder(
            audio_prompt_embeds=audio_prompt_embeds,
            audio_prompt_attention_mask=audio_prompt_attention_mask,
            transcript_embeds=transcript_embeds,
            transcript_attention_mask=transcript_attention_mask,
            clip_embeds=clip_embeds,
            sync_embeds=sync_embeds,
            seconds_start=seconds_start,
            seconds_total=seconds_total,
            reference_latents=reference_latents,
            audio_prompt_is_null=audio_prompt_is_null,
            transcript_is_null=transcript_is_null,
        )

    def enable_cache(self, config: Any) -> None:
        """`CacheMixin.enable_cache` for the caches listed in the class docstring; the others raise a `ValueError`.

        `SeaCacheConfig` without a `raw_vision_callback` reads the latents `hidden_states` as its indicator.
        """
        for config_class, reason in _UNSUPPORTED_CACHES.items():
            if isinstance(config, config_class):
                raise ValueError(
                    f"{config_class.__name__} does not work on {type(self).__name__}: {reason}. Supported caches: "
                    + ", ".join(c.__name__ for c in _SUPPORTED_CACHES)
                )
        if not isinstance(config, _SUPPORTED_CACHES):
            raise ValueError(
                f"{type(config).__name__} is not a cache supported by {type(self).__name__}; supported: "
                + ", ".join(c.__name__ for c in _SUPPORTED_CACHES)
            )
        if isinstance(config, SeaCacheConfig) and config.raw_vision_callback is None:
            config = replace(config, raw_vision_callback=_sea_cache_latents)
        super().enable_cache(config)

    @apply_forward_hook
    @apply_lora_scale("attention_kwargs")
    def prepare_conditions(
        self,
        conditions: CineDubConditions,
        *,
        dtype: torch.dtype | None = None,
        attention_kwargs: dict[str, Any] | None = None,
    ) -> CineDubPreparedConditions:
        r"""
        Compute what the forward computes from the conditions alone, once per call; pass the result to the forward
        in place of the conditions at every step:

            prepared = transformer.prepare_conditions(CineDubConditions.cat([cond, cond.null()]))
            for t in timesteps:
                v = transformer(x, t, prepared).sample

        With gradients disabled every block's cross-attention keys / values are projected here too, only for rows
        whose context is not all zero (the CFG null rows then skip their cross-attention; outputs equal the forward
        on `conditions` to float rounding of the row subsets' matmuls, < 1e-6 relative). The blocks project them
        themselves with gradients enabled (the forward on `conditions` exactly), under group offloading (a block's
        weights are placed only inside its forward) or with a non-default attention processor. Model CPU offload
        places the weights for this call as for the forward.

        The result holds the weights, fused projections, adapters and LoRA scale of the moment it was made: prepare
        again after changing any of them, or after editing `conditions`, and once per batch of conditions (CFG batch,
        reference group, number of takes).

        Args:
            conditions ([`CineDubConditions`]):
                The conditions of one batch, from [`~CineDubTransformer1DModel.embed_conditions`].
            dtype (`torch.dtype`, *optional*):
                The dtype the forward will run in (that of its `hidden_states`); defaults to the model's dtype.
            attention_kwargs (`dict`, *optional*):
                The forward's `attention_kwargs`; a LoRA `scale` there applies to the projections made here.

        Returns:
            [`CineDubPreparedConditions`]
        """
        project_kv = (
            not torch.is_grad_enabled()
            and not _is_group_offload_enabled(self)
            and all(
                isinstance(attn.processor, CineDubAttnProcessor)
                for block in self.transformer_blocks
                for attn in (block.audio_cross_attn, block.transcript_cross_attn)
                if attn is not None
            )
        )
        return self._prepare_conditions(conditions, self.dtype if dtype is None else dtype, project_kv)

    def _prepare_conditions(
        self, conditions: CineDubConditions, dtype: torch.dtype, project_kv: bool
    ) -> CineDubPreparedConditions:
        """The step-invariant terms of `conditions` in `dtype`; with `project_kv` also every block's cross-attention
        keys / values (the projected contexts are then not kept)."""
        audio_context = self.audio_context_proj(conditions.audio_context.to(dtype))  # [B, Lc, D]
        transcript_context = self.transcript_context_proj(conditions.transcript_context.to(dtype))  # [B, Lt, D]
        if self.config.shared_cross_attention:
            audio_context, transcript_context = torch.cat([audio_context, transcript_context], dim=1), None
        global_tokens = self.global_proj(conditions.global_embeds.to(dtype))
        reference_tokens = None
        if conditions.reference_latents is not None:
            reference_tokens = self.reference_proj(conditions.reference_latents.to(dtype).transpose(1, 2))
        num_prepend = 1 + (0 if reference_tokens is None else reference_tokens.shape[1])
        # adaLN from the sync tokens; prepended positions get the modulation of a zero input.
        sync = self.sync_proj(conditions.sync_embeds.to(dtype))
        adaln = self.adaln_proj(F.pad(sync, (0, 0, num_prepend, 0)))  # [B, L + T, 6 D]
        kv = None
        if project_kv:
            kv = [
                (
                    context_kv(block.audio_cross_attn, audio_context),
                    None if transcript_context is None else context_kv(block.transcript_cross_attn, transcript_context),
                )
                for block in self.transformer_blocks
            ]
            audio_context = transcript_context = None
        return CineDubPreparedConditions(global_tokens, adaln, reference_tokens, audio_context, transcript_context, kv)

    @apply_lora_scale("attention_kwargs")
    def forward(
        self,
        hidden_states: torch.Tensor,
        timestep: torch.Tensor,
        conditions: CineDubConditions | CineDubPreparedConditions,
        attention_kwargs: dict[str, Any] | None = None,
        return_dict: bool = True,
    ) -> CineDubTransformerOutput | tuple[torch.Tensor]:
        r"""
        Predict v for the latents at one model time.

        Args:
            hidden_states (`torch.Tensor` of shape `(batch_size, in_channels, sample_frames)`):
                The noisy latents, already scaled by c_in. The model computes in their dtype (conditions are cast
                to it).
            timestep (`torch.Tensor` of shape `(batch_size,)` or a scalar):
                The model time `atan(sigma) * 2 / pi`.
            conditions ([`CineDubConditions`] or [`CineDubPreparedConditions`]):
                The conditions of the batch, or their [`~CineDubTransformer1DModel.prepare_conditions`] (what a
                timestep loop passes: the step-invariant terms are then not computed again).
            attention_kwargs (`dict`, *optional*):
                May carry a LoRA `scale`.
            return_dict (`bool`, defaults to `True`):
                Whether to return a [`CineDubTransformerOutput`] rather than a tuple.

        Returns:
            [`CineDubTransformerOutput`] or `tuple`: the v-prediction of shape `(batch_size, in_channels,
            sample_frames)`.
        """
        batch_size, _, num_frames = hidden_states.shape
        dtype = hidden_states.dtype
        if isinstance(conditions, CineDubConditions):
            if conditions.batch_size != batch_size:
                raise ValueError(f"conditions have {conditions.batch_size} rows but hidden_states has {batch_size}")
            if conditions.sync_embeds.shape[1] != num_frames:
                raise ValueError(
                    f"sync conditioning has {conditions.sync_embeds.shape[1]} frames but hidden_states has "
                    f"{num_frames}; the model generates its whole window (`sample_frames`)"
                )
            prepared = self._prepare_conditions(conditions, dtype, project_kv=False)
        else:
            prepared = conditions
            if prepared.batch_size != batch_size:
                raise ValueError(f"conditions have {prepared.batch_size} rows but hidden_states has {batch_size}")
            if prepared.adaln.shape[1] - prepared.num_prepended != num_frames:
                raise ValueError(
                    f"sync conditioning has {prepared.adaln.shape[1] - prepared.num_prepended} frames but "
                    f"hidden_states has {num_frames}; the model generates its whole window (`sample_frames`)"
                )
            if prepared.adaln.dtype != dtype and not torch.is_autocast_enabled(hidden_states.device.type):
                raise ValueError(
                    f"the conditions were prepared in {prepared.adaln.dtype} but hidden_states is {dtype}; call "
                    "`prepare_conditions(conditions, dtype=hidden_states.dtype)`"
                )
        timestep = torch.as_tensor(timestep, device=hidden_states.device, dtype=torch.float32).reshape(-1)
        timestep = timestep.expand(batch_size) if timestep.numel() == 1 else timestep

        # Global token = seconds embedding + time embedding, prepended after the reference tokens.
        time_features = 2 * math.pi * timestep[:, None] @ self.time_proj_weight.float().T  # [B, 128]
        time_features = torch.cat([time_features.cos(), time_features.sin()], dim=-1).to(dtype)
        global_token = prepared.global_tokens + self.time_embedding(time_features)
        prepend = [global_token[:, None]]
        if prepared.reference_tokens is not None:
            prepend.insert(0, prepared.reference_tokens)
        prepend = torch.cat(prepend, dim=1)  # [B, L, D]
        num_prepend = prepend.shape[1]

        hidden_states = self.pre_conv(hidden_states) + hidden_states
        hidden_states = torch.cat([prepend, self.proj_in(hidden_states.transpose(1, 2))], dim=1)  # [B, L + T, D]
        adaln, audio_context, transcript_context = prepared.adaln, prepared.audio_context, prepared.transcript_context
        rotary_emb = rotary_frequencies(hidden_states.shape[1], self.rotary_dim, hidden_states.device)

        for i, block in enumerate(self.transformer_blocks):
            audio_kv, transcript_kv = (None, None) if prepared.context_kv is None else prepared.context_kv[i]
            if torch.is_grad_enabled() and self.gradient_checkpointing:
                hidden_states = self._gradient_checkpointing_func(
                    block, hidden_states, adaln, rotary_emb, audio_context, transcript_context, audio_kv, transcript_kv
                )
            elif prepared.context_kv is not None:
                hidden_states = block(hidden_states, adaln, rotary_emb, None, None, audio_kv, transcript_kv)
            else:
                hidden_states = block(hidden_states, adaln, rotary_emb, audio_context, transcript_context)

        output = self.proj_out(hidden_states).transpose(1, 2)[:, :, num_prepend:]  # [B, C, T]
        output = self.post_conv(output) + output
        if not return_dict:
            return (output,)
        return CineDubTransformerOutput(sample=output)
