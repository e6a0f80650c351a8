"""CineDub-Synth: determinism, schema, and ground truth checked against the files by independent measurements."""

import filecmp
import json
import re
from pathlib import Path

import av
import numpy as np
import pytest
import soundfile as sf

from cinedub_diffusers.synthetic import CORPUS_VERSION, SynthOptions, generate_clip, generate_corpus
from cinedub_diffusers.synthetic.corpus import CASTS, TURN_JITTER_PITCH, TURN_JITTER_WPM
from cinedub_diffusers.synthetic.render import MOUTH_RGB, PROPS_TOP, VOWEL_STARTS
from cinedub_diffusers.synthetic.speech import ALL_VOICES, DEFAULT_PITCH, DEFAULT_RATE_WPM, SAMPLE_RATE, VOICES, Espeak
from cinedub_diffusers.transcript import BundledTranscript
from cinedub_diffusers.validation import validate_request
from cinedub_diffusers.video_processor import resize_for_clip, synchformer_pixel_values

SEED, CLIPS = 7, 6


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> tuple[Path, list[dict]]:
    out = tmp_path_factory.mktemp("synth") / "corpus"
    manifest = generate_corpus(out, CLIPS, seed=SEED, options=SynthOptions(duration=(3.0, 6.0)), workers=2)
    return out, [json.loads(line) for line in manifest.read_text().splitlines()]


def _rows(corpus, task=None):
    return [r for r in corpus[1] if task is None or task in r["task"]]


def test_same_seed_gives_identical_files_wherever_written(corpus, tmp_path):
    out, rows = corpus
    again = generate_corpus(
        tmp_path / "elsewhere", CLIPS, seed=SEED, options=SynthOptions(duration=(3.0, 6.0)), workers=1
    )
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again.parent) for p in again.parent.rglob("*") if p.is_file())
    assert all(filecmp.cmp(out / f, again.parent / f, shallow=False) for f in files)
    other = generate_corpus(tmp_path / "other", 1, seed=SEED + 1, options=SynthOptions(duration=(3.0, 6.0)), workers=1)
    assert (other.parent / "synth_00000/clip.mp4").read_bytes() != (out / "synth_00000/clip.mp4").read_bytes()


def test_manifest_rows_are_valid_released_requests(corpus):
    out, rows = corpus
    assert {r["task"] for r in rows} <= {"v2s", "v2a", "v2sa"}
    for row in rows:
        assert row["corpus_version"] == CORPUS_VERSION == 3
        assert validate_request(row, row["task"]) == row["task"] == validate_request(row)
        assert (out / row["video_path"]).is_file()
        if row["task"] == "v2a":
            assert row["trans_cap"] == "none_speech" and "ref_wav" not in row
            continue
        transcript = BundledTranscript.parse(row["trans_cap"])
        assert [s.text for s in transcript.segments] == [s["text"] for s in row["segments"]]
        assert transcript.flat() == row["flat_transcript"]
        starts = [s["start"] for s in row["segments"]]
        assert starts == sorted(starts)  # chronological
        for speaker in row["speakers"]:  # descriptions identify each character by appearance, a voice by gender
            described = [s["description"] for s in row["segments"] if s["speaker"] == speaker["id"]]
            assert described and all(speaker["color"] in d and speaker["voice_description"] in d for d in described)
            assert speaker["voice_description"] == f"a {ALL_VOICES[speaker['voice']].gender}"
            assert not any(v.description in row["trans_cap"] for v in ALL_VOICES.values())
            assert speaker["text"] == " ".join(s["text"] for s in row["segments"] if s["speaker"] == speaker["id"])
        refs = row["ref_wav"] if isinstance(row["ref_wav"], list) else [row["ref_wav"]]
        assert refs == [s["ref_wav"] for s in row["speakers"]]


def _decode_video(path: Path) -> tuple[list[np.ndarray], float]:
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        return frames, float(stream.average_rate)


def test_every_file_plays_back_at_the_stated_duration(corpus):
    out, rows = corpus
    for row in rows:
        frames, fps = _decode_video(out / row["video_path"])
        assert fps == row["fps"] and len(frames) == round(row["duration"] * fps)
        assert frames[0].shape == (row["size"][1], row["size"][0], 3)
        with av.open(str(out / row["video_path"])) as container:
            audio = np.concatenate([f.to_ndarray()[0] for f in container.decode(audio=0)])
        assert abs(len(audio) - row["duration"] * SAMPLE_RATE) <= 2048  # AAC priming / last frame padding
        for key in ("mix_wav", "speech_wav", "sfx_wav"):
            with av.open(str(out / row[key])) as container:
                n = sum(f.samples for f in container.decode(audio=0))
            assert n == round(row["duration"] * SAMPLE_RATE), key
        for speaker in row["speakers"]:
            assert sf.info(out / speaker["ref_wav"]).frames == 3 * SAMPLE_RATE


