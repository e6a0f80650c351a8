"""Drawing CineDub-Synth frames with numpy: characters with moving mouths and blinking eyes, and sounding props.

Every shape is filled inside its own bounding box, so a frame costs a copy of the shot's static canvas plus a few
small patches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

COLORS = {
    "red": (214, 62, 58),
    "blue": (58, 104, 214),
    "green": (62, 168, 82),
    "orange": (236, 140, 40),
    "purple": (148, 78, 196),
    "yellow": (228, 200, 52),
}
SHAPES = ("round", "square", "tall", "triangle")
MOUTH_RGB = (28, 8, 8)
VOWEL_STARTS = set("aeiouAEIOUV@3")
BILABIALS = set("pbm")
PROPS_TOP = 0.78  # props live in the band below this fraction of the height, visible in every shot


def mouth_openness(phoneme: str | None) -> float:
    """Vowels open the mouth, bilabials close it, other sounds leave it ajar; silence closes it."""
    if not phoneme:
        return 0.0
    if phoneme[0] in VOWEL_STARTS:
        return 1.0
    if phoneme[0] in BILABIALS:
        return 0.0
    return 0.35


@dataclass(frozen=True)
class Placement:
    """Where one character stands in a shot (pixels) and how large it is drawn."""

    character: int
    cx: float
    cy: float
    size: float  # half-height of the body in pixels


@dataclass(frozen=True)
class Shot:
    start: float
    end: float
    kind: str  # "wide", "two-shot" or "close-up"
    placements: tuple[Placement, ...]


def _box(img: np.ndarray, x0: float, y0: float, x1: float, y1: float):
    h, w = img.shape[:2]
    xa, ya = max(0, int(np.floor(x0))), max(0, int(np.floor(y0)))
    xb, yb = min(w, int(np.ceil(x1)) + 1), min(h, int(np.ceil(y1)) + 1)
    ys, xs = np.mgrid[ya:yb, xa:xb]
    return (slice(ya, yb), slice(xa, xb)), xs + 0.5, ys + 0.5


def fill_ellipse(img, cx, cy, rx, ry, rgb) -> None:
    region, xs, ys = _box(img, cx - rx, cy - ry, cx + rx, cy + ry)
    inside = ((xs - cx) / max(rx, 1e-6)) ** 2 + ((ys - cy) / max(ry, 1e-6)) ** 2 <= 1.0
    img[region][inside] = rgb


def fill_rect(img, x0, y0, x1, y1, rgb) -> None:
    h, w = img.shape[:2]
    img[max(0, int(round(y0))) : min(h, int(round(y1))), max(0, int(round(x0))) : min(w, int(round(x1)))] = rgb


def fill_triangle(img, cx, top, half_width, bottom, rgb) -> None:
    region, xs, ys = _box(img, cx - half_width, top, cx + half_width, bottom)
    inside = (ys >= top) & (ys <= bottom) & (np.abs(xs - cx) <= half_width * (ys - top) / max(bottom - top, 1e-6))
    img[region][inside] = rgb


def background(width: int, height: int) -> np.ndarray:
    """A wall with a soft vertical gradient above a wooden floor band."""
    y = np.linspace(0, 1, height)[:, None, None]
    wall = (np.array([196, 204, 214]) * (1 - 0.25 * y)).astype(np.uint8)
    img = np.broadcast_to(wall, (height, width, 3)).copy()
    img[int(PROPS_TOP * height) :] = (150, 118, 86)
    return img


def draw_body(img: np.ndarray, shape: str, rgb: tuple, p: Placement) -> None:
    s = p.size
    if shape == "round":
        fill_ellipse(img, p.cx, p.cy, s, s, rgb)
    elif shape == "square":
        fill_rect(img, p.cx - 0.9 * s, p.cy - 0.9 * s, p.cx + 0.9 * s, p.cy + 0.9 * s, rgb)
    elif shape == "tall":
        fill_ellipse(img, p.cx, p.cy, 0.7 * s, 1.15 * s, rgb)
    else:
        fill_triangle(img, p.cx, p.cy - 1.1 * s, 1.0 * s, p.cy + 0.9 * s, rgb)
    for side in (-1, 1):  # eyes
        fill_ellipse(img, p.cx + side * 0.33 * s, p.cy - 0.3 * s, 0.16 * s, 0.16 * s, (250, 250, 250))
        fill_ellipse(img, p.cx + side * 0.33 * s, p.cy - 0.3 * s, 0.07 * s, 0.07 * s, (20, 20, 20))


def draw_eyelids(img: np.ndarray, rgb: tuple, p: Placement) -> None:
    s = p.size
    for side in (-1, 1):
        x = p.cx + side * 0.33 * s
        fill_rect(img, x - 0.18 * s, p.cy - 0.48 * s, x + 0.18 * s, p.cy - 0.12 * s, rgb)
        fill_rect(img, x - 0.18 * s, p.cy - 0.32 * s, x + 0.18 * s, p.cy - 0.27 * s, (20, 20, 20))


def mouth_box(p: Placement) -> tuple[int, int, int, int]:
    """Pixel box (x0, y0, x1, y1) that a fully open mouth fills."""
    s = p.size
    return (
        int(round(p.cx - 0.3 * s)),
        int(round(p.cy + 0.35 * s - 0.22 * s)),
        int(round(p.cx + 0.3 * s)),
        int(round(p.cy + 0.35 * s + 0.22 * s)),
    )


def draw_mouth(img: np.ndarray, p: Placement, openness: float) -> None:
    s = p.size
    fill_ellipse(img, p.cx, p.cy + 0.35 * s, 0.3 * s, max(1.0, openness * 0.22 * s), MOUTH_RGB)


def draw_props(img: np.ndarray, t: float, kinds: list[str], motion: dict, onsets: dict[str, list[float]]) -> None:
    """Ball (left), lamp (middle) and drum (right) in the floor band, in their state at time `t`."""
    h, w = img.shape[:2]
    floor = 0.97 * h
    unit = h * (1 - PROPS_TOP)
    if "ball" in kinds:
        period, first = motion["ball"]["period"], motion["ball"]["first_impact"]
        radius = 0.18 * unit
        if t < first - period / 2:
            height = 1.0
        else:
            height = abs(np.sin(np.pi * (t - first) / period))
        cx = w * (0.12 + 0.1 * np.sin(2 * np.pi * t / 7.0))
        fill_ellipse(img, cx, floor - radius - height * 0.55 * unit, radius, radius, (230, 90, 40))
    if "lamp" in kinds:
        lit = any(0 <= t - onset < 0.15 for onset in onsets.get("lamp", ()))
        fill_rect(img, 0.5 * w - 2, floor - 0.55 * unit, 0.5 * w + 2, floor, (60, 60, 60))
        fill_ellipse(
            img, 0.5 * w, floor - 0.7 * unit, 0.17 * unit, 0.17 * unit, (255, 244, 140) if lit else (90, 90, 80)
        )
    if "drum" in kinds:
        cx, top = 0.86 * w, floor - 0.45 * unit
        fill_rect(img, cx - 0.3 * unit, top, cx + 0.3 * unit, floor, (170, 40, 40))
        fill_ellipse(img, cx, top, 0.3 * unit, 0.08 * unit, (235, 225, 205))
        down = any(0 <= t - onset < 0.08 for onset in onsets.get("drum", ()))
        stick_bottom = top - (0.02 if down else 0.35) * unit
        fill_rect(img, cx + 0.05 * unit, stick_bottom - 0.4 * unit, cx + 0.1 * unit, stick_bottom, (90, 60, 30))
