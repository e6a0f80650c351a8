"""Dubbing real-world media: the containers and codecs a dub meets in the wild (`_media_corpus`, written with PyAV at
test time), muxed directly and run end to end through `cinedub dub --model tiny-random`.

A dub must keep every frame of the input decodable, hold the input's video stream in a container chosen before the
model loads, start its audio where its video starts and last as long, and leave nothing behind when it fails.
"""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest

from _media_corpus import (
    CASES,
    FPS,
    decoded_audio,
    decoded_video,
    make_case,
    write_clip,
    write_duplicate_timestamps,
)
from cinedub_diffusers.cli import main
from cinedub_diffusers.media import DecodedVideo, choose_dub_container, mux_audio, verify_dub

TRANSCRIPT = "A man says: <S>Hello there.<E>"
AAC_FRAME = 1024 / 16000  # AAC pads its last frame: decoded audio may run up to one frame past what was written


def _span(decoded: dict) -> float:
    """Seconds from the first frame's start to the last frame's end (the corpus is 25 fps)."""
    return decoded["last"] - decoded["first"] + 1 / FPS


def _check_dub(dub: Path, source: dict, container: str) -> dict:
    """What every dub must be: the input's frames, all of them, in order; the audio where the video is, as long."""
    got, sound = decoded_video(dub), decoded_audio(dub)
    assert got["error"] is None and got["frames"] == source["frames"], (got["frames"], source["frames"], got["error"])
    assert got["columns"] == source["columns"]  # every frame decodes, each the input's own, in order
    assert got["format"].startswith(
        {"mp4": "mov,mp4", "mov": "mov,mp4", "mkv": "matroska", "webm": "matroska"}[container]
    )
    assert sound["start"] == pytest.approx(got["start"], abs=1e-3)  # the audio starts where the video does
    assert sound["first"] == pytest.approx(got["first"], abs=1e-3)
    assert _span(source) - 2e-3 <= sound["seconds"] <= _span(source) + AAC_FRAME + 2e-3
    assert sound["codec"] == ("opus" if container == "webm" else "aac")
    return got


# ----------------------------------------------------------------------------------------------------------------------
# Muxing (no model)
# ----------------------------------------------------------------------------------------------------------------------


def test_every_packet_of_a_matroska_h264_stream_is_kept(tmp_path):
    """Item 11: Matroska gives the first H.264 packets (the IDR keyframe among them) no dts; they are kept."""
    video = make_case("mkv_h264", tmp_path)
    with av.open(str(video)) as container:
        first = [p for p in container.demux(video=0)][:3]
        assert first[0].is_keyframe and first[0].dts is None  # the premise: what Matroska hands over
    source = decoded_video(video)
    dub = mux_audio(video, np.full(32000, 0.1, np.float32), tmp_path / "mkv_h264.dubbed.mp4")
    _check_dub(dub, source, "mp4")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mkv_h264.dubbed.mp4", "mkv_h264.mkv"]


@pytest.mark.parametrize("name", list(CASES))
def test_the_dub_container_holds_the_input_video(tmp_path, name):
    """Item 12: mp4 when it holds the input's video stream, else webm (VP8), else mkv, else mov (Cinepak)."""
    assert choose_dub_container(make_case(name, tmp_path)) == CASES[name].container


def test_a_named_container_that_cannot_hold_the_video_says_which_can(tmp_path):
    vp8, cinepak = make_case("webm_vp8_opus", tmp_path), make_case("mov_cinepak", tmp_path)
    h264 = make_case("mkv_h264", tmp_path)
    assert [choose_dub_container(vp8, c) for c in ("auto", "webm", "mkv")] == ["webm", "webm", "mkv"]
    assert [choose_dub_container(h264, c) for c in (None, "mkv", "mov")] == ["mp4", "mkv", "mov"]
    with pytest.raises(ValueError, match=r"^--container: mp4 cannot hold the vp8 video .*; use mkv or webm$"):
        choose_dub_container(vp8, "mp4")
    with pytest.raises(ValueError, match=r"^--container: mkv cannot hold the cinepak video .*; use mov$"):
        choose_dub_container(cinepak, "mkv")
    with pytest.raises(ValueError, match=r"^--container: webm cannot hold the h264 video .*; use mp4 or mkv or mov$"):
        choose_dub_container(h264, "webm")
    with pytest.raises(ValueError, match=r"^--container: 'avi' is not one of auto, mp4, mkv, webm, mov$"):
        choose_dub_container(h264, "avi")


