"""A folder of visual features keyed by a video's content, so re-dubbing the same video skips the encoders.

One safetensors file per (video bytes, crop, encoders) holds the CLIP (`clip`, `[Tc, Dc]`) and Synchformer (`sync`,
`[Ts, Ds]`) features `CineDubPipeline.encode_video` computes. The key is the SHA-256 of the file's bytes (its name
and time do not matter), the Synchformer crop and a fingerprint of each encoder (class, config, dtype and a sample
of every weight), so another model, dtype or crop never reads features it did not make. Files are written under a
unique temporary name and renamed into place: a reader sees a whole file or none, concurrent writers of one key
leave one of their (equal) files.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

FORMAT = "cinedub-features-v1"


def file_digest(path: str | os.PathLike, chunk_bytes: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()


def encoder_fingerprint(encoder: torch.nn.Module) -> str:
    """A digest of an encoder's class, config, dtype and the first and last values of each weight (cheap: no full
    pass over the weights, yet two checkpoints of one architecture differ)."""
    digest = hashlib.sha256(type(encoder).__name__.encode())
    config = getattr(encoder, "config", None)
    if config is not None:
        items = config.to_dict() if hasattr(config, "to_dict") else dict(config)
        digest.update(json.dumps(items, sort_keys=True, default=str).encode())
    for name, tensor in encoder.state_dict().items():
        flat = tensor.detach().flatten()
        sample = torch.cat([flat[:8], flat[-8:]]).float().cpu() if flat.numel() else flat.float().cpu()
        digest.update(f"{name}:{tuple(tensor.shape)}:{tensor.dtype}".encode())
        digest.update(sample.numpy().tobytes())
    return digest.hexdigest()


class FeatureCache:
    """CLIP and Synchformer features of videos, one file per video content, crop and pair of encoders."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self.hits = 0
        self.misses = 0

    def key(self, video: str | os.PathLike, crop: str, encoders: str) -> str:
        """The cache key of `video` for the crop and the encoders' joint fingerprint `encoders`."""
        return hashlib.sha256(f"{FORMAT}|{file_digest(video)}|{crop}|{encoders}".encode()).hexdigest()

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.safetensors"

    def load(self, key: str) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The `(clip, sync)` features stored under `key`, or None (counted as a hit or a miss)."""
        path = self.path(key)
        if not path.is_file():
            self.misses += 1
            return None
        tensors = load_file(str(path))
        self.hits += 1
        return tensors["clip"], tensors["sync"]

    def save(self, key: str, clip: torch.Tensor, sync: torch.Tensor, source: str | os.PathLike) -> Path:
        """Store `(clip, sync)` under `key`, atomically; `source` (the video's path) is kept as metadata."""
        self.folder.mkdir(parents=True, exist_ok=True)
        handle, tmp = tempfile.mkstemp(prefix=f".{key[:16]}-", suffix=".tmp", dir=self.folder)
        os.close(handle)
        try:
            tensors = {
                "clip": clip.detach().float().cpu().contiguous(),
                "sync": sync.detach().float().cpu().contiguous(),
            }
            save_file(tensors, tmp, metadata={"format": FORMAT, "source": str(source)})
            os.replace(tmp, self.path(key))
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return self.path(key)
