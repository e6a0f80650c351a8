"""Real-world-like media, written with PyAV at test time: the containers and codecs a dub meets in the wild.

Every clip is small (96x64, a few seconds) and shows a bright column whose x is `(k * 7) % width` in frame k, so any
decoded frame tells which one it is. `CASES` names each kind and the PyAV encoders it needs; `make_case` writes one,
or calls `pytest.skip` (naming the encoder) when this PyAV build lacks an encoder it needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

WIDTH, HEIGHT, FPS = 96, 64, 25


def has_encoder(name: str) -> bool:
    """Whether this PyAV build can encode with `name`."""
    try:
        av.Codec(name, "w")
    except (av.error.FFmpegError, ValueError):
        return False
    return True


def write_clip(
    path: Path,
    muxer: str,
    video_codec: str,
    audio_codec: str | None = None,
    seconds: float = 2.0,
    fps: int = FPS,
    start: float = 0.0,
    pix_fmt: str = "yuv420p",
    b_frames: int | None = None,
    audio_rate: int = 48000,
) -> Path:
    """Write a clip with PyAV: `seconds * fps` frames of the moving column (first pts at `start` seconds), and a 440 Hz
    tone of the same length starting at the same time when `audio_codec` is given."""
    path = Path(path)
    frames = int(round(seconds * fps))
    with av.open(str(path), "w", format=muxer) as container:
        video = container.add_stream(video_codec, rate=fps)
        video.width, video.height, video.pix_fmt = WIDTH, HEIGHT, pix_fmt
        video.codec_context.thread_count = 1
        if b_frames is not None:
            video.codec_context.max_b_frames = b_frames
        sound = container.add_stream(audio_codec, rate=audio_rate, layout="mono") if audio_codec else None
        if sound is not None and "flt" in [f.name for f in sound.codec_context.codec.audio_formats or ()]:
            sound.format = "flt"
        container.start_encoding()
        background = np.random.default_rng(0).integers(0, 80, size=(HEIGHT, WIDTH, 3), dtype=np.uint8)
        time_base = Fraction(1, fps)
        for k in range(frames):
            image = background.copy()
            image[:, (k * 7) % WIDTH] = 255
            frame = av.VideoFrame.from_ndarray(image, format="rgb24").reformat(format=pix_fmt)
            frame.pts, frame.time_base = k + int(round(start * fps)), time_base
            container.mux(video.encode(frame))
        container.mux(video.encode(None))
        if sound is not None:
            size = sound.codec_context.frame_size or 1024
            times = np.arange(int(seconds * audio_rate)) / audio_rate
            tone = (0.2 * np.sin(2 * np.pi * 440 * times)).astype(np.float32)
            offset = int(round(start * audio_rate))
            for i in range(0, len(tone), size):
                chunk = tone[i : i + size]
                if sound.codec_context.format.name.startswith("s16"):
                    chunk = (chunk * 32767).astype(np.int16)
                frame = av.AudioFrame.from_ndarray(chunk[None], format=sound.codec_context.format.name, layout="mono")
                frame.sample_rate, frame.pts = audio_rate, offset + i
                container.mux(sound.encode(frame))
            container.mux(sound.encode(None))
    return path


def write_duplicate_timestamps(path: Path) -> Path:
    """An H.264 Matroska file in which two frames share a timestamp (a 3000 Hz clock rounded to Matroska's 1 ms):
    Matroska allows equal timestamps, mp4 does not, so a stream copy into mp4 fails while writing."""
    path = Path(path)
    with av.open(str(path), "w", format="matroska") as container:
        video = container.add_stream("libx264", rate=FPS)
        video.width, video.height, video.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        video.codec_context.max_b_frames, video.codec_context.thread_count = 0, 1
        video.time_base = video.codec_context.time_base = Fraction(1, 3000)
        for k, pts in enumerate([0, 120, 240, 241, 360, 480]):
            image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
            image[:, k * 7] = 255
            frame = av.VideoFrame.from_ndarray(image, format="rgb24").reformat(format="yuv420p")
            frame.pts, frame.time_base = pts, Fraction(1, 3000)
            container.mux(video.encode(frame))
        container.mux(video.encode(None))
    return path


def truncate(path: Path, fraction: float) -> Path:
    """Cut a file to `fraction` of its bytes, as an interrupted download or copy leaves it."""
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    return path


@dataclass(frozen=True)
class Case:
    """One kind of real-world input: how it is written, and what a dub of it must look like."""

    name: str
    suffix: str
    muxer: str
    video_codec: str
    audio_codec: str | None
    options: dict = field(default_factory=dict)
    container: str = "mp4"  # the dub's container that `choose_dub_container` must pick
    truncated_to: float | None = None
    note: str = ""

    @property
    def encoders(self) -> tuple[str, ...]:
        return (self.video_codec,) + ((self.audio_codec,) if self.audio_codec else ())


CASES: dict[str, Case] = {
    c.name: c
    for c in [
        Case(
            "mkv_h264",
            ".mkv",
            "matroska",
            "libx264",
            "aac",
            note="x264 B-frames: Matroska gives the first packets (the IDR keyframe among them) no dts",
        ),
        Case("webm_vp8_opus", ".webm", "webm", "libvpx", "libopus", container="webm", note="mp4 cannot hold VP8"),
        Case("webm_vp9_opus", ".webm", "webm", "libvpx-vp9", "libopus", note="VP9 fits mp4"),
        Case(
            "avi_mpeg4_bframes",
            ".avi",
            "avi",
            "mpeg4",
            "mp2",
            {"b_frames": 2},
            note="B-frames: packets in decode order, pts out of order; the first frame at 1/25 s",
        ),
        Case("mpeg_ps_mpeg2", ".mpg", "mpeg", "mpeg2video", "mp2", note="an MPEG-2 program stream starts at 0.54 s"),
        Case(
            "mp4_cut_at_2s",
            ".mp4",
            "mp4",
            "libx264",
            "aac",
            {"start": 2.0},
            note="a stream-copied cut: video and audio start at 2.0 s",
        ),
        Case(
            "mov_cinepak",
            ".mov",
            "mov",
            "cinepak",
            "aac",
            {"pix_fmt": "rgb24", "seconds": 1.0},
            container="mov",
            note="neither mp4 nor Matroska holds Cinepak (1 s: its encoder is slow)",
        ),
        Case(
            "mkv_truncated",
            ".mkv",
            "matroska",
            "libx264",
            "aac",
            {"seconds": 3.0},
            truncated_to=0.6,
            note="cut at 60% of its bytes: the header promises 3 s, the data holds less",
        ),
    ]
}


_WRITTEN: dict[str, bytes] = {}  # each case is encoded once per session, then copied


def make_case(name: str, folder: Path) -> Path:
    """Write the clip of case `name` as `folder/<name><suffix>`; skip the test if an encoder it needs is absent."""
    case = CASES[name]
    missing = [e for e in case.encoders if not has_encoder(e)]
    if missing:
        import pytest

        pytest.skip(f"{name}: this PyAV build has no {', '.join(missing)} encoder")
    path = Path(folder) / f"{name}{case.suffix}"
    if name not in _WRITTEN:
        options = {"seconds": 2.0, **case.options}
        write_clip(path, case.muxer, case.video_codec, case.audio_codec, **options)
        _WRITTEN[name] = (truncate(path, case.truncated_to) if case.truncated_to else path).read_bytes()
    path.write_bytes(_WRITTEN[name])
    return path


def decoded_video(path: Path) -> dict:
    """What a player gets from the first video stream: frame count, first and last frame times (s), the stream's start
    time (s), and the column index of every frame (which source frame it is); `error` when decoding stopped early."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        times, columns, error = [], [], None
        try:
            for frame in container.decode(stream):
                times.append(float(frame.time))
                columns.append(int(np.argmax(frame.to_ndarray(format="rgb24").astype(int).sum(axis=(0, 2)))))
        except av.error.FFmpegError as e:
            error = str(e)
        start = None if stream.start_time is None else float(stream.start_time * stream.time_base)
        return {
            "frames": len(times),
            "first": min(times, default=None),
            "last": max(times, default=None),
            "start": start,
            "columns": columns,
            "codec": stream.codec_context.name,
            "format": container.format.name,
            "error": error,
        }


def decoded_audio(path: Path) -> dict:
    """The first audio stream: codec, stream start time (s), first decoded frame time (s), decoded seconds."""
    with av.open(str(path)) as container:
        stream = container.streams.audio[0]
        frames = list(container.decode(stream))
        start = None if stream.start_time is None else float(stream.start_time * stream.time_base)
        return {
            "codec": stream.codec_context.name,
            "start": start,
            "first": float(frames[0].time) if frames else None,
            "seconds": sum(f.samples for f in frames) / frames[0].sample_rate if frames else 0.0,
        }


def dub_report(folder: Path, names: list[str] | None = None) -> list[dict]:
    """Dub each case end to end (`cinedub dub --model tiny-random --steps 2`) and measure what comes out."""
    import contextlib
    import io

    from cinedub_diffusers.cli import main

    rows = []
    for name in names or list(CASES):
        work = folder / name
        work.mkdir(parents=True, exist_ok=True)
        video = make_case(name, work)
        source, out = decoded_video(video), work / "out"
        stderr = io.StringIO()
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
            code = main(
                [
                    "dub",
                    str(video),
                    "--model",
                    "tiny-random",
                    "--steps",
                    "2",
                    "--out",
                    str(out),
                    "--transcript",
                    "A man says: <S>Hello there.<E>",
                ]
            )
        files = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
        row = {"case": name, "exit": code, "files": files, "in_frames": source["frames"]}
        dubbed = [out / f for f in files if ".dubbed." in f]
        if dubbed:
            got, sound = decoded_video(dubbed[0]), decoded_audio(dubbed[0])
            span = (got["last"] - got["first"] + 1 / FPS) if got["frames"] else 0.0
            row.update(
                out_frames=got["frames"],
                same_frames=got["columns"] == source["columns"],
                video_start=got["start"],
                audio_start=sound["start"],
                video_s=round(span, 3),
                audio_s=round(sound["seconds"], 3),
            )
        wav = [out / f for f in files if f.endswith(".wav")]
        if wav:
            import soundfile as sf

            row["wav_s"] = round(sf.info(str(wav[0])).duration, 3)
        if code:
            row["error"] = [line for line in stderr.getvalue().splitlines() if line.startswith("error")]
        rows.append(row)
    return rows


if __name__ == "__main__":  # python tests/_media_corpus.py: the corpus through `cinedub dub`, one line per case
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        for row in dub_report(Path(tmp), sys.argv[1:] or None):
            print(row)
