"""End to end on generated videos with the tiny random pipeline: every task, reference voices, batches, loading,
and `cinedub dub`."""

import shutil
import subprocess

import numpy as np
import pytest
import torch

from cinedub_diffusers import CineDubLongFormPipeline, CineDubPipeline
from cinedub_diffusers.media import load_audio, probed_duration, video_duration, write_wav
from cinedub_diffusers.testing import make_test_video

TRANSCRIPT = "A woman says angrily: <S>You're late!<E> A man replies: <S>Traffic.<E>"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return str(make_test_video(tmp_path_factory.mktemp("media") / "scene.mp4", seconds=3.0, size=(192, 108)))


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(audio_prompt="A dog barks twice."),
        dict(transcript=TRANSCRIPT),
        dict(transcript=TRANSCRIPT, audio_prompt="Rain on a tin roof."),
    ],
    ids=["v2a", "v2s", "v2sa"],
)
def test_every_task_gives_audio_of_the_clips_length(pipe, scene, kwargs):
    out = pipe(video=scene, num_inference_steps=3, generator=torch.Generator().manual_seed(0), **kwargs)
    assert out.audios.shape == (1, 1, 48000) and out.sample_rate == 16000  # 3 s of the 10 s window
    assert np.isfinite(out.audios).all()
    again = pipe(video=scene, num_inference_steps=3, generator=torch.Generator().manual_seed(0), **kwargs)
    np.testing.assert_array_equal(out.audios, again.audios)  # `generator` makes it reproducible


def test_one_and_two_reference_speakers(pipe, scene, tmp_path):
    voices = [
        str(write_wav(tmp_path / f"{n}.wav", 0.3 * np.random.default_rng(i).standard_normal(40000)))
        for i, n in enumerate("ab")
    ]
    one = pipe(video=scene, transcript=TRANSCRIPT, reference_audio=voices[0], num_inference_steps=2)
    two = pipe(video=scene, transcript=TRANSCRIPT, reference_audio=voices, num_inference_steps=2)
    assert one.audios.shape == two.audios.shape == (1, 1, 48000)
    assert not np.allclose(one.audios, two.audios)


def test_mixed_batch_of_tasks_and_references(pipe, scene, tmp_path):
    voice = str(write_wav(tmp_path / "v.wav", 0.3 * np.random.default_rng(0).standard_normal(30000)))
    out = pipe(
        video=[scene, scene, scene],
        transcript=[None, TRANSCRIPT, TRANSCRIPT],
        audio_prompt=["Thunder.", None, "Wind."],
        reference_audio=[None, voice, [voice, voice]],
        num_inference_steps=2,
        output_type="pt",
    )
    assert out.audios.shape == (3, 1, 48000) and isinstance(out.audios, torch.Tensor)
    shared = pipe(video=[scene, scene], transcript=TRANSCRIPT, reference_audio=voice, num_inference_steps=1)
    assert shared.audios.shape == (2, 1, 48000)  # one voice for every row


def test_clip_length_limits(pipe, tmp_path):
    long = str(make_test_video(tmp_path / "long.mp4", seconds=10.5))
    # longer than the window: dubbed window by window (CineDubLongFormPipeline), one waveform of the clip's length
    with pytest.raises(ValueError, match="lasts 10.5. s .*CineDubLongFormPipeline"):
        pipe(video=long, transcript=TRANSCRIPT, num_inference_steps=1)
    out = CineDubLongFormPipeline.from_pipe(pipe)(video=long, transcript=TRANSCRIPT, num_inference_steps=1)
    assert out.audios.shape == (1, 1, int(probed_duration(long) * 16000)) == (1, 1, out.audio_lengths[0])
    # an ordinary "10 s" clip: 300 frames at 29.97 fps last 10.01 s (the window plus one source frame is accepted,
    # seconds_total clamped to 10 as released, the output the window's 160000 samples)
    ntsc = str(
        make_test_video(tmp_path / "ntsc.mp4", seconds=300 * 1001 / 30000, fps=30000 / 1001, size=(64, 36), audio=False)
    )
    assert video_duration(ntsc) == 10.01
    out = pipe(video=ntsc, transcript=TRANSCRIPT, num_inference_steps=1)
    assert out.audio_lengths == [160000]
    short = str(make_test_video(tmp_path / "short.mp4", seconds=0.5))
    with pytest.raises(ValueError, match="shorter than one Synchformer segment"):
        pipe(video=short, transcript=TRANSCRIPT, num_inference_steps=1)


