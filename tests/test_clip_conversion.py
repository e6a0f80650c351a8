"""open_clip image tower -> transformers CLIPVisionModelWithProjection, checked against the open_clip maths."""

import torch
import torch.nn.functional as F

from _helpers import EMBED, HEADS, IMAGE, LAYERS, PATCH, WIDTH, tiny_open_clip_state_dict
from cinedub_diffusers.conversion import clip_main, convert_clip_state_dict


def open_clip_encode_image(sd: dict[str, torch.Tensor], pixels: torch.Tensor) -> torch.Tensor:
    """open_clip's VisionTransformer forward (CLS pooling, quick-GELU), written from its formulas."""
    v = {k[len("visual.") :]: t for k, t in sd.items() if k.startswith("visual.")}
    x = F.conv2d(pixels, v["conv1.weight"], stride=PATCH).flatten(2).transpose(1, 2)
    x = torch.cat([v["class_embedding"].expand(x.shape[0], 1, -1), x], dim=1) + v["positional_embedding"]
    x = F.layer_norm(x, (WIDTH,), v["ln_pre.weight"], v["ln_pre.bias"])
    for i in range(LAYERS):
        p = f"transformer.resblocks.{i}."
        h = F.layer_norm(x, (WIDTH,), v[p + "ln_1.weight"], v[p + "ln_1.bias"]).transpose(0, 1)
        attn, _ = F.multi_head_attention_forward(
            h,
            h,
            h,
            WIDTH,
            HEADS,
            v[p + "attn.in_proj_weight"],
            v[p + "attn.in_proj_bias"],
            None,
            None,
            False,
            0.0,
            v[p + "attn.out_proj.weight"],
            v[p + "attn.out_proj.bias"],
            need_weights=False,
        )
        x = x + attn.transpose(0, 1)
        h = F.linear(
            F.layer_norm(x, (WIDTH,), v[p + "ln_2.weight"], v[p + "ln_2.bias"]),
            v[p + "mlp.c_fc.weight"],
            v[p + "mlp.c_fc.bias"],
        )
        x = x + F.linear(h * torch.sigmoid(1.702 * h), v[p + "mlp.c_proj.weight"], v[p + "mlp.c_proj.bias"])
    pooled = F.layer_norm(x[:, 0], (WIDTH,), v["ln_post.weight"], v["ln_post.bias"])
    return pooled @ v["proj"]


def test_converted_clip_matches_open_clip_maths():
    sd = tiny_open_clip_state_dict()
    model = convert_clip_state_dict(sd, num_attention_heads=HEADS, image_size=IMAGE)
    pixels = torch.randn(2, 3, IMAGE, IMAGE, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        ours = model(pixel_values=pixels).image_embeds
        expected = open_clip_encode_image(sd, pixels)
    assert model.config.hidden_act == "quick_gelu"
    torch.testing.assert_close(ours, expected, rtol=1e-5, atol=1e-5)
    # L2-normalised, as the released `encode_image(normalize=True)` gives
    torch.testing.assert_close(F.normalize(ours, dim=-1), F.normalize(expected, dim=-1), rtol=1e-5, atol=1e-6)


def test_clip_cli_writes_a_transformers_folder(tmp_path):
    from transformers import CLIPVisionModelWithProjection

    torch.save(tiny_open_clip_state_dict(), tmp_path / "open_clip_pytorch_model.bin")
    args = [
        "--checkpoint",
        str(tmp_path / "open_clip_pytorch_model.bin"),
        "--output",
        str(tmp_path / "clip"),
        "--num-heads",
        str(HEADS),
        "--image-size",
        str(IMAGE),
    ]
    assert clip_main(args) == 0
    model = CLIPVisionModelWithProjection.from_pretrained(tmp_path / "clip")
    assert model.config.projection_dim == EMBED and model.config.num_hidden_layers == LAYERS


def test_clip_missing_tensor_is_reported(tmp_path, capsys):
    sd = tiny_open_clip_state_dict()
    del sd["visual.transformer.resblocks.1.mlp.c_fc.bias"]
    torch.save(sd, tmp_path / "broken.bin")
    args = [
        "--checkpoint",
        str(tmp_path / "broken.bin"),
        "--output",
        str(tmp_path / "clip"),
        "--num-heads",
        "4",
        "--image-size",
        str(IMAGE),
    ]
    assert clip_main(args) == 1
    assert "transformer.resblocks.1.mlp.c_fc.bias" in capsys.readouterr().out
    assert not (tmp_path / "clip").exists()
