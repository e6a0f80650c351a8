#!/usr/bin/env python
"""Speed and memory of one CineDubTransformer1DModel forward at 10 s of audio (250 latent frames), CFG batch of 2.

    python -m benchmarks.transformer_forward                      # CPU, float32, released + medium size
    python -m benchmarks.transformer_forward --device cuda --dtype bfloat16 --sizes released

Each row runs in its own process so that the peak memory is that row's alone. Every forward variant is timed
interleaved with the baseline `cfg batch 2` (float32, uncached, one batched [cond; null] pass) in the same process,
step for step, and its output is compared with the baseline's: `vs baseline` is the median over the interleaved
pairs of variant / baseline time, `max rel err` = max |v - v_fp32| / max |v_fp32| on the same inputs. Variants:
- `two passes`: cond and null as two batch-1 forwards (what batching the CFG pair saves);
- `math attention`: diffusers' `_native_math` backend, the explicit softmax(QK^T)V path the released code takes on
  CPU, against the default `native` (torch SDPA);
- `fused qkv`: after `fuse_qkv_projections()` (one Q/K/V matmul per self-attention, one K/V per cross-attention);
- `cached`: the conditions passed as `transformer.prepare_conditions(batch)`, as the pipeline's loop does (context
  projections, cross-attention K/V, adaLN once per call; the CFG null rows skip their cross-attention); preparing is
  timed apart ("cache fill");
- `bf16`: the model and inputs in bfloat16 (native on CPUs with AMX / AVX512-BF16 and on GPUs);
- `compiled`: `compile_repeated_blocks(fullgraph=True)` (inductor; the compile time is the warm-up, not timed);
- combinations (`fused qkv cached`, `bf16 cached`, `compiled cached`, `bf16 compiled cached`).
Cache variants (`first block cache`, `mag cache`, `pyramid attention`, `taylorseer`, `sea cache`): the time per
forward over an 8-step guided loop (t 0.9 -> 0.2) with that `enable_cache` config, and the share of blocks whose
feed-forward ran, against `uncached loop` (the same loop without a cache). Random weights change little from step
to step, so they skip more than a trained model would; the settings are those of
`tests/test_transformer_conformance.py`.

`--authors-src DIR` (a checkout of the authors' inference code, dalision/cinedub_infer, with upstream
stable-audio-tools' `models/blocks.py` beside its `models/dit.py`; not part of this repository) instead times one
guided step of their `DiffusionTransformer` (`cfg_scale=7`, their batched [cond; null] pass, float32, their CPU
attention) round-robin against ours on the same weights (their random state dict through our converter) and inputs:
uncached, cached, fused QKV + cached, compiled + cached; each with its max relative error against theirs.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import statistics
import subprocess
import sys
from pathlib import Path

from .utils import machine, markdown_table, peak_rss_gib, timed

SIZES = {
    "released": dict(embed_dim=1536, num_layers=24, num_attention_heads=24),
    "medium": dict(embed_dim=768, num_layers=12, num_attention_heads=12),
    "small": dict(embed_dim=512, num_layers=8, num_attention_heads=8),  # the size of the issue's authors' comparison
}
CACHE_VARIANTS = ("uncached loop", "first block cache", "mag cache", "pyramid attention", "taylorseer", "sea cache")
FORWARD_VARIANTS = (
    "cfg batch 2",
    "two passes",
    "math attention",
    "fused qkv",
    "cached",
    "fused qkv cached",
    "bf16",
    "bf16 cached",
    "compiled",
    "compiled cached",
    "bf16 compiled cached",
)
DEFAULT_VARIANTS = ("cfg batch 2", "two passes", "fused qkv", "cached", "fused qkv cached", "bf16", "bf16 cached")
VARIANTS = (*FORWARD_VARIANTS, *CACHE_VARIANTS)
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


def _random_model(size: str, device: str, torch_dtype):
    """A model of `size` with seeded random weights (values do not change the timing) in eval mode."""
    import torch

    from cinedub_diffusers import CineDubTransformer1DModel

    with torch.device("meta"):
        model = CineDubTransformer1DModel(**SIZES[size])
    model = model.to_empty(device=device).to(torch_dtype).eval()
    generator = torch.Generator(device="cpu").manual_seed(0)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.02)
    return model


def _conditions(model, device: str, reference: bool):
    """One V2SA row's conditions (every condition present) from random encoder outputs."""
    import torch

    cfg = model.config
    return model.embed_conditions(
        audio_prompt_embeds=torch.randn(1, cfg.audio_prompt_max_length, cfg.audio_prompt_embed_dim),
        transcript_embeds=torch.randn(1, cfg.transcript_max_length, cfg.transcript_embed_dim),
        clip_embeds=torch.randn(1, 80, cfg.clip_embed_dim),
        sync_embeds=torch.randn(1, 240, cfg.sync_embed_dim),
        seconds_total=10.0,
        reference_latents=torch.randn(1, cfg.in_channels, 75) if reference else None,
    ).to(device)


