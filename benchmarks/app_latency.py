#!/usr/bin/env python
"""A dub through the web app against `cinedub dub`: the same 2 s clip, transcript and 100 steps on tiny-random.

    python -m benchmarks.app_latency [--repeats 5]

`cinedub dub` is timed as a user runs it, a fresh process each time (start, checks, model build, dub, write); the
app is started once (`build_app` + `launch` on 127.0.0.1: the model loads then) and its `/dub` endpoint called
through `gradio_client` (upload, checks, dub, spectrogram, download of the results). Medians; the first app call is
reported apart (warm-up).
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TRANSCRIPT = "A man says: <S>Hello there.<E>"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="app_latency-"))
    os.environ["GRADIO_TEMP_DIR"] = str(work / "gradio")
    from gradio_client import Client, handle_file

    from cinedub_diffusers.app import SCHEDULERS, build_app, launch
    from cinedub_diffusers.testing import make_test_video

    clip = make_test_video(work / "clip.mp4", seconds=2.0)
    command = [sys.executable, "-m", "cinedub_diffusers.cli", "dub", str(clip), "--model", "tiny-random"]
    cli = []
    for i in range(args.repeats):
        start = time.perf_counter()
        subprocess.run(
            [*command, "--transcript", TRANSCRIPT, "--out", str(work / f"cli{i}")], check=True, capture_output=True
        )
        cli.append(time.perf_counter() - start)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    start = time.perf_counter()
    demo = build_app("tiny-random")
    launch(demo, "127.0.0.1", port, prevent_thread_lock=True, quiet=True)
    started = time.perf_counter() - start
    client = Client(f"http://127.0.0.1:{port}/", download_files=str(work / "downloads"), verbose=False)
    calls = []
    try:
        for seed in range(args.repeats + 1):
            start = time.perf_counter()
            client.predict(
                handle_file(str(clip)),
                TRANSCRIPT,
                None,
                "",
                [],
                100,
                seed,
                None,
                next(iter(SCHEDULERS)),
                api_name="/dub",
            )
            calls.append(time.perf_counter() - start)
    finally:
        demo.close()
    print(
        f"cinedub dub, a process per dub: median {statistics.median(cli):.2f} s ({', '.join(f'{t:.2f}' for t in cli)})"
    )
    print(
        f"cinedub app: started (model loaded) in {started:.2f} s; first call {calls[0]:.2f} s; then median "
        f"{statistics.median(calls[1:]):.2f} s ({', '.join(f'{t:.2f}' for t in calls[1:])})"
    )


if __name__ == "__main__":
    main()
