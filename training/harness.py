# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""What the training scripts share around the library's objectives: flags, the accelerator, the optimiser, the loop,
checkpoints, resume and validation. The scripts import it as a sibling module (`from harness import ...`), as
`python training/X.py`, `accelerate launch training/X.py` and torchrun put the script's folder first on the path.

`train_loop` is the one loop of `train_cinedub.py`, `train_lora.py` and `train_vae.py`; `train_features` runs it on
a `CineDubTrainingObjective` (the loss per task in the log).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from accelerate import Accelerator
from accelerate.utils import DistributedDataParallelKwargs, ProjectConfiguration
from diffusers.optimization import get_scheduler
from tqdm.auto import tqdm

from cinedub_diffusers import CineDubPipeline, CineDubTransformer1DModel
from cinedub_diffusers._files import staged_folder, write_atomic
from cinedub_diffusers.media import write_wav
from cinedub_diffusers.training_utils import (
    CONDITION_GROUPS,
    TASKS,
    CineDubTrainingObjective,
    ObjectiveConfig,
    dub_feature_row,
    parse_probs,
    parse_range,
    read_index,
    stage_tasks,
)
from cinedub_diffusers.utils.import_utils import import_optional, require_tracker

LEARNED_TOKENS = ("audio_meta_token", "transcript_meta_token", "clip_mask_token", "sync_mask_token")
LOG_NAME = "train_log.jsonl"

# ----------------------------------------------------------------------------------------------------------------------
# Flags
# ----------------------------------------------------------------------------------------------------------------------


def add_training_arguments(parser: argparse.ArgumentParser, learning_rate: float) -> dict[str, argparse._ArgumentGroup]:
    """The data, optimisation, checkpoint, tracker and validation flags of `train_cinedub.py` and `train_lora.py`;
    returns the groups ("model and data", "optimisation", "checkpoints, logs and validation") for a script's own."""
    data = parser.add_argument_group("model and data")
    data.add_argument(
        "--pretrained_model_name_or_path",
        required=True,
        help="pipeline folder (a converted model or a stage 1 output), hub repo id, or tiny-random",
    )
    data.add_argument("--train_data_dir", required=True, help="folder written by training/precompute_features.py")
    data.add_argument("--output_dir", required=True, help="where the output, checkpoints and logs go")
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
    data.add_argument("--timestep_sampling", choices=("uniform", "logit_normal"), default="uniform")
    data.add_argument(
        "--alignment_loss_weight",
        type=float,
        default=0.0,
        help="> 0 adds this times an attention loss: each audio frame inside a timed word makes the first head of "
        "every transcript cross-attention look at that word's tokens (rows with `transcript_word_spans`, which "
        "precompute_features.py stores for CineDub-Synth's timed words); 0 (default) trains as released",
    )
    data.add_argument(
        "--alignment_targets",
        choices=("word", "progressive"),
        default="word",
        help="what a frame of a timed word looks at under --alignment_loss_weight: all the word's tokens (word), or "
        "the one token at the frame's place in the word, the word's time shared evenly by its tokens (progressive: "
        "for a tokenizer that spells words out)",
    )
    data.add_argument(
        "--max_train_samples",
        type=int,
        default=None,
        help="train on the first N usable rows only (diffusers' flag: quicker runs, or a memorisation check)",
    )
    data.add_argument("--num_workers", type=int, default=0, help="DataLoader worker processes")

    optim = parser.add_argument_group("optimisation")
    optim.add_argument("--max_train_steps", type=int, required=True, help="optimisation steps")
    optim.add_argument("--train_batch_size", type=int, default=4, help="rows per process per micro-batch")
    optim.add_argument("--gradient_accumulation_steps", type=int, default=1)
    optim.add_argument("--learning_rate", type=float, default=learning_rate)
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
    optim.add_argument("--seed", type=int, default=0)

    run = parser.add_argument_group("checkpoints, logs and validation")
    add_checkpoint_arguments(run)
    run.add_argument("--validation_steps", type=int, default=0, help="every N steps (0: only at the end)")
    run.add_argument("--num_validation_rows", type=int, default=2)
    run.add_argument("--validation_inference_steps", type=int, default=25)
    return {"data": data, "optim": optim, "run": run}


