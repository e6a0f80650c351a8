# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""What the training scripts share: the v-objective, task routing, condition dropout, mixing, and the feature shards.

The objective is the released model's (stable-audio-tools' `DiffusionCondTrainingWrapper` with `diffusion_objective
="v"`): for t in [0, 1], alpha = cos(t pi / 2), sigma = sin(t pi / 2), the model sees `alpha x + sigma noise` at time
t and predicts `v = alpha noise - sigma x`. In the sampler's terms (k-diffusion's VE sigma s = tan(t pi / 2), input
scaled by c_in = 1 / sqrt(1 + s^2)) that is exactly the pipeline's `model_time(s)` and `scheduler.scale_model_input`,
so a transformer trained here samples with the pipeline's scheduler unchanged.

Randomness is drawn per row from a generator keyed by (seed, epoch, row index), never from the global RNG: a run gives
the same weights however its batches are split across processes, and a resumed run continues bit for bit.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open

from .models.transformer_cinedub import CineDubConditions, CineDubTransformer1DModel

TASKS = ("v2a", "v2s", "v2sa")
CONDITION_GROUPS = ("audio", "transcript", "sync", "reference")  # what `--condition_dropout_prob` drops, per row
SILENCE_PEAK = 1e-4  # a stem whose peak is below this is treated as absent
INDEX_NAME = "index.jsonl"


# ----------------------------------------------------------------------------------------------------------------------
# The objective (pure functions)
# ----------------------------------------------------------------------------------------------------------------------


