#!/usr/bin/env python
"""Do words, voices and effect onsets survive the mel autoencoder? Issue 23's goals table, in one command.

    OMP_NUM_THREADS=1 python -m benchmarks.training_studies.mel_vae_goals --work runs/mel_goals

1. `cinedub synth` (learning_synth's `make_corpus`): one corpus split by clip; the splits share no sentence.
2. `training/train_vae.py --vae_config` trains a `CineDubMelAutoencoder` per latent width (`--widths`, 16 and 32) on
   `--train_clips` training clips (their mix, speech and effects stems), each timed.
3. Held-out clips go through each system: the speech stems of `--speech_clips` test clips with speech, the effects
   stems of `--effects_clips` with effects. Systems: the truth itself; the truth's log mel through the universal
   HiFi-GAN (the vocoder's floor); synth-tiny's current waveform VAE (posterior mean, decoded); each mel VAE
   (posterior mean -> decode -> HiFi-GAN).
4. Scores: `cinedub evaluate` (pocketsphinx with the corpus grammar, Resemblyzer): WER, similarity to the truth
   (cosine of speaker embeddings) and MCD on speech, effect-onset F1 (+-40 ms) on effects. Speaker identification:
   the share of true speech segments (>= 0.3 s) whose audio is closest to its own voice among every voice of the
   corpus (each voice: the mean embedding of its reference recordings). Log-mel distance (`training_utils.
   mel_distance`, log10 HTK mels, what train_vae.py reports) on every held-out stem. The encode + decode time of a
   10 s clip (vocoder included) on one thread.

Writes `WORK/results.json` and `WORK/results.md`. `--resume` keeps the corpus and the trained VAEs in `--work`.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ..utils import REPO, machine, markdown_table, script, timed
from .learning_synth import evaluate, make_corpus

SYNTH_TINY_VAE = REPO / "src" / "cinedub_diffusers" / "pretrained" / "synth-tiny" / "vae"
GOALS = {"wer": "<= truth + 0.05", "speaker_id": ">= 0.8", "sim": ">= 0.9", "onset_f1": ">= 0.9"}
MIN_SEGMENT_SECONDS = 0.3


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", default=None, help="working folder (default: a temporary one)")
    parser.add_argument("--resume", action="store_true", help="keep the corpus and the trained VAEs in --work")
    parser.add_argument("--clips", type=int, default=96, help="corpus clips (a quarter is the test split)")
    parser.add_argument("--train_clips", type=int, default=40, help="training clips the VAEs see")
    parser.add_argument("--speech_clips", type=int, default=12, help="held-out clips with speech")
    parser.add_argument("--effects_clips", type=int, default=8, help="held-out clips with effects")
    parser.add_argument("--size", default="192x108", help="the corpus's video size (the VAEs hear only the audio)")
    parser.add_argument("--widths", default="16,32", help="latent channels of the mel VAEs")
    parser.add_argument("--steps", type=int, default=4000, help="training steps of each mel VAE")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    args.widths = [int(w) for w in args.widths.split(",") if w.strip()]
    return args


def _rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def held_out_sets(args: argparse.Namespace, test_manifest: Path) -> dict[str, Path]:
    """Manifests of the held-out stems, truth paths absolute: `speech` (the speech stem, no effects) and `effects`
    (the effects stem, no speech)."""
    corpus = test_manifest.parent
    test = _rows(test_manifest)
    speech = [r for r in test if r["segments"]][: args.speech_clips]
    effects = [r for r in test if r["effects"]][: args.effects_clips]
    sets = {
        "speech": [{**r, "wav": str(corpus / r["speech_wav"]), "effects": []} for r in speech],
        "effects": [
            {
                **{k: v for k, v in r.items() if k not in ("flat_transcript", "text_by_speaker", "ref_wav")},
                "wav": str(corpus / r["sfx_wav"]),
                "trans_cap": "none_speech",
                "segments": [],
                "words": [],
                "speakers": [],
            }
            for r in effects
        ],
    }
    paths = {}
    for name, rows in sets.items():
        paths[name] = corpus / f"held_out_{name}.jsonl"  # beside the corpus: its reference voices' paths are relative
        paths[name].write_text("".join(json.dumps(r) + "\n" for r in rows))
    return paths


def train_mel_vae(args: argparse.Namespace, work: Path, train_manifest: Path, width: int) -> dict:
    """Train the `width`-channel mel VAE (train_vae.py); its folder, wall seconds and metrics."""
    folder = work / f"mel{width}"
    if not (args.resume and (folder / "metrics.json").is_file()):
        config = work / f"mel{width}.json"
        config.write_text(json.dumps({"_class_name": "CineDubMelAutoencoder", "latent_channels": width}))
        seconds = script(
            "train_vae",
            "--train_data",
            str(train_manifest),
            "--manifest_keys",
            "mix_wav,speech_wav,sfx_wav",
            "--holdout",
            "4",
            "--vae_config",
            str(config),
            "--output_dir",
            str(folder),
            "--overwrite",
            "--max_train_steps",
            str(args.steps),
            "--learning_rate",
            "1e-3",
            "--lr_scheduler",
            "cosine",
            "--lr_warmup_steps",
            "100",
            "--checkpointing_steps",
            "100000",
            "--seed",
            str(args.seed),
        )
        (folder / "benchmark_seconds.json").write_text(json.dumps(seconds))
    metrics = json.loads((folder / "metrics.json").read_text())
    return {
        "folder": str(folder),
        "train_seconds": round(json.loads((folder / "benchmark_seconds.json").read_text()), 1),
        "holdout_mel_l1": round(metrics["holdout"]["mel_l1"], 4),
        "holdout_mel_l1_at_start": round(metrics["holdout_at_start"]["mel_l1"], 4),
    }


def systems(work: Path, widths: list[int]) -> dict:
    """name -> a round trip of 16 kHz audio `[1, 1, N]` -> `[1, 1, N // 640 * 640]` (a tensor)."""
    from diffusers import AutoencoderOobleck

    from cinedub_diffusers import CineDubMelAutoencoder
    from cinedub_diffusers.models.autoencoders.autoencoder_cinedub import legacy_weight_norm
    from cinedub_diffusers.models.hifigan import load_universal_hifigan

    vocoder = load_universal_hifigan()
    with legacy_weight_norm():
        oobleck = AutoencoderOobleck.from_pretrained(SYNTH_TINY_VAE).eval()
    mels = {w: CineDubMelAutoencoder.from_pretrained(work / f"mel{w}").eval() for w in widths}
    front = next(iter(mels.values()))  # `log_mel` has no weights: any mel VAE's

    def oobleck_trip(wave):
        return oobleck.decode(oobleck.encode(wave).latent_dist.mean).sample

    def mel_trip(vae):
        return lambda wave: vae.mel_to_waveform(vae.decode(vae.encode(wave).latent_dist.mean).sample, vocoder)

    out = {
        "truth": lambda wave: wave,
        "truth's mel, vocoded": lambda wave: front.mel_to_waveform(front.log_mel(wave), vocoder),
        "synth-tiny VAE (Oobleck, 8 ch)": oobleck_trip,
    }
    out.update({f"mel VAE, {w} ch": mel_trip(vae) for w, vae in mels.items()})
    return out


def round_trip(trip, manifest: Path, out: Path) -> list[float]:
    """`<id>.wav` in `out` for each row of `manifest`: its truth through `trip`, zero-padded to the truth's length;
    returns the log-mel distance of each to its truth."""
    from cinedub_diffusers.evaluation.audio import load_audio
    from cinedub_diffusers.media import write_wav
    from cinedub_diffusers.training_utils import mel_distance

    out.mkdir(parents=True, exist_ok=True)
    distances = []
    for row in _rows(manifest):
        truth = torch.from_numpy(load_audio(row["wav"]))
        with torch.inference_mode():
            audio = trip(truth[None, None]).float()[0, 0, : len(truth)]
        audio = torch.nn.functional.pad(audio, (0, len(truth) - len(audio)))
        distances.append(float(mel_distance(audio[None], truth[None], 16000)[0]))
        write_wav(out / f"{row['id']}.wav", audio.numpy())
    return distances


def voice_embeddings(corpus_manifest: Path, encoder) -> dict[str, np.ndarray]:
    """Every voice of the corpus: the mean unit embedding of its reference recordings (all clips)."""
    from cinedub_diffusers.evaluation.audio import load_audio
    from cinedub_diffusers.evaluation.speaker import _unit

    embeddings: dict[str, list[np.ndarray]] = {}
    for row in _rows(corpus_manifest):
        for speaker in row.get("speakers") or []:
            audio = load_audio(corpus_manifest.parent / speaker["ref_wav"])
            embeddings.setdefault(speaker["voice"], []).append(_unit(encoder.embed(audio)))
    return {voice: _unit(np.mean(vectors, axis=0)) for voice, vectors in embeddings.items()}


def speaker_identification(generated: Path, manifest: Path, voices: dict, encoder) -> float:
    """The share of true segments (>= `MIN_SEGMENT_SECONDS`) whose audio in `generated` is closest to the segment's
    own voice among every voice of the corpus."""
    from cinedub_diffusers.evaluation.audio import SAMPLE_RATE, load_audio
    from cinedub_diffusers.evaluation.speaker import similarity

    hits = []
    for row in _rows(manifest):
        audio = load_audio(generated / f"{row['id']}.wav")
        voice_of = {s["id"]: s["voice"] for s in row["speakers"]}
        for segment in row["segments"]:
            piece = audio[int(segment["start"] * SAMPLE_RATE) : int(segment["end"] * SAMPLE_RATE)]
            if len(piece) < MIN_SEGMENT_SECONDS * SAMPLE_RATE:
                continue
            embedding = encoder.embed(piece)
            hits.append(max(voices, key=lambda v: similarity(embedding, voices[v])) == voice_of[segment["speaker"]])
    return float(np.mean(hits))


def ten_second_seconds(trip, manifest: Path) -> float:
    """The median wall seconds (of 3) of `trip` on a 10 s clip (a held-out stem looped), one thread."""
    from cinedub_diffusers.evaluation.audio import load_audio

    clip = torch.from_numpy(load_audio(_rows(manifest)[0]["wav"]))
    wave = clip.repeat(-(-160000 // len(clip)))[:160000][None, None]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.inference_mode():
            seconds, audio = timed(trip, wave, repeats=3)
    finally:
        torch.set_num_threads(threads)
    assert audio.shape[-1] == 160000
    return seconds


def _f(value, digits: int = 3) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def report(results: dict) -> str:
    truth_wer = results["systems"]["truth"]["wer"]
    rows = []
    for name, s in results["systems"].items():
        rows.append(
            [
                name,
                _f(s["wer"]),
                _f(s["speaker_id"]),
                _f(s["sim"]),
                _f(s["onset_f1"]),
                f"{_f(s['onset_precision'], 2)} / {_f(s['onset_recall'], 2)}",
                _f(s["mel_distance"]),
                _f(s["mcd"], 2),
                _f(s["ten_second_seconds"], 2),
                s.get("train", ""),
            ]
        )
    columns = [
        "system",
        f"WER (goal {truth_wer + 0.05:.3f})",
        "speaker id (>= 0.8)",
        "similarity to truth (>= 0.9)",
        "onset F1 (>= 0.9)",
        "onset precision / recall",
        "log-mel distance",
        "MCD (dB)",
        "10 s encode + decode (s)",
        "training",
    ]
    c, s = results["corpus"], results["sets"]
    lines = [
        markdown_table(columns, rows, "lrrrrrrrrl"),
        "",
        f"Corpus: CineDub-Synth seed {results['settings']['seed']}, {c['train_clips']} training clips of which "
        f"{results['settings']['train_clips']} trained on, {c['test_clips']} held out; scored: the speech stems of "
        f"{s['speech']} held-out clips, the effects stems of {s['effects']}; {len(results['voices'])} corpus voices. "
        f"WER: pocketsphinx with the corpus grammar; speaker id among the corpus voices and similarity: Resemblyzer; "
        f"log-mel distance: log10 HTK mels, mean over all scored stems; time: one thread, vocoder included.",
        f"Ran on {results['machine']}; total {results['total_seconds']:.0f} s.",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from diffusers.utils import logging as diffusers_logging
    from transformers.utils import logging as transformers_logging

    from cinedub_diffusers._files import check_output_folder
    from cinedub_diffusers.evaluation import load_speaker_encoder

    diffusers_logging.disable_progress_bar()
    transformers_logging.disable_progress_bar()
    work = Path(args.work or tempfile.mkdtemp(prefix="mel_vae_goals_"))
    try:
        check_output_folder(work, args.resume, flag="--work", overwrite_flag="--resume")
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    work.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()

    def log(message: str) -> None:
        print(f"[{time.perf_counter() - started:6.0f} s] {message}", flush=True)

    corpus_args = argparse.Namespace(size=args.size, clips=args.clips, seed=args.seed, test_clips=10**6)
    corpus_args.resume = args.resume
    train_manifest, test_manifest, corpus = make_corpus(corpus_args, work)
    trained_on = train_manifest.parent / "train_vae.jsonl"  # beside the corpus: its paths are relative
    trained_on.write_text("".join(json.dumps(r) + "\n" for r in _rows(train_manifest)[: args.train_clips]))
    sets = held_out_sets(args, test_manifest)
    log(f"corpus: {corpus}")
    trained = {}
    for width in args.widths:
        trained[width] = train_mel_vae(args, work, trained_on, width)
        log(f"mel{width} trained: {trained[width]}")

    encoder = load_speaker_encoder("resemblyzer")
    voices = voice_embeddings(train_manifest.parent / "manifest.jsonl", encoder)
    results: dict = {
        "settings": {k: v for k, v in vars(args).items() if k != "work"},
        "corpus": corpus,
        "sets": {name: len(_rows(path)) for name, path in sets.items()},
        "voices": sorted(voices),
        "goals": GOALS,
        "systems": {},
    }
    for name, trip in systems(work, args.widths).items():
        folder = work / "round_trips" / name.replace(" ", "_").replace(",", "").replace("'", "")
        distances = []
        for part, manifest in sets.items():
            distances += round_trip(trip, manifest, folder / part)
        speech = evaluate(folder / "speech", sets["speech"], "wer,sim,mcd")["corpus"]
        effects = evaluate(folder / "effects", sets["effects"], "onset")
        clips = effects["clips"]
        result = {
            "wer": speech.get("wer"),
            "speaker_id": speaker_identification(folder / "speech", sets["speech"], voices, encoder),
            "sim": speech.get("sim"),
            "onset_f1": effects["corpus"].get("onset_f1"),
            "onset_precision": float(np.mean([c["onset_precision"] for c in clips])),
            "onset_recall": float(np.mean([c["onset_recall"] for c in clips])),
            "mel_distance": float(np.mean(distances)),
            "mcd": speech.get("mcd_dtw"),
            "ten_second_seconds": None if name == "truth" else ten_second_seconds(trip, sets["speech"]),
        }
        width = next((w for w in args.widths if name == f"mel VAE, {w} ch"), None)
        if width is not None:
            t = trained[width]
            result["train"] = f"{args.steps} steps, {t['train_seconds'] / 60:.1f} min"
            result["training"] = t
        results["systems"][name] = result
        log(f"{name}: {result}")
    results["machine"] = machine()
    results["total_seconds"] = round(time.perf_counter() - started, 1)
    (work / "results.json").write_text(json.dumps(results, indent=2))
    table = report(results)
    (work / "results.md").write_text(table + "\n")
    print(table)
    print(f"\n(results in {work / 'results.json'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
