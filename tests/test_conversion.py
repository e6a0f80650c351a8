"""Converter: fixture checkpoint -> diffusers folder -> from_pretrained; EMA choice; tampered inputs fail cleanly."""

import json
import shutil

import pytest
import torch
import yaml
from diffusers import AutoencoderOobleck, CosineDPMSolverMultistepScheduler
from safetensors.torch import save_file

from _helpers import (
    FIXTURES,
    HEADS,
    IMAGE,
    TINY_AUDIO_TEXT_ENCODER,
    TINY_MODEL_CONFIG,
    TINY_TEXT_ENCODER,
    convert_tiny,
    tiny_open_clip_state_dict,
)
from cinedub_diffusers import (
    CineDubAutoencoderOobleck,
    CineDubPipeline,
    CineDubTransformer1DModel,
    SynchformerVisionModel,
)
from cinedub_diffusers.commands.convert import main
from cinedub_diffusers.conversion import (
    ConversionError,
    clip_main,
    convert_state_dict,
    load_checkpoint,
    synchformer_main,
)
from cinedub_diffusers.testing import golden_conditions


@pytest.fixture(scope="module")
def converted_folder(tmp_path_factory):
    return convert_tiny(tmp_path_factory.mktemp("convert") / "cinedub-tiny")


def _leftovers(parent):
    return sorted(p.name for p in parent.iterdir())


def test_folder_round_trip_gives_the_same_outputs(converted_folder, converted, golden):
    transformer_mem, vae_mem = converted
    transformer = CineDubTransformer1DModel.from_pretrained(converted_folder / "transformer")
    # the tiny fixture's encoder ends wider than its hidden size, so it needs the widened Oobleck subclass
    vae = CineDubAutoencoderOobleck.from_pretrained(converted_folder / "vae")
    assert isinstance(vae, AutoencoderOobleck)
    assert not transformer.training
    conditions = golden_conditions(golden, "B")
    with torch.no_grad():
        for t in ("ditB.t0", "ditB.t1"):
            assert torch.equal(
                transformer(golden["dit.x"], golden[t], conditions).sample,
                transformer_mem(golden["dit.x"], golden[t], conditions).sample,
            )
        assert torch.equal(vae.decode(golden["vae.z_in"]).sample, vae_mem.decode(golden["vae.z_in"]).sample)


def test_folder_holds_components_scheduler_and_encoders(converted_folder):
    from transformers import AutoTokenizer, T5EncoderModel, T5GemmaEncoderModel

    index = json.loads((converted_folder / "model_index.json").read_text())
    assert index["_class_name"] == "CineDubPipeline"
    # written by CineDubPipeline.save_pretrained: our classes by their module, absent optional components as null
    assert index["transformer"] == [
        "cinedub_diffusers.models.transformers.transformer_cinedub",
        "CineDubTransformer1DModel",
    ]
    assert index["vae"] == ["cinedub_diffusers.models.autoencoders.autoencoder_cinedub", "CineDubAutoencoderOobleck"]
    assert index["image_encoder"] == index["video_encoder"] == [None, None]
    assert {"vae", "scheduler", "text_encoder", "tokenizer", "audio_text_encoder", "audio_tokenizer"} <= set(index)
    scheduler = CosineDPMSolverMultistepScheduler.from_pretrained(converted_folder / "scheduler")
    assert (scheduler.config.sigma_min, scheduler.config.sigma_max) == (0.03, 1000.0)
    assert scheduler.config.prediction_type == "v_prediction" and scheduler.config.solver_order == 2
    assert list((converted_folder / "transformer").glob("*.safetensors"))
    encoder = T5GemmaEncoderModel.from_pretrained(converted_folder / "text_encoder", is_encoder_decoder=False)
    assert encoder.config.encoder.hidden_size == 40
    assert T5EncoderModel.from_pretrained(converted_folder / "audio_text_encoder").config.d_model == 24
    tokenizer = AutoTokenizer.from_pretrained(converted_folder / "tokenizer")
    assert tokenizer("<S>Hi<E>").input_ids


