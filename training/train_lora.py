# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""Train a LoRA speaker (or style) adapter of the CineDub transformer on precomputed features, with accelerate.

A peft LoRA on the transformer's attention projections (`--target_modules`, default `to_q,to_k,to_v,to_out.0` of
every self- and cross-attention), the base weights frozen; optionally the condition embedder's meta tokens too
(`--train_meta_tokens`). The data, objective and loop are `train_cinedub.py`'s (`cinedub_diffusers.training_utils` and
`harness.py`); a speaker's clips may be audio-only (a manifest row with `dur` and no `video_path`: the visual condition
is masked).
`--prior_data_dir` mixes generic rows into every micro-batch against forgetting (DreamBooth's prior preservation).

    python training/precompute_features.py --manifest alice.jsonl --pretrained_model_name_or_path PIPE \\
        --output_dir alice_feats
    accelerate launch training/train_lora.py --pretrained_model_name_or_path PIPE --train_data_dir alice_feats \\
        --output_dir lora-alice --rank 16 --max_train_steps 2000 [--prior_data_dir generic_feats]

`OUTPUT_DIR` ends as a LoRA folder (`pipe.load_lora_weights(OUTPUT_DIR)`): `pytorch_lora_weights.safetensors` with
the peft config in its header, `cinedub_meta_tokens.safetensors` with `--train_meta_tokens`, and `README.md` (the
model card), beside `checkpoint-<step>/` folders (the adapter and the optimiser state only), `train_log.jsonl` and
`validation/` wavs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import safetensors.torch
import torch
from accelerate.logging import get_logger
from accelerate.utils import set_seed
from diffusers.training_utils import cast_training_params
from peft import LoraConfig, set_peft_model_state_dict
from peft.utils import get_peft_model_state_dict

from cinedub_diffusers import CineDubPipeline, CineDubTransformer1DModel
from cinedub_diffusers.loaders import META_TOKEN_KEYS, META_TOKENS_WEIGHT_NAME, check_target_modules
from cinedub_diffusers.model_card import lora_model_card
from cinedub_diffusers.pipelines.loading import load_pipeline
from cinedub_diffusers.training_utils import (
    EpochSampler,
    FeatureDataset,
    PriorPreservationDataset,
    PriorPreservationSampler,
    feature_loader,
)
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

logger = get_logger(__name__)
ADAPTER = "default"
DEFAULT_TARGETS = "to_q,to_k,to_v,to_out.0"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    groups = add_training_arguments(parser, learning_rate=1e-4)
    data = groups["data"]
    data.add_argument(
        "--stage",
        choices=("ambient", "linguistic"),
        default="linguistic",
        help="linguistic (default): v2a, v2s and v2sa by --task_probs, over the tasks each row supports; ambient: v2a",
    )
    data.add_argument("--prior_data_dir", default=None, help="generic rows (a precompute folder) against forgetting")
    data.add_argument(
        "--prior_loss_weight",
        type=float,
        default=1.0,
        help="weight of the prior rows' loss (each micro-batch: --train_batch_size rows of each folder)",
    )
    lora = parser.add_argument_group("LoRA")
    lora.add_argument("--rank", type=int, default=16, help="LoRA rank r")
    lora.add_argument("--lora_alpha", type=float, default=None, help="LoRA alpha (default: the rank; scale alpha / r)")
    lora.add_argument(
        "--target_modules",
        default=DEFAULT_TARGETS,
        help="comma-separated linear layers (peft suffix match), default the attention projections",
    )
    lora.add_argument("--lora_dropout", type=float, default=0.0)
    lora.add_argument("--use_dora", action="store_true", help="weight-decomposed LoRA (DoRA)")
    lora.add_argument(
        "--train_meta_tokens",
        action="store_true",
        help="also train condition_embedder.audio_meta_token / transcript_meta_token (saved beside the adapter)",
    )
    args = parser.parse_args(argv)
    if args.rank < 1:
        parser.error("--rank must be at least 1")
    if not 0 <= args.lora_dropout < 1:
        parser.error("--lora_dropout must lie in [0, 1)")
    if args.prior_loss_weight < 0:
        parser.error("--prior_loss_weight must be at least 0")
    args.lora_alpha = float(args.rank if args.lora_alpha is None else args.lora_alpha)
    args.target_modules = [name.strip() for name in args.target_modules.split(",") if name.strip()]
    if not args.target_modules:
        parser.error("--target_modules: give at least one module name")
    return check_training_arguments(parser, args)


def add_lora(transformer: CineDubTransformer1DModel, args: argparse.Namespace, weight_dtype: torch.dtype) -> None:
    """Freeze `transformer` (cast to `weight_dtype`), add the peft LoRA of `args` and, with `--train_meta_tokens`,
    unfreeze the meta tokens; the trainable parameters stay float32."""
    transformer.requires_grad_(False)
    if weight_dtype != transformer.dtype:
        transformer.to(dtype=weight_dtype)
    check_target_modules(transformer, args.target_modules)
    set_seed(args.seed)  # the LoRA's initial A matrices
    transformer.add_adapter(
        LoraConfig(
            r=args.rank,
            lora_alpha=args.lora_alpha,
            lora_dropout=args.lora_dropout,
            init_lora_weights="gaussian",
            target_modules=args.target_modules,
            use_dora=args.use_dora,
        ),
        adapter_name=ADAPTER,
    )
    if args.train_meta_tokens:
        for parameter in meta_tokens(transformer).values():
            parameter.requires_grad_(True)
    cast_training_params(transformer, dtype=torch.float32)


def meta_tokens(transformer: CineDubTransformer1DModel) -> dict[str, torch.nn.Parameter]:
    parameters = dict(transformer.named_parameters())
    return {key: parameters[key] for key in META_TOKEN_KEYS}


def save_adapter(transformer: CineDubTransformer1DModel, folder: str | Path, with_meta_tokens: bool) -> None:
    """`CineDubPipeline.save_lora_weights` of the adapter with its peft config (and the meta tokens)."""
    CineDubPipeline.save_lora_weights(
        folder,
        transformer_lora_layers=get_peft_model_state_dict(transformer, adapter_name=ADAPTER),
        transformer_lora_adapter_metadata=transformer.peft_config[ADAPTER].to_dict(),
        meta_tokens={k: v.float() for k, v in meta_tokens(transformer).items()} if with_meta_tokens else None,
    )


def load_adapter(transformer: CineDubTransformer1DModel, folder: str | Path) -> None:
    """Put the adapter (and meta tokens) `save_adapter` wrote back into `transformer`'s trainable parameters."""
    state = CineDubPipeline.lora_state_dict(str(folder))
    state = {key.removeprefix("transformer."): value for key, value in state.items()}
    result = set_peft_model_state_dict(transformer, state, adapter_name=ADAPTER)
    if getattr(result, "unexpected_keys", None):
        raise ValueError(f"checkpoint {folder}: unexpected LoRA keys {result.unexpected_keys[:4]}")
    path = Path(folder) / META_TOKENS_WEIGHT_NAME
    if path.is_file():
        with torch.no_grad():
            for key, value in safetensors.torch.load_file(str(path)).items():
                meta_tokens(transformer)[key].copy_(value)


def train(args: argparse.Namespace) -> CineDubTransformer1DModel:
    """Train the adapter and write the LoRA folder; returns the trained transformer (with its adapter attached)."""
    output_dir = Path(args.output_dir)
    accelerator = make_accelerator(args, find_unused_parameters=True)  # v2a rows skip the transcript
    weight_dtype = {"fp16": torch.float16, "bf16": torch.bfloat16}.get(accelerator.mixed_precision, torch.float32)

    # 1. The frozen base with its adapter, the data, the optimiser
    base = load_pipeline(args.pretrained_model_name_or_path)
    transformer, vae, scheduler, vocoder = base.transformer, base.vae.eval(), base.scheduler, base.vocoder
    vae.requires_grad_(False)
    add_lora(transformer, args, weight_dtype)
    transformer.train()
    if args.gradient_checkpointing:
        transformer.enable_gradient_checkpointing()
    window_seconds = transformer.config.sample_frames / transformer.config.latent_frame_rate
    del base

    instance = FeatureDataset(
        args.train_data_dir, rows=usable_rows(args.train_data_dir, args, limit=args.max_train_samples)
    )
    if args.prior_data_dir:
        prior = FeatureDataset(args.prior_data_dir, rows=usable_rows(args.prior_data_dir, args, "--prior_data_dir"))
        dataset = PriorPreservationDataset(instance, prior, args.prior_loss_weight)
        sampler = PriorPreservationSampler(len(instance), len(prior), args.seed)
        batch_size, sources = 2 * args.train_batch_size, ("instance", "prior")
    else:
        global_batch_size = args.train_batch_size * accelerator.num_processes
        dataset, sampler = instance, EpochSampler(len(instance), args.seed, global_batch_size=global_batch_size)
        batch_size, sources = args.train_batch_size, ()
    dataloader = feature_loader(dataset, sampler, batch_size, args.num_workers)
    objective = training_objective(transformer, args, window_seconds)
    optimizer, lr_scheduler = make_optimizer(args, transformer, accelerator.num_processes)

    # checkpoints hold the adapter (and meta tokens), not the frozen base
    def save_model_hook(models, weights, folder) -> None:
        if accelerator.is_main_process:
            for model in models:
                save_adapter(accelerator.unwrap_model(model).transformer, folder, args.train_meta_tokens)
                weights.pop()

    def load_model_hook(models, folder) -> None:
        while models:
            load_adapter(accelerator.unwrap_model(models.pop()).transformer, folder)

    accelerator.register_save_state_pre_hook(save_model_hook)
    accelerator.register_load_state_pre_hook(load_model_hook)
    objective, optimizer, dataloader, lr_scheduler = accelerator.prepare(objective, optimizer, dataloader, lr_scheduler)
    vae.to(accelerator.device)
    validation_rows = [instance[i] for i in range(min(args.num_validation_rows, len(instance)))]

    # 2. Resume and train
    def validate(step: int) -> None:
        with accelerator.autocast():  # float32 LoRA layers on a half-precision base
            transformer = accelerator.unwrap_model(objective).transformer
            validation_wavs(args, accelerator, transformer, vae, scheduler, validation_rows, step, vocoder)

    global_step = train_features(
        accelerator,
        args,
        objective,
        optimizer,
        dataloader,
        lr_scheduler,
        sampler,
        project_name="cinedub-lora",
        sources=sources,
        validate=validate,
    )

    # 3. The LoRA folder: adapter, meta tokens, model card
    accelerator.wait_for_everyone()
    transformer = accelerator.unwrap_model(objective).transformer
    if accelerator.is_main_process:
        if validation_rows and not (args.validation_steps and global_step % args.validation_steps == 0):
            validate(global_step)
        save_adapter(transformer, output_dir, args.train_meta_tokens)
        hyperparameters = {k: v for k, v in vars(args).items() if isinstance(v, int | float | str | bool | type(None))}
        card = lora_model_card(
            base_model=args.pretrained_model_name_or_path,
            hyperparameters=hyperparameters,
            num_train_rows=len(instance),
            num_steps=global_step,
            rank=args.rank,
            lora_alpha=args.lora_alpha,
            target_modules=args.target_modules,
        )
        (output_dir / "README.md").write_text(card)
        size = sum(p.stat().st_size for p in output_dir.glob("*.safetensors"))
        trainable = sum(p.numel() for p in transformer.parameters() if p.requires_grad)
        accelerator.print(f"saved the adapter to {output_dir}: {trainable:,} parameters, {size / 2**20:.2f} MiB")
    accelerator.end_training()
    return transformer


def main(argv: list[str] | None = None) -> int:
    train(parse_args(argv))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_script(main))