def test_mix_is_speech_plus_effects(corpus):
    out, rows = corpus
    for row in rows:
        mix, speech, sfx = (sf.read(out / row[k], dtype="float32")[0] for k in ("mix_wav", "speech_wav", "sfx_wav"))
        assert np.abs(mix - (speech + sfx)).max() <= 2.5 / 32768  # three 16-bit roundings
        if row["task"] == "v2sa":
            ratio = 10 * np.log10(np.sum(speech.astype(np.float64) ** 2) / np.sum(sfx.astype(np.float64) ** 2))
            assert abs(ratio - row["speech_to_effects_db"]) < 0.05


def _intervals(mask: np.ndarray, step: float) -> list[tuple[float, float]]:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    return [(a * step, b * step) for a, b in zip(edges[::2], edges[1::2])]


def test_open_mouths_in_the_video_overlap_recorded_vowels(corpus):
    """Measure each visible mouth in the decoded frames; every open interval must overlap that speaker's vowels."""
    out, rows = corpus
    checked = 0
    for row in _rows(corpus, "v2s"):
        frames, fps = _decode_video(out / row["video_path"])
        for speaker in row["speakers"]:
            vowels = [
                (p["start"], p["end"])
                for p in row["phonemes"]
                if p["speaker"] == speaker["id"] and p["phoneme"][0] in VOWEL_STARTS
            ]
            openness = np.zeros(len(frames))
            visible = np.zeros(len(frames), bool)
            for shot in row["shots"]:
                box = shot["visible"].get(speaker["id"], {}).get("mouth_box")
                for i in range(int(round(shot["start"] * fps)), int(round(shot["end"] * fps))):
                    if box is not None:
                        x0, y0, x1, y1 = box
                        patch = frames[i][y0:y1, x0:x1].astype(int)
                        dark = np.abs(patch - np.array(MOUTH_RGB)).sum(-1) < 90
                        openness[i], visible[i] = dark.mean(), True
            open_runs = _intervals(visible & (openness > 0.3), 1 / fps)
            seen_vowels = [
                v for v in vowels if v[1] - v[0] >= 1 / fps and visible[int(v[0] * fps) : int(v[1] * fps)].any()
            ]
            if seen_vowels:  # a speaker heard only off-screen has no mouth to see
                assert open_runs, f"{row['id']} {speaker['id']}: no open mouth seen"
            for start, end in open_runs:
                assert any(v0 < end and v1 > start for v0, v1 in vowels), (row["id"], speaker["id"], start, end)
            open_outside_speech = [
                i
                for i in range(len(frames))
                if visible[i]
                and openness[i] > 0.3
                and not any(s["start"] <= i / fps < s["end"] for s in row["segments"])
            ]
            assert not open_outside_speech
            checked += len(open_runs)
    assert checked > 5


# Least changed-pixel area of each event at the Synchformer's 96 px (letterboxed) and at CLIP's 64 px; version 1 of
# the drawing measured at most 16 (ball), 16 (lamp), 4 (drum) and 24 (wide-shot mouth) pixels at 96 px.
MIN_CHANGED = {"ball": (40, 30), "lamp": (300, 200), "drum": (40, 30), "mouth": (40, 30)}


def _changed_at_tower_sizes(frames: np.ndarray, i: int, j: int, box: tuple, size: tuple[int, int]) -> tuple[int, int]:
    """Pixels of source `box` (x0, y0, x1, y1) that differ between frames i and j (by over 10 % of the range in some
    channel) at the Synchformer's input (one 16-frame segment holding both, as the pipeline makes it: 96 px, `pad`)
    and at CLIP's 64 px."""
    start = max(0, min(i, j, len(frames) - 16))
    segment = synchformer_pixel_values(frames[start : start + 16], size=96, crop="pad")[0].numpy()
    width, height = size
    side = max(width, height)
    left, top = (side - width) // 2, (side - height) // 2
    x0, y0, x1, y1 = ((v + offset) * 96 / side for v, offset in zip(box, (left, top, left, top)))
    diff = np.abs(segment[i - start] - segment[j - start]).max(0)  # in [-1, 1]
    tower = int((diff[int(y0) : int(np.ceil(y1)), int(x0) : int(np.ceil(x1))] > 0.2).sum())
    a, b = resize_for_clip(frames[[i, j]], 64).astype(int)
    x0, y0, x1, y1 = (v * 64 / s for v, s in zip(box, (width, height, width, height)))
    diff = np.abs(a - b).max(-1)
    return tower, int((diff[int(y0) : int(np.ceil(y1)), int(x0) : int(np.ceil(x1))] > 25).sum())


