"""Voices from the video's own sound track (`cinedub dub --voices-from-video`), on CineDub-Synth clips with exact truth:
their mix on the audio track, each speaker's true segments and reference recordings in the manifest."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from cinedub_diffusers.cli import main
from cinedub_diffusers.longform import speaker_key
from cinedub_diffusers.synthetic import SynthOptions, generate_clip
from cinedub_diffusers.testing import make_test_video
from cinedub_diffusers.transcript import read_subtitles
from cinedub_diffusers.voices_from_video import (
    GUARD_SECONDS,
    TooLittleSpeech,
    choose_voices,
    voices_from_video,
    write_voices,
)

pytestmark = pytest.mark.usefixtures("one_thread")
SEED = 2  # clips 1, 2, 3 of this seed hold 1, 2 and 3 speakers, each with enough clean speech
PAD = 0.25  # subtitle cues are looser than the speech: the VAD, not the cue, must find where it starts and ends
FRENCH = ["Où étais-tu ?", "Dehors.", "Toute la nuit ?", "Est-ce que ça compte ?"]  # the cross-lingual case


def _srt(row: dict, path: Path, texts: list[str] | None = None, named: bool = True) -> Path:
    """The clip's subtitles from its true segments, each cue widened by up to PAD, `NAME: text`."""
    cues, segments = [], row["segments"]
    for n, s in enumerate(segments, 1):  # widened, up to halfway to the neighbouring lines (cues do not overlap)
        low = (segments[n - 2]["end"] + s["start"]) / 2 if n > 1 else 0.0
        high = (s["end"] + segments[n]["start"]) / 2 if n < len(segments) else row["dur"]
        start, end = max(low, s["start"] - PAD), min(high, s["end"] + PAD)
        text = texts[(n - 1) % len(texts)] if texts else s["text"]
        stamp = [
            f"{int(t // 3600):02d}:{int(t % 3600 // 60):02d}:{t % 60:06.3f}".replace(".", ",") for t in (start, end)
        ]
        cues.append(f"{n}\n{stamp[0]} --> {stamp[1]}\n{s['speaker'] + ': ' if named else ''}{text}\n")
    path.write_text("\n".join(cues))
    return path


@pytest.fixture(scope="module")
def clips(tmp_path_factory) -> dict[int, tuple[dict, Path]]:
    """{speakers: (manifest row, folder)} for 1-, 2- and 3-speaker clips of 13-15 s, speech with effects."""
    out = tmp_path_factory.mktemp("synth")
    rows = {}
    for k in (1, 2, 3):
        options = SynthOptions(speakers=(k, k), duration=(13.0, 15.0), tasks=("v2sa",))
        row = generate_clip(k, SEED, options, out)
        assert len(row["speakers"]) == k and row["effect_kinds"]
        rows[k] = (row, out)
    return rows


@pytest.fixture(scope="module")
def encoder():
    pytest.importorskip("resemblyzer")
    from cinedub_diffusers.evaluation.speaker import Resemblyzer

    return Resemblyzer()


@pytest.mark.parametrize("k", [1, 2, 3])
def test_each_voice_is_its_own_speakers_clean_speech(clips, encoder, tmp_path, k):
    from cinedub_diffusers.evaluation.speaker import similarity

    row, root = clips[k]
    segments = read_subtitles(_srt(row, tmp_path / "scene.srt"))
    choices = voices_from_video(root / row["video_path"], segments)
    assert sorted(choices) == sorted(s["id"] for s in row["speakers"])
    speech = sf.read(root / row["speech_wav"], dtype="float32")[0]

    def ref(folder: Path, speaker: dict) -> np.ndarray:
        return encoder.embed(sf.read(folder / speaker["ref_wav"], dtype="float32")[0])

    for key, choice in choices.items():
        own = next(s for s in row["speakers"] if s["id"] == key)
        truth = [(s["start"], s["end"]) for s in row["segments"] if s["speaker"] == key]
        cues = [(s.start, s.end) for s in segments if speaker_key(s) != key]
        assert 1.5 <= choice.seconds <= 3.0 + 1e-9 and choice.clean_seconds >= choice.seconds - 1e-6
        for a, b in choice.spans:  # inside the speaker's true speech (to a 10 ms frame and one of slack) ...
            assert any(t0 - 0.02 <= a < b <= t1 + 0.02 for t0, t1 in truth), (key, a, b, truth)
            for c0, c1 in cues:  # ... and at least the guard away from every other speaker's cue
                assert b <= c0 - GUARD_SECONDS + 1e-6 or a >= c1 + GUARD_SECONDS - 1e-6, (key, a, b, c0, c1)
        embedding, reference = encoder.embed(choice.audio), ref(root, own)
        # rivals: the clip's other speakers; alone in a clip, other clips' voices that the oracle tells apart from
        # this speaker's true speech (Resemblyzer hears some espeak-ng voices, en-us and en-gb-x-rp, as one)
        true_speech = encoder.embed(np.concatenate([speech[int(a * 16000) : int(b * 16000)] for a, b in truth]))
        rivals = [ref(root, s) for s in row["speakers"] if s["id"] != key]
        for other, folder in clips.values():
            for s in other["speakers"]:
                if k == 1 and other is not row and s["voice"] != own["voice"]:
                    rival = ref(folder, s)
                    if similarity(true_speech, rival) < similarity(true_speech, reference):
                        rivals.append(rival)
        margin = similarity(embedding, reference) - max(similarity(embedding, r) for r in rivals)
        assert margin > 0, (key, margin)


