"""Frames -> encoder inputs, with torch ops and batched.

Synchformer: 25 fps frames, short side resized to 224 (bicubic), centre crop 224x224, mapped to [-1, 1], cut into
16-frame segments with a stride of 8. The released model centre-crops, which drops the sides of a 16:9 frame;
`crop="pad"` letterboxes to a square first instead, keeping every speaker in view (not what the model was trained on).

CLIP: 8 fps frames squashed to 384x384 (bicubic) and normalised with CLIP's mean and std.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
SEGMENT_FRAMES, SEGMENT_STRIDE = 16, 8


def _to_float(frames: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8 `[T, H, W, 3]` -> float `[T, 3, H, W]` in 0..255."""
    frames = torch.as_tensor(np.asarray(frames)) if not isinstance(frames, torch.Tensor) else frames
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be uint8 [T, H, W, 3], got {tuple(frames.shape)}")
    return frames.permute(0, 3, 1, 2).float()


def _resize(x: torch.Tensor, size: tuple[int, int], chunk: int = 64) -> torch.Tensor:
    """Bicubic, antialiased, rounded back to 8-bit levels as a uint8 pipeline would."""
    out = [
        F.interpolate(part, size=size, mode="bicubic", antialias=True, align_corners=False).clamp(0, 255).round()
        for part in x.split(chunk)
    ]
    return torch.cat(out)


def synchformer_pixel_values(
    frames: np.ndarray | torch.Tensor, size: int = 224, crop: str = "center_crop"
) -> torch.Tensor:
    """25 fps uint8 frames `[T, H, W, 3]` -> segments `[S, 16, 3, size, size]` in [-1, 1], S = (T - 16) // 8 + 1."""
    if crop not in ("center_crop", "pad"):
        raise ValueError(f"crop must be 'center_crop' (released) or 'pad', got {crop!r}")
    x = _to_float(frames)
    if x.shape[0] < SEGMENT_FRAMES:
        raise ValueError(
            f"video: {x.shape[0]} frames at 25 fps is shorter than one Synchformer segment "
            f"({SEGMENT_FRAMES} frames = 0.64 s); use a longer clip"
        )
    height, width = x.shape[-2:]
    if crop == "pad":
        side = max(height, width)
        top, left = (side - height) // 2, (side - width) // 2
        x = F.pad(x, (left, side - width - left, top, side - height - top))
        x = _resize(x, (size, size))
    else:
        scale = size / min(height, width)
        x = _resize(x, (max(size, round(height * scale)), max(size, round(width * scale))))
        top, left = (x.shape[-2] - size) // 2, (x.shape[-1] - size) // 2
        x = x[..., top : top + size, left : left + size]
    x = x / 127.5 - 1.0
    starts = range(0, x.shape[0] - SEGMENT_FRAMES + 1, SEGMENT_STRIDE)
    return torch.stack([x[s : s + SEGMENT_FRAMES] for s in starts])


def clip_pixel_values(frames: np.ndarray | torch.Tensor, size: int = 384) -> torch.Tensor:
    """8 fps uint8 frames `[T, H, W, 3]` -> `[T, 3, size, size]` normalised for CLIP."""
    x = _resize(_to_float(frames), (size, size)) / 255.0
    mean = torch.tensor(CLIP_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(CLIP_STD).view(1, 3, 1, 1)
    return (x - mean) / std
