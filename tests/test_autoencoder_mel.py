"""CineDubMelAutoencoder (models/autoencoders/autoencoder_mel.py): lengths, determinism, save/load, its training by
training/train_vae.py, and `mel_to_waveform` through the real universal HiFi-GAN."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from huggingface_hub import ModelCard

import cinedub_diffusers
from _helpers import run_training_script, training_script
from cinedub_diffusers import CineDubMelAutoencoder
from cinedub_diffusers.models.autoencoders.autoencoder_mel import latent_frames, mel_frames
from cinedub_diffusers.models.autoencoders.mel import hifigan_log_mel
from cinedub_diffusers.models.hifigan import load_universal_hifigan
from cinedub_diffusers.reference_audio import resample_as_released

pytestmark = pytest.mark.usefixtures("one_thread")

SMALL = {"latent_channels": 16, "hidden_channels": 32, "num_blocks": 2}


@pytest.fixture(scope="module")
def model() -> CineDubMelAutoencoder:
    torch.manual_seed(0)
    return CineDubMelAutoencoder(**SMALL).eval()


def _audio(batch: int, samples: int, seed: int = 0) -> torch.Tensor:
    """Tones with a little noise, `[batch, 1, samples]` at 16 kHz."""
    generator = torch.Generator().manual_seed(seed)
    t = torch.arange(samples) / 16000
    rows = [0.3 * torch.sin(2 * torch.pi * (220 + 110 * i) * t) for i in range(batch)]
    return (torch.stack(rows) + 0.01 * torch.randn(batch, samples, generator=generator))[:, None]


def test_mel_frames_cover_exactly_the_latents_samples_and_invert():
    assert [mel_frames(t) for t in (1, 2, 7, 250)] == [4, 7, 25, 862]
    for t in range(1, 2000):
        frames = mel_frames(t)
        assert (frames - 1) * 256 < t * 882 <= frames * 256 and latent_frames(frames) == t


@pytest.mark.parametrize("frames", [1, 7, 250])
def test_the_lengths_at_odd_frame_counts(model, frames):
    audio = _audio(2, frames * 640 + 639)  # a tail shorter than a frame is dropped, as the Oobleck VAE does
    with torch.no_grad():
        posterior = model.encode(audio).latent_dist
        decoded = model.decode(posterior.mode()).sample
    assert posterior.mean.shape == posterior.std.shape == (2, 16, frames)
    assert decoded.shape == model.log_mel(audio).shape == (2, 80, mel_frames(frames))
    with torch.no_grad():
        whole = model.encode(audio[..., : frames * 640]).latent_dist.mean
    assert torch.equal(whole, posterior.mean)


def test_the_target_mel_is_hifigans_of_the_resampled_audio(model):
    audio = _audio(1, 7 * 640)
    wave = resample_as_released(audio[:, 0], 16000, 22050)
    assert wave.shape[-1] == 7 * 882
    expected = hifigan_log_mel(torch.nn.functional.pad(wave, (0, 25 * 256 - 7 * 882)))
    assert torch.equal(model.log_mel(audio), expected)


def test_too_short_or_wrongly_shaped_input_is_refused(model):
    with pytest.raises(ValueError, match="needs at least 640 samples, got 639"):
        model.encode(torch.zeros(1, 1, 639))
    with pytest.raises(ValueError, match=r"mono audio \[batch, 1, samples\]"):
        model.encode(torch.zeros(1, 2, 6400))
    with pytest.raises(ValueError, match="5 mel frames are no mel_frames"):
        model.encode_log_mel(torch.zeros(1, 80, 5))


def test_encode_and_decode_are_deterministic_and_slicing_gives_the_rows_alone(model):
    audio = _audio(3, 9 * 640, seed=1)
    with torch.no_grad():
        first, second = (model.encode(audio).latent_dist.mode() for _ in range(2))
        decoded = [model.decode(first).sample for _ in range(2)]
        assert torch.equal(first, second) and torch.equal(*decoded)
        assert torch.equal(model(audio).sample, decoded[0])  # forward: the posterior's mode
        sampled = model(audio, sample_posterior=True, generator=torch.Generator().manual_seed(0)).sample
        assert not torch.equal(sampled, decoded[0])
        model.enable_slicing()
        try:
            sliced = model.decode(first).sample
            sliced_latents = model.encode(audio).latent_dist.mean
        finally:
            model.disable_slicing()
        alone = torch.cat([model.decode(row[None]).sample for row in first])
        alone_latents = torch.cat([model.encode(row[None]).latent_dist.mean for row in audio])
    assert torch.equal(sliced, alone) and torch.equal(sliced_latents, alone_latents)


def test_save_and_load_round_trip(model, tmp_path):
    model.save_pretrained(tmp_path / "mel")
    config = json.loads((tmp_path / "mel" / "config.json").read_text())
    assert config["_class_name"] == "CineDubMelAutoencoder" and config["latent_channels"] == 16
    loaded = CineDubMelAutoencoder.from_pretrained(tmp_path / "mel").eval()
    state, again = model.state_dict(), loaded.state_dict()
    assert state.keys() == again.keys() and all(torch.equal(state[k], again[k]) for k in state)
    latents = torch.randn(1, 16, 7, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        assert torch.equal(loaded.decode(latents).sample, model.decode(latents).sample)
    assert cinedub_diffusers.models.CineDubMelAutoencoder is CineDubMelAutoencoder
    assert "CineDubMelAutoencoder" in cinedub_diffusers.__all__


def test_mel_to_waveform_through_the_universal_hifigan_gives_the_exact_length(model):
    vocoder = load_universal_hifigan()
    audio = _audio(2, 13 * 640)
    mel = model.log_mel(audio)
    with torch.no_grad():
        back = CineDubMelAutoencoder.mel_to_waveform(mel, vocoder)
        decoded = model.mel_to_waveform(model.decode(torch.zeros(1, 16, 1)).sample, vocoder)
    assert back.shape == audio.shape and decoded.shape == (1, 1, 640)
    error = (model.log_mel(back) - mel).abs().mean().item()
    silence = (model.log_mel(torch.zeros_like(audio)) - mel).abs().mean().item()
    assert error < 0.3 * silence, f"mean |log mel difference| {error:.3f} (silence: {silence:.3f})"
    with pytest.raises(ValueError, match="6 mel frames are no mel_frames"):
        model.mel_to_waveform(mel[..., :6], vocoder)


def _main(argv: list[str]) -> int:
    return run_training_script("train_vae", *argv, entry=training_script("train_vae").main)


def test_train_vae_trains_it_lowers_the_held_out_mel_l1_and_resumes_bit_for_bit(clips, tmp_path):
    config = tmp_path / "mel.json"
    config.write_text(json.dumps({"_class_name": "CineDubMelAutoencoder", **SMALL}))
    common = [
        "--train_data",
        str(clips),
        "--vae_config",
        str(config),
        "--train_batch_size",
        "2",
        "--segment_seconds",
        "0.5",
        "--holdout",
        "1",
        "--learning_rate",
        "3e-3",
        "--checkpointing_steps",
        "4",
    ]
    assert _main([*common, "--output_dir", str(tmp_path / "straight"), "--max_train_steps", "8"]) == 0
    _main([*common, "--output_dir", str(tmp_path / "resumed"), "--max_train_steps", "4"])
    _main(
        [
            *common,
            "--output_dir",
            str(tmp_path / "resumed"),
            "--max_train_steps",
            "8",
            "--resume_from_checkpoint",
            "latest",
        ]
    )
    a = CineDubMelAutoencoder.from_pretrained(tmp_path / "straight").state_dict()
    b = CineDubMelAutoencoder.from_pretrained(tmp_path / "resumed").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    logs = [(tmp_path / name / "train_log.jsonl").read_text() for name in ("straight", "resumed")]
    assert logs[0] == logs[1] and len(logs[0].splitlines()) == 8
    log = [json.loads(line) for line in logs[0].splitlines()]
    assert {"mel_l1", "kl", "lr"} <= set(log[0]) and all(np.isfinite(r["loss"]) and r["kl"] >= 0 for r in log)
    metrics = json.loads((tmp_path / "straight" / "metrics.json").read_text())
    before, after = metrics["holdout_at_start"]["mel_l1"], metrics["holdout"]["mel_l1"]
    assert metrics["holdout"]["clips"] == 1 and after < 0.8 * before, (before, after)
    card = ModelCard.load(tmp_path / "straight" / "README.md")
    assert "CineDubMelAutoencoder" in card.text and "held-out log-mel L1" in card.text


def test_train_vae_refuses_a_discriminator_for_it(clips, tmp_path):
    config = tmp_path / "mel.json"
    config.write_text(json.dumps({"_class_name": "CineDubMelAutoencoder", **SMALL}))
    argv = ["--train_data", str(clips), "--vae_config", str(config), "--output_dir", str(tmp_path / "o")]
    with pytest.raises(ValueError, match="--adversarial_weight: a CineDubMelAutoencoder trains without a discrim"):
        _main([*argv, "--max_train_steps", "1", "--adversarial_weight", "0.1"])


def test_train_vae_puts_it_into_a_pipeline_that_then_loads_with_the_universal_vocoder(clips, tmp_path):
    from cinedub_diffusers.pipelines.loading import load_pipeline
    from cinedub_diffusers.testing import tiny_pipeline

    pipeline = tmp_path / "pipe"
    tiny_pipeline(latent_channels=SMALL["latent_channels"]).save_pretrained(pipeline)  # an Oobleck VAE to replace
    config = tmp_path / "mel.json"
    config.write_text(json.dumps({"_class_name": "CineDubMelAutoencoder", **SMALL}))
    argv = ["--train_data", str(clips), "--vae_config", str(config), "--output_dir", str(tmp_path / "vae")]
    assert _main([*argv, "--max_train_steps", "1", "--into_pipeline", str(pipeline), "--overwrite"]) == 0
    index = json.loads((pipeline / "model_index.json").read_text())
    assert index["vae"] == ["cinedub_diffusers", "CineDubMelAutoencoder"]
    assert (
        index["vocoder"] == ["cinedub_diffusers.models.hifigan", "UniversalHifiGan"]
        and not (pipeline / "vocoder").exists()
    )
    pipe = load_pipeline(str(pipeline))
    assert pipe.decodes_mel and type(pipe.vocoder).__name__ == "UniversalHifiGan"
    trained = CineDubMelAutoencoder.from_pretrained(tmp_path / "vae")
    assert all(torch.equal(v, trained.state_dict()[k]) for k, v in pipe.vae.state_dict().items())
    with torch.no_grad():
        audio = pipe.decode_latents(torch.randn(1, SMALL["latent_channels"], 7))
    assert audio.shape == (1, 1, 7 * 640) and torch.isfinite(audio).all()