def test_the_cli_writes_the_voices_beside_the_dub(clips, tmp_path, capsys):
    row, root = clips[2]
    subtitles = _srt(row, tmp_path / "scene.fr.srt", FRENCH)  # a translation: any transcript is accepted
    out = tmp_path / "out"
    argv = ["dub", str(root / row["video_path"]), "--transcript-file", str(subtitles), "--voices-from-video"]
    argv += ["--model", "tiny-random", "--steps", "2", "--out", str(out)]
    assert main(argv) == 0, capsys.readouterr().err
    assert (out / "clip.wav").is_file() and (out / "clip.dubbed.mp4").is_file()
    summary = json.loads((out / "voices" / "voices.json").read_text())
    expected = voices_from_video(root / row["video_path"], read_subtitles(subtitles))
    assert sorted(summary["speakers"]) == sorted(expected) == ["spk0", "spk1"]
    for key, choice in expected.items():
        entry = summary["speakers"][key]
        assert [(s["start"], s["end"]) for s in entry["spans"]] == choice.spans
        assert all(s["snr_db"] >= 10 and 0 <= s["flatness"] <= 1 for s in entry["spans"])
        audio, rate = sf.read(out / "voices" / entry["file"], dtype="float32")
        assert rate == 16000 and np.abs(audio - choice.audio).max() < 1e-4  # 16-bit PCM of what the model cloned

    # --voice overrides one speaker; the other is still taken from the video
    argv += ["--voice", f"spk1={root / row['speakers'][1]['ref_wav']}", "--overwrite"]
    assert main(argv) == 0, capsys.readouterr().err
    summary = json.loads((out / "voices" / "voices.json").read_text())
    assert list(summary["speakers"]) == ["spk0"] and summary["given"] == {
        "spk1": str(root / row["speakers"][1]["ref_wav"])
    }
    assert sorted(p.name for p in (out / "voices").iterdir()) == ["spk0.wav", "voices.json"]


def test_each_window_clones_at_most_the_two_voices_of_its_speakers(clips, pipe):
    from cinedub_diffusers import CineDubLongFormPipeline

    row, root = clips[3]
    segments = [
        {"text": s["text"], "start": s["start"], "end": s["end"], "speaker": s["speaker"]} for s in row["segments"]
    ]
    long_pipe = CineDubLongFormPipeline.from_pipe(pipe)
    out = long_pipe(
        video=str(root / row["video_path"]),
        transcript=segments,
        voices_from_video=True,
        max_window_seconds=6.0,
        num_inference_steps=2,
        return_windows=True,
    )
    assert len(out.windows) >= 3
    for result in out.windows:
        speakers = result.window.speakers()
        assert list(result.reference_sources) == speakers[:2]  # every speaker has a voice from the video
        assert set(result.reference_sources.values()) <= {"reference"}


