# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""Train the Synchformer-layout video encoder (`SynchformerVisionModel`) with Synchformer's own objective.

    accelerate launch training/train_sync_encoder.py --train_data MANIFEST.jsonl --output_dir OUT \\
        [--pretrained_model_name_or_path PIPE | --video_encoder_config tower.json] --max_train_steps 3000 \\
        [--into_pipeline PIPE_DIR --overwrite]

The objective is audio-visual synchrony (Iashin et al., "Synchformer", ICASSP 2024): a video window and an audio
window of the same clip, the audio shifted by one of `--offsets` seconds, and a classifier names the shift. The
video window is `--window_segments` Synchformer segments (16 frames at 25 fps, stride 8: the pipeline's layout), the
tower gives its 8 tokens per segment, made one feature per frame; a small audio encoder gives one feature per 40 ms
from a 64-band log mel (10 ms hop); a matching head (`SyncClassifier`: the mean cosine of video frame f and audio
frame f - k, per offset k) names the offset. The tower keeps its class, segment layout and token count, so a
pipeline's DiT reads it as before.

Defaults: 4-segment windows (40 frames, 1.6 s) and 9 offsets from -0.8 to +0.8 s in 0.2 s steps (Synchformer's step;
its +-2 s over 4.8 s windows does not fit CineDub-Synth's 2-10 s clips). A pair needs `window + max |offset|`
seconds of clip (2.4 s by default): shorter clips are left out (counted in `metrics.json`).

Data: a JSONL manifest with a video and an audio path per row (`--video_key`, `--audio_key`; relative paths are
read from the manifest's folder), e.g. `cinedub synth --out DIR`'s `manifest.jsonl`. The audio file is taken to
start with the video. Frames are decoded once (the package's PyAV reader, 25 fps, the tower's size framed by
`--crop`, default the pipeline's) and kept in memory as uint8; each step draws a window and an offset per clip from
`row_generator(seed, epoch, clip)`, so a resumed run continues bit for bit. `--holdout` whole clips are kept out and
scored at the start and the end: offset accuracy (top-1, and within one class) over every offset at
`--holdout_windows` positions per clip, with chance level, in `OUT/metrics.json`, the card and the printout.

`OUT` is a `SynchformerVisionModel` folder (the product), with `OUT/sync_classifier/` (the audio encoder and the
matching head, `SyncClassifier`) beside `checkpoint-<step>/` folders and `train_log.jsonl` (the loop of `harness.py`).
`--into_pipeline` makes the trained tower a pipeline folder's `video_encoder` (its transformer must read tokens of
the tower's width, and frame video with the same crop).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from accelerate.utils import set_seed
from diffusers.configuration_utils import ConfigMixin, register_to_config
from diffusers.models.modeling_utils import ModelMixin

from cinedub_diffusers import SynchformerVisionModel
from cinedub_diffusers.media import SAMPLE_RATE, load_audio, read_frames
from cinedub_diffusers.model_card import sync_encoder_model_card
from cinedub_diffusers.training_utils import EpochSampler, mel_filterbank, row_generator, stft_magnitude
from cinedub_diffusers.utils.import_utils import run_script
from cinedub_diffusers.validation import resolve_path
from cinedub_diffusers.video_processor import (
    CROPS,
    SEGMENT_FRAMES,
    SEGMENT_STRIDE,
    resize_for_synchformer,
    synchformer_pixel_values,
)
from harness import (
    add_checkpoint_arguments,
    check_loop_arguments,
    make_accelerator,
    make_lr_scheduler,
    place_into_pipeline,
    train_loop,
)

FPS = 25
SAMPLES_PER_FRAME = SAMPLE_RATE // FPS  # 640
TOKENS_PER_SEGMENT = 8  # one per 2-frame tubelet: the DiT's contract
DEFAULT_OFFSETS = ",".join(f"{k / 5:g}" for k in range(-4, 5))  # -0.8 ... 0.8 s, 0.2 s apart
MEL_FFT, MEL_HOP, MEL_BANDS = 512, 160, 64  # 10 ms frames: 64 per segment, 8 per token


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train_data", required=True, help="a JSONL manifest with a video and an audio path per row")
    parser.add_argument("--video_key", default="video_path", help="the manifest column naming each row's video")
    parser.add_argument("--audio_key", default="mix_wav", help="the manifest column naming each row's audio")
    parser.add_argument("--output_dir", required=True, help="the tower folder to write (plus checkpoints and logs)")
    start = parser.add_mutually_exclusive_group(required=True)
    start.add_argument("--video_encoder_config", help="JSON config of a SynchformerVisionModel to train from scratch")
    start.add_argument("--pretrained_model_name_or_path", help="a pipeline (or tower) folder whose tower to train")
    parser.add_argument("--crop", choices=CROPS, default=None, help="video framing (default: the pipeline's)")
    parser.add_argument("--into_pipeline", help="after training, make this pipeline folder's video_encoder the tower")
    parser.add_argument("--overwrite", action="store_true", help="replace the --into_pipeline video_encoder")
    parser.add_argument("--offsets", default=DEFAULT_OFFSETS, help="the audio shifts to classify (s, comma-separated)")
    parser.add_argument("--window_segments", type=int, default=4, help="Synchformer segments per video window")
    parser.add_argument("--holdout", type=int, default=4, help="clips kept out of training and scored")
    parser.add_argument("--holdout_windows", type=int, default=4, help="scored window positions per held-out clip")
    parser.add_argument("--classifier_width", type=int, default=64, help="the matching head's feature width")
    parser.add_argument("--max_train_steps", type=int, required=True)
    parser.add_argument("--train_batch_size", type=int, default=16)
    parser.add_argument("--gradient_accumulation_steps", type=int, default=1)
    parser.add_argument("--learning_rate", type=float, default=3e-4)
    parser.add_argument("--adam_weight_decay", type=float, default=1e-2)
    parser.add_argument("--lr_scheduler", default="constant_with_warmup")
    parser.add_argument("--lr_warmup_steps", type=int, default=0)
    parser.add_argument("--max_grad_norm", type=float, default=1.0)
    parser.add_argument("--mixed_precision", choices=("no", "fp16", "bf16"), default=None)
    add_checkpoint_arguments(parser)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    check_loop_arguments(parser, args)
    for name in ("window_segments", "holdout_windows", "classifier_width"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1")
    if args.holdout < 1:
        parser.error("--holdout must be at least 1 (the held-out accuracy is the script's report)")
    try:
        args.offset_seconds = [float(v) for v in args.offsets.split(",")]
    except ValueError:
        parser.error(f"--offsets: expected seconds separated by commas, got {args.offsets!r}")
    frames = [v * FPS for v in args.offset_seconds]
    if len(set(frames)) < 2 or any(abs(f - round(f)) > 1e-6 for f in frames):
        parser.error(f"--offsets: give at least two distinct shifts, each a whole number of {FPS} fps frames (40 ms)")
    args.offset_frames = sorted(round(f) for f in frames)
    args.offset_samples = [f * SAMPLES_PER_FRAME for f in args.offset_frames]
    return args


# ----------------------------------------------------------------------------------------------------------------------
# The classifier beside the tower: audio tokens and the offset head
# ----------------------------------------------------------------------------------------------------------------------


def log_mel(waves: torch.Tensor, filters: torch.Tensor) -> torch.Tensor:
    """`[B, N]` 16 kHz audio -> natural-log mel `[B, 64, N // 160]` (512-point STFT, 10 ms hop, HTK bands `filters`:
    `mel_filterbank(SAMPLE_RATE, MEL_FFT, MEL_BANDS)`)."""
    mel = filters.to(waves) @ stft_magnitude(waves, MEL_FFT, MEL_HOP)[..., : waves.shape[-1] // MEL_HOP]
    return torch.log(mel.clamp_min(1e-5))


def _centred_unit(features: torch.Tensor) -> torch.Tensor:
    """`[B, C, T]` minus its mean over time, each frame then unit-normalised over `C`."""
    return F.normalize(features - features.mean(-1, keepdim=True), dim=1)


def token_frames(num_segments: int) -> torch.Tensor:
    """`[F, S * 8]`: the mean over the tower tokens that cover each of the window's F frames (token j of segment s
    covers frames 8s + 2j and 8s + 2j + 1; overlapping segments cover a frame twice)."""
    frames = SEGMENT_FRAMES + SEGMENT_STRIDE * (num_segments - 1)
    tubelet = SEGMENT_FRAMES // TOKENS_PER_SEGMENT
    cover = torch.zeros(frames, num_segments * TOKENS_PER_SEGMENT)
    for s in range(num_segments):
        for j in range(TOKENS_PER_SEGMENT):
            first = s * SEGMENT_STRIDE + j * tubelet
            cover[first : first + tubelet, s * TOKENS_PER_SEGMENT + j] = 1.0
    return cover / cover.sum(dim=1, keepdim=True)


class SyncClassifier(ModelMixin, ConfigMixin):
    """The audio side and the offset head of the synchrony objective (saved beside the tower, not part of a
    pipeline), a matching head in the manner of SyncNet: the tower's tokens become one feature per video frame, the
    audio's 64-band log mel one feature per frame's 40 ms, each through a small temporal convolution, centred over
    the window's time and unit-normalised; the logit of offset k (`offset_frames[k]` frames) is a learned scale
    times the mean cosine of video frame f with audio frame f - k, over the frames both windows hold.

    (The head shares its weights over time: an MLP over the whole flattened token sequences learnt the flash-and-
    click corpus but stayed at chance on CineDub-Synth, docs/training.md.)"""

    @register_to_config
    def __init__(self, video_dim: int, offset_frames: list[int], num_segments: int, width: int = 64):
        super().__init__()
        self.offset_frames = [int(k) for k in offset_frames]
        self.video_proj = nn.Sequential(nn.LayerNorm(video_dim), nn.Linear(video_dim, width))
        self.video_conv = nn.Sequential(nn.GELU(), nn.Conv1d(width, width, 5, padding=2))
        mel_per_frame = SAMPLES_PER_FRAME // MEL_HOP  # 4
        self.audio_conv = nn.Sequential(
            nn.Conv1d(MEL_BANDS, width, 3, padding=1),
            nn.GroupNorm(1, width),
            nn.GELU(),
            nn.Conv1d(width, width, mel_per_frame, stride=mel_per_frame),  # 4 mel frames (40 ms) -> 1
            nn.GELU(),
            nn.Conv1d(width, width, 5, padding=2),
        )
        self.logit_scale = nn.Parameter(torch.tensor(math.log(10.0)))
        # built once, not per step (not saved: functions of the constants)
        self.register_buffer("mel_filters", mel_filterbank(SAMPLE_RATE, MEL_FFT, MEL_BANDS), persistent=False)
        self.register_buffer("token_frames", token_frames(num_segments), persistent=False)

    def video_frames(self, video_tokens: torch.Tensor) -> torch.Tensor:
        """The tower's tokens `[B, S, 8, D]` -> `[B, width, F]`, one feature per frame."""
        video = self.token_frames.to(video_tokens) @ self.video_proj(video_tokens.flatten(1, 2))  # [B, F, width]
        return self.video_conv(video.transpose(1, 2))

    def audio_frames(self, waves: torch.Tensor) -> torch.Tensor:
        """`[B, F * 640]` audio -> `[B, width, F]`, one feature per video frame's 40 ms."""
        return self.audio_conv(log_mel(waves, self.mel_filters))

    def forward(self, video_tokens: torch.Tensor, waves: torch.Tensor) -> torch.Tensor:
        """Offset logits `[B, len(offset_frames)]` of the tower's tokens `[B, S, 8, D]` and the audio `[B, N]`."""
        video, audio = self.video_frames(video_tokens), self.audio_frames(waves)
        frames = min(video.shape[-1], audio.shape[-1])
        video, audio = (_centred_unit(x[..., :frames]) for x in (video, audio))
        scores = []
        for shift in self.offset_frames:  # audio frame f - shift is video frame f
            if shift >= 0:
                scores.append((video[..., shift:] * audio[..., : frames - shift]).sum(1).mean(-1))
            else:
                scores.append((video[..., :shift] * audio[..., -shift:]).sum(1).mean(-1))
        return self.logit_scale.exp() * torch.stack(scores, dim=-1)


class SyncObjective(nn.Module):
    """Tower + classifier as one module (accelerate wraps one forward per micro-batch): `(loss, logits)` of
    cross-entropy over the offset classes."""

    def __init__(self, tower: SynchformerVisionModel, classifier: SyncClassifier):
        super().__init__()
        self.tower, self.classifier = tower, classifier

    def forward(
        self, pixels: torch.Tensor, waves: torch.Tensor, labels: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self.classifier(self.tower(pixels), waves).float()
        return F.cross_entropy(logits, labels), logits


# ----------------------------------------------------------------------------------------------------------------------
# Data: clips decoded once, pairs drawn per row
# ----------------------------------------------------------------------------------------------------------------------


def manifest_rows(manifest: Path, video_key: str, audio_key: str) -> list[tuple[str, Path, Path]]:
    """`(id, video, audio)` of each row of a JSONL manifest (paths resolved from its folder)."""
    if not manifest.is_file():
        raise FileNotFoundError(f"--train_data: no such manifest: {manifest}")
    rows = []
    for number, line in enumerate(manifest.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as error:
            raise ValueError(f"--train_data: line {number} of {manifest} is not JSON ({error.msg})") from None
        for flag, key in (("--video_key", video_key), ("--audio_key", audio_key)):
            if not row.get(key):
                raise ValueError(f"{flag}: line {number} of {manifest} has no {key!r} (its keys: {', '.join(row)})")
        video = resolve_path(row[video_key], manifest.parent, "--video_key")
        audio = resolve_path(row[audio_key], manifest.parent, "--audio_key")
        rows.append((str(row.get("id", number)), video, audio))
    if not rows:
        raise ValueError(f"--train_data: {manifest} has no rows")
    return rows


def load_clip(video: Path, audio: Path, size: int, crop: str) -> tuple[np.ndarray, np.ndarray]:
    """uint8 frames `[T, size, size, 3]` at 25 fps (framed by `crop` as they are decoded) and 16 kHz audio cut to
    the same `T` frames' length."""
    frames = read_frames(
        video, (FPS,), argument="--video_key", transforms={FPS: lambda f: resize_for_synchformer(f, size, crop)}
    )
    frames = frames[FPS]
    wave = load_audio(audio, argument="--audio_key")
    length = min(len(frames), len(wave) // SAMPLES_PER_FRAME)
    return frames[:length], wave[: length * SAMPLES_PER_FRAME]


class SyncPairs:
    """Clips in memory and their (video window, shifted audio window) pairs; a window start is drawn among those
    where both windows lie inside the clip."""

    def __init__(self, clips: list[tuple[np.ndarray, np.ndarray]], window_frames: int, offsets: list[int], crop: str):
        self.clips, self.window_frames, self.offsets, self.crop = clips, window_frames, offsets, crop

    def starts(self, clip: int, label: int) -> tuple[int, int]:
        """The first and last video start frame where audio shifted by offset `label` fits in `clip`."""
        frames = len(self.clips[clip][0])
        shift = self.offsets[label]
        first = max(0, math.ceil(-shift / SAMPLES_PER_FRAME))
        last = min(frames - self.window_frames, (frames - self.window_frames) - math.ceil(shift / SAMPLES_PER_FRAME))
        return first, last

    def pair(self, clip: int, label: int, start: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixels `[S, 16, 3, H, W]` of the window at frame `start` and audio `[N]` shifted by offset `label`."""
        frames, wave = self.clips[clip]
        pixels = synchformer_pixel_values(frames[start : start + self.window_frames], frames.shape[1], self.crop)
        begin = start * SAMPLES_PER_FRAME + self.offsets[label]
        return pixels, torch.from_numpy(wave[begin : begin + self.window_frames * SAMPLES_PER_FRAME].copy())

    def draw(self, clip: int, generator: torch.Generator) -> dict:
        label = int(torch.randint(len(self.offsets), (), generator=generator))
        first, last = self.starts(clip, label)
        start = int(torch.randint(first, last + 1, (), generator=generator))
        pixels, wave = self.pair(clip, label, start)
        return {"pixels": pixels, "wave": wave, "label": label}


class PairDataset(torch.utils.data.Dataset):
    """Item i of epoch e (`sampler.epoch`, set by the loop): a pair of clip i drawn from `row_generator(seed, e, i)`."""

    def __init__(self, pairs: SyncPairs, seed: int, sampler: EpochSampler):
        self.pairs, self.seed, self.sampler = pairs, seed, sampler

    def __len__(self) -> int:
        return len(self.pairs.clips)

    def __getitem__(self, i: int) -> dict:
        return self.pairs.draw(i, row_generator(self.seed, self.sampler.epoch, i))


def scored_pairs(pairs: SyncPairs, windows: int, seed: int) -> list[tuple[int, int, int]]:
    """`(clip, label, start)`: every offset of every clip at `windows` starts (fixed by `seed`)."""
    out = []
    for clip in range(len(pairs.clips)):
        for label in range(len(pairs.offsets)):
            first, last = pairs.starts(clip, label)
            for w in range(windows):
                generator = row_generator(seed, -1, f"score/{clip}/{label}/{w}")
                out.append((clip, label, int(torch.randint(first, last + 1, (), generator=generator))))
    return out


@torch.no_grad()
def score(objective: SyncObjective, pairs: SyncPairs, windows: int, seed: int, device, batch_size: int) -> dict:
    """Offset accuracy over `scored_pairs`: top-1, within one class, and the mean cross-entropy."""
    objective.eval()
    items = scored_pairs(pairs, windows, seed)
    correct = near = loss = 0.0
    for i in range(0, len(items), batch_size):
        batch = [pairs.pair(*item) for item in items[i : i + batch_size]]
        labels = torch.tensor([label for _, label, _ in items[i : i + batch_size]], device=device)
        pixels = torch.stack([p for p, _ in batch]).to(device)
        waves = torch.stack([w for _, w in batch]).to(device)
        batch_loss, logits = objective(pixels, waves, labels)
        predicted = logits.argmax(-1)
        correct += float((predicted == labels).sum())
        near += float(((predicted - labels).abs() <= 1).sum())
        loss += float(batch_loss) * len(batch)
    objective.train()
    n = len(items)
    return {"top1": correct / n, "within_one": near / n, "loss": loss / n, "windows": n, "clips": len(pairs.clips)}


def chance(classes: int) -> dict:
    """Accuracy of a uniform guess: top-1 1/n; within one class (3n - 2) / n^2 (end classes have one neighbour)."""
    return {"top1": 1 / classes, "within_one": (3 * classes - 2) / classes**2}


# ----------------------------------------------------------------------------------------------------------------------
# The tower, and the pipeline it goes into
# ----------------------------------------------------------------------------------------------------------------------


def tower_folder(path: str) -> Path:
    """A pipeline folder's `video_encoder/`, or the tower folder itself."""
    folder = Path(path)
    if (folder / "video_encoder").is_dir():
        return folder / "video_encoder"
    if not (folder / "config.json").is_file():
        raise FileNotFoundError(
            f"--pretrained_model_name_or_path: {folder} is neither a pipeline folder with a video_encoder/ nor a "
            "SynchformerVisionModel folder"
        )
    return folder


def initial_tower(args: argparse.Namespace) -> SynchformerVisionModel:
    """The tower to train (`--video_encoder_config` from random weights, else `--pretrained_model_name_or_path`'s);
    refused unless it keeps the DiT's contract (16-frame segments, 8 tokens each)."""
    if args.video_encoder_config:
        flag, config_file = "--video_encoder_config", Path(args.video_encoder_config)
        if not config_file.is_file():
            raise FileNotFoundError(f"--video_encoder_config: no such file: {config_file}")
    else:
        flag, config_file = (
            "--pretrained_model_name_or_path",
            tower_folder(args.pretrained_model_name_or_path) / "config.json",
        )
    config = json.loads(config_file.read_text())
    if config.get("_class_name", SynchformerVisionModel.__name__) != SynchformerVisionModel.__name__:
        raise ValueError(f"{flag}: {config_file} configures a {config['_class_name']}, not a SynchformerVisionModel")
    if args.video_encoder_config:
        tower = SynchformerVisionModel.from_config(config)
    else:
        tower = SynchformerVisionModel.from_pretrained(str(config_file.parent))
    layout = (tower.config.segment_frames, tower.config.segment_frames // tower.config.tubelet_frames)
    if layout != (SEGMENT_FRAMES, TOKENS_PER_SEGMENT):
        raise ValueError(
            f"{flag}: the tower must keep the pipeline's layout ({SEGMENT_FRAMES}-frame segments, "
            f"{TOKENS_PER_SEGMENT} tokens each), got {layout[0]} frames and {layout[1]} tokens"
        )
    return tower


def default_crop(args: argparse.Namespace) -> str:
    """`--crop`, else the `crop` of `--pretrained_model_name_or_path`'s pipeline, else the released center crop."""
    if args.crop:
        return args.crop
    index = Path(args.pretrained_model_name_or_path or "") / "model_index.json"
    return json.loads(index.read_text()).get("crop", "center_crop") if index.is_file() else "center_crop"


def check_pipeline_target(pipeline: Path, width: int, crop: str, overwrite: bool) -> None:
    """Refuse, before training, a `--into_pipeline` that is no pipeline, reads other tokens, frames video otherwise,
    or has a tower to keep."""
    transformer_config = pipeline / "transformer" / "config.json"
    if not transformer_config.is_file():
        raise FileNotFoundError(f"--into_pipeline: {pipeline} is not a pipeline folder (no transformer/config.json)")
    reads = json.loads(transformer_config.read_text())["sync_embed_dim"]
    if reads != width:
        raise ValueError(f"--into_pipeline: the transformer reads {reads}-wide sync tokens but the tower makes {width}")
    frames = json.loads((pipeline / "model_index.json").read_text()).get("crop", "center_crop")
    if frames != crop:
        raise ValueError(f"--into_pipeline: {pipeline} frames video with crop {frames!r}, the tower trains on {crop!r}")
    if (pipeline / "video_encoder").is_dir() and not overwrite:
        raise ValueError(f"--into_pipeline: {pipeline / 'video_encoder'} exists; pass --overwrite to replace it")


# ----------------------------------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    output_dir = Path(args.output_dir)
    accelerator = make_accelerator(args)
    set_seed(args.seed)
    tower = initial_tower(args).float().train()
    crop = default_crop(args)
    if args.into_pipeline:
        check_pipeline_target(Path(args.into_pipeline), tower.config.embed_dim, crop, args.overwrite)

    # 1. The clips (decoded once), those long enough for every offset, the held-out ones
    window_frames = SEGMENT_FRAMES + SEGMENT_STRIDE * (args.window_segments - 1)
    rows = manifest_rows(Path(args.train_data), args.video_key, args.audio_key)
    clips = [load_clip(video, audio, tower.config.image_size, crop) for _, video, audio in rows]
    shift_frames = max(math.ceil(abs(s) / SAMPLES_PER_FRAME) for s in args.offset_samples)
    long_enough = [clip for clip in clips if len(clip[0]) >= window_frames + shift_frames]
    if args.holdout >= len(long_enough):
        raise ValueError(
            f"--holdout {args.holdout} leaves no training clip: {len(long_enough)} of {len(clips)} clips hold a "
            f"{window_frames / FPS:g} s window shifted by up to {shift_frames / FPS:g} s"
        )
    pairs = {
        "holdout": SyncPairs(long_enough[: args.holdout], window_frames, args.offset_samples, crop),
        "train": SyncPairs(long_enough[args.holdout :], window_frames, args.offset_samples, crop),
    }
    classes = len(args.offset_samples)
    classifier = SyncClassifier(
        video_dim=tower.config.embed_dim,
        offset_frames=args.offset_frames,
        num_segments=args.window_segments,
        width=args.classifier_width,
    )
    objective = SyncObjective(tower, classifier)
    device = accelerator.device
    score_args = (args.holdout_windows, args.seed, device, args.train_batch_size)
    metrics = {
        "offsets_seconds": [s / SAMPLE_RATE for s in args.offset_samples],
        "window_seconds": window_frames / FPS,
        "crop": crop,
        "clips": {
            "train": len(pairs["train"].clips),
            "holdout": args.holdout,
            "too_short": len(clips) - len(long_enough),
        },
        "chance": chance(classes),
        "holdout_at_start": score(objective.to(device), pairs["holdout"], *score_args),
    }

    # 2. Data, optimiser; resume and train
    sampler = EpochSampler(
        len(pairs["train"].clips), args.seed, global_batch_size=args.train_batch_size * accelerator.num_processes
    )
    dataset = PairDataset(pairs["train"], args.seed, sampler)
    dataloader = torch.utils.data.DataLoader(dataset, batch_size=args.train_batch_size, sampler=sampler)
    optimizer = torch.optim.AdamW(objective.parameters(), lr=args.learning_rate, weight_decay=args.adam_weight_decay)
    lr_scheduler = make_lr_scheduler(args, optimizer, accelerator.num_processes)
    objective, optimizer, dataloader, lr_scheduler = accelerator.prepare(objective, optimizer, dataloader, lr_scheduler)
    last = {}

    def compute_loss(batch: dict, epoch: int) -> torch.Tensor:
        loss, logits = objective(batch["pixels"], batch["wave"], batch["label"])
        last.update(loss=loss.detach(), correct=(logits.argmax(-1) == batch["label"]).float().mean())
        return loss

    def step_record(epoch: int) -> dict:
        """The last micro-batch's loss and accuracy (the mean over processes), the learning rate and the epoch."""
        loss, accuracy = map(float, accelerator.reduce(torch.stack([last["loss"], last["correct"]]), reduction="mean"))
        return {"loss": loss, "accuracy": accuracy, "lr": lr_scheduler.get_last_lr()[0], "epoch": epoch}

    global_step = train_loop(
        accelerator,
        args,
        objective,
        optimizer,
        dataloader,
        lr_scheduler,
        sampler,
        project_name="cinedub-sync-encoder",
        compute_loss=compute_loss,
        metrics=step_record,
    )

    # 3. The tower folder (and its classifier beside), held-out figures, model card; then into the pipeline
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        trained = accelerator.unwrap_model(objective)
        metrics["holdout"] = score(trained, pairs["holdout"], *score_args)
        metrics["train_sample"] = score(
            trained,
            SyncPairs(pairs["train"].clips[: args.holdout], window_frames, args.offset_samples, crop),
            *score_args,
        )
        trained.tower.save_pretrained(str(output_dir))
        trained.classifier.save_pretrained(str(output_dir / "sync_classifier"))
        (output_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
        start, end, level = metrics["holdout_at_start"], metrics["holdout"], metrics["chance"]
        results = {
            "held-out offset accuracy (top-1) at the start": round(start["top1"], 4),
            "held-out offset accuracy (top-1)": round(end["top1"], 4),
            "held-out offset accuracy (within one class)": round(end["within_one"], 4),
            "chance (top-1 / within one class)": f"{level['top1']:.4f} / {level['within_one']:.4f}",
        }
        hyperparameters = {k: v for k, v in vars(args).items() if isinstance(v, int | float | str | bool | type(None))}
        (output_dir / "README.md").write_text(
            sync_encoder_model_card(
                base_model=args.pretrained_model_name_or_path,
                hyperparameters=hyperparameters,
                num_train_clips=len(pairs["train"].clips),
                num_steps=global_step,
                results=results,
            )
        )
        accelerator.print(
            f"held-out offset accuracy over {end['windows']} windows of {args.holdout} clips ({classes} offsets): "
            f"top-1 {start['top1']:.3f} at the start, {end['top1']:.3f} after training (chance {level['top1']:.3f}); "
            f"within one class {start['within_one']:.3f} -> {end['within_one']:.3f} (chance {level['within_one']:.3f})"
        )
        if args.into_pipeline:
            entry = ["cinedub_diffusers.models.synchformer", SynchformerVisionModel.__name__]
            place_into_pipeline(output_dir, Path(args.into_pipeline), "video_encoder", {"video_encoder": entry})
    accelerator.end_training()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_script(main))
