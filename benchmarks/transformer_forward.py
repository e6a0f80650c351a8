#!/usr/bin/env python
"""Speed and memory of one CineDubTransformer1DModel forward at 10 s of audio (250 latent frames), CFG batch of 2.

    python benchmarks/transformer_forward.py                      # CPU, float32, released + medium size
    python benchmarks/transformer_forward.py --device cuda --dtype bfloat16 --sizes released

Each row runs in its own process so that the peak memory is that row's alone. Baselines in the same run:
- `two passes`: cond and null as two batch-1 forwards (what batching the CFG pair saves);
- `math attention`: diffusers' `_native_math` backend, the explicit softmax(QK^T)V path the released code takes on
  CPU, against the default `native` (torch SDPA);
- `fused qkv`: after `fuse_qkv_projections()` (one Q/K/V matmul per self-attention, one K/V per cross-attention);
- cache variants (`first block cache`, `mag cache`, `pyramid attention`, `taylorseer`, `sea cache`): the time per
  forward over an 8-step guided loop (t 0.9 -> 0.2) with that `enable_cache` config, and the share of blocks whose
  feed-forward ran, against `uncached loop` (the same loop without a cache). Random weights change little from step
  to step, so they skip more than a trained model would; the settings are those of
  `tests/test_transformer_conformance.py`.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import subprocess
import sys
import time

SIZES = {
    "released": dict(embed_dim=1536, num_layers=24, num_attention_heads=24),
    "medium": dict(embed_dim=768, num_layers=12, num_attention_heads=12),
}
CACHE_VARIANTS = ("uncached loop", "first block cache", "mag cache", "pyramid attention", "taylorseer", "sea cache")
FORWARD_VARIANTS = ("cfg batch 2", "two passes", "math attention", "fused qkv")
VARIANTS = (*FORWARD_VARIANTS, *CACHE_VARIANTS)
BASELINES = ("cfg batch 2", "uncached loop")
CACHE_STEPS = 8


def cache_config(variant: str, state: dict):
    """The `enable_cache` config of a cache variant; `state["t"]` is the current model time."""
    import torch
    from diffusers.hooks import (
        FirstBlockCacheConfig,
        MagCacheConfig,
        PyramidAttentionBroadcastConfig,
        SeaCacheConfig,
        TaylorSeerCacheConfig,
    )

    if variant == "first block cache":
        return FirstBlockCacheConfig(threshold=0.2)
    if variant == "mag cache":  # neutral ratios: calibrate real ones with MagCacheConfig(calibrate=True)
        ratios = [1.0] * CACHE_STEPS
        return MagCacheConfig(
            mag_ratios=ratios, num_inference_steps=CACHE_STEPS, retention_ratio=0.25, max_skip_steps=2
        )
    if variant == "pyramid attention":
        return PyramidAttentionBroadcastConfig(
            spatial_attention_block_skip_range=2,
            cross_attention_block_skip_range=2,
            spatial_attention_timestep_skip_range=(100, 800),
            cross_attention_timestep_skip_range=(100, 800),
            current_timestep_callback=lambda: state["t"] * 1000,
        )
    if variant == "taylorseer":
        return TaylorSeerCacheConfig(cache_interval=2, disable_cache_before_step=2, taylor_factors_dtype=torch.float32)
    return SeaCacheConfig(threshold=0.3)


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
    state = {"t": 0.5}
    if variant in CACHE_VARIANTS[1:]:
        model.enable_cache(cache_config(variant, state))
    blocks_run = [0]
    for block in model.transformer_blocks:
        block.ff.register_forward_pre_hook(lambda *_: blocks_run.__setitem__(0, blocks_run[0] + 1))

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

        def guided_loop():
            """CACHE_STEPS guided calls as a sampler makes them, in one cache context; then the cache is reset."""
            latents = x
            for i, model_time in enumerate(torch.linspace(0.9, 0.2, CACHE_STEPS).tolist()):
                state["t"] = model_time
                sigma = math.tan(model_time * math.pi / 2)
                context = dict(step_index=i, num_inference_steps=CACHE_STEPS, timestep=model_time)
                with model.cache_context("cfg", sigma=sigma / (1 + sigma), **context):
                    time_batch = torch.full((2,), model_time, device=device)
                    v_cond, v_null = model(torch.cat([latents, latents]), time_batch, batched).sample.chunk(2)
                latents = latents - 0.1 * (v_null + 3.0 * (v_cond - v_null))
            model._reset_stateful_cache()

        def step():
            if variant == "two passes":
                model(x, t, conditions)
                model(x, t, conditions.null())
            elif variant in CACHE_VARIANTS:
                guided_loop()
            else:
                model(torch.cat([x, x]), torch.cat([t, t]), batched)
            if device == "cuda":
                torch.cuda.synchronize()

        if device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        step()  # warm-up
        forwards_per_step = CACHE_STEPS if variant in CACHE_VARIANTS else 1
        times, blocks_run[0] = [], 0
        for _ in range(repeats):
            start = time.perf_counter()
            step()
            times.append((time.perf_counter() - start) / forwards_per_step)
        calls_per_step = 2 if variant == "two passes" else 1
        blocks_share = blocks_run[0] / (repeats * forwards_per_step * calls_per_step * len(model.transformer_blocks))
    if device == "cuda":
        peak_gib = torch.cuda.max_memory_allocated() / 2**30
    else:
        peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux
    return {
        "size": size,
        "variant": variant,
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "median_s": statistics.median(times),
        "blocks_run": blocks_share,
        "peak_gib": peak_gib,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="+", default=["released", "medium"], choices=sorted(SIZES))
    parser.add_argument("--variants", nargs="+", default=list(FORWARD_VARIANTS), choices=VARIANTS)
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
    print(f"| size | params (M) | variant | median s per forward | vs baseline | blocks run | {memory} |")
    print("|---|---|---|---|---|---|---|")
    # baseline: `cfg batch 2` for one forward, `uncached loop` for the cache variants
    base = {(r["size"], r["variant"] in CACHE_VARIANTS): r["median_s"] for r in rows if r["variant"] in BASELINES}
    for r in rows:
        key = (r["size"], r["variant"] in CACHE_VARIANTS)
        ratio = f"{r['median_s'] / base[key]:.2f}x" if key in base else "-"
        cells = [r["size"], f"{r['params_m']:.0f}", r["variant"], f"{r['median_s']:.3f}", ratio]
        cells += [f"{r['blocks_run']:.0%}", f"{r['peak_gib']:.2f}"]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
