#!/usr/bin/env python
"""Time per stage of one CineDubPipeline call on a 10 s 1280x720 clip (float32, CPU by default), printed as a table.

    python benchmarks/pipeline_stages.py [--steps 3] [--real-clip] [--device cpu]

Models have random weights (timing only). Sizes: the DiT at a medium size (768 wide, 12 blocks); the released
Synchformer (ViT-B/16), flan-t5-base encoder, a T5Gemma encoder of the released width (1152, 26 layers) and the
released VAE. CLIP: ViT-B/16 at 384 px by default; `--real-clip` uses the released ViT-H/14 (slow on a CPU).
Baseline in the same run: frame extraction against a plain PyAV decode of every frame.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import av
import torch


def timed(fn, repeats: int = 1):
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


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
    from cinedub_diffusers.media import mux_audio, read_frames
    from cinedub_diffusers.testing import make_test_video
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
        clip_cfg = (
            CLIPVisionConfig(hidden_size=1280, intermediate_size=5120, num_hidden_layers=32, num_attention_heads=16,
                             image_size=384, patch_size=14, projection_dim=1024, hidden_act="quick_gelu")
            if args.real_clip
            else CLIPVisionConfig(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                                  image_size=384, patch_size=16, projection_dim=1024, hidden_act="quick_gelu")
        )  # fmt: skip
        clip = CLIPVisionModelWithProjection(clip_cfg).to(device).eval()
        t_clip, _ = timed(lambda: clip(pixel_values=clip_px.to(device)).image_embeds)
        rows.append(
            (f"CLIP ({'ViT-H/14, released' if args.real_clip else 'ViT-B/16 stand-in'}) x 80 frames", t_clip, "")
        )

        ids = torch.randint(0, 1000, (1, 196), device=device)
        # a 32k vocabulary instead of the real one: the embedding lookup costs nothing, its size only memory
        gemma = T5GemmaModuleConfig(
            hidden_size=1152, intermediate_size=6912, num_hidden_layers=26, num_attention_heads=4,
            num_key_value_heads=1, head_dim=256, vocab_size=32000,
        )  # fmt: skip
        t5gemma = (
            T5GemmaEncoderModel(
                T5GemmaConfig(encoder=gemma, decoder=gemma.to_dict(), is_encoder_decoder=False, vocab_size=32000)
            )
            .to(device)
            .eval()
        )
        t_gemma, _ = timed(lambda: t5gemma(input_ids=ids).last_hidden_state, repeats=2)
        rows.append(("T5Gemma encoder (1152 wide, 26 layers), 196 tokens", t_gemma, ""))
        t5 = T5EncoderModel(T5Config(d_model=768, d_kv=64, d_ff=2048, num_layers=12, num_heads=12,
                                     feed_forward_proj="gated-gelu")).to(device).eval()  # fmt: skip
        t_t5, _ = timed(lambda: t5(input_ids=ids[:, :128]).last_hidden_state, repeats=2)
        rows.append(("flan-t5-base encoder, 128 tokens", t_t5, ""))
        t5gemma = clip = None  # free the memory before the DiT

        dit = CineDubTransformer1DModel(embed_dim=768, num_layers=12, num_attention_heads=12).to(device).eval()
        conditions = dit.embed_conditions(
            audio_prompt_embeds=torch.randn(1, 128, 768), transcript_embeds=torch.randn(1, 196, 1152),
            clip_embeds=torch.randn(1, 80, 1024), sync_embeds=torch.randn(1, 240, 768), seconds_total=10.0,
        ).to(device)  # fmt: skip
        batched = CineDubConditions.cat([conditions, conditions.null()])
        x, t = torch.randn(2, 64, 250, device=device), torch.full((2,), 0.5, device=device)
        dit(x, t, batched)  # warm-up
        t_step, _ = timed(lambda: dit(x, t, batched).sample, repeats=args.steps)
        rows.append(("denoising step (medium DiT, CFG batch 2)", t_step, "per step; x100 for the demo setting"))

        vae = AutoencoderOobleck(encoder_hidden_size=128, downsampling_ratios=[2, 2, 4, 4, 10],
                                 channel_multiples=[1, 2, 4, 8, 16], decoder_channels=128, decoder_input_channels=64,
                                 audio_channels=1, sampling_rate=16000).to(device).eval()  # fmt: skip
        t_vae, audio = timed(lambda: vae.decode(torch.randn(1, 64, 250, device=device)).sample)
        rows.append(("VAE decode (released), 10 s", t_vae, f"{tuple(audio.shape)}"))
        t_mux, _ = timed(lambda: mux_audio(video, audio[0, 0].cpu().numpy(), Path(tmp) / "dub.mp4"))
        rows.append(("mux into a stream copy (AAC)", t_mux, ""))

    print(f"\nCineDubPipeline stages, 10 s 1280x720 30 fps clip, {args.device}, float32, random weights")
    print("| stage | seconds | note |\n|---|---|---|")
    for name, seconds, note in rows:
        print(f"| {name} | {seconds:.3f} | {note} |")


if __name__ == "__main__":
    main()
