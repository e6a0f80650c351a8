"""The DiT forward reproduces the released model: conditional, CFG-null and CFG-combined, at each recorded t."""

import pytest
import torch

from _helpers import assert_parity
from cinedub_diffusers import CineDubConditions
from cinedub_diffusers.testing import embed_golden_case, golden_conditions

CFG_SCALE = 7.0


@pytest.mark.parametrize("case", ["A", "B"])
@pytest.mark.parametrize("step", [0, 1, 2])
def test_dit_forward_matches_released_model(converted, golden, case, step):
    transformer, _ = converted
    x, t = golden["dit.x"], golden[f"dit{case}.t{step}"]
    conditions = golden_conditions(golden, case)
    prefix = f"dit{case}.t{step}"
    with torch.no_grad():
        v_cond = transformer(x, t, conditions, return_dict=False)[0]
        batched = transformer(
            torch.cat([x, x]), torch.cat([t, t]), CineDubConditions.cat([conditions, conditions.null()])
        ).sample
    v_cond_batched, v_uncond_batched = batched.chunk(2)
    assert_parity(f"{prefix}.v_cond", v_cond, golden[f"{prefix}.v_cond"])
    assert_parity(f"{prefix}.v_cond_batched", v_cond_batched, golden[f"{prefix}.v_cond_batched"])
    assert_parity(f"{prefix}.v_uncond_batched", v_uncond_batched, golden[f"{prefix}.v_uncond_batched"])
    v_cfg = v_uncond_batched + (v_cond_batched - v_uncond_batched) * CFG_SCALE
    assert_parity(f"{prefix}.v_cfg7", v_cfg, golden[f"{prefix}.v_cfg7"])


@pytest.mark.parametrize("case", ["A", "B"])
def test_residual_stream_after_each_block_matches(converted, golden, case):
    transformer, _ = converted
    hidden = []
    hooks = [
        block.register_forward_hook(lambda module, args, output: hidden.append(output))
        for block in transformer.transformer_blocks
    ]
    try:
        with torch.no_grad():
            transformer(golden["dit.x"], golden[f"dit{case}.t1"], golden_conditions(golden, case))
    finally:
        for hook in hooks:
            hook.remove()
    for i, state in enumerate(hidden):
        assert_parity(f"dit{case}.t1.hidden_layer{i}", state, golden[f"dit{case}.t1.hidden_layer{i}"])


def test_conditioner_to_dit_chain_matches_from_raw_inputs(converted, golden, golden_meta):
    """Raw encoder outputs -> embed_conditions -> DiT, end to end (case B, with the reference latents)."""
    transformer, _ = converted
    with torch.no_grad():
        conditions = embed_golden_case(
            transformer, golden, golden_meta, "B", reference_latents=golden["condB.audio_prompt"]
        )
        v = transformer(golden["dit.x"], golden["ditB.t1"], conditions).sample
    assert_parity("ditB.t1.v_cond (from raw inputs)", v, golden["ditB.t1.v_cond"])


def test_sync_length_must_equal_latent_length(converted, golden):
    transformer, _ = converted
    with pytest.raises(ValueError, match="sync conditioning has 50 frames"):
        transformer(golden["dit.x"][:, :, :40], golden["ditA.t0"], golden_conditions(golden, "A"))
