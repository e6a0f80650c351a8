"""CineDubPipeline against what diffusers' own pipeline suites check (`tests/pipelines/test_pipelines_common.py`,
`PipelineTesterMixin`, in the diffusers repository): reproducible generators, batch vs single, takes per prompt,
dict/tuple outputs, callbacks (tensor inputs, CFG cut-off, global step), attention kwargs, checks before encoding,
save/load (variants, absent optional components), dtypes, offload order, and every scheduler family.

Mixin tests that cannot apply: `test_encode_prompt_works_in_isolation` (CineDub has two text encoders with their own
`encode_transcript` / `encode_audio_prompt`, tested in test_pipeline.py), image-size / `height`-`width` tests (audio),
`test_inference_batch_single_identical` with rows of different durations (the released model resamples the
Synchformer tokens over the padded batch, so such a row is not the same alone; rows of one length are, below), and
the model-offload / xformers / multi-accelerator tests (no accelerator in CI).
"""

import copy
import inspect
import logging

import numpy as np
import pytest
import torch
from diffusers import (
    CosineDPMSolverMultistepScheduler,
    DDIMScheduler,
    DDPMScheduler,
    DEISMultistepScheduler,
    DPMSolverMultistepScheduler,
    DPMSolverSDEScheduler,
    DPMSolverSinglestepScheduler,
    EDMDPMSolverMultistepScheduler,
    EDMEulerScheduler,
    EulerAncestralDiscreteScheduler,
    EulerDiscreteScheduler,
    HeunDiscreteScheduler,
    KDPM2AncestralDiscreteScheduler,
    KDPM2DiscreteScheduler,
    LMSDiscreteScheduler,
    PNDMScheduler,
    UniPCMultistepScheduler,
)
from diffusers.callbacks import MultiPipelineCallbacks, PipelineCallback

from cinedub_diffusers import CineDubPipeline
from cinedub_diffusers.pipelines.pipeline_cinedub import (
    released_scheduler_config,
)
from cinedub_diffusers.testing import make_test_video, ode_sampler, relative_error, tiny_pipeline


@pytest.fixture(scope="module")
def pipe(converted) -> CineDubPipeline:
    """The official tiny model (2 s window) with the released sampler, fed precomputed encoder states."""
    transformer, vae = converted
    pipe = CineDubPipeline(
        vae=vae, transformer=transformer, scheduler=CosineDPMSolverMultistepScheduler(**released_scheduler_config())
    )
    pipe.set_progress_bar_config(disable=True)
    return pipe


def _inputs(pipe: CineDubPipeline, batch_size: int = 1, seed: int = 0) -> dict:
    """One random request repeated over `batch_size` rows (the same clip, transcript and sound prompt each row)."""
    cfg = pipe.transformer.config
    g = torch.Generator().manual_seed(seed)

    def row(*shape):
        return torch.randn(1, *shape, generator=g).expand(batch_size, *shape).clone()

    return dict(
        clip_embeds=row(16, cfg.clip_embed_dim),
        sync_embeds=row(48, cfg.sync_embed_dim),
        transcript_embeds=row(cfg.transcript_max_length, cfg.transcript_embed_dim),
        transcript_attention_mask=torch.ones(batch_size, cfg.transcript_max_length, dtype=torch.long),
        audio_prompt_embeds=row(cfg.audio_prompt_max_length, cfg.audio_prompt_embed_dim),
        audio_prompt_attention_mask=torch.ones(batch_size, cfg.audio_prompt_max_length, dtype=torch.long),
        duration=2.0,
        num_inference_steps=4,
    )


def _generators(*seeds: int) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(s) for s in seeds]


# ----------------------------------------------------------------------------------------------------------------------
# Generators, batches, takes, outputs
# ----------------------------------------------------------------------------------------------------------------------


def _relative(a, b) -> float:
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


