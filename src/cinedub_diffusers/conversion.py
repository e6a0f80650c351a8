# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""Convert the released CineDub stable-audio-tools checkpoint into a diffusers folder.

The command line lives in `conversion/convert_cinedub_to_diffusers.py` (and `cinedub convert`); this module holds
the logic so that both, and the tests, call the same code. Key names follow OFFICIAL_REFERENCE.md section 3.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
from collections.abc import Callable
from pathlib import Path

import torch

from ._files import check_output_folder, staged_folder

# Encoder widths the released config names but does not state (the official code keeps the same table).
KNOWN_ENCODER_WIDTHS = {"google/flan-t5-base": 768, "google/t5gemma-ml-ml-ul2": 1152}
SOURCE_REPO = "Dalision/cinedub"


class ConversionError(ValueError):
    """The checkpoint or config cannot be converted; the message says what and how to fix it."""


# ----------------------------------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------------------------------


def _safe_globals() -> list:
    """Types a Lightning checkpoint legitimately holds besides tensors and builtins (rebuilt without running code)."""
    import argparse as _argparse
    import collections
    import pathlib

    allowed = [collections.defaultdict, _argparse.Namespace, pathlib.PosixPath, pathlib.WindowsPath]
    try:
        from torch.torch_version import TorchVersion

        allowed.append(TorchVersion)
    except ImportError:  # pragma: no cover
        pass
    return allowed


