"""Synchformer and CLIP inputs from frames: shapes, ranges, crop vs pad, segments, and the too-short error."""

import numpy as np
import pytest
import torch

from cinedub_diffusers.video_processor import CLIP_MEAN, clip_pixel_values, synchformer_pixel_values


def _frames(n, h=72, w=128):
    frames = np.zeros((n, h, w, 3), np.uint8)
    frames[:, :, : w // 8] = 255  # a white band at the far left edge
    return frames


def test_synchformer_segments_and_range():
    x = synchformer_pixel_values(_frames(250), size=32)
    assert x.shape == ((250 - 16) // 8 + 1, 16, 3, 32, 32) == (30, 16, 3, 32, 32)  # 10 s -> 30 segments
    assert x.min() >= -1 and x.max() <= 1


def test_center_crop_drops_the_sides_and_pad_keeps_them():
    cropped = synchformer_pixel_values(_frames(16), size=32)
    padded = synchformer_pixel_values(_frames(16), size=32, crop="pad")
    assert cropped.max() == -1  # the left band is outside the centre crop of a 16:9 frame
    assert padded.max() > 0.9 and padded[0, 0, :, 0, 0].tolist() == [-1, -1, -1]  # letterbox bars are black


def test_clip_inputs_are_squashed_and_normalised():
    x = clip_pixel_values(_frames(8), size=48)
    assert x.shape == (8, 3, 48, 48)
    torch.testing.assert_close(
        x[0, :, 24, 40], -torch.tensor(CLIP_MEAN) / torch.tensor([0.26862954, 0.26130258, 0.27577711])
    )


def test_too_short_for_one_segment():
    with pytest.raises(ValueError, match="shorter than one Synchformer segment"):
        synchformer_pixel_values(_frames(15))
    with pytest.raises(ValueError, match="crop must be"):
        synchformer_pixel_values(_frames(16), crop="zoom")
