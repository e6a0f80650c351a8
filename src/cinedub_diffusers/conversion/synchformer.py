# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""MMAudio's `synchformer_state_dict.pth` (keys under `vfeat_extractor.`) -> `SynchformerVisionModel`."""

from __future__ import annotations

import torch

from ..utils.checkpoints import ConversionError, _Source


def convert_synchformer_state_dict(raw: dict[str, torch.Tensor], num_attention_heads: int = 12):
    """Build a `SynchformerVisionModel` from the Synchformer checkpoint (its audio tower and heads are ignored).

    Sizes come from the tensors; the head count cannot, so it is an argument (12 for the released ViT-B/16).
    """
    from ..models.synchformer import SynchformerVisionModel  # importing diffusers takes seconds

    prefix = "vfeat_extractor."
    src = _Source({k[len(prefix) :]: v for k, v in raw.items() if k.startswith(prefix)})
    if not src.state_dict:
        raise ConversionError("no `vfeat_extractor.*` keys: not a Synchformer state dict")
    try:
        embed_dim = src.state_dict["cls_token"].shape[-1]
        patch = src.state_dict["patch_embed_3d.proj.weight"].shape
        grid = round((src.state_dict["pos_embed"].shape[1] - 1) ** 0.5)
        tokens = src.state_dict["temp_embed"].shape[1]
        mlp_hidden = src.state_dict["blocks.0.mlp.fc1.weight"].shape[0]
    except KeyError as error:
        raise ConversionError(f"the Synchformer state dict lacks {error}") from None
    num_layers = len({k.split(".")[1] for k in src.state_dict if k.startswith("blocks.")})
    config = dict(
        image_size=grid * patch[-1],
        patch_size=patch[-1],
        tubelet_frames=patch[2],
        segment_frames=tokens * patch[2],
        embed_dim=embed_dim,
        num_layers=num_layers,
        num_attention_heads=num_attention_heads,
        mlp_ratio=mlp_hidden / embed_dim,
    )
    out = src.into("video_encoder")
    for name in ("cls_token", "pos_embed", "temp_embed"):
        out.move(name, name)
    for suffix in ("weight", "bias"):
        out.move(f"patch_embed_3d.proj.{suffix}", f"patch_embed.{suffix}")
        src.take(f"patch_embed.proj.{suffix}")  # the 2D embedding is unused by the video model (it only sized it)
        out.move(f"norm.{suffix}", f"norm.{suffix}")
        for i in range(num_layers):
            block = f"blocks.{i}."
            for released, ours in (("norm3", "time_norm"), ("norm1", "space_norm"), ("norm2", "mlp_norm")):
                out.move(f"{block}{released}.{suffix}", f"{block}{ours}.{suffix}")
            for released, ours in (("timeattn", "time_attn"), ("attn", "space_attn")):
                out.move(f"{block}{released}.qkv.{suffix}", f"{block}{ours}.qkv.{suffix}")
                out.move(f"{block}{released}.proj.{suffix}", f"{block}{ours}.proj.{suffix}")
            out.move(f"{block}mlp.fc1.{suffix}", f"{block}mlp.0.{suffix}")
            out.move(f"{block}mlp.fc2.{suffix}", f"{block}mlp.2.{suffix}")
        for name in ("linear1", "linear2", "norm1", "norm2", "self_attn.out_proj"):
            out.move(f"spatial_attn_agg.{name}.{suffix}", f"spatial_pool.{name}.{suffix}")
    out.move("spatial_attn_agg.cls_token", "spatial_pool_token")
    out.move("spatial_attn_agg.self_attn.in_proj_weight", "spatial_pool.self_attn.in_proj_weight")
    out.move("spatial_attn_agg.self_attn.in_proj_bias", "spatial_pool.self_attn.in_proj_bias")
    src.check_consumed("Synchformer")
    with torch.device("meta"):
        model = SynchformerVisionModel(**config)
    out.load_into(model)
    return model.float().eval()