def test_a_list_of_generators_is_reproducible_and_each_row_equals_the_row_alone(pipe):
    """Defect 1: the SDE sampler's noise came from the global RNG when `generator` was a list (1.4e-3 apart)."""
    latent = dict(output_type="latent")
    first = pipe(**_inputs(pipe, 2), generator=_generators(1, 2), **latent).audios
    torch.manual_seed(123)  # the global RNG must not matter
    second = pipe(**_inputs(pipe, 2), generator=_generators(1, 2), **latent).audios
    assert _relative(first, second) < 1e-4
    alone = pipe(**_inputs(pipe, 1), generator=_generators(2), **latent).audios
    assert _relative(first[1:], alone) < 1e-4  # float32 batching noise only (measured 2e-6)
    assert _relative(first[0], first[1]) > 1e-2  # different seeds, different takes


def test_one_generator_is_reproducible_run_to_run(pipe):
    a = pipe(**_inputs(pipe, 2), generator=torch.Generator().manual_seed(5)).audios
    b = pipe(**_inputs(pipe, 2), generator=torch.Generator().manual_seed(5)).audios
    np.testing.assert_array_equal(a, b)


def test_num_waveforms_per_prompt_gives_takes_each_from_its_own_noise(pipe):
    takes = pipe(**_inputs(pipe, 2), num_waveforms_per_prompt=2, generator=_generators(1, 2, 3, 4)).audios
    assert takes.shape == (4, 1, 400) and _relative(takes[0], takes[1]) > 1e-2
    # row-major: take 1 of row 0 is what row 0 gives alone with that take's generator
    alone = pipe(**_inputs(pipe, 1), generator=_generators(2)).audios
    assert _relative(takes[1:2], alone) < 1e-3  # the random tiny VAE turns 2e-6 of latent noise into 3e-4
    with pytest.raises(ValueError, match="one generator per waveform"):
        pipe(**_inputs(pipe, 2), num_waveforms_per_prompt=2, generator=_generators(1, 2))


def test_dict_and_tuple_outputs_hold_the_same_audio(pipe):
    out = pipe(**_inputs(pipe), generator=torch.Generator().manual_seed(0))
    (audios,) = pipe(**_inputs(pipe), generator=torch.Generator().manual_seed(0), return_dict=False)
    np.testing.assert_array_equal(out.audios, audios)
    assert out.audios.shape == (1, 1, 400) and out.audio_lengths == [400] and out.sample_rate == 16000
    pt = pipe(**_inputs(pipe), generator=torch.Generator().manual_seed(0), output_type="pt").audios
    assert isinstance(pt, torch.Tensor) and np.allclose(pt.numpy(), out.audios)


def test_rows_of_different_durations_share_one_output_array(pipe):
    out = pipe(**{**_inputs(pipe, 2), "duration": [2.0, 1.2]}, generator=torch.Generator().manual_seed(0))
    assert out.audios.shape == (2, 1, 400) and out.audio_lengths == [400, 240]
    assert not out.audios[1, :, 240:].any() and out.audios[1, :, :240].any()


# ----------------------------------------------------------------------------------------------------------------------
# Callbacks, guidance, attention kwargs
# ----------------------------------------------------------------------------------------------------------------------


class StopGuidanceCallback(PipelineCallback):
    """The pattern of diffusers' `SDCFGCutoffCallback`: from a step on, `pipeline._guidance_scale = 0` (no CFG).

    (`SDCFGCutoffCallback` itself edits Stable Diffusion's `prompt_embeds`, laid out [uncond; cond]; CineDub has no such
    tensor, and its CFG batch is [cond; null].)"""

    tensor_inputs = []

    def callback_fn(self, pipeline, step_index, timestep, callback_kwargs):
        if step_index == self.config.cutoff_step_index:
            pipeline._guidance_scale = 0.0
        return callback_kwargs


class RecordCallback(PipelineCallback):
    tensor_inputs = ["latents", "audio_context", "transcript_context", "global_embeds", "sync_embeds"]

    def __init__(self):
        super().__init__(cutoff_step_ratio=None, cutoff_step_index=0)
        self.steps, self.shapes = [], []

    def callback_fn(self, pipeline, step_index, timestep, callback_kwargs):
        self.steps.append(step_index)
        self.shapes.append({k: tuple(v.shape) for k, v in callback_kwargs.items()})
        return callback_kwargs


