"""Media I/O on PyAV and soundfile: audio in and out, video frames at a rate, and muxing a dub into a video copy."""

from __future__ import annotations

import heapq
import io
import itertools
import os
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import av.logging
import numpy as np
import soundfile as sf

from ._files import write_atomic

# CineDub's audio rate: what the released VAE reads and writes. A loaded pipeline says it itself
# (`pipe.sample_rate`, from `vae.config.sampling_rate`); this constant is the default where no pipeline is at hand
# (media helpers, the synthetic corpus, the metrics, which all read 16 kHz).
SAMPLE_RATE = 16000

# Resampling policy, one resampler per purpose:
# - audio the released model reads as conditioning (reference voices): `reference_audio.resample_as_released`,
#   torchaudio's sinc resampler to the bit, as the released loader does (parity);
# - audio the metrics read: `evaluation.audio.resample_for_metrics`, soxr HQ, what the released harness's
#   `librosa.load(sr=...)` uses (the published figures);
# - everything else (decoded media, the synthetic corpus): `resample` below, libswresample through PyAV.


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
    with _open_media(path, argument) as container:
        if not container.streams.audio:
            raise ValueError(f"{argument}: {path} has no audio track")
        stream = container.streams.audio[0]
        try:
            # float planar at the target rate, channels kept (then averaged, as the released loader does)
            resampler = av.AudioResampler(format="fltp", layout=stream.layout.name, rate=sample_rate)
            chunks = [f.to_ndarray() for frame in container.decode(stream) for f in resampler.resample(frame)]
            chunks += [f.to_ndarray() for f in resampler.resample(None)]
        except av.error.FFmpegError as error:
            raise ValueError(f"{argument}: {path}: {_describe(stream)}: {_av_problem(error)}") from None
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


def _av_problem(error: av.error.FFmpegError) -> str:
    """FFmpeg's message for a PyAV error, with the libav call PyAV names and libav's last log line when there are."""
    message = error.strerror or f"error {error.errno}"
    if isinstance(error.filename, str) and error.filename.endswith("()"):  # e.g. "avcodec_send_packet()"
        message = f"{message} in {error.filename}"
    if error.log and str(error.log[2]).strip():
        message = f"{message} ({str(error.log[2]).strip()})"
    return message


def _describe(stream) -> str:
    """`video stream #0 (h264)`: how an error names the stream it happened in."""
    codec = stream.codec_context.name if stream.codec_context is not None else "no decoder"
    return f"{stream.type} stream #{stream.index} ({codec})"


def _open_media(path: Path, argument: str):
    """`av.open`, with any PyAV error as one line naming the argument and the file."""
    try:
        return av.open(str(path))
    except UnicodeDecodeError:
        raise ValueError(f"{argument}: {path}: container: not a media file PyAV can read") from None
    except av.error.FFmpegError as error:
        what = "not a media file PyAV can read: " if isinstance(error, av.error.InvalidDataError) else ""
        raise ValueError(f"{argument}: {path}: container: {what}{_av_problem(error)}") from None


def _open_video(path: str | os.PathLike, argument: str):
    path = _check_file(path, argument)
    container = _open_media(path, argument)
    if not container.streams.video:
        container.close()
        raise ValueError(f"{argument}: {path} has no video stream")
    return path, container


