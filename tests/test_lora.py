"""LoRA on CineDubPipeline (CineDubLoraLoaderMixin): save -> load gives the same outputs, alpha != rank survives,
several adapters mix with their weights, fuse / unfuse / unload return to the base, the meta tokens travel beside
the adapter, bad files fail naming their keys, and `cinedub dub --lora` / `cinedub lora fuse` work."""

import json
import re

import numpy as np
import pytest
import safetensors.torch
import soundfile as sf
import torch
from diffusers.training_utils import _collate_lora_metadata
from huggingface_hub import ModelCard
from peft import LoraConfig
from peft.tuners.tuners_utils import BaseTunerLayer
from peft.utils import get_peft_model_state_dict

from cinedub_diffusers import CineDubPipeline, model_card
from cinedub_diffusers.cli import main
from cinedub_diffusers.loaders import (
    META_TOKENS_WEIGHT_NAME,
    apply_loras,
    check_target_modules,
    parse_lora_spec,
)
from cinedub_diffusers.testing import make_test_video, tiny_pipeline

TARGETS = ["to_q", "to_k", "to_v", "to_out.0"]
TRANSCRIPT = "A man says: <S>Hi there.<E>"
META = "condition_embedder.transcript_meta_token"


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    return make_test_video(tmp_path_factory.mktemp("lora") / "clip.mp4", seconds=1.0)


def _pipe() -> CineDubPipeline:
    pipe = tiny_pipeline()
    pipe.set_progress_bar_config(disable=True)
    return pipe


def _run(pipe, video, transcript=TRANSCRIPT, **kwargs) -> torch.Tensor:
    return pipe(
        video=str(video),
        transcript=transcript,
        num_inference_steps=2,
        output_type="pt",
        generator=torch.Generator().manual_seed(0),
        **kwargs,
    ).audios


def _add_lora(pipe, name="default", rank=4, alpha=8.0, seed=1, targets=TARGETS, **config) -> None:
    """A peft LoRA on the transformer with random (nonzero) A and B."""
    pipe.transformer.add_adapter(LoraConfig(r=rank, lora_alpha=alpha, target_modules=targets, **config), name)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for key, param in pipe.transformer.named_parameters():
            if f"lora_A.{name}." in key or f"lora_B.{name}." in key:
                param.copy_(torch.randn(param.shape, generator=g) * 0.3)


def _save(pipe, folder, name="default", **kwargs):
    """Save as diffusers' training scripts do: the layers and the peft config passed to the class method."""
    CineDubPipeline.save_lora_weights(
        folder,
        transformer_lora_layers=get_peft_model_state_dict(pipe.transformer, adapter_name=name),
        transformer_lora_adapter_metadata=pipe.transformer.peft_config[name].to_dict(),
        **kwargs,
    )
    return folder


def _close(a, b, tol=1e-5) -> bool:
    return ((a - b).abs().max() / b.abs().max()).item() < tol


@pytest.fixture(scope="module")
def base_output(video):
    return _run(_pipe(), video)


@pytest.fixture(scope="module")
def saved_lora(tmp_path_factory, video):
    """A saved adapter with alpha != rank, and the output of the pipeline that trained it."""
    pipe = _pipe()
    _add_lora(pipe, rank=4, alpha=16.0)
    folder = tmp_path_factory.mktemp("adapter")
    CineDubPipeline.save_lora_weights(  # exactly as diffusers' training scripts call it
        folder,
        transformer_lora_layers=get_peft_model_state_dict(pipe.transformer),
        **_collate_lora_metadata({"transformer": pipe.transformer}),
    )
    return folder, _run(pipe, video)


def test_save_then_load_gives_identical_outputs_and_alpha(saved_lora, base_output, video):
    folder, expected = saved_lora
    assert not _close(expected, base_output, 1e-3)  # the adapter does something
    for source, kwargs in (
        (folder, {}),
        (folder / "pytorch_lora_weights.safetensors", {}),
        (str(folder), {"weight_name": "pytorch_lora_weights.safetensors"}),
    ):
        pipe = _pipe()
        pipe.load_lora_weights(source, adapter_name="speaker", **kwargs)
        assert pipe.get_active_adapters() == ["speaker"]
        config = pipe.transformer.peft_config["speaker"]
        assert (config.r, config.lora_alpha) == (4, 16.0)
        assert torch.equal(_run(pipe, video), expected)