def _peak_gib(device: str) -> float:
    import torch

    if device == "cuda":
        return torch.cuda.max_memory_allocated() / 2**30
    return peak_rss_gib()


def run_forward_variant(size: str, variant: str, device: str, dtype: str, repeats: int, reference: bool) -> dict:
    """Time `variant` and the float32 uncached baseline interleaved; the variant's error against the baseline."""
    import torch

    from cinedub_diffusers import CineDubConditions
    from cinedub_diffusers.testing import relative_error

    torch.manual_seed(0)
    base = _random_model(size, device, torch.float32)
    variant_dtype = torch.bfloat16 if "bf16" in variant else getattr(torch, dtype)
    needs_copy = variant != "cfg batch 2" and (
        variant_dtype != torch.float32 or "compiled" in variant or "fused" in variant or "math" in variant
    )
    model = _random_model(size, device, variant_dtype) if needs_copy else base
    if variant == "math attention":
        model.set_attention_backend("_native_math")
    if "fused" in variant:
        model.fuse_qkv_projections()

    with torch.no_grad():
        conditions = _conditions(base, device, reference)
        x = torch.randn(1, base.config.in_channels, base.config.sample_frames, device=device)
        t = torch.full((1,), 0.5, device=device)
        batched = CineDubConditions.cat([conditions, conditions.null()])
        x2, t2 = torch.cat([x, x]), torch.cat([t, t])
        variant_batched = batched.to(dtype=variant_dtype)
        cache = model.prepare_conditions(variant_batched) if "cached" in variant else None

        def sync():
            if device == "cuda":
                torch.cuda.synchronize()

        def baseline_step():
            out = base(x2, t2, batched).sample
            sync()
            return out

        def variant_step():
            if variant == "two passes":
                out = torch.cat([model(x, t, conditions).sample, model(x, t, conditions.null()).sample])
            else:
                out = model(x2.to(variant_dtype), t2, cache if cache is not None else variant_batched).sample
            sync()
            return out

        expected = baseline_step()  # warm-up of the baseline
        if "compiled" in variant:
            model.compile_repeated_blocks(fullgraph=True)
        warmup_s, output = timed(variant_step)  # warm-up: compiles, fills the cache
        fill_s = None
        if cache is not None:

            def fill():
                model.prepare_conditions(variant_batched)
                sync()

            fill_s, _ = timed(fill)
        if device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        times, base_times = [], []
        for _ in range(repeats):
            for fn, sink in ((baseline_step, base_times), (variant_step, times)):
                sink.append(timed(fn)[0])
        error = relative_error(output, expected)
    return {
        "size": size,
        "variant": variant,
        "params_m": sum(p.numel() for p in base.parameters()) / 1e6,
        "median_s": statistics.median(times),
        "baseline_s": statistics.median(base_times),
        "ratio": statistics.median(v / b for v, b in zip(times, base_times)),  # per interleaved pair
        "max_rel_err": error,
        "warmup_s": warmup_s,
        "fill_s": fill_s,
        "blocks_run": 1.0,
        "peak_gib": _peak_gib(device),
    }


