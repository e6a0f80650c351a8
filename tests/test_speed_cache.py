"""The prepared conditions (`CineDubTransformer1DModel.prepare_conditions`): the forward on them equals the forward on
the conditions, they hold the LoRA scale and adapters they were prepared with (the pipeline prepares once per call,
and again after a callback edits the conditions), gradients flow through them exactly, and the diffusers caches,
regional compile, group offloading and accelerate's offload hooks work on them."""

from __future__ import annotations

import pytest
import torch
from accelerate import cpu_offload
from diffusers.hooks import FirstBlockCacheConfig, PyramidAttentionBroadcastConfig
from peft import LoraConfig

from _helpers import TINY_TRANSFORMER
from cinedub_diffusers import CineDubConditions, CineDubTransformer1DModel
from cinedub_diffusers.models.transformers import CineDubPreparedConditions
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


def _assert_close(actual: torch.Tensor, expected: torch.Tensor) -> None:
    """Equal to float rounding of the row subsets' matmuls (the null rows skip their cross-attention)."""
    torch.testing.assert_close(actual, expected, rtol=1e-6, atol=1e-7)


@torch.no_grad()
@pytest.mark.parametrize(
    "overrides, reference, fuse",
    [({}, True, False), ({}, False, False), ({"shared_cross_attention": True}, True, False), ({}, True, True)],
    ids=["reference", "no-reference", "shared-branch", "fused-qkv"],
)
def test_prepared_forward_equals_the_forward_on_the_conditions(overrides, reference, fuse):
    model = _model(**overrides)
    if fuse:
        model.fuse_qkv_projections()
    batched = _cfg_batch(model, reference=reference)
    prepared = model.prepare_conditions(batched)
    assert isinstance(prepared, CineDubPreparedConditions) and prepared.batch_size == 4
    for seed in range(3):  # several steps on one preparation
        x, t = _inputs(batched.batch_size, seed)
        expected, actual = model(x, t, batched).sample, model(x, t, prepared).sample
        assert torch.equal(actual, expected) or relative_error(actual, expected) < 1e-6
    # the null rows' contexts are all zero: their keys / values are not kept, their cross-attention is skipped
    audio_kv, transcript_kv = prepared.context_kv[0]
    assert audio_kv.rows.tolist() == [0, 1] and audio_kv.key.shape[0] == 2
    assert (transcript_kv is None) == bool(overrides)
    assert prepared.audio_context is None and prepared.transcript_context is None


@torch.no_grad()
def test_rows_with_a_zero_context_give_the_output_on_the_conditions():
    """A conditional row whose transcript context is all zero (not only the CFG null) takes the skip too."""
    model = _model()
    batched = _cfg_batch(model)
    batched.transcript_context[1] = 0
    prepared = model.prepare_conditions(batched)
    x, t = _inputs(4)
    _assert_close(model(x, t, prepared).sample, model(x, t, batched).sample)
    assert prepared.context_kv[0][1].rows.tolist() == [0]


@torch.no_grad()
def test_prepared_conditions_hold_the_lora_scale_and_adapters_they_were_prepared_with():
    model = _model()
    batched = _cfg_batch(model)
    x, t = _inputs(4)
    model.add_adapter(LoraConfig(r=4, lora_alpha=4, target_modules=LORA_TARGETS, init_lora_weights=False))

    def check(**kwargs) -> CineDubPreparedConditions:
        prepared = model.prepare_conditions(batched, **kwargs)
        _assert_close(model(x, t, prepared, **kwargs).sample, model(x, t, batched, **kwargs).sample)
        return prepared

    at_one = check()
    half = {"attention_kwargs": {"scale": 0.5}}
    check(**half)
    # keys / values prepared at scale 1 are not those of scale 0.5: a new scale needs a new preparation
    assert relative_error(model(x, t, at_one, **half).sample, model(x, t, batched, **half).sample) > 1e-3
    model.disable_adapters()
    assert relative_error(model(x, t, at_one).sample, model(x, t, batched).sample) > 1e-3
    check()
    model.enable_adapters()
    check()
    model.fuse_lora()
    check()
    model.unfuse_lora()
    model.unload_lora()
    check()


@torch.no_grad()
def test_prepared_conditions_belong_to_one_batch_and_dtype():
    model = _model()
    batched = _cfg_batch(model)
    prepared = model.prepare_conditions(batched)
    with pytest.raises(ValueError, match="conditions have 4 rows but hidden_states has 2"):
        model(*_inputs(2), prepared)
    x, t = _inputs(4)
    with pytest.raises(ValueError, match=r"prepared in torch.float32 but hidden_states is torch.float64"):
        model.to(torch.float64)(x.double(), t, prepared)
    out = model(x.double(), t, model.prepare_conditions(batched, dtype=torch.float64)).sample
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, model(x.double(), t, batched).sample, rtol=1e-12, atol=1e-14)
    assert model.prepare_conditions(batched).adaln.dtype == torch.float64  # the model's dtype by default


def test_gradients_flow_through_the_prepared_conditions_exactly():
    """With gradients enabled the blocks project their contexts themselves: the forward on the conditions, bitwise."""
    model = _model()
    batched = _cfg_batch(model)
    x, t = _inputs(4)
    prepared = model.prepare_conditions(batched)
    assert prepared.context_kv is None and prepared.adaln.requires_grad
    model(x, t, prepared).sample.square().mean().backward()
    key_grad = model.transformer_blocks[0].audio_cross_attn.to_k.weight.grad
    sync_grad = model.sync_proj[0].weight.grad
    assert key_grad is not None and key_grad.abs().sum() > 0 and sync_grad.abs().sum() > 0
    expected = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    model.zero_grad()
    model(x, t, batched).sample.square().mean().backward()
    assert all(torch.equal(p.grad, expected[n]) for n, p in model.named_parameters() if p.grad is not None)


