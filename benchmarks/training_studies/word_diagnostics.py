#!/usr/bin/env python
"""Why synth-tiny says no words: how much of the speech latents the spoken phonemes explain, and how much of that
the DiT takes from the transcript, by noise level.

    python -m benchmarks.training_studies.word_diagnostics --work WORK [--model DIR] [--rows 32] [--draws 4]
        [--oracle_metrics wer] [--oracle_steps 3000 --oracle_code 1.0]

WORK is a `benchmarks.training_studies.learning_synth` work folder (its corpus manifest and stored features);
`--model` a pipeline folder (default: WORK's A->L model, as its `results.json` names it).
- The phoneme oracle: each latent frame (25/s) of the training split's speech stems is labelled with what the
  manifest says is spoken at the frame's centre, and each test frame is predicted by the mean training frame of its
  label. The residual (MSE over the MSE of the mean frame), for labels of growing detail: speech or not; the voice too;
  the phoneme; the phoneme and which third of it; the voice, phoneme and third. The gap between "voice, speech or
  not" and the phoneme rows is what knowing the words (and their timing) is worth in the loss.
- Transcript reliance by noise level: the v-objective loss (v2s, no condition dropout, `--draws` fixed draws) of the
  first `--rows` test rows and as many training rows at fixed times t, with each row's own transcript and with the
  next row's. A DiT that reads the words loses most where the phonemes are not yet in its input (t near 1).
- With `--oracle_steps N`: the DiT given the words' timing. Copies of the stored features whose Synchformer tokens
  (24/s, read at their nominal times) also carry a fixed random code of the phoneme spoken at each token's time
  (`--oracle_code` x a +-1 code per phoneme; silence adds nothing), the model trained N more linguistic steps on
  them (the benchmark's own settings) and the test clips dubbed from their oracle features and scored (WER, words
  right): whether the DiT and sampler say the words once the phonemes and their times are in its input, so that what
  is left to learn is the transcript's alignment. The stored features are left as they are.
Prints the tables; writes WORK/word_diagnostics.json (and WORK/word_diagnostics/ with `--oracle_steps`: refused if
it is there, unless --overwrite).
"""

from __future__ import annotations

import argparse
import json
import shutil
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from cinedub_diffusers._files import check_output_folder

from ..utils import markdown_table
from .learning_synth import dub_test, evaluate, figures, train_stage, with_next_clips_condition
from .sync_diagnostics import token_times, with_sync_tokens

TIMES = (0.2, 0.5, 0.8, 0.95)
FRAME_RATE = 25.0  # the speech latents' frames a second
LABELS = {  # name -> the part of a frame's (voice, phoneme, third) label it keeps; silence is phoneme None
    "speech or not": lambda voice, phoneme, third: phoneme is None,
    "voice, speech or not": lambda voice, phoneme, third: (voice, phoneme is None),
    "phoneme": lambda voice, phoneme, third: phoneme,
    "phoneme, third": lambda voice, phoneme, third: (phoneme, third),
    "voice, phoneme, third": lambda voice, phoneme, third: (voice, phoneme, third),
}


def frame_labels(clip: dict, frames: int) -> list[tuple[str | None, str | None, int]]:
    """`(voice, phoneme, third)` of each latent frame of a manifest clip: the speaking voice of the segment around the
    frame's centre (None between segments), the phoneme there (None: silence) and which third of it (0-2)."""
    centres = (np.arange(frames) + 0.5) / FRAME_RATE
    voices = {s["id"]: s["voice"] for s in clip["speakers"]}
    labels: list[tuple[str | None, str | None, int]] = [(None, None, 0)] * frames
    for segment in clip["segments"]:
        for k in np.nonzero((centres >= segment["start"]) & (centres < segment["end"]))[0]:
            labels[k] = (voices[segment["speaker"]], None, 0)
    for p in clip["phonemes"]:
        inside = np.nonzero((centres >= p["start"]) & (centres < p["end"]))[0]
        for k in inside:
            third = min(2, int(3 * (centres[k] - p["start"]) / max(p["end"] - p["start"], 1e-6)))
            labels[k] = (voices[p["speaker"]], p["phoneme"], third)
    return labels


def speech_frames(rows: Iterable[dict], manifest: dict[str, dict]) -> tuple[np.ndarray, list[tuple]]:
    """The speech-stem latent frames `[N, C]` (posterior means) of the rows with timed phonemes, and their labels."""
    latents, labels = [], []
    for row in rows:
        clip = manifest[row["meta"]["id"]]
        if "speech_mean" not in row or not clip["phonemes"]:
            continue
        x = row["speech_mean"].numpy().T
        latents.append(x)
        labels += frame_labels(clip, len(x))
    return np.concatenate(latents), labels


def label_means(frames: np.ndarray, labels: list[tuple], key) -> dict:
    """The mean of `frames` `[N, C]` for each value of `key(*label)`."""
    sums: dict = defaultdict(lambda: np.zeros(frames.shape[1]))
    counts: dict = defaultdict(int)
    for x, label in zip(frames, labels):
        sums[key(*label)] += x
        counts[key(*label)] += 1
    return {k: sums[k] / counts[k] for k in counts}