def run_cache_variant(size: str, variant: str, device: str, dtype: str, repeats: int, reference: bool) -> dict:
    """Time per forward of an 8-step guided loop under a diffusers cache (or none: `uncached loop`)."""
    import torch

    from cinedub_diffusers import CineDubConditions

    model = _random_model(size, device, getattr(torch, dtype))
    state = {"t": 0.5}
    if variant != "uncached loop":
        model.enable_cache(cache_config(variant, state))
    blocks_run = [0]
    for block in model.transformer_blocks:
        block.ff.register_forward_pre_hook(lambda *_: blocks_run.__setitem__(0, blocks_run[0] + 1))

    with torch.no_grad():
        conditions = _conditions(model, device, reference)
        x = torch.randn(1, model.config.in_channels, model.config.sample_frames, device=device, dtype=model.dtype)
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
            if device == "cuda":
                torch.cuda.synchronize()

        if device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        guided_loop()  # warm-up
        times, blocks_run[0] = [], 0
        for _ in range(repeats):
            times.append(timed(guided_loop)[0] / CACHE_STEPS)
        blocks_share = blocks_run[0] / (repeats * CACHE_STEPS * len(model.transformer_blocks))
    return {
        "size": size,
        "variant": variant,
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "median_s": statistics.median(times),
        "baseline_s": None,
        "ratio": None,
        "max_rel_err": None,
        "warmup_s": None,
        "fill_s": None,
        "blocks_run": blocks_share,
        "peak_gib": _peak_gib(device),
    }


AUTHORS_STEPS = ("authors", "ours uncached", "ours cached", "ours fused qkv cached", "ours compiled cached")


def _authors_and_ours(size: str):
    """The authors' DiffusionTransformer at `size` with seeded random weights, and ours converted from them (the
    authors' checkout is on this process's PYTHONPATH)."""
    import torch

    from cinedub_diffusers import CineDubTransformer1DModel
    from cinedub_diffusers.conversion.cinedub import _convert_transformer, diffusers_configs, unwrap_state_dict
    from cinedub_diffusers.testing import RELEASED_CONFIG, released_conditioner_table
    from cinedub_diffusers.utils.checkpoints import _Source

    os.environ["ENABLE_GRADIENT_CHECKPOINT"] = "0"  # as the authors' demo_infer.sh runs inference
    from stable_audio_tools.models.dit import DiffusionTransformer

    model_config = json.loads(json.dumps(RELEASED_CONFIG))
    dit = model_config["model"]["diffusion"]["config"]
    size_config = SIZES[size]
    dit.update(
        embed_dim=size_config["embed_dim"],
        depth=size_config["num_layers"],
        num_heads=size_config["num_attention_heads"],
    )
    # as the authors' factory builds it (create_diffusion_cond_from_config): the transcript branch is cond_dim wide
    cond_dim = model_config["model"]["conditioning"]["cond_dim"]
    authors = DiffusionTransformer(**dit, add_cond_token_dim=cond_dim, diffusion_objective="v").eval()
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for parameter in authors.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.02)
    raw = {"diffusion.model.model." + k: v for k, v in authors.state_dict().items()}
    for key, shape in released_conditioner_table().items():  # the condition embedder's weights (not timed)
        raw[key] = torch.randn(shape, generator=generator) * 0.02
    transformer_config, _ = diffusers_configs(model_config)
    with torch.device("meta"):
        ours = CineDubTransformer1DModel(**transformer_config)
    converted = _convert_transformer(_Source(unwrap_state_dict(raw)), dit["depth"], ours.rotary_dim)
    converted.load_into(ours, mismatch="the converted authors' model does not fit ours")
    return authors, ours.float().eval()


