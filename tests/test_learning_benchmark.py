"""The learning benchmark's CI mode: CineDub trained from scratch on CineDub-Synth with our own scripts learns."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from _helpers import REPO_ROOT
from benchmarks.training_studies import learning_synth
from cinedub_diffusers.training_utils import FeatureDataset


@pytest.mark.slow  # 3 minutes on 2 cores (pytest -m slow)
def test_quick_learning_benchmark_learns(tmp_path):
    """`python -m benchmarks.training_studies.learning_synth --quick`: corpus, tokenizer, VAE, sync encoder, features,
    Stage 1 + Stage 2 and `cinedub evaluate` end to end; it exits non-zero unless the held-out loss falls by its
    margin. The effect-onset F1 and its shuffled-video control are measured and reported (the model does not learn
    effect timing at this budget). Then the memorisation control, the word diagnostics and the guidance-scale study on
    its folder."""
    command = [sys.executable, "-m", "benchmarks.training_studies.learning_synth", "--quick", "--work", str(tmp_path)]
    done = subprocess.run([*command, "--memorise_steps", "4"], cwd=REPO_ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    results = json.loads((tmp_path / "results.json").read_text())
    main = results["curricula"]["A->L"]
    assert main["v_loss"] <= 0.8 * results["held_out_v_loss_random"]
    assert 0 <= main["main"]["onset_f1"] <= 1 and 0 <= main["shuffled_video"]["onset_f1"] <= 1
    assert 0 <= main["train_clips"]["onset_f1"] <= 1 and main["train_clips"]["sim"] is not None  # taught clips
    assert results["corpus"]["shared_sentences"] == 0
    sync = results["sync_encoder"]  # the tower trained on audio-visual synchrony before the features
    assert sync["holdout"]["windows"] > 0 and sync["chance"]["top1"] == 1 / 9
    assert results["tokenizer"]["longest_transcript_tokens"] <= results["tokenizer"]["transcript_window"]
    assert "| A->L |" in (tmp_path / "results.md").read_text() and (tmp_path / "truth_vs_generated.png").is_file()
    other = main["v_loss_other_clips"]  # the held-out loss with another clip's reference, transcript, video
    assert set(other) == {"reference", "transcript", "video"} and all(v > 0 for v in other.values())
    assert "another clip's reference voice" in (tmp_path / "results.md").read_text()
    memorised = main["memorised"]  # trained on the training clips it then dubs
    assert memorised["steps"] == 4 and 0 <= memorised["onset_f1"] <= 1 and (tmp_path / "A_L_memorised").is_dir()

    diagnostics = [sys.executable, "-m", "benchmarks.training_studies.word_diagnostics", "--work", str(tmp_path)]
    diagnostics += ["--rows", "2", "--draws", "1", "--oracle_metrics", "sim", "--oracle_steps", "2"]  # no recogniser
    done = subprocess.run(diagnostics, cwd=REPO_ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    words = json.loads((tmp_path / "word_diagnostics.json").read_text())
    assert words["model"] == main["model"] and 0 < words["phoneme_oracle"]["voice, phoneme, third"] < 1.5
    assert all(own > 0 and other > 0 for own, other in words["transcript_reliance_by_time"]["test"].values())
    assert words["phoneme_oracle_decoded"]["sim"] is not None  # the test clips with speech, decoded and scored
    assert words["trained_with_phoneme_oracle"]["steps"] == 2 and words["trained_with_phoneme_oracle"]["sim"] > 0
    stored = FeatureDataset(tmp_path / "features_train")
    oracle = FeatureDataset(tmp_path / "word_diagnostics" / "features_train")
    speech = [i for i in range(len(stored)) if stored[i]["meta"]["has_transcript"]]
    assert speech and all(not torch.equal(stored[i]["sync_embeds"], oracle[i]["sync_embeds"]) for i in speech)
    assert all(torch.equal(stored[i]["clip_embeds"], oracle[i]["clip_embeds"]) for i in speech)

    scales = [sys.executable, "-m", "benchmarks.training_studies.guidance_scales", "--model", main["model"]]
    scales += ["--features", str(tmp_path / "features_test"), "--manifest", str(tmp_path / "synth" / "test.jsonl")]
    scales += ["--out", str(tmp_path / "scales"), "--scales", "1,7", "--steps", "2", "--metrics", "sim"]
    done = subprocess.run(scales, cwd=REPO_ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    by_scale = json.loads((tmp_path / "scales" / "guidance_scales.json").read_text())["results"]
    assert set(by_scale) == {"1", "7"} and all(r["sim"] > 0 for r in by_scale.values())
    assert all(not r["latent_energy_ratio"] <= 0 for r in by_scale.values())  # NaN where no clip is v2s
    dubbed = list((tmp_path / "scales" / "guidance_7").glob("*.wav"))
    assert len(dubbed) == len(FeatureDataset(tmp_path / "features_test"))


def test_another_clips_condition_replaces_only_that_condition_and_only_where_a_row_has_one():
    rows = [
        {"wav_mean": 0, "transcript_embeds": "t0", "clip_embeds": "c0", "sync_embeds": "s0"},
        {"wav_mean": 1, "clip_embeds": "c1", "sync_embeds": "s1"},  # effects only: no transcript
        {"wav_mean": 2, "transcript_embeds": "t2", "clip_embeds": "c2", "sync_embeds": "s2"},
    ]
    swapped = learning_synth.with_next_clips_condition(rows, "transcript")
    assert [r.get("transcript_embeds") for r in swapped] == ["t2", None, "t0"]
    assert [r["wav_mean"] for r in swapped] == [0, 1, 2] and [r["clip_embeds"] for r in swapped] == ["c0", "c1", "c2"]
    video = learning_synth.with_next_clips_condition(rows, "video")
    assert [(r["clip_embeds"], r["sync_embeds"]) for r in video] == [("c1", "s1"), ("c2", "s2"), ("c0", "s0")]
    assert rows[0]["transcript_embeds"] == "t0"  # the caller's rows are not changed


def test_learning_benchmark_refuses_to_replace_a_users_folder_before_any_work(tmp_path, capsys):
    (tmp_path / "work").mkdir()
    (tmp_path / "work" / "notes.txt").write_text("mine")
    (tmp_path / "ship").mkdir()
    (tmp_path / "ship" / "model_index.json").write_text("{}")
    assert learning_synth.main(["--quick", "--work", str(tmp_path / "work")]) == 1
    assert "--work" in capsys.readouterr().err
    assert learning_synth.main(["--quick", "--work", str(tmp_path / "new"), "--ship", str(tmp_path / "ship")]) == 1
    err = capsys.readouterr().err
    assert "--ship" in err and "pass --overwrite" in err
    assert (tmp_path / "work" / "notes.txt").read_text() == "mine"
    assert (tmp_path / "ship" / "model_index.json").read_text() == "{}" and not (tmp_path / "new").exists()


def test_the_dit_size_options_change_the_dit_and_no_other_component():
    """`--dit_width` and the like: a resumed run at another DiT size keeps the trained VAE, tower and features, so the
    random encoders and VAE must not depend on the DiT's size."""
    default = learning_synth.synth_tiny_pipeline(None, 0)
    wider = learning_synth.synth_tiny_pipeline(None, 0, dit_width=192, dit_heads=3)
    assert learning_synth._dit_sizes(wider.transformer.config) == {"dit_width": 192, "dit_layers": 4, "dit_heads": 3}
    assert learning_synth._dit_sizes(default.transformer.config)["dit_width"] == 128
    for name in ("vae", "text_encoder", "audio_text_encoder", "image_encoder", "video_encoder"):
        ours, theirs = getattr(default, name).state_dict(), getattr(wider, name).state_dict()
        assert ours.keys() == theirs.keys()
        assert all(torch.equal(ours[k], theirs[k]) for k in ours), name


