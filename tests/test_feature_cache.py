"""Visual features: a cache keyed by the video's content (a hit skips decoding and both encoders and dubs the same
audio), batched encoder passes, and the `cinedub dub --feature-cache / --feature-batch-size` flags."""

import shutil

import pytest
import soundfile as sf
import torch

from cinedub_diffusers.feature_cache import FeatureCache
from cinedub_diffusers.testing import make_test_video, tiny_pipeline

TRANSCRIPT = "A man says: <S>Hi there.<E>"


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    return make_test_video(tmp_path_factory.mktemp("media") / "scene.mp4", seconds=2.0, size=(96, 64))


@pytest.fixture
def calls(pipe):
    """Forward calls of each visual encoder during the test."""
    calls = {"image": 0, "video": 0}
    handles = [
        encoder.register_forward_pre_hook(lambda *_, name=name: calls.__setitem__(name, calls[name] + 1))
        for name, encoder in (("image", pipe.image_encoder), ("video", pipe.video_encoder))
    ]
    yield calls
    for handle in handles:
        handle.remove()


def test_a_cache_hit_skips_the_encoders_and_dubs_the_same_audio(pipe, video, tmp_path, monkeypatch, calls):
    run = dict(video=str(video), transcript=TRANSCRIPT, num_inference_steps=2, output_type="pt")
    plain = pipe(**run, generator=torch.Generator().manual_seed(0)).audios
    cache_dir = tmp_path / "features"
    first = pipe(**run, generator=torch.Generator().manual_seed(0), feature_cache=cache_dir).audios
    assert [p.suffix for p in cache_dir.iterdir()] == [".safetensors"]  # one file, no temporary left
    encoder_calls = dict(calls)

    def no_decoding(*args, **kwargs):
        raise AssertionError("a cache hit must not decode the video")

    monkeypatch.setattr("cinedub_diffusers.pipelines.pipeline_cinedub.read_frames", no_decoding)
    copy = shutil.copy(video, tmp_path / "renamed.mp4")  # the key is the content, not the name
    second = pipe(**{**run, "video": str(copy)}, generator=torch.Generator().manual_seed(0), feature_cache=cache_dir)
    assert calls == encoder_calls  # neither encoder ran
    assert torch.equal(first, plain) and torch.equal(second.audios, plain)


def test_features_from_the_cache_equal_the_encoders(pipe, video, tmp_path):
    cache = FeatureCache(tmp_path)
    clip, sync = pipe.encode_video([str(video)], "cpu", feature_cache=cache)
    again_clip, again_sync = pipe.encode_video([str(video)], "cpu", feature_cache=cache)
    assert (cache.misses, cache.hits) == (1, 1)
    assert torch.equal(clip[0], again_clip[0]) and torch.equal(sync[0], again_sync[0])


def test_crop_encoder_weights_and_content_change_the_key(pipe, video, tmp_path):
    cache = FeatureCache(tmp_path)
    pipe.encode_video([str(video)], "cpu", feature_cache=cache)
    pipe.encode_video([str(video)], "cpu", crop="pad", feature_cache=cache)
    other = tiny_pipeline(seed=1)
    other.set_progress_bar_config(disable=True)
    other.encode_video([str(video)], "cpu", feature_cache=cache)
    longer = make_test_video(tmp_path / "other.mp4", seconds=2.5, size=(96, 64))
    pipe.encode_video([str(longer)], "cpu", feature_cache=cache)
    assert (cache.misses, cache.hits) == (4, 0) and len(list(tmp_path.glob("*.safetensors"))) == 4


def test_batch_size_changes_the_passes_not_the_features(pipe, video, calls):
    clip, sync = pipe.encode_video([str(video)], "cpu")
    default_passes = dict(calls)
    one_clip, one_sync = pipe.encode_video([str(video)], "cpu", batch_size=1)
    assert default_passes == {"image": 1, "video": 1}  # 16 CLIP frames, 2 segments: one pass each by default
    assert calls["image"] - 1 == len(clip[0]) and calls["video"] - 1 == len(sync[0]) // 8  # one frame, one segment
    torch.testing.assert_close(one_clip[0], clip[0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(one_sync[0], sync[0], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="`batch_size` must be a positive integer, got 0"):
        pipe.encode_video([str(video)], "cpu", batch_size=0)


def test_dub_command_reuses_its_feature_cache(video, tmp_path, capfd):
    from cinedub_diffusers.cli import main

    argv = [
        "dub",
        "--model",
        "tiny-random",
        str(video),
        "--transcript",
        TRANSCRIPT,
        "--steps",
        "1",
        "--feature-batch-size",
        "3",
        "--feature-cache",
        str(tmp_path / "features"),
    ]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0, capfd.readouterr().err
    assert len(list((tmp_path / "features").glob("*.safetensors"))) == 1
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0, capfd.readouterr().err
    first, second = sf.read(tmp_path / "a" / "scene.wav")[0], sf.read(tmp_path / "b" / "scene.wav")[0]
    assert (first == second).all()
    (tmp_path / "file").write_text("")
    assert main([*argv[:-1], str(tmp_path / "file"), "--out", str(tmp_path / "c")]) == 1
    assert "--feature-cache: cannot create" in capfd.readouterr().err
    with pytest.raises(SystemExit) as exit:
        main([*argv[:9], "0", "--out", str(tmp_path / "d")])
    assert exit.value.code == 2 and "--feature-batch-size: must be at least 1" in capfd.readouterr().err
