"""CineDubPipeline on the official tiny model: the full sampling run, scheduler swaps, batching, and call options."""

import json

import numpy as np
import pytest
import torch
from diffusers import (
    CosineDPMSolverMultistepScheduler,
    DDIMScheduler,
    DDPMScheduler,
    EDMDPMSolverMultistepScheduler,
)

from _helpers import FIXTURES, assert_parity
from cinedub_diffusers import CineDubPipeline
from cinedub_diffusers.pipelines.pipeline_cinedub import released_scheduler_config
from cinedub_diffusers.testing import TRANSCRIPT_NULL, golden_inputs, ode_sampler


@pytest.fixture(scope="module")
def pipe(converted):
    transformer, vae = converted
    return CineDubPipeline(vae=vae, transformer=transformer, scheduler=ode_sampler())


def golden_request(golden, golden_meta, case: str) -> dict:
    """The fixture's rows as pipeline arguments: raw features (row 1 masked as requested) and encoder states."""
    rows = golden_meta["metadata"][case]
    return dict(
        **golden_inputs(golden, golden_meta, case),
        transcript=[r["trans_cap"] for r in rows],  # "none_speech" marks row 0
        audio_prompt=[r["text_prompt"] for r in rows],  # "clean speech" marks row 1
        duration=[r["seconds_total"] for r in rows],
        num_inference_steps=golden_meta["sampling"][case]["steps"],
        guidance_scale=golden_meta["sampling"][case]["cfg_scale"],
    )


# 8 CFG-7 steps amplify float32 noise (the fixture README measured 6.5e-5 from the thread count alone): 1e-3.
SAMPLING_TOL = 1e-3


def test_deterministic_dpmpp_2m_reproduces_the_official_sampling_run(pipe, golden, golden_meta):
    """Case A (no reference voice): from the recorded noise, every step and the final latents match."""
    steps = []
    out = pipe(
        **golden_request(golden, golden_meta, "A"),
        latents=golden["sampleA.noise"],
        output_type="latent",
        callback_on_step_end=lambda p, i, t, kw: steps.append(kw["latents"].clone()) or {},
    )
    assert_parity("sampleA.sigmas", pipe.scheduler.sigmas, golden["sampleA.sigmas"], tol=1e-6)
    for i in range(1, 8):
        assert_parity(f"sampleA.step_x[{i}]", steps[i - 1], golden["sampleA.step_x"][i], tol=SAMPLING_TOL)
    assert_parity("sampleA.latent_final", out.audios, golden["sampleA.latent_final"], tol=SAMPLING_TOL)


def test_seeded_generator_follows_the_released_rng_order(pipe, golden, golden_meta):
    """Case B: the reference-voice VAE noise, then the initial noise, from one seed, as the released code draws them."""
    request = golden_request(golden, golden_meta, "B")
    waves = torch.stack([golden[f"inputs.audio_prompt_wave.{i}"] for i in range(3)])  # packed [3, 1, 192]
    seed = golden_meta["sampling"]["B"]["seed"]
    out = pipe(**request, reference_audio=waves, generator=torch.Generator().manual_seed(seed), output_type="pt")
    assert out.audio_lengths == [round(d / 2.0 * 400) for d in request["duration"]]  # of the tiny 2 s (400 samples)
    for i, length in enumerate(out.audio_lengths):
        audio = out.audios[i, :, :length]
        assert not out.audios[i, :, length:].any()  # zero after the row's clip
        assert_parity(
            f"sampleB.audio_decoded[{i}]",
            audio,
            golden["sampleB.audio_decoded"][i, :, : audio.shape[-1]],
            tol=SAMPLING_TOL,
        )


@pytest.mark.parametrize(
    "scheduler_cls", [CosineDPMSolverMultistepScheduler, DDPMScheduler, DDIMScheduler, EDMDPMSolverMultistepScheduler]
)
def test_schedulers_swap_in_with_from_config(converted, golden, golden_meta, scheduler_cls):
    transformer, vae = converted
    released = CosineDPMSolverMultistepScheduler(**released_scheduler_config())
    pipe = CineDubPipeline(vae=vae, transformer=transformer, scheduler=scheduler_cls.from_config(released.config))
    assert pipe.scheduler.config.prediction_type == "v_prediction"
    request = {**golden_request(golden, golden_meta, "A"), "num_inference_steps": 4}
    out = pipe(**request, generator=torch.Generator().manual_seed(0), output_type="np")
    assert out.audios.shape == (3, 1, 400) and out.audio_lengths == [400, 300, 240]  # 2.0, 1.5, 1.2 of 2 s
    assert all(np.isfinite(a).all() and np.abs(a).max() > 0 for a in out.audios)


