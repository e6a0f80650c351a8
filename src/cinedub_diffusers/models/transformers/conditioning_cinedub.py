# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""CineDub conditioning: the `CineDubConditions` dataclass and the condition embedder that builds it.

`CineDubConditionEmbedder` is the released conditioners' maths on raw encoder outputs (CLIP frames, Synchformer
tokens, the sound prompt and transcript encoder states, seconds), with the two meta tokens. It is a submodule of
`CineDubTransformer1DModel` (`transformer.embed_conditions(...)` calls it), so its weights are saved with the model.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

FrameFeatures = torch.Tensor | Sequence[torch.Tensor]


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


@dataclass
class CineDubConditions:
    r"""
    Conditioning tensors of one call, embedded once by [`CineDubTransformer1DModel.embed_conditions`].

    Registered as a pytree node, so `torch.export` and `torch.compile` take it as an input (a `None`
    `reference_latents` is part of the exported program's input spec).

    Args:
        audio_context (`torch.Tensor` of shape `(batch_size, audio_tokens, cond_dim)`):
            Tokens of the audio cross-attention branch (CLIP frames, sound prompt, seconds_start, seconds_total, in
            that order).
        transcript_context (`torch.Tensor` of shape `(batch_size, transcript_tokens, cond_dim)`):
            Tokens of the transcript cross-attention branch.
        global_embeds (`torch.Tensor` of shape `(batch_size, 2 * cond_dim)`):
            Concatenated seconds_start / seconds_total embeddings (the global token).
        sync_embeds (`torch.Tensor` of shape `(batch_size, frames, cond_dim)`):
            Synchformer tokens at the latent rate (source of the adaLN modulation).
        reference_latents (`torch.Tensor` of shape `(batch_size, in_channels, reference_frames)`, *optional*):
            VAE latents of the reference voice (prepended tokens).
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
        transcript_position_embedding: bool = False,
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
        # Not in the released model (its trained T5Gemma states carry word order): for a stand-in encoder whose
        # states do not, e.g. synth-tiny's random one, the transcript tokens get an absolute position embedding.
        self.transcript_pos_embed = (
            nn.Embedding(transcript_max_length, cond_dim) if transcript_position_embedding else None
        )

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
        pos_embed: nn.Embedding | None = None,
    ) -> torch.Tensor:
        """(proj(encoder states) [+ scaled `pos_embed`]) * mask, padded to `max_length`; null rows take the meta token
        at every position."""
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
            if pos_embed is not None:
                positions = torch.arange(tokens.shape[1], device=device)
                tokens = tokens + pos_embed(positions).to(tokens.dtype) * pos_embed.embedding_dim**-0.5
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
            self.transcript_pos_embed,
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
