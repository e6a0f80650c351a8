"""`evaluate`: score generated wavs against a manifest's truth, and the report's table and plot.

Each metric runs where the row has what it needs (speech text, reference voices, effects, a video) and the backend
it needs was given; what cannot run is named under `not_computed` with the reason, and manifest rows without a
generated `<id>.wav` are listed under `missing`. Generated audio is cut to the truth's `dur` (else to the truth
wav's length) for every metric, as the paper trims its 10 s generations; the truth is never cut.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from ..utils import import_optional
from . import METRICS, sync
from . import mcd as mcd_lib
from .audio import SAMPLE_RATE, load_audio, spans_activity, speech_activity
from .distribution import frechet_distance, inception_score, kl_divergence
from .normalise import normaliser_for, speech_text
from .speaker import similarity
from .wer import by_speaker, clip_wer, corpus_wer, cpwer, sa_wer, transcribe_segments, words_right

NOT_SHIPPED = {
    "desync": "needs Synchformer's audio branch (av-benchmark), not shipped; speech_iou / lip_lag_ms are proxies",
    "lse_c": "needs SyncNet with S3FD face tracks, not shipped; lip_lag_ms is a proxy",
    "lse_d": "needs SyncNet with S3FD face tracks, not shipped; lip_lag_ms is a proxy",
    "utmos": "needs the UTMOS22 strong model (SpeechMOS), not shipped",
}
POOLED = {"cpwer": ("cpwer_errors", "cpwer_words"), "sa_wer": ("sa_wer_errors", "sa_wer_words")}


def read_manifest(path: str | os.PathLike) -> list[dict]:
    """Rows of a JSONL manifest, each with an `id` (else its wav's or video's stem, as released); ids must be unique."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--manifest: no such file: {path}")
    rows, seen = [], set()
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as error:
            raise ValueError(f"--manifest {path}: line {number} is not JSON ({error.msg})") from None
        if not isinstance(row, dict):
            raise ValueError(f"--manifest {path}: line {number} is not a JSON object")
        if not row.get("id"):
            stem_of = row.get("wav") or row.get("wav_path") or row.get("mix_wav") or row.get("video_path")
            if not stem_of:
                raise ValueError(f"--manifest {path}: line {number} has no id (nor a wav or video_path to name it)")
            row["id"] = Path(stem_of).stem
        row["id"] = str(row["id"])
        if row["id"] in seen:
            raise ValueError(f"--manifest {path}: id {row['id']!r} appears twice (line {number})")
        seen.add(row["id"])
        rows.append(row)
    if not rows:
        raise ValueError(f"--manifest {path}: no rows")
    return rows


class _Row:
    """A manifest row's truth, with paths resolved from the manifest's folder (else the current folder)."""

    def __init__(self, row: dict, base: Path):
        self.row, self.base, self.id = row, base, row["id"]
        self.wav = self.path(row.get("wav") or row.get("wav_path") or row.get("mix_wav"))
        self.duration = row.get("dur", row.get("duration"))
        text = row.get("trans") or row.get("trans_cap") or row.get("flat_transcript")
        if not text and row.get("text_by_speaker"):
            text = " ".join(row["text_by_speaker"].values())
        self.text = "" if not text or text == "none_speech" else speech_text(text)
        self.normalise = normaliser_for(row)
        self.voices = self._voices()
        self.video = self.path(row.get("video_path"))

    def path(self, value) -> Path | None:
        if not value:
            return None
        path = Path(value)
        if not path.is_absolute() and (self.base / path).exists():
            return self.base / path
        return path

    def _voices(self) -> dict[str, tuple]:
        """{speaker id: (path, start, end)}: CineDub-Synth's `speakers`, else `ref_wav` (a path, a list of paths, or
        the released [[path, start_s, end_s]]) named after `text_by_speaker`'s keys, else spk0, spk1..."""
        if self.row.get("speakers"):
            return {s["id"]: (self.path(s["ref_wav"]), None, None) for s in self.row["speakers"] if s.get("ref_wav")}
        refs = self.row.get("ref_wav")
        if not refs:
            return {}
        refs = (
            [refs]
            if isinstance(refs, str)
            or (isinstance(refs, list) and len(refs) == 3 and isinstance(refs[1], (int, float)))
            else refs
        )
        names = list(self.row.get("text_by_speaker") or {}) or [f"spk{i}" for i in range(len(refs))]
        voices = {}
        for name, ref in zip(names, refs):
            path, start, end = (ref, None, None) if isinstance(ref, str) else (ref[0], ref[1], ref[2])
            voices[name] = (self.path(path), start, end)
        return voices

    def load_voice(self, speaker: str) -> np.ndarray:
        path, start, end = self.voices[speaker]
        audio = load_audio(path)
        if start is not None:
            audio = audio[int(start * SAMPLE_RATE) : int(end * SAMPLE_RATE)]
        return audio


