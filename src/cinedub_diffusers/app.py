"""The web app (`cinedub app`, and `app.py` for a Hugging Face Space): dub a video in a page, or through its `/dub` API.

The model loads once per process. Each request is checked by `commands.dub.check_request` (the CLI's checks and
one-line messages) and dubbed by `commands.dub.dub_video` into a fresh folder of Gradio's cache, through a pipeline
object of its own (shared components, its own scheduler), so that concurrent requests neither race on the
pipeline's per-call state nor on a scheduler swap. A failed dub removes its folder.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .commands.dub import check_request, dub_video
from .utils.import_utils import import_optional

# name shown -> diffusers scheduler class (docs/schedulers.md); the first is the model's own (the released sampler)
SCHEDULERS = {
    "released: DPM-Solver++(2M) SDE": None,
    "DPM-Solver++(2M), deterministic": "EDMDPMSolverMultistepScheduler",
    "UniPC": "UniPCMultistepScheduler",
    "DDIM": "DDIMScheduler",
    "Euler": "EulerDiscreteScheduler",
}
DEFAULT_STEPS = 100  # the released demo's, as `cinedub dub --steps`
MAX_SEED = 2**32 - 1  # seeds the page draws (`--seed` takes up to 2**64 - 1)
EXAMPLE_TRANSCRIPT = "A woman says warmly: <S>Welcome back. Did you find the key?<E>"
_FLAGS = ("--transcript", "--sound-prompt")  # the inputs as the CLI's messages name them


def _gradio():
    """Gradio (the `app` extra), with its analytics off unless the environment says otherwise."""
    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
    return import_optional("gradio", why="cinedub app")


def request_pipeline(pipe, scheduler: str):
    """A pipeline over `pipe`'s components (shared, not copied) with a scheduler of its own: `scheduler` (a name of
    `SCHEDULERS`) built from `pipe.scheduler.config`, or a copy of `pipe.scheduler` for the released one."""
    import diffusers

    from .pipelines.pipeline_cinedub import released_ode_scheduler_config

    if scheduler not in SCHEDULERS:
        raise ValueError(f"scheduler {scheduler!r}: choose one of {', '.join(SCHEDULERS)}")
    name = SCHEDULERS[scheduler]
    if name is None:
        own = type(pipe.scheduler).from_config(pipe.scheduler.config)
    elif name == "EDMDPMSolverMultistepScheduler":
        own = diffusers.EDMDPMSolverMultistepScheduler(**released_ode_scheduler_config())
    else:
        own = getattr(diffusers, name).from_config(pipe.scheduler.config)
    return type(pipe).from_pipe(pipe, scheduler=own)


def spectrogram(samples: np.ndarray, sample_rate: int, height: int = 256, width: int = 768) -> np.ndarray:
    """A log-magnitude spectrogram of a mono waveform as an RGB image (low frequencies at the bottom), 0 to 80 dB below
    the peak mapped from dark blue through red to yellow; `height` x `width` pixels."""
    samples = np.asarray(samples, dtype=np.float32).reshape(-1)
    n_fft, hop = 1024, max(sample_rate // 100, len(samples) // (4 * width), 1)  # a long video: a bounded STFT
    if len(samples) < n_fft:
        samples = np.pad(samples, (0, n_fft - len(samples)))
    frames = np.lib.stride_tricks.sliding_window_view(samples, n_fft)[::hop] * np.hanning(n_fft)
    power = np.abs(np.fft.rfft(frames, axis=1)).T ** 2  # [frequency, time]
    db = 10 * np.log10(np.maximum(power, 1e-12))
    level = np.clip((db - db.max() + 80) / 80, 0, 1)[::-1]
    rows = np.linspace(0, level.shape[0] - 1, height).astype(int)
    columns = np.linspace(0, level.shape[1] - 1, width).astype(int)
    level = level[rows][:, columns]
    anchors = np.array([[10, 10, 40], [90, 20, 120], [210, 50, 60], [250, 160, 40], [250, 250, 180]], np.float32)
    where = np.linspace(0, 1, len(anchors))
    image = np.stack([np.interp(level, where, anchors[:, c]) for c in range(3)], axis=-1)
    return image.astype(np.uint8)


def speaker_line(transcript: str | None, name: str | None, description: str | None, text: str | None) -> str:
    """`transcript` with one more semantic-bundled line: `<Description> says: <S>text<E>` ("Anna says:" from a name
    alone). Raise ValueError for an empty text."""
    from .longform import describe
    from .transcript import TranscriptSegment

    if not (text or "").strip():
        raise ValueError("the speaker line needs what is said (the text)")
    name = (name or "").strip() or None
    segment = TranscriptSegment("", text.strip(), speaker=name)
    line = str(TranscriptSegment(describe(segment, {name or "": (description or "").strip()}), text.strip()))
    return f"{transcript.strip()} {line}" if (transcript or "").strip() else line


def _option(parse, value, flag: str):
    """A value from the page through the CLI's own argparse type (`at_least(1)`, `seed_value`, ...), with its message
    as `--flag: message`."""
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    try:
        return parse(str(value))
    except argparse.ArgumentTypeError as error:
        raise ValueError(f"{flag}: {error}") from None


def _file_path(value) -> str | None:
    """A filepath from an upload (a path, a dict with "path", or Gradio's FileData), None for none."""
    if value is None or value == "":
        return None
    if isinstance(value, dict):
        return value.get("path") or value.get("video")
    return str(getattr(value, "path", value))


class CineDubApp:
    """The loaded model and what every request of the page shares: the `cinedub dub` defaults, the output cache."""

    def __init__(self, model: str, device: str = "cpu", dtype: str = "float32", loras=(), pipe=None):
        from .cli import build_parser
        from .pipelines.loading import load_pipeline
        from .validation import model_info

        self.model, self.device = model, device
        self.info = model_info(model)
        self.defaults = build_parser().parse_args(["dub", "VIDEO", "--model", model, "--device", device])
        self.defaults.dtype = dtype
        self.pipe = pipe if pipe is not None else load_pipeline(model, device, dtype, list(loras))

    def namespace(self, **values) -> argparse.Namespace:
        """The `cinedub dub` arguments of one request: the CLI's defaults, then `values`."""
        return argparse.Namespace(**{**vars(self.defaults), **values})

    def describe_video(self, video) -> str:
        """The uploaded video's duration and frame rate (or the one-line error for a video the CLI refuses)."""
        from .validation import check_video

        path = _file_path(video)
        if path is None:
            return ""
        try:
            info = check_video(path, "VIDEO")
        except (ValueError, FileNotFoundError) as error:
            return f"**error:** {_public(str(error), path)}"
        text = f"{info.duration:.2f} s at {info.fps:g} fps"
        window = self.info.window_seconds
        if window is not None and info.duration > window:
            text += f"; longer than the model's {window:g} s window: dubbed window by window"
        return text

    @staticmethod
    def describe_task(transcript: str | None, subtitles, sound_prompt: str | None) -> str:
        """The task the request infers (v2s speech, v2a sound effects, v2sa both), or why it has none."""
        from .transcript import is_no_sound_prompt, is_no_transcript
        from .validation import resolve_task

        has_transcript = _file_path(subtitles) is not None or not is_no_transcript(transcript or None)
        try:
            task = resolve_task(has_transcript, not is_no_sound_prompt(sound_prompt or None), None, *_FLAGS)
        except ValueError as error:
            return str(error)
        return {"v2s": "v2s: speech", "v2a": "v2a: sound effects", "v2sa": "v2sa: speech and sound effects"}[task]

    def dub(
        self,
        video,
        transcript: str | None,
        subtitles,
        sound_prompt: str | None,
        voices,
        steps: float,
        seed: float,
        guidance: float | None,
        scheduler: str,
        voices_from_video: bool = False,
        progress=None,
    ):
        """Dub one request: (the dubbed video, its wav, a spectrogram, the seed used). With `voices_from_video`, each
        speaker of the (speaker-labelled) subtitles is cloned from the video's own sound track (`--voices-from-video`).
        A bad input raises ValueError with the CLI's one-line message (server paths shown as file names); a failure
        leaves no file behind."""
        import soundfile

        from .commands._shared import at_least, guidance_scale, seed_value

        video_path = _file_path(video)
        if video_path is None:
            raise ValueError("VIDEO: upload a video to dub")
        voices = [_file_path(v) for v in (voices or []) if _file_path(v) is not None]
        options = {
            "steps": _option(at_least(1), steps, "--steps"),
            "seed": _option(seed_value, seed, "--seed"),
            "guidance": None if guidance in (None, "") else _option(guidance_scale, guidance, "--guidance"),
        }
        pipe = request_pipeline(self.pipe, scheduler or next(iter(SCHEDULERS)))
        folder = Path(tempfile.mkdtemp(prefix="cinedub-", dir=_cache_folder()))
        try:
            args = self.namespace(
                video=video_path,
                transcript=(transcript or "").strip() or None,
                transcript_file=_file_path(subtitles),
                sound_prompt=(sound_prompt or "").strip() or None,
                reference_audio=voices,
                voices_from_video=bool(voices_from_video),
                out=str(folder),
                **options,
            )
            request = check_request(args, read_at_files=False)
            if progress is not None:
                progress(0, desc="dubbing")
            dub_video(pipe, request, args)
            samples, sample_rate = soundfile.read(request.wav_path, dtype="float32", always_2d=True)
            image = spectrogram(samples.mean(axis=1), sample_rate)
        except (ValueError, FileNotFoundError, RuntimeError, OSError) as error:
            shutil.rmtree(folder, ignore_errors=True)
            message = str(error).replace(f"{folder}{os.sep}", "")  # our own outputs by their names
            raise ValueError(_public(message, video_path, *voices, _file_path(subtitles))) from None
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            raise
        return str(request.mp4_path), str(request.wav_path), image, options["seed"]


def _cache_folder() -> str:
    """Gradio's cache folder (`GRADIO_TEMP_DIR`, else the system's temp/gradio): what it serves from in place."""
    _gradio()
    folder = Path(import_optional("gradio.utils").get_upload_folder())
    folder.mkdir(parents=True, exist_ok=True)
    return str(folder)


def _public(message: str, *paths: str | None) -> str:
    """`message` with each server-side path replaced by its file name (the page shows what the user uploaded)."""
    for path in sorted((p for p in paths if p), key=len, reverse=True):
        message = message.replace(str(path), Path(path).name)
    return message


def build_app(
    model: str = "synth-tiny",
    device: str = "cpu",
    dtype: str = "float32",
    loras=(),
    concurrency: int = 1,
    pipe=None,
):
    """The Gradio page over one loaded model; its dub function is the `/dub` API endpoint. `concurrency` requests are
    dubbed at once, the others queue."""
    gr = _gradio()
    app = CineDubApp(model, device, dtype, loras, pipe)

    def dub(
        video,
        transcript,
        subtitles,
        sound_prompt,
        voices,
        steps,
        seed,
        guidance,
        scheduler,
        voices_from_video=False,
        progress=gr.Progress(track_tqdm=True),
    ):
        try:
            return app.dub(
                video,
                transcript,
                subtitles,
                sound_prompt,
                voices,
                steps,
                seed,
                guidance,
                scheduler,
                voices_from_video,
                progress,
            )
        except ValueError as error:
            raise gr.Error(str(error), print_exception=False) from None

    def add_line(transcript, name, description, text):
        try:
            return speaker_line(transcript, name, description, text), ""
        except ValueError as error:
            raise gr.Error(str(error), print_exception=False) from None

    with gr.Blocks(title="CineDub", analytics_enabled=False) as demo:
        gr.Markdown(
            f"# CineDub\nDub a video: speech from a transcript, sound effects from a caption, or both. "
            f"Model: `{model}`."
        )
        with gr.Row():
            with gr.Column():
                video = gr.Video(label="Video", sources=["upload"], elem_id="video-input")
                video_info = gr.Markdown(elem_id="video-info")
                with gr.Tab("Transcript"):
                    transcript = gr.Textbox(
                        label="Transcript (semantic-bundled)",
                        placeholder=EXAMPLE_TRANSCRIPT,
                        lines=3,
                        elem_id="transcript",
                    )
                    with gr.Accordion("Add a speaker line", open=False):
                        with gr.Row():
                            line_name = gr.Textbox(label="Name", placeholder="Anna")
                            line_description = gr.Textbox(label="Description", placeholder="a woman with a low voice")
                        line_text = gr.Textbox(label="Text", placeholder="Did you find the key?")
                        add = gr.Button("Add line", size="sm")
                with gr.Tab("Subtitles"):
                    subtitles = gr.File(label="Subtitles (SRT / WebVTT)", file_types=[".srt", ".vtt"])
                sound_prompt = gr.Textbox(label="Sound effects caption", placeholder="rain on a tin roof", lines=1)
                with gr.Accordion("Reference voices", open=False):
                    voices = gr.File(
                        label="One or two voices to clone (packed into 3 s)",
                        file_count="multiple",
                        file_types=["audio"],
                    )
                    from_video = gr.Checkbox(
                        label="Or take each speaker's voice from the video's own sound track (needs subtitles that "
                        "name the speakers)",
                        value=False,
                        elem_id="voices-from-video",
                    )
                task = gr.Textbox(label="Task (inferred)", interactive=False, elem_id="task")
                with gr.Accordion("Advanced", open=False):
                    steps = gr.Slider(1, 200, value=DEFAULT_STEPS, step=1, label="Steps")
                    with gr.Row():
                        seed = gr.Number(value=0, precision=0, minimum=0, label="Seed")
                        guidance = gr.Number(value=None, minimum=0, label="Guidance (empty: the model's default)")
                    scheduler = gr.Dropdown(list(SCHEDULERS), value=next(iter(SCHEDULERS)), label="Scheduler")
                with gr.Row():
                    run = gr.Button("Dub", variant="primary", elem_id="dub-button")
                    again = gr.Button("Again with another seed", elem_id="again-button")
            with gr.Column():
                result = gr.Video(label="Dubbed video", interactive=False, elem_id="result-video")
                wav = gr.Audio(label="Audio (wav)", type="filepath", format="wav", interactive=False)
                image = gr.Image(label="Spectrogram", type="numpy", interactive=False, format="png")
                used_seed = gr.Number(label="Seed used", precision=0, interactive=False, elem_id="used-seed")

        inputs = [video, transcript, subtitles, sound_prompt, voices, steps, seed, guidance, scheduler, from_video]
        outputs = [result, wav, image, used_seed]
        private = {"api_visibility": "private", "queue": False}
        video.change(app.describe_video, video, video_info, **private)
        for source in (transcript, subtitles, sound_prompt):
            source.change(app.describe_task, [transcript, subtitles, sound_prompt], task, **private)
        add.click(add_line, [transcript, line_name, line_description, line_text], [transcript, line_text], **private)
        dubbing = {"concurrency_id": "dub", "concurrency_limit": concurrency}
        run.click(dub, inputs, outputs, api_name="dub", **dubbing)
        again.click(lambda: random.randint(0, MAX_SEED), None, seed, **private).then(
            dub, inputs, outputs, api_visibility="private", **dubbing
        )
    demo.queue(default_concurrency_limit=concurrency)
    return demo


def launch(demo, host: str | None = "127.0.0.1", port: int | None = 7860, **kwargs):
    """Serve `demo` (analytics off, no share link), system fonts only: the page loads nothing from outside. A host
    or port of None is Gradio's (GRADIO_SERVER_NAME / GRADIO_SERVER_PORT, else 127.0.0.1:7860)."""
    gr = _gradio()
    theme = gr.themes.Default(
        font=["ui-sans-serif", "system-ui", "sans-serif"], font_mono=["ui-monospace", "monospace"]
    )
    return demo.launch(server_name=host, server_port=port, share=False, theme=theme, show_error=True, **kwargs)
