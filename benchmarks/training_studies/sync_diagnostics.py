#!/usr/bin/env python
"""Why synth-tiny does not learn V2A sync: the DiT trained on its own video features and on oracle features.

    python -m benchmarks.training_studies.sync_diagnostics --work WORK [--steps 900]
        [--rows features oracle_nominal oracle_tubelet]

WORK is a finished `benchmarks.training_studies.learning_synth` work folder (its corpus, its random pipeline with
the trained VAE, its stored features). Each row trains `training/train_cinedub.py --stage ambient` from that random
pipeline with the benchmark's settings on one version of the training features, and scores the test clips with
effects (v2a, v2sa) with `cinedub evaluate` (onset F1, +-40 ms), own video against the videos shuffled between clips:
- `features`: the stored features (the random, frozen Synchformer's);
- `oracle_nominal`: those plus a bump (`--bump` on the first 8 dims, a Gaussian one token wide) at each true effect
  onset, at the token's nominal time j / 24 s (how the DiT reads the Synchformer's 24/s sequence);
- `oracle_tubelet`: the bump at each token's own frames, (8 s + 2 k + 1) / 25 s for token k of segment s (16-frame
  segments advancing by 8: the released layout, which a real visual tower follows).
Also a probe: an MLP on the stored features (5 tokens of context and their differences) trained on the training
split's onset labels, scored on the test split (ROC AUC). Prints a table; writes WORK/sync_diagnostics.json and
WORK/sync_diagnostics/ (refused if it is there, unless --overwrite).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from cinedub_diffusers._files import check_output_folder

from ..utils import markdown_table
from .learning_synth import dub_test, evaluate, train_stage

ROWS = ("features", "oracle_nominal", "oracle_tubelet")


def token_times(tokens: int, layout: str) -> np.ndarray:
    """Seconds each Synchformer token stands for: `nominal` (j / 24) or its own frames (`tubelet`)."""
    j = np.arange(tokens)
    return j / 24.0 if layout == "nominal" else (8 * (j // 8) + 2 * (j % 8) + 1) / 25.0


def onset_labels(onsets: list[float], times: np.ndarray, width: float = 1 / 24) -> np.ndarray:
    """A unit Gaussian bump per onset, `width` seconds wide, at the tokens' `times`."""
    return sum((np.exp(-0.5 * ((times - t) / width) ** 2) for t in onsets), np.zeros(len(times)))


def with_sync_tokens(source: Path, out: Path, change: Callable[[str, torch.Tensor], torch.Tensor]) -> Path:
    """A copy of the feature folder `source` in `out` whose Synchformer tokens are `change(clip id, tokens)`."""
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy2(source / "index.jsonl", out / "index.jsonl")
    for shard in sorted(source.glob("shard-*.safetensors")):
        tensors = load_file(shard)
        for key in [k for k in tensors if k.endswith("/sync_embeds")]:
            tensors[key] = change(key.split("/")[0], tensors[key].clone())
        save_file(tensors, out / shard.name)
    return out


def oracle_features(work: Path, split: str, layout: str, bump: float, out: Path) -> Path:
    """A copy of WORK/features_<split> whose sync tokens carry `bump` x the true onsets on their first 8 dims."""
    truth = {r["id"]: r for r in map(json.loads, (work / "synth" / f"{split}.jsonl").read_text().splitlines())}

    def mark(clip: str, tokens: torch.Tensor) -> torch.Tensor:
        labels = onset_labels([e["onset"] for e in truth[clip]["effects"]], token_times(len(tokens), layout))
        tokens[:, :8] += bump * torch.tensor(labels, dtype=tokens.dtype)[:, None]
        return tokens

    return with_sync_tokens(work / f"features_{split}", out, mark)


def train_ambient(work: Path, features: Path, out: Path, steps: int, seed: int) -> Path:
    """`train_cinedub.py --stage ambient` from WORK's random pipeline, with the benchmark's settings."""
    settings = argparse.Namespace(batch=6, alignment_loss_weight=0.0, transcript_tokens="words", resume=False)
    settings.seed = seed
    train_stage(settings, work, work / "random", out, "ambient", steps, features=features)
    return out


def score(work: Path, model: Path, features: Path, out: Path, steps: int, seed: int) -> dict:
    from cinedub_diffusers import CineDubPipeline
    from cinedub_diffusers.training_utils import FeatureDataset, supported_tasks

    dataset = FeatureDataset(features)
    rows = [
        r for r in map(dataset.__getitem__, range(len(dataset))) if {"v2a", "v2sa"} & set(supported_tasks(r["meta"]))
    ]
    pipe = CineDubPipeline.from_pretrained(model)
    pipe.set_progress_bar_config(disable=True)
    manifest = work / "synth" / "test.jsonl"
    result = {"clips": len(rows)}
    for name, shuffle in (("onset_f1", False), ("onset_f1_shuffled", True)):
        report = evaluate(dub_test(pipe, rows, out / name, steps, seed, shuffle=shuffle), manifest, "onset")
        result[name] = report["corpus"].get("onset_f1")
    return result


