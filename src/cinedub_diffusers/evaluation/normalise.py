"""Text normalisation for WER, as the released harness (`dalision/cinedub_eval`, evaluate_wer.py) does it.

- `speech_text`: the reference is the text inside `<S>...<E>` (joined by spaces) when the transcript has any, else
  the transcript itself (a plain `text_by_speaker` line).
- `normalise_text` (every dataset but GRID): delete the characters of `string.punctuation` (so "don't" -> "dont",
  "x-ray" -> "xray"), lowercase, then replace each run of at most 7 words made only of number words
  (`NUMBER_WORDS`, "and" included) by its value in digits with word2number, longest run first ("two hundred and
  five" -> "205", "seven" -> "7"). A run word2number refuses ("and" alone) is left as it is. word2number sums a run
  of digits ("one two three" -> "5", "nine nine" -> "18"): the released behaviour, kept so figures compare.
  `number_guard=False` is the released Qwen3-ASR variant, which gives word2number any run, so a run such as "at
  seven" also becomes "7".
- `normalise_grid` (rows whose `dataset` is "grid"): lowercase, strip, delete what is not a word character or
  space, split a letter from a digit ("b4" -> "b four"), spell single digits out ("4" -> "four"). The released
  command/letter/homophone maps are defined but unused there, and are left out here.
"""

from __future__ import annotations

import re
import string

from ..utils import import_optional

NUMBER_WORDS = frozenset(
    "zero one two three four five six seven eight nine ten eleven twelve thirteen fourteen fifteen sixteen seventeen "
    "eighteen nineteen twenty thirty forty fifty sixty seventy eighty ninety hundred thousand million billion "
    "trillion and".split()
)
DIGIT_WORDS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine")
MAX_NUMBER_RUN = 7
_PUNCTUATION = str.maketrans("", "", string.punctuation)


def speech_text(transcript: str) -> str:
    """The spoken words of a semantic-bundled transcript: the `<S>...<E>` parts joined, else the text as given."""
    parts = re.findall(r"<S>(.*?)<E>", transcript)
    return " ".join(part.strip() for part in parts) if parts else transcript


def _numbers_to_digits(words: list[str], number_guard: bool) -> list[str]:
    out, i = [], 0
    while i < len(words):
        for j in range(min(MAX_NUMBER_RUN, len(words) - i), 0, -1):
            run = words[i : i + j]
            if number_guard and not all(w in NUMBER_WORDS for w in run):
                continue
            try:
                value = import_optional("word2number.w2n").word_to_num(" ".join(run))
            except (ValueError, IndexError):  # not a number, or a run word2number cannot parse
                continue
            out.append(str(value))
            i += j
            break
        else:
            out.append(words[i])
            i += 1
    return out


def normalise_text(text: str, number_guard: bool = True) -> str:
    """Punctuation out, lowercase, number-word runs to digits (see the module docstring)."""
    words = text.translate(_PUNCTUATION).lower().split()
    return " ".join(_numbers_to_digits(words, number_guard))


def normalise_grid(text: str) -> str:
    """GRID: letters split from digits and digits spelt out (see the module docstring)."""
    text = re.sub(r"[^\w\s]", "", text.lower().strip())
    text = re.sub(r"([a-z])(\d)", lambda m: f"{m.group(1)} {DIGIT_WORDS[int(m.group(2))]}", text)
    text = re.sub(r"(\d)([a-z])", lambda m: f"{DIGIT_WORDS[int(m.group(1))]} {m.group(2)}", text)
    text = re.sub(r"\b(\d)\b", lambda m: DIGIT_WORDS[int(m.group(1))], text)
    return " ".join(text.split())


def normaliser_for(row: dict):
    """The normaliser the released harness applies to a manifest row: GRID's for `dataset == "grid"`."""
    return normalise_grid if str(row.get("dataset", "")).lower() == "grid" else normalise_text
