"""Helpers for tests, benchmarks and demos: small generated media, a tiny random pipeline, the golden fixtures' cases
(tests/fixtures/official_tiny) and the released configuration with its checkpoint's key tables."""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch
    from diffusers import EDMDPMSolverMultistepScheduler

    from .models.transformers.conditioning_cinedub import CineDubConditions


def make_test_video(
    path: str | os.PathLike,
    seconds: float = 2.0,
    fps: float = 25,
    size: tuple[int, int] = (160, 96),
    audio: bool = True,
    variable_frame_rate: bool = False,
    pix_fmt: str = "yuv420p",
    seed: int = 0,
) -> Path:
    """Write an H.264 (+ AAC tone) mp4 whose frame k shows a bar at a position set by k, so frames can be told apart.

    With `variable_frame_rate`, frame intervals alternate between 0.5x and 1.5x the nominal period.
    """
    import av

    path = Path(path)
    width, height = size
    rng = np.random.default_rng(seed)
    background = rng.integers(0, 80, size=(height, width, 3), dtype=np.uint8)
    time_base = 1 / (2 * Fraction(fps).limit_denominator(1000))  # exact for both the CFR and the VFR steps
    with av.open(str(path), "w", format="mp4") as container:
        video = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
        video.width, video.height, video.pix_fmt = width, height, pix_fmt
        video.time_base = video.codec_context.time_base = time_base  # timestamps kept as given (VFR too)
        video.codec_context.thread_count = 1
        sound = None
        if audio:
            sound = container.add_stream("aac", rate=16000, layout="mono")
        t, k = 0.0, 0
        while t < seconds - 1e-9:
            image = background.copy()
            image[:, (k * 7) % width] = 255  # a moving bright column identifies the frame
            frame = av.VideoFrame.from_ndarray(image, format="rgb24").reformat(format=pix_fmt)
            frame.pts, frame.time_base = int(round(t / time_base)), time_base
            container.mux(video.encode(frame))
            step = (0.5 if k % 2 == 0 else 1.5) / fps if variable_frame_rate else 1 / fps
            t, k = t + step, k + 1
        container.mux(video.encode(None))
        if sound is not None:
            from .media import encode_audio

            tone = (0.2 * np.sin(2 * np.pi * 440 * np.arange(int(seconds * 16000)) / 16000)).astype(np.float32)
            encode_audio(container, sound, tone, 16000)
    return path


def bright_column(image: np.ndarray) -> int:
    """The x of the bar `make_test_video` draws: which frame this is (k * 7 mod width)."""
    return int(np.argmax(image.astype(int).sum(axis=(0, 2))))


TINY_SIZES = dict(
    text_width=16,
    audio_text_width=16,
    clip_width=32,
    clip_image_size=32,
    sync_width=24,
    sync_image_size=32,
    dit_width=64,
    dit_layers=2,
    dit_heads=1,
    cond_dim=32,
    latent_channels=4,
    vae_width=8,
    vae_multiples=(1, 2, 2),
)

# A random HiFi-GAN of the universal one's layout (80 mels in, 256 samples a frame at 22.05 kHz), 13 k parameters.
TINY_HIFIGAN_CONFIG = dict(
    model_in_dim=80,
    sampling_rate=22050,
    upsample_initial_channel=16,
    upsample_rates=[8, 8, 4],
    upsample_kernel_sizes=[16, 16, 8],
    resblock_kernel_sizes=[3],
    resblock_dilation_sizes=[[1, 3]],
    normalize_before=False,
)


