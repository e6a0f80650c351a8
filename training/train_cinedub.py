# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""Train CineDub (the DiT and its condition embedder) on precomputed features, with accelerate.

Stage 1 (`--stage ambient`) learns video-to-audio on effects; stage 2 (`--stage linguistic`) adds speech (v2s) and
speech + effects (v2sa) by `--task_probs`, starting from the stage 1 output (the paper's Ambient-to-Linguistic
curriculum). The objective is the released model's v-objective on the continuous cosine schedule
(`cinedub_diffusers.training_utils`), so the trained model samples with the pipeline's scheduler unchanged; the
flags, loop, checkpoints and validation are `harness.py`'s, beside this script.

    python training/precompute_features.py --manifest M.jsonl --pretrained_model_name_or_path PIPE --output_dir FEATS
    accelerate launch training/train_cinedub.py --pretrained_model_name_or_path PIPE --train_data_dir FEATS \\
        --output_dir stage1 --stage ambient --max_train_steps 20000
    accelerate launch training/train_cinedub.py --pretrained_model_name_or_path stage1 --train_data_dir FEATS \\
        --output_dir stage2 --stage linguistic --task_probs v2a=0.3,v2s=0.4,v2sa=0.3 --max_train_steps 40000

Multi-GPU, multi-node, FSDP and DeepSpeed are accelerate's: pass `--config_file training/configs/<name>.yaml`.
`OUTPUT_DIR` ends as a pipeline folder (`CineDubPipeline.from_pretrained(OUTPUT_DIR)`) with a model card, beside
`checkpoint-<step>/` folders, `train_log.jsonl` (one line per optimisation step) and `validation/` wavs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from accelerate.utils import set_seed
from diffusers.training_utils import EMAModel