def load_checkpoint(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read the raw state dict of a Lightning `.ckpt` (without executing pickled code) or a `.safetensors` file."""
    path = Path(path)
    if not path.is_file():
        raise ConversionError(f"--checkpoint: no such file: {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        with torch.serialization.safe_globals(_safe_globals()):
            checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        raise ConversionError(
            f"--checkpoint: refusing to load {path}: it holds pickled objects that would run code when loaded "
            f"({str(error).splitlines()[0]}). Only tensors and plain data are accepted; if you trust the file, "
            "re-save its state_dict as .safetensors and convert that."
        ) from None
    except (RuntimeError, EOFError) as error:
        raise ConversionError(f"--checkpoint: {path} is not a PyTorch checkpoint ({error})") from None
    state_dict = checkpoint.get("state_dict", checkpoint) if isinstance(checkpoint, dict) else None
    if not isinstance(state_dict, dict):
        raise ConversionError(f"--checkpoint: {path} holds no state dict")
    return state_dict


def unwrap_state_dict(raw: dict[str, torch.Tensor], use_ema: bool = False) -> dict[str, torch.Tensor]:
    """Apply the released loader's unwrap rules: strip `._orig_mod.`, pick the training or the EMA DiT tower.

    Returns keys `model.model.*` (DiT), `conditioner.conditioners.*` and `pretransform.model.*`.
    """
    state_dict = {}
    ema_prefix, train_prefix = "diffusion_ema.ema_model.", "diffusion.model."
    has_ema = any(k.replace("._orig_mod.", ".").startswith(ema_prefix) for k in raw)
    if use_ema and not has_ema:
        raise ConversionError("--use-ema: the checkpoint has no EMA tower (no `diffusion_ema.ema_model.*` keys)")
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


# ----------------------------------------------------------------------------------------------------------------------
# Key mapping
# ----------------------------------------------------------------------------------------------------------------------


class _Source:
    """The unwrapped checkpoint; every tensor must be taken exactly once."""

    def __init__(self, state_dict: dict[str, torch.Tensor]):
        self.state_dict = dict(state_dict)
        self.missing: list[str] = []
        self.origin: dict[tuple[str, str], tuple[str, list]] = {}  # (component, new key) -> (source key, shape)

    def take(self, key: str) -> torch.Tensor | None:
        if key not in self.state_dict:
            self.missing.append(key)
            return None
        return self.state_dict.pop(key)

    def move(self, out: dict, component: str, src: str, dst: str, fn: Callable = lambda t: t) -> None:
        tensor = self.take(src)
        if tensor is not None:
            out[dst] = fn(tensor)
            self.origin[(component, dst)] = (src, list(tensor.shape))

    def split(self, out: dict, component: str, src: str, dsts: list[str]) -> None:
        """Split a fused projection by rows into equal parts (`to_qkv` -> q, k, v; `to_kv` -> k, v)."""
        tensor = self.take(src)
        if tensor is not None:
            for dst, part in zip(dsts, tensor.chunk(len(dsts), dim=0)):
                out[dst] = part.clone()
                self.origin[(component, dst)] = (src, list(tensor.shape))

    def check_consumed(self, layout: str) -> None:
        """Fail with the names of the keys the layout expected but did not find, and of those left over."""
        unexpected = sorted(self.state_dict)
        if self.missing or unexpected:
            raise ConversionError(
                f"the checkpoint does not match the {layout} layout:\n"
                f"  missing keys ({len(self.missing)}): {self.missing}\n"
                f"  unexpected keys ({len(unexpected)}): {unexpected}"
            )

    def check_zero(self, key: str) -> None:
        """Consume a buffer that our model has no place for because it is always zero (LayerNorm beta)."""
        tensor = self.take(key)
        if tensor is not None and not tensor.is_meta and torch.count_nonzero(tensor):
            raise ConversionError(f"{key} is not all zero; this LayerNorm bias cannot be represented")

    def check_equal(self, key: str, expected: torch.Tensor) -> None:
        tensor = self.take(key)
        if tensor is None:
            return
        if tensor.shape != expected.shape or (not tensor.is_meta and not torch.allclose(tensor.float(), expected)):
            raise ConversionError(f"{key} differs from the value the model computes (shape {tuple(tensor.shape)})")


def _convert_transformer(src: _Source, num_layers: int, rotary_dim: int) -> dict[str, torch.Tensor]:
    out: dict[str, torch.Tensor] = {}

    def move(a: str, b: str, fn: Callable = lambda t: t) -> None:
        src.move(out, "transformer", a, b, fn)

    d, c = "model.model.", "conditioner.conditioners."
    move(d + "timestep_features.weight", "time_proj_weight")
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
            move(f"{d}{released}.{i}.weight", f"{ours}.{i}.weight")
            if ours in ("time_embedding", "adaln_proj"):
                move(f"{d}{released}.{i}.bias", f"{ours}.{i}.bias")
    move(d + "preprocess_conv.weight", "pre_conv.weight")
    move(d + "postprocess_conv.weight", "post_conv.weight")
    move(d + "transformer.project_in.weight", "proj_in.weight")
    move(d + "transformer.project_out.weight", "proj_out.weight")
    src.check_equal(
        d + "transformer.rotary_pos_emb.inv_freq",
        1.0 / (10000 ** (torch.arange(0, rotary_dim, 2).float() / rotary_dim)),
    )

    for layer in range(num_layers):
        a, b = f"{d}transformer.layers.{layer}.", f"transformer_blocks.{layer}."
        move(a + "to_scale_shift_gate", b + "scale_shift_table")
        for released, ours in [
            ("pre_norm", "self_attn_norm"),
            ("cross_attend_norm", "audio_cross_attn_norm"),
            ("add_cross_attend_norm", "transcript_cross_attn_norm"),
            ("ff_norm", "ff_norm"),
        ]:
            move(f"{a}{released}.gamma", f"{b}{ours}.weight")
            src.check_zero(f"{a}{released}.beta")
        # fused to_qkv / to_kv -> separate to_q, to_k, to_v (rows [q | k | v])
        src.split(out, "transformer", a + "self_attn.to_qkv.weight", [b + f"self_attn.to_{n}.weight" for n in "qkv"])
        move(a + "self_attn.to_out.weight", b + "self_attn.to_out.0.weight")
        for released, ours in [("cross_attn", "audio_cross_attn"), ("add_cross_attn", "transcript_cross_attn")]:
            move(f"{a}{released}.to_q.weight", f"{b}{ours}.to_q.weight")
            src.split(out, "transformer", f"{a}{released}.to_kv.weight", [f"{b}{ours}.to_{n}.weight" for n in "kv"])
            move(f"{a}{released}.to_out.weight", f"{b}{ours}.to_out.0.weight")
        for suffix in ("weight", "bias"):
            move(f"{a}ff.ff.0.proj.{suffix}", f"{b}ff.net.0.proj.{suffix}")
            move(f"{a}ff.ff.2.{suffix}", f"{b}ff.net.2.{suffix}")

    e = "condition_embedder."
    move(c + "text_prompt.clean_speech_embedding", e + "audio_meta_token")
    move(c + "trans_cap.non_speech_embedding", e + "transcript_meta_token")
    for suffix in ("weight", "bias"):
        move(f"{c}text_prompt.proj_out.{suffix}", f"{e}audio_prompt_proj.{suffix}")
        move(f"{c}trans_cap.proj_out.{suffix}", f"{e}transcript_proj.{suffix}")
        move(f"{c}sync_feature.proj_out.{suffix}", f"{e}sync_proj.{suffix}")
    for which in ("start", "total"):
        move(f"{c}seconds_{which}.embedder.embedding.0.weights", f"{e}seconds_{which}_embedder.fourier_weights")
        for suffix in ("weight", "bias"):
            move(f"{c}seconds_{which}.embedder.embedding.1.{suffix}", f"{e}seconds_{which}_embedder.proj.{suffix}")
    move(c + "clip_feature.mask_token", e + "clip_mask_token")
    move(c + "clip_feature.abs_pos_emb.emb.weight", e + "clip_pos_embed.weight")
    move(c + "sync_feature.mask_token", e + "sync_mask_token")
    return out


def _convert_vae(src: _Source, num_blocks: int) -> dict[str, torch.Tensor]:
    """stable-audio-tools Oobleck (`layers.N`, parametrized weight norm, Snake `[C]`) -> diffusers Oobleck."""
    out: dict[str, torch.Tensor] = {}
    p = "pretransform.model."

    def conv(a: str, b: str, bias: bool = True) -> None:
        if bias:
            src.move(out, "vae", f"{p}{a}.bias", f"{b}.bias")
        old_style = f"{p}{a}.weight_g" in src.state_dict
        g, v = (
            ("weight_g", "weight_v")
            if old_style
            else ("parametrizations.weight.original0", "parametrizations.weight.original1")
        )
        src.move(out, "vae", f"{p}{a}.{g}", f"{b}.weight_g")
        src.move(out, "vae", f"{p}{a}.{v}", f"{b}.weight_v")

    def snake(a: str, b: str) -> None:
        for name in ("alpha", "beta"):
            src.move(out, "vae", f"{p}{a}.{name}", f"{b}.{name}", lambda t: t.reshape(1, -1, 1))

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


# ----------------------------------------------------------------------------------------------------------------------
# Configs
# ----------------------------------------------------------------------------------------------------------------------


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ConversionError(f"--model-config: {message}")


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
        raise ConversionError(f"--model-config: not a CineDub model config (missing {error})") from None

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

    def encoder_width(given: int | None, name: str) -> int:
        if given is not None:
            return given
        if name not in KNOWN_ENCODER_WIDTHS:
            raise ConversionError(f"unknown text encoder {name!r}: pass it with --text-encoder/--audio-text-encoder")
        return KNOWN_ENCODER_WIDTHS[name]

    sync_seconds = sync["max_duration"]
    transformer = {
        "in_channels": dit["io_channels"],
        "embed_dim": dit["embed_dim"],
        "num_layers": dit["depth"],
        "num_attention_heads": dit["num_heads"],
        "cond_dim": cond_dim,
        "audio_prompt_embed_dim": encoder_width(audio_prompt_embed_dim, text_prompt["t5_model_name"]),
        "audio_prompt_max_length": text_prompt["max_length"],
        "transcript_embed_dim": encoder_width(transcript_embed_dim, trans_cap["model_name"]),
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


# ----------------------------------------------------------------------------------------------------------------------
# Building the models
# ----------------------------------------------------------------------------------------------------------------------


def _load_into(model: torch.nn.Module, state_dict: dict, src: _Source, component: str) -> None:
    expected = model.state_dict()
    for key, tensor in state_dict.items():
        if key in expected and expected[key].shape != tensor.shape:
            source, source_shape = src.origin[(component, key)]
            raise ConversionError(
                f"--model-config does not match the checkpoint: {source} has shape {source_shape} in the checkpoint, "
                f"giving {component}.{key} shape {list(tensor.shape)}, but the config expects "
                f"{list(expected[key].shape)}"
            )
    missing = sorted(set(expected) - set(state_dict))
    if missing:  # a config with more layers than the checkpoint
        raise ConversionError(f"the checkpoint lacks tensors the config needs for {component}: {missing}")
    model.load_state_dict(state_dict, strict=True, assign=True)


def _check_encoder_widths(state_dict: dict, config: dict, model_config: dict, given: dict) -> None:
    """A text-encoder width the checkpoint's projection does not take: name the encoder flag, not the config."""
    conditioners = {c["id"]: c["config"] for c in model_config["model"]["conditioning"]["configs"]}
    encoders = {"audio_prompt": conditioners["text_prompt"]["t5_model_name"],
                "transcript": conditioners["trans_cap"]["model_name"]}  # fmt: skip
    for name, flag, what in (("audio_prompt", "--audio-text-encoder", "sound-prompt"),
                             ("transcript", "--text-encoder", "transcript")):  # fmt: skip
        weight, expected = state_dict.get(f"condition_embedder.{name}_proj.weight"), config[f"{name}_embed_dim"]
        if weight is None or weight.shape[1] == expected:
            continue
        if given[name] is None:
            raise ConversionError(
                f"{flag} is missing: the checkpoint's {what} projection takes {weight.shape[1]}-wide encoder states, "
                f"and without {flag} the width of {encoders[name]} ({expected}) is assumed; pass {flag} with the "
                "encoder the checkpoint was trained with"
            )
        raise ConversionError(
            f"{flag}: that encoder gives {expected}-wide states, but the checkpoint's {what} projection takes "
            f"{weight.shape[1]}; pass the encoder the checkpoint was trained with"
        )


def convert_state_dict(
    raw: dict[str, torch.Tensor],
    model_config: dict,
    use_ema: bool = False,
    audio_prompt_embed_dim: int | None = None,
    transcript_embed_dim: int | None = None,
):
    """Build `(CineDubTransformer1DModel, AutoencoderOobleck)` from a raw checkpoint state dict (float32)."""
    from diffusers import AutoencoderOobleck

    from .models.autoencoder_cinedub import CineDubAutoencoderOobleck
    from .models.transformer_cinedub import CineDubTransformer1DModel

    transformer_config, vae_config = diffusers_configs(model_config, audio_prompt_embed_dim, transcript_embed_dim)
    src = _Source(unwrap_state_dict(raw, use_ema=use_ema))
    with torch.device("meta"):
        transformer = CineDubTransformer1DModel(**transformer_config)
        vae_cls = CineDubAutoencoderOobleck if "encoder_output_channels" in vae_config else AutoencoderOobleck
        vae = vae_cls(**vae_config)

    transformer_sd = _convert_transformer(src, transformer_config["num_layers"], transformer.rotary_dim)
    given = {"audio_prompt": audio_prompt_embed_dim, "transcript": transcript_embed_dim}
    _check_encoder_widths(transformer_sd, transformer_config, model_config, given)
    vae_sd = _convert_vae(src, len(vae_config["downsampling_ratios"]))
    src.check_consumed("CineDub")
    _load_into(transformer, transformer_sd, src, "transformer")
    _load_into(vae, vae_sd, src, "vae")
    return transformer.float().eval(), vae.float().eval()


# ----------------------------------------------------------------------------------------------------------------------
# Writing the folder
# ----------------------------------------------------------------------------------------------------------------------


def _load_encoder(kind: str, path_or_id: str):
    """Load (model, tokenizer) of a text encoder in float32; a local folder that does not exist fails here."""
    from transformers import AutoTokenizer, T5EncoderModel, T5GemmaEncoderModel

    if os.sep in path_or_id and not Path(path_or_id).is_dir():
        raise ConversionError(f"--{kind}: no such folder: {path_or_id}")
    if kind == "text-encoder":
        model = T5GemmaEncoderModel.from_pretrained(path_or_id, is_encoder_decoder=False, dtype=torch.float32)
        return model, load_transcript_tokenizer(path_or_id), model.config.encoder.hidden_size
    model = T5EncoderModel.from_pretrained(path_or_id, dtype=torch.float32)
    return model, AutoTokenizer.from_pretrained(path_or_id), model.config.d_model


def _load_visual_encoder(kind: str, path: str):
    """A folder is loaded as is; a file is converted (open_clip for the image encoder, Synchformer for the video)."""
    location = Path(path)
    if location.is_dir():
        if kind == "image-encoder":
            from transformers import CLIPVisionModelWithProjection

            return CLIPVisionModelWithProjection.from_pretrained(location, dtype=torch.float32)
        from .models.synchformer import SynchformerVisionModel

        return SynchformerVisionModel.from_pretrained(location)
    if not location.is_file():
        raise ConversionError(f"--{kind}: no such file or folder: {path}")
    raw = load_checkpoint(location)
    return convert_clip_state_dict(raw) if kind == "image-encoder" else convert_synchformer_state_dict(raw)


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
        raise ConversionError(f"--text-encoder: {tokenizer_file} is missing (the T5Gemma tokenizer)")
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


def convert(
    checkpoint: str | os.PathLike,
    model_config: str | os.PathLike,
    output: str | os.PathLike,
    use_ema: bool = False,
    text_encoder: str | None = None,
    audio_text_encoder: str | None = None,
    dtype: str = "float32",
    overwrite: bool = False,
    image_encoder: str | None = None,
    video_encoder: str | None = None,
) -> Path:
    """Convert a checkpoint into a diffusers folder at `output`, atomically. Returns the folder.

    `image_encoder`: an open_clip checkpoint file (converted) or a transformers CLIPVisionModelWithProjection folder;
    `video_encoder`: MMAudio's synchformer_state_dict.pth (converted) or a SynchformerVisionModel folder.
    """
    output = Path(output)
    try:
        check_output_folder(output, overwrite)
    except ValueError as error:
        raise ConversionError(str(error)) from None
    config_path = Path(model_config)
    if not config_path.is_file():
        raise ConversionError(f"--model-config: no such file: {config_path}")
    try:
        config = json.loads(config_path.read_text())
    except json.JSONDecodeError as error:
        raise ConversionError(f"--model-config: {config_path} is not valid JSON ({error})") from None
    if dtype not in ("float32", "bfloat16"):
        raise ConversionError(f"--dtype must be float32 or bfloat16, got {dtype!r}")
    if not Path(checkpoint).is_file():  # every path checked before the first (slow) load
        raise ConversionError(f"--checkpoint: no such file: {checkpoint}")
    for flag, value in (("--text-encoder", text_encoder), ("--audio-text-encoder", audio_text_encoder)):
        if value and os.sep in value and not Path(value).is_dir():
            raise ConversionError(f"{flag}: no such folder: {value}")
    for flag, value in (("--image-encoder", image_encoder), ("--video-encoder", video_encoder)):
        if value and not Path(value).exists():
            raise ConversionError(f"{flag}: no such file or folder: {value}")

    from diffusers import CosineDPMSolverMultistepScheduler

    from .model_card import converted_model_card
    from .pipelines.pipeline_cinedub import released_scheduler_config

    encoders = {}
    if text_encoder:
        encoders["text_encoder"] = _load_encoder("text-encoder", text_encoder)
    if audio_text_encoder:
        encoders["audio_text_encoder"] = _load_encoder("audio-text-encoder", audio_text_encoder)
    visual = {}
    if image_encoder:
        visual["image_encoder"] = _load_visual_encoder("image-encoder", image_encoder)
    if video_encoder:
        visual["video_encoder"] = _load_visual_encoder("video-encoder", video_encoder)
    raw = load_checkpoint(checkpoint)
    transformer, vae = convert_state_dict(
        raw,
        config,
        use_ema=use_ema,
        audio_prompt_embed_dim=encoders["audio_text_encoder"][2] if "audio_text_encoder" in encoders else None,
        transcript_embed_dim=encoders["text_encoder"][2] if "text_encoder" in encoders else None,
    )
    torch_dtype = getattr(torch, dtype)

    with staged_folder(output) as tmp:
        if torch_dtype != torch.float32:
            transformer = transformer.to(torch_dtype)
        transformer.save_pretrained(tmp / "transformer")
        vae.save_pretrained(tmp / "vae")  # the VAE stays float32 (weight norm and Snake are precision sensitive)
        CosineDPMSolverMultistepScheduler(**released_scheduler_config()).save_pretrained(tmp / "scheduler")
        components = {
            "transformer": ["cinedub_diffusers", "CineDubTransformer1DModel"],
            "vae": [type(vae).__module__.split(".")[0], type(vae).__name__],
            "scheduler": ["diffusers", "CosineDPMSolverMultistepScheduler"],
        }
        tokenizer_names = {"text_encoder": "tokenizer", "audio_text_encoder": "audio_tokenizer"}
        for name, (model, tokenizer, _) in encoders.items():
            model.save_pretrained(tmp / name)
            tokenizer.save_pretrained(tmp / tokenizer_names[name])
            components[name] = ["transformers", type(model).__name__]
            components[tokenizer_names[name]] = ["transformers", type(tokenizer).__name__]
        for name, model in visual.items():
            model.save_pretrained(tmp / name)
            components[name] = [type(model).__module__.split(".")[0], type(model).__name__]
        model_index = {"_class_name": "CineDubPipeline", "_diffusers_version": _diffusers_version(), **components}
        (tmp / "model_index.json").write_text(json.dumps(model_index, indent=2) + "\n")
        card = converted_model_card(
            checkpoint=Path(checkpoint).name,
            use_ema=use_ema,
            dtype=dtype,
            components=sorted(components),
            num_parameters=sum(p.numel() for p in transformer.parameters()),
        )
        (tmp / "README.md").write_text(card)
    return output


def _diffusers_version() -> str:
    import diffusers

    return diffusers.__version__


def build_parser(prog: str = "convert_cinedub_to_diffusers") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Convert the released CineDub stable-audio-tools checkpoint into a diffusers folder "
        "(transformer, VAE, scheduler, optional text encoders, model card).",
    )
    parser.add_argument(
        "--checkpoint", required=True, help="Lightning .ckpt (loaded without running code) or .safetensors"
    )
    parser.add_argument("--model-config", required=True, help="the released model_config.json")
    parser.add_argument("--output", required=True, help="folder to write (must be empty unless --overwrite)")
    parser.add_argument("--use-ema", action="store_true", help="take the EMA DiT tower (the released scripts do not)")
    parser.add_argument("--text-encoder", help="T5Gemma folder or hub id for the transcript, saved alongside")
    parser.add_argument("--audio-text-encoder", help="flan-t5 folder or hub id for the sound prompt, saved alongside")
    parser.add_argument("--image-encoder", help="open_clip DFN5B ViT-H/14-384 checkpoint, or a converted CLIP folder")
    parser.add_argument(
        "--video-encoder", help="synchformer_state_dict.pth, or a converted SynchformerVisionModel folder"
    )
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="transformer weights dtype")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    return parser


