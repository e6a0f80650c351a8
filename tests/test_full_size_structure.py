"""The released configuration, on the meta device, takes exactly the keys and shapes of OFFICIAL_REFERENCE.md section 3.

The real checkpoint is not available here; the key tables of `cinedub_diffusers.testing` are transcribed from the
reference (not generated from our model), so a converter that loads them is a converter that will load the released
`step=300000.ckpt`. `RELEASED_CONFIG` there is the released configuration reconstructed from the same reference.
"""

import torch
from diffusers import AutoencoderOobleck

from cinedub_diffusers import CineDubTransformer1DModel
from cinedub_diffusers.conversion import convert_state_dict, diffusers_configs
from cinedub_diffusers.testing import (
    RELEASED_CONFIG,
    released_conditioner_table,
    released_dit_table,
    released_vae_table,
)


def _meta(*shape):
    return torch.empty(*shape, device="meta")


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
