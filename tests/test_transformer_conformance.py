"""CineDubTransformer1DModel against what diffusers' shared model testers check (tests/models/testing_utils/ in
huggingface/diffusers: model, attention, training, LoRA, cache, compile and memory testers), on a tiny model.

Mixin checks that do not apply here, and why:
- sharded checkpoints across devices, `device_map` / CPU-GPU offload, model parallelism, `_keep_in_fp32_modules`,
  fp16 inference: they need an accelerator (this suite runs on CPU); save/load with shards is tested on CPU below.
- `test_getattr_is_correct`: tests `ConfigMixin`'s own attribute forwarding, nothing CineDub defines.
- AOT-Inductor packaging (`aoti_compile_and_package`): minutes of C++ compilation on CPU; `torch.export` is tested.
- LoRA hot-swapping under `torch.compile(mode="reduce-overhead")`: CUDA graphs, accelerator only.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable

import pytest
import safetensors.torch
import torch
from diffusers.hooks import (
    FasterCacheConfig,
    FirstBlockCacheConfig,
    LayerSkipConfig,
    MagCacheConfig,
    PyramidAttentionBroadcastConfig,
    SeaCacheConfig,
    TaylorSeerCacheConfig,
    TextKVCacheConfig,
)
from diffusers.hooks.first_block_cache import _FBC_BLOCK_HOOK, _FBC_LEADER_BLOCK_HOOK
from diffusers.hooks.mag_cache import _MAG_CACHE_BLOCK_HOOK, _MAG_CACHE_LEADER_BLOCK_HOOK
from diffusers.hooks.pyramid_attention_broadcast import _PYRAMID_ATTENTION_BROADCAST_HOOK
from diffusers.hooks.sea_cache import _SEA_CACHE_BLOCK_HOOK, _SEA_CACHE_LEADER_BLOCK_HOOK, _SEA_CACHE_ROOT_HOOK
from diffusers.hooks.taylorseer_cache import _TAYLORSEER_CACHE_HOOK
from diffusers.models.attention_dispatch import _AttentionBackendRegistry
from diffusers.models.attention_processor import AttnProcessor
from peft import LoraConfig
from peft.tuners.tuners_utils import BaseTunerLayer

from _helpers import TINY_TRANSFORMER as TINY
from cinedub_diffusers import CineDubConditions, CineDubTransformer1DModel
from cinedub_diffusers.models.transformers.transformer_cinedub import CineDubAttention, CineDubAttnProcessor
from cinedub_diffusers.testing import relative_error

LORA_TARGETS = ["to_q", "to_k", "to_v", "to_out.0"]


pytestmark = pytest.mark.usefixtures("one_thread")


def tiny_model(seed: int = 0, **overrides) -> CineDubTransformer1DModel:
    torch.manual_seed(seed)
    return CineDubTransformer1DModel.from_config({**TINY, **overrides}).eval()


def raw_condition_inputs(batch: int = 2, reference: bool = True, seed: int = 1) -> dict:
    """Raw encoder outputs that reach every conditioning parameter: a null prompt row, masked CLIP and sync frames."""
    generator = torch.Generator().manual_seed(seed)
    clip = torch.randn(batch, 14, 32, generator=generator)
    sync = torch.randn(batch, 48, 12, generator=generator)
    clip[:, 3:5] = 0  # -> clip_mask_token
    sync[:, 10:12] = 0  # -> sync_mask_token
    return dict(
        audio_prompt_embeds=torch.randn(batch, 16, 24, generator=generator),
        audio_prompt_attention_mask=torch.ones(batch, 16),
        transcript_embeds=torch.randn(batch, 20, 40, generator=generator),
        audio_prompt_is_null=torch.arange(batch) == batch - 1,  # the last row has no sound prompt
        transcript_is_null=torch.arange(batch) == 0,  # the first row has no transcript
        clip_embeds=clip,
        sync_embeds=sync,
        seconds_start=torch.full((batch,), 0.5),  # at 0 the start embedder's Fourier weights get no gradient
        seconds_total=torch.full((batch,), 2.0),
        reference_latents=torch.randn(batch, 8, 24, generator=generator) if reference else None,
    )


def dummy_inputs(model: CineDubTransformer1DModel, batch: int = 2, reference: bool = True, seed: int = 1) -> dict:
    """Deterministic forward kwargs: every call returns the same tensors."""
    generator = torch.Generator().manual_seed(seed + 100)
    with torch.no_grad():
        conditions = model.embed_conditions(**raw_condition_inputs(batch, reference, seed))
    return dict(
        hidden_states=torch.randn(batch, 8, 50, generator=generator),
        timestep=torch.rand(batch, generator=generator),
        conditions=conditions,
    )


# ----------------------------------------------------------------------------------------------------------------------
# Model tester: save / load, outputs, determinism
# ----------------------------------------------------------------------------------------------------------------------


@torch.no_grad()
@pytest.mark.parametrize("safe_serialization", [True, False], ids=["safetensors", "bin"])
def test_save_pretrained_round_trip(tmp_path, safe_serialization):
    model = tiny_model()
    model.save_pretrained(tmp_path, safe_serialization=safe_serialization)
    weights = "diffusion_pytorch_model.safetensors" if safe_serialization else "diffusion_pytorch_model.bin"
    assert (tmp_path / weights).is_file() and (tmp_path / "config.json").is_file()
    loaded = CineDubTransformer1DModel.from_pretrained(tmp_path)
    assert not loaded.training  # from_pretrained returns eval mode
    assert {k: v.shape for k, v in loaded.state_dict().items()} == {k: v.shape for k, v in model.state_dict().items()}
    inputs = dummy_inputs(model)
    assert torch.equal(loaded(**inputs).sample, model(**inputs).sample)


@torch.no_grad()
def test_save_pretrained_variant_and_shards(tmp_path):
    model = tiny_model()
    inputs = dummy_inputs(model)
    expected = model(**inputs).sample

    model.save_pretrained(tmp_path / "variant", variant="fp16")
    assert (tmp_path / "variant" / "diffusion_pytorch_model.fp16.safetensors").is_file()
    assert torch.equal(
        CineDubTransformer1DModel.from_pretrained(tmp_path / "variant", variant="fp16")(**inputs).sample, expected
    )
    with pytest.raises(OSError, match="diffusion_pytorch_model"):
        CineDubTransformer1DModel.from_pretrained(tmp_path / "variant")  # no plain weights file

    model.save_pretrained(tmp_path / "sharded", max_shard_size="100KB")
    shards = sorted((tmp_path / "sharded").glob("*.safetensors"))
    assert len(shards) > 1 and (tmp_path / "sharded" / "diffusion_pytorch_model.safetensors.index.json").is_file()
    assert torch.equal(CineDubTransformer1DModel.from_pretrained(tmp_path / "sharded")(**inputs).sample, expected)


@torch.no_grad()
def test_from_pretrained_in_bfloat16(tmp_path):
    tiny_model().save_pretrained(tmp_path)
    model = CineDubTransformer1DModel.from_pretrained(tmp_path, torch_dtype=torch.bfloat16)
    assert model.dtype == torch.bfloat16 and all(p.dtype == torch.bfloat16 for p in model.parameters())
    inputs = dummy_inputs(model)  # conditions come out of the bf16 embedder in bf16
    assert inputs["conditions"].audio_context.dtype == torch.bfloat16
    output = model(inputs["hidden_states"].bfloat16(), inputs["timestep"], inputs["conditions"]).sample
    assert output.dtype == torch.bfloat16 and output.isfinite().all()


@torch.no_grad()
def test_output_dict_equals_tuple_and_is_deterministic():
    model = tiny_model()
    inputs = dummy_inputs(model)
    as_dict = model(**inputs).sample
    as_tuple = model(**inputs, return_dict=False)
    assert isinstance(as_tuple, tuple) and len(as_tuple) == 1
    assert torch.equal(as_tuple[0], as_dict)
    assert torch.equal(model(**dummy_inputs(model)).sample, as_dict)  # same inputs, same output
    assert as_dict.shape == inputs["hidden_states"].shape


@torch.no_grad()
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("reference", [True, False])
def test_output_shape_and_scalar_timestep(batch, reference):
    model = tiny_model()
    inputs = dummy_inputs(model, batch=batch, reference=reference)
    output = model(**inputs).sample
    assert output.shape == (batch, 8, 50) and output.isfinite().all()
    same_t = model(inputs["hidden_states"], 0.5, inputs["conditions"]).sample
    assert torch.equal(same_t, model(inputs["hidden_states"], torch.full((batch,), 0.5), inputs["conditions"]).sample)


def test_small_head_dim_is_a_clear_error():
    with pytest.raises(ValueError, match="head dim 16 .* must be at least 32"):
        CineDubTransformer1DModel(**{**TINY, "embed_dim": 32})


# ----------------------------------------------------------------------------------------------------------------------
# Attention tester: processors, backends, QKV fusion
# ----------------------------------------------------------------------------------------------------------------------


@torch.no_grad()
def test_attn_processors_get_and_set():
    model = tiny_model()
    inputs = dummy_inputs(model)
    expected = model(**inputs).sample
    processors = model.attn_processors
    names = {f"transformer_blocks.{i}.{a}.processor" for i in range(2) for a in ("self_attn", "audio_cross_attn")}
    names |= {f"transformer_blocks.{i}.transcript_cross_attn.processor" for i in range(2)}
    assert set(processors) == names and all(isinstance(p, CineDubAttnProcessor) for p in processors.values())

    fresh = {name: CineDubAttnProcessor() for name in processors}
    model.set_attn_processor(fresh)
    assert all(model.attn_processors[name] is fresh[name] for name in fresh)
    assert torch.equal(model(**inputs).sample, expected)
    shared = CineDubAttnProcessor()
    model.set_attn_processor(shared)
    assert all(p is shared for p in model.attn_processors.values())
    with pytest.raises(ValueError, match="number of processors"):
        model.set_attn_processor({"transformer_blocks.0.self_attn.processor": shared})
    attention = model.transformer_blocks[0].self_attn
    attention.set_processor(other := AttnProcessor())
    assert attention.get_processor() is other


@torch.no_grad()
def test_attention_backends_agree():
    model = tiny_model()
    inputs = dummy_inputs(model)
    expected = model(**inputs).sample
    default_backend = _AttentionBackendRegistry._active_backend
    try:
        model.set_attention_backend("_native_math")
        assert all(p._attention_backend == "_native_math" for p in model.attn_processors.values())
        torch.testing.assert_close(model(**inputs).sample, expected, rtol=1e-5, atol=1e-6)
        model.reset_attention_backend()
        assert all(p._attention_backend is None for p in model.attn_processors.values())
        model.set_attention_backend("native")
        assert torch.equal(model(**inputs).sample, expected)
    finally:
        # diffusers' set_attention_backend also sets the process-wide default, which reset_attention_backend keeps
        _AttentionBackendRegistry.set_active_backend(default_backend)
        model.reset_attention_backend()


@torch.no_grad()
def test_fuse_and_unfuse_qkv_projections():
    model = tiny_model()
    inputs = dummy_inputs(model)
    expected = model(**inputs).sample
    model.fuse_qkv_projections()
    attentions = [m for m in model.modules() if isinstance(m, CineDubAttention)]
    for attention in attentions:
        assert attention.fused_projections
        if attention.is_cross_attention:  # K and V read the same context
            assert torch.equal(attention.to_kv.weight, torch.cat([attention.to_k.weight, attention.to_v.weight]))
        else:
            fused = torch.cat([attention.to_q.weight, attention.to_k.weight, attention.to_v.weight])
            assert torch.equal(attention.to_qkv.weight, fused) and attention.to_qkv.bias is None
    torch.testing.assert_close(model(**inputs).sample, expected, rtol=1e-5, atol=1e-6)
    model.unfuse_qkv_projections()
    assert not any(hasattr(a, "to_qkv") or hasattr(a, "to_kv") or a.fused_projections for a in attentions)
    assert torch.equal(model(**inputs).sample, expected)


@torch.no_grad()
def test_fusing_refuses_an_unmerged_lora_and_accepts_a_fused_one():
    model = tiny_model()
    model.add_adapter(LoraConfig(r=4, lora_alpha=4, target_modules=LORA_TARGETS, init_lora_weights=False))
    inputs = dummy_inputs(model)
    with_lora = model(**inputs).sample
    with pytest.raises(ValueError, match="unmerged LoRA adapter"):
        model.fuse_qkv_projections()
    model.fuse_lora()
    model.fuse_qkv_projections()  # the merged weights are what gets fused
    torch.testing.assert_close(model(**inputs).sample, with_lora, rtol=1e-5, atol=1e-5)


# ----------------------------------------------------------------------------------------------------------------------
# Training tester: a step, gradient checkpointing, autocast
# ----------------------------------------------------------------------------------------------------------------------


def _training_loss(model: CineDubTransformer1DModel, seed: int = 1) -> torch.Tensor:
    """v-objective-like loss with the conditions embedded inside the graph, so the embedder trains too."""
    generator = torch.Generator().manual_seed(seed + 200)
    conditions = model.embed_conditions(**raw_condition_inputs(seed=seed))
    x = torch.randn(2, 8, 50, generator=generator)
    target = torch.randn(2, 8, 50, generator=generator)
    return torch.nn.functional.mse_loss(model(x, torch.rand(2, generator=generator), conditions).sample, target)


@pytest.mark.parametrize(
    "options",
    [{}, {"shared_cross_attention": True}, {"transcript_position_embedding": True}],
    ids=["released", "shared-branch", "transcript-positions"],
)
def test_training_step_reaches_every_parameter(options):
    model = tiny_model(**options).train()
    _training_loss(model).backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert no_grad == []  # meta tokens, mask tokens, seconds embedders and every block included
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    before = _training_loss(model).item()
    optimizer.step()
    assert _training_loss(model).item() != before


@torch.no_grad()
def test_transcript_word_order_reaches_the_output_only_with_the_position_embedding():
    """Cross-attention is blind to the order of its keys: without the option, a transcript whose encoder states are
    reversed gives the same output (the states must carry the order, as T5Gemma's do); with it, the output moves."""
    inputs = raw_condition_inputs(reference=False)
    inputs["transcript_is_null"] = torch.zeros(2, dtype=torch.bool)
    reversed_inputs = {**inputs, "transcript_embeds": inputs["transcript_embeds"].flip(1)}
    generator = torch.Generator().manual_seed(5)
    x, t = torch.randn(2, 8, 50, generator=generator), torch.rand(2, generator=generator)
    moved = {}
    for option in (False, True):
        model = tiny_model(transcript_position_embedding=option)
        outputs = [model(x, t, model.embed_conditions(**kwargs)).sample for kwargs in (inputs, reversed_inputs)]
        moved[option] = relative_error(outputs[1], outputs[0])
    assert moved[False] < 1e-5
    assert moved[True] > 1e-3
    assert "condition_embedder.transcript_pos_embed.weight" not in tiny_model().state_dict()  # the released layout


def test_gradient_checkpointing_recomputes_blocks_and_gives_the_same_gradients():
    model = tiny_model().train()
    assert not model.is_gradient_checkpointing
    calls = []
    for block in model.transformer_blocks:
        block.register_forward_pre_hook(lambda *_: calls.append(1))
    _training_loss(model).backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters()}
    plain_calls, calls[:] = len(calls), []
    model.zero_grad()

    model.enable_gradient_checkpointing()
    assert model.is_gradient_checkpointing
    _training_loss(model).backward()
    assert len(calls) == 2 * plain_calls  # each block runs again in the backward pass
    for name, grad in grads.items():
        torch.testing.assert_close(model.get_parameter(name).grad, grad, rtol=1e-5, atol=1e-7, msg=name)
    model.disable_gradient_checkpointing()
    assert not model.is_gradient_checkpointing