def tiny_pipeline(
    seed: int = 0,
    *,
    tokenizer=None,
    crop: str = "center_crop",
    mel: bool = False,
    transcript_position_embedding: bool = False,
    transcript_max_length: int = 196,
    **sizes,
):
    """A `CineDubPipeline` with all seven components small and randomly initialised, built offline in seconds.

    Real classes throughout (AutoencoderOobleck with the released 640-sample hop, CineDubTransformer1DModel, the
    released scheduler, T5Gemma and T5 encoders, a CLIP image tower and a Synchformer tower); it generates the same
    10 s window as the released model. Random weights make noise, not speech. `sizes` override `TINY_SIZES` (one
    encoder layer each; the CLIP projection is `cond_dim` wide, as the released conditioner needs); `tokenizer`
    (default: byte-level ByT5) serves both text encoders. With `mel`, the VAE is a tiny `CineDubMelAutoencoder` (the
    same 640-sample hop) and the pipeline has a tiny random `SpeechT5HifiGan` vocoder (`TINY_HIFIGAN_CONFIG`).
    `transcript_position_embedding` and `transcript_max_length` are the transformer's options of those names (the
    released model: off, 196 tokens).
    """
    import torch
    from diffusers import AutoencoderOobleck, CosineDPMSolverMultistepScheduler
    from transformers import (
        ByT5Tokenizer,
        CLIPVisionConfig,
        CLIPVisionModelWithProjection,
        T5Config,
        T5EncoderModel,
        T5GemmaConfig,
        T5GemmaEncoderModel,
    )
    from transformers.models.t5gemma.configuration_t5gemma import T5GemmaModuleConfig

    from .models.autoencoders.autoencoder_cinedub import legacy_weight_norm
    from .models.synchformer import SynchformerVisionModel
    from .models.transformers.transformer_cinedub import CineDubTransformer1DModel
    from .pipelines.pipeline_cinedub import CineDubPipeline, released_scheduler_config

    unknown = set(sizes) - set(TINY_SIZES)
    if unknown:
        raise ValueError(f"unknown sizes {sorted(unknown)}; choose from {sorted(TINY_SIZES)}")
    z = {**TINY_SIZES, **sizes}
    torch.manual_seed(seed)
    tokenizer = tokenizer if tokenizer is not None else ByT5Tokenizer()
    vocab = len(tokenizer)
    gemma = T5GemmaModuleConfig(
        hidden_size=z["text_width"],
        intermediate_size=2 * z["text_width"],
        num_hidden_layers=1,
        num_attention_heads=2,
        num_key_value_heads=1,
        head_dim=z["text_width"] // 2,
        vocab_size=vocab,
    )
    text_encoder = T5GemmaEncoderModel(
        T5GemmaConfig(encoder=gemma, decoder=gemma.to_dict(), is_encoder_decoder=False, vocab_size=vocab)
    )
    width = z["audio_text_width"]
    t5 = T5Config(
        d_model=width,
        d_kv=width // 2,
        d_ff=2 * width,
        num_layers=1,
        num_heads=2,
        vocab_size=vocab,
        feed_forward_proj="gated-gelu",
    )
    audio_text_encoder = T5EncoderModel(t5)
    clip = CLIPVisionConfig(
        hidden_size=z["clip_width"],
        intermediate_size=2 * z["clip_width"],
        num_hidden_layers=1,
        num_attention_heads=2,
        image_size=z["clip_image_size"],
        patch_size=16,
        projection_dim=z["cond_dim"],
        hidden_act="quick_gelu",
    )
    image_encoder = CLIPVisionModelWithProjection(clip)
    video_encoder = SynchformerVisionModel(
        image_size=z["sync_image_size"], patch_size=16, embed_dim=z["sync_width"], num_layers=1, num_attention_heads=2
    )
    transformer = CineDubTransformer1DModel(
        in_channels=z["latent_channels"],
        embed_dim=z["dit_width"],
        num_layers=z["dit_layers"],
        num_attention_heads=z["dit_heads"],
        cond_dim=z["cond_dim"],
        audio_prompt_embed_dim=z["audio_text_width"],
        transcript_embed_dim=z["text_width"],
        clip_embed_dim=z["cond_dim"],
        sync_embed_dim=z["sync_width"],
        transcript_position_embedding=transcript_position_embedding,
        transcript_max_length=transcript_max_length,
    )
    if mel:
        from transformers import SpeechT5HifiGan, SpeechT5HifiGanConfig

        from .models.autoencoders.autoencoder_mel import CineDubMelAutoencoder

        vae = CineDubMelAutoencoder(latent_channels=z["latent_channels"], hidden_channels=z["vae_width"], num_blocks=1)
        vocoder = SpeechT5HifiGan(SpeechT5HifiGanConfig(**TINY_HIFIGAN_CONFIG)).eval()
    else:
        vocoder = None
        with legacy_weight_norm():
            vae = AutoencoderOobleck(
                encoder_hidden_size=2 * z["latent_channels"],
                downsampling_ratios=[4, 8, 20],
                channel_multiples=list(z["vae_multiples"]),
                decoder_channels=z["vae_width"],
                decoder_input_channels=z["latent_channels"],
                audio_channels=1,
                sampling_rate=16000,
            )
    pipe = CineDubPipeline(
        vae=vae.eval(),
        transformer=transformer.eval(),
        scheduler=CosineDPMSolverMultistepScheduler(**released_scheduler_config()),
        text_encoder=text_encoder.eval(),
        tokenizer=tokenizer,
        audio_text_encoder=audio_text_encoder.eval(),
        audio_tokenizer=tokenizer,
        image_encoder=image_encoder.eval(),
        video_encoder=video_encoder.eval(),
        vocoder=vocoder,
        crop=crop,
    )
    return pipe