def test_model_card_has_hub_metadata(converted_folder):
    text = (converted_folder / "README.md").read_text()
    _, front_matter, body = text.split("---", 2)
    metadata = yaml.safe_load(front_matter)
    assert metadata["library_name"] == "diffusers"
    assert metadata["base_model"] == "Dalision/cinedub"
    assert "cinedub" in metadata["tags"] and metadata["license"] == "other"
    assert "official_tiny.ckpt" in body and "non-EMA" in body
    assert "Gemma Terms of Use" in body and "Apache-2.0" in body


def test_use_ema_picks_the_ema_tower(tmp_path, raw_checkpoint, model_config, converted):
    transformer, vae = converted
    ema_transformer, ema_vae = convert_state_dict(
        raw_checkpoint, model_config, use_ema=True, audio_prompt_embed_dim=24, transcript_embed_dim=40
    )
    expected = raw_checkpoint["diffusion_ema.ema_model.model.transformer.layers.0.self_attn.to_out.weight"]
    assert torch.equal(ema_transformer.transformer_blocks[0].self_attn.to_out[0].weight, expected)
    assert not torch.equal(ema_transformer.proj_in.weight, transformer.proj_in.weight)
    # the EMA tower is the DiT only: conditioner parameters and the VAE are shared
    assert torch.equal(
        ema_transformer.condition_embedder.audio_meta_token, transformer.condition_embedder.audio_meta_token
    )
    assert all(torch.equal(a, b) for a, b in zip(ema_vae.state_dict().values(), vae.state_dict().values()))


def test_safetensors_state_dict_converts_like_the_ckpt(tmp_path, converted, model_config):
    transformer, _ = converted
    from_safetensors, _ = convert_state_dict(
        load_checkpoint(FIXTURES / "official_tiny.safetensors"),
        model_config,
        audio_prompt_embed_dim=24,
        transcript_embed_dim=40,
    )
    for (name, a), b in zip(from_safetensors.state_dict().items(), transformer.state_dict().values()):
        assert torch.equal(a, b), name


def test_compiled_orig_mod_keys_are_stripped(raw_checkpoint, model_config, converted):
    compiled = {
        k.replace("diffusion.model.model.", "diffusion.model._orig_mod.model."): v for k, v in raw_checkpoint.items()
    }
    transformer, _ = convert_state_dict(compiled, model_config, audio_prompt_embed_dim=24, transcript_embed_dim=40)
    assert torch.equal(transformer.proj_out.weight, converted[0].proj_out.weight)


def _tampered(tmp_path, raw_checkpoint, edit) -> str:
    state = {k: v for k, v in raw_checkpoint.items() if isinstance(v, torch.Tensor)}
    edit(state)
    path = tmp_path / "tampered.safetensors"
    save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    return str(path)


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda s: s.pop("diffusion.model.model.to_cond_embed.2.weight"),
            r"missing keys \(1\): \['model.model.to_cond_embed.2.weight'\]",
        ),
        (
            lambda s: s.__setitem__("diffusion.model.model.extra.weight", torch.zeros(3)),
            r"unexpected keys \(1\): \['model.model.extra.weight'\]",
        ),
        (
            lambda s: s.__setitem__("diffusion.model.model.to_global_embed.0.weight", torch.zeros(128, 65)),
            r"model.model.to_global_embed.0.weight has shape \[128, 65\].*expects \[128, 64\]",
        ),
    ],
    ids=["missing-key", "extra-key", "wrong-shape"],
)
def test_tampered_checkpoint_fails_and_writes_nothing(tmp_path, raw_checkpoint, edit, message, capsys):
    checkpoint = _tampered(tmp_path, raw_checkpoint, edit)
    out_parent = tmp_path / "out"
    out_parent.mkdir()
    code = main(
        [
            "--checkpoint",
            checkpoint,
            "--model-config",
            str(TINY_MODEL_CONFIG),
            "--output",
            str(out_parent / "model"),
            "--text-encoder",
            TINY_TEXT_ENCODER,
            "--audio-text-encoder",
            TINY_AUDIO_TEXT_ENCODER,
        ]
    )
    assert code == 1
    assert pytest.importorskip("re").search(message, capsys.readouterr().out)
    assert _leftovers(out_parent) == []


