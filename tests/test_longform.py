"""Long videos: subtitles, placement, window planning, joining, voice continuity, windowed frame reading, the run."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from cinedub_diffusers import CineDubLongFormPipeline
from cinedub_diffusers.longform import (
    Window,
    join_windows,
    loudness,
    place_segments,
    plan_windows,
    speaker_speech,
    window_gains,
    window_references,
)
from cinedub_diffusers.media import probed_duration, read_frame_windows, read_frames
from cinedub_diffusers.testing import bright_column, make_test_video
from cinedub_diffusers.transcript import BundledTranscript, TranscriptSegment, parse_srt, parse_vtt, read_subtitles

SRT = """1
00:00:01,000 --> 00:00:03,500
ANNA: You're late!

2
00:00:04,000 --> 00:00:06,000
<i>Traffic was</i>
terrible &amp; slow.

3
00:01:02,250 --> 00:01:04,250
- Mark: Sorry.
- Anna: Fine.
"""

VTT = """WEBVTT - a scene

NOTE a comment
that spans lines

intro
00:01.000 --> 00:03.500 align:start
<v Anna>You're late!</v>

00:00:04.000 --> 00:00:06.000
<v.loud Mark>Traffic.</v><v Anna>Really?!</v>

00:07.000 --> 00:08.000
BOB: Hello there.
"""


def seg(start, end, text="words", speaker=None):
    return TranscriptSegment("", text, start=start, end=end, speaker=speaker)


# ----------------------------------------------------------------------------------------------------------------------
# Subtitles and segments
# ----------------------------------------------------------------------------------------------------------------------


def test_srt_speakers_times_tags_and_dialogue_dashes():
    segments = parse_srt(SRT)
    assert [(s.speaker, s.text) for s in segments] == [
        ("ANNA", "You're late!"),
        (None, "Traffic was terrible & slow."),
        ("Mark", "Sorry."),
        ("Anna", "Fine."),
    ]
    assert (segments[0].start, segments[0].end) == (1.0, 3.5)
    assert (segments[2].start, segments[3].end) == (62.25, 64.25)
    assert segments[2].end == segments[3].start  # one cue shared out between its two turns


def test_vtt_voice_tags_identifiers_notes_and_name_prefix():
    segments = parse_vtt(VTT)
    assert [(s.speaker, s.text, s.start) for s in segments] == [
        ("Anna", "You're late!", 1.0),
        ("Mark", "Traffic.", 4.0),
        ("Anna", "Really?!", 5.0),
        ("BOB", "Hello there.", 7.0),
    ]
    assert segments[1].end == segments[2].start == 5.0 and segments[2].end == 6.0


@pytest.mark.parametrize(
    "parser, text, line, what",
    [
        (parse_srt, "1\n00:00:01,000 -> 00:00:02,000\nHi\n", 2, "timing line"),
        (parse_srt, "1\n00:00:01,000 --> 00:00:02,000\nHi\n\nx\n00:00:03,000 --> 00:00:04,000\nYo\n", 5, "cue number"),
        (parse_srt, "1\n00:00:05,000 --> 00:00:02,000\nHi\n", 2, "before it starts"),
        (parse_vtt, "00:01.000 --> 00:02.000\nHi\n", 1, "WEBVTT"),
        (parse_vtt, "WEBVTT\n\n00:01.000 --> 00:02.000\nHi\n\n00:03.000 --> 00:0x.000\nYo\n", 6, "cue timing"),
        (parse_vtt, "WEBVTT\n\nid\n00:01.000 --> 00:02.000\n", 4, "no text"),
    ],
)
def test_malformed_subtitles_name_the_line(parser, text, line, what):
    with pytest.raises(ValueError, match=rf"line {line}: .*{what}"):
        parser(text, "scene")


def test_read_subtitles_by_suffix(tmp_path):
    (tmp_path / "a.vtt").write_text(VTT)
    assert len(read_subtitles(tmp_path / "a.vtt")) == 4
    (tmp_path / "a.txt").write_text(SRT)
    with pytest.raises(ValueError, match=r"--transcript-file: .*\.srt\) or WebVTT"):
        read_subtitles(tmp_path / "a.txt")
    with pytest.raises(FileNotFoundError, match="--transcript-file: no such file"):
        read_subtitles(tmp_path / "missing.srt")


def test_timed_segments_in_transcripts():
    t = BundledTranscript.from_value([{"text": "Hi.", "start": 1.0, "end": 2.0, "speaker": "Anna"}, ("A man:", "Yo.")])
    assert t.segments[0] == TranscriptSegment("", "Hi.", 1.0, 2.0, "Anna") and not t.segments[1].timed
    assert str(t) == "<S>Hi.<E> A man: <S>Yo.<E>"  # times are not read by the encoder
    with pytest.raises(ValueError, match="`end`"):
        TranscriptSegment("", "Hi.", start=2.0, end=1.0)


def test_untimed_segments_are_placed_by_speaking_rate_between_timed_ones():
    untimed = [TranscriptSegment("", "one two three four five"), TranscriptSegment("", "six seven")]
    placed = place_segments([*untimed, seg(20.0, 22.0), TranscriptSegment("", "a b c d e")], 30.0, 2.5)
    assert [s.text for s in placed] == ["one two three four five", "six seven", "words", "a b c d e"]
    assert [s.end - s.start for s in placed[:2]] == pytest.approx([2.0, 0.8])  # 5 and 2 words at 2.5 a second
    assert 0 < placed[0].start < placed[0].end < placed[1].start < placed[1].end < 20.0  # evenly spaced before
    assert 22.0 < placed[3].start and placed[3].end < 30.0
    squeezed = place_segments([TranscriptSegment("", " ".join(["w"] * 100))], 10.0, 2.5)  # 40 s of words in 10 s
    assert (squeezed[0].start, squeezed[0].end) == (0.0, 10.0)
    with pytest.raises(ValueError, match="words_per_second"):
        place_segments(untimed, 10.0, 0)


# ----------------------------------------------------------------------------------------------------------------------
# Planning
# ----------------------------------------------------------------------------------------------------------------------


def check_plan(windows: list[Window], segments, duration: float, max_window: float, overlap: float) -> None:
    assert windows[0].start == 0 and windows[-1].end == duration  # the whole video
    for w, after in zip(windows, windows[1:]):
        assert after.start <= w.end and w.end - after.start == pytest.approx(overlap)  # neighbours overlap
        assert after.start > w.start and after.end > w.end
    for w in windows:
        assert w.duration <= max_window + 1e-9
    owned = [s for w in windows for s in w.segments]
    assert sorted(owned, key=lambda s: s.start) == sorted(segments, key=lambda s: s.start)  # each exactly once
    for w in windows:
        for s in w.segments:
            assert w.start <= s.start and s.end <= w.end  # whole, in its window
    for w, after in zip(windows, windows[1:]):
        cut = (after.start + w.end) / 2
        assert not any(s.start + 1e-9 < cut < s.end - 1e-9 for s in segments)  # never inside a segment


def test_plan_cuts_in_the_pauses():
    segments = [seg(0.5, 3.0), seg(3.2, 6.8), seg(8.6, 12.0), seg(12.1, 15.0), seg(17.5, 19.0), seg(19.2, 24.0)]
    windows = plan_windows(25.0, segments, 10.0, 1.0)
    check_plan(windows, segments, 25.0, 10.0, 1.0)
    assert [x for w in windows for x in (w.start, w.end)] == pytest.approx([0, 8.2, 7.2, 16.75, 15.75, 25])  # mid-pause
    for w, after in zip(windows, windows[1:]):  # the crossfade is clear of speech
        assert not any(s.start < w.end and after.start < s.end for s in segments)


def test_plan_without_pauses_cuts_between_segments():
    segments = [seg(k * 1.5, (k + 1) * 1.5) for k in range(20)]  # back to back: 30 s of speech
    windows = plan_windows(30.0, segments, 10.0, 1.0)
    check_plan(windows, segments, 30.0, 10.0, 1.0)
    cuts = [(w.end + after.start) / 2 for w, after in zip(windows, windows[1:])]
    assert all(any(abs(c - s.end) < 1e-9 for s in segments) for c in cuts)  # at segment boundaries


@pytest.mark.parametrize("seed", range(12))
def test_plan_properties_on_random_timings(seed):
    rng = np.random.default_rng(seed)
    duration = float(rng.uniform(10.5, 200))
    max_window, overlap = float(rng.choice([10.0, 8.0, 6.0])), float(rng.choice([0.0, 0.5, 1.0, 1.5]))
    segments, t = [], float(rng.uniform(0, 2))
    while True:
        length = float(rng.uniform(0.3, max_window - 2 * overlap - 0.1))
        if t + length > duration:
            break
        segments.append(seg(t, t + length))
        t += length + float(rng.choice([0.0, 0.1, rng.uniform(0, 3)]))
    windows = plan_windows(duration, segments, max_window, overlap)
    check_plan(windows, segments, duration, max_window, overlap)
    assert len(windows) <= np.ceil(duration / (max_window / 2 - 1.5 * overlap)) + 1  # progress: linear in length


def test_plan_edge_cases_and_errors():
    assert [(w.start, w.end) for w in plan_windows(7.0, [seg(1, 2)])] == [(0.0, 7.0)]
    windows = plan_windows(40.0, [], 10.0, 1.0)  # no speech: full windows
    assert [(w.start, w.end) for w in windows] == [(0.0, 10.0), (9.0, 19.0), (18.0, 28.0), (27.0, 37.0), (36.0, 40.0)]
    with pytest.raises(ValueError, match="lasts 9.00 s; a window holds segments of at most"):
        plan_windows(30.0, [seg(5.0, 14.0)], 10.0, 1.0)
    with pytest.raises(ValueError, match="no times"):
        plan_windows(30.0, [TranscriptSegment("", "hi")])
    with pytest.raises(ValueError, match="overlap_seconds"):
        plan_windows(30.0, [], 10.0, 5.0)


# ----------------------------------------------------------------------------------------------------------------------
# Joining
# ----------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("duration", [25.0, 25.0037, 31.99994])
def test_join_is_exactly_the_length_with_equal_power_crossfades(duration):
    windows = plan_windows(duration, [], 10.0, 1.0)
    total = int(duration * 16000)
    lengths = [int(w.duration * 16000) for w in windows]  # what each one-window call returns
    ones = [np.ones(n, np.float32) for n in lengths]
    joined = join_windows(ones, windows, total, gains=[1.0] * len(windows))
    assert joined.shape == (total,)
    odd = join_windows([x * (k % 2) for k, x in enumerate(ones)], windows, total, gains=[1.0] * len(windows))
    even = join_windows([x * (1 - k % 2) for k, x in enumerate(ones)], windows, total, gains=[1.0] * len(windows))
    np.testing.assert_allclose(odd**2 + even**2, 1.0, atol=1e-5)  # fade-in^2 + fade-out^2 = 1 at every sample
    overlap = slice(round(windows[1].start * 16000), round(windows[0].end * 16000))
    assert 0 < even[overlap][0] and even[overlap][-1] < 0.01 and odd[overlap][0] < 0.01  # fades over the overlap
    assert np.all(joined[: overlap.start] == 1)


def test_loudness_matched_between_windows():
    windows = plan_windows(19.0, [], 10.0, 1.0)
    t = np.arange(160000) / 16000
    loud, quiet = 0.5 * np.sin(2 * np.pi * 997 * t), 0.3 * np.sin(2 * np.pi * 997 * t)
    # BS.1770's calibration: a 997 Hz sine of amplitude a reads 20 log10(a / sqrt 2) LUFS (to a few hundredths of a dB)
    assert loudness(loud) == pytest.approx(0.5 / np.sqrt(2), rel=1e-2) and loudness(np.zeros(16000)) == 0
    assert loudness(loud[:4000]) == 0  # shorter than one gating block
    speech_band = 0.5 * np.sin(2 * np.pi * 3000 * t)  # K-weighting: the same amplitude reads louder at 3 kHz
    assert loudness(speech_band) > 1.1 * loudness(loud)
    gains = window_gains([loud, quiet])
    assert gains == [pytest.approx(0.8, rel=1e-3), pytest.approx(4 / 3, rel=1e-3)]  # both to their median level
    joined = join_windows([loud, quiet], windows, 304000)
    assert loudness(joined[:140000]) == pytest.approx(loudness(joined[170000:]), rel=1e-3)
    limit = 10 ** (6 / 20)  # at most 6 dB; silent windows are left alone
    assert window_gains([loud, quiet / 10, np.zeros(10), quiet]) == [pytest.approx(0.6), limit, 1.0, 1.0]


# ----------------------------------------------------------------------------------------------------------------------
# Voices
# ----------------------------------------------------------------------------------------------------------------------


def test_voice_continuity_wiring():
    w0 = Window(0, 0.0, 10.0, (seg(1.0, 2.0, speaker="A"), seg(2.0, 5.0, speaker="B"), seg(6.0, 8.0, speaker="A")))
    audio = np.arange(160000, dtype=np.float32) + 1
    voices = speaker_speech(audio, w0)
    np.testing.assert_array_equal(voices["A"], np.concatenate([audio[16000:32000], audio[96000:128000]]))
    assert len(voices["B"]) == 48000  # capped at 3 s
    generated = {k: (0, v) for k, v in voices.items()}
    w1 = Window(1, 9.0, 19.0, (seg(10.0, 11.0, speaker="B"), seg(12.0, 13.0, speaker="A"), seg(14, 15, speaker="C")))
    reference, sources = window_references(w1, {}, generated)
    assert sources == {"B": 0, "A": 0} and reference[0] is voices["B"] and reference[1] is voices["A"]
    reference, sources = window_references(w1, {"A": "a.wav"}, generated)
    assert sources == {"B": 0, "A": "reference"} and reference[1] == "a.wav"
    reference, sources = window_references(w1, {}, {"A": (0, voices["A"])})
    assert reference is None and sources == {}  # the first speaker has no voice yet: none (the packing is positional)
    reference, sources = window_references(Window(2, 18.0, 25.0, (seg(19, 20, speaker="A"),)), {}, generated)
    assert reference is voices["A"] and sources == {"A": 0}


# ----------------------------------------------------------------------------------------------------------------------
# Frames, window by window
# ----------------------------------------------------------------------------------------------------------------------


def test_read_frame_windows_take_the_whole_video_readers_frames(tmp_path):
    video = make_test_video(tmp_path / "v.mp4", seconds=6.0, size=(64, 32), audio=False)
    whole = read_frames(video, (25, 8))
    spans = [(0.0, 3.0), (2.0, 5.0), (4.5, None)]
    windows = list(read_frame_windows(video, (25, 8), spans))
    assert len(windows) == 3
    for (start, end), frames in zip(spans, windows):
        end = 6.0 if end is None else end
        for rate in (25, 8):
            first = round(start * rate)
            assert len(frames[rate]) == int((end - start) * rate)
            np.testing.assert_array_equal(frames[rate], whole[rate][first : first + len(frames[rate])])
    np.testing.assert_array_equal(read_frames(video, (25,), 5.0, start=2.0)[25], windows[1][25])
    off_grid = read_frames(video, (25,), 3.0, start=1.01)[25]  # ticks 1.01 + i / 25: frame int(25 * t + 1e-5)
    assert [bright_column(f) for f in off_grid[:3]] == [(k * 7) % 64 for k in (25, 26, 27)]
    with pytest.raises(ValueError, match="order of their start"):
        list(read_frame_windows(video, (25,), [(2.0, 3.0), (1.0, 2.0)]))


# ----------------------------------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------------------------------


def test_a_long_video_through_the_long_form_pipeline(pipe, tmp_path, monkeypatch):
    starts = []  # what each window's conditions are embedded with (the real method runs)
    embed = pipe.transformer.embed_conditions
    monkeypatch.setattr(
        pipe.transformer, "embed_conditions", lambda **kw: starts.extend(kw["seconds_start"].tolist()) or embed(**kw)
    )
    video = str(make_test_video(tmp_path / "long.mp4", seconds=21.0, size=(64, 36), audio=False))
    segments = [
        {"text": "Hello there.", "start": 1.0, "end": 3.0, "speaker": "A"},
        {"text": "Hi.", "start": 3.5, "end": 4.5, "speaker": "B"},
        {"text": "How are you?", "start": 11.0, "end": 13.0, "speaker": "A"},
        {"text": "Fine.", "start": 17.0, "end": 18.5, "speaker": "A"},
    ]
    voice = 0.3 * np.sin(np.arange(48000) / 5).astype(np.float32)
    long_pipe = CineDubLongFormPipeline.from_pipe(pipe)
    assert all(getattr(long_pipe, name) is component for name, component in pipe.components.items())  # shared
    out = long_pipe(
        video=video,
        transcript=segments,
        reference_audio={"B": voice},
        speaker_descriptions={"A": "a man"},
        num_inference_steps=2,
        generator=torch.Generator().manual_seed(0),
        return_windows=True,
    )
    total = int(probed_duration(video) * 16000)
    assert out.audios.shape == (1, 1, total) and out.audio_lengths == [total]
    assert [(w.window.start, w.window.end) for w in out.windows] == [(0.0, 8.25), (7.25, 15.5), (14.5, 21.0)]
    assert starts == [0.0, 7.25, 14.5]  # each window's own seconds_start
    assert out.windows[0].transcript == "A man says: <S>Hello there.<E> B says: <S>Hi.<E>"
    assert out.windows[0].reference_sources == {}  # A speaks first and has no voice yet
    assert out.windows[1].reference_sources == {"A": 0}  # A's own speech from window 0
    assert out.windows[2].reference_sources == {"A": 1}
    for w in out.windows:
        assert len(w.audio) == int(w.window.duration * 16000) and np.abs(w.audio).max() > 0
    assert np.isfinite(out.audios).all() and np.abs(out.audios).max() > 0
    with pytest.raises(ValueError, match="`speaker_descriptions` names \\['Z'\\]"):
        long_pipe(video=video, transcript=segments, speaker_descriptions={"Z": "a cat"})
    with pytest.raises(ValueError, match="max_window_seconds"):
        long_pipe(video=video, transcript=segments, max_window_seconds=12)
    # the one-window pipeline points long videos and timed segments to the long-form one, before any work
    with pytest.raises(ValueError, match="lasts 21.00 s .* `CineDubLongFormPipeline.from_pipe"):
        pipe(video=video, transcript="A man says: <S>Hi.<E>")
    with pytest.raises(ValueError, match="timed segments: .* `CineDubLongFormPipeline.from_pipe"):
        pipe(video=video, transcript=segments)


def test_from_pipe_keeps_each_components_dtype(pipe):
    mixed = copy.deepcopy(pipe)
    mixed.transformer.to(torch.bfloat16)
    long_pipe = CineDubLongFormPipeline.from_pipe(mixed)  # diffusers' from_pipe would cast all to float32
    assert long_pipe.transformer.dtype == torch.bfloat16 and long_pipe.vae.dtype == torch.float32
    assert long_pipe.config.crop == mixed.config.crop
    with pytest.raises(ValueError, match="not components"):
        CineDubLongFormPipeline.from_pipe(pipe, unet=None)


def test_seconds_start_is_a_condition_and_zero_by_default(pipe):
    features = {
        "clip_embeds": [torch.ones(16, 32)],
        "sync_embeds": [torch.ones(48, 24)],
        "audio_prompt": "a drum",
        "duration": 2.0,
        "num_inference_steps": 2,
        "output_type": "latent",
    }
    run = [pipe(**features, seconds_start=s, generator=torch.Generator().manual_seed(0)).audios for s in (None, 0, 30)]
    assert torch.equal(run[0], run[1]) and not torch.allclose(run[0], run[2])
    with pytest.raises(ValueError, match="`seconds_start` must be seconds >= 0"):
        pipe(**features, seconds_start=-1)
