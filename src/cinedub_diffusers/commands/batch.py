"""`cinedub batch REQUESTS.jsonl`: the released request rows, checked first, dubbed with one model load."""

from __future__ import annotations

import argparse
import sys

from ._shared import check_encoders, feature_options, generation_options, lora_specs, quiet_warnings, write_outputs

EXIT_CODES = (
    "exit status: 0 every row dubbed (or already done with --resume); 1 nothing ran (requests file, --out or "
    "--model unusable); 2 some rows failed (their errors are in results.jsonl), or a bad command line (usage); "
    "130 interrupted (the rows done are in results.jsonl: rerun with --resume)"
)


def register(commands) -> None:
    """Add `batch` to the `cinedub` subcommand parsers."""
    parser = commands.add_parser(
        "batch",
        parents=[generation_options()],
        help="dub every row of a released-format REQUESTS.jsonl, with a results.jsonl of statuses",
        description="Rows use the released inference schema unchanged: video_path, trans_cap ('none_speech' or a "
        "<S>...<E> transcript), text_prompt ('clean speech' or a caption), optional ref_wav (path, [paths] or "
        "[[path, start_s, end_s]]), id, dur, task, clip_feature / sync_feature (.npy, optionally [path, ranges]). "
        "Every row is checked before the model loads; a bad row is reported (with its line and id) in results.jsonl "
        "and skipped, the others still run. results.jsonl grows row by row, so an interrupted batch keeps what is "
        "done. Outputs are named by the row's id, else line<N>-<video stem>.",
        epilog=EXIT_CODES,
    )
    parser.add_argument(
        "requests",
        help="REQUESTS.jsonl (relative paths are resolved from its folder, else from the current folder, as the "
        "released examples name them from their repository's root)",
    )
    parser.add_argument("--out", required=True, help="output folder: <id>.wav, <id>.dubbed.mp4, results.jsonl")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs and results.jsonl")
    parser.add_argument(
        "--resume", action="store_true", help="continue an earlier run: skip the rows results.jsonl has as done"
    )
    parser.set_defaults(func=run)


def _ref_entries(ref, base) -> list:
    """A row's `ref_wav` as a list of paths / (path, start_s, end_s), resolved like the row's other paths."""
    from ..validation import _is_ref_entry, resolve_path

    def resolve(entry):
        if isinstance(entry, str):
            return str(resolve_path(entry, base, "ref_wav"))
        return (str(resolve_path(entry[0], base, "ref_wav")), entry[1], entry[2])

    return [resolve(e) for e in ([ref] if isinstance(ref, str) or _is_ref_entry(ref) else ref)]


def _feature_source(value, video_path: str):
    """(kind, path-or-value, ranges) of a row's clip/sync feature: 'npy', 'video' (extract online from the video the
    released way, `feature` defaulting to the video's own path), or (None, None, None) when absent."""
    from pathlib import Path

    from ..validation import VIDEO_SUFFIXES

    if value is None or value == "":
        return None, None, None
    path, ranges = (value, None) if not isinstance(value, list) or len(value) != 2 else (value[0], value[1])
    if isinstance(path, str) and (path == video_path or Path(path).suffix.lower() in VIDEO_SUFFIXES):
        return "video", path, ranges
    return "npy", value, None


