"""The per-call condition cache (`CineDubConditionCache`): outputs equal the uncached forward's, it is refilled when
what it depends on changes (LoRA scale, adapters, fusion, weights, dtype, edited conditions), it is ignored with
gradients, and the diffusers caches, regional compile and group offloading work on it."""

from __future__ import annotations

import pytest
import torch
from diffusers.hooks import FirstBlockCacheConfig, PyramidAttentionBroadcastConfig
from peft import LoraConfig

from _helpers import TINY_TRANSFORMER
from cinedub_diffusers import CineDubConditions, CineDubTransformer1DModel
from cinedub_diffusers.models.transformer_cinedub import CineDubConditionCache
from cinedub_diffusers.testing import relative_error

LORA_TARGETS = ["to_q", "to_k", "to_v", "to_out.0"]


pytestmark = pytest.mark.usefixtures("one_thread")


def _model(**overrides) -> CineDubTransformer1DModel:
    torch.manual_seed(0)
    return CineDubTransformer1DModel.from_config({**TINY_TRANSFORMER, **overrides}).eval()


def _cfg_batch(model: CineDubTransformer1DModel, rows: int = 2, reference: bool = True) -> CineDubConditions:
    """[cond; null] of `rows` rows, the first without a transcript (meta token), the last without a sound prompt."""
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        cond = model.embed_conditions(
            audio_prompt_embeds=torch.randn(rows, 16, 24, generator=g),
            transcript_embeds=torch.randn(rows, 20, 40, generator=g),
            audio_prompt_is_null=torch.arange(rows) == rows - 1,
            transcript_is_null=torch.arange(rows) == 0,
            clip_embeds=torch.randn(rows, 14, 32, generator=g),
            sync_embeds=torch.randn(rows, 48, 12, generator=g),
            seconds_total=torch.full((rows,), 2.0),
            reference_latents=torch.randn(rows, 8, 24, generator=g) if reference else None,
        )
    return CineDubConditions.cat([cond, cond.null()])


def _inputs(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 8, 50, generator=g), torch.rand(batch, generator=g)


@torch.no_grad()
@pytest.mark.parametrize(
    "overrides, reference, fuse",
    [({}, True, False), ({}, False, False), ({"shared_cross_attention": True}, True, False), ({}, True, True)],
    ids=["reference", "no-reference", "shared-branch", "fused-qkv"],
)
def test_cached_forward_equals_uncached(overrides, reference, fuse):
    model = _model(**overrides)
    if fuse:
        model.fuse_qkv_projections()
    batched = _cfg_batch(model, reference=reference)
    cache = model.cache_conditions(batched)
    for seed in range(3):  # several steps on one cache
        x, t = _inputs(batched.batch_size, seed)
        expected, cached = model(x, t, batched).sample, model(x, t, cache).sample
        assert torch.equal(cached, expected) or relative_error(cached, expected) < 1e-6
    assert cache.fills == 1
    # the null rows' contexts are all zero: their keys / values are not kept, their cross-attention is skipped
    audio_kv, transcript_kv = cache._terms.context_kv[0]
    assert audio_kv.rows.tolist() == [0, 1] and audio_kv.key.shape[0] == 2
    assert (transcript_kv is None) == bool(overrides)


@torch.no_grad()
def test_rows_with_a_zero_context_give_the_uncached_output():
    """A conditional row whose transcript context is all zero (not only the CFG null) takes the skip too."""
    model = _model()
    batched = _cfg_batch(model)
    batched.transcript_context[1] = 0
    cache = model.cache_conditions(batched)
    x, t = _inputs(4)
    torch.testing.assert_close(model(x, t, cache).sample, model(x, t, batched).sample, rtol=1e-6, atol=1e-7)
    assert cache._terms.context_kv[0][1].rows.tolist() == [0]