def _count_transformer_rows(pipe) -> tuple[list[int], object]:
    rows: list[int] = []
    handle = pipe.transformer.register_forward_pre_hook(lambda module, args: rows.append(args[0].shape[0]))
    return rows, handle


def test_a_pipeline_callback_stops_guidance_and_multi_callbacks_see_every_tensor(pipe):
    record = RecordCallback()
    callbacks = MultiPipelineCallbacks([StopGuidanceCallback(cutoff_step_ratio=None, cutoff_step_index=1), record])
    rows, handle = _count_transformer_rows(pipe)
    try:
        pipe(**_inputs(pipe, 2), guidance_scale=7.0, callback_on_step_end=callbacks)
    finally:
        handle.remove()
    assert rows == [4, 4, 2, 2]  # [cond; null] for steps 0-1, the conditional pass alone after the cut-off
    assert record.steps == [0, 1, 2, 3]
    assert record.shapes[0]["latents"] == (2, 8, 50) and record.shapes[0]["sync_embeds"][:2] == (2, 50)
    assert set(record.shapes[0]) == set(RecordCallback.tensor_inputs)
    assert not pipe.do_classifier_free_guidance and pipe.guidance_scale == 0.0


def test_callback_steps_are_global_across_reference_groups(pipe):
    """Rows with and without a reference voice run as two groups; a callback still sees each step once, whole."""
    seen = []
    references = [None, torch.randn(192).numpy()]  # row 1 has a (tiny-window) reference voice
    pipe(
        **_inputs(pipe, 2),
        reference_audio=references,
        callback_on_step_end=lambda p, i, t, kw: seen.append((i, kw["latents"].shape[0])) or kw,
    )
    assert seen == [(0, 2), (1, 2), (2, 2), (3, 2)]


def test_a_callback_can_edit_the_condition_tensors(pipe):
    def drop_transcript(p, i, t, kw):
        return {"transcript_context": torch.zeros_like(kw["transcript_context"])} if i == 0 else {}

    plain = pipe(**_inputs(pipe), generator=torch.Generator().manual_seed(0)).audios
    edited = pipe(
        **_inputs(pipe),
        generator=torch.Generator().manual_seed(0),
        callback_on_step_end=drop_transcript,
        callback_on_step_end_tensor_inputs=["transcript_context"],
    ).audios
    assert not np.allclose(plain, edited, atol=1e-4)


def test_guidance_properties_follow_the_call(pipe):
    pipe(**_inputs(pipe, 2), guidance_scale=[7.0, 1.0], callback_on_step_end=None)
    assert pipe.guidance_scale == [7.0, 1.0] and pipe.do_classifier_free_guidance
    pipe(**_inputs(pipe), guidance_scale=1.0)
    assert not pipe.do_classifier_free_guidance
    with pytest.raises(ValueError, match="`guidance_scale` must be a number >= 0"):
        pipe(**_inputs(pipe), guidance_scale=-3)


def test_a_folders_default_guidance_is_used_saved_reloaded_and_kept_by_from_pipe(pipe, tmp_path):
    assert pipe.task_guidance == {"v2a": 2.5, "v2s": 7.0, "v2sa": 7.0}  # the released defaults
    tuned = CineDubPipeline.from_pipe(pipe, default_guidance={"v2sa": 1.0})
    assert tuned.task_guidance == {"v2a": 2.5, "v2s": 7.0, "v2sa": 1.0}
    rows, handle = _count_transformer_rows(tuned)
    try:
        by_default = tuned(**_inputs(tuned), generator=torch.Generator().manual_seed(0), output_type="latent").audios
    finally:
        handle.remove()
    assert rows == [1, 1, 1, 1] and tuned.guidance_scale == 1.0  # no [cond; null] batch: guidance 1 is off
    given = pipe(**_inputs(pipe), guidance_scale=1.0, generator=torch.Generator().manual_seed(0), output_type="latent")
    torch.testing.assert_close(by_default, given.audios, rtol=0, atol=0)
    tuned.save_pretrained(tmp_path / "tuned")
    assert CineDubPipeline.from_pretrained(tmp_path / "tuned").task_guidance == tuned.task_guidance
    assert CineDubPipeline.from_pipe(tuned).task_guidance == tuned.task_guidance
    for bad, message in (({"v2x": 1.0}, "unknown task 'v2x'"), ({"v2s": -1.0}, r"default_guidance\['v2s'\]` must be")):
        with pytest.raises(ValueError, match=message):
            CineDubPipeline.from_pipe(pipe, default_guidance=bad)


