"""The converted AutoencoderOobleck reproduces the released VAE: encoder statistics, bottleneck sample, decode."""

import torch

from _helpers import assert_parity


def test_vae_encoder_statistics_match(converted, golden):
    _, vae = converted
    with torch.no_grad():
        posterior = vae.encode(golden["vae.audio_in"]).latent_dist
    assert_parity("vae.pre_bottleneck", posterior.parameters, golden["vae.pre_bottleneck"])
    assert_parity("vae.mean", posterior.mean, golden["vae.mean"])
    assert_parity("vae.scale", posterior.scale, golden["vae.scale"])
    # the released bottleneck: mean + (softplus(scale) + 1e-4) * noise, with the recorded noise
    assert_parity("vae.latents", posterior.mean + posterior.std * golden["vae.noise"], golden["vae.latents"])


def test_vae_decode_is_deterministic_and_matches(converted, golden):
    _, vae = converted
    with torch.no_grad():
        decoded = vae.decode(golden["vae.z_in"]).sample
        again = vae.decode(golden["vae.z_in"]).sample
    assert torch.equal(decoded, again)
    assert_parity("vae.decoded", decoded, golden["vae.decoded"])


def test_reference_audio_latents_match_the_audio_prompt_conditioner(converted, golden):
    """The audio-prompt conditioner is the VAE encoder: case B's prompt latents from the prompt waveforms."""
    _, vae = converted
    waves = torch.stack([golden[f"inputs.audio_prompt_wave.{i}"] for i in range(3)])  # [3, 1, 192]
    with torch.no_grad():
        posterior = vae.encode(waves).latent_dist
    assert_parity("condB.audio_prompt.vae_mean", posterior.mean, golden["condB.audio_prompt.vae_mean"])
    assert_parity("condB.audio_prompt.vae_scale", posterior.scale, golden["condB.audio_prompt.vae_scale"])
    latents = posterior.mean + posterior.std * golden["condB.audio_prompt.vae_noise"]
    assert_parity("condB.audio_prompt", latents, golden["condB.audio_prompt"])
