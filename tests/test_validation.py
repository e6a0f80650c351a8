"""Rows of the released inference JSONL and the checks that run before any model loads (no model here)."""

import json

import numpy as np
import pytest

from _helpers import RELEASED_ROWS
from cinedub_diffusers.testing import make_test_video
from cinedub_diffusers.validation import (
    TINY_RANDOM,
    check_duration,
    check_features,
    check_reference_audio,
    check_video,
    model_info,
    output_name,
    resolve_path,
    row_duration,
    validate_request,
)


@pytest.mark.parametrize("name", sorted(RELEASED_ROWS))
def test_released_example_rows_validate_unchanged(name):
    expected = "v2s" if name == "v2s_ap" else name
    for row in RELEASED_ROWS[name]:
        assert validate_request(json.loads(json.dumps(row))) == expected
        assert validate_request(row, expected) == expected


def test_output_names_are_the_id_else_the_line_number():
    row = {"video_path": "examples/assets/vtsa_guitar.mp4"}
    assert output_name(row, 3) == "line3-vtsa_guitar" != output_name(row, 4)  # two rows on one video: two names
    assert output_name({**row, "id": "clip_7"}, 3) == "clip_7" and output_name({**row, "id": 12}, 3) == "12"
    for bad in ("../escape", "a/b", ".hidden", True, ["x"]):
        with pytest.raises(ValueError, match="`id`"):
            validate_request({**row, "trans_cap": "A: <S>Hi.<E>", "id": bad})


def test_row_duration_is_dur_seconds_total_or_a_summed_list():
    assert row_duration({"dur": 4}) == 4.0 and row_duration({"seconds_total": 2.5}) == 2.5
    assert row_duration({"dur": [1.5, 2.0]}) == 3.5 and row_duration({}) is None
    for bad in (0, -1, "4", float("nan"), True):
        with pytest.raises(ValueError, match="`dur` must be a positive number"):
            row_duration({"dur": bad})


def test_relative_paths_resolve_from_the_requests_folder_then_the_current_folder(tmp_path, monkeypatch):
    (tmp_path / "examples" / "assets").mkdir(parents=True)
    video = tmp_path / "examples" / "assets" / "a.mp4"
    video.write_bytes(b"")
    monkeypatch.chdir(tmp_path)  # the released examples name paths from their repository's root
    assert resolve_path("examples/assets/a.mp4", tmp_path / "examples", "video_path") == video.relative_to(tmp_path)
    assert resolve_path("assets/a.mp4", tmp_path / "examples", "video_path") == tmp_path / "examples/assets/a.mp4"
    with pytest.raises(FileNotFoundError, match="video_path: no such file: nope.mp4 .looked in .* current folder"):
        resolve_path("nope.mp4", tmp_path / "examples", "video_path")


def test_the_window_takes_one_source_frame_more_and_a_segment_less_is_refused():
    check_duration(10.0 + 1 / 25, 25, 10.0, "VIDEO")  # the window plus one frame
    with pytest.raises(ValueError, match=r"VIDEO: the clip lasts 10.08 s but the model generates 10 s"):
        check_duration(10.08, 25, 10.0, "VIDEO")
    with pytest.raises(ValueError, match="shorter than one Synchformer segment"):
        check_duration(0.5, 25, 10.0, "VIDEO")
    check_duration(0.5, 25, 10.0, "VIDEO", needs_frames=False)  # precomputed features: no frames are encoded
    check_duration(30.0, 25, None, "VIDEO")  # a model whose window is not known yet (a hub id not in the cache)


def test_check_video_reads_duration_and_rate_and_refuses_non_video(tmp_path):
    info = check_video(make_test_video(tmp_path / "a.mp4", seconds=1.0, fps=24), "VIDEO")
    assert info.duration == pytest.approx(1.0, abs=0.05) and info.fps == pytest.approx(24)
    (tmp_path / "notes.mp4").write_text("not a video")
    with pytest.raises(ValueError, match="VIDEO: .*notes.mp4.* not a media file"):
        check_video(tmp_path / "notes.mp4", "VIDEO")


def _wav(path, seconds):
    import soundfile as sf

    sf.write(path, 0.1 * np.sin(np.arange(int(seconds * 16000)) / 5), 16000)
    return str(path)


