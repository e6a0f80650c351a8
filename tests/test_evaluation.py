"""`cinedub evaluate` on CineDub-Synth: the truth against itself, and against copies broken in one known way each
(voices swapped, lines in one voice, a wrong voice, audio 200 ms late, a clip missing). Offline backends
(pocketsphinx with the corpus grammar, resemblyzer); Whisper, WavLM and the audio classifier load tiny random
models saved to a folder, so their loading path is the real one."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from cinedub_diffusers.cli import main
from cinedub_diffusers.evaluation import normalise_grid, normalise_text, speech_text
from cinedub_diffusers.evaluation.asr import load_recogniser
from cinedub_diffusers.evaluation.distribution import frechet_distance, inception_score, kl_divergence
from cinedub_diffusers.evaluation.mcd import ALPHA, FFT_SIZE, FRAME_PERIOD_MS, MCD_SAMPLE_RATE, ORDER, mel_cepstrum
from cinedub_diffusers.evaluation.report import evaluate, format_table
from cinedub_diffusers.evaluation.speaker import load_speaker_encoder
from cinedub_diffusers.synthetic import SynthOptions, generate_corpus
from cinedub_diffusers.synthetic.speech import SAMPLE_RATE, VOICES, Espeak

# seed 12, corpus version 2: three dialogues of a woman and a man, one of them with effects (v2sa): a fixed,
# reproducible corpus of the five voices (`VOICES`) the margins below were measured on
SEED, CLIPS = 12, 3
OPTIONS = SynthOptions(speakers=(2, 2), duration=(4.5, 6.0), tasks=("v2s", "v2sa"), version=2)
FIGURES: dict[str, dict] = {}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> tuple[Path, list[dict]]:
    out = tmp_path_factory.mktemp("eval") / "corpus"
    manifest = generate_corpus(out, CLIPS, seed=SEED, options=OPTIONS, workers=1)
    return out, [json.loads(line) for line in manifest.read_text().splitlines()]


@pytest.fixture(scope="module")
def backends():
    return load_recogniser("pocketsphinx:cinedub-synth"), load_speaker_encoder("resemblyzer")


def _manifest(path: Path, rows: list[dict]) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def _generated(folder: Path, corpus, make) -> Path:
    """DIR/<id>.wav = make(row) for every clip of the corpus."""
    out, rows = corpus
    folder.mkdir(parents=True, exist_ok=True)
    for row in rows:
        sf.write(folder / f"{row['id']}.wav", make(row), SAMPLE_RATE, subtype="FLOAT")
    return folder


def _truth(corpus):
    return lambda row: sf.read(corpus[0] / row["mix_wav"], dtype="float32")[0]


_ESPEAK: list = []


def _respeak(corpus, voice_of):
    """The clip with every line re-spoken at its time, rate and pitch by `voice_of(row, speaker)`, at the truth's
    speech level, plus the true effects track."""
    if not _ESPEAK:
        _ESPEAK.append(Espeak())

    def make(row):
        truth_speech = sf.read(corpus[0] / row["speech_wav"], dtype="float32")[0]
        speech = np.zeros_like(truth_speech)
        for segment in row["segments"]:
            spoken = (
                _ESPEAK[0]
                .synthesize(segment["text"], voice_of(row, segment["speaker"]), segment["rate_wpm"], segment["pitch"])
                .audio
            )
            start = int(round(segment["start"] * SAMPLE_RATE))
            piece = spoken[: len(speech) - start]
            speech[start : start + len(piece)] += piece
        speech *= np.sqrt(np.mean(truth_speech**2) / np.mean(speech**2))
        return speech + sf.read(corpus[0] / row["sfx_wav"], dtype="float32")[0]

    return make


def _voice(row, speaker):
    return next(s["voice"] for s in row["speakers"] if s["id"] == speaker)


def _other_speaker(row, speaker):
    return next(s["id"] for s in row["speakers"] if s["id"] != speaker)


def _record(name: str, report: dict, keys) -> None:
    FIGURES[name] = {k: report["corpus"][k] for k in keys if k in report["corpus"]}
    print(f"\n{name}: " + ", ".join(f"{k} {v:.4f}" for k, v in FIGURES[name].items()))


@pytest.fixture(scope="module")
def truth_report(corpus, backends, tmp_path_factory):
    out, rows = corpus
    folder = tmp_path_factory.mktemp("truth")
    generated = _generated(folder / "generated", corpus, _truth(corpus))
    never_generated = dict(rows[0], id="synth_never_generated")
    manifest = _manifest(out / "with_missing.jsonl", [*rows, never_generated])
    report = evaluate(generated, manifest, ("wer", "cpwer", "sim", "mcd", "sync", "onset", "dist"), *backends)
    _record("truth", report, report["corpus"])
    return report


def test_normalisation_as_released():
    assert speech_text("A man says: <S>Hi, you!<E> A woman replies: <S> No. <E>") == "Hi, you! No."
    assert speech_text("Traffic was terrible.") == "Traffic was terrible."
    cases = {
        "Set blue at X five now.": "set blue at x 5 now",
        "Don't stop, two hundred and five!": "dont stop 205",
        "the X-ray at seven": "the xray at 7",
        "and": "and",  # a run word2number refuses stays
        "rock and roll": "rock and roll",
        "one two three": "5",  # word2number sums a run of digits: the released behaviour, kept
        "Twenty-one pilots": "twentyone pilots",  # the hyphen goes first, and "twentyone" is no number word
        "  Hello,   WORLD ": "hello world",
    }
    for text, expected in cases.items():
        assert normalise_text(text) == expected, text
    assert normalise_text("the train leaves at seven", number_guard=False) == "7"  # the Qwen3-ASR variant
    assert normalise_grid("Bin blue at F2 now.") == "bin blue at f two now"
    assert normalise_grid("place red by 7 please") == "place red by seven please"
    assert normalise_grid("Lay green with G six now") == "lay green with g six now"


def test_truth_against_itself(truth_report):
    corpus, clips = truth_report["corpus"], truth_report["clips"]
    assert corpus["clips"] == CLIPS and truth_report["missing"] == ["synth_never_generated"]
    # the recogniser's floor: pocketsphinx's acoustic model on espeak speech, even held to the corpus grammar
    assert corpus["wer"] <= 0.5
    assert corpus["mcd_dtw"] == corpus["mcd_dtw_sl"] == 0.0
    assert corpus["sim"] > 0.999
    assert corpus["speech_iou"] == 1.0 and corpus["onset_f1"] == 1.0
    assert corpus["lip_lag_abs_ms"] <= 40  # one video frame
    assert corpus["speech_iou_words"] > 0.7  # the detector against the true word spans
    for clip in clips:
        assert clip["hypothesis"] == normalise_text(clip["hypothesis"]) and clip["reference"]
        assert 0 <= clip["wer"] <= 1.5 and clip["seconds"] > 0
    assert sum("onset_f1" in c for c in clips) == 1  # the clip with effects
    # the truth says its own words, far more of them than when each clip is scored against another clip's words
    assert corpus["words_right"] > corpus["words_right_shifted_max"] >= corpus["words_right_shifted_mean"] >= 0


def test_words_right_counts_hits_and_the_chance_level_of_shifted_pairings():
    from cinedub_diffusers.evaluation.wer import words_right

    references = ["set blue at d two soon", "place red by a one now", "bin green in c three please"]
    hypotheses = ["set blue at d two now", "place red by a one now", "bin white soon"]
    got = words_right(references, hypotheses)
    assert got["words_right"] == 5 + 6 + 1
    # shifted by one, no word lines up; by two, "soon" and "now" do
    assert got["words_right_shifted_max"] == 2 and got["words_right_shifted_mean"] == 1.0
    assert words_right(["a b"], ["a b"]) == {
        "words_right": 2,
        "words_right_shifted_mean": None,
        "words_right_shifted_max": None,
    }


def test_report_layout(truth_report, tmp_path):
    assert list(truth_report) == ["corpus", "clips", "settings", "not_computed", "missing"]
    assert {
        "wer",
        "cer",
        "cpwer",
        "sa_wer",
        "sim",
        "sim_ref",
        "mcd_dtw",
        "mcd_dtw_sl",
        "speech_iou",
        "speech_iou_words",
        "onset_f1",
        "lip_lag_ms",
        "lip_corr",
    } <= set(truth_report["corpus"])
    not_computed = truth_report["not_computed"]
    assert not_computed["fd"] == not_computed["kl"] == not_computed["is"] == "no model"
    assert "Synchformer" in not_computed["desync"] and "SyncNet" in not_computed["lse_c"]
    assert truth_report["settings"]["asr"] == "pocketsphinx+jsgf"
    assert truth_report["settings"]["speaker_encoder"] == "resemblyzer"
    clip = truth_report["clips"][0]
    assert list(clip)[:2] == ["id", "task"] and {"wer", "hypothesis", "reference", "segments"} <= set(clip)
    json.dumps(truth_report, allow_nan=False)  # plain JSON, no NaN
    table = format_table(truth_report)
    assert "wer" in table and "missing (1): synth_never_generated" in table and "not computed: fd: no model" in table


def test_swapped_reference_voices_keep_wer_and_worsen_speaker_attributed_wer(corpus, backends, truth_report, tmp_path):
    """The same audio against a manifest whose two reference voices are exchanged: every line is now in the other
    character's voice. WER cannot change; sa-WER must get worse; cpWER's permutation undoes a consistent swap."""
    out, rows = corpus
    swapped = []
    for row in rows:
        a, b = row["speakers"]
        speakers = [dict(a, ref_wav=str(out / b["ref_wav"])), dict(b, ref_wav=str(out / a["ref_wav"]))]
        swapped.append(dict(row, speakers=speakers))
    generated = _generated(tmp_path / "generated", corpus, _truth(corpus))
    report = evaluate(generated, _manifest(out / "swapped_refs.jsonl", swapped), ("wer", "cpwer"), *backends)
    _record("reference voices swapped", report, ("wer", "cpwer", "sa_wer"))
    truth = truth_report["corpus"]
    assert report["corpus"]["wer"] == truth["wer"]
    assert report["corpus"]["sa_wer"] > truth["sa_wer"] + 0.2
    assert report["corpus"]["cpwer"] == pytest.approx(truth["cpwer"])


def test_lines_in_the_wrong_voices_worsen_cpwer(corpus, backends, truth_report, tmp_path):
    """Re-spoken dialogues: every line in the first speaker's voice (a wrong speaker structure: cpWER and sa-WER
    worse), and every line in the other speaker's voice (a consistent swap: sa-WER worse)."""
    one_voice = _respeak(corpus, lambda row, speaker: row["speakers"][0]["voice"])
    swapped = _respeak(corpus, lambda row, speaker: _voice(row, _other_speaker(row, speaker)))
    manifest = corpus[0] / "manifest.jsonl"
    reports = {}
    for name, make in (("one voice", one_voice), ("voices swapped", swapped)):
        reports[name] = evaluate(_generated(tmp_path / name, corpus, make), manifest, ("wer", "cpwer"), *backends)
        _record(f"lines respoken, {name}", reports[name], ("wer", "cpwer", "sa_wer"))
    truth = truth_report["corpus"]
    assert reports["one voice"]["corpus"]["cpwer"] > truth["cpwer"] + 0.1
    assert reports["one voice"]["corpus"]["sa_wer"] > truth["sa_wer"] + 0.1
    assert reports["voices swapped"]["corpus"]["sa_wer"] > truth["sa_wer"] + 0.2
    for report in reports.values():  # the words are the same: WER stays within the recogniser's noise
        assert abs(report["corpus"]["wer"] - truth["wer"]) <= 0.3