# Frames are read as the released code reads them, with moviepy 1.0.3: `clip.get_frame(i / fps)` for
# `i < int(clip.duration * fps)`. moviepy reads ffmpeg's constant-rate output (`ffmpeg -i FILE -f image2pipe ...`:
# -vsync cfr at the stream's guessed frame rate, time counted from the file's start time) and returns pipe frame
# `int(clip.fps * t + 1e-5)` (past the end, the last one it read), where `clip.fps` is the tbr ffmpeg prints (snapped to
# x*1000/1001) and `clip.duration` the "Duration:" it prints (to 1/100 s). `_ConstantRateSlots` replays that
# conversion on the decoded frames' timestamps: on a constant-rate source, tick t takes source frame
# floor(fps * t + 1e-5), the frame shown at t; on a variable-rate one, the frame ffmpeg's conversion shows at t.
# Only when the tbr is not the pipe's rate (a variable-rate stream whose timestamps fit no rate up to 210/s, say tbr
# 90000) does moviepy index the pipe at another rate. Where every tick then jumps over 100 frames, moviepy restarts
# ffmpeg with a seek at each tick and returns the first frame at or after t, which `_ShownAt` reproduces; otherwise
# it runs off the pipe's end (a frozen frame), and `_ShownAt` takes the frame shown at t, from the first frame instead.

_MOVIEPY_SNAPPED = (23, 24, 25, 30, 50)  # moviepy replaces a frame rate within 0.01 of x*1000/1001 by x*1000/1001
_REORDER_WINDOW = 4  # frames held back to hand them on in presentation order (packed B-frames come out of order)


@dataclass(frozen=True)
class _Timeline:
    duration: float | None  # moviepy's clip.duration: the container's, to 1/100 s
    fps: float  # moviepy's clip.fps: the tbr ffmpeg prints, snapped
    rate: Fraction  # the rate of ffmpeg's constant-rate output (av_guess_frame_rate)
    origin: int  # microseconds: ffmpeg's input start time, which it subtracts from every timestamp


def _printed_seconds(microseconds: int) -> float:
    """A duration as ffmpeg prints it ("Duration: 00:00:02.56", to the nearest 1/100 s) and moviepy parses it back."""
    seconds, rest = divmod(microseconds + 5000, 1_000_000)
    minutes, seconds = divmod(seconds, 60)
    hours, minutes = divmod(minutes, 60)
    parts = (float(hours), float(minutes), float(f"{seconds}.{100 * rest // 1_000_000:02d}"))
    return sum(factor * part for factor, part in zip((1, 60, 3600), reversed(parts)))  # moviepy's cvsecs


def _printed_frame_rate(rate: Fraction) -> float:
    """A frame rate as ffmpeg prints it ("29.97 tbr", dump.c print_fps) and moviepy 1.0.3 parses and snaps it."""
    value = float(rate)
    hundredths = int(np.rint(np.float32(value * 100)))  # lrintf
    if not hundredths:
        fps = float(f"{value:1.4f}")
    elif hundredths % 100:
        fps = float(f"{value:3.2f}")
    elif hundredths % 100_000:
        fps = float(f"{value:1.0f}")
    else:
        fps = float(f"{value / 1000:1.0f}") * 1000
    coef = 1000.0 / 1001.0
    for x in _MOVIEPY_SNAPPED:
        if fps != x and abs(fps - x * coef) < 0.01:
            fps = x * coef
    return fps


def _timeline(container, stream) -> _Timeline:
    if container.duration is not None:
        duration = _printed_seconds(container.duration)
    elif stream.duration is not None and stream.time_base is not None:
        duration = _printed_seconds(int(round(stream.duration * stream.time_base * 1_000_000)))
    else:
        duration = None
    tbr = stream.base_rate or stream.average_rate  # moviepy reads the tbr, else the fps
    return _Timeline(
        duration=duration,
        fps=_printed_frame_rate(Fraction(tbr)) if tbr else 25.0,
        rate=Fraction(stream.guessed_rate) if stream.guessed_rate else Fraction(25),  # ffmpeg's fallback is 25
        origin=container.start_time if container.start_time is not None else 0,
    )


def _follows_pipe(timeline: _Timeline) -> bool:
    """Whether moviepy's frame rate is the rate of the pipe it reads (always, but for some variable-rate streams)."""
    return abs(timeline.fps / float(timeline.rate) - 1) < 1e-3


