"""Media I/O on PyAV and soundfile: audio in and out, video frames at a rate, and muxing a dub into a video copy."""

from __future__ import annotations

import os
from pathlib import Path

import av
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


def encode_audio(container, stream, samples: np.ndarray, sample_rate: int = SAMPLE_RATE) -> None:
    """Encode mono float `samples` into an audio `stream` of an output `container`, 1024 samples a frame, and flush."""
    samples = np.ascontiguousarray(samples, dtype=np.float32)
    for start in range(0, len(samples), 1024):
        frame = av.AudioFrame.from_ndarray(samples[None, start : start + 1024], format="fltp", layout="mono")
        frame.sample_rate, frame.pts = sample_rate, start
        container.mux(stream.encode(frame))
    container.mux(stream.encode(None))


def mux_audio(
    video_path: str | os.PathLike, audio: np.ndarray, output_path: str | os.PathLike, sample_rate: int = SAMPLE_RATE,
    bit_rate: int = 128000,
) -> Path:  # fmt: skip
    """Write a copy of the video with `audio` as its only audio track: the video stream is copied, not re-encoded;
    the audio is AAC, trimmed or zero-padded to the video's length. Written to a temporary file, then renamed."""
    video_path, output_path = Path(video_path), Path(output_path)
    if output_path.resolve() == video_path.resolve():
        raise ValueError(f"--out: refusing to overwrite the input video {video_path}")
    duration = video_duration(video_path)
    samples = np.zeros(int(round(duration * sample_rate)), np.float32)
    audio = np.asarray(audio, np.float32).reshape(-1)[: len(samples)]
    samples[: len(audio)] = audio

    def write(tmp: Path) -> None:
        _, source = _open_video(video_path, "video")
        with source, av.open(str(tmp), "w", format="mp4") as target:
            video_in = source.streams.video[0]
            video_out = target.add_stream_from_template(video_in)
            sound = target.add_stream("aac", rate=sample_rate, layout="mono")
            sound.bit_rate = bit_rate
            for packet in source.demux(video_in):
                if packet.dts is None:
                    continue
                packet.stream = video_out
                target.mux(packet)
            encode_audio(target, sound, samples, sample_rate)

    write_atomic(output_path, write)
    return output_path
