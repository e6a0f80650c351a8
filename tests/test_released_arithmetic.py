"""The released model's length, frame-index and time arithmetic, input by input, dtype included.

Each test holds one of our computations against an independent transcription of the authors' rule, over every input
that matters: frame counts 1..250, durations on the 0.01 s grid up to the 10 s window (moviepy reports durations to
1/100 s), mask ranges on that grid, reference lengths around every budget boundary. The transcriptions follow
dalision/cinedub_infer at c2914cd and dalision/cinedub_eval at 2ceb608; each names the function it follows. A rule
where our code still departs from the released one is marked `xfail(strict=True)`, its reason saying where and by how
much.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from _helpers import FIXTURES, FIXTURES_10S
from cinedub_diffusers import CineDubTransformer1DModel
from cinedub_diffusers.conversion import diffusers_configs
from cinedub_diffusers.media import load_audio, read_frames
from cinedub_diffusers.models.transformers.conditioning_cinedub import zero_time_ranges
from cinedub_diffusers.reference_audio import (
    load_reference,
    pack_multi,
    pack_single,
    resample_as_released,
    resampled_length,
)
from cinedub_diffusers.testing import make_test_video
from cinedub_diffusers.validation import snap_mask_ranges
from cinedub_diffusers.video_processor import synchformer_pixel_values

SAMPLE_RATE = 16000  # model_config.json sample_rate
GRID = [k / 100 for k in range(1, 1001)]  # clip durations 0.01 .. 10.00 s

# ----------------------------------------------------------------------------------------------------------------------
# Transcriptions of the released rules (our own code, written from reading the released files)
# ----------------------------------------------------------------------------------------------------------------------


def released_frame_count(duration: float, fps: float) -> int:
    """conditioners.py `PostProcessConditioner._read_video_with_torio`: ticks i / fps for i < int(duration * fps),
    stopping at the first tick at or past the duration (fps is 8.0 for CLIP, 25.0 for the Synchformer)."""
    count = 0
    for i in range(int(duration * fps)):
        if i / fps >= duration:
            break
        count += 1
    return count


def released_clip_tokens(rows: list[torch.Tensor], mask_token: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
    """conditioners.py `PostProcessConditioner.forward` for clip_feature (8 per second, 10 s, learnable mask,
    absolute positions): pad the batch to its longest row; inside each row's own length an all-zero frame becomes the
    mask token; zero-pad or cut to int(max_duration * frame_per_second); add emb(arange) * dim ** -0.5."""
    lengths = [row.shape[0] for row in rows]
    batch = torch.zeros(len(rows), max(lengths), rows[0].shape[1])
    for i, row in enumerate(rows):
        batch[i, : lengths[i]] = row
    all_zero = (batch == 0).all(dim=-1)
    for i, length in enumerate(lengths):
        hit = all_zero[i, :length]
        if hit.any():
            batch[i, :length][hit] = mask_token
    window = positions.shape[0]
    batch = F.pad(batch, (0, 0, 0, window - batch.shape[1])) if batch.shape[1] < window else batch[:, :window]
    return batch + positions[torch.arange(window)] * batch.shape[-1] ** -0.5


def released_seconds_tokens(values, weights: torch.Tensor, linear: torch.nn.Linear, low=0, high=512) -> torch.Tensor:
    """conditioners.py `NumberConditioner.forward` + adp.py `NumberEmbedder` (`TimePositionalEmbedding`): the floats
    become a float32 tensor, are clamped, normalised as (x - min) / (max - min), cast to the embedder's dtype, then
    [x, sin(x w 2 pi), cos(x w 2 pi)] (multiplied left to right) and the linear layer, `[B, 1, D]`."""
    floats = torch.tensor([float(x) for x in values])
    normalised = ((floats.clamp(low, high) - low) / (high - low)).to(weights.dtype)
    x = normalised.unsqueeze(-1)
    freqs = x * weights.unsqueeze(0) * 2 * math.pi
    features = torch.cat((x, torch.cat((freqs.sin(), freqs.cos()), dim=-1)), dim=-1)
    return linear(features).unsqueeze(1)


def released_snap(ranges, sync_fps: int = 24, block_frames: int = 8, expand: int = 1) -> list[list[float]]:
    """inference.py `snap_mask_ranges_to_sync_blocks`: blocks of 8/24 s, floor of the start and ceil of the end in
    blocks, widened by one block each side (the start not below block 0), back to seconds."""
    block = block_frames / sync_fps
    snapped = []
    for start, end in ranges:
        first = max(0, int(math.floor(start / block)) - expand)
        last = int(math.ceil(end / block)) + expand
        snapped.append([first * block, last * block])
    return snapped


def released_zeroed_frames(num_frames: int, ranges, fps: int) -> set[int]:
    """conditioners.py `PostProcessConditioner.forward` step 0.5: frames [max(0, floor(s * fps)), min(ceil(e * fps),
    T)) of each range are zeroed (then become the mask token), at the conditioner's own frame_per_second."""
    zeroed: set[int] = set()
    for start, end in ranges:
        first = max(0, int(math.floor(start * fps)))
        last = min(int(math.ceil(end * fps)), num_frames)
        if first < last:
            zeroed.update(range(first, last))
    return zeroed


