#!/usr/bin/env python
"""Wall time per second of video and peak RSS of `cinedub dub --model tiny-random` on long 720p clips.

    python -m benchmarks.longform [--seconds 10,20,40,80] [--steps 25] [--repeats 1] [--window-batch 1]
                                  [--json results.json]

Clips (1280x720, 25 fps, H.264 `ultrafast`, video only) are written once with PyAV into `--clips-dir` (the scene of
`benchmarks.dub_memory`), each with a subtitle file: a line every 3 s, two speakers taking turns, so every window
has speech and the speakers' voices carry over. Each run is one
`python -m cinedub_diffusers.cli dub CLIP --transcript-file CLIP.srt --model tiny-random --steps N` in its own process;
its peak RSS is `ru_maxrss` from `os.wait4` on it, its time the wall clock around it (interpreter start and model
build included), and the time over the windows from its "Windows" progress bar's first line to its end (decoding,
encoders, sampling, joining and muxing: what grows with the video). Times are the fastest of `--repeats` runs (on a
shared machine others only ever slow a run down), the peak RSS the largest. The goals of issue 14: wall time per
second of video constant within 15% from 20 s to 80 s, and the 80 s clip's peak RSS within 1.3x of the 20 s clip's.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .dub_memory import make_clip  # the same 720p scene
from .utils import machine, markdown_table, run_measured


def subtitles(seconds: float) -> str:
    """A cue every 3 s (2 s long), ANNA and MARK taking turns."""
    cues, t, k = [], 0.5, 0
    while t + 2 <= seconds:
        start, end = (
            f"{int(x // 3600):02d}:{int(x // 60 % 60):02d}:{int(x % 60):02d},{int(x * 1000 % 1000):03d}"
            for x in (t, t + 2)
        )
        cues.append(f"{k + 1}\n{start} --> {end}\n{'ANNA' if k % 2 == 0 else 'MARK'}: Line number {k + 1}, said.\n")
        t, k = t + 3, k + 1
    return "\n".join(cues)


def run(clip: Path, srt: Path, steps: int, window_batch: int) -> tuple[float, float, float, int]:
    """One `cinedub dub` in a fresh process: (peak RSS MB, wall seconds, seconds from its "Windows" progress bar's
    first line, i.e. once the model is built, to its end, and the number of windows)."""
    with tempfile.TemporaryDirectory(prefix="longform_out_") as out:
        command = [
            sys.executable,
            "-m",
            "cinedub_diffusers.cli",
            "dub",
            str(clip),
            "--transcript-file",
            str(srt),
            "--model",
            "tiny-random",
            "--steps",
            str(steps),
            "--window-batch",
            str(window_batch),
            "--out",
            out,
            "--overwrite",
        ]
        windows_from = []

        def watch(_pid: int) -> None:
            if not windows_from and b"Windows" in Path(log.name).read_bytes():
                windows_from.append(time.perf_counter())

        with open(Path(out) / "stderr.log", "w+b") as log:  # a file, not a pipe: progress bars cannot stall the run
            done = run_measured(command, watch, stdout=subprocess.DEVNULL, stderr=log)
            end = time.perf_counter()
            log.seek(0)
            text = log.read().decode(errors="replace")
            bars = re.findall(r"Windows: 100%[^\n\r]*?\| (\d+)/\1", text)
            if done.returncode or not windows_from or not bars:
                raise RuntimeError(f"{' '.join(command)} failed:\n{text[-2000:]}")
    return done.peak_rss_mb, done.wall_s, end - windows_from[0], int(bars[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", default="10,20,40,80", help="clip lengths, comma-separated")
    parser.add_argument("--steps", type=int, default=25, help="denoising steps per window")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--window-batch", type=int, default=1)
    parser.add_argument("--clips-dir", type=Path, default=Path(tempfile.gettempdir()) / "cinedub_longform_clips")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args()
    args.clips_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for seconds in [float(s) for s in args.seconds.split(",")]:
        clip = make_clip(args.clips_dir / f"720p_{seconds:g}s.mp4", 1280, 720, 25, seconds)
        srt = clip.with_suffix(".srt")
        srt.write_text(subtitles(seconds))
        runs = [run(clip, srt, args.steps, args.window_batch) for _ in range(args.repeats)]
        # the machine may be shared: a run is only ever slowed by others, so the fastest is the cost; memory, the most
        peak, wall, dubbing = max(r[0] for r in runs), min(r[1] for r in runs), min(r[2] for r in runs)
        rows.append(
            {
                "seconds": seconds,
                "windows": runs[0][3],
                "peak_rss_mb": peak,
                "wall_s": wall,
                "wall_per_video_s": wall / seconds,
                "windows_s": dubbing,
                "windows_per_video_s": dubbing / seconds,
                "runs": runs,
            }
        )
        print(
            f"  {seconds:g} s: {wall:.1f} s wall ({dubbing:.1f} s over the windows), {peak:.0f} MB",
            file=sys.stderr,
            flush=True,
        )
    ref = next((r for r in rows if r["seconds"] == 20), rows[0])
    print(
        f"`cinedub dub --model tiny-random --steps {args.steps} --window-batch {args.window_batch}`, 720p25, "
        f"{machine()}, times the fastest of {args.repeats} runs, peak RSS the largest\n"
    )
    vs = f"vs {ref['seconds']:g} s"
    columns = ["clip s", "windows", "wall s", "wall s / video s", vs, "windows s / video s", vs, "peak RSS MB", vs]
    cells = [
        [
            f"{r['seconds']:g}",
            r["windows"],
            f"{r['wall_s']:.1f}",
            f"{r['wall_per_video_s']:.2f}",
            f"{r['wall_per_video_s'] / ref['wall_per_video_s']:.2f}x",
            f"{r['windows_per_video_s']:.2f}",
            f"{r['windows_per_video_s'] / ref['windows_per_video_s']:.2f}x",
            f"{r['peak_rss_mb']:.0f}",
            f"{r['peak_rss_mb'] / ref['peak_rss_mb']:.2f}x",
        ]
        for r in rows
    ]
    print(markdown_table(columns, cells))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
