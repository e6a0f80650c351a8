#!/usr/bin/env python
"""Peak RSS and wall time of `cinedub dub --model tiny-random` on 10 s clips at 360p, 720p, 1080p, 1080p60 and 4K.

    python -m benchmarks.dub_memory [--repeats 3] [--sizes 360p,720p,1080p,1080p60,4k] [--baseline 0f19316]
                                    [--json results.json]

Clips are written once with PyAV (libx264 `ultrafast`, yuv420p, CRF 23, video only) into `--clips-dir` (default: a
folder in the system temp dir, kept between runs): a scrolling block texture over moving gradients, the same scene at
every size, so the bit rate grows with the resolution as it does for real footage. Each run is one
`python -m cinedub_diffusers.cli dub CLIP --model tiny-random --transcript ... --steps 2 --out TMP --overwrite` in its
own process; its peak RSS is `ru_maxrss` from `os.wait4` on that process (it and any children it waited for, nothing
else), its time the wall clock around it. Medians over `--repeats`. The goal of the issue: 4K within 1.3x of 360p.

`--baseline REV` also runs the code of git revision REV (`git archive REV`, run with `PYTHONPATH=EXPORT/src` on the
packages installed today; or a folder holding `src/cinedub_diffusers`, a patched copy say) on the same clips, and
prints its table and the baseline/current ratios. Its 4K clip is capped at `--baseline-4k-seconds` (default 4 s: the
code before the fix, 0f19316, needs about 3.2 GB a second of 4K); the current code runs that clip too, as an extra
row. `--current` picks the measured code the same way (default: the working tree, i.e. the installed editable
package). A run whose process tree passes `--max-rss-gb` is killed and reported as such (the machine is shared).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import av
import numpy as np

from .utils import REPO, machine, markdown_table, run_measured, source_env, timed

SIZES: dict[str, tuple[int, int, int]] = {  # name: width, height, fps
    "360p": (640, 360, 25),
    "720p": (1280, 720, 25),
    "1080p": (1920, 1080, 25),
    "1080p60": (1920, 1080, 60),
    "4k": (3840, 2160, 25),
}
TRANSCRIPT = "A man says: <S>Hi.<E>"
REFERENCE = "360p"


@dataclass
class Row:
    """One clip's medians."""

    size: str
    width: int
    height: int
    fps: int
    seconds: float
    peak_rss_mb: float | None  # None: killed above --max-rss-gb, or failed
    wall_s: float | None
    runs: list[float]  # peak RSS of each run, MB
    note: str = ""