def test_the_transcript_window_fits_the_longest_transcript_and_changes_only_the_dit():
    """Spelt-out transcripts run past the released 196 tokens: the window grows to hold the longest (to a multiple
    of 32), stays 196 for word pieces, and a resumed run that widens it keeps the trained VAE and encoders."""
    assert [learning_synth.transcript_window(n) for n in (111, 196, 197, 239)] == [196, 196, 224, 256]
    default = learning_synth.synth_tiny_pipeline(None, 0)
    wide = learning_synth.synth_tiny_pipeline(None, 0, transcript_max_length=256)
    assert default.transformer.config.transcript_max_length == 196
    assert wide.transformer.config.transcript_max_length == 256
    assert wide.transformer.condition_embedder.transcript_pos_embed.num_embeddings == 256
    for name in ("vae", "text_encoder", "audio_text_encoder", "image_encoder", "video_encoder"):
        ours, theirs = getattr(default, name).state_dict(), getattr(wide, name).state_dict()
        assert all(torch.equal(ours[k], theirs[k]) for k in ours), name


def test_a_resumed_run_with_a_wider_transcript_window_redoes_the_features_and_dits_only(tmp_path):
    """`--resume` after the window changed: the random DiT is replaced, the features and DiT stages (cut at the old
    window) are dropped to be redone, and the trained parts in the pipeline folder (the VAE here) are kept."""
    rows = [
        {"id": f"c{i}", "trans_cap": f"A man says: <S>{text}<E>", "text_prompt": "rain", "speakers": []}
        for i, text in enumerate(["The red ball.", "A blue door opens.", "Rain falls now."])
    ]
    (tmp_path / "synth").mkdir()
    train, test = tmp_path / "synth" / "train.jsonl", tmp_path / "synth" / "test.jsonl"
    train.write_text("".join(json.dumps(r) + "\n" for r in rows[:2]))
    test.write_text(json.dumps(rows[2]) + "\n")
    args = learning_synth.parse_args(["--quick", "--transcript_tokens", "letters"])
    folder, facts = learning_synth.make_pipeline(args, tmp_path, train)
    assert facts["transcript_window"] == 196
    config = folder / "transformer" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "transcript_max_length": 256}))  # an older run
    (folder / "vae" / "trained.txt").write_text("kept")
    for stale in ("features_train", "A_L_1_ambient"):
        (tmp_path / stale).mkdir()
    args.resume = True
    learning_synth.make_pipeline(args, tmp_path, train)
    assert json.loads(config.read_text())["transcript_max_length"] == 196
    assert not (tmp_path / "features_train").exists() and not (tmp_path / "A_L_1_ambient").exists()
    assert (folder / "vae" / "trained.txt").read_text() == "kept"