def main(argv: list[str] | None = None, prog: str = "convert_cinedub_to_diffusers") -> int:
    """Command line entry point; returns the exit status (1 with an `error:` line for a bad input)."""
    args = build_parser(prog).parse_args(argv)
    try:
        out = convert(
            checkpoint=args.checkpoint,
            model_config=args.model_config,
            output=args.output,
            use_ema=args.use_ema,
            text_encoder=args.text_encoder,
            audio_text_encoder=args.audio_text_encoder,
            dtype=args.dtype,
            overwrite=args.overwrite,
            image_encoder=args.image_encoder,
            video_encoder=args.video_encoder,
        )
    except ConversionError as error:
        print(f"error: {error}", flush=True)
        return 1
    print(f"wrote {out}")
    return 0


# ----------------------------------------------------------------------------------------------------------------------
# Synchformer (MMAudio `synchformer_state_dict.pth`, keys under `vfeat_extractor.`)
# ----------------------------------------------------------------------------------------------------------------------


def convert_synchformer_state_dict(raw: dict[str, torch.Tensor], num_attention_heads: int = 12):
    """Build a `SynchformerVisionModel` from the Synchformer checkpoint (its audio tower and heads are ignored).

    Sizes come from the tensors; the head count cannot, so it is an argument (12 for the released ViT-B/16).
    """
    from .models.synchformer import SynchformerVisionModel

    prefix = "vfeat_extractor."
    src = _Source({k[len(prefix) :]: v for k, v in raw.items() if k.startswith(prefix)})
    if not src.state_dict:
        raise ConversionError("--checkpoint: no `vfeat_extractor.*` keys: not a Synchformer state dict")
    try:
        embed_dim = src.state_dict["cls_token"].shape[-1]
        patch = src.state_dict["patch_embed_3d.proj.weight"].shape
        grid = round((src.state_dict["pos_embed"].shape[1] - 1) ** 0.5)
        tokens = src.state_dict["temp_embed"].shape[1]
        mlp_hidden = src.state_dict["blocks.0.mlp.fc1.weight"].shape[0]
    except KeyError as error:
        raise ConversionError(f"--checkpoint: the Synchformer state dict lacks {error}") from None
    num_layers = len({k.split(".")[1] for k in src.state_dict if k.startswith("blocks.")})
    config = dict(
        image_size=grid * patch[-1], patch_size=patch[-1], tubelet_frames=patch[2], segment_frames=tokens * patch[2],
        embed_dim=embed_dim, num_layers=num_layers, num_attention_heads=num_attention_heads,
        mlp_ratio=mlp_hidden / embed_dim,
    )  # fmt: skip
    out: dict[str, torch.Tensor] = {}

    def move(a: str, b: str) -> None:
        src.move(out, "video_encoder", a, b)

    for name in ("cls_token", "pos_embed", "temp_embed"):
        move(name, name)
    for suffix in ("weight", "bias"):
        move(f"patch_embed_3d.proj.{suffix}", f"patch_embed.{suffix}")
        src.take(f"patch_embed.proj.{suffix}")  # the 2D embedding is unused by the video model (it only sized it)
        move(f"norm.{suffix}", f"norm.{suffix}")
        for i in range(num_layers):
            a, b = f"blocks.{i}.", f"blocks.{i}."
            for released, ours in (("norm3", "time_norm"), ("norm1", "space_norm"), ("norm2", "mlp_norm")):
                move(f"{a}{released}.{suffix}", f"{b}{ours}.{suffix}")
            for released, ours in (("timeattn", "time_attn"), ("attn", "space_attn")):
                move(f"{a}{released}.qkv.{suffix}", f"{b}{ours}.qkv.{suffix}")
                move(f"{a}{released}.proj.{suffix}", f"{b}{ours}.proj.{suffix}")
            move(f"{a}mlp.fc1.{suffix}", f"{b}mlp.0.{suffix}")
            move(f"{a}mlp.fc2.{suffix}", f"{b}mlp.2.{suffix}")
        for name in ("linear1", "linear2", "norm1", "norm2", "self_attn.out_proj"):
            move(f"spatial_attn_agg.{name}.{suffix}", f"spatial_pool.{name}.{suffix}")
    move("spatial_attn_agg.cls_token", "spatial_pool_token")
    move("spatial_attn_agg.self_attn.in_proj_weight", "spatial_pool.self_attn.in_proj_weight")
    move("spatial_attn_agg.self_attn.in_proj_bias", "spatial_pool.self_attn.in_proj_bias")
    src.check_consumed("Synchformer")
    with torch.device("meta"):
        model = SynchformerVisionModel(**config)
    _load_into(model, out, src, "video_encoder")
    return model.float().eval()


