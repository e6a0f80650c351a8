"""Gradient checkpointing, LoRA, attention backends, the shared-branch ablation, and save / load."""

from dataclasses import fields, replace

import pytest
import torch
from peft import LoraConfig

from _helpers import TINY_TRANSFORMER
from cinedub_diffusers import CineDubConditions, CineDubTransformer1DModel
from cinedub_diffusers.models.transformers.transformer_cinedub import CineDubAttention, CineDubTransformerBlock
from cinedub_diffusers.testing import golden_conditions

TINY = {**TINY_TRANSFORMER, "embed_dim": 128}  # heads of 64, as released


def _random_conditions(model: CineDubTransformer1DModel, batch: int = 2, reference: bool = True) -> CineDubConditions:
    generator = torch.Generator().manual_seed(0)
    return model.embed_conditions(
        audio_prompt_embeds=torch.randn(batch, 16, 24, generator=generator),
        transcript_embeds=torch.randn(batch, 20, 40, generator=generator),
        clip_embeds=torch.randn(batch, 14, 32, generator=generator),
        sync_embeds=torch.randn(batch, 48, 12, generator=generator),
        seconds_total=torch.full((batch,), 2.0),
        reference_latents=torch.randn(batch, 8, 24, generator=generator) if reference else None,
    )


def _loss_and_grads(model, x, t, conditions):
    model.zero_grad()
    loss = model(x, t, conditions).sample.square().mean()
    loss.backward()
    return loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def test_gradient_checkpointing_gives_the_same_gradients(converted, golden):
    model = CineDubTransformer1DModel.from_config(converted[0].config)
    model.load_state_dict(converted[0].state_dict())
    model.train()
    conditions = golden_conditions(golden, "B")
    x, t = golden["dit.x"], golden["ditB.t1"]
    loss, grads = _loss_and_grads(model, x, t, conditions)
    model.enable_gradient_checkpointing()
    assert model.gradient_checkpointing
    loss_ckpt, grads_ckpt = _loss_and_grads(model, x, t, conditions)
    assert torch.equal(loss, loss_ckpt)
    assert grads.keys() == grads_ckpt.keys() and len(grads) > 50
    for name in grads:
        torch.testing.assert_close(grads_ckpt[name], grads[name], rtol=1e-5, atol=1e-7, msg=name)


def test_lora_attaches_to_attention_projections_and_trains():
    model = CineDubTransformer1DModel(**TINY)
    model.add_adapter(
        LoraConfig(r=4, lora_alpha=4, target_modules=["to_q", "to_k", "to_v", "to_out.0"], init_lora_weights=False)
    )
    lora_layers = {n.rsplit(".lora_A", 1)[0] for n, _ in model.named_parameters() if ".lora_A" in n}
    attentions = [n for n, m in model.named_modules() if isinstance(m, CineDubAttention)]
    assert len(attentions) == 2 * 3  # self, audio cross and transcript cross attention per block
    assert lora_layers == {f"{a}.{p}" for a in attentions for p in ("to_q", "to_k", "to_v", "to_out.0")}
    conditions = _random_conditions(model)
    x, t = torch.randn(2, 8, 50), torch.rand(2)
    with torch.no_grad():
        with_lora = model(x, t, conditions).sample
        model.disable_adapters()
        without = model(x, t, conditions).sample
        model.enable_adapters()
        half = model(x, t, conditions, attention_kwargs={"scale": 0.5}).sample
    assert not torch.allclose(with_lora, without)
    assert not torch.allclose(half, with_lora) and not torch.allclose(half, without)


def test_set_attention_backend_native_keeps_outputs(converted, golden):
    transformer = converted[0]
    conditions = golden_conditions(golden, "A")
    with torch.no_grad():
        before = transformer(golden["dit.x"], golden["ditA.t1"], conditions).sample
        transformer.set_attention_backend("native")
        after = transformer(golden["dit.x"], golden["ditA.t1"], conditions).sample
        transformer.reset_attention_backend()
    torch.testing.assert_close(after, before, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="must be one of"):
        transformer.set_attention_backend("no-such-backend")


def test_block_metadata_for_offload_and_compile():
    model = CineDubTransformer1DModel(**TINY)
    assert model._no_split_modules == model._repeated_blocks == ["CineDubTransformerBlock"]
    assert sum(isinstance(m, CineDubTransformerBlock) for m in model.modules()) == 2
    assert len(model.attn_processors) == 6


def test_shared_branch_ablation_uses_one_cross_attention():
    model = CineDubTransformer1DModel(**TINY, shared_cross_attention=True)
    block = model.transformer_blocks[0]
    assert block.transcript_cross_attn is None and block.transcript_cross_attn_norm is None
    assert sum(isinstance(m, CineDubAttention) for m in model.modules()) == 2 * 2
    assert CineDubTransformer1DModel(**TINY).config.shared_cross_attention is False


def test_transcript_reaches_the_output_in_the_shared_layout():
    model = CineDubTransformer1DModel(**TINY, shared_cross_attention=True).eval()
    conditions = _random_conditions(model, reference=False)
    x, t = torch.randn(2, 8, 50), torch.full((2,), 0.5)
    silent = CineDubConditions(
        **{**conditions.__dict__, "transcript_context": torch.zeros_like(conditions.transcript_context)}
    )
    with torch.no_grad():
        assert not torch.allclose(model(x, t, conditions).sample, model(x, t, silent).sample)


def test_save_and_load_round_trip(tmp_path):
    model = CineDubTransformer1DModel(**TINY).eval()
    model.save_pretrained(tmp_path / "transformer")
    loaded = CineDubTransformer1DModel.from_pretrained(tmp_path / "transformer")
    conditions = _random_conditions(model)
    x, t = torch.randn(2, 8, 50), torch.rand(2)
    with torch.no_grad():
        assert torch.equal(model(x, t, conditions).sample, loaded(x, t, conditions).sample)


def test_conditions_batching_helpers():
    model = CineDubTransformer1DModel(**TINY)
    conditions = _random_conditions(model)
    assert CineDubConditions.cat([conditions, conditions.null()]).batch_size == 4
    assert conditions.repeat_interleave(3).batch_size == 6
    assert conditions.to(torch.float64).audio_context.dtype == torch.float64
    with pytest.raises(ValueError, match="with and without reference latents"):
        CineDubConditions.cat([conditions, _random_conditions(model, reference=False)])


@pytest.mark.parametrize("reference", [True, False])
def test_conditions_select_rows(reference):
    model = CineDubTransformer1DModel(**TINY)
    conditions = CineDubConditions.cat([_random_conditions(model, reference=reference)] * 2)  # 4 rows
    conditions = replace(conditions, audio_context=conditions.audio_context + torch.arange(4.0)[:, None, None])
    for rows in ([3, 0], torch.tensor([3, 0]), torch.tensor([False, True, False, True])):
        expected = [3, 0] if not (isinstance(rows, torch.Tensor) and rows.dtype == torch.bool) else [1, 3]
        selected = conditions.select(rows)
        assert selected.batch_size == 2
        for field in fields(conditions):
            value = getattr(conditions, field.name)
            if value is None:
                assert getattr(selected, field.name) is None
            else:
                assert torch.equal(getattr(selected, field.name), value[expected]), field.name
    assert conditions.select([]).batch_size == 0
    with pytest.raises(ValueError, match="bool row mask"):
        conditions.select(torch.tensor([True, False]))