def test_continuing_refuses_a_model_trained_on_another_corpus_and_takes_its_vae_and_video_encoder(tmp_path):
    """`--continue_from`: the rebuilt tokenizer must be the shipped one's (the same corpus); then the run's pipeline
    folder gets the shipped VAE and video encoder, and the shipped training record is returned."""
    shipped, ours = tmp_path / "shipped", tmp_path / "random"
    for folder, pieces in ((shipped, {"a": 0}), (ours, {"b": 0})):
        for part in ("tokenizer", "vae", "video_encoder"):
            (folder / part).mkdir(parents=True)
            (folder / part / "weights").write_text(f"{folder.name} {part}")
        (folder / "tokenizer" / "tokenizer.json").write_text(json.dumps({"model": {"vocab": pieces}}))
    with pytest.raises(ValueError, match="another corpus"):
        learning_synth.adopt_trained_parts(shipped, ours)
    assert (ours / "vae" / "weights").read_text() == "random vae"  # nothing taken
    (ours / "tokenizer" / "tokenizer.json").write_text(json.dumps({"model": {"vocab": {"a": 0}}}, indent=1))
    record = {"settings": {"stage2_steps": 7200}, "continued_from": {"linguistic_steps_before": 900}}
    (shipped / learning_synth.RESULTS_FILE).write_text(json.dumps(record))
    assert learning_synth.adopt_trained_parts(shipped, ours) == record
    assert (ours / "vae" / "weights").read_text() == "shipped vae"
    assert (ours / "video_encoder" / "weights").read_text() == "shipped video_encoder"
    assert (ours / "tokenizer" / "tokenizer.json").is_file()
    assert learning_synth.linguistic_steps(record) == 8100 and learning_synth.linguistic_steps({}) is None


