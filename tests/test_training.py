"""Training: the objective's conventions, task routing, condition dropout, feature shards, and the two scripts run for
real (a few steps of each stage, exact resume, two processes against one, the output folder dubbing)."""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from _helpers import run_training_script as _run
from _helpers import training_script as _script
from cinedub_diffusers import CineDubPipeline
from cinedub_diffusers.pipelines.pipeline_cinedub import CineDubPipeline as _Pipeline
from cinedub_diffusers.synthetic import SynthOptions, generate_corpus
from cinedub_diffusers.testing import tiny_pipeline
from cinedub_diffusers.training_utils import (
    CONDITION_GROUPS,
    CineDubTrainingObjective,
    EpochSampler,
    FeatureDataset,
    ObjectiveConfig,
    choose_task,
    drop_conditions,
    masked_mse,
    mix_at_snr,
    parse_probs,
    row_generator,
    stage_tasks,
    v_objective,
)
from harness import usable_rows

ROOT = Path(__file__).resolve().parents[1]


def _weights(folder: Path) -> dict[str, torch.Tensor]:
    return load_file(str(folder / "transformer" / "diffusion_pytorch_model.safetensors"))


# ----------------------------------------------------------------------------------------------------------------------
# Data: a small CineDub-Synth corpus, the tiny pipeline, and its features (with two bad rows)
# ----------------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("training")
    options = SynthOptions(duration=(3.0, 3.0), size=(128, 96), speakers=(1, 2), test_fraction=0.0)
    manifest = generate_corpus(root / "synth", clips=6, seed=4, options=options, workers=1)
    with manifest.open("a") as f:
        f.write(json.dumps({"id": "missing_video", "video_path": "nowhere.mp4", "wav": "nowhere.wav"}) + "\n")
        f.write("{not json\n")
    pipe_dir = root / "tiny"
    tiny_pipeline().save_pretrained(pipe_dir)
    features = root / "features"
    _run(
        "precompute_features",
        "--manifest",
        str(manifest),
        "--pretrained_model_name_or_path",
        str(pipe_dir),
        "--output_dir",
        str(features),
        "--rows_per_shard",
        "3",
    )
    return {"root": root, "manifest": manifest, "pipe": pipe_dir, "features": features}


def _train(data, output: Path, *extra: str, stage: str = "linguistic", base: Path | None = None) -> Path:
    _run(
        "train_cinedub",
        "--pretrained_model_name_or_path",
        str(base or data["pipe"]),
        "--train_data_dir",
        str(data["features"]),
        "--output_dir",
        str(output),
        "--stage",
        stage,
        "--train_batch_size",
        "2",
        "--learning_rate",
        "1e-3",
        "--num_validation_rows",
        "0",
        *extra,
    )
    return output