def test_bfloat16_autocast_training_step():
    model = tiny_model().train()
    with torch.no_grad():
        reference = _training_loss(model)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = _training_loss(model)
    loss.backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in model.parameters())
    assert abs(loss.item() - reference.item()) < 0.05 * reference.item()


# ----------------------------------------------------------------------------------------------------------------------
# LoRA tester (peft)
# ----------------------------------------------------------------------------------------------------------------------


@torch.no_grad()
@pytest.mark.parametrize("use_dora", [False, True], ids=["lora", "dora"])
def test_lora_adapter_save_load(tmp_path, use_dora):
    model = tiny_model()
    inputs = dummy_inputs(model)
    base = model(**inputs).sample
    config = LoraConfig(r=4, lora_alpha=8, target_modules=LORA_TARGETS, init_lora_weights=False, use_dora=use_dora)
    model.add_adapter(config)
    layers = {n.rsplit(".", 1)[-1] for n, m in model.named_modules() if isinstance(m, BaseTunerLayer)}
    assert layers == {"to_q", "to_k", "to_v", "0"}  # "0" is to_out.0
    with_lora = model(**inputs).sample
    assert relative_error(with_lora, base) > 1e-3

    model.save_lora_adapter(tmp_path)
    saved = safetensors.torch.load_file(tmp_path / "pytorch_lora_weights.safetensors")
    assert len([k for k in saved if "lora_A" in k]) == 6 * 4  # 6 attentions x 4 projections
    assert any("lora_magnitude_vector" in k for k in saved) == use_dora
    model.unload_lora()
    assert not any(isinstance(m, BaseTunerLayer) for m in model.modules())
    assert torch.equal(model(**inputs).sample, base)

    model.load_lora_adapter(tmp_path, prefix=None, use_safetensors=True)
    torch.testing.assert_close(model(**inputs).sample, with_lora, rtol=1e-5, atol=1e-6)
    assert model.peft_config["default_0"].lora_alpha == 8  # metadata survives (alpha != r)


