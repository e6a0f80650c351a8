# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""CineDub's training objective, data and losses: the v-objective, task routing, condition dropout, mixing, the feature
shards and their samplers, and the VAE's reconstruction losses and figures. The scripts' harness (flags, accelerator,
the loop, checkpoints, validation) is `training/harness.py`, beside the scripts.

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
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from auraloss.freq import MultiResolutionSTFTLoss
from safetensors import safe_open

from .models.transformers.conditioning_cinedub import CineDubConditions
from .models.transformers.transformer_cinedub import CineDubAttnProcessor, CineDubTransformer1DModel
from .transcript import END, START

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


def row_generator(seed: int, epoch: int, index: int | str) -> torch.Generator:
    """A CPU generator for one row of one epoch (keyed by value, independent of batching and process count); `index`
    is the row's number in its feature folder, or a string key for rows of another folder (`"prior/3"`)."""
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

    With `global_batch_size` (the rows of one optimiser step over all processes: the per-process batch times the
    process count), each epoch is cut to whole global batches, as `drop_last` does (the rows left out differ from epoch
    to epoch). So a global batch holds the same rows at any process count: without the cut, accelerate evens out a
    short last batch by repeating rows on some processes, and two processes trained another model than one. (A data
    set smaller than one global batch is not cut: its one batch is short.)

    It has no `set_epoch`, so accelerate's loaders (which call that with their own iteration count) leave it alone.
    """

    def __init__(self, num_rows: int, seed: int, shuffle: bool = True, global_batch_size: int = 1):
        self.num_rows, self.seed, self.shuffle, self.epoch = num_rows, seed, shuffle, 0
        self.global_batch_size = global_batch_size

    def __len__(self) -> int:
        if self.num_rows < self.global_batch_size:  # fewer rows than one global batch: every row, one short batch
            return self.num_rows
        return self.num_rows - self.num_rows % self.global_batch_size

    def __iter__(self):
        if not self.shuffle:
            return iter(range(len(self)))
        generator = row_generator(self.seed, self.epoch, -1)
        return iter(torch.randperm(self.num_rows, generator=generator)[: len(self)].tolist())


def collate_rows(rows: list[dict]) -> list[dict]:
    """Rows stay a list: they differ in length and in what they hold; `training_loss` batches them."""
    return rows


def feature_loader(dataset: torch.utils.data.Dataset, sampler, batch_size: int, num_workers: int):
    """A DataLoader of shard rows (lists of dicts, see `collate_rows`) in `sampler`'s order."""
    return torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        collate_fn=collate_rows,
        num_workers=num_workers,
        drop_last=False,
    )


class PriorPreservationDataset(torch.utils.data.Dataset):
    """The rows of a speaker's feature folder (`source` "instance") followed by generic rows of another (`source`
    "prior", `loss_weight` `prior_loss_weight`, drawn from `row_generator` keys `"prior/<row>"`), against forgetting.

    Pair it with `PriorPreservationSampler` and twice the batch size: each micro-batch then holds as many prior rows
    as speaker rows, and its loss is `(instance loss + prior_loss_weight * prior loss) / 2` (DreamBooth's sum, halved).
    """

    def __init__(self, instance: FeatureDataset, prior: FeatureDataset, prior_loss_weight: float):
        self.instance, self.prior, self.prior_loss_weight = instance, prior, float(prior_loss_weight)

    def __len__(self) -> int:
        return len(self.instance) + len(self.prior)

    def __getitem__(self, i: int) -> dict:
        if i < len(self.instance):
            return {**self.instance[i], "source": "instance"}
        item = self.prior[i - len(self.instance)]
        return {
            **item,
            "source": "prior",
            "loss_weight": self.prior_loss_weight,
            "generator_key": f"prior/{item['meta']['row']}",
        }


