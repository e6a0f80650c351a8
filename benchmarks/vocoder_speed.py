#!/usr/bin/env python
"""How fast the universal HiFi-GAN vocoder (`load_universal_hifigan`) and its log-mel front end run on the CPU.

python -m benchmarks.vocoder_speed --threads 2 --seconds 10
"""

import argparse

import torch

from cinedub_diffusers.conversion.hifigan import load_universal_hifigan
from cinedub_diffusers.models.autoencoders.mel import HIFIGAN_SAMPLE_RATE, hifigan_log_mel

from .utils import machine, markdown_table, timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    load_seconds, vocoder = timed(load_universal_hifigan)
    wave = 0.1 * torch.randn(1, int(args.seconds * HIFIGAN_SAMPLE_RATE), generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        mel = hifigan_log_mel(wave).transpose(1, 2)
        vocoder(mel[:, :32])  # warm-up
        mel_seconds, _ = timed(hifigan_log_mel, wave, repeats=args.repeats)
        vocoder_seconds, _ = timed(vocoder, mel, repeats=args.repeats)
    print(
        f"\nuniversal HiFi-GAN V1, {args.seconds:g} s of 22.05 kHz audio ({mel.shape[1]} frames), float32\n{machine()}"
    )
    cells = [
        ["load (wheel -> SpeechT5HifiGan)", f"{load_seconds:.2f}", ""],
        ["log mel", f"{mel_seconds:.3f}", f"{args.seconds / mel_seconds:.0f}x"],
        ["vocoder", f"{vocoder_seconds:.2f}", f"{args.seconds / vocoder_seconds:.1f}x"],
    ]
    print(markdown_table(["stage", f"seconds (median of {args.repeats})", "faster than real time"], cells))


if __name__ == "__main__":
    main()
