"""Sound effects for CineDub-Synth, each tied to a visible event with an exact onset (16 kHz float32)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .speech import SAMPLE_RATE

EFFECTS = ("ball", "lamp", "drum")
CAPTIONS = {
    "ball": "a rubber ball bounces with dull thuds",
    "lamp": "a lamp beeps each time it flashes",
    "drum": "a drum is struck",
}


@dataclass(frozen=True)
class EffectEvent:
    """One visible event and its sound: `kind` in EFFECTS, onset in seconds."""

    kind: str
    onset: float


def _time(duration: float) -> np.ndarray:
    return np.arange(int(round(duration * SAMPLE_RATE)), dtype=np.float64) / SAMPLE_RATE


def thud(rng: np.random.Generator) -> np.ndarray:
    """A ball hitting the floor: a falling 90 -> 50 Hz tone and a short noise burst."""
    t = _time(0.09)
    tone = np.sin(2 * np.pi * (90 * t - 220 * t**2)) * np.exp(-t / 0.03)
    burst = rng.standard_normal(t.size) * np.exp(-t / 0.006) * 0.3
    return (tone + burst).astype(np.float32)


def beep(rng: np.random.Generator) -> np.ndarray:
    """A lamp's 880 Hz beep with 5 ms fades."""
    t = _time(0.12)
    envelope = np.minimum(1.0, np.minimum(t, t[-1] - t) / 0.005)
    return (0.6 * np.sin(2 * np.pi * 880 * t) * envelope).astype(np.float32)


def drum_hit(rng: np.random.Generator) -> np.ndarray:
    """A drum stroke: a decaying 150 Hz body and a snappy noise attack."""
    t = _time(0.2)
    body = np.sin(2 * np.pi * 150 * t) * np.exp(-t / 0.05)
    attack = rng.standard_normal(t.size) * np.exp(-t / 0.01) * 0.5
    return (body + attack).astype(np.float32)


SOUNDS = {"ball": thud, "lamp": beep, "drum": drum_hit}


def ambience(rng: np.random.Generator, num_samples: int, level: float = 0.01) -> np.ndarray:
    """A quiet room hum: low-passed noise plus a faint 100 Hz mains tone."""
    noise = rng.standard_normal(num_samples)
    kernel = np.ones(32) / 32
    hum = np.convolve(noise, kernel, mode="same") * 3 + 0.3 * np.sin(2 * np.pi * 100 * _time(num_samples / SAMPLE_RATE))
    return (level * hum / max(np.abs(hum).max(), 1e-9)).astype(np.float32)


def schedule_events(rng: np.random.Generator, kinds: list[str], duration: float) -> tuple[list[EffectEvent], dict]:
    """Draw the events of each prop over the clip; returns the events (by onset) and each prop's motion settings."""
    events, motion = [], {}
    for kind in kinds:
        if kind == "ball":
            period = float(rng.uniform(0.45, 0.8))
            first = float(rng.uniform(0.2, 0.2 + period))
            motion["ball"] = {"period": period, "first_impact": first}
            onsets = np.arange(first, duration - 0.1, period)
        else:
            gap = (0.6, 1.4) if kind == "lamp" else (0.4, 1.0)
            onsets, t = [], float(rng.uniform(0.2, 0.8))
            while t < duration - 0.25:
                onsets.append(t)
                t += float(rng.uniform(*gap))
        events += [EffectEvent(kind, round(float(o), 4)) for o in onsets]
    return sorted(events, key=lambda e: (e.onset, e.kind)), motion


def render_effects(rng: np.random.Generator, events: list[EffectEvent], num_samples: int) -> np.ndarray:
    """Place each event's sound at its onset sample."""
    out = np.zeros(num_samples, np.float32)
    for event in events:
        sound = SOUNDS[event.kind](rng)
        start = int(round(event.onset * SAMPLE_RATE))
        end = min(num_samples, start + len(sound))
        out[start:end] += sound[: end - start]
    return out


def caption(kinds: list[str], with_ambience: bool) -> str:
    """The sound prompt describing the effects (the released `text_prompt`)."""
    parts = [CAPTIONS[k] for k in kinds]
    text = parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]
    text = text[0].upper() + text[1:]
    return text + (", over a quiet room hum." if with_ambience else ".")