@torch.no_grad()
def test_lora_scale_adapters_and_fusion_refill_the_cache():
    model = _model()
    batched = _cfg_batch(model)
    x, t = _inputs(4)
    model.add_adapter(LoraConfig(r=4, lora_alpha=4, target_modules=LORA_TARGETS, init_lora_weights=False))
    cache = model.cache_conditions(batched)

    def check(fills: int, **kwargs):
        torch.testing.assert_close(model(x, t, cache, **kwargs).sample, model(x, t, batched, **kwargs).sample,
                                   rtol=1e-6, atol=1e-7)  # fmt: skip
        assert cache.fills == fills

    check(1)
    check(1)  # nothing changed: reused
    half = model(x, t, cache, attention_kwargs={"scale": 0.5}).sample
    assert relative_error(half, model(x, t, batched).sample) > 1e-3 and cache.fills == 2
    check(2, attention_kwargs={"scale": 0.5})
    check(3)  # back to scale 1
    model.disable_adapters()
    check(4)
    model.enable_adapters()
    check(5)
    model.fuse_lora()
    check(6)
    model.unfuse_lora()
    model.unload_lora()
    check(7)


@torch.no_grad()
def test_weights_dtype_and_edited_conditions_refill_the_cache():
    model = _model()
    batched = _cfg_batch(model)
    x, t = _inputs(4)
    cache = model.cache_conditions(batched)
    model(x, t, cache)
    model.transformer_blocks[1].transcript_cross_attn.to_v.weight.mul_(2)  # in place
    torch.testing.assert_close(model(x, t, cache).sample, model(x, t, batched).sample, rtol=1e-6, atol=1e-7)
    batched.sync_embeds.mul_(0.5)  # a callback editing a condition tensor in place
    torch.testing.assert_close(model(x, t, cache).sample, model(x, t, batched).sample, rtol=1e-6, atol=1e-7)
    assert cache.fills == 3
    model.to(torch.float64)
    out = model(x.double(), t, cache).sample
    assert out.dtype == torch.float64 and cache.fills == 4
    torch.testing.assert_close(out, model(x.double(), t, batched).sample, rtol=1e-12, atol=1e-14)


def test_gradients_bypass_the_cache():
    model = _model()
    batched = _cfg_batch(model)
    x, t = _inputs(4)
    cache = model.cache_conditions(batched)
    with torch.no_grad():
        model(x, t, cache)
    model(x, t, cache).sample.square().mean().backward()
    assert cache.fills == 1  # filled once without gradients, ignored with them
    key_grad = model.transformer_blocks[0].audio_cross_attn.to_k.weight.grad
    sync_grad = model.sync_proj[0].weight.grad
    assert key_grad is not None and key_grad.abs().sum() > 0 and sync_grad.abs().sum() > 0
    expected = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    model.zero_grad()
    model(x, t, batched).sample.square().mean().backward()
    assert all(torch.equal(p.grad, expected[n]) for n, p in model.named_parameters() if p.grad is not None)


@torch.no_grad()
@pytest.mark.parametrize("name", ["first_block", "pyramid_attention_broadcast"])
def test_diffusers_caches_on_the_condition_cache(name):
    """A short guided loop gives the same outputs with the condition cache as without, under the diffusers cache."""
    state = {"t": 0.9}
    configs = {
        "first_block": lambda: FirstBlockCacheConfig(threshold=0.2),
        "pyramid_attention_broadcast": lambda: PyramidAttentionBroadcastConfig(
            spatial_attention_block_skip_range=2,
            cross_attention_block_skip_range=2,
            spatial_attention_timestep_skip_range=(100, 800),
            cross_attention_timestep_skip_range=(100, 800),
            current_timestep_callback=lambda: state["t"] * 1000,
        ),
    }
    model = _model()
    batched = _cfg_batch(model, rows=1)
    model.enable_cache(configs[name]())

    def loop(conditions):
        x = _inputs(1)[0]
        outputs = []
        for i, t in enumerate(torch.linspace(0.9, 0.2, 6).tolist()):
            state["t"] = t
            with model.cache_context("cfg", step_index=i, num_inference_steps=6, timestep=t):
                v_cond, v_null = model(torch.cat([x, x]), torch.full((2,), t), conditions).sample.chunk(2)
            x = x - 0.1 * (v_null + 3.0 * (v_cond - v_null))
            outputs.append(x)
        model._reset_stateful_cache()
        return torch.stack(outputs)

    expected = loop(batched)
    torch.testing.assert_close(loop(model.cache_conditions(batched)), expected, rtol=1e-6, atol=1e-7)


