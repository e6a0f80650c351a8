#!/usr/bin/env python
"""Startup of `cinedub dub`: time to the first denoising step, by phase, in fresh processes.

    python -m benchmarks.startup [--repeats 3]

Each run is `cinedub dub CLIP --model tiny-random --transcript ... --steps 2` in a new interpreter (a 2 s generated
clip, so the model work is small and what is left is startup). The child wraps `pipelines.loading.load_pipeline`
and the pipeline's `_denoise_step` to stamp: the command line parsed and checked (imports of the checks: torch, av),
the pipeline module imported (diffusers, transformers), the pipeline built, the video decoded and encoded (up to the
first step), the first step done. Also the top imports by cumulative time (`python -X importtime`) of the pipeline
module.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from .utils import machine, markdown_table

CHILD = r"""
import json, sys, time
start = time.perf_counter()
stamps = {}
import cinedub_diffusers.cli as cli
import cinedub_diffusers.pipelines.loading as loading

load = loading.load_pipeline

def timed_load(*args, **kwargs):
    stamps["checked"] = time.perf_counter() - start
    import cinedub_diffusers.pipelines.pipeline_cinedub as module
    stamps["imported"] = time.perf_counter() - start
    pipe = load(*args, **kwargs)
    stamps["loaded"] = time.perf_counter() - start
    step = pipe._denoise_step

    def first_step(*a, **k):
        stamps.setdefault("first step starts", time.perf_counter() - start)
        out = step(*a, **k)
        stamps.setdefault("first step done", time.perf_counter() - start)
        return out

    pipe._denoise_step = first_step
    return pipe

loading.load_pipeline = timed_load
code = cli.main(sys.argv[1:])
stamps["exit"] = time.perf_counter() - start
print(json.dumps(stamps))
sys.exit(code)
"""

PHASES = [
    ("parse and check the request", None, "checked"),
    ("import the pipeline (diffusers, transformers)", "checked", "imported"),
    ("build the tiny pipeline", "imported", "loaded"),
    ("decode + encode the video, text encoders", "loaded", "first step starts"),
    ("first denoising step", "first step starts", "first step done"),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    from cinedub_diffusers.testing import make_test_video

    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        clip = make_test_video(Path(tmp) / "clip.mp4", seconds=2.0, size=(96, 64))
        for i in range(args.repeats):
            argv = [
                "dub",
                str(clip),
                "--model",
                "tiny-random",
                "--transcript",
                "A man says: <S>Hi.<E>",
                "--steps",
                "2",
                "--out",
                str(Path(tmp) / f"out{i}"),
            ]
            result = subprocess.run(
                [sys.executable, "-c", CHILD, *argv],
                capture_output=True,
                text=True,
                check=True,
                env={"HF_HUB_OFFLINE": "1", **os.environ},
            )
            runs.append(json.loads(result.stdout.strip().splitlines()[-1]))
        imports = subprocess.run(
            [sys.executable, "-X", "importtime", "-c", "import cinedub_diffusers.pipelines.pipeline_cinedub"],
            capture_output=True,
            text=True,
            check=True,
        ).stderr

    print(f"\n`cinedub dub --model tiny-random` startup, median of {args.repeats} fresh processes\n{machine()}")
    rows = [
        [name, f"{statistics.median(r[end] - (r[begin] if begin else 0.0) for r in runs):.2f}"]
        for name, begin, end in PHASES
    ]
    rows.append(["**time to the first step done**", f"{statistics.median(r['first step done'] for r in runs):.2f}"])
    rows.append(["whole command (exit)", f"{statistics.median(r['exit'] for r in runs):.2f}"])
    print(markdown_table(["phase", "seconds"], rows))

    totals: dict[str, int] = {}
    for line in imports.splitlines():
        match = re.match(r"import time:\s+(\d+) \|\s+(\d+) \|(\s*)(\S+)", line)
        if match:
            package = match.group(4).split(".")[0]
            totals[package] = totals.get(package, 0) + int(match.group(1))
    print("\nself time of the pipeline module's imports, by top-level package (`-X importtime`)")
    top = sorted(totals.items(), key=lambda kv: -kv[1])[:10]
    print(markdown_table(["package", "seconds"], [[package, f"{micros / 1e6:.2f}"] for package, micros in top]))


if __name__ == "__main__":
    main()
