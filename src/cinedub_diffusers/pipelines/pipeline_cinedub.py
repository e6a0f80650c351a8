# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""CineDubPipeline: a video (or its features), a semantic-bundled transcript and/or a sound prompt in, audio out."""

from __future__ import annotations

import copy
import inspect
import math
import os
import warnings
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch
import torch.nn.functional as F
from diffusers import AutoencoderOobleck, DiffusionPipeline
from diffusers.callbacks import MultiPipelineCallbacks, PipelineCallback
from diffusers.models.autoencoders.autoencoder_oobleck import OobleckDiagonalGaussianDistribution
from diffusers.utils import logging, replace_example_docstring
from diffusers.utils.torch_utils import randn_tensor
from transformers import SpeechT5HifiGan

from ..feature_cache import FeatureCache, encoder_fingerprint
from ..loaders import CineDubLoraLoaderMixin
from ..media import probed_duration, read_frames, video_frame_rate
from ..models.autoencoders.autoencoder_mel import CineDubMelAutoencoder
from ..models.hifigan import hifigan_reach
from ..models.synchformer import SynchformerVisionModel
from ..models.transformers.conditioning_cinedub import CineDubConditions
from ..models.transformers.transformer_cinedub import CineDubTransformer1DModel
from ..reference_audio import pack_multi, pack_single
from ..transcript import BundledTranscript, has_timed_segments, is_no_sound_prompt, is_no_transcript
from ..validation import resolve_task
from ..video_processor import (
    check_crop,
    clip_pixel_values,
    resize_for_clip,
    resize_for_synchformer,
    synchformer_pixel_values,
)
from .pipeline_output import CineDubPipelineOutput

logger = logging.get_logger(__name__)

DEFAULT_GUIDANCE = {"v2a": 2.5, "v2s": 7.0, "v2sa": 7.0}  # the released per-task defaults
CONDITION_TENSORS = ("audio_context", "transcript_context", "global_embeds", "sync_embeds")
SYNCHFORMER_SEGMENTS_PER_PASS = 8  # segments are independent: encoded in chunks (progress, bounded memory)
CLIP_FRAMES_PER_PASS = 16

EXAMPLE_DOC_STRING = """
    Examples:
        ```py
        >>> import soundfile as sf
        >>> import torch
        >>> from cinedub_diffusers import CineDubPipeline

        >>> pipe = CineDubPipeline.from_pretrained("./cinedub-diffusers")  # `cinedub convert` writes this folder
        >>> output = pipe(
        ...     video="scene.mp4",
        ...     transcript="A woman says angrily: <S>You're late!<E> A man replies: <S>Traffic.<E>",
        ...     reference_audio=["woman.wav", "man.wav"],  # optional: the two voices to clone
        ...     generator=torch.Generator().manual_seed(0),
        ... )
        >>> sf.write("scene.wav", output.audios[0, 0], output.sample_rate)
        ```
"""


def is_guidance_scale(value) -> bool:
    """Whether `value` is a classifier-free guidance scale: a finite number >= 0 (1 = no guidance), not a bool."""
    return not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value) and value >= 0


def check_default_guidance(default_guidance: dict[str, float] | None) -> None:
    """Refuse a `default_guidance` with a task other than v2a / v2s / v2sa or a scale that is not a number >= 0."""
    if default_guidance is None:
        return
    if not isinstance(default_guidance, dict):
        raise ValueError(f"`default_guidance` must be a dict by task, e.g. {{'v2s': 1.0}}, got {default_guidance!r}")
    for task, scale in default_guidance.items():
        if task not in DEFAULT_GUIDANCE:
            raise ValueError(f"`default_guidance`: unknown task {task!r}; the tasks are {sorted(DEFAULT_GUIDANCE)}")
        if not is_guidance_scale(scale):
            raise ValueError(f"`default_guidance[{task!r}]` must be a number >= 0 (1 = no guidance), got {scale!r}")


def released_scheduler_config() -> dict:
    """The released sampler: DPM-Solver++(2M) SDE, v-objective, sigma 1000 -> 0.03 log-linear, final sigma 0
    (`CosineDPMSolverMultistepScheduler(**released_scheduler_config())`)."""
    return {
        "sigma_min": 0.03,
        "sigma_max": 1000.0,
        "sigma_data": 1.0,
        "sigma_schedule": "exponential",
        "solver_order": 2,
        "prediction_type": "v_prediction",
        "solver_type": "midpoint",
        "final_sigmas_type": "zero",
    }


def released_ode_scheduler_config() -> dict:
    """The released sampler's deterministic equivalent, k-diffusion's `sample_dpmpp_2m` on the same sigmas
    (`EDMDPMSolverMultistepScheduler(**released_ode_scheduler_config())`; the golden sampling run is made with it)."""
    return {
        "sigma_min": 0.03,
        "sigma_max": 1000.0,
        "sigma_data": 1.0,
        "sigma_schedule": "exponential",
        "prediction_type": "v_prediction",
        "algorithm_type": "dpmsolver++",
        "solver_order": 2,
        "final_sigmas_type": "zero",
    }


# The model's noise schedule in the terms of diffusers' discrete (alphas_cumprod) schedulers: the continuous cosine
# schedule (alpha = cos(pi t / 2)), v-prediction, and no clipping of the predicted sample (audio latents are unbounded).
VP_SCHEDULER_OVERRIDES = {
    "beta_schedule": "squaredcos_cap_v2",
    "prediction_type": "v_prediction",
    "clip_sample": False,
    "thresholding": False,
}