def test_without_the_peft_metadata_alpha_is_lost(tmp_path, saved_lora, video):
    """Why the metadata matters: the same layers saved without it reload with lora_alpha = rank."""
    folder, expected = saved_lora
    layers = safetensors.torch.load_file(folder / "pytorch_lora_weights.safetensors")
    CineDubPipeline.save_lora_weights(
        tmp_path, transformer_lora_layers={k.removeprefix("transformer."): v for k, v in layers.items()}
    )
    pipe = _pipe()
    pipe.load_lora_weights(tmp_path)
    assert pipe.transformer.peft_config["default_0"].lora_alpha == 4
    assert not _close(_run(pipe, video), expected, 1e-3)


def test_saving_from_the_pipeline_takes_its_active_adapter(tmp_path, saved_lora, video):
    folder, expected = saved_lora
    pipe = _pipe()
    pipe.load_lora_weights(folder, adapter_name="speaker")
    pipe.save_lora_weights(tmp_path / "again")
    other = _pipe()
    other.load_lora_weights(tmp_path / "again")
    assert torch.equal(_run(other, video), expected)
    with pytest.raises(ValueError, match="no adapter 'nope'; the transformer has \\['speaker'\\]"):
        pipe.save_lora_weights(tmp_path / "x", adapter_name="nope")


def test_a_file_from_the_models_save_lora_adapter_loads(tmp_path, saved_lora, video):
    folder, expected = saved_lora
    pipe = _pipe()
    pipe.load_lora_weights(folder, adapter_name="speaker")
    pipe.transformer.save_lora_adapter(tmp_path, adapter_name="speaker")  # keys without the "transformer." prefix
    other = _pipe()
    other.load_lora_weights(tmp_path)
    assert torch.equal(_run(other, video), expected)


def test_two_adapters_with_weights_equal_the_weighted_merge(tmp_path, video):
    trained = _pipe()
    _add_lora(trained, "a", rank=4, alpha=8.0, seed=1)
    _add_lora(trained, "b", rank=2, alpha=2.0, seed=2, targets=["to_q", "to_v"])
    pipe = _pipe()
    for name in ("a", "b"):
        pipe.load_lora_weights(_save(trained, tmp_path / name, name), adapter_name=name)
    pipe.set_adapters(["a", "b"], [1.0, 0.5])
    assert sorted(pipe.get_active_adapters()) == ["a", "b"]
    mixed = _run(pipe, video)

    reference = _pipe()  # W + sum_i weight_i * alpha_i / r_i * B_i @ A_i, by hand
    modules = dict(reference.transformer.named_modules())
    with torch.no_grad():
        for name, weight in (("a", 1.0), ("b", 0.5)):
            config = trained.transformer.peft_config[name]
            layers = get_peft_model_state_dict(trained.transformer, adapter_name=name)
            for key in (k for k in layers if ".lora_A." in k):
                module = key.split(".lora_A.")[0]
                delta = layers[key.replace("lora_A", "lora_B")] @ layers[key]
                modules[module].weight += weight * config.lora_alpha / config.r * delta
    assert _close(mixed, _run(reference, video), 1e-4)
    pipe.set_adapters(["a"], [1.0])  # changing the adapters between calls changes the output
    assert not _close(_run(pipe, video), mixed, 1e-3)


