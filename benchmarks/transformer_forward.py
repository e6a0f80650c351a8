#!/usr/bin/env python
"""Speed and memory of one CineDubTransformer1DModel forward at 10 s of audio (250 latent frames), CFG batch of 2.

    python benchmarks/transformer_forward.py                      # CPU, float32, released + medium size
    python benchmarks/transformer_forward.py --device cuda --dtype bfloat16 --sizes released

Each row runs in its own process so that the peak memory is that row's alone. Baselines in the same run:
- `two passes`: cond and null as two batch-1 forwards (what batching the CFG pair saves);
- `math attention`: diffusers' `_native_math` backend, the explicit softmax(QK^T)V path the released code takes on
  CPU, against the default `native` (torch SDPA);
- `fused qkv`: after `fuse_qkv_projections()` (one Q/K/V matmul per self-attention, one K/V per cross-attention).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

SIZES = {
    "released": dict(embed_dim=1536, num_layers=24, num_attention_heads=24),
    "medium": dict(embed_dim=768, num_layers=12, num_attention_heads=12),
}
VARIANTS = ("cfg batch 2", "two passes", "math attention", "fused qkv")


def run_one(size: str, variant: str, device: str, dtype: str, repeats: int, reference: bool) -> dict:
    import torch

    from cinedub_diffusers import CineDubConditions, CineDubTransformer1DModel

    torch_dtype = getattr(torch, dtype)
    with torch.device("meta"):
        model = CineDubTransformer1DModel(**SIZES[size])
    model = model.to_empty(device=device).to(torch_dtype).eval()
    generator = torch.Generator(device="cpu").manual_seed(0)
    with torch.no_grad():
        for parameter in model.parameters():  # random, non-trivial weights (values do not change the timing)
            parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.02)
    if variant == "math attention":
        model.set_attention_backend("_native_math")
    if variant == "fused qkv":
        model.fuse_qkv_projections()

    cfg = model.config
    with torch.no_grad():
        conditions = model.embed_conditions(
            audio_prompt_embeds=torch.randn(1, cfg.audio_prompt_max_length, cfg.audio_prompt_embed_dim),
            transcript_embeds=torch.randn(1, cfg.transcript_max_length, cfg.transcript_embed_dim),
            clip_embeds=torch.randn(1, 80, cfg.clip_embed_dim),
            sync_embeds=torch.randn(1, 240, cfg.sync_embed_dim),
            seconds_total=10.0,
            reference_latents=torch.randn(1, cfg.in_channels, 75) if reference else None,
        ).to(device)
        x = torch.randn(1, cfg.in_channels, cfg.sample_frames, device=device, dtype=torch_dtype)
        t = torch.full((1,), 0.5, device=device)
        batched = CineDubConditions.cat([conditions, conditions.null()])

        def step():
            if variant == "two passes":
                model(x, t, conditions)
                model(x, t, conditions.null())
            else:
                model(torch.cat([x, x]), torch.cat([t, t]), batched)
            if device == "cuda":
                torch.cuda.synchronize()

        if device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        step()  # warm-up
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            step()
            times.append(time.perf_counter() - start)
    if device == "cuda":
        peak_gib = torch.cuda.max_memory_allocated() / 2**30
    else:
        peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux
    return {
        "size": size,
        "variant": variant,
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "median_s": statistics.median(times),
        "peak_gib": peak_gib,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="+", default=["released", "medium"], choices=sorted(SIZES))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per row (median reported)")
    parser.add_argument("--reference", action="store_true", help="include 75 reference-voice tokens")
    parser.add_argument("--_row", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args._row:
        print(json.dumps(run_one(*args._row, args.device, args.dtype, args.repeats, args.reference)))
        return

    rows = []
    for size in args.sizes:
        for variant in args.variants:
            cmd = [
                sys.executable,
                __file__,
                "--_row",
                size,
                variant,
                "--device",
                args.device,
                "--dtype",
                args.dtype,
                "--repeats",
                str(args.repeats),
            ] + (["--reference"] if args.reference else [])
            result = subprocess.run(cmd, capture_output=True, text=True, check=True)
            rows.append(json.loads(result.stdout.strip().splitlines()[-1]))
            print(f"  measured {size} / {variant}", file=sys.stderr, flush=True)

    tokens = 250 + 1 + (75 if args.reference else 0)
    memory = "peak GPU GiB" if args.device == "cuda" else "peak RSS GiB"
    print(
        f"\nCineDubTransformer1DModel forward, 10 s (250 latent frames, {tokens} tokens), {args.device}, {args.dtype}, "
        f"median of {args.repeats}"
    )
    print(f"| size | params (M) | variant | median s | vs cfg batch 2 | {memory} |")
    print("|---|---|---|---|---|---|")
    base = {r["size"]: r["median_s"] for r in rows if r["variant"] == "cfg batch 2"}
    for r in rows:
        ratio = f"{r['median_s'] / base[r['size']]:.2f}x" if r["size"] in base else "-"
        cells = [r["size"], f"{r['params_m']:.0f}", r["variant"], f"{r['median_s']:.3f}", ratio, f"{r['peak_gib']:.2f}"]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
