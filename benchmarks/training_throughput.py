#!/usr/bin/env python
"""Training throughput and peak memory of CineDubTrainingObjective + AdamW, by model size and option.

    python -m benchmarks.training_throughput                                  # CPU: tiny and medium, float32
    python -m benchmarks.training_throughput --device cuda --sizes released --options bf16 bf16+checkpointing

Each row runs in its own process, so its peak memory (RSS on the CPU; `torch.cuda.max_memory_allocated` on a GPU)
is that row's alone. A step is one optimisation step of `--batch` rows of the released 10 s window (250 latent
frames, full conditions: 80 CLIP frames, 196 transcript and 128 sound-prompt tokens, 240 Synchformer tokens, a 3 s
reference voice), forward + backward + AdamW, the real objective (`training_utils.CineDubTrainingObjective`) on
random features. Time is the median over `--steps` steps after 2 warm-up steps. Options: `bf16` (autocast, fp32
master weights, as `--mixed_precision bf16`), `checkpointing` (`--gradient_checkpointing`).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys

from .utils import machine, markdown_table, peak_rss_gib, timed

SIZES = {
    "tiny": dict(
        in_channels=4,
        embed_dim=64,
        num_layers=2,
        num_attention_heads=1,
        cond_dim=32,
        audio_prompt_embed_dim=16,
        transcript_embed_dim=16,
        clip_embed_dim=32,
        sync_embed_dim=24,
    ),
    "medium": dict(embed_dim=768, num_layers=12, num_attention_heads=12),
    "released": dict(),
}


def run_row(size: str, option: str, batch: int, steps: int, device: str) -> dict:
    import torch

    from cinedub_diffusers import CineDubTransformer1DModel
    from cinedub_diffusers.training_utils import CineDubTrainingObjective, ObjectiveConfig

    torch.manual_seed(0)
    transformer = CineDubTransformer1DModel(**SIZES[size]).to(device).train()
    if "checkpointing" in option:
        transformer.enable_gradient_checkpointing()
    cfg = transformer.config
    objective = CineDubTrainingObjective(transformer, ObjectiveConfig(stage="linguistic", seed=0), 10.0)
    optimizer = torch.optim.AdamW(transformer.parameters(), lr=1e-5)
    rows = []
    for i in range(batch):
        row = {
            "meta": {
                "row": i,
                "dur": 10.0,
                "has_transcript": True,
                "has_prompt": True,
                "latents": ["wav", "sfx", "speech"],
            },
            "clip_embeds": torch.randn(80, cfg.clip_embed_dim),
            "sync_embeds": torch.randn(240, cfg.sync_embed_dim),
            "transcript_embeds": torch.randn(196, cfg.transcript_embed_dim),
            "audio_prompt_embeds": torch.randn(128, cfg.audio_prompt_embed_dim),
            "reference_mean": torch.randn(cfg.in_channels, 75),
            "reference_std": torch.rand(cfg.in_channels, 75),
        }
        for name in ("wav", "sfx", "speech"):
            row[f"{name}_mean"], row[f"{name}_std"] = (
                torch.randn(cfg.in_channels, 250),
                torch.rand(cfg.in_channels, 250),
            )
        rows.append(row)
    autocast = torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16, enabled="bf16" in option)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    def step(epoch: int) -> None:
        with autocast:
            loss, _, _ = objective(rows, epoch=epoch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    times = [timed(step, epoch)[0] for epoch in range(steps + 2)]
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.startswith("cuda") else peak_rss_gib()
    step_time = statistics.median(times[2:])
    return {
        "size": size,
        "option": option,
        "parameters_M": sum(p.numel() for p in transformer.parameters()) / 1e6,
        "batch": batch,
        "step_s": step_time,
        "steps_per_s": 1 / step_time,
        "rows_per_s": batch / step_time,
        "peak_GiB": peak,
        "memory": "max_memory_allocated" if device.startswith("cuda") else "peak RSS",
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", default=["tiny", "medium"], choices=sorted(SIZES))
    parser.add_argument(
        "--options", nargs="+", default=["fp32", "checkpointing"], help="fp32, bf16, checkpointing, bf16+checkpointing"
    )
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", help="also write the rows here")
    parser.add_argument("--row", nargs=2, help=argparse.SUPPRESS)  # internal: run one row in this process
    args = parser.parse_args()
    if args.row:
        print(json.dumps(run_row(args.row[0], args.row[1], args.batch, args.steps, args.device)))
        return
    results = []
    for size in args.sizes:
        for option in args.options:
            command = [sys.executable, "-m", "benchmarks.training_throughput", "--row", size, option]
            command += ["--batch", str(args.batch), "--steps", str(args.steps), "--device", args.device]
            out = subprocess.run(command, capture_output=True, text=True)
            if out.returncode:
                print(f"{size} {option}: failed\n{out.stderr[-2000:]}", file=sys.stderr)
                continue
            results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(machine())
    columns = ["size", "params (M)", "option", "batch", "s / step", "rows / s", f"peak GiB ({results[0]['memory']})"]
    cells = [
        [
            r["size"],
            f"{r['parameters_M']:.1f}",
            r["option"],
            r["batch"],
            f"{r['step_s']:.3f}",
            f"{r['rows_per_s']:.2f}",
            f"{r['peak_GiB']:.2f}",
        ]
        for r in results
    ]
    print(markdown_table(columns, cells))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