def test_attention_kwargs_scale_a_lora_adapter(converted):
    from peft import LoraConfig

    transformer, vae = copy.deepcopy(converted[0]), converted[1]  # peft leaves wrappers: keep the shared one clean
    pipe = CineDubPipeline(vae=vae, transformer=transformer, scheduler=ode_sampler())
    pipe.set_progress_bar_config(disable=True)
    seed = dict(generator=torch.Generator().manual_seed(0))
    plain = pipe(**_inputs(pipe), **seed).audios
    transformer.add_adapter(LoraConfig(r=4, target_modules=["to_q", "to_k", "to_v"], init_lora_weights=False))
    try:
        off = pipe(**_inputs(pipe), attention_kwargs={"scale": 0.0}, generator=torch.Generator().manual_seed(0)).audios
        on = pipe(**_inputs(pipe), attention_kwargs={"scale": 1.0}, generator=torch.Generator().manual_seed(0)).audios
    finally:
        transformer.delete_adapters("default")
    assert _relative(off, plain) < 1e-6 and _relative(on, plain) > 1e-2


# ----------------------------------------------------------------------------------------------------------------------
# Checks first; loading, dtypes, offload order
# ----------------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def full_pipe():
    pipe = tiny_pipeline()
    pipe.set_progress_bar_config(disable=True)
    return pipe


@pytest.mark.parametrize(
    ("override", "message"),
    [
        (dict(num_inference_steps=0), "`num_inference_steps` must be a positive integer"),
        (dict(guidance_scale=-3.0), "`guidance_scale` must be a number >= 0"),
        (dict(transcript="A man says: <S>hi"), "closing"),
        (dict(task="v2a"), "v2a request needs no transcript"),
        (dict(output_type="wav"), "`output_type` must be"),
    ],
)
def test_bad_arguments_are_reported_before_any_encoder_runs(full_pipe, tmp_path, override, message):
    video = make_test_video(tmp_path / "clip.mp4", seconds=1.0)
    calls = []
    hooks = [
        getattr(full_pipe, name).register_forward_pre_hook(lambda *a, name=name: calls.append(name))
        for name in ("video_encoder", "image_encoder", "text_encoder")
    ]
    try:
        with pytest.raises(ValueError, match=message):
            full_pipe(**{"video": str(video), "transcript": "A man says: <S>hi<E>", **override})
    finally:
        for hook in hooks:
            hook.remove()
    assert calls == []


def test_components_run_in_the_declared_cpu_offload_order(full_pipe, tmp_path):
    video = make_test_video(tmp_path / "clip.mp4", seconds=1.0)
    first_use: list[str] = []
    names = full_pipe.model_cpu_offload_seq.split("->")

    def hook(name):
        return lambda *args: None if name in first_use else first_use.append(name)

    hooks = [getattr(full_pipe, n).register_forward_pre_hook(hook(n)) for n in names if n != "vae"]
    hooks.append(full_pipe.vae.decoder.register_forward_pre_hook(hook("vae")))
    try:
        full_pipe(video=str(video), transcript="A man says: <S>hi<E>", audio_prompt="rain", num_inference_steps=1)
    finally:
        for h in hooks:
            h.remove()
    assert first_use == names


