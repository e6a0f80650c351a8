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
