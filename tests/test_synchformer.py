"""SynchformerVisionModel reproduces the official tiny Synchformer; the full-size key table converts."""

import json

import torch
from safetensors.torch import load_file

from _helpers import FIXTURES, assert_parity
from cinedub_diffusers.conversion import convert_synchformer_state_dict


def test_tiny_synchformer_matches_the_official_features():
    raw = torch.load(FIXTURES / "synchformer_tiny_state_dict.pth", weights_only=True)
    model = convert_synchformer_state_dict(raw, num_attention_heads=2)
    io = load_file(str(FIXTURES / "synchformer_io.safetensors"))
    with torch.no_grad():
        features = model(io["synch.video_in"])
    assert features.shape == (1, 2, 8, 48)
    assert_parity("synch.features_slowpath", features, io["synch.features_slowpath"])
    assert_parity("synch.features", features, io["synch.features"])


def test_full_size_synchformer_keys_convert_on_the_meta_device():
    keys = json.loads((FIXTURES / "synchformer_full_keys.json").read_text())
    raw = {name: torch.empty(*shape, device="meta") for name, shape in keys.items()}
    model = convert_synchformer_state_dict(raw)
    assert (model.config.embed_dim, model.config.num_layers, model.config.image_size) == (768, 12, 224)
    assert model.config.segment_frames == 16 and model.num_tokens_per_segment == 8
    print(f"\nSynchformerVisionModel parameters: {sum(p.numel() for p in model.parameters()):,}")


def test_convert_synchformer_cli_round_trip(tmp_path):
    from cinedub_diffusers.conversion import synchformer_main
    from cinedub_diffusers.models.synchformer import SynchformerVisionModel

    args = [
        "--checkpoint",
        str(FIXTURES / "synchformer_tiny_state_dict.pth"),
        "--output",
        str(tmp_path / "v"),
        "--num-heads",
        "2",
    ]
    assert synchformer_main(args) == 0
    model = SynchformerVisionModel.from_pretrained(tmp_path / "v")
    io = load_file(str(FIXTURES / "synchformer_io.safetensors"))
    with torch.no_grad():
        assert_parity("synch.features (reloaded)", model(io["synch.video_in"]), io["synch.features_slowpath"])
    assert synchformer_main(args) == 1  # refuses to overwrite
