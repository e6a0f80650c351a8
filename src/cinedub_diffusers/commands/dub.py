"""`cinedub dub VIDEO`: one video, any length, written as STEM.wav and STEM.dubbed.mp4."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from ._shared import (
    at_least,
    check_encoders,
    feature_options,
    generation_options,
    lora_specs,
    quiet_warnings,
    text_argument,
    write_outputs,
)

if TYPE_CHECKING:
    from ..validation import FeatureFile, VideoInfo

EXIT_CODES = (
    "exit status: 0 written; 1 bad input or a failed run (an `error:` line says which argument and what to do); "
    "2 bad command line (usage); 130 interrupted (nothing half-written is left)"
)


def register(commands) -> None:
    """Add `dub` to the `cinedub` subcommand parsers."""
    parser = commands.add_parser(
        "dub",
        parents=[generation_options()],
        help="dub a video: write <stem>.wav and <stem>.dubbed.mp4",
        description="Generate the audio of a video clip (speech from a semantic-bundled transcript, sound effects "
        "from a caption, or both) and mux it into a copy of the video. The input is never modified. Every input is "
        "checked before the model loads.",
        epilog=EXIT_CODES,
    )
    parser.add_argument(
        "video",
        help="the video to dub, of any length (longer than the model's 10 s window: dubbed "
        "window by window and joined)",
    )
    parser.add_argument("--transcript", help="semantic-bundled transcript, e.g. 'A man says: <S>Hi.<E>', or @FILE")
    parser.add_argument(
        "--transcript-file",
        metavar="SUBTITLES",
        help="the transcript as timed subtitles, scene.srt or scene.vtt (speakers from WebVTT <v Name> "
        "tags or a NAME: prefix); instead of --transcript",
    )
    parser.add_argument(
        "--speaker-descriptions",
        metavar='NAME="DESCRIPTION"',
        action="append",
        default=[],
        help='how a speaker of the transcript sounds, e.g. Anna="a woman with a low voice" (repeatable)',
    )
    parser.add_argument(
        "--window-batch",
        type=at_least(1),
        default=1,
        metavar="N",
        help="long videos: windows generated in one batch (faster on a GPU; voices then carry over from "
        "earlier batches)",
    )
    parser.add_argument(
        "--max-window-seconds", type=float, metavar="S", help="long videos: the longest window (default: the model's)"
    )
    parser.add_argument(
        "--overlap-seconds", type=float, metavar="S", help="long videos: the crossfade between windows (default 1)"
    )
    parser.add_argument(
        "--words-per-second",
        type=float,
        metavar="R",
        help="long videos: the speaking rate that places transcript lines without times (default 2.5)",
    )
    parser.add_argument("--sound-prompt", help="caption of the sound effects, or @FILE")
    parser.add_argument(
        "--reference-audio", help="voice(s) to clone: A.wav or A.wav,B.wav (packed into 3 s; at most two are used)"
    )
    parser.add_argument(
        "--voices-from-video",
        action="store_true",
        help="with --transcript-file (timed, speaker-labelled): take each speaker's voice from the video's own sound "
        "track, inside their cues and away from the others'; written as voices/<speaker>.wav and voices/voices.json "
        "beside the dub",
    )
    parser.add_argument(
        "--voice",
        metavar="NAME=FILE",
        action="append",
        default=[],
        help="with --transcript-file: the voice of one speaker of the subtitles (repeatable; with "
        "--voices-from-video it replaces that speaker's voice from the video)",
    )
    parser.add_argument(
        "--clip-features",
        metavar="NPY",
        help="precomputed CLIP features [T, 1024] at 8 per second (.npy), with --sync-features: the video frames are "
        "then not encoded (the video is still muxed)",
    )
    parser.add_argument(
        "--sync-features", metavar="NPY", help="precomputed Synchformer features [T, 768] at 24 per second"
    )
    parser.add_argument("--task", choices=["v2a", "v2s", "v2sa"], help="default: inferred from what is given")
    parser.add_argument(
        "--out",
        help="output folder for STEM.wav and STEM.dubbed.mp4 (default: the video's folder); or a file name for the "
        "dubbed video, NAME.mp4 (.mkv, .webm, .mov: its container), with NAME.wav beside it; or NAME.wav",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    parser.set_defaults(func=run)


def _dub_outputs(out: str | None, video):
    """(wav, dubbed video, whether --out named the video file) for `--out`: a folder (STEM.wav, STEM.dubbed.mp4),
    NAME.mp4 / .mkv / .webm / .mov (NAME.wav beside it), or NAME.wav (NAME.mp4 beside it)."""
    if out is not None and not Path(out).is_dir():
        path, suffix = Path(out), Path(out).suffix.lower()
        if suffix in (".mp4", ".mkv", ".webm", ".mov"):
            return path.with_suffix(".wav"), path, True
        if suffix == ".wav":
            return path, path.with_suffix(".mp4"), False
        if suffix in (".m4v", ".avi", ".flv", ".ts", ".mp3", ".flac", ".m4a", ".aac", ".ogg", ".opus"):
            raise ValueError(
                f"--out {out}: cinedub writes a WAV and a copy of the video in mp4, mkv, webm or mov; "
                "give a folder, NAME.mp4 (.mkv, .webm, .mov) or NAME.wav"
            )
    folder = Path(out) if out else video.parent
    return folder / f"{video.stem}.wav", folder / f"{video.stem}.dubbed.mp4", False


@dataclass
class DubRequest:
    """A dub request that passed every check (`check_request`): what the pipeline is called with, where it writes."""

    video: Path
    wav_path: Path
    mp4_path: Path
    transcript: str | list | None  # a bundled transcript, or the segments of a subtitles file
    sound_prompt: str | None
    task: str
    reference_audio: str | list | dict | None  # a dict by speaker with --voice / --voices-from-video
    clip: FeatureFile | None
    sync: FeatureFile | None
    clip_info: VideoInfo
    descriptions: dict
    long_video: bool
    long_form: dict
    loras: list[tuple[str, float]]
    notes: list[str] = field(default_factory=list)
    voices: dict = field(default_factory=dict)  # --voices-from-video: each speaker's `VoiceChoice`
    voice_files: dict = field(default_factory=dict)  # --voice: each named speaker's file
    voices_folder: Path | None = None  # where `voices` are written, beside the dub


def check_request(args: argparse.Namespace, read_at_files: bool = True) -> DubRequest:
    """Every input of a `cinedub dub` request (the parsed command line, or the web app's equivalent namespace), checked
    before the model loads; raise ValueError / FileNotFoundError with a one-line message naming the flag.

    `read_at_files=False` takes a transcript or sound prompt starting with @ literally (the web app: a page must not
    read the server's files). `args.reference_audio` is "A.wav,B.wav" or a list of paths."""
    from .._files import check_writable_folder
    from ..transcript import BundledTranscript, is_no_sound_prompt, is_no_transcript
    from ..validation import (
        CLIP_RATE,
        SYNC_RATE,
        check_duration,
        check_features,
        check_reference_audio,
        check_video,
        model_info,
        resolve_task,
    )

    long_form = {
        "window_batch": args.window_batch,
        "max_window_seconds": args.max_window_seconds,
        "overlap_seconds": args.overlap_seconds,
        "words_per_second": args.words_per_second,
    }
    notes = []
    video = Path(args.video)
    if not video.is_file():
        raise FileNotFoundError(f"VIDEO: no such file: {video}")
    wav_path, mp4_path, named = _dub_outputs(args.out, video)
    from ..media import choose_dub_container  # the dubbed copy's container, from the input, before the model loads

    if not named:  # the suffix is the container chosen
        mp4_path = mp4_path.with_suffix(f".{choose_dub_container(video, args.container)}")
    elif args.container not in ("auto", mp4_path.suffix.lower()[1:]):
        raise ValueError(f"--container {args.container}: --out names a {mp4_path.suffix} file ({mp4_path})")
    else:
        choose_dub_container(video, mp4_path.suffix.lower()[1:])
    for path in (wav_path, mp4_path):
        if path.resolve() == video.resolve():
            raise ValueError(f"--out: {path} is the input video; choose another --out")
        if path.is_dir():
            raise ValueError(f"--out: {path} is a folder")
        if path.exists() and not args.overwrite:
            raise ValueError(f"{path} exists; pass --overwrite to replace it")
    check_writable_folder(wav_path.parent, "--out")
    if args.feature_cache is not None:
        check_writable_folder(Path(args.feature_cache), "--feature-cache")
    text = text_argument if read_at_files else lambda value, name: value
    transcript = text(args.transcript, "transcript")
    sound_prompt = text(args.sound_prompt, "sound-prompt")
    segments = _subtitles(args, transcript)
    has_transcript = segments is not None or not is_no_transcript(transcript)
    has_prompt = not is_no_sound_prompt(sound_prompt)
    if has_transcript and segments is None:
        try:
            BundledTranscript.parse(transcript)
        except ValueError as error:
            raise ValueError(f"--transcript: {error}") from None
    task = resolve_task(has_transcript, has_prompt, args.task, "--transcript", "--sound-prompt")
    info = model_info(args.model)
    if (args.clip_features is None) != (args.sync_features is None):
        raise ValueError("--clip-features and --sync-features go together: give both, or neither to encode the video")
    clip = sync = None
    if args.clip_features is not None:
        clip = check_features(args.clip_features, None, CLIP_RATE, info.clip_embed_dim, "--clip-features", "CLIP")
        sync = check_features(
            args.sync_features, None, SYNC_RATE, info.sync_embed_dim, "--sync-features", "Synchformer"
        )
    check_encoders(info, has_transcript, has_prompt, clip is None, " (or pass precomputed features)")
    clip_info = check_video(video, "VIDEO")
    windowed = clip is None and _fits_windows(info.window_seconds)  # frames are read window by window
    check_duration(
        clip_info.duration,
        clip_info.fps,
        None if windowed else info.window_seconds,
        "VIDEO",
        needs_frames=clip is None,
    )
    descriptions, long_video = _plan_long_form(
        args,
        clip_info,
        info.window_seconds,
        transcript if segments is None else segments,
        task,
        windowed,
        long_form,
    )
    for feature, flag in ((clip, "--clip-features"), (sync, "--sync-features")):
        if feature is not None and abs(feature.seconds - clip_info.duration) > 0.5:
            notes.append(f"{flag}: {feature.path} covers {feature.seconds:.2f} s of a {clip_info.duration:.2f} s clip")
    references = args.reference_audio or []
    if isinstance(references, str):
        references = [r.strip() for r in references.split(",") if r.strip()]
    for reference in references:
        if not Path(reference).is_file():
            raise FileNotFoundError(f"--reference-audio: no such file: {reference}")
    if references:
        references, warnings = check_reference_audio(references, "--reference-audio")
        notes += warnings
    reference_audio = None if not references else references[0] if len(references) == 1 else references
    voices, voice_files, voices_folder = _speaker_voices(args, segments, references, video, wav_path.parent)
    if voices or voice_files:
        reference_audio = {**{k: c.audio for k, c in voices.items()}, **voice_files}
    loras = lora_specs(args)
    from ..utils.torch_utils import check_device

    check_device(args.device)  # last: it imports torch (seconds), the checks above need not
    return DubRequest(
        video,
        wav_path,
        mp4_path,
        transcript if segments is None else segments,
        sound_prompt,
        task,
        reference_audio,
        clip,
        sync,
        clip_info,
        descriptions,
        long_video,
        long_form,
        loras,
        notes,
        voices,
        voice_files,
        voices_folder,
    )


def dub_video(pipe, request: DubRequest, args: argparse.Namespace) -> None:
    """Dub a checked request with a loaded pipeline (window by window for a long video) and write its wav and dubbed
    copy, both or neither. `args` gives the sampler options (--steps, --guidance, --seed, --crop, the features')."""
    import torch

    clip, sync, duration = request.clip, request.sync, request.clip_info.duration
    call = {
        "transcript": request.transcript,
        "audio_prompt": request.sound_prompt,
        "reference_audio": request.reference_audio,
        "task": request.task,
        "num_inference_steps": args.steps,
        "guidance_scale": args.guidance,
        "crop": args.crop,
        "generator": torch.Generator().manual_seed(args.seed),
    }
    with quiet_warnings(args.model):
        if request.long_video:  # window by window, through the same components
            from ..pipelines import CineDubLongFormPipeline

            options = feature_options(args)
            options.pop("feature_cache")  # refused for long videos by _plan_long_form
            out = CineDubLongFormPipeline.from_pipe(pipe)(
                video=str(request.video),
                speaker_descriptions=request.descriptions or None,
                **request.long_form,
                **call,
                **options,
            )
        else:
            out = pipe(
                video=str(request.video) if clip is None else None,
                clip_embeds=None if clip is None else [clip.load()],
                sync_embeds=None if sync is None else [sync.load()],
                duration=None if clip is None else duration,
                **call,
                **feature_options(args),
            )
    write_outputs(
        request.video,
        out.audios[0][0],
        out.sample_rate,
        request.wav_path,
        request.mp4_path,
        None if clip is None else duration,
    )
    if request.voices:
        from ..voices_from_video import write_voices

        write_voices(request.voices_folder, request.voices, request.voice_files)


def run(args: argparse.Namespace) -> int:
    """`cinedub dub`: check every input, then load the model, dub and write both outputs (or neither)."""
    try:
        request = check_request(args)  # everything the request points at, before the model loads
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    for note in request.notes:
        print(f"warning: {note}", file=sys.stderr)
    try:
        from ..pipelines.loading import load_pipeline

        pipe = load_pipeline(args.model, args.device, args.dtype, request.loras)
        dub_video(pipe, request, args)
    except (ValueError, FileNotFoundError, RuntimeError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {request.wav_path}\nwrote {request.mp4_path}")
    if request.voices:
        print(f"wrote {request.voices_folder}/ (the voices taken from the video: voices.json says from where)")
    return 0


def _subtitles(args: argparse.Namespace, transcript: str | None) -> list | None:
    """The segments of --transcript-file (None without one)."""
    if args.transcript_file is None:
        return None
    if transcript is not None:
        raise ValueError("--transcript and --transcript-file: give one of them")
    from ..transcript import read_subtitles

    return read_subtitles(args.transcript_file, "--transcript-file")


def _speaker_voices(
    args: argparse.Namespace, segments: list | None, references: list, video: Path, folder: Path
) -> tuple[dict, dict, Path | None]:
    """--voice NAME=FILE (checked) and --voices-from-video (each other speaker's voice, taken from the video's track
    now, before the model loads): (voices from the video, files by speaker, the folder the voices are written to)."""
    from ..longform import speaker_key
    from ..validation import check_reference_audio

    from_video = getattr(args, "voices_from_video", False)
    given = getattr(args, "voice", None) or []
    if not (from_video or given):
        return {}, {}, None
    flag = "--voices-from-video" if from_video else "--voice"
    if segments is None:
        raise ValueError(f"{flag}: give the transcript as timed, speaker-labelled subtitles (--transcript-file)")
    if references:
        raise ValueError(f"{flag} and --reference-audio: give voices by speaker with --voice NAME=FILE")
    speakers = list(dict.fromkeys(k for k in map(speaker_key, segments) if k is not None))
    files = {}
    for item in given:
        name, equals, path = item.partition("=")
        name, path = name.strip(), path.strip()
        if not equals or not name or not path:
            raise ValueError(f"--voice {item!r}: give NAME=FILE, e.g. ANNA=anna.wav")
        if name not in speakers:
            known = ", ".join(speakers) or "no one: the subtitles name no speaker"
            raise ValueError(f"--voice {item}: {name} speaks no cue of the subtitles (the speakers: {known})")
        if not Path(path).is_file():
            raise FileNotFoundError(f"--voice {item}: no such file: {path}")
        check_reference_audio([path], f"--voice {name}")
        files[name] = path
    if not from_video:
        return {}, files, None
    voices_folder = folder / "voices"
    if voices_folder.exists() and not args.overwrite:
        raise ValueError(f"{voices_folder} exists; pass --overwrite to replace it")
    from ..voices_from_video import TooLittleSpeech, voices_from_video

    try:
        voices = voices_from_video(video, segments, speakers=[k for k in speakers if k not in files], argument="VIDEO")
    except TooLittleSpeech as error:
        raise ValueError(f"--voices-from-video: {error}; give their voice with --voice {error.speaker}=FILE") from None
    except ValueError as error:
        message = str(error)
        raise ValueError(message if message.startswith("VIDEO") else f"--voices-from-video: {message}") from None
    return voices, files, voices_folder


def _fits_windows(window: float) -> bool:
    from ..longform import MIN_WINDOW_SECONDS

    return window >= 2 * MIN_WINDOW_SECONDS


def _plan_long_form(
    args, clip_info, window: float, transcript, task: str, windowed: bool, options: dict
) -> tuple[dict, bool]:
    """Check a long video's plan before the model loads (the windows fit the segments, the described speakers
    speak); return --speaker-descriptions as a dict, and whether the video is dubbed window by window (it is longer
    than the window, has timed segments, or a long-video option is set)."""
    from ..longform import DEFAULT_OVERLAP_SECONDS, WORDS_PER_SECOND, place_segments, plan_windows, speaker_key
    from ..transcript import to_segments

    descriptions = {}
    for item in args.speaker_descriptions:
        name, equals, text = item.partition("=")
        if not equals or not name.strip() or not text.strip():
            raise ValueError(f'--speaker-descriptions {item!r}: give NAME="a description", e.g. Anna="a woman"')
        descriptions[name.strip()] = text.strip()
    chosen = [f"--{k.replace('_', '-')}" for k, v in options.items() if v not in (None, 1)]
    chosen += ["--speaker-descriptions"] if descriptions else []
    chosen += [] if isinstance(transcript, str | None) else ["--transcript-file"]
    long = clip_info.duration > window + 1 / clip_info.fps + 1e-6 or not isinstance(transcript, str | None)
    if not windowed:
        if chosen:
            raise ValueError(f"{chosen[0]}: long-video options need the video's frames (leave out --clip-features)")
        return descriptions, False
    if not (long or chosen):
        return descriptions, False
    if args.feature_cache is not None:
        raise ValueError("--feature-cache: not used for videos longer than the model's window; leave it out")
    max_window = window if args.max_window_seconds is None else args.max_window_seconds
    if max_window > window:
        raise ValueError(f"--max-window-seconds {max_window:g}: the model generates {window:g} s at a time")
    overlap = DEFAULT_OVERLAP_SECONDS if args.overlap_seconds is None else args.overlap_seconds
    rate = WORDS_PER_SECOND if args.words_per_second is None else args.words_per_second
    if not rate > 0:
        raise ValueError(f"--words-per-second must be positive, got {args.words_per_second:g}")
    segments = [] if task == "v2a" else place_segments(to_segments(transcript), clip_info.duration, rate)
    try:
        plan_windows(clip_info.duration, segments, max_window, overlap)
    except ValueError as error:
        flags = {"`max_window_seconds`": "--max-window-seconds", "`overlap_seconds`": "--overlap-seconds"}
        message = str(error)
        for name, flag in flags.items():
            message = message.replace(name, flag)
        raise ValueError(f"VIDEO: {message}") from None
    speakers = {speaker_key(s) for s in segments}
    unknown = sorted(k for k in descriptions if k not in speakers)
    if unknown:
        raise ValueError(f"--speaker-descriptions: {', '.join(unknown)} speak(s) no segment of the transcript")
    return descriptions, True