def _refused(argv: list[str], out: Path, capsys) -> str:
    assert main([*argv, "--model", "tiny-random", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "random weights" not in err and len(err.splitlines()) == 1, err  # one line, before the model loads
    assert not out.exists() or not any(out.iterdir())  # nothing written
    return err


def test_refusals_come_before_the_model_and_write_nothing(clips, tmp_path, capsys):
    row, root = clips[2]
    video, out = str(root / row["video_path"]), tmp_path / "out"
    full = _srt(row, tmp_path / "full.srt")

    make_test_video(tmp_path / "silent.mp4", seconds=14.0, size=(64, 36), audio=False)
    err = _refused(
        ["dub", str(tmp_path / "silent.mp4"), "--transcript-file", str(full), "--voices-from-video"], out, capsys
    )
    assert "VIDEO:" in err and "has no audio track" in err

    spk1 = next(s for s in row["segments"] if s["speaker"] == "spk1")  # spk1 keeps 0.8 s of one line
    short = dict(row, segments=[s for s in row["segments"] if s["speaker"] == "spk0"])
    short["segments"].append(dict(spk1, start=spk1["start"] + PAD, end=spk1["start"] + PAD + 0.8))
    short["segments"].sort(key=lambda s: s["start"])
    err = _refused(
        ["dub", video, "--transcript-file", str(_srt(short, tmp_path / "short.srt")), "--voices-from-video"],
        out,
        capsys,
    )
    assert "--voices-from-video: spk1 has " in err and " s of clean speech" in err and "--voice spk1=FILE" in err

    unnamed = _srt(row, tmp_path / "unnamed.srt", named=False)
    err = _refused(["dub", video, "--transcript-file", str(unnamed), "--voices-from-video"], out, capsys)
    assert "--voices-from-video: no segment names its speaker" in err

    err = _refused(["dub", video, "--transcript", "A man says: <S>Hello.<E>", "--voices-from-video"], out, capsys)
    assert "--voices-from-video: give the transcript as timed, speaker-labelled subtitles" in err

    err = _refused(["dub", video, "--transcript-file", str(full), "--voice", "Zoe=x.wav"], out, capsys)
    assert "--voice Zoe=x.wav: Zoe speaks no cue" in err
    both = ["--voices-from-video", "--reference-audio", str(root / row["speakers"][0]["ref_wav"])]
    err = _refused(["dub", video, "--transcript-file", str(full), *both], out, capsys)
    assert "--voices-from-video and --reference-audio" in err

    (out / "voices").mkdir(parents=True)
    argv = ["dub", video, "--transcript-file", str(full), "--voices-from-video", "--model", "tiny-random"]
    assert main([*argv, "--out", str(out)]) == 1
    assert "voices exists; pass --overwrite to replace it" in capsys.readouterr().err


def test_too_little_speech_names_the_speaker_and_the_seconds():
    rate = 16000
    t = np.arange(4 * rate) / rate
    voiced = sum(np.sin(2 * np.pi * f * t) / n for n, f in enumerate((150, 300, 450, 600, 900, 1200), 1))
    audio = (0.3 * voiced * (t < 3.0)).astype(np.float32)  # 3 s of a harmonic "voice", then silence
    segments = [
        {"text": "a", "start": 0.0, "end": 2.0, "speaker": "A"},
        {"text": "b", "start": 2.0, "end": 4.0, "speaker": "B"},  # B: 1 s of sound, all within A's guard or after
    ]
    choices = choose_voices(audio, segments, speakers=["A"])
    assert choices["A"].spans and choices["A"].spans[-1][1] <= 2.0 - GUARD_SECONDS + 1e-6
    with pytest.raises(TooLittleSpeech) as caught:
        choose_voices(audio, segments)
    assert caught.value.speaker == "B" and caught.value.seconds == pytest.approx(0.8, abs=0.05)
    assert str(caught.value).startswith("B has 0.")
    with pytest.raises(ValueError, match="has no times"):
        choose_voices(audio, [{"text": "a", "speaker": "A"}])


def test_write_voices_replaces_the_folder_whole(tmp_path):
    rate = 16000
    audio = (0.1 * np.sin(2 * np.pi * 200 * np.arange(2 * rate) / rate)).astype(np.float32)
    from cinedub_diffusers.voices_from_video import VoiceChoice

    choices = {"Dr. A/B": VoiceChoice("Dr. A/B", audio, [(1.0, 3.0)], [{"snr_db": 30.0, "flatness": 0.01}], 2.0)}
    (tmp_path / "voices").mkdir()
    (tmp_path / "voices" / "old.wav").write_bytes(b"x")
    write_voices(tmp_path / "voices", choices, {"C": "c.wav"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["voices"]
    assert sorted(p.name for p in (tmp_path / "voices").iterdir()) == ["Dr. A_B.wav", "voices.json"]
    summary = json.loads((tmp_path / "voices" / "voices.json").read_text())
    assert summary["speakers"]["Dr. A/B"]["file"] == "Dr. A_B.wav" and summary["given"] == {"C": "c.wav"}