def _slots(container, stream, timeline: _Timeline, rates: tuple[float, ...]) -> _ConstantRateSlots | _ShownAt:
    if _follows_pipe(timeline):
        return _ConstantRateSlots(timeline.rate, stream.time_base, timeline.origin, len(container.streams) == 1)
    if all(timeline.fps / rate > 101 for rate in rates):  # moviepy seeks at every tick (a jump of over 100 frames)
        return _ShownAt(stream.time_base, origin=timeline.origin)
    return _ShownAt(stream.time_base)


def _probe(path: str | os.PathLike, argument: str) -> tuple[Path, _Timeline]:
    path, container = _open_video(path, argument)
    with container:
        return path, _timeline(container, container.streams.video[0])


def video_duration(path: str | os.PathLike, argument: str = "video") -> float:
    """The released clip duration: the container's duration to 1/100 s, as ffmpeg prints it and moviepy reads it
    (the video stream's when the container states none)."""
    path, timeline = _probe(path, argument)
    if timeline.duration is None:
        raise ValueError(f"{argument}: {path} does not state its duration")
    return timeline.duration


def probed_duration(path: str | os.PathLike, argument: str = "video") -> float:
    """The clip duration the released CLI gives a request without `dur`: ffprobe's format duration, to the microsecond
    (`seconds_total` and the trim length; the frame ticks use `video_duration`)."""
    path, container = _open_video(path, argument)
    with container:
        if container.duration is not None:
            return float(f"{container.duration / 1_000_000:.6f}")
    return video_duration(path, argument)


def video_start_time(path: str | os.PathLike, argument: str = "video") -> float:
    """Seconds on the file's timeline where tick 0 of `read_frames` (and so sample 0 of a dub) lies, as ffmpeg counts:
    the file's start time (the earliest start of its streams: when the audio starts before the video, the first frame
    shows from then on), or, in a file holding only the video stream, the first frame's time (and where moviepy would
    not read the pipe at its rate, the file's start when it seeks at every tick, else the first frame's time)."""
    path, container = _open_video(path, argument)
    with container:
        stream = container.streams.video[0]
        timeline = _timeline(container, stream)
        slots = _slots(container, stream, timeline, (25, 8))  # the released rates
        try:
            if next(_pipe(container, stream, slots), None) is None:
                raise ValueError(f"{argument}: {path}: {_describe(stream)}: no decodable video frames")
        except av.error.FFmpegError as error:
            raise ValueError(f"{argument}: {path}: {_describe(stream)}: {_av_problem(error)}") from None
        if isinstance(slots, _ShownAt):
            return float(slots.start * slots.out_base)
        return timeline.origin / 1_000_000 + float(slots.start * slots.out_base)


def video_frame_rate(path: str | os.PathLike, argument: str = "video") -> float:
    """The released clip frame rate (moviepy's `clip.fps`): ffmpeg's printed tbr, snapped to x*1000/1001 for x in
    23, 24, 25, 30, 50. Tick t takes pipe frame int(rate * t + 1e-5)."""
    return _probe(path, argument)[1].fps


def _rescale(value: int, source: Fraction, target: Fraction) -> int:
    """av_rescale_q: `value * source / target`, rounded to the nearest integer, halves away from zero."""
    numerator, denominator = value * source.numerator * target.denominator, source.denominator * target.numerator
    quotient, remainder = divmod(abs(numerator), denominator)
    quotient += 2 * remainder >= denominator
    return quotient if numerator >= 0 else -quotient


def _llrintf(value: float) -> int:
    return int(np.rint(np.float32(value)))  # C's llrintf: to single precision, then to the nearest even