def add_checkpoint_arguments(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """The checkpoint and tracker flags of `train_loop`, which every training script shares."""
    parser.add_argument("--checkpointing_steps", type=int, default=500)
    parser.add_argument(
        "--checkpoints_total_limit", type=int, default=None, help="keep the newest N checkpoint folders (default: all)"
    )
    parser.add_argument("--resume_from_checkpoint", default=None, help="a checkpoint folder, or 'latest'")
    parser.add_argument("--report_to", choices=("tensorboard", "wandb", "none"), default="none")


def check_loop_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse (`parser.error`) a count of the loop's flags below 1."""
    for name in ("max_train_steps", "train_batch_size", "gradient_accumulation_steps", "checkpointing_steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1")


def check_training_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.Namespace:
    """Refuse bad values of `add_training_arguments`' flags (`parser.error`) and parse them: `task_probs_dict`,
    `dropout_dict`, `snr_range`. Needs `args.stage`."""
    check_loop_arguments(parser, args)
    if args.max_train_samples is not None and args.max_train_samples < 1:
        parser.error(f"--max_train_samples must be at least 1, got {args.max_train_samples}")
    try:
        args.task_probs_dict = parse_probs(args.task_probs, TASKS, "--task_probs")
        args.dropout_dict = parse_probs(args.condition_dropout_prob, CONDITION_GROUPS, "--condition_dropout_prob")
        args.snr_range = parse_range(args.mix_snr_db, "--mix_snr_db")
    except ValueError as error:
        parser.error(str(error))
    if args.stage == "linguistic" and not any(args.task_probs_dict.values()):
        parser.error("--task_probs: give at least one task a positive probability")
    return args


# ----------------------------------------------------------------------------------------------------------------------
# Accelerator, data, objective, optimiser
# ----------------------------------------------------------------------------------------------------------------------


def make_accelerator(args: argparse.Namespace, find_unused_parameters: bool = False) -> Accelerator:
    """The scripts' `Accelerator`: gradient accumulation, mixed precision, tracker and project folder from `args`;
    `find_unused_parameters` for DDP where a batch may leave parameters out (CineDub's v2a rows skip the transcript).
    """
    require_tracker(args.report_to)
    output_dir = Path(args.output_dir)
    return Accelerator(
        gradient_accumulation_steps=args.gradient_accumulation_steps,
        mixed_precision=args.mixed_precision,
        log_with=None if args.report_to == "none" else args.report_to,
        project_config=ProjectConfiguration(project_dir=str(output_dir), logging_dir=str(output_dir / "logs")),
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=find_unused_parameters)],
    )


def usable_rows(
    feature_dir: str | Path, args: argparse.Namespace, flag: str = "--train_data_dir", limit: int | None = None
) -> list[str]:
    """The ids of a feature folder's rows that support a task of `args.stage`, the first `limit` of them when given
    (a ValueError if none does)."""
    index = [row for row in read_index(feature_dir) if row.get("status") == "ok"]
    usable = [r["id"] for r in index if stage_tasks(r, args.stage, args.task_probs_dict, args.snr_range)]
    if not usable:
        raise ValueError(f"{flag}: no row supports the {args.stage} stage's tasks")
    return usable[:limit]


def training_objective(
    transformer: CineDubTransformer1DModel, args: argparse.Namespace, window_seconds: float
) -> CineDubTrainingObjective:
    """`CineDubTrainingObjective` with the `ObjectiveConfig` of the scripts' flags."""
    config = ObjectiveConfig(
        stage=args.stage,
        task_probs=args.task_probs_dict,
        dropout_probs=args.dropout_dict,
        snr_range=args.snr_range,
        timestep_sampling=args.timestep_sampling,
        seed=args.seed,
        alignment_loss_weight=args.alignment_loss_weight,
        alignment_targets=args.alignment_targets,
    )
    return CineDubTrainingObjective(transformer, config, window_seconds)


def parameter_groups(model: torch.nn.Module, args: argparse.Namespace) -> list[dict]:
    """AdamW groups of the trainable parameters: everything else, then the learned tokens (own learning rate, no
    weight decay)."""
    tokens, others = [], []
    for name, parameter in model.named_parameters():
        if parameter.requires_grad:
            (tokens if name.rsplit(".", 1)[-1] in LEARNED_TOKENS else others).append(parameter)
    token_lr = args.meta_token_learning_rate or args.learning_rate
    return [
        {"params": others, "lr": args.learning_rate, "weight_decay": args.adam_weight_decay},
        {"params": tokens, "lr": token_lr, "weight_decay": 0.0},
    ]


