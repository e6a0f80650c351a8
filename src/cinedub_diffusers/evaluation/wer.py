"""WER (jiwer), and multi-speaker WER without a diarization model.

A dialogue is split into speech segments (`audio.speech_activity`), each segment is transcribed and given to the
reference voice its speaker embedding is closest to. Two scores follow from the per-speaker hypotheses:

- `cpwer`: meeteval's concatenated minimum-permutation WER, the paper's definition: the hypothesis speakers are
  matched to the true ones by the permutation with the fewest errors, so it penalises a dialogue whose speaker
  *structure* is wrong (two characters' lines in one voice, one character in two voices), not a consistent swap.
- `sa_wer`: speaker-attributed WER: the same errors with each segment's speaker fixed by its closest reference voice
  (no permutation), so lines spoken in the other character's voice count as errors too.

Both are sum(errors) / sum(reference words). The released cpWER (Gemini turns) does not normalise text; here both
sides go through the WER normaliser, as for WER, so a recogniser's casing and punctuation are not counted.
"""

from __future__ import annotations

import numpy as np

from ..utils import import_optional
from .audio import SAMPLE_RATE, segments_from_activity, speech_activity
from .speaker import similarity

SEGMENT_CONTEXT = 0.1  # seconds of audio kept around each segment for the recogniser


def clip_wer(reference: str, hypothesis: str) -> tuple[float, float]:
    """(WER, CER) of one clip; an empty hypothesis is all deletions."""
    jiwer = import_optional("jiwer", why="WER")
    return float(jiwer.wer(reference, hypothesis)), float(jiwer.cer(reference, hypothesis))


def corpus_wer(references: list[str], hypotheses: list[str]) -> tuple[float, float]:
    """Corpus (WER, CER): total edits over total reference words / characters."""
    jiwer = import_optional("jiwer", why="WER")
    return float(jiwer.wer(references, hypotheses)), float(jiwer.cer(references, hypotheses))


def words_right(references: list[str], hypotheses: list[str]) -> dict[str, float]:
    """The reference words a recogniser found (jiwer's hits, summed over clips) and, as chance, the same with each
    hypothesis paired with another clip's reference (every cyclic shift): the mean and the largest. A recogniser held
    to a grammar finds some words in any speech-like sound; only hits above the shifted pairings are words said."""
    jiwer = import_optional("jiwer", why="WER")

    def hits(shift: int) -> int:
        pairs = zip(references, hypotheses[shift:] + hypotheses[:shift])
        return sum(jiwer.process_words(r, h).hits for r, h in pairs if r.strip())

    shifted = [hits(k) for k in range(1, len(references))]
    return {
        "words_right": hits(0),
        "words_right_shifted_mean": float(np.mean(shifted)) if shifted else None,
        "words_right_shifted_max": max(shifted) if shifted else None,
    }


def transcribe_segments(
    audio: np.ndarray, recogniser, encoder=None, voices: dict | None = None, normalise=None
) -> list[dict]:
    """Speech segments of `audio` with their text and, given an encoder and reference `voices` ({speaker: unit
    embedding}), the closest voice and its cosine."""
    segments = []
    for start, end in segments_from_activity(speech_activity(audio), min_gap=0.05):
        a = int(max(0.0, start - SEGMENT_CONTEXT) * SAMPLE_RATE)
        piece = audio[a : int((end + SEGMENT_CONTEXT) * SAMPLE_RATE)]
        text = recogniser.transcribe(piece)
        segment = {"start": float(start), "end": float(end), "text": normalise(text) if normalise else text}
        if encoder is not None and voices:
            embedding = encoder.embed(audio[int(start * SAMPLE_RATE) : int(end * SAMPLE_RATE)])
            scores = {speaker: similarity(embedding, voice) for speaker, voice in voices.items()}
            segment["speaker"] = max(scores, key=scores.get)
            segment["speaker_similarity"] = round(scores[segment["speaker"]], 4)
        segments.append(segment)
    return segments


def by_speaker(segments: list[dict]) -> dict[str, str]:
    """{speaker: the texts of their segments in time order}."""
    texts: dict[str, list[str]] = {}
    for segment in sorted(segments, key=lambda s: s["start"]):
        if segment["text"]:
            texts.setdefault(segment["speaker"], []).append(segment["text"])
    return {speaker: " ".join(parts) for speaker, parts in texts.items()}


def cpwer(reference: dict[str, str], hypothesis: dict[str, str]) -> tuple[int, int]:
    """(errors, reference words) of meeteval's cpWER."""
    cp_word_error_rate = import_optional("meeteval.wer.wer.cp", why="cpWER").cp_word_error_rate

    reference = {k: v for k, v in reference.items() if v.strip()}
    hypothesis = {k: v for k, v in hypothesis.items() if v.strip()} or {"none": ""}
    result = cp_word_error_rate(reference, hypothesis, reference_sort=False, hypothesis_sort=False)  # no timestamps
    return int(result.errors), int(result.length)


def sa_wer(reference: dict[str, str], hypothesis: dict[str, str]) -> tuple[int, int]:
    """(errors, reference words) with speakers matched by name: per-speaker edit distances, plus every word given to
    a speaker the reference does not have."""
    siso_word_error_rate = import_optional("meeteval.wer.wer.siso", why="SA-WER").siso_word_error_rate

    errors = length = 0
    for speaker in set(reference) | set(hypothesis):
        result = siso_word_error_rate(reference.get(speaker, ""), hypothesis.get(speaker, ""))
        errors, length = errors + int(result.errors), length + int(result.length)
    return errors, length
