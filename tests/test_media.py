"""Media I/O with real PyAV files: frame sampling at a rate (CFR, VFR, 30/60 fps, odd and portrait sizes,
rotation), audio decoding, muxing a dub into a copy, and clear errors."""

import struct

import numpy as np
import pytest

from cinedub_diffusers.media import load_audio, mux_audio, read_frames, video_duration, write_wav
from cinedub_diffusers.testing import bright_column, make_test_video


@pytest.mark.parametrize("fps", [25, 30, 60])
def test_frames_at_a_rate_are_the_frame_shown_at_each_tick(tmp_path, fps):
    path = make_test_video(tmp_path / "v.mp4", seconds=2.0, fps=fps, size=(160, 96))
    frames = read_frames(path, rates=(25, 8))
    assert frames[25].shape == (50, 96, 160, 3) and frames[8].shape == (16, 96, 160, 3)
    for rate in (25, 8):
        for i, image in enumerate(frames[rate]):
            k = int(fps * (i / rate) + 1e-5)  # the released rule: source frame floor(fps * t + 1e-5)
            assert bright_column(image) == (k * 7) % 160, (rate, i)


def test_variable_frame_rate(tmp_path):
    path = make_test_video(tmp_path / "vfr.mp4", seconds=2.0, fps=20, variable_frame_rate=True)
    times, t, k = [], 0.0, 0
    while t < 2.0 - 1e-9:
        times.append((t, k))
        t, k = t + (0.5 if k % 2 == 0 else 1.5) / 20, k + 1
    images = read_frames(path, rates=(25,), duration=2.0)[25]
    frames = [bright_column(image) * 23 % 160 for image in images]  # k from (k * 7) % 160: 7 * 23 = 1 (mod 160)
    shown = [[k for time, k in times if time <= i / 25 + 1e-6][-1] for i in range(50)]  # the frame shown at the tick
    # ffmpeg's constant-rate conversion at the tbr (40/s here), which the released reader reads (test_frame_sampling
    # checks this clip tick for tick against moviepy), shows each frame within one slot of its time
    assert len(frames) == 50 and frames == sorted(frames) and all(abs(f - s) <= 1 for f, s in zip(frames, shown))


@pytest.mark.parametrize("size", [(96, 160), (102, 58)], ids=["portrait", "small-even"])
def test_portrait_and_small_sizes(tmp_path, size):
    path = make_test_video(tmp_path / "v.mp4", seconds=1.0, size=size)
    frames = read_frames(path, rates=(25,))[25]
    assert frames.shape == (25, size[1], size[0], 3)


def test_odd_size_in_yuv444(tmp_path):
    path = make_test_video(tmp_path / "odd.mp4", seconds=1.0, size=(101, 57), pix_fmt="yuv444p")
    assert read_frames(path, rates=(8,))[8].shape == (8, 57, 101, 3)


def test_rotation_metadata_is_applied(tmp_path):
    path = make_test_video(tmp_path / "v.mp4", seconds=1.0, size=(160, 96))
    data = bytearray(path.read_bytes())
    matrix = data.find(b"tkhd") - 4 + 48  # the track header's display matrix: 90 degrees clockwise
    data[matrix : matrix + 36] = struct.pack(">9i", 0, 0x10000, 0, -0x10000, 0, 0, 0, 0, 0x40000000)
    rotated = tmp_path / "rotated.mp4"
    rotated.write_bytes(bytes(data))
    upright, turned = read_frames(path, rates=(25,))[25][3], read_frames(rotated, rates=(25,))[25][3]
    assert turned.shape == (160, 96, 3)
    np.testing.assert_array_equal(turned, np.rot90(upright, k=-1))


def test_audio_track_and_files(tmp_path):
    path = make_test_video(tmp_path / "v.mp4", seconds=1.5)
    audio = load_audio(path)
    assert abs(len(audio) - 24000) <= 2048 and 0.1 < np.abs(audio).max() < 0.3
    wav = write_wav(tmp_path / "a.wav", audio[:16000])
    back = load_audio(wav)
    np.testing.assert_allclose(back, audio[:16000], atol=1 / 32768 + 1e-6)
    resampled = load_audio(write_wav(tmp_path / "b.wav", audio[:16000], sample_rate=48000))  # read back at 16 kHz
    assert abs(len(resampled) - 16000 / 3) <= 64


def test_mux_copies_the_video_stream_and_matches_its_length(tmp_path):
    import av

    path = make_test_video(tmp_path / "scene.mp4", seconds=2.0, fps=25)
    out = mux_audio(path, np.full(40000, 0.1, np.float32), tmp_path / "scene.dubbed.mp4")  # longer than the video
    with av.open(str(path)) as src, av.open(str(out)) as dub:
        src_packets = [bytes(p) for p in src.demux(src.streams.video[0]) if p.size]
        dub_packets = [bytes(p) for p in dub.demux(dub.streams.video[0]) if p.size]
        assert src_packets == dub_packets  # copied, not re-encoded
        assert dub.streams.audio[0].codec_context.name == "aac"
    assert abs(video_duration(out) - 2.0) < 1e-3
    audio = load_audio(out)
    assert abs(len(audio) - 32000) <= 2048
    with pytest.raises(ValueError, match="refusing to overwrite the input video"):
        mux_audio(path, np.zeros(10), path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.dubbed.mp4", "scene.mp4"]


def test_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="video: no such file"):
        read_frames(tmp_path / "missing.mp4", rates=(25,))
    (tmp_path / "notes.mp4").write_text("this is not a video")
    with pytest.raises(ValueError, match="notes.mp4: container: not a media file"):
        read_frames(tmp_path / "notes.mp4", rates=(25,))
    write_wav(tmp_path / "tone.wav", np.zeros(1600, np.float32))
    with pytest.raises(ValueError, match="has no video stream"):
        read_frames(tmp_path / "tone.wav", rates=(25,))
    path = make_test_video(tmp_path / "silent.mp4", seconds=1.0, audio=False)
    with pytest.raises(ValueError, match="has no audio track"):
        load_audio(path)
    corrupt = tmp_path / "corrupt.mp4"
    data = make_test_video(tmp_path / "good.mp4", seconds=1.0).read_bytes()
    corrupt.write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match="corrupt|not a media file|no decodable"):
        read_frames(corrupt, rates=(25,))


def test_overlapping_libav_captures_in_two_threads_restore_the_log_level():
    """libav's log level is process-wide: two dubs in two threads (the web app) whose captures overlap leave it as it
    was (entered A, B; left A, B: a save/restore per use would leave ERROR set, so later errors read longer)."""
    import threading

    import av.logging

    from cinedub_diffusers.media import _libav_messages

    before = av.logging.get_level()
    a_in, b_in, a_out = threading.Event(), threading.Event(), threading.Event()

    def first():
        with _libav_messages():
            a_in.set()
            b_in.wait(5)
        a_out.set()

    def second():
        a_in.wait(5)
        with _libav_messages():
            b_in.set()
            a_out.wait(5)

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(10)
    assert a_out.is_set() and av.logging.get_level() == before