def _budget_blocks(seconds: float) -> int:
    return int(seconds * SAMPLE_RATE / 640) * 640  # inference.py `_AP_FIXED_SAMPLES`, `_AP_PER_SPK_MAX`, `_AP_HALF`


def released_budget(lengths: list[int]) -> list[int]:
    """inference.py `_allocate_multi_budget`."""
    total, cap, half = _budget_blocks(3.0), _budget_blocks(2.0), _budget_blocks(1.5)
    if len(lengths) == 1:
        return [min(lengths[0], total)]
    caps = [min(n, cap) for n in lengths]
    if caps[0] >= half and caps[1] >= half:
        return [half, half]
    if caps[0] + caps[1] <= total:
        return caps
    small = 0 if caps[0] <= caps[1] else 1
    budget = [0, 0]
    budget[small] = caps[small]
    budget[1 - small] = min(caps[1 - small], total - caps[small])
    return budget


def released_reference_clip(wave: torch.Tensor, start: float | None = None, end: float | None = None) -> torch.Tensor:
    """inference.py `_load_one_ref_clip` after loading: peak-normalise the whole file in float32, then cut to
    [max(0, int(start * 16000)), int(end * 16000))."""
    wave = wave / (wave.abs().max() + 1e-8)
    if start is not None:
        wave = wave[max(0, int(float(start) * SAMPLE_RATE)) : int(float(end) * SAMPLE_RATE)]
    return wave