@torch.no_grad()
@pytest.mark.parametrize("name", ["first_block", "pyramid_attention_broadcast"])
def test_diffusers_caches_on_the_prepared_conditions(name):
    """A short guided loop gives the same outputs on the prepared conditions as on the conditions, under the
    diffusers cache."""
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
    _assert_close(loop(model.prepare_conditions(batched)), expected)


@torch.no_grad()
def test_compile_repeated_blocks_on_the_prepared_conditions():
    torch.compiler.reset()
    model = _model()
    batched = _cfg_batch(model)
    x, t = _inputs(4)
    expected = model(x, t, batched).sample
    model.compile_repeated_blocks(fullgraph=True, backend="aot_eager")
    prepared = model.prepare_conditions(batched)
    _assert_close(model(x, t, prepared).sample, expected)
    _assert_close(model(x, t, prepared).sample, expected)
    torch.compiler.reset()


@torch.no_grad()
@pytest.mark.parametrize("offload_type", ["block_level", "leaf_level"])
@pytest.mark.parametrize("to_disk", [False, True], ids=["memory", "disk"])
def test_group_offloading_keeps_keys_and_values_in_the_blocks(offload_type, to_disk, tmp_path):
    """Prepared outside any forward, with the weights placed by the hooks: offloaded to disk, a weight that is not
    onloaded holds `torch.empty` memory, not its value."""
    model = _model()
    batched = _cfg_batch(model)
    x, t = _inputs(4)
    expected = model(x, t, batched).sample
    extra = {"num_blocks_per_group": 1} if offload_type == "block_level" else {}
    if to_disk:
        extra["offload_to_disk_path"] = str(tmp_path)
    model.enable_group_offload(torch.device("cpu"), offload_type=offload_type, **extra)
    prepared = model.prepare_conditions(batched)
    assert prepared.context_kv is None  # offloaded blocks project their contexts themselves
    assert torch.equal(model(x, t, prepared).sample, expected)


@torch.no_grad()
def test_prepared_under_accelerate_offload_hooks():
    """accelerate's offload keeps the weights on the meta device until a module's hook places them (sequential CPU
    offload; model CPU offload places the whole model through the same `_hf_hook` that `prepare_conditions` calls)."""
    model = _model()
    batched = _cfg_batch(model)
    x, t = _inputs(4)
    expected = model(x, t, batched).sample
    cpu_offload(model, execution_device=torch.device("cpu"))
    assert model.audio_context_proj[0].weight.device.type == "meta"
    prepared = model.prepare_conditions(batched)
    assert torch.equal(model(x, t, prepared).sample, model(x, t, batched).sample)
    _assert_close(model(x, t, prepared).sample, expected)


def test_pipeline_output_equals_the_loop_on_the_conditions(tmp_path, monkeypatch):
    """A mixed batch (reference groups, takes, a guidance cut-off, a callback editing a condition, two LoRA scales)
    dubs the same latents on prepared conditions as when the transformer gets the conditions; the pipeline prepares
    once per group and CFG batch, and again after the callback's edit."""
    from cinedub_diffusers.media import write_wav
    from cinedub_diffusers.testing import make_test_video, tiny_pipeline

    pipe = tiny_pipeline(seed=0)
    pipe.set_progress_bar_config(disable=True)
    pipe.transformer.add_adapter(LoraConfig(r=4, lora_alpha=4, target_modules=LORA_TARGETS, init_lora_weights=False))
    scene = str(make_test_video(tmp_path / "scene.mp4", seconds=2.0, size=(96, 64)))
    voice = str(write_wav(tmp_path / "v.wav", 0.3 * torch.randn(30000, generator=torch.Generator().manual_seed(0))))

    def edit_and_stop_guiding(pipe, step, timestep, callback_kwargs):
        if step == 1:
            pipe._guidance_scale = 0.0
            return {"sync_embeds": callback_kwargs["sync_embeds"] * 0.5}
        return {}

    def run(scale: float, callback=edit_and_stop_guiding):
        return pipe(
            video=[scene, scene],
            transcript=[None, "A man says: <S>Hi.<E>"],
            audio_prompt=["Rain.", None],
            reference_audio=[None, voice],
            num_waveforms_per_prompt=2,
            num_inference_steps=4,
            generator=torch.Generator().manual_seed(0),
            output_type="latent",
            attention_kwargs={"scale": scale},
            callback_on_step_end=callback,
            callback_on_step_end_tensor_inputs=["sync_embeds"],
        ).audios

    prepare = pipe.transformer.prepare_conditions
    prepared = []
    monkeypatch.setattr(
        pipe.transformer, "prepare_conditions", lambda c, **kw: prepared.append(prepare(c, **kw)) or prepared[-1]
    )
    outputs = [run(0.7), run(0.3), run(0.7, callback=None)]
    # 2 groups x (cond, CFG batch), once at the start and once after the edit at step 1; once without the callback
    assert len(prepared) == 8 + 8 + 4 and all(p.context_kv is not None for p in prepared)
    monkeypatch.setattr(pipe.transformer, "prepare_conditions", lambda conditions, **kwargs: conditions)
    expected = [run(0.7), run(0.3), run(0.7, callback=None)]
    for actual, wanted in zip(outputs, expected):
        assert relative_error(actual, wanted) < 1e-6
    assert relative_error(outputs[0], outputs[1]) > 1e-3 and relative_error(outputs[0], outputs[2]) > 1e-3