def test_scale_disable_enable_and_unload(saved_lora, base_output, video):
    folder, expected = saved_lora
    pipe = _pipe()
    pipe.load_lora_weights(folder)
    half = _run(pipe, video, attention_kwargs={"scale": 0.5})
    assert not _close(half, expected, 1e-3) and not _close(half, base_output, 1e-3)
    assert torch.equal(_run(pipe, video), expected)  # the scale of one call does not stick
    assert _close(_run(pipe, video, attention_kwargs={"scale": 0.0}), base_output, 1e-6)
    pipe.disable_lora()
    assert torch.equal(_run(pipe, video), base_output)
    pipe.enable_lora()
    assert torch.equal(_run(pipe, video), expected)
    pipe.unload_lora_weights()
    assert not any(isinstance(m, BaseTunerLayer) for m in pipe.transformer.modules())
    assert torch.equal(_run(pipe, video), base_output)


def test_fuse_then_unfuse_returns_to_the_base(saved_lora, base_output, video):
    folder, expected = saved_lora
    pipe = _pipe()
    base_weights = {k: v.clone() for k, v in pipe.transformer.state_dict().items()}
    pipe.load_lora_weights(folder)
    pipe.fuse_lora()
    assert pipe.num_fused_loras == 1
    assert _close(_run(pipe, video), expected, 1e-4)
    pipe.unfuse_lora()
    after = {k.replace(".base_layer", ""): v for k, v in pipe.transformer.state_dict().items() if "lora_" not in k}
    assert max((after[k] - v).abs().max().item() for k, v in base_weights.items()) < 1e-6
    pipe.disable_lora()
    assert _close(_run(pipe, video), base_output, 1e-5)


def test_meta_tokens_round_trip_and_are_restored_on_unload(tmp_path, base_output, video):
    trained = _pipe()
    _add_lora(trained)
    token = torch.randn_like(trained.transformer.condition_embedder.transcript_meta_token)
    _save(trained, tmp_path / "lora", meta_tokens={META: token})
    assert sorted(p.name for p in (tmp_path / "lora").iterdir()) == [
        META_TOKENS_WEIGHT_NAME,
        "pytorch_lora_weights.safetensors",
    ]
    pipe = _pipe()
    original = pipe.transformer.condition_embedder.transcript_meta_token.detach().clone()
    pipe.load_lora_weights(tmp_path / "lora")
    assert torch.equal(pipe.transformer.condition_embedder.transcript_meta_token, token)
    with torch.no_grad():
        trained.transformer.condition_embedder.transcript_meta_token.copy_(token)
    no_transcript = _run(trained, video, transcript=None, audio_prompt="rain")  # the meta token stands in here
    assert torch.equal(_run(pipe, video, transcript=None, audio_prompt="rain"), no_transcript)
    pipe.unload_lora_weights()
    assert torch.equal(pipe.transformer.condition_embedder.transcript_meta_token, original)
    assert torch.equal(_run(pipe, video), base_output)
    # they belong to the adapter that brought them: deleting another adapter keeps them, deleting it restores
    pipe.load_lora_weights(tmp_path / "lora", adapter_name="tokens")
    pipe.load_lora_weights(
        tmp_path / "lora" / "pytorch_lora_weights.safetensors", adapter_name="plain", load_meta_tokens=False
    )
    pipe.delete_adapters("plain")
    assert torch.equal(pipe.transformer.condition_embedder.transcript_meta_token, token)
    pipe.delete_adapters(["tokens"])
    assert torch.equal(pipe.transformer.condition_embedder.transcript_meta_token, original)
    # fused, they stay with the fused weights
    pipe.load_lora_weights(tmp_path / "lora")
    pipe.fuse_lora()
    pipe.unload_lora_weights()
    assert torch.equal(pipe.transformer.condition_embedder.transcript_meta_token, token)
    # an adapter saved again without meta tokens does not pick up the stale file
    _save(trained, tmp_path / "lora")
    assert not (tmp_path / "lora" / META_TOKENS_WEIGHT_NAME).exists()
    with pytest.raises(ValueError, match="unknown keys \\['audio_meta_token'\\]"):
        _save(trained, tmp_path / "bad", meta_tokens={"audio_meta_token": token})