class PriorPreservationSampler(torch.utils.data.Sampler):
    """Per epoch, each speaker row (shuffled) followed by one prior row: `[i0, p0, i1, p1, ...]` of a
    `PriorPreservationDataset`, a function of (seed, epoch) alone like `EpochSampler` (set `.epoch`). The prior rows
    of an epoch are a shuffle of the prior folder, cut or repeated to the number of speaker rows."""

    def __init__(self, num_instance: int, num_prior: int, seed: int):
        self.num_instance, self.num_prior, self.seed, self.epoch = num_instance, num_prior, seed, 0

    def __len__(self) -> int:
        return 2 * self.num_instance

    def __iter__(self):
        instance = torch.randperm(self.num_instance, generator=row_generator(self.seed, self.epoch, -1))
        prior = torch.randperm(self.num_prior, generator=row_generator(self.seed, self.epoch, -2))
        prior = prior.repeat(math.ceil(self.num_instance / self.num_prior))[: self.num_instance] + self.num_instance
        return iter(torch.stack([instance, prior], dim=1).flatten().tolist())


# ----------------------------------------------------------------------------------------------------------------------
# Word alignment (an optional auxiliary loss for models that must learn to read the transcript)
# ----------------------------------------------------------------------------------------------------------------------


def word_token_spans(text: str, words: Sequence[dict], tokenizer, max_length: int) -> torch.Tensor:
    """`[N, 4]` int32 rows `(start_ms, end_ms, first_token, end_token)`: each timed word (`{"word", "start", "end"}`,
    seconds, in spoken order, as CineDub-Synth's manifest gives them) and the tokens of `text` (the string the pipeline
    tokenizes) that spell it. Words are searched for in order inside the `<S>...<E>` spans only (never in a
    description), in the current span or the next. Words not found, or truncated away, are left out.
    """
    offsets = _token_offsets(tokenizer, text, max_length)
    utterance = re.compile(f"{re.escape(START)}(.*?){re.escape(END)}", flags=re.S)
    spoken = [(m.start(1), m.end(1)) for m in utterance.finditer(text)] or [(0, len(text))]
    spans, current, position = [], 0, spoken[0][0]
    for word in words:
        for k in range(current, min(current + 2, len(spoken))):
            start = text.find(word["word"], max(position, spoken[k][0]), spoken[k][1])
            if start >= 0:
                current, position = k, start + len(word["word"])
                break
        else:
            continue
        tokens = [i for i, (a, b) in enumerate(offsets) if b > a and a < position and b > start]
        if tokens:
            spans.append([round(word["start"] * 1000), round(word["end"] * 1000), tokens[0], tokens[-1] + 1])
    return torch.tensor(spans, dtype=torch.int32).reshape(-1, 4)


def _token_offsets(tokenizer, text: str, max_length: int) -> list[tuple[int, int]]:
    """The character span of each token of `text` (empty for special tokens): the fast tokenizers' offset mapping,
    else (a slow tokenizer, e.g. ByT5's) the lengths of the decoded prefixes."""
    if getattr(tokenizer, "is_fast", False):
        return tokenizer(text, truncation=True, max_length=max_length, return_offsets_mapping=True)["offset_mapping"]
    ids = tokenizer(text, truncation=True, max_length=max_length)["input_ids"]
    ends = [len(tokenizer.decode(ids[: k + 1], skip_special_tokens=True)) for k in range(len(ids))]
    return list(zip([0, *ends[:-1]], ends))


def word_alignment_targets(
    spans: torch.Tensor, num_frames: int, frame_rate: float, num_tokens: int, progressive: bool = False
) -> torch.Tensor:
    """`[num_frames, num_tokens]` bool: for each latent frame whose centre lies in a word, that word's tokens, or
    with `progressive` the one token at the frame's place in the word (a word's time shared evenly by its tokens, in
    order: letters spoken one after another)."""
    centres_ms = (torch.arange(num_frames) + 0.5) * 1000.0 / frame_rate
    targets = torch.zeros(num_frames, num_tokens, dtype=torch.bool)
    for start_ms, end_ms, first, end in spans.tolist():
        frames = torch.nonzero((centres_ms >= start_ms) & (centres_ms < end_ms)).flatten()
        if not progressive:
            targets[frames, first : min(end, num_tokens)] = True
            continue
        share = (centres_ms[frames] - start_ms) / max(end_ms - start_ms, 1e-6)
        tokens = first + (share * (end - first)).long().clamp(max=end - first - 1)
        inside = tokens < num_tokens
        targets[frames[inside], tokens[inside]] = True
    return targets


