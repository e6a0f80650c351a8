# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""SynchformerVisionModel: the visual tower of Synchformer (as shipped with MMAudio), for CineDub's sync features.

A Motionformer-style ViT-B/16 on 16-frame segments: tubelet embedding (2 x 16 x 16), a CLS token, separate spatial and
temporal position embeddings, divided space-time attention blocks, then per-frame spatial aggregation by a
Transformer encoder layer with its own CLS token. Output: 8 tokens per segment (one per 2 frames), `[B, S, 8, D]`.

In each divided attention the CLS query attends to every token; every other token attends, within its frame (space)
or its spatial position (time), to the tokens there plus the CLS key/value, as the original Motionformer does.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from diffusers.configuration_utils import ConfigMixin, register_to_config
from diffusers.models.modeling_utils import ModelMixin


class SynchformerDividedAttention(nn.Module):
    """Attention within groups (one frame, or one spatial position across frames), with the CLS token routed
    globally."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, num_frames: int, over: str) -> torch.Tensor:
        # x: [B, 1 + F * N, D] = CLS, then F frames of N patches
        batch, length, dim = x.shape
        heads, patches = self.num_heads, (length - 1) // num_frames
        q, k, v = self.qkv(x).view(batch, length, 3, heads, dim // heads).permute(2, 0, 3, 1, 4)  # [B, H, L, d] each
        cls_out = F.scaled_dot_product_attention(q[:, :, :1], k, v)  # CLS attends to everything, [B, H, 1, d]

        def grouped(t: torch.Tensor) -> torch.Tensor:  # [B, H, F*N, d] -> [B * groups, H, group size, d]
            t = t.unflatten(2, (num_frames, patches))  # [B, H, F, N, d]
            if over == "time":
                t = t.transpose(2, 3)  # [B, H, N, F, d]: one group per spatial position
            return t.transpose(1, 2).flatten(0, 1)  # [B * G, H, S, d]

        groups = num_frames if over == "space" else patches
        q_, k_, v_ = (grouped(t[:, :, 1:]) for t in (q, k, v))
        cls_k, cls_v = (t[:, :, :1].repeat_interleave(groups, dim=0) for t in (k, v))
        out = F.scaled_dot_product_attention(q_, torch.cat([cls_k, k_], dim=2), torch.cat([cls_v, v_], dim=2))
        out = out.unflatten(0, (batch, groups)).transpose(1, 2)  # [B, H, G, S, d]
        if over == "time":
            out = out.transpose(2, 3)  # back to [B, H, F, N, d]
        out = torch.cat([cls_out, out.flatten(2, 3)], dim=2)  # [B, H, L, d]
        return self.proj(out.transpose(1, 2).flatten(2))


class SynchformerBlock(nn.Module):
    """Temporal attention, then spatial attention, then the MLP, each pre-normed with a residual."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, eps: float):
        super().__init__()
        self.time_norm = nn.LayerNorm(dim, eps=eps)
        self.time_attn = SynchformerDividedAttention(dim, num_heads)
        self.space_norm = nn.LayerNorm(dim, eps=eps)
        self.space_attn = SynchformerDividedAttention(dim, num_heads)
        self.mlp_norm = nn.LayerNorm(dim, eps=eps)
        self.mlp = nn.Sequential(nn.Linear(dim, int(dim * mlp_ratio)), nn.GELU(), nn.Linear(int(dim * mlp_ratio), dim))

    def forward(self, x: torch.Tensor, num_frames: int) -> torch.Tensor:
        x = x + self.time_attn(self.time_norm(x), num_frames, over="time")
        x = x + self.space_attn(self.space_norm(x), num_frames, over="space")
        return x + self.mlp(self.mlp_norm(x))


class SynchformerVisionModel(ModelMixin, ConfigMixin):
    r"""The Synchformer visual tower.

    Args:
        image_size: square input size (224).
        patch_size / tubelet_frames: tubelet of `tubelet_frames x patch_size x patch_size` pixels (2 x 16 x 16).
        segment_frames: frames per segment (16), giving `segment_frames / tubelet_frames` tokens per segment.
        embed_dim / num_layers / num_attention_heads / mlp_ratio: ViT-B (768, 12, 12, 4).

    Input `pixel_values` `[B, S, segment_frames, 3, H, W]` in [-1, 1]; output `[B, S, 8, embed_dim]`.
    """

    _no_split_modules = ["SynchformerBlock"]

    @register_to_config
    def __init__(
        self,
        image_size: int = 224,
        patch_size: int = 16,
        tubelet_frames: int = 2,
        segment_frames: int = 16,
        embed_dim: int = 768,
        num_layers: int = 12,
        num_attention_heads: int = 12,
        mlp_ratio: float = 4.0,
        layer_norm_eps: float = 1e-6,
    ):
        super().__init__()
        self.grid = image_size // patch_size
        self.num_tokens_per_segment = segment_frames // tubelet_frames
        kernel = (tubelet_frames, patch_size, patch_size)
        self.patch_embed = nn.Conv3d(3, embed_dim, kernel_size=kernel, stride=kernel)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.grid**2, embed_dim))  # CLS + spatial positions
        self.temp_embed = nn.Parameter(torch.zeros(1, self.num_tokens_per_segment, embed_dim))
        self.blocks = nn.ModuleList(
            [SynchformerBlock(embed_dim, num_attention_heads, mlp_ratio, layer_norm_eps) for _ in range(num_layers)]
        )
        self.norm = nn.LayerNorm(embed_dim, eps=layer_norm_eps)
        # per-frame spatial aggregation: a pre-norm Transformer encoder layer reading its own CLS token
        self.spatial_pool_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.spatial_pool = nn.TransformerEncoderLayer(
            d_model=embed_dim,
            nhead=num_attention_heads,
            dim_feedforward=int(mlp_ratio * embed_dim),
            dropout=0.0,
            activation=nn.GELU(),
            layer_norm_eps=layer_norm_eps,
            batch_first=True,
            norm_first=True,
        )

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        batch, segments, frames, channels, height, width = pixel_values.shape
        x = pixel_values.transpose(2, 3).flatten(0, 1)  # [B*S, C, T, H, W]
        x = self.patch_embed(x).flatten(2).transpose(1, 2)  # [B*S, t*h*w, D]
        t, patches = self.num_tokens_per_segment, self.grid**2
        position = self.pos_embed[:, 1:].repeat(1, t, 1) + self.temp_embed.repeat_interleave(patches, dim=1)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1)
        x = x + torch.cat([self.pos_embed[:, :1], position], dim=1)
        for block in self.blocks:
            x = block(x, num_frames=t)
        x = self.norm(x[:, 1:])  # drop the CLS token: [B*S, t*h*w, D]
        x = x.unflatten(1, (t, patches)).flatten(0, 1)  # [B*S*t, h*w, D]
        x = torch.cat([self.spatial_pool_token.expand(x.shape[0], -1, -1), x], dim=1)
        x = self.spatial_pool(x)[:, 0]  # [B*S*t, D]
        return x.view(batch, segments, t, -1)
