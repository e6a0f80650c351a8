#!/usr/bin/env python
"""Error of bfloat16 against float32 on the golden fixtures (tests/fixtures), printed as a table.

    python -m benchmarks.bf16_error

Each row runs the same inputs twice, float32 and bfloat16 (weights and compute), and reports
max |bf16 - fp32| / max |fp32| (the fixtures' measure), with float32's own error against the authors' golden output
where the fixture has one. Rows: the DiT forward (official_tiny cases A/B at three times, CFG 7; the official_10s
V2SA call), the VAE (decode, encoder mean), the Synchformer tower, the deterministic sampling run of case A (8 CFG-7
steps from the recorded noise, the transformer in bf16), the seeded case B decoded audio (the VAE in float32, as
`--dtype bfloat16` loads it, and in bf16), and `cinedub dub`'s path on the tiny random pipeline (a generated video
through both visual encoders, 10 steps, the `--dtype` components in bf16).
"""

from __future__ import annotations

import copy
import json
import tempfile
from pathlib import Path

import torch
from safetensors.torch import load_file

from cinedub_diffusers import CineDubConditions, CineDubPipeline
from cinedub_diffusers.conversion import convert_state_dict, convert_synchformer_state_dict, load_checkpoint
from cinedub_diffusers.pipelines.loading import DTYPE_COMPONENTS
from cinedub_diffusers.testing import (
    TINY_T5_WIDTH,
    TINY_T5GEMMA_WIDTH,
    golden_conditions,
    golden_inputs,
    make_test_video,
    ode_sampler,
    relative_error,
    tiny_pipeline,
)

from .utils import REPO, machine, markdown_table

BF16 = torch.bfloat16
FIXTURES = REPO / "tests" / "fixtures" / "official_tiny"  # the golden fixtures (data only)
FIXTURES_10S = REPO / "tests" / "fixtures" / "official_10s"


def _cfg7(transformer, x, t, conditions: CineDubConditions) -> torch.Tensor:
    dtype = transformer.dtype
    batch = CineDubConditions.cat([conditions, conditions.null()]).to(dtype=dtype)
    v_cond, v_null = transformer(torch.cat([x, x]).to(dtype), torch.cat([t, t]), batch).sample.float().chunk(2)
    return v_null + (v_cond - v_null) * 7.0


def _tiny_request(golden, meta, case: str) -> dict:
    rows = meta["metadata"][case]
    return dict(
        **golden_inputs(golden, meta, case),
        transcript=[r["trans_cap"] for r in rows],
        audio_prompt=[r["text_prompt"] for r in rows],
        duration=[r["seconds_total"] for r in rows],
        num_inference_steps=meta["sampling"][case]["steps"],
        guidance_scale=meta["sampling"][case]["cfg_scale"],
    )


