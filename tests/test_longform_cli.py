"""`cinedub dub` on videos longer than the model's window: subtitles in, the whole length out."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest
import soundfile as sf

from cinedub_diffusers.cli import main
from cinedub_diffusers.testing import make_test_video

SRT = """1
00:00:01,000 --> 00:00:03,000
ANNA: Where were you?

2
00:00:04,000 --> 00:00:05,500
MARK: Out.

3
00:00:12,000 --> 00:00:14,000
ANNA: All night?

4
00:00:21,000 --> 00:00:23,500
MARK: Does it matter?
"""


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("scene")
    make_test_video(folder / "scene.mp4", seconds=25.0, size=(64, 36))
    (folder / "scene.srt").write_text(SRT)
    (folder / "bad.srt").write_text(SRT.replace("00:00:04,000 --> 00:00:05,500", "00:00:04,000 -> 00:00:05,500"))
    return folder


def test_a_25_s_video_end_to_end(scene, tmp_path, capsys):
    argv = [
        "dub",
        str(scene / "scene.mp4"),
        "--transcript-file",
        str(scene / "scene.srt"),
        "--model",
        "tiny-random",
        "--steps",
        "2",
        "--speaker-descriptions",
        "ANNA=a woman with a low voice",
        "--window-batch",
        "2",
        "--out",
        str(tmp_path),
    ]
    assert main(argv) == 0, capsys.readouterr().err
    wav, rate = sf.read(tmp_path / "scene.wav")
    assert rate == 16000 and len(wav) == 25 * 16000  # the video's length, exactly
    assert abs(wav).max() > 0
    with av.open(str(tmp_path / "scene.dubbed.mp4")) as dub:
        audio = dub.streams.audio[0]
        samples = sum(frame.samples for frame in dub.decode(audio))
    assert abs(samples / audio.rate - 25.0) < 0.1  # the dub's track lasts the whole video


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--transcript-file", "{scene}/bad.srt"], "bad.srt: line 6: expected a timing line"),
        (["--transcript-file", "{scene}/scene.srt", "--transcript", "A: <S>Hi.<E>"], "give one of them"),
        (["--transcript-file", "{scene}/scene.srt", "--speaker-descriptions", "ANNA"], 'give NAME="a description"'),
        (["--transcript-file", "{scene}/scene.srt", "--speaker-descriptions", "Zoe=x"], "Zoe speak(s) no segment"),
        (["--transcript-file", "{scene}/scene.srt", "--max-window-seconds", "12"], "generates 10 s at a time"),
        (["--transcript-file", "{scene}/scene.srt", "--overlap-seconds", "4"], "VIDEO: --overlap-seconds must be"),
        (
            ["--transcript", "A man says: <S>" + "word " * 40 + "<E>", "--max-window-seconds", "6"],
            "a window holds segments of at most",
        ),
        (
            ["--transcript", "A man says: <S>Hello.<E>", "--words-per-second", "0"],
            "--words-per-second must be positive",
        ),
        (
            ["--transcript", "A man says: <S>" + "word " * 15 + "<E>", "--words-per-second", "1"],
            "a window holds segments of at most",
        ),  # 15 s of speech at 1 word/s: the rate reaches the planner
    ],
)
def test_long_video_errors_come_before_the_model(scene, tmp_path, capsys, extra, message):
    argv = [
        "dub",
        "--model",
        "tiny-random",
        str(scene / "scene.mp4"),
        "--out",
        str(tmp_path),
        *[e.replace("{scene}", str(scene)) for e in extra],
    ]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "random weights" not in err and len(err.splitlines()) == 1 and message in err, err


def test_subtitles_with_precomputed_features_are_refused(scene, tmp_path, capsys):
    make_test_video(tmp_path / "short.mp4", seconds=4.0, size=(64, 36))
    np.save(tmp_path / "clip.npy", np.zeros((32, 32), np.float32))
    np.save(tmp_path / "sync.npy", np.zeros((96, 24), np.float32))
    argv = [
        "dub",
        "--model",
        "tiny-random",
        str(tmp_path / "short.mp4"),
        "--transcript-file",
        str(scene / "scene.srt"),
        "--out",
        str(tmp_path),
        "--clip-features",
        str(tmp_path / "clip.npy"),
        "--sync-features",
        str(tmp_path / "sync.npy"),
    ]
    assert main(argv) == 1
    assert "--transcript-file: long-video options need the video's frames" in capsys.readouterr().err