def synchformer_main(argv: list[str] | None = None) -> int:
    """`convert_synchformer.py --checkpoint synchformer_state_dict.pth --output DIR [--num-heads 12]`."""
    parser = argparse.ArgumentParser(
        prog="convert_synchformer",
        description="Convert MMAudio's synchformer_state_dict.pth (the Synchformer visual tower) into a "
        "SynchformerVisionModel folder for CineDubPipeline's `video_encoder`.",
    )
    parser.add_argument("--checkpoint", required=True, help="synchformer_state_dict.pth (loaded without running code)")
    parser.add_argument("--output", required=True, help="folder to write (must be empty unless --overwrite)")
    parser.add_argument("--num-heads", type=int, default=12, help="attention heads (12 for the released ViT-B/16)")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    args = parser.parse_args(argv)
    return _convert_and_save(
        args.output,
        args.overwrite,
        lambda: convert_synchformer_state_dict(load_checkpoint(args.checkpoint), args.num_heads),
    )


def _convert_and_save(output: str, overwrite: bool, build: Callable) -> int:
    """Check the output folder, build the model, save it atomically; an `error:` line and status 1 on bad input."""
    try:
        output = Path(output)
        check_output_folder(output, overwrite)
        model = build()
        with staged_folder(output) as tmp:
            model.save_pretrained(tmp)
    except (ConversionError, ValueError) as error:
        print(f"error: {error}", flush=True)
        return 1
    print(f"wrote {output}")
    return 0