def _round(value):
    if isinstance(value, float):
        return None if not math.isfinite(value) else round(value, 6)
    return value


def evaluate(
    generated: str | os.PathLike,
    manifest: str | os.PathLike,
    metrics=METRICS,
    recogniser=None,
    speaker_encoder=None,
    audio_model=None,
    progress=None,
) -> dict:
    """The report (see the module docstring and README, Evaluation) of `generated/<id>.wav` against `manifest`."""
    generated, manifest = Path(generated), Path(manifest)
    unknown = set(metrics) - set(METRICS)
    if unknown:
        raise ValueError(f"--metrics: unknown {', '.join(sorted(unknown))}; choose from {', '.join(METRICS)}")
    if not generated.is_dir():
        raise FileNotFoundError(f"--generated: no such folder: {generated}")
    rows = [_Row(r, manifest.parent) for r in read_manifest(manifest)]
    not_computed = dict(NOT_SHIPPED)
    if "wer" in metrics and recogniser is None:
        not_computed["wer"] = "no speech recogniser (--asr)"
    if "cpwer" in metrics and (recogniser is None or speaker_encoder is None):
        not_computed["cpwer"] = not_computed["sa_wer"] = "needs --asr and --speaker-encoder"
    if "sim" in metrics and speaker_encoder is None:
        not_computed["sim"] = "no speaker encoder (--speaker-encoder)"
    if "dist" in metrics and audio_model is None:
        not_computed.update(kl="no model", fd="no model", **{"is": "no model"})
    clips, missing, dist = [], [], {"truth": [], "generated": []}
    for row in rows:
        path = generated / f"{row.id}.wav"
        if not path.is_file():
            missing.append(row.id)
            continue
        clip = _score_clip(row, path, metrics, recogniser, speaker_encoder, audio_model, dist)
        clips.append(clip)
        if progress:
            progress()
    corpus = _corpus(clips, dist, metrics, audio_model, not_computed)
    settings = {
        "generated": str(generated),
        "manifest": str(manifest),
        "metrics": list(metrics),
        "asr": getattr(recogniser, "name", None),
        "speaker_encoder": getattr(speaker_encoder, "name", None),
        "audio_model": getattr(audio_model, "name", None),
        "trim": "generated audio cut to the row's dur (else the truth's length); the truth is not cut",
        "normalisation": "released: punctuation out, lowercase, number-word runs (<= 7) to digits; GRID rows: "
        "letters split from digits, digits spelt out; cpWER and sa_WER normalised too (the released cpWER is not)",
        "wer": "jiwer, corpus = total edits / total reference words; an empty hypothesis counts as deletions",
        "words_right": "jiwer's hits summed over clips; _shifted_mean/_max: each hypothesis against another clip's "
        "reference (every cyclic shift), the level of words found by chance",
        "segmentation": "energy VAD (10 ms frames, -35 dB from the peak, +-40 ms bridging), segments >= 0.2 s",
        "mcd": "pymcd settings: 22050 Hz, WORLD 5 ms / fft 512, mcep order 13 alpha 0.65, fastdtw on c1-c13, "
        "distance on c0-c13, (10/ln10)*sqrt(2)*mean; DTW-SL x frame-count ratio",
        "onset_tolerance_s": sync.ONSET_TOLERANCE,
        "lip_lag_search_s": sync.MAX_LAG,
        "sync": "proxies, not Desync / LSE (see not_computed)",
        "sim": "cosine of speaker embeddings, generated (trimmed) vs the truth wav (not trimmed), as released",
        "turn_accuracy": "share of true segments (>= 0.3 s) whose generated audio is closest to their own speaker's "
        "reference voice (clips with two or more voices)",
        "sim_ref": "per speaker: the generated audio at their true segment times vs their reference voice, averaged "
        "(without true segments: the whole clip vs each reference)",
        "sim_other_ref": "with two or more voices: per speaker, the same audio's highest similarity to another "
        "speaker's reference, averaged",
        "own_reference_share": "share of clips with two or more voices whose sim_ref is above their sim_other_ref",
    }
    return {"corpus": corpus, "clips": clips, "settings": settings, "not_computed": not_computed, "missing": missing}


