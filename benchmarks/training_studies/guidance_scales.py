#!/usr/bin/env python
"""What the classifier-free guidance scale does to a small model's dubs: their latents' energy, and the words said.

    python -m benchmarks.training_studies.guidance_scales --model DIR --features DIR --manifest test.jsonl
        --out OUT [--scales 1,2,7] [--steps 25] [--seed 0] [--metrics wer]

`--model` is a pipeline folder, `--features` a feature folder of the clips to dub (`learning_synth`'s
`WORK/features_test`, or `word_diagnostics`' oracle copy), `--manifest` their CineDub-Synth manifest. Each clip is
dubbed as `learning_synth` dubs it (its richest task, the stored conditions, the pipeline's sampler) at every scale;
`OUT/guidance_<g>/<id>.wav` is scored by `cinedub evaluate --metrics`. The energy is that of the speech-only (v2s)
dubs' latents over their true speech latents' (mean squares over the clip's frames): 1 is as loud as the truth.
Prints a table; writes OUT/guidance_scales.json, scale by scale (OUT must be empty, unless --overwrite).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from cinedub_diffusers._files import check_output_folder
from cinedub_diffusers.commands._shared import guidance_scale

from ..utils import markdown_table
from .learning_synth import evaluate, figures


def latent_energy_ratio(generated: list[torch.Tensor], truth: list[torch.Tensor]) -> float:
    """The mean square of the `generated` latents `[C, T_i]` over that of their `truth` `[C, >= T_i]`, frames pooled."""
    made = sum(float((g**2).sum()) for g in generated)
    true = sum(float((t[:, : g.shape[-1]] ** 2).sum()) for g, t in zip(generated, truth))
    return made / true


def dub_at_scale(pipe, rows: list[dict], out: Path, scale: float, steps: int, seed: int) -> float:
    """`out/<id>.wav` for each row, dubbed at guidance `scale`; returns the v2s dubs' `latent_energy_ratio`."""
    from cinedub_diffusers.media import write_wav
    from cinedub_diffusers.training_utils import dub_feature_row

    out.mkdir(parents=True, exist_ok=True)
    generated, truth = [], []
    for row in rows:
        seconds = min(float(row["meta"]["dur"]), pipe.window_seconds)
        task, latents = dub_feature_row(
            pipe, row, num_inference_steps=steps, seed=seed, guidance_scale=scale, output_type="latent"
        )
        frames = round(seconds * pipe.transformer.config.latent_frame_rate)
        if task == "v2s" and "speech_mean" in row:
            generated.append(latents[:, :frames].float())
            truth.append(row["speech_mean"])
        with torch.no_grad():
            audio = pipe.decode_latents(latents[None].float(), int(seconds * pipe.sample_rate))[0, 0]
        write_wav(out / f"{row['meta']['id']}.wav", np.asarray(audio), pipe.sample_rate)
    return latent_energy_ratio(generated, truth) if generated else float("nan")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="a pipeline folder")
    parser.add_argument("--features", required=True, help="a feature folder of the clips to dub")
    parser.add_argument("--manifest", required=True, help="their CineDub-Synth manifest (e.g. WORK/synth/test.jsonl)")
    parser.add_argument("--out", required=True, help="the output folder (must be empty, unless --overwrite)")
    parser.add_argument("--scales", default="1,2,7", help="comma-separated guidance scales (default 1,2,7)")
    parser.add_argument("--steps", type=int, default=25, help="sampling steps (default 25, as learning_synth)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--metrics", default="wer", help="`cinedub evaluate --metrics` (wer: pocketsphinx, minutes per scale)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier OUT")
    args = parser.parse_args(argv)
    try:  # each as `cinedub dub --guidance` takes it
        args.scales = [guidance_scale(s) for s in args.scales.split(",") if s.strip()]
    except argparse.ArgumentTypeError as error:
        parser.error(f"--scales: {error}")
    if not args.scales:
        parser.error("--scales: give at least one scale, e.g. 1,2,7")
    try:
        check_output_folder(Path(args.out), args.overwrite, "--out", "--overwrite")
    except ValueError as error:
        parser.error(str(error))
    return args


def main(argv: list[str] | None = None) -> int:
    from cinedub_diffusers import CineDubPipeline
    from cinedub_diffusers.training_utils import FeatureDataset

    args = parse_args(argv)
    out = Path(args.out)
    pipe = CineDubPipeline.from_pretrained(args.model)
    pipe.set_progress_bar_config(disable=True)
    features = FeatureDataset(args.features)
    rows = [features[i] for i in range(len(features))]
    results = {}
    for scale in args.scales:
        folder = out / f"guidance_{scale:g}"
        energy = dub_at_scale(pipe, rows, folder, scale, args.steps, args.seed)
        scored = figures(evaluate(folder, Path(args.manifest), args.metrics))
        scored = {k: v for k, v in scored.items() if v is not None}
        results[f"{scale:g}"] = {"latent_energy_ratio": round(energy, 3), **scored}
        print(f"guidance {scale:g}: {results[f'{scale:g}']}", flush=True)
        (out / "guidance_scales.json").write_text(json.dumps({**vars(args), "results": results}, indent=2) + "\n")
    names = sorted({k for r in results.values() for k in r})
    print(markdown_table(["guidance", *names], [[g, *(r.get(k) for k in names)] for g, r in results.items()]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
