# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""Train CineDub (the DiT and its condition embedder) on precomputed features, with accelerate.

Stage 1 (`--stage ambient`) learns video-to-audio on effects; stage 2 (`--stage linguistic`) adds speech (v2s) and
speech + effects (v2sa) by `--task_probs`, starting from the stage 1 output (the paper's Ambient-to-Linguistic
curriculum). The objective is the released model's v-objective on the continuous cosine schedule
(`cinedub_diffusers.training_utils`), so the trained model samples with the pipeline's scheduler unchanged.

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
import math
import shutil
from pathlib import Path

import torch
from accelerate import Accelerator
from accelerate.logging import get_logger
from accelerate.utils import DistributedDataParallelKwargs, ProjectConfiguration, set_seed
from diffusers.optimization import get_scheduler
from diffusers.training_utils import EMAModel
from tqdm.auto import tqdm

from cinedub_diffusers import CineDubPipeline, CineDubTransformer1DModel
from cinedub_diffusers.cli import load_pipeline
from cinedub_diffusers.media import write_wav
from cinedub_diffusers.model_card import trained_model_card
from cinedub_diffusers.training_utils import (
    CONDITION_GROUPS,
    TASKS,
    CineDubTrainingObjective,
    EpochSampler,
    FeatureDataset,
    ObjectiveConfig,
    collate_rows,
    parse_probs,
    parse_range,
    read_index,
    stage_tasks,
)

logger = get_logger(__name__)
LEARNED_TOKENS = ("audio_meta_token", "transcript_meta_token", "clip_mask_token", "sync_mask_token")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    data = parser.add_argument_group("model and data")
    data.add_argument(
        "--pretrained_model_name_or_path",
        required=True,
        help="pipeline folder (a converted model or a stage 1 output), hub repo id, or tiny-random",
    )
    data.add_argument(
        "--transformer_config",
        default=None,
        help="JSON config of a transformer to train from random weights instead of the pipeline's",
    )
    data.add_argument("--train_data_dir", required=True, help="folder written by training/precompute_features.py")
    data.add_argument("--output_dir", required=True, help="where the pipeline, checkpoints and logs go")
    data.add_argument(
        "--stage",
        choices=("ambient", "linguistic"),
        required=True,
        help="ambient: v2a only (stage 1); linguistic: v2a, v2s and v2sa by --task_probs (stage 2)",
    )
    data.add_argument(
        "--task_probs",
        default="v2a=0.3,v2s=0.4,v2sa=0.3",
        help="stage 2 task probabilities, renormalised over the tasks each row supports",
    )
    data.add_argument(
        "--mix_snr_db",
        default="-5,10",
        help="LOW,HIGH speech-to-effects ratio (dB) of the synthetic v2sa mixtures to draw from (those "
        "precomputed with --mix_snr_db_grid; the natural mixture is always eligible)",
    )
    data.add_argument(
        "--condition_dropout_prob",
        default="0.1",
        help="per-row probability of replacing a condition group by the CFG null: one number, or "
        f"{','.join(g + '=P' for g in CONDITION_GROUPS)}",
    )
    data.add_argument(
        "--shared_cross_attention",
        action="store_true",
        help="the paper's ablation: one cross-attention over audio and transcript tokens (random weights)",
    )
    data.add_argument("--timestep_sampling", choices=("uniform", "logit_normal"), default="uniform")
    data.add_argument("--num_workers", type=int, default=0, help="DataLoader worker processes")

    optim = parser.add_argument_group("optimisation")
    optim.add_argument("--max_train_steps", type=int, required=True, help="optimisation steps")
    optim.add_argument("--train_batch_size", type=int, default=4, help="rows per process per micro-batch")
    optim.add_argument("--gradient_accumulation_steps", type=int, default=1)
    optim.add_argument("--learning_rate", type=float, default=5e-5)
    optim.add_argument(
        "--meta_token_learning_rate",
        type=float,
        default=None,
        help="learning rate of the meta and mask tokens (default: --learning_rate); no weight decay",
    )
    optim.add_argument("--adam_beta1", type=float, default=0.9)
    optim.add_argument("--adam_beta2", type=float, default=0.999)
    optim.add_argument("--adam_weight_decay", type=float, default=1e-3)
    optim.add_argument("--adam_epsilon", type=float, default=1e-8)
    optim.add_argument("--max_grad_norm", type=float, default=1.0)
    optim.add_argument(
        "--lr_scheduler",
        default="constant_with_warmup",
        help="diffusers' get_scheduler: constant, constant_with_warmup, linear, cosine, ...",
    )
    optim.add_argument("--lr_warmup_steps", type=int, default=0)
    optim.add_argument(
        "--mixed_precision", choices=("no", "fp16", "bf16"), default=None, help="default: accelerate's config"
    )
    optim.add_argument("--gradient_checkpointing", action="store_true")
    optim.add_argument("--use_ema", action="store_true", help="keep an EMA of the weights; the output is the EMA")
    optim.add_argument("--ema_decay", type=float, default=0.9999)
    optim.add_argument("--seed", type=int, default=0)

    run = parser.add_argument_group("checkpoints, logs and validation")
    run.add_argument("--checkpointing_steps", type=int, default=500)
    run.add_argument("--checkpoints_total_limit", type=int, default=None)
    run.add_argument("--resume_from_checkpoint", default=None, help="a checkpoint folder, or 'latest'")
    run.add_argument("--validation_steps", type=int, default=0, help="every N steps (0: only at the end)")
    run.add_argument("--num_validation_rows", type=int, default=2)
    run.add_argument("--validation_inference_steps", type=int, default=25)
    run.add_argument("--report_to", choices=("tensorboard", "wandb", "none"), default="none")
    args = parser.parse_args(argv)

    for name in ("max_train_steps", "train_batch_size", "gradient_accumulation_steps", "checkpointing_steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1")
    try:
        args.task_probs_dict = parse_probs(args.task_probs, TASKS, "--task_probs")
        args.dropout_dict = parse_probs(args.condition_dropout_prob, CONDITION_GROUPS, "--condition_dropout_prob")
        args.snr_range = parse_range(args.mix_snr_db, "--mix_snr_db")
    except ValueError as error:
        parser.error(str(error))
    if args.stage == "linguistic" and not any(args.task_probs_dict.values()):
        parser.error("--task_probs: give at least one task a positive probability")
    return args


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