def relative_error(actual: torch.Tensor, expected: torch.Tensor) -> float:
    """max |actual - expected| / max |expected| (the fixture README's measure)."""
    return ((actual.double() - expected.double()).abs().max() / expected.double().abs().max().clamp_min(1e-30)).item()


# ----------------------------------------------------------------------------------------------------------------------
# The golden cases A and B (tests/fixtures/official_tiny)
# ----------------------------------------------------------------------------------------------------------------------

# Widths of the tiny encoders the fixture's checkpoint was built with (their configs say so too).
TINY_T5_WIDTH, TINY_T5GEMMA_WIDTH = 24, 40


def ode_sampler() -> EDMDPMSolverMultistepScheduler:
    """The released sampler's deterministic equivalent (k-diffusion's sample_dpmpp_2m on the same sigmas)."""
    from diffusers import EDMDPMSolverMultistepScheduler

    from .pipelines.pipeline_cinedub import released_ode_scheduler_config

    return EDMDPMSolverMultistepScheduler(**released_ode_scheduler_config())


AUDIO_PROMPT_NULL = [False, True, False]  # row 1 text_prompt is "clean speech"
TRANSCRIPT_NULL = [True, False, False]  # row 0 trans_cap is "none_speech"


def _full_batch(sub_batch: torch.Tensor, is_null: list[bool]) -> torch.Tensor:
    """Scatter the encoder sub-batch (only the rows that were encoded) into a full batch; null rows are zero."""
    import torch

    full = torch.zeros(len(is_null), *sub_batch.shape[1:], dtype=sub_batch.dtype)
    full[[i for i, null in enumerate(is_null) if not null]] = sub_batch
    return full


def golden_inputs(golden, golden_meta, case: str) -> dict:
    """The fixture's raw encoder outputs and features of one case (row 1's requested mask range applied)."""
    from .models.transformers.conditioning_cinedub import zero_time_ranges
    from .validation import CLIP_RATE, SYNC_RATE

    ranges = golden_meta["mask_ranges_snapped"]
    clip = [golden[f"inputs.clip_raw.{i}"] for i in range(3)]
    sync = [golden[f"inputs.sync_raw.{i}"] for i in range(3)]
    clip[1], sync[1] = zero_time_ranges(clip[1], ranges, CLIP_RATE), zero_time_ranges(sync[1], ranges, SYNC_RATE)
    return dict(
        audio_prompt_embeds=_full_batch(golden[f"cond{case}.t5.last_hidden_state_fp16_as_fp32"], AUDIO_PROMPT_NULL),
        audio_prompt_attention_mask=_full_batch(golden[f"cond{case}.t5.attention_mask"], AUDIO_PROMPT_NULL),
        transcript_embeds=_full_batch(golden[f"cond{case}.gemma.last_hidden_state_bf16_as_fp32"], TRANSCRIPT_NULL),
        transcript_attention_mask=_full_batch(golden[f"cond{case}.gemma.attention_mask"], TRANSCRIPT_NULL),
        clip_embeds=clip,
        sync_embeds=sync,
    )


def embed_golden_case(transformer, golden, golden_meta, case: str, reference_latents=None):
    """Feed the fixture's raw inputs of one case through `embed_conditions`."""
    import torch

    seconds_total = torch.tensor([row["seconds_total"] for row in golden_meta["metadata"][case]])
    return transformer.embed_conditions(
        **golden_inputs(golden, golden_meta, case),
        seconds_start=torch.zeros(3),
        seconds_total=seconds_total,
        reference_latents=reference_latents,
        audio_prompt_is_null=torch.tensor(AUDIO_PROMPT_NULL),
        transcript_is_null=torch.tensor(TRANSCRIPT_NULL),
    )