def test_a_wrong_voice_lowers_similarity(corpus, backends, truth_report, tmp_path):
    """Every line re-spoken by a voice of the other gender that the clip does not use."""

    def stranger(row, speaker):
        used = {s["voice"] for s in row["speakers"]}
        gender = VOICES[_voice(row, speaker)].gender
        return next(v.name for v in VOICES.values() if v.gender != gender and v.name not in used)

    generated = _generated(tmp_path / "generated", corpus, _respeak(corpus, stranger))
    report = evaluate(generated, corpus[0] / "manifest.jsonl", ("sim", "mcd"), *backends)
    _record("wrong voice", report, ("sim", "sim_ref", "mcd_dtw", "mcd_dtw_sl"))
    truth = truth_report["corpus"]
    assert report["corpus"]["sim"] < truth["sim"] - 0.1
    assert report["corpus"]["sim_ref"] < truth["sim_ref"] - 0.05
    assert report["corpus"]["mcd_dtw"] > 2.0 and report["corpus"]["mcd_dtw_sl"] >= report["corpus"]["mcd_dtw"]
    assert all(c["sim"] < 0.95 for c in report["clips"])


def test_audio_200ms_late_lowers_the_sync_proxies(corpus, truth_report, tmp_path):
    """The truth delayed by 200 ms (and so 200 ms longer than the truth: trimmed back to its duration)."""
    truth = _truth(corpus)
    generated = _generated(
        tmp_path / "generated", corpus, lambda row: np.concatenate([np.zeros(SAMPLE_RATE // 5, np.float32), truth(row)])
    )
    report = evaluate(generated, corpus[0] / "manifest.jsonl", ("sync", "onset", "mcd"))
    _record("200 ms late", report, ("speech_iou", "speech_iou_words", "onset_f1", "lip_lag_ms", "lip_corr", "mcd_dtw"))
    late, base = report["corpus"], truth_report["corpus"]
    assert all(c["seconds"] == pytest.approx(r["dur"], abs=1e-3) for c, r in zip(report["clips"], corpus[1]))
    assert late["speech_iou"] < base["speech_iou"] - 0.2
    assert late["speech_iou_words"] < base["speech_iou_words"] - 0.2
    assert late["onset_f1"] < 0.5 <= base["onset_f1"]
    assert 150 <= late["lip_lag_ms"] <= 250 and abs(base["lip_lag_ms"]) <= 40
    assert all(c["lip_corr"] < t["lip_corr"] + 0.05 for c, t in zip(report["clips"], truth_report["clips"]))
    assert late["mcd_dtw"] > 0


def test_cli_writes_report_table_and_plot(corpus, tmp_path, capsys):
    out, rows = corpus
    generated = _generated(tmp_path / "generated", corpus, _truth(corpus))
    (generated / f"{rows[1]['id']}.wav").unlink()
    (generated / f"{rows[0]['id']}.wav").write_bytes(b"not a wav")
    report_path, plot = tmp_path / "report.json", tmp_path / "report.png"
    code = main(
        [
            "evaluate",
            "--generated",
            str(generated),
            "--manifest",
            str(out / "manifest.jsonl"),
            "--metrics",
            "sync,onset",
            "--out",
            str(report_path),
            "--plot",
            str(plot),
        ]
    )
    printed = capsys.readouterr().out
    assert code == 0
    report = json.loads(report_path.read_text())
    assert report["missing"] == [rows[1]["id"]] and report["corpus"]["clips"] == CLIPS - 1
    unreadable, scored = report["clips"]
    assert unreadable["id"] == rows[0]["id"] and "generated" in unreadable["errors"] and "speech_iou" in scored
    assert "speech_iou" in printed and f"missing (1): {rows[1]['id']}" in printed
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and plot.stat().st_size > 10_000


def test_cli_refuses_bad_input_before_loading(corpus, tmp_path, capsys):
    manifest = str(corpus[0] / "manifest.jsonl")
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [
        (["--generated", str(tmp_path / "nope"), "--manifest", manifest], "--generated: no such folder"),
        (["--generated", str(empty), "--manifest", str(tmp_path / "no.jsonl")], "--manifest: no such file"),
        (["--generated", str(empty), "--manifest", manifest], "no <id>.wav for any of the 3 manifest ids"),
        (["--generated", str(empty), "--manifest", manifest, "--metrics", "wer,bleu"], "--metrics: unknown bleu"),
    ]
    generated = _generated(tmp_path / "generated", corpus, _truth(corpus))
    cases += [
        (["--generated", str(generated), "--manifest", manifest, "--asr", "whisper:/nope"], "local Whisper folder"),
        (["--generated", str(generated), "--manifest", manifest, "--asr", "kaldi"], "--asr kaldi: use pocketsphinx"),
        (["--generated", str(generated), "--manifest", manifest, "--speaker-encoder", "ecapa"], "resemblyzer or"),
        (["--generated", str(generated), "--manifest", manifest, "--out", str(tmp_path)], "is a folder"),
    ]
    for args, message in cases:
        assert main(["evaluate", *args]) == 1, args
        assert message in capsys.readouterr().err, args
    with pytest.raises(SystemExit) as usage:
        main(["evaluate", "--manifest", manifest])
    assert usage.value.code == 2 and "required: --generated" in capsys.readouterr().err
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"id": "a", "wav": "a.wav"}\n{"id": "a", "wav": "b.wav"}\n')
    assert main(["evaluate", "--generated", str(generated), "--manifest", str(bad)]) == 1
    assert "id 'a' appears twice (line 2)" in capsys.readouterr().err


def test_mel_cepstrum_is_pymcds(corpus):
    """The envelope path (DIO, StoneMask, CheapTrick) is `pyworld.wav2world`'s, with pymcd's mcep call."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        import pysptk
        import pyworld

    from cinedub_diffusers.evaluation.audio import load_audio

    audio = load_audio(corpus[0] / corpus[1][0]["speech_wav"], MCD_SAMPLE_RATE).astype(np.float64)
    _, envelope, _ = pyworld.wav2world(audio, MCD_SAMPLE_RATE, frame_period=FRAME_PERIOD_MS, fft_size=FFT_SIZE)
    expected = pysptk.sptk.mcep(envelope, order=ORDER, alpha=ALPHA, maxiter=0, etype=1, eps=1e-8, min_det=0.0, itype=3)
    np.testing.assert_array_equal(mel_cepstrum(audio), expected)


def test_distribution_formulas():
    rng = np.random.default_rng(0)
    p = rng.dirichlet(np.ones(6), size=4)
    assert np.allclose(kl_divergence(p, p), 0) and (kl_divergence(p, p[::-1]) > 0).all()
    assert inception_score(np.eye(5)) == pytest.approx(5.0)  # confident and diverse: IS = number of classes
    assert inception_score(np.full((4, 5), 0.2)) == pytest.approx(1.0)
    x = rng.standard_normal((200, 3))
    assert frechet_distance(x, x) == pytest.approx(0, abs=1e-6)
    assert frechet_distance(x, x + 2.0) == pytest.approx(12.0, abs=1e-6)  # ||mu||^2 = 3 * 2^2, same covariance
    with pytest.raises(ValueError, match="at least two clips"):
        frechet_distance(x[:1], x)


def _tiny_whisper(folder: Path) -> Path:
    """A random 1-layer Whisper with a byte-level vocabulary and the special tokens generation needs."""
    import torch
    from transformers import (
        GenerationConfig,
        WhisperConfig,
        WhisperFeatureExtractor,
        WhisperForConditionalGeneration,
        WhisperProcessor,
        WhisperTokenizer,
    )

    folder.mkdir(parents=True)
    specials = [
        "<|endoftext|>",
        "<|startoftranscript|>",
        "<|en|>",
        "<|transcribe|>",
        "<|translate|>",
        "<|notimestamps|>",
        "<|startofprev|>",
        "<|nocaptions|>",
    ]
    vocab = {c: i for i, c in enumerate([chr(c) for c in range(33, 127)] + ["\u0120"])}
    vocab.update({s: len(vocab) + k for k, s in enumerate(specials)})
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    end = "<|endoftext|>"
    tokenizer = WhisperTokenizer(
        str(folder / "vocab.json"),
        str(folder / "merges.txt"),
        unk_token=end,
        bos_token=end,
        eos_token=end,
        pad_token=end,
    )
    tokenizer.add_special_tokens({"additional_special_tokens": specials[1:]})
    ids = {s: vocab[s] for s in specials}
    config = WhisperConfig(
        vocab_size=len(vocab),
        d_model=16,
        encoder_layers=1,
        decoder_layers=1,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        encoder_ffn_dim=32,
        decoder_ffn_dim=32,
        num_mel_bins=80,
        decoder_start_token_id=ids["<|startoftranscript|>"],
        eos_token_id=ids[end],
        pad_token_id=ids[end],
        bos_token_id=ids[end],
    )
    torch.manual_seed(0)
    model = WhisperForConditionalGeneration(config)
    model.generation_config = GenerationConfig(
        decoder_start_token_id=ids["<|startoftranscript|>"],
        eos_token_id=ids[end],
        pad_token_id=ids[end],
        lang_to_id={"<|en|>": ids["<|en|>"]},
        is_multilingual=True,
        no_timestamps_token_id=ids["<|notimestamps|>"],
        task_to_id={"transcribe": ids["<|transcribe|>"], "translate": ids["<|translate|>"]},
    )
    model.save_pretrained(folder)
    WhisperProcessor(WhisperFeatureExtractor(feature_size=80), tokenizer).save_pretrained(folder)
    return folder


def _tiny_wavlm(folder: Path) -> Path:
    import torch
    from transformers import Wav2Vec2FeatureExtractor, WavLMConfig, WavLMForXVector

    torch.manual_seed(0)
    config = WavLMConfig(
        hidden_size=16,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=32,
        conv_dim=(16, 16),
        conv_stride=(5, 4),
        conv_kernel=(10, 8),
        num_conv_pos_embeddings=16,
        num_conv_pos_embedding_groups=2,
        tdnn_dim=(16, 16),
        tdnn_kernel=(3, 1),
        tdnn_dilation=(1, 1),
        xvector_output_dim=8,
        num_buckets=32,
        max_bucket_distance=64,
    )
    WavLMForXVector(config).save_pretrained(folder)
    Wav2Vec2FeatureExtractor(feature_size=1, sampling_rate=16000, return_attention_mask=True).save_pretrained(folder)
    return folder


def _tiny_audio_classifier(folder: Path) -> Path:
    import torch
    from transformers import ASTConfig, ASTFeatureExtractor, ASTForAudioClassification

    torch.manual_seed(0)
    config = ASTConfig(
        hidden_size=16,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=32,
        num_mel_bins=32,
        max_length=100,
        num_labels=5,
    )
    ASTForAudioClassification(config).save_pretrained(folder)
    ASTFeatureExtractor(num_mel_bins=32, max_length=100).save_pretrained(folder)
    return folder


@pytest.fixture
def one_torch_thread():
    """Tiny models on a busy 2-core machine: threads fighting for the cores cost 10x."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_whisper_wavlm_and_audio_classifier_from_local_folders(corpus, tmp_path, capsys, one_torch_thread):
    """Random weights, so the figures mean nothing: the folders load through the CLI's own path and every metric
    they serve lands in the report."""
    out, rows = corpus
    whisper, wavlm = _tiny_whisper(tmp_path / "whisper"), _tiny_wavlm(tmp_path / "wavlm")
    classifier = _tiny_audio_classifier(tmp_path / "ast")
    generated = tmp_path / "generated"
    generated.mkdir()
    for row in rows[:2]:
        shutil.copy(out / row["mix_wav"], generated / f"{row['id']}.wav")
    report_path = tmp_path / "report.json"
    code = main(
        [
            "evaluate",
            "--generated",
            str(generated),
            "--manifest",
            str(out / "manifest.jsonl"),
            "--metrics",
            "wer,sim,dist",
            "--asr",
            f"whisper:{whisper}",
            "--speaker-encoder",
            f"wavlm:{wavlm}",
            "--audio-model",
            str(classifier),
            "--out",
            str(report_path),
        ]
    )
    assert code == 0, capsys.readouterr().err
    report = json.loads(report_path.read_text())
    assert report["settings"]["asr"] == "whisper:whisper" and report["settings"]["speaker_encoder"] == "wavlm:wavlm"
    assert report["missing"] == [rows[2]["id"]]
    assert {"wer", "sim", "kl", "fd", "is"} <= set(report["corpus"])
    assert not {"fd", "kl", "is", "wer", "sim"} & set(report["not_computed"])
    for clip in report["clips"]:
        assert isinstance(clip["hypothesis"], str) and clip["sim"] == pytest.approx(1.0, abs=1e-4)
        assert clip["kl"] == pytest.approx(0.0, abs=1e-6)


def test_released_gt_schema_rows(corpus, backends, tmp_path):
    """A row as the released harness's GT JSONL has it: no id (the wav's stem names it), `trans`, `dur`, `dataset`
    (GRID normalisation), `ref_wav` as [[path, start_s, end_s]]; absolute paths."""
    out, rows = corpus
    row = rows[1]
    wav = tmp_path / "truth" / f"{row['id']}.wav"
    wav.parent.mkdir()
    shutil.copy(out / row["mix_wav"], wav)
    released = {
        "wav": str(wav),
        "trans": row["trans_cap"],
        "dur": row["dur"],
        "dataset": "grid",
        "ref_wav": [[str(out / row["speakers"][0]["ref_wav"]), 0.0, 2.0]],
    }
    generated = tmp_path / "generated"
    generated.mkdir()
    shutil.copy(wav, generated / wav.name)
    report = evaluate(generated, _manifest(tmp_path / "gt.jsonl", [released]), ("wer", "sim"), *backends)
    clip = report["clips"][0]
    assert clip["id"] == row["id"] and report["missing"] == []
    assert clip["reference"] == normalise_grid(row["flat_transcript"])  # GRID digits spelt out, not "2"
    assert clip["sim"] == pytest.approx(1.0, abs=1e-4) and 0 < clip["sim_ref"] < 1


def test_turn_accuracy_and_own_reference_share_follow_who_speaks(corpus, backends, truth_report, tmp_path):
    """Turn accuracy: each true segment's audio closest to its own speaker's reference; the own-reference share: the
    clips whose speech is more like its own speakers' references than like the other speaker's. The truth gets both
    right; the same lines re-spoken each in the other speaker's voice get them wrong."""
    swapped = _respeak(corpus, lambda row, speaker: _voice(row, _other_speaker(row, speaker)))
    generated = _generated(tmp_path / "swapped", corpus, swapped)
    report = evaluate(generated, corpus[0] / "manifest.jsonl", ("sim",), None, backends[1])
    _record("turn accuracy, voices swapped", report, ("turn_accuracy", "own_reference_share"))
    assert truth_report["corpus"]["turn_accuracy"] >= 0.8
    assert report["corpus"]["turn_accuracy"] <= 0.3
    assert all(0 <= c["turn_accuracy"] <= 1 for c in report["clips"])
    assert truth_report["corpus"]["own_reference_share"] >= 0.8
    assert report["corpus"]["own_reference_share"] <= 0.2
    for clip in report["clips"]:
        if "own_reference" in clip:
            assert clip["own_reference"] == float(clip["sim_ref"] > clip["sim_other_ref"])