def _score_clip(row: _Row, path: Path, metrics, recogniser, encoder, audio_model, dist) -> dict:
    clip: dict = {"id": row.id, "task": row.row.get("task"), "generated": str(path)}
    errors: dict[str, str] = {}
    truth = load_audio(row.wav) if row.wav is not None and row.wav.is_file() else None
    seconds = row.duration if row.duration is not None else (len(truth) / SAMPLE_RATE if truth is not None else None)
    try:
        audio = load_audio(path, seconds=seconds)
    except (OSError, RuntimeError) as error:  # soundfile cannot read it: this clip says so, the others still run
        return {"id": row.id, "task": row.row.get("task"), "generated": str(path), "errors": {"generated": str(error)}}
    clip["seconds"] = round(len(audio) / SAMPLE_RATE, 4)
    speech = bool(row.text)
    reference = row.normalise(row.text) if speech else ""
    voices = {}
    if encoder is not None and row.voices and ({"sim", "cpwer"} & set(metrics)):
        voices = {speaker: encoder.embed(row.load_voice(speaker)) for speaker in row.voices}

    if speech and recogniser is not None and ({"wer", "cpwer"} & set(metrics)):
        segmented = getattr(recogniser, "segmented", False)
        segments = None
        if segmented or "cpwer" in metrics:
            segments = transcribe_segments(audio, recogniser, encoder if voices else None, voices, row.normalise)
        if "wer" in metrics:
            text = " ".join(s["text"] for s in segments if s["text"]) if segmented else recogniser.transcribe(audio)
            hypothesis = row.normalise(text)
            clip["wer"], clip["cer"] = clip_wer(reference, hypothesis)
            clip["hypothesis"], clip["reference"] = hypothesis, reference
        true_speakers = {k: row.normalise(v) for k, v in (row.row.get("text_by_speaker") or {}).items() if v.strip()}
        if "cpwer" in metrics and voices and len(true_speakers) >= 2 and segments is not None:
            hypothesis_by_speaker = by_speaker(segments)
            for name, score in (("cpwer", cpwer), ("sa_wer", sa_wer)):
                clip[f"{name}_errors"], clip[f"{name}_words"] = score(true_speakers, hypothesis_by_speaker)
                clip[name] = clip[f"{name}_errors"] / max(clip[f"{name}_words"], 1)
            clip["speakers_hypothesis"], clip["speakers_reference"] = hypothesis_by_speaker, true_speakers
            clip["segments"] = segments
    if speech and encoder is not None and "sim" in metrics:
        embedding = encoder.embed(audio)
        if truth is not None:
            clip["sim"] = similarity(embedding, encoder.embed(truth))  # the truth is not trimmed, as released
        if voices:
            clip["sim_ref"], other = _similarity_to_references(row, audio, embedding, encoder, voices)
            if other is not None:
                clip["sim_other_ref"], clip["own_reference"] = other, float(clip["sim_ref"] > other)
        if len(voices) >= 2:
            clip["turn_accuracy"] = _turn_accuracy(row, audio, encoder, voices)
    if speech and truth is not None and "mcd" in metrics:
        try:
            gen22 = load_audio(path, mcd_lib.MCD_SAMPLE_RATE, seconds=seconds)
            clip["mcd_dtw"], clip["mcd_dtw_sl"] = mcd_lib.mcd_dtw(gen22, load_audio(row.wav, mcd_lib.MCD_SAMPLE_RATE))
        except Exception as error:  # noqa: BLE001 - WORLD refuses some inputs (e.g. silence); the clip says why
            errors["mcd"] = str(error)
    if "sync" in metrics and speech:
        _sync(row, audio, truth, clip, errors)
    effects = row.row.get("effects") or []
    if "onset" in metrics and effects:
        spans = [(s["start"], s["end"]) for s in row.row.get("segments") or []]
        detected = sync.outside_spans(sync.detect_onsets(audio), spans)
        scores = sync.match_onsets(detected, sync.outside_spans([e["onset"] for e in effects], spans))
        clip.update(onset_f1=scores["f1"], onset_precision=scores["precision"], onset_recall=scores["recall"])
    if "dist" in metrics and audio_model is not None and truth is not None:
        (p_gen, e_gen), (p_truth, e_truth) = audio_model(audio), audio_model(truth)
        dist["generated"].append((p_gen, e_gen))
        dist["truth"].append((p_truth, e_truth))
        clip["kl"] = float(kl_divergence(p_truth[None], p_gen[None])[0])
    if errors:
        clip["errors"] = errors
    return {k: _round(v) for k, v in clip.items()}