def golden_conditions(golden, case: str) -> CineDubConditions:
    """The conditioning inputs exactly as the released conditioners handed them to the DiT."""
    from .models.transformers.conditioning_cinedub import CineDubConditions

    return CineDubConditions(
        audio_context=golden[f"cond{case}.inputs.cross_attn_cond"],
        transcript_context=golden[f"cond{case}.inputs.add_cross_attn_cond"],
        global_embeds=golden[f"cond{case}.inputs.global_cond"],
        sync_embeds=golden[f"cond{case}.inputs.additional_cond"],
        reference_latents=golden.get(f"cond{case}.inputs.prepend_cond"),
    )


# ----------------------------------------------------------------------------------------------------------------------
# The released model: its configuration and its checkpoint's key table (OFFICIAL_REFERENCE.md section 3)
# ----------------------------------------------------------------------------------------------------------------------

# The released model_config.json, reconstructed from the reference.
RELEASED_CONFIG = {
    "model_type": "diffusion_cond",
    "sample_size": 160000,
    "sample_rate": 16000,
    "audio_channels": 1,
    "model": {
        "pretransform": {
            "type": "autoencoder",
            "iterate_batch": True,
            "config": {
                "encoder": {
                    "type": "oobleck",
                    "config": {
                        "in_channels": 1,
                        "channels": 128,
                        "c_mults": [1, 2, 4, 8, 16],
                        "strides": [2, 2, 4, 4, 10],
                        "latent_dim": 128,
                        "use_snake": True,
                    },
                },
                "decoder": {
                    "type": "oobleck",
                    "config": {
                        "out_channels": 1,
                        "channels": 128,
                        "c_mults": [1, 2, 4, 8, 16],
                        "strides": [2, 2, 4, 4, 10],
                        "latent_dim": 64,
                        "use_snake": True,
                        "final_tanh": False,
                    },
                },
                "bottleneck": {"type": "vae"},
                "latent_dim": 64,
                "downsampling_ratio": 640,
                "io_channels": 1,
            },
        },
        "conditioning": {
            "configs": [
                {
                    "id": "text_prompt",
                    "type": "t5",
                    "config": {
                        "t5_model_name": "google/flan-t5-base",
                        "max_length": 128,
                        "option": True,
                        "clean_speech_embedding": True,
                        "per_sample_routing": True,
                    },
                },
                {"id": "seconds_start", "type": "number", "config": {"min_val": 0, "max_val": 512}},
                {"id": "seconds_total", "type": "number", "config": {"min_val": 0, "max_val": 512}},
                {
                    "id": "clip_feature",
                    "type": "post_process",
                    "config": {
                        "use_learnable_mask": True,
                        "frame_per_second": 8,
                        "feature_dim": 1024,
                        "use_abs_pos_emb": True,
                        "max_duration": 10,
                        "option": True,
                    },
                },
                {
                    "id": "sync_feature",
                    "type": "post_process",
                    "config": {
                        "use_learnable_mask": True,
                        "frame_per_second": 24,
                        "target_per_second": 25,
                        "feature_dim": 768,
                        "max_duration": 10,
                    },
                },
                {
                    "id": "trans_cap",
                    "type": "gemma_t5",
                    "config": {
                        "model_name": "google/t5gemma-ml-ml-ul2",
                        "max_length": 196,
                        "non_speech_embedding": True,
                        "per_sample_routing": True,
                    },
                },
                {
                    "id": "audio_prompt",
                    "type": "pretransform",
                    "config": {"sample_rate": 16000, "use_model_pretransform": True, "output_dim": 64, "option": True},
                },
            ],
            "cond_dim": 1024,
        },
        "diffusion": {
            "cross_attention_cond_ids": ["clip_feature", "text_prompt", "seconds_start", "seconds_total"],
            "add_cross_attention_cond_ids": ["trans_cap"],
            "global_cond_ids": ["seconds_start", "seconds_total"],
            "additional_cond_ids": ["sync_feature"],
            "prepend_cond_ids": ["audio_prompt"],
            "type": "dit",
            "config": {
                "io_channels": 64,
                "embed_dim": 1536,
                "depth": 24,
                "num_heads": 24,
                "cond_token_dim": 1024,
                "global_cond_dim": 2048,
                "additional_cond_dim": 1024,
                "prepend_cond_dim": 64,
                "project_cond_tokens": True,
                "project_additional_tokens": True,
                "transformer_type": "continuous_transformer",
            },
        },
        "io_channels": 64,
    },
}

