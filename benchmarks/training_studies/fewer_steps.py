#!/usr/bin/env python
"""Fewer steps: the deterministic DPM-Solver++(2M) at 25 / 50 / 100 steps against the released 200-step SDE sampler,
on a trained model (synth-tiny) and held-out CineDub-Synth clips: latent distance and the clips' figures.

    python -m benchmarks.training_studies.fewer_steps --work WORK  # WORK: a learning_synth work folder
    python -m benchmarks.training_studies.fewer_steps --work WORK --model PIPE --steps 10 25 50 100 --seeds 0 1

For each held-out clip (WORK/features_test, truth WORK/synth/test.jsonl) and seed, from the same initial noise: the
latents of the released sampler (`CosineDPMSolverMultistepScheduler`, SDE, 200 steps) and of EDM DPM-Solver++(2M)
(`released_ode_scheduler_config()`, the released sampler's ODE) at each step count. The table gives the relative L2
distance ||x - x_released|| / ||x_released|| (mean over clips and seeds), beside the distance between two draws of
the released sampler itself (the next seed's noise: how far apart two samples of the model are, the scale any
sampler's distance should be read against), and the first seed's clips decoded and scored by `cinedub evaluate`
(effect-onset F1, speech IoU against the true words, WER with the corpus grammar), with the sampling seconds per clip.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from ..utils import markdown_table, timed
from .learning_synth import evaluate, figures


def sample(pipe, rows: list[dict], steps: int, seed: int) -> tuple[list[torch.Tensor], float]:
    """Each row's latents with `pipe`'s scheduler at `steps` steps; and the mean seconds per row."""
    from cinedub_diffusers.training_utils import dub_feature_row

    def latents() -> list[torch.Tensor]:
        return [
            dub_feature_row(pipe, row, num_inference_steps=steps, seed=seed, output_type="latent")[1] for row in rows
        ]

    seconds, out = timed(latents)
    return out, seconds / len(rows)


def decode(pipe, rows: list[dict], latents: list[torch.Tensor], out: Path) -> Path:
    from cinedub_diffusers.media import write_wav

    out.mkdir(parents=True, exist_ok=True)
    for row, latent in zip(rows, latents):
        samples = int(min(float(row["meta"]["dur"]), pipe.window_seconds) * pipe.sample_rate)
        with torch.no_grad():
            audio = pipe.decode_latents(latent[None], samples)[0, 0]
        write_wav(out / f"{row['meta']['id']}.wav", audio.numpy(), pipe.sample_rate)
    return out


def distance(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    return float(np.mean([float((x - y).norm() / y.norm()) for x, y in zip(a, b)]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", required=True, help="a benchmarks.training_studies.learning_synth work folder")
    parser.add_argument("--model", default="synth-tiny", help="pipeline folder or synth-tiny (default)")
    parser.add_argument("--steps", type=int, nargs="+", default=[25, 50, 100])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--clips", type=int, default=16, help="held-out clips to sample (default 16)")
    args = parser.parse_args(argv)

    from diffusers import CosineDPMSolverMultistepScheduler, EDMDPMSolverMultistepScheduler
    from diffusers.utils import logging as diffusers_logging

    from cinedub_diffusers import CineDubPipeline
    from cinedub_diffusers.pipelines.pipeline_cinedub import released_ode_scheduler_config, released_scheduler_config
    from cinedub_diffusers.training_utils import FeatureDataset
    from cinedub_diffusers.validation import resolve_model

    diffusers_logging.disable_progress_bar()
    work = Path(args.work)
    pipe = CineDubPipeline.from_pretrained(resolve_model(args.model))
    pipe.set_progress_bar_config(disable=True)
    test = FeatureDataset(work / "features_test")
    rows = [test[i] for i in range(min(args.clips, len(test)))]
    manifest = work / "synth" / "test.jsonl"
    released = CosineDPMSolverMultistepScheduler(**released_scheduler_config())
    ode = EDMDPMSolverMultistepScheduler(**released_ode_scheduler_config())
    out = work / "fewer_steps"

    reference, table = {}, []
    pipe.scheduler = released
    for seed in args.seeds:
        reference[seed], seconds = sample(pipe, rows, 200, seed)
    other = {seed: reference[args.seeds[(i + 1) % len(args.seeds)]] for i, seed in enumerate(args.seeds)}
    first = args.seeds[0]
    table.append(
        {
            "sampler": "released SDE (CosineDPMSolverMultistep)",
            "steps": 200,
            "seconds_per_clip": seconds,
            "distance": distance(other[first], reference[first]) if len(args.seeds) > 1 else None,
            "distance_is": "to the same sampler's sample from the next seed's noise",
            **figures(evaluate(decode(pipe, rows, reference[first], out / "sde_200"), manifest)),
        }
    )
    pipe.scheduler = ode
    for steps in args.steps:
        latents = {}
        for seed in args.seeds:
            latents[seed], seconds = sample(pipe, rows, steps, seed)
        scores = figures(evaluate(decode(pipe, rows, latents[first], out / f"ode_{steps}"), manifest))
        table.append(
            {
                "sampler": "DPM-Solver++(2M) (EDMDPMSolverMultistep, ODE)",
                "steps": steps,
                "seconds_per_clip": seconds,
                "distance": float(np.mean([distance(latents[s], reference[s]) for s in args.seeds])),
                **scores,
            }
        )
    (work / "fewer_steps.json").write_text(json.dumps(table, indent=2))
    print(
        f"{len(rows)} held-out clips x seeds {args.seeds}; model {args.model}; distance: relative L2 of the latents "
        "to the released 200-step SDE sample from the same noise"
    )
    cells = []
    for r in table:
        scores = [
            f"{r[k]:.3f}" if r.get(k) is not None else "" for k in ("distance", "onset_f1", "speech_iou_words", "wer")
        ]
        cells.append([r["sampler"], r["steps"], *scores, f"{r['seconds_per_clip']:.2f}"])
    columns = ["sampler", "steps", "rel. L2 distance", "onset F1", "speech IoU (words)", "WER", "s / clip"]
    print(markdown_table(columns, cells, "lrrrrrr"))
    print("(the SDE row's distance is between two of its own samples: the next seed's noise)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