def test_every_event_changes_many_pixels_at_the_towers_input_sizes(corpus):
    """Decoded frames at each effect's onset against the frame before (inside the prop's third of the props band),
    and each visible mouth in a wide shot open on a vowel against closed in silence, at the towers' input sizes."""
    out, rows = corpus
    changed: dict[str, list[tuple[int, int]]] = {kind: [] for kind in MIN_CHANGED}
    for row in rows:
        frames, fps = _decode_video(out / row["video_path"])
        frames, (width, height) = np.stack(frames), row["size"]
        times = np.arange(len(frames)) / fps  # as the renderer's t = i / fps
        for effect in row["effects"]:
            i = int(np.searchsorted(times, effect["onset"]))  # the first frame drawn at or after the onset
            if 1 <= i < len(frames):
                x0 = ("ball", "lamp", "drum").index(effect["type"]) * width / 3
                box = (x0, PROPS_TOP * height, x0 + width / 3, height)
                changed[effect["type"]].append(_changed_at_tower_sizes(frames, i, i - 1, box, (width, height)))
        for shot in (s for s in row["shots"] if s["kind"] == "wide"):
            in_shot = (times >= shot["start"] + 1e-3) & (times < shot["end"] - 1e-3)
            for speaker, seen in shot["visible"].items():
                sounding, vowel = np.zeros(len(frames), bool), np.zeros(len(frames), bool)
                for p in (p for p in row["phonemes"] if p["speaker"] == speaker):
                    sounding |= (times >= p["start"] - 1e-3) & (times < p["end"] + 1e-3)
                    if p["phoneme"][0] in VOWEL_STARTS:
                        vowel |= (times >= p["start"] + 1e-3) & (times < p["end"] - 1e-3)
                closed = np.flatnonzero(in_shot & ~sounding)
                x0, y0, x1, y1 = seen["mouth_box"]
                for k in np.flatnonzero(in_shot & vowel):
                    j = closed[np.argmin(np.abs(closed - k))] if len(closed) else k + 99
                    if abs(j - k) < 16:  # both in one Synchformer segment
                        box = (x0 - 2, y0 - 2, x1 + 2, y1 + 2)
                        changed["mouth"].append(_changed_at_tower_sizes(frames, k, j, box, (width, height)))
    for kind, pairs in changed.items():
        assert len(pairs) >= 5, kind
        least = np.min(pairs, axis=0)
        print(f"\n{kind}: {len(pairs)} events, least changed pixels at 96 px {least[0]}, at CLIP 64 px {least[1]}")
        assert least[0] >= MIN_CHANGED[kind][0] and least[1] >= MIN_CHANGED[kind][1], (kind, least)


