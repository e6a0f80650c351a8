#!/usr/bin/env python
"""Write a contact sheet (PNG) of frames from one CineDub-Synth clip, with each frame's time and shot.

python examples/synth_contact_sheet.py --seed 0 --index 3 --out docs/synth_contact_sheet.png
"""

import argparse
import tempfile
from pathlib import Path

import av
import numpy as np
from PIL import Image, ImageDraw

from cinedub_diffusers.synthetic import SynthOptions, generate_clip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--index", type=int, default=0)
    parser.add_argument("--frames", type=int, default=8, help="frames on the sheet (two rows)")
    parser.add_argument("--out", type=Path, default=Path("docs/synth_contact_sheet.png"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        row = generate_clip(args.index, args.seed, SynthOptions(duration=(8.0, 8.0), tasks=("v2sa",)), Path(tmp))
        with av.open(str(Path(tmp) / row["video_path"])) as container:
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    picks = np.linspace(0, len(frames) - 1, args.frames).round().astype(int)
    tiles = []
    for i in picks:
        tile = Image.fromarray(frames[i])
        t = i / row["fps"]
        shot = next(s for s in row["shots"] if s["start"] <= t < s["end"] or s is row["shots"][-1])
        speaking = [s["speaker"] for s in row["segments"] if s["start"] <= t < s["end"]]
        label = f"{t:4.2f} s  {shot['kind']}  " + (f"{speaking[0]} speaks" if speaking else "silence")
        ImageDraw.Draw(tile).text((4, 3), label, fill=(0, 0, 0))
        tiles.append(np.asarray(tile))
    half = len(tiles) // 2
    sheet = np.concatenate([np.concatenate(tiles[:half], 1), np.concatenate(tiles[half:], 1)], 0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(sheet).save(args.out, optimize=True)
    print(f"wrote {args.out} ({row['id']}: {row['task']}, {len(row['speakers'])} speakers, {row['effect_kinds']})")
    print(row["trans_cap"])


if __name__ == "__main__":
    main()
