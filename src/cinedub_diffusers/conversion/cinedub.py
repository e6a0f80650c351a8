# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""The released CineDub stable-audio-tools checkpoint -> `CineDubTransformer1DModel` + VAE -> a pipeline folder.

Key names are the released checkpoint's (`tests/fixtures/official_tiny` holds one, made by the authors' code).
diffusers, transformers and the models are imported in the functions that use them: importing them takes seconds,
and `convert` checks every argument first.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from .._files import check_output_folder, is_hub_repo_id, staged_folder
from ..utils.checkpoints import MAX_SHARD_SIZE, ConversionError, _Source, _Target, load_checkpoint
from .clip import convert_clip_state_dict
from .synchformer import convert_synchformer_state_dict

# Encoder widths the released config names but does not state (the official code keeps the same table).
KNOWN_ENCODER_WIDTHS = {"google/flan-t5-base": 768, "google/t5gemma-ml-ml-ul2": 1152}
DTYPES = ("float32", "bfloat16")
# Each text condition: its conditioner in the model config, the key naming its encoder there, the argument that
# gives that encoder, and what the condition is.
_TEXT_CONDITIONS = {
    "audio_prompt": ("text_prompt", "t5_model_name", "audio_text_encoder", "sound-prompt"),
    "transcript": ("trans_cap", "model_name", "text_encoder", "transcript"),
}


def unwrap_state_dict(raw: dict[str, torch.Tensor], use_ema: bool = False) -> dict[str, torch.Tensor]:
    """Apply the released loader's unwrap rules: strip `._orig_mod.`, pick the training or the EMA DiT tower.

    Returns keys `model.model.*` (DiT), `conditioner.conditioners.*` and `pretransform.model.*`.
    """
    state_dict = {}
    ema_prefix, train_prefix = "diffusion_ema.ema_model.", "diffusion.model."
    has_ema = any(k.replace("._orig_mod.", ".").startswith(ema_prefix) for k in raw)
    if use_ema and not has_ema:
        raise ConversionError("the checkpoint has no EMA tower (no `diffusion_ema.ema_model.*` keys)", "use_ema")
    for key, value in raw.items():
        key = key.replace("._orig_mod.", ".").replace("_orig_mod.", "")
        if key in ("diffusion_ema.initted", "diffusion_ema.step"):
            continue  # EMA bookkeeping, not weights
        if key.startswith(ema_prefix):
            if use_ema:
                state_dict["model." + key[len(ema_prefix) :]] = value
            continue
        if key.startswith(train_prefix) and use_ema:
            continue
        state_dict[key[len("diffusion.") :] if key.startswith("diffusion.") else key] = value
    return state_dict