def probe(work: Path, epochs: int = 300, seed: int = 0) -> dict:
    """Test ROC AUC of an MLP that finds the onset tokens (nominal times, +-1 token) in the stored features."""
    from sklearn.metrics import roc_auc_score

    from cinedub_diffusers.training_utils import FeatureDataset

    def load(split: str) -> tuple[np.ndarray, np.ndarray]:
        dataset = FeatureDataset(work / f"features_{split}")
        truth = {r["id"]: r for r in map(json.loads, (work / "synth" / f"{split}.jsonl").read_text().splitlines())}
        inputs, labels = [], []
        for row in map(dataset.__getitem__, range(len(dataset))):
            tokens = row["sync_embeds"].float().numpy()
            change = np.diff(tokens, axis=0, prepend=tokens[:1])
            context = [np.roll(tokens, s, axis=0) for s in (-2, -1, 0, 1, 2)] + [
                np.roll(change, s, axis=0) for s in (-1, 0, 1)
            ]
            onsets = [e["onset"] for e in truth[row["meta"]["id"]]["effects"]]
            inputs.append(np.concatenate(context, axis=1))
            labels.append(onset_labels(onsets, token_times(len(tokens), "nominal")) > 0.5)
        return np.concatenate(inputs), np.concatenate(labels).astype(np.float32)

    (x_train, y_train), (x_test, y_test) = load("train"), load("test")
    mean, std = x_train.mean(0), x_train.std(0) + 1e-6
    x_train, x_test = (torch.tensor((x - mean) / std, dtype=torch.float32) for x in (x_train, x_test))
    torch.manual_seed(seed)
    mlp = torch.nn.Sequential(torch.nn.Linear(x_train.shape[1], 128), torch.nn.ReLU(), torch.nn.Linear(128, 1))
    optimizer = torch.optim.Adam(mlp.parameters(), 1e-3)
    target = torch.tensor(y_train)
    pos_weight = (1 - target.mean()) / target.mean()
    for _ in range(epochs):
        for batch in torch.randperm(len(target)).split(4096):
            loss = torch.nn.functional.binary_cross_entropy_with_logits(
                mlp(x_train[batch])[:, 0], target[batch], pos_weight=pos_weight
            )
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    with torch.no_grad():
        return {
            "train_auc": roc_auc_score(y_train, mlp(x_train)[:, 0].numpy()),
            "test_auc": roc_auc_score(y_test, mlp(x_test)[:, 0].numpy()),
        }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", required=True, help="a finished learning_synth.py work folder")
    parser.add_argument("--steps", type=int, default=900, help="stage-1 (ambient) training steps per row")
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    parser.add_argument("--bump", type=float, default=3.0, help="the oracle's onset mark (the features' std is ~1)")
    parser.add_argument("--inference_steps", type=int, default=25)
    parser.add_argument("--probe_epochs", type=int, default=300, help="0: no probe")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--overwrite", action="store_true", help="replace WORK/sync_diagnostics from an earlier run")
    args = parser.parse_args(argv)
    work = Path(args.work)
    missing = [p for p in ("random", "features_train", "features_test", "synth/test.jsonl") if not (work / p).exists()]
    if missing:
        parser.error(f"--work: {work} is not a finished learning_synth.py work folder (no {', '.join(missing)})")
    out = work / "sync_diagnostics"
    try:
        check_output_folder(out, args.overwrite, flag="--work", overwrite_flag="--overwrite")
    except ValueError as error:
        parser.error(str(error))
    results: dict = {"steps": args.steps, "bump": args.bump}
    for row in args.rows:
        features = {split: work / f"features_{split}" for split in ("train", "test")}
        if row != "features":
            layout = row.split("_")[1]
            features = {
                split: oracle_features(work, split, layout, args.bump, out / row / f"features_{split}")
                for split in ("train", "test")
            }
        model = train_ambient(work, features["train"], out / row / "model", args.steps, args.seed)
        results[row] = score(work, model, features["test"], out / row / "dubs", args.inference_steps, args.seed)
        print(f"{row}: {results[row]}", flush=True)
    if args.probe_epochs:
        results["probe"] = probe(work, args.probe_epochs, args.seed)
    (work / "sync_diagnostics.json").write_text(json.dumps(results, indent=2))
    print(f"\nStage-1 (ambient) DiT, {args.steps} steps; onset F1 of the test clips with effects\n")
    cells = [
        [row, results[row]["clips"], f"{results[row]['onset_f1']:.3f}", f"{results[row]['onset_f1_shuffled']:.3f}"]
        for row in args.rows
    ]
    print(markdown_table(["features", "clips", "onset F1", "shuffled video"], cells, "lrrr"))
    if "probe" in results:
        print(
            f"\nMLP probe of the stored features: ROC AUC train {results['probe']['train_auc']:.3f}, "
            f"test {results['probe']['test_auc']:.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
