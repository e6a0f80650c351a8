"""training/train_vae.py and its losses and figures: SI-SDR, log-mel distance, multi-resolution STFT."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from diffusers import AutoencoderOobleck
from huggingface_hub import ModelCard

from _helpers import run_training_script, training_script
from cinedub_diffusers.media import write_wav
from cinedub_diffusers.testing import tiny_pipeline
from cinedub_diffusers.training_utils import (
    STFT_RESOLUTIONS,
    mel_distance,
    multi_resolution_stft_loss,
    si_sdr,
    stft_magnitude,
)


def _main(argv: list[str]) -> int:
    module = training_script("train_vae")
    return run_training_script("train_vae", *argv, entry=module.main)


def test_si_sdr_is_scale_invariant_and_reads_the_noise_level():
    generator = torch.Generator().manual_seed(0)
    clean = torch.randn(2, 16000, generator=generator)
    noise = torch.randn(2, 16000, generator=generator)
    assert bool((si_sdr(clean, clean) > 100).all()) and bool((si_sdr(0.3 * clean, clean) > 100).all())
    for snr in (0.0, 10.0, 20.0):
        noisy = clean + noise * (clean.std() / noise.std()) * 10 ** (-snr / 20)
        assert si_sdr(noisy, clean).tolist() == pytest.approx([snr, snr], abs=0.3)


def test_reconstruction_losses_are_zero_only_for_the_same_audio():
    generator = torch.Generator().manual_seed(1)
    wave = torch.randn(2, 8000, generator=generator) * 0.1
    assert float(multi_resolution_stft_loss(wave, wave)) == 0.0
    assert mel_distance(wave, wave, 16000).tolist() == [0.0, 0.0]
    other = wave + 0.05 * torch.randn(2, 8000, generator=generator)
    assert float(multi_resolution_stft_loss(other, wave)) > 0.1
    assert bool((mel_distance(other, wave, 16000) > 0.01).all())
    silent = torch.zeros(2, 8000)  # a silent target is no division by zero
    assert torch.isfinite(multi_resolution_stft_loss(other, silent))


def _our_mr_stft_loss(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The MR-STFT loss train_vae trained on before auraloss computed it: per resolution, spectral convergence over the
    batch + log-magnitude L1 with the magnitudes floored at 1e-7; the mean over resolutions."""
    losses = []
    for n_fft, hop in STFT_RESOLUTIONS:
        p, t = stft_magnitude(prediction, n_fft, hop), stft_magnitude(target, n_fft, hop)
        convergence = torch.linalg.norm(t - p) / torch.linalg.norm(t).clamp_min(1e-7)
        log_l1 = (torch.log(p.clamp_min(1e-7)) - torch.log(t.clamp_min(1e-7))).abs().mean()
        losses.append(convergence + log_l1)
    return torch.stack(losses).mean()


def test_auraloss_computes_the_mr_stft_loss_train_vae_trains_on():
    """`multi_resolution_stft_loss` (auraloss' `MultiResolutionSTFTLoss` at train_vae's resolutions, `eps=1e-14`)
    gives our former loss and its gradient, on 1 s crops (the default `--segment_seconds`) of noise with a zero-padded
    tail (a clip shorter than the crop); at auraloss' default `eps` the loss is another."""
    from auraloss.freq import MultiResolutionSTFTLoss

    generator = torch.Generator().manual_seed(2)
    target = 0.1 * torch.randn(4, 16000, generator=generator)
    target[:, 12000:] = 0.0
    prediction = (target + 0.05 * torch.randn(4, 16000, generator=generator)).requires_grad_(True)
    ours = _our_mr_stft_loss(prediction, target)
    loss = multi_resolution_stft_loss(prediction, target)
    torch.testing.assert_close(loss, ours, rtol=1e-6, atol=0)
    (grad_ours,) = torch.autograd.grad(ours, prediction)
    (grad,) = torch.autograd.grad(loss, prediction)
    torch.testing.assert_close(grad, grad_ours, rtol=1e-4, atol=1e-6 * float(grad_ours.abs().max()))
    sizes = [n_fft for n_fft, _ in STFT_RESOLUTIONS]
    default = MultiResolutionSTFTLoss(fft_sizes=sizes, hop_sizes=[h for _, h in STFT_RESOLUTIONS], win_lengths=sizes)
    assert abs(float(default(prediction[:, None], target[:, None])) - float(ours)) > 0.1 * float(ours)


