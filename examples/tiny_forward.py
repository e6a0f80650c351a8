#!/usr/bin/env python
"""Load a converted CineDub folder and run one transformer forward on the golden fixture's conditioning.

    python examples/tiny_forward.py demo-output/cinedub-tiny --fixtures tests/fixtures/official_tiny

Embeds the fixture's raw encoder outputs (case B: sound prompt, transcript, CLIP and Synchformer features,
reference-voice latents) with `embed_conditions`, runs the DiT at sigma = 1 with and without the CFG null, and
prints how far the result is from the official code's output.
"""

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

from cinedub_diffusers import CineDubConditions, CineDubTransformer1DModel  # noqa: E402
from cinedub_diffusers.models.transformers.conditioning_cinedub import zero_time_ranges  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path, help="a folder written by `cinedub convert`")
    parser.add_argument("--fixtures", type=Path, default=Path("tests/fixtures/official_tiny"))
    args = parser.parse_args()

    transformer = CineDubTransformer1DModel.from_pretrained(args.folder / "transformer")
    golden = {
        **load_file(args.fixtures / "conditioners.safetensors"),
        **load_file(args.fixtures / "dit_forward.safetensors"),
    }
    meta = json.loads((args.fixtures / "golden_meta.json").read_text())

    def full_batch(rows: torch.Tensor, null: list[bool]) -> torch.Tensor:
        out = torch.zeros(len(null), *rows.shape[1:], dtype=rows.dtype)
        out[[i for i, n in enumerate(null) if not n]] = rows
        return out

    audio_null, transcript_null = [False, True, False], [True, False, False]
    clip = [golden[f"inputs.clip_raw.{i}"] for i in range(3)]
    sync = [golden[f"inputs.sync_raw.{i}"] for i in range(3)]
    # row 1 of the request masks a time range of its video features (snapped as the released CLI does)
    clip[1] = zero_time_ranges(clip[1], meta["mask_ranges_snapped"], frame_rate=8)
    sync[1] = zero_time_ranges(sync[1], meta["mask_ranges_snapped"], frame_rate=24)
    with torch.no_grad():
        conditions = transformer.embed_conditions(
            audio_prompt_embeds=full_batch(golden["condB.t5.last_hidden_state_fp16_as_fp32"], audio_null),
            audio_prompt_attention_mask=full_batch(golden["condB.t5.attention_mask"], audio_null),
            transcript_embeds=full_batch(golden["condB.gemma.last_hidden_state_bf16_as_fp32"], transcript_null),
            transcript_attention_mask=full_batch(golden["condB.gemma.attention_mask"], transcript_null),
            clip_embeds=clip,
            sync_embeds=sync,
            seconds_total=torch.tensor([row["seconds_total"] for row in meta["metadata"]["B"]]),
            reference_latents=golden["condB.audio_prompt"],
            audio_prompt_is_null=torch.tensor(audio_null),
            transcript_is_null=torch.tensor(transcript_null),
        )
        x, t = golden["dit.x"], golden["ditB.t1"]  # t = atan(1) * 2 / pi = 0.5
        v_cond, v_null = transformer(
            torch.cat([x, x]), torch.cat([t, t]), CineDubConditions.cat([conditions, conditions.null()])
        ).sample.chunk(2)
    v_cfg = v_null + (v_cond - v_null) * 7.0
    print(
        f"transformer: {sum(p.numel() for p in transformer.parameters()):,} parameters, "
        f"v-prediction {tuple(v_cond.shape)}"
    )
    for name, ours in [("v_cond", v_cond), ("v_uncond_batched", v_null), ("v_cfg7", v_cfg)]:
        ref = golden[f"ditB.t1.{name}"]
        print(f"  {name:<18} max |diff| / max |official| = {((ours - ref).abs().max() / ref.abs().max()).item():.2e}")


if __name__ == "__main__":
    main()