def test_rows_with_and_without_a_reference_each_get_what_they_get_alone(pipe, golden, golden_meta):
    """Released quirk NOT copied: one row without a reference does not drop the others' references."""
    request = golden_request(golden, golden_meta, "B")
    request["num_inference_steps"] = 3
    waves = [golden[f"inputs.audio_prompt_wave.{i}"][0].numpy() for i in range(3)]
    noise = torch.randn(3, 8, 50, generator=torch.Generator().manual_seed(3))
    mixed = pipe(**request, reference_audio=[waves[0], None, waves[2]], latents=noise, output_type="latent").audios

    def alone(i, reference):
        single = {
            k: (v[i : i + 1] if isinstance(v, torch.Tensor) else [v[i]]) if isinstance(v, list | torch.Tensor) else v
            for k, v in request.items()
        }
        return pipe(
            **single,
            reference_audio=reference,
            latents=noise[i : i + 1],
            output_type="latent",
            generator=torch.Generator().manual_seed(0),
        ).audios[0]

    # the VAE noise of a reference depends on the draw; compare rows without one exactly, with one in structure
    torch.testing.assert_close(mixed[1], alone(1, None), rtol=1e-4, atol=1e-4)
    dropped = pipe(**request, reference_audio=None, latents=noise, output_type="latent").audios
    assert not torch.allclose(mixed[0], dropped[0], atol=1e-3)  # row 0 kept its reference


def test_mixed_task_batch_uses_per_task_guidance(pipe, golden, golden_meta):
    request = golden_request(golden, golden_meta, "A")
    request.update(num_inference_steps=2, guidance_scale=None)
    noise = torch.randn(3, 8, 50, generator=torch.Generator().manual_seed(1))
    defaults = pipe(**request, latents=noise, output_type="latent").audios
    explicit = pipe(**{**request, "guidance_scale": [2.5, 7.0, 7.0]}, latents=noise, output_type="latent").audios
    assert torch.equal(defaults, explicit)
    other = pipe(**{**request, "guidance_scale": 7.0}, latents=noise, output_type="latent").audios
    assert not torch.allclose(other[0], defaults[0]) and torch.allclose(other[1:], defaults[1:])


def test_callback_can_interrupt(pipe, golden, golden_meta):
    seen = []

    def stop_after_two(p, i, t, kwargs):
        seen.append(i)
        p._interrupt = i >= 1
        return kwargs

    pipe(**golden_request(golden, golden_meta, "A"), callback_on_step_end=stop_after_two, output_type="latent")
    assert seen == [0, 1]


@pytest.mark.parametrize(
    "override, message",
    [
        (dict(task="v2a"), "row 1: a v2a request needs no transcript"),
        (dict(duration=2.5), "the model generates 2 s at a time"),
        (dict(output_type="wav"), "`output_type` must be"),
        (dict(transcript=["x", "y"]), "has 2 entries but the batch has 3 rows"),
        (dict(transcript=["A man: <S>hi", "B: <S>yes<E>", "C: <S>no<E>"], transcript_embeds=None), "without a closing"),
    ],
)
def test_bad_input_is_a_clear_error(pipe, golden, golden_meta, override, message):
    with pytest.raises(ValueError, match=message):
        pipe(**{**golden_request(golden, golden_meta, "A"), **override})


def test_converted_folder_loads_as_a_pipeline(tmp_path, golden, golden_meta):
    from cinedub_diffusers.conversion import convert

    folder = convert(
        checkpoint=FIXTURES / "official_tiny.ckpt",
        model_config=FIXTURES / "model_config.json",
        output=tmp_path / "m",
        text_encoder=str(FIXTURES / "weights/google/t5gemma-ml-ml-ul2"),
        audio_text_encoder=str(FIXTURES / "weights/google/flan-t5-base"),
    )
    pipe = CineDubPipeline.from_pretrained(folder)
    assert type(pipe.scheduler).__name__ == "CosineDPMSolverMultistepScheduler"
    assert pipe.text_encoder is not None and pipe.audio_tokenizer is not None
    request = golden_request(golden, golden_meta, "A")
    for key in ("transcript_embeds", "transcript_attention_mask", "audio_prompt_embeds", "audio_prompt_attention_mask"):
        request.pop(key)  # encode the texts with the folder's own encoders
    out = pipe(**{**request, "num_inference_steps": 2}, generator=torch.Generator().manual_seed(0))
    assert out.audios.shape == (3, 1, 400) and out.audio_lengths == [400, 300, 240]
    index = json.loads((folder / "model_index.json").read_text())
    assert all(index[name][1] == type(c).__name__ for name, c in pipe.components.items() if c is not None)


