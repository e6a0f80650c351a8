# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""CineDubLongFormPipeline: a video of any length, dubbed window by window through the one-window pipeline."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping

import numpy as np
import torch
from diffusers.callbacks import MultiPipelineCallbacks, PipelineCallback
from diffusers.utils import replace_example_docstring

from ..longform import (
    DEFAULT_OVERLAP_SECONDS,
    WORDS_PER_SECOND,
    Window,
    WindowOutput,
    given_voices,
    join_windows,
    place_segments,
    plan_windows,
    speaker_key,
    speaker_speech,
    window_gains,
    window_references,
)
from ..media import probed_duration, read_frame_windows
from ..transcript import TranscriptSegment, is_no_sound_prompt, to_segments
from ..validation import resolve_task
from ..video_processor import clip_pixel_values, synchformer_pixel_values
from .pipeline_cinedub import CineDubPipeline
from .pipeline_output import CineDubPipelineOutput

EXAMPLE_DOC_STRING = """
    Examples:
        ```py
        >>> from cinedub_diffusers import CineDubLongFormPipeline, CineDubPipeline

        >>> pipe = CineDubPipeline.from_pretrained("./cinedub-diffusers")
        >>> long_pipe = CineDubLongFormPipeline.from_pipe(pipe)  # the same components, no copy
        >>> output = long_pipe(
        ...     video="episode.mp4",
        ...     transcript=Path("episode.srt"),  # speakers from `NAME:` prefixes or WebVTT `<v Name>` tags
        ...     speaker_descriptions={"ANNA": "A young woman says warmly:"},
        ...     reference_audio={"ANNA": "anna.wav"},
        ... )
        >>> audio = output.audios[0, 0]  # the whole video's length, at output.sample_rate

        >>> # every speaker's voice taken from the scene's own sound track
        >>> output = long_pipe(video="scene.mp4", transcript=Path("scene.fr.srt"), voices_from_video=True)
        ```
"""


