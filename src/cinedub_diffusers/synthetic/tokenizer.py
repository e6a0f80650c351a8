"""A small BPE tokenizer for CineDub-Synth transcripts and sound prompts, trained offline with `tokenizers`.

The tiny pipeline's byte-level tokenizer spends one token per byte, so a 3-speaker CineDub-Synth transcript (about
300 characters) outgrows the encoder's 196 tokens. Trained on the corpus grammar (every GRID word and conversation
line), the speaker descriptions and the effect captions, a BPE of a few hundred pieces keeps whole words and phrases
as single tokens. `<S>` and `<E>` are special tokens, so a speech span's edges are one token each, never merged.

With `spoken="letters"` the pieces are learnt from the descriptions and captions only (the spoken spans taken out), so
the spoken words come apart into letters (except where a word of the descriptions is spoken: "The", "red", "blue"):
each spoken token is then a short stretch of sound, as in a character-level TTS, and a word-alignment loss can walk
the attention through a word's letters (`word_alignment_targets(..., progressive=True)`).
"""

from __future__ import annotations

import re
from collections.abc import Iterable

SPECIAL_TOKENS = ["<pad>", "</s>", "<unk>", "<S>", "<E>"]
SPOKEN_PIECES = ("words", "letters")
SPEECH_SPAN = re.compile(r"<S>.*?<E>", re.DOTALL)


def grammar_texts(version: int | None = None) -> list[str]:
    """Every sentence piece the CineDub-Synth grammar can say (both splits: the grammar is the vocabulary), and every
    speaker description corpus `version` (default: the current) writes (each appearance, voice and manner)."""
    from .corpus import CASTS, CORPUS_VERSION, POSITIONS, Character, _describe
    from .render import COLORS, SHAPES
    from .speech import CONVERSATION, GRID

    version = version or CORPUS_VERSION

    positions = sorted({p for group in POSITIONS.values() for p in group})
    manners = [(rate, pitch) for rate in (140, 170, 190) for pitch in (30, 50, 70)]
    descriptions = [
        _describe(Character(0, color, shape, voice, position), *manners[(i + j) % len(manners)], version)
        for i, (color, shape) in enumerate((c, s) for c in COLORS for s in SHAPES)
        for j, (voice, position) in enumerate((v, p) for v in CASTS[version] for p in positions)
    ]
    return [*CONVERSATION, " ".join(w for words in GRID.values() for w in words), *descriptions]


def train_synth_tokenizer(
    texts: Iterable[str], vocab_size: int = 1024, version: int | None = None, spoken: str = "words"
):
    """A `PreTrainedTokenizerFast` (BPE, whitespace and punctuation pre-splitting, `</s>` appended as T5 does) trained
    on `texts` plus the grammar of corpus `version` (default: the current); pad `<pad>`, unknown `<unk>`. `spoken`:
    "words" (the grammar's words become whole pieces) or "letters" (pieces learnt without the spoken text: spoken
    words are spelt out, see the module docstring)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    if spoken not in SPOKEN_PIECES:
        raise ValueError(f"spoken must be one of {SPOKEN_PIECES}, got {spoken!r}")
    grammar = grammar_texts(version)
    corpus, alphabet = [*grammar, *texts], []
    if spoken == "letters":
        lines = [t for t in grammar if not t.endswith(":")]  # the grammar less its descriptions
        alphabet = sorted(set("".join(lines)) - {" "})
        corpus = [SPEECH_SPAN.sub(" <S> <E> ", t) for t in corpus if t not in lines]
    tokenizer = Tokenizer(models.BPE(unk_token="<unk>"))
    tokenizer.pre_tokenizer = pre_tokenizers.Metaspace()
    tokenizer.decoder = decoders.Metaspace()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size, special_tokens=SPECIAL_TOKENS, initial_alphabet=alphabet, show_progress=False
    )
    tokenizer.train_from_iterator(corpus, trainer=trainer)
    eos = tokenizer.token_to_id("</s>")
    tokenizer.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", eos)])
    return PreTrainedTokenizerFast(
        tokenizer_object=tokenizer,
        pad_token="<pad>",
        eos_token="</s>",
        unk_token="<unk>",
        additional_special_tokens=["<S>", "<E>"],
        model_max_length=512,
    )