def make_clip(path: Path, width: int, height: int, fps: int, seconds: float) -> Path:
    """Write a `seconds` long H.264 clip: a block texture scrolling over moving luma and chroma gradients."""
    if path.exists():
        return path
    rng = np.random.default_rng(0)
    block = max(2, height // 180)  # the same texture in scene units at every size
    margin = height  # room to scroll
    cells = rng.integers(0, 96, ((height + margin) // block + 1, (width + margin) // block + 1), dtype=np.uint8)
    texture = np.repeat(np.repeat(cells, block, 0), block, 1)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    ys, xs = y[::2, ::2], x[::2, ::2]
    tmp = path.with_suffix(".part.mp4")
    with av.open(str(tmp), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.options = {"preset": "ultrafast", "crf": "23"}
        for i in range(int(round(seconds * fps))):
            t = i / fps
            dy, dx = int(margin * 0.3 * (1 + np.sin(t))) // 2, int(margin * 0.08 * t * 2) % margin
            luma = texture[dy : dy + height, dx : dx + width].astype(np.float32)
            luma += 80 + 60 * np.sin(2 * np.pi * (x / width + y / height * 0.5 - 0.2 * t))
            u = 128 + 50 * np.sin(2 * np.pi * (xs / width - 0.15 * t))
            v = 128 + 50 * np.cos(2 * np.pi * (ys / height + 0.1 * t))
            planes = np.concatenate([luma, u.reshape(height // 4, width), v.reshape(height // 4, width)])
            frame = av.VideoFrame.from_ndarray(np.clip(planes, 0, 255).astype(np.uint8), format="yuv420p")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    tmp.rename(path)
    return path


def _tree_rss_mb(pid: int) -> float:
    """Resident MB of `pid` and its descendants, from /proc (0 where it is gone)."""
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/statm") as f:
                total += int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
            with open(f"/proc/{p}/task/{p}/children") as f:
                todo += [int(c) for c in f.read().split()]
        except (OSError, ValueError):
            pass
    return total


def run_once(clip: Path, out: Path, env: dict[str, str], max_rss_mb: float, steps: int) -> tuple[float | None, float]:
    """One `cinedub dub` in a fresh process: (peak RSS MB, or None if killed for memory, wall seconds)."""
    command = [
        sys.executable,
        "-m",
        "cinedub_diffusers.cli",
        "dub",
        str(clip),
        "--model",
        "tiny-random",
        "--transcript",
        TRANSCRIPT,
        "--steps",
        str(steps),
        "--out",
        str(out),
        "--overwrite",
    ]
    killed = []

    def kill_above_limit(pid: int) -> None:
        if not killed and _tree_rss_mb(pid) > max_rss_mb:
            os.killpg(pid, signal.SIGKILL)
            killed.append(pid)

    with open(out / "stderr.log", "w+b") as log:  # a file, not a pipe: progress bars cannot fill it and stall the run
        run = run_measured(
            command, kill_above_limit, cwd=out, env=env, stdout=subprocess.DEVNULL, stderr=log, start_new_session=True
        )
        log.seek(0)
        stderr = log.read().decode(errors="replace")
    if killed:
        return None, run.wall_s
    if run.returncode:
        raise RuntimeError(f"{' '.join(command)} failed ({run.returncode}):\n{stderr[-2000:]}")
    return run.peak_rss_mb, run.wall_s


def measure(
    names: list[str],
    clips: dict[str, Path],
    env: dict[str, str],
    repeats: int,
    max_rss_mb: float,
    steps: int,
    caps: dict[str, float],
    label: str,
) -> list[Row]:
    """Median peak RSS and wall time of each clip, `repeats` runs each (a run killed for memory ends that clip)."""
    rows = []
    for name in names:
        width, height, fps = SIZES[name]
        seconds = caps.get(name, 10.0)
        peaks, walls, note = [], [], ""
        for _ in range(repeats):
            with tempfile.TemporaryDirectory(prefix="dub_memory_out_") as out:
                peak, wall = run_once(clips[f"{name}@{seconds:g}"], Path(out), env, max_rss_mb, steps)
            if peak is None:
                note = f"killed above {max_rss_mb / 1024:g} GB"
                break
            peaks.append(peak)
            walls.append(wall)
            print(f"  {label} {name}: {peak:.0f} MB, {wall:.1f} s", file=sys.stderr, flush=True)
        if seconds != 10.0:
            note = "; ".join(filter(None, [note, f"{seconds:g} s clip"]))
        peak = statistics.median(peaks) if peaks and not note.startswith("killed") else None
        wall = statistics.median(walls) if walls else None
        rows.append(Row(name, width, height, fps, seconds, peak, wall, peaks, note))
    return rows


def table(title: str, rows: list[Row]) -> str:
    """Markdown table of `rows`, with each peak RSS as a ratio to the 360p row's."""
    ref = next((r.peak_rss_mb for r in rows if r.size == REFERENCE), None)
    cells = []
    for r in rows:
        peak = f"{r.peak_rss_mb:.0f}" if r.peak_rss_mb is not None else "-"
        ratio = f"{r.peak_rss_mb / ref:.2f}x" if ref and r.peak_rss_mb is not None else "-"
        wall = f"{r.wall_s:.1f}" if r.wall_s is not None else "-"
        cells.append([f"{r.width}x{r.height}", r.fps, f"{r.seconds:g}", peak, ratio, wall, r.note])
    columns = ["resolution", "fps", "clip s", "peak RSS MB", "vs 360p", "wall s", "note"]
    return title + "\n" + markdown_table(columns, cells)


def compare(current: list[Row], baseline: list[Row]) -> str:
    """Markdown table: the baseline's peak RSS and wall time over the current code's, for each clip both ran."""
    cells = []
    mine = {(r.size, r.seconds): r for r in current}
    for b in baseline:
        c = mine.get((b.size, b.seconds))
        if c is None or c.peak_rss_mb is None or b.peak_rss_mb is None or not c.wall_s or not b.wall_s:
            cells.append([f"{b.width}x{b.height}", b.fps, f"{b.seconds:g}", "-", "-"])
            continue
        rss, wall = b.peak_rss_mb / c.peak_rss_mb, b.wall_s / c.wall_s
        cells.append([f"{b.width}x{b.height}", b.fps, f"{b.seconds:g}", f"{rss:.2f}x", f"{wall:.2f}x"])
    columns = ["resolution", "fps", "clip s", "baseline / current peak RSS", "baseline / current wall"]
    return markdown_table(columns, cells)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--repeats", type=int, default=3, help="runs per clip; the median is reported (default 3)")
    parser.add_argument("--sizes", default=",".join(SIZES), help=f"comma-separated subset of {', '.join(SIZES)}")
    parser.add_argument("--steps", type=int, default=2, help="denoising steps (default 2)")
    parser.add_argument("--current", metavar="REV|DIR", help="the code to measure (default: the working tree)")
    parser.add_argument("--baseline", metavar="REV|DIR", help="also run this code (e.g. 0f19316, before the fix)")
    parser.add_argument("--baseline-4k-seconds", type=float, default=4.0, help="4K clip length for the baseline")
    parser.add_argument("--max-rss-gb", type=float, default=18.0, help="kill a run whose process tree passes this")
    parser.add_argument("--child-env", action="append", default=[], metavar="KEY=VALUE", help="set in every run")
    parser.add_argument("--clips-dir", type=Path, default=Path(tempfile.gettempdir()) / "cinedub_dub_memory_clips")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the tables' numbers as JSON")
    args = parser.parse_args()
    names = [n.strip().lower() for n in args.sizes.split(",") if n.strip()]
    unknown = [n for n in names if n not in SIZES]
    if unknown:
        parser.error(f"--sizes: unknown {', '.join(unknown)}; choose from {', '.join(SIZES)}")
    caps = {"4k": args.baseline_4k_seconds} if args.baseline_4k_seconds != 10.0 else {}

    args.clips_dir.mkdir(parents=True, exist_ok=True)
    clips: dict[str, Path] = {}
    for name in names:
        width, height, fps = SIZES[name]
        for seconds in {10.0, caps.get(name, 10.0) if args.baseline else 10.0}:
            path = args.clips_dir / f"{name}_{seconds:g}s.mp4"
            existed = path.exists()
            took, clips[f"{name}@{seconds:g}"] = timed(make_clip, path, width, height, fps, seconds)
            if not existed:
                print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MiB) in {took:.1f} s", file=sys.stderr)

    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(item.split("=", 1) for item in args.child_env)
    max_rss_mb = args.max_rss_gb * 1024
    head = f"`cinedub dub --model tiny-random --steps {args.steps}`, median of {args.repeats}, {machine()} at the start"
    result: dict = {"command": sys.argv, "cores": os.cpu_count(), "load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="dub_memory_code_") as tmp:
        current_env, current_name = source_env(args.current, REPO, Path(tmp) / "current", env)
        if args.baseline:
            baseline_env, baseline_name = source_env(args.baseline, REPO, Path(tmp) / "baseline", env)
        current = measure(names, clips, current_env, args.repeats, max_rss_mb, args.steps, {}, "current")
        if args.baseline:  # the baseline's shorter clips too, to compare like with like
            short = [n for n in names if caps.get(n, 10.0) != 10.0]
            current += measure(short, clips, current_env, args.repeats, max_rss_mb, args.steps, caps, "current")
        print("\n" + table(f"Current code ({current_name}): {head}", current))
        result["current"] = {"code": current_name, "rows": [asdict(r) for r in current]}
        if args.baseline:
            baseline = measure(names, clips, baseline_env, args.repeats, max_rss_mb, args.steps, caps, "baseline")
            print("\n" + table(f"Baseline ({baseline_name}):", baseline))
            print("\n" + compare(current, baseline))
            result["baseline"] = {"code": baseline_name, "rows": [asdict(r) for r in baseline]}
    by_size = {r.size: r.peak_rss_mb for r in current if r.seconds == 10.0}
    if by_size.get("4k") and by_size.get(REFERENCE):
        ratio = by_size["4k"] / by_size[REFERENCE]
        print(f"\n4K / 360p peak RSS: {ratio:.3f}x (goal: at most 1.3x) -> {'met' if ratio <= 1.3 else 'NOT met'}")
        result["ratio_4k_360p"] = ratio
    result["load_after"] = os.getloadavg()
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
