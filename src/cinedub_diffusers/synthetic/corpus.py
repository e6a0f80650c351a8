"""CineDub-Synth clips: talking characters and sounding props with exact ground truth, and the corpus manifest.

Every clip is a pure function of (seed, clip index, options): the same seed gives the same bytes wherever the corpus
is written, with any number of worker processes.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import soundfile as sf

from .._files import check_output_folder, staged_folder, write_atomic
from ..media import encode_audio
from . import effects as fx
from .render import (
    COLORS,
    PROPS_TOP,
    SHAPES,
    Placement,
    Shot,
    background,
    draw_body,
    draw_eyelids,
    draw_mouth,
    draw_props,
    mouth_box,
    mouth_openness,
)
from .speech import (
    ALL_VOICES,
    DEFAULT_PITCH,
    DEFAULT_RATE_WPM,
    MORE_VOICES,
    SAMPLE_RATE,
    VOICES,
    Espeak,
    draw_sentence,
)

TASKS = ("v2s", "v2a", "v2sa")
POSITIONS = {
    1: ("in the middle",),
    2: ("on the left", "on the right"),
    3: ("on the left", "in the middle", "on the right"),
}
REFERENCE_SECONDS = 3.0
# The corpus's version, in every manifest row: 1 drew the props in a thin floor band (PROPS_TOP 0.78) too small for
# the towers to see; 2 draws larger props and mouths, with each event visible at the Synchformer's 96 px (the same
# seed's sounds, words and onsets as 1); 3 casts ten voices (`CASTS`), gives each character its own pitch and rate
# (its reference voice speaks at them, its lines near them) and describes a voice by gender and speaking rate only,
# so that only the reference voice tells which voice speaks (in 2 a description named one of five voices, each at
# one pitch: the reference added nothing). Version 2 stays available (`SynthOptions(version=2)`): the bundled
# synth-tiny was trained on it. Version 1 is not.
CORPUS_VERSION = 3
CASTS = {2: tuple(VOICES), 3: (*VOICES, *MORE_VOICES)}
SYNTH_TINY_CORPUS_VERSION = 2  # the version the bundled synth-tiny was trained on (its card): its prompts' wording
RATE_WPM, PITCH = (140, 196), (30, 72)  # drawn (half-open) per line in version 2, per character in version 3
TURN_JITTER_WPM, TURN_JITTER_PITCH = 8, 3  # version 3: a line's rate and pitch within this of its speaker's
_ESPEAK: Espeak | None = None


def _espeak() -> Espeak:
    global _ESPEAK
    if _ESPEAK is None:
        _ESPEAK = Espeak()
    return _ESPEAK


@dataclass(frozen=True)
class SynthOptions:
    """What a corpus contains (ranges are inclusive; one value is drawn per clip)."""

    speakers: tuple[int, int] = (1, 3)
    duration: tuple[float, float] = (2.0, 10.0)
    sfx: bool = True
    cuts: bool = True
    ambience: bool = True
    fps: int = 25
    size: tuple[int, int] = (384, 216)
    test_fraction: float = 0.2
    speech_to_effects_db: tuple[float, float] = (0.0, 12.0)
    tasks: tuple[str, ...] = field(default=TASKS)
    voices: tuple[str, ...] | None = None  # the cast to draw from (speech.ALL_VOICES); None: the version's `CASTS`
    version: int = CORPUS_VERSION  # the corpus version to draw (`CORPUS_VERSION`'s comment): 2 or 3

    def __post_init__(self):
        if self.version not in CASTS:
            raise ValueError(
                f"--version must be one of {', '.join(map(str, CASTS))}, got {self.version} (version 1 is not drawn "
                "any more)"
            )
        if self.voices is None:
            object.__setattr__(self, "voices", CASTS[self.version])
        lo, hi = self.speakers
        if not 1 <= lo <= hi <= 3:
            raise ValueError(f"--speakers must be within 1-3, got {lo}-{hi}")
        if not 0 < self.duration[0] <= self.duration[1]:
            raise ValueError(f"--duration must be a positive range, got {self.duration[0]}-{self.duration[1]}")
        if self.size[0] % 2 or self.size[1] % 2 or min(self.size) < 64:
            raise ValueError(f"--size must be even and at least 64x64 (H.264 4:2:0), got {self.size[0]}x{self.size[1]}")
        if not 1 <= self.fps <= 60:
            raise ValueError(f"--fps must be within 1-60, got {self.fps}")
        unknown = set(self.tasks) - set(TASKS)
        if unknown or not self.tasks:
            raise ValueError(f"--tasks must be among {', '.join(TASKS)}, got {', '.join(self.tasks)}")
        unknown = [v for v in self.voices if v not in ALL_VOICES]
        if unknown or len(set(self.voices)) != len(self.voices):
            raise ValueError(f"--voices must be distinct, among {', '.join(ALL_VOICES)}, got {', '.join(self.voices)}")
        if hi > len(self.voices):
            raise ValueError(
                f"--speakers up to {hi} needs at least {hi} --voices, got {len(self.voices)}: name more voices or ask "
                f"for fewer --speakers"
            )
        if not self.sfx and set(self.tasks) != {"v2s"}:
            object.__setattr__(self, "tasks", ("v2s",))


@dataclass
class Character:
    index: int
    color: str
    shape: str
    voice: str
    position: str
    rate: int = DEFAULT_RATE_WPM  # words a minute of its reference voice (version 3: its own; 2: espeak-ng's)
    pitch: int = DEFAULT_PITCH  # the same for pitch (0-100)

    @property
    def speaker_id(self) -> str:
        return f"spk{self.index}"

    @property
    def appearance(self) -> str:
        return f"the {self.color} {self.shape} character {self.position}"


def voice_description(voice: str, version: int = CORPUS_VERSION) -> str:
    """What a transcript says of a voice: version 2 names it ("a woman with a bright voice"), version 3 its gender."""
    return ALL_VOICES[voice].description if version == 2 else f"a {ALL_VOICES[voice].gender}"


def _describe(character: Character, rate: int, pitch: int, version: int = CORPUS_VERSION) -> str:
    """The segment description: who (appearance and voice) and how (rate; version 2 also pitch)."""
    manner = "speaks quickly" if rate > 182 else "speaks slowly" if rate < 152 else "says"
    if version == 2:
        manner += " in a high voice" if pitch > 60 else " in a low voice" if pitch < 38 else ""
    who = character.appearance[0].upper() + character.appearance[1:]
    return f"{who}, {voice_description(character.voice, version)}, {manner}:"


def _schedule_speech(
    rng, characters: list[Character], duration: float, split: str, short: bool = False, version: int = CORPUS_VERSION
) -> list[dict] | None:
    """Turns in chronological order, every character speaking at least once; None when they do not fit."""
    espeak, turns, used = _espeak(), [], set()
    order = list(rng.permutation(len(characters)))
    t = float(rng.uniform(0.15, 0.5))
    while True:
        if len(turns) < len(characters):
            who = int(order[len(turns)])
        else:
            choices = [c for c in range(len(characters)) if len(characters) == 1 or c != turns[-1]["character"]]
            who = int(rng.choice(choices))
        if version == 2:
            rate, pitch = int(rng.integers(*RATE_WPM)), int(rng.integers(*PITCH))
        else:
            rate = characters[who].rate + int(rng.integers(-TURN_JITTER_WPM, TURN_JITTER_WPM + 1))
            pitch = characters[who].pitch + int(rng.integers(-TURN_JITTER_PITCH, TURN_JITTER_PITCH + 1))
        text = draw_sentence(rng, split, exclude=used, short=short and len(turns) < len(characters))
        utterance = espeak.synthesize(text, characters[who].voice, rate=rate, pitch=pitch)
        if t + utterance.duration > duration - 0.1:
            return turns if len(turns) >= len(characters) else None
        used.add(text)
        turns.append({"character": who, "utterance": utterance, "start": t, "rate": rate, "pitch": pitch})
        t += utterance.duration + float(rng.uniform(0.15, 0.6))


def _placements(kind: str, chars: list[int], width: int, height: int) -> tuple[Placement, ...]:
    """Characters centred in the part of the frame above the props band, larger the closer the shot."""
    cy = 0.5 * PROPS_TOP * height
    if kind == "wide":
        size = 0.2 * height
        return tuple(Placement(c, width * (i + 1) / (len(chars) + 1), cy, size) for i, c in enumerate(chars))
    if kind == "two-shot":
        return tuple(Placement(c, width * (i + 1) / 3, cy, 0.24 * height) for i, c in enumerate(chars))
    return (Placement(chars[0], width / 2, cy, 0.26 * height),)


def _shots(rng, turns: list[dict], num_characters: int, duration: float, cuts: bool, size) -> list[Shot]:
    """A wide opening shot; with cuts, later turns may cut to a close-up (often of someone who is not speaking:
    the off-screen case), a two-shot, or back to the wide shot. Shots last at least one second."""
    width, height = size
    everyone = list(range(num_characters))
    plan = [(0.0, "wide", everyone)]
    if cuts and num_characters:
        for turn in turns[1:]:
            start = turn["start"]
            if start - plan[-1][0] < 1.0 or duration - start < 1.0 or rng.random() < 0.4:
                continue
            speaker, others = turn["character"], [c for c in everyone if c != turn["character"]]
            options = [("close-up", [speaker]), ("wide", everyone)]
            if others:
                options.append(("close-up", [int(rng.choice(others))]))
            if num_characters == 3:
                options.append(("two-shot", sorted([speaker, int(rng.choice(others))])))
            kind, chars = options[int(rng.integers(len(options)))]
            if (kind, chars) != plan[-1][1:]:
                plan.append((start, kind, chars))
    ends = [p[0] for p in plan[1:]] + [duration]
    return [
        Shot(start, end, kind, _placements(kind, chars, width, height)) for (start, kind, chars), end in zip(plan, ends)
    ]


def _mix(rng, speech: np.ndarray, sfx: np.ndarray, db_range: tuple[float, float]) -> tuple[np.ndarray, ...]:
    """Scale the effects to a speech-to-effects energy ratio, then scale all three so the mix peaks at 0.9."""
    ratio_db = None
    if np.any(speech) and np.any(sfx):
        ratio_db = float(rng.uniform(*db_range))
        sfx = sfx * np.sqrt(np.sum(speech**2) / (np.sum(sfx**2) * 10 ** (ratio_db / 10)))
    mix = speech + sfx
    peak = float(np.abs(mix).max())
    gain = 0.9 / peak if peak > 0 else 1.0
    return (
        (speech * gain).astype(np.float32),
        (sfx * gain).astype(np.float32),
        (mix * gain).astype(np.float32),
        ratio_db,
    )


def _reference(rng, character: Character, split: str, exclude: set[str]) -> tuple[np.ndarray, list[str]]:
    """3 s of the same voice at the character's rate and pitch saying other sentences (joined by 0.2 s pauses),
    peak-normalised."""
    pieces, texts = [], []
    while sum(len(p) for p in pieces) < REFERENCE_SECONDS * SAMPLE_RATE:
        text = draw_sentence(rng, split, exclude=exclude | set(texts))
        texts.append(text)
        spoken = _espeak().synthesize(text, character.voice, rate=character.rate, pitch=character.pitch)
        pieces += [spoken.audio, np.zeros(int(0.2 * SAMPLE_RATE), np.float32)]
    audio = np.concatenate(pieces)[: int(REFERENCE_SECONDS * SAMPLE_RATE)]
    return (0.9 * audio / max(float(np.abs(audio).max()), 1e-9)).astype(np.float32), texts


def _write_wav(path: Path, audio: np.ndarray) -> None:
    write_atomic(path, lambda tmp: sf.write(tmp, audio, SAMPLE_RATE, subtype="PCM_16", format="WAV"))


def _write_mp4(path: Path, frames, num_frames: int, fps: int, size, audio: np.ndarray) -> None:
    """H.264 video (single-threaded x264, deterministic) and AAC audio at 16 kHz mono."""

    def write(tmp: Path) -> None:
        with av.open(str(tmp), "w", format="mp4") as container:
            video = container.add_stream("libx264", rate=fps, options={"preset": "veryfast", "crf": "20"})
            video.width, video.height, video.pix_fmt = size[0], size[1], "yuv420p"
            video.codec_context.thread_count = 1
            sound = container.add_stream("aac", rate=SAMPLE_RATE, layout="mono")
            sound.bit_rate = 96000
            for i, rgb in enumerate(frames):
                frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format="yuv420p")
                frame.pts, frame.time_base = i, Fraction(1, fps)
                container.mux(video.encode(frame))
            container.mux(video.encode(None))
            encode_audio(container, sound, audio, SAMPLE_RATE)

    write_atomic(path, write)


def _frames(shots, characters, turns, props, blink_times, num_frames, fps, size):
    """Yield the clip's RGB frames."""
    width, height = size
    canvases = []
    for shot in shots:
        canvas = background(width, height)
        for p in shot.placements:
            draw_body(canvas, characters[p.character].shape, COLORS[characters[p.character].color], p)
        canvases.append(canvas)
    phoneme_tracks = {}
    for c in range(len(characters)):
        track = [
            (turn["start"] + ph.start, turn["start"] + ph.end, ph.label)
            for turn in turns
            if turn["character"] == c
            for ph in turn["utterance"].phonemes
        ]
        phoneme_tracks[c] = (np.array([s for s, _, _ in track]), track)
    shot_starts = np.array([s.start for s in shots])
    for i in range(num_frames):
        t = i / fps
        index = int(np.searchsorted(shot_starts, t, side="right") - 1)
        frame = canvases[index].copy()
        for p in shots[index].placements:
            starts, track = phoneme_tracks[p.character]
            j = int(np.searchsorted(starts, t, side="right") - 1) if len(starts) else -1
            phoneme = track[j][2] if j >= 0 and t < track[j][1] else None
            draw_mouth(frame, p, mouth_openness(phoneme))
            if any(0 <= t - b < 0.12 for b in blink_times[p.character]):
                draw_eyelids(frame, COLORS[characters[p.character].color], p)
        draw_props(frame, t, *props)
        yield frame