def _convert_transformer(src: _Source, num_layers: int, rotary_dim: int) -> _Target:
    out = src.into("transformer")
    d, c = "model.model.", "conditioner.conditioners."
    out.move(d + "timestep_features.weight", "time_proj_weight")
    for released, ours in [
        ("to_timestep_embed", "time_embedding"),
        ("to_cond_embed", "audio_context_proj"),
        ("to_add_cond_embed", "transcript_context_proj"),
        ("to_global_embed", "global_proj"),
        ("to_additional_embed", "sync_proj"),
        ("to_prepend_embed", "reference_proj"),
        ("transformer.global_cond_embedder", "adaln_proj"),
    ]:
        for i in (0, 2):
            out.move(f"{d}{released}.{i}.weight", f"{ours}.{i}.weight")
            if ours in ("time_embedding", "adaln_proj"):
                out.move(f"{d}{released}.{i}.bias", f"{ours}.{i}.bias")
    out.move(d + "preprocess_conv.weight", "pre_conv.weight")
    out.move(d + "postprocess_conv.weight", "post_conv.weight")
    out.move(d + "transformer.project_in.weight", "proj_in.weight")
    out.move(d + "transformer.project_out.weight", "proj_out.weight")
    src.check_equal(
        d + "transformer.rotary_pos_emb.inv_freq",
        1.0 / (10000 ** (torch.arange(0, rotary_dim, 2).float() / rotary_dim)),
    )

    for layer in range(num_layers):
        a, b = f"{d}transformer.layers.{layer}.", f"transformer_blocks.{layer}."
        out.move(a + "to_scale_shift_gate", b + "scale_shift_table")
        for released, ours in [
            ("pre_norm", "self_attn_norm"),
            ("cross_attend_norm", "audio_cross_attn_norm"),
            ("add_cross_attend_norm", "transcript_cross_attn_norm"),
            ("ff_norm", "ff_norm"),
        ]:
            out.move(f"{a}{released}.gamma", f"{b}{ours}.weight")
            src.check_zero(f"{a}{released}.beta")
        # fused to_qkv / to_kv -> separate to_q, to_k, to_v (rows [q | k | v])
        out.split(a + "self_attn.to_qkv.weight", [b + f"self_attn.to_{n}.weight" for n in "qkv"])
        out.move(a + "self_attn.to_out.weight", b + "self_attn.to_out.0.weight")
        for released, ours in [("cross_attn", "audio_cross_attn"), ("add_cross_attn", "transcript_cross_attn")]:
            out.move(f"{a}{released}.to_q.weight", f"{b}{ours}.to_q.weight")
            out.split(f"{a}{released}.to_kv.weight", [f"{b}{ours}.to_{n}.weight" for n in "kv"])
            out.move(f"{a}{released}.to_out.weight", f"{b}{ours}.to_out.0.weight")
        for suffix in ("weight", "bias"):
            out.move(f"{a}ff.ff.0.proj.{suffix}", f"{b}ff.net.0.proj.{suffix}")
            out.move(f"{a}ff.ff.2.{suffix}", f"{b}ff.net.2.{suffix}")

    e = "condition_embedder."
    out.move(c + "text_prompt.clean_speech_embedding", e + "audio_meta_token")
    out.move(c + "trans_cap.non_speech_embedding", e + "transcript_meta_token")
    for suffix in ("weight", "bias"):
        out.move(f"{c}text_prompt.proj_out.{suffix}", f"{e}audio_prompt_proj.{suffix}")
        out.move(f"{c}trans_cap.proj_out.{suffix}", f"{e}transcript_proj.{suffix}")
        out.move(f"{c}sync_feature.proj_out.{suffix}", f"{e}sync_proj.{suffix}")
    for which in ("start", "total"):
        out.move(f"{c}seconds_{which}.embedder.embedding.0.weights", f"{e}seconds_{which}_embedder.fourier_weights")
        for suffix in ("weight", "bias"):
            out.move(f"{c}seconds_{which}.embedder.embedding.1.{suffix}", f"{e}seconds_{which}_embedder.proj.{suffix}")
    out.move(c + "clip_feature.mask_token", e + "clip_mask_token")
    out.move(c + "clip_feature.abs_pos_emb.emb.weight", e + "clip_pos_embed.weight")
    out.move(c + "sync_feature.mask_token", e + "sync_mask_token")
    return out


def _convert_vae(src: _Source, num_blocks: int) -> _Target:
    """stable-audio-tools Oobleck (`layers.N`, parametrized weight norm, Snake `[C]`) -> diffusers Oobleck."""
    out = src.into("vae")
    p = "pretransform.model."

    def conv(a: str, b: str, bias: bool = True) -> None:
        if bias:
            out.move(f"{p}{a}.bias", f"{b}.bias")
        old_style = f"{p}{a}.weight_g" in src.state_dict
        g, v = (
            ("weight_g", "weight_v")
            if old_style
            else ("parametrizations.weight.original0", "parametrizations.weight.original1")
        )
        out.move(f"{p}{a}.{g}", f"{b}.weight_g")
        out.move(f"{p}{a}.{v}", f"{b}.weight_v")

    def snake(a: str, b: str) -> None:
        for name in ("alpha", "beta"):
            out.move(f"{p}{a}.{name}", f"{b}.{name}", lambda t: t.reshape(1, -1, 1))

    def res_unit(a: str, b: str) -> None:
        snake(f"{a}.layers.0", f"{b}.snake1")
        conv(f"{a}.layers.1", f"{b}.conv1")
        snake(f"{a}.layers.2", f"{b}.snake2")
        conv(f"{a}.layers.3", f"{b}.conv2")

    conv("encoder.layers.0", "encoder.conv1")
    conv("decoder.layers.0", "decoder.conv1")
    for i in range(num_blocks):
        a, b = f"encoder.layers.{i + 1}", f"encoder.block.{i}"
        for j in range(3):
            res_unit(f"{a}.layers.{j}", f"{b}.res_unit{j + 1}")
        snake(f"{a}.layers.3", f"{b}.snake1")
        conv(f"{a}.layers.4", f"{b}.conv1")
        a, b = f"decoder.layers.{i + 1}", f"decoder.block.{i}"
        snake(f"{a}.layers.0", f"{b}.snake1")
        conv(f"{a}.layers.1", f"{b}.conv_t1")
        for j in range(3):
            res_unit(f"{a}.layers.{j + 2}", f"{b}.res_unit{j + 1}")
    snake(f"encoder.layers.{num_blocks + 1}", "encoder.snake1")
    conv(f"encoder.layers.{num_blocks + 2}", "encoder.conv2")
    snake(f"decoder.layers.{num_blocks + 1}", "decoder.snake1")
    conv(f"decoder.layers.{num_blocks + 2}", "decoder.conv2", bias=False)
    return out


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ConversionError(message, "model_config")