def test_a_raw_stream_without_timestamps_is_refused_before_the_model(tmp_path, capsys):
    """A raw H.264 elementary stream has no timestamps to put the audio against: one line, before the model loads."""
    raw = write_clip(tmp_path / "raw.h264", "h264", "libx264")
    with pytest.raises(
        ValueError, match=r"^video: .*raw\.h264: video stream #0 \(h264\): its frames have no timestamps"
    ):
        choose_dub_container(raw)
    code, err = _dub(raw, tmp_path / "out", capsys)
    assert code == 1 and "its frames have no timestamps" in err and "random weights" not in err
    assert not (tmp_path / "out").exists()


def test_the_output_suffix_names_the_container(tmp_path):
    """Item 12: `mux_audio` writes the container its output's suffix names, with AAC audio (Opus in webm)."""
    h264, vp8 = make_case("mkv_h264", tmp_path), make_case("webm_vp8_opus", tmp_path)
    cinepak = make_case("mov_cinepak", tmp_path)
    audio = np.full(32000, 0.1, np.float32)
    cases = [
        (h264, ".mkv", "mkv"),
        (h264, ".mov", "mov"),
        (h264, ".m4v", "mp4"),
        (vp8, ".webm", "webm"),
        (vp8, ".mkv", "mkv"),
        (cinepak, ".mov", "mov"),
    ]
    for video, suffix, container in cases:
        _check_dub(mux_audio(video, audio, tmp_path / f"out-{video.stem}{suffix}"), decoded_video(video), container)
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(ValueError, match=r"^--out: .*out\.mp4: mp4 cannot hold the vp8 video .*; use mkv or webm$"):
        mux_audio(vp8, audio, tmp_path / "out.mp4")
    with pytest.raises(ValueError, match=r"a dub is written as \.mp4 \(\.m4v\), \.mkv, \.webm or \.mov"):
        mux_audio(h264, audio, tmp_path / "out.avi")
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing partial


@pytest.mark.parametrize("name", ["mpeg_ps_mpeg2", "mp4_cut_at_2s", "avi_mpeg4_bframes"])
def test_the_audio_starts_where_the_video_starts(tmp_path, name):
    """Item 14: a video that starts at 0.54 s (MPEG-2 PS), 2.0 s (a stream-copied cut) or 1/25 s (AVI B-frames)."""
    video = make_case(name, tmp_path)
    source = decoded_video(video)
    assert source["first"] > 0.03  # the premise
    dub = mux_audio(video, np.full(48000, 0.1, np.float32), tmp_path / f"{name}.dubbed.mp4")
    got = _check_dub(dub, source, "mp4")
    assert got["columns"][0] == 0 and got["start"] == pytest.approx(got["first"], abs=1e-3)


def _onset(path: Path) -> float:
    """Seconds into a file's audio track where the sound first rises above a whisper."""
    with av.open(str(path)) as container:
        frames = list(container.decode(container.streams.audio[0]))
        samples = np.concatenate([f.to_ndarray()[0] for f in frames])
        return float(frames[0].time) + int(np.argmax(np.abs(samples) > 0.1)) / frames[0].sample_rate


def test_the_audio_stays_in_step_with_the_picture(tmp_path):
    """Item 14: sample 0 of the dub lies at `audio_start` on the input's timeline (default: `video_start_time`, tick 0
    of the frames the model saw); what comes before the first frame is dropped, so a sound made 0.5 s after the first
    frame is heard 0.5 s after it."""
    video = make_case("mp4_cut_at_2s", tmp_path)  # frames from 2.0 s
    audio = np.zeros(5 * 16000, np.float32)
    audio[40000:41600] = 0.5 * np.sin(2 * np.pi * 1000 * np.arange(1600) / 16000)  # at 2.5 s on the file's timeline
    dub = mux_audio(video, audio, tmp_path / "cut.dubbed.mp4", audio_start=0.0)
    _check_dub(dub, decoded_video(video), "mp4")
    assert _onset(dub) == pytest.approx(0.5, abs=0.01)
    dub = mux_audio(video, audio[32000:], tmp_path / "cut.dubbed.mkv", audio_start=2.0)
    assert _onset(dub) == pytest.approx(0.5, abs=0.01)


