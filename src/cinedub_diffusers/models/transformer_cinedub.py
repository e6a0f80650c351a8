# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""CineDub diffusion transformer: the released stable-audio-tools DiT, ported the diffusers way.

One file holds the whole model: the condition embedder (the released conditioners' maths on raw encoder outputs,
with the two meta tokens), the attention module and its processor, the block, and the model. Shapes are given for
the released size (1536 wide, 24 blocks, 10 s = 250 latent frames).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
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
from diffusers.hooks._helpers import TransformerBlockMetadata, TransformerBlockRegistry
from diffusers.hooks.group_offloading import _is_group_offload_enabled
from diffusers.loaders import PeftAdapterMixin
from diffusers.models.attention import AttentionMixin, AttentionModuleMixin, FeedForward
from diffusers.models.attention_dispatch import dispatch_attention_fn
from diffusers.models.cache_utils import CacheMixin
from diffusers.models.modeling_utils import ModelMixin
from diffusers.utils import BaseOutput, apply_lora_scale

FrameFeatures = torch.Tensor | Sequence[torch.Tensor]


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


def fourier_number_features(value: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Learned Fourier features of a scalar in [0, 1]: `[v, sin(2 pi v w), cos(2 pi v w)]`, `[B] -> [B, 1 + 2 W]`."""
    value = value[:, None]
    freqs = value * weights[None, :] * 2 * math.pi
    return torch.cat((value, freqs.sin(), freqs.cos()), dim=-1)


def pad_frames(frames: FrameFeatures, device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, list[int]]:
    """Stack per-row `[T_i, D]` features into `[B, T_max, D]` (zero padding at the end) and return the row lengths.

    A padded `[B, T, D]` tensor is taken as is, every row `T` frames long.
    """
    if isinstance(frames, torch.Tensor):
        if frames.ndim != 3:
            raise ValueError(f"expected frame features shaped [B, T, D] or a list of [T, D], got {tuple(frames.shape)}")
        return frames.to(device=device, dtype=dtype), [frames.shape[1]] * frames.shape[0]
    rows = [torch.as_tensor(row) for row in frames]
    if not rows or any(row.ndim != 2 for row in rows):
        raise ValueError("expected frame features as a non-empty list of [T_i, D] tensors, one per row")
    lengths = [row.shape[0] for row in rows]
    padded = torch.zeros(len(rows), max(lengths), rows[0].shape[1], device=device, dtype=dtype)
    for i, row in enumerate(rows):
        padded[i, : row.shape[0]] = row.to(device=device, dtype=dtype)
    return padded, lengths


def replace_zero_frames(frames: torch.Tensor, lengths: list[int], mask_token: torch.Tensor) -> torch.Tensor:
    """Replace all-zero frames inside each row's length by the learned mask token (padding frames stay zero)."""
    positions = torch.arange(frames.shape[1], device=frames.device)
    within = positions[None, :] < torch.tensor(lengths, device=frames.device)[:, None]
    is_masked = (frames == 0).all(dim=-1) & within
    return torch.where(is_masked[..., None], mask_token.to(frames.dtype), frames)


def zero_time_ranges(frames: torch.Tensor, ranges: Sequence[tuple[float, float]], frame_rate: float) -> torch.Tensor:
    """Zero the frames of `[T, D]` features inside each `(start_s, end_s)` range, as the released request masks do.

    Frames `[max(0, floor(start * rate)), min(ceil(end * rate), T))` are zeroed; `embed_conditions` then turns them
    into the learned mask token.
    """
    frames = frames.clone()
    for start, end in ranges:
        frames[max(0, math.floor(start * frame_rate)) : min(math.ceil(end * frame_rate), frames.shape[0])] = 0
    return frames


def released_resampled_length(length: int, source_rate: float, target_rate: float) -> int:
    """Frames after resampling `length` frames from `source_rate` to `target_rate` per second, as released.

    The released conditioner computes `(lengths.float() * (target / source)).long()` in float32, so 240 frames at
    24 per second give 249 (not 250), 120 give 124 and 216 give 224; the window is then zero-padded.
    """
    return int((torch.tensor(length, dtype=torch.float32) * (target_rate / source_rate)).long())


def pad_or_truncate(x: torch.Tensor, length: int) -> torch.Tensor:
    """Zero-pad or cut `[B, T, D]` along T to `length`."""
    if x.shape[1] >= length:
        return x[:, :length]
    return F.pad(x, (0, 0, 0, length - x.shape[1]))


# ----------------------------------------------------------------------------------------------------------------------
# Conditioning
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class CineDubConditions:
    """Conditioning tensors of one call, embedded once by `CineDubTransformer1DModel.embed_conditions`.

    Registered as a pytree node, so `torch.export` and `torch.compile` take it as an input (a `None`
    `reference_latents` is part of the exported program's input spec).

    Args:
        audio_context: `[B, Lc, cond_dim]` tokens of the audio cross-attention branch (CLIP frames, sound prompt,
            seconds_start, seconds_total, in that order).
        transcript_context: `[B, Lt, cond_dim]` tokens of the transcript cross-attention branch.
        global_embeds: `[B, 2 * cond_dim]` concatenated seconds_start / seconds_total embeddings (the global token).
        sync_embeds: `[B, T, cond_dim]` Synchformer tokens at the latent rate (source of the adaLN modulation).
        reference_latents: `[B, C, Tr]` VAE latents of the reference voice (prepended tokens), or `None`.
    """

    audio_context: torch.Tensor
    transcript_context: torch.Tensor
    global_embeds: torch.Tensor
    sync_embeds: torch.Tensor
    reference_latents: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.audio_context.shape[0]

    def null(self) -> CineDubConditions:
        """The released CFG null: zeros for every condition except the global (seconds) token, which is kept.

        Zero reference latents stay in the sequence (projected to exactly 0 tokens), as in the released model.
        """
        return CineDubConditions(
            audio_context=torch.zeros_like(self.audio_context),
            transcript_context=torch.zeros_like(self.transcript_context),
            global_embeds=self.global_embeds,
            sync_embeds=torch.zeros_like(self.sync_embeds),
            reference_latents=None if self.reference_latents is None else torch.zeros_like(self.reference_latents),
        )

    def _map(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> CineDubConditions:
        return replace(self, **{f.name: None if (v := getattr(self, f.name)) is None else fn(v) for f in fields(self)})

    def to(self, *args, **kwargs) -> CineDubConditions:
        """`Tensor.to` on every tensor."""
        return self._map(lambda t: t.to(*args, **kwargs))

    def repeat_interleave(self, repeats: int) -> CineDubConditions:
        """Repeat each row `repeats` times (several waveforms per prompt)."""
        return self._map(lambda t: t.repeat_interleave(repeats, dim=0))

    def select(self, rows: Sequence[int] | torch.Tensor) -> CineDubConditions:
        """The conditions of `rows` (a list of indices, a `LongTensor` or a bool mask `[B]`), in that order."""
        if isinstance(rows, torch.Tensor):
            index = rows.to(device=self.audio_context.device)
            if index.dtype == torch.bool:
                if index.shape != (self.batch_size,):
                    raise ValueError(f"a bool row mask must be shaped [{self.batch_size}], got {tuple(index.shape)}")
                index = index.nonzero().flatten()
        else:
            index = torch.as_tensor(list(rows), dtype=torch.long, device=self.audio_context.device)
        index = index.long().reshape(-1)
        return self._map(lambda t: t.index_select(0, index.to(t.device)))

    @staticmethod
    def cat(conditions: Sequence[CineDubConditions]) -> CineDubConditions:
        """Concatenate along the batch, e.g. `CineDubConditions.cat([cond, cond.null()])` for a batched CFG pass."""
        first = conditions[0]
        if any((c.reference_latents is None) != (first.reference_latents is None) for c in conditions):
            raise ValueError("cannot batch conditions with and without reference latents; run them as separate groups")
        return CineDubConditions(
            **{
                f.name: None
                if getattr(first, f.name) is None
                else torch.cat([getattr(c, f.name) for c in conditions], dim=0)
                for f in fields(first)
            }
        )


torch.export.register_dataclass(CineDubConditions, serialized_type_name="cinedub_diffusers.CineDubConditions")
# `torch.export.load` reads a program's example inputs with `torch.load(weights_only=True)`: allow this plain
# dataclass of tensors there (without it, loading a saved program failed in a fresh environment).
torch.serialization.add_safe_globals([CineDubConditions])


class CineDubNumberEmbedder(nn.Module):
    """Embeds a scalar number of seconds (the released `NumberConditioner`): clamp, normalise, Fourier, linear."""

    def __init__(self, out_dim: int, fourier_dim: int = 256, min_value: float = 0.0, max_value: float = 512.0):
        super().__init__()
        self.min_value = min_value
        self.max_value = max_value
        self.fourier_weights = nn.Parameter(torch.randn(fourier_dim // 2))
        self.proj = nn.Linear(fourier_dim + 1, out_dim)

    def forward(self, seconds: torch.Tensor) -> torch.Tensor:
        normalized = (seconds.clamp(self.min_value, self.max_value) - self.min_value) / (
            self.max_value - self.min_value
        )
        normalized = normalized.to(self.fourier_weights.dtype)
        return self.proj(fourier_number_features(normalized, self.fourier_weights))[:, None]  # [B, 1, out_dim]


def _seconds_per_row(
    value: torch.Tensor | float | Sequence[float], batch_size: int, device: torch.device
) -> torch.Tensor:
    """A float32 `[B]` of seconds from a scalar (every row) or one value per row."""
    value = torch.as_tensor(value, dtype=torch.float32, device=device).reshape(-1)
    return value.expand(batch_size) if value.numel() == 1 else value


class CineDubConditionEmbedder(nn.Module):
    """The released conditioners (everything between the frozen encoders and the DiT), on raw encoder outputs.

    Its `forward` is `CineDubTransformer1DModel.embed_conditions`: CLIP frames take the mask token where all-zero
    and an absolute position embedding; Synchformer tokens take their mask token, are resampled 24 -> 25 per second
    (nearest-exact, the released float32 length rule) and projected; the sound prompt and the transcript are
    projected and masked, or replaced by their meta token ("no sound prompt" is the released
    `text_prompt.clean_speech_embedding`, "no transcript" the released `non_speech_embedding`); seconds are embedded.
    """

    def __init__(
        self,
        cond_dim: int,
        audio_prompt_embed_dim: int,
        audio_prompt_max_length: int,
        transcript_embed_dim: int,
        transcript_max_length: int,
        clip_embed_dim: int,
        clip_max_frames: int,
        sync_embed_dim: int,
        sync_frame_rate: float,
        latent_frame_rate: float,
        sample_frames: int,
        seconds_max: float,
    ):
        super().__init__()
        if clip_embed_dim != cond_dim:
            raise ValueError(
                f"clip_embed_dim ({clip_embed_dim}) must equal cond_dim ({cond_dim}): the released CLIP conditioner "
                "has no projection"
            )
        self.audio_prompt_max_length = audio_prompt_max_length
        self.transcript_max_length = transcript_max_length
        self.clip_max_frames = clip_max_frames
        self.sync_frame_rate = sync_frame_rate
        self.latent_frame_rate = latent_frame_rate
        self.sample_frames = sample_frames

        self.audio_meta_token = nn.Parameter(torch.randn(1, 1, cond_dim))
        self.transcript_meta_token = nn.Parameter(torch.randn(1, 1, cond_dim))
        self.audio_prompt_proj = nn.Linear(audio_prompt_embed_dim, cond_dim)
        self.transcript_proj = nn.Linear(transcript_embed_dim, cond_dim)
        self.seconds_start_embedder = CineDubNumberEmbedder(cond_dim, max_value=seconds_max)
        self.seconds_total_embedder = CineDubNumberEmbedder(cond_dim, max_value=seconds_max)
        self.clip_mask_token = nn.Parameter(torch.zeros(1, clip_embed_dim))
        self.clip_pos_embed = nn.Embedding(clip_max_frames, cond_dim)
        self.sync_mask_token = nn.Parameter(torch.zeros(1, sync_embed_dim))
        self.sync_proj = nn.Linear(sync_embed_dim, cond_dim)

    def _embed_text(
        self,
        embeds: torch.Tensor | None,
        attention_mask: torch.Tensor | None,
        is_null: torch.Tensor | None,
        proj: nn.Linear,
        meta_token: torch.Tensor,
        max_length: int,
        batch_size: int,
        name: str,
    ) -> torch.Tensor:
        """proj(encoder states) * mask, padded to `max_length`; null rows take the meta token at every position."""
        device, dtype = meta_token.device, meta_token.dtype
        if embeds is None:
            tokens = torch.zeros(batch_size, max_length, meta_token.shape[-1], device=device, dtype=dtype)
            is_null = torch.ones(batch_size, dtype=torch.bool, device=device)
        else:
            if embeds.shape[0] != batch_size or embeds.shape[1] > max_length:
                raise ValueError(
                    f"`{name}_embeds` must be [batch={batch_size}, <= {max_length}, D], got {tuple(embeds.shape)}; "
                    "tokenize with truncation to the encoder's max_length"
                )
            tokens = proj(embeds.to(device=device, dtype=dtype))  # [B, L, cond_dim]
            if attention_mask is not None:
                tokens = tokens * attention_mask.to(device=device, dtype=tokens.dtype)[..., None]
            tokens = pad_or_truncate(tokens, max_length)  # [B, max_length, cond_dim]
        if is_null is not None:
            is_null = torch.as_tensor(is_null, dtype=torch.bool, device=device).reshape(batch_size, 1, 1)
            tokens = torch.where(is_null, meta_token.to(tokens.dtype), tokens)
        return tokens

    def forward(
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
        """See `CineDubTransformer1DModel.embed_conditions`."""
        if clip_embeds is None or sync_embeds is None:
            raise ValueError("`clip_embeds` and `sync_embeds` are required (encode the video first)")
        if seconds_total is None:
            raise ValueError("`seconds_total` is required: the clip duration in seconds, one per row")
        device, dtype = self.audio_meta_token.device, self.audio_meta_token.dtype

        # CLIP frames: mask token for all-zero frames, pad/cut to the window, absolute position embedding.
        clip, clip_lengths = pad_frames(clip_embeds, device, dtype)  # [B, Tc_max, Dc]
        batch_size = clip.shape[0]
        clip = replace_zero_frames(clip, clip_lengths, self.clip_mask_token)
        clip = pad_or_truncate(clip, self.clip_max_frames)
        positions = torch.arange(self.clip_max_frames, device=device)
        clip = clip + self.clip_pos_embed(positions) * self.clip_pos_embed.embedding_dim**-0.5  # [B, 80, cond_dim]

        # Synchformer tokens: mask token, nearest-exact 24 -> 25 per second over the padded batch, pad/cut, project.
        sync, sync_lengths = pad_frames(sync_embeds, device, dtype)  # [B, Ts_max, Ds]
        if sync.shape[0] != batch_size:
            raise ValueError(f"`sync_embeds` has {sync.shape[0]} rows but `clip_embeds` has {batch_size}")
        sync = replace_zero_frames(sync, sync_lengths, self.sync_mask_token)
        resampled_length = released_resampled_length(sync.shape[1], self.sync_frame_rate, self.latent_frame_rate)
        sync = F.interpolate(sync.transpose(1, 2), size=resampled_length, mode="nearest-exact").transpose(1, 2)
        sync = self.sync_proj(pad_or_truncate(sync, self.sample_frames))  # [B, 250, cond_dim]

        audio_prompt = self._embed_text(
            audio_prompt_embeds,
            audio_prompt_attention_mask,
            audio_prompt_is_null,
            self.audio_prompt_proj,
            self.audio_meta_token,
            self.audio_prompt_max_length,
            batch_size,
            "audio_prompt",
        )  # [B, 128, cond_dim]
        transcript = self._embed_text(
            transcript_embeds,
            transcript_attention_mask,
            transcript_is_null,
            self.transcript_proj,
            self.transcript_meta_token,
            self.transcript_max_length,
            batch_size,
            "transcript",
        )  # [B, 196, cond_dim]

        start = self.seconds_start_embedder(
            _seconds_per_row(0.0 if seconds_start is None else seconds_start, batch_size, device)
        )  # [B, 1, cond_dim]
        total = self.seconds_total_embedder(_seconds_per_row(seconds_total, batch_size, device))

        if reference_latents is not None:
            reference_latents = reference_latents.to(device=device, dtype=dtype)
        return CineDubConditions(
            audio_context=torch.cat([clip, audio_prompt, start, total], dim=1),  # [B, 210, cond_dim]
            transcript_context=transcript,
            global_embeds=torch.cat([start, total], dim=-1)[:, 0],  # [B, 2 cond_dim]
            sync_embeds=sync,
            reference_latents=reference_latents,
        )


# ----------------------------------------------------------------------------------------------------------------------
# Attention
# ----------------------------------------------------------------------------------------------------------------------


class CrossAttentionKV(NamedTuple):
    """Cached keys / values `[B', L, heads, head_dim]` of one cross-attention's context.

    `rows` is the `LongTensor` of batch rows they belong to, or `None` for every row; the other rows have an all-zero
    value (the CFG null context), so their attention output is exactly zero.
    """

    key: torch.Tensor
    value: torch.Tensor
    rows: torch.Tensor | None


def context_kv(attn: CineDubAttention, context: torch.Tensor) -> CrossAttentionKV:
    """Project `context` `[B, L, D]` to the cached keys / values of `attn`, keeping only rows with a non-zero value."""
    key, value = (t.unflatten(-1, (attn.heads, -1)) for t in attn.project_context(context))
    active = value.flatten(1).ne(0).any(dim=1)
    if bool(active.all()):
        return CrossAttentionKV(key, value, None)
    rows = active.nonzero().flatten()
    return CrossAttentionKV(key.index_select(0, rows), value.index_select(0, rows), rows)


class _StepInvariant(NamedTuple):
    """The forward's terms that depend on the conditions only (not on the latents or the time)."""

    audio_context: torch.Tensor | None  # [B, Lc, D] projected (None once its keys / values are cached)
    transcript_context: torch.Tensor | None  # [B, Lt, D], None in the shared-branch layout
    global_tokens: torch.Tensor  # [B, D] global_proj(global_embeds), before the time embedding is added
    reference_tokens: torch.Tensor | None  # [B, Lr, D]
    adaln: torch.Tensor  # [B, Lr + 1 + T, 6 D]
    context_kv: list[tuple[CrossAttentionKV, CrossAttentionKV | None]] | None  # per block: audio, transcript


class CineDubConditionCache:
    """A per-call cache of everything the forward computes from `conditions` alone; pass it in their place.

        cache = transformer.cache_conditions(CineDubConditions.cat([cond, cond.null()]))
        for t in timesteps:
            v = transformer(x, t, cache).sample     # the first call fills it, the others reuse it

    It holds the context projections, the cross-attention keys / values of every block (only for rows whose context
    is not all zero: the CFG null rows then skip their cross-attention), the global and reference tokens' projections
    and the sync-driven adaLN. It is filled inside the first forward (so offloading hooks have placed the weights)
    and refilled whenever something it depends on changed since: the dtype or device of the call, the weights, a LoRA
    scale (`attention_kwargs={"scale": s}`), the active, merged or disabled adapters, fused projections, or the
    condition tensors themselves (edited in place). With gradients enabled the forward ignores it and computes
    everything from `conditions`, so training is unchanged. Outputs equal the uncached forward's (to float rounding
    of the row subsets' matmuls, < 1e-6 relative). One cache belongs to one batch of conditions: build one per CFG
    batch, reference group and number of takes.
    """

    def __init__(self, conditions: CineDubConditions):
        self.conditions = conditions
        self._key: tuple | None = None  # (structure, watched weights and tuner layers, their state) at the fill
        self._terms: _StepInvariant | None = None
        self.fills = 0  # how many times the terms were computed (1 for a call that never invalidated them)

    @property
    def batch_size(self) -> int:
        return self.conditions.batch_size

    def clear(self) -> None:
        """Drop the cached tensors (the next forward fills it again)."""
        self._key = self._terms = None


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
        if context_kv is not None:  # cross-attention on cached context keys / values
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
        """Cross-attention of the rows in `context_kv.rows` on their cached keys / values.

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
        audio_kv: CrossAttentionKV | None = None,  # cached keys / values of `audio_context` (CineDubConditionCache)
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
    FasterCacheConfig: "it splits inputs it finds by name as an [uncond; cond] batch (CineDub batches CFG as "
    "[cond; null] inside `CineDubConditions`) and filters outputs in 2-D image frequencies",
    TextKVCacheConfig: "it hooks only NucleusMoE-Image blocks, so on CineDub it would silently do nothing",
}


@dataclass
class CineDubTransformerOutput(BaseOutput):
    """`sample`: the v-prediction `[B, C, T]`."""

    sample: torch.Tensor


class CineDubTransformer1DModel(ModelMixin, ConfigMixin, PeftAdapterMixin, AttentionMixin, CacheMixin):
    r"""The CineDub diffusion transformer (v-prediction on VAE latents), with its condition embedder.

    Defaults are the released model's sizes (about 1.4 B parameters). The compute dtype is the dtype of
    `hidden_states`, so `enable_layerwise_casting(storage_dtype=torch.float8_e4m3fn, compute_dtype=torch.bfloat16)`
    on a bfloat16 model runs with bfloat16 inputs. `fuse_qkv_projections()` fuses self-attention Q/K/V and
    cross-attention K/V. `cache_conditions(conditions)` gives a `CineDubConditionCache` to pass in place of the
    conditions in a timestep loop: what the forward computes from the conditions alone runs once per call.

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
    `FasterCacheConfig` and `TextKVCacheConfig` raise a `ValueError` (see `enable_cache`).

    Args:
        in_channels: latent channels of the VAE (64).
        embed_dim: width of the transformer (1536).
        num_layers: number of blocks (24).
        num_attention_heads: heads per attention (24, head dim 64).
        cond_dim: width of every conditioner output (1024).
        ff_mult: SwiGLU expansion (4).
        timestep_features_dim: Fourier features of the model time (256).
        audio_prompt_embed_dim / audio_prompt_max_length: sound-prompt encoder width and length (flan-t5-base, 128).
        transcript_embed_dim / transcript_max_length: transcript encoder width and length (T5Gemma, 196).
        clip_embed_dim / clip_max_frames: CLIP frame width and count (1024, 8 fps x 10 s).
        sync_embed_dim: Synchformer token width (768).
        sync_frame_rate / sample_frames: Synchformer tokens per second (24) and latent frames of the window (250,
            25 per second x 10 s); sync tokens are resampled to the latent rate.
        latent_frame_rate: latent frames per second (25).
        seconds_max: upper clamp of the seconds embedders (512).
        shared_cross_attention: the paper's "shared branch" ablation (one cross-attention over the concatenated
            audio and transcript tokens); off in the released model.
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
        """Embed raw encoder outputs exactly as the released conditioners do; call once per pipeline call.

        Args:
            audio_prompt_embeds: `[B, La, Da]` sound-prompt (T5) states, or `None` when no row has a sound prompt.
            audio_prompt_attention_mask: `[B, La]` tokenizer mask; masked positions become zero tokens.
            transcript_embeds: `[B, Lt, Dt]` transcript (T5Gemma) states, or `None` when no row has a transcript.
            transcript_attention_mask: `[B, Lt]`.
            clip_embeds: per-row `[Tc_i, Dc]` CLIP frames (8 per second) or a padded `[B, Tc, Dc]`.
            sync_embeds: per-row `[Ts_i, Ds]` Synchformer tokens (24 per second) or a padded `[B, Ts, Ds]`.
            seconds_start: `[B]` seconds (default 0).
            seconds_total: `[B]` seconds of the clip (the released pipeline uses `min(duration, 10)`).
            reference_latents: `[B, C, Tr]` VAE latents of the packed reference voice, or `None`.
            audio_prompt_is_null: bool `[B]`, rows that take `audio_meta_token` (their embeds are ignored).
            transcript_is_null: bool `[B]`, rows that take `transcript_meta_token`.

        A padded `[B, T, D]` frame tensor counts every row as `T` frames long (all-zero frames become the mask token);
        pass a list to give each row its own length, as the released batch collation does.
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

    def cache_conditions(self, conditions: CineDubConditions) -> CineDubConditionCache:
        """A `CineDubConditionCache` of `conditions` for one call's timestep loop (filled by the first forward)."""
        return CineDubConditionCache(conditions)

    def _condition_cache_structure(self, conditions: CineDubConditions, dtype: torch.dtype, device) -> tuple:
        """What the cached terms depend on, cheap to read at every step: the call's dtype and device, the condition
        tensors (and in-place edits of them), the modules that compute the terms, fused projections, processors."""
        attns = [a for b in self.transformer_blocks for a in (b.audio_cross_attn, b.transcript_cross_attn) if a]
        roots = [self.audio_context_proj, self.transcript_context_proj, self.global_proj, self.sync_proj]
        roots += [self.reference_proj, self.adaln_proj]
        roots += [m for a in attns for m in map(a._modules.get, ("to_k", "to_v", "to_kv")) if m is not None]
        tensors = [getattr(conditions, f.name) for f in fields(conditions)]
        return (
            dtype,
            device,
            tuple((id(t), t._version) for t in tensors if t is not None),
            tuple(map(id, roots)),
            tuple((a.fused_projections, type(a.processor)) for a in attns),
        ), roots

    @staticmethod
    def _watched_state(watched: tuple[list[torch.Tensor], list[nn.Module]]) -> tuple:
        """Versions of the watched weights (in-place edits, loading) and the state of their peft tuner layers (LoRA
        scale, active / merged / disabled adapters)."""
        params, tuners = watched
        state = [tuple(p._version for p in params)]
        for module in tuners:
            scaling = getattr(module, "scaling", {})
            state.append((tuple(module.active_adapters), tuple(module.merged_adapters), module.disable_adapters))
            state.append(tuple(sorted(scaling.items())) if isinstance(scaling, dict) else scaling)
        return tuple(state)

    def _step_invariant(self, conditions: CineDubConditions, dtype: torch.dtype, project_kv: bool) -> _StepInvariant:
        """The terms of the forward that depend on `conditions` only; with `project_kv` also every block's
        cross-attention keys / values (the projected contexts are then not kept)."""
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
        return _StepInvariant(audio_context, transcript_context, global_tokens, reference_tokens, adaln, kv)

    def _cached_step_invariant(self, cache: CineDubConditionCache, dtype: torch.dtype, device) -> _StepInvariant:
        """The cache's terms, computed again when what they depend on changed since they were filled."""
        structure, roots = self._condition_cache_structure(cache.conditions, dtype, device)
        valid = cache._terms is not None and cache._key is not None and cache._key[0] == structure
        if not valid or cache._key[2] != self._watched_state(cache._key[1]):
            # block-level group offloading places a block's weights only inside its forward: keep keys / values there
            project_kv = not _is_group_offload_enabled(self) and all(
                isinstance(attn.processor, CineDubAttnProcessor)
                for block in self.transformer_blocks
                for attn in (block.audio_cross_attn, block.transcript_cross_attn)
                if attn is not None
            )
            cache._terms, cache._key = None, None
            cache._terms = self._step_invariant(cache.conditions, dtype, project_kv)
            modules = [m for root in roots for m in root.modules()]
            watched = ([p for m in modules for p in m.parameters(recurse=False)],
                       [m for m in modules if hasattr(m, "merged_adapters")])  # fmt: skip
            cache._key = (structure, watched, self._watched_state(watched))
            cache.fills += 1
        return cache._terms

    @apply_lora_scale("attention_kwargs")
    def forward(
        self,
        hidden_states: torch.Tensor,
        timestep: torch.Tensor,
        conditions: CineDubConditions | CineDubConditionCache,
        attention_kwargs: dict | None = None,
        return_dict: bool = True,
    ) -> CineDubTransformerOutput | tuple[torch.Tensor]:
        """Predict v for `hidden_states` `[B, C, T]` (already scaled by c_in) at model time `timestep` `[B]`.

        `timestep` is `atan(sigma) * 2 / pi`. The model computes in `hidden_states.dtype` (conditions are cast to
        it). `conditions` may be a `CineDubConditionCache` (`cache_conditions`), used when gradients are disabled.
        `attention_kwargs` may carry a LoRA `scale`.
        """
        cache = conditions if isinstance(conditions, CineDubConditionCache) else None
        if cache is not None:
            conditions = cache.conditions
        batch_size, _, num_frames = hidden_states.shape
        if conditions.batch_size != batch_size:
            raise ValueError(f"conditions have {conditions.batch_size} rows but hidden_states has {batch_size}")
        if conditions.sync_embeds.shape[1] != num_frames:
            raise ValueError(
                f"sync conditioning has {conditions.sync_embeds.shape[1]} frames but hidden_states has {num_frames}; "
                "the model generates its whole window (`sample_frames`)"
            )
        dtype = hidden_states.dtype
        timestep = torch.as_tensor(timestep, device=hidden_states.device, dtype=torch.float32).reshape(-1)
        timestep = timestep.expand(batch_size) if timestep.numel() == 1 else timestep

        if cache is not None and not torch.is_grad_enabled():
            terms = self._cached_step_invariant(cache, dtype, hidden_states.device)
        else:
            terms = self._step_invariant(conditions, dtype, project_kv=False)

        # Global token = seconds embedding + time embedding, prepended after the reference tokens.
        time_features = 2 * math.pi * timestep[:, None] @ self.time_proj_weight.float().T  # [B, 128]
        time_features = torch.cat([time_features.cos(), time_features.sin()], dim=-1).to(dtype)
        global_token = terms.global_tokens + self.time_embedding(time_features)
        prepend = [global_token[:, None]]
        if terms.reference_tokens is not None:
            prepend.insert(0, terms.reference_tokens)
        prepend = torch.cat(prepend, dim=1)  # [B, L, D]
        num_prepend = prepend.shape[1]

        hidden_states = self.pre_conv(hidden_states) + hidden_states
        hidden_states = torch.cat([prepend, self.proj_in(hidden_states.transpose(1, 2))], dim=1)  # [B, L + T, D]
        adaln, audio_context, transcript_context = terms.adaln, terms.audio_context, terms.transcript_context
        rotary_emb = rotary_frequencies(hidden_states.shape[1], self.rotary_dim, hidden_states.device)

        for i, block in enumerate(self.transformer_blocks):
            if torch.is_grad_enabled() and self.gradient_checkpointing:
                hidden_states = self._gradient_checkpointing_func(
                    block, hidden_states, adaln, rotary_emb, audio_context, transcript_context
                )
            elif terms.context_kv is not None:
                audio_kv, transcript_kv = terms.context_kv[i]
                hidden_states = block(hidden_states, adaln, rotary_emb, None, None, audio_kv, transcript_kv)
            else:
                hidden_states = block(hidden_states, adaln, rotary_emb, audio_context, transcript_context)

        output = self.proj_out(hidden_states).transpose(1, 2)[:, :, num_prepend:]  # [B, C, T]
        output = self.post_conv(output) + output
        if not return_dict:
            return (output,)
        return CineDubTransformerOutput(sample=output)