@torch.no_grad()
def test_lora_fuse_unfuse_and_scale():
    model = tiny_model()
    inputs = dummy_inputs(model)
    base = model(**inputs).sample
    model.add_adapter(LoraConfig(r=4, lora_alpha=4, target_modules=LORA_TARGETS, init_lora_weights=False))
    with_lora = model(**inputs).sample
    half = model(**inputs, attention_kwargs={"scale": 0.5}).sample
    assert relative_error(half, with_lora) > 1e-3 and relative_error(half, base) > 1e-3
    model.fuse_lora()
    torch.testing.assert_close(model(**inputs).sample, with_lora, rtol=1e-5, atol=1e-6)
    model.unfuse_lora()
    torch.testing.assert_close(model(**inputs).sample, with_lora, rtol=1e-5, atol=1e-6)
    model.disable_adapters()
    torch.testing.assert_close(model(**inputs).sample, base, rtol=1e-5, atol=1e-6)


def test_lora_training_updates_only_the_adapter():
    model = tiny_model().train()
    model.requires_grad_(False)
    model.add_adapter(LoraConfig(r=4, lora_alpha=4, target_modules=LORA_TARGETS))  # lora_B starts at zero
    _training_loss(model).backward()
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable and all(".lora_" in n for n in trainable)
    assert all(model.get_parameter(n).grad is not None for n in trainable)
    assert all(model.get_parameter(n).grad.abs().sum() > 0 for n in trainable if ".lora_B." in n)
    assert all(p.grad is None for n, p in model.named_parameters() if n not in trainable)