def _old_mux(video: Path, output: Path, drop_dtsless: bool) -> Path:
    """What `mux_audio` wrote before: video packets without a dts dropped, AAC from 0 whatever the video's start."""
    with av.open(str(video)) as source, av.open(str(output), "w", format="mp4") as target:
        video_out = target.add_stream_from_template(source.streams.video[0])
        sound = target.add_stream("aac", rate=16000, layout="mono")
        for packet in source.demux(source.streams.video[0]):
            if packet.dts is None and (drop_dtsless or not packet.buffer_size):
                continue
            packet.stream = video_out
            target.mux(packet)
        for start in range(0, 32000, 1024):
            frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            frame.sample_rate, frame.pts = 16000, start
            target.mux(sound.encode(frame))
        target.mux(sound.encode(None))
    return output


def test_verify_dub_refuses_what_the_old_mux_wrote(tmp_path):
    """Item 11 (verify): an output whose frames do not all decode, or whose audio is not where its video is, is an
    error naming the file and the stream, not a success."""
    broken = _old_mux(make_case("mkv_h264", tmp_path), tmp_path / "lost.mp4", drop_dtsless=True)
    source = DecodedVideo(frames=50, start=0.0, end=2.0, tick=0.001)
    with pytest.raises(RuntimeError, match=r"^shown\.mp4: video stream #0 \(h264\): \d+ frames decode, the input has"):
        verify_dub(broken, source, 2.0, label="shown.mp4")
    late = _old_mux(make_case("mpeg_ps_mpeg2", tmp_path), tmp_path / "late.mp4", drop_dtsless=False)
    with pytest.raises(RuntimeError, match=r"audio stream #1 \(aac\): starts at 0\.0 s, the video at 0\.54 s"):
        verify_dub(late, DecodedVideo(frames=50, start=0.54, end=2.54, tick=1 / 90000), 2.0)


def test_write_errors_are_one_line_naming_file_stream_and_problem(tmp_path):
    """Item 15: a libav error while writing is one line naming the output, the stream and the problem; nothing is
    left behind."""
    duplicate = write_duplicate_timestamps(tmp_path / "burst.mkv")
    with pytest.raises(RuntimeError) as error:
        mux_audio(duplicate, np.zeros(8000, np.float32), tmp_path / "burst.dubbed.mp4")
    message = str(error.value)
    assert "\n" not in message
    assert message.startswith(f"{tmp_path / 'burst.dubbed.mp4'}: video stream #0 (h264, copied): ")
    assert "non monotonically increasing dts" in message
    video = make_case("mkv_h264", tmp_path)
    with pytest.raises(RuntimeError, match=r"missing/x\.mp4: creating the file: No such file or directory$"):
        mux_audio(video, np.zeros(8000, np.float32), tmp_path / "missing" / "x.mp4")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["burst.mkv", "mkv_h264.mkv"]


# ----------------------------------------------------------------------------------------------------------------------
# End to end: cinedub dub --model tiny-random
# ----------------------------------------------------------------------------------------------------------------------


def _dub(video: Path, out: Path, capsys, *extra: str) -> tuple[int, str]:
    code = main(
        [
            "dub",
            str(video),
            "--model",
            "tiny-random",
            "--steps",
            "2",
            "--transcript",
            TRANSCRIPT,
            "--out",
            str(out),
            *extra,
        ]
    )
    return code, capsys.readouterr().err


def _wav_seconds(path: Path) -> float:
    import soundfile as sf

    return sf.info(str(path)).duration


SLOW = ("webm_vp9_opus", "avi_mpeg4_bframes", "mp4_cut_at_2s", "mov_cinepak")  # their muxing is tested above


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in CASES if not CASES[n].truncated_to]
)
def test_cinedub_dub_on_real_world_media(tmp_path, capsys, name):
    """Items 11-14 end to end: exit 0; `<stem>.dubbed.<container>` holding every input frame; audio where the video
    is, as long as it; a wav as long as the video; the input untouched."""
    video = make_case(name, tmp_path)
    before, source, case = video.read_bytes(), decoded_video(video), CASES[name]
    code, err = _dub(video, tmp_path / "out", capsys)
    assert code == 0, err
    dub = tmp_path / "out" / f"{name}.dubbed.{case.container}"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted([dub.name, f"{name}.wav"])
    _check_dub(dub, source, case.container)
    assert abs(_wav_seconds(tmp_path / "out" / f"{name}.wav") - _span(source)) <= 0.1
    assert video.read_bytes() == before