def _plan_row(line: str, number: int, base, out_dir, info, args, seen: dict, done: dict, result: dict) -> dict:
    """Check one request line without the model; fill `result` (id, task) as it goes. Raises on a bad row.

    `seen`: output names so far (name -> line); `done`: rows an earlier run completed (--resume), not checked again.
    """
    import json

    from ..transcript import is_no_sound_prompt, is_no_transcript
    from ..validation import (
        CLIP_RATE,
        SYNC_RATE,
        check_duration,
        check_features,
        check_reference_audio,
        check_video,
        output_name,
        resolve_path,
        row_duration,
        validate_request,
    )

    try:
        row = json.loads(line)
    except json.JSONDecodeError as error:
        raise ValueError(f"not valid JSON ({error.msg} at column {error.colno})") from None
    if isinstance(row, dict) and "id" in row:
        result["id"] = row["id"]
    task = validate_request(row, row.get("task"))
    name = output_name(row, number)
    result.update(id=name, task=task)
    if name in seen:
        raise ValueError(f"line {seen[name]} has the same id {name!r}: ids name the outputs, so they must be unique")
    seen[name] = number
    plan = {"name": name, "task": task, "warnings": [], "masks": {}}
    if name in done:
        return plan
    plan["wav"], plan["mp4"] = out_dir / f"{name}.wav", out_dir / f"{name}.dubbed.mp4"
    if (plan["wav"].exists() or plan["mp4"].exists()) and not args.overwrite:
        raise ValueError(
            f"{plan['wav'].name} exists in {out_dir}; pass --overwrite to replace it (or --resume to keep "
            "the rows results.jsonl has as done)"
        )
    feature = row.get("feature") or {}
    if not isinstance(feature, dict):
        raise ValueError(f"`feature` must be an object {{clip, sync}}, got {feature!r}")
    sources = {
        kind: _feature_source(row.get(f"{kind}_feature") or feature.get(kind), row["video_path"])
        for kind in ("clip", "sync")
    }
    npy = [kind for kind, (source, _, _) in sources.items() if source == "npy"]
    if len(npy) == 1:
        raise ValueError(
            f"the row gives a .npy {npy[0]}_feature but no .npy for the other: give both, or neither "
            "to encode the video"
        )
    has_transcript = not is_no_transcript(row.get("trans_cap"))
    has_prompt = not is_no_sound_prompt(row.get("text_prompt"))
    check_encoders(info, has_transcript, has_prompt, not npy, "")
    plan["clip"] = plan["sync"] = None
    if npy:
        plan["clip"] = check_features(sources["clip"][1], base, CLIP_RATE, info.clip_embed_dim, "clip_feature", "CLIP")
        plan["sync"] = check_features(
            sources["sync"][1], base, SYNC_RATE, info.sync_embed_dim, "sync_feature", "Synchformer"
        )
    else:
        plan["masks"] = {kind: ranges for kind, (_, _, ranges) in sources.items() if ranges}
    try:
        plan["video"] = resolve_path(row["video_path"], base, "video_path")
    except FileNotFoundError:
        if not npy:
            raise
        plan["video"] = None  # features alone: the wav, but no dubbed copy
    clip_info = check_video(plan["video"], "video_path") if plan["video"] is not None else None
    if plan["video"] is not None:  # the dubbed copy's container, from the video, before the model loads
        from ..media import choose_dub_container

        plan["mp4"] = plan["mp4"].with_suffix(f".{choose_dub_container(plan['video'], args.container)}")
        if plan["mp4"].exists() and not args.overwrite:
            raise ValueError(f"{plan['mp4'].name} exists in {out_dir}; pass --overwrite to replace it")
    duration = row_duration(row)
    plan["duration"] = duration if duration is not None or npy else None  # None: the pipeline reads the video's
    measured = duration if duration is not None else clip_info.duration if clip_info else info.window_seconds
    if measured is not None:
        fps = clip_info.fps if clip_info else 25.0
        check_duration(measured, fps, info.window_seconds, "dur" if duration is not None else "video_path", not npy)
    for kind in ("clip", "sync") if npy and measured is not None else ():
        if abs(plan[kind].seconds - measured) > 0.5:
            plan["warnings"].append(
                f"{kind}_feature: {plan[kind].path} covers {plan[kind].seconds:.2f} s of a {measured:.2f} s clip"
            )
    plan["reference"] = None
    ref = row.get("ref_wav")
    if ref:
        used, warnings = check_reference_audio(_ref_entries(ref, base), "ref_wav")
        plan["warnings"] += warnings
        single = isinstance(ref, str) or (len(used) == 1 and task == "v2s")
        plan["reference"] = used[0] if single else used
    plan["transcript"] = row["trans_cap"] if has_transcript else None
    plan["prompt"] = row["text_prompt"] if has_prompt else None
    return plan


def _done_rows(results_path) -> dict:
    """The rows an earlier run of this --out completed: name -> its results.jsonl record (with its outputs there)."""
    import json

    done = {}
    if not results_path.is_file():
        return done
    for line in results_path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by a killed run
            continue
        if record.get("status") == "ok" and (results_path.parent / record.get("wav", "")).is_file():
            done[str(record["id"])] = record
    return done


def _run_row(pipe, plan: dict, args) -> dict:
    """Dub one planned row; its outputs are written both or neither."""
    import torch

    clip_embeds = sync_embeds = None
    if plan["clip"] is not None:
        clip_embeds, sync_embeds = [plan["clip"].load()], [plan["sync"].load()]
    elif plan["masks"]:  # released `[video, ranges]`: encode the frames, then mask those ranges
        from ..models.transformers.conditioning_cinedub import zero_time_ranges
        from ..validation import snap_mask_ranges

        clip_embeds, sync_embeds = pipe.encode_video(
            [str(plan["video"])], pipe._execution_device, crop=args.crop, **feature_options(args, prefix="")
        )
        for kind, embeds, rate in (("clip", clip_embeds, 8), ("sync", sync_embeds, 24)):
            if kind in plan["masks"]:
                embeds[0] = zero_time_ranges(embeds[0], snap_mask_ranges(plan["masks"][kind]), rate)
    with quiet_warnings(args.model):
        out = pipe(
            video=None if clip_embeds is not None else str(plan["video"]),
            clip_embeds=clip_embeds,
            sync_embeds=sync_embeds,
            transcript=plan["transcript"],
            audio_prompt=plan["prompt"],
            reference_audio=plan["reference"],
            task=plan["task"],
            duration=plan["duration"],
            num_inference_steps=args.steps,
            guidance_scale=args.guidance,
            crop=args.crop,
            generator=torch.Generator().manual_seed(args.seed),
            **feature_options(args),
        )
    write_outputs(plan["video"], out.audios[0][0], out.sample_rate, plan["wav"], plan["mp4"], plan["duration"])
    result = {"status": "ok", "wav": plan["wav"].name}
    if plan["video"] is not None:
        result["mp4"] = plan["mp4"].name
    return result