# ----------------------------------------------------------------------------------------------------------------------
# Cache tester: every cache the model claims works, the others refuse clearly
# ----------------------------------------------------------------------------------------------------------------------

STEPS = 8


def _trajectory_state() -> dict:
    return {"t": 1.0}


def _cache_configs(state: dict) -> dict[str, Callable[[], object]]:
    """Configs built fresh per use (diffusers mutates some); thresholds chosen so that a tiny run skips work."""
    return {
        "first_block": lambda: FirstBlockCacheConfig(threshold=0.2),
        "mag": lambda: MagCacheConfig(
            mag_ratios=[1.0] * STEPS, num_inference_steps=STEPS, retention_ratio=0.25, max_skip_steps=2
        ),
        "pyramid_attention_broadcast": lambda: PyramidAttentionBroadcastConfig(
            spatial_attention_block_skip_range=2,
            cross_attention_block_skip_range=2,
            spatial_attention_timestep_skip_range=(100, 800),
            cross_attention_timestep_skip_range=(100, 800),
            current_timestep_callback=lambda: state["t"] * 1000,
        ),
        "taylorseer": lambda: TaylorSeerCacheConfig(
            cache_interval=2, disable_cache_before_step=2, taylor_factors_dtype=torch.float32
        ),
        "taylorseer_lite": lambda: TaylorSeerCacheConfig(
            cache_interval=2, disable_cache_before_step=2, taylor_factors_dtype=torch.float32, use_lite_mode=True
        ),
        "sea": lambda: SeaCacheConfig(threshold=0.3),
    }


