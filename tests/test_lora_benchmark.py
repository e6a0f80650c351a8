"""The LoRA speaker benchmark's CI mode: a LoRA on a voice synth-tiny never heard moves its dubs towards that voice."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from _helpers import REPO_ROOT
from benchmarks.training_studies import lora_speaker


@pytest.mark.slow  # 2.5 minutes on 2 cores (pytest -m slow)
def test_quick_lora_benchmark_moves_the_voice_towards_the_unheard_speaker(tmp_path):
    """`python -m benchmarks.training_studies.lora_speaker --quick` end to end on the bundled synth-tiny: two corpora,
    features, `train_lora.py` and `cinedub evaluate` before and after; it exits non-zero unless more dubs are
    identified as the voice (their embedding nearest to it among the voices) after the LoRA than before. The adapter
    also lowers the held-out loss of that voice's clips."""
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.training_studies.lora_speaker", "--quick", "--work", str(tmp_path)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    results = json.loads((tmp_path / "results.json").read_text())
    scores = results["scores"]
    assert scores["base + LoRA"]["identified"] > scores["base"]["identified"]
    assert results["verdict"]["similarity_gain"] == scores["base + LoRA"]["sim_ref"] - scores["base"]["sim_ref"]
    assert scores["base + LoRA"]["v_loss"] < scores["base"]["v_loss"]
    assert scores["ceiling"]["identified"] == 1.0  # the VAE keeps the voice: the measure can see it
    voices = {s["voice"] for r in map(json.loads, (tmp_path / "voice" / "test.jsonl").open()) for s in r["speakers"]}
    assert voices == {results["settings"]["voice"]}
    assert "| base + LoRA |" in (tmp_path / "results.md").read_text()


def test_lora_benchmark_refuses_a_voice_the_base_heard(tmp_path, capsys):
    assert lora_speaker.main(["--quick", "--work", str(tmp_path / "w"), "--voice", "en-us"]) == 1
    assert "--voice must be a voice the default corpus never casts" in capsys.readouterr().err