from cinedub_diffusers import CineDubPipeline, CineDubTransformer1DModel
from cinedub_diffusers.model_card import trained_model_card
from cinedub_diffusers.pipelines.loading import load_pipeline
from cinedub_diffusers.training_utils import EpochSampler, FeatureDataset, feature_loader
from cinedub_diffusers.utils.import_utils import run_script
from harness import (
    add_training_arguments,
    check_training_arguments,
    make_accelerator,
    make_optimizer,
    train_features,
    training_objective,
    usable_rows,
    validation_wavs,
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    groups = add_training_arguments(parser, learning_rate=5e-5)
    data, optim = groups["data"], groups["optim"]
    data.add_argument(
        "--transformer_config",
        default=None,
        help="JSON config of a transformer to train from random weights instead of the pipeline's",
    )
    data.add_argument(
        "--stage",
        choices=("ambient", "linguistic"),
        required=True,
        help="ambient: v2a only (stage 1); linguistic: v2a, v2s and v2sa by --task_probs (stage 2)",
    )
    data.add_argument(
        "--shared_cross_attention",
        action="store_true",
        help="the paper's ablation: one cross-attention over audio and transcript tokens (random weights)",
    )
    optim.add_argument("--use_ema", action="store_true", help="keep an EMA of the weights; the output is the EMA")
    optim.add_argument("--ema_decay", type=float, default=0.9999)
    return check_training_arguments(parser, parser.parse_args(argv))


def build_transformer(args: argparse.Namespace, base: CineDubPipeline) -> CineDubTransformer1DModel:
    """The pipeline's transformer, or random weights of `--transformer_config` (or of the pipeline's config)."""
    if args.transformer_config is None and not args.shared_cross_attention:
        return base.transformer
    if args.transformer_config is not None:
        path = Path(args.transformer_config)
        if not path.is_file():
            raise FileNotFoundError(f"--transformer_config: no such file: {path}")
        config = json.loads(path.read_text())
    else:
        config = dict(base.transformer.config)
    if args.shared_cross_attention:
        config["shared_cross_attention"] = True
    return CineDubTransformer1DModel.from_config(config)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    output_dir = Path(args.output_dir)
    accelerator = make_accelerator(args, find_unused_parameters=True)  # v2a rows skip the transcript
    set_seed(args.seed)  # random initial weights (--transformer_config) are the same on every process

    # 1. Model, data, optimiser
    base = load_pipeline(args.pretrained_model_name_or_path)
    transformer = build_transformer(args, base).float().train()
    transformer.requires_grad_(True)
    vae, scheduler, vocoder = base.vae.eval(), base.scheduler, base.vocoder
    vae.requires_grad_(False)
    window_seconds = transformer.config.sample_frames / transformer.config.latent_frame_rate
    del base
    if args.gradient_checkpointing:
        transformer.enable_gradient_checkpointing()

    dataset = FeatureDataset(
        args.train_data_dir, rows=usable_rows(args.train_data_dir, args, limit=args.max_train_samples)
    )
    sampler = EpochSampler(len(dataset), args.seed, global_batch_size=args.train_batch_size * accelerator.num_processes)
    dataloader = feature_loader(dataset, sampler, args.train_batch_size, args.num_workers)
    objective = training_objective(transformer, args, window_seconds)
    optimizer, lr_scheduler = make_optimizer(args, transformer, accelerator.num_processes)
    ema = None
    if args.use_ema:
        ema = EMAModel(
            transformer.parameters(),
            decay=args.ema_decay,
            model_cls=CineDubTransformer1DModel,
            model_config=transformer.config,
        )
    objective, optimizer, dataloader, lr_scheduler = accelerator.prepare(objective, optimizer, dataloader, lr_scheduler)
    if ema is not None:
        ema.to(accelerator.device)
        accelerator.register_for_checkpointing(ema)
    vae.to(accelerator.device)
    validation_rows = [dataset[i] for i in range(min(args.num_validation_rows, len(dataset)))]

    # 2. Resume and train
    def on_step() -> None:
        if ema is not None:
            ema.step(accelerator.unwrap_model(objective).transformer.parameters())

    def validate(step: int) -> None:
        run_validation(args, accelerator, objective, ema, vae, scheduler, validation_rows, step, vocoder)

    global_step = train_features(
        accelerator,
        args,
        objective,
        optimizer,
        dataloader,
        lr_scheduler,
        sampler,
        project_name="cinedub",
        on_step=on_step,
        validate=validate,
    )

    # 3. Save the pipeline (EMA weights with --use_ema) and its model card
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        transformer = accelerator.unwrap_model(objective).transformer
        if ema is not None:
            ema.copy_to(transformer.parameters())
        if not (args.validation_steps and global_step % args.validation_steps == 0):  # not already done
            run_validation(args, accelerator, objective, None, vae, scheduler, validation_rows, global_step, vocoder)
        save_pipeline(args, transformer, output_dir, num_rows=len(dataset), steps=global_step)
    accelerator.end_training()
    return 0


def run_validation(args, accelerator, objective, ema, vae, scheduler, rows, step, vocoder=None) -> None:
    transformer = accelerator.unwrap_model(objective).transformer
    if ema is not None:  # validate the EMA weights, then put the training weights back
        ema.store(transformer.parameters())
        ema.copy_to(transformer.parameters())
    try:
        validation_wavs(args, accelerator, transformer, vae, scheduler, rows, step, vocoder)
    finally:
        if ema is not None:
            ema.restore(transformer.parameters())


def save_pipeline(args, transformer: CineDubTransformer1DModel, output_dir: Path, num_rows: int, steps: int) -> None:
    """The base pipeline with the trained transformer, written as a `from_pretrained` folder, and its model card."""
    pipe = load_pipeline(args.pretrained_model_name_or_path)
    pipe.transformer = transformer.eval()
    pipe.save_pretrained(str(output_dir))
    hyperparameters = {k: v for k, v in vars(args).items() if isinstance(v, int | float | str | bool | type(None))}
    base_model = None if args.transformer_config or args.shared_cross_attention else args.pretrained_model_name_or_path
    components = [name for name, value in pipe.components.items() if value is not None]
    card = trained_model_card(
        base_model=base_model,
        stage=args.stage,
        hyperparameters=hyperparameters,
        num_train_rows=num_rows,
        num_steps=steps,
        components=components,
    )
    (output_dir / "README.md").write_text(card)


if __name__ == "__main__":
    raise SystemExit(run_script(main))