def diffusers_configs(
    model_config: dict, audio_prompt_embed_dim: int | None = None, transcript_embed_dim: int | None = None
) -> tuple[dict, dict]:
    """Translate a stable-audio-tools `model_config.json` into (transformer config, VAE config)."""
    try:
        model = model_config["model"]
        dit = model["diffusion"]["config"]
        conditioning = {c["id"]: c for c in model["conditioning"]["configs"]}
        cond_dim = model["conditioning"]["cond_dim"]
        vae = model["pretransform"]["config"]
        encoder, decoder = vae["encoder"]["config"], vae["decoder"]["config"]
        text_prompt, trans_cap = conditioning["text_prompt"]["config"], conditioning["trans_cap"]["config"]
        clip, sync = conditioning["clip_feature"]["config"], conditioning["sync_feature"]["config"]
        seconds = conditioning["seconds_total"]["config"]
    except (KeyError, TypeError) as error:
        raise ConversionError(f"not a CineDub model config (missing {error})", "model_config") from None

    _require(dit.get("transformer_type", "continuous_transformer") == "continuous_transformer", "unsupported DiT type")
    _require(dit.get("patch_size", 1) == 1, "only patch_size 1 is supported")
    _require(dit.get("global_cond_type", "prepend") == "prepend", "only global_cond_type 'prepend' is supported")
    _require(dit["global_cond_dim"] == 2 * cond_dim, "global_cond_dim must be 2 * cond_dim (seconds start + total)")
    _require(dit["additional_cond_dim"] == cond_dim, "additional_cond_dim must equal cond_dim")
    _require(dit["prepend_cond_dim"] == dit["io_channels"], "prepend_cond_dim must equal io_channels")
    _require(seconds.get("min_val", 0) == 0, "seconds conditioners must have min_val 0")
    _require(encoder.get("use_snake") and decoder.get("use_snake"), "the VAE must use Snake activations")
    _require(not decoder.get("final_tanh", True), "the released VAE decoder has no final tanh")
    _require(vae["bottleneck"]["type"] == "vae", "the VAE bottleneck must be 'vae'")
    _require(encoder["latent_dim"] == 2 * decoder["latent_dim"], "encoder latent_dim must be 2 x decoder latent_dim")
    _require(
        encoder["strides"] == decoder["strides"] and encoder["c_mults"] == decoder["c_mults"],
        "encoder and decoder strides / c_mults must match",
    )

    def encoder_width(given: int | None, name: str, argument: str) -> int:
        if given is not None:
            return given
        if name not in KNOWN_ENCODER_WIDTHS:
            raise ConversionError(f"unknown text encoder {name!r}: pass it with {{{argument}}}")
        return KNOWN_ENCODER_WIDTHS[name]

    sync_seconds = sync["max_duration"]
    transformer = {
        "in_channels": dit["io_channels"],
        "embed_dim": dit["embed_dim"],
        "num_layers": dit["depth"],
        "num_attention_heads": dit["num_heads"],
        "cond_dim": cond_dim,
        "audio_prompt_embed_dim": encoder_width(
            audio_prompt_embed_dim, text_prompt["t5_model_name"], "audio_text_encoder"
        ),
        "audio_prompt_max_length": text_prompt["max_length"],
        "transcript_embed_dim": encoder_width(transcript_embed_dim, trans_cap["model_name"], "text_encoder"),
        "transcript_max_length": trans_cap["max_length"],
        "clip_embed_dim": clip["feature_dim"],
        "clip_max_frames": int(clip["frame_per_second"] * clip["max_duration"]),
        "sync_embed_dim": sync["feature_dim"],
        "sync_frame_rate": sync["frame_per_second"],
        "latent_frame_rate": sync.get("target_per_second", sync["frame_per_second"]),
        "sample_frames": int(sync.get("target_per_second", sync["frame_per_second"]) * sync_seconds),
        "seconds_max": float(seconds["max_val"]),
    }
    _require(
        model_config["sample_size"] // vae["downsampling_ratio"] == transformer["sample_frames"],
        "sample_size / downsampling_ratio must equal the sync frames of the window",
    )
    vae_config = {
        "encoder_hidden_size": encoder["channels"],
        "downsampling_ratios": list(encoder["strides"]),
        "channel_multiples": list(encoder["c_mults"]),
        "decoder_channels": decoder["channels"],
        "decoder_input_channels": decoder["latent_dim"],
        "audio_channels": model_config["audio_channels"],
        "sampling_rate": model_config["sample_rate"],
    }
    if encoder["latent_dim"] != encoder["channels"]:
        vae_config["encoder_output_channels"] = encoder["latent_dim"]
    return transformer, vae_config