def vp_scheduler(scheduler):
    """`scheduler`, or the same class rebuilt for the model's schedule where its config left a key of
    `VP_SCHEDULER_OVERRIDES` (or a "leading" `timestep_spacing`) at the class default.

    `XScheduler.from_config(pipe.scheduler.config)` carries over `prediction_type="v_prediction"` but not the schedule:
    the released sampler is parameterised by sigmas, so a discrete scheduler (DDPM, DDIM, PNDM, Euler, ...) falls back
    to its default linear betas (sigma_max 157 instead of 1000), and DDPM/DDIM clip the sample to [-1, 1] (0.2 of the
    right scale). Keys the caller set are kept (diffusers records the defaulted ones in `_use_default_values`);
    "trailing" spacing replaces a default "leading" so that the first step starts at full noise.
    """
    config = getattr(scheduler, "config", None)
    defaulted = set(getattr(config, "_use_default_values", None) or ())
    parameters = inspect.signature(type(scheduler).__init__).parameters
    fixes = {k: v for k, v in VP_SCHEDULER_OVERRIDES.items() if k in parameters}
    if "timestep_spacing" in parameters and parameters["timestep_spacing"].default == "leading":
        fixes["timestep_spacing"] = "trailing"
    fixes = {k: v for k, v in fixes.items() if k in defaulted and config.get(k) != v}
    if not fixes:
        return scheduler
    kept = {k: v for k, v in config.items() if k != "_use_default_values" and k not in defaulted}
    return type(scheduler).from_config({**kept, **fixes})


def model_time(sigma: torch.Tensor) -> torch.Tensor:
    """The transformer's continuous time `t = atan(sigma) * 2 / pi` (k-diffusion's VE sigma), float32."""
    return torch.atan(torch.as_tensor(sigma, dtype=torch.float32)) * 2 / math.pi


def _rows(value, batch_size: int, name: str) -> list:
    """A scalar/str/None for every row, or a list with one entry per row."""
    if isinstance(value, list | tuple):
        if len(value) != batch_size:
            raise ValueError(f"`{name}` has {len(value)} entries but the batch has {batch_size} rows")
        return list(value)
    return [value] * batch_size


def _has_text(value, is_sentinel: Callable[[str | None], bool]) -> bool:
    return not is_sentinel(value) if value is None or isinstance(value, str) else True


def _select(value, rows: list[int]):
    """Rows of a batched tensor or a per-row list; None stays None."""
    if value is None:
        return None
    return value[rows] if isinstance(value, torch.Tensor) else [value[i] for i in rows]