def predict_frames(means: dict, labels: list[tuple], key, fallback: np.ndarray) -> np.ndarray:
    """`[N, C]`: each label's mean frame (`fallback` for a label `means` lacks)."""
    return np.stack([means.get(key(*label), fallback) for label in labels])


def phoneme_oracle(train: tuple[np.ndarray, list], test: tuple[np.ndarray, list]) -> dict[str, float]:
    """`LABELS` name -> the test frames' residual when predicted by their label's mean training frame (a label the
    training split lacks: the mean frame), over the residual of the mean frame alone."""
    (x_train, l_train), (x_test, l_test) = train, test
    mean = x_train.mean(0)
    baseline = float(((x_test - mean) ** 2).mean())
    return {
        name: float(((x_test - predict_frames(label_means(x_train, l_train, key), l_test, key, mean)) ** 2).mean())
        / baseline
        for name, key in LABELS.items()
    }


def decode_oracle(pipe, train: tuple[np.ndarray, list], rows: list[dict], manifest: dict, out: Path) -> Path:
    """`<id>.wav` for each test row with timed phonemes: its speech latents replaced, frame by frame, by the mean
    training frame of the frame's (voice, phoneme, third), then decoded by the VAE: can a DiT whose prediction is
    that blurred template say the words? (the speech stems' own latents, decoded, are the ceiling)"""
    from cinedub_diffusers.media import write_wav

    key = LABELS["voice, phoneme, third"]
    means = label_means(*train, key)
    fallback = train[0].mean(0)
    out.mkdir(parents=True, exist_ok=True)
    for row in rows:
        clip = manifest[row["meta"]["id"]]
        if "speech_mean" not in row or not clip["phonemes"]:
            continue
        frames = row["speech_mean"].shape[-1]
        latents = torch.from_numpy(predict_frames(means, frame_labels(clip, frames), key, fallback).T).float()
        samples = int(min(float(row["meta"]["dur"]), pipe.window_seconds) * pipe.sample_rate)
        with torch.no_grad():
            audio = pipe.decode_latents(latents[None], samples)[0, 0]
        write_wav(out / f"{row['meta']['id']}.wav", audio.numpy(), pipe.sample_rate)
    return out


def phoneme_codes(manifest: dict[str, dict], width: int, scale: float, seed: int = 0) -> dict[str, torch.Tensor]:
    """A fixed `scale` x +-1 code `[width]` for every phoneme the corpus speaks."""
    phonemes = sorted({p["phoneme"] for clip in manifest.values() for p in clip["phonemes"]})
    generator = torch.Generator().manual_seed(seed)
    signs = torch.randint(0, 2, (len(phonemes), width), generator=generator).float() * 2 - 1
    return {phoneme: scale * sign for phoneme, sign in zip(phonemes, signs)}


def phoneme_oracle_features(source: Path, manifest: dict[str, dict], codes: dict, out: Path) -> Path:
    """A copy of the feature folder `source` whose Synchformer tokens (token j at j / 24 s) carry the code of the
    phoneme spoken then."""

    def mark(clip: str, tokens: torch.Tensor) -> torch.Tensor:
        times = torch.from_numpy(token_times(len(tokens), "nominal"))
        for p in manifest[clip]["phonemes"]:
            tokens[(times >= p["start"]) & (times < p["end"])] += codes[p["phoneme"]].to(tokens.dtype)
        return tokens

    return with_sync_tokens(source, out, mark)


def train_with_phoneme_oracle(args, work: Path, model: Path, manifest: dict[str, dict]) -> dict:
    """`--oracle_steps`: `model` trained on the oracle features, the test clips dubbed from theirs and scored."""
    from cinedub_diffusers import CineDubPipeline
    from cinedub_diffusers.training_utils import FeatureDataset

    settings = json.loads((work / "results.json").read_text())["settings"]
    out = work / "word_diagnostics"
    shutil.rmtree(out, ignore_errors=True)  # an earlier run's (parse_args refused it without --overwrite)
    width = FeatureDataset(work / "features_test")[0]["sync_embeds"].shape[-1]
    codes = phoneme_codes(manifest, width, args.oracle_code)
    features = {
        split: phoneme_oracle_features(work / f"features_{split}", manifest, codes, out / f"features_{split}")
        for split in ("train", "test")
    }
    benchmark = argparse.Namespace(**{**settings, "resume": False})
    took = train_stage(
        benchmark, work, model, out / "model", "linguistic", args.oracle_steps, features=features["train"]
    )
    pipe = CineDubPipeline.from_pretrained(out / "model")
    pipe.set_progress_bar_config(disable=True)
    test = FeatureDataset(features["test"])
    rows = [test[i] for i in range(len(test))]
    guidance = {"guidance_scale": settings.get("guidance_scale")}  # (None: the model's default, the released 7.0)
    dubs = dub_test(pipe, rows, out / "dubs", settings["inference_steps"], settings["seed"], **guidance)
    scored = figures(evaluate(dubs, work / "synth" / "test.jsonl", args.oracle_metrics + ",sim,onset"))
    return {"steps": args.oracle_steps, "code": args.oracle_code, "train_seconds": round(took, 1), **scored}


