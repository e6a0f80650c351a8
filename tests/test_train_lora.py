"""training/train_lora.py run for real on a small CineDub-Synth corpus: only the adapter (and the meta tokens when
asked) trains, the saved folder reloads into the same transformer (alpha != rank included), resume is exact, prior
preservation mixes rows of a second folder, and the model card parses."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from _helpers import run_training_script, training_script
from cinedub_diffusers import CineDubPipeline
from cinedub_diffusers.loaders import META_TOKEN_KEYS, META_TOKENS_WEIGHT_NAME
from cinedub_diffusers.synthetic import SynthOptions, generate_corpus
from cinedub_diffusers.testing import tiny_pipeline
from cinedub_diffusers.training_utils import (
    CineDubTrainingObjective,
    FeatureDataset,
    ObjectiveConfig,
    PriorPreservationDataset,
    PriorPreservationSampler,
)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> dict[str, Path]:
    """A tiny pipeline and the features of 4 speech clips: 2 for the speaker, 2 generic (the prior)."""
    root = tmp_path_factory.mktemp("lora")
    options = SynthOptions(duration=(2.0, 2.0), size=(64, 64), speakers=(1, 1), test_fraction=0.0, tasks=("v2s",))
    manifest = generate_corpus(root / "synth", clips=4, seed=7, options=options, workers=1)
    lines = manifest.read_text().splitlines()
    pipe_dir = root / "tiny"
    tiny_pipeline().save_pretrained(pipe_dir)
    out = {"root": root, "pipe": pipe_dir}
    for name, rows in (("speaker", lines[:2]), ("prior", lines[2:])):
        part = manifest.parent / f"{name}.jsonl"
        part.write_text("\n".join(rows) + "\n")
        out[name] = root / f"{name}_features"
        run_training_script(
            "precompute_features",
            "--manifest",
            str(part),
            "--pretrained_model_name_or_path",
            str(pipe_dir),
            "--output_dir",
            str(out[name]),
        )
    return out


def _train(data, output: Path, *extra: str):
    """Run train_lora.py in this process; returns the trained transformer (adapter attached)."""
    module = training_script("train_lora")
    argv = [
        "--pretrained_model_name_or_path",
        str(data["pipe"]),
        "--train_data_dir",
        str(data["speaker"]),
        "--output_dir",
        str(output),
        "--train_batch_size",
        "2",
        "--learning_rate",
        "1e-2",
        "--rank",
        "4",
        "--num_validation_rows",
        "0",
        *extra,
    ]
    return run_training_script("train_lora", *argv, entry=lambda argv: module.train(module.parse_args(argv)))


def _base_weights(transformer) -> dict[str, torch.Tensor]:
    """The transformer's own parameters (peft's `base_layer.` in the names taken out, the adapters left out)."""
    return {
        name.replace(".base_layer.", "."): value.detach().clone()
        for name, value in transformer.named_parameters()
        if "lora_" not in name
    }


def _forward(transformer, seed: int = 0) -> torch.Tensor:
    """The transformer's output on fixed random inputs (speech conditions, eval mode, no gradients)."""
    cfg = transformer.config
    generator = torch.Generator().manual_seed(seed)
    dtype = next(p for n, p in transformer.named_parameters() if "lora_" not in n).dtype
    conditions = transformer.embed_conditions(
        clip_embeds=torch.randn(1, 16, cfg.clip_embed_dim, generator=generator).to(dtype),
        sync_embeds=torch.randn(1, 48, cfg.sync_embed_dim, generator=generator).to(dtype),
        transcript_embeds=torch.randn(1, 6, cfg.transcript_embed_dim, generator=generator).to(dtype),
        seconds_total=torch.tensor([2.0]),
        audio_prompt_is_null=torch.tensor([True]),
    )
    sample = torch.randn(1, cfg.in_channels, cfg.sample_frames, generator=generator).to(dtype)
    transformer.eval()
    with torch.no_grad():
        return transformer(sample, torch.tensor([0.4]), conditions).sample.float()


def _log(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "train_log.jsonl").read_text().splitlines()]


