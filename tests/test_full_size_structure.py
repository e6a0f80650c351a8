"""The released configuration, on the meta device, takes exactly the keys and shapes of OFFICIAL_REFERENCE.md section 3.

The real checkpoint is not available here; the tables below are transcribed from the reference (not generated from
our model), so a converter that loads them is a converter that will load the released `step=300000.ckpt`.
`tests/data/released_model_config.json` is the released configuration reconstructed from the same reference.
"""

import json
from pathlib import Path

import torch
from diffusers import AutoencoderOobleck

from cinedub_diffusers import CineDubTransformer1DModel
from cinedub_diffusers.conversion import convert_state_dict, diffusers_configs

RELEASED_CONFIG = json.loads((Path(__file__).parent / "data" / "released_model_config.json").read_text())
D, COND, FF = 1536, 1024, 6144


def _meta(*shape):
    return torch.empty(*shape, device="meta")


def released_dit_table() -> dict[str, tuple]:
    """Section 3, "DiT, prefix model.model." (raw keys carry `diffusion.`)."""
    table = {
        "timestep_features.weight": (128, 1),
        "to_timestep_embed.0.weight": (D, 256),
        "to_timestep_embed.0.bias": (D,),
        "to_timestep_embed.2.weight": (D, D),
        "to_timestep_embed.2.bias": (D,),
        "to_cond_embed.0.weight": (D, 1024),
        "to_cond_embed.2.weight": (D, D),
        "to_add_cond_embed.0.weight": (D, 1024),
        "to_add_cond_embed.2.weight": (D, D),
        "to_global_embed.0.weight": (D, 2048),
        "to_global_embed.2.weight": (D, D),
        "to_additional_embed.0.weight": (D, 1024),
        "to_additional_embed.2.weight": (D, D),
        "to_prepend_embed.0.weight": (D, 64),
        "to_prepend_embed.2.weight": (D, D),
        "preprocess_conv.weight": (64, 64, 1),
        "postprocess_conv.weight": (64, 64, 1),
        "transformer.project_in.weight": (D, 64),
        "transformer.project_out.weight": (64, D),
        "transformer.rotary_pos_emb.inv_freq": (16,),
        "transformer.global_cond_embedder.0.weight": (D, D),
        "transformer.global_cond_embedder.0.bias": (D,),
        "transformer.global_cond_embedder.2.weight": (9216, D),
        "transformer.global_cond_embedder.2.bias": (9216,),
    }
    for i in range(24):
        layer = f"transformer.layers.{i}."
        table[layer + "to_scale_shift_gate"] = (9216,)
        for norm in ("pre_norm", "cross_attend_norm", "add_cross_attend_norm", "ff_norm"):
            table[f"{layer}{norm}.gamma"] = (D,)
            table[f"{layer}{norm}.beta"] = (D,)
        table[layer + "self_attn.to_qkv.weight"] = (4608, D)
        table[layer + "self_attn.to_out.weight"] = (D, D)
        for attn in ("cross_attn", "add_cross_attn"):
            table[f"{layer}{attn}.to_q.weight"] = (D, D)
            table[f"{layer}{attn}.to_kv.weight"] = (3072, D)
            table[f"{layer}{attn}.to_out.weight"] = (D, D)
        table[layer + "ff.ff.0.proj.weight"], table[layer + "ff.ff.0.proj.bias"] = (12288, D), (12288,)
        table[layer + "ff.ff.2.weight"], table[layer + "ff.ff.2.bias"] = (D, FF), (D,)
    return {"diffusion.model.model." + k: v for k, v in table.items()}


def released_conditioner_table() -> dict[str, tuple]:
    """Section 3, "Conditioners, prefix conditioner.conditioners."."""
    table = {
        "text_prompt.clean_speech_embedding": (1, 1, COND),
        "text_prompt.proj_out.weight": (COND, 768),
        "text_prompt.proj_out.bias": (COND,),
        "trans_cap.non_speech_embedding": (1, 1, COND),
        "trans_cap.proj_out.weight": (COND, 1152),
        "trans_cap.proj_out.bias": (COND,),
        "clip_feature.mask_token": (1, COND),
        "clip_feature.abs_pos_emb.emb.weight": (80, COND),
        "sync_feature.mask_token": (1, 768),
        "sync_feature.proj_out.weight": (COND, 768),
        "sync_feature.proj_out.bias": (COND,),
    }
    for which in ("start", "total"):
        table[f"seconds_{which}.embedder.embedding.0.weights"] = (128,)
        table[f"seconds_{which}.embedder.embedding.1.weight"] = (COND, 257)
        table[f"seconds_{which}.embedder.embedding.1.bias"] = (COND,)
    return {"diffusion.conditioner.conditioners." + k: v for k, v in table.items()}


