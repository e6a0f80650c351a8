"""How close each diffusers scheduler comes to one solution on the CineDub model: a table.

From one initial noise and one request, without CFG, each scheduler (`cls.from_config(released config)`, the idiom) runs
`--steps` steps; the table gives max |x - x_ref| / max |x_ref| of its final latents against `--reference-steps` steps
of the deterministic EDM DPM-Solver++(2M) (the released sampler's ODE), and the std ratio to the reference (the
stochastic samplers draw other samples: their std shows whether they keep the scale).

    python -m benchmarks.schedulers                     # the tiny random pipeline at the released 10 s window
    python -m benchmarks.schedulers --steps 50 --reference-steps 100
"""

from __future__ import annotations

import argparse

import torch
from diffusers import (
    CosineDPMSolverMultistepScheduler,
    DDIMScheduler,
    DDPMScheduler,
    DEISMultistepScheduler,
    DPMSolverMultistepScheduler,
    DPMSolverSDEScheduler,
    DPMSolverSinglestepScheduler,
    EDMDPMSolverMultistepScheduler,
    EDMEulerScheduler,
    EulerAncestralDiscreteScheduler,
    EulerDiscreteScheduler,
    HeunDiscreteScheduler,
    KDPM2AncestralDiscreteScheduler,
    KDPM2DiscreteScheduler,
    LMSDiscreteScheduler,
    PNDMScheduler,
    UniPCMultistepScheduler,
)

from cinedub_diffusers.pipelines.pipeline_cinedub import (
    released_ode_scheduler_config,
    released_scheduler_config,
)
from cinedub_diffusers.testing import relative_error, tiny_pipeline

from .utils import machine, markdown_table, timed

SCHEDULERS = [
    ("EDMDPMSolverMultistep", EDMDPMSolverMultistepScheduler, {}),
    ("DPMSolverMultistep", DPMSolverMultistepScheduler, {}),
    ("UniPCMultistep", UniPCMultistepScheduler, {}),
    ("DPMSolverSinglestep", DPMSolverSinglestepScheduler, {}),
    ("DEISMultistep", DEISMultistepScheduler, {}),
    ("LMSDiscrete", LMSDiscreteScheduler, {}),
    ("KDPM2Discrete", KDPM2DiscreteScheduler, {}),
    ("PNDM", PNDMScheduler, {}),
    ("DDIM", DDIMScheduler, {}),
    ("EulerDiscrete", EulerDiscreteScheduler, {}),
    ("EDMEuler", EDMEulerScheduler, {}),
    ("HeunDiscrete", HeunDiscreteScheduler, {}),
    ("HeunDiscrete (Karras sigmas)", HeunDiscreteScheduler, {"use_karras_sigmas": True}),
    ("CosineDPMSolverMultistep (released, SDE)", CosineDPMSolverMultistepScheduler, {}),
    ("DDPM (stochastic)", DDPMScheduler, {}),
    ("EulerAncestralDiscrete (stochastic)", EulerAncestralDiscreteScheduler, {}),
    ("KDPM2AncestralDiscrete (stochastic)", KDPM2AncestralDiscreteScheduler, {}),
    ("DPMSolverSDE (stochastic)", DPMSolverSDEScheduler, {}),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100, help="steps of each scheduler (default 100)")
    parser.add_argument("--reference-steps", type=int, default=200, help="steps of the reference (default 200)")
    args = parser.parse_args()

    pipe = tiny_pipeline()
    pipe.set_progress_bar_config(disable=True)
    cfg = pipe.transformer.config
    g = torch.Generator().manual_seed(0)
    request = dict(
        clip_embeds=torch.randn(1, 80, cfg.clip_embed_dim, generator=g),
        sync_embeds=torch.randn(1, 240, cfg.sync_embed_dim, generator=g),
        transcript_embeds=torch.randn(1, cfg.transcript_max_length, cfg.transcript_embed_dim, generator=g),
        transcript_attention_mask=torch.ones(1, cfg.transcript_max_length, dtype=torch.long),
        duration=10.0,
        guidance_scale=1.0,
        output_type="latent",
    )
    noise = torch.randn(1, cfg.in_channels, cfg.sample_frames, generator=g)
    pipe.scheduler = EDMDPMSolverMultistepScheduler(**released_ode_scheduler_config())
    reference = pipe(**request, latents=noise, num_inference_steps=args.reference_steps).audios

    rows = []
    for name, cls, overrides in SCHEDULERS:
        released = CosineDPMSolverMultistepScheduler(**released_scheduler_config())
        pipe.scheduler = cls.from_config(released.config, **overrides)
        generator = torch.Generator().manual_seed(1)
        seconds, out = timed(pipe, **request, latents=noise, num_inference_steps=args.steps, generator=generator)
        x = out.audios
        rows.append(
            [name, f"{relative_error(x, reference):.1e}", f"{(x.std() / reference.std()).item():.2f}", f"{seconds:.1f}"]
        )
    print(machine())
    columns = [
        f"scheduler ({args.steps} steps)",
        f"max rel. diff to {args.reference_steps}-step EDM DPM++(2M)",
        "std ratio",
        "seconds",
    ]
    print(markdown_table(columns, rows))


if __name__ == "__main__":
    main()
