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
PROPS_TOP = 0.6  # props live in the band below this fraction of the height, visible in every shot
MOUTH_HALF_WIDTH, MOUTH_HALF_OPEN, MOUTH_Y = 0.4, 0.32, 0.35  # fractions of a character's size, below its centre
BALL_SQUASH, LAMP_LIT, DRUM_DOWN = 0.08, 0.15, 0.08  # seconds each event stays drawn after its onset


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
    s, y = p.size, p.cy + MOUTH_Y * p.size
    return (
        int(round(p.cx - MOUTH_HALF_WIDTH * s)),
        int(round(y - MOUTH_HALF_OPEN * s)),
        int(round(p.cx + MOUTH_HALF_WIDTH * s)),
        int(round(y + MOUTH_HALF_OPEN * s)),
    )


def draw_mouth(img: np.ndarray, p: Placement, openness: float) -> None:
    s = p.size
    fill_ellipse(
        img, p.cx, p.cy + MOUTH_Y * s, MOUTH_HALF_WIDTH * s, max(1.0, openness * MOUTH_HALF_OPEN * s), MOUTH_RGB
    )


def draw_props(img: np.ndarray, t: float, kinds: list[str], motion: dict, onsets: dict[str, list[float]]) -> None:
    """Ball (left third), lamp (middle third) and drum (right third) in the floor band, in their state at time `t`.

    Each event is drawn for a few frames from its onset: the ball squashed flat on the floor, the lamp lighting a
    wide glow, the drum's mallet down on a darkened skin."""
    h, w = img.shape[:2]
    floor = 0.97 * h
    unit = h * (1 - PROPS_TOP)

    def since(kind: str, window: float) -> bool:
        return any(0 <= t - onset < window for onset in onsets.get(kind, ()))

    if "ball" in kinds:
        period, first = motion["ball"]["period"], motion["ball"]["first_impact"]
        radius = 0.24 * unit
        cx = w * (0.14 + 0.06 * np.sin(2 * np.pi * t / 7.0))
        if since("ball", BALL_SQUASH):
            fill_ellipse(img, cx, floor - 0.6 * radius, 1.4 * radius, 0.6 * radius, (230, 90, 40))
        else:
            height = 1.0 if t < first - period / 2 else abs(np.sin(np.pi * (t - first) / period))
            fill_ellipse(img, cx, floor - radius - height * 0.42 * unit, radius, radius, (230, 90, 40))
    if "lamp" in kinds:
        cy, lit = floor - 0.5 * unit, since("lamp", LAMP_LIT)
        if lit:
            fill_ellipse(img, 0.5 * w, cy, min(0.7 * unit, 0.16 * w), 0.42 * unit, (255, 236, 150))
        fill_rect(img, 0.5 * w - 0.04 * unit, cy, 0.5 * w + 0.04 * unit, floor, (60, 60, 60))
        fill_ellipse(img, 0.5 * w, cy, 0.2 * unit, 0.2 * unit, (255, 250, 200) if lit else (90, 90, 80))
    if "drum" in kinds:
        cx, top = 0.86 * w, floor - 0.35 * unit
        fill_rect(img, cx - 0.3 * unit, top, cx + 0.3 * unit, floor, (170, 40, 40))
        down = since("drum", DRUM_DOWN)
        fill_ellipse(img, cx, top, 0.3 * unit, 0.09 * unit, (150, 120, 90) if down else (235, 225, 205))
        head = top - (0.06 if down else 0.56) * unit  # the mallet's head centre
        fill_rect(img, cx + 0.02 * unit, head - 0.3 * unit, cx + 0.1 * unit, head, (90, 60, 30))
        fill_ellipse(img, cx + 0.06 * unit, head, 0.12 * unit, 0.12 * unit, (60, 40, 25))
