#!/usr/bin/env python
"""Speaker adaptation with `training/train_lora.py` on CineDub-Synth: does a LoRA move generated speech towards a
voice the base model never heard? (issue 13's proof)

    python -m benchmarks.training_studies.lora_speaker --quick    # CPU, a few minutes: tiny models, 20 clips
    python -m benchmarks.training_studies.lora_speaker --work runs/lora --clips 400 --base_steps 20000 \\
        --lora_steps 2000 --inference_steps 25 [--base PIPELINE]  # a real run (a GPU)

1. A single-speaker speech corpus (CineDub-Synth, `--clips` clips, five espeak-ng voices); `--held_out_voice`'s
   clips are kept out of the base model's data: `--lora_clips` of them train the LoRA, the rest are the test.
2. The base: the tiny random pipeline trained with `train_cinedub.py` (stage linguistic, v2s) on the other voices'
   clips for `--base_steps`, or `--base PIPELINE` (which must not have seen the held-out voice).
3. The LoRA: `train_lora.py` on the held-out voice's clips (rank `--rank`, the base's rows as the prior).
4. Before and after: each test clip dubbed (v2s, its transcript and reference voice, from its features), and the
   cosine similarity (`cinedub_diffusers.evaluation.speaker`, Resemblyzer) of the dub to the held-out voice and to
   `--other_voice` (each the mean embedding of that voice's reference recordings); the same for the real speech and
   its reconstruction by the pipeline's VAE (what the VAE lets a dub reach); the v-objective loss of the test clips
   (fixed draws, no condition dropout); the adapter's size and the training time.

Writes `WORK/results.json` and prints the tables. With tiny random models (a random VAE) the similarities measure
the encoder on noise-like audio, not voice cloning: the loss is the figure that shows what the adapter learned.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ..utils import markdown_table, script

QUICK = {
    "clips": 20,
    "lora_clips": 3,
    "base_steps": 100,
    "lora_steps": 60,
    "inference_steps": 10,
    "rank": 8,
    "held_out_voice": "en-us+m3",
    "other_voice": "en+f3",
}  # seed 0's 20 clips: 6 of en-us+m3, 3 of en+f3


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help=f"the CI-sized run: {QUICK}")
    parser.add_argument("--work", default=None, help="working folder (default: a temporary one)")
    parser.add_argument("--base", default=None, help="a trained pipeline folder instead of training the tiny base")
    parser.add_argument("--clips", type=int, default=200)
    parser.add_argument("--lora_clips", type=int, default=5, help="clips of the held-out voice the LoRA trains on")
    parser.add_argument("--held_out_voice", default="en+f3")
    parser.add_argument("--other_voice", default="en-us")
    parser.add_argument("--base_steps", type=int, default=2000)
    parser.add_argument("--lora_steps", type=int, default=500)
    parser.add_argument("--rank", type=int, default=16)
    parser.add_argument("--learning_rate", type=float, default=1e-3)
    parser.add_argument("--inference_steps", type=int, default=25)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.quick:
        for key, value in QUICK.items():
            setattr(args, key, value)
    return args


def split_corpus(args: argparse.Namespace, manifest: Path) -> dict[str, list[dict]]:
    """The base rows (every voice but the held-out one), the LoRA rows and the test rows of the held-out voice, and
    test rows of the other voice (which the base trains on)."""
    rows = [json.loads(line) for line in manifest.read_text().splitlines() if line.strip()]
    voice = {row["id"]: row["speakers"][0]["voice"] for row in rows}
    held = [r for r in rows if voice[r["id"]] == args.held_out_voice]
    other = [r for r in rows if voice[r["id"]] == args.other_voice]
    if len(held) < args.lora_clips + 1 or len(other) < 2:
        counts = {v: list(voice.values()).count(v) for v in sorted(set(voice.values()))}
        raise SystemExit(f"too few clips per voice for --lora_clips {args.lora_clips}: {counts}; raise --clips")
    return {
        "base": [r for r in rows if voice[r["id"]] != args.held_out_voice],
        "lora": held[: args.lora_clips],
        "test_held": held[args.lora_clips :][:4],
        "test_other": other[:2],
    }


def voice_anchor(encoder, rows: list[dict], base: Path) -> np.ndarray:
    """The mean speaker embedding of the rows' reference recordings (one voice)."""
    from cinedub_diffusers.evaluation.audio import load_audio

    embeddings = [encoder.embed(load_audio(base / row["ref_wav"])) for row in rows]
    return np.mean(embeddings, axis=0)