def test_energy_speech_activity_agrees_with_word_timings(corpus):
    """An energy detector on speech.wav, independent of espeak's events, against the recorded word spans."""
    out, rows = corpus
    hop = 160  # 10 ms
    ious = []
    for row in _rows(corpus, "v2s"):
        speech, _ = sf.read(out / row["speech_wav"], dtype="float32")
        frames = speech[: len(speech) // hop * hop].reshape(-1, hop)
        energy_db = 10 * np.log10(np.mean(frames**2, axis=1) + 1e-12)
        active = energy_db > energy_db.max() - 35
        active = np.convolve(active, np.ones(9), mode="same") > 0  # bridge stop closures (+-40 ms)
        truth = np.zeros(len(frames), bool)
        for word in row["words"]:
            truth[int(word["start"] * 100) : int(np.ceil(word["end"] * 100))] = True
        ious.append((active & truth).sum() / (active | truth).sum())
    print(f"\nenergy-VAD vs word timings IoU: min {min(ious):.3f}, mean {np.mean(ious):.3f} over {len(ious)} clips")
    assert min(ious) > 0.8


def test_effect_onsets_in_sfx_wav_match_within_one_frame(corpus):
    out, rows = corpus
    hop = 32  # 2 ms
    errors = []
    for row in _rows(corpus, "a"):
        sfx, _ = sf.read(out / row["sfx_wav"], dtype="float32")
        envelope = np.abs(sfx[: len(sfx) // hop * hop]).reshape(-1, hop).max(axis=1)
        window = int(0.1 * SAMPLE_RATE / hop)  # 100 ms either side of an onset
        for effect in row["effects"]:
            others = [e["onset"] for e in row["effects"] if e is not effect]
            if any(0 < effect["onset"] - o < 0.25 for o in others):
                continue  # starts while an earlier sound still rings: no clean rising edge to find
            # a quarter of the loudest envelope around the onset (a lamp's beep may peak at a quarter of a drum's hit)
            lo = max(int(effect["onset"] * SAMPLE_RATE / hop) - window, 0)
            near = envelope[lo : lo + 2 * window]
            threshold = 0.25 * near.max()
            rising = np.flatnonzero((near[1:] > threshold) & (near[:-1] <= threshold)) + 1
            detected = (lo + rising) * hop / SAMPLE_RATE
            error = np.min(np.abs(detected - effect["onset"])) if len(detected) else np.inf
            errors.append(error)
            assert error <= 1 / row["fps"], (row["id"], effect)
    assert len(errors) >= 5
    print(f"\neffect onsets: max error {max(errors) * 1000:.1f} ms over {len(errors)} isolated events")


def test_train_and_test_splits_share_no_sentence(tmp_path):
    manifest = generate_corpus(
        tmp_path / "splits",
        8,
        seed=3,
        options=SynthOptions(duration=(3.0, 4.0), sfx=False, test_fraction=0.5),
        workers=2,
    )
    rows = [json.loads(line) for line in manifest.read_text().splitlines()]
    sentences = {"train": set(), "test": set()}
    for row in rows:
        sentences[row["split"]] |= {s["text"] for s in row["segments"]}
        sentences[row["split"]] |= {t for s in row["speakers"] for t in s["ref_text"].split(". ") if t}
    assert sentences["train"] and sentences["test"]
    normalise = {s.rstrip(".") for s in sentences["train"]} & {s.rstrip(".") for s in sentences["test"]}
    assert not normalise


def test_clear_errors():
    with pytest.raises(ValueError, match="unknown espeak-ng voice 'xx-nope'"):
        Espeak().synthesize("Hello.", "xx-nope")
    with pytest.raises(ValueError, match="--duration: a 1.00 s clip is too short for 3 speaker"):
        generate_clip(0, 0, SynthOptions(speakers=(3, 3), duration=(1.0, 1.0), tasks=("v2s",)), Path("/nonexistent"))
    with pytest.raises(ValueError, match="--speakers must be within 1-3"):
        SynthOptions(speakers=(1, 4))
    with pytest.raises(ValueError, match="--size must be even"):
        SynthOptions(size=(383, 216))
    with pytest.raises(ValueError, match="--voices must be distinct, among .*en\\+grandma.*got xx-nope"):
        SynthOptions(voices=("xx-nope",), speakers=(1, 1))
    with pytest.raises(ValueError, match="--speakers up to 3 needs at least 3 --voices, got 1"):
        SynthOptions(voices=("en+grandma",))


def test_voices_option_casts_only_the_named_voices(tmp_path):
    """`SynthOptions(voices=...)` (`cinedub synth --voices`): a corpus of a voice the default cast lacks; version 2
    names it in the transcript by its description, version 3 by its gender."""
    for version, said in ((2, "an elderly woman with a shaky voice"), (3, ", a woman, ")):
        options = SynthOptions(
            voices=("en+grandma",), speakers=(1, 1), tasks=("v2s",), duration=(2.0, 3.0), version=version
        )
        out = tmp_path / str(version)
        rows = [json.loads(line) for line in generate_corpus(out, 2, options=options, workers=1).open()]
        assert {s["voice"] for r in rows for s in r["speakers"]} == {"en+grandma"}
        assert all(said in r["trans_cap"] and r["corpus_version"] == version for r in rows)


def test_each_character_speaks_at_its_own_pitch_and_rate_and_so_does_its_reference(corpus):
    """Version 3: a line's rate and pitch lie within the jitter of its speaker's, and the reference voice is that
    voice saying its first sentence at the speaker's rate and pitch (re-synthesised here and compared)."""
    out, rows = corpus
    speakers = [(row, s) for row in _rows(corpus, "v2s") for s in row["speakers"]]
    assert len({(s["voice_rate_wpm"], s["voice_pitch"]) for _, s in speakers}) == len(speakers) >= 4
    assert {s["voice"] for _, s in speakers} <= set(CASTS[3])
    for row, speaker in speakers:
        lines = [s for s in row["segments"] if s["speaker"] == speaker["id"]]
        assert all(abs(s["rate_wpm"] - speaker["voice_rate_wpm"]) <= TURN_JITTER_WPM for s in lines)
        assert all(abs(s["pitch"] - speaker["voice_pitch"]) <= TURN_JITTER_PITCH for s in lines)
        reference, rate = sf.read(out / speaker["ref_wav"], dtype="float32")
        first = re.split(r"(?<=[.?!])\s+", speaker["ref_text"])[0]
        spoken = Espeak().synthesize(first, speaker["voice"], speaker["voice_rate_wpm"], speaker["voice_pitch"]).audio
        head = reference[: min(len(spoken), len(reference))]
        gain = float(np.dot(head, spoken[: len(head)]) / np.dot(spoken[: len(head)], spoken[: len(head)]))
        assert rate == SAMPLE_RATE and gain > 0
        assert np.abs(head - gain * spoken[: len(head)]).max() < 1e-3  # the same samples, up to the peak gain
        default = Espeak().synthesize(first, speaker["voice"]).audio[: len(head)]
        assert np.abs(head[: len(default)] - gain * default).max() > 0.05  # and not espeak-ng's default voice


def test_version_2_names_each_of_its_five_voices_and_speaks_references_at_the_default(tmp_path):
    """The corpus the bundled synth-tiny was trained on stays drawable: five voices, each named by its description,
    each reference at espeak-ng's default rate and pitch."""
    options = SynthOptions(speakers=(2, 3), tasks=("v2s",), duration=(6.0, 8.0), version=2)
    rows = [json.loads(line) for line in generate_corpus(tmp_path / "v2", 3, seed=1, options=options).open()]
    for row in rows:
        assert row["corpus_version"] == 2
        for speaker in row["speakers"]:
            assert speaker["voice"] in VOICES and speaker["voice_description"] == VOICES[speaker["voice"]].description
            assert speaker["voice_description"] in row["trans_cap"]
            assert (speaker["voice_rate_wpm"], speaker["voice_pitch"]) == (DEFAULT_RATE_WPM, DEFAULT_PITCH) == (165, 50)
    with pytest.raises(ValueError, match="--version must be one of 2, 3, got 1"):
        SynthOptions(version=1)


def test_missing_espeak_says_how_to_install(monkeypatch):
    monkeypatch.setenv("CINEDUB_ESPEAK_LIBRARY", "/nonexistent/libespeak-ng.so.1")
    with pytest.raises(
        RuntimeError, match="libespeak-ng is not installed: install it with `apt-get install espeak-ng`"
    ):
        Espeak()


def test_output_folder_is_not_overwritten_without_asking(tmp_path):
    target = tmp_path / "mine"
    target.mkdir()
    (target / "keep.txt").write_text("mine")
    with pytest.raises(ValueError, match="pass --overwrite"):
        generate_corpus(target, 1, seed=0)
    assert (target / "keep.txt").read_text() == "mine"


def test_every_sentence_is_in_the_recogniser_grammar(corpus):
    from cinedub_diffusers.synthetic.speech import CONVERSATION, GRID, grammar_jsgf

    jsgf = grammar_jsgf()
    assert "public <sentence> = <grid> | <conversation>;" in jsgf
    lines = {s.lower().rstrip(".?!").replace(",", "") for s in CONVERSATION}
    for row in corpus[1]:
        for segment in row["segments"]:
            words = segment["text"].rstrip(".?!").replace(",", "").split()
            is_grid = len(words) == 6 and all(
                w in GRID[slot] or w.lower() in GRID[slot] or w.capitalize().lower() in [x.lower() for x in GRID[slot]]
                for w, slot in zip(words, GRID)
            )
            assert is_grid or " ".join(words).lower() in lines, segment["text"]


def test_a_failed_corpus_leaves_nothing_behind(tmp_path):
    impossible = SynthOptions(speakers=(3, 3), duration=(1.0, 1.0), tasks=("v2s",))
    with pytest.raises(ValueError, match="too short"):
        generate_corpus(tmp_path / "corpus", 2, seed=0, options=impossible, workers=1)
    assert list(tmp_path.iterdir()) == []