def _check_encoder_widths(state_dict: dict, config: dict, model_config: dict, given: dict) -> None:
    """A text-encoder width the checkpoint's projection does not take: name the encoder's argument, not the config."""
    conditioners = {c["id"]: c["config"] for c in model_config["model"]["conditioning"]["configs"]}
    for condition, (conditioner, key, argument, what) in _TEXT_CONDITIONS.items():
        weight = state_dict.get(f"condition_embedder.{condition}_proj.weight")
        expected = config[f"{condition}_embed_dim"]
        if weight is None or weight.shape[1] == expected:
            continue
        name, arg = conditioners[conditioner][key], f"{{{argument}}}"
        if given[condition] is None:
            raise ConversionError(
                f"{arg} is missing: the checkpoint's {what} projection takes {weight.shape[1]}-wide encoder states, "
                f"and without {arg} the width of {name} ({expected}) is assumed; pass {arg} with the encoder the "
                "checkpoint was trained with"
            )
        raise ConversionError(
            f"that encoder gives {expected}-wide states, but the checkpoint's {what} projection takes "
            f"{weight.shape[1]}; pass the encoder the checkpoint was trained with",
            argument,
        )


def convert_state_dict(
    raw: dict[str, torch.Tensor],
    model_config: dict,
    use_ema: bool = False,
    audio_prompt_embed_dim: int | None = None,
    transcript_embed_dim: int | None = None,
):
    """Build `(CineDubTransformer1DModel, AutoencoderOobleck)` from a raw checkpoint state dict (float32).

    `audio_prompt_embed_dim` / `transcript_embed_dim`: the widths of the `audio_text_encoder` / `text_encoder` the
    checkpoint was trained with (None: the released encoders' widths); errors name those encoders.
    """
    from diffusers import AutoencoderOobleck

    from ..models.autoencoders.autoencoder_cinedub import CineDubAutoencoderOobleck, legacy_weight_norm
    from ..models.transformers.transformer_cinedub import CineDubTransformer1DModel

    transformer_config, vae_config = diffusers_configs(model_config, audio_prompt_embed_dim, transcript_embed_dim)
    src = _Source(unwrap_state_dict(raw, use_ema=use_ema))
    with torch.device("meta"), legacy_weight_norm():
        transformer = CineDubTransformer1DModel(**transformer_config)
        vae_cls = CineDubAutoencoderOobleck if "encoder_output_channels" in vae_config else AutoencoderOobleck
        vae = vae_cls(**vae_config)

    transformer_sd = _convert_transformer(src, transformer_config["num_layers"], transformer.rotary_dim)
    given = {"audio_prompt": audio_prompt_embed_dim, "transcript": transcript_embed_dim}
    _check_encoder_widths(transformer_sd.tensors, transformer_config, model_config, given)
    vae_sd = _convert_vae(src, len(vae_config["downsampling_ratios"]))
    src.check_consumed("CineDub")
    transformer_sd.load_into(transformer, mismatch="{model_config} does not match the checkpoint")
    vae_sd.load_into(vae, mismatch="{model_config} does not match the checkpoint")
    return transformer.float().eval(), vae.float().eval()