class _ConstantRateSlots:
    """ffmpeg's constant-rate conversion (fftools video_sync_process, -vsync cfr): each frame, in presentation order,
    fills the next `copies` output slots, the first `previous` of them with the frame before it. In a file of one
    stream ffmpeg picks its "vscfr" variant: the output starts at the first frame instead of the file's start."""

    def __init__(self, rate: Fraction, time_base: Fraction, origin: int, from_first_frame: bool):
        self.time_base, self.out_base = Fraction(time_base), 1 / Fraction(rate)
        self.from_first_frame = from_first_frame
        self.offset = _rescale(-origin, Fraction(1, 1_000_000), self.time_base)  # ffmpeg's input ts_offset
        self.extra_bits = min(max(29 - (self.out_base.denominator.bit_length() - 1), 0), 16)
        self.fine_base = Fraction(self.out_base.numerator, self.out_base.denominator << self.extra_bits)
        self.default_duration = _rescale(1, self.out_base, self.time_base)  # one output frame, as the filter sets
        self.start = self.next = 0  # the first output slot; the next one
        self.history = [0, 0, 0]

    def push(self, pts: int, duration: int | None) -> tuple[int, int]:
        """`(previous, copies)` for a frame at `pts` lasting `duration` (stream time base)."""
        sync = _rescale(pts + self.offset, self.time_base, self.fine_base) / (1 << self.extra_bits)
        if sync != int(sync):  # ffmpeg nudges off exact midpoints
            sync += (1.0 if sync > 0 else -1.0) / (1 << 17)
        duration = duration if duration and duration > 0 else self.default_duration
        length = duration * (self.time_base.numerator / self.time_base.denominator)
        length /= self.out_base.numerator / self.out_base.denominator
        delta0 = sync - self.next  # drift between the frame and the slot it would take
        delta = delta0 + length
        previous, copies = 0, 1
        if delta0 < 0 < delta:
            delta0 = 0.0  # clipped: the frame starts in the next slot
        if self.from_first_frame and self.next == self.start == 0 and delta0 >= 0.5:  # vscfr: no leading copies
            delta, delta0 = length, 0.0
            self.start = self.next = int(np.rint(sync))
        if delta < -1.1:
            copies = 0
        elif delta > 1.1:
            copies = _llrintf(delta)
            if delta0 > 1.1:
                previous = _llrintf(delta0 - 0.6)
        self.history = [previous, *self.history[:2]]
        self.next += copies
        return previous, copies

    def flush(self) -> int:
        """Slots the last frame fills at the end of the stream."""
        copies = sorted(self.history)[1]
        self.history = [copies, *self.history[:2]]
        self.next += copies
        return copies


def _pipe(container, stream, slots: _ConstantRateSlots) -> Iterator[tuple[_Decoded, int]]:
    """ffmpeg's constant-rate output of the video stream, as runs `(frame, end)`: the output frames before index `end`
    show `frame`. The decoder hands frames on in presentation order; their timestamps are sorted within a few frames,
    since some decoders attach them out of order (packed B-frames in AVI)."""
    previous = None  # the frame handed on last (ffmpeg's last_frame)

    def runs(pts: int, frame) -> Iterator[tuple[_Decoded, int]]:
        nonlocal previous
        decoded = _Decoded(frame)
        before, copies = slots.push(pts, frame.duration)
        end = slots.next - slots.start
        before = before if previous is not None else 0  # the first frame fills its leading slots itself
        if before:
            yield previous, end - copies + before
        if copies > before:
            yield decoded, end
        previous = decoded

    frames, times, last_pts = deque(), [], None
    for frame in container.decode(stream):
        pts = frame.pts if frame.pts is not None else frame.best_effort_timestamp
        if pts is None:  # as ffmpeg does: the previous frame's time plus its duration
            pts = 0 if last_pts is None else last_pts + (frame.duration or slots.default_duration)
        last_pts = pts
        frames.append(frame)
        heapq.heappush(times, pts)
        if len(frames) > _REORDER_WINDOW:
            yield from runs(heapq.heappop(times), frames.popleft())
    while frames:
        yield from runs(heapq.heappop(times), frames.popleft())
    if previous is not None and slots.flush():
        yield previous, slots.next - slots.start