def run_authors_comparison(size: str, repeats: int, reference: bool, names: list[str]) -> list[dict]:
    """One guided step (CFG 7, batched [cond; null]) of the authors' DiT and of ours (`names`), timed round-robin."""
    import torch

    from cinedub_diffusers import CineDubConditions
    from cinedub_diffusers.testing import relative_error

    torch.manual_seed(0)
    authors, ours = _authors_and_ours(size)
    fused = copy.deepcopy(ours) if "ours fused qkv cached" in names else None
    compiled = copy.deepcopy(ours) if "ours compiled cached" in names else None
    if fused is not None:
        fused.fuse_qkv_projections()
    with torch.no_grad():
        conditions = _conditions(ours, "cpu", reference)
        x = torch.randn(1, ours.config.in_channels, ours.config.sample_frames)
        t = torch.full((1,), 0.5)
        batched = CineDubConditions.cat([conditions, conditions.null()])
        x2, t2 = torch.cat([x, x]), torch.cat([t, t])
        authors_kwargs = dict(
            cross_attn_cond=conditions.audio_context,
            add_cross_attn_cond=conditions.transcript_context,
            global_embed=conditions.global_embeds,
            additional_embed=conditions.sync_embeds,
            prepend_cond=conditions.reference_latents,
            prepend_cond_mask=None if not reference else torch.ones(1, conditions.reference_latents.shape[-1]),
            cfg_scale=7.0,
            cfg_interval=(0.0, 1.0),
            scale_phi=0.0,
        )

        def guided(model, conds):
            v_cond, v_null = model(x2, t2, conds).sample.chunk(2)
            return v_null + (v_cond - v_null) * 7.0

        def cached(model):
            cache = model.prepare_conditions(batched)
            return lambda: guided(model, cache)

        steps = {"authors": lambda: authors(x, t, **authors_kwargs), "ours uncached": lambda: guided(ours, batched)}
        steps |= {"ours cached": cached(ours)} if "ours cached" in names else {}
        steps |= {"ours fused qkv cached": cached(fused)} if fused is not None else {}
        if compiled is not None:
            compiled.compile_repeated_blocks(fullgraph=True)
            steps["ours compiled cached"] = cached(compiled)
        outputs, warmup = {}, {}
        for name, step in steps.items():  # warm-up: fills the caches, compiles
            warmup[name], outputs[name] = timed(step)
        times: dict[str, list[float]] = {name: [] for name in steps}
        for _ in range(repeats):
            for name, step in steps.items():
                times[name].append(timed(step)[0])
    rows = []
    for name in steps:
        error = relative_error(outputs[name], outputs["authors"])
        ratio = statistics.median(a / b for a, b in zip(times[name], times["authors"]))  # per round
        rows.append(
            {
                "size": size,
                "step": name,
                "median_s": statistics.median(times[name]),
                "ratio": ratio,
                "max_rel_err": error,
                "warmup_s": warmup[name],
            }
        )
    return rows


def authors_table(args) -> None:
    """`--authors-src`: each size in its own process, then the table."""
    rows = []
    path = os.pathsep.join(filter(None, [args.authors_src, os.environ.get("PYTHONPATH")]))
    for size in args.sizes:
        cmd = [sys.executable, "-m", "benchmarks.transformer_forward", "--_authors", size]
        cmd += ["--repeats", str(args.repeats), "--authors-steps", *args.authors_steps]
        cmd += ["--reference"] if args.reference else []
        result = subprocess.run(cmd, capture_output=True, text=True, check=True, env={**os.environ, "PYTHONPATH": path})
        rows += json.loads(result.stdout.strip().splitlines()[-1])
        print(f"  measured {size}", file=sys.stderr, flush=True)
    tokens = 250 + 1 + (75 if args.reference else 0)
    print(
        f"\nOne guided step (CFG 7, batched [cond; null]), 10 s ({tokens} tokens), cpu, float32, "
        f"round-robin, median of {args.repeats}\n{machine()}"
    )
    columns = ["size", "step", "median s", "vs authors (per round)", "max rel err vs authors", "warm-up s"]
    cells = [
        [
            r["size"],
            r["step"],
            f"{r['median_s']:.3f}",
            f"{r['ratio']:.2f}x",
            f"{r['max_rel_err']:.1e}",
            f"{r['warmup_s']:.1f}",
        ]
        for r in rows
    ]
    print(markdown_table(columns, cells))