def transcript_reliance_by_time(transformer, rows: list[dict], window_seconds: float, draws: int) -> dict:
    """t -> (the v2s v-loss of `rows` with their own transcripts, with the next row's), `draws` draws at each t."""
    from cinedub_diffusers.training_utils import CONDITION_GROUPS, CineDubTrainingObjective, ObjectiveConfig

    class AtTime(CineDubTrainingObjective):
        time = 0.5

        def draw(self, row, epoch):
            chosen = super().draw(row, epoch)
            if chosen is not None:
                chosen["t"] = self.time
            return chosen

    config = ObjectiveConfig(task_probs={"v2s": 1.0}, dropout_probs=dict.fromkeys(CONDITION_GROUPS, 0.0), seed=1234)
    objective = AtTime(transformer, config, window_seconds).eval()
    other = with_next_clips_condition(rows, "transcript")
    losses = {}
    for t in TIMES:
        objective.time = t
        with torch.no_grad():
            own, swapped = (np.mean([float(objective(r, epoch)[0]) for epoch in range(draws)]) for r in (rows, other))
        losses[str(t)] = (float(own), float(swapped))
    return losses


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", required=True, help="a learning_synth work folder")
    parser.add_argument("--model", default=None, help="a pipeline folder (default: WORK's A->L model)")
    parser.add_argument("--rows", type=int, default=32, help="test rows, and as many training rows, for the losses")
    parser.add_argument("--draws", type=int, default=4, help="fixed noise draws per time")
    parser.add_argument(
        "--oracle_steps", type=int, default=0, help="train on the phoneme-oracle features this many steps (0: off)"
    )
    parser.add_argument("--oracle_code", type=float, default=1.0, help="the size of a phoneme's code (per dim)")
    parser.add_argument(
        "--oracle_metrics",
        default="wer",
        help="`cinedub evaluate --metrics` of the decoded oracle (wer: pocketsphinx, minutes on noise-like audio)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="with --oracle_steps: replace WORK/word_diagnostics from an earlier run",
    )
    args = parser.parse_args(argv)
    if args.oracle_steps:
        try:
            check_output_folder(Path(args.work) / "word_diagnostics", args.overwrite, "--work", "--overwrite")
        except ValueError as error:
            parser.error(str(error))
    return args


def main(argv: list[str] | None = None) -> int:
    from cinedub_diffusers import CineDubPipeline
    from cinedub_diffusers.training_utils import FeatureDataset

    args = parse_args(argv)
    work = Path(args.work)
    manifest = {r["id"]: r for r in map(json.loads, (work / "synth" / "manifest.jsonl").read_text().splitlines())}
    model = args.model or json.loads((work / "results.json").read_text())["curricula"]["A->L"]["model"]
    splits = {s: FeatureDataset(work / f"features_{s}") for s in ("train", "test")}

    rows = {
        "train": [splits["train"][i] for i in range(min(args.rows, len(splits["train"])))],
        "test": [splits["test"][i] for i in range(len(splits["test"]))],
    }
    train_frames = speech_frames((splits["train"][i] for i in range(len(splits["train"]))), manifest)
    oracle = phoneme_oracle(train_frames, speech_frames(rows["test"], manifest))
    print(
        markdown_table(["frame label known", "residual (mean frame: 1)"], [[k, f"{v:.3f}"] for k, v in oracle.items()])
    )

    pipe = CineDubPipeline.from_pretrained(model)
    pipe.set_progress_bar_config(disable=True)
    decoded = figures(
        evaluate(
            decode_oracle(pipe, train_frames, rows["test"], manifest, work / "dubs" / "phoneme_oracle"),
            work / "synth" / "test.jsonl",
            args.oracle_metrics,
        )
    )
    print(f"\nthe phoneme oracle's frames decoded (test clips with speech): {decoded}")
    reliance = {
        split: transcript_reliance_by_time(pipe.transformer, rows[split][: args.rows], pipe.window_seconds, args.draws)
        for split in ("test", "train")
    }
    table = [
        [
            t,
            *(
                f"{reliance[s][t][0]:.4f} / {reliance[s][t][1]:.4f} ({reliance[s][t][1] / reliance[s][t][0] - 1:+.1%})"
                for s in ("test", "train")
            ),
        ]
        for t in reliance["test"]
    ]
    print()
    print(markdown_table(["t", "test: own / another's transcript", "training rows: own / another's"], table))
    results = {
        **vars(args),
        "model": str(model),
        "phoneme_oracle": oracle,
        "phoneme_oracle_decoded": decoded,
        "transcript_reliance_by_time": reliance,
    }
    if args.oracle_steps:
        results["trained_with_phoneme_oracle"] = train_with_phoneme_oracle(args, work, Path(model), manifest)
        print(
            f"\nthe DiT trained {args.oracle_steps} more steps with the phonemes in its input: "
            f"{results['trained_with_phoneme_oracle']}"
        )
    (work / "word_diagnostics.json").write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