def run(args: argparse.Namespace) -> int:
    """`cinedub batch`: check the run and every row, then load the model once and dub the rows in order."""
    import json
    from pathlib import Path

    from tqdm.auto import tqdm

    from .._files import check_writable_folder, write_atomic
    from ..validation import model_info

    # 1. The run as a whole: requests file, --out, model, device
    requests, out_dir = Path(args.requests), Path(args.out)
    results_path = out_dir / "results.jsonl"
    if args.resume and args.overwrite:
        print("error: --resume keeps the rows done, --overwrite redoes them: pass one of the two", file=sys.stderr)
        return 2
    try:
        if not requests.is_file():
            raise FileNotFoundError(f"REQUESTS: no such file: {requests}")
        try:
            lines = requests.read_text().splitlines()
        except UnicodeDecodeError:
            raise ValueError(f"REQUESTS: {requests} is not a UTF-8 text file") from None
        if out_dir.exists() and not out_dir.is_dir():
            raise ValueError(f"--out: {out_dir} exists and is not a folder")
        check_writable_folder(out_dir, "--out")
        if args.feature_cache is not None:
            check_writable_folder(Path(args.feature_cache), "--feature-cache")
        if results_path.exists() and not (args.overwrite or args.resume):
            raise ValueError(
                f"{results_path} exists from an earlier run; pass --resume to continue it or --overwrite to start again"
            )
        info = model_info(args.model)
        loras = lora_specs(args)
        from ..utils.torch_utils import check_device

        check_device(args.device)
    except (ValueError, FileNotFoundError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1

    # 2. Every row, before the model loads
    done = _done_rows(results_path) if args.resume else {}
    base, seen, entries, skipped = requests.parent, {}, [], 0
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        result = {"line": number}
        try:
            plan = _plan_row(line, number, base, out_dir, info, args, seen, done, result)
        except Exception as error:  # noqa: BLE001 - a bad row is reported and skipped
            message = (
                str(error) if isinstance(error, ValueError | FileNotFoundError) else f"{type(error).__name__}: {error}"
            )
            result.update(status="error", error=message)
            print(f"error: {_row_label(result)}: {message}", file=sys.stderr)
            entries.append((result, None))
            continue
        if plan["name"] in done:
            skipped += 1
            continue
        for warning in plan["warnings"]:
            print(f"warning: {_row_label(result)}: {warning}", file=sys.stderr)
        if plan["warnings"]:
            result["warnings"] = plan["warnings"]
        entries.append((result, plan))
    runnable = sum(plan is not None for _, plan in entries)

    # 3. The model, then the rows in order; results.jsonl grows a line per row
    pipe = None
    if runnable:
        try:
            from ..pipelines.loading import load_pipeline

            pipe = load_pipeline(args.model, args.device, args.dtype, loras)
        except (ValueError, FileNotFoundError, RuntimeError, OSError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 1
        pipe.set_progress_bar_config(disable=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    kept = "".join(json.dumps(record) + "\n" for record in done.values())
    write_atomic(results_path, lambda tmp: tmp.write_text(kept))  # --resume keeps the rows done, --overwrite none
    failed = dubbed = 0
    try:
        with (
            open(results_path, "a") as results,
            tqdm(total=runnable, desc="rows", unit="row", disable=not runnable) as bar,
        ):
            for result, plan in entries:
                if plan is not None:
                    try:
                        result.update(_run_row(pipe, plan, args))
                        dubbed += 1
                    except Exception as error:  # noqa: BLE001 - a failing row is reported and the others still run
                        result.update(status="error", error=f"{type(error).__name__}: {error}")
                        tqdm.write(f"error: {_row_label(result)}: {result['error']}", file=sys.stderr)
                    bar.update()
                failed += result["status"] != "ok"
                results.write(json.dumps(result) + "\n")
                results.flush()
    except KeyboardInterrupt:
        print(
            f"\ninterrupted: {dubbed} of {runnable} rows dubbed this run; results in {results_path} (rerun with "
            "--resume to go on)",
            file=sys.stderr,
        )
        return 130
    total = len(entries) + skipped
    before = f" ({skipped} done before)" if skipped else ""
    print(f"{dubbed + skipped} of {total} rows dubbed{before}; results in {results_path}")
    return 0 if not failed else 2


def _row_label(result: dict) -> str:
    return f"line {result['line']}" + (f" (id {result['id']})" if result.get("id") is not None else "")