def run_one(size: str, variant: str, device: str, dtype: str, repeats: int, reference: bool) -> dict:
    run = run_cache_variant if variant in CACHE_VARIANTS else run_forward_variant
    return run(size, variant, device, dtype, repeats, reference)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="+", default=["released", "medium"], choices=sorted(SIZES))
    parser.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS), choices=VARIANTS)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per row (median reported)")
    parser.add_argument("--reference", action="store_true", help="include 75 reference-voice tokens")
    parser.add_argument("--authors-src", metavar="DIR", help="time against the authors' DiT from this checkout")
    parser.add_argument(
        "--authors-steps",
        nargs="+",
        default=list(AUTHORS_STEPS[2:]),
        choices=AUTHORS_STEPS[2:],
        help="our steps timed against the authors' (besides `ours uncached`); each model copy costs "
        "its size in memory (at the released size, pick one)",
    )
    parser.add_argument("--_row", nargs=2, help=argparse.SUPPRESS)
    parser.add_argument("--_authors", help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args._authors:
        rows = run_authors_comparison(args._authors, args.repeats, args.reference, args.authors_steps)
        print(json.dumps(rows))
        return
    if args.authors_src:
        if not (Path(args.authors_src) / "stable_audio_tools" / "models" / "dit.py").is_file():
            parser.error(
                f"--authors-src: {args.authors_src} has no stable_audio_tools/models/dit.py (a checkout of "
                "the authors' inference code, with upstream's models/blocks.py beside it)"
            )
        if args.device != "cpu" or args.dtype != "float32":
            parser.error("--authors-src compares on the CPU in float32 only (drop --device / --dtype)")
        authors_table(args)
        return
    if args._row:
        print(json.dumps(run_one(*args._row, args.device, args.dtype, args.repeats, args.reference)))
        return

    rows = []
    for size in args.sizes:
        for variant in args.variants:
            cmd = [
                sys.executable,
                "-m",
                "benchmarks.transformer_forward",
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
            print(f"  measured {size} / {variant}: {json.dumps(rows[-1])}", file=sys.stderr, flush=True)

    tokens = 250 + 1 + (75 if args.reference else 0)
    memory = "peak GPU GiB" if args.device == "cuda" else "peak RSS GiB"
    print(
        f"\nCineDubTransformer1DModel forward, 10 s (250 latent frames, {tokens} tokens), {args.device}, {args.dtype}, "
        f"median of {args.repeats}\n{machine()}"
    )
    columns = ["size", "params (M)", "variant", "median s per forward", "vs baseline", "max rel err", "blocks run"]
    # forward variants: against the baseline timed interleaved in the same process; cache variants: `uncached loop`
    loop_base = {r["size"]: r["median_s"] for r in rows if r["variant"] == "uncached loop"}
    table = []
    for r in rows:
        if r["baseline_s"] is not None:
            ratio = f"{r['ratio']:.2f}x (of {r['baseline_s']:.3f})"
        else:
            ratio = f"{r['median_s'] / loop_base[r['size']]:.2f}x" if r["size"] in loop_base else "-"
        error = "-" if r["max_rel_err"] is None else f"{r['max_rel_err']:.1e}"
        cells = [r["size"], f"{r['params_m']:.0f}", r["variant"], f"{r['median_s']:.3f}", ratio, error]
        cells += [f"{r['blocks_run']:.0%}", f"{r['peak_gib']:.2f}"]
        table.append(cells)
    print(markdown_table([*columns, memory], table))
    extras = [r for r in rows if r["fill_s"] is not None or (r["warmup_s"] or 0) > 2 * r["median_s"]]
    for r in extras:
        fill = "" if r["fill_s"] is None else f", cache fill {r['fill_s']:.3f} s"
        print(f"- {r['size']} / {r['variant']}: warm-up {r['warmup_s']:.1f} s{fill}")


if __name__ == "__main__":
    main()