def parameter_groups(model: torch.nn.Module, args: argparse.Namespace) -> list[dict]:
    """AdamW groups: the learned tokens (own learning rate, no weight decay), then everything else."""
    tokens, others = [], []
    for name, parameter in model.named_parameters():
        (tokens if name.rsplit(".", 1)[-1] in LEARNED_TOKENS else others).append(parameter)
    token_lr = args.meta_token_learning_rate or args.learning_rate
    return [
        {"params": others, "lr": args.learning_rate, "weight_decay": args.adam_weight_decay},
        {"params": tokens, "lr": token_lr, "weight_decay": 0.0},
    ]


def find_checkpoint(output_dir: Path, value: str) -> Path | None:
    if value != "latest":
        path = Path(value)
        if not path.is_dir():
            raise FileNotFoundError(f"--resume_from_checkpoint: no such checkpoint folder: {path}")
        return path
    found = sorted(output_dir.glob("checkpoint-*"), key=lambda p: int(p.name.split("-")[1]))
    return found[-1] if found else None


def validate(args, accelerator, transformer, vae, scheduler, rows: list[dict], step: int) -> None:
    """Dub the first validation rows from their features; wavs under OUTPUT_DIR/validation/ and to the tracker."""
    pipe = CineDubPipeline(vae=vae, transformer=transformer, scheduler=scheduler)
    pipe.set_progress_bar_config(disable=True)
    folder = Path(args.output_dir) / "validation"
    folder.mkdir(parents=True, exist_ok=True)
    transformer.eval()
    for row in rows:
        meta = row["meta"]
        options = stage_tasks(meta, args.stage, args.task_probs_dict, args.snr_range)
        task = "v2sa" if "v2sa" in options else "v2s" if "v2s" in options else "v2a"
        speech, effects = task != "v2a", task != "v2s"
        audio = pipe(
            clip_embeds=[row["clip_embeds"]],
            sync_embeds=[row["sync_embeds"]],
            transcript=None if speech else "none_speech",
            transcript_embeds=row["transcript_embeds"][None] if speech else None,
            audio_prompt=None if effects else "clean speech",
            audio_prompt_embeds=row["audio_prompt_embeds"][None] if effects else None,
            reference_audio=row["reference_wave"][None, None] if speech and "reference_wave" in row else None,
            task=task,
            duration=min(float(meta["dur"]), pipe.window_seconds),
            num_inference_steps=args.validation_inference_steps,
            generator=torch.Generator().manual_seed(args.seed),
        ).audios[0, 0]
        write_wav(folder / f"step-{step:06d}_{meta['id']}_{task}.wav", audio, pipe.sample_rate)
        for tracker in accelerator.trackers:
            if tracker.name == "tensorboard":
                tracker.writer.add_audio(f"validation/{meta['id']}", audio, step, sample_rate=pipe.sample_rate)
            elif tracker.name == "wandb":
                import wandb

                tracker.log({f"validation/{meta['id']}": wandb.Audio(audio, sample_rate=pipe.sample_rate)}, step=step)
    transformer.train()


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    output_dir = Path(args.output_dir)
    accelerator = Accelerator(
        gradient_accumulation_steps=args.gradient_accumulation_steps,
        mixed_precision=args.mixed_precision,
        log_with=None if args.report_to == "none" else args.report_to,
        project_config=ProjectConfiguration(project_dir=str(output_dir), logging_dir=str(output_dir / "logs")),
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],  # v2a rows skip the transcript
    )
    set_seed(args.seed)  # random initial weights (--transformer_config) are the same on every process

    # 1. Model, data, optimiser
    base = load_pipeline(args.pretrained_model_name_or_path)
    transformer = build_transformer(args, base).float().train()
    transformer.requires_grad_(True)
    vae, scheduler = base.vae.eval(), base.scheduler
    vae.requires_grad_(False)
    window_seconds = transformer.config.sample_frames / transformer.config.latent_frame_rate
    del base
    if args.gradient_checkpointing:
        transformer.enable_gradient_checkpointing()

    index = [row for row in read_index(args.train_data_dir) if row.get("status") == "ok"]
    usable = [r["id"] for r in index if stage_tasks(r, args.stage, args.task_probs_dict, args.snr_range)]
    if not usable:
        raise ValueError(f"--train_data_dir: no row supports the {args.stage} stage's tasks")
    dataset = FeatureDataset(args.train_data_dir, rows=usable)
    sampler = EpochSampler(len(dataset), args.seed)
    dataloader = torch.utils.data.DataLoader(
        dataset, batch_size=args.train_batch_size, sampler=sampler, collate_fn=collate_rows,
        num_workers=args.num_workers, drop_last=False,
    )  # fmt: skip
    objective = CineDubTrainingObjective(
        transformer,
        ObjectiveConfig(
            stage=args.stage,
            task_probs=args.task_probs_dict,
            dropout_probs=args.dropout_dict,
            snr_range=args.snr_range,
            timestep_sampling=args.timestep_sampling,
            seed=args.seed,
        ),  # fmt: skip
        window_seconds,
    )
    optimizer = torch.optim.AdamW(
        parameter_groups(transformer, args), betas=(args.adam_beta1, args.adam_beta2), eps=args.adam_epsilon
    )
    lr_scheduler = get_scheduler(
        args.lr_scheduler, optimizer, num_warmup_steps=args.lr_warmup_steps * accelerator.num_processes,
        num_training_steps=args.max_train_steps * accelerator.num_processes,
    )  # fmt: skip
    ema = None
    if args.use_ema:
        ema = EMAModel(transformer.parameters(), decay=args.ema_decay, model_cls=CineDubTransformer1DModel,
                       model_config=transformer.config)  # fmt: skip
    objective, optimizer, dataloader, lr_scheduler = accelerator.prepare(objective, optimizer, dataloader, lr_scheduler)
    if ema is not None:
        ema.to(accelerator.device)
        accelerator.register_for_checkpointing(ema)
    vae.to(accelerator.device)
    steps_per_epoch = math.ceil(len(dataloader) / args.gradient_accumulation_steps)
    if accelerator.is_main_process:
        tracked = {k: v for k, v in vars(args).items() if isinstance(v, int | float | str | bool)}
        accelerator.init_trackers("cinedub", config=tracked)

    # 2. Resume
    global_step = 0
    if args.resume_from_checkpoint:
        checkpoint = find_checkpoint(output_dir, args.resume_from_checkpoint)
        if checkpoint is None:
            accelerator.print("no checkpoint found: starting a new run")
        else:
            accelerator.load_state(str(checkpoint))
            global_step = int(checkpoint.name.split("-")[1])
            accelerator.print(f"resumed from {checkpoint} at step {global_step}")
    log_path = output_dir / "train_log.jsonl"
    if accelerator.is_main_process:
        output_dir.mkdir(parents=True, exist_ok=True)
        kept = [line for line in log_path.read_text().splitlines() if json.loads(line)["step"] <= global_step] \
            if log_path.is_file() and global_step else []  # fmt: skip
        log_path.write_text("".join(line + "\n" for line in kept))
    validation_rows = [dataset[i] for i in range(min(args.num_validation_rows, len(dataset)))]

    # 3. Train
    first_epoch = global_step // steps_per_epoch
    skip_batches = (global_step % steps_per_epoch) * args.gradient_accumulation_steps
    bar = tqdm(total=args.max_train_steps, initial=global_step, desc="steps",
               disable=not accelerator.is_local_main_process)  # fmt: skip
    sums = torch.zeros(2, len(TASKS), device=accelerator.device)  # loss sums and row counts per task
    epoch = first_epoch
    while global_step < args.max_train_steps:
        sampler.epoch = epoch
        batches = accelerator.skip_first_batches(dataloader, skip_batches) if skip_batches else dataloader
        skip_batches = 0
        for rows in batches:
            with accelerator.accumulate(objective):
                loss, row_losses, tasks = objective(rows, epoch)
                accelerator.backward(loss)
                if accelerator.sync_gradients and args.max_grad_norm > 0:
                    accelerator.clip_grad_norm_(objective.parameters(), args.max_grad_norm)
                optimizer.step()
                lr_scheduler.step()
                optimizer.zero_grad()
            for value, task in zip(row_losses, tasks):
                sums[0, TASKS.index(task)] += value
                sums[1, TASKS.index(task)] += 1
            if not accelerator.sync_gradients:
                continue
            global_step += 1
            bar.update()
            if ema is not None:
                ema.step(accelerator.unwrap_model(objective).transformer.parameters())
            totals = accelerator.reduce(sums, reduction="sum").cpu()
            sums.zero_()
            record = {"step": global_step, "loss": float(totals[0].sum() / totals[1].sum().clamp_min(1))}
            record.update(
                {f"loss_{t}": float(totals[0, i] / totals[1, i]) for i, t in enumerate(TASKS) if totals[1, i]}
            )
            record.update(lr=lr_scheduler.get_last_lr()[0], stage=args.stage, epoch=epoch)
            accelerator.log({k: v for k, v in record.items() if k != "stage"}, step=global_step)
            bar.set_postfix(loss=f"{record['loss']:.4f}")
            if accelerator.is_main_process:
                with log_path.open("a") as log:
                    log.write(json.dumps(record) + "\n")
            if global_step % args.checkpointing_steps == 0 or global_step == args.max_train_steps:
                save_checkpoint(accelerator, args, output_dir, global_step)
            if args.validation_steps and global_step % args.validation_steps == 0 and accelerator.is_main_process:
                run_validation(args, accelerator, objective, ema, vae, scheduler, validation_rows, global_step)
            if global_step >= args.max_train_steps:
                break
        epoch += 1
    bar.close()

    # 4. Save the pipeline (EMA weights with --use_ema) and its model card
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        transformer = accelerator.unwrap_model(objective).transformer
        if ema is not None:
            ema.copy_to(transformer.parameters())
        if not (args.validation_steps and global_step % args.validation_steps == 0):  # not already done
            run_validation(args, accelerator, objective, None, vae, scheduler, validation_rows, global_step)
        save_pipeline(args, transformer, output_dir, num_rows=len(dataset), steps=global_step)
    accelerator.end_training()
    return 0