def v_loss(transformer, rows: list[dict], window_seconds: float, draws: int = 8) -> float:
    """The v-objective loss of `rows` (v2s, no condition dropout), averaged over `draws` fixed draws of time/noise."""
    from cinedub_diffusers.training_utils import CONDITION_GROUPS, CineDubTrainingObjective, ObjectiveConfig

    config = ObjectiveConfig(task_probs={"v2s": 1.0}, dropout_probs=dict.fromkeys(CONDITION_GROUPS, 0.0), seed=1234)
    objective = CineDubTrainingObjective(transformer, config, window_seconds).eval()
    with torch.no_grad():
        return float(np.mean([float(objective(rows, epoch)[0]) for epoch in range(draws)]))


def evaluate(args: argparse.Namespace, work: Path, split: dict, base_pipe: Path, lora: Path, corpus: Path) -> dict:
    from cinedub_diffusers import CineDubPipeline
    from cinedub_diffusers.evaluation.audio import load_audio
    from cinedub_diffusers.evaluation.speaker import Resemblyzer, similarity
    from cinedub_diffusers.training_utils import FeatureDataset, dub_feature_row

    encoder = Resemblyzer()
    held_voice = voice_anchor(encoder, split["lora"], corpus)  # the voice the LoRA learns, from its own clips
    other_voice = voice_anchor(encoder, split["test_other"], corpus)

    def sims(audio) -> tuple[float, float]:
        embedding = encoder.embed(np.asarray(audio, np.float32))
        return similarity(embedding, held_voice), similarity(embedding, other_voice)

    pipe = CineDubPipeline.from_pretrained(base_pipe)
    pipe.set_progress_bar_config(disable=True)
    test = FeatureDataset(work / "features_test")
    test_rows = [test[i] for i in range(len(test))]
    groups = {
        name: [r for r in test_rows if r["meta"]["id"] in {row["id"] for row in split[name]}]
        for name in ("test_held", "test_other")
    }
    by_id = {r["id"]: r for r in split["test_held"] + split["test_other"]}
    table: dict[str, dict[str, list[tuple[float, float]]]] = {}

    def add(name: str, group: str, audio) -> None:
        table.setdefault(name, {}).setdefault(group, []).append(sims(audio))

    for group, rows in groups.items():
        for row in rows:
            add("real speech", group, load_audio(corpus / by_id[row["meta"]["id"]]["speech_wav"]))
            with torch.no_grad():
                add("VAE reconstruction", group, pipe.decode_latents(row["speech_mean"][None])[0, 0].numpy())
    losses = {}
    for name in ("base", "base + LoRA"):
        if name != "base":
            pipe.load_lora_weights(lora)
        for group, rows in groups.items():
            losses.setdefault(name, {})[group] = v_loss(pipe.transformer, rows, pipe.window_seconds)
            for row in rows:
                _, audio = dub_feature_row(
                    pipe, row, task_probs={"v2s": 1.0}, num_inference_steps=args.inference_steps, seed=args.seed
                )
                add(name, group, audio)
    return {
        "similarity": {
            name: {
                g: {
                    "to_held_out": float(np.mean([s[0] for s in v])),
                    "to_other": float(np.mean([s[1] for s in v])),
                    "clips": len(v),
                }
                for g, v in groups_.items()
            }
            for name, groups_ in table.items()
        },
        "v_loss": losses,
    }


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from cinedub_diffusers.synthetic import SynthOptions, generate_corpus
    from cinedub_diffusers.testing import tiny_pipeline

    work = Path(args.work or tempfile.mkdtemp(prefix="lora_speaker_"))
    work.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()

    # 1. Corpus and features
    options = SynthOptions(duration=(2.0, 3.0), size=(64, 64), speakers=(1, 1), tasks=("v2s",), test_fraction=0.0)
    manifest = generate_corpus(
        work / "synth", clips=args.clips, seed=args.seed, options=options, workers=2, overwrite=True
    )
    split = split_corpus(args, manifest)
    tiny = work / "tiny"
    tiny_pipeline().save_pretrained(tiny)
    encoder_pipe = Path(args.base) if args.base else tiny
    for name, rows in (
        ("base", split["base"]),
        ("lora", split["lora"]),
        ("test", split["test_held"] + split["test_other"]),
    ):
        part = manifest.parent / f"{name}.jsonl"
        part.write_text("".join(json.dumps(r) + "\n" for r in rows))
        script(
            "precompute_features",
            "--manifest",
            str(part),
            "--pretrained_model_name_or_path",
            str(encoder_pipe),
            "--output_dir",
            str(work / f"features_{name}"),
        )

    # 2. The base, without the held-out voice; 3. the LoRA on it
    common = [
        "--task_probs",
        "v2s=1",
        "--learning_rate",
        str(args.learning_rate),
        "--num_validation_rows",
        "0",
        "--seed",
        str(args.seed),
    ]
    base_seconds = None
    base = Path(args.base) if args.base else work / "base"
    if not args.base:
        base_seconds = script(
            "train_cinedub",
            "--pretrained_model_name_or_path",
            str(tiny),
            "--train_data_dir",
            str(work / "features_base"),
            "--output_dir",
            str(base),
            "--stage",
            "linguistic",
            "--max_train_steps",
            str(args.base_steps),
            "--train_batch_size",
            "4",
            "--checkpointing_steps",
            str(args.base_steps),
            *common,
        )
    lora = work / "lora"
    lora_seconds = script(
        "train_lora",
        "--pretrained_model_name_or_path",
        str(base),
        "--train_data_dir",
        str(work / "features_lora"),
        "--prior_data_dir",
        str(work / "features_base"),
        "--output_dir",
        str(lora),
        "--rank",
        str(args.rank),
        "--max_train_steps",
        str(args.lora_steps),
        "--train_batch_size",
        "2",
        "--checkpointing_steps",
        str(args.lora_steps),
        *common,
    )

    # 4. Before and after
    results = evaluate(args, work, split, base, lora, manifest.parent)
    adapter = sorted(lora.glob("*.safetensors"))
    from safetensors import safe_open

    with safe_open(str(lora / "pytorch_lora_weights.safetensors"), framework="pt") as f:
        parameters = sum(math.prod(f.get_slice(k).get_shape()) for k in f.keys())
    results.update(
        settings={k: v for k, v in vars(args).items() if k not in ("work",)},
        clips={k: len(v) for k, v in split.items()},
        adapter={"files": {p.name: p.stat().st_size for p in adapter}, "parameters": parameters},
        training_seconds={"base": base_seconds, "lora": lora_seconds, "lora_steps": args.lora_steps},
        total_seconds=time.perf_counter() - started,
        torch_threads=torch.get_num_threads(),
    )
    (work / "results.json").write_text(json.dumps(results, indent=2))
    print(report(results))
    print(f"\n(results in {work / 'results.json'})")
    return 0