def _similarity_to_references(
    row: _Row, audio: np.ndarray, embedding, encoder, voices: dict
) -> tuple[float, float | None]:
    """`(sim_ref, sim_other_ref)`: the mean over speakers of the cosine between their reference voice and the
    generated audio at their true segment times (without true segments: the whole clip against each reference), and,
    with two or more voices, the mean over speakers of that audio's highest cosine to another speaker's reference."""
    spans: dict[str, list[np.ndarray]] = {}
    for segment in row.row.get("segments") or []:
        piece = audio[int(segment["start"] * SAMPLE_RATE) : int(segment["end"] * SAMPLE_RATE)]
        if segment.get("speaker") in voices and len(piece):
            spans.setdefault(segment["speaker"], []).append(piece)
    if not spans:
        return float(np.mean([similarity(embedding, v) for v in voices.values()])), None
    own, other = [], []
    for speaker, pieces in spans.items():
        spoken = encoder.embed(np.concatenate(pieces))
        own.append(similarity(spoken, voices[speaker]))
        other += [max(similarity(spoken, v) for s, v in voices.items() if s != speaker)] if len(voices) > 1 else []
    return float(np.mean(own)), (float(np.mean(other)) if other else None)


def _turn_accuracy(row: _Row, audio: np.ndarray, encoder, voices: dict, min_seconds: float = 0.3) -> float | None:
    """The share of true segments (of at least `min_seconds`) whose generated audio at the segment's times is closer
    to the segment's speaker's reference voice than to every other speaker's: who speaks when (turn-taking)."""
    hits = []
    for segment in row.row.get("segments") or []:
        piece = audio[int(segment["start"] * SAMPLE_RATE) : int(segment["end"] * SAMPLE_RATE)]
        if segment.get("speaker") not in voices or len(piece) < min_seconds * SAMPLE_RATE:
            continue
        embedding = encoder.embed(piece)
        closest = max(voices, key=lambda speaker: similarity(embedding, voices[speaker]))
        hits.append(closest == segment["speaker"])
    return float(np.mean(hits)) if hits else None