def test_cinedub_dub_on_a_truncated_file_is_whole_or_nothing(tmp_path, capsys):
    """A file cut short (its header promises 3 s; 1.72 s of frames decode): either a dub of what is there, its wav and
    its audio as long as its video, or one error line naming the file, and no output at all."""
    video = make_case("mkv_truncated", tmp_path)
    source = decoded_video(video)
    code, err = _dub(video, tmp_path / "out", capsys)
    out = tmp_path / "out"
    if code:
        errors = [line for line in err.splitlines() if line.startswith("error:")]
        assert code == 1 and len(errors) == 1 and str(video) in errors[0], err
        assert not out.exists() or not any(out.iterdir())
        return
    _check_dub(out / "mkv_truncated.dubbed.mp4", source, "mp4")
    assert abs(_wav_seconds(out / "mkv_truncated.wav") - _span(source)) <= 0.1


def test_cinedub_dub_container_flag(tmp_path, capsys):
    """Item 12: `--container` picks the container; one that cannot hold the video fails before the model loads,
    writing nothing."""
    video = make_case("webm_vp8_opus", tmp_path)
    code, err = _dub(video, tmp_path / "out", capsys, "--container", "mp4")
    assert code == 1 and "--container: mp4 cannot hold the vp8 video" in err and "use mkv or webm" in err
    assert "random weights" not in err  # refused before the model loaded
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    code, err = _dub(video, tmp_path / "out", capsys, "--container", "mkv")
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["webm_vp8_opus.dubbed.mkv", "webm_vp8_opus.wav"]
    _check_dub(tmp_path / "out" / "webm_vp8_opus.dubbed.mkv", decoded_video(video), "mkv")


def test_cinedub_batch_writes_each_row_in_a_container_that_holds_its_video(tmp_path, capsys):
    """Item 12 in `cinedub batch`: each row's container is chosen from its video before the model loads."""
    import json

    vp8, h264 = make_case("webm_vp8_opus", tmp_path), make_case("mkv_h264", tmp_path)
    rows = [
        {"id": "a", "video_path": vp8.name, "trans_cap": TRANSCRIPT, "text_prompt": "clean speech"},
        {"id": "b", "video_path": h264.name, "trans_cap": TRANSCRIPT, "text_prompt": "clean speech"},
    ]
    requests = tmp_path / "requests.jsonl"
    requests.write_text("".join(json.dumps(r) + "\n" for r in rows))
    code = main(
        [
            "batch",
            "--model",
            "tiny-random",
            str(requests),
            "--out",
            str(tmp_path / "out"),
            "--steps",
            "1",
            "--guidance",
            "1",
        ]
    )
    assert code == 0, capsys.readouterr().err
    results = [json.loads(line) for line in (tmp_path / "out" / "results.jsonl").read_text().splitlines()]
    assert [r.get("mp4") for r in results] == ["a.dubbed.webm", "b.dubbed.mp4"]
    _check_dub(tmp_path / "out" / "a.dubbed.webm", decoded_video(vp8), "webm")
    _check_dub(tmp_path / "out" / "b.dubbed.mp4", decoded_video(h264), "mp4")


def test_the_corpus_is_what_its_cases_claim(tmp_path):
    """The corpus itself: the premises the cases above rely on."""
    assert decoded_video(make_case("mpeg_ps_mpeg2", tmp_path))["first"] == pytest.approx(0.54)
    assert decoded_video(make_case("mp4_cut_at_2s", tmp_path))["first"] == pytest.approx(2.0)
    avi = make_case("avi_mpeg4_bframes", tmp_path)
    with av.open(str(avi)) as container:
        pts = [p.pts for p in container.demux(video=0) if p.buffer_size]
    assert pts != sorted(pts)  # B-frames: packets in decode order, pts out of order
    truncated = make_case("mkv_truncated", tmp_path)
    assert 0 < decoded_video(truncated)["frames"] < 75