HOOK_NAMES = {
    "first_block": [_FBC_LEADER_BLOCK_HOOK, _FBC_BLOCK_HOOK],
    "mag": [_MAG_CACHE_LEADER_BLOCK_HOOK, _MAG_CACHE_BLOCK_HOOK],
    "pyramid_attention_broadcast": [_PYRAMID_ATTENTION_BROADCAST_HOOK],
    "taylorseer": [_TAYLORSEER_CACHE_HOOK],
    "taylorseer_lite": [_TAYLORSEER_CACHE_HOOK],
    "sea": [_SEA_CACHE_ROOT_HOOK, _SEA_CACHE_LEADER_BLOCK_HOOK, _SEA_CACHE_BLOCK_HOOK],
}


def _count_work(model: CineDubTransformer1DModel) -> dict[str, int]:
    """Counters of feed-forwards and attention projections actually run (skipped modules never reach them)."""
    counts = {"ff": 0, "attention": 0}
    for module in model.modules():
        if module.__class__.__name__ == "FeedForward":
            module.register_forward_hook(lambda *_: counts.__setitem__("ff", counts["ff"] + 1))
        elif isinstance(module, CineDubAttention):
            module.to_q.register_forward_hook(lambda *_: counts.__setitem__("attention", counts["attention"] + 1))
    return counts