def test_unknown_target_names_fail_clearly():
    transformer = _pipe().transformer
    assert check_target_modules(transformer, ["to_q", "self_attn.to_v", "to_out.0"]) == [
        "to_q",
        "self_attn.to_v",
        "to_out.0",
    ]
    with pytest.raises(ValueError, match=r"target modules \['to_qq', 'attn.q'\] match no linear layer") as error:
        check_target_modules(transformer, ["to_q", "to_qq", "attn.q"])
    assert "to_out.0" in str(error.value)


def test_keys_that_match_no_module_fail_naming_them(tmp_path, saved_lora):
    folder, _ = saved_lora
    layers = safetensors.torch.load_file(folder / "pytorch_lora_weights.safetensors")
    wrong = {key.replace("transformer_blocks.1.", "transformer_blocks.7."): v for key, v in layers.items()}
    pipe = _pipe()
    with pytest.raises(ValueError, match="match no module of the transformer: transformer_blocks.7.") as error:
        pipe.load_lora_weights(wrong)
    assert "transformer_blocks.0" not in str(error.value)
    assert not getattr(pipe.transformer, "peft_config", None)  # nothing was attached
    key = next(k for k in layers if ".lora_A." in k)
    with pytest.raises(ValueError, match=f"do not fit the transformer's layers: {re.escape(key[12:])} \\(4, 7\\)"):
        pipe.load_lora_weights({**layers, key: torch.zeros(4, 7)})
    with pytest.raises(ValueError, match=f"not LoRA weights .*{META}.*separate file"):
        pipe.load_lora_weights({**layers, f"transformer.{META}": torch.zeros(1)})
    with pytest.raises(ValueError, match="transformer only.*text_encoder.layers.0.q.lora_A.weight"):
        pipe.load_lora_weights({**layers, "text_encoder.layers.0.q.lora_A.weight": torch.zeros(1)})


def test_missing_paths_and_hub_ids(tmp_path):
    pipe = _pipe()
    with pytest.raises(FileNotFoundError, match="no such file or folder"):
        pipe.load_lora_weights(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="no pytorch_lora_weights.safetensors"):
        pipe.load_lora_weights(tmp_path)
    with pytest.raises(OSError, match="LoRA someorg/speaker-lora: cannot fetch .*HF_HUB_OFFLINE"):
        pipe.load_lora_weights("someorg/speaker-lora")
    assert parse_lora_spec("someorg/speaker-lora:0.5") == ("someorg/speaker-lora", 0.5)
    with pytest.raises(FileNotFoundError, match="--lora: no such LoRA file or folder: nope/a/b"):
        parse_lora_spec("nope/a/b:1")
    with pytest.raises(ValueError, match="finite"):
        parse_lora_spec("someorg/x:nan")


def test_lora_card_snippet_runs(tmp_path, saved_lora, video):
    folder, expected = saved_lora
    _pipe().save_pretrained(tmp_path / "base")
    card = model_card.lora_model_card(
        base_model=str(tmp_path / "base"),
        hyperparameters={},
        num_train_rows=1,
        num_steps=1,
        rank=4,
        lora_alpha=16,
        target_modules=TARGETS,
    )
    code = re.search(r"```python\n(.*?)```", card, re.S).group(1)
    code = code.replace(model_card.MODEL_PATH, str(folder)).replace(model_card.VIDEO_PATH, str(video))
    scope: dict = {}
    exec(compile(code.replace(model_card.SNIPPET_STEPS, "num_inference_steps=2"), "snippet", "exec"), scope)  # noqa: S102
    assert scope["audio"].shape == (1, 16000) and scope["pipe"].get_active_adapters() == ["speaker"]