class _ShownAt:
    """`_ConstantRateSlots`' interface with 1 µs slots: the frame shown at t, measured from the first frame, or, given
    the file's start time `origin` (µs), the first frame at or after t, as ffmpeg's accurate seek to t returns."""

    out_base = Fraction(1, 1_000_000)

    def __init__(self, time_base: Fraction, origin: int | None = None):
        self.time_base, self.origin = Fraction(time_base), origin
        self.default_duration = 1
        self.start = self.next = None

    def push(self, pts: int, duration: int | None) -> tuple[int, int]:
        time = _rescale(pts, self.time_base, self.out_base)
        if self.start is None:
            self.start = self.next = time if self.origin is None else self.origin
        gap = max(time - self.next, 0)
        self.next += gap + 1
        if self.origin is not None:  # at or after: this frame from just after the one before
            return 0, gap + 1
        return gap, gap + 1  # shown at: the frame before until this one starts

    def flush(self) -> int:
        self.next += 1 << 62  # the last frame shows on
        return 1 << 62


class _Decoded:
    """One decoded frame, converted to RGB (rotated upright) at most once and transformed at most once per rate."""

    __slots__ = ("frame", "rgb", "images")

    def __init__(self, frame):
        self.frame, self.rgb, self.images = frame, None, {}

    def image(self, rate: float, transform: Callable[[np.ndarray], np.ndarray] | None) -> np.ndarray:
        image = self.images.get(rate)
        if image is None:
            if self.rgb is None:
                self.rgb, self.frame = _rotated(self.frame), None
            image = self.images[rate] = self.rgb if transform is None else np.asarray(transform(self.rgb))
        return image


def read_frames(
    path: str | os.PathLike,
    rates: tuple[float, ...],
    duration: float | None = None,
    argument: str = "video",
    transforms: Mapping[float, Callable[[np.ndarray], np.ndarray]] | None = None,
    start: float = 0.0,
) -> dict[float, np.ndarray]:
    """Decode once and sample frames at each rate exactly as the released reader does (moviepy 1.0.3 on ffmpeg):
    ticks `t = i / rate` for `i < int(duration * rate)`, `duration` defaulting to `video_duration(path)`; tick t takes
    frame `int(video_frame_rate(path) * t + 1e-5)` of ffmpeg's constant-rate output, time counted from
    `video_start_time(path)` (past its end, the last frame taken). On a constant-rate source that is the frame shown
    at t. Frames are taken in presentation order, rotation metadata is applied, variable frame rates are followed (see
    the notes before `_Timeline` for the streams whose tbr is not the pipe's rate).

    `transforms` maps a rate to a function from one uint8 `[H, W, 3]` RGB frame to a fixed-shape array (a resize, say),
    applied as frames are decoded, so memory stays bounded by the outputs. Returns `{rate: [n, H, W, 3] uint8}`, or the
    transformed frames stacked for the rates with a transform.

    With `start`, the ticks are `t = start + i / rate` for `i < int((duration - start) * rate)`: the window from `start`
    to `duration` of a longer video, each tick taking the frame the whole-video reader takes at t (see
    `read_frame_windows` for many windows in one decoding pass).
    """
    return next(read_frame_windows(path, rates, [(start, duration)], argument, transforms))


