"""`--dtype bfloat16`: the transformer and the visual encoders load in bf16, the VAE and text encoders stay float32,
and a video dubs end to end (visual encoders included) close to the float32 run."""

import torch

from cinedub_diffusers.pipelines.loading import DTYPE_COMPONENTS, load_pipeline
from cinedub_diffusers.testing import make_test_video, relative_error


def test_bfloat16_pipeline_dubs_a_video_close_to_float32(tmp_path):
    video = str(make_test_video(tmp_path / "clip.mp4", seconds=1.0, size=(64, 48)))
    outputs = {}
    for dtype in ("float32", "bfloat16"):
        pipe = load_pipeline("tiny-random", dtype=dtype)
        pipe.set_progress_bar_config(disable=True)
        expected = getattr(torch, dtype)
        assert all(getattr(pipe, name).dtype == expected for name in DTYPE_COMPONENTS)
        assert pipe.vae.dtype == pipe.text_encoder.dtype == pipe.audio_text_encoder.dtype == torch.float32
        outputs[dtype] = pipe(
            video=video,
            transcript="A man says: <S>Hi.<E>",
            num_inference_steps=3,
            generator=torch.Generator().manual_seed(0),
            output_type="pt",
        ).audios
    assert outputs["bfloat16"].dtype == torch.float32 and torch.isfinite(outputs["bfloat16"]).all()
    error = relative_error(outputs["bfloat16"], outputs["float32"])
    assert 0 < error < 0.05, error  # measured 5e-3 (`python -m benchmarks.bf16_error`)
