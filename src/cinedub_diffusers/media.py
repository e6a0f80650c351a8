"""Media I/O on PyAV and soundfile: audio in and out, video frames at a rate, and muxing a dub into a video copy."""

from __future__ import annotations

import heapq
import io
import os
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import av
import av.logging
import numpy as np
import soundfile as sf

from ._files import write_atomic

SAMPLE_RATE = 16000


def _check_file(path: str | os.PathLike, argument: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{argument}: no such file: {path}")
    return path


def resample(audio: np.ndarray, source_rate: int, target_rate: int = SAMPLE_RATE) -> np.ndarray:
    """Band-limited resampling of mono float audio with libswresample (deterministic)."""
    audio = np.ascontiguousarray(audio, dtype=np.float32)
    if source_rate == target_rate or len(audio) == 0:
        return audio
    frame = av.AudioFrame.from_ndarray(audio[None, :], format="flt", layout="mono")
    frame.sample_rate = source_rate
    resampler = av.AudioResampler(format="flt", layout="mono", rate=target_rate)
    out = [f.to_ndarray()[0] for f in resampler.resample(frame)] + [f.to_ndarray()[0] for f in resampler.resample(None)]
    return np.concatenate(out).astype(np.float32)


def load_audio(path: str | os.PathLike, sample_rate: int = SAMPLE_RATE, argument: str = "audio") -> np.ndarray:
    """Decode any common audio (or the audio track of a video) to mono float32 at `sample_rate`.

    Channels are averaged, as the released loader does.
    """
    path = _check_file(path, argument)
    try:
        with av.open(str(path)) as container:
            if not container.streams.audio:
                raise ValueError(f"{argument}: {path} has no audio track")
            stream = container.streams.audio[0]
            # float planar at the target rate, channels kept (then averaged, as the released loader does)
            resampler = av.AudioResampler(format="fltp", layout=stream.layout.name, rate=sample_rate)
            chunks = [f.to_ndarray() for frame in container.decode(stream) for f in resampler.resample(frame)]
            chunks += [f.to_ndarray() for f in resampler.resample(None)]
    except (av.error.InvalidDataError, UnicodeDecodeError):
        raise ValueError(f"{argument}: {path} is not a media file PyAV can read") from None
    if not chunks:
        raise ValueError(f"{argument}: {path} holds no audio samples")
    return np.concatenate(chunks, axis=1).mean(axis=0).astype(np.float32)


def write_wav(path: str | os.PathLike, audio: np.ndarray, sample_rate: int = SAMPLE_RATE) -> Path:
    """Write float audio (`[samples]` or `[channels, samples]`) as 16-bit PCM, via a temporary file."""
    path = Path(path)
    audio = np.asarray(audio, dtype=np.float32)
    data = audio.T if audio.ndim == 2 else audio
    write_atomic(path, lambda tmp: sf.write(tmp, np.clip(data, -1, 1), sample_rate, subtype="PCM_16", format="WAV"))
    return path


# ----------------------------------------------------------------------------------------------------------------------
# Video
# ----------------------------------------------------------------------------------------------------------------------

SYNCHFORMER_SEGMENT_SECONDS = 16 / 25  # one Synchformer segment: 16 frames at 25 fps


def _open_video(path: str | os.PathLike, argument: str):
    path = _check_file(path, argument)
    try:
        container = av.open(str(path))
    except (av.error.InvalidDataError, UnicodeDecodeError):
        raise ValueError(f"{argument}: {path} is not a media file PyAV can read") from None
    if not container.streams.video:
        container.close()
        raise ValueError(f"{argument}: {path} has no video stream")
    return path, container


def video_duration(path: str | os.PathLike, argument: str = "video") -> float:
    """Seconds of the video stream (the container's duration when the stream does not say)."""
    path, container = _open_video(path, argument)
    with container:
        stream = container.streams.video[0]
        if stream.duration is not None and stream.time_base is not None:
            return float(stream.duration * stream.time_base)
        if container.duration is not None:
            return container.duration / 1e6
    raise ValueError(f"{argument}: {path} does not state its duration")


def read_frames(
    path: str | os.PathLike, rates: tuple[float, ...], duration: float | None = None, argument: str = "video"
) -> dict[float, np.ndarray]:
    """Decode once and sample RGB frames at each rate: for tick k / rate (k < int(duration * rate)), the first decoded
    frame at or after the tick. Constant and variable frame rates alike; rotation metadata is applied.

    Returns `{rate: uint8 [n, H, W, 3]}`.
    """
    duration = video_duration(path, argument) if duration is None else duration
    ticks = {rate: [k / rate for k in range(int(duration * rate + 1e-9))] for rate in rates}
    out: dict[float, np.ndarray] = {}
    filled = dict.fromkeys(rates, 0)
    last = None
    path, container = _open_video(path, argument)
    with container:
        stream = container.streams.video[0]
        try:
            for frame in container.decode(stream):
                time = float(frame.pts * stream.time_base) if frame.pts is not None else (frame.time or 0.0)
                if all(filled[rate] == len(ticks[rate]) for rate in rates):
                    break
                image = None
                for rate in rates:
                    while filled[rate] < len(ticks[rate]) and ticks[rate][filled[rate]] <= time + 1e-6:
                        image = image if image is not None else _rotated(frame)
                        if rate not in out:  # written in place: no list of frames, no stacking copy
                            out[rate] = np.empty((len(ticks[rate]), *image.shape), np.uint8)
                        out[rate][filled[rate]] = image
                        filled[rate] += 1
                last = frame
        except av.error.InvalidDataError:
            raise ValueError(f"{argument}: {path} is corrupt (decoding failed)") from None
    if last is None:
        raise ValueError(f"{argument}: {path} has no decodable video frames")
    tail = _rotated(last)
    for rate in rates:  # ticks after the last frame's timestamp (rounding at the end) take the last frame
        if rate not in out:
            out[rate] = np.empty((len(ticks[rate]), *tail.shape), np.uint8)
        out[rate][filled[rate] :] = tail
    return out


def _rotated(frame) -> np.ndarray:
    image = frame.to_ndarray(format="rgb24")
    rotation = int(round(getattr(frame, "rotation", 0) or 0))
    return np.ascontiguousarray(np.rot90(image, k=rotation // 90)) if rotation % 360 else image


# ----------------------------------------------------------------------------------------------------------------------
# Output: the dubbed copy of a video
# ----------------------------------------------------------------------------------------------------------------------

DUB_CONTAINERS = {"mp4": "mp4", "mkv": "matroska", "webm": "webm", "mov": "mov"}  # extension: libavformat muxer
_DUB_SUFFIXES = {**{c: c for c in DUB_CONTAINERS}, "m4v": "mp4"}  # an output suffix: the container it is written in


@contextmanager
def _libav_messages() -> Iterator[None]:
    """Keep libav's error messages (so an `FFmpegError` can say what went wrong) without printing them."""
    previous = av.logging.get_level()
    if previous is None or previous < av.logging.ERROR:
        av.logging.set_level(av.logging.ERROR)
    try:
        with av.logging.Capture():
            yield
    finally:
        av.logging.set_level(previous)


def _problem(error: av.error.FFmpegError) -> str:
    """An FFmpeg error in a few words: its name, and libav's own message when it logged one."""
    message = " ".join(str(error.log[2]).split()) if getattr(error, "log", None) else ""
    name = error.strerror or type(error).__name__
    return f"{name} ({message})" if message else name


def _audio_encoder(container: str) -> str | None:
    """The dub's audio encoder in `container` (Opus in webm, AAC in the others), or None when PyAV lacks it."""
    name = "libopus" if container == "webm" else "aac"
    try:
        av.Codec(name, "w")
    except (ValueError, av.error.FFmpegError):
        return None
    return name


def _add_audio_stream(target, encoder: str, sample_rate: int, bit_rate: int | None = None):
    """Add the dub's mono audio stream; Opus at 48 kHz, its native rate (libavformat misstates where lower-rate Opus
    starts in WebM), fed float samples."""
    sound = target.add_stream(encoder, rate=48000 if encoder == "libopus" else sample_rate, layout="mono")
    if encoder == "libopus":
        sound.format = "flt"
    if bit_rate:
        sound.bit_rate = bit_rate
    return sound


def _holds(container: str, stream) -> bool:
    """Whether a dub in `container` can hold a copy of the input video `stream`: libavformat's own answer, from the
    header of a trial file in memory with the dub's streams."""
    encoder = _audio_encoder(container)
    if encoder is None:
        return False
    try:
        with _libav_messages(), av.open(io.BytesIO(), "w", format=DUB_CONTAINERS[container]) as trial:
            trial.add_stream_from_template(stream)
            _add_audio_stream(trial, encoder, SAMPLE_RATE)
            trial.start_encoding()
    except (ValueError, av.error.FFmpegError):
        return False
    return True


def _cannot_hold(container: str, stream, path: Path, flag: str) -> ValueError:
    """The error for a dub container that cannot hold the video `stream` of `path`, naming the containers that can."""
    able = [c for c in DUB_CONTAINERS if c != container and _holds(c, stream)]
    codec = stream.codec_context.name
    if _audio_encoder(container) is None:
        why = f"{container} needs an {'Opus' if container == 'webm' else 'AAC'} encoder, which this PyAV build lacks"
    else:
        why = f"{container} cannot hold the {codec} video (stream #{stream.index}) of {path}"
    fix = f"use {' or '.join(able)}" if able else "no container a dub is written in (mp4, mkv, webm, mov) can"
    return ValueError(f"{flag}: {why}; {fix}")


def choose_dub_container(video_path: str | os.PathLike, container: str | None = None) -> str:
    """The container (as its extension) to write a dub of `video_path` in: decided from the input alone, before any
    model work.

    `None` or "auto": mp4 when it holds the input's video stream, else webm for VP8/VP9/AV1 (with Opus audio), else
    mkv, else mov. A named container ("mp4", "mkv", "webm", "mov") that cannot hold the stream raises `ValueError`
    naming those that can. The dub's audio is AAC, or Opus in webm.
    """
    if container not in (None, "auto", *DUB_CONTAINERS):
        raise ValueError(f"--container: {container!r} is not one of auto, {', '.join(DUB_CONTAINERS)}")
    path, source = _open_video(video_path, "video")
    with source:
        stream = source.streams.video[0]
        if container not in (None, "auto"):
            if _holds(container, stream):
                return container
            raise _cannot_hold(container, stream, path, "--container")
        order = ("mp4", "webm", "mkv", "mov") if stream.codec_context.name in ("vp8", "vp9", "av1") else DUB_CONTAINERS
        chosen = next((c for c in order if _holds(c, stream)), None)
        if chosen is None:
            raise ValueError(
                f"video: {path}: no container a dub is written in (mp4, mkv, webm, mov) holds its "
                f"{stream.codec_context.name} video (stream #{stream.index})"
            )
        return chosen


@dataclass(frozen=True)
class DecodedVideo:
    """What decoding a video stream gives: how many frames, the first one's start and the last one's end (seconds),
    and the stream's time step (seconds), the precision of those times."""

    frames: int
    start: float
    end: float
    tick: float

    @property
    def seconds(self) -> float:
        return self.end - self.start


def _decode_video(stream, packets: Iterable) -> DecodedVideo:
    """Decode `packets` of a video `stream` (then flush): the frame count and the span from the first frame's start
    to the last frame's end (a frame without a duration lasts one nominal frame period)."""
    period = 1 / float(stream.average_rate or stream.guessed_rate or 25)
    count, start, end = 0, float("inf"), float("-inf")
    for packet in [*(p for p in packets if p.buffer_size), None]:  # empty packets (a demuxer's flush) skipped
        for frame in stream.decode(packet):
            count += 1
            if frame.pts is None:
                continue
            time = float(frame.pts * frame.time_base)
            duration = float(frame.duration * frame.time_base) if frame.duration else period
            start, end = min(start, time), max(end, time + duration)
    tick = float(stream.time_base) if stream.time_base else 0.0
    return DecodedVideo(count, start if count else 0.0, end if count else 0.0, tick)


def _interleaved(video: list, audio: list, video_offset: int) -> Iterator:
    """Video and audio packets in time order (by dts, the last known one where a packet has none), each stream's own
    order kept; the video's times moved back by `video_offset` (its time base)."""

    def keyed(packets: list, offset: int):
        last = float("-inf")
        for number, packet in enumerate(packets):
            if packet.dts is not None:
                last = float((packet.dts - offset) * packet.time_base)
            yield last, number, packet

    for _, _, packet in heapq.merge(keyed(video, video_offset), keyed(audio, 0), key=lambda item: item[:2]):
        yield packet


def _encoded_audio(stream, samples: np.ndarray, sample_rate: int) -> list:
    """Encode mono float `samples` (at `sample_rate`) with an audio `stream` of an opened output container, in frames
    of its encoder's size, flushed; resampled to the stream's rate where it differs."""
    codec = stream.codec_context
    samples = resample(samples, sample_rate, codec.sample_rate) if codec.sample_rate != sample_rate else samples
    samples = np.ascontiguousarray(samples, dtype=np.float32)
    size = codec.frame_size or 1024
    packets = []
    for start in range(0, len(samples), size):
        frame = av.AudioFrame.from_ndarray(samples[None, start : start + size], format=codec.format.name, layout="mono")
        frame.sample_rate, frame.pts = codec.sample_rate, start
        packets += stream.encode(frame)
    return packets + stream.encode(None)


def encode_audio(container, stream, samples: np.ndarray, sample_rate: int = SAMPLE_RATE) -> None:
    """Encode mono float `samples` into an audio `stream` of an output `container` (AAC: 1024 samples a frame), and
    flush."""
    container.start_encoding()
    for packet in _encoded_audio(stream, samples, sample_rate):
        container.mux(packet)


def verify_dub(
    path: str | os.PathLike, source: DecodedVideo, audio_seconds: float, label: str | os.PathLike | None = None
) -> None:
    """Check a written dub as a player will read it, or raise `RuntimeError` (one line, naming `label` and the
    stream): one video and one audio stream; every video frame decodes; frame count and span equal the `source`'s;
    the audio lasts `audio_seconds` (up to the encoder's padding of its last frame) and starts where the video does."""
    label = label or path
    with _libav_messages(), av.open(str(path)) as dub:
        if len(dub.streams.video) != 1 or len(dub.streams.audio) != 1:
            raise RuntimeError(f"{label}: holds {len(dub.streams.video)} video, {len(dub.streams.audio)} audio streams")
        video, sound = dub.streams.video[0], dub.streams.audio[0]
        what = f"{label}: video stream #{video.index} ({video.codec_context.name})"
        samples, rate, video_packets = 0, sound.codec_context.sample_rate, []
        try:
            for packet in [*dub.demux(video, sound), None]:
                if packet is not None and packet.stream.type == "video":
                    video_packets.append(packet)
                elif packet is None or packet.buffer_size:
                    for frame in sound.decode(packet):
                        samples, rate = samples + frame.samples, frame.sample_rate
            got = _decode_video(video, video_packets)
        except av.error.FFmpegError as error:
            raise RuntimeError(f"{what}: does not decode: {_problem(error)}") from None
        tolerance = max(got.tick, source.tick) + 1e-6
        if got.frames != source.frames:
            raise RuntimeError(f"{what}: {got.frames} frames decode, the input has {source.frames}")
        if abs(got.seconds - source.seconds) > tolerance:
            raise RuntimeError(f"{what}: lasts {got.seconds:.3f} s, the input's video {source.seconds:.3f} s")
        what = f"{label}: audio stream #{sound.index} ({sound.codec_context.name})"
        padding = (sound.codec_context.frame_size or 1024) / rate
        if not audio_seconds - 2 / rate <= samples / rate <= audio_seconds + padding + 2 / rate:
            raise RuntimeError(f"{what}: {samples / rate:.3f} s of audio decode, {audio_seconds:.3f} s were written")
        starts = [None if s.start_time is None else float(s.start_time * s.time_base) for s in (video, sound)]
        tolerance = max(float(video.time_base), float(sound.time_base)) + 1e-6
        if None in starts or abs(starts[0] - starts[1]) > tolerance:
            raise RuntimeError(f"{what}: starts at {starts[1]} s, the video at {starts[0]} s")


def mux_audio(
    video_path: str | os.PathLike, audio: np.ndarray, output_path: str | os.PathLike, sample_rate: int = SAMPLE_RATE,
    bit_rate: int = 128000,
) -> Path:  # fmt: skip
    """Write a copy of the video with `audio` as its only audio track, in the container the output's suffix names
    (.mp4, .mkv, .webm or .mov; `choose_dub_container` picks one that holds the input's video).

    Every video packet is copied, not re-encoded, on a timeline moved to start at 0; the audio (AAC, Opus in webm)
    starts there too, trimmed or zero-padded to the video's length (its first frame's start to its last frame's end).
    The file is written under a temporary name and checked (`verify_dub`) before it is renamed into place: on any
    failure nothing is left, and the error is one line naming the file, the stream and the problem.
    """
    video_path, output_path = Path(video_path), Path(output_path)
    if output_path.resolve() == video_path.resolve():
        raise ValueError(f"--out: refusing to overwrite the input video {video_path}")
    container = _DUB_SUFFIXES.get(output_path.suffix.lower().lstrip("."))
    if container is None:
        raise ValueError(f"--out: {output_path}: a dub is written as .mp4 (.m4v), .mkv, .webm or .mov")
    audio = np.asarray(audio, np.float32).reshape(-1)
    write_atomic(
        output_path, lambda tmp: _write_dub(video_path, audio, tmp, output_path, container, sample_rate, bit_rate)
    )
    return output_path


def _write_dub(
    video_path: Path, audio: np.ndarray, tmp: Path, output_path: Path, container: str, sample_rate: int, bit_rate: int
) -> None:
    """`mux_audio`'s work, into `tmp` (errors name `output_path`)."""
    path, source = _open_video(video_path, "video")
    with source:
        video_in = source.streams.video[0]
        where = f"{path}: video stream #{video_in.index} ({video_in.codec_context.name})"
        if not _holds(container, video_in):
            raise _cannot_hold(container, video_in, path, f"--out: {output_path}")
        try:
            with _libav_messages():
                packets = [p for p in source.demux(video_in) if p.buffer_size]  # only the flush packet is skipped
                reference = _decode_video(video_in, packets)
        except av.error.FFmpegError as error:
            raise ValueError(f"video: {where}: {_problem(error)}") from None
        if not reference.frames:
            raise ValueError(f"video: {where}: no decodable video frames")
        offset = min((p.pts for p in packets if p.pts is not None), default=0)
        samples = np.zeros(int(round(reference.seconds * sample_rate)), np.float32)
        samples[: min(len(samples), len(audio))] = audio[: len(samples)]
        stage = f"{output_path}: creating the file"  # the header: PyAV opens the file only then
        try:
            with _libav_messages(), av.open(str(tmp), "w", format=DUB_CONTAINERS[container]) as target:
                video_out = target.add_stream_from_template(video_in)
                sound = _add_audio_stream(target, _audio_encoder(container), sample_rate, bit_rate)
                target.start_encoding()
                encoding = f"{output_path}: audio stream #{sound.index} ({sound.codec_context.name})"
                copying = f"{output_path}: video stream #{video_out.index} ({video_in.codec_context.name}, copied)"
                stage = encoding
                audio_packets = _encoded_audio(sound, samples, sample_rate)
                for packet in _interleaved(packets, audio_packets, offset):
                    if packet.stream.type == "video":
                        stage = copying
                        packet.pts = None if packet.pts is None else packet.pts - offset
                        packet.dts = None if packet.dts is None else packet.dts - offset
                        packet.stream = video_out
                    else:
                        stage = encoding
                    target.mux_one(packet)  # interleaved above: an error is the packet's own, not a buffered one's
                stage = f"{output_path}: finishing the file"
        except av.error.FFmpegError as error:
            raise RuntimeError(f"{stage}: {_problem(error)}") from None
    verify_dub(tmp, reference, len(samples) / sample_rate, label=output_path)
