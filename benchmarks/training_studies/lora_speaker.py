#!/usr/bin/env python
"""Speaker adaptation with `training/train_lora.py`: does a LoRA move synth-tiny's speech towards a voice it never
heard, without losing sync? (issue 24's LoRA proof)

    python -m benchmarks.training_studies.lora_speaker            # the full run (about 10 minutes on 2 CPU cores)
    python -m benchmarks.training_studies.lora_speaker --quick    # CI: a couple of minutes, asserts the direction
    python -m benchmarks.training_studies.lora_speaker --base PIPELINE --voice en+klatt --work runs/lora

1. Two CineDub-Synth corpora (`cinedub synth`): `--clips` one-speaker clips (speech, and speech with effects) of
   `--voice`, one of `UNHEARD_VOICES` (espeak-ng voices no default corpus casts: the bundled synth-tiny never heard
   them), split by sentence; and `--prior_clips` clips of the default cast (what the base was trained on); both at
   the corpus version synth-tiny was trained on (`synthetic.corpus.SYNTH_TINY_CORPUS_VERSION`).
2. Features of both (`precompute_features.py`, the base's encoders).
3. The LoRA: `train_lora.py` on `--lora_clips` training clips of the voice (rank `--rank`), the default cast's clips
   as the prior against forgetting.
4. Before and after, on the same prompts: each of `--test_clips` held-out clips (sentences the LoRA never saw) dubbed
   from its features (its video, transcript and reference recording of the voice) with each of `--sampling_seeds`
   seeds (the same seeds before and after; a clip's onset F1 moves by about 0.1 from seed to seed), scored by
   `cinedub evaluate` and averaged over the seeds: similarity to the clip's reference recording at the true speech
   times (`sim_ref`) and to the true audio (`sim`), speech IoU against the true word spans, effect-onset F1 (+-40
   ms); also the share of dubs whose voice is closer to the voice than to every voice of the default cast
   (Resemblyzer, each voice the mean embedding of its reference recordings), and the test clips' v-objective loss.
   The test audio through the VAE is the ceiling.

The goal: `sim_ref` up by at least `SIMILARITY_GOAL` over the base, onset F1 and speech IoU down by at most
`SYNC_TOLERANCE`. Writes `WORK/results.json` and `WORK/results.md`; `--quick` exits non-zero unless more dubs are
identified as the voice after than before (on 4 clips and one seed, `sim_ref` itself moves by a few hundredths
either way: it is reported).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ..utils import markdown_table, script, timed
from .learning_synth import dub_test, evaluate, figures, reconstruct_test, v_loss

SIMILARITY_GOAL, SYNC_TOLERANCE = 0.05, 0.05
TARGETS = "to_q,to_k,to_v,to_out.0,ff.net.0.proj,ff.net.2"  # attention and feed-forward: timbre is not only attention
PRESETS = {
    "full": dict(
        clips=200,
        prior_clips=120,
        lora_clips=120,
        test_clips=24,
        lora_steps=1500,
        rank=16,
        size="384x216",
        duration="2-8",
        inference_steps=25,
        sampling_seeds=3,
        target_modules=TARGETS,
    ),
    "quick": dict(
        clips=30,
        prior_clips=8,
        lora_clips=16,
        test_clips=4,
        lora_steps=80,
        rank=8,
        size="192x108",
        duration="2-4",
        inference_steps=10,
        sampling_seeds=1,
        target_modules=TARGETS,
    ),
}
METRICS = "sim,sync,onset"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help=f"the CI-sized run: {PRESETS['quick']}")
    parser.add_argument("--work", default=None, help="working folder (default: a temporary one)")
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty --work folder")
    parser.add_argument("--base", default="synth-tiny", help="the base pipeline (default: the bundled synth-tiny)")
    parser.add_argument("--voice", default="en+grandma", help="the voice to adapt to (one the base never heard)")
    for key, value in PRESETS["full"].items():
        parser.add_argument(f"--{key}", type=type(value), default=None, help=f"default {value}")
    parser.add_argument("--learning_rate", type=float, default=1e-3)
    parser.add_argument("--prior_loss_weight", type=float, default=1.0, help="train_lora.py's flag")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for key, value in PRESETS["quick" if args.quick else "full"].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    return args


def make_corpora(args: argparse.Namespace, work: Path) -> tuple[Path, dict[str, list[dict]]]:
    """The voice's corpus and the default cast's; returns the voice corpus's folder and the rows by role."""
    from cinedub_diffusers.synthetic import SynthOptions, generate_corpus
    from cinedub_diffusers.synthetic.corpus import SYNTH_TINY_CORPUS_VERSION
    from cinedub_diffusers.synthetic.speech import UNHEARD_VOICES

    if args.voice not in UNHEARD_VOICES:
        raise ValueError(f"--voice must be a voice the default corpus never casts, one of {', '.join(UNHEARD_VOICES)}")
    width, height = (int(x) for x in args.size.split("x"))
    lo, hi = (float(x) for x in args.duration.split("-"))
    common = dict(
        duration=(lo, hi),
        size=(width, height),
        speakers=(1, 1),
        tasks=("v2s", "v2sa"),
        version=SYNTH_TINY_CORPUS_VERSION,
    )
    voice = generate_corpus(
        work / "voice",
        args.clips,
        seed=args.seed,
        options=SynthOptions(voices=(args.voice,), test_fraction=0.25, **common),
        overwrite=True,
    )
    prior = generate_corpus(
        work / "prior", args.prior_clips, seed=args.seed + 1, options=SynthOptions(**common), overwrite=True
    )
    rows = [json.loads(line) for line in voice.read_text().splitlines()]
    split = {
        "lora": [r for r in rows if r["split"] == "train"][: args.lora_clips],
        "test": [r for r in rows if r["split"] == "test"][: args.test_clips],
        "prior": [json.loads(line) for line in prior.read_text().splitlines()],
    }
    if len(split["lora"]) < args.lora_clips or len(split["test"]) < args.test_clips:
        raise ValueError(
            f"--clips {args.clips} gave {len(split['lora'])} training and {len(split['test'])} test clips of the "
            f"voice; --lora_clips {args.lora_clips} and --test_clips {args.test_clips} need more --clips"
        )
    for name, part in split.items():  # manifests beside the clips, so their relative paths resolve
        folder = voice.parent if name != "prior" else prior.parent
        (folder / f"{name}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in part))
    return voice.parent, split


def voice_anchors(encoder, corpus: Path, rows: list[dict]) -> dict[str, np.ndarray]:
    """{voice: the mean speaker embedding of its reference recordings in `rows`}."""
    from cinedub_diffusers.evaluation.audio import load_audio

    by_voice: dict[str, list[np.ndarray]] = {}
    for row in rows:
        for speaker in row["speakers"]:
            by_voice.setdefault(speaker["voice"], []).append(encoder.embed(load_audio(corpus / speaker["ref_wav"])))
    return {voice: np.mean(embeddings, axis=0) for voice, embeddings in by_voice.items()}


def identified(encoder, folder: Path, anchors: dict[str, np.ndarray], voice: str) -> float:
    """The share of `folder`'s wavs whose voice is closer to `voice` than to every other voice of `anchors`."""
    from cinedub_diffusers.evaluation.audio import load_audio
    from cinedub_diffusers.evaluation.speaker import similarity

    hits = []
    for wav in sorted(folder.glob("*.wav")):
        embedding = encoder.embed(load_audio(wav))
        hits.append(max(anchors, key=lambda v: similarity(embedding, anchors[v])) == voice)
    return float(np.mean(hits))


def score(args: argparse.Namespace, work: Path, corpus: Path, split: dict, lora: Path) -> dict:
    """The ceiling, the base and the base with the LoRA on the test clips (see the module docstring)."""
    from cinedub_diffusers import CineDubPipeline
    from cinedub_diffusers.evaluation.speaker import Resemblyzer
    from cinedub_diffusers.training_utils import FeatureDataset
    from cinedub_diffusers.validation import resolve_model

    encoder = Resemblyzer()
    anchors = voice_anchors(encoder, work / "prior", split["prior"])
    anchors[args.voice] = voice_anchors(encoder, corpus, split["lora"])[args.voice]
    test = FeatureDataset(work / "features_test")
    rows = [test[i] for i in range(len(test))]
    manifest = corpus / "test.jsonl"
    pipe = CineDubPipeline.from_pretrained(resolve_model(args.base))
    pipe.set_progress_bar_config(disable=True)
    results = {}
    for name in ("ceiling", "base", "base + LoRA"):
        folders = []
        if name == "ceiling":  # deterministic: one pass
            folders.append(reconstruct_test(pipe, rows, work / "dubs" / "ceiling"))
        else:
            if name == "base + LoRA":
                pipe.load_lora_weights(lora)
            for seed in range(args.seed, args.seed + args.sampling_seeds):
                folder = work / "dubs" / f"{name.replace(' + ', '_')}_seed{seed}"
                folders.append(dub_test(pipe, rows, folder, args.inference_steps, seed))
        scored = [
            {**figures(evaluate(f, manifest, METRICS)), "identified": identified(encoder, f, anchors, args.voice)}
            for f in folders
        ]
        results[name] = {k: _mean([s[k] for s in scored]) for k in scored[0]}
        if name != "ceiling":
            results[name]["v_loss"] = v_loss(pipe.transformer, rows, pipe.window_seconds)
    return results


def _mean(values: list) -> float | None:
    """The mean over sampling seeds (None where a figure was not computed)."""
    present = [v for v in values if v is not None]
    return float(np.mean(present)) if present else None


def verdict(results: dict) -> dict:
    """The goal's three checks: similarity up by SIMILARITY_GOAL, onset F1 and speech IoU down by at most
    SYNC_TOLERANCE."""
    base, adapted = results["base"], results["base + LoRA"]
    gain = adapted["sim_ref"] - base["sim_ref"]
    checks = {"similarity_gain": gain, "similarity_goal_met": gain >= SIMILARITY_GOAL}
    for key in ("onset_f1", "speech_iou_words"):
        if base.get(key) is not None and adapted.get(key) is not None:
            checks[f"{key}_change"] = adapted[key] - base[key]
            checks[f"{key}_kept"] = adapted[key] - base[key] >= -SYNC_TOLERANCE
    return checks


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from diffusers.utils import logging as diffusers_logging

    from cinedub_diffusers._files import check_output_folder
    from cinedub_diffusers.validation import resolve_model

    diffusers_logging.disable_progress_bar()
    work = Path(args.work or tempfile.mkdtemp(prefix="lora_speaker_"))
    try:
        check_output_folder(work, args.overwrite, flag="--work")
        base = resolve_model(args.base)
        seconds, (corpus, split) = timed(make_corpora, args, work)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    started, timings = time.perf_counter() - seconds, {"corpora": round(seconds, 1)}
    for name, folder in (("lora", corpus), ("test", corpus), ("prior", work / "prior")):
        timings[f"features {name}"] = script(
            "precompute_features",
            "--manifest",
            str(folder / f"{name}.jsonl"),
            "--pretrained_model_name_or_path",
            base,
            "--output_dir",
            str(work / f"features_{name}"),
        )
    lora = work / "lora"
    timings["lora"] = script(
        "train_lora",
        "--pretrained_model_name_or_path",
        base,
        "--train_data_dir",
        str(work / "features_lora"),
        "--prior_data_dir",
        str(work / "features_prior"),
        "--prior_loss_weight",
        str(args.prior_loss_weight),
        "--output_dir",
        str(lora),
        "--rank",
        str(args.rank),
        "--target_modules",
        args.target_modules,
        "--max_train_steps",
        str(args.lora_steps),
        "--train_batch_size",
        "4",
        "--learning_rate",
        str(args.learning_rate),
        "--checkpointing_steps",
        str(args.lora_steps),
        "--num_validation_rows",
        "0",
        "--seed",
        str(args.seed),
    )
    timings["score"], results = timed(score, args, work, corpus, split, lora)
    from safetensors import safe_open

    with safe_open(str(lora / "pytorch_lora_weights.safetensors"), framework="pt") as f:
        parameters = sum(math.prod(f.get_slice(k).get_shape()) for k in f.keys())
    summary = {
        "settings": {k: v for k, v in vars(args).items() if k not in ("work", "overwrite")},
        "clips": {k: len(v) for k, v in split.items()},
        "scores": results,
        "verdict": verdict(results),
        "adapter": {"parameters": parameters, "bytes": (lora / "pytorch_lora_weights.safetensors").stat().st_size},
        "seconds": {k: round(v, 1) for k, v in timings.items()},
        "total_seconds": round(time.perf_counter() - started, 1),
        "torch_threads": torch.get_num_threads(),
    }
    (work / "results.json").write_text(json.dumps(summary, indent=2))
    (work / "results.md").write_text(report(summary) + "\n")
    print(report(summary))
    print(f"\n(results in {work / 'results.json'})")
    scores = summary["scores"]
    if args.quick and not scores["base + LoRA"]["identified"] > scores["base"]["identified"]:
        print("FAIL: the LoRA did not move the dubs towards the voice", file=sys.stderr)
        return 1
    return 0


def _f(value, digits: int = 3) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def report(summary: dict) -> str:
    s, v = summary["settings"], summary["verdict"]
    rows = [
        [
            name,
            _f(r["sim_ref"]),
            _f(r["sim"]),
            _f(r["identified"]),
            _f(r["onset_f1"]),
            _f(r["speech_iou_words"]),
            _f(r.get("v_loss"), 4),
        ]
        for name, r in summary["scores"].items()
    ]
    c, t, nan = summary["clips"], summary["seconds"], float("nan")
    met = v["similarity_goal_met"] and v.get("onset_f1_kept", True) and v.get("speech_iou_words_kept", True)
    return "\n".join(
        [
            f"{c['test']} held-out clips of {s['voice']} (a voice {s['base']} never heard), dubbed from the same "
            f"prompts and {s['sampling_seeds']} seed(s) before and after a rank-{s['rank']} LoRA "
            f"({summary['adapter']['parameters']:,} parameters on {s['target_modules']}) trained {s['lora_steps']} "
            f"steps on {c['lora']} clips of it ({c['prior']} prior clips of the default cast):",
            "",
            markdown_table(
                [
                    "audio",
                    "sim to reference",
                    "sim to truth",
                    f"identified as {s['voice']}",
                    "onset F1",
                    "speech IoU",
                    "v-loss",
                ],
                rows,
                "lrrrrrr",
            ),
            "",
            f"Similarity to the reference {v['similarity_gain']:+.3f} (goal >= +{SIMILARITY_GOAL}); onset F1 "
            f"{v.get('onset_f1_change', nan):+.3f}, speech IoU {v.get('speech_iou_words_change', nan):+.3f} "
            f"(goal: down by at most {SYNC_TOLERANCE}): goal {'met' if met else 'not met'}.",
            f"Seconds: {t} (total {summary['total_seconds']:.0f} s on {summary['torch_threads']} torch threads).",
        ]
    )


if __name__ == "__main__":
    raise SystemExit(main())
