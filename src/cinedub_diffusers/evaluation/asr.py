"""Speech recognisers behind one interface: `transcribe(audio) -> text`, for 16 kHz mono float32 audio.

- `PocketSphinx`: offline, with the English acoustic model, dictionary and language model that the pocketsphinx
  wheel ships; optionally restricted to a JSGF grammar (CineDub-Synth's `grammar_jsgf()`), which accepts one or more
  sentences of the grammar in a row.
- `Whisper`: any Whisper checkpoint in a local folder, through transformers (the paper's whisper-large-v3 setting:
  fp16 on a GPU, English, transcribe, greedy decoding).
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path
from typing import Protocol

import numpy as np

from ..utils import import_optional
from .audio import SAMPLE_RATE

SYNTH_GRAMMAR = "cinedub-synth"


class Recogniser(Protocol):
    name: str

    def transcribe(self, audio: np.ndarray) -> str: ...


def _one_or_more(jsgf: str) -> str:
    """The grammar with a new top rule that accepts its first public rule once or more (a clip holds several lines)."""
    public = re.findall(r"^\s*public\s+<([^>]+)>", jsgf, flags=re.MULTILINE)
    if not public:
        raise ValueError("the JSGF grammar has no public rule")
    private = re.sub(r"^(\s*)public\s+<", r"\1<", jsgf, flags=re.MULTILINE)
    return private.rstrip() + f"\npublic <cinedub_utterances> = <{public[0]}>+;\n"


class PocketSphinx:
    """pocketsphinx with its bundled en-us model; `grammar` is JSGF text, or None for the bundled language model.

    Each call decodes with a fresh decoder: pocketsphinx carries noise, normalisation and dither state from one
    utterance to the next, so the same audio would otherwise read differently depending on what came before.
    """

    def __init__(self, grammar: str | None = None):
        Decoder = import_optional("pocketsphinx", why="the pocketsphinx recogniser").Decoder

        # dither (seeded): exact digital silence otherwise gives -inf log energies and a derailed search
        self._options = {"samprate": SAMPLE_RATE, "loglevel": "FATAL", "dither": True, "seed": 1}
        self.name = "pocketsphinx" + ("+jsgf" if grammar else "")
        self.segmented = True  # decodes speech segments one at a time and joins them (see report.evaluate)
        self._folder = tempfile.TemporaryDirectory()
        if grammar is not None:
            path = Path(self._folder.name) / "grammar.jsgf"
            path.write_text(_one_or_more(grammar))
            self._options["jsgf"] = str(path)
        self._decoder_class = Decoder
        self._decoder_class(**self._options)  # a bad grammar fails here, not at the first clip

    def transcribe(self, audio: np.ndarray) -> str:
        decoder = self._decoder_class(**self._options)
        pcm = (np.clip(np.asarray(audio, np.float32), -1.0, 1.0) * 32767).astype(np.int16)
        decoder.start_utt()
        decoder.process_raw(pcm.tobytes(), full_utt=True)
        decoder.end_utt()
        hypothesis = decoder.hyp()
        return hypothesis.hypstr if hypothesis is not None else ""


class Whisper:
    """A Whisper checkpoint from a local folder (the paper's: whisper-large-v3), English, greedy."""

    def __init__(self, path: str | os.PathLike, device: str = "cpu", max_new_tokens: int = 128):
        import torch
        from transformers import AutoModelForSpeechSeq2Seq, AutoProcessor

        dtype = torch.float16 if str(device).startswith("cuda") else torch.float32
        self.processor = AutoProcessor.from_pretrained(path)
        self.model = AutoModelForSpeechSeq2Seq.from_pretrained(path, dtype=dtype).to(device).eval()
        self.device, self.max_new_tokens = device, max_new_tokens
        self.name = f"whisper:{Path(path).name}"

    def transcribe(self, audio: np.ndarray) -> str:
        import torch

        inputs = self.processor(np.asarray(audio, np.float32), sampling_rate=SAMPLE_RATE, return_tensors="pt")
        features = inputs.input_features.to(self.device, self.model.dtype)
        # English, transcribe: forced on multilingual checkpoints (English-only ones refuse the arguments)
        multilingual = getattr(self.model.generation_config, "is_multilingual", True)
        forced = {"language": "en", "task": "transcribe"} if multilingual else {}
        with torch.no_grad():
            ids = self.model.generate(
                features, do_sample=False, num_beams=1, max_new_tokens=self.max_new_tokens, **forced
            )
        return self.processor.batch_decode(ids, skip_special_tokens=True)[0].strip()


def check_recogniser_spec(spec: str) -> None:
    """Refuse a bad `--asr` before anything loads: pocketsphinx, pocketsphinx:cinedub-synth|FILE.jsgf, whisper:DIR."""
    kind, _, arg = spec.partition(":")
    if kind == "pocketsphinx":
        if arg and arg != SYNTH_GRAMMAR and not Path(arg).is_file():
            raise FileNotFoundError(f"--asr {spec}: no such grammar file {arg} (or use pocketsphinx:{SYNTH_GRAMMAR})")
    elif kind == "whisper":
        if not arg or not (Path(arg) / "config.json").is_file():
            raise FileNotFoundError(f"--asr {spec}: give a local Whisper folder with a config.json, whisper:PATH")
    else:
        raise ValueError(
            f"--asr {spec}: use pocketsphinx, pocketsphinx:{SYNTH_GRAMMAR}, pocketsphinx:FILE.jsgf or whisper:PATH"
        )


def load_recogniser(spec: str, device: str = "cpu") -> Recogniser:
    """A recogniser from its `--asr` spec (see `check_recogniser_spec`)."""
    check_recogniser_spec(spec)
    kind, _, arg = spec.partition(":")
    if kind == "whisper":
        return Whisper(arg, device=device)
    if arg == SYNTH_GRAMMAR:
        from ..synthetic.speech import grammar_jsgf

        return PocketSphinx(grammar_jsgf())
    return PocketSphinx(Path(arg).read_text() if arg else None)
