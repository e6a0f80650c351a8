# Copyright 2026 The cinedub-diffusers authors. Licensed under the Apache License, Version 2.0.
"""Hub model cards (README.md with YAML metadata) for the folders this package writes."""

from __future__ import annotations

from huggingface_hub import ModelCard, ModelCardData

SOURCE_REPO = "Dalision/cinedub"  # where the authors publish the checkpoint the converted folders come from
# Licence of each component as published by its authors (the converted folder inherits them).
COMPONENT_LICENSES = {
    "transformer": f"CineDub checkpoint: the licence stated by {SOURCE_REPO}",
    "vae": f"CineDub checkpoint: the licence stated by {SOURCE_REPO}",
    "scheduler": "configuration only (Apache-2.0, diffusers)",
    "text_encoder": "google/t5gemma-ml-ml-ul2: Gemma Terms of Use",
    "tokenizer": "google/t5gemma-ml-ml-ul2: Gemma Terms of Use",
    "audio_text_encoder": "google/flan-t5-base: Apache-2.0",
    "audio_tokenizer": "google/flan-t5-base: Apache-2.0",
    "image_encoder": "apple/DFN5B-CLIP-ViT-H-14-384: Apple sample code licence (apple-amlr)",
    "video_encoder": "Synchformer (MMAudio ext_weights): MIT",
}

_TEMPLATE = """---
{{ card_data }}
---

# CineDub (diffusers format)

CineDub dubs uncropped video: multi-speaker dialogue from a speaker-annotated ("semantic-bundled") transcript,
sound effects, or both in one pass, with zero-shot voice cloning from a 3 s reference
(*CineDub: Scaling End-to-End Video Dubbing to Multi-Speaker Dialogues with Coherent Sound Effects*, ACM MM 2026).

This folder was converted from the authors' stable-audio-tools checkpoint with `cinedub-diffusers`
(`conversion/convert_cinedub_to_diffusers.py`):

| | |
|---|---|
| source | `{{ source_repo }}` / `{{ checkpoint }}` |
| DiT tower | {{ tower }} |
| transformer dtype | {{ dtype }} |
| transformer parameters | {{ num_parameters }} |

## Use

```python
from cinedub_diffusers import CineDubPipeline

pipe = CineDubPipeline.from_pretrained("path/to/this/folder")
audio = pipe(video="scene.mp4", transcript="A woman says angrily: <S>You're late!<E>").audios
```

## Components and licences

| component | licence |
|---|---|
{% for name, licence in licenses %}| `{{ name }}` | {{ licence }} |
{% endfor %}
"""


def converted_model_card(checkpoint: str, use_ema: bool, dtype: str, components: list[str], num_parameters: int) -> str:
    """The README.md of a converted folder: YAML metadata for the hub, then what was converted and from where."""
    data = ModelCardData(
        library_name="diffusers",
        license="other",
        license_name="cinedub-components",
        base_model=SOURCE_REPO,
        pipeline_tag="text-to-audio",
        tags=["cinedub", "video-to-audio", "video-dubbing", "text-to-speech", "diffusers", "audio"],
    )
    card = ModelCard.from_template(
        data,
        template_str=_TEMPLATE,
        source_repo=SOURCE_REPO,
        checkpoint=checkpoint,
        tower="EMA" if use_ema else "training (non-EMA, as the released inference scripts use)",
        dtype=dtype,
        num_parameters=f"{num_parameters:,}",
        licenses=[(name, COMPONENT_LICENSES.get(name, "see the component's source")) for name in components],
    )
    return str(card)
