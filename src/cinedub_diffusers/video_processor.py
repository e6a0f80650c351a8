"""Frames -> encoder inputs, as the released conditioners make them (torchvision v2 on `uint8` CPU frames).

Resizing runs on the `uint8` frames themselves: `F.interpolate` on a `uint8` CPU tensor is the antialiased bicubic
kernel that torchvision's v2 `Resize` uses, bit for bit (it rounds to 8 bits once). Run it on the CPU: CUDA has no
`uint8` bicubic kernel. The `resize_*` functions take one frame `[H, W, 3]` or a stack `[T, H, W, 3]`, so they can be
applied as frames are decoded (`media.read_frames(..., transforms=...)`), keeping memory bounded by the model inputs.

Synchformer: 25 fps frames, short side resized to 224 with the long side truncated (`int(224 * long / short)`), centre
crop 224x224 (offset `int(round((side - 224) / 2))`), mapped to [-1, 1], cut into 16-frame segments with a stride of 8.
The released model centre-crops, which drops the sides of a 16:9 frame; `crop="pad"` letterboxes to a square first
instead, keeping every speaker in view (not what the model was trained on).

CLIP: 8 fps frames squashed to 384x384 and normalised with CLIP's mean and std.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
SYNCHFORMER_MEAN = SYNCHFORMER_STD = (0.5, 0.5, 0.5)
SEGMENT_FRAMES, SEGMENT_STRIDE = 16, 8
CROPS = ("center_crop", "pad")

Frames = np.ndarray | torch.Tensor


def _as_uint8_nchw(frames: Frames) -> tuple[torch.Tensor, bool]:
    """uint8 `[T, H, W, 3]` (or one `[H, W, 3]` frame) -> a `[T, 3, H, W]` view, and whether the input was one frame."""
    frames = (
        frames if isinstance(frames, torch.Tensor) else torch.from_numpy(np.require(frames, requirements=["C", "W"]))
    )
    single = frames.ndim == 3
    frames = frames[None] if single else frames
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != torch.uint8:
        raise ValueError(f"frames must be uint8 [T, H, W, 3] RGB, got {frames.dtype} {tuple(frames.shape)}")
    return frames.permute(0, 3, 1, 2), single


def _to_frames(x: torch.Tensor, single: bool) -> np.ndarray:
    """`[T, 3, H, W]` uint8 -> numpy `[T, H, W, 3]` (or `[H, W, 3]`)."""
    out = x.permute(0, 2, 3, 1).contiguous().numpy()
    return out[0] if single else out


def resize_uint8(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Antialiased bicubic resize of uint8 `[T, 3, H, W]` CPU frames, as torchvision's v2 `Resize` on `uint8`."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x.cpu(), size=size, mode="bicubic", antialias=True)


def short_side_size(height: int, width: int, size: int) -> tuple[int, int]:
    """torchvision's `Resize(size)`: the short side becomes `size`, the long side `int(size * long / short)`."""
    if height <= width:
        return size, int(size * width / height)
    return int(size * height / width), size


def center_crop(x: torch.Tensor, size: int) -> torch.Tensor:
    """torchvision's `CenterCrop(size)` of `[..., H, W]` frames at least `size` on each side."""
    height, width = x.shape[-2:]
    top, left = int(round((height - size) / 2.0)), int(round((width - size) / 2.0))
    return x[..., top : top + size, left : left + size]


def check_crop(crop: str) -> str:
    """`crop` if it is one of `CROPS`, else a ValueError naming the choices."""
    if crop not in CROPS:
        raise ValueError(f"crop must be 'center_crop' (released) or 'pad', got {crop!r}")
    return crop


def resize_for_synchformer(frames: Frames, size: int = 224, crop: str = "center_crop") -> np.ndarray:
    """uint8 frames `[T, H, W, 3]` (or one frame) -> the Synchformer's uint8 `[T, size, size, 3]` view."""
    check_crop(crop)
    x, single = _as_uint8_nchw(frames)
    height, width = x.shape[-2:]
    if crop == "pad":
        side = max(height, width)
        top, left = (side - height) // 2, (side - width) // 2
        x = resize_uint8(F.pad(x, (left, side - width - left, top, side - height - top)), (size, size))
    else:
        x = center_crop(resize_uint8(x, short_side_size(height, width, size)), size)
    return _to_frames(x, single)


def resize_for_clip(frames: Frames, size: int = 384) -> np.ndarray:
    """uint8 frames `[T, H, W, 3]` (or one frame) -> CLIP's uint8 `[T, size, size, 3]` (squashed, no crop)."""
    x, single = _as_uint8_nchw(frames)
    return _to_frames(resize_uint8(x, (size, size)), single)


def _normalize(x: torch.Tensor, mean: tuple[float, ...], std: tuple[float, ...]) -> torch.Tensor:
    """uint8 `[T, 3, H, W]` -> float: `ToDtype(float32, scale=True)` then `Normalize(mean, std)`."""
    x = x.float() / 255.0
    return (x - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1)


def synchformer_pixel_values(frames: Frames, size: int = 224, crop: str = "center_crop") -> torch.Tensor:
    """25 fps uint8 frames `[T, H, W, 3]` -> segments `[S, 16, 3, size, size]` in [-1, 1], S = (T - 16) // 8 + 1.

    Frames already `size` x `size` (e.g. resized while decoding) are taken as they are.
    """
    x, _ = _as_uint8_nchw(resize_for_synchformer(frames, size, crop))
    if x.shape[0] < SEGMENT_FRAMES:
        raise ValueError(
            f"video: {x.shape[0]} frames at 25 fps is shorter than one Synchformer segment "
            f"({SEGMENT_FRAMES} frames = 0.64 s); use a longer clip"
        )
    x = _normalize(x, SYNCHFORMER_MEAN, SYNCHFORMER_STD)
    starts = range(0, x.shape[0] - SEGMENT_FRAMES + 1, SEGMENT_STRIDE)
    return torch.stack([x[s : s + SEGMENT_FRAMES] for s in starts])


def clip_pixel_values(frames: Frames, size: int = 384) -> torch.Tensor:
    """8 fps uint8 frames `[T, H, W, 3]` -> `[T, 3, size, size]` normalised for CLIP."""
    x, _ = _as_uint8_nchw(resize_for_clip(frames, size))
    return _normalize(x, CLIP_MEAN, CLIP_STD)
