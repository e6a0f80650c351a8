"""Helpers for smoke tests and demos: small generated media (and, later, a tiny random pipeline)."""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import av
import numpy as np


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
    text_width=16, audio_text_width=16, clip_width=32, clip_image_size=32, sync_width=24, sync_image_size=32,
    dit_width=64, dit_layers=2, dit_heads=1, cond_dim=32, latent_channels=4, vae_width=8, vae_multiples=(1, 2, 2),
)  # fmt: skip


def tiny_pipeline(seed: int = 0, *, tokenizer=None, crop: str = "center_crop", **sizes):
    """A `CineDubPipeline` with all seven components small and randomly initialised, built offline in seconds.

    Real classes throughout (AutoencoderOobleck with the released 640-sample hop, CineDubTransformer1DModel, the
    released scheduler, T5Gemma and T5 encoders, a CLIP image tower and a Synchformer tower); it generates the same
    10 s window as the released model. Random weights make noise, not speech. `sizes` override `TINY_SIZES` (one
    encoder layer each; the CLIP projection is `cond_dim` wide, as the released conditioner needs); `tokenizer`
    (default: byte-level ByT5) serves both text encoders.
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
        hidden_size=z["text_width"], intermediate_size=2 * z["text_width"], num_hidden_layers=1, num_attention_heads=2,
        num_key_value_heads=1, head_dim=z["text_width"] // 2, vocab_size=vocab,
    )  # fmt: skip
    text_encoder = T5GemmaEncoderModel(
        T5GemmaConfig(encoder=gemma, decoder=gemma.to_dict(), is_encoder_decoder=False, vocab_size=vocab)
    )
    width = z["audio_text_width"]
    t5 = T5Config(d_model=width, d_kv=width // 2, d_ff=2 * width, num_layers=1, num_heads=2, vocab_size=vocab,
                  feed_forward_proj="gated-gelu")  # fmt: skip
    audio_text_encoder = T5EncoderModel(t5)
    clip = CLIPVisionConfig(
        hidden_size=z["clip_width"], intermediate_size=2 * z["clip_width"], num_hidden_layers=1, num_attention_heads=2,
        image_size=z["clip_image_size"], patch_size=16, projection_dim=z["cond_dim"], hidden_act="quick_gelu",
    )  # fmt: skip
    image_encoder = CLIPVisionModelWithProjection(clip)
    video_encoder = SynchformerVisionModel(
        image_size=z["sync_image_size"], patch_size=16, embed_dim=z["sync_width"], num_layers=1, num_attention_heads=2
    )
    transformer = CineDubTransformer1DModel(
        in_channels=z["latent_channels"], embed_dim=z["dit_width"], num_layers=z["dit_layers"],
        num_attention_heads=z["dit_heads"], cond_dim=z["cond_dim"], audio_prompt_embed_dim=z["audio_text_width"],
        transcript_embed_dim=z["text_width"], clip_embed_dim=z["cond_dim"], sync_embed_dim=z["sync_width"],
    )  # fmt: skip
    with legacy_weight_norm():
        vae = AutoencoderOobleck(
            encoder_hidden_size=2 * z["latent_channels"], downsampling_ratios=[4, 8, 20],
            channel_multiples=list(z["vae_multiples"]), decoder_channels=z["vae_width"],
            decoder_input_channels=z["latent_channels"], audio_channels=1, sampling_rate=16000,
        )  # fmt: skip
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
        crop=crop,
    )
    return pipe
