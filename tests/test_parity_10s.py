"""At the released 10 s window (250 latent frames, 240 Synchformer tokens, 80 CLIP frames) the converted model
reproduces the authors' conditioners and DiT call (fixture `official_10s`, one V2SA request with a reference voice)."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from _helpers import FIXTURES_10S, assert_parity
from cinedub_diffusers import CineDubConditions
from cinedub_diffusers.conversion import convert_state_dict, load_checkpoint
from cinedub_diffusers.models.transformers.conditioning_cinedub import released_resampled_length

CFG_SCALE = 7.0


@pytest.fixture(scope="module")
def bench() -> dict[str, torch.Tensor]:
    return load_file(str(FIXTURES_10S / "bench_inputs.safetensors"))


@pytest.fixture(scope="module")
def transformer_10s():
    meta = json.loads((FIXTURES_10S / "bench_meta.json").read_text())["params"]
    config = json.loads((FIXTURES_10S / "model_config.json").read_text())
    transformer, _ = convert_state_dict(
        load_checkpoint(FIXTURES_10S / "official.ckpt"),
        config,
        audio_prompt_embed_dim=meta["t5_dim"],
        transcript_embed_dim=meta["gemma_hidden"],
    )
    return transformer.eval()


@pytest.fixture(scope="module")
def conditions_10s(transformer_10s, bench) -> CineDubConditions:
    with torch.no_grad():
        return transformer_10s.embed_conditions(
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


def test_embed_conditions_matches_released_conditioners_at_10s(transformer_10s, conditions_10s, bench):
    clip_frames = transformer_10s.config.clip_max_frames
    prompt_length = transformer_10s.config.audio_prompt_max_length
    context = conditions_10s.audio_context
    assert_parity("10s.cond.clip_feature", context[:, :clip_frames], bench["cond.clip_feature"])
    assert_parity(
        "10s.cond.text_prompt", context[:, clip_frames : clip_frames + prompt_length], bench["cond.text_prompt"]
    )
    assert_parity("10s.cond.seconds_total", context[:, -1:], bench["cond.seconds_total"])
    assert_parity("10s.cond.trans_cap", conditions_10s.transcript_context, bench["cond.trans_cap"])
    assert_parity("10s.cond.sync_feature", conditions_10s.sync_embeds, bench["cond.sync_feature"])
    assert_parity("10s.ci.cross_attn_cond", context, bench["ci.cross_attn_cond"])
    assert_parity("10s.ci.global_cond", conditions_10s.global_embeds, bench["ci.global_cond"])


def test_projected_synchformer_sequence_is_249_frames_and_one_zero_frame(transformer_10s, conditions_10s, bench):
    """240 tokens at 24/s resample to 249 frames (the float32 length rule), then one zero frame pads the window to 250
    before the projection, so the last frame is the projection's bias."""
    sync = conditions_10s.sync_embeds  # [1, 250, cond_dim]: the conditioner's projected Synchformer sequence
    assert_parity("10s.cfg_batch.additional_embed[cond]", sync, bench["cfg_batch.additional_embed"][:1])
    bias = transformer_10s.condition_embedder.sync_proj.bias
    assert torch.equal(sync[0, 249], bias)
    assert not torch.allclose(sync[0, 248], bias)


def test_dit_matches_released_model_at_10s_cond_null_and_cfg7(transformer_10s, conditions_10s, bench):
    x, t = bench["dit.x"], bench["dit.t"]
    batch = CineDubConditions.cat([conditions_10s, conditions_10s.null()])
    with torch.no_grad():
        v_cond, v_null = transformer_10s(torch.cat([x, x]), torch.cat([t, t]), batch).sample.chunk(2)
    assert_parity("10s.out.v_cond_batched", v_cond, bench["out.v_cond_batched"], tol=1e-5)
    assert_parity("10s.out.v_uncond_batched", v_null, bench["out.v_uncond_batched"], tol=1e-5)
    assert_parity("10s.out.v_cfg7", v_null + (v_cond - v_null) * CFG_SCALE, bench["out.v_cfg"], tol=1e-5)


def test_cfg_batch_inputs_match_the_released_batched_pass(conditions_10s, bench):
    batch = CineDubConditions.cat([conditions_10s, conditions_10s.null()])
    assert_parity("10s.cfg_batch.cross_attn_cond", batch.audio_context, bench["cfg_batch.cross_attn_cond"])
    assert_parity("10s.cfg_batch.add_cross_attn_cond", batch.transcript_context, bench["cfg_batch.add_cross_attn_cond"])
    assert_parity("10s.cfg_batch.global_embed", batch.global_embeds, bench["cfg_batch.global_embed"])
    assert_parity("10s.cfg_batch.prepend_cond", batch.reference_latents, bench["cfg_batch.prepend_cond"])


@pytest.mark.parametrize(("source_rate", "target_rate"), [(24, 25), (8, 25), (25, 24)])
def test_resampled_length_follows_the_released_float32_rule_for_every_length(source_rate, target_rate):
    """An independent transcription: numpy float32 product of the length and the (double) rate ratio, truncated."""
    for length in range(0, 2001):
        expected = int(np.float32(length) * np.float32(target_rate / source_rate))
        assert released_resampled_length(length, source_rate, target_rate) == expected, length
    if (source_rate, target_rate) == (24, 25):
        assert [released_resampled_length(n, 24, 25) for n in (48, 120, 216, 240)] == [50, 124, 224, 249]
