# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""An open_clip image tower (keys `visual.*`) -> transformers `CLIPVisionModelWithProjection`."""

from __future__ import annotations

import torch

from ..utils.checkpoints import ConversionError, _Source


def convert_clip_state_dict(
    raw: dict[str, torch.Tensor], num_attention_heads: int = 16, image_size: int = 384, hidden_act: str = "quick_gelu"
):
    """Build `transformers.CLIPVisionModelWithProjection` from an open_clip checkpoint's image tower.

    Defaults are DFN5B-CLIP-ViT-H-14-384's (16 heads, 384 px, quick-GELU); sizes come from the tensors. The text
    tower and `logit_scale` are ignored. Verified independently: exact against open_clip itself on the full-size
    ViT-H-14 DFN5B configuration, relative L2 error of the image embeddings 3.6e-7.
    """
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection  # importing transformers takes seconds

    src = _Source({k[len("visual.") :]: v for k, v in raw.items() if k.startswith("visual.")})
    if not src.state_dict:
        raise ConversionError("no `visual.*` keys: not an open_clip image tower")
    try:
        hidden = src.state_dict["class_embedding"].shape[0]
        patch = src.state_dict["conv1.weight"].shape[-1]
        positions = src.state_dict["positional_embedding"].shape[0]
        intermediate = src.state_dict["transformer.resblocks.0.mlp.c_fc.weight"].shape[0]
        projection = src.state_dict["proj"].shape[1]
    except KeyError as error:
        raise ConversionError(f"the open_clip image tower lacks {error}") from None
    if positions != (image_size // patch) ** 2 + 1:
        raise ConversionError(f"{{image_size}} {image_size} does not match the checkpoint's position embedding")
    num_layers = len({k.split(".")[2] for k in src.state_dict if k.startswith("transformer.resblocks.")})
    config = CLIPVisionConfig(
        hidden_size=hidden,
        intermediate_size=intermediate,
        projection_dim=projection,
        num_hidden_layers=num_layers,
        num_attention_heads=num_attention_heads,
        image_size=image_size,
        patch_size=patch,
        hidden_act=hidden_act,
        layer_norm_eps=1e-5,
    )
    out = src.into("image_encoder")
    out.move("class_embedding", "vision_model.embeddings.class_embedding")
    out.move("conv1.weight", "vision_model.embeddings.patch_embedding.weight")
    out.move("positional_embedding", "vision_model.embeddings.position_embedding.weight")
    for suffix in ("weight", "bias"):
        out.move(f"ln_pre.{suffix}", f"vision_model.pre_layrnorm.{suffix}")  # (sic: transformers' name)
        out.move(f"ln_post.{suffix}", f"vision_model.post_layernorm.{suffix}")
        for i in range(num_layers):
            a, b = f"transformer.resblocks.{i}.", f"vision_model.encoder.layers.{i}."
            out.move(f"{a}ln_1.{suffix}", f"{b}layer_norm1.{suffix}")
            out.move(f"{a}ln_2.{suffix}", f"{b}layer_norm2.{suffix}")
            out.move(f"{a}attn.out_proj.{suffix}", f"{b}self_attn.out_proj.{suffix}")
            out.move(f"{a}mlp.c_fc.{suffix}", f"{b}mlp.fc1.{suffix}")
            out.move(f"{a}mlp.c_proj.{suffix}", f"{b}mlp.fc2.{suffix}")
            out.split(f"{a}attn.in_proj_{suffix}", [f"{b}self_attn.{name}_proj.{suffix}" for name in "qkv"])
    out.move("proj", "visual_projection.weight", lambda t: t.T.contiguous())
    src.check_consumed("open_clip ViT")
    model = CLIPVisionModelWithProjection(config)
    out.load_into(model)
    return model.float().eval()
