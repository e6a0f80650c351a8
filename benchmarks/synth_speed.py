#!/usr/bin/env python
"""How fast CineDub-Synth writes a corpus: N five-second clips, one worker vs one per core, printed as a table.

python -m benchmarks.synth_speed --clips 100
"""

import argparse
import os
import tempfile
from pathlib import Path

from cinedub_diffusers.synthetic import SynthOptions, generate_corpus

from .utils import machine, markdown_table, timed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clips", type=int, default=100)
    parser.add_argument("--duration", type=float, default=5.0)
    args = parser.parse_args()
    options = SynthOptions(duration=(args.duration, args.duration))
    rows = []
    for workers in sorted({1, os.cpu_count() or 1}):
        with tempfile.TemporaryDirectory() as tmp:
            elapsed, _ = timed(
                generate_corpus, Path(tmp) / "corpus", args.clips, seed=0, options=options, workers=workers
            )
            size_mb = sum(p.stat().st_size for p in Path(tmp).rglob("*") if p.is_file()) / 2**20
        rows.append((workers, elapsed, size_mb))
    print(
        f"\nCineDub-Synth: {args.clips} clips of {args.duration:g} s, {options.size[0]}x{options.size[1]} @ "
        f"{options.fps} fps, all tasks\n{machine()}"
    )
    cells = []
    for workers, elapsed, size_mb in rows:
        rate = args.clips / elapsed
        cells.append([workers, f"{elapsed:.1f}", f"{rate:.2f}", f"{rate * args.duration:.1f}", f"{size_mb:.0f}"])
    columns = ["workers", "seconds", "clips / s", "audio-video seconds per second", "corpus MiB"]
    print(markdown_table(columns, cells))


if __name__ == "__main__":
    main()