def alphas_sigmas(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The continuous cosine schedule: `alpha = cos(t pi / 2)`, `sigma = sin(t pi / 2)`."""
    return torch.cos(t * math.pi / 2), torch.sin(t * math.pi / 2)


def v_objective(x: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`(noised, v_target)` for clean latents `x` `[B, C, T]`, unit noise and times `t` `[B]`."""
    alpha, sigma = (a[:, None, None] for a in alphas_sigmas(t))
    return alpha * x + sigma * noise, alpha * noise - sigma * x


def sample_times(generator: torch.Generator, mode: str = "uniform") -> float:
    """One training time in [0, 1): uniform (stable-audio-tools' default) or logit-normal."""
    if mode == "uniform":
        return float(torch.rand((), generator=generator))
    if mode == "logit_normal":
        return float(torch.sigmoid(torch.randn((), generator=generator)))
    raise ValueError(f"timestep sampling must be 'uniform' or 'logit_normal', got {mode!r}")


def masked_mse(prediction: torch.Tensor, target: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Per-row MSE `[B]` over each row's first `lengths[i]` latent frames (all channels); padding does not count.

    Each row is averaged over its own frames, so the batch mean is the same however rows are split over processes.
    """
    frames = torch.arange(prediction.shape[-1], device=prediction.device)
    mask = (frames[None, :] < lengths.to(prediction.device)[:, None]).to(prediction.dtype)[:, None]  # [B, 1, T]
    squared = (prediction.float() - target.float()) ** 2 * mask
    return squared.sum(dim=(1, 2)) / (mask.sum(dim=(1, 2)) * prediction.shape[1]).clamp_min(1)


def row_generator(seed: int, epoch: int, index: int) -> torch.Generator:
    """A CPU generator for one row of one epoch (keyed by value, independent of batching and process count)."""
    digest = hashlib.sha256(f"{seed}/{epoch}/{index}".encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") & (2**63 - 1))


def parse_probs(text: str | dict | float | None, keys: Sequence[str], name: str, default: float = 0.0) -> dict:
    """`"v2a=0.3,v2s=0.4"` (or a dict, or one number for every key) -> `{key: probability}` for `keys`."""
    if text is None or text == "":
        return dict.fromkeys(keys, default)
    if isinstance(text, int | float):
        values = dict.fromkeys(keys, float(text))
    elif isinstance(text, dict):
        values = {k: float(v) for k, v in text.items()}
    else:
        try:
            values = dict.fromkeys(keys, float(text))
        except ValueError:
            values = {}
            for part in text.split(","):
                key, sep, value = part.partition("=")
                if not sep:
                    raise ValueError(f"{name}: expected key=value pairs like {keys[0]}=0.5, got {part!r}") from None
                values[key.strip()] = float(value)
    unknown = sorted(set(values) - set(keys))
    if unknown:
        raise ValueError(f"{name}: unknown keys {unknown}; use {', '.join(keys)}")
    if any(not 0 <= v <= 1 for v in values.values()):
        raise ValueError(f"{name}: probabilities must lie in [0, 1], got {values}")
    return {k: values.get(k, default) for k in keys}


def parse_range(text: str, name: str) -> tuple[float, float]:
    """`"-5,10"` -> (-5.0, 10.0); one number is a range of one value."""
    try:
        values = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise ValueError(f"{name}: expected LOW,HIGH (numbers), got {text!r}") from None
    if len(values) == 1:
        values *= 2
    if len(values) != 2 or values[0] > values[1]:
        raise ValueError(f"{name}: expected LOW,HIGH with LOW <= HIGH, got {text!r}")
    return values[0], values[1]


def mix_at_snr(speech: np.ndarray, effects: np.ndarray, snr_db: float) -> np.ndarray:
    """`speech + g * effects` with g such that speech-to-effects power is `snr_db`; scaled down only if it clips."""
    length = max(len(speech), len(effects))
    speech, effects = np.pad(speech, (0, length - len(speech))), np.pad(effects, (0, length - len(effects)))
    power_speech, power_effects = float(np.mean(speech**2)), float(np.mean(effects**2))
    gain = math.sqrt(power_speech / (power_effects * 10 ** (snr_db / 10))) if power_effects > 0 else 0.0
    mix = speech + gain * effects
    peak = float(np.abs(mix).max(initial=0.0))
    return (mix / peak * 0.99 if peak > 0.99 else mix).astype(np.float32)


# ----------------------------------------------------------------------------------------------------------------------
# Tasks: what a row supports and which target each task trains on
# ----------------------------------------------------------------------------------------------------------------------


def supported_tasks(meta: dict) -> dict[str, list[str]]:
    """`{task: [latent names the task may take as its target]}` for one shard row's metadata.

    v2a: the effects stem, else the wav of a row without a transcript. v2s: the speech stem, else the wav of a row
    without a sound caption. v2sa: the natural mixture (the wav of a row with both) and the synthetic mixtures.
    """
    latents = set(meta["latents"])
    has_transcript, has_prompt = meta["has_transcript"], meta["has_prompt"]
    tasks: dict[str, list[str]] = {}
    if "sfx" in latents:
        tasks["v2a"] = ["sfx"]
    elif "wav" in latents and not has_transcript:
        tasks["v2a"] = ["wav"]
    if has_transcript:
        if "speech" in latents:
            tasks["v2s"] = ["speech"]
        elif "wav" in latents and not has_prompt:
            tasks["v2s"] = ["wav"]
    if has_transcript and has_prompt:
        mixtures = [name for name in sorted(latents) if name.startswith("mix_snr")]
        if "wav" in latents and ("sfx" in latents or "speech" not in latents):
            mixtures.insert(0, "wav")
        if mixtures:
            tasks["v2sa"] = mixtures
    return tasks


def snr_of(name: str) -> float:
    """The speech-to-effects ratio of a synthetic mixture's latent name (`mix_snr-5`, `mix_snr10`)."""
    return float(name.removeprefix("mix_snr"))


def stage_tasks(
    meta: dict, stage: str, task_probs: dict[str, float], snr_range: tuple[float, float]
) -> dict[str, tuple[float, list[str]]]:
    """`{task: (weight, targets)}` a row can train in `stage`: "ambient" is v2a only; "linguistic" the supported
    tasks with a positive `task_probs`. v2sa targets are the natural mixture and the synthetic ones inside
    `snr_range` (dB)."""
    if stage not in ("ambient", "linguistic"):
        raise ValueError(f"stage must be 'ambient' or 'linguistic', got {stage!r}")
    weights = {"v2a": 1.0} if stage == "ambient" else task_probs
    out = {}
    for task, targets in supported_tasks(meta).items():
        if task == "v2sa":
            low, high = snr_range
            targets = [n for n in targets if n == "wav" or low <= snr_of(n) <= high]
        if targets and weights.get(task, 0.0) > 0:
            out[task] = (weights[task], targets)
    return out


def choose_task(
    meta: dict, stage: str, task_probs: dict[str, float], snr_range: tuple[float, float], generator: torch.Generator
) -> tuple[str, str] | None:
    """`(task, target latent name)` for one row by `stage_tasks` (weights renormalised, targets uniform), or None."""
    options = stage_tasks(meta, stage, task_probs, snr_range)
    if not options:
        return None
    tasks = sorted(options)
    probs = torch.tensor([options[t][0] for t in tasks], dtype=torch.float64)
    task = tasks[int(torch.multinomial(probs, 1, generator=generator))]
    targets = options[task][1]
    return task, targets[int(torch.randint(len(targets), (), generator=generator))]


def drop_conditions(conditions: CineDubConditions, dropped: dict[str, torch.Tensor]) -> CineDubConditions:
    """Replace each row's dropped condition groups by the released CFG null (zeros; the global token is kept).

    `dropped` maps a group of `CONDITION_GROUPS` to a bool `[B]`; "audio" is the whole audio cross-attention context
    (CLIP frames, sound prompt, seconds tokens), as in `CineDubConditions.null()`.
    """
    null = conditions.null()

    def pick(name: str, group: str):
        value = getattr(conditions, name)
        if value is None or group not in dropped:
            return value
        keep = ~dropped[group].to(value.device).view(-1, *([1] * (value.ndim - 1)))
        return torch.where(keep, value, getattr(null, name))

    return CineDubConditions(
        audio_context=pick("audio_context", "audio"),
        transcript_context=pick("transcript_context", "transcript"),
        global_embeds=conditions.global_embeds,
        sync_embeds=pick("sync_embeds", "sync"),
        reference_latents=pick("reference_latents", "reference"),
    )


# ----------------------------------------------------------------------------------------------------------------------
# Feature shards
# ----------------------------------------------------------------------------------------------------------------------


def read_index(feature_dir: str | Path) -> list[dict]:
    """The rows of a precomputed feature folder's `index.jsonl` (failed rows included, with their reason)."""
    path = Path(feature_dir) / INDEX_NAME
    if not path.is_file():
        raise FileNotFoundError(
            f"--train_data_dir: {path} not found; make it with `python training/precompute_features.py`"
        )
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class FeatureDataset(torch.utils.data.Dataset):
    """The rows of a feature folder written by `training/precompute_features.py`, one dict of tensors each.

    A row holds `clip_embeds` `[Tc, Dc]`, `sync_embeds` `[Ts, Ds]`, optional `transcript_embeds` `[Lt, Dt]` /
    `audio_prompt_embeds` `[La, Da]` (real tokens only), latents `<name>_mean` / `<name>_std` `[C, T]` for the wav,
    each stem and each synthetic mixture, optional `reference_mean` / `reference_std` `[C, 75]` and its packed
    `reference_wave`, and `meta` (the index row).
    """

    def __init__(self, feature_dir: str | Path, rows: Iterable[str] | None = None):
        self.feature_dir = Path(feature_dir)
        index = [row for row in read_index(self.feature_dir) if row.get("status") == "ok"]
        if rows is not None:
            wanted = set(rows)
            index = [row for row in index if row["id"] in wanted]
        if not index:
            raise ValueError(f"--train_data_dir: {self.feature_dir} has no usable rows (see its {INDEX_NAME})")
        self.index = index
        self._handles: dict[str, object] = {}

    def __len__(self) -> int:
        return len(self.index)

    def _shard(self, name: str):
        if name not in self._handles:  # opened lazily, once per worker process
            self._handles[name] = safe_open(str(self.feature_dir / name), framework="pt")
        return self._handles[name]

    def __getitem__(self, i: int) -> dict:
        meta = self.index[i]
        shard = self._shard(meta["shard"])
        prefix = meta["id"] + "/"
        item = {key[len(prefix) :]: shard.get_tensor(key) for key in meta["keys"]}
        item["meta"], item["index"] = meta, i
        return item

    def __getstate__(self):  # handles are not picklable (DataLoader workers)
        return {**self.__dict__, "_handles": {}}


class EpochSampler(torch.utils.data.Sampler):
    """A shuffled order of the rows per epoch, a function of (seed, epoch) alone: set `.epoch` before iterating.

    It has no `set_epoch`, so accelerate's loaders (which call that with their own iteration count) leave it alone.
    """

    def __init__(self, num_rows: int, seed: int, shuffle: bool = True):
        self.num_rows, self.seed, self.shuffle, self.epoch = num_rows, seed, shuffle, 0

    def __len__(self) -> int:
        return self.num_rows

    def __iter__(self):
        if not self.shuffle:
            return iter(range(self.num_rows))
        generator = row_generator(self.seed, self.epoch, -1)
        return iter(torch.randperm(self.num_rows, generator=generator).tolist())


def collate_rows(rows: list[dict]) -> list[dict]:
    """Rows stay a list: they differ in length and in what they hold; `training_loss` batches them."""
    return rows


# ----------------------------------------------------------------------------------------------------------------------
# One training loss
# ----------------------------------------------------------------------------------------------------------------------


@dataclass
class ObjectiveConfig:
    """Settings of `training_loss` (the script's flags)."""

    stage: str = "linguistic"
    task_probs: dict[str, float] = field(default_factory=lambda: {"v2a": 0.3, "v2s": 0.4, "v2sa": 0.3})
    dropout_probs: dict[str, float] = field(default_factory=lambda: dict.fromkeys(CONDITION_GROUPS, 0.1))
    snr_range: tuple[float, float] = (-5.0, 10.0)
    timestep_sampling: str = "uniform"
    seed: int = 0


def _pad_tokens(rows: list[torch.Tensor | None], max_length: int) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """`[L_i, D]` token states (None for rows without) -> padded `[B, L, D]` and mask, or (None, None) if none."""
    present = [r for r in rows if r is not None]
    if not present:
        return None, None
    length = min(max(r.shape[0] for r in present), max_length)
    embeds = torch.zeros(len(rows), length, present[0].shape[-1])
    mask = torch.zeros(len(rows), length, dtype=torch.long)
    for i, r in enumerate(rows):
        if r is not None:
            n = min(r.shape[0], length)
            embeds[i, :n], mask[i, :n] = r[:n], 1
    return embeds, mask


def _fit(latent: torch.Tensor, frames: int) -> torch.Tensor:
    """Cut or zero-pad `[C, T]` latents to the model's window."""
    return F.pad(latent[:, :frames], (0, max(0, frames - latent.shape[-1])))


def sample_latent(row: dict, name: str, generator: torch.Generator) -> torch.Tensor:
    """A draw `mean + std * noise` of one stored VAE posterior `[C, T]` (the VAE's own sampling)."""
    mean, std = row[f"{name}_mean"], row[f"{name}_std"]
    return mean + std * torch.randn(mean.shape, generator=generator)


class CineDubTrainingObjective(torch.nn.Module):
    """The v-objective loss of a batch of shard rows as one module, so accelerate (DDP, FSDP, DeepSpeed) wraps one
    forward per micro-batch: it embeds the conditions (the meta tokens learn through it) and runs the transformer.

    `forward(rows, epoch)` returns the mean loss over the rows the stage can use and, detached, each used row's loss
    and task. Every row draws its task, target, time, noise and condition dropout from `row_generator(seed, epoch,
    row)`. Rows are routed as inference routes their task (v2a: transcript meta token, no reference; v2s: sound-prompt
    meta token; v2s/v2sa: the reference voice prepended), embedded together, then run in at most two transformer
    passes (with and without prepended reference tokens).
    """

    def __init__(self, transformer: CineDubTransformer1DModel, config: ObjectiveConfig, window_seconds: float):
        super().__init__()
        self.transformer = transformer
        self.config = config
        self.window_seconds = window_seconds

    def draw(self, row: dict, epoch: int) -> dict | None:
        """One row's random choices (task, target latents, time, noise, dropped groups, reference), or None."""
        cfg, config = self.transformer.config, self.config
        generator = row_generator(config.seed, epoch, int(row["meta"]["row"]))
        pick = choose_task(row["meta"], config.stage, config.task_probs, config.snr_range, generator)
        if pick is None:
            return None
        task, target = pick
        draw = {
            "task": task,
            "x": _fit(sample_latent(row, target, generator), cfg.sample_frames),
            "length": min(row[f"{target}_mean"].shape[-1], cfg.sample_frames),
            "t": sample_times(generator, config.timestep_sampling),
            "noise": torch.randn(cfg.in_channels, cfg.sample_frames, generator=generator),
            "dropped": {
                g: bool(torch.rand((), generator=generator) < config.dropout_probs[g]) for g in CONDITION_GROUPS
            },
        }
        if task != "v2a" and "reference_mean" in row:
            draw["reference"] = sample_latent(row, "reference", generator)
        return draw

    def forward(self, rows: list[dict], epoch: int) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
        cfg = self.transformer.config
        device = self.transformer.device
        picked = [(row, draw) for row in rows if (draw := self.draw(row, epoch)) is not None]
        if not picked:
            raise ValueError(f"no row of this batch supports a task of stage {self.config.stage!r}")
        chosen, draws = [row for row, _ in picked], [draw for _, draw in picked]
        tasks = [d["task"] for d in draws]

        # Conditions, routed by task as inference routes them
        transcripts = [r.get("transcript_embeds") if t != "v2a" else None for r, t in zip(chosen, tasks)]
        prompts = [r.get("audio_prompt_embeds") if t != "v2s" else None for r, t in zip(chosen, tasks)]
        transcript_embeds, transcript_mask = _pad_tokens(transcripts, cfg.transcript_max_length)
        prompt_embeds, prompt_mask = _pad_tokens(prompts, cfg.audio_prompt_max_length)
        conditions = self.transformer.embed_conditions(
            audio_prompt_embeds=_to(prompt_embeds, device),
            audio_prompt_attention_mask=_to(prompt_mask, device),
            transcript_embeds=_to(transcript_embeds, device),
            transcript_attention_mask=_to(transcript_mask, device),
            clip_embeds=[r["clip_embeds"].to(device) for r in chosen],
            sync_embeds=[r["sync_embeds"].to(device) for r in chosen],
            seconds_start=torch.zeros(len(chosen)),
            seconds_total=torch.tensor([min(float(r["meta"]["dur"]), self.window_seconds) for r in chosen]),
            audio_prompt_is_null=torch.tensor([p is None for p in prompts]),
            transcript_is_null=torch.tensor([t is None for t in transcripts]),
        )
        dropped = {g: torch.tensor([d["dropped"][g] for d in draws]) for g in CONDITION_GROUPS if g != "reference"}
        conditions = drop_conditions(conditions, dropped)

        # Noise, target and one pass per group (with / without prepended reference tokens)
        x = torch.stack([d["x"] for d in draws]).to(device)  # [B, C, T]
        noise = torch.stack([d["noise"] for d in draws]).to(device)
        t = torch.tensor([d["t"] for d in draws], device=device)
        noised, target = v_objective(x, noise, t)
        lengths = torch.tensor([d["length"] for d in draws])
        losses = torch.zeros(len(draws), device=device)
        for has_reference in (False, True):
            group = [i for i, d in enumerate(draws) if ("reference" in d) == has_reference]
            if not group:
                continue
            group_conditions = conditions.select(group)
            if has_reference:
                reference = torch.stack([draws[i]["reference"] for i in group]).to(device)  # [b, C, 75]
                keep = ~torch.tensor([draws[i]["dropped"]["reference"] for i in group], device=device)
                group_conditions.reference_latents = reference * keep.view(-1, 1, 1)
            index = torch.tensor(group, device=device)
            prediction = self.transformer(noised[index], t[index], group_conditions).sample
            losses = losses.index_put((index,), masked_mse(prediction, target[index], lengths[group]))
        return losses.mean(), losses.detach(), tasks


def _to(value: torch.Tensor | None, device) -> torch.Tensor | None:
    return None if value is None else value.to(device)
