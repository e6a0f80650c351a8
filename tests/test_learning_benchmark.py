"""The learning benchmark's CI mode: CineDub trained from scratch on CineDub-Synth with our own scripts learns."""

from __future__ import annotations

import json
import subprocess
import sys

from _helpers import REPO_ROOT
from benchmarks.training_studies import learning_synth


def test_quick_learning_benchmark_learns(tmp_path):
    """`python -m benchmarks.training_studies.learning_synth --quick`: corpus, tokenizer, VAE, sync encoder, features,
    Stage 1 + Stage 2 and `cinedub evaluate` end to end; it exits non-zero unless the held-out loss falls by its
    margin. The effect-onset F1 and its shuffled-video control are measured and reported (the model does not learn
    effect timing at this budget)."""
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.training_studies.learning_synth", "--quick", "--work", str(tmp_path)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    results = json.loads((tmp_path / "results.json").read_text())
    main = results["curricula"]["A->L"]
    assert main["v_loss"] <= 0.8 * results["held_out_v_loss_random"]
    assert 0 <= main["main"]["onset_f1"] <= 1 and 0 <= main["shuffled_video"]["onset_f1"] <= 1
    assert results["corpus"]["shared_sentences"] == 0
    sync = results["sync_encoder"]  # the tower trained on audio-visual synchrony before the features
    assert sync["holdout"]["windows"] > 0 and sync["chance"]["top1"] == 1 / 9
    assert results["tokenizer"]["longest_transcript_tokens"] <= results["tokenizer"]["transcript_window"]
    assert "| A->L |" in (tmp_path / "results.md").read_text() and (tmp_path / "truth_vs_generated.png").is_file()
    other = main["v_loss_other_clips"]  # the held-out loss with another clip's reference, transcript, video
    assert set(other) == {"reference", "transcript", "video"} and all(v > 0 for v in other.values())
    assert "another clip's reference voice" in (tmp_path / "results.md").read_text()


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
    import torch

    default = learning_synth.synth_tiny_pipeline(None, 0)
    wider = learning_synth.synth_tiny_pipeline(None, 0, dit_width=192, dit_heads=3)
    assert learning_synth._dit_sizes(wider.transformer.config) == {"dit_width": 192, "dit_layers": 4, "dit_heads": 3}
    assert learning_synth._dit_sizes(default.transformer.config)["dit_width"] == 128
    for name in ("vae", "text_encoder", "audio_text_encoder", "image_encoder", "video_encoder"):
        ours, theirs = getattr(default, name).state_dict(), getattr(wider, name).state_dict()
        assert ours.keys() == theirs.keys()
        assert all(torch.equal(ours[k], theirs[k]) for k in ours), name
