"""Frame reading as the released code reads frames, checked against moviepy 1.0.3 itself (with the ffmpeg binary that
imageio-ffmpeg ships): `clip.duration`, `clip.fps` and every `clip.get_frame(i / fps)` for i < int(duration * fps), at
25 and 8 per second, on videos written here with PyAV whose frames show their own index as 12 grey blocks.

Run as a script (`python tests/test_frame_sampling.py [MEDIA_PY]`) it prints, for each test video, how many ticks
of `read_frames` differ from moviepy's; MEDIA_PY names another version of media.py to measure (e.g. an older one from
`git show REV:src/cinedub_diffusers/media.py > /tmp/old_media.py`).
"""

from __future__ import annotations

import sys
import tracemalloc
import warnings
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from cinedub_diffusers import media
from cinedub_diffusers.media import load_audio, read_frames, video_duration, video_frame_rate, video_start_time

WIDTH, HEIGHT, BITS = 64, 48, 12  # a 4 x 3 grid of 16 x 16 blocks: bit b of the frame index is block b
RATES = (25, 8)


def pattern(k: int, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """Frame k: block b is white when bit b of k is set (flat blocks survive lossy coding and chroma subsampling)."""
    image = np.full((height, width, 3), 16, np.uint8)
    bh, bw = height // 3, width // 4
    for b in range(BITS):
        if (k >> b) & 1:
            row, col = divmod(b, 4)
            image[row * bh : (row + 1) * bh, col * bw : (col + 1) * bw] = 235
    return image


def frame_index(image: np.ndarray) -> int:
    """The index `pattern` drew, read back from the centre of each block."""
    image = np.asarray(image)
    bh, bw = image.shape[0] / 3, image.shape[1] / 4
    k = 0
    for b in range(BITS):
        row, col = divmod(b, 4)
        block = image[int((row + 0.25) * bh) : int((row + 0.75) * bh), int((col + 0.25) * bw) : int((col + 0.75) * bw)]
        k |= int(block.mean() > 125) << b
    return k


def write_video(
    path: Path,
    fps: float,
    seconds: float,
    start: float = 0.0,
    vfr: bool = False,
    audio: bool = False,
    jitter: int | None = None,
    clock: int = 90000,
) -> Path:
    """H.264 in mp4/mkv (by suffix): frame k at `start` + k / fps (with `vfr`, intervals alternating 0.5 and 1.5
    periods; with `jitter` (a seed), random intervals of 0.3 to 2 periods on a 1/`clock` s clock), and with `audio`, a
    silent AAC track from 0."""
    rate = Fraction(fps).limit_denominator(1001)
    time_base = Fraction(1, clock) if jitter is not None else 1 / (2 * rate)
    rng = np.random.default_rng(jitter)
    with av.open(str(path), "w") as container:
        video = container.add_stream("libx264", rate=rate)
        video.width, video.height, video.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        video.time_base = video.codec_context.time_base = time_base
        video.codec_context.thread_count = 1
        sound = container.add_stream("aac", rate=16000, layout="mono") if audio else None
        t, k = start, 0
        while t < start + seconds - 1e-9:
            frame = av.VideoFrame.from_ndarray(pattern(k), format="rgb24").reformat(format="yuv420p")
            frame.pts, frame.time_base = int(round(t / time_base)), time_base
            container.mux(video.encode(frame))
            if jitter is not None:
                t += float(rng.uniform(0.3, 2.0)) / fps
            else:
                t += (0.5 if k % 2 == 0 else 1.5) / fps if vfr else 1 / fps
            k += 1
        container.mux(video.encode(None))
        if sound is not None:
            media.encode_audio(container, sound, np.zeros(int((start + seconds) * 16000), np.float32), 16000)
    return path


def _nvop(increment: int, bits: int) -> bytes:
    """An MPEG-4 part 2 "not coded" P-VOP: the placeholder a packed-B-frame AVI keeps where the B-frame was."""
    code = "01" + "0" + "1" + format(increment, f"0{bits}b") + "1" + "0"  # type, time base, marker, time, marker
    code += "0" + "1" * (-(len(code) + 1) % 8)  # stuffing
    return b"\x00\x00\x01\xb6" + int(code, 2).to_bytes(len(code) // 8, "big")


def write_packed_avi(path: Path, fps: int = 25, seconds: float = 2.0) -> Path:
    """MPEG-4 ASP with B-frames in AVI stored DivX-style ("packed B-frames"): each B-frame rides in the packet of the
    P-frame before it, an N-VOP keeps its place, and the user data says `DivX503b1393p`."""
    time_base = Fraction(1, fps)
    encoder = av.CodecContext.create("mpeg4", "w")
    encoder.width, encoder.height, encoder.pix_fmt = WIDTH, HEIGHT, "yuv420p"
    encoder.time_base, encoder.framerate, encoder.max_b_frames, encoder.gop_size = time_base, fps, 1, 12
    encoder.open()
    packets = []
    for k in range(int(fps * seconds)):
        frame = av.VideoFrame.from_ndarray(pattern(k), format="rgb24").reformat(format="yuv420p")
        frame.pts, frame.time_base = k, time_base
        packets += [(p.pts, bytes(p), p.is_keyframe) for p in encoder.encode(frame)]
    packets += [(p.pts, bytes(p), p.is_keyframe) for p in encoder.encode(None)]
    chunks, i = [], 0
    while i < len(packets):
        pts, data, key = packets[i]
        if i + 1 < len(packets) and packets[i + 1][0] < pts:  # a B-frame follows: pack it in
            chunks += [(data + packets[i + 1][1], key), (_nvop(pts % fps, (fps - 1).bit_length()), False)]
            i += 2
        else:
            chunks.append((data, key))
            i += 1
    first, key = chunks[0]
    vop = first.index(b"\x00\x00\x01\xb6")
    chunks[0] = (first[:vop] + b"\x00\x00\x01\xb2DivX503b1393p" + first[vop:], key)
    with av.open(str(path), "w", format="avi") as container:
        video = container.add_stream("mpeg4", rate=fps)
        video.width, video.height, video.pix_fmt, video.time_base = WIDTH, HEIGHT, "yuv420p", time_base
        for j, (data, key) in enumerate(chunks):
            packet = av.Packet(data)
            packet.pts = packet.dts = j
            packet.time_base, packet.stream, packet.is_keyframe = time_base, video, key
            container.mux(packet)
    return path


def released(path: Path, rates: tuple[float, ...] = RATES) -> tuple[float, float, dict[float, list[int]]]:
    """moviepy 1.0.3 as the released code reads a video: `clip.duration`, `clip.fps` and, at each rate, the index of
    `clip.get_frame(i / fps)` for i < int(clip.duration * fps) (the loop breaks at t >= duration)."""
    from moviepy.video.io.VideoFileClip import VideoFileClip

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "bytes wanted but 0 bytes read ... Using the last valid frame instead."
        clip = VideoFileClip(str(path), audio=False)  # the audio reader plays no part in the frames
        try:
            frames = {}
            for fps in rates:
                frames[fps] = []
                for i in range(int(clip.duration * fps)):
                    t = i / fps
                    if t >= clip.duration:
                        break
                    frames[fps].append(frame_index(clip.get_frame(t)))
            return clip.duration, clip.fps, frames
        finally:
            clip.close()


def ours(path: Path, rates: tuple[float, ...] = RATES, reader=read_frames) -> dict[float, list[int]]:
    return {rate: [frame_index(image) for image in images] for rate, images in reader(path, rates=rates).items()}


# name: (suffix, write_video arguments); every case is written as mp4 and as mkv
CASES = {
    "24fps": {"fps": 24, "seconds": 4},
    "25fps": {"fps": 25, "seconds": 4},
    "29.97fps-10s": {"fps": 30000 / 1001, "seconds": 10},
    "30fps": {"fps": 30, "seconds": 4},
    "50fps": {"fps": 50, "seconds": 4},
    "vfr": {"fps": 20, "seconds": 4, "vfr": True},
    "start-0.5s": {"fps": 25, "seconds": 3, "start": 0.5},
    "start-0.5s-audio-from-0": {"fps": 25, "seconds": 3, "start": 0.5, "audio": True},
    "jitter": {"fps": 25, "seconds": 3, "jitter": 0},  # mp4: tbr 90000, moviepy seeks at every tick; mkv: tbr 25
}


def write_case(directory: Path, name: str) -> Path:
    if name == "packed-b-frames.avi":
        return write_packed_avi(directory / name)
    case, suffix = name.rsplit(".", 1)
    return write_video(directory / f"{case}.{suffix}", **CASES[case])


CASE_NAMES = [f"{case}.{suffix}" for case in CASES for suffix in ("mp4", "mkv")] + ["packed-b-frames.avi"]


@pytest.mark.parametrize("name", CASE_NAMES)
def test_every_tick_duration_and_rate_match_moviepy(tmp_path, name):
    path = write_case(tmp_path, name)
    duration, fps, frames = released(path)
    assert video_duration(path) == duration and video_frame_rate(path) == fps
    got = ours(path)
    for rate in RATES:
        assert len(got[rate]) == len(frames[rate]) == int(duration * rate), rate
        assert got[rate] == frames[rate], rate


def test_the_package_test_clips_match_moviepy(tmp_path):
    from cinedub_diffusers.testing import bright_column, make_test_video

    for name, variable in (("cfr.mp4", False), ("vfr.mp4", True)):
        path = make_test_video(tmp_path / name, seconds=2.0, fps=20, variable_frame_rate=variable)
        duration, fps, _ = released(path, rates=())
        from moviepy.video.io.VideoFileClip import VideoFileClip

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            clip = VideoFileClip(str(path), audio=False)
            expected = {r: [bright_column(clip.get_frame(i / r)) for i in range(int(duration * r))] for r in RATES}
            clip.close()
        got = read_frames(path, rates=RATES)
        assert {r: [bright_column(image) for image in got[r]] for r in RATES} == expected, name


def test_constant_rate_ticks_take_the_frame_shown_at_t(tmp_path):
    path = write_video(tmp_path / "v.mp4", fps=30000 / 1001, seconds=3)
    got = ours(path)
    for rate in RATES:
        assert got[rate] == [int(30000 / 1001 * (i / rate) + 1e-5) for i in range(int(3.0 * rate))]


def test_packed_b_frames_are_read_in_presentation_order(tmp_path):
    path = write_packed_avi(tmp_path / "packed.avi")
    with av.open(str(path)) as container:
        pts = [frame.pts for frame in container.decode(container.streams.video[0])]
    assert pts != sorted(pts)  # the decoder hands the frames on with their timestamps out of order
    got = ours(path)
    assert got[25] == list(range(50)) and got[8] == [int(25 * i / 8 + 1e-5) for i in range(16)]


def test_time_counts_from_the_first_frame_of_a_video_only_file(tmp_path):
    """A stream starting at 0.5 s (as after a stream-copied cut, or in an MPEG program stream): tick 0 is frame 0 and
    the last frames are seen. With an audio track from 0, ffmpeg (and so moviepy) counts from the file's start: frame 0
    shows until its own time, which `video_start_time` tells the muxer."""
    alone = write_video(tmp_path / "alone.mp4", fps=25, seconds=3, start=0.5)
    assert video_start_time(alone) == 0.5 and video_duration(alone) == 3.0
    assert ours(alone)[25] == list(range(75))
    with_audio = write_video(tmp_path / "audio.mkv", fps=25, seconds=3, start=0.5, audio=True)
    assert video_start_time(with_audio) == 0.0
    frames = ours(with_audio)[25]
    assert frames[:14] == [0] * 14 and frames[14:20] == [1, 2, 3, 4, 5, 6]  # 12.5 slots of frame 0, rounded up


def test_where_moviepy_runs_off_its_pipe_ticks_take_the_frame_shown_at_t(tmp_path):
    """The one case where matching moviepy is refused: random frame intervals on a 1/600 s clock give a tbr of 1200,
    but ffmpeg's pipe runs at the average rate (about 22/s). At 25 ticks a second moviepy skips 48 pipe frames a tick,
    runs off the pipe's end after two ticks and returns one frozen frame from then on (at 8 a second it jumps over 100
    frames a tick and seeks each time, returning the first frame at or after t). We take the frame shown at t, measured
    from the first frame. (Where every rate seeks, as with a tbr of 90000, moviepy is matched: see CASES["jitter"].)"""
    path = write_video(tmp_path / "jitter600.mp4", fps=25, seconds=3, jitter=0, clock=600)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        times = [float(frame.pts * stream.time_base) for frame in container.decode(stream)]
    duration, fps, frames = released(path)
    assert fps == 1200 and len(set(frames[25][2:])) == 1  # frozen
    got = ours(path)
    for rate in RATES:
        shown = [sum(time <= i / rate + 1e-6 for time in times) - 1 for i in range(int(duration * rate))]
        assert got[rate] == shown
    assert len(set(got[25])) > 50  # the clip plays


def test_transforms_run_once_per_frame_and_rate_and_bound_memory(tmp_path, monkeypatch):
    path = write_video(tmp_path / "v.mkv", fps=50, seconds=4)
    plain = read_frames(path, rates=RATES)
    conversions, calls = [], {rate: [] for rate in RATES}
    rotated = media._rotated
    monkeypatch.setattr(media, "_rotated", lambda frame: conversions.append(frame.pts) or rotated(frame))

    def transform(rate):
        def apply(image: np.ndarray) -> np.ndarray:
            calls[rate].append(frame_index(image))
            return image[::4, ::4].copy()

        return apply

    tracemalloc.start()
    try:
        small = read_frames(path, rates=RATES, transforms={rate: transform(rate) for rate in RATES})
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    for rate in RATES:
        assert small[rate].shape == (int(4 * rate), HEIGHT // 4, WIDTH // 4, 3) and small[rate].dtype == np.uint8
        np.testing.assert_array_equal(small[rate], plain[rate][:, ::4, ::4])
        assert calls[rate] == sorted(set(calls[rate])) == sorted({frame_index(im) for im in plain[rate]})
    assert len(conversions) == len(set(conversions)) == len(set(calls[25]) | set(calls[8]))
    assert peak < 12 * WIDTH * HEIGHT * 3 + sum(a.nbytes for a in small.values())  # a few frames, not the stack


def test_a_header_only_matroska_file_is_one_line_naming_it(tmp_path):
    data = write_video(tmp_path / "full.mkv", fps=25, seconds=1, audio=True).read_bytes()
    header = tmp_path / "header.mkv"
    header.write_bytes(data[: data.index(b"\x1f\x43\xb6\x75")])  # cut before the first Cluster
    for call in (lambda: read_frames(header, rates=RATES), lambda: load_audio(header, argument="reference_audio")):
        with pytest.raises(ValueError, match=r"^(video|reference_audio): .*header\.mkv: container: End of file$"):
            call()


def test_a_truncated_mp4_is_one_line_naming_the_file_and_stream(tmp_path):
    data = write_video(tmp_path / "full.mp4", fps=25, seconds=2).read_bytes()
    truncated = tmp_path / "truncated.mp4"
    truncated.write_bytes(data[: len(data) * 2 // 3])  # the moov box (at the end) is gone
    with pytest.raises(ValueError, match=r"^video: .*truncated\.mp4: (container|video stream #0 \(.*\)): \w") as error:
        read_frames(truncated, rates=RATES)
    assert "\n" not in str(error.value)


def test_an_undecodable_audio_track_is_one_line_naming_the_file_and_stream(tmp_path):
    path = tmp_path / "bad_ac3.mkv"
    rng = np.random.default_rng(0)
    with av.open(str(path), "w") as container:
        video = container.add_stream("libx264", rate=25)
        video.width, video.height, video.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        sound = container.add_stream("ac3", rate=48000, layout="stereo")
        for k in range(5):
            frame = av.VideoFrame.from_ndarray(pattern(k), format="rgb24").reformat(format="yuv420p")
            frame.pts = k
            container.mux(video.encode(frame))
        container.mux(video.encode(None))
        for k in range(5):  # noise where AC-3 frames should be
            packet = av.Packet(rng.integers(0, 256, 768, dtype=np.uint8).tobytes())
            packet.pts = packet.dts = k * 1536
            packet.time_base, packet.stream = Fraction(1, 48000), sound
            container.mux(packet)
    with pytest.raises(ValueError, match=r"^reference_audio: .*bad_ac3\.mkv: audio stream #1 \(ac3\): Invalid data"):
        load_audio(path, argument="reference_audio")
    assert ours(path, rates=(25,))[25] == [0, 1, 2, 3, 4]  # its video still reads


def _load_media(path: str):
    """Another version of media.py, imported inside the package so that its relative imports resolve."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("cinedub_diffusers._media_measured", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


if __name__ == "__main__":  # mismatch table: python tests/test_frame_sampling.py [MEDIA_PY]
    import tempfile

    module = _load_media(sys.argv[1]) if len(sys.argv) > 1 else media
    with tempfile.TemporaryDirectory() as directory:
        for name in [*CASE_NAMES, "jitter600.mp4"]:
            if name == "jitter600.mp4":
                path = write_video(Path(directory) / name, fps=25, seconds=3, jitter=0, clock=600)
            else:
                path = write_case(Path(directory), name)
            duration, fps, frames = released(path)
            got = ours(path, reader=module.read_frames)
            cells = []
            for rate in RATES:
                differ = sum(a != b for a, b in zip(got[rate], frames[rate])) + abs(len(got[rate]) - len(frames[rate]))
                cells.append(f"{differ:3d}/{len(frames[rate]):3d} at {rate}/s")
            print(f"{name:34s} {', '.join(cells)} differ (moviepy: {duration} s, {fps:.5g} fps)")