def run_validation(args, accelerator, objective, ema, vae, scheduler, rows, step) -> None:
    transformer = accelerator.unwrap_model(objective).transformer
    if ema is not None:  # validate the EMA weights, then put the training weights back
        ema.store(transformer.parameters())
        ema.copy_to(transformer.parameters())
    try:
        validate(args, accelerator, transformer, vae, scheduler, rows, step)
    finally:
        if ema is not None:
            ema.restore(transformer.parameters())


def save_checkpoint(accelerator, args, output_dir: Path, step: int) -> None:
    """`OUTPUT_DIR/checkpoint-<step>` (accelerate's state: weights, optimiser, scheduler, EMA, RNG)."""
    if accelerator.is_main_process and args.checkpoints_total_limit is not None:
        found = sorted(output_dir.glob("checkpoint-*"), key=lambda p: int(p.name.split("-")[1]))
        for old in found[: max(0, len(found) - args.checkpoints_total_limit + 1)]:
            shutil.rmtree(old)
    accelerator.wait_for_everyone()
    accelerator.save_state(str(output_dir / f"checkpoint-{step}"))


def save_pipeline(args, transformer: CineDubTransformer1DModel, output_dir: Path, num_rows: int, steps: int) -> None:
    """The base pipeline with the trained transformer, written as a `from_pretrained` folder, and its model card."""
    pipe = load_pipeline(args.pretrained_model_name_or_path)
    pipe.transformer = transformer.eval()
    pipe.save_pretrained(str(output_dir))
    hyperparameters = {k: v for k, v in vars(args).items() if isinstance(v, int | float | str | bool | type(None))}
    base_model = None if args.transformer_config or args.shared_cross_attention else args.pretrained_model_name_or_path
    components = [name for name, value in pipe.components.items() if value is not None]
    card = trained_model_card(
        base_model=base_model, stage=args.stage, hyperparameters=hyperparameters, num_train_rows=num_rows,
        num_steps=steps, components=components,
    )  # fmt: skip
    (output_dir / "README.md").write_text(card)


if __name__ == "__main__":
    raise SystemExit(main())
