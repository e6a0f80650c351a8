"""Audio distribution metrics: the formulas, on class probabilities and embeddings from an audio classifier loaded
from a local folder (`AudioClassifier`: any `transformers` audio-classification checkpoint, e.g. an AudioSet AST).
The paper's own backbones (PANNs for IS and KL, VGGish and PaSST for FD) are not transformers checkpoints; figures
from another classifier are comparable only with each other.

- KL: mean over clips of KL(p_truth || p_generated) = sum_c p_truth[c] log(p_truth[c] / p_generated[c]), with the
  classifier's softmax over classes (the "softmax" KL of the AudioLDM evaluation).
- FD: Frechet distance between Gaussians fitted to the truth and generated embedding sets,
  ||mu_t - mu_g||^2 + Tr(S_t + S_g - 2 (S_t S_g)^(1/2)); needs at least two clips.
- IS: exp(mean over generated clips of KL(p(y|x) || p(y))), p(y) the mean of the generated p(y|x).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..utils import import_optional
from .audio import SAMPLE_RATE, resample_for_metrics

EPS = 1e-10


def kl_divergence(p_truth: np.ndarray, p_generated: np.ndarray) -> np.ndarray:
    """Per-row KL(p_truth || p_generated) of probability rows [N, classes]."""
    p, q = np.clip(p_truth, EPS, 1.0), np.clip(p_generated, EPS, 1.0)
    return (p * (np.log(p) - np.log(q))).sum(axis=-1)


def frechet_distance(truth: np.ndarray, generated: np.ndarray) -> float:
    linalg = import_optional("scipy.linalg", why="FD")

    if len(truth) < 2 or len(generated) < 2:
        raise ValueError("FD needs at least two clips on each side")
    mu_t, mu_g = truth.mean(0), generated.mean(0)
    cov_t, cov_g = np.cov(truth, rowvar=False), np.cov(generated, rowvar=False)
    root, _ = linalg.sqrtm(cov_t @ cov_g, disp=False)
    if not np.isfinite(root).all():  # singular product: regularise as the usual implementations do
        offset = np.eye(len(cov_t)) * 1e-6
        root = linalg.sqrtm((cov_t + offset) @ (cov_g + offset))
    return float(((mu_t - mu_g) ** 2).sum() + np.trace(cov_t + cov_g - 2 * np.real(root)))


def inception_score(p_generated: np.ndarray) -> float:
    marginal = p_generated.mean(axis=0, keepdims=True)
    return float(np.exp(kl_divergence(p_generated, np.broadcast_to(marginal, p_generated.shape)).mean()))


class AudioClassifier:
    """`AutoModelForAudioClassification` + its feature extractor from a local folder: (softmax probabilities,
    mean-pooled last hidden state) per 16 kHz clip, resampled to the extractor's rate."""

    def __init__(self, path: str | os.PathLike, device: str = "cpu"):
        from transformers import AutoFeatureExtractor, AutoModelForAudioClassification

        if not (Path(path) / "config.json").is_file():
            raise FileNotFoundError(
                f"--audio-model {path}: give a local audio-classification folder with a config.json"
            )
        self.extractor = AutoFeatureExtractor.from_pretrained(path)
        self.model = AutoModelForAudioClassification.from_pretrained(path).to(device).eval()
        self.device, self.name = device, f"audio-classifier:{Path(path).name}"
        self.sample_rate = int(getattr(self.extractor, "sampling_rate", 16000))

    def __call__(self, audio: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import torch

        audio = np.asarray(audio, np.float32)
        if self.sample_rate != SAMPLE_RATE:
            audio = resample_for_metrics(audio, SAMPLE_RATE, self.sample_rate)
        inputs = self.extractor(audio, sampling_rate=self.sample_rate, return_tensors="pt")
        with torch.no_grad():
            out = self.model(**{k: v.to(self.device) for k, v in inputs.items()}, output_hidden_states=True)
        probs = torch.softmax(out.logits[0].float(), dim=-1).cpu().numpy()
        embedding = out.hidden_states[-1][0].float().mean(dim=0).cpu().numpy()
        return probs, embedding