def read_frame_windows(
    path: str | os.PathLike,
    rates: tuple[float, ...],
    windows: Iterable[tuple[float, float | None]],
    argument: str = "video",
    transforms: Mapping[float, Callable[[np.ndarray], np.ndarray]] | None = None,
) -> Iterator[dict[float, np.ndarray]]:
    """`read_frames` of each `(start, end)` window (`end` None: the video's duration), in one decoding pass: yields
    each window's `{rate: frames}` as soon as its last tick is decoded, so only the windows in progress (two, where
    windows overlap) are held in memory. Windows are given in order of their start."""
    transforms = transforms or {}
    path, container = _open_video(path, argument)
    with container:
        stream = container.streams.video[0]
        timeline = _timeline(container, stream)
        spans = []
        for begin, end in windows:
            end = timeline.duration if end is None else end
            if end is None:
                raise ValueError(f"{argument}: {path} does not state its duration")
            if spans and begin < spans[-1][0]:
                raise ValueError(f"{argument}: windows must come in order of their start: {begin} after {spans[-1][0]}")
            spans.append((float(begin), float(end)))
        pipe = _follows_pipe(timeline)
        wanted: list[dict[float, list[int]]] = []  # per window and rate, the pipe slot each tick reads (non-decreasing)
        for begin, end in spans:
            wanted.append({})
            for rate in rates:
                ticks = []
                for i in range(int((end - begin) * rate)):
                    t = begin + i / rate
                    if t >= end:
                        break
                    ticks.append(int(timeline.fps * t + 0.00001) if pipe else int(t * 1_000_000 + 0.5))
                wanted[-1][rate] = ticks
        filled = [dict.fromkeys(rates, 0) for _ in spans]
        outs: list[dict[float, np.ndarray]] = [{} for _ in spans]
        done = 0  # windows handed on so far

        def show(decoded: _Decoded, end: int) -> None:  # pipe slots before `end` hold `decoded`
            for w in range(done, len(spans)):
                out = outs[w]
                for rate, ticks in wanted[w].items():
                    k = filled[w][rate]
                    while k < len(ticks) and ticks[k] < end:
                        image = decoded.image(rate, transforms.get(rate))
                        if rate not in out:  # written in place: no list of frames, no stacking copy
                            out[rate] = np.empty((len(ticks), *image.shape), image.dtype)
                        elif image.shape != out[rate].shape[1:]:
                            raise ValueError(
                                f"{argument}: {path}: {_describe(stream)}: frame shape changes from "
                                f"{out[rate].shape[1:]} to {image.shape} mid-stream"
                            )
                        out[rate][k] = image
                        k += 1
                    filled[w][rate] = k

        def finish(w: int, last: _Decoded) -> dict[float, np.ndarray]:
            out = outs[w]
            for rate, ticks in wanted[w].items():  # past the pipe's end, moviepy repeats the last frame it read
                k = filled[w][rate]
                if k < len(ticks):
                    image = out[rate][k - 1] if k else last.image(rate, transforms.get(rate))
                    if rate not in out:
                        out[rate] = np.empty((len(ticks), *image.shape), image.dtype)
                    out[rate][k:] = image
                elif rate not in out:  # no ticks at this rate
                    image = last.image(rate, transforms.get(rate))
                    out[rate] = np.empty((0, *image.shape), image.dtype)
            outs[w] = {}
            return out

        last = None
        try:
            for decoded, end in _pipe(container, stream, _slots(container, stream, timeline, tuple(rates))):
                show(decoded, end)
                last = decoded
                while done < len(spans) and all(filled[done][r] == len(wanted[done][r]) for r in rates):
                    done += 1
                    yield finish(done - 1, last)
                if done == len(spans):
                    break
        except av.error.FFmpegError as error:
            raise ValueError(f"{argument}: {path}: {_describe(stream)}: {_av_problem(error)}") from None
        if last is None:
            raise ValueError(f"{argument}: {path}: {_describe(stream)}: no decodable video frames")
        for w in range(done, len(spans)):
            yield finish(w, last)