@torch.no_grad()
def test_compile_repeated_blocks_on_the_condition_cache():
    torch.compiler.reset()
    model = _model()
    batched = _cfg_batch(model)
    x, t = _inputs(4)
    expected = model(x, t, batched).sample
    model.compile_repeated_blocks(fullgraph=True, backend="aot_eager")
    cache = model.cache_conditions(batched)
    torch.testing.assert_close(model(x, t, cache).sample, expected, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(model(x, t, cache).sample, expected, rtol=1e-6, atol=1e-7)
    torch.compiler.reset()


@torch.no_grad()
@pytest.mark.parametrize("offload_type", ["block_level", "leaf_level"])
def test_group_offloading_keeps_keys_and_values_in_the_blocks(offload_type):
    model = _model()
    batched = _cfg_batch(model)
    x, t = _inputs(4)
    expected = model(x, t, batched).sample
    extra = {"num_blocks_per_group": 1} if offload_type == "block_level" else {}
    model.enable_group_offload(torch.device("cpu"), offload_type=offload_type, **extra)
    cache = model.cache_conditions(batched)
    assert torch.equal(model(x, t, cache).sample, expected)
    assert cache._terms.context_kv is None  # offloaded blocks project their contexts themselves


def test_cache_is_a_cache_of_one_batch():
    model = _model()
    cache = model.cache_conditions(_cfg_batch(model))
    assert isinstance(cache, CineDubConditionCache) and cache.batch_size == 4
    with pytest.raises(ValueError, match="conditions have 4 rows but hidden_states has 2"):
        model(*_inputs(2), cache)


def test_pipeline_output_equals_the_uncached_loop(tmp_path, monkeypatch):
    """A mixed batch (reference groups, takes, a guidance cut-off callback, a LoRA scale) dubs the same latents with
    the condition cache as when the transformer gets plain conditions."""
    from cinedub_diffusers.media import write_wav
    from cinedub_diffusers.testing import make_test_video, tiny_pipeline

    pipe = tiny_pipeline(seed=0)
    pipe.set_progress_bar_config(disable=True)
    pipe.transformer.add_adapter(LoraConfig(r=4, lora_alpha=4, target_modules=LORA_TARGETS, init_lora_weights=False))
    scene = str(make_test_video(tmp_path / "scene.mp4", seconds=2.0, size=(96, 64)))
    voice = str(write_wav(tmp_path / "v.wav", 0.3 * torch.randn(30000, generator=torch.Generator().manual_seed(0))))
    fills = []

    def stop_guiding(pipe, step, timestep, callback_kwargs):
        if step == 1:
            pipe._guidance_scale = 0.0
        return callback_kwargs

    def run():
        return pipe(video=[scene, scene], transcript=[None, "A man says: <S>Hi.<E>"], audio_prompt=["Rain.", None],
                    reference_audio=[None, voice], num_waveforms_per_prompt=2, num_inference_steps=4,
                    generator=torch.Generator().manual_seed(0), output_type="latent",
                    attention_kwargs={"scale": 0.7}, callback_on_step_end=stop_guiding).audios  # fmt: skip

    cache_conditions = pipe.transformer.cache_conditions
    monkeypatch.setattr(pipe.transformer, "cache_conditions", lambda c: fills.append(cache_conditions(c)) or fills[-1])
    cached = run()
    assert len(fills) == 4 and [c.fills for c in fills] == [1, 1, 1, 1]  # 2 groups x (cond, CFG batch), filled once
    monkeypatch.setattr(pipe.transformer, "cache_conditions", lambda conditions: conditions)
    uncached = run()
    assert relative_error(cached, uncached) < 1e-6