def make_lr_scheduler(args: argparse.Namespace, optimizer: torch.optim.Optimizer, num_processes: int):
    """diffusers' `get_scheduler` of `--lr_scheduler` (stepped once per process per optimisation step)."""
    return get_scheduler(
        args.lr_scheduler,
        optimizer,
        num_warmup_steps=args.lr_warmup_steps * num_processes,
        num_training_steps=args.max_train_steps * num_processes,
    )


def make_optimizer(args: argparse.Namespace, model: torch.nn.Module, num_processes: int):
    """AdamW over `parameter_groups(model)` and its `make_lr_scheduler`."""
    optimizer = torch.optim.AdamW(
        parameter_groups(model, args), betas=(args.adam_beta1, args.adam_beta2), eps=args.adam_epsilon
    )
    return optimizer, make_lr_scheduler(args, optimizer, num_processes)


# ----------------------------------------------------------------------------------------------------------------------
# Checkpoints and resume
# ----------------------------------------------------------------------------------------------------------------------


def _checkpoints(output_dir: Path) -> list[Path]:
    """`output_dir`'s `checkpoint-<step>` folders, oldest first."""
    return sorted(output_dir.glob("checkpoint-*"), key=lambda p: int(p.name.split("-")[1]))


def find_checkpoint(output_dir: Path, value: str) -> Path | None:
    """`--resume_from_checkpoint`: the folder given, or the highest `checkpoint-<step>` of `output_dir` ('latest')."""
    if value != "latest":
        path = Path(value)
        if not path.is_dir():
            raise FileNotFoundError(f"--resume_from_checkpoint: no such checkpoint folder: {path}")
        return path
    found = _checkpoints(output_dir)
    return found[-1] if found else None


def save_checkpoint(accelerator: Accelerator, args: argparse.Namespace, step: int) -> None:
    """`OUTPUT_DIR/checkpoint-<step>` (accelerate's state: weights, optimiser, scheduler, EMA, RNG), the oldest
    removed beyond `--checkpoints_total_limit`.

    Not accelerate's `ProjectConfiguration(automatic_checkpoint_naming=True, total_limit=N)`: that saves to
    `OUTPUT_DIR/checkpoints/checkpoint_<number of saves>`, not to the `checkpoint-<step>` folders the resume step, the
    tests and the docs read (and `--resume_from_checkpoint PATH` names)."""
    output_dir = Path(args.output_dir)
    if accelerator.is_main_process and args.checkpoints_total_limit is not None:
        found = _checkpoints(output_dir)
        for old in found[: max(0, len(found) - args.checkpoints_total_limit + 1)]:
            shutil.rmtree(old)
    accelerator.wait_for_everyone()
    accelerator.save_state(str(output_dir / f"checkpoint-{step}"))


def resume_training(accelerator: Accelerator, args: argparse.Namespace) -> int:
    """Load the state of `--resume_from_checkpoint` (a folder, or 'latest') if any; `OUTPUT_DIR/train_log.jsonl` is
    cut to the steps before it (emptied for a new run). Returns the step to continue from (0: a new run)."""
    output_dir = Path(args.output_dir)
    global_step = 0
    if args.resume_from_checkpoint:
        checkpoint = find_checkpoint(output_dir, args.resume_from_checkpoint)
        if checkpoint is None:
            accelerator.print("no checkpoint found: starting a new run")
        else:
            accelerator.load_state(str(checkpoint))
            global_step = int(checkpoint.name.split("-")[1])
            accelerator.print(f"resumed from {checkpoint} at step {global_step}")
    log_path = output_dir / LOG_NAME
    if accelerator.is_main_process:
        output_dir.mkdir(parents=True, exist_ok=True)
        kept = (
            [line for line in log_path.read_text().splitlines() if json.loads(line)["step"] <= global_step]
            if log_path.is_file() and global_step
            else []
        )
        log_path.write_text("".join(line + "\n" for line in kept))
    return global_step


# ----------------------------------------------------------------------------------------------------------------------
# The loop
# ----------------------------------------------------------------------------------------------------------------------