def test_only_the_adapter_trains_and_the_folder_reloads_into_the_same_transformer(data, tmp_path):
    """rank 4, alpha 12 (scale 3): the base weights and meta tokens are bitwise the base's, the LoRA moved; the saved
    folder, loaded with `load_lora_weights`, gives the trained transformer's output; without the peft config the
    adapter would not (alpha lost); a validation wav is written; the model card parses."""
    from huggingface_hub import ModelCard

    output = tmp_path / "lora"
    trained = _train(
        data,
        output,
        "--max_train_steps",
        "3",
        "--lora_alpha",
        "12",
        "--num_validation_rows",
        "1",
        "--validation_inference_steps",
        "2",
    )
    base = CineDubPipeline.from_pretrained(data["pipe"])
    before, after = _base_weights(base.transformer), _base_weights(trained)
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)
    lora_b = {n: p for n, p in trained.named_parameters() if "lora_B" in n}
    assert len(lora_b) == 4 * 3 * 2 and all(p.abs().max() > 0 for p in lora_b.values())  # 2 blocks x 3 attentions
    assert not (output / META_TOKENS_WEIGHT_NAME).exists()
    saved = load_file(str(output / "pytorch_lora_weights.safetensors"))
    assert all(".lora_A." in k or ".lora_B." in k for k in saved) and len(saved) == 2 * len(lora_b)

    expected, plain = _forward(trained), _forward(base.transformer)
    assert (expected - plain).abs().max() > 1e-3  # the adapter matters
    base.load_lora_weights(output, adapter_name="speaker")
    assert base.transformer.peft_config["speaker"].lora_alpha == 12 and base.transformer.peft_config["speaker"].r == 4
    torch.testing.assert_close(_forward(base.transformer), expected, rtol=0, atol=1e-6)
    unscaled = CineDubPipeline.from_pretrained(data["pipe"])
    unscaled.load_lora_weights(dict(saved))  # no metadata: alpha = rank
    assert (_forward(unscaled.transformer) - expected).abs().max() > 1e-4

    assert [r["step"] for r in _log(output)] == [1, 2, 3] and all("loss_v2s" in r for r in _log(output))
    assert [p.name for p in (output / "validation").glob("*.wav")] == ["step-000003_" + _first_id(data) + "_v2s.wav"]
    card = ModelCard.load(output / "README.md")
    assert card.data.library_name == "diffusers" and card.data.base_model is None  # a local base: in the text only
    assert str(data["pipe"]) in card.text
    assert "lora" in card.data.tags and "| rank | 4 |" in card.text and "`to_out.0`" in card.text


def _first_id(data) -> str:
    return FeatureDataset(data["speaker"])[0]["meta"]["id"]


def test_meta_tokens_prior_preservation_bf16_and_checkpointing(data, tmp_path):
    """--train_meta_tokens: the tokens move, are saved beside the adapter and load back; --prior_data_dir: every
    step's loss has both sources; bf16: base weights in bf16, the trained parameters float32 (cast_training_params);
    gradient checkpointing still trains the adapter."""
    output = tmp_path / "lora"
    trained = _train(
        data,
        output,
        "--max_train_steps",
        "2",
        "--train_meta_tokens",
        "--prior_data_dir",
        str(data["prior"]),
        "--prior_loss_weight",
        "0.5",
        "--train_batch_size",
        "1",
        "--mixed_precision",
        "bf16",
        "--gradient_checkpointing",
    )
    trainable = {n: p for n, p in trained.named_parameters() if p.requires_grad}
    assert {n for n in trainable if "lora_" not in n} == set(META_TOKEN_KEYS)
    assert all(p.dtype == torch.float32 for p in trainable.values())
    assert all(p.abs().max() > 0 for n, p in trainable.items() if "lora_B" in n)  # gradients through checkpointing
    assert trained.proj_in.weight.dtype == torch.bfloat16 and not trained.proj_in.weight.requires_grad
    base = CineDubPipeline.from_pretrained(data["pipe"])
    tokens = load_file(str(output / META_TOKENS_WEIGHT_NAME))
    for key in META_TOKEN_KEYS:
        assert torch.equal(tokens[key], trainable[key].detach())
        assert not torch.equal(tokens[key], base.transformer.get_parameter(key))
    base.load_lora_weights(output)
    assert all(torch.equal(base.transformer.get_parameter(k), tokens[k]) for k in META_TOKEN_KEYS)

    log = _log(output)
    assert [r["step"] for r in log] == [1, 2]
    assert all({"loss_instance", "loss_prior", "loss_v2s"} <= set(r) for r in log)
    for r in log:  # one row of each source per step, so the mean is their mean
        assert r["loss"] == pytest.approx((r["loss_instance"] + r["loss_prior"]) / 2, rel=1e-5)


