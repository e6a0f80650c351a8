"""embed_conditions reproduces the released conditioners' outputs from the raw encoder outputs (golden cases A, B)."""

import pytest
import torch

from _helpers import assert_parity
from cinedub_diffusers.testing import embed_golden_case


@pytest.mark.parametrize("case", ["A", "B"])
def test_embed_conditions_matches_released_conditioners(converted, golden, golden_meta, case):
    transformer, _ = converted
    with torch.no_grad():
        conditions = embed_golden_case(transformer, golden, golden_meta, case)
    clip_frames = transformer.config.clip_max_frames
    prompt_length = transformer.config.audio_prompt_max_length
    context = conditions.audio_context
    assert_parity(f"cond{case}.clip_feature", context[:, :clip_frames], golden[f"cond{case}.clip_feature"])
    assert_parity(
        f"cond{case}.text_prompt",
        context[:, clip_frames : clip_frames + prompt_length],
        golden[f"cond{case}.text_prompt"],
    )
    assert_parity(f"cond{case}.seconds_start", context[:, -2:-1], golden[f"cond{case}.seconds_start"])
    assert_parity(f"cond{case}.seconds_total", context[:, -1:], golden[f"cond{case}.seconds_total"])
    assert_parity(f"cond{case}.trans_cap", conditions.transcript_context, golden[f"cond{case}.trans_cap"])
    assert_parity(f"cond{case}.sync_feature", conditions.sync_embeds, golden[f"cond{case}.sync_feature"])
    assert_parity(f"cond{case}.inputs.cross_attn_cond", context, golden[f"cond{case}.inputs.cross_attn_cond"])
    assert_parity(
        f"cond{case}.inputs.add_cross_attn_cond",
        conditions.transcript_context,
        golden[f"cond{case}.inputs.add_cross_attn_cond"],
    )
    assert_parity(f"cond{case}.inputs.global_cond", conditions.global_embeds, golden[f"cond{case}.inputs.global_cond"])
    assert_parity(
        f"cond{case}.inputs.additional_cond", conditions.sync_embeds, golden[f"cond{case}.inputs.additional_cond"]
    )


def test_meta_tokens_fill_every_position_of_null_rows(converted, golden, golden_meta):
    transformer, _ = converted
    with torch.no_grad():
        conditions = embed_golden_case(transformer, golden, golden_meta, "A")
    clip_frames = transformer.config.clip_max_frames
    prompt = conditions.audio_context[1, clip_frames : clip_frames + transformer.config.audio_prompt_max_length]
    embedder = transformer.condition_embedder
    assert torch.equal(prompt, embedder.audio_meta_token[0].expand_as(prompt))
    assert torch.equal(conditions.transcript_context[0], embedder.transcript_meta_token[0].expand(20, -1))


def test_absent_encoder_states_mean_every_row_takes_the_meta_token(converted):
    transformer, _ = converted
    with torch.no_grad():
        conditions = transformer.embed_conditions(
            clip_embeds=torch.randn(2, 10, 32), sync_embeds=torch.randn(2, 30, 12), seconds_total=1.2
        )
    assert torch.equal(
        conditions.transcript_context, transformer.condition_embedder.transcript_meta_token.expand(2, 20, -1)
    )
    assert conditions.audio_context.shape == (2, 16 + 16 + 2, 32)


def test_released_cfg_null_zeroes_all_but_the_global_token(converted, golden, golden_meta):
    transformer, _ = converted
    with torch.no_grad():
        conditions = embed_golden_case(
            transformer, golden, golden_meta, "B", reference_latents=golden["condB.inputs.prepend_cond"]
        )
    null = conditions.null()
    batch = golden["ditB.cfg_batch_inputs.cross_attn_cond"].shape[0] // 2
    for ours, name in [
        (null.audio_context, "cross_attn_cond"),
        (null.transcript_context, "add_cross_attn_cond"),
        (null.sync_embeds, "additional_embed"),
        (null.global_embeds, "global_embed"),
        (null.reference_latents, "prepend_cond"),
    ]:
        assert_parity(f"ditB.cfg_batch_inputs.{name}[null]", ours, golden[f"ditB.cfg_batch_inputs.{name}"][batch:])


def test_wrong_transcript_length_is_a_clear_error(converted):
    transformer, _ = converted
    with pytest.raises(ValueError, match="transcript_embeds"):
        transformer.embed_conditions(
            transcript_embeds=torch.randn(1, 21, 40),
            clip_embeds=torch.randn(1, 4, 32),
            sync_embeds=torch.randn(1, 12, 12),
            seconds_total=1.0,
        )
    with pytest.raises(ValueError, match="seconds_total"):
        transformer.embed_conditions(clip_embeds=torch.randn(1, 4, 32), sync_embeds=torch.randn(1, 12, 12))
