#!/usr/bin/env python
"""How fast a `CineDubMelAutoencoder` encodes and decodes a clip on the CPU, and the vocoder after it.

python -m benchmarks.mel_autoencoder_speed --threads 1 --seconds 10 [--model TRAINED_DIR] [--audio FILE]
"""

import argparse

import torch

from cinedub_diffusers import CineDubMelAutoencoder
from cinedub_diffusers.media import SAMPLE_RATE, load_audio
from cinedub_diffusers.models.hifigan import load_universal_hifigan

from .utils import machine, markdown_table, timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", help="a trained model folder (default: random weights, 16 latent channels)")
    parser.add_argument("--audio", help="an audio file, looped or cut to --seconds (default: noise)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = (CineDubMelAutoencoder.from_pretrained(args.model) if args.model else CineDubMelAutoencoder()).eval()
    vocoder = load_universal_hifigan()
    samples = int(args.seconds * SAMPLE_RATE) // model.hop_length * model.hop_length
    if args.audio:
        clip = torch.from_numpy(load_audio(args.audio))
        wave = clip.repeat(-(-samples // len(clip)))[:samples]
    else:
        wave = 0.1 * torch.randn(samples, generator=torch.Generator().manual_seed(0))
    wave = wave[None, None]
    with torch.inference_mode():
        encode_seconds, posterior = timed(model.encode, wave, repeats=args.repeats)
        decode_seconds, mel = timed(
            lambda z: model.decode(z).sample, posterior.latent_dist.mode(), repeats=args.repeats
        )
        vocoder_seconds, audio = timed(model.mel_to_waveform, mel, vocoder, repeats=args.repeats)
    assert audio.shape == wave.shape
    latents = tuple(posterior.latent_dist.mean.shape[1:])
    print(f"\n{type(model).__name__} {latents}, {args.seconds:g} s of 16 kHz audio, float32\n{machine()}")
    total = encode_seconds + decode_seconds + vocoder_seconds
    cells = [
        ["encode (resample, log mel, encoder)", f"{encode_seconds:.3f}"],
        ["decode (latents -> log mel)", f"{decode_seconds:.3f}"],
        ["mel_to_waveform (HiFi-GAN, trim, resample)", f"{vocoder_seconds:.2f}"],
        ["all", f"{total:.2f}"],
    ]
    print(markdown_table(["stage", f"seconds (median of {args.repeats})"], cells))


if __name__ == "__main__":
    main()