# ----------------------------------------------------------------------------------------------------------------------
# The objective
# ----------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scheduler_config", ["released", "ode"])
def test_v_target_is_what_the_pipelines_sampler_reads(scheduler_config):
    """At every sigma of the released sampler: the pipeline's model time and input scaling give exactly the training
    time and noised input, and the training target, read back by the scheduler, is the clean latent; an oracle that
    predicts that target, sampled with the pipeline's scheduler loop, lands on the clean latent."""
    from diffusers import CosineDPMSolverMultistepScheduler, EDMDPMSolverMultistepScheduler

    from cinedub_diffusers.pipelines.pipeline_cinedub import (
        model_time,
        released_ode_scheduler_config,
        released_scheduler_config,
    )

    if scheduler_config == "released":
        scheduler = CosineDPMSolverMultistepScheduler(**released_scheduler_config())
    else:
        scheduler = EDMDPMSolverMultistepScheduler(**released_ode_scheduler_config())
    scheduler.set_timesteps(30)
    generator = torch.Generator().manual_seed(0)
    x0 = torch.randn(2, 4, 50, generator=generator)
    noise = torch.randn(2, 4, 50, generator=generator)
    for sigma in scheduler.sigmas[:-1]:
        t = model_time(sigma).expand(2)
        noised, target = v_objective(x0, noise, t)
        sample = x0 + sigma * noise  # the sampler's (VE) state
        torch.testing.assert_close(scheduler.precondition_inputs(sample, sigma), noised, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(scheduler.precondition_outputs(sample, target, sigma), x0, rtol=1e-4, atol=1e-4)

    latents = torch.randn(2, 4, 50, generator=generator) * scheduler.init_noise_sigma
    for step_t in scheduler.timesteps:
        model_input = scheduler.scale_model_input(latents, step_t)
        t = _Pipeline._model_time(scheduler, step_t).expand(2)
        alpha, sigma = torch.cos(t * torch.pi / 2)[:, None, None], torch.sin(t * torch.pi / 2)[:, None, None]
        eps = (model_input - alpha * x0) / sigma  # the noise the oracle sees in its input
        oracle_v = alpha * eps - sigma * x0
        kwargs = {"generator": generator} if scheduler_config == "released" else {}
        latents = scheduler.step(oracle_v, step_t, latents, **kwargs).prev_sample
    torch.testing.assert_close(latents, x0, rtol=1e-3, atol=1e-3)


def test_masked_mse_counts_only_real_frames_and_each_row_alone():
    generator = torch.Generator().manual_seed(0)
    prediction, target = torch.randn(3, 4, 20, generator=generator), torch.randn(3, 4, 20, generator=generator)
    lengths = torch.tensor([20, 12, 5])
    loss = masked_mse(prediction, target, lengths)
    for i, n in enumerate(lengths.tolist()):
        torch.testing.assert_close(loss[i], ((prediction[i, :, :n] - target[i, :, :n]) ** 2).mean())
    changed = prediction.clone()
    changed[1, :, 12:] += 100.0  # padding of row 1
    changed[2, :, 5:] -= 7.0
    torch.testing.assert_close(masked_mse(changed, target, lengths), loss, rtol=0, atol=0)
    changed[1, 0, 11] = target[1, 0, 11] + 10.0  # a real frame
    assert masked_mse(changed, target, lengths)[1] > loss[1]


def test_prepended_reference_tokens_are_not_in_the_prediction(data):
    """The transformer's output (the loss's input) is the latent frames only, with or without 75 reference tokens."""
    dataset = FeatureDataset(data["features"])
    row = next(dataset[i] for i in range(len(dataset)) if "reference_mean" in dataset[i])
    pipe = CineDubPipeline.from_pretrained(data["pipe"])
    objective = CineDubTrainingObjective(pipe.transformer, ObjectiveConfig(seed=1), pipe.window_seconds)
    loss, row_losses, tasks = objective([row], epoch=0)
    assert tasks[0] in ("v2s", "v2sa") and torch.isfinite(loss)
    frames = pipe.transformer.config.sample_frames
    conditions = pipe.transformer.embed_conditions(
        clip_embeds=[row["clip_embeds"]], sync_embeds=[row["sync_embeds"]], seconds_total=torch.tensor([3.0])
    )
    conditions.reference_latents = row["reference_mean"][None]
    out = pipe.transformer(torch.zeros(1, 4, frames), torch.tensor([0.5]), conditions).sample
    assert out.shape == (1, 4, frames)


def test_mix_at_snr_sets_the_power_ratio_and_never_clips():
    rng = np.random.default_rng(0)
    speech = rng.normal(size=16000).astype(np.float32) * 0.01
    effects = rng.normal(size=12000).astype(np.float32) * 0.03  # shorter: zero-padded
    for snr in (-5.0, 0.0, 10.0):
        mix = mix_at_snr(speech, effects, snr)
        measured = 10 * np.log10(np.mean(speech**2) / np.mean((mix - speech) ** 2))
        assert abs(measured - snr) < 1e-3 and len(mix) == 16000
    loud = mix_at_snr(speech * 60, effects, -5.0)  # would clip: the whole mixture is scaled down, the ratio kept
    assert np.abs(loud).max() == pytest.approx(0.99, abs=1e-6)
    base = mix_at_snr(speech, effects, -5.0)
    np.testing.assert_allclose(loud, base * (0.99 / np.abs(base).max()), rtol=1e-4, atol=1e-6)


# ----------------------------------------------------------------------------------------------------------------------
# Tasks and condition dropout
# ----------------------------------------------------------------------------------------------------------------------

META = {
    "v2a": {"latents": ["sfx", "wav"], "has_transcript": False, "has_prompt": True},
    "v2s": {"latents": ["speech", "wav"], "has_transcript": True, "has_prompt": False},
    "v2sa": {
        "latents": ["mix_snr-5", "mix_snr0", "mix_snr10", "sfx", "speech", "wav"],
        "has_transcript": True,
        "has_prompt": True,
    },
    "speech_wav_only": {"latents": ["wav"], "has_transcript": True, "has_prompt": False},
}


def test_each_stage_routes_the_tasks_a_row_supports():
    probs = {"v2a": 0.3, "v2s": 0.4, "v2sa": 0.3}
    assert set(stage_tasks(META["v2sa"], "ambient", probs, (-5, 10))) == {"v2a"}
    assert stage_tasks(META["v2s"], "ambient", probs, (-5, 10)) == {}  # no effects target: not a stage 1 row
    assert set(stage_tasks(META["v2sa"], "linguistic", probs, (-5, 10))) == {"v2a", "v2s", "v2sa"}
    assert stage_tasks(META["speech_wav_only"], "linguistic", probs, (-5, 10)) == {"v2s": (0.4, ["wav"])}
    assert stage_tasks(META["v2a"], "ambient", probs, (-5, 10)) == {"v2a": (1.0, ["sfx"])}
    # v2sa targets: the natural mixture and the synthetic ones inside the range
    assert stage_tasks(META["v2sa"], "linguistic", probs, (0, 10))["v2sa"][1] == ["wav", "mix_snr0", "mix_snr10"]
    with pytest.raises(ValueError, match="stage must be"):
        stage_tasks(META["v2a"], "joint", probs, (0, 1))


def test_task_draws_follow_task_probs():
    probs = {"v2a": 0.2, "v2s": 0.5, "v2sa": 0.3}
    draws = [choose_task(META["v2sa"], "linguistic", probs, (-5, 10), row_generator(0, 0, i))[0] for i in range(3000)]
    for task, p in probs.items():
        share = draws.count(task) / len(draws)
        assert abs(share - p) < 4 * (p * (1 - p) / len(draws)) ** 0.5, (task, share)
    only_speech = [
        choose_task(META["v2sa"], "linguistic", {"v2s": 1.0}, (-5, 10), row_generator(0, 0, i))[0] for i in range(50)
    ]
    assert set(only_speech) == {"v2s"}


def test_condition_dropout_rates_and_the_null_they_drop_to(data):
    pipe = CineDubPipeline.from_pretrained(data["pipe"])
    probs = {"audio": 0.3, "transcript": 0.1, "sync": 0.5, "reference": 0.0}
    objective = CineDubTrainingObjective(pipe.transformer, ObjectiveConfig(dropout_probs=probs), pipe.window_seconds)
    row = {
        "meta": {**META["v2sa"], "row": 0},
        **{f"{n}_{s}": torch.zeros(4, 75) for n in META["v2sa"]["latents"] for s in ("mean", "std")},
    }
    n = 4000
    draws = [objective.draw({**row, "meta": {**row["meta"], "row": i}}, epoch=0)["dropped"] for i in range(n)]
    for group in CONDITION_GROUPS:
        share, p = sum(d[group] for d in draws) / n, probs[group]
        assert abs(share - p) <= 4 * (p * (1 - p) / n) ** 0.5 + 1e-9, (group, share)

    generator = torch.Generator().manual_seed(0)
    conditions = pipe.transformer.embed_conditions(
        clip_embeds=torch.randn(3, 16, 32, generator=generator),
        sync_embeds=torch.randn(3, 48, 24, generator=generator),
        transcript_embeds=torch.randn(3, 5, 16, generator=generator),
        seconds_total=torch.tensor([2.0, 3.0, 4.0]),
    )
    conditions.reference_latents = torch.randn(3, 4, 75, generator=generator)
    dropped = drop_conditions(
        conditions,
        {
            "audio": torch.tensor([True, False, False]),
            "sync": torch.tensor([False, True, True]),
            "reference": torch.tensor([False, False, True]),
        },
    )
    null = conditions.null()
    assert torch.equal(dropped.audio_context[0], null.audio_context[0]) and dropped.audio_context[0].abs().sum() == 0
    assert torch.equal(dropped.audio_context[1:], conditions.audio_context[1:])
    assert torch.equal(dropped.sync_embeds[1:], null.sync_embeds[1:]) and torch.equal(
        dropped.sync_embeds[0], conditions.sync_embeds[0]
    )
    assert torch.equal(dropped.reference_latents[2], torch.zeros(4, 75))
    assert torch.equal(dropped.transcript_context, conditions.transcript_context)
    assert torch.equal(dropped.global_embeds, conditions.global_embeds)  # the global token is kept, as released


def test_parse_probs_reads_pairs_and_refuses_unknown_keys():
    assert parse_probs("v2a=0.3,v2s=0.7", ("v2a", "v2s", "v2sa"), "--task_probs") == {
        "v2a": 0.3,
        "v2s": 0.7,
        "v2sa": 0.0,
    }
    assert parse_probs("0.2", CONDITION_GROUPS, "--condition_dropout_prob") == dict.fromkeys(CONDITION_GROUPS, 0.2)
    with pytest.raises(ValueError, match="--task_probs: unknown keys \\['v2x'\\]"):
        parse_probs("v2x=1", ("v2a", "v2s", "v2sa"), "--task_probs")
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        parse_probs("audio=2", CONDITION_GROUPS, "--condition_dropout_prob")


# ----------------------------------------------------------------------------------------------------------------------
# precompute_features.py
# ----------------------------------------------------------------------------------------------------------------------


def test_precompute_stores_each_row_and_reports_bad_rows(data):
    index = [json.loads(line) for line in (data["features"] / "index.jsonl").read_text().splitlines()]
    assert len(index) == 8 and [r["row"] for r in index] == list(range(8))
    failed = {r["id"]: r["reason"] for r in index if r["status"] == "failed"}
    assert set(failed) == {"missing_video", "row000007"}
    assert "video_path: no such file: nowhere.mp4" in failed["missing_video"]
    assert "not JSON" in failed["row000007"]
    manifest = [json.loads(line) for line in data["manifest"].read_text().splitlines()[:6]]
    dataset = FeatureDataset(data["features"])
    assert len(dataset) == 6
    for i, truth in enumerate(manifest):
        row = dataset[i]
        assert row["meta"]["id"] == truth["id"] and row["meta"]["dur"] == truth["dur"]
        assert row["clip_embeds"].shape == (24, 32) and row["sync_embeds"].shape == (
            64,
            24,
        )  # 3 s: 24 CLIP frames, 8 Synchformer segments
        assert row["wav_mean"].shape == (4, 75) and bool((row["wav_std"] > 0).all())
        speech, effects = truth["trans_cap"] != "none_speech", truth["text_prompt"] != "clean speech"
        assert ("transcript_embeds" in row) == speech and ("audio_prompt_embeds" in row) == effects
        assert ("reference_mean" in row) == speech and ("speech_mean" in row) == speech
        if speech and effects:
            assert {"mix_snr-5", "mix_snr0", "mix_snr5", "mix_snr10"} <= set(row["meta"]["latents"])
        if speech:  # the stored reference is the released packing of the row's ref_wav
            from cinedub_diffusers.reference_audio import pack_multi, pack_single

            ref, base = truth["ref_wav"], data["manifest"].parent
            packed = pack_multi([str(base / r) for r in ref]) if isinstance(ref, list) else pack_single(str(base / ref))
            np.testing.assert_array_equal(row["reference_wave"].numpy(), packed)


def test_precompute_stores_the_tokens_and_times_of_each_timed_word(data):
    """`transcript_word_spans`: each CineDub-Synth word's times (ms) and the transcript tokens that spell it."""
    pipe = _Pipeline.from_pretrained(data["pipe"])
    manifest = [json.loads(line) for line in data["manifest"].read_text().splitlines()[:6]]
    dataset = FeatureDataset(data["features"])
    checked = 0
    for i, truth in enumerate(manifest):
        row = dataset[i]
        assert ("transcript_word_spans" in row) == (bool(truth["words"]) and row["meta"]["has_transcript"])
        if "transcript_word_spans" not in row:
            continue
        token_ids = pipe.tokenizer(truth["trans_cap"])["input_ids"]
        spans = row["transcript_word_spans"].tolist()
        window = pipe.transformer.config.transcript_max_length  # the words of a truncated transcript's tail are cut
        assert len(spans) == len(truth["words"]) if len(token_ids) <= window else 0 < len(spans) < len(truth["words"])
        assert all(end <= window for *_, end in spans)
        for (start_ms, end_ms, first, end), word in zip(spans, truth["words"]):
            assert (start_ms, end_ms) == (round(word["start"] * 1000), round(word["end"] * 1000))
            spelt = pipe.tokenizer.decode(token_ids[first:end]).strip()
            assert spelt.strip(".,!?'") == word["word"].strip(".,!?'")
            checked += 1
    assert checked >= 4


def test_word_token_spans_look_for_spoken_words_inside_the_speech_spans_only():
    """A spoken word that also stands in the next segment's description ("The") is found in its own `<S>...<E>` span,
    and the words after it keep their places."""
    from transformers import AutoTokenizer

    from cinedub_diffusers.training_utils import word_token_spans

    tokenizer = AutoTokenizer.from_pretrained(ROOT / "src/cinedub_diffusers/pretrained/synth-tiny/tokenizer")
    text = "A man says: <S>Open the door.<E> The woman says: <S>The door, please.<E>"
    spoken = ["Open", "the", "door", "The", "door", "please"]
    words = [{"word": w, "start": i / 10, "end": (i + 1) / 10} for i, w in enumerate(spoken)]
    spans = word_token_spans(text, words, tokenizer, 196)
    token_ids = tokenizer(text)["input_ids"]
    assert [tokenizer.decode(token_ids[a:b]).strip(" .,") for *_, a, b in spans.tolist()] == spoken
    speech = {i for m in re.finditer(r"<S>.*?<E>", text) for i in range(m.start(), m.end())}
    offsets = tokenizer(text, return_offsets_mapping=True)["offset_mapping"]
    assert all(offsets[a][0] in speech for *_, a, _ in spans.tolist())
    assert spans[:, :2].tolist() == [[i * 100, (i + 1) * 100] for i in range(6)]


def test_progressive_alignment_targets_walk_a_word_through_its_tokens_in_order():
    """`word_alignment_targets`: "word" marks all of a word's tokens for each of its frames; "progressive" one token
    per frame, the word's time shared evenly and in order; frames outside the words and tokens past the window get
    nothing."""
    from cinedub_diffusers.training_utils import word_alignment_targets

    spans = torch.tensor([[0, 400, 2, 6], [400, 480, 9, 12]])  # 10 frames, then 2 frames, at 25 Hz
    whole = word_alignment_targets(spans, 14, 25.0, 11)
    walk = word_alignment_targets(spans, 14, 25.0, 11, progressive=True)
    assert whole[:10, 2:6].all() and whole.sum() == 10 * 4 + 2 * 2
    walked = [row.nonzero().flatten().tolist() for row in walk[:12]]
    assert walked == [[2]] * 2 + [[3]] * 3 + [[4]] * 2 + [[5]] * 3 + [[9], []]  # token 11 is past the window
    assert not walk[12:].any() and (walk <= whole).all()
    assert word_alignment_targets(torch.tensor([[0, 160, 9, 13]]), 4, 25.0, 11, progressive=True)[3].sum() == 0


def test_alignment_loss_keeps_the_v_loss_and_teaches_the_attention_the_words(data):
    """`alignment_loss_weight`: the recording processor changes no prediction (the same per-row v-losses), the
    attention loss is finite and, minimised alone for a few steps, falls: the words' tokens draw the attention."""
    rows = [r for r in (FeatureDataset(data["features"])[i] for i in range(6)) if "transcript_word_spans" in r]
    config = ObjectiveConfig(task_probs={"v2s": 1.0}, dropout_probs=dict.fromkeys(CONDITION_GROUPS, 0.0), seed=5)
    transformer = tiny_pipeline(transcript_position_embedding=True).transformer  # byte tokens: tell them apart
    _, plain_losses, _ = CineDubTrainingObjective(transformer, config, 3.0)(rows, 0)
    aligned = CineDubTrainingObjective(
        transformer, ObjectiveConfig(**{**vars(config), "alignment_loss_weight": 1.0}), 3.0
    )
    _, losses, _ = aligned(rows, 0)
    torch.testing.assert_close(losses, plain_losses, rtol=1e-5, atol=1e-6)
    first = aligned.last_alignment_loss
    assert np.isfinite(first) and first > 0
    optimizer = torch.optim.Adam(transformer.parameters(), lr=1e-2)
    for _ in range(40):
        aligned(rows, 0)
        recorded = aligned._alignment_loss(rows, [aligned.draw(r, 0) for r in rows])
        optimizer.zero_grad()
        recorded.backward()
        optimizer.step()
    aligned(rows, 0)
    assert aligned.last_alignment_loss < 0.5 * first


def test_precompute_resumes_keeping_finished_shards(data, tmp_path):
    features = tmp_path / "features"
    features.mkdir()
    for shard in data["features"].glob("shard-*.safetensors"):
        (features / shard.name).write_bytes(shard.read_bytes())
    (features / "shard-00001.safetensors").unlink()
    kept = (features / "shard-00000.safetensors").stat().st_mtime_ns
    _run(
        "precompute_features",
        "--manifest",
        str(data["manifest"]),
        "--pretrained_model_name_or_path",
        str(data["pipe"]),
        "--output_dir",
        str(features),
        "--rows_per_shard",
        "3",
    )
    assert (features / "shard-00000.safetensors").stat().st_mtime_ns == kept
    assert (features / "index.jsonl").read_text() == (data["features"] / "index.jsonl").read_text()
    assert (
        load_file(str(features / "shard-00001.safetensors")).keys()
        == load_file(str(data["features"] / "shard-00001.safetensors")).keys()
    )


# ----------------------------------------------------------------------------------------------------------------------
# train_cinedub.py
# ----------------------------------------------------------------------------------------------------------------------


def _torchrun(argv: list[str], env: dict) -> None:
    """Two local processes under torchrun on a free port (other runs of the suite may hold a fixed one)."""
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", str(port)]
    done = subprocess.run([*command, *argv], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]


def _log(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "train_log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def curriculum(data) -> dict[str, Path]:
    """Stage 1 (ambient) from random weights of a config, then stage 2 (linguistic) from its output."""
    config = data["root"] / "transformer.json"
    config.write_text(json.dumps({**dict(tiny_pipeline().transformer.config), "num_layers": 1}))
    stage1 = _train(
        data,
        data["root"] / "stage1",
        "--transformer_config",
        str(config),
        "--max_train_steps",
        "3",
        "--meta_token_learning_rate",
        "1e-2",
        stage="ambient",
    )
    stage2 = _train(
        data,
        data["root"] / "stage2",
        "--max_train_steps",
        "4",
        "--task_probs",
        "v2a=0.2,v2s=0.5,v2sa=0.3",
        "--validation_steps",
        "4",
        "--num_validation_rows",
        "2",
        "--validation_inference_steps",
        "2",
        base=stage1,
    )
    return {"stage1": stage1, "stage2": stage2, "config": config}


def test_stage_one_trains_v2a_only_and_stage_two_every_task(curriculum):
    log1, log2 = _log(curriculum["stage1"]), _log(curriculum["stage2"])
    assert [r["step"] for r in log1] == [1, 2, 3] and [r["step"] for r in log2] == [1, 2, 3, 4]
    assert all(set(r) == {"step", "loss", "loss_v2a", "lr", "stage", "epoch"} and r["stage"] == "ambient" for r in log1)
    tasks2 = {k for r in log2 for k in r if k.startswith("loss_")}
    assert tasks2 <= {"loss_v2a", "loss_v2s", "loss_v2sa"} and len(tasks2) >= 2
    assert all(np.isfinite(r["loss"]) for r in log1 + log2) and all(r["stage"] == "linguistic" for r in log2)
    assert json.loads((curriculum["stage1"] / "transformer" / "config.json").read_text())["num_layers"] == 1
    # stage 2 started from stage 1's weights and changed them
    before, after = _weights(curriculum["stage1"]), _weights(curriculum["stage2"])
    assert before.keys() == after.keys() and any(not torch.equal(before[k], after[k]) for k in before)
    wavs = sorted(p.name for p in (curriculum["stage2"] / "validation").glob("*.wav"))
    assert len(wavs) == 2 and all(name.startswith("step-000004_") for name in wavs)  # one per validation row


def test_trained_folder_loads_dubs_and_has_a_model_card(curriculum, data):
    from huggingface_hub import ModelCard

    pipe = CineDubPipeline.from_pretrained(curriculum["stage2"])
    row = json.loads(data["manifest"].read_text().splitlines()[1])
    video = data["manifest"].parent / row["video_path"]
    out = pipe(
        video=str(video),
        transcript=row["trans_cap"],
        audio_prompt=row["text_prompt"],
        reference_audio=str(data["manifest"].parent / row["ref_wav"]),
        num_inference_steps=2,
        generator=torch.Generator().manual_seed(0),
    )
    assert out.audios.shape == (1, 1, 48000) and np.isfinite(out.audios).all()
    card = ModelCard.load(curriculum["stage2"] / "README.md")
    assert card.data.library_name == "diffusers" and card.data.base_model is None  # a local path: text only
    assert str(curriculum["stage1"]) in card.text
    assert "linguistic" in card.text and "max_train_steps" in card.text


def test_resume_from_checkpoint_continues_bit_for_bit(data, tmp_path):
    """4 steps straight against 2 steps, then `--resume_from_checkpoint latest` to 4: the same weights, to the bit
    (EMA, warmup schedule, optimiser state and the data position mid-epoch included)."""
    common = (
        "--checkpointing_steps",
        "2",
        "--use_ema",
        "--ema_decay",
        "0.9",
        "--lr_scheduler",
        "constant_with_warmup",
        "--lr_warmup_steps",
        "3",
        "--task_probs",
        "v2s=0.5,v2sa=0.5",
    )
    straight = _train(data, tmp_path / "straight", "--max_train_steps", "4", *common)
    resumed = tmp_path / "resumed"
    _train(data, resumed, "--max_train_steps", "2", *common)
    assert (resumed / "checkpoint-2").is_dir()
    _train(data, resumed, "--max_train_steps", "4", "--resume_from_checkpoint", "latest", *common)
    a, b = _weights(straight), _weights(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert _log(straight) == _log(resumed)
    assert sorted(p.name for p in resumed.glob("checkpoint-*")) == ["checkpoint-2", "checkpoint-4"]


def test_two_processes_give_the_weights_of_one_with_the_same_global_batch(data, tmp_path):
    """torchrun with accelerate on the CPU (gloo DDP, 2 x 2 rows) against one process (1 x 4 rows), on a row count that
    a global batch of 4 does not divide, over 3 epochs: the same losses and weights within 1e-4 after 3 AdamW steps at
    lr 1e-3 (the all-reduce sums in another order). Before each epoch was cut to whole global batches, accelerate
    repeated rows to even out the last one on two processes (12 % of the update apart)."""
    defaults = argparse.Namespace(
        stage="linguistic", task_probs_dict={"v2a": 0.3, "v2s": 0.4, "v2sa": 0.3}, snr_range=(-5.0, 10.0)
    )
    rows = usable_rows(data["features"], defaults)
    assert len(rows) % 4 and len(rows) < 8, f"{len(rows)} rows: pick a global batch that does not divide them"
    script = str(ROOT / "training" / "train_cinedub.py")
    common = [
        "--pretrained_model_name_or_path",
        str(data["pipe"]),
        "--train_data_dir",
        str(data["features"]),
        "--stage",
        "linguistic",
        "--max_train_steps",
        "3",
        "--learning_rate",
        "1e-3",
        "--num_validation_rows",
        "0",
    ]
    env = {**os.environ, "ACCELERATE_USE_CPU": "true", "OMP_NUM_THREADS": "1"}
    _torchrun([script, *common, "--output_dir", str(tmp_path / "two"), "--train_batch_size", "2"], env)
    _run("train_cinedub", *common, "--output_dir", str(tmp_path / "one"), "--train_batch_size", "4")
    one, two = _log(tmp_path / "one"), _log(tmp_path / "two")
    assert [r["epoch"] for r in one] == [0, 1, 2] == [r["epoch"] for r in two]  # one global batch an epoch
    assert [r["loss"] for r in two] == pytest.approx([r["loss"] for r in one], rel=1e-5)
    a, b = _weights(tmp_path / "two"), _weights(tmp_path / "one")
    assert max(float((a[k] - b[k]).abs().max()) for k in a) < 1e-4


def test_an_epoch_is_cut_to_whole_global_batches_and_differs_by_epoch():
    sampler = EpochSampler(7, seed=0, global_batch_size=3)
    assert len(sampler) == 6
    first = list(sampler)
    sampler.epoch = 1
    second = list(sampler)
    assert len(first) == len(second) == 6 and len(set(first)) == 6 and first != second
    assert sorted(EpochSampler(7, seed=0, global_batch_size=8)) == list(range(7))  # smaller than a batch: all rows


def test_bad_arguments_fail_clearly(data, tmp_path):
    with pytest.raises(SystemExit):
        _script("train_cinedub").parse_args(
            [
                "--pretrained_model_name_or_path",
                "x",
                "--train_data_dir",
                "y",
                "--output_dir",
                "z",
                "--stage",
                "linguistic",
                "--max_train_steps",
                "1",
                "--task_probs",
                "v2x=1",
            ]
        )
    with pytest.raises(FileNotFoundError, match="--train_data_dir: .*precompute_features.py"):
        _run(
            "train_cinedub",
            "--pretrained_model_name_or_path",
            str(data["pipe"]),
            "--train_data_dir",
            str(tmp_path / "nothing"),
            "--output_dir",
            str(tmp_path / "out"),
            "--stage",
            "ambient",
            "--max_train_steps",
            "1",
        )


def test_a_bad_train_data_dir_is_one_error_line_not_a_traceback(data, tmp_path):
    """`python training/train_X.py` with a folder that has no features, or features no row of the stage can use: one
    `error:` line naming the flag (`run_script`), exit status 2."""
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "index.jsonl").write_text(json.dumps({"id": "a", "status": "failed", "reason": "no video"}) + "\n")
    common = ["--pretrained_model_name_or_path", str(data["pipe"]), "--output_dir", str(tmp_path / "out")]
    common += ["--max_train_steps", "1"]
    for script, folder, message in (
        ("train_cinedub", tmp_path / "nothing", f"--train_data_dir: {tmp_path / 'nothing' / 'index.jsonl'} not found"),
        ("train_lora", empty, "--train_data_dir: no row supports the linguistic stage's tasks"),
    ):
        stage = ["--stage", "ambient"] if script == "train_cinedub" else []
        run = subprocess.run(
            [sys.executable, str(ROOT / "training" / f"{script}.py"), *common, "--train_data_dir", str(folder), *stage],
            capture_output=True,
            text=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr[-3000:]
        assert run.stderr.strip().splitlines()[-1].startswith(f"error: {message}")


def test_an_audio_only_row_gets_masked_video_features(data, tmp_path):
    """A recording without video (e.g. a LoRA speaker's audio book) trains with every visual frame masked."""
    row = json.loads(data["manifest"].read_text().splitlines()[1])
    base = data["manifest"].parent
    audio_only = {k: str(base / row[k]) for k in ("speech_wav", "ref_wav")}
    audio_only.update(id="book", trans_cap=row["trans_cap"], text_prompt="clean speech", dur=row["dur"])
    manifest = tmp_path / "audio.jsonl"
    manifest.write_text(json.dumps(audio_only) + "\n")
    _run(
        "precompute_features",
        "--manifest",
        str(manifest),
        "--pretrained_model_name_or_path",
        str(data["pipe"]),
        "--output_dir",
        str(tmp_path / "features"),
    )
    item = FeatureDataset(tmp_path / "features")[0]
    assert item["meta"]["latents"] == ["speech"] and item["meta"]["dur"] == row["dur"]
    assert item["clip_embeds"].shape == (24, 32) and not item["clip_embeds"].any()
    assert item["sync_embeds"].shape == (64, 24) and not item["sync_embeds"].any()


def test_a_row_without_ref_wav_takes_a_cut_of_another_utterance_of_its_speaker(data, tmp_path):
    """Voice cloning by infilling: two rows of one speaker, no `ref_wav`: each row's reference is the first 3 s of the
    other's speech, packed as released."""
    from cinedub_diffusers.reference_audio import pack_single

    base = data["manifest"].parent
    row = json.loads(data["manifest"].read_text().splitlines()[1])  # a one-speaker v2s row
    rows = []
    for name in ("first", "second"):
        rows.append(
            {
                "id": name,
                "video_path": str(base / row["video_path"]),
                "trans_cap": row["trans_cap"],
                "speech_wav": str(base / row["speech_wav"]),
                "speaker": "anna",
                "dur": row["dur"],
            }
        )
    rows[1]["speech_wav"] = str(base / row["ref_wav"])  # another utterance of the same voice
    manifest = tmp_path / "m.jsonl"
    manifest.write_text("".join(json.dumps(r) + "\n" for r in rows))
    _run(
        "precompute_features",
        "--manifest",
        str(manifest),
        "--pretrained_model_name_or_path",
        str(data["pipe"]),
        "--output_dir",
        str(tmp_path / "features"),
    )
    first, second = (FeatureDataset(tmp_path / "features")[i] for i in range(2))
    assert first["meta"]["reference"] == "cut from another utterance"
    np.testing.assert_array_equal(first["reference_wave"].numpy(), pack_single((rows[1]["speech_wav"], 0.0, 3.0)))
    np.testing.assert_array_equal(second["reference_wave"].numpy(), pack_single((rows[0]["speech_wav"], 0.0, 3.0)))


def test_precompute_in_two_processes_writes_what_one_process_writes(data, tmp_path):
    """Data-parallel precompute (torchrun + accelerate, gloo): each process encodes its shards, the main process
    merges the index; the index equals the one-process run's, every tensor within float32 rounding (one thread per
    process here against two in this process: the encoders' sums run in another order)."""
    env = {**os.environ, "ACCELERATE_USE_CPU": "true", "OMP_NUM_THREADS": "1"}
    _torchrun(
        [
            str(ROOT / "training" / "precompute_features.py"),
            "--manifest",
            str(data["manifest"]),
            "--pretrained_model_name_or_path",
            str(data["pipe"]),
            "--output_dir",
            str(tmp_path / "two"),
            "--rows_per_shard",
            "3",
        ],
        env,
    )
    assert (tmp_path / "two" / "index.jsonl").read_text() == (data["features"] / "index.jsonl").read_text()
    for shard in sorted(data["features"].glob("shard-*.safetensors")):
        one, two = load_file(str(shard)), load_file(str(tmp_path / "two" / shard.name))
        assert one.keys() == two.keys()
        for key in one:
            torch.testing.assert_close(two[key], one[key], rtol=1e-4, atol=1e-5)


def test_gradient_accumulation_gives_the_weights_of_the_whole_batch(data, tmp_path):
    """2 micro-batches of 1 row accumulated = 1 batch of 2 rows (the same rows, draws and AdamW steps)."""
    _train(data, tmp_path / "whole", "--max_train_steps", "3")
    _train(
        data,
        tmp_path / "accumulated",
        "--max_train_steps",
        "3",
        "--train_batch_size",
        "1",
        "--gradient_accumulation_steps",
        "2",
    )
    assert [r["loss"] for r in _log(tmp_path / "accumulated")] == pytest.approx(
        [r["loss"] for r in _log(tmp_path / "whole")], rel=1e-5
    )
    a, b = _weights(tmp_path / "whole"), _weights(tmp_path / "accumulated")
    assert max(float((a[k] - b[k]).abs().max()) for k in a) < 1e-4


def test_alignment_loss_weight_trains_and_logs_the_attention_loss(data, tmp_path):
    out = _train(
        data, tmp_path / "out", "--max_train_steps", "2", "--task_probs", "v2s=1", "--alignment_loss_weight", "0.1"
    )
    log = _log(out)  # a step whose rows have no timed word (v2a, a dropped transcript) has no alignment loss
    assert len(log) == 2 and all(r.get("loss_alignment", 1.0) > 0 and np.isfinite(r["loss"]) for r in log)
    assert any("loss_alignment" in r for r in log)


def test_max_train_samples_trains_on_the_first_rows_only(data, tmp_path):
    """Two rows at a batch of two: every step is a new epoch (the whole folder's rows take several steps an epoch)."""
    limited = _log(_train(data, tmp_path / "two", "--max_train_steps", "3", "--max_train_samples", "2"))
    assert [r["epoch"] for r in limited] == [0, 1, 2]
    whole = _log(_train(data, tmp_path / "all", "--max_train_steps", "2"))
    assert [r["epoch"] for r in whole] == [0, 0]
    with pytest.raises(SystemExit):
        _train(data, tmp_path / "none", "--max_train_steps", "1", "--max_train_samples", "0")


def test_the_other_flags_run_together(data, tmp_path):
    """The shared-branch ablation (random weights), gradient checkpointing, bf16 autocast, a worker process, the
    learned tokens' own learning rate and a checkpoint limit in one short run."""
    out = _train(
        data,
        tmp_path / "out",
        "--max_train_steps",
        "3",
        "--shared_cross_attention",
        "--gradient_checkpointing",
        "--mixed_precision",
        "bf16",
        "--num_workers",
        "1",
        "--meta_token_learning_rate",
        "1e-2",
        "--checkpointing_steps",
        "1",
        "--checkpoints_total_limit",
        "2",
        "--condition_dropout_prob",
        "audio=0.5,transcript=0.5,sync=0.5,reference=0.5",
        "--timestep_sampling",
        "logit_normal",
    )
    assert sorted(p.name for p in out.glob("checkpoint-*")) == ["checkpoint-2", "checkpoint-3"]
    assert json.loads((out / "transformer" / "config.json").read_text())["shared_cross_attention"] is True
    assert all(np.isfinite(r["loss"]) for r in _log(out)) and len(_log(out)) == 3
    assert CineDubPipeline.from_pretrained(out).transformer.config.shared_cross_attention