def _rotated(frame) -> np.ndarray:
    image = frame.to_ndarray(format="rgb24")
    rotation = int(round(getattr(frame, "rotation", 0) or 0))
    return np.ascontiguousarray(np.rot90(image, k=rotation // 90)) if rotation % 360 else image


# ----------------------------------------------------------------------------------------------------------------------
# Output: the dubbed copy of a video
# ----------------------------------------------------------------------------------------------------------------------

DUB_CONTAINERS = {"mp4": "mp4", "mkv": "matroska", "webm": "webm", "mov": "mov"}  # extension: libavformat muxer
_NO_TIMESTAMPS = "its frames have no timestamps (a raw stream?): remux it into mp4 or mkv first"
_DUB_SUFFIXES = {**{c: c for c in DUB_CONTAINERS}, "m4v": "mp4"}  # an output suffix: the container it is written in


_LIBAV_LEVEL_LOCK = threading.Lock()
_libav_level = {"depth": 0, "previous": None}  # process-wide: set by the first user, restored by the last


@contextmanager
def _libav_messages() -> Iterator[None]:
    """Keep libav's error messages (so `_av_problem` can say what went wrong) without printing them. Safe across
    threads (the web app dubs in several): the process-wide level is set on the first entry and restored on the last
    exit, so overlapping uses cannot leave it changed."""
    with _LIBAV_LEVEL_LOCK:
        if _libav_level["depth"] == 0:
            previous = av.logging.get_level()
            _libav_level["previous"] = previous
            if previous is None or previous < av.logging.ERROR:
                av.logging.set_level(av.logging.ERROR)
        _libav_level["depth"] += 1
    try:
        with av.logging.Capture():
            yield
    finally:
        with _LIBAV_LEVEL_LOCK:
            _libav_level["depth"] -= 1
            if _libav_level["depth"] == 0:
                av.logging.set_level(_libav_level["previous"])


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
        try:
            first = next((p for p in source.demux(stream) if p.buffer_size), None)
        except av.error.FFmpegError:
            first = None  # an unreadable file: the frame reader says why
        if first is not None and first.pts is None and first.dts is None:
            raise ValueError(f"video: {path}: {_describe(stream)}: {_NO_TIMESTAMPS}")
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
    for packet in itertools.chain((p for p in packets if p.buffer_size), [None]):  # empty packets skipped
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
        what = f"{label}: {_describe(video)}"
        samples, rate = 0, sound.codec_context.sample_rate

        def video_packets():
            nonlocal samples, rate
            for packet in itertools.chain(dub.demux(video, sound), [None]):
                if packet is not None and packet.stream.type == "video":
                    yield packet
                elif packet is None or packet.buffer_size:
                    for frame in sound.decode(packet):
                        samples, rate = samples + frame.samples, frame.sample_rate

        try:
            got = _decode_video(video, video_packets())
        except av.error.FFmpegError as error:
            raise RuntimeError(f"{what}: does not decode: {_av_problem(error)}") from None
        tolerance = max(got.tick, source.tick) + 1e-6
        if got.frames != source.frames:
            raise RuntimeError(f"{what}: {got.frames} frames decode, the input has {source.frames}")
        if abs(got.seconds - source.seconds) > tolerance:
            raise RuntimeError(f"{what}: lasts {got.seconds:.3f} s, the input's video {source.seconds:.3f} s")
        what = f"{label}: {_describe(sound)}"
        padding = (sound.codec_context.frame_size or 1024) / rate
        if not audio_seconds - 2 / rate <= samples / rate <= audio_seconds + padding + 2 / rate:
            raise RuntimeError(f"{what}: {samples / rate:.3f} s of audio decode, {audio_seconds:.3f} s were written")
        starts = [None if s.start_time is None else float(s.start_time * s.time_base) for s in (video, sound)]
        tolerance = max(float(video.time_base), float(sound.time_base)) + 1e-6
        if None in starts or abs(starts[0] - starts[1]) > tolerance:
            raise RuntimeError(f"{what}: starts at {starts[1]} s, the video at {starts[0]} s")


def mux_audio(
    video_path: str | os.PathLike,
    audio: np.ndarray,
    output_path: str | os.PathLike,
    sample_rate: int = SAMPLE_RATE,
    bit_rate: int = 128000,
    audio_start: float | None = None,
    wav_path: str | os.PathLike | None = None,
) -> Path:
    """Write a copy of the video with `audio` as its only audio track, in the container the output's suffix names
    (.mp4, .mkv, .webm or .mov; `choose_dub_container` picks one that holds the input's video).

    Every video packet is copied, not re-encoded, on a timeline moved to start at 0; the audio (AAC, Opus in webm)
    starts there too, trimmed or zero-padded to the video's length (its first frame's start to its last frame's end).
    `audio_start` is where sample 0 of `audio` lies on the input's timeline (default: `video_start_time`, where
    `read_frames` puts its tick 0): audio from before the first frame is dropped, so sound and picture stay in step.
    The file is written under a temporary name and checked (`verify_dub`) before it is renamed into place: on any
    failure nothing is left, and the error is one line naming the file, the stream and the problem.

    With `wav_path`, the audio track as muxed (on the video's timeline, as long as its decodable frames: a file cut
    short gets a wav as short as its picture) is also written there as a 16-bit wav, once the dub is verified.
    """
    video_path, output_path = Path(video_path), Path(output_path)
    if output_path.resolve() == video_path.resolve():
        raise ValueError(f"--out: refusing to overwrite the input video {video_path}")
    container = _DUB_SUFFIXES.get(output_path.suffix.lower().lstrip("."))
    if container is None:
        raise ValueError(f"--out: {output_path}: a dub is written as .mp4 (.m4v), .mkv, .webm or .mov")
    audio = np.asarray(audio, np.float32).reshape(-1)
    audio_start = video_start_time(video_path) if audio_start is None else audio_start

    def write(tmp: Path) -> None:
        samples = _write_dub(video_path, audio, audio_start, tmp, output_path, container, sample_rate, bit_rate)
        if wav_path is not None:
            write_wav(wav_path, samples, sample_rate)

    write_atomic(output_path, write)
    return output_path


def _write_dub(
    video_path: Path,
    audio: np.ndarray,
    audio_start: float,
    tmp: Path,
    output_path: Path,
    container: str,
    sample_rate: int,
    bit_rate: int,
) -> np.ndarray:
    """`mux_audio`'s work, into `tmp` (errors name `output_path`); returns the audio as muxed."""
    path, source = _open_video(video_path, "video")
    with source:
        video_in = source.streams.video[0]
        where = f"{path}: {_describe(video_in)}"
        if not _holds(container, video_in):
            raise _cannot_hold(container, video_in, path, f"--out: {output_path}")
        try:
            with _libav_messages():
                first_pts = []  # the smallest packet pts, found while decoding

                def scanned():
                    for p in source.demux(video_in):
                        if p.buffer_size and p.pts is not None:
                            first_pts[:] = [min(first_pts[0], p.pts) if first_pts else p.pts]
                        yield p

                reference = _decode_video(video_in, scanned())
        except av.error.FFmpegError as error:
            raise ValueError(f"video: {where}: {_av_problem(error)}") from None
        if not reference.frames:
            raise ValueError(f"video: {where}: no decodable video frames")
        if reference.start == float("inf"):
            raise ValueError(f"video: {where}: {_NO_TIMESTAMPS}")
        offset = first_pts[0] if first_pts else 0
        samples = np.zeros(int(round(reference.seconds * sample_rate)), np.float32)
        skip = int(round((reference.start - audio_start) * sample_rate))  # audio from before the first frame: dropped
        audio = audio[skip:] if skip >= 0 else np.concatenate([np.zeros(-skip, np.float32), audio])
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
                # a second pass over the input for the copy: no list of its packets is held (memory ~ a few frames)
                with av.open(str(path)) as again:
                    packets = (p for p in again.demux(again.streams.video[0]) if p.buffer_size)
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
            raise RuntimeError(f"{stage}: {_av_problem(error)}") from None
    verify_dub(tmp, reference, len(samples) / sample_rate, label=output_path)
    return samples