def generate_clip(index: int, seed: int, options: SynthOptions, out_dir: Path) -> dict:
    """Write one clip's files under `out_dir/<id>/` and return its manifest row (paths relative to `out_dir`)."""
    rng = np.random.default_rng([seed, index])
    clip_id = f"synth_{index:05d}"
    split = "test" if rng.random() < options.test_fraction else "train"
    task = str(rng.choice(options.tasks))
    num_frames = int(round(rng.uniform(*options.duration) * options.fps))
    duration = num_frames / options.fps
    num_samples = int(round(duration * SAMPLE_RATE))
    width, height = options.size

    characters, turns = [], []
    if task in ("v2s", "v2sa"):
        lo, hi = options.speakers
        wanted = int(rng.integers(lo, hi + 1))
        for k in range(wanted, lo - 1, -1):  # fewer speakers when the drawn duration cannot hold them all
            for attempt in range(6):
                colors = rng.choice(list(COLORS), k, replace=False)
                shapes = rng.choice(SHAPES, k, replace=False)
                voices = rng.choice(list(options.voices), k, replace=False)
                characters = [
                    Character(i, str(colors[i]), str(shapes[i]), str(voices[i]), POSITIONS[k][i]) for i in range(k)
                ]
                if options.version != 2:
                    for c in characters:
                        c.rate, c.pitch = int(rng.integers(*RATE_WPM)), int(rng.integers(*PITCH))
                turns = _schedule_speech(rng, characters, duration, split, short=attempt >= 2, version=options.version)
                if turns is not None:
                    break
            if turns is not None:
                break
        if turns is None:
            raise ValueError(
                f"--duration: a {duration:.2f} s clip is too short for {lo} speaker(s), each of whom needs at least "
                "one line of about a second; ask for a longer --duration or fewer --speakers"
            )

    speech = np.zeros(num_samples, np.float32)
    for turn in turns:
        start = int(round(turn["start"] * SAMPLE_RATE))
        audio = turn["utterance"].audio[: num_samples - start]
        speech[start : start + len(audio)] += audio

    kinds, events, motion, with_ambience = [], [], {}, False
    sfx = np.zeros(num_samples, np.float32)
    if task in ("v2a", "v2sa"):
        kinds = sorted(rng.choice(fx.EFFECTS, int(rng.integers(1, len(fx.EFFECTS) + 1)), replace=False).tolist())
        events, motion = fx.schedule_events(rng, kinds, duration)
        sfx = fx.render_effects(rng, events, num_samples)
        with_ambience = options.ambience
        if with_ambience:
            sfx = sfx + fx.ambience(rng, num_samples)
    speech, sfx, mix, ratio_db = _mix(rng, speech, sfx, options.speech_to_effects_db)

    shots = _shots(rng, turns, len(characters), duration, options.cuts, options.size)
    blink_times = {
        c.index: np.arange(float(rng.uniform(0.3, 2.0)), duration, float(rng.uniform(2.0, 4.5))) for c in characters
    }
    onsets = {kind: [e.onset for e in events if e.kind == kind] for kind in kinds}

    clip_dir = out_dir / clip_id
    clip_dir.mkdir(parents=True, exist_ok=True)
    frames = _frames(
        shots, characters, turns, (kinds, motion, onsets), blink_times, num_frames, options.fps, options.size
    )
    _write_mp4(clip_dir / "clip.mp4", frames, num_frames, options.fps, options.size, mix)
    for name, audio in (("mix", mix), ("speech", speech), ("sfx", sfx)):
        _write_wav(clip_dir / f"{name}.wav", audio)

    rel = f"{clip_id}/"
    used_texts = {turn["utterance"].text for turn in turns}
    speakers = []
    for c in characters:
        reference, ref_texts = _reference(rng, c, split, used_texts)
        _write_wav(clip_dir / f"ref_{c.speaker_id}.wav", reference)
        speakers.append(
            {
                "id": c.speaker_id,
                "color": c.color,
                "shape": c.shape,
                "position": c.position,
                "voice": c.voice,
                "voice_description": voice_description(c.voice, options.version),
                "voice_rate_wpm": c.rate,
                "voice_pitch": c.pitch,
                "ref_wav": rel + f"ref_{c.speaker_id}.wav",
                "ref_text": " ".join(ref_texts),
                "text": " ".join(t["utterance"].text for t in turns if t["character"] == c.index),
            }
        )

    def ms(x: float) -> float:
        return round(float(x), 4)

    segments, words, phonemes = [], [], []
    for turn in turns:
        c, u, t0 = characters[turn["character"]], turn["utterance"], turn["start"]
        segments.append(
            {
                "speaker": c.speaker_id,
                "description": _describe(c, turn["rate"], turn["pitch"], options.version),
                "text": u.text,
                "start": ms(t0),
                "end": ms(t0 + u.duration),
                "rate_wpm": turn["rate"],
                "pitch": turn["pitch"],
            }
        )
        words += [
            {"speaker": c.speaker_id, "word": w.label, "start": ms(t0 + w.start), "end": ms(t0 + w.end)}
            for w in u.words
        ]
        phonemes += [
            {"speaker": c.speaker_id, "phoneme": p.label, "start": ms(t0 + p.start), "end": ms(t0 + p.end)}
            for p in u.phonemes
        ]

    trans_cap = " ".join(f"{s['description']} <S>{s['text']}<E>" for s in segments) if segments else "none_speech"
    row = {
        "id": clip_id,
        "video_path": rel + "clip.mp4",
        "trans_cap": trans_cap,
        "text_prompt": fx.caption(kinds, with_ambience) if kinds else "clean speech",
        "dur": ms(duration),
    }
    if speakers:
        row["ref_wav"] = speakers[0]["ref_wav"] if len(speakers) == 1 else [s["ref_wav"] for s in speakers]
    shot_rows = [
        {
            "start": ms(shot.start),
            "end": ms(shot.end),
            "kind": shot.kind,
            "visible": {characters[p.character].speaker_id: {"mouth_box": list(mouth_box(p))} for p in shot.placements},
        }
        for shot in shots
    ]
    row.update(
        task=task,
        split=split,
        seed=seed,
        index=index,
        duration=ms(duration),
        fps=options.fps,
        size=[width, height],
        mix_wav=rel + "mix.wav",
        speech_wav=rel + "speech.wav",
        sfx_wav=rel + "sfx.wav",
        flat_transcript=" ".join(s["text"] for s in segments),
        text_by_speaker={s["id"]: s["text"] for s in speakers},
        speakers=speakers,
        segments=segments,
        words=words,
        phonemes=phonemes,
        effects=[{"type": e.kind, "onset": e.onset} for e in events],
        effect_kinds=kinds,
        ambience=with_ambience,
        speech_to_effects_db=None if ratio_db is None else round(ratio_db, 2),
        shots=shot_rows,
        props_top=PROPS_TOP,
        corpus_version=options.version,
    )
    return row


