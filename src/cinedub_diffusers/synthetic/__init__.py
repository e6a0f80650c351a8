"""CineDub-Synth: a procedural multi-speaker dialogue and sound-effect corpus with exact ground truth.

`cinedub synth --out DIR --clips N` writes, per clip, `clip.mp4` (H.264 + AAC), `mix.wav`, `speech.wav`,
`sfx.wav`, one 3 s reference wav per speaker, and a row of `DIR/manifest.jsonl` that is a valid row of the released
inference schema plus the ground truth (words, phonemes, segments, effect onsets, shots) and the `corpus_version`
(`CORPUS_VERSION`) that drew it.
"""

from .corpus import CORPUS_VERSION, SynthOptions, generate_clip, generate_corpus

__all__ = ["CORPUS_VERSION", "SynthOptions", "generate_clip", "generate_corpus"]