def train_loop(
    accelerator: Accelerator,
    args: argparse.Namespace,
    model: torch.nn.Module,
    optimizer,
    dataloader,
    lr_scheduler,
    sampler,
    *,
    project_name: str,
    compute_loss: Callable[[Any, int], torch.Tensor],
    metrics: Callable[[int], dict],
    after_step: Callable[[], None] | None = None,
    on_step: Callable[[], None] | None = None,
    validate: Callable[[int], None] | None = None,
) -> int:
    """Resume (`resume_training`), then train the prepared `model` to `--max_train_steps`; returns the last step.

    Per micro-batch, in `accelerator.accumulate(model)`: `compute_loss(batch, epoch)`, backward, gradient clipping
    (`--max_grad_norm`), the optimiser and scheduler steps, then `after_step()` (e.g. a discriminator's update). Per
    optimisation step: `on_step()` (e.g. an EMA update), one line `{"step": step, **metrics(epoch)}` of
    `OUTPUT_DIR/train_log.jsonl` and the tracker (its numbers), a checkpoint every `--checkpointing_steps` and at the
    end, and `validate(step)` on the main process every `--validation_steps`. `sampler.epoch` is set before each
    epoch; batches resume mid-epoch where the checkpoint stopped, so a resumed run continues bit for bit.
    """
    steps_per_epoch = math.ceil(len(dataloader) / args.gradient_accumulation_steps)
    if accelerator.is_main_process:
        tracked = {k: v for k, v in vars(args).items() if isinstance(v, int | float | str | bool)}
        accelerator.init_trackers(project_name, config=tracked)
    global_step = resume_training(accelerator, args)
    log_path = Path(args.output_dir) / LOG_NAME

    first_epoch = global_step // steps_per_epoch
    skip_batches = (global_step % steps_per_epoch) * args.gradient_accumulation_steps
    bar = tqdm(
        total=args.max_train_steps, initial=global_step, desc="steps", disable=not accelerator.is_local_main_process
    )
    epoch = first_epoch
    while global_step < args.max_train_steps:
        sampler.epoch = epoch
        batches = accelerator.skip_first_batches(dataloader, skip_batches) if skip_batches else dataloader
        skip_batches = 0
        for batch in batches:
            with accelerator.accumulate(model):
                loss = compute_loss(batch, epoch)
                accelerator.backward(loss)
                if accelerator.sync_gradients and args.max_grad_norm > 0:
                    accelerator.clip_grad_norm_(model.parameters(), args.max_grad_norm)
                optimizer.step()
                lr_scheduler.step()
                optimizer.zero_grad()
                if after_step is not None:
                    after_step()
            if not accelerator.sync_gradients:
                continue
            global_step += 1
            bar.update()
            if on_step is not None:
                on_step()
            record = {"step": global_step, **metrics(epoch)}
            accelerator.log({k: v for k, v in record.items() if not isinstance(v, str)}, step=global_step)
            bar.set_postfix(loss=f"{record['loss']:.4f}")
            if accelerator.is_main_process:
                with log_path.open("a") as log:
                    log.write(json.dumps(record) + "\n")
            if global_step % args.checkpointing_steps == 0 or global_step == args.max_train_steps:
                save_checkpoint(accelerator, args, global_step)
            if validate is not None and args.validation_steps and global_step % args.validation_steps == 0:
                if accelerator.is_main_process:
                    validate(global_step)
            if global_step >= args.max_train_steps:
                break
        epoch += 1
    bar.close()
    return global_step


class TaskLosses:
    """`compute_loss` of a `CineDubTrainingObjective` for `train_loop`: it keeps each used row's loss by task (and,
    for rows with a `source` among `sources`, by source) until `record()` averages them over the step's micro-batches
    and processes."""

    def __init__(self, objective: torch.nn.Module, accelerator: Accelerator, sources: Sequence[str] = ()):
        self.objective, self.accelerator, self.sources = objective, accelerator, tuple(sources)
        self.labels = [*TASKS, *self.sources]
        self.sums = torch.zeros(2, len(self.labels), device=accelerator.device)  # loss sums and row counts
        self.alignment = torch.zeros(2, device=accelerator.device)  # --alignment_loss_weight: sum and count

    def __call__(self, rows: list[dict], epoch: int) -> torch.Tensor:
        loss, row_losses, tasks = self.objective(rows, epoch)
        aligned = getattr(self.accelerator.unwrap_model(self.objective), "last_alignment_loss", None)
        if aligned is not None:
            self.alignment += torch.tensor([aligned, 1.0], device=self.alignment.device)
        for value, task in zip(row_losses, tasks):
            self.sums[0, TASKS.index(task)] += value
            self.sums[1, TASKS.index(task)] += 1
        if self.sources:  # every row is used: the scripts keep only rows with a task of the stage
            for value, row in zip(row_losses, rows, strict=True):
                if row.get("source") in self.sources:
                    self.sums[0, self.labels.index(row["source"])] += value
                    self.sums[1, self.labels.index(row["source"])] += 1
        return loss

    def record(self) -> dict[str, float]:
        """`{"loss": mean over the tasks' rows, "loss_<task or source>": its mean, ...}`; the sums start again."""
        totals = self.accelerator.reduce(self.sums, reduction="sum").cpu()
        self.sums.zero_()
        n = len(TASKS)
        record = {"loss": float(totals[0, :n].sum() / totals[1, :n].sum().clamp_min(1))}
        record.update(
            {f"loss_{t}": float(totals[0, i] / totals[1, i]) for i, t in enumerate(self.labels) if totals[1, i]}
        )
        alignment = self.accelerator.reduce(self.alignment, reduction="sum").cpu()
        self.alignment.zero_()
        if alignment[1]:
            record["loss_alignment"] = float(alignment[0] / alignment[1])
        return record


