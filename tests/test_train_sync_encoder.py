"""training/train_sync_encoder.py: the Synchformer-layout tower trained on audio-visual offset classification."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
import torch
from huggingface_hub import ModelCard

from _helpers import run_training_script, training_script
from cinedub_diffusers import CineDubPipeline, SynchformerVisionModel
from cinedub_diffusers.media import write_wav
from cinedub_diffusers.synthetic import SynthOptions, generate_corpus
from cinedub_diffusers.testing import tiny_pipeline
from cinedub_diffusers.utils.import_utils import run_script

pytestmark = pytest.mark.usefixtures("one_thread")
script = training_script("train_sync_encoder")


def _main(argv: list[str]) -> int:
    return run_training_script("train_sync_encoder", *argv, entry=script.main)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    """A 5-clip CineDub-Synth corpus (3 s, 128x96) and the tiny pipeline (its 32 px tower, crop "pad")."""
    root = tmp_path_factory.mktemp("sync")
    options = SynthOptions(duration=(3.0, 3.0), size=(128, 96), speakers=(1, 1), test_fraction=0.0)
    manifest = generate_corpus(root / "synth", clips=5, seed=5, options=options, workers=1)
    pipe_dir = root / "tiny"
    tiny_pipeline(crop="pad").save_pretrained(pipe_dir)
    return {"manifest": manifest, "pipe": pipe_dir, "root": root}


def _args(data: dict, out: Path, steps: int, *extra: str) -> list[str]:
    return [
        "--train_data",
        str(data["manifest"]),
        "--pretrained_model_name_or_path",
        str(data["pipe"]),
        "--output_dir",
        str(out),
        "--max_train_steps",
        str(steps),
        "--train_batch_size",
        "2",
        "--holdout",
        "1",
        "--holdout_windows",
        "1",
        "--learning_rate",
        "1e-3",
        *extra,
    ]


def _weights(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return module.state_dict()


def test_chance_levels_are_those_of_a_uniform_guess():
    for classes in (2, 5, 9, 21):
        truth, guess = np.meshgrid(np.arange(classes), np.arange(classes))
        assert script.chance(classes)["top1"] == pytest.approx(1 / classes)
        assert script.chance(classes)["within_one"] == pytest.approx(float(np.mean(np.abs(truth - guess) <= 1)))


def test_every_pair_lies_inside_its_clip_at_every_offset():
    frames, wave = np.zeros((70, 32, 32, 3), np.uint8), np.arange(70 * 640, dtype=np.float32)
    offsets = [-9000, -3200, 0, 3200, 9000]  # 9000 samples: not a whole number of frames
    pairs = script.SyncPairs([(frames, wave)], window_frames=40, offsets=offsets, crop="pad")
    for label, shift in enumerate(offsets):
        first, last = pairs.starts(0, label)
        assert first <= last
        for start in (first, last):
            pixels, audio = pairs.pair(0, label, start)
            assert pixels.shape == (4, 16, 3, 32, 32) and len(audio) == 40 * 640
            assert audio[0] == start * 640 + shift  # the audio window begins `shift` samples after the video's
        assert first == 0 or (first - 1) * 640 + shift < 0  # the first start is the earliest that fits
        assert last == 30 or (last + 1 + 40) * 640 + shift > len(wave)  # and the last the latest


def test_a_short_run_writes_the_tower_its_classifier_figures_and_card_and_places_it_into_a_pipeline(data, tmp_path):
    pipe_dir = tmp_path / "pipe"
    tiny_pipeline(crop="pad", seed=1).save_pretrained(pipe_dir)
    out = tmp_path / "tower"
    argv = _args(data, out, 3, "--checkpointing_steps", "2", "--checkpoints_total_limit", "1")
    with pytest.raises(ValueError, match="--into_pipeline: .*video_encoder exists; pass --overwrite"):
        _main([*argv, "--into_pipeline", str(pipe_dir)])
    assert not out.exists()  # refused before any decoding or training
    assert _main([*argv, "--into_pipeline", str(pipe_dir), "--overwrite"]) == 0
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3] and all(
        np.isfinite(r["loss"]) and 0 <= r["accuracy"] <= 1 for r in log
    )
    assert sorted(p.name for p in out.glob("checkpoint-*")) == ["checkpoint-3"]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["offsets_seconds"] == pytest.approx([k / 5 for k in range(-4, 5)])
    assert metrics["clips"] == {"train": 4, "holdout": 1, "too_short": 0}
    assert metrics["chance"]["top1"] == pytest.approx(1 / 9)
    for key in ("holdout_at_start", "holdout"):
        assert metrics[key]["windows"] == 9 and 0 <= metrics[key]["top1"] <= metrics[key]["within_one"] <= 1
    card = ModelCard.load(out / "README.md")
    assert card.data.library_name == "diffusers" and "held-out offset accuracy (top-1)" in card.text

    tower = SynchformerVisionModel.from_pretrained(out)
    start = SynchformerVisionModel.from_pretrained(data["pipe"] / "video_encoder")
    assert any(not torch.equal(a, b) for a, b in zip(_weights(tower).values(), _weights(start).values()))
    classifier = script.SyncClassifier.from_pretrained(out / "sync_classifier")
    assert classifier.config.offset_frames == [-20, -15, -10, -5, 0, 5, 10, 15, 20]
    assert classifier.config.video_dim == tower.config.embed_dim
    pipe = CineDubPipeline.from_pretrained(pipe_dir)
    placed = _weights(pipe.video_encoder)
    assert placed.keys() == _weights(tower).keys()
    assert all(torch.equal(placed[k], v) for k, v in _weights(tower).items())
    before = _weights(tiny_pipeline(crop="pad", seed=1).transformer)
    assert all(torch.equal(before[k], v) for k, v in _weights(pipe.transformer).items())  # the rest is untouched


def test_the_pipeline_target_and_the_tower_are_checked_before_training(data, tmp_path):
    out = tmp_path / "refused"
    with pytest.raises(ValueError, match="--into_pipeline: .* frames video with crop 'pad', the tower trains on 'cen"):
        _main([*_args(data, out, 1, "--crop", "center_crop"), "--into_pipeline", str(data["pipe"]), "--overwrite"])
    narrow = tmp_path / "narrow.json"
    config = {k: v for k, v in tiny_pipeline().video_encoder.config.items() if not k.startswith("_")}
    narrow.write_text(json.dumps({**config, "embed_dim": 16}))
    argv = _args(data, out, 1, "--into_pipeline", str(data["pipe"]), "--overwrite")
    argv[argv.index("--pretrained_model_name_or_path") : argv.index("--pretrained_model_name_or_path") + 2] = [
        "--video_encoder_config",
        str(narrow),
    ]
    with pytest.raises(ValueError, match="--into_pipeline: the transformer reads 24-wide sync tokens but the tower "):
        _main([*argv, "--crop", "pad"])
    narrow.write_text(json.dumps({**config, "segment_frames": 8}))
    with pytest.raises(ValueError, match="--video_encoder_config: the tower must keep the pipeline's layout .* 4 tok"):
        _main(argv)
    assert not out.exists()


def test_a_bad_manifest_or_a_missing_key_is_a_clear_error_naming_the_argument(data, tmp_path, capsys):
    out = str(tmp_path / "o")
    base = ["--pretrained_model_name_or_path", str(data["pipe"]), "--output_dir", out, "--max_train_steps", "1"]
    with pytest.raises(FileNotFoundError, match="--train_data: no such manifest: .*none.jsonl"):
        _main(["--train_data", str(tmp_path / "none.jsonl"), *base])
    with pytest.raises(ValueError, match=r"--audio_key: line 1 of .*manifest.jsonl has no 'wav' \(its keys: id, "):
        _main(["--train_data", str(data["manifest"]), "--audio_key", "wav", *base])
    broken = data["manifest"].parent / "broken.jsonl"  # beside the clips its first row names
    broken.write_text(data["manifest"].read_text().splitlines()[0] + "\n{not json\n")
    with pytest.raises(ValueError, match="--train_data: line 2 of .*broken.jsonl is not JSON"):
        _main(["--train_data", str(broken), *base])
    missing = tmp_path / "missing.jsonl"
    missing.write_text(json.dumps({"video_path": "nowhere.mp4", "mix_wav": "nowhere.wav"}) + "\n")
    with pytest.raises(FileNotFoundError, match="--video_key: no such file: nowhere.mp4"):
        _main(["--train_data", str(missing), *base])
    with pytest.raises(ValueError, match="--holdout 5 leaves no training clip: 5 of 5 clips hold a 1.6 s window"):
        _main(["--train_data", str(data["manifest"]), "--holdout", "5", *base])
    assert run_script(lambda: _main(["--train_data", str(data["manifest"]), "--video_key", "clip", *base])) == 2
    assert capsys.readouterr().err.startswith("error: --video_key: line 1 of ")
    with pytest.raises(SystemExit):
        script.parse_args(
            "--train_data m --output_dir o --max_train_steps 1 --video_encoder_config c --offsets 0.1,0.10001".split()
        )
    err = capsys.readouterr().err
    assert "--offsets: give at least two distinct shifts, each a whole number of 25 fps frames" in err


def test_a_resumed_run_continues_bit_for_bit(data, tmp_path):
    common = ["--checkpointing_steps", "2", "--train_batch_size", "1", "--holdout", "2"]  # 3 steps an epoch
    _main(_args(data, tmp_path / "straight", 8, *common))
    _main(_args(data, tmp_path / "resumed", 4, *common))
    _main(_args(data, tmp_path / "resumed", 8, *common, "--resume_from_checkpoint", "latest"))
    for cls, sub in ((SynchformerVisionModel, ""), (script.SyncClassifier, "sync_classifier")):
        a, b = (_weights(cls.from_pretrained(tmp_path / name / sub)) for name in ("straight", "resumed"))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    logs = [(tmp_path / name / "train_log.jsonl").read_text() for name in ("straight", "resumed")]
    assert logs[0] == logs[1] and len(logs[0].splitlines()) == 8
    metrics = [json.loads((tmp_path / name / "metrics.json").read_text()) for name in ("straight", "resumed")]
    assert metrics[0] == metrics[1]  # the start's figures too: they are the initial tower's, not the checkpoint's


# ----------------------------------------------------------------------------------------------------------------------
# Learning: a flash exactly when a click sounds
# ----------------------------------------------------------------------------------------------------------------------


def write_flash_corpus(folder: Path, clips: int, seconds: float = 4.0, seed: int = 0) -> Path:
    """`clips` clips (64x64 H.264 at 25 fps, 16 kHz wav) of dim noise with a whole-frame flash of 2 frames at random
    times 0.3-1.2 s apart, and a 25 ms click in the audio at the first frame of each flash; their manifest."""
    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    frames, rows = int(seconds * 25), []
    for c in range(clips):
        events, t = [], rng.uniform(0.1, 0.6)
        while t < seconds - 0.1:
            events.append(int(t * 25))
            t += rng.uniform(0.3, 1.2)
        with av.open(str(folder / f"clip{c}.mp4"), "w", format="mp4") as container:
            stream = container.add_stream("libx264", rate=25)
            stream.width = stream.height = 64
            stream.pix_fmt, stream.codec_context.thread_count = "yuv420p", 1
            stream.codec_context.time_base = Fraction(1, 25)
            for k in range(frames):
                image = rng.integers(0, 60, size=(64, 64, 3), dtype=np.uint8)
                if k in events or k - 1 in events:
                    image[:] = 240
                frame = av.VideoFrame.from_ndarray(image, format="rgb24")
                frame.pts = k
                container.mux(stream.encode(frame))
            container.mux(stream.encode())
        wave = 0.01 * rng.standard_normal(frames * 640)
        for e in events:
            wave[e * 640 : e * 640 + 400] += 0.6 * rng.standard_normal(400) * np.exp(-np.arange(400) / 100)
        write_wav(folder / f"clip{c}.wav", wave.astype(np.float32), 16000)
        rows.append({"id": f"clip{c}", "video_path": f"clip{c}.mp4", "mix_wav": f"clip{c}.wav"})
    manifest = folder / "manifest.jsonl"
    manifest.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return manifest


def test_the_tower_learns_to_see_when_the_sound_happens(data, tmp_path):
    """On flash-and-click clips the held-out offset accuracy rises from chance to well above it in 300 steps (about
    20 s; the offset is in neither modality alone: the audio's events are as random as the video's)."""
    manifest = write_flash_corpus(tmp_path / "flash", 24)
    out = tmp_path / "flash_tower"
    argv = _args(data, out, 300, "--train_batch_size", "16", "--holdout", "4", "--holdout_windows", "2")
    argv[argv.index("--train_data") + 1] = str(manifest)
    _main([*argv, "--checkpointing_steps", "1000"])
    metrics = json.loads((out / "metrics.json").read_text())
    start, end, chance = metrics["holdout_at_start"], metrics["holdout"], metrics["chance"]
    assert end["windows"] == 4 * 9 * 2
    assert start["top1"] < 0.2 and start["within_one"] < 0.45  # about chance: 0.11 and 0.31
    assert end["top1"] >= 0.5 > 4 * chance["top1"] and end["within_one"] >= 0.6  # 0.68-0.71 over seeds 0-2
    tower, first = (SynchformerVisionModel.from_pretrained(p) for p in (out, data["pipe"] / "video_encoder"))
    moved = max(float((a - b).abs().max()) for a, b in zip(_weights(tower).values(), _weights(first).values()))
    assert moved > 1e-3  # the tower itself trained, not only the classifier
