"""The accelerate configs in training/configs/ load as accelerate reads them, and `accelerate launch` runs training."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from accelerate.commands.config.config_args import load_config_from_file
from accelerate.utils import DistributedType

from _helpers import REPO_ROOT
from cinedub_diffusers.synthetic import SynthOptions, generate_corpus
from cinedub_diffusers.testing import tiny_pipeline

CONFIGS = {
    "single.yaml": (DistributedType.NO, 1, 1),
    "ddp.yaml": (DistributedType.MULTI_GPU, 8, 1),
    "fsdp.yaml": (DistributedType.FSDP, 8, 1),
    "deepspeed_zero2.yaml": (DistributedType.DEEPSPEED, 8, 1),
    "multi_node.yaml": (DistributedType.MULTI_GPU, 16, 2),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_config_loads_as_accelerate_reads_it(name):
    config = load_config_from_file(str(REPO_ROOT / "training" / "configs" / name))
    assert (config.distributed_type, config.num_processes, config.num_machines) == CONFIGS[name]
    assert config.mixed_precision == "bf16"
    if name == "fsdp.yaml":
        assert config.fsdp_config["fsdp_transformer_layer_cls_to_wrap"] == "CineDubTransformerBlock"
    if name == "deepspeed_zero2.yaml":
        assert config.deepspeed_config["zero_stage"] == 2


def test_accelerate_launch_runs_both_scripts_with_the_single_config(tmp_path):
    """`accelerate launch --config_file training/configs/single.yaml` (forced onto the CPU, float32) precomputes and
    trains: the command the README gives."""
    options = SynthOptions(duration=(2.0, 2.0), size=(96, 64), test_fraction=0.0)
    manifest = generate_corpus(tmp_path / "synth", clips=2, seed=4, options=options, workers=1)
    tiny_pipeline().save_pretrained(tmp_path / "tiny")
    launch = [
        sys.executable,
        "-m",
        "accelerate.commands.launch",
        "--config_file",
        str(REPO_ROOT / "training" / "configs" / "single.yaml"),
        "--cpu",
        "--mixed_precision",
        "no",
    ]
    subprocess.run(
        [
            *launch,
            str(REPO_ROOT / "training" / "precompute_features.py"),
            "--manifest",
            str(manifest),
            "--pretrained_model_name_or_path",
            str(tmp_path / "tiny"),
            "--output_dir",
            str(tmp_path / "f"),
        ],
        check=True,
        capture_output=True,
    )
    subprocess.run(
        [
            *launch,
            str(REPO_ROOT / "training" / "train_cinedub.py"),
            "--pretrained_model_name_or_path",
            str(tmp_path / "tiny"),
            "--train_data_dir",
            str(tmp_path / "f"),
            "--output_dir",
            str(tmp_path / "out"),
            "--stage",
            "linguistic",
            "--max_train_steps",
            "2",
            "--report_to",
            "tensorboard",
            "--validation_steps",
            "2",
            "--num_validation_rows",
            "1",
            "--validation_inference_steps",
            "2",
        ],
        check=True,
        capture_output=True,
    )
    log = [json.loads(line) for line in (tmp_path / "out" / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2]
    assert (tmp_path / "out" / "model_index.json").is_file()
    # the tracker got the losses and the validation audio; the wav is on disk too
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(
        str(next((tmp_path / "out" / "logs").rglob("events.out.tfevents.*")).parent),
        size_guidance={"audio": 0, "scalars": 0},
    )
    events.Reload()
    assert [e.step for e in events.Scalars("loss")] == [1, 2]
    assert any(tag.startswith("validation/") for tag in events.Tags()["audio"])
    assert len(list((tmp_path / "out" / "validation").glob("step-000002_*.wav"))) == 1