@torch.no_grad()
def _sample(model: CineDubTransformer1DModel, state: dict, seed: int = 0) -> torch.Tensor:
    """A short guided sampling loop, as a pipeline runs it: [cond; null] in one call per step, t from 0.9 to 0.2.

    Returns the guided v of every step `[STEPS, 1, C, T]`.
    """
    generator = torch.Generator().manual_seed(seed)
    conditions = model.embed_conditions(**raw_condition_inputs(batch=1, seed=seed))
    batched = CineDubConditions.cat([conditions, conditions.null()])
    x = torch.randn(1, 8, 50, generator=generator)
    outputs = []
    for i, t in enumerate(torch.linspace(0.9, 0.2, STEPS).tolist()):
        state["t"] = t
        sigma = math.tan(t * math.pi / 2)
        with model.cache_context("cfg", step_index=i, num_inference_steps=STEPS, timestep=t, sigma=sigma / (1 + sigma)):
            v_cond, v_null = model(torch.cat([x, x]), torch.full((2,), t), batched).sample.chunk(2)
        v = v_null + 3.0 * (v_cond - v_null)
        outputs.append(v)
        x = x - 0.1 * v
    return torch.stack(outputs)


def test_unsupported_caches_raise_naming_the_supported_ones():
    model = tiny_model()
    for config in (FasterCacheConfig(current_timestep_callback=lambda: 500), TextKVCacheConfig(), LayerSkipConfig([0])):
        with pytest.raises(ValueError, match="FirstBlockCacheConfig, MagCacheConfig, PyramidAttentionBroadcastConfig"):
            model.enable_cache(config)
        assert not model.is_cache_enabled
    with pytest.raises(ValueError, match=r"\[uncond; cond\]"):
        model.enable_cache(FasterCacheConfig(current_timestep_callback=lambda: 500))


@pytest.mark.parametrize("name", list(HOOK_NAMES))
def test_cache_hooks_enable_and_disable(name):
    model = tiny_model()
    config = _cache_configs(_trajectory_state())[name]()
    model.enable_cache(config)
    assert model.is_cache_enabled

    def hooks() -> int:
        registries = [m._diffusers_hook for m in model.modules() if hasattr(m, "_diffusers_hook")]
        return sum(r.get_hook(h) is not None for r in registries for h in HOOK_NAMES[name])

    assert hooks() > 0
    with pytest.raises(ValueError, match="Caching has already been enabled"):
        model.enable_cache(config)
    model.disable_cache()
    assert not model.is_cache_enabled and hooks() == 0


# Largest relative error of the guided v over the 8 steps on this tiny random model, as measured, x1.5. Skipped work
# (of 16 feed-forwards / 48 attention projections): first_block 5 / 15, mag 8 / 24, pyramid 0 / 24, taylorseer
# 0 / 18, taylorseer_lite 6 / 18, sea 8 / 24.
CACHE_ERROR_BOUNDS = {
    "first_block": 1.5 * 4.9e-2,
    "mag": 1.5 * 4.6e-2,
    "pyramid_attention_broadcast": 1.5 * 1.75e-2,
    "taylorseer": 1.5 * 9.3e-3,
    "taylorseer_lite": 1.5 * 1.5e-2,
    "sea": 1.5 * 2.25e-2,
}


