"""Voices from the video, measured on CineDub-Synth clips (speech with effects) against their exact truth.

    python -m benchmarks.voices_from_video --seeds 2 3 4 --pad 0.25

Per speaker: the seconds chosen, the share of the chosen 10 ms frames inside the speaker's true segments and true
words (span precision), and the Resemblyzer margin (similarity to the speaker's own reference recording minus the
highest to the clip's other speakers' references). Needs the `[eval]` extra (Resemblyzer).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import soundfile as sf

from cinedub_diffusers.evaluation.speaker import Resemblyzer, similarity
from cinedub_diffusers.synthetic import SynthOptions, generate_clip
from cinedub_diffusers.transcript import TranscriptSegment
from cinedub_diffusers.voices_from_video import TooLittleSpeech, voices_from_video


def _inside(spans, truth) -> float:
    frames = [t for a, b in spans for t in np.arange(a, b - 1e-9, 0.01) + 0.005]
    return float(np.mean([any(t0 <= t <= t1 for t0, t1 in truth) for t in frames]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[2])
    parser.add_argument("--pad", type=float, default=0.25, help="cues widened by this (up to half the gap)")
    args = parser.parse_args()
    encoder = Resemblyzer()
    print("| seed | speakers | speaker | seconds | in segments | in words | margin |\n|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder)
        for seed in args.seeds:
            for k in (1, 2, 3):
                row = generate_clip(k, seed, SynthOptions(speakers=(k, k), duration=(13.0, 15.0), tasks=("v2sa",)), out)
                segs, cues = row["segments"], []
                for n, s in enumerate(segs):
                    low = (segs[n - 1]["end"] + s["start"]) / 2 if n else 0.0
                    high = (s["end"] + segs[n + 1]["start"]) / 2 if n + 1 < len(segs) else row["dur"]
                    start, end = max(low, s["start"] - args.pad), min(high, s["end"] + args.pad)
                    cues.append(TranscriptSegment("", s["text"], start=start, end=end, speaker=s["speaker"]))
                try:
                    choices = voices_from_video(out / row["video_path"], cues)
                except TooLittleSpeech as error:
                    print(f"| {seed} | {k} | {error.speaker} | refused: {error.seconds:.2f} s clean | | | |")
                    continue
                refs = {
                    s["id"]: encoder.embed(sf.read(out / s["ref_wav"], dtype="float32")[0]) for s in row["speakers"]
                }
                for key, choice in choices.items():
                    segments = [(s["start"], s["end"]) for s in segs if s["speaker"] == key]
                    words = [(w["start"], w["end"]) for w in row["words"] if w["speaker"] == key]
                    e = encoder.embed(choice.audio)
                    rivals = [similarity(e, v) for r, v in refs.items() if r != key]
                    margin = f"{similarity(e, refs[key]) - max(rivals):+.3f}" if rivals else "(alone)"
                    print(
                        f"| {seed} | {k} | {key} | {choice.seconds:.2f} | {_inside(choice.spans, segments):.3f} | "
                        f"{_inside(choice.spans, words):.3f} | {margin} |"
                    )


if __name__ == "__main__":
    main()