def _sync(row: _Row, audio: np.ndarray, truth, clip: dict, errors: dict) -> None:
    active = speech_activity(audio)
    if truth is not None:
        clip["speech_iou"] = sync.iou(active, speech_activity(truth)[: len(active)] if len(truth) else active)
    words = row.row.get("words") or []
    if words:
        clip["speech_iou_words"] = sync.iou(
            active, spans_activity([(w["start"], w["end"]) for w in words], len(active))
        )
    if row.video is not None and row.video.is_file():
        try:
            opening, fps = sync.mouth_opening(row.video, row.row.get("shots"))
            clip["lip_lag_ms"], clip["lip_corr"] = sync.lip_lag(opening, fps, sync.speech_envelope(audio))
        except Exception as error:  # noqa: BLE001 - an undecodable video costs this metric only
            errors["lip_lag_ms"] = str(error)


def _corpus(clips: list[dict], dist, metrics, audio_model, not_computed: dict) -> dict:
    corpus: dict = {"clips": len(clips)}
    with_wer = [c for c in clips if "wer" in c]
    if with_wer:
        references, hypotheses = [c["reference"] for c in with_wer], [c["hypothesis"] for c in with_wer]
        corpus["wer"], corpus["cer"] = corpus_wer(references, hypotheses)
        corpus.update(words_right(references, hypotheses))
    for name, (errors, words) in POOLED.items():
        scored = [c for c in clips if name in c]
        if scored:
            corpus[name] = sum(c[errors] for c in scored) / max(sum(c[words] for c in scored), 1)
    means = (
        "sim",
        "sim_ref",
        "sim_other_ref",
        "turn_accuracy",
        "mcd_dtw",
        "mcd_dtw_sl",
        "speech_iou",
        "speech_iou_words",
        "onset_f1",
        "lip_lag_ms",
        "lip_corr",
        "kl",
    )
    for name in means:
        values = [c[name] for c in clips if c.get(name) is not None]
        if values:
            corpus[name] = float(np.mean(values))
    own = [c["own_reference"] for c in clips if c.get("own_reference") is not None]
    if own:
        corpus["own_reference_share"] = float(np.mean(own))
    lags = [abs(c["lip_lag_ms"]) for c in clips if c.get("lip_lag_ms") is not None]
    if lags:
        corpus["lip_lag_abs_ms"] = float(np.mean(lags))
    if "dist" in metrics and audio_model is not None and dist["generated"]:
        p_gen = np.stack([p for p, _ in dist["generated"]])
        corpus["is"] = inception_score(p_gen)
        try:
            corpus["fd"] = frechet_distance(
                np.stack([e for _, e in dist["truth"]]), np.stack([e for _, e in dist["generated"]])
            )
        except ValueError as error:
            not_computed["fd"] = str(error)
    for name, needed in (("wer", "wer"), ("cpwer", "cpwer"), ("sim", "sim")):
        if needed in metrics and name not in corpus and name not in not_computed:
            not_computed[name] = "no clip has what it needs (speech text; for cpwer two speakers with voices)"
    return {k: _round(v) for k, v in corpus.items()}


# ----------------------------------------------------------------------------------------------------------------------
# Table and plot
# ----------------------------------------------------------------------------------------------------------------------

TABLE_ORDER = (
    *("wer", "cer", "cpwer", "sa_wer", "sim", "sim_ref", "sim_other_ref", "own_reference_share", "turn_accuracy"),
    *("mcd_dtw", "mcd_dtw_sl", "speech_iou"),
    *("speech_iou_words", "onset_f1", "lip_lag_ms", "lip_lag_abs_ms", "lip_corr", "kl", "fd", "is"),
)