@pytest.mark.slow
def test_a_shipped_model_goes_on_training_from_where_it_stopped(tmp_path):
    """`--quick --ship A`, then `--quick --continue_from A --ship B`: B has A's VAE and video encoder, a DiT trained
    further from A's, and a card and record that count both runs' Stage 2 steps; B, dubbed at `--guidance_scale`
    1.5, has it as its default guidance (A, at the model's: none of its own)."""
    from safetensors.torch import load_file

    def run(*args: str) -> None:
        done = subprocess.run(
            [sys.executable, "-m", "benchmarks.training_studies.learning_synth", "--quick", *args],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
        )
        assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]

    first, second = tmp_path / "A", tmp_path / "B"
    run("--work", str(tmp_path / "w1"), "--ship", str(first))
    more = ("--stage2_steps", "10", "--guidance_scale", "1.5", "--ship", str(second))
    run("--work", str(tmp_path / "w2"), "--continue_from", str(first), *more)
    guidance = [json.loads((f / "model_index.json").read_text())["default_guidance"] for f in (first, second)]
    assert guidance == [None, {"v2a": 1.5, "v2s": 1.5, "v2sa": 1.5}]
    for part in ("vae", "video_encoder"):
        a, b = (load_file(next((f / part).glob("*.safetensors"))) for f in (first, second))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), part
    dits = [
        {k: v for shard in sorted((f / "transformer").glob("*.safetensors")) for k, v in load_file(shard).items()}
        for f in (first, second)
    ]
    assert dits[0].keys() == dits[1].keys() and not all(torch.equal(dits[0][k], dits[1][k]) for k in dits[0])
    record = json.loads((second / learning_synth.RESULTS_FILE).read_text())
    assert record["continued_from"]["linguistic_steps_before"] == 30 and learning_synth.linguistic_steps(record) == 40
    assert record["curricula"]["A->L"]["train_loss"]["steps"] == 10 and record["curricula"]["A->L"]["model"] is None
    assert record["curricula"]["A->L"]["guidance_scale"] == 1.5 and record["settings"]["guidance_scale"] == 1.5
    assert "Stage 2 linguistic 40 steps (30, then 10 more by `--continue_from`)" in (second / "README.md").read_text()


def test_each_dit_stage_checkpoints_so_a_resumed_run_goes_on_inside_it(tmp_path, monkeypatch):
    """`train_curriculum` asks `train_cinedub.py` for a checkpoint every `CHECKPOINT_EVERY` steps (the newest kept),
    and under `--resume` to go on from the latest one, so an interrupted Stage 2 loses at most that many steps."""
    launched = []

    def record(name, *argv):  # the script's command line; the training itself is tested in test_training.py
        launched.append(argv)
        Path(argv[argv.index("--output_dir") + 1]).mkdir(parents=True)
        return 1.0

    monkeypatch.setattr(learning_synth, "script", record)
    for resume in (False, True):
        args = learning_synth.parse_args(["--quick", "--stage2_steps", "2500", *(["--resume"] if resume else [])])
        launched.clear()
        learning_synth.train_curriculum(args, tmp_path / str(resume), "A->L", tmp_path / "random")
        flags = [dict(zip(argv[::2], argv[1::2])) for argv in launched]
        assert [f["--stage"] for f in flags] == ["ambient", "linguistic"]
        assert [f["--checkpointing_steps"] for f in flags] == ["40", str(learning_synth.CHECKPOINT_EVERY)]
        assert all(f["--checkpoints_total_limit"] == "1" for f in flags)
        assert [f.get("--resume_from_checkpoint") for f in flags] == ["latest" if resume else None] * 2