def report(results: dict) -> str:
    held, other = results["settings"]["held_out_voice"], results["settings"]["other_voice"]
    similarity = []
    for name, groups in results["similarity"].items():
        for group, s in groups.items():
            voice = held if group == "test_held" else other
            margin = s["to_held_out"] - s["to_other"]
            similarity.append(
                [name, f"{voice} ({s['clips']})", f"{s['to_held_out']:.3f}", f"{s['to_other']:.3f}", f"{margin:+.3f}"]
            )
    losses = [[name, f"{g['test_held']:.4f}", f"{g['test_other']:.4f}"] for name, g in results["v_loss"].items()]
    lines = [
        f"Speaker similarity (Resemblyzer cosine) to the held-out voice {held} and to {other}:",
        "",
        markdown_table(["audio", "clips of", f"sim to {held}", f"sim to {other}", "margin"], similarity, "llrrr"),
        "",
        "v-objective loss of the test clips (8 fixed draws):",
        "",
        markdown_table(["model", held, other], losses, "lrr"),
    ]
    size = sum(results["adapter"]["files"].values())
    t = results["training_seconds"]
    lines += [
        "",
        f"adapter: {results['adapter']['parameters']:,} parameters, {size / 1024:.1f} KiB "
        f"({', '.join(results['adapter']['files'])}); LoRA training {t['lora']:.0f} s for {t['lora_steps']} "
        f"steps (process wall time), base {t['base'] or 0:.0f} s; total {results['total_seconds']:.0f} s",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
