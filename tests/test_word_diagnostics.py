"""The word diagnostics' pure parts: what each latent frame is labelled with, and the oracle that predicts a frame by
the mean training frame of its label."""

from __future__ import annotations

import numpy as np

from benchmarks.training_studies import word_diagnostics

CLIP = {
    "speakers": [{"id": "spk0", "voice": "en+f2"}, {"id": "spk1", "voice": "en-us+m3"}],
    "segments": [
        {"speaker": "spk0", "start": 0.0, "end": 0.24},
        {"speaker": "spk1", "start": 0.40, "end": 0.64},
    ],
    "phonemes": [
        {"speaker": "spk0", "phoneme": "s", "start": 0.0, "end": 0.12},
        {"speaker": "spk0", "phoneme": "i:", "start": 0.12, "end": 0.24},
        {"speaker": "spk1", "phoneme": "n", "start": 0.52, "end": 0.64},
    ],
}


def test_each_frame_is_labelled_with_the_voice_phoneme_and_third_at_its_centre():
    labels = word_diagnostics.frame_labels(CLIP, 18)  # 25 frames a second: centres 0.02, 0.06, ...
    assert labels[:3] == [("en+f2", "s", 0), ("en+f2", "s", 1), ("en+f2", "s", 2)]
    assert labels[3:6] == [("en+f2", "i:", 0), ("en+f2", "i:", 1), ("en+f2", "i:", 2)]
    assert labels[6:10] == [(None, None, 0)] * 4  # between the segments: silence, no voice
    assert labels[10:13] == [("en-us+m3", None, 0)] * 3  # inside spk1's segment, before its first phoneme
    assert labels[13] == ("en-us+m3", "n", 0) and labels[16:] == [(None, None, 0)] * 2


def test_the_oracle_explains_frames_made_of_their_labels_and_only_the_labels_it_knows():
    rng = np.random.default_rng(0)
    voices, phonemes = ["a", "b"], ["p", "t", "k", None]
    template = {(v, p, t): rng.normal(size=8) for v in voices for p in phonemes for t in range(3)}

    def split(n: int):
        labels = [(voices[rng.integers(2)], phonemes[rng.integers(4)], int(rng.integers(3))) for _ in range(n)]
        labels = [(v, p, 0 if p is None else t) for v, p, t in labels]
        return np.stack([template[label] + 0.05 * rng.normal(size=8) for label in labels]), labels

    residuals = word_diagnostics.phoneme_oracle(split(4000), split(500))
    assert residuals["voice, phoneme, third"] < 0.01  # every frame is its label's template, plus a little noise
    assert residuals["speech or not"] > 0.5 and residuals["phoneme"] > residuals["voice, phoneme, third"] + 0.3


def test_the_oracle_features_add_each_phonemes_code_at_its_times_and_change_nothing_else(tmp_path):
    import torch
    from safetensors.torch import load_file, save_file

    source = tmp_path / "features"
    source.mkdir()
    (source / "index.jsonl").write_text('{"id": "c0", "status": "ok"}\n')
    stored = {"c0/sync_embeds": torch.zeros(24, 4), "c0/clip_embeds": torch.ones(8, 3)}
    save_file(stored, source / "shard-00000.safetensors")
    codes = word_diagnostics.phoneme_codes({"c0": CLIP}, width=4, scale=2.0)
    assert set(codes) == {"s", "i:", "n"} and all(set(c.abs().tolist()) == {2.0} for c in codes.values())
    out = word_diagnostics.phoneme_oracle_features(source, {"c0": CLIP}, codes, tmp_path / "oracle")
    written = load_file(out / "shard-00000.safetensors")
    tokens = written["c0/sync_embeds"]  # token j stands for j / 24 s
    assert torch.equal(tokens[0], codes["s"]) and torch.equal(tokens[2], codes["s"])  # 0 and 1/12 s: "s" (to 0.12)
    assert torch.equal(tokens[3], codes["i:"]) and torch.equal(tokens[5], codes["i:"])  # 0.125-0.21 s
    assert torch.equal(tokens[13], codes["n"]) and not tokens[6:12].any()  # 0.54 s; between: silence
    assert torch.equal(written["c0/clip_embeds"], stored["c0/clip_embeds"])
    assert (out / "index.jsonl").read_text() == (source / "index.jsonl").read_text()


def test_an_earlier_oracle_run_is_kept_unless_overwrite_is_passed(tmp_path, capsys):
    import pytest

    (tmp_path / "word_diagnostics").mkdir()
    (tmp_path / "word_diagnostics" / "mine.txt").write_text("mine")
    with pytest.raises(SystemExit):
        word_diagnostics.parse_args(["--work", str(tmp_path), "--oracle_steps", "10"])
    assert "pass --overwrite" in capsys.readouterr().err
    assert (tmp_path / "word_diagnostics" / "mine.txt").read_text() == "mine"
    assert word_diagnostics.parse_args(["--work", str(tmp_path), "--oracle_steps", "10", "--overwrite"]).overwrite
    assert word_diagnostics.parse_args(["--work", str(tmp_path)]).oracle_steps == 0  # no oracle run: nothing written