def load_transcript_tokenizer(path_or_id: str):
    """The T5Gemma tokenizer exactly as the released code tokenises (its `tokenizer.json` pipeline, left padding).

    transformers 5's `GemmaTokenizer` rebuilds the pre-tokenizer and drops the tokenizer.json's Metaspace
    `prepend_scheme="first"`, so the first word loses its "▁" and gets another id; the released tokenizer
    (GemmaTokenizerFast, transformers 4) pads on the left by its class default. Both are fixed here.
    """
    import tokenizers
    from transformers import PreTrainedTokenizerFast

    folder = Path(path_or_id)
    if folder.is_dir():
        tokenizer_file = folder / "tokenizer.json"
        special = folder / "special_tokens_map.json"
    else:
        from huggingface_hub import hf_hub_download

        tokenizer_file = Path(hf_hub_download(path_or_id, "tokenizer.json"))
        special = Path(hf_hub_download(path_or_id, "special_tokens_map.json"))
    if not tokenizer_file.is_file():
        raise ConversionError(f"{tokenizer_file} is missing (the T5Gemma tokenizer)", "text_encoder")
    tokens = json.loads(special.read_text()) if special.is_file() else {}
    tokens = {k: v["content"] if isinstance(v, dict) else v for k, v in tokens.items() if isinstance(v, str | dict)}
    return PreTrainedTokenizerFast(
        tokenizer_object=tokenizers.Tokenizer.from_file(str(tokenizer_file)),
        bos_token=tokens.get("bos_token", "<bos>"),
        eos_token=tokens.get("eos_token", "<eos>"),
        pad_token=tokens.get("pad_token", "<pad>"),
        unk_token=tokens.get("unk_token", "<unk>"),
        padding_side="left",
    )


def _text_encoders(text_encoder: str | None, audio_text_encoder: str | None) -> dict:
    """The pipeline components of the given text encoders (folders or hub ids), loaded in float32."""
    from transformers import AutoTokenizer, T5EncoderModel, T5GemmaEncoderModel

    components = {}
    if text_encoder:
        components["text_encoder"] = T5GemmaEncoderModel.from_pretrained(
            text_encoder, is_encoder_decoder=False, dtype=torch.float32
        )
        components["tokenizer"] = load_transcript_tokenizer(text_encoder)
    if audio_text_encoder:
        components["audio_text_encoder"] = T5EncoderModel.from_pretrained(audio_text_encoder, dtype=torch.float32)
        components["audio_tokenizer"] = AutoTokenizer.from_pretrained(audio_text_encoder)
    return components


def _visual_encoder(argument: str, path: str | os.PathLike) -> torch.nn.Module:
    """A folder is loaded as is; a file is converted (open_clip for the image encoder, Synchformer for the video)."""
    location = Path(path)
    if location.is_dir():
        if argument == "image_encoder":
            from transformers import CLIPVisionModelWithProjection

            return CLIPVisionModelWithProjection.from_pretrained(location, dtype=torch.float32)
        from ..models.synchformer import SynchformerVisionModel

        return SynchformerVisionModel.from_pretrained(location)
    convert_tower = convert_clip_state_dict if argument == "image_encoder" else convert_synchformer_state_dict
    try:
        return convert_tower(load_checkpoint(location, argument))
    except ConversionError as error:
        raise error.about(argument) from None