def test_train_vae_writes_a_vae_its_figures_and_card_and_places_it_into_a_pipeline(clips, tmp_path):
    config = tmp_path / "vae.json"
    config.write_text(json.dumps(dict(tiny_pipeline().vae.config)))
    pipe_dir = tmp_path / "pipe"
    tiny_pipeline().save_pretrained(pipe_dir)
    out = tmp_path / "vae"
    argv = [
        "--train_data",
        str(clips),
        "--output_dir",
        str(out),
        "--vae_config",
        str(config),
        "--max_train_steps",
        "3",
        "--train_batch_size",
        "2",
        "--segment_seconds",
        "0.25",
        "--holdout",
        "2",
        "--learning_rate",
        "1e-3",
        "--into_pipeline",
        str(pipe_dir),
    ]
    with pytest.raises(ValueError, match="--into_pipeline: .*vae exists; pass --overwrite"):
        _main(argv)
    assert _main([*argv, "--overwrite"]) == 0
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3] and all(np.isfinite(r["loss"]) and r["kl"] >= 0 for r in log)
    assert {"stft", "l1", "kl", "lr"} <= set(log[0])
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["holdout"]["clips"] == 2 and np.isfinite(metrics["holdout"]["si_sdr_db"])
    vae = AutoencoderOobleck.from_pretrained(out)
    placed = AutoencoderOobleck.from_pretrained(pipe_dir / "vae")
    assert all(torch.equal(a, b) for a, b in zip(vae.state_dict().values(), placed.state_dict().values()))
    card = ModelCard.load(out / "README.md")
    assert card.data.library_name == "diffusers" and "held-out SI-SDR (dB)" in card.text

    wide = dict(tiny_pipeline().vae.config, decoder_input_channels=8)
    config.write_text(json.dumps(wide))
    with pytest.raises(ValueError, match="transformer takes 4 latent channels but the VAE makes 8"):
        _main([*argv[:3], str(tmp_path / "vae8"), *argv[4:], "--overwrite"])


def test_train_vae_refuses_missing_or_silent_data(tmp_path):
    with pytest.raises(FileNotFoundError, match="--train_data: no such folder or manifest"):
        _main(["--train_data", str(tmp_path / "none"), "--output_dir", str(tmp_path / "o"), "--max_train_steps", "1"])
    (tmp_path / "quiet").mkdir()
    write_wav(tmp_path / "quiet" / "a.wav", np.zeros(4000, np.float32), 16000)
    with pytest.raises(ValueError, match="every audio file .* is silent"):
        _main(["--train_data", str(tmp_path / "quiet"), "--output_dir", str(tmp_path / "o"), "--max_train_steps", "1"])


def test_a_missing_train_data_is_one_error_line_not_a_traceback(tmp_path):
    script = Path(__file__).resolve().parents[1] / "training" / "train_vae.py"
    argv = ["--train_data", str(tmp_path / "none"), "--output_dir", str(tmp_path / "o"), "--max_train_steps", "1"]
    run = subprocess.run([sys.executable, str(script), *argv], capture_output=True, text=True)
    assert run.returncode == 2, run.stderr
    assert run.stderr.strip().splitlines() == [f"error: --train_data: no such folder or manifest: {tmp_path / 'none'}"]