def test_text_encoders_reproduce_the_recorded_t5_states(converted, golden, golden_meta):
    """Released: flan-T5 in float16. On CPU in float16 the tiny encoder matches to ~1e-3 of its scale."""
    from transformers import AutoTokenizer, T5EncoderModel

    path = FIXTURES / "weights/google/flan-t5-base"
    encoder = T5EncoderModel.from_pretrained(path, dtype=torch.float16)
    transformer, vae = converted
    pipe = CineDubPipeline(
        vae=vae,
        transformer=transformer,
        scheduler=ode_sampler(),
        audio_text_encoder=encoder,
        audio_tokenizer=AutoTokenizer.from_pretrained(path),
    )
    prompts = [None if r["text_prompt"] == "clean speech" else r["text_prompt"] for r in golden_meta["metadata"]["A"]]
    embeds, mask = pipe.encode_audio_prompt(prompts, torch.device("cpu"))
    assert torch.equal(mask[[0, 2]], golden["condA.t5.attention_mask"]) and not mask[1].any()
    assert_parity(
        "condA.t5.last_hidden_state (fp16 CPU)",
        embeds[[0, 2]],
        golden["condA.t5.last_hidden_state_fp16_as_fp32"],
        tol=5e-3,
    )


def test_transcript_tokenizer_and_bf16_encoder_reproduce_the_released_states(tmp_path, golden, golden_meta):
    """The converter's T5Gemma tokenizer gives the released ids (left padding, Metaspace 'first'), and the encoder
    run in bfloat16, as released, gives the recorded states bit for bit."""
    from cinedub_diffusers.conversion import convert

    folder = convert(
        checkpoint=FIXTURES / "official_tiny.ckpt",
        model_config=FIXTURES / "model_config.json",
        output=tmp_path / "m",
        text_encoder=str(FIXTURES / "weights/google/t5gemma-ml-ml-ul2"),
        audio_text_encoder=str(FIXTURES / "weights/google/flan-t5-base"),
    )
    # as released: the encoder *loaded* in bfloat16 (transformers keeps its fp32-only modules; a cast would not)
    pipe = CineDubPipeline.from_pretrained(
        folder, torch_dtype={"text_encoder": torch.bfloat16, "default": torch.float32}
    )
    assert pipe.text_encoder.dtype == torch.bfloat16 and pipe.transformer.dtype == torch.float32
    transcripts = [None if r["trans_cap"] == "none_speech" else r["trans_cap"] for r in golden_meta["metadata"]["A"]]
    tokens = pipe.tokenizer(
        [t for t in transcripts if t], truncation=True, max_length=20, padding="max_length", return_tensors="pt"
    )
    assert torch.equal(tokens.input_ids, golden["condA.gemma.input_ids"])
    embeds, mask = pipe.encode_transcript(transcripts, torch.device("cpu"))
    assert torch.equal(mask[1:], golden["condA.gemma.attention_mask"])
    assert_parity(
        "condA.gemma.last_hidden_state (bf16)", embeds[1:], golden["condA.gemma.last_hidden_state_bf16_as_fp32"]
    )
    with torch.no_grad():
        conditions = pipe.transformer.embed_conditions(
            transcript_embeds=embeds,
            transcript_attention_mask=mask,
            transcript_is_null=torch.tensor(TRANSCRIPT_NULL),
            clip_embeds=[golden[f"inputs.clip_raw.{i}"] for i in range(3)],
            sync_embeds=[golden[f"inputs.sync_raw.{i}"] for i in range(3)],
            seconds_total=torch.ones(3),
        )
    assert_parity(
        "condA.trans_cap (tokenizer + bf16 encoder)", conditions.transcript_context, golden["condA.trans_cap"]
    )
