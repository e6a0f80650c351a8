#!/usr/bin/env python
"""Peak memory and time of converting a synthetic checkpoint of the released layout, current code vs a baseline.

    python -m benchmarks.conversion_memory [--layers 6] [--repeats 2] [--baseline 6a50ea5]

The checkpoint is a Lightning `.ckpt` (`torch.save` of `{"state_dict": ...}`) with the released key table
(`cinedub_diffusers.testing`: 1536 wide, the released conditioners and VAE) cut to `--layers` DiT blocks, the
training tower and the EMA tower, random float32 values. Each conversion (`convert(checkpoint, model_config,
output)`, the training tower) runs in a fresh process that reports its own peak RSS (`VmHWM`); runs alternate
between the codes. `--baseline REV|DIR` runs that code as well (`git archive REV`, like `benchmarks.dub_memory`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

from cinedub_diffusers.testing import (
    RELEASED_CONFIG,
    released_conditioner_table,
    released_dit_table,
    released_vae_table,
)

from .utils import REPO, machine, markdown_table, source_env, timed

# The peak is the child's own (`peak_rss_gib`, VmHWM): this script holds the whole synthetic checkpoint while it
# writes it, and `ru_maxrss` would count that.
CHILD = """
import sys
from benchmarks.utils import peak_rss_gib, timed
from cinedub_diffusers.conversion import convert
seconds, _ = timed(convert, checkpoint=sys.argv[1], model_config=sys.argv[2], output=sys.argv[3], overwrite=True)
print(seconds, peak_rss_gib())
"""


def synthetic_checkpoint(folder: Path, layers: int) -> tuple[Path, Path, float]:
    """Write the checkpoint and its model_config.json; return their paths and one DiT tower's size in GiB."""
    generator = torch.Generator().manual_seed(0)

    def block(key: str) -> int:
        return int(key.split(".layers.")[1].split(".")[0]) if ".layers." in key else -1

    kept = {key: shape for key, shape in released_dit_table().items() if block(key) < layers}
    state_dict, tower_bytes = {}, 0
    for key, shape in kept.items():
        tensor = torch.randn(shape, generator=generator) * 0.02
        if key.endswith(".beta"):
            tensor.zero_()  # LayerNorm betas must be zero
        state_dict[key] = tensor
        state_dict["diffusion_ema.ema_model.model." + key[len("diffusion.model.model.") :]] = tensor.clone()
        tower_bytes += tensor.numel() * 4
    if "diffusion.model.model.transformer.rotary_pos_emb.inv_freq" in state_dict:
        inv_freq = 1.0 / (10000 ** (torch.arange(0, 32, 2).float() / 32))
        for prefix in ("diffusion.model.model.", "diffusion_ema.ema_model.model."):
            state_dict[prefix + "transformer.rotary_pos_emb.inv_freq"] = inv_freq
    for key, shape in {**released_conditioner_table(), **released_vae_table()}.items():
        state_dict[key] = torch.randn(shape, generator=generator) * 0.02
    checkpoint = folder / "synthetic.ckpt"
    torch.save({"state_dict": state_dict, "global_step": 1}, checkpoint)
    config = json.loads(json.dumps(RELEASED_CONFIG))
    config["model"]["diffusion"]["config"]["depth"] = layers
    model_config = folder / "model_config.json"
    model_config.write_text(json.dumps(config))
    return checkpoint, model_config, tower_bytes / 2**30


def run(env: dict, checkpoint: Path, model_config: Path, output: Path) -> tuple[float, float]:
    result = subprocess.run(
        [sys.executable, "-c", CHILD, str(checkpoint), str(model_config), str(output)],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )
    seconds, peak_gib = map(float, result.stdout.split()[-2:])
    return seconds, peak_gib


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--layers", type=int, default=6, help="DiT blocks (the released model has 24)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--baseline", metavar="REV|DIR", help="also run this code (e.g. the revision before the fix)")
    args = parser.parse_args()
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    with tempfile.TemporaryDirectory(dir=REPO.parent if os.access(REPO.parent, os.W_OK) else None) as tmp:
        tmp = Path(tmp)
        took, (checkpoint, model_config, tower_gib) = timed(synthetic_checkpoint, tmp, args.layers)
        print(
            f"checkpoint {checkpoint.stat().st_size / 2**30:.2f} GiB written in {took:.0f} s; "
            f"one DiT tower {tower_gib:.2f} GiB",
            file=sys.stderr,
        )
        codes = {"current": source_env(None, REPO, tmp / "current", env)}
        if args.baseline:
            codes["baseline"] = source_env(args.baseline, REPO, tmp / "baseline", env)
        results: dict[str, list[tuple[float, float]]] = {name: [] for name in codes}
        for _ in range(args.repeats):
            for name, (code_env, _label) in codes.items():
                results[name].append(run(code_env, checkpoint, model_config, tmp / f"out-{name}"))
                print(f"  {name}: {results[name][-1][0]:.1f} s, {results[name][-1][1]:.2f} GiB", file=sys.stderr)
        files = sorted(p.name for p in (tmp / "out-current" / "transformer").iterdir())
        checkpoint_gib = checkpoint.stat().st_size / 2**30

    print(
        f"\nConverting a synthetic released-layout checkpoint ({args.layers} of 24 blocks, both towers, "
        f"{checkpoint_gib:.2f} GiB), median of {args.repeats}\n{machine()}"
    )
    rows = []
    for name, (_env, label) in codes.items():
        peak = statistics.median(r[1] for r in results[name])
        wall = statistics.median(r[0] for r in results[name])
        rows.append([f"{name}: {label}", f"{peak:.2f}", f"{peak / tower_gib:.2f}x", f"{wall:.1f}"])
    print(markdown_table(["code", "peak RSS GiB", "peak / one tower", "wall s"], rows))
    print(f"\none DiT tower: {tower_gib:.2f} GiB; transformer files written: {', '.join(files)}")


if __name__ == "__main__":
    main()