# ----------------------------------------------------------------------------------------------------------------------
# CLIP image tower (open_clip layout, keys `visual.*`) -> transformers CLIPVisionModelWithProjection
# ----------------------------------------------------------------------------------------------------------------------


def convert_clip_state_dict(
    raw: dict[str, torch.Tensor], num_attention_heads: int = 16, image_size: int = 384, hidden_act: str = "quick_gelu"
):
    """Build `transformers.CLIPVisionModelWithProjection` from an open_clip checkpoint's image tower.

    Defaults are DFN5B-CLIP-ViT-H-14-384's (16 heads, 384 px, quick-GELU); sizes come from the tensors. The text
    tower and `logit_scale` are ignored.
    """
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    src = _Source({k[len("visual.") :]: v for k, v in raw.items() if k.startswith("visual.")})
    if not src.state_dict:
        raise ConversionError("--checkpoint: no `visual.*` keys: not an open_clip image tower")
    try:
        hidden = src.state_dict["class_embedding"].shape[0]
        patch = src.state_dict["conv1.weight"].shape[-1]
        intermediate = src.state_dict["transformer.resblocks.0.mlp.c_fc.weight"].shape[0]
        projection = src.state_dict["proj"].shape[1]
    except KeyError as error:
        raise ConversionError(f"--checkpoint: the open_clip image tower lacks {error}") from None
    if src.state_dict["positional_embedding"].shape[0] != (image_size // patch) ** 2 + 1:
        raise ConversionError(f"--image-size {image_size} does not match the checkpoint's position embedding")
    num_layers = len({k.split(".")[2] for k in src.state_dict if k.startswith("transformer.resblocks.")})
    config = CLIPVisionConfig(
        hidden_size=hidden, intermediate_size=intermediate, projection_dim=projection, num_hidden_layers=num_layers,
        num_attention_heads=num_attention_heads, image_size=image_size, patch_size=patch, hidden_act=hidden_act,
        layer_norm_eps=1e-5,
    )  # fmt: skip
    out: dict[str, torch.Tensor] = {}

    def move(a: str, b: str, fn: Callable = lambda t: t) -> None:
        src.move(out, "image_encoder", a, f"vision_model.{b}", fn)

    move("class_embedding", "embeddings.class_embedding")
    move("conv1.weight", "embeddings.patch_embedding.weight")
    move("positional_embedding", "embeddings.position_embedding.weight")
    for suffix in ("weight", "bias"):
        move(f"ln_pre.{suffix}", f"pre_layrnorm.{suffix}")  # (sic: transformers' name)
        move(f"ln_post.{suffix}", f"post_layernorm.{suffix}")
        for i in range(num_layers):
            a, b = f"transformer.resblocks.{i}.", f"encoder.layers.{i}."
            move(f"{a}ln_1.{suffix}", f"{b}layer_norm1.{suffix}")
            move(f"{a}ln_2.{suffix}", f"{b}layer_norm2.{suffix}")
            move(f"{a}attn.out_proj.{suffix}", f"{b}self_attn.out_proj.{suffix}")
            move(f"{a}mlp.c_fc.{suffix}", f"{b}mlp.fc1.{suffix}")
            move(f"{a}mlp.c_proj.{suffix}", f"{b}mlp.fc2.{suffix}")
            fused = src.take(f"{a}attn.in_proj_{suffix}")
            if fused is not None:
                for name, part in zip("qkv", fused.chunk(3, dim=0)):
                    out[f"vision_model.{b}self_attn.{name}_proj.{suffix}"] = part.clone()
                    src.origin[("image_encoder", f"vision_model.{b}self_attn.{name}_proj.{suffix}")] = (
                        f"{a}attn.in_proj_{suffix}", list(fused.shape))  # fmt: skip
    src.move(out, "image_encoder", "proj", "visual_projection.weight", lambda t: t.T.contiguous())
    src.check_consumed("open_clip ViT")
    model = CLIPVisionModelWithProjection(config)
    _load_into(model, out, src, "image_encoder")
    return model.float().eval()


def clip_main(argv: list[str] | None = None) -> int:
    """`convert_clip.py --checkpoint open_clip_pytorch_model.bin --output DIR`."""
    parser = argparse.ArgumentParser(
        prog="convert_clip",
        description="Convert an open_clip image tower (e.g. apple/DFN5B-CLIP-ViT-H-14-384 open_clip_pytorch_model.bin) "
        "into a transformers CLIPVisionModelWithProjection folder for CineDubPipeline's `image_encoder`.",
    )
    parser.add_argument("--checkpoint", required=True, help="open_clip state dict (.bin/.pt, or .safetensors)")
    parser.add_argument("--output", required=True, help="folder to write (must be empty unless --overwrite)")
    parser.add_argument("--num-heads", type=int, default=16, help="attention heads (16 for ViT-H/14)")
    parser.add_argument("--image-size", type=int, default=384, help="input resolution (384 for DFN5B-H-14-384)")
    parser.add_argument("--hidden-act", default="quick_gelu", choices=["quick_gelu", "gelu"], help="MLP activation")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    args = parser.parse_args(argv)
    try:
        output = Path(args.output)
        check_output_folder(output, args.overwrite)
        model = convert_clip_state_dict(
            load_checkpoint(args.checkpoint), args.num_heads, args.image_size, args.hidden_act
        )
        with staged_folder(output) as tmp:
            model.save_pretrained(tmp)
    except (ConversionError, ValueError) as error:
        print(f"error: {error}", flush=True)
        return 1
    print(f"wrote {output}")
    return 0