def train_features(
    accelerator: Accelerator,
    args: argparse.Namespace,
    objective: torch.nn.Module,
    optimizer,
    dataloader,
    lr_scheduler,
    sampler,
    *,
    project_name: str,
    sources: Sequence[str] = (),
    on_step: Callable[[], None] | None = None,
    validate: Callable[[int], None] | None = None,
) -> int:
    """`train_loop` of a prepared `CineDubTrainingObjective` on feature rows; a log line holds the mean loss, the loss
    per task (and per row source of `sources`), the learning rate, `--stage` and the epoch."""
    losses = TaskLosses(objective, accelerator, sources)

    def metrics(epoch: int) -> dict:
        return {**losses.record(), "lr": lr_scheduler.get_last_lr()[0], "stage": args.stage, "epoch": epoch}

    return train_loop(
        accelerator,
        args,
        objective,
        optimizer,
        dataloader,
        lr_scheduler,
        sampler,
        project_name=project_name,
        compute_loss=losses,
        metrics=metrics,
        on_step=on_step,
        validate=validate,
    )


# ----------------------------------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------------------------------


def place_into_pipeline(model_dir: Path, pipeline: Path, component: str, entries: dict[str, list[str]]) -> None:
    """Copy a trained model folder (its `config.json` and weights) into `pipeline/component`, staged (a failure
    leaves the old one), and name `entries` (component -> [module, class]) in the pipeline's `model_index.json`: the
    pipeline loads each component by the class named there."""
    with staged_folder(pipeline / component) as tmp:
        for name in ("config.json", "diffusion_pytorch_model.safetensors"):
            shutil.copy2(model_dir / name, tmp / name)
    index_file = pipeline / "model_index.json"
    index = json.loads(index_file.read_text())
    if any(index.get(name) != entry for name, entry in entries.items()):
        index.update(entries)
        write_atomic(index_file, lambda tmp: tmp.write_text(json.dumps(index, indent=2, sort_keys=True) + "\n"))


def validation_wavs(
    args: argparse.Namespace,
    accelerator: Accelerator,
    transformer,
    vae,
    scheduler,
    rows: list[dict],
    step: int,
    vocoder=None,
) -> None:
    """Dub `rows` from their features (`dub_feature_row`); wavs go to
    `OUTPUT_DIR/validation/step-<step>_<id>_<task>.wav` and to the tensorboard / wandb tracker. `vocoder`: the base
    pipeline's, which a `CineDubMelAutoencoder` VAE needs."""
    pipe = CineDubPipeline(vae=vae, transformer=transformer, scheduler=scheduler, vocoder=vocoder)
    pipe.set_progress_bar_config(disable=True)
    folder = Path(args.output_dir) / "validation"
    folder.mkdir(parents=True, exist_ok=True)
    transformer.eval()
    for row in rows:
        meta = row["meta"]
        task, audio = dub_feature_row(
            pipe,
            row,
            stage=args.stage,
            task_probs=args.task_probs_dict,
            snr_range=args.snr_range,
            num_inference_steps=args.validation_inference_steps,
            seed=args.seed,
        )
        write_wav(folder / f"step-{step:06d}_{meta['id']}_{task}.wav", audio, pipe.sample_rate)
        for tracker in accelerator.trackers:
            if tracker.name == "tensorboard":
                tracker.writer.add_audio(f"validation/{meta['id']}", audio, step, sample_rate=pipe.sample_rate)
            elif tracker.name == "wandb":
                wandb = import_optional("wandb", why="--report_to wandb")

                tracker.log({f"validation/{meta['id']}": wandb.Audio(audio, sample_rate=pipe.sample_rate)}, step=step)
    transformer.train()