def test_cli_lora_changes_the_output_and_weight_zero_does_not(tmp_path, saved_lora, video, capfd):
    folder, _ = saved_lora
    outputs = {}
    for name, extra in (
        ("base", []),
        ("lora", ["--lora", str(folder)]),
        ("zero", ["--lora", f"{folder}:0"]),
        ("two", ["--lora", f"{folder}:0.5", "--lora", f"{folder}:0.5"]),
    ):
        argv = [
            "dub",
            "--model",
            "tiny-random",
            str(video),
            "--transcript",
            TRANSCRIPT,
            "--steps",
            "2",
            "--out",
            str(tmp_path / name),
            *extra,
        ]
        assert main(argv) == 0, capfd.readouterr().err
        outputs[name] = sf.read(tmp_path / name / "clip.wav")[0]
    assert np.array_equal(outputs["zero"], outputs["base"])
    assert np.abs(outputs["lora"] - outputs["base"]).max() > 1e-2
    assert np.abs(outputs["two"] - outputs["lora"]).max() < 1e-3  # two halves of one adapter make the whole
    argv = [
        "dub",
        "--model",
        "tiny-random",
        str(video),
        "--transcript",
        TRANSCRIPT,
        "--out",
        str(tmp_path / "x"),
        "--lora",
        str(tmp_path),
    ]
    assert main(argv) == 1 and "no pytorch_lora_weights.safetensors" in capfd.readouterr().err
    requests = tmp_path / "requests.jsonl"  # batch takes --lora too
    requests.write_text(
        json.dumps({"video_path": str(video), "trans_cap": TRANSCRIPT, "text_prompt": "clean speech", "id": "row"})
        + "\n"
    )
    argv = [
        "batch",
        "--model",
        "tiny-random",
        str(requests),
        "--out",
        str(tmp_path / "batch"),
        "--steps",
        "2",
        "--lora",
        str(folder),
    ]
    assert main(argv) == 0, capfd.readouterr().err
    assert np.array_equal(sf.read(tmp_path / "batch" / "row.wav")[0], outputs["lora"])


def test_cli_lora_fuse_writes_a_plain_pipeline(tmp_path, saved_lora, video, capfd):
    folder, expected = saved_lora
    out = tmp_path / "fused"
    assert main(["lora", "fuse", "tiny-random", f"{folder}:0.5", str(out)]) == 0, capfd.readouterr().err
    assert "peft" not in (out / "transformer" / "config.json").read_text()
    fused = CineDubPipeline.from_pretrained(out)
    fused.set_progress_bar_config(disable=True)
    assert not any(isinstance(m, BaseTunerLayer) for m in fused.transformer.modules())
    reference = _pipe()
    apply_loras(reference, [(str(folder), 0.5)])
    assert _close(_run(fused, video), _run(reference, video), 1e-4)
    card = ModelCard.load(out / "README.md")
    assert "lora-fused" in card.data.tags and len(card.data.tags) == len(set(card.data.tags))
    before = sorted(p.name for p in out.iterdir())
    assert main(["lora", "fuse", "tiny-random", str(folder), str(out)]) == 1
    assert "OUT: " in capfd.readouterr().err and sorted(p.name for p in out.iterdir()) == before
    assert main(["lora", "fuse", "tiny-random", str(folder), str(out), "--overwrite", "--dtype", "bfloat16"]) == 0
    saved = safetensors.torch.load_file(next((out / "transformer").glob("*.safetensors")))
    assert {tensor.dtype for tensor in saved.values()} == {torch.bfloat16}


def test_scale_and_adapter_changes_between_calls_reach_the_cached_cross_attention(video):
    """The pipeline caches each call's cross-attention K/V: a LoRA on exactly those projections must still follow
    the scale, set_adapters and fusion of every call."""
    pipe = _pipe()
    _add_lora(pipe, "kv", targets=["audio_cross_attn.to_k", "transcript_cross_attn.to_v"])
    full = _run(pipe, video)
    third = _run(pipe, video, attention_kwargs={"scale": 0.3})
    assert not _close(third, full, 1e-3)
    assert torch.equal(_run(pipe, video), full)
    pipe.set_adapters(["kv"], [0.3])  # the same strength, set the other way
    assert _close(_run(pipe, video), third, 1e-5)
    pipe.set_adapters(["kv"], [1.0])
    pipe.fuse_lora()
    assert _close(_run(pipe, video), full, 1e-4)
    pipe.unfuse_lora()
    pipe.disable_lora()
    assert not _close(_run(pipe, video), full, 1e-3)