def test_reference_voices_a_third_is_dropped_and_short_ones_warn(tmp_path):
    long, short = _wav(tmp_path / "a.wav", 3.5), _wav(tmp_path / "b.wav", 0.2)
    used, warnings = check_reference_audio([long], "--reference-audio")
    assert used == [long] and warnings == []
    used, warnings = check_reference_audio([short], "--reference-audio")
    assert used == [short] and len(warnings) == 1
    assert "(0.20 s) fill only 0.20 s of the 3 s voice prompt; the other 2.80 s are silence" in warnings[0]
    used, warnings = check_reference_audio([long, long, short], "ref_wav")
    assert used == [long, long] and warnings == [f"ref_wav: the model clones at most 2 voices; ignoring {short}"]
    _, warnings = check_reference_audio([long, [long, 0.0, 0.3]], "ref_wav")  # 1.5 s + 0.3 s... of 3 s
    assert len(warnings) == 1 and "(3.50 s and 0.30 s)" in warnings[0]
    with pytest.raises(ValueError, match=r"lasts 3.50 s, so \[5, 6\] is empty"):
        check_reference_audio([(long, 5, 6)], "ref_wav")
    (tmp_path / "c.wav").write_text("not audio")
    with pytest.raises(ValueError, match="ref_wav: .*c.wav.* not a media file"):
        check_reference_audio([str(tmp_path / "c.wav")], "ref_wav")


def test_features_are_checked_by_their_header(tmp_path):
    np.save(tmp_path / "clip.npy", np.zeros((16, 32), np.float32))
    np.save(tmp_path / "ints.npy", np.zeros((16, 32), np.int64))
    feature = check_features("clip.npy", tmp_path, 8, 32, "clip_feature", "CLIP")
    assert (feature.frames, feature.seconds, feature.ranges) == (16, 2.0, None)
    masked = check_features(["clip.npy", [[0.5, 1.0]]], tmp_path, 8, 32, "clip_feature", "CLIP")
    assert masked.ranges == [(0.5, 1.0)] and (masked.load()[4:8] == 0).all()
    with pytest.raises(ValueError, match=r"clip_feature: .*clip.npy is \[16, 32\], but the model takes \[T, 1024\]"):
        check_features("clip.npy", tmp_path, 8, 1024, "clip_feature", "CLIP")
    with pytest.raises(ValueError, match="holds int64"):
        check_features("ints.npy", tmp_path, 8, 32, "clip_feature", "CLIP")
    with pytest.raises(FileNotFoundError, match="sync_feature: no such file"):
        check_features("nope.npy", tmp_path, 24, None, "sync_feature", "Synchformer")


def test_model_info_reads_the_folder_without_loading_it(tmp_path):
    folder = tmp_path / "model"
    (folder / "transformer").mkdir(parents=True)
    (folder / "model_index.json").write_text(
        json.dumps(
            {
                "_class_name": "CineDubPipeline",
                "transformer": ["cinedub_diffusers", "CineDubTransformer1DModel"],
                "vae": ["diffusers", "AutoencoderOobleck"],
                "text_encoder": [None, None],
            }
        )
    )
    (folder / "transformer" / "config.json").write_text(
        json.dumps({"sample_frames": 50, "latent_frame_rate": 25, "clip_embed_dim": 32, "sync_embed_dim": 12})
    )
    info = model_info(str(folder))
    assert (info.window_seconds, info.clip_embed_dim, info.sync_embed_dim) == (2.0, 32, 12)
    assert info.lacks("transformer", "text_encoder", "image_encoder") == ["text_encoder", "image_encoder"]
    with pytest.raises(ValueError, match="not a converted CineDub folder"):
        model_info(str(tmp_path))
    with pytest.raises(FileNotFoundError, match="--model: no such folder"):
        model_info(str(tmp_path / "nope" / "deeper"))
    assert model_info("org/not-in-the-cache").window_seconds is None  # a hub id: known once downloaded


def test_tiny_random_info_matches_the_tiny_pipeline():
    from cinedub_diffusers.testing import tiny_pipeline

    config = tiny_pipeline().transformer.config
    assert TINY_RANDOM.window_seconds == config.sample_frames / config.latent_frame_rate
    assert (TINY_RANDOM.clip_embed_dim, TINY_RANDOM.sync_embed_dim) == (config.clip_embed_dim, config.sync_embed_dim)