def released_vae_table() -> dict[str, tuple]:
    """Section 3, "VAE, prefix pretransform.model." (parametrized weight norm, Snake [C])."""
    table: dict[str, tuple] = {}

    def conv(name, out_ch, in_ch, k, bias=True, transposed=False):
        table[f"{name}.parametrizations.weight.original0"] = ((in_ch if transposed else out_ch), 1, 1)
        table[f"{name}.parametrizations.weight.original1"] = (in_ch, out_ch, k) if transposed else (out_ch, in_ch, k)
        if bias:
            table[f"{name}.bias"] = (out_ch,)

    def snake(name, ch):
        table[f"{name}.alpha"] = table[f"{name}.beta"] = (ch,)

    def res_unit(name, ch):
        snake(f"{name}.layers.0", ch)
        conv(f"{name}.layers.1", ch, ch, 7)
        snake(f"{name}.layers.2", ch)
        conv(f"{name}.layers.3", ch, ch, 1)

    conv("encoder.layers.0", 128, 1, 7)
    for i, (cin, cout, s) in enumerate([(128, 128, 2), (128, 256, 2), (256, 512, 4), (512, 1024, 4), (1024, 2048, 10)]):
        block = f"encoder.layers.{i + 1}"
        for j in range(3):
            res_unit(f"{block}.layers.{j}", cin)
        snake(f"{block}.layers.3", cin)
        conv(f"{block}.layers.4", cout, cin, 2 * s)
    snake("encoder.layers.6", 2048)
    conv("encoder.layers.7", 128, 2048, 3)
    conv("decoder.layers.0", 2048, 64, 7)
    for i, (cin, cout, s) in enumerate([(2048, 1024, 10), (1024, 512, 4), (512, 256, 4), (256, 128, 2), (128, 128, 2)]):
        block = f"decoder.layers.{i + 1}"
        snake(f"{block}.layers.0", cin)
        conv(f"{block}.layers.1", cout, cin, 2 * s, transposed=True)
        for j in range(3):
            res_unit(f"{block}.layers.{j + 2}", cout)
    snake("decoder.layers.6", 128)
    conv("decoder.layers.7", 1, 128, 7, bias=False)
    return {"diffusion.pretransform.model." + k: v for k, v in table.items()}


def test_released_config_defaults_are_the_model_defaults():
    transformer_config, vae_config = diffusers_configs(RELEASED_CONFIG)
    with torch.device("meta"):
        model = CineDubTransformer1DModel()
    for key, value in transformer_config.items():
        assert model.config[key] == value, key
    assert "encoder_output_channels" not in vae_config  # the released VAE is a plain AutoencoderOobleck
    assert vae_config["downsampling_ratios"] == [2, 2, 4, 4, 10] and vae_config["decoder_input_channels"] == 64


def test_converter_loads_the_released_key_table_exactly():
    raw = {
        k: _meta(*shape)
        for table in (released_dit_table(), released_conditioner_table(), released_vae_table())
        for k, shape in table.items()
    }
    transformer, vae = convert_state_dict(raw, RELEASED_CONFIG)
    assert type(vae) is AutoencoderOobleck
    assert vae.hop_length == 640 and vae.config.audio_channels == 1 and vae.config.sampling_rate == 16000

    dit_parameters = sum(
        torch.Size(shape).numel() for k, shape in released_dit_table().items() if not k.endswith((".beta", "inv_freq"))
    )
    ours = sum(p.numel() for p in transformer.parameters())
    conditioner = sum(p.numel() for p in transformer.condition_embedder.parameters())
    print(
        f"\nreleased DiT parameters: {dit_parameters:,}; CineDubTransformer1DModel: {ours:,} "
        f"(DiT {ours - conditioner:,} + condition embedder {conditioner:,}); "
        f"VAE: {sum(p.numel() for p in vae.parameters()):,}"
    )
    assert ours - conditioner == dit_parameters
    assert abs(dit_parameters / 1e9 - 1.399) < 0.001  # "about 1.399 B parameters"
