"""Speech for CineDub-Synth: libespeak-ng through ctypes, with word and phoneme timings, and a small grammar.

The espeak-ng command line does not report timings; the library's synthesis callback does (phoneme events need
`espeakINITIALIZE_PHONEME_EVENTS`). Audio comes out at 22,050 Hz and is resampled to 16 kHz with libswresample
(PyAV). libespeak-ng carries state from one utterance to the next, so each utterance is synthesised by a fresh
fork of an initialised helper process (`_espeak_server`): the corpus is byte-for-byte reproducible.
"""

from __future__ import annotations

import itertools
import subprocess
import sys
import zlib
from dataclasses import dataclass

import numpy as np

from ..media import SAMPLE_RATE, resample
from . import _espeak_server
from ._espeak_server import receive, send

_EVENT_WORD, _EVENT_PHONEME = 1, 7
DEFAULT_RATE_WPM, DEFAULT_PITCH = 165, 50  # espeak-ng's own defaults (pitch 0-100)
INSTALL_HINT = "install it with `apt-get install espeak-ng` (Debian/Ubuntu) or `brew install espeak-ng` (macOS)"


@dataclass(frozen=True)
class Voice:
    """An espeak-ng voice and how a transcript describes it."""

    name: str  # espeak-ng voice name, variants as `lang+variant`
    gender: str  # "man" / "woman"
    description: str  # e.g. "a woman with a bright voice"


def _by_name(*voices: Voice) -> dict[str, Voice]:
    return {v.name: v for v in voices}


VOICES = _by_name(
    Voice("en-us", "man", "an American man with a steady voice"),
    Voice("en+f3", "woman", "a woman with a bright voice"),
    Voice("en-us+m3", "man", "an American man with a low, husky voice"),
    Voice("en-gb-x-rp", "man", "a British man with a crisp accent"),
    Voice("en-us+f4", "woman", "an American woman with a soft voice"),
)  # corpus version 2's cast (what the bundled synth-tiny was trained on)
MORE_VOICES = _by_name(
    Voice("en+m2", "man", "a man with a deep, calm voice"),
    Voice("en+m6", "man", "a man with a nasal voice"),
    Voice("en+f2", "woman", "a woman with a clear voice"),
    Voice("en+f5", "woman", "a woman with a breathy voice"),
    Voice("en+anika", "woman", "a woman with a warm voice"),
)  # corpus version 3 adds these, picked for what pocketsphinx understands (docs/cinedub_synth.md): 5 men, 5 women
UNHEARD_VOICES = _by_name(
    Voice("en+grandma", "woman", "an elderly woman with a shaky voice"),
    Voice("en+klatt", "man", "a man with a buzzing, synthetic voice"),
)  # voices no default corpus uses: a speaker the bundled synth-tiny never heard (the LoRA benchmark's)
ALL_VOICES = {**VOICES, **MORE_VOICES, **UNHEARD_VOICES}


@dataclass(frozen=True)
class Timed:
    """A word or phoneme with its start and end in seconds."""

    label: str
    start: float
    end: float


@dataclass(frozen=True)
class Utterance:
    """Synthesised speech at 16 kHz with its timings (seconds from the start of `audio`)."""

    text: str
    audio: np.ndarray  # float32 [samples]
    words: tuple[Timed, ...]
    phonemes: tuple[Timed, ...]  # pauses ("_", "_:") left out

    @property
    def duration(self) -> float:
        return len(self.audio) / SAMPLE_RATE