class CineDubLongFormPipeline(CineDubPipeline):
    r"""Dub a video of any length: windows of at most the model's 10 s, planned on the transcript's segment times,
    each dubbed by [`CineDubPipeline.__call__`] with its own segments, visual features, start and voices, then joined
    with equal-power crossfades and matched loudness into one waveform of the video's length.

    It has the components of [`CineDubPipeline`] (the video encoders are needed: frames are encoded window by
    window); build it from a loaded pipeline with `CineDubLongFormPipeline.from_pipe(pipe)`, which shares them.
    """

    def check_long_form_inputs(
        self,
        video,
        generator,
        output_type: str,
        window_batch: int,
        max_window_seconds: float,
        words_per_second: float,
    ) -> None:
        """Check the arguments only long videos have, before anything is decoded."""
        if not isinstance(video, str | os.PathLike):
            raise ValueError("`video`: long videos are dubbed one at a time: give one path")
        if output_type not in ("np", "pt"):
            raise ValueError(f"`output_type` must be 'np' or 'pt' for a long video, got {output_type!r}")
        if isinstance(generator, list):
            raise ValueError("`generator`: give one generator for a long video (its windows draw from it in turn)")
        if isinstance(window_batch, bool) or not isinstance(window_batch, int) or window_batch < 1:
            raise ValueError(f"`window_batch` must be a positive integer, got {window_batch!r}")
        if self.image_encoder is None or self.video_encoder is None:
            raise ValueError(
                "a long video needs the pipeline's image_encoder and video_encoder (its frames are encoded window "
                "by window)"
            )
        if max_window_seconds > self.window_seconds + 1e-9:
            raise ValueError(
                f"`max_window_seconds` ({max_window_seconds}) exceeds the model's window ({self.window_seconds:g} s)"
            )
        if not words_per_second > 0:
            raise ValueError(f"`words_per_second` must be positive, got {words_per_second!r}")

    def plan(
        self,
        video: str | os.PathLike,
        transcript,
        task: str | None,
        has_prompt: bool,
        duration: float,
        max_window_seconds: float,
        overlap_seconds: float,
        words_per_second: float,
    ) -> tuple[str, list[TranscriptSegment], list[Window]]:
        """The task, the segments (placed on the timeline) and the windows of a video of `duration` seconds."""
        segments = place_segments(to_segments(transcript), duration, words_per_second)
        task = resolve_task(bool(segments), has_prompt, task, "`transcript`", "`audio_prompt`")
        windows = plan_windows(duration, segments if task != "v2a" else [], max_window_seconds, overlap_seconds)
        return task, segments, windows

    @torch.no_grad()
    @replace_example_docstring(EXAMPLE_DOC_STRING)
    def __call__(
        self,
        video: str | os.PathLike,
        transcript=None,
        audio_prompt: str | None = None,
        reference_audio=None,
        task: str | None = None,
        duration: float | None = None,
        max_window_seconds: float | None = None,
        overlap_seconds: float | None = None,
        words_per_second: float | None = None,
        speaker_descriptions: Mapping[str, str] | None = None,
        voices_from_video: bool = False,
        window_batch: int = 1,
        num_inference_steps: int = 100,
        guidance_scale: float | None = None,
        generator: torch.Generator | None = None,
        output_type: str = "np",
        return_dict: bool = True,
        return_windows: bool = False,
        attention_kwargs: dict | None = None,
        callback_on_step_end: Callable | PipelineCallback | MultiPipelineCallbacks | None = None,
        callback_on_step_end_tensor_inputs: list[str] = ["latents"],  # noqa: B006 (diffusers convention)
        crop: str | None = None,
        feature_batch_size: int | None = None,
    ) -> CineDubPipelineOutput | tuple:
        r"""Dub one video of any length.

        Args:
            video (`str` or `os.PathLike`):
                The video file. Its frames are decoded once, window by window.
            transcript (`str`, `os.PathLike`, `BundledTranscript` or `list`, *optional*):
                What is said: a semantic-bundled transcript, a `.srt` / `.vtt` subtitle file (a `Path`), or a list of
                `TranscriptSegment`s / dicts, which may say when each is spoken (`start`, `end`) and by whom
                (`speaker`). Segments without times are placed at `words_per_second`.
            audio_prompt (`str`, *optional*):
                A sound-effect caption for every window.
            reference_audio (`str`, `list` or `dict`, *optional*):
                Voices to clone: a dict by speaker, or one voice / a list of voices for the speakers in order of first
                appearance. A speaker without one takes 3 s of their own speech from an earlier window (or, with
                `voices_from_video`, from the video's own sound track).
            task (`str`, *optional*):
                "v2a", "v2s" or "v2sa"; inferred from the transcript and prompt when omitted. Windows in which no one
                speaks are dubbed "v2a" with a prompt, else left silent.
            duration (`float`, *optional*):
                Seconds to dub (default: the video's).
            max_window_seconds (`float`, *optional*):
                The longest window (default and at most: the model's, 10 s).
            overlap_seconds (`float`, *optional*, defaults to 1.0):
                The crossfade between neighbouring windows; windows are cut in pauses, never inside a segment.
            words_per_second (`float`, *optional*, defaults to 2.5):
                The speaking rate that places segments without times.
            speaker_descriptions (`dict[str, str]`, *optional*):
                The description written before each speaker's utterances, by speaker (e.g.
                `{"ANNA": "A young woman says warmly:"}`).
            voices_from_video (`bool`, *optional*, defaults to `False`):
                Take each speaker's voice from the video's own sound track (`voices_from_video.voices_from_video`):
                up to 3 s of clean speech from inside their cues, at least 0.2 s away from every other cue. Needs a
                timed, speaker-labelled transcript; speakers given a voice in `reference_audio` keep it. Each window
                clones the voices of its first two speakers. Raises `ValueError` for a video without an audio track,
                and `voices_from_video.TooLittleSpeech` for a speaker with less than 1.5 s of clean speech.
            window_batch (`int`, *optional*, defaults to 1):
                Windows dubbed in one batch (faster where memory allows).
            num_inference_steps, guidance_scale, attention_kwargs, callback_on_step_end,
            callback_on_step_end_tensor_inputs, crop, feature_batch_size:
                As in [`CineDubPipeline.__call__`], for every window.
            generator (`torch.Generator`, *optional*):
                One generator; the windows draw from it in turn.
            output_type (`str`, *optional*, defaults to `"np"`):
                "np" or "pt".
            return_dict (`bool`, *optional*, defaults to `True`):
                Whether to return a [`CineDubPipelineOutput`] rather than a tuple.
            return_windows (`bool`, *optional*, defaults to `False`):
                Also return what each window made (`CineDubPipelineOutput.windows`, a list of `WindowOutput`).

        Examples:

        Returns:
            [`CineDubPipelineOutput`] or `tuple`: `audios` of shape `(1, 1, samples)`, exactly the video's length.
        """
        # 1. Check inputs
        max_window = self.window_seconds if max_window_seconds is None else max_window_seconds
        overlap = DEFAULT_OVERLAP_SECONDS if overlap_seconds is None else overlap_seconds
        rate = WORDS_PER_SECOND if words_per_second is None else words_per_second
        self.check_long_form_inputs(video, generator, output_type, window_batch, max_window, rate)
        crop = self.default_crop(crop)
        total = probed_duration(video) if duration is None else float(duration)
        has_prompt = not is_no_sound_prompt(audio_prompt)

        # 2. Plan the windows, and each speaker's voice and description
        task, segments, windows = self.plan(video, transcript, task, has_prompt, total, max_window, overlap, rate)
        speakers = list(dict.fromkeys(k for k in map(speaker_key, segments) if k is not None))
        given = given_voices(reference_audio, speakers)
        if voices_from_video:
            from ..voices_from_video import voices_from_video as take_voices

            taken = take_voices(video, transcript, speakers=[k for k in speakers if k not in given])
            given = {**{key: choice.audio for key, choice in taken.items()}, **given}
        descriptions = dict(speaker_descriptions or {})
        unknown = [k for k in descriptions if k not in speakers]
        if unknown:
            raise ValueError(
                f"`speaker_descriptions` names {unknown}, who speak no segment; the speakers are {speakers}"
            )

        # 3. Dub the windows, `window_batch` at a time: frames -> features -> one-window call
        window_call = {
            "audio_prompt": audio_prompt if has_prompt else None,
            "num_inference_steps": num_inference_steps,
            "guidance_scale": guidance_scale,
            "generator": generator,
            "attention_kwargs": attention_kwargs,
            "callback_on_step_end": callback_on_step_end,
            "callback_on_step_end_tensor_inputs": callback_on_step_end_tensor_inputs,
        }
        device = self._execution_device
        frames = read_frame_windows(
            video, (25, 8), [(w.start, w.end) for w in windows], transforms=self.frame_transforms(crop)
        )
        sync_size, clip_size = self.video_encoder.config.image_size, self.image_encoder.config.image_size
        generated: dict[str, tuple[int, np.ndarray]] = {}  # each speaker's latest generated speech
        results: list[WindowOutput] = []
        try:
            with self.progress_bar(total=len(windows)) as progress_bar:
                progress_bar.set_description("Windows")
                for first in range(0, len(windows), window_batch):
                    rows, clip_embeds, sync_embeds, references = [], [], [], []
                    for window in windows[first : first + window_batch]:
                        picture = next(frames)
                        text = window.transcript(descriptions) if task != "v2a" else None
                        row_task = task if text is not None or task == "v2a" else "v2a" if has_prompt else None
                        voice, sources = window_references(window, given, generated) if text else (None, {})
                        results.append(
                            WindowOutput(
                                window,
                                np.zeros(0, np.float32),
                                transcript=text,
                                task=row_task,
                                reference_sources=sources,
                            )
                        )
                        if row_task is None:  # speech only, and no one speaks here: silence
                            continue
                        rows.append(results[-1])
                        sync_pixels = synchformer_pixel_values(picture[25], sync_size, crop)
                        sync_embeds.append(self.encode_sync_pixels(sync_pixels, device, feature_batch_size))
                        clip_pixels = clip_pixel_values(picture[8], clip_size)
                        clip_embeds.append(self.encode_clip_pixels(clip_pixels, device, feature_batch_size))
                        references.append(voice)
                        del picture
                    if rows:
                        out = super().__call__(
                            clip_embeds=clip_embeds,
                            sync_embeds=sync_embeds,
                            duration=[r.window.duration for r in rows],
                            seconds_start=[r.window.start for r in rows],
                            transcript=[r.transcript for r in rows],
                            task=[r.task for r in rows],
                            audio_prompt=[window_call["audio_prompt"]] * len(rows),
                            reference_audio=_batch_references(references),
                            output_type="np",
                            **{k: v for k, v in window_call.items() if k != "audio_prompt"},
                        )
                        for row, audio, length in zip(rows, out.audios, out.audio_lengths):
                            row.audio = audio[0, :length].astype(np.float32)
                    for result in results[first:]:
                        if result.task is None:
                            result.audio = np.zeros(round(result.window.duration * self.sample_rate), np.float32)
                        for key, wave in speaker_speech(result.audio, result.window, self.sample_rate).items():
                            generated[key] = (result.window.index, wave)
                    progress_bar.update(len(windows[first : first + window_batch]))
        finally:
            frames.close()  # the video file, at once

        # 4. Join: crossfades, loudness matched between windows, exactly the video's length
        total_samples = int(total * self.sample_rate)
        gains = window_gains([r.audio for r in results])
        for result, gain in zip(results, gains):
            result.gain = gain
        audio = join_windows([r.audio for r in results], windows, total_samples, self.sample_rate, gains)
        self.maybe_free_model_hooks()
        audios = audio[None, None]
        if output_type == "pt":
            audios = torch.from_numpy(audios)
        if not return_dict:
            return (audios,)
        return CineDubPipelineOutput(
            audios=audios,
            sample_rate=self.sample_rate,
            audio_lengths=[total_samples],
            windows=results if return_windows else None,
        )


def _batch_references(references: list):
    """The `reference_audio` of a batch of window rows: None when no row has a voice, one row's voice as it is."""
    if all(voice is None for voice in references):
        return None
    return references if len(references) > 1 else references[0]