def _check_arguments(
    checkpoint: str | os.PathLike, model_config: Path, output: Path, overwrite: bool, dtype: str, encoders: dict
) -> dict:
    """Every argument checked before the first (slow) import or load; returns the model config."""
    try:
        check_output_folder(output, overwrite, flag="{output}", overwrite_flag="{overwrite}")
    except ValueError as error:
        raise ConversionError(str(error)) from None
    if not model_config.is_file():
        raise ConversionError(f"no such file: {model_config}", "model_config")
    try:
        config = json.loads(model_config.read_text())
    except json.JSONDecodeError as error:
        raise ConversionError(f"{model_config} is not valid JSON ({error})", "model_config") from None
    if dtype not in DTYPES:
        raise ConversionError(f"{{dtype}} must be float32 or bfloat16, got {dtype!r}")
    if not Path(checkpoint).is_file():
        raise ConversionError(f"no such file: {checkpoint}", "checkpoint")
    for argument in ("text_encoder", "audio_text_encoder"):  # a folder, or else a hub id
        value = encoders[argument]
        if value and not Path(value).is_dir() and not is_hub_repo_id(value):
            raise ConversionError(f"no such folder (nor a hub repo id like org/name): {value}", argument)
    for argument in ("image_encoder", "video_encoder"):
        if encoders[argument] and not Path(encoders[argument]).exists():
            raise ConversionError(f"no such file or folder: {encoders[argument]}", argument)
    return config


def convert(
    checkpoint: str | os.PathLike,
    model_config: str | os.PathLike,
    output: str | os.PathLike,
    use_ema: bool = False,
    text_encoder: str | None = None,
    audio_text_encoder: str | None = None,
    dtype: str = "float32",
    overwrite: bool = False,
    image_encoder: str | os.PathLike | None = None,
    video_encoder: str | os.PathLike | None = None,
) -> Path:
    """Convert a checkpoint into a `CineDubPipeline` folder (and its model card) at `output`, atomically.

    `text_encoder` / `audio_text_encoder`: T5Gemma / flan-T5 folders or hub ids, saved alongside;
    `image_encoder`: an open_clip checkpoint file (converted) or a transformers CLIPVisionModelWithProjection folder;
    `video_encoder`: MMAudio's synchformer_state_dict.pth (converted) or a SynchformerVisionModel folder.
    `dtype` is the transformer's; the VAE stays float32 (weight norm and Snake are precision sensitive).
    Returns the folder.
    """
    output = Path(output)
    encoders = dict(
        text_encoder=text_encoder,
        audio_text_encoder=audio_text_encoder,
        image_encoder=image_encoder,
        video_encoder=video_encoder,
    )
    config = _check_arguments(checkpoint, Path(model_config), output, overwrite, dtype, encoders)

    from diffusers import CosineDPMSolverMultistepScheduler

    from ..model_card import converted_model_card
    from ..pipelines.pipeline_cinedub import CineDubPipeline, released_scheduler_config

    components = _text_encoders(text_encoder, audio_text_encoder)
    for argument in ("image_encoder", "video_encoder"):
        if encoders[argument]:
            components[argument] = _visual_encoder(argument, encoders[argument])
    transformer, vae = convert_state_dict(
        load_checkpoint(checkpoint),
        config,
        use_ema=use_ema,
        audio_prompt_embed_dim=components["audio_text_encoder"].config.d_model if audio_text_encoder else None,
        transcript_embed_dim=components["text_encoder"].config.encoder.hidden_size if text_encoder else None,
    )
    if dtype != "float32":
        transformer = transformer.to(getattr(torch, dtype))
    pipe = CineDubPipeline(
        transformer=transformer,
        vae=vae,
        scheduler=CosineDPMSolverMultistepScheduler(**released_scheduler_config()),
        **components,
    )
    card = converted_model_card(
        checkpoint=Path(checkpoint).name,
        use_ema=use_ema,
        dtype=dtype,
        components=sorted(name for name, component in pipe.components.items() if component is not None),
        num_parameters=sum(p.numel() for p in transformer.parameters()),
    )
    with staged_folder(output) as tmp:
        pipe.save_pretrained(tmp, max_shard_size=MAX_SHARD_SIZE)
        (tmp / "README.md").write_text(card)
    return output
