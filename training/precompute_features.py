# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""Encode a training manifest once with the pipeline's own encoders, into safetensors shards and a JSONL index.

    python training/precompute_features.py --manifest M.jsonl --pretrained_model_name_or_path PIPE --output_dir FEATS
    accelerate launch training/precompute_features.py ...      # data parallel: each process encodes its shards

Rows: the released inference schema (`video_path`, `trans_cap`, `text_prompt`, `ref_wav`, `dur`) plus the target
`wav` (CineDub-Synth's `mix_wav` counts as one) and optional stems `speech_wav` / `sfx_wav`; relative paths are
read from the manifest's folder. A row without `video_path` (an audio-only recording) needs `dur`: its visual
features are all-zero frames, i.e. the learned mask tokens.

Per row it stores the Synchformer and CLIP features, the T5Gemma and flan-T5 states of its real tokens, the VAE
posteriors (mean, std) of the wav, each stem and synthetic speech + effects mixtures at `--mix_snr_db_grid` (the
VAE is not linear, so mixtures are mixed as waveforms and encoded: one more VAE encode per ratio per row), the
packed reference voice and its posterior, and the row's metadata; with timed `words` (CineDub-Synth's), the tokens of
each word and its times (`transcript_word_spans`, for `train_cinedub.py --alignment_loss_weight`).
A single-speaker row without `ref_wav` whose speaker (`speaker`, or CineDub-Synth's `speakers`) has another row takes
the first 3 s of that row's speech as its reference (voice cloning by infilling from another utterance).

Rows are cut into chunks of `--rows_per_shard`; chunk k is `shard-<k>.safetensors`, written atomically, and its
rows' metadata (failed rows with their reason) is in the shard's header. A re-run skips finished shards; the main
process then writes `index.jsonl` from all shard headers.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import torch
from accelerate import Accelerator
from safetensors import safe_open
from safetensors.torch import save_file
from tqdm.auto import tqdm

from cinedub_diffusers.media import load_audio, probed_duration
from cinedub_diffusers.pipelines.loading import load_pipeline
from cinedub_diffusers.reference_audio import pack_multi, pack_single
from cinedub_diffusers.training_utils import INDEX_NAME, SILENCE_PEAK, mix_at_snr, word_token_spans
from cinedub_diffusers.transcript import BundledTranscript, is_no_sound_prompt, is_no_transcript
from cinedub_diffusers.utils.import_utils import run_script
from cinedub_diffusers.validation import resolve_path
from cinedub_diffusers.video_processor import SEGMENT_FRAMES, SEGMENT_STRIDE

STEMS = {"wav": ("wav", "mix_wav"), "speech": ("speech_wav",), "sfx": ("sfx_wav",)}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--manifest", required=True, help="JSONL of training rows (see above)")
    parser.add_argument(
        "--pretrained_model_name_or_path", required=True, help="pipeline folder whose encoders to use, or tiny-random"
    )
    parser.add_argument("--output_dir", required=True, help="folder for the shards and index.jsonl")
    parser.add_argument("--rows_per_shard", type=int, default=64, help="rows per shard (the unit of resuming)")
    parser.add_argument(
        "--mix_snr_db_grid",
        default="-5,0,5,10",
        help="speech-to-effects ratios (dB) of the synthetic mixtures stored per row with both stems; '' for none",
    )
    args = parser.parse_args(argv)
    if args.rows_per_shard < 1:
        parser.error("--rows_per_shard must be at least 1")
    try:
        args.mix_snr_db_grid = [float(v) for v in args.mix_snr_db_grid.split(",") if v.strip()]
    except ValueError:
        parser.error(f"--mix_snr_db_grid: expected numbers separated by commas, got {args.mix_snr_db_grid!r}")
    return args


def read_manifest(path: Path) -> list[dict]:
    """The manifest's rows, each with its line number (`row`) and a unique `id`."""
    if not path.is_file():
        raise FileNotFoundError(f"--manifest: no such file: {path}")
    rows, seen = [], set()
    for line_number, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as error:
            row = {"_error": f"line {line_number + 1} is not JSON: {error}"}
        if not isinstance(row, dict):
            row = {"_error": f"line {line_number + 1} is not a JSON object"}
        name = str(row.get("id") or f"row{line_number:06d}").replace("/", "_")
        if name in seen:
            name = f"{name}-{line_number}"
        seen.add(name)
        rows.append({**row, "id": name, "row": len(rows)})
    return rows


def _is_cut(value) -> bool:
    return isinstance(value, list | tuple) and len(value) == 3 and isinstance(value[1], int | float)


def speaker_of(row: dict) -> str | None:
    """The one speaker of a row (`speaker`, or a single entry of CineDub-Synth's `speakers`), else None."""
    if isinstance(row.get("speaker"), str):
        return row["speaker"]
    speakers = row.get("speakers")
    if isinstance(speakers, list) and len(speakers) == 1 and isinstance(speakers[0], dict):
        return speakers[0].get("id")
    return None


def add_reference_cuts(rows: list[dict], seconds: float = 3.0) -> None:
    """Give each single-speaker row without `ref_wav` a reference cut from another row of the same speaker: the
    first `seconds` of that row's speech stem (else its wav), as `_reference_cut` = [path, 0, seconds]."""
    by_speaker: dict[str, list[dict]] = {}
    for row in rows:
        if (speaker := speaker_of(row)) is not None:
            by_speaker.setdefault(speaker, []).append(row)
    for row in rows:
        speaker = speaker_of(row)
        if row.get("ref_wav") or speaker is None or is_no_transcript(row.get("trans_cap")):
            continue
        for other in by_speaker[speaker]:
            source = other.get("speech_wav") or other.get("wav")
            if other is not row and source:
                row["_reference_cut"] = [source, 0.0, seconds]
                break


def _posterior(pipe, audio: np.ndarray, device) -> tuple[torch.Tensor, torch.Tensor]:
    """The VAE posterior (mean, std) `[C, T]` of a mono waveform, padded to a whole number of latent frames."""
    hop = pipe.vae.hop_length  # (AutoencoderOobleck and CineDubMelAutoencoder alike)
    audio = np.pad(audio, (0, -len(audio) % hop))
    wave = torch.from_numpy(audio)[None, None].to(device, pipe.vae.dtype)
    posterior = pipe.vae.encode(wave).latent_dist
    return posterior.mean[0].float().cpu(), posterior.std[0].float().cpu()


@torch.no_grad()
def encode_row(pipe, row: dict, base: Path, snr_grid: list[float], device) -> tuple[dict[str, torch.Tensor], dict]:
    """The tensors (keys without the row prefix) and metadata of one row. Raises on a bad row."""
    if "_error" in row:
        raise ValueError(row["_error"])
    video = resolve_path(str(row["video_path"]), base, "video_path") if row.get("video_path") else None
    if video is None and not row.get("dur"):
        raise ValueError("`video_path` is required (an audio-only row needs `dur` instead)")
    trans_cap, text_prompt = row.get("trans_cap"), row.get("text_prompt")
    has_transcript, has_prompt = not is_no_transcript(trans_cap), not is_no_sound_prompt(text_prompt)
    window = int(pipe.window_seconds * pipe.sample_rate)

    waves: dict[str, np.ndarray] = {}
    for name, keys in STEMS.items():
        key = next((k for k in keys if row.get(k)), None)
        if key is not None:
            audio = load_audio(resolve_path(row[key], base, key), pipe.sample_rate, argument=key)[:window]
            if np.abs(audio).max(initial=0.0) >= SILENCE_PEAK:  # a silent stem is no target
                waves[name] = audio
    if not waves:
        raise ValueError("the row has no audible target: give `wav` (or `mix_wav`), `speech_wav` or `sfx_wav`")
    if "speech" in waves and "sfx" in waves:
        for snr in snr_grid:
            waves[f"mix_snr{snr:g}"] = mix_at_snr(waves["speech"], waves["sfx"], snr)

    tensors: dict[str, torch.Tensor] = {}
    if video is not None:
        clip_embeds, sync_embeds = pipe.encode_video([str(video)], device)
        tensors["clip_embeds"], tensors["sync_embeds"] = clip_embeds[0].cpu(), sync_embeds[0].cpu()
    else:  # audio only: all-zero frames, which the condition embedder turns into the learned mask tokens
        tensors["clip_embeds"], tensors["sync_embeds"] = masked_video_features(
            pipe.transformer.config, float(row["dur"])
        )
    if has_transcript:
        states, mask = pipe.encode_transcript([trans_cap], device)
        tensors["transcript_embeds"] = states[0, : int(mask[0].sum())].cpu()  # real tokens only
        if row.get("words") and pipe.tokenizer is not None:  # timed words (CineDub-Synth): --alignment_loss_weight
            text = str(BundledTranscript.from_value(trans_cap))
            max_length = pipe.transformer.config.transcript_max_length
            tensors["transcript_word_spans"] = word_token_spans(text, row["words"], pipe.tokenizer, max_length)
    if has_prompt:
        states, mask = pipe.encode_audio_prompt([text_prompt], device)
        tensors["audio_prompt_embeds"] = states[0, : int(mask[0].sum())].cpu()
    for name, audio in waves.items():
        tensors[f"{name}_mean"], tensors[f"{name}_std"] = _posterior(pipe, audio, device)
    reference = row.get("ref_wav") or row.get("_reference_cut")
    if reference:
        if isinstance(reference, list) and not _is_cut(reference):
            packed = pack_multi([str(resolve_path(r, base, "ref_wav")) for r in reference])
        elif _is_cut(reference):  # (another utterance of the speaker, start_s, end_s)
            packed = pack_single((str(resolve_path(reference[0], base, "ref_wav")), *reference[1:]))
        else:
            packed = pack_single(str(resolve_path(reference, base, "ref_wav")))
        tensors["reference_wave"] = torch.from_numpy(packed)
        tensors["reference_mean"], tensors["reference_std"] = _posterior(pipe, packed, device)

    duration = float(row.get("dur") or row.get("duration") or probed_duration(video, "video_path"))
    if video is None:
        duration = min(duration, len(next(iter(waves.values()))) / pipe.sample_rate)
    meta = {
        "id": row["id"],
        "row": row["row"],
        "status": "ok",
        "dur": duration,
        "has_transcript": has_transcript,
        "has_prompt": has_prompt,
        "latents": sorted(waves),
        "reference": "cut from another utterance" if row.get("_reference_cut") else bool(reference),
        "frames": int(tensors[f"{next(iter(waves))}_mean"].shape[-1]),
        **{k: row[k] for k in ("video_path", "trans_cap", "text_prompt", "task", "split") if k in row},
    }
    return tensors, meta


def masked_video_features(config, seconds: float) -> tuple[torch.Tensor, torch.Tensor]:
    """All-zero CLIP (8 per second) and Synchformer (8 tokens per 16-frame segment, stride 8, at 25 fps) features of
    a clip of `seconds`: the shapes a video of that length gives, every frame masked."""
    frames = int(seconds * 25)
    segments = max(0, (frames - SEGMENT_FRAMES) // SEGMENT_STRIDE + 1)
    return torch.zeros(int(seconds * 8), config.clip_embed_dim), torch.zeros(segments * 8, config.sync_embed_dim)


def write_shard(path: Path, tensors: dict[str, torch.Tensor], entries: list[dict]) -> None:
    """One shard, atomically: the tensors of its rows and, in the header, every row's metadata."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp), metadata={"rows": json.dumps(entries)})
    os.replace(tmp, path)


def shard_rows(path: Path) -> list[dict]:
    with safe_open(str(path), framework="pt") as shard:
        return json.loads(shard.metadata()["rows"])


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    manifest = Path(args.manifest)
    rows = read_manifest(manifest)
    add_reference_cuts(rows)
    output = Path(args.output_dir)
    output.mkdir(parents=True, exist_ok=True)
    accelerator = Accelerator()
    pipe = load_pipeline(args.pretrained_model_name_or_path, device=str(accelerator.device))
    pipe.set_progress_bar_config(disable=True)

    chunks = [rows[i : i + args.rows_per_shard] for i in range(0, len(rows), args.rows_per_shard)]
    names = [f"shard-{k:05d}.safetensors" for k in range(len(chunks))]
    mine = [k for k in range(len(chunks)) if k % accelerator.num_processes == accelerator.process_index]
    todo = [k for k in mine if not (output / names[k]).is_file()]
    bar = tqdm(total=sum(len(chunks[k]) for k in todo), desc="rows", disable=not accelerator.is_local_main_process)
    for k in todo:
        tensors, entries = {}, []
        for row in chunks[k]:
            try:
                row_tensors, meta = encode_row(pipe, row, manifest.parent, args.mix_snr_db_grid, accelerator.device)
            except Exception as error:  # a bad row is reported in the index and skipped, never fatal
                entries.append({"id": row["id"], "row": row["row"], "status": "failed", "reason": f"{error}"})
            else:
                tensors.update({f"{row['id']}/{key}": value for key, value in row_tensors.items()})
                entries.append({**meta, "keys": [f"{row['id']}/{key}" for key in row_tensors]})
            bar.update()
        for entry in entries:
            entry["shard"] = names[k]
        write_shard(output / names[k], tensors, entries)
    bar.close()

    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        index = [entry for name in names for entry in shard_rows(output / name)]
        tmp = output / f".{INDEX_NAME}.tmp"
        tmp.write_text("".join(json.dumps(entry) + "\n" for entry in index))
        os.replace(tmp, output / INDEX_NAME)
        failed = [entry for entry in index if entry["status"] != "ok"]
        print(f"{len(index) - len(failed)} rows encoded, {len(failed)} failed -> {output / INDEX_NAME}")
        for entry in failed:
            print(f"  failed {entry['id']}: {entry['reason']}")
    accelerator.end_training()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_script(main))