def test_train_vae_resumes_bit_for_bit(clips, tmp_path):
    config = tmp_path / "vae.json"
    config.write_text(json.dumps(dict(tiny_pipeline().vae.config)))
    common = [
        "--train_data",
        str(clips),
        "--vae_config",
        str(config),
        "--train_batch_size",
        "2",
        "--segment_seconds",
        "0.25",
        "--holdout",
        "1",
        "--learning_rate",
        "1e-3",
        "--checkpointing_steps",
        "2",
    ]
    _main([*common, "--output_dir", str(tmp_path / "straight"), "--max_train_steps", "4"])
    _main([*common, "--output_dir", str(tmp_path / "resumed"), "--max_train_steps", "2"])
    _main(
        [
            *common,
            "--output_dir",
            str(tmp_path / "resumed"),
            "--max_train_steps",
            "4",
            "--resume_from_checkpoint",
            "latest",
        ]
    )
    a = AutoencoderOobleck.from_pretrained(tmp_path / "straight").state_dict()
    b = AutoencoderOobleck.from_pretrained(tmp_path / "resumed").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    logs = [(tmp_path / name / "train_log.jsonl").read_text() for name in ("straight", "resumed")]
    assert logs[0] == logs[1] and len(logs[0].splitlines()) == 4


def test_the_optional_adversarial_term_trains_a_discriminator(clips, tmp_path):
    config = tmp_path / "vae.json"
    config.write_text(json.dumps(dict(tiny_pipeline().vae.config)))
    out = tmp_path / "adv"
    _main(
        [
            "--train_data",
            str(clips),
            "--output_dir",
            str(out),
            "--vae_config",
            str(config),
            "--max_train_steps",
            "2",
            "--train_batch_size",
            "2",
            "--segment_seconds",
            "0.25",
            "--holdout",
            "1",
            "--adversarial_weight",
            "0.1",
        ]
    )
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2] and all(np.isfinite(r["adversarial"]) for r in log)


def test_a_vae_with_its_own_encoder_width_trains_goes_into_a_pipeline_and_fine_tunes(clips, tmp_path):
    """`encoder_output_channels` in --vae_config: more latent channels than the encoder's hidden width gives
    (CineDubAutoencoderOobleck); the pipeline's model_index then names that class, and it loads and fine-tunes."""
    from cinedub_diffusers import CineDubAutoencoderOobleck, CineDubPipeline

    base = dict(tiny_pipeline().vae.config)
    config = tmp_path / "vae.json"
    config.write_text(json.dumps({**base, "decoder_input_channels": 12, "encoder_output_channels": 24}))
    pipe_dir = tmp_path / "pipe"
    tiny_pipeline(latent_channels=12).save_pretrained(pipe_dir)
    common = [
        "--train_data",
        str(clips),
        "--max_train_steps",
        "2",
        "--train_batch_size",
        "2",
        "--segment_seconds",
        "0.25",
        "--holdout",
        "1",
        "--learning_rate",
        "1e-3",
        "--into_pipeline",
        str(pipe_dir),
        "--overwrite",
    ]
    assert _main([*common, "--output_dir", str(tmp_path / "vae"), "--vae_config", str(config)]) == 0
    assert json.loads((pipe_dir / "model_index.json").read_text())["vae"] == [
        "cinedub_diffusers",
        "CineDubAutoencoderOobleck",
    ]
    pipe = CineDubPipeline.from_pretrained(pipe_dir)
    assert (
        type(pipe.vae) is CineDubAutoencoderOobleck
        and pipe.vae.config.encoder_hidden_size == base["encoder_hidden_size"]
    )
    latents = pipe.vae.encode(torch.zeros(1, 1, 1280)).latent_dist.mean
    assert latents.shape == (1, 12, 2)
    trained = CineDubAutoencoderOobleck.from_pretrained(tmp_path / "vae").state_dict()
    assert all(torch.equal(trained[k], v) for k, v in pipe.vae.state_dict().items())
    # fine-tuning starts from the pipeline's VAE of that class
    assert (
        _main([*common, "--output_dir", str(tmp_path / "tuned"), "--pretrained_model_name_or_path", str(pipe_dir)]) == 0
    )
    tuned = CineDubPipeline.from_pretrained(pipe_dir).vae
    assert type(tuned) is CineDubAutoencoderOobleck
    assert not all(torch.equal(trained[k], v) for k, v in tuned.state_dict().items())
