"""Helpers for smoke tests and demos: small generated media (and, later, a tiny random pipeline)."""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import av
import numpy as np


def make_test_video(
    path: str | os.PathLike,
    seconds: float = 2.0,
    fps: float = 25,
    size: tuple[int, int] = (160, 96),
    audio: bool = True,
    variable_frame_rate: bool = False,
    pix_fmt: str = "yuv420p",
    seed: int = 0,
) -> Path:
    """Write an H.264 (+ AAC tone) mp4 whose frame k shows a bar at a position set by k, so frames can be told apart.

    With `variable_frame_rate`, frame intervals alternate between 0.5x and 1.5x the nominal period.
    """
    path = Path(path)
    width, height = size
    rng = np.random.default_rng(seed)
    background = rng.integers(0, 80, size=(height, width, 3), dtype=np.uint8)
    time_base = 1 / (2 * Fraction(fps).limit_denominator(1000))  # exact for both the CFR and the VFR steps
    with av.open(str(path), "w", format="mp4") as container:
        video = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
        video.width, video.height, video.pix_fmt = width, height, pix_fmt
        video.time_base = video.codec_context.time_base = time_base  # timestamps kept as given (VFR too)
        video.codec_context.thread_count = 1
        sound = None
        if audio:
            sound = container.add_stream("aac", rate=16000, layout="mono")
        t, k = 0.0, 0
        while t < seconds - 1e-9:
            image = background.copy()
            image[:, (k * 7) % width] = 255  # a moving bright column identifies the frame
            frame = av.VideoFrame.from_ndarray(image, format="rgb24").reformat(format=pix_fmt)
            frame.pts, frame.time_base = int(round(t / time_base)), time_base
            container.mux(video.encode(frame))
            step = (0.5 if k % 2 == 0 else 1.5) / fps if variable_frame_rate else 1 / fps
            t, k = t + step, k + 1
        container.mux(video.encode(None))
        if sound is not None:
            tone = (0.2 * np.sin(2 * np.pi * 440 * np.arange(int(seconds * 16000)) / 16000)).astype(np.float32)
            for start in range(0, len(tone), 1024):
                chunk = av.AudioFrame.from_ndarray(tone[None, start : start + 1024], format="fltp", layout="mono")
                chunk.sample_rate, chunk.pts = 16000, start
                container.mux(sound.encode(chunk))
            container.mux(sound.encode(None))
    return path


def bright_column(image: np.ndarray) -> int:
    """The x of the bar `make_test_video` draws: which frame this is (k * 7 mod width)."""
    return int(np.argmax(image.astype(int).sum(axis=(0, 2))))