def test_save_load_with_a_variant_and_without_optional_components(pipe, tmp_path):
    """The official tiny pipeline has no text, image or video encoders: it loads and runs on precomputed states."""
    pipe.save_pretrained(tmp_path / "plain")
    pipe.save_pretrained(tmp_path / "variant", variant="fp16")
    assert list((tmp_path / "variant" / "transformer").glob("*.fp16.safetensors"))
    expected = pipe(**_inputs(pipe), generator=torch.Generator().manual_seed(0)).audios
    for folder, kwargs in ((tmp_path / "plain", {}), (tmp_path / "variant", {"variant": "fp16"})):
        loaded = CineDubPipeline.from_pretrained(folder, **kwargs)
        loaded.set_progress_bar_config(disable=True)
        assert loaded.text_encoder is None and loaded.video_encoder is None
        for name in ("transformer", "vae"):  # the weights come back bit for bit
            ours, theirs = getattr(pipe, name).state_dict(), getattr(loaded, name).state_dict()
            assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours), name
        out = loaded(**_inputs(loaded), generator=torch.Generator().manual_seed(0)).audios
        # equal weights, but safetensors maps them at addresses that are not 64-byte aligned, so the CPU kernels take
        # other SIMD paths: float32 rounding, not bitwise; the 4 SDE steps amplify it to 4e-5 to 1.1e-4 (seen), as
        # the addresses fall
        assert relative_error(torch.as_tensor(out), torch.as_tensor(expected)) < 1e-3


def test_dtype_dict_alias_and_to(pipe, tmp_path):
    pipe.save_pretrained(tmp_path / "p")
    mixed = CineDubPipeline.from_pretrained(
        tmp_path / "p", dtype={"transformer": torch.bfloat16, "default": torch.float32}
    )
    assert mixed.transformer.dtype == torch.bfloat16 and mixed.vae.dtype == torch.float32
    mixed.set_progress_bar_config(disable=True)
    audio = mixed(**_inputs(mixed), generator=torch.Generator().manual_seed(0)).audios
    reference = pipe(**_inputs(pipe), generator=torch.Generator().manual_seed(0)).audios
    assert np.isfinite(audio).all() and np.abs(audio - reference).max() < 0.2 * np.abs(reference).max() + 1e-3
    every = CineDubPipeline.from_pretrained(tmp_path / "p", dtype=torch.bfloat16)
    assert every.transformer.dtype == every.vae.dtype == torch.bfloat16
    assert every.to(torch.float32).transformer.dtype == torch.float32


# ----------------------------------------------------------------------------------------------------------------------
# Schedulers: deterministic solvers converge to one solution; stochastic ones keep its scale
# ----------------------------------------------------------------------------------------------------------------------

REFERENCE_STEPS, STEPS = 100, 50
# max |x - x_ref| / max |x_ref| of 50 steps against the 100-step EDM DPM-Solver++(2M) solution, no CFG: the tolerance
# is about twice what was measured (README table). Heun needs Karras sigmas (with the cosine betas' first gap,
# sigma 20291 -> 31, its correction step diverges: 1.9 at 50 steps, 0.35 at 100).
DETERMINISTIC = {
    EDMDPMSolverMultistepScheduler: (3e-2, {}),
    DPMSolverMultistepScheduler: (2e-2, {}),
    UniPCMultistepScheduler: (2e-2, {}),
    DPMSolverSinglestepScheduler: (3e-2, {}),
    DEISMultistepScheduler: (3e-2, {}),
    LMSDiscreteScheduler: (2e-2, {}),
    KDPM2DiscreteScheduler: (7e-2, {}),
    PNDMScheduler: (6e-2, {}),
    DDIMScheduler: (1.3e-1, {}),
    EulerDiscreteScheduler: (1.3e-1, {}),
    EDMEulerScheduler: (2.5e-1, {}),
    HeunDiscreteScheduler: (1.2e-1, {"use_karras_sigmas": True}),
}
STOCHASTIC = [DDPMScheduler, EulerAncestralDiscreteScheduler, KDPM2AncestralDiscreteScheduler, DPMSolverSDEScheduler]


@pytest.fixture(scope="module")
def scheduler_reference(pipe):
    noise = torch.randn(1, 8, 50, generator=torch.Generator().manual_seed(11))
    pipe.scheduler = ode_sampler()
    inputs = {**_inputs(pipe), "guidance_scale": 1.0, "output_type": "latent", "num_inference_steps": REFERENCE_STEPS}
    solution = pipe(**inputs, latents=noise).audios
    pipe.scheduler = CosineDPMSolverMultistepScheduler(**released_scheduler_config())
    return noise, inputs, solution