def released_multi_prompt(clips: list[torch.Tensor]) -> torch.Tensor:
    """inference.py `_load_multi_audio_prompt_tensor` on loaded clips: the first two, each its budget floored to
    640 samples (and at most its length) from the start, concatenated, zero-padded or cut to 48000."""
    clips = clips[:2]
    total = _budget_blocks(3.0)
    pieces = []
    for clip, budget in zip(clips, released_budget([len(c) for c in clips])):
        take = min(budget // 640 * 640, len(clip))
        if take > 0:
            pieces.append(clip[:take])
    joined = torch.cat(pieces) if pieces else torch.zeros(0)
    return F.pad(joined, (0, total - len(joined))) if len(joined) < total else joined[:total]


def released_single_prompt(wave: torch.Tensor) -> torch.Tensor:
    """inference.py `_load_audio_prompt_tensor` after loading: peak-normalise, first 48000 samples, zero-pad."""
    wave = wave / (wave.abs().max() + 1e-8)
    total = _budget_blocks(3.0)
    return wave[:total] if len(wave) >= total else F.pad(wave, (0, total - len(wave)))


def released_segment_count(frames: int) -> int:
    """conditioners.py `PostProcessConditioner._encode_video_with_sync`: 16-frame segments with a stride of 8."""
    return 0 if frames < 16 else (frames - 16) // 8 + 1


def released_eval_length(duration: float, window_samples: int) -> int:
    """cinedub_eval utils.py `load_audio_16k` (and the same cut in eval_mcd.py, eval_syncformer.py): the generated
    10 s wav is cut to its first int(dur * 16000) samples when that is shorter."""
    n = int(duration * SAMPLE_RATE)
    return n if n < window_samples else window_samples


# ----------------------------------------------------------------------------------------------------------------------
# Fixtures
# ----------------------------------------------------------------------------------------------------------------------


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def model() -> CineDubTransformer1DModel:
    """A small transformer at the released window (80 CLIP frames, 250 latent frames) with visible mask tokens."""
    torch.manual_seed(0)
    model = CineDubTransformer1DModel(
        in_channels=4,
        embed_dim=64,
        num_layers=1,
        num_attention_heads=1,
        cond_dim=32,
        audio_prompt_embed_dim=8,
        audio_prompt_max_length=4,
        transcript_embed_dim=8,
        transcript_max_length=4,
        clip_embed_dim=32,
        clip_max_frames=80,
        sync_embed_dim=12,
        sample_frames=250,
    ).eval()
    with torch.no_grad():  # zero-initialised: give the mask tokens values a comparison can see
        model.condition_embedder.clip_mask_token.normal_()
        model.condition_embedder.sync_mask_token.normal_()
    return model


@pytest.fixture
def window_stand_ins(pipe, monkeypatch) -> int:
    """Replace the DiT by zeros and the VAE decoder by the sample index (1-based), so a run is only arithmetic and
    the output shows which window samples were kept. Returns the window's length in samples."""
    hop = math.prod(pipe.vae.config.downsampling_ratios)

    def decode(latents):
        ramp = torch.arange(1, latents.shape[-1] * hop + 1, dtype=torch.float32)
        return SimpleNamespace(sample=ramp.expand(latents.shape[0], 1, -1).clone())

    monkeypatch.setattr(pipe.vae, "decode", decode)

    def zeros(hidden_states, *args, **kwargs):
        return SimpleNamespace(sample=torch.zeros_like(hidden_states))

    monkeypatch.setattr(pipe.transformer, "forward", zeros)
    return pipe.transformer.config.sample_frames * hop


def _run(pipe, durations: list[float], **kwargs):
    """One v2a call on precomputed features (8 CLIP frames, 24 Synchformer tokens per row), one step, no CFG."""
    rows = len(durations)
    cfg = pipe.transformer.config
    return pipe(
        clip_embeds=[torch.ones(8, cfg.clip_embed_dim)] * rows,
        sync_embeds=[torch.ones(24, cfg.sync_embed_dim)] * rows,
        audio_prompt_embeds=torch.zeros(rows, 4, cfg.audio_prompt_embed_dim),
        task="v2a",
        duration=durations,
        guidance_scale=1.0,
        num_inference_steps=1,
        **kwargs,
    )


def _kept_samples(out) -> list[int]:
    """Samples each row keeps: the output's `audio_lengths` where it reports them, else each row's own length."""
    lengths = getattr(out, "audio_lengths", None)
    return list(lengths) if lengths is not None else [row.shape[-1] for row in out.audios]


# ----------------------------------------------------------------------------------------------------------------------
# CLIP frame count
# ----------------------------------------------------------------------------------------------------------------------


def test_clip_and_synchformer_frame_counts_on_the_grid_match_the_released_reader(tmp_path):
    # Only the count is checked, so a 1 frame-per-second video does: few frames to decode. int(d * fps) can only come
    # out differently where d * fps is a whole number: every such grid duration (d = k / 100 with k a multiple of 25
    # at 8/s, of 4 at 25/s), and a sample of the rest. Below 1/8 s the released reader gets no CLIP frame at all and
    # fails the batch ("Failed to read video").
    video = make_test_video(tmp_path / "ten_seconds.mp4", seconds=10.0, fps=1, size=(16, 16), audio=False)
    grid = [k / 100 for k in range(13, 1001) if k % 25 == 0 or k % 4 == 0 or k % 7 == 3]
    assert len(grid) > 350 and 1.16 in grid  # 1.16 * 25 = 28.999999999999996: 28 frames, not 29
    for duration in grid:
        frames = read_frames(video, rates=(8, 25), duration=duration)
        assert len(frames[8]) == released_frame_count(duration, 8.0), duration
        assert len(frames[25]) == released_frame_count(duration, 25.0), duration


def test_clip_tokens_for_every_length_1_to_250_match_the_released_conditioner(model):
    embedder = model.condition_embedder
    generator = torch.Generator().manual_seed(0)

    def frames(length: int) -> torch.Tensor:
        x = torch.randn(length, 32, generator=generator)
        x[2::5] = 0  # masked (all-zero) frames, before and past the 80-frame window
        return x

    with torch.no_grad():
        for length in range(1, 251):
            rows = [frames(length), frames((length * 37) % 250 + 1)]  # padded to the longer row as released
            ours = model.embed_conditions(
                clip_embeds=rows, sync_embeds=[torch.ones(24, 12)] * 2, seconds_total=[1.0, 1.0]
            ).audio_context[:, : model.config.clip_max_frames]
            expected = released_clip_tokens(rows, embedder.clip_mask_token, embedder.clip_pos_embed.weight)
            assert torch.equal(ours, expected), length


@pytest.mark.parametrize("fixture", [FIXTURES, FIXTURES_10S], ids=["official_tiny", "official_10s"])
def test_window_lengths_of_the_converted_config_follow_the_released_config(fixture: Path):
    config = json.loads((fixture / "model_config.json").read_text())
    conditioners = {c["id"]: c["config"] for c in config["model"]["conditioning"]["configs"]}
    clip, sync = conditioners["clip_feature"], conditioners["sync_feature"]
    transformer, vae = diffusers_configs(config, audio_prompt_embed_dim=8, transcript_embed_dim=8)
    # PostProcessConditioner step 3 (no target rate for CLIP) and its position table length
    assert transformer["clip_max_frames"] == int(clip["max_duration"] * clip["frame_per_second"])
    # generate_diffusion_cond: latent length = sample_size // downsampling_ratio, whatever the clip's duration
    latent_frames = config["sample_size"] // config["model"]["pretransform"]["config"]["downsampling_ratio"]
    assert transformer["sample_frames"] == latent_frames == int(sync["max_duration"] * sync["target_per_second"])
    assert transformer["sync_frame_rate"] == sync["frame_per_second"]
    assert transformer["latent_frame_rate"] == sync["target_per_second"]
    assert transformer["seconds_max"] == conditioners["seconds_total"]["max_val"]
    assert math.prod(vae["downsampling_ratios"]) * latent_frames == config["sample_size"]


# ----------------------------------------------------------------------------------------------------------------------
# Mask ranges
# ----------------------------------------------------------------------------------------------------------------------

STARTS = [k / 100 for k in range(0, 1001)]
WIDTHS = [0.01, 0.2, 1 / 3, 1.0, 3.7]
RANGES = [(s, s + w) for s in STARTS for w in WIDTHS] + [(0, 1), (1, 3), (3, 10), (1 / 3, 2 / 3), (4.0, 4.0)]


def test_mask_range_snapping_matches_the_released_rule_on_the_grid():
    ours = snap_mask_ranges(RANGES)
    assert [list(r) for r in ours] == released_snap(RANGES)  # the same floats, bit for bit


@pytest.mark.parametrize(("fps", "num_frames"), [(8, 80), (8, 17), (24, 240), (24, 50)])
def test_snapped_ranges_zero_the_released_frames(fps: int, num_frames: int):
    for snapped in released_snap(RANGES):
        zeroed = zero_time_ranges(torch.ones(num_frames, 1), [snapped], fps)
        ours = set(torch.nonzero(zeroed[:, 0] == 0).flatten().tolist())
        assert ours == released_zeroed_frames(num_frames, [snapped], fps), (snapped, fps, num_frames)


def test_an_unsnapped_range_before_zero_zeroes_from_the_first_frame():
    zeroed = zero_time_ranges(torch.ones(80, 1), [(-0.01, 1.0)], 8)
    assert set(torch.nonzero(zeroed[:, 0] == 0).flatten().tolist()) == released_zeroed_frames(80, [(-0.01, 1.0)], 8)


# ----------------------------------------------------------------------------------------------------------------------
# Seconds embedding
# ----------------------------------------------------------------------------------------------------------------------

SECONDS = [k / 100 for k in range(0, 1001)] + [-5.0, -0.01, 10.5, 100.25, 511.99, 512.0, 512.01, 1000.0, 1e9]


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_seconds_embedding_is_the_released_number_conditioner_bit_for_bit(model, dtype):
    embedder = copy.deepcopy(model.condition_embedder.seconds_total_embedder).to(dtype)
    with torch.no_grad():
        expected = released_seconds_tokens(SECONDS, embedder.fourier_weights, embedder.proj)
        for seconds in (torch.tensor(SECONDS), torch.tensor(SECONDS, dtype=torch.float64), np.array(SECONDS)):
            ours = embedder(torch.as_tensor(seconds, dtype=torch.float32))
            assert ours.dtype == dtype and torch.equal(ours, expected)


def test_seconds_tokens_of_embed_conditions_are_the_released_ones(model):
    embedder = model.condition_embedder
    rows = len(SECONDS)
    with torch.no_grad():
        conditions = model.embed_conditions(
            clip_embeds=torch.ones(rows, 8, 32), sync_embeds=torch.ones(rows, 24, 12), seconds_total=SECONDS
        )
        start = released_seconds_tokens(
            [0.0] * rows, embedder.seconds_start_embedder.fourier_weights, embedder.seconds_start_embedder.proj
        )
        total = released_seconds_tokens(
            SECONDS, embedder.seconds_total_embedder.fourier_weights, embedder.seconds_total_embedder.proj
        )
    assert torch.equal(conditions.audio_context[:, -2:], torch.cat([start, total], dim=1))
    assert torch.equal(conditions.global_embeds, torch.cat([start, total], dim=-1)[:, 0])


# ----------------------------------------------------------------------------------------------------------------------
# Reference packing
# ----------------------------------------------------------------------------------------------------------------------

LENGTHS = [
    1,
    639,
    640,
    641,
    12345,
    23039,
    23040,
    23679,
    23680,
    23681,
    23999,
    24000,
    24001,
    24319,
    24320,
    24321,
    24960,
    31999,
    32000,
    32001,
    40000,
    47999,
    48000,
    48001,
    60000,
]


def _wave(length: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.7, 0.7, length).astype(np.float32)


def test_two_speaker_packing_for_every_pair_of_boundary_lengths_matches_the_released_budget():
    waves = {n: _wave(n, n) for n in LENGTHS}
    for a in LENGTHS:
        for b in LENGTHS:
            expected = released_multi_prompt([released_reference_clip(torch.from_numpy(waves[n])) for n in (a, b)])
            np.testing.assert_array_equal(pack_multi([waves[a], waves[b]]), expected.numpy(), err_msg=f"{a}, {b}")


def test_the_even_split_is_23680_samples_as_released():
    packed = pack_multi([_wave(23680, 1), _wave(30000, 2)])  # 24000 would give the second speaker 24320
    assert np.count_nonzero(packed[23680:]) == 23680 and not packed[47360:].any()


def test_one_speaker_and_a_third_speaker_follow_the_released_rule():
    for n in LENGTHS:
        wave = torch.from_numpy(_wave(n, n))
        expected = released_multi_prompt([released_reference_clip(wave)]).numpy()
        np.testing.assert_array_equal(pack_multi([wave.numpy()]), expected)
        np.testing.assert_array_equal(pack_single(wave.numpy()), released_single_prompt(wave).numpy())
    three = [_wave(n, n) for n in (30000, 20000, 40000)]
    expected = released_multi_prompt([released_reference_clip(torch.from_numpy(w)) for w in three])
    np.testing.assert_array_equal(pack_multi(three), expected.numpy())


def test_cut_ranges_on_the_grid_take_the_released_samples():
    wave = _wave(64000, 7)  # 4 s
    for k in range(-50, 301, 3):
        start = k / 100  # -0.5 .. 3.0 s: a start before 0 is taken from the first sample
        for end in (start + 0.01, start + 1.5, 5.0):
            clips = [
                released_reference_clip(torch.from_numpy(wave), start, end),
                released_reference_clip(torch.from_numpy(wave[::-1].copy()), 0.25, 2.0),
            ]
            ours = pack_multi([(wave, start, end), (wave[::-1].copy(), 0.25, 2.0)])
            np.testing.assert_array_equal(ours, released_multi_prompt(clips).numpy(), err_msg=f"{start}, {end}")


def released_resampled_length(length: int, source_rate: int, target_rate: int = SAMPLE_RATE) -> int:
    """torchaudio `functional._apply_sinc_resample_kernel` (called by inference.py `_load_one_ref_clip` and
    `_load_audio_prompt_tensor` when a file is not 16 kHz): `torch.ceil(torch.as_tensor(new * n / orig)).long()` on
    the gcd-reduced rates; `torch.as_tensor` of a Python float is float32."""
    common = math.gcd(source_rate, target_rate)
    new, orig = target_rate // common, source_rate // common
    return int(torch.ceil(torch.as_tensor(new * length / orig)).long())


def windowed_sinc(x: np.ndarray, source_rate: int, target_rate: int, length: int) -> np.ndarray:
    """The interpolation torchaudio's default resampler computes, summed directly in float64: with s, t the reduced
    rates and c = 0.99 min(s, t), y[j] = c / s * sum_i x[i] sinc(u) cos(pi u / 12)^2 over |u| <= 6,
    u = c (i / s - j / t). (The released resampler builds its filter in float32: u is off by up to ~1e-4.)"""
    common = math.gcd(source_rate, target_rate)
    s, t = source_rate // common, target_rate // common
    c = 0.99 * min(s, t)
    j = np.arange(length)[:, None]
    reach = math.ceil(6 * s / c) + 1  # every input sample with |u| <= 6 lies within `reach` of j * s / t
    i = (j * s) // t + np.arange(-reach, reach + 1)[None, :]
    u = c * (i / s - j / t)
    near = (i >= 0) & (i < len(x)) & (np.abs(u) <= 6)
    samples = np.where(near, x[np.clip(i, 0, len(x) - 1)], 0.0)
    return c / s * np.sum(samples * np.sinc(u) * np.cos(np.pi * u / 12) ** 2, axis=1)


RATES = [8000, 11025, 12000, 22050, 24000, 32000, 44100, 48000, 96000]


def test_resampled_reference_lengths_follow_the_released_float32_ceiling():
    for rate in RATES:
        lengths = list(range(1, 200)) + [200101]  # 200101 at 44.1 kHz: 72599.0023 rounds to 72599.0 in float32
        for budget in (640, 23680, 24000, 32000, 48000):  # source lengths landing on and beside every budget
            first = budget * rate // SAMPLE_RATE
            lengths += list(range(first - 4, first + 5))
        for n in lengths:
            assert resampled_length(n, rate) == released_resampled_length(n, rate), (rate, n)
    assert resampled_length(200101, 44100) == 72599 == math.ceil(160 * 200101 / 441) - 1
    for rate in RATES:  # and what the resampler returns is that many samples
        for n in (1, 2, 3, 441, 1000, 4097):
            assert resample_as_released(torch.zeros(2, n), rate).shape == (2, released_resampled_length(n, rate))


@pytest.mark.parametrize("rate", [8000, 22050, 44100, 48000])
def test_reference_resampling_is_the_released_windowed_sinc(rate: int):
    x = np.random.default_rng(rate).uniform(-0.8, 0.8, 1500).astype(np.float32)
    ours = resample_as_released(torch.from_numpy(x)[None], rate)[0].numpy()
    expected = windowed_sinc(x.astype(np.float64), rate, SAMPLE_RATE, released_resampled_length(len(x), rate))
    np.testing.assert_allclose(ours, expected, rtol=0, atol=1e-4)  # a 1% wrong cut-off is off by ~1e-2


def test_a_48khz_stereo_reference_packs_to_the_released_lengths(tmp_path):
    import soundfile as sf

    # 71038 samples at 48 kHz come out as ceil(71038 / 3) = 23680 samples at 16 kHz, the even split exactly: one
    # sample fewer (libswresample gives 23679) would floor to 23040 and drop a latent frame of the voice
    left, right = _wave(71038, 1), _wave(71038, 2)
    sf.write(tmp_path / "a.wav", np.stack([left, right], axis=1), 48000, subtype="FLOAT")
    sf.write(tmp_path / "b.wav", _wave(30000, 3), 16000, subtype="FLOAT")
    mono = (
        windowed_sinc(left.astype(np.float64), 48000, SAMPLE_RATE, 23680)
        + windowed_sinc(right.astype(np.float64), 48000, SAMPLE_RATE, 23680)
    ) / 2
    assert len(load_reference(tmp_path / "a.wav")) == 23680
    np.testing.assert_allclose(load_reference(tmp_path / "a.wav"), mono, rtol=0, atol=1e-4)
    packed = pack_multi([str(tmp_path / "a.wav"), str(tmp_path / "b.wav")])
    np.testing.assert_allclose(packed[:23680], mono / np.abs(mono).max(), rtol=0, atol=2e-4)
    b = _wave(30000, 3)
    np.testing.assert_array_equal(packed[23680:47360], (b / (np.abs(b).max() + np.float32(1e-8)))[:23680])
    assert not packed[47360:].any()


def test_a_reference_soundfile_cannot_read_is_decoded_at_its_own_rate(tmp_path):
    video = make_test_video(tmp_path / "voice.mp4", seconds=1.0, size=(16, 16))  # AAC at 16 kHz inside an mp4
    np.testing.assert_array_equal(load_reference(video), load_audio(video))


# ----------------------------------------------------------------------------------------------------------------------
# The window: latent length, output trimming, clips shorter than 10 s
# ----------------------------------------------------------------------------------------------------------------------


def test_latent_length_is_the_whole_window_for_every_duration(pipe, window_stand_ins):
    latents = _run(pipe, GRID[::10] + [10.0], output_type="latent").audios
    assert latents.shape == (len(GRID[::10]) + 1, pipe.transformer.config.in_channels, 250)  # 160000 // 640
    assert window_stand_ins == 160000 and pipe.window_seconds == 10.0  # sample_size; _MAX_SECONDS_TOTAL


def test_trimmed_output_is_the_start_of_the_window_within_a_sample_of_the_released_cut(pipe, window_stand_ins):
    durations = GRID[::4]  # 0.01, 0.05, ..., 9.97 s (2.01 s among them)
    out = _run(pipe, durations, output_type="pt")
    kept = _kept_samples(out)
    assert max(abs(n - released_eval_length(d, window_stand_ins)) for n, d in zip(kept, durations)) <= 1
    for row, n in zip(out.audios, kept):  # the first n samples of the window, and nothing (or zeros) after them
        row = row.reshape(-1)
        assert torch.equal(row[:n], torch.arange(1, n + 1, dtype=torch.float32)) and not row[n:].any()


def test_trimmed_length_is_the_released_eval_cut_for_every_grid_duration(pipe, window_stand_ins):
    for chunk in range(0, len(GRID), 250):
        durations = GRID[chunk : chunk + 250]
        kept = _kept_samples(_run(pipe, durations, output_type="pt"))
        assert kept == [released_eval_length(d, window_stand_ins) for d in durations]


def test_synchformer_segments_for_every_frame_count_match_the_released_rule():
    for frames in range(1, 251):
        video = np.zeros((frames, 4, 4, 3), np.uint8)
        if released_segment_count(frames) == 0:  # no sync token at all: the released batch of one raises too
            with pytest.raises(ValueError, match="shorter than one Synchformer segment"):
                synchformer_pixel_values(video, size=4)
        else:
            assert synchformer_pixel_values(video, size=4).shape[0] == released_segment_count(frames)


def _feature_lengths(pipe, monkeypatch, **kwargs) -> dict[str, list]:
    """Frames of CLIP and Synchformer features that reach the conditioners in one run on a video (and the float32
    seconds_total they get)."""
    seen: dict[str, list] = {}
    embed = pipe.transformer.embed_conditions

    def spy(**inputs):
        seen["clip"] = [len(c) for c in inputs["clip_embeds"]]
        seen["sync"] = [len(s) for s in inputs["sync_embeds"]]
        seen["seconds_total"] = torch.as_tensor(inputs["seconds_total"], dtype=torch.float32).reshape(-1).tolist()
        return embed(**inputs)

    monkeypatch.setattr(pipe.transformer, "embed_conditions", spy)
    pipe(audio_prompt="Rain.", num_inference_steps=1, guidance_scale=1.0, **kwargs)
    return seen


@pytest.fixture(scope="module")
def one_second_video(tmp_path_factory) -> str:
    folder = tmp_path_factory.mktemp("media")
    return str(make_test_video(folder / "one_second.mp4", seconds=1.0, fps=25, size=(48, 32), audio=False))


def test_a_clip_shorter_than_the_window_gets_the_released_feature_lengths(
    pipe, window_stand_ins, one_second_video, monkeypatch
):
    # 1.00 s: int(1.0 * 8) = 8 CLIP frames; int(1.0 * 25) = 25 frames at 25/s -> 2 segments -> 16 Synchformer tokens
    lengths = _feature_lengths(pipe, monkeypatch, video=one_second_video)
    assert lengths == {"clip": [8], "sync": [8 * released_segment_count(25)], "seconds_total": [1.0]}


def test_features_cover_the_whole_video_when_duration_is_shorter(pipe, window_stand_ins, one_second_video, monkeypatch):
    lengths = _feature_lengths(pipe, monkeypatch, video=one_second_video, duration=0.9)
    assert lengths["clip"] == [8] and lengths["sync"] == [16]


def test_seconds_total_of_a_video_without_duration_is_ffprobes_format_duration(
    pipe, window_stand_ins, tmp_path, monkeypatch
):
    import av

    video = make_test_video(tmp_path / "24fps.mp4", seconds=25 / 24, fps=24, size=(48, 32), audio=False)
    with av.open(str(video)) as container:
        probed = float(f"{container.duration / 1e6:.6f}")  # ffprobe -show_entries format=duration: 1.041667
    seen = _feature_lengths(pipe, monkeypatch, video=str(video))
    assert seen["seconds_total"] == torch.tensor([min(probed, 10.0)]).tolist()