class CineDubPipeline(DiffusionPipeline, CineDubLoraLoaderMixin):
    r"""Dub a video: sound effects (v2a), speech from a semantic-bundled transcript (v2s), or both (v2sa).

    Components:
        vae (`AutoencoderOobleck` or `CineDubMelAutoencoder`): 16 kHz mono VAE; the waveform VAE decodes to audio,
            the mel autoencoder to HiFi-GAN's log mel, which the `vocoder` turns into audio.
        transformer (`CineDubTransformer1DModel`): the DiT with its condition embedder.
        scheduler: any diffusers scheduler; the released sampler is `CosineDPMSolverMultistepScheduler`. Swap it the
            diffusers way, `pipe.scheduler = XScheduler.from_config(pipe.scheduler.config)`: a discrete scheduler whose
            config leaves the schedule at its class defaults is rebuilt for the model's (`vp_scheduler`).
        text_encoder / tokenizer: T5Gemma encoder for the transcript.
        audio_text_encoder / audio_tokenizer: flan-T5 encoder for the sound prompt.
        image_encoder / video_encoder: CLIP and Synchformer towers (optional when features are passed).
        vocoder (`SpeechT5HifiGan`, *optional*): the log-mel vocoder a `CineDubMelAutoencoder` needs (as AudioLDM's
            `vocoder`; `UniversalHifiGan.from_wheel()`); a component rather than part of the VAE, so that a bundled
            model can name it and leave its 56 MB out (`models.hifigan.UniversalHifiGan`).
        crop (`str`): how video frames reach the Synchformer unless a call says otherwise: "center_crop" (released)
            or "pad" (letterbox; for models trained on it, such as `synth-tiny`). Saved in `model_index.json`.
        default_guidance (`dict[str, float]`, *optional*): the classifier-free guidance a call uses when it gives
            none, by task ("v2a", "v2s", "v2sa"); tasks it leaves out (all, by default) take the released 2.5 / 7.0 /
            7.0. Saved in `model_index.json`, for a model scored at another scale (`learning_synth --guidance_scale`).
    """

    _offload_seq = "video_encoder->image_encoder->text_encoder->audio_text_encoder->transformer->vae->vocoder"
    _optional_components = [
        "text_encoder",
        "tokenizer",
        "audio_text_encoder",
        "audio_tokenizer",
        "image_encoder",
        "video_encoder",
        "vocoder",
    ]
    _callback_tensor_inputs = ["latents", *CONDITION_TENSORS]

    def __setattr__(self, name: str, value) -> None:
        if name == "scheduler" and value is not None:  # `pipe.scheduler = X.from_config(...)` and register_modules
            value = vp_scheduler(value)
        super().__setattr__(name, value)

    def __init__(
        self,
        vae: AutoencoderOobleck | CineDubMelAutoencoder,
        transformer: CineDubTransformer1DModel,
        scheduler,
        text_encoder=None,
        tokenizer=None,
        audio_text_encoder=None,
        audio_tokenizer=None,
        image_encoder=None,
        video_encoder: SynchformerVisionModel | None = None,
        vocoder: SpeechT5HifiGan | None = None,
        crop: str = "center_crop",
        default_guidance: dict[str, float] | None = None,
    ):
        super().__init__()
        check_crop(crop)
        check_default_guidance(default_guidance)
        self.register_modules(
            vae=vae,
            transformer=transformer,
            scheduler=scheduler,
            text_encoder=text_encoder,
            tokenizer=tokenizer,
            audio_text_encoder=audio_text_encoder,
            audio_tokenizer=audio_tokenizer,
            image_encoder=image_encoder,
            video_encoder=video_encoder,
            vocoder=vocoder,
        )
        self.register_to_config(crop=crop, default_guidance=default_guidance)

    @property
    def model_cpu_offload_seq(self) -> str:
        """The components in the order a call uses them (diffusers' CPU offload); the vocoder, after the VAE, only
        where the pipeline has one."""
        if getattr(self, "vocoder", None) is None:
            return self._offload_seq.removesuffix("->vocoder")
        return self._offload_seq

    @property
    def decodes_mel(self) -> bool:
        """Whether the VAE decodes to a log mel for the `vocoder` (a `CineDubMelAutoencoder`), not to audio."""
        return hasattr(self.vae, "mel_to_waveform")

    @classmethod
    def from_pipe(cls, pipeline: CineDubPipeline, **kwargs) -> CineDubPipeline:
        r"""A pipeline of this class (e.g. `CineDubLongFormPipeline.from_pipe(pipe)`) over `pipeline`'s components,
        shared (not copied), with its `crop` and progress bar settings; `kwargs` may replace components or `crop`.

        Unlike diffusers' `DiffusionPipeline.from_pipe`, every component keeps its dtype unless `torch_dtype` is given
        (diffusers casts them all to `torch_dtype`, float32 by default, which would undo a bfloat16 pipeline).
        """
        if kwargs.get("torch_dtype") is not None or kwargs.get("dtype") is not None:
            return super().from_pipe(pipeline, **kwargs)
        kwargs.pop("torch_dtype", None), kwargs.pop("dtype", None)
        crop = kwargs.pop("crop", pipeline.default_crop(None))
        guidance = kwargs.pop("default_guidance", getattr(pipeline.config, "default_guidance", None))
        unknown = sorted(set(kwargs) - set(pipeline.components))
        if unknown:
            raise ValueError(
                f"`from_pipe`: {unknown} are not components of {cls.__name__}: {sorted(pipeline.components)}"
            )
        new = cls(**{**pipeline.components, **kwargs}, crop=crop, default_guidance=guidance)
        if "_name_or_path" in pipeline.config:
            new.register_to_config(_name_or_path=pipeline.config["_name_or_path"])
        new.set_progress_bar_config(**getattr(pipeline, "_progress_bar_config", {}))
        return new

    @property
    def sample_rate(self) -> int:
        return self.vae.config.sampling_rate

    @property
    def task_guidance(self) -> dict[str, float]:
        """The guidance by task when a call gives none: the released defaults, or `config.default_guidance`'s."""
        return {**DEFAULT_GUIDANCE, **(getattr(self.config, "default_guidance", None) or {})}

    def default_crop(self, crop: str | None) -> str:
        """`crop`, checked, or the pipeline's own framing (`config.crop`, "center_crop" in older folders)."""
        return check_crop(getattr(self.config, "crop", "center_crop") if crop is None else crop)

    @property
    def window_seconds(self) -> float:
        """Seconds the model generates in one pass (10 for the released model)."""
        cfg = self.transformer.config
        return cfg.sample_frames / cfg.latent_frame_rate

    @property
    def guidance_scale(self) -> float | list[float]:
        """The classifier-free guidance of the running call (one value, or one per row); a callback may set
        `pipe._guidance_scale` (e.g. to 0 to stop guiding, as diffusers' CFG cut-off callbacks do)."""
        return self._guidance_scale

    @property
    def do_classifier_free_guidance(self) -> bool:
        """Guidance runs when some row's scale is above 1; rows at or below 1 take the conditional prediction."""
        guidance = self._guidance_scale
        return any(g > 1 for g in (guidance if isinstance(guidance, list) else [guidance]))

    @property
    def attention_kwargs(self) -> dict | None:
        return self._attention_kwargs

    @property
    def interrupt(self) -> bool:
        return getattr(self, "_interrupt", False)

    @property
    def num_timesteps(self) -> int:
        return getattr(self, "_num_timesteps", 0)

    # ------------------------------------------------------------------------------------------------------------------
    # Inputs
    # ------------------------------------------------------------------------------------------------------------------

    def check_inputs(
        self,
        batch_size: int,
        transcripts: list,
        has_transcript: list[bool],
        has_prompt: list[bool],
        tasks: list[str | None],
        durations: list[float],
        frame_seconds: list[float],
        guidance: list[float | None],
        num_inference_steps: int,
        num_waveforms_per_prompt: int,
        generator,
        output_type: str,
        callback_on_step_end_tensor_inputs: list[str],
    ) -> list[str]:
        """Check every argument before any encoder runs; return each row's task (given or inferred)."""
        if output_type not in ("np", "pt", "latent"):
            raise ValueError(f"`output_type` must be 'np', 'pt' or 'latent', got {output_type!r}")
        if output_type != "latent" and self.decodes_mel and self.vocoder is None:
            raise ValueError(
                f"the VAE ({type(self.vae).__name__}) decodes to a log mel: the pipeline needs a `vocoder` (e.g. "
                "`CineDubPipeline(..., vocoder=cinedub_diffusers.UniversalHifiGan.from_wheel())`), or "
                "`output_type='latent'`"
            )
        bad = [k for k in callback_on_step_end_tensor_inputs if k not in self._callback_tensor_inputs]
        if bad:
            raise ValueError(
                f"`callback_on_step_end_tensor_inputs` must be among {self._callback_tensor_inputs}, got {bad}"
            )
        if isinstance(num_inference_steps, bool) or not isinstance(num_inference_steps, int) or num_inference_steps < 1:
            raise ValueError(f"`num_inference_steps` must be a positive integer, got {num_inference_steps!r}")
        if not isinstance(num_waveforms_per_prompt, int) or num_waveforms_per_prompt < 1:
            raise ValueError(f"`num_waveforms_per_prompt` must be a positive integer, got {num_waveforms_per_prompt!r}")
        if isinstance(generator, list) and len(generator) != batch_size * num_waveforms_per_prompt:
            raise ValueError(
                f"`generator` is a list of {len(generator)} but the call makes {batch_size * num_waveforms_per_prompt}"
                " waveforms (rows x num_waveforms_per_prompt): give one generator per waveform, or a single one"
            )
        for i, scale in enumerate(guidance):
            if scale is not None and not is_guidance_scale(scale):
                raise ValueError(f"row {i}: `guidance_scale` must be a number >= 0 (1 = no guidance), got {scale!r}")
        resolved = []
        for i, (transcript, task) in enumerate(zip(transcripts, tasks)):
            try:
                resolved.append(resolve_task(has_transcript[i], has_prompt[i], task, "`transcript`", "`audio_prompt`"))
                if has_transcript[i] and transcript is not None:
                    BundledTranscript.from_value(transcript)  # syntax, before any encoder runs
            except ValueError as error:
                raise ValueError(f"row {i}: {error}") from None
        self._check_durations(durations, frame_seconds)
        return resolved

    def _check_durations(self, durations: list[float], frame_seconds: list[float]) -> None:
        """Clips may last the model's window plus one source frame (a "10 s" clip of 300 frames at 29.97 fps lasts
        10.01 s); `seconds_total` is then clamped to the window, as released."""
        for i, (duration, slack) in enumerate(zip(durations, frame_seconds)):
            if not duration > 0:
                raise ValueError(f"row {i}: `duration` must be positive, got {duration}")
            if duration > self.window_seconds + slack + 1e-6:
                raise ValueError(
                    f"row {i}: the clip lasts {duration:.2f} s but the model generates {self.window_seconds:g} s at "
                    "a time; dub it window by window with `CineDubLongFormPipeline.from_pipe(pipe)`"
                )

    # ------------------------------------------------------------------------------------------------------------------
    # Encoders
    # ------------------------------------------------------------------------------------------------------------------

    def _encode_text(self, texts: list[str | None], encoder, tokenizer, max_length: int, name: str, device):
        """Encode the rows that have text as one sub-batch (as the released conditioners do); others stay zero."""
        rows = [i for i, text in enumerate(texts) if text is not None]
        if not rows:
            return None, None
        if encoder is None or tokenizer is None:
            raise ValueError(f"this pipeline has no {name} encoder: pass precomputed `{name}_embeds` instead")
        tokens = tokenizer(
            [texts[i] for i in rows], truncation=True, max_length=max_length, padding="max_length", return_tensors="pt"
        )
        states = encoder(
            input_ids=tokens.input_ids.to(device), attention_mask=tokens.attention_mask.to(device)
        ).last_hidden_state.float()  # [len(rows), max_length, D]
        embeds = torch.zeros(len(texts), max_length, states.shape[-1], device=device)
        mask = torch.zeros(len(texts), max_length, dtype=torch.long, device=device)
        embeds[rows], mask[rows] = states, tokens.attention_mask.to(device)
        return embeds, mask

    @torch.no_grad()
    def encode_transcript(
        self, transcripts: list[str | BundledTranscript | None], device
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """T5Gemma states `[B, 196, 1152]` and mask for the rows with a transcript, encoded as the user wrote it."""
        max_length = self.transformer.config.transcript_max_length
        texts = []
        for text in transcripts:
            if text is None:
                texts.append(None)
                continue
            transcript = BundledTranscript.from_value(text)
            if self.tokenizer is not None:
                transcript.warn_if_truncated(self.tokenizer, max_length)
            texts.append(str(transcript))
        return self._encode_text(texts, self.text_encoder, self.tokenizer, max_length, "transcript", device)

    @torch.no_grad()
    def encode_audio_prompt(self, prompts: list[str | None], device) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """flan-T5 states `[B, 128, 768]` and mask for the rows with a sound prompt."""
        max_length = self.transformer.config.audio_prompt_max_length
        return self._encode_text(
            prompts, self.audio_text_encoder, self.audio_tokenizer, max_length, "audio_prompt", device
        )

    @torch.no_grad()
    def encode_video(
        self,
        videos: list,
        device,
        crop: str | None = None,
        batch_size: int | None = None,
        feature_cache: FeatureCache | str | os.PathLike | None = None,
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """CLIP (8 per second, L2-normalised) and Synchformer (24 tokens per second) features of each video file.

        The whole video is read, as released (a request's duration only sets `seconds_total` and the trim). Frames
        are resized as they are decoded (uint8, as released), so memory is bounded by the model inputs.

        Args:
            crop: "center_crop" or "pad" (default: the pipeline's `config.crop`).
            batch_size: Synchformer segments and CLIP frames per encoder pass (default
                `SYNCHFORMER_SEGMENTS_PER_PASS` / `CLIP_FRAMES_PER_PASS`); more is faster where memory allows.
            feature_cache: a folder (or `FeatureCache`) of features keyed by the video's content, crop and encoders:
                a video already there is neither decoded nor encoded.
        """
        if self.image_encoder is None or self.video_encoder is None:
            raise ValueError(
                "this pipeline has no image_encoder / video_encoder: pass precomputed `clip_embeds` and `sync_embeds`"
            )
        if batch_size is not None and (
            isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1
        ):
            raise ValueError(f"`batch_size` must be a positive integer, got {batch_size!r}")
        crop = self.default_crop(crop)
        cache = FeatureCache(feature_cache) if isinstance(feature_cache, str | os.PathLike) else feature_cache
        encoders = None
        if cache is not None:
            encoders = "|".join(encoder_fingerprint(e) for e in (self.image_encoder, self.video_encoder))
        clip_size = self.image_encoder.config.image_size
        sync_size = self.video_encoder.config.image_size
        transforms = self.frame_transforms(crop)
        clip_embeds, sync_embeds = [], []
        for video in videos:
            key = None if cache is None else cache.key(video, crop, encoders)
            stored = None if cache is None else cache.load(key)
            if stored is not None:
                clip_embeds.append(stored[0].to(device))
                sync_embeds.append(stored[1].to(device))
                continue
            frames = read_frames(video, rates=(25, 8), transforms=transforms)
            sync_pixels = synchformer_pixel_values(frames[25], size=sync_size, crop=crop)  # [S, 16, 3, H, W]
            clip_pixels = clip_pixel_values(frames[8], size=clip_size)  # [Tc, 3, H, W]
            sync_embeds.append(self.encode_sync_pixels(sync_pixels, device, batch_size))  # [S * 8, D]
            clip_embeds.append(self.encode_clip_pixels(clip_pixels, device, batch_size))  # [Tc, Dc]
            if cache is not None:
                cache.save(key, clip_embeds[-1], sync_embeds[-1], source=video)
        return clip_embeds, sync_embeds

    def frame_transforms(self, crop: str) -> dict[int, Callable[[np.ndarray], np.ndarray]]:
        """What each decoded frame becomes, by frame rate: the Synchformer's frames at 25 fps (framed by `crop`), the
        image encoder's at 8 fps, both uint8 as released (so memory is bounded by the model inputs)."""
        clip_size, sync_size = self.image_encoder.config.image_size, self.video_encoder.config.image_size
        return {
            25: lambda frame: resize_for_synchformer(frame, sync_size, crop),
            8: lambda frame: resize_for_clip(frame, clip_size),
        }

    @torch.no_grad()
    def encode_sync_pixels(self, pixel_values: torch.Tensor, device, batch_size: int | None = None) -> torch.Tensor:
        """Synchformer tokens `[S * 8, D]` of `[S, 16, 3, H, W]` segments (`synchformer_pixel_values`), `batch_size`
        segments per pass (default `SYNCHFORMER_SEGMENTS_PER_PASS`; segments are independent)."""
        tokens = []
        with self.progress_bar(total=len(pixel_values)) as bar:
            bar.set_description("Synchformer segments")
            for chunk in pixel_values.split(batch_size or SYNCHFORMER_SEGMENTS_PER_PASS):
                out = self.video_encoder(chunk[None].to(device, self.video_encoder.dtype))  # [1, s, 8, D]
                tokens.append(out[0].flatten(0, 1).float())
                bar.update(len(chunk))
        return torch.cat(tokens)

    @torch.no_grad()
    def encode_clip_pixels(self, pixel_values: torch.Tensor, device, batch_size: int | None = None) -> torch.Tensor:
        """L2-normalised image embeddings `[Tc, Dc]` of `[Tc, 3, H, W]` frames (`clip_pixel_values`), `batch_size`
        frames per pass (default `CLIP_FRAMES_PER_PASS`)."""
        embeds = []
        with self.progress_bar(total=len(pixel_values)) as bar:
            bar.set_description("CLIP frames")
            for chunk in pixel_values.split(batch_size or CLIP_FRAMES_PER_PASS):
                image = self.image_encoder(pixel_values=chunk.to(device, self.image_encoder.dtype)).image_embeds
                embeds.append(torch.nn.functional.normalize(image.float(), dim=-1))
                bar.update(len(chunk))
        return torch.cat(embeds)

    @torch.no_grad()
    def encode_reference_audio(self, reference_audio, batch_size: int, generator, device) -> list[torch.Tensor | None]:
        """Pack each row's reference voice(s) as released and encode it with the VAE: `[C, 75]` latents or None.

        A row takes one speaker (a path, a waveform, or `(path, start_s, end_s)`) or a list of one or two; a
        `[B, 1, N]` tensor is taken as already packed waveforms. With one generator the VAE noise is drawn over the
        whole batch at once (as released); with a list, each row draws from its own.
        """
        if reference_audio is None:
            return [None] * batch_size
        if isinstance(reference_audio, torch.Tensor):
            waves = reference_audio.reshape(batch_size, 1, -1)
            present = list(range(batch_size))
        else:
            if isinstance(reference_audio, list) and batch_size > 1:
                entries = _rows(reference_audio, batch_size, "reference_audio")  # one entry per row
            else:
                entries = [reference_audio] * batch_size  # one voice (or one pair) for every row
            present = [i for i, e in enumerate(entries) if e is not None]
            if not present:
                return [None] * batch_size
            packed = [
                pack_multi(entries[i]) if isinstance(entries[i], list) else pack_single(entries[i]) for i in present
            ]
            waves = torch.from_numpy(np.stack(packed))[:, None]
        waves = waves.to(device=device, dtype=self.vae.dtype)
        # the released VAE encodes each sample alone, then its bottleneck samples the whole batch at once
        posterior = OobleckDiagonalGaussianDistribution(
            torch.cat([self.vae.encode(wave[None]).latent_dist.parameters for wave in waves])
        )
        latents = posterior.sample(generator=_select(generator, present) if isinstance(generator, list) else generator)
        out: list[torch.Tensor | None] = [None] * batch_size
        for j, i in enumerate(present):
            out[i] = latents[j]
        return out

    def prepare_latents(self, batch_size: int, generator, latents, device) -> torch.Tensor:
        """Initial noise `[B, C, T]`, unit variance, scaled by the scheduler's `init_noise_sigma` (float32)."""
        cfg = self.transformer.config
        shape = (batch_size, cfg.in_channels, cfg.sample_frames)
        if latents is None:
            latents = randn_tensor(shape, generator=generator, device=device, dtype=torch.float32)
        elif latents.shape != shape:
            raise ValueError(f"`latents` must have shape {shape}, got {tuple(latents.shape)}")
        return latents.to(device=device, dtype=torch.float32) * float(self.scheduler.init_noise_sigma)

    @staticmethod
    def _model_time(scheduler, timestep) -> torch.Tensor:
        """t for the transformer from the scheduler's own noise level, whatever its timestep numbering."""
        sigmas, index = getattr(scheduler, "sigmas", None), getattr(scheduler, "step_index", None)
        if sigmas is not None and index is not None:
            return model_time(sigmas[index])
        alphas = scheduler.alphas_cumprod[int(timestep)]
        return model_time(torch.sqrt((1 - alphas) / alphas))

    # ------------------------------------------------------------------------------------------------------------------
    # Call
    # ------------------------------------------------------------------------------------------------------------------

    @torch.no_grad()
    @replace_example_docstring(EXAMPLE_DOC_STRING)
    def __call__(
        self,
        video: str | os.PathLike | list | None = None,
        transcript: str | BundledTranscript | list | None = None,
        audio_prompt: str | list[str] | None = None,
        reference_audio=None,
        task: str | list[str] | None = None,
        duration: float | list[float] | None = None,
        seconds_start: float | list[float] | None = None,
        num_inference_steps: int = 100,
        guidance_scale: float | list[float] | None = None,
        num_waveforms_per_prompt: int = 1,
        generator: torch.Generator | list[torch.Generator] | None = None,
        latents: torch.Tensor | None = None,
        sync_embeds: torch.Tensor | list[torch.Tensor] | None = None,
        clip_embeds: torch.Tensor | list[torch.Tensor] | None = None,
        transcript_embeds: torch.Tensor | None = None,
        transcript_attention_mask: torch.Tensor | None = None,
        audio_prompt_embeds: torch.Tensor | None = None,
        audio_prompt_attention_mask: torch.Tensor | None = None,
        output_type: str = "np",
        return_dict: bool = True,
        attention_kwargs: dict | None = None,
        callback_on_step_end: Callable | PipelineCallback | MultiPipelineCallbacks | None = None,
        callback_on_step_end_tensor_inputs: list[str] = ["latents"],  # noqa: B006 (diffusers convention)
        crop: str | None = None,
        feature_batch_size: int | None = None,
        feature_cache: str | os.PathLike | FeatureCache | None = None,
    ) -> CineDubPipelineOutput | tuple:
        r"""Generate the audio of one clip (at most the model's window) or a batch of clips.

        Args:
            video (`str`, `os.PathLike` or `list`, *optional*):
                A video file, or one per row. Needs `image_encoder` and `video_encoder`; or pass `clip_embeds` and
                `sync_embeds`. A video longer than the window goes to [`CineDubLongFormPipeline`].
            transcript (`str`, `BundledTranscript` or `list`, *optional*):
                The semantic-bundled transcript of each row, e.g. `"A man says: <S>Hello.<E>"`, read by the encoder as
                written. `None` or `"none_speech"` marks a row without speech.
            audio_prompt (`str` or `list[str]`, *optional*):
                The sound-effect caption of each row; `None` or `"clean speech"` marks a row without one.
            reference_audio (`str`, `np.ndarray`, `list` or `torch.Tensor`, *optional*):
                The voice(s) to clone, per row: one speaker (a path, a waveform or `(path, start_s, end_s)`) or a list
                of two, packed into 3 s as released; or a `(batch_size, 1, samples)` tensor of packed waveforms.
            task (`str` or `list[str]`, *optional*):
                "v2a", "v2s" or "v2sa", per row or for all; inferred from what each row has when omitted.
            duration (`float` or `list[float]`, *optional*):
                Seconds of each clip (default: the video's, else the model's window). The model always generates its
                whole window with `seconds_total = min(duration, window)`; the output is trimmed. A clip may last the
                window plus one source frame.
            seconds_start (`float` or `list[float]`, *optional*, defaults to 0):
                Where each clip starts in its source (the `seconds_start` condition; the released scripts pass 0).
            num_inference_steps (`int`, *optional*, defaults to 100):
                Denoising steps (the released demo uses 100).
            guidance_scale (`float` or `list[float]`, *optional*):
                Classifier-free guidance; `None` is the pipeline's default for the row's task (`task_guidance`: the
                released 2.5 for v2a, 7.0 for speech, unless `config.default_guidance` says otherwise). Rows at or
                below 1 take the conditional prediction alone.
            num_waveforms_per_prompt (`int`, *optional*, defaults to 1):
                Takes per row, each from its own noise (outputs are row-major).
            generator (`torch.Generator` or `list[torch.Generator]`, *optional*):
                One generator, or one per waveform (rows x takes). The reference-voice VAE noise is drawn first, then
                the initial noise, then the sampler's noise (as released).
            latents (`torch.Tensor` of shape `(batch_size * takes, channels, frames)`, *optional*):
                Unit-variance initial noise (scaled by the scheduler's `init_noise_sigma`).
            sync_embeds / clip_embeds (`torch.Tensor` or `list[torch.Tensor]`, *optional*):
                Per-row Synchformer (24 per second) / CLIP (8 per second) features `(frames, dim)`, or padded
                `(batch_size, frames, dim)`.
            transcript_embeds / audio_prompt_embeds (`torch.Tensor`, *optional*), with their attention masks:
                Encoder states for every row; the text lists, if also given, only mark the rows without text.
            output_type (`str`, *optional*, defaults to `"np"`):
                "np", "pt" or "latent".
            return_dict (`bool`, *optional*, defaults to `True`):
                Whether to return a [`CineDubPipelineOutput`] rather than a tuple.
            attention_kwargs (`dict`, *optional*):
                Passed to the transformer's attention, e.g. `{"scale": 0.5}` for a LoRA's strength.
            callback_on_step_end (`Callable`, `PipelineCallback` or `MultiPipelineCallbacks`, *optional*):
                `fn(pipe, step, timestep, callback_kwargs) -> dict` after each step; `callback_kwargs` holds the
                tensors named in `callback_on_step_end_tensor_inputs` (`latents` and the condition tensors).
            callback_on_step_end_tensor_inputs (`list[str]`, *optional*, defaults to `["latents"]`):
                The tensors passed to `callback_on_step_end`.
            crop (`str`, *optional*):
                How frames reach the Synchformer: "center_crop" (released) or "pad" (letterbox); default: the
                pipeline's `config.crop`.
            feature_batch_size (`int`, *optional*):
                Synchformer segments / CLIP frames per encoder pass (see `encode_video`).
            feature_cache (`str`, `os.PathLike` or `FeatureCache`, *optional*):
                A folder of visual features keyed by the video's content (see `encode_video`).

        Examples:

        Returns:
            [`CineDubPipelineOutput`] or `tuple`: `audios` of shape `(batch_size * takes, 1, samples)`, zero past each
            row's `audio_lengths`, and `sample_rate`; or the latents with `output_type="latent"`.
        """
        transcript_rows = transcript if isinstance(transcript, list | tuple) else [transcript]
        if has_timed_segments(transcript) or any(has_timed_segments(t) for t in transcript_rows):
            raise ValueError(
                "`transcript` is a subtitle file or has timed segments: they are placed on the video's timeline by "
                "`CineDubLongFormPipeline.from_pipe(pipe)`"
            )
        if isinstance(callback_on_step_end, PipelineCallback | MultiPipelineCallbacks):
            callback_on_step_end_tensor_inputs = callback_on_step_end.tensor_inputs
        device = self._execution_device

        # 0. Rows: what each row has
        videos = None if video is None else list(video) if isinstance(video, list | tuple) else [video]
        use_video = clip_embeds is None or sync_embeds is None
        if use_video and videos is None:
            raise ValueError("give a `video`, or its precomputed `clip_embeds` and `sync_embeds`")
        if videos is not None:
            batch_size = len(videos)
        else:
            batch_size = clip_embeds.shape[0] if isinstance(clip_embeds, torch.Tensor) else len(clip_embeds)
        transcripts = _rows(transcript, batch_size, "transcript")
        prompts = _rows(audio_prompt, batch_size, "audio_prompt")
        has_transcript = [_has_text(t, is_no_transcript) for t in transcripts]
        has_prompt = [_has_text(p, is_no_sound_prompt) for p in prompts]
        if transcript_embeds is not None and transcript is None:
            has_transcript = [True] * batch_size  # precomputed states for every row
        if audio_prompt_embeds is not None and audio_prompt is None:
            has_prompt = [True] * batch_size
        if duration is None and videos is not None:
            duration = [probed_duration(v) for v in videos]  # what the released CLI fills in
        durations = [self.window_seconds if d is None else float(d) for d in _rows(duration, batch_size, "duration")]
        starts = [0.0 if s is None else float(s) for s in _rows(seconds_start, batch_size, "seconds_start")]
        if any(not (math.isfinite(s) and s >= 0) for s in starts):
            raise ValueError(f"`seconds_start` must be seconds >= 0, got {seconds_start!r}")
        frame_seconds = [1 / video_frame_rate(v) for v in videos] if videos is not None else [0.0] * batch_size
        guidance = _rows(guidance_scale, batch_size, "guidance_scale")

        # 1. Check inputs (before any encoder runs)
        tasks = self.check_inputs(
            batch_size,
            transcripts,
            has_transcript,
            has_prompt,
            _rows(task, batch_size, "task"),
            durations,
            frame_seconds,
            guidance,
            num_inference_steps,
            num_waveforms_per_prompt,
            generator,
            output_type,
            callback_on_step_end_tensor_inputs,
        )
        defaults = self.task_guidance
        self._guidance_scale = [g if g is not None else defaults[t] for g, t in zip(guidance, tasks)]
        self._attention_kwargs = attention_kwargs
        self._interrupt = False

        # 2. Encode (once per call)
        if use_video:
            clip_embeds, sync_embeds = self.encode_video(
                videos, device, crop=crop, batch_size=feature_batch_size, feature_cache=feature_cache
            )
        if transcript_embeds is None:
            texts = [t if has else None for t, has in zip(transcripts, has_transcript)]
            transcript_embeds, transcript_attention_mask = self.encode_transcript(texts, device)
        if audio_prompt_embeds is None:
            texts = [p if has else None for p, has in zip(prompts, has_prompt)]
            audio_prompt_embeds, audio_prompt_attention_mask = self.encode_audio_prompt(texts, device)
        references = self.encode_reference_audio(
            reference_audio, batch_size, self._prompt_generators(generator, num_waveforms_per_prompt), device
        )
        # Rows with and without a reference voice are embedded as separate groups (each as it would be alone); the
        # reference latents stay apart from the other conditions until a group's step.
        groups = [[i for i in range(batch_size) if (references[i] is not None) == has] for has in (False, True)]
        row_conditions: list[CineDubConditions | None] = [None] * batch_size
        for rows in (rows for rows in groups if rows):
            conditions = self.transformer.embed_conditions(
                audio_prompt_embeds=_select(audio_prompt_embeds, rows),
                audio_prompt_attention_mask=_select(audio_prompt_attention_mask, rows),
                transcript_embeds=_select(transcript_embeds, rows),
                transcript_attention_mask=_select(transcript_attention_mask, rows),
                clip_embeds=_select(clip_embeds, rows),
                sync_embeds=_select(sync_embeds, rows),
                seconds_start=torch.tensor([starts[i] for i in rows]),
                seconds_total=torch.tensor([min(durations[i], self.window_seconds) for i in rows]),
                audio_prompt_is_null=torch.tensor([not has_prompt[i] for i in rows]),
                transcript_is_null=torch.tensor([not has_transcript[i] for i in rows]),
            )
            for j, i in enumerate(rows):
                row_conditions[i] = conditions.select([j])

        # 3. Prepare timesteps and latents: each row repeated for its takes (row-major)
        takes = num_waveforms_per_prompt
        waveform_rows = [i for i in range(batch_size) for _ in range(takes)]
        conditions = CineDubConditions.cat([row_conditions[i] for i in waveform_rows])
        conditions = conditions.to(device=device, dtype=self.transformer.dtype)
        reference_latents = {w: references[i] for w, i in enumerate(waveform_rows) if references[i] is not None}
        self._guidance_scale = [self._guidance_scale[i] for i in waveform_rows]
        if len(set(self._guidance_scale)) == 1:
            self._guidance_scale = self._guidance_scale[0]
        durations = [durations[i] for i in waveform_rows]
        self.scheduler.set_timesteps(num_inference_steps, device=device)
        timesteps = self.scheduler.timesteps
        self._num_timesteps = len(timesteps)
        latents = self.prepare_latents(len(waveform_rows), generator, latents, device)

        # 4. Denoise: one timestep loop; each group steps its own copy of the scheduler (multistep solvers keep
        # per-trajectory history), so callbacks see the whole batch at every step.
        groups = [[w for w in range(len(waveform_rows)) if (w in reference_latents) == has] for has in (False, True)]
        groups = [rows for rows in groups if rows]
        schedulers = [copy.deepcopy(self.scheduler) for _ in groups]
        step_kwargs = [
            self._step_kwargs(_select(generator, rows) if isinstance(generator, list) else generator) for rows in groups
        ]
        group_references = [
            torch.stack([reference_latents[w] for w in rows]).to(device, self.transformer.dtype)
            if rows[0] in reference_latents
            else None
            for rows in groups
        ]
        # each group's conditions and its [cond; null] CFG batch, built once (again only if a callback edits them)
        prepared = [self._group_conditions(conditions, rows, ref) for rows, ref in zip(groups, group_references)]
        with self.progress_bar(total=len(timesteps)) as progress_bar, warnings.catch_warnings():
            # torchsde's Brownian tree warns about float32 rounding at the interval ends (ts within 1e-7 of them)
            warnings.filterwarnings("ignore", message="Should have t[ab][<>]=t[01]", module="torchsde")
            for step, t in enumerate(timesteps):
                if self.interrupt:
                    break
                for g, (rows, scheduler, kwargs) in enumerate(zip(groups, schedulers, step_kwargs)):
                    index, group, batched = prepared[g]
                    latents[index] = self._denoise_step(
                        scheduler,
                        latents[index],
                        t,
                        group,
                        batched,
                        rows,
                        kwargs,
                        cache=(f"rows{g}", step, len(timesteps)),
                    )
                if callback_on_step_end is not None:
                    latents, edited = self._run_callback(
                        callback_on_step_end, callback_on_step_end_tensor_inputs, step, t, latents, conditions
                    )
                    if edited is not conditions:
                        conditions = edited
                        prepared = [
                            self._group_conditions(conditions, rows, ref) for rows, ref in zip(groups, group_references)
                        ]
                progress_bar.update()

        # 5. Decode and trim
        # the released evaluation cuts the 10 s output to int(dur * sample_rate) samples
        samples_per_second = self._window_samples / self.window_seconds
        lengths = [min(int(d * samples_per_second), self._window_samples) for d in durations]
        if output_type == "latent":
            audios = latents
        else:
            # one sample at a time, as the released VAE decodes: a row is the same in a batch as alone
            audios = torch.cat(
                [F.pad(self.decode_latents(row[None], n), (0, max(lengths) - n)) for row, n in zip(latents, lengths)]
            )
            audios = audios.cpu().numpy() if output_type == "np" else audios
        self.maybe_free_model_hooks()
        if not return_dict:
            return (audios,)
        return CineDubPipelineOutput(audios=audios, sample_rate=self.sample_rate, audio_lengths=lengths)

    def decode_latents(self, latents: torch.Tensor, num_samples: int | None = None) -> torch.Tensor:
        """Latents `[B, C, T]` -> float32 audio `[B, 1, T * hop]`: the VAE's decode, then the vocoder's where the VAE
        decodes to a log mel; with `num_samples`, its first `num_samples` only. The released VAE decodes the whole
        window, then cuts, as released; the mel path decodes just the frames those samples need and the frames that
        reach them through the decoder and the vocoder (`vae.decode_context`): the same samples within float rounding,
        and a clip shorter than the window vocoded only as far as it lasts."""
        if self.decodes_mel and num_samples is not None:
            context = self.vae.decode_context(hifigan_reach(self.vocoder.config))
            latents = latents[..., : -(-num_samples // self.vae.hop_length) + context]
        decoded = self.vae.decode(latents.to(self.vae.dtype)).sample
        if self.decodes_mel:
            decoded = self.vae.mel_to_waveform(decoded, self.vocoder)
        return decoded.float()[..., :num_samples]

    @property
    def _window_samples(self) -> int:
        cfg = self.transformer.config
        hop = self.vae.hop_length
        return cfg.sample_frames * hop

    @staticmethod
    def _prompt_generators(generator, takes: int):
        """One generator per prompt row (its first take's) from a per-waveform list; a single one as it is."""
        return generator[::takes] if isinstance(generator, list) else generator

    def _group_conditions(self, conditions: CineDubConditions, rows: list[int], reference_latents):
        """One group's row index, its conditions (with its reference latents) and their [cond; null] CFG batch, each
        prepared by `transformer.prepare_conditions`: what the transformer computes from them alone runs once per
        call (and again after a callback edits them)."""
        index = torch.tensor(rows, device=conditions.audio_context.device)
        group = replace(conditions.select(index), reference_latents=reference_latents)
        batched = CineDubConditions.cat([group, group.null()])
        dtype, attention_kwargs = self.transformer.dtype, self.attention_kwargs
        return index, *(
            self.transformer.prepare_conditions(c, dtype=dtype, attention_kwargs=attention_kwargs)
            for c in (group, batched)
        )

    def _denoise_step(self, scheduler, latents, t, conditions, batched, rows: list[int], step_kwargs, cache):
        """One scheduler step for one group of rows, CFG as one batched [cond; null] pass.

        `cache` = (name, step, steps) tells diffusers' cache hooks (`transformer.enable_cache(...)`) where the loop is;
        each group keeps its own cache state. Their `sigma` is the noise level in [0, 1): s / (1 + s) of VE sigma s.
        """
        model_input = scheduler.scale_model_input(latents, t)
        time = self._model_time(scheduler, t).to(latents.device)
        sigma = math.tan(float(time) * math.pi / 2)
        name, step, steps = cache
        with self.transformer.cache_context(
            name, step_index=step, num_inference_steps=steps, timestep=t, sigma=sigma / (1 + sigma)
        ):
            v = self._guided_v(model_input, time.expand(latents.shape[0]), conditions, batched, rows)
        return scheduler.step(v, t, latents, **step_kwargs, return_dict=False)[0]

    def _guided_v(self, model_input, time, conditions, batched, rows: list[int]) -> torch.Tensor:
        """The (classifier-free guided) v-prediction of one group of rows; `conditions` and `batched` are the
        group's prepared conditions and those of its [cond; null] CFG batch."""
        dtype = self.transformer.dtype
        guidance = self._guidance_scale
        scale = [guidance[w] for w in rows] if isinstance(guidance, list) else [guidance] * len(rows)
        scale = torch.tensor(scale, device=model_input.device, dtype=torch.float32).view(-1, 1, 1)
        if bool((scale > 1).any()):
            v_cond, v_null = (
                self.transformer(
                    torch.cat([model_input, model_input]).to(dtype),
                    torch.cat([time, time]),
                    batched,
                    attention_kwargs=self.attention_kwargs,
                )
                .sample.float()
                .chunk(2)
            )
            v = torch.where(scale > 1, v_null + (v_cond - v_null) * scale, v_cond)
        else:
            v = self.transformer(
                model_input.to(dtype), time, conditions, attention_kwargs=self.attention_kwargs
            ).sample.float()
        return v

    def _run_callback(self, callback, tensor_inputs, step, t, latents, conditions):
        tensors = {"latents": latents, **{name: getattr(conditions, name) for name in CONDITION_TENSORS}}
        outputs = callback(self, step, t, {name: tensors[name] for name in tensor_inputs})
        latents = outputs.pop("latents", latents)
        changed = {name: outputs[name] for name in CONDITION_TENSORS if name in outputs}
        if changed:
            conditions = replace(conditions, **changed)
        return latents, conditions

    def _step_kwargs(self, generator) -> dict:
        """Pass `generator` (one, or a list with one per row) to schedulers whose `step` takes one (SDE samplers)."""
        accepts = "generator" in inspect.signature(self.scheduler.step).parameters
        return {"generator": generator} if accepts and generator is not None else {}