def _run_with(pipe, scheduler, noise, inputs) -> torch.Tensor:
    released = pipe.scheduler
    pipe.scheduler = scheduler
    try:
        return pipe(
            **{**inputs, "num_inference_steps": STEPS}, latents=noise, generator=torch.Generator().manual_seed(1)
        ).audios
    finally:
        pipe.scheduler = released


@pytest.mark.parametrize("scheduler_cls", list(DETERMINISTIC), ids=lambda c: c.__name__)
def test_deterministic_schedulers_converge_to_the_same_solution(pipe, scheduler_reference, scheduler_cls):
    noise, inputs, solution = scheduler_reference
    tolerance, overrides = DETERMINISTIC[scheduler_cls]
    x = _run_with(pipe, scheduler_cls.from_config(pipe.scheduler.config, **overrides), noise, inputs)  # the idiom
    error = ((x - solution).abs().max() / solution.abs().max()).item()
    assert error < tolerance, f"{scheduler_cls.__name__} {overrides}: {error:.2e}"


@pytest.fixture(scope="module")
def released_sde_sample(pipe, scheduler_reference) -> torch.Tensor:
    noise, inputs, _ = scheduler_reference
    return _run_with(pipe, CosineDPMSolverMultistepScheduler(**released_scheduler_config()), noise, inputs)


@pytest.mark.parametrize("scheduler_cls", STOCHASTIC, ids=lambda c: c.__name__)
def test_stochastic_schedulers_keep_the_scale_of_the_released_sampler(
    pipe, scheduler_reference, released_sde_sample, scheduler_cls
):
    """Measured std ratios to the released DPM-Solver++(2M) SDE: DDPM 0.80, Euler ancestral 0.80, KDPM2 ancestral
    1.00, DPM-Solver SDE 0.96 (before the fix the multistep solvers exploded to 1e5 and DDPM clipped to 1)."""
    noise, inputs, _ = scheduler_reference
    x = _run_with(pipe, scheduler_cls.from_config(pipe.scheduler.config), noise, inputs)
    assert torch.isfinite(x).all()
    assert 0.6 < (x.std() / released_sde_sample.std()).item() < 1.5
    assert x.abs().max() > 1.5  # not clipped to [-1, 1]


@pytest.mark.parametrize("scheduler_cls", [*DETERMINISTIC, *STOCHASTIC], ids=lambda c: c.__name__)
def test_the_plain_from_config_idiom_builds_every_scheduler_for_the_model(pipe, scheduler_cls):
    """`pipe.scheduler = X.from_config(pipe.scheduler.config)` gives the cosine betas, v-prediction, no clipping and a
    first step at full noise, wherever the class has the setting (DDIM / DDPM sampled at 0.2 of the scale before)."""
    parameters = inspect.signature(scheduler_cls.__init__).parameters
    released = pipe.scheduler
    try:
        pipe.scheduler = scheduler_cls.from_config(released.config)
        config = pipe.scheduler.config
        assert type(pipe.scheduler) is scheduler_cls
        expected = {
            "beta_schedule": "squaredcos_cap_v2",
            "prediction_type": "v_prediction",
            "clip_sample": False,
            "thresholding": False,
        }
        for key, value in expected.items():
            if key in parameters:
                assert config[key] == value, key
        if "timestep_spacing" in parameters:
            default = parameters["timestep_spacing"].default
            assert config.timestep_spacing == ("trailing" if default == "leading" else default)
        if hasattr(pipe.scheduler, "alphas_cumprod"):
            cosine = scheduler_cls(beta_schedule="squaredcos_cap_v2", num_train_timesteps=config.num_train_timesteps)
            assert torch.equal(pipe.scheduler.alphas_cumprod, cosine.alphas_cumprod)
    finally:
        pipe.scheduler = released