@pytest.mark.parametrize("name", list(HOOK_NAMES))
def test_cache_skips_work_with_a_small_error(name):
    model = tiny_model()
    state = _trajectory_state()
    counts = _count_work(model)
    uncached = _sample(model, state)
    uncached_counts = dict(counts)
    assert uncached_counts == {"ff": 2 * STEPS, "attention": 6 * STEPS}

    model.enable_cache(_cache_configs(state)[name]())
    counts.update(ff=0, attention=0)
    cached = _sample(model, state)
    skipped = {k: uncached_counts[k] - counts[k] for k in counts}
    assert sum(skipped.values()) > 0, f"{name} skipped nothing"
    error = relative_error(cached, uncached)
    assert 0 < error < CACHE_ERROR_BOUNDS[name], f"{name}: relative error {error:.3e}, skipped {skipped}"

    model._reset_stateful_cache()  # a new trajectory starts from an empty cache
    counts.update(ff=0, attention=0)
    assert torch.equal(_sample(model, state), cached)
    model.disable_cache()
    assert torch.equal(_sample(model, state), uncached)


def test_cache_needs_a_cache_context():
    model = tiny_model()
    model.enable_cache(FirstBlockCacheConfig(threshold=0.2))
    with torch.no_grad(), pytest.raises(ValueError, match="cache_context"):
        model(**dummy_inputs(model))


@torch.no_grad()
def test_mag_cache_calibration_runs_every_block(capsys):
    model = tiny_model()
    state = _trajectory_state()
    counts = _count_work(model)
    uncached = _sample(model, state)
    counts.update(ff=0, attention=0)
    model.enable_cache(MagCacheConfig(calibrate=True, num_inference_steps=STEPS))
    assert torch.equal(_sample(model, state), uncached) and counts["ff"] == 2 * STEPS
    ratios = re.search(r"\[([0-9., e-]+)\]", capsys.readouterr().out.split("Calibration Complete")[-1])
    assert ratios is not None and len(ratios.group(1).split(",")) == STEPS


# ----------------------------------------------------------------------------------------------------------------------
# Compile and export
# ----------------------------------------------------------------------------------------------------------------------


@torch.no_grad()
@pytest.mark.parametrize("reference", [True, False], ids=["reference", "no-reference"])
def test_torch_export(tmp_path, reference):
    model = tiny_model()
    inputs = dummy_inputs(model, reference=reference)
    program = torch.export.export(model, args=(), kwargs=inputs)
    torch.testing.assert_close(program.module()(**inputs).sample, model(**inputs).sample, rtol=1e-5, atol=1e-6)
    torch.export.save(program, tmp_path / "cinedub.pt2")  # CineDubConditions has a serialized pytree name
    reloaded = torch.export.load(tmp_path / "cinedub.pt2")
    other = dummy_inputs(model, reference=reference, seed=7)
    torch.testing.assert_close(reloaded.module()(**other).sample, model(**other).sample, rtol=1e-5, atol=1e-6)