class Espeak:
    """libespeak-ng speech with word and phoneme timings, through a helper process (see `_espeak_server`)."""

    def __init__(self):
        self._server = subprocess.Popen(
            [sys.executable, _espeak_server.__file__],  # as a script: the server imports the standard library only
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        reply = receive(self._server.stdout)
        if reply is None or reply[0] is not None:
            self.close()
            problem = "the espeak-ng helper exited" if reply is None else reply[0]
            raise RuntimeError(f"{problem}: {INSTALL_HINT}")
        self.native_rate = reply[1]
        self._events: list[tuple] = []

    def close(self) -> None:
        if self._server.poll() is None:
            self._server.stdin.close()
            self._server.wait(timeout=10)
        self._server.stdout.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def synthesize(self, text: str, voice: str, rate: int = DEFAULT_RATE_WPM, pitch: int = DEFAULT_PITCH) -> Utterance:
        """Speak `text` with `voice` at `rate` words per minute and `pitch` (0-100)."""
        send(self._server.stdin, (text, voice, int(rate), int(pitch)))
        reply = receive(self._server.stdout)
        if reply is None:
            raise RuntimeError(f"the espeak-ng helper died while synthesising {text!r}")
        error, samples, self._events = reply
        if error is not None:
            if error.startswith("unknown voice"):
                raise ValueError(f"unknown espeak-ng voice {voice!r}; known voices: {', '.join(ALL_VOICES)}")
            raise RuntimeError(error)
        native = np.frombuffer(samples, dtype=np.int16)
        audio = resample(native.astype(np.float32) / 32768.0, self.native_rate, SAMPLE_RATE)
        return Utterance(text, audio, *self._timings(text, len(native)))

    def _timings(self, text: str, num_samples: int) -> tuple[tuple[Timed, ...], tuple[Timed, ...]]:
        """Words and phonemes from the event list; each ends where the next word / phoneme / pause starts."""
        seconds = 1.0 / self.native_rate
        marks = [(kind, pos, length, sample, name) for kind, pos, length, sample, name in self._events]
        phoneme_starts = [(sample, name) for kind, _, _, sample, name in marks if kind == _EVENT_PHONEME]
        phoneme_starts.append((num_samples, "_"))
        phonemes = tuple(
            Timed(name, start * seconds, end * seconds)
            for (start, name), (end, _) in itertools.pairwise(phoneme_starts)
            if not name.startswith("_") and end > start
        )
        words = []
        word_marks = [(pos, sample) for kind, pos, _, sample, _ in marks if kind == _EVENT_WORD]
        for k, (pos, sample) in enumerate(word_marks):
            # espeak may give one event to a run of words ("for the"): the label spans up to the next event's word
            next_pos = word_marks[k + 1][0] if k + 1 < len(word_marks) else len(text) + 1
            label = text[pos - 1 : next_pos - 1].strip(' ,.;:!?"')
            # a word ends at the first pause or the next word after its start
            later = [s for s, name in phoneme_starts if s > sample and name.startswith("_")]
            later += [s for _, s in word_marks if s > sample]
            end = min(later) if later else num_samples
            words.append(Timed(label, sample * seconds, end * seconds))
        return tuple(words), phonemes


# ----------------------------------------------------------------------------------------------------------------------
# Grammar
# ----------------------------------------------------------------------------------------------------------------------

GRID = {
    "command": ("bin", "lay", "place", "set"),
    "color": ("blue", "green", "red", "white"),
    "preposition": ("at", "by", "in", "with"),
    "letter": tuple("ABCDEFGHIJKLMNOPQRSTUVXYZ"),
    "digit": ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine"),
    "adverb": ("again", "now", "please", "soon"),
}
CONVERSATION = (
    "Where are you going?",
    "I told you to wait here.",
    "We need to leave right now.",
    "Did you hear that?",
    "Give me the red box.",
    "That is not what I said.",
    "Come back tomorrow.",
    "You are late again.",
    "Traffic was terrible.",
    "Turn off the light.",
    "Open the door, please.",
    "I will call you later.",
    "Is anyone there?",
    "Keep your voice down.",
    "This is the last time.",
    "Let me see the map.",
    "We are almost there.",
    "Why did you do that?",
    "Nobody knows the answer.",
    "Bring the green bag.",
    "Stop right there.",
    "I cannot find my keys.",
    "The train leaves at seven.",
    "Follow me.",
    "How much does it cost?",
    "Put it on the table.",
    "It is getting cold.",
    "Wait for the signal.",
    "Have you seen my brother?",
    "Say that again.",
    "The ball is over there.",
    "Listen to the drum.",
    "Look at the lamp.",
    "I have a plan.",
    "Meet me by the river.",
    "We won the game.",
    "Close the window.",
    "Thank you very much.",
    "Good morning to you.",
    "See you soon.",
    "Not now.",
    "Over here.",
    "Watch out!",
    "Hurry up.",
    "Right away.",
    "Good luck.",
    "Who is it?",
    "Sit down.",
    "Try again.",
    "I know.",
    "Go home.",
    "Well done.",
    "Quiet, please.",
    "Look out.",
    "Me too.",
    "Come in.",
)
TEST_FRACTION_PERCENT = 20


def sentence_split(sentence: str) -> str:
    """ "train" or "test", fixed by the sentence itself, so the splits never share a sentence."""
    return "test" if zlib.crc32(sentence.lower().encode()) % 100 < TEST_FRACTION_PERCENT else "train"


def grid_sentence(rng: np.random.Generator) -> str:
    words = [str(rng.choice(GRID[slot])) for slot in GRID]
    return " ".join([words[0].capitalize(), *words[1:]]) + "."


def draw_sentence(rng: np.random.Generator, split: str, exclude: set[str] = frozenset(), short: bool = False) -> str:
    """A sentence of `split` from the grammar: half GRID commands, half conversational lines (`short`: lines of at
    most three words, for clips that are tight on time)."""
    for _ in range(1000):
        if short:
            sentence = str(rng.choice([line for line in CONVERSATION if len(line.split()) <= 3]))
        elif rng.random() < 0.5:
            sentence = grid_sentence(rng)
        else:
            sentence = str(rng.choice(CONVERSATION))
        if sentence_split(sentence) == split and sentence not in exclude:
            return sentence
    raise RuntimeError(f"no {split} sentence left to draw")  # pragma: no cover


def grammar_jsgf() -> str:
    """The grammar as JSGF, for an offline recogniser (e.g. pocketsphinx) that scores intelligibility."""
    slots = {slot: " | ".join(w.lower() for w in words) for slot, words in GRID.items()}
    lines = "\n".join(f"<{slot}> = {alts};" for slot, alts in slots.items())
    conversation = " |\n    ".join(s.lower().rstrip(".?!").replace(",", "") for s in CONVERSATION)
    return (
        "#JSGF V1.0;\ngrammar cinedub_synth;\n"
        f"{lines}\n<grid> = <command> <color> <preposition> <letter> <digit> <adverb>;\n"
        f"<conversation> = {conversation};\npublic <sentence> = <grid> | <conversation>;\n"
    )
