#!/usr/bin/env python
"""Time per stage of one CineDubPipeline call on a 10 s 1280x720 clip (float32, CPU by default), printed as a table.

    python -m benchmarks.pipeline_stages [--steps 3] [--real-clip] [--device cpu]

Models have random weights (timing only). Sizes: the DiT at a medium size (768 wide, 12 blocks); the released
Synchformer (ViT-B/16), flan-t5-base encoder, a T5Gemma encoder of the released width (1152, 26 layers) and the
released VAE. CLIP: ViT-B/16 at 384 px by default; `--real-clip` uses the released ViT-H/14 (slow on a CPU).
Baselines in the same run: frame extraction against a plain PyAV decode of every frame; each `after:` row (issue 15:
bf16 encoders, the feature cache, the condition cache and bf16 for the denoising step, timed interleaved with the
uncached float32 step) against the float32 stage above it, with its max relative error.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import tempfile
from pathlib import Path

import av
import torch

from .utils import machine, markdown_table, timed


def main() -> None:
    from diffusers import AutoencoderOobleck
    from transformers import (
        CLIPVisionConfig,
        CLIPVisionModelWithProjection,
        T5Config,
        T5EncoderModel,
        T5GemmaConfig,
        T5GemmaEncoderModel,
    )
    from transformers.models.t5gemma.configuration_t5gemma import T5GemmaModuleConfig

    from cinedub_diffusers import CineDubConditions, CineDubTransformer1DModel, SynchformerVisionModel
    from cinedub_diffusers.feature_cache import FeatureCache
    from cinedub_diffusers.media import mux_audio, read_frames
    from cinedub_diffusers.testing import make_test_video, relative_error
    from cinedub_diffusers.video_processor import clip_pixel_values, synchformer_pixel_values

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=3, help="denoising steps to time (per-step median reported)")
    parser.add_argument("--real-clip", action="store_true", help="the released CLIP ViT-H/14 at 384 px")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    rows = []

    with tempfile.TemporaryDirectory() as tmp, torch.no_grad():
        video = make_test_video(Path(tmp) / "clip.mp4", seconds=10.0, fps=30, size=(1280, 720), audio=True)

        def decode_all():
            with av.open(str(video)) as container:
                return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]

        t_all, all_frames = timed(decode_all, repeats=3)
        t_read, frames = timed(lambda: read_frames(video, rates=(25, 8), duration=10.0), repeats=3)
        rows.append(("baseline: PyAV decode of all frames (median of 3)", t_all, f"{len(all_frames)} frames"))
        rows.append(
            ("decode + frame sampling, 25 and 8 fps (median of 3)", t_read, f"{t_read / t_all:.2f}x the baseline")
        )

        t_pre, (sync_px, clip_px) = timed(lambda: (synchformer_pixel_values(frames[25]), clip_pixel_values(frames[8])))
        rows.append(("resize / crop / normalise", t_pre, f"sync {tuple(sync_px.shape)}, clip {tuple(clip_px.shape)}"))

        synch = SynchformerVisionModel().to(device).eval()
        t_sync, sync = timed(lambda: synch(sync_px[None].to(device)))
        rows.append(("Synchformer (ViT-B/16, released)", t_sync, f"{tuple(sync.shape)}"))
        synch = synch.to(torch.bfloat16)
        t_sync16, sync16 = timed(lambda: synch(sync_px[None].to(device, torch.bfloat16)).float())
        rows.append(
            (
                "after: Synchformer in bf16 (--dtype bfloat16)",
                t_sync16,
                f"{t_sync16 / t_sync:.2f}x; max rel err {relative_error(sync16, sync):.1e}",
            )
        )
        synch = None
        clip_cfg = (
            CLIPVisionConfig(
                hidden_size=1280,
                intermediate_size=5120,
                num_hidden_layers=32,
                num_attention_heads=16,
                image_size=384,
                patch_size=14,
                projection_dim=1024,
                hidden_act="quick_gelu",
            )
            if args.real_clip
            else CLIPVisionConfig(
                hidden_size=768,
                intermediate_size=3072,
                num_hidden_layers=12,
                num_attention_heads=12,
                image_size=384,
                patch_size=16,
                projection_dim=1024,
                hidden_act="quick_gelu",
            )
        )
        clip = CLIPVisionModelWithProjection(clip_cfg).to(device).eval()
        t_clip, image = timed(lambda: clip(pixel_values=clip_px.to(device)).image_embeds)
        rows.append(
            (f"CLIP ({'ViT-H/14, released' if args.real_clip else 'ViT-B/16 stand-in'}) x 80 frames", t_clip, "")
        )
        clip = clip.to(torch.bfloat16)
        t_clip16, image16 = timed(lambda: clip(pixel_values=clip_px.to(device, torch.bfloat16)).image_embeds.float())
        rows.append(
            (
                "after: CLIP in bf16 (--dtype bfloat16)",
                t_clip16,
                f"{t_clip16 / t_clip:.2f}x; max rel err {relative_error(image16, image):.1e}",
            )
        )
        cache = FeatureCache(Path(tmp) / "features")
        key = cache.key(video, "center_crop", "encoders")
        cache.save(key, image.float(), sync[0].flatten(0, 1).float(), source=video)
        t_hit, _ = timed(lambda: cache.load(cache.key(video, "center_crop", "encoders")), repeats=3)
        skipped = t_read + t_pre + t_sync + t_clip
        rows.append(
            (
                "after: --feature-cache hit (hash the file, read the features; median of 3)",
                t_hit,
                f"instead of decode + resize + both encoders ({skipped:.1f} s)",
            )
        )

        ids = torch.randint(0, 1000, (1, 196), device=device)
        # a 32k vocabulary instead of the real one: the embedding lookup costs nothing, its size only memory
        gemma = T5GemmaModuleConfig(
            hidden_size=1152,
            intermediate_size=6912,
            num_hidden_layers=26,
            num_attention_heads=4,
            num_key_value_heads=1,
            head_dim=256,
            vocab_size=32000,
        )
        t5gemma = (
            T5GemmaEncoderModel(
                T5GemmaConfig(encoder=gemma, decoder=gemma.to_dict(), is_encoder_decoder=False, vocab_size=32000)
            )
            .to(device)
            .eval()
        )
        t_gemma, _ = timed(lambda: t5gemma(input_ids=ids).last_hidden_state, repeats=2)
        rows.append(("T5Gemma encoder (1152 wide, 26 layers), 196 tokens", t_gemma, ""))
        t5 = (
            T5EncoderModel(
                T5Config(d_model=768, d_kv=64, d_ff=2048, num_layers=12, num_heads=12, feed_forward_proj="gated-gelu")
            )
            .to(device)
            .eval()
        )
        t_t5, _ = timed(lambda: t5(input_ids=ids[:, :128]).last_hidden_state, repeats=2)
        rows.append(("flan-t5-base encoder, 128 tokens", t_t5, ""))
        t5gemma = clip = None  # free the memory before the DiT

        dit = CineDubTransformer1DModel(embed_dim=768, num_layers=12, num_attention_heads=12).to(device).eval()
        conditions = dit.embed_conditions(
            audio_prompt_embeds=torch.randn(1, 128, 768),
            transcript_embeds=torch.randn(1, 196, 1152),
            clip_embeds=torch.randn(1, 80, 1024),
            sync_embeds=torch.randn(1, 240, 768),
            seconds_total=10.0,
        ).to(device)
        batched = CineDubConditions.cat([conditions, conditions.null()])
        x, t = torch.randn(2, 64, 250, device=device), torch.full((2,), 0.5, device=device)
        cache, dit16 = dit.prepare_conditions(batched), copy.deepcopy(dit).to(torch.bfloat16)
        cache16 = dit16.prepare_conditions(batched.to(dtype=torch.bfloat16))
        variants = {
            "uncached": lambda: dit(x, t, batched).sample,
            "cached": lambda: dit(x, t, cache).sample,
            "bf16 cached": lambda: dit16(x.bfloat16(), t, cache16).sample.float(),
        }
        outputs = {name: fn() for name, fn in variants.items()}  # warm-up, fills the caches
        times = {name: [] for name in variants}
        for _ in range(args.steps):  # interleaved
            for name, fn in variants.items():
                times[name].append(timed(fn)[0])
        t_step = statistics.median(times["uncached"])
        rows.append(("denoising step (medium DiT, CFG batch 2)", t_step, "per step; x100 for the demo setting"))
        for name in ("cached", "bf16 cached"):
            ratio = statistics.median(a / b for a, b in zip(times[name], times["uncached"]))
            error = relative_error(outputs[name], outputs["uncached"])
            rows.append(
                (
                    f"after: denoising step, {name} (condition cache)",
                    statistics.median(times[name]),
                    f"{ratio:.2f}x (interleaved); max rel err {error:.1e}",
                )
            )
        dit = dit16 = cache = cache16 = None

        vae = (
            AutoencoderOobleck(
                encoder_hidden_size=128,
                downsampling_ratios=[2, 2, 4, 4, 10],
                channel_multiples=[1, 2, 4, 8, 16],
                decoder_channels=128,
                decoder_input_channels=64,
                audio_channels=1,
                sampling_rate=16000,
            )
            .to(device)
            .eval()
        )
        t_vae, audio = timed(lambda: vae.decode(torch.randn(1, 64, 250, device=device)).sample)
        rows.append(("VAE decode (released), 10 s", t_vae, f"{tuple(audio.shape)}"))
        t_mux, _ = timed(lambda: mux_audio(video, audio[0, 0].cpu().numpy(), Path(tmp) / "dub.mp4"))
        rows.append(("mux into a stream copy (AAC)", t_mux, ""))

    print(f"\nCineDubPipeline stages, 10 s 1280x720 30 fps clip, {args.device}, float32, random weights\n{machine()}")
    print(markdown_table(["stage", "seconds", "note"], [[name, f"{s:.3f}", note] for name, s, note in rows]))


if __name__ == "__main__":
    main()