def test_the_prior_sampler_pairs_every_speaker_row_with_a_prior_row(data):
    """Each epoch: every speaker row once, each followed by a prior row (the prior shuffled, cycled when shorter), a
    function of (seed, epoch) alone; prior rows carry their weight and a generator key of their own."""
    sampler = PriorPreservationSampler(5, 2, seed=3)
    orders = {}
    for epoch in (0, 1, 0):
        sampler.epoch = epoch
        order = list(sampler)
        assert len(order) == len(sampler) == 10 and sorted(order[0::2]) == list(range(5))
        assert set(order[1::2]) == {5, 6} and order[1::2].count(5) + order[1::2].count(6) == 5
        assert orders.setdefault(epoch, order) == order
    assert orders[0] != orders[1]
    dataset = PriorPreservationDataset(FeatureDataset(data["speaker"]), FeatureDataset(data["prior"]), 0.25)
    speaker, prior = dataset[0], dataset[2]
    assert speaker["source"] == "instance" and "loss_weight" not in speaker and "generator_key" not in speaker
    assert prior["source"] == "prior" and prior["loss_weight"] == 0.25
    assert prior["generator_key"] == f"prior/{prior['meta']['row']}" and prior["meta"]["row"] == speaker["meta"]["row"]
    # the objective: prior rows weighted in the loss (the logged row losses are not), drawn apart from speaker rows
    pipe = CineDubPipeline.from_pretrained(data["pipe"])
    config = ObjectiveConfig(task_probs={"v2s": 1.0})
    objective = CineDubTrainingObjective(pipe.transformer, config, pipe.window_seconds)
    loss, row_losses, _ = objective([speaker, prior], epoch=0)
    torch.testing.assert_close(loss.detach(), (row_losses[0] + 0.25 * row_losses[1]) / 2)
    unkeyed = {k: v for k, v in prior.items() if k != "generator_key"}
    assert objective.draw(unkeyed, 0)["t"] == objective.draw(speaker, 0)["t"] != objective.draw(prior, 0)["t"]


def test_resume_gives_the_adapter_of_an_uninterrupted_run(data, tmp_path):
    """4 steps straight against 2, then `--resume_from_checkpoint latest` to 4 (warmup, AdamW state, the data
    position, DoRA and the meta tokens included): the same adapter to the bit; checkpoints hold no base weights."""
    common = (
        "--checkpointing_steps",
        "2",
        "--lr_warmup_steps",
        "3",
        "--train_batch_size",
        "1",
        "--use_dora",
        "--train_meta_tokens",
        "--lora_dropout",
        "0.1",
    )
    straight = tmp_path / "straight"
    _train(data, straight, "--max_train_steps", "4", *common)
    resumed = tmp_path / "resumed"
    _train(data, resumed, "--max_train_steps", "2", *common)
    checkpoint = resumed / "checkpoint-2"
    assert not any(p.name.startswith("model") for p in checkpoint.iterdir())  # the adapter, not the frozen base
    assert (checkpoint / "pytorch_lora_weights.safetensors").is_file()
    _train(data, resumed, "--max_train_steps", "4", "--resume_from_checkpoint", "latest", *common)
    for name in ("pytorch_lora_weights.safetensors", META_TOKENS_WEIGHT_NAME):
        a, b = load_file(str(straight / name)), load_file(str(resumed / name))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
    assert any("lora_magnitude_vector" in k for k in load_file(str(straight / "pytorch_lora_weights.safetensors")))
    assert _log(straight) == _log(resumed)


def test_bad_arguments_fail_clearly(data, tmp_path):
    module = training_script("train_lora")
    base = [
        "--pretrained_model_name_or_path",
        "x",
        "--train_data_dir",
        "y",
        "--output_dir",
        "z",
        "--max_train_steps",
        "1",
    ]
    for bad in (["--rank", "0"], ["--target_modules", " , "], ["--task_probs", "v2x=1"]):
        with pytest.raises(SystemExit):
            module.parse_args(base + bad)
    with pytest.raises(ValueError, match=r"target modules \['to_qq'\] match no linear layer"):
        _train(data, tmp_path / "out", "--max_train_steps", "1", "--target_modules", "to_q,to_qq")
