"""Synchformer and CLIP inputs from frames: exact to the released torchvision preprocessing; shapes, crop vs pad,
segments, and the too-short error."""

import json

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file

from _helpers import RELEASED_PREPROCESSING
from cinedub_diffusers.video_processor import (
    CLIP_MEAN,
    clip_pixel_values,
    resize_for_clip,
    resize_for_synchformer,
    short_side_size,
    synchformer_pixel_values,
)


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


FRAME_NAMES = ("f176x144", "f322x242", "f640x480", "f1280x720", "f720x1280")


@pytest.fixture(scope="module")
def released_preprocessing() -> dict[str, torch.Tensor]:
    return load_file(str(RELEASED_PREPROCESSING / "released_preprocessing.safetensors"))


def _fixture_frame(name: str) -> np.ndarray:
    return np.asarray(Image.open(RELEASED_PREPROCESSING / f"{name}.png").convert("RGB"))


@pytest.mark.parametrize("name", FRAME_NAMES)
def test_resized_frames_equal_torchvision_uint8_bit_for_bit(released_preprocessing, name):
    frame = _fixture_frame(name)
    clip = resize_for_clip(frame)  # [384, 384, 3]
    sync = resize_for_synchformer(frame)  # [224, 224, 3]
    assert torch.equal(torch.from_numpy(clip).permute(2, 0, 1), released_preprocessing[f"{name}.clip_resized_uint8"])
    assert torch.equal(
        torch.from_numpy(sync).permute(2, 0, 1), released_preprocessing[f"{name}.sync_resized_cropped_uint8"]
    )
    # a stack resizes as its frames do one by one
    assert np.array_equal(resize_for_synchformer(np.stack([frame, frame]))[1], sync)


@pytest.mark.parametrize("name", FRAME_NAMES)
def test_short_side_resize_truncates_the_long_side_as_torchvision(name):
    meta = json.loads((RELEASED_PREPROCESSING / "meta.json").read_text())["frames"][name]
    assert list(short_side_size(meta["height"], meta["width"], 224)) == meta["sync_resized_size_before_crop"]


def test_model_inputs_equal_the_released_float_inputs(released_preprocessing):
    frame = _fixture_frame("f322x242")
    clip = clip_pixel_values(frame[None])[0]
    sync = synchformer_pixel_values(np.repeat(frame[None], 16, axis=0))[0, 0]
    torch.testing.assert_close(clip, released_preprocessing["f322x242.clip_pixel_values"], rtol=0, atol=1e-6)
    torch.testing.assert_close(sync, released_preprocessing["f322x242.sync_pixel_values"], rtol=0, atol=1e-6)


def test_frames_resized_while_decoding_give_the_same_inputs():
    frames = (np.arange(20 * 60 * 80 * 3) % 251).astype(np.uint8).reshape(20, 60, 80, 3)
    pre_resized = np.stack([resize_for_synchformer(f, size=32) for f in frames])
    assert torch.equal(synchformer_pixel_values(pre_resized, size=32), synchformer_pixel_values(frames, size=32))
    pre_clip = np.stack([resize_for_clip(f, size=48) for f in frames])
    assert torch.equal(clip_pixel_values(pre_clip, size=48), clip_pixel_values(frames, size=48))
