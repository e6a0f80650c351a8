#!/usr/bin/env bash
# GPU check of issue 15, prepared as one script. NOT RUN YET: the session that wrote it had no GPU.
#
#   bash benchmarks/gpu.sh [OUT_DIR]        # about 5-8 minutes on one H100
#
# 1. The transformer forward at the released size (1.40 B, 10 s, CFG batch 2): float32 uncached (the baseline,
#    timed interleaved with each variant), cached, bf16, bf16 cached, bf16 compiled (regional inductor) cached,
#    each with its max relative error against float32 uncached and the peak GPU memory.
# 2. End to end at the released size, random weights (timing and memory only): a generated 10 s 1280x720 clip through
#    the released Synchformer and CLIP ViT-H/14 towers, the released DiT in bf16 for 100 steps of the released
#    sampler with the condition cache, the released VAE in float32; precomputed text states (the text encoders are
#    not part of this issue). Prints wall time per stage and the peak GPU memory.
set -euo pipefail
OUT=${1:-${OUT:-gpu-results}}
mkdir -p "$OUT"
export HF_HUB_OFFLINE=1
nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$OUT/gpu.txt"

timeout 400 python -m benchmarks.transformer_forward --device cuda --sizes released --repeats 5 \
    --variants "cfg batch 2" cached bf16 "bf16 cached" "bf16 compiled cached" | tee "$OUT/transformer_forward.md"

timeout 400 python - <<'EOF' | tee "$OUT/end_to_end.md"
import tempfile, time
from pathlib import Path

import torch
from diffusers import AutoencoderOobleck, CosineDPMSolverMultistepScheduler
from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

from cinedub_diffusers import CineDubPipeline, CineDubTransformer1DModel, SynchformerVisionModel
from cinedub_diffusers.pipelines.pipeline_cinedub import released_scheduler_config
from cinedub_diffusers.testing import make_test_video

device = "cuda"
with torch.device(device):
    transformer = CineDubTransformer1DModel().to(torch.bfloat16).eval()  # released size, random weights
    vae = AutoencoderOobleck(encoder_hidden_size=128, downsampling_ratios=[2, 2, 4, 4, 10],
                             channel_multiples=[1, 2, 4, 8, 16], decoder_channels=128, decoder_input_channels=64,
                             audio_channels=1, sampling_rate=16000).eval()
    clip = CLIPVisionModelWithProjection(CLIPVisionConfig(
        hidden_size=1280, intermediate_size=5120, num_hidden_layers=32, num_attention_heads=16, image_size=384,
        patch_size=14, projection_dim=1024, hidden_act="quick_gelu")).to(torch.bfloat16).eval()
    synchformer = SynchformerVisionModel().to(torch.bfloat16).eval()
pipe = CineDubPipeline(vae=vae, transformer=transformer, image_encoder=clip, video_encoder=synchformer,
                       scheduler=CosineDPMSolverMultistepScheduler(**released_scheduler_config()))
pipe.set_progress_bar_config(disable=True)
with tempfile.TemporaryDirectory() as tmp:
    video = str(make_test_video(Path(tmp) / "clip.mp4", seconds=10.0, fps=25, size=(1280, 720)))
    text = dict(transcript_embeds=torch.randn(1, 196, 1152, device=device),
                transcript_attention_mask=torch.ones(1, 196, dtype=torch.long, device=device),
                audio_prompt_embeds=torch.randn(1, 128, 768, device=device),
                audio_prompt_attention_mask=torch.ones(1, 128, dtype=torch.long, device=device))
    torch.cuda.synchronize()
    start = time.perf_counter()
    clip_embeds, sync_embeds = pipe.encode_video([video], device, batch_size=32)
    torch.cuda.synchronize()
    encode_s = time.perf_counter() - start
    for steps in (1, 100):  # 1: warm-up
        torch.cuda.reset_peak_memory_stats()
        start = time.perf_counter()
        out = pipe(clip_embeds=clip_embeds, sync_embeds=sync_embeds, duration=10.0, num_inference_steps=steps,
                   guidance_scale=7.0, generator=torch.Generator(device).manual_seed(0), output_type="pt", **text)
        torch.cuda.synchronize()
        call_s = time.perf_counter() - start
print("| stage (released size, random weights, bf16 DiT + encoders, float32 VAE) | value |\n|---|---|")
print(f"| Synchformer + CLIP ViT-H, 10 s 720p (decode included), batch 32 | {encode_s:.2f} s |")
print(f"| 100 steps CFG 7 (condition cache) + VAE decode | {call_s:.2f} s ({call_s / 100 * 1000:.1f} ms per step) |")
print(f"| peak GPU memory of the call | {torch.cuda.max_memory_allocated() / 2**30:.2f} GiB |")
print(f"| output | {tuple(out.audios.shape)}, finite: {bool(torch.isfinite(out.audios).all())} |")
EOF