def test_a_scheduler_setting_the_caller_chose_is_kept(pipe):
    released = pipe.scheduler
    try:
        pipe.scheduler = DDIMScheduler.from_config(released.config, beta_schedule="linear", clip_sample=True)
        assert pipe.scheduler.config.beta_schedule == "linear" and pipe.scheduler.config.clip_sample is True
        assert pipe.scheduler.config.timestep_spacing == "trailing"  # left at the class default: fixed
        explicit = DDPMScheduler(
            beta_schedule="squaredcos_cap_v2",
            clip_sample=False,
            prediction_type="v_prediction",
            timestep_spacing="leading",
        )
        pipe.scheduler = explicit
        assert pipe.scheduler is explicit  # nothing defaulted that matters: the very object
    finally:
        pipe.scheduler = released


def test_a_pipeline_saved_with_ddim_loads_it_unchanged_and_without_warnings(pipe, tmp_path, caplog):
    released = pipe.scheduler
    try:
        pipe.scheduler = DDIMScheduler.from_config(released.config)
        pipe.save_pretrained(tmp_path / "ddim")
    finally:
        pipe.scheduler = released
    diffusers_logger = logging.getLogger("diffusers")  # it does not propagate to the root logger caplog watches
    diffusers_logger.addHandler(caplog.handler)
    try:
        with caplog.at_level(logging.WARNING, logger="diffusers"):
            loaded = CineDubPipeline.from_pretrained(tmp_path / "ddim")
            ddim_config = loaded.scheduler.config
            loaded.scheduler = DDPMScheduler.from_config(ddim_config)
            loaded.scheduler = CosineDPMSolverMultistepScheduler.from_config(ddim_config)  # and back
            CosineDPMSolverMultistepScheduler.from_config({**released.config, "clip_sample": False})  # the check works
    finally:
        diffusers_logger.removeHandler(caplog.handler)
    unexpected = [r.getMessage() for r in caplog.records if "not expected" in r.getMessage()]
    assert len(unexpected) == 1 and "'clip_sample': False" in unexpected[0], unexpected
    ddim = CineDubPipeline.from_pretrained(tmp_path / "ddim").scheduler
    assert isinstance(ddim, DDIMScheduler)
    assert (ddim.config.beta_schedule, ddim.config.clip_sample) == ("squaredcos_cap_v2", False)


def test_a_transformer_cache_runs_in_the_pipeline_and_skips_blocks(converted):
    """`transformer.enable_cache(...)` works in a real call: the pipeline gives the hooks a cache context per group of
    rows; FirstBlockCache skips the later blocks on steps whose first block changes the residual by less than its
    threshold (its accuracy is tested on the model itself, in test_transformer_conformance.py)."""
    from diffusers import FirstBlockCacheConfig

    transformer, vae = copy.deepcopy(converted[0]), converted[1]  # the cache hooks stay on the copy
    pipe = CineDubPipeline(vae=vae, transformer=transformer, scheduler=ode_sampler())
    pipe.set_progress_bar_config(disable=True)
    inputs = {**_inputs(pipe, 2), "num_inference_steps": 4, "output_type": "latent"}
    references = [None, torch.randn(192).numpy()]  # two groups, each with its own cache state
    last_block_calls: list[int] = []
    # the block's feed-forward runs only when the block does (a skipped block is still called, then returns early)
    transformer.transformer_blocks[-1].ff.register_forward_pre_hook(lambda *args: last_block_calls.append(1))
    plain = pipe(**inputs, reference_audio=references, generator=torch.Generator().manual_seed(0)).audios
    uncached_calls = len(last_block_calls)
    last_block_calls.clear()
    transformer.enable_cache(FirstBlockCacheConfig(threshold=0.5))
    cached = pipe(**inputs, reference_audio=references, generator=torch.Generator().manual_seed(0)).audios
    assert uncached_calls == 8 and 2 <= len(last_block_calls) < uncached_calls  # 4 steps x 2 groups, then fewer
    assert torch.isfinite(cached).all() and not torch.equal(cached, plain)
    transformer.disable_cache()
    again = pipe(**inputs, reference_audio=references, generator=torch.Generator().manual_seed(0)).audios
    assert torch.equal(again, plain)