def test_save_load_and_a_hub_repo_id_from_a_local_cache(pipe, scene, tmp_path):
    snapshot = tmp_path / "hub" / "models--cinedub--tiny-random" / "snapshots" / "0123abcd"
    pipe.save_pretrained(snapshot)
    (snapshot.parents[1] / "refs").mkdir()
    (snapshot.parents[1] / "refs" / "main").write_text("0123abcd")
    for source in (snapshot, "cinedub/tiny-random"):
        loaded = CineDubPipeline.from_pretrained(source, cache_dir=tmp_path / "hub", local_files_only=True)
        loaded.set_progress_bar_config(disable=True)
        a = pipe(video=scene, transcript=TRANSCRIPT, num_inference_steps=2, generator=torch.Generator().manual_seed(1))
        b = loaded(
            video=scene, transcript=TRANSCRIPT, num_inference_steps=2, generator=torch.Generator().manual_seed(1)
        )
        np.testing.assert_allclose(a.audios, b.audios, atol=1e-6)


def test_cinedub_dub_writes_a_wav_and_a_dubbed_copy(tmp_path):
    video = make_test_video(tmp_path / "scene.mp4", seconds=2.0)
    before = video.read_bytes()
    args = [
        shutil.which("cinedub"),
        "dub",
        str(video),
        "--transcript",
        TRANSCRIPT,
        "--model",
        "tiny-random",
        "--steps",
        "2",
        "--out",
        str(tmp_path / "out"),
    ]
    done = subprocess.run(args, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "random weights" in done.stderr
    wav, mp4 = tmp_path / "out" / "scene.wav", tmp_path / "out" / "scene.dubbed.mp4"
    assert len(load_audio(wav)) == 32000
    assert abs(video_duration(mp4) - video_duration(video)) < 1e-3 and video.read_bytes() == before
    again = subprocess.run(args, capture_output=True, text=True)
    assert again.returncode == 1 and "pass --overwrite" in again.stderr
    missing = subprocess.run(args[:2] + [str(tmp_path / "nope.mp4")] + args[3:], capture_output=True, text=True)
    assert missing.returncode == 1 and "VIDEO: no such file" in missing.stderr


def test_cinedub_batch_runs_released_rows_and_reports_bad_ones(tmp_path):
    """A CineDub-Synth manifest (released schema) plus broken rows: good rows dubbed, bad ones reported."""
    import json

    from cinedub_diffusers.synthetic import SynthOptions, generate_corpus

    manifest = generate_corpus(tmp_path / "corpus", 3, seed=2, options=SynthOptions(duration=(2.0, 3.0)), workers=1)
    rows = [json.loads(line) for line in manifest.read_text().splitlines()]
    rows[0]["ref_wav"] = (
        [[rows[0]["video_path"].replace("clip.mp4", "mix.wav"), 0.0, 1.0]] if "ref_wav" in rows[0] else None
    )
    rows = [{k: v for k, v in r.items() if v is not None} for r in rows]
    rows.append({"video_path": "nope.mp4", "trans_cap": "A man says: <S>Hi.<E>", "text_prompt": "clean speech"})
    rows.append({"video_path": rows[1]["video_path"], "trans_cap": "A man says: <S>Hi.", "text_prompt": "clean speech"})
    requests = manifest.parent / "requests.jsonl"
    requests.write_text("".join(json.dumps(r) + "\n" for r in rows))
    args = [
        shutil.which("cinedub"),
        "batch",
        "--model",
        "tiny-random",
        str(requests),
        "--out",
        str(tmp_path / "out"),
        "--steps",
        "2",
    ]
    done = subprocess.run(args, capture_output=True, text=True)
    assert done.returncode == 2, done.stderr  # some rows failed
    results = [json.loads(line) for line in (tmp_path / "out" / "results.jsonl").read_text().splitlines()]
    assert [r["status"] for r in results] == ["ok", "ok", "ok", "error", "error"]
    assert "no such file" in results[3]["error"] and "without a closing <E>" in results[4]["error"]
    for result, row in zip(results[:3], rows[:3]):
        assert result["id"] == row["id"] and result["task"] == row["task"]
        assert len(load_audio(tmp_path / "out" / result["wav"])) == round(row["dur"] * 16000)
        assert (tmp_path / "out" / result["mp4"]).is_file()


def test_released_mask_range_snapping_matches_the_fixture(golden_meta):
    from cinedub_diffusers.validation import snap_mask_ranges

    assert [list(r) for r in snap_mask_ranges(golden_meta["mask_ranges_raw"])] == golden_meta["mask_ranges_snapped"]


def test_a_failed_dub_writes_nothing(tmp_path):
    video = make_test_video(tmp_path / "scene.mp4", seconds=1.0)
    bad = subprocess.run(
        [
            shutil.which("cinedub"),
            "dub",
            "--model",
            "tiny-random",
            str(video),
            "--transcript",
            "A man: <S>unclosed",
            "--steps",
            "1",
            "--out",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 1 and "without a closing <E>" in bad.stderr
    assert not (tmp_path / "out").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["scene.mp4"]