def test_wrong_model_config_names_the_first_mismatching_key(tmp_path):
    config = json.loads((FIXTURES / "model_config.json").read_text())
    config["model"]["diffusion"]["config"]["embed_dim"] = 64
    config_path = tmp_path / "model_config.json"
    config_path.write_text(json.dumps(config))
    with pytest.raises(
        ConversionError, match=r"model.model.to_timestep_embed.0.weight has shape \[128, 256\].*expects \[64, 256\]"
    ):
        convert_tiny(tmp_path / "model", model_config=config_path)
    assert not (tmp_path / "model").exists()


def test_code_running_pickle_is_refused_without_running(tmp_path, raw_checkpoint, capsys):
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (exec, (f"open({str(marker)!r}, 'w').close()",))

    checkpoint = tmp_path / "evil.ckpt"
    torch.save({"state_dict": dict(raw_checkpoint), "callbacks": Payload()}, checkpoint)
    code = main(
        ["--checkpoint", str(checkpoint), "--model-config", str(TINY_MODEL_CONFIG), "--output", str(tmp_path / "m")]
    )
    assert code == 1
    assert "would run code" in capsys.readouterr().out
    assert not marker.exists() and not (tmp_path / "m").exists()


def test_non_empty_output_is_refused_unless_overwrite(tmp_path, converted_folder):
    target = tmp_path / "existing"
    target.mkdir()
    (target / "keep.txt").write_text("mine")
    with pytest.raises(ConversionError, match="output: .* is not empty; pass overwrite to replace it"):
        convert_tiny(target)
    assert (target / "keep.txt").read_text() == "mine"
    convert_tiny(target, overwrite=True)
    assert not (target / "keep.txt").exists() and (target / "model_index.json").is_file()
    assert _leftovers(tmp_path) == ["existing"]  # no temporary or backup folder left behind


def test_bfloat16_transformer_weights(tmp_path):
    folder = convert_tiny(tmp_path / "bf16", dtype="bfloat16")
    transformer = CineDubTransformer1DModel.from_pretrained(folder / "transformer", torch_dtype=torch.bfloat16)
    assert transformer.proj_in.weight.dtype == torch.bfloat16
    shutil.rmtree(folder)


def test_complete_folder_with_all_seven_components(tmp_path):
    """Transformer, VAE, scheduler, both text encoders (+ tokenizers), CLIP and Synchformer: one loadable folder."""
    torch.save(tiny_open_clip_state_dict(), tmp_path / "open_clip_pytorch_model.bin")
    assert (
        clip_main(
            [
                "--checkpoint",
                str(tmp_path / "open_clip_pytorch_model.bin"),
                "--output",
                str(tmp_path / "clip"),
                "--num-heads",
                str(HEADS),
                "--image-size",
                str(IMAGE),
            ]
        )
        == 0
    )
    assert (
        synchformer_main(
            [
                "--checkpoint",
                str(FIXTURES / "synchformer_tiny_state_dict.pth"),
                "--output",
                str(tmp_path / "synch"),
                "--num-heads",
                "2",
            ]
        )
        == 0
    )
    folder = convert_tiny(
        tmp_path / "full", image_encoder=str(tmp_path / "clip"), video_encoder=str(tmp_path / "synch")
    )
    index = json.loads((folder / "model_index.json").read_text())
    assert index["image_encoder"] == ["transformers", "CLIPVisionModelWithProjection"]
    assert index["video_encoder"] == ["cinedub_diffusers.models.synchformer", "SynchformerVisionModel"]
    pipe = CineDubPipeline.from_pretrained(folder)
    components = (
        "vae",
        "transformer",
        "scheduler",
        "text_encoder",
        "tokenizer",
        "audio_text_encoder",
        "audio_tokenizer",
        "image_encoder",
        "video_encoder",
    )
    assert all(getattr(pipe, name) is not None for name in components)
    assert isinstance(pipe.video_encoder, SynchformerVisionModel)
    assert "video_encoder" in (folder / "README.md").read_text()