_D, _COND, _FF = 1536, 1024, 6144  # the DiT's width, the conditioners' width, the feed-forward width


def released_dit_table() -> dict[str, tuple]:
    """Section 3, "DiT, prefix model.model." (raw keys carry `diffusion.`)."""
    table = {
        "timestep_features.weight": (128, 1),
        "to_timestep_embed.0.weight": (_D, 256),
        "to_timestep_embed.0.bias": (_D,),
        "to_timestep_embed.2.weight": (_D, _D),
        "to_timestep_embed.2.bias": (_D,),
        "to_cond_embed.0.weight": (_D, 1024),
        "to_cond_embed.2.weight": (_D, _D),
        "to_add_cond_embed.0.weight": (_D, 1024),
        "to_add_cond_embed.2.weight": (_D, _D),
        "to_global_embed.0.weight": (_D, 2048),
        "to_global_embed.2.weight": (_D, _D),
        "to_additional_embed.0.weight": (_D, 1024),
        "to_additional_embed.2.weight": (_D, _D),
        "to_prepend_embed.0.weight": (_D, 64),
        "to_prepend_embed.2.weight": (_D, _D),
        "preprocess_conv.weight": (64, 64, 1),
        "postprocess_conv.weight": (64, 64, 1),
        "transformer.project_in.weight": (_D, 64),
        "transformer.project_out.weight": (64, _D),
        "transformer.rotary_pos_emb.inv_freq": (16,),
        "transformer.global_cond_embedder.0.weight": (_D, _D),
        "transformer.global_cond_embedder.0.bias": (_D,),
        "transformer.global_cond_embedder.2.weight": (9216, _D),
        "transformer.global_cond_embedder.2.bias": (9216,),
    }
    for i in range(24):
        layer = f"transformer.layers.{i}."
        table[layer + "to_scale_shift_gate"] = (9216,)
        for norm in ("pre_norm", "cross_attend_norm", "add_cross_attend_norm", "ff_norm"):
            table[f"{layer}{norm}.gamma"] = (_D,)
            table[f"{layer}{norm}.beta"] = (_D,)
        table[layer + "self_attn.to_qkv.weight"] = (4608, _D)
        table[layer + "self_attn.to_out.weight"] = (_D, _D)
        for attn in ("cross_attn", "add_cross_attn"):
            table[f"{layer}{attn}.to_q.weight"] = (_D, _D)
            table[f"{layer}{attn}.to_kv.weight"] = (3072, _D)
            table[f"{layer}{attn}.to_out.weight"] = (_D, _D)
        table[layer + "ff.ff.0.proj.weight"], table[layer + "ff.ff.0.proj.bias"] = (12288, _D), (12288,)
        table[layer + "ff.ff.2.weight"], table[layer + "ff.ff.2.bias"] = (_D, _FF), (_D,)
    return {"diffusion.model.model." + k: v for k, v in table.items()}


def released_conditioner_table() -> dict[str, tuple]:
    """Section 3, "Conditioners, prefix conditioner.conditioners."."""
    table = {
        "text_prompt.clean_speech_embedding": (1, 1, _COND),
        "text_prompt.proj_out.weight": (_COND, 768),
        "text_prompt.proj_out.bias": (_COND,),
        "trans_cap.non_speech_embedding": (1, 1, _COND),
        "trans_cap.proj_out.weight": (_COND, 1152),
        "trans_cap.proj_out.bias": (_COND,),
        "clip_feature.mask_token": (1, _COND),
        "clip_feature.abs_pos_emb.emb.weight": (80, _COND),
        "sync_feature.mask_token": (1, 768),
        "sync_feature.proj_out.weight": (_COND, 768),
        "sync_feature.proj_out.bias": (_COND,),
    }
    for which in ("start", "total"):
        table[f"seconds_{which}.embedder.embedding.0.weights"] = (128,)
        table[f"seconds_{which}.embedder.embedding.1.weight"] = (_COND, 257)
        table[f"seconds_{which}.embedder.embedding.1.bias"] = (_COND,)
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
