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


def tiny_pipeline(seed: int = 0):
    """A `CineDubPipeline` with all seven components tiny and randomly initialised, built offline in seconds.

    Real classes throughout (AutoencoderOobleck with the released 640-sample hop, CineDubTransformer1DModel, the
    released scheduler, T5Gemma and T5 encoders with byte-level tokenizers, a CLIP image tower and a Synchformer
    tower); it generates the same 10 s window as the released model. Random weights make noise, not speech.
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

    from .models.synchformer import SynchformerVisionModel
    from .models.transformer_cinedub import CineDubTransformer1DModel
    from .pipelines.pipeline_cinedub import CineDubPipeline, released_scheduler_config

    torch.manual_seed(seed)
    vocab = len(ByT5Tokenizer())
    gemma = T5GemmaModuleConfig(
        hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2, num_key_value_heads=1,
        head_dim=8, vocab_size=vocab,
    )  # fmt: skip
    text_encoder = T5GemmaEncoderModel(
        T5GemmaConfig(encoder=gemma, decoder=gemma.to_dict(), is_encoder_decoder=False, vocab_size=vocab)
    )
    audio_text_encoder = T5EncoderModel(
        T5Config(
            d_model=16, d_kv=8, d_ff=32, num_layers=1, num_heads=2, vocab_size=vocab, feed_forward_proj="gated-gelu"
        )
    )
    image_encoder = CLIPVisionModelWithProjection(
        CLIPVisionConfig(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=1,
            num_attention_heads=2,
            image_size=32,
            patch_size=16,
            projection_dim=32,
            hidden_act="quick_gelu",
        )  # fmt: skip
    )
    video_encoder = SynchformerVisionModel(
        image_size=32, patch_size=16, embed_dim=24, num_layers=1, num_attention_heads=2
    )
    transformer = CineDubTransformer1DModel(
        in_channels=4, embed_dim=64, num_layers=2, num_attention_heads=1, cond_dim=32, audio_prompt_embed_dim=16,
        transcript_embed_dim=16, clip_embed_dim=32, sync_embed_dim=24,
    )  # fmt: skip
    vae = AutoencoderOobleck(
        encoder_hidden_size=8, downsampling_ratios=[4, 8, 20], channel_multiples=[1, 2, 2], decoder_channels=8,
        decoder_input_channels=4, audio_channels=1, sampling_rate=16000,
    )  # fmt: skip
    pipe = CineDubPipeline(
        vae=vae.eval(),
        transformer=transformer.eval(),
        scheduler=CosineDPMSolverMultistepScheduler(**released_scheduler_config()),
        text_encoder=text_encoder.eval(),
        tokenizer=ByT5Tokenizer(),
        audio_text_encoder=audio_text_encoder.eval(),
        audio_tokenizer=ByT5Tokenizer(),
        image_encoder=image_encoder.eval(),
        video_encoder=video_encoder.eval(),
    )
    return pipe
