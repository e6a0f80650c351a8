#!/usr/bin/env python
"""How fast the universal HiFi-GAN vocoder (`UniversalHifiGan`) and its log-mel front end run on the CPU, what share
of a synth-tiny dub it is, and what bfloat16 and `torch.compile` make of it.

python -m benchmarks.vocoder_speed --threads 2 --seconds 10 [--dub] [--compile]

`--dub` times one `cinedub dub`-sized call of the bundled synth-tiny (a 10 s window, the CLI's 100 steps, features
given so that only the DiT, the VAE and the vocoder run) and its vocoder alone, in the same process.
"""

import argparse

import torch

from cinedub_diffusers import UniversalHifiGan
from cinedub_diffusers.models.autoencoders.mel import HIFIGAN_SAMPLE_RATE, hifigan_log_mel

from .utils import machine, markdown_table, timed


def dub_seconds(steps: int, repeats: int) -> tuple[float, float]:
    """(seconds of a 10 s synth-tiny dub from features, seconds of its latents' decode: VAE + vocoder)."""
    from cinedub_diffusers import CineDubPipeline
    from cinedub_diffusers.validation import resolve_model

    pipe = CineDubPipeline.from_pretrained(resolve_model("synth-tiny"))
    pipe.set_progress_bar_config(disable=True)
    config = pipe.transformer.config
    kwargs = dict(
        clip_embeds=torch.zeros(1, 80, config.clip_embed_dim),
        sync_embeds=torch.zeros(1, 240, config.sync_embed_dim),
        transcript="A woman says: <S>Set blue at D two soon.<E>",
        duration=10.0,
        num_inference_steps=steps,
    )
    call, latents = timed(
        lambda: pipe(**kwargs, output_type="latent", generator=torch.Generator().manual_seed(0)).audios,
        repeats=repeats,
    )
    with torch.inference_mode():
        decode, _ = timed(pipe.decode_latents, latents, repeats=repeats)
    return call + decode, decode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dub", action="store_true", help="also time a synth-tiny dub (100 steps) and its decode")
    parser.add_argument("--compile", action="store_true", help="also time the vocoder under torch.compile")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    load_seconds, vocoder = timed(UniversalHifiGan.from_wheel)
    wave = 0.1 * torch.randn(1, int(args.seconds * HIFIGAN_SAMPLE_RATE), generator=torch.Generator().manual_seed(0))
    cells = [["load (wheel -> UniversalHifiGan)", f"{load_seconds:.2f}", "", ""]]
    with torch.inference_mode():
        mel = hifigan_log_mel(wave).transpose(1, 2)
        vocoder(mel[:, :32])  # warm-up
        mel_seconds, _ = timed(hifigan_log_mel, wave, repeats=args.repeats)
        float32_seconds, reference = timed(vocoder, mel, repeats=args.repeats)
        cells.append(["log mel", f"{mel_seconds:.3f}", f"{args.seconds / mel_seconds:.0f}x", ""])
        cells.append(["vocoder, float32", f"{float32_seconds:.2f}", f"{args.seconds / float32_seconds:.1f}x", ""])
        bf16 = UniversalHifiGan.from_wheel(torch.bfloat16)
        bf16(mel[:, :32].bfloat16())
        bf16_seconds, out = timed(bf16, mel.bfloat16(), repeats=args.repeats)
        error = ((out.float() - reference).abs().max() / reference.abs().max()).item()
        cells.append(
            ["vocoder, bfloat16", f"{bf16_seconds:.2f}", f"{args.seconds / bf16_seconds:.1f}x", f"{error:.1e}"]
        )
        if args.compile:
            compiled = torch.compile(vocoder)
            compile_seconds, _ = timed(compiled, mel)  # the first call compiles
            compiled_seconds, out = timed(compiled, mel, repeats=args.repeats)
            error = ((out - reference).abs().max() / reference.abs().max()).item()
            cells.append(["vocoder, torch.compile: first call", f"{compile_seconds:.2f}", "", ""])
            cells.append(
                [
                    "vocoder, torch.compile: later calls",
                    f"{compiled_seconds:.2f}",
                    f"{args.seconds / compiled_seconds:.1f}x",
                    f"{error:.1e}",
                ]
            )
    if args.dub:
        total, decode = dub_seconds(steps=100, repeats=min(args.repeats, 3))
        cells.append(["synth-tiny dub, 10 s, 100 steps (from features)", f"{total:.2f}", "", ""])
        cells.append(
            [
                "of it: decode (mel VAE + vocoder, float32)",
                f"{decode:.2f}",
                "",
                f"{decode / total:.0%} of the dub",
            ]
        )
    print(f"\nuniversal HiFi-GAN V1, {args.seconds:g} s of 22.05 kHz audio ({mel.shape[1]} frames)\n{machine()}")
    columns = ["stage", f"seconds (median of {args.repeats})", "faster than real time", "max error / note"]
    print(markdown_table(columns, cells))


if __name__ == "__main__":
    main()