@torch.no_grad()
def main() -> None:
    torch.manual_seed(0)
    rows: list[tuple[str, float, float | None]] = []
    golden = {}
    for name in ("conditioners", "dit_forward", "vae", "sampling"):
        golden.update(load_file(str(FIXTURES / f"{name}.safetensors")))
    meta = json.loads((FIXTURES / "golden_meta.json").read_text())
    config = json.loads((FIXTURES / "model_config.json").read_text())
    transformer, vae = convert_state_dict(
        load_checkpoint(FIXTURES / "official_tiny.ckpt"),
        config,
        audio_prompt_embed_dim=TINY_T5_WIDTH,
        transcript_embed_dim=TINY_T5GEMMA_WIDTH,
    )
    transformer.eval()
    transformer_bf16, vae_bf16 = copy.deepcopy(transformer).to(BF16), copy.deepcopy(vae).to(BF16)

    # DiT forward, golden cases
    worst = (0.0, 0.0)
    for case in ("A", "B"):
        for step in range(3):
            x, t, conditions = golden["dit.x"], golden[f"dit{case}.t{step}"], golden_conditions(golden, case)
            fp32 = _cfg7(transformer, x, t, conditions)
            bf16 = _cfg7(transformer_bf16, x, t, conditions)
            golden_v = golden[f"dit{case}.t{step}.v_cfg7"]
            worst = max(worst[0], relative_error(bf16, fp32)), max(worst[1], relative_error(fp32, golden_v))
    rows.append(("DiT forward, CFG 7 (official_tiny A/B x 3 t, worst)", *worst))

    # DiT at the released 10 s window
    bench = load_file(str(FIXTURES_10S / "bench_inputs.safetensors"))
    bench_meta = json.loads((FIXTURES_10S / "bench_meta.json").read_text())["params"]
    big, _ = convert_state_dict(
        load_checkpoint(FIXTURES_10S / "official.ckpt"),
        json.loads((FIXTURES_10S / "model_config.json").read_text()),
        audio_prompt_embed_dim=bench_meta["t5_dim"],
        transcript_embed_dim=bench_meta["gemma_hidden"],
    )
    big.eval()
    conditions = big.embed_conditions(
        audio_prompt_embeds=bench["raw.t5.last_hidden_state_fp16_as_fp32"],
        audio_prompt_attention_mask=bench["raw.t5.attention_mask"].long(),
        transcript_embeds=bench["raw.gemma.last_hidden_state_bf16_as_fp32"],
        transcript_attention_mask=bench["raw.gemma.attention_mask"].long(),
        clip_embeds=[bench["raw.clip_feature"]],
        sync_embeds=[bench["raw.sync_feature"]],
        seconds_start=bench["raw.seconds_start"],
        seconds_total=bench["raw.seconds_total"],
        reference_latents=bench["raw.prompt_latents"],
    )
    fp32 = _cfg7(big, bench["dit.x"], bench["dit.t"], conditions)
    bf16 = _cfg7(big.to(BF16), bench["dit.x"], bench["dit.t"], conditions)
    rows.append(
        (
            "DiT forward, CFG 7 (official_10s, 10 s V2SA)",
            relative_error(bf16, fp32),
            relative_error(fp32, bench["out.v_cfg"]),
        )
    )

    # VAE
    fp32 = vae.decode(golden["vae.z_in"]).sample
    bf16 = vae_bf16.decode(golden["vae.z_in"].to(BF16)).sample.float()
    rows.append(("VAE decode (official_tiny)", relative_error(bf16, fp32), relative_error(fp32, golden["vae.decoded"])))
    fp32 = vae.encode(golden["vae.audio_in"]).latent_dist.mean
    bf16 = vae_bf16.encode(golden["vae.audio_in"].to(BF16)).latent_dist.mean.float()
    rows.append(
        ("VAE encoder mean (official_tiny)", relative_error(bf16, fp32), relative_error(fp32, golden["vae.mean"]))
    )

    # Synchformer
    synch = convert_synchformer_state_dict(
        torch.load(FIXTURES / "synchformer_tiny_state_dict.pth", weights_only=True), num_attention_heads=2
    ).eval()
    io = load_file(str(FIXTURES / "synchformer_io.safetensors"))
    fp32 = synch(io["synch.video_in"])
    bf16 = synch.to(BF16)(io["synch.video_in"].to(BF16)).float()
    rows.append(
        (
            "Synchformer features (official_tiny tower)",
            relative_error(bf16, fp32),
            relative_error(fp32, io["synch.features"]),
        )
    )

    # Sampling runs through the pipeline: float32, then the transformer in bf16 with the VAE in float32 (what
    # `--dtype bfloat16` loads), then the VAE in bf16 too
    variants = {
        "fp32": (transformer, vae),
        "bf16": (transformer_bf16, vae),
        "bf16 + VAE bf16": (transformer_bf16, vae_bf16),
    }
    for case, name in (("A", "latent_final"), ("B", "audio_decoded")):
        outs = {}
        for label, (t_model, v_model) in variants.items():
            if case == "A" and label == "bf16 + VAE bf16":
                continue  # latents: no VAE decode
            pipe = CineDubPipeline(vae=v_model, transformer=t_model, scheduler=ode_sampler())
            pipe.set_progress_bar_config(disable=True)
            request = _tiny_request(golden, meta, case)
            if case == "A":
                out = pipe(**request, latents=golden["sampleA.noise"], output_type="latent")
            else:
                waves = torch.stack([golden[f"inputs.audio_prompt_wave.{i}"] for i in range(3)])
                generator = torch.Generator().manual_seed(meta["sampling"]["B"]["seed"])
                out = pipe(**request, reference_audio=waves, generator=generator, output_type="pt")
            outs[label] = out.audios.float()
        reference = golden[f"sample{case}.{name}"][..., : outs["fp32"].shape[-1]].clone()
        if case == "B":  # each row is compared over its own length, as tests/test_pipeline.py does
            for i, length in enumerate(out.audio_lengths):
                reference[i, :, length:] = 0
        what = "8 CFG-7 steps, final latents" if case == "A" else "seeded, reference voices, decoded audio"
        golden_error = relative_error(outs["fp32"], reference)
        for label in (label for label in outs if label != "fp32"):
            rows.append(
                (f"sampling case {case} ({label}): {what}", relative_error(outs[label], outs["fp32"]), golden_error)
            )

    # cinedub dub's path on the tiny random pipeline, from a video file: the --dtype components in bf16
    with tempfile.TemporaryDirectory() as tmp:
        video = str(make_test_video(Path(tmp) / "clip.mp4", seconds=2.0, size=(96, 64)))
        outs = []
        for dtype in (torch.float32, BF16):
            pipe = tiny_pipeline(seed=0)
            pipe.set_progress_bar_config(disable=True)
            for component in DTYPE_COMPONENTS:
                torch.nn.Module.to(getattr(pipe, component), dtype)
            pipe.scheduler = ode_sampler()
            out = pipe(
                video=video,
                transcript="A man says: <S>Hello there.<E>",
                audio_prompt="Rain.",
                num_inference_steps=10,
                output_type="pt",
            ).audios
            outs.append(out.float())
        rows.append(
            (
                f"tiny random pipeline, video in, 10 steps, audio ({', '.join(DTYPE_COMPONENTS)} in bf16)",
                relative_error(outs[1], outs[0]),
                None,
            )
        )

    print(f"\nbfloat16 against float32 (weights and compute), max |bf16 - fp32| / max |fp32|\n{machine()}")
    cells = [[name, f"{error:.1e}", "-" if vs is None else f"{vs:.1e}"] for name, error, vs in rows]
    print(markdown_table(["what", "bf16 vs fp32", "fp32 vs golden"], cells))


if __name__ == "__main__":
    main()
