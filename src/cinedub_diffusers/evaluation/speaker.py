"""Speaker encoders behind one interface: `embed(audio) -> unit vector`, for 16 kHz mono float32 audio.

- `Resemblyzer`: offline (the GE2E LSTM whose weights ship in the resemblyzer wheel), on its own preprocessing
  (volume normalisation, long silences trimmed with webrtcvad).
- `WavLM`: `transformers.WavLMForXVector` from a local folder (the paper's wavlm-base-sv), x-vector L2-normalised.

`similarity` is the cosine of two embeddings.
"""

from __future__ import annotations

import os
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Protocol

import numpy as np

from ..utils import import_optional
from .audio import SAMPLE_RATE


class SpeakerEncoder(Protocol):
    name: str

    def embed(self, audio: np.ndarray) -> np.ndarray: ...


def _unit(vector) -> np.ndarray:
    vector = np.asarray(vector, np.float64).reshape(-1)
    return vector / max(float(np.linalg.norm(vector)), 1e-12)


def similarity(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.dot(_unit(a), _unit(b)))


@contextmanager
def _one_thread():
    """Small recurrent models run fastest on one thread, and far slower with threads fighting for busy cores."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


class Resemblyzer:
    name = "resemblyzer"

    def __init__(self, device: str = "cpu"):
        with warnings.catch_warnings():  # pkg_resources (webrtcvad) and scipy.ndimage.morphology are deprecated
            warnings.simplefilter("ignore", UserWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            resemblyzer = import_optional("resemblyzer", why="the resemblyzer speaker encoder")
            VoiceEncoder, preprocess_wav = resemblyzer.VoiceEncoder, resemblyzer.preprocess_wav
        self._preprocess = preprocess_wav
        self._encoder = VoiceEncoder(device, verbose=False)

    def embed(self, audio: np.ndarray) -> np.ndarray:
        wav = self._preprocess(np.asarray(audio, np.float32), source_sr=SAMPLE_RATE)
        if len(wav) < SAMPLE_RATE // 10:  # silence only: embed what there is rather than nothing
            wav = np.asarray(audio, np.float32)
        with _one_thread():
            return _unit(self._encoder.embed_utterance(wav))


class WavLM:
    """`WavLMForXVector` (e.g. microsoft/wavlm-base-sv) and its feature extractor from a local folder."""

    def __init__(self, path: str | os.PathLike, device: str = "cpu"):
        from transformers import AutoFeatureExtractor, WavLMForXVector

        self.extractor = AutoFeatureExtractor.from_pretrained(path)
        self.model = WavLMForXVector.from_pretrained(path).to(device).eval()
        self.device = device
        self.name = f"wavlm:{Path(path).name}"

    def embed(self, audio: np.ndarray) -> np.ndarray:
        import torch

        inputs = self.extractor(
            np.asarray(audio, np.float32), sampling_rate=SAMPLE_RATE, return_tensors="pt", padding=True
        )
        with torch.no_grad():
            embedding = self.model(**{k: v.to(self.device) for k, v in inputs.items()}).embeddings
        return _unit(embedding[0].float().cpu().numpy())


def check_speaker_spec(spec: str) -> None:
    """Refuse a bad `--speaker-encoder` before anything loads: resemblyzer or wavlm:DIR."""
    kind, _, arg = spec.partition(":")
    if kind == "resemblyzer" and not arg:
        return
    if kind == "wavlm":
        if not arg or not (Path(arg) / "config.json").is_file():
            raise FileNotFoundError(
                f"--speaker-encoder {spec}: give a local WavLM-SV folder with a config.json, wavlm:PATH"
            )
        return
    raise ValueError(f"--speaker-encoder {spec}: use resemblyzer or wavlm:PATH")


def load_speaker_encoder(spec: str, device: str = "cpu") -> SpeakerEncoder:
    check_speaker_spec(spec)
    kind, _, arg = spec.partition(":")
    return WavLM(arg, device=device) if kind == "wavlm" else Resemblyzer(device)
