"""Semantic-bundled transcripts: parse, format, flat, sentinels, and errors that quote the malformed part."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cinedub_diffusers.transcript import (
    BundledTranscript,
    TranscriptSegment,
    is_no_sound_prompt,
    is_no_transcript,
)
from conftest import FIXTURES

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
        ("A: <S>one<E> and then silence", "text after the last <E> would be lost: 'and then silence'"),
        ("Just words", "no <S>...<E> utterance"),
    ],
)
def test_malformed_transcripts_raise_and_quote(text, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(".", r"\.")) as error:
        BundledTranscript.parse(text)
    assert any(part in str(error.value) for part in ("'", '"'))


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