def format_table(report: dict) -> str:
    """The corpus figures, what was not computed, and the missing clips, as plain text."""
    corpus = report["corpus"]
    counts = {name: sum(1 for c in report["clips"] if c.get(name) is not None) for name in TABLE_ORDER}
    counts["lip_lag_abs_ms"], counts["cer"] = counts["lip_lag_ms"], counts["wer"]
    counts["own_reference_share"] = sum(1 for c in report["clips"] if c.get("own_reference") is not None)
    lines = [f"{'metric':<18} {'value':>10}  clips", "-" * 36]
    for name in TABLE_ORDER:
        if name in corpus:
            n = counts[name] or corpus["clips"]
            lines.append(f"{name:<18} {corpus[name]:>10.4f}  {n}")
    lines.append(f"{'clips scored':<18} {corpus['clips']:>10d}")
    for name, reason in report["not_computed"].items():
        lines.append(f"not computed: {name}: {reason}")
    if report["missing"]:
        lines.append(f"missing ({len(report['missing'])}): {', '.join(report['missing'])}")
    return "\n".join(lines)


def plot_report(report: dict, path: str | os.PathLike, manifest: str | os.PathLike | None = None) -> None:
    """A PNG: the per-clip distribution of each metric, and for one speech clip its generated waveform and
    spectrogram with the true speech segments (green) against the generated speech activity (red)."""
    matplotlib = import_optional("matplotlib", why="--plot")
    matplotlib.use("Agg")
    plt = import_optional("matplotlib.pyplot", why="--plot")

    names = [n for n in TABLE_ORDER if any(c.get(n) is not None for c in report["clips"])]
    rows_by_id = {r["id"]: r for r in read_manifest(manifest)} if manifest else {}
    example = next((c for c in report["clips"] if "seconds" in c and rows_by_id.get(c["id"], {}).get("segments")), None)
    columns = max(1, min(4, len(names)))
    grid_rows = math.ceil(len(names) / columns) if names else 0
    fig = plt.figure(figsize=(4 * columns, 2.6 * grid_rows + (5 if example else 0.5)))
    spec = fig.add_gridspec(grid_rows + (2 if example else 0) or 1, columns)
    for k, name in enumerate(names):
        ax = fig.add_subplot(spec[k // columns, k % columns])
        values = [c[name] for c in report["clips"] if c.get(name) is not None]
        ax.boxplot(values, vert=False, widths=0.5)
        ax.scatter(values, np.ones(len(values)) + np.random.default_rng(k).uniform(-0.1, 0.1, len(values)), s=10)
        ax.set_title(f"{name} (corpus {report['corpus'].get(name, float('nan')):.3g})", fontsize=9)
        ax.set_yticks([])
    if example:
        audio = load_audio(example["generated"], seconds=example["seconds"])
        t = np.arange(len(audio)) / SAMPLE_RATE
        wave = fig.add_subplot(spec[grid_rows, :])
        wave.plot(t, audio, lw=0.4, color="0.3")
        row = rows_by_id[example["id"]]
        for s in row["segments"]:
            wave.axvspan(s["start"], s["end"], ymin=0.5, ymax=1.0, color="tab:green", alpha=0.3)
        active = speech_activity(audio)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], active.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            wave.axvspan(a * 0.01, b * 0.01, ymin=0.0, ymax=0.5, color="tab:red", alpha=0.3)
        wave.set_title(f"{example['id']}: true speech (green, top) vs generated activity (red, bottom)", fontsize=9)
        wave.set_xlim(0, t[-1] if len(t) else 1)
        spectrum = fig.add_subplot(spec[grid_rows + 1, :], sharex=wave)
        spectrum.specgram(audio, NFFT=512, Fs=SAMPLE_RATE, noverlap=384, cmap="magma")
        spectrum.set_xlabel("seconds")
        spectrum.set_ylabel("Hz")
    fig.tight_layout()
    fig.savefig(path, dpi=90, format="png")
    plt.close(fig)