def alignment_loss(probs: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean over the aligned frames (`targets.any(-1)`; at least one) of `-log` (the attention mass `probs`
    `[B, T, L]` puts on the frame's word tokens, `targets` `[B, T, L]`)."""
    mass = (probs * targets).sum(-1)
    return -torch.log(mass[targets.any(-1)].clamp_min(1e-6)).mean()


class TranscriptAttentionRecorder(CineDubAttnProcessor):
    """`CineDubAttnProcessor` for a transcript cross-attention that also keeps its first head's attention
    probabilities `[B, S, L]` (`self.probs`) for `alignment_loss`: computed explicitly, the same output."""

    def __init__(self):
        self.probs: torch.Tensor | None = None

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, rotary_emb=None, context_kv=None):
        if encoder_hidden_states is None or context_kv is not None:
            return super().__call__(attn, hidden_states, encoder_hidden_states, rotary_emb, context_kv=context_kv)
        query = attn.to_q(hidden_states).unflatten(-1, (attn.heads, -1)).transpose(1, 2)  # [B, heads, S, d]
        key, value = (
            t.unflatten(-1, (attn.heads, -1)).transpose(1, 2) for t in attn.project_context(encoder_hidden_states)
        )
        probs = torch.softmax(query @ key.transpose(-1, -2) * query.shape[-1] ** -0.5, dim=-1)  # [B, heads, S, L]
        self.probs = probs[:, 0]
        attended = (probs @ value).transpose(1, 2).flatten(2, 3).type_as(query)
        return attn.to_out[1](attn.to_out[0](attended))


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
    alignment_loss_weight: float = 0.0  # > 0: supervise transcript cross-attention with word timings (see below)
    alignment_targets: str = "word"  # "word": a word's frames look at all its tokens; "progressive": one at a time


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

    `forward(rows, epoch)` returns the mean loss over the rows the stage can use (each row's loss times its
    `loss_weight`, 1 if it has none) and, detached, each used row's loss and task. Every row draws its task, target,
    time, noise and condition dropout from `row_generator(seed, epoch, row)` (`row["generator_key"]` in place of its
    row number when given).
    Rows are routed as inference routes their task (v2a: transcript meta token, no reference; v2s: sound-prompt
    meta token; v2s/v2sa: the reference voice prepended), embedded together, then run in at most two transformer
    passes (with and without prepended reference tokens).
    """

    def __init__(self, transformer: CineDubTransformer1DModel, config: ObjectiveConfig, window_seconds: float):
        super().__init__()
        self.transformer = transformer
        self.config = config
        self.window_seconds = window_seconds
        self.recorders: list[TranscriptAttentionRecorder] = []
        self.last_alignment_loss: float | None = None
        if config.alignment_loss_weight > 0:
            attentions = [b.transcript_cross_attn for b in transformer.transformer_blocks]
            attentions = [a for a in attentions if a is not None]
            if not attentions:
                raise ValueError(
                    "--alignment_loss_weight needs a transcript cross-attention (shared_cross_attention off)"
                )
            for attn in attentions:
                self.recorders.append(TranscriptAttentionRecorder())
                attn.set_processor(self.recorders[-1])

    def draw(self, row: dict, epoch: int) -> dict | None:
        """One row's random choices (task, target latents, time, noise, dropped groups, reference), or None."""
        cfg, config = self.transformer.config, self.config
        generator = row_generator(config.seed, epoch, row.get("generator_key", int(row["meta"]["row"])))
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
        alignment = []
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
            if self.recorders:
                aligned = self._alignment_loss([chosen[i] for i in group], [draws[i] for i in group])
                alignment += [] if aligned is None else [aligned]
        weights = [row.get("loss_weight") for row in chosen]
        if any(w is not None for w in weights):  # e.g. prior-preservation rows: the mean of the weighted losses
            loss = (losses * torch.tensor([1.0 if w is None else float(w) for w in weights], device=device)).mean()
        else:
            loss = losses.mean()
        self.last_alignment_loss = None
        if alignment:
            aligned = torch.stack(alignment).mean()
            self.last_alignment_loss = float(aligned.detach())
            loss = loss + self.config.alignment_loss_weight * aligned
        return loss, losses.detach(), tasks

    def _alignment_loss(self, rows: list[dict], draws: list[dict]) -> torch.Tensor | None:
        """`alignment_loss` of the recorded transcript attention of one pass, averaged over the blocks: each audio
        frame inside a timed word (`transcript_word_spans`) should look at that word's tokens. Rows without word
        timings, without the transcript (v2a) or with it dropped add nothing; None when no row has an aligned frame."""
        cfg = self.transformer.config
        probs = [recorder.probs[:, -cfg.sample_frames :] for recorder in self.recorders]  # [b, T, L] each
        num_tokens = probs[0].shape[-1]
        frames = cfg.sample_frames
        empty = torch.zeros(frames, num_tokens, dtype=torch.bool)
        targets = torch.stack(
            [
                word_alignment_targets(
                    row["transcript_word_spans"],
                    cfg.sample_frames,
                    cfg.latent_frame_rate,
                    num_tokens,
                    progressive=self.config.alignment_targets == "progressive",
                )
                if "transcript_word_spans" in row and draw["task"] != "v2a" and not draw["dropped"]["transcript"]
                else empty
                for row, draw in zip(rows, draws)
            ]
        ).to(probs[0].device)
        if not bool(targets.any()):
            return None
        return torch.stack([alignment_loss(p, targets) for p in probs]).mean()


def _to(value: torch.Tensor | None, device) -> torch.Tensor | None:
    return None if value is None else value.to(device)


# ----------------------------------------------------------------------------------------------------------------------
# The VAE: reconstruction losses and figures (pure functions), and its training objective
# ----------------------------------------------------------------------------------------------------------------------

STFT_RESOLUTIONS = ((2048, 512), (1024, 256), (512, 128), (256, 64), (128, 32))  # (n_fft, hop) of the loss


def stft_magnitude(wave: torch.Tensor, n_fft: int, hop: int) -> torch.Tensor:
    """|STFT| `[B, F, frames]` of `[B, N]` waveforms (Hann window, centred)."""
    window = torch.hann_window(n_fft, device=wave.device, dtype=wave.dtype)
    return torch.stft(wave, n_fft, hop, window=window, return_complex=True).abs()


def multi_resolution_stft_loss(
    prediction: torch.Tensor, target: torch.Tensor, resolutions: Sequence[tuple[int, int]] = STFT_RESOLUTIONS
) -> torch.Tensor:
    """Mean over resolutions of spectral convergence + log-magnitude L1 (Yamamoto et al., as stable-audio-tools'
    `MultiResolutionSTFTLoss`), on `[B, N]` waveforms: auraloss' loss with Hann windows of the FFT size and
    `eps=1e-14`, which floors the magnitudes at 1e-7 (its default floors them at 1e-4 and weighs quiet bins less)."""
    sizes = [n_fft for n_fft, _ in resolutions]
    loss = MultiResolutionSTFTLoss(
        fft_sizes=sizes, hop_sizes=[hop for _, hop in resolutions], win_lengths=sizes, eps=1e-14
    )
    return loss(prediction[:, None], target[:, None])


def si_sdr(estimate: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Scale-invariant signal-to-distortion ratio in dB per row of `[B, N]` (Le Roux et al. 2019, zero-mean)."""
    estimate = estimate - estimate.mean(dim=-1, keepdim=True)
    reference = reference - reference.mean(dim=-1, keepdim=True)
    scale = (estimate * reference).sum(-1, keepdim=True) / (reference**2).sum(-1, keepdim=True).clamp_min(1e-12)
    target = scale * reference
    return 10 * torch.log10((target**2).sum(-1).clamp_min(1e-12) / ((estimate - target) ** 2).sum(-1).clamp_min(1e-12))


def mel_filterbank(sample_rate: int, n_fft: int, n_mels: int) -> torch.Tensor:
    """Triangular HTK-mel filters `[n_mels, n_fft // 2 + 1]` from 0 Hz to Nyquist (unnormalised)."""
    mel = torch.linspace(0, 2595 * math.log10(1 + sample_rate / 2 / 700), n_mels + 2)
    hz = 700 * (10 ** (mel / 2595) - 1)
    bins = torch.linspace(0, sample_rate / 2, n_fft // 2 + 1)
    low, centre, high = hz[:-2, None], hz[1:-1, None], hz[2:, None]
    rising, falling = (bins - low) / (centre - low), (high - bins) / (high - centre)
    return torch.clamp(torch.minimum(rising, falling), min=0)


def mel_distance(
    estimate: torch.Tensor,
    reference: torch.Tensor,
    sample_rate: int,
    n_fft: int = 1024,
    hop: int = 256,
    n_mels: int = 80,
) -> torch.Tensor:
    """Mean |log10 mel(estimate) - log10 mel(reference)| per row of `[B, N]` (80 HTK mels, 1024 / 256 STFT)."""
    filters = mel_filterbank(sample_rate, n_fft, n_mels).to(estimate)
    mels = [filters @ stft_magnitude(w, n_fft, hop) for w in (estimate, reference)]
    return (torch.log10(mels[0].clamp_min(1e-5)) - torch.log10(mels[1].clamp_min(1e-5))).abs().mean(dim=(1, 2))


class VAETrainingObjective(torch.nn.Module):
    """`AutoencoderOobleck` reconstruction loss as one module (accelerate wraps one forward per micro-batch):
    `stft_weight * MR-STFT + l1_weight * |x - x_hat| + kl_weight * KL`, the posterior sampled with `generator`."""

    def __init__(self, vae, stft_weight: float = 1.0, l1_weight: float = 1.0, kl_weight: float = 1e-4):
        super().__init__()
        self.vae = vae
        self.stft_weight, self.l1_weight, self.kl_weight = stft_weight, l1_weight, kl_weight

    def forward(
        self, waves: torch.Tensor, noise: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict, torch.Tensor]:
        """`(loss, detached parts, reconstruction [B, 1, N])` of `waves` `[B, 1, N]`; `noise` (posterior noise, the
        latents' shape) makes the draw reproducible. The reconstruction keeps its graph (an adversarial term)."""
        posterior = self.vae.encode(waves).latent_dist
        latents = posterior.mean + posterior.std * (noise if noise is not None else torch.randn_like(posterior.mean))
        decoded = self.vae.decode(latents).sample[..., : waves.shape[-1]]
        parts = {
            "stft": multi_resolution_stft_loss(decoded[:, 0], waves[:, 0]),
            "l1": (decoded - waves).abs().mean(),
            "kl": posterior.kl(),
        }
        loss = self.stft_weight * parts["stft"] + self.l1_weight * parts["l1"] + self.kl_weight * parts["kl"]
        return loss, {k: v.detach() for k, v in parts.items()}, decoded


class MelAutoencoderTrainingObjective(torch.nn.Module):
    """`CineDubMelAutoencoder` reconstruction loss as one module: `mel_weight * |mel - mel_hat| + kl_weight * KL`,
    the L1 on HiFi-GAN's log mel of the audio, the posterior sampled with `noise`."""

    def __init__(self, vae, mel_weight: float = 1.0, kl_weight: float = 1e-4):
        super().__init__()
        self.vae = vae
        self.mel_weight, self.kl_weight = mel_weight, kl_weight

    def forward(
        self, waves: torch.Tensor, noise: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict, torch.Tensor]:
        """`(loss, detached parts, reconstructed log mel [B, 80, F])` of `waves` `[B, 1, N]` (N a multiple of 640);
        `noise` (posterior noise, the latents' shape) makes the draw reproducible."""
        mel = self.vae.log_mel(waves)
        posterior = self.vae.encode_log_mel(mel).latent_dist
        latents = posterior.mean + posterior.std * (noise if noise is not None else torch.randn_like(posterior.mean))
        decoded = self.vae.decode(latents).sample
        parts = {"mel_l1": (decoded - mel).abs().mean(), "kl": posterior.kl()}
        loss = self.mel_weight * parts["mel_l1"] + self.kl_weight * parts["kl"]
        return loss, {k: v.detach() for k, v in parts.items()}, decoded


def random_crop(audio: np.ndarray, samples: int, generator: torch.Generator) -> np.ndarray:
    """A `samples`-long window of `audio` at a random start (zero-padded when shorter)."""
    if len(audio) <= samples:
        return np.pad(audio, (0, samples - len(audio)))
    start = int(torch.randint(len(audio) - samples + 1, (), generator=generator))
    return audio[start : start + samples]


# ----------------------------------------------------------------------------------------------------------------------
# Dubbing a stored row (validation, benchmarks)
# ----------------------------------------------------------------------------------------------------------------------


def dub_feature_row(
    pipe,
    row: dict,
    *,
    stage: str = "linguistic",
    task_probs: dict[str, float] | None = None,
    snr_range: tuple[float, float] = (-5.0, 10.0),
    num_inference_steps: int = 25,
    seed: int = 0,
    visual_from: dict | None = None,
    transcript: str | None = None,
    **pipe_kwargs,
) -> tuple[str, torch.Tensor]:
    """`(task, wav [N])`: `pipe` dubbing one shard row from its stored features (CLIP, Synchformer, transcript and
    sound-prompt states, packed reference voice), as the richest task the row supports in `stage` by `task_probs`
    (default: every task). `visual_from`: another row whose video features to use instead (a shuffled-video
    control); `transcript`: a text for the pipeline to encode instead of the stored transcript states; `pipe_kwargs`
    go to the pipeline call (with `output_type="latent"` the result is the row's latents `[C, T]`)."""
    meta = row["meta"]
    options = stage_tasks(meta, stage, task_probs or dict.fromkeys(TASKS, 1.0), snr_range)
    task = "v2sa" if "v2sa" in options else "v2s" if "v2s" in options else "v2a"
    speech, effects = task != "v2a", task != "v2s"
    visual = row if visual_from is None else visual_from
    if not speech:
        transcript_kwargs = {"transcript": "none_speech"}
    elif transcript is not None:
        transcript_kwargs = {"transcript": transcript}
    else:
        transcript_kwargs = {"transcript_embeds": row["transcript_embeds"][None]}
    audio = pipe(
        clip_embeds=[visual["clip_embeds"]],
        sync_embeds=[visual["sync_embeds"]],
        **transcript_kwargs,
        audio_prompt=None if effects else "clean speech",
        audio_prompt_embeds=row["audio_prompt_embeds"][None] if effects else None,
        reference_audio=row["reference_wave"][None, None] if speech and "reference_wave" in row else None,
        task=task,
        duration=min(float(meta["dur"]), pipe.window_seconds),
        num_inference_steps=num_inference_steps,
        generator=torch.Generator().manual_seed(seed),
        **pipe_kwargs,
    ).audios[0]
    return task, audio if pipe_kwargs.get("output_type") == "latent" else audio[0]
