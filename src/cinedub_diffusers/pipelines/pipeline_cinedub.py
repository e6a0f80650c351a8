# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""CineDubPipeline: a video (or its features), a semantic-bundled transcript and/or a sound prompt in, audio out."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from diffusers import AutoencoderOobleck, DiffusionPipeline
from diffusers.models.modeling_utils import ModelMixin  # noqa: F401  (diffusers looks this name up in the module)
from diffusers.utils import logging
from diffusers.utils.torch_utils import randn_tensor

from ..models.transformer_cinedub import CineDubConditions, CineDubTransformer1DModel
from ..reference_audio import pack_multi, pack_single
from ..transcript import BundledTranscript, is_no_sound_prompt, is_no_transcript
from .pipeline_output import CineDubPipelineOutput

logger = logging.get_logger(__name__)

TASKS = ("v2a", "v2s", "v2sa")
_PRECOMPUTED = "<precomputed embeds>"  # marks rows whose text is given as encoder states
DEFAULT_GUIDANCE = {"v2a": 2.5, "v2s": 7.0, "v2sa": 7.0}  # the released per-task defaults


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


class CineDubPipeline(DiffusionPipeline):
    r"""Dub a video: sound effects (v2a), speech from a semantic-bundled transcript (v2s), or both (v2sa).

    Components:
        vae (`AutoencoderOobleck`): 16 kHz mono waveform VAE.
        transformer (`CineDubTransformer1DModel`): the DiT with its condition embedder.
        scheduler: any diffusers scheduler; the released sampler is `CosineDPMSolverMultistepScheduler`.
        text_encoder / tokenizer: T5Gemma encoder for the transcript.
        audio_text_encoder / audio_tokenizer: flan-T5 encoder for the sound prompt.
        image_encoder / video_encoder: CLIP and Synchformer towers (optional when features are passed).
    """

    model_cpu_offload_seq = "text_encoder->audio_text_encoder->image_encoder->video_encoder->transformer->vae"
    _optional_components = [
        "text_encoder",
        "tokenizer",
        "audio_text_encoder",
        "audio_tokenizer",
        "image_encoder",
        "video_encoder",
    ]
    _callback_tensor_inputs = ["latents"]

    def __init__(
        self,
        vae: AutoencoderOobleck,
        transformer: CineDubTransformer1DModel,
        scheduler,
        text_encoder=None,
        tokenizer=None,
        audio_text_encoder=None,
        audio_tokenizer=None,
        image_encoder=None,
        video_encoder=None,
    ):
        super().__init__()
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
        )

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path, **kwargs):
        """Load from a local folder, or from a hub repo id (fetched with `huggingface_hub.snapshot_download`)."""
        from pathlib import Path

        folder = Path(pretrained_model_name_or_path)
        if not folder.is_dir():
            from huggingface_hub import snapshot_download

            folder = snapshot_download(
                str(pretrained_model_name_or_path),
                cache_dir=kwargs.get("cache_dir"),
                revision=kwargs.pop("revision", None),
                token=kwargs.get("token"),
                local_files_only=kwargs.get("local_files_only", False),
            )
        return super().from_pretrained(folder, **kwargs)

    @property
    def sample_rate(self) -> int:
        return self.vae.config.sampling_rate

    @property
    def window_seconds(self) -> float:
        """Seconds the model generates in one pass (10 for the released model)."""
        cfg = self.transformer.config
        return cfg.sample_frames / cfg.latent_frame_rate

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
        audio_prompts: list,
        tasks: list[str],
        durations: list[float],
        output_type: str,
        callback_on_step_end_tensor_inputs: list[str],
    ) -> None:
        if output_type not in ("np", "pt", "latent"):
            raise ValueError(f"`output_type` must be 'np', 'pt' or 'latent', got {output_type!r}")
        bad = [k for k in callback_on_step_end_tensor_inputs if k not in self._callback_tensor_inputs]
        if bad:
            raise ValueError(
                f"`callback_on_step_end_tensor_inputs` must be among {self._callback_tensor_inputs}, got {bad}"
            )
        for i, (transcript, prompt, task) in enumerate(zip(transcripts, audio_prompts, tasks)):
            has_transcript, has_prompt = transcript is not None, prompt is not None
            if task not in TASKS:
                raise ValueError(f"`task` must be one of {', '.join(TASKS)}, got {task!r} (row {i})")
            if task == "v2a" and has_transcript:
                raise ValueError(f"row {i}: task v2a takes no transcript; use v2s or v2sa, or drop the transcript")
            if task in ("v2s", "v2sa") and not has_transcript:
                raise ValueError(f"row {i}: task {task} needs a `transcript` (semantic-bundled: 'who <S>what<E>')")
            if task == "v2s" and has_prompt:
                raise ValueError(f"row {i}: task v2s takes no `audio_prompt`; use v2sa for speech with effects")
            if task in ("v2a", "v2sa") and not has_prompt:
                raise ValueError(f"row {i}: task {task} needs an `audio_prompt` describing the sound effects")
        self._check_durations(durations)

    def _check_durations(self, durations: list[float]) -> None:
        for i, duration in enumerate(durations):
            if not duration > 0:
                raise ValueError(f"row {i}: `duration` must be positive, got {duration}")
            if duration > self.window_seconds + 1e-6:
                raise ValueError(
                    f"row {i}: the clip lasts {duration:.2f} s but the model generates {self.window_seconds:g} s at "
                    "a time; cut the video into clips of at most that length"
                )

    @staticmethod
    def _infer_task(transcript, prompt) -> str:
        if transcript is not None:
            return "v2sa" if prompt is not None else "v2s"
        if prompt is not None:
            return "v2a"
        raise ValueError("give a `transcript` (speech), an `audio_prompt` (sound effects), or both")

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
        with torch.no_grad():
            states = encoder(
                input_ids=tokens.input_ids.to(device), attention_mask=tokens.attention_mask.to(device)
            ).last_hidden_state.float()
        embeds = torch.zeros(len(texts), max_length, states.shape[-1], device=device)
        mask = torch.zeros(len(texts), max_length, dtype=torch.long, device=device)
        embeds[rows], mask[rows] = states, tokens.attention_mask.to(device)
        return embeds, mask

    def encode_transcript(
        self, transcripts: list[str | None], device
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """T5Gemma states `[B, 196, 1152]` and mask for the rows with a transcript (validated and re-formatted)."""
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

    def encode_audio_prompt(self, prompts: list[str | None], device) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """flan-T5 states `[B, 128, 768]` and mask for the rows with a sound prompt."""
        max_length = self.transformer.config.audio_prompt_max_length
        return self._encode_text(
            prompts, self.audio_text_encoder, self.audio_tokenizer, max_length, "audio_prompt", device
        )

    def encode_video(
        self, videos: list, durations: list[float], device, crop: str = "center_crop"
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """CLIP (8 per second, L2-normalised) and Synchformer (24 tokens per second) features of each video file."""
        from ..media import read_frames
        from ..video_processor import clip_pixel_values, synchformer_pixel_values

        if self.image_encoder is None or self.video_encoder is None:
            raise ValueError(
                "this pipeline has no image_encoder / video_encoder: pass precomputed `clip_embeds` and `sync_embeds`"
            )
        clip_size = self.image_encoder.config.image_size
        sync_size = self.video_encoder.config.image_size
        clip_embeds, sync_embeds = [], []
        for video, duration in zip(videos, durations):
            frames = read_frames(video, rates=(25, 8), duration=duration)
            sync_pixels = synchformer_pixel_values(frames[25], size=sync_size, crop=crop)  # [S, 16, 3, H, W]
            clip_pixels = clip_pixel_values(frames[8], size=clip_size)  # [Tc, 3, H, W]
            with torch.no_grad():
                sync = self.video_encoder(sync_pixels[None].to(device, self.video_encoder.dtype))  # [1, S, 8, D]
                image = self.image_encoder(pixel_values=clip_pixels.to(device, self.image_encoder.dtype)).image_embeds
            sync_embeds.append(sync[0].flatten(0, 1).float())  # [S * 8, D]
            clip_embeds.append(torch.nn.functional.normalize(image.float(), dim=-1))  # [Tc, Dc]
        return clip_embeds, sync_embeds

    def encode_reference_audio(self, reference_audio, batch_size: int, generator, device) -> list[torch.Tensor | None]:
        """Pack each row's reference voice(s) as released and encode it with the VAE: `[C, 75]` latents or None.

        A row takes one speaker (a path, a waveform, or `(path, start_s, end_s)`) or a list of one or two; a
        `[B, 1, N]` tensor is taken as already packed waveforms. The VAE noise is drawn over the whole batch at once.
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
        with torch.no_grad():
            posterior = self.vae.encode(waves).latent_dist
        latents = posterior.sample(generator=generator)  # mean + std * noise
        out: list[torch.Tensor | None] = [None] * batch_size
        for j, i in enumerate(present):
            out[i] = latents[j]
        return out

    def prepare_latents(self, batch_size: int, generator, latents, device, dtype) -> torch.Tensor:
        """Initial noise scaled to the first sigma (x0 = randn * sigma_max, as released)."""
        cfg = self.transformer.config
        shape = (batch_size, cfg.in_channels, cfg.sample_frames)
        if latents is None:
            latents = randn_tensor(shape, generator=generator, device=device, dtype=torch.float32)
        elif latents.shape != shape:
            raise ValueError(f"`latents` must have shape {shape}, got {tuple(latents.shape)}")
        sigmas = getattr(self.scheduler, "sigmas", None)
        scale = float(sigmas[0]) if sigmas is not None and len(sigmas) else float(self.scheduler.init_noise_sigma)
        return (latents.to(device=device, dtype=torch.float32) * scale).to(dtype)

    def _model_time(self, timestep) -> torch.Tensor:
        """t for the transformer from the scheduler's own noise level, whatever its timestep numbering."""
        sigmas, index = getattr(self.scheduler, "sigmas", None), getattr(self.scheduler, "step_index", None)
        if sigmas is not None and index is not None:
            return model_time(sigmas[index])
        alphas = self.scheduler.alphas_cumprod[int(timestep)]
        return model_time(torch.sqrt((1 - alphas) / alphas))

    # ------------------------------------------------------------------------------------------------------------------
    # Call
    # ------------------------------------------------------------------------------------------------------------------

    @torch.no_grad()
    def __call__(
        self,
        video=None,
        transcript=None,
        audio_prompt=None,
        reference_audio=None,
        task: str | list[str] | None = None,
        duration: float | list[float] | None = None,
        num_inference_steps: int = 100,
        guidance_scale: float | list[float] | None = None,
        generator: torch.Generator | list[torch.Generator] | None = None,
        latents: torch.Tensor | None = None,
        sync_embeds=None,
        clip_embeds=None,
        transcript_embeds: torch.Tensor | None = None,
        transcript_attention_mask: torch.Tensor | None = None,
        audio_prompt_embeds: torch.Tensor | None = None,
        audio_prompt_attention_mask: torch.Tensor | None = None,
        output_type: str = "np",
        return_dict: bool = True,
        callback_on_step_end: Callable | None = None,
        callback_on_step_end_tensor_inputs: list[str] = ["latents"],  # noqa: B006 (diffusers convention)
        crop: str = "center_crop",
    ) -> CineDubPipelineOutput | tuple:
        r"""Generate the audio of one clip or a batch.

        Args:
            video: a video path (or a list, one per row). Needs `image_encoder` and `video_encoder`, or pass
                `clip_embeds` / `sync_embeds`.
            transcript: semantic-bundled transcript(s), e.g. `"A man says: <S>Hello.<E>"`; `None` or
                `"none_speech"` marks a row without speech.
            audio_prompt: sound-effect caption(s); `None` or `"clean speech"` marks a row without one.
            reference_audio: the voice(s) to clone, per row: one speaker or a list of two (packed into 3 s as
                released), or a `[B, 1, N]` tensor of packed waveforms.
            task: "v2a", "v2s" or "v2sa" (per row or for all); inferred from what each row has when omitted.
            duration: seconds of each clip (default: the video's, else the model's window). The model always
                generates its whole window with `seconds_total = min(duration, window)`; the output is trimmed.
            num_inference_steps: denoising steps (the released demo uses 100).
            guidance_scale: classifier-free guidance; `None` is the released default per task (2.5 for v2a, 7.0 for
                speech).
            generator: for reproducibility. The reference-voice VAE noise is drawn first, then the initial noise.
            latents: `[B, C, T]` unit-variance initial noise (scaled by the first sigma here).
            sync_embeds / clip_embeds: per-row `[T_i, D]` features (24 / 8 per second) or padded `[B, T, D]`.
            transcript_embeds / audio_prompt_embeds (+ masks): encoder states for every row; the text lists, if
                also given, only mark the rows without a transcript / prompt.
            output_type: "np", "pt" or "latent".
            callback_on_step_end: `fn(pipe, step, timestep, callback_kwargs) -> dict` after each step.
            crop: how video frames reach the Synchformer: "center_crop" (released) or "pad" (letterbox).

        Returns:
            `CineDubPipelineOutput` with `audios` trimmed to each row's duration and `sample_rate`.
        """
        device = self._execution_device
        if clip_embeds is None or sync_embeds is None:
            if video is None:
                raise ValueError("give a `video`, or its precomputed `clip_embeds` and `sync_embeds`")
            videos = video if isinstance(video, list | tuple) else [video]
            if duration is None:
                from ..media import video_duration

                duration = [video_duration(v) for v in videos]
            durations = [float(d) for d in _rows(duration, len(videos), "duration")]
            self._check_durations(durations)
            clip_embeds, sync_embeds = self.encode_video(videos, durations, device, crop=crop)
        batch_size = clip_embeds.shape[0] if isinstance(clip_embeds, torch.Tensor) else len(clip_embeds)

        transcripts = [None if is_no_transcript(t) else t for t in _rows(transcript, batch_size, "transcript")]
        if transcript_embeds is not None and transcript is None:
            transcripts = [_PRECOMPUTED] * batch_size
        prompts = [None if is_no_sound_prompt(p) else p for p in _rows(audio_prompt, batch_size, "audio_prompt")]
        if audio_prompt_embeds is not None and audio_prompt is None:
            prompts = [_PRECOMPUTED] * batch_size
        tasks = [t if t is not None else self._infer_task(tr, p)
                 for t, tr, p in zip(_rows(task, batch_size, "task"), transcripts, prompts)]  # fmt: skip
        durations = [
            float(d) if d is not None else self.window_seconds for d in _rows(duration, batch_size, "duration")
        ]
        self.check_inputs(
            batch_size, transcripts, prompts, tasks, durations, output_type, callback_on_step_end_tensor_inputs
        )
        guidance = [g if g is not None else DEFAULT_GUIDANCE[t]
                    for g, t in zip(_rows(guidance_scale, batch_size, "guidance_scale"), tasks)]  # fmt: skip

        # 1. Encode (once per call)
        if transcript_embeds is None:
            transcript_embeds, transcript_attention_mask = self.encode_transcript(transcripts, device)
        if audio_prompt_embeds is None:
            audio_prompt_embeds, audio_prompt_attention_mask = self.encode_audio_prompt(prompts, device)
        references = self.encode_reference_audio(reference_audio, batch_size, generator, device)
        # 2. Prepare latents (after the reference noise, as released)
        self._num_inference_steps = num_inference_steps
        self.scheduler.set_timesteps(num_inference_steps, device=device)
        dtype = self.transformer.dtype
        latents = self.prepare_latents(batch_size, generator, latents, device, torch.float32)

        # 3. Rows with and without a reference voice run as separate groups: each row gets what it would alone.
        groups = [[i for i in range(batch_size) if (references[i] is not None) == has] for has in (False, True)]
        groups = [g for g in groups if g]
        self._num_timesteps = len(self.scheduler.timesteps)
        self._interrupt = False
        with self.progress_bar(total=self._num_timesteps * len(groups)) as progress_bar:
            for rows in groups:
                index = torch.tensor(rows, device=device)
                conditions = self.transformer.embed_conditions(
                    audio_prompt_embeds=None if audio_prompt_embeds is None else audio_prompt_embeds[index],
                    audio_prompt_attention_mask=None
                    if audio_prompt_attention_mask is None
                    else audio_prompt_attention_mask[index],
                    transcript_embeds=None if transcript_embeds is None else transcript_embeds[index],
                    transcript_attention_mask=None
                    if transcript_attention_mask is None
                    else transcript_attention_mask[index],
                    clip_embeds=clip_embeds[index]
                    if isinstance(clip_embeds, torch.Tensor)
                    else [clip_embeds[i] for i in rows],
                    sync_embeds=sync_embeds[index]
                    if isinstance(sync_embeds, torch.Tensor)
                    else [sync_embeds[i] for i in rows],
                    seconds_start=torch.zeros(len(rows)),
                    seconds_total=torch.tensor([min(durations[i], self.window_seconds) for i in rows]),
                    reference_latents=torch.stack([references[i] for i in rows])
                    if references[rows[0]] is not None
                    else None,
                    audio_prompt_is_null=torch.tensor([prompts[i] is None for i in rows]),
                    transcript_is_null=torch.tensor([transcripts[i] is None for i in rows]),
                ).to(device=device, dtype=dtype)
                scale = torch.tensor([guidance[i] for i in rows], device=device).view(-1, 1, 1)
                latents[index] = self._denoise(latents[index], conditions, scale, generator, progress_bar,
                                               callback_on_step_end, callback_on_step_end_tensor_inputs)  # fmt: skip

        # 4. Decode and trim
        if output_type == "latent":
            audios = latents
        else:
            audio = self.vae.decode(latents.to(self.vae.dtype)).sample.float()  # [B, 1, window samples]
            lengths = [round(d / self.window_seconds * audio.shape[-1]) for d in durations]
            trimmed = [audio[i, :, :n] for i, n in enumerate(lengths)]
            if len(set(lengths)) == 1:
                audios = torch.stack(trimmed)
                audios = audios.cpu().numpy() if output_type == "np" else audios
            else:
                audios = [a.cpu().numpy() if output_type == "np" else a for a in trimmed]
        self.maybe_free_model_hooks()
        if not return_dict:
            return (audios,)
        return CineDubPipelineOutput(audios=audios, sample_rate=self.sample_rate)

    def _denoise(self, latents, conditions, scale, generator, progress_bar, callback, callback_inputs):
        """The scheduler loop for one group of rows, CFG as one batched [cond; null] pass."""
        self.scheduler.set_timesteps(self._num_inference_steps, device=latents.device)
        use_cfg = bool((scale != 1).any())
        batched = CineDubConditions.cat([conditions, conditions.null()]) if use_cfg else conditions
        dtype = self.transformer.dtype
        step_kwargs = self._step_kwargs(generator)  # once per call, not per step
        for i, t in enumerate(self.scheduler.timesteps):
            if self.interrupt:
                break
            model_input = self.scheduler.scale_model_input(latents, t)
            time = self._model_time(t).to(latents.device).expand(latents.shape[0])
            if use_cfg:
                v_cond, v_null = (
                    self.transformer(torch.cat([model_input, model_input]).to(dtype), torch.cat([time, time]), batched)
                    .sample.float()
                    .chunk(2)
                )
                v = v_null + (v_cond - v_null) * scale
            else:
                v = self.transformer(model_input.to(dtype), time, batched).sample.float()
            latents = self.scheduler.step(v, t, latents, **step_kwargs, return_dict=False)[0]
            if callback is not None:
                step_tensors = {"latents": latents}
                outputs = callback(self, i, t, {k: step_tensors[k] for k in callback_inputs})
                latents = outputs.pop("latents", latents)
            progress_bar.update()
        return latents

    def _step_kwargs(self, generator) -> dict:
        """Pass `generator` to schedulers whose `step` takes one (the SDE samplers)."""
        import inspect

        accepts = "generator" in inspect.signature(self.scheduler.step).parameters
        return {"generator": generator} if accepts and not isinstance(generator, list) else {}
