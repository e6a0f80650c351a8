"""Semantic-bundled transcripts: parse, format, flat, sentinels, and errors that quote the malformed part."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from _helpers import FIXTURES
from cinedub_diffusers.transcript import (
    BundledTranscript,
    TranscriptSegment,
    is_no_sound_prompt,
    is_no_transcript,
)

EXAMPLE = "A woman says angrily: <S>You're late!<E> A man replies: <S>Traffic.<E>"


def test_parse_and_format_round_trip():
    transcript = BundledTranscript.parse(EXAMPLE)
    assert transcript.segments == (
        TranscriptSegment("A woman says angrily:", "You're late!"),
        TranscriptSegment("A man replies:", "Traffic."),
    )
    assert str(transcript) == EXAMPLE
    assert BundledTranscript.parse(str(transcript)) == transcript
    assert transcript.flat() == "You're late! Traffic."


def test_lists_of_segments_or_pairs_are_accepted():
    pairs = [("A woman says angrily:", "You're late!"), ("A man replies:", "Traffic.")]
    assert str(BundledTranscript.from_value(pairs)) == EXAMPLE
    assert BundledTranscript.from_value([TranscriptSegment(*p) for p in pairs]) == BundledTranscript.parse(EXAMPLE)


def test_sentinels_mean_absent():
    assert is_no_transcript("none_speech") and is_no_transcript("  None_Speech ") and is_no_transcript(None)
    assert is_no_sound_prompt("Clean speech") and not is_no_sound_prompt("A dog barks.")
    assert not is_no_transcript(EXAMPLE)


@pytest.mark.parametrize(
    "text, message",
    [
        ("A: <S>one <S>two<E>", "nested <S>"),
        ("A: one<E>", "<E> without a matching <S>"),
        ("A: <S>one", "<S> without a closing <E>"),
        ("A: <S>  <E>", "empty utterance"),
        ("Just words", "no <S>...<E> utterance"),
    ],
)
def test_malformed_transcripts_raise_and_quote(text, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(".", r"\.")) as error:
        BundledTranscript.parse(text)
    assert any(part in str(error.value) for part in ("'", '"'))


# The first rows of the authors' examples/v2sa.jsonl and examples/v2s.jsonl (dalision/cinedub_infer), verbatim.
RELEASED_V2SA = (
    "A young woman with an American accent speaks in a clear, medium-pitched, contemplative tone: <S>uh E minor... "
    "hair... and there.<E> A man with a medium-low pitched voice responds in a preparatory tone: <S>All right, here we "
    "go.<E> He clears his throat. As a guitar chord plays, the woman exclaims with a bright, enthusiastic voice: "
    "<S>That sounds so good!<E> Over audience applause."
)
RELEASED_V2S = (
    "A man with a smooth baritone voice speaks in a calm, announcer-like tone, saying: <S>with an all-day livestream "
    "extravaganza.<E> Then, a second man with a higher-pitched, slightly nasal voice interjects excitedly and at a "
    "fast pace: <S>That's right, we're doing it again! The second annual GMM all-day livestream. We're putting "
    "together eight<E>"
)


def test_released_rows_parse_and_reach_the_encoder_as_written():
    transcript = BundledTranscript.parse(RELEASED_V2SA)
    assert [s.text for s in transcript.segments] == [
        "uh E minor... hair... and there.",
        "All right, here we go.",
        "That sounds so good!",
    ]
    assert transcript.segments[2].description.startswith("He clears his throat. As a guitar chord plays")
    assert transcript.trailing == "Over audience applause."
    # the pipeline encodes str(BundledTranscript.from_value(text)): the user's text, byte for byte
    for text in (RELEASED_V2SA, RELEASED_V2S, "  Narration first. A: <S>one<E>  then more.\n", "A:<S> spaced <E>"):
        assert str(BundledTranscript.from_value(text)) == text
    assert BundledTranscript.parse(RELEASED_V2S).trailing == ""


def test_trailing_narration_survives_formatting_from_segments():
    parsed = BundledTranscript.parse("A:   <S>one<E>   and then silence")
    rebuilt = BundledTranscript(parsed.segments, parsed.trailing)  # no raw text: formatted
    assert str(rebuilt) == "A: <S>one<E> and then silence"
    assert BundledTranscript.parse(str(rebuilt)) == parsed == rebuilt
    with pytest.raises(ValueError, match="contains a <S> or <E>"):
        BundledTranscript((), "oops <E>")


def test_long_transcript_warns_how_much_is_cut():
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(FIXTURES / "weights/google/t5gemma-ml-ml-ul2")  # tiny, offline
    long = BundledTranscript.from_value([("A man says:", "Walk? " * 150)])
    expected_cut = len(tokenizer(str(long)).input_ids) - 196
    assert expected_cut > 0
    with pytest.warns(UserWarning, match=f"the last {expected_cut} tokens are cut"):
        assert long.warn_if_truncated(tokenizer, max_length=196) == expected_cut
    assert BundledTranscript.parse(EXAMPLE).warn_if_truncated(tokenizer) == 0


# property-based: any well-formed transcript survives format(parse(x)), and parse(format(segments)) gives them back
_words = st.text(alphabet=st.characters(blacklist_characters="<>", blacklist_categories=("Cs", "Cc")), min_size=1)
_segment = st.tuples(_words.map(str.strip), _words.map(str.strip).filter(bool))


@given(st.lists(_segment, min_size=1, max_size=5))
def test_format_parse_round_trip(pairs):
    transcript = BundledTranscript.from_value(pairs)
    text = str(transcript)
    assert BundledTranscript.parse(text) == transcript
    assert str(BundledTranscript.parse(text)) == text
    assert transcript.flat() == " ".join(text for _, text in pairs)


def test_the_pipeline_encodes_the_transcript_as_written():
    """Two spellings of one structure reach the encoder as two texts: nothing is re-formatted on the way."""
    import torch

    from cinedub_diffusers.testing import tiny_pipeline

    pipe = tiny_pipeline()
    as_written, tidy = "A man:<S>Hi.<E>   Applause.", "A man: <S>Hi.<E> Applause."
    assert BundledTranscript.parse(as_written) == BundledTranscript.parse(tidy)  # the same segments and narration
    (a, _), (b, _) = (pipe.encode_transcript([text], "cpu") for text in (as_written, tidy))
    assert not torch.equal(a, b)
    assert torch.equal(a, pipe.encode_transcript([as_written], "cpu")[0])