def _generate_one(job: tuple) -> dict:
    return generate_clip(*job)


def generate_corpus(
    out_dir: str | os.PathLike,
    clips: int,
    seed: int = 0,
    options: SynthOptions = SynthOptions(),
    workers: int | None = None,
    overwrite: bool = False,
    progress=None,
) -> Path:
    """Write `clips` clips and `manifest.jsonl` under `out_dir`; returns the manifest path."""
    out_dir = Path(out_dir)
    if clips < 1:
        raise ValueError(f"--clips must be at least 1, got {clips}")
    check_output_folder(out_dir, overwrite, flag="--out")
    _espeak()  # fail early, with the install hint, when libespeak-ng is missing
    workers = workers or min(os.cpu_count() or 1, clips)
    with staged_folder(out_dir) as tmp:  # the corpus appears whole, or not at all
        jobs = [(i, seed, options, tmp) for i in range(clips)]
        rows = []
        if workers == 1:
            for job in jobs:
                rows.append(_generate_one(job))
                if progress:
                    progress()
        else:
            # spawned pool workers run no helper threads, and each starts its own espeak-ng helper
            with multiprocessing.get_context("spawn").Pool(workers) as pool:
                for row in pool.imap(_generate_one, jobs):
                    rows.append(row)
                    if progress:
                        progress()
        write_atomic(tmp / "manifest.jsonl", lambda path: path.write_text("".join(json.dumps(r) + "\n" for r in rows)))
    manifest = out_dir / "manifest.jsonl"
    return manifest