@torch.no_grad()
def test_torch_compile_fullgraph_without_recompiling():
    """Dynamo traces the whole forward, `CineDubConditions` included, in one graph (backend aot_eager: no C++)."""
    torch.compiler.reset()
    model = tiny_model()
    compiled = torch.compile(model, fullgraph=True, backend="aot_eager")
    inputs, other = dummy_inputs(model), dummy_inputs(model, seed=7)
    with torch._dynamo.config.patch(error_on_recompile=True):
        torch.testing.assert_close(compiled(**inputs).sample, model(**inputs).sample, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(compiled(**other).sample, model(**other).sample, rtol=1e-5, atol=1e-6)
    torch.compiler.reset()


@torch.no_grad()
def test_compile_repeated_blocks():
    torch.compiler.reset()
    model = tiny_model()
    inputs, other = dummy_inputs(model), dummy_inputs(model, seed=7)
    expected, expected_other = model(**inputs).sample, model(**other).sample
    model.compile_repeated_blocks(fullgraph=True, backend="aot_eager")
    assert all(
        hasattr(block, "_compiled_call_impl") and block._compiled_call_impl for block in model.transformer_blocks
    )
    with torch._dynamo.config.patch(recompile_limit=1):
        torch.testing.assert_close(model(**inputs).sample, expected, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(model(**other).sample, expected_other, rtol=1e-5, atol=1e-6)
    torch.compiler.reset()


@pytest.mark.slow
@torch.no_grad()
@pytest.mark.parametrize("regional", [True, False], ids=["repeated-blocks", "whole-model"])
def test_inductor_compile(regional):
    """Inductor (C++ codegen on CPU), first call on 2 shared cores: 24-27 s regional, 29-120 s whole-model."""
    torch.compiler.reset()
    model = tiny_model()
    inputs = dummy_inputs(model)
    expected = model(**inputs).sample
    start = time.perf_counter()
    if regional:
        model.compile_repeated_blocks(fullgraph=True)
        output = model(**inputs).sample
    else:
        output = torch.compile(model, fullgraph=True)(**inputs).sample
    print(f"inductor {'regional' if regional else 'whole-model'} first call {time.perf_counter() - start:.1f} s")
    torch.testing.assert_close(output, expected, rtol=1e-5, atol=1e-5)
    torch.compiler.reset()


# ----------------------------------------------------------------------------------------------------------------------
# Memory tester: layerwise casting, group offloading
# ----------------------------------------------------------------------------------------------------------------------


@torch.no_grad()
@pytest.mark.parametrize("skip_patterns", [None, ("norm", "condition_embedder")], ids=["default-skips", "fp8-proj-in"])
def test_layerwise_casting_fp8_storage_bf16_compute(skip_patterns):
    """fp8 weights, bf16 compute; with the second pattern set `proj_in` / `proj_out` are stored in fp8 too."""
    model = tiny_model().to(torch.bfloat16)
    inputs = dummy_inputs(model)  # bf16 conditions from the bf16 embedder
    inputs["hidden_states"] = inputs["hidden_states"].bfloat16()
    expected = model(**inputs).sample
    bf16_bytes = model.get_memory_footprint()

    model.enable_layerwise_casting(
        storage_dtype=torch.float8_e4m3fn, compute_dtype=torch.bfloat16, skip_modules_pattern=skip_patterns
    )
    assert model.dtype == torch.bfloat16  # reported as the compute dtype
    block = model.transformer_blocks[0]
    assert block.self_attn.to_q.weight.dtype == block.ff.net[0].proj.weight.dtype == torch.float8_e4m3fn
    assert model.audio_context_proj[0].weight.dtype == torch.float8_e4m3fn
    assert block.self_attn_norm.weight.dtype == model.condition_embedder.sync_proj.weight.dtype == torch.bfloat16
    assert model.proj_in.weight.dtype == (torch.bfloat16 if skip_patterns is None else torch.float8_e4m3fn)
    assert model.get_memory_footprint() < 0.75 * bf16_bytes

    output = model(**inputs).sample
    assert output.dtype == torch.bfloat16 and block.self_attn.to_q.weight.dtype == torch.float8_e4m3fn
    error = relative_error(output, expected)
    assert error < 0.05, f"fp8 storage vs bf16: relative error {error:.3e}"  # measured 1.9e-2 / 2.9e-2


@torch.no_grad()
def test_layerwise_casting_with_lora():
    model = tiny_model().to(torch.bfloat16)
    model.add_adapter(LoraConfig(r=4, lora_alpha=4, target_modules=LORA_TARGETS, init_lora_weights=False))
    inputs = dummy_inputs(model)
    inputs["hidden_states"] = inputs["hidden_states"].bfloat16()
    expected = model(**inputs).sample
    model.enable_layerwise_casting(storage_dtype=torch.float8_e4m3fn, compute_dtype=torch.bfloat16)
    lora_a = model.transformer_blocks[0].self_attn.to_q.lora_A["default"].weight
    assert lora_a.dtype == torch.bfloat16  # adapters are kept in the compute dtype
    assert relative_error(model(**inputs).sample, expected) < 0.05


@torch.no_grad()
@pytest.mark.parametrize("offload_type", ["block_level", "leaf_level"])
def test_group_offloading_keeps_outputs(offload_type):
    """Onload and offload are both the CPU here; this checks that the hooks move `CineDubConditions` and blocks."""
    model = tiny_model()
    inputs = dummy_inputs(model)
    expected = model(**inputs).sample
    extra = {"num_blocks_per_group": 1} if offload_type == "block_level" else {}
    model.enable_group_offload(torch.device("cpu"), offload_type=offload_type, **extra)
    assert torch.equal(model(**inputs).sample, expected)
