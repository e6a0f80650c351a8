"""Helpers the test modules share (conftest.py keeps the pytest fixtures and prints the parity report): fixture
paths, golden-parity checks, released request rows, a tiny open_clip tower (the golden cases' inputs and conditions
are in `cinedub_diffusers.testing`, which the benchmarks share). Nothing here downloads."""

from pathlib import Path

import torch

from cinedub_diffusers.conversion import convert
from cinedub_diffusers.testing import relative_error

REPO_ROOT = Path(__file__).resolve().parents[1]
# The golden fixtures live in the repository (tests/fixtures/, each with its README), so a fresh clone runs alone.
FIXTURES_ROOT = REPO_ROOT / "tests" / "fixtures"
FIXTURES = FIXTURES_ROOT / "official_tiny"
FIXTURES_10S = FIXTURES_ROOT / "official_10s"
RELEASED_PREPROCESSING = FIXTURES_ROOT / "released_preprocessing"

# A tiny transformer with the official_tiny fixture's condition widths, built from config in the tests.
TINY_TRANSFORMER = dict(
    in_channels=8,
    embed_dim=64,  # 2 heads of 32: the released rotary needs a head dim of at least 32
    num_layers=2,
    num_attention_heads=2,
    cond_dim=32,
    audio_prompt_embed_dim=24,
    audio_prompt_max_length=16,
    transcript_embed_dim=40,
    transcript_max_length=20,
    clip_embed_dim=32,
    clip_max_frames=16,
    sync_embed_dim=12,
    sample_frames=50,
)

PARITY_REPORT: dict[str, float] = {}


def assert_parity(name: str, actual: torch.Tensor, expected: torch.Tensor, tol: float = 1e-4) -> None:
    """Assert float32 parity with a golden tensor and record the measured error for the summary table."""
    assert actual.shape == expected.shape, f"{name}: shape {tuple(actual.shape)} != golden {tuple(expected.shape)}"
    error = relative_error(actual, expected)
    PARITY_REPORT[name] = max(error, PARITY_REPORT.get(name, 0.0))
    assert error <= tol, f"{name}: max relative error {error:.3e} > {tol:.0e}"


TINY_CHECKPOINT = FIXTURES / "official_tiny.ckpt"
TINY_MODEL_CONFIG = FIXTURES / "model_config.json"
TINY_TEXT_ENCODER = str(FIXTURES / "weights/google/t5gemma-ml-ml-ul2")
TINY_AUDIO_TEXT_ENCODER = str(FIXTURES / "weights/google/flan-t5-base")


def convert_tiny(output: Path, **kwargs) -> Path:
    """`convert` on the official tiny fixture with its two tiny text encoders (`kwargs` override any argument)."""
    defaults = {
        "checkpoint": TINY_CHECKPOINT,
        "model_config": TINY_MODEL_CONFIG,
        "text_encoder": TINY_TEXT_ENCODER,
        "audio_text_encoder": TINY_AUDIO_TEXT_ENCODER,
    }
    return convert(output=output, **{**defaults, **kwargs})


# ----------------------------------------------------------------------------------------------------------------------
# Released requests and a tiny open_clip image tower
# ----------------------------------------------------------------------------------------------------------------------

# Rows of the authors' examples/*.jsonl (dalision/cinedub_infer), verbatim: they must validate unchanged.
RELEASED_ROWS = {
    "v2sa": [
        {
            "video_path": "examples/assets/vtsa_guitar.mp4",
            "trans_cap": "A young woman with an American accent speaks in a clear, medium-pitched, contemplative "
            "tone: <S>uh E minor... hair... and there.<E> A man with a medium-low pitched voice responds in a "
            "preparatory tone: <S>All right, here we go.<E> He clears his throat. As a guitar chord plays, the woman "
            "exclaims with a bright, enthusiastic voice: <S>That sounds so good!<E> Over audience applause.",
            "text_prompt": "Conversational voices lead to an acoustic guitar chord. A woman's excited exclamation is "
            "met with loud audience laughter, followed by another spoken word.",
        },
        {
            "video_path": "examples/assets/vtsa_xylophone.mp4",
            "trans_cap": "A middle-aged man with an English accent speaks in a clear, medium-pitched voice. His pace "
            "is slow and deliberate, with a calm, instructional tone as he counts: <S>one, two, three, four, go.<E> "
            "After a brief musical interlude, he continues in the same manner: <S>And now you. one, two<E>",
            "text_prompt": "A man's voice counts in, followed by the bright, clear tones of a xylophone playing a "
            "simple melody. He then speaks again, giving another instruction.",
        },
    ],
    "v2s": [
        {
            "video_path": "examples/assets/dialogue_madman.mp4",
            "trans_cap": "A woman says in a loud, high-pitched, and agitated voice: <S>You're sounding like a "
            "madman!<E> A man responds in a tense and forceful tone: <S>I won't pretend like everything's okay, "
            "Alice. It's how I got into this mess.<E>",
            "text_prompt": "clean speech",
        },
    ],
    "v2s_ap": [
        {
            "video_path": "examples/assets/apc/group1_target1.mp4",
            "trans_cap": "A mature man with a standard American accent speaks in a clear, mid-range baritone. His "
            "delivery is measured and instructional, with a stable pitch and a neutral tone, recorded in a quiet, "
            "close-mic environment, saying: <S>It very much favors the reactant side.<E>",
            "text_prompt": "clean speech",
            "ref_wav": "examples/assets/apc/group1_ref.wav",
        },
    ],
    "v2a": [
        {
            "video_path": "examples/assets/drummers.mp4",
            "trans_cap": "none_speech",
            "text_prompt": "A group of drummers energetically perform on stage, creating a rhythmic symphony with "
            "their synchronized beats.",
        },
    ],
}

# The tiny open_clip tower: width, layers, heads, patch and image size, embedding width.
WIDTH, LAYERS, HEADS, PATCH, IMAGE, EMBED = 32, 2, 4, 8, 32, 16


def tiny_open_clip_state_dict(seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors in open_clip's VisionTransformer layout (plus text-tower keys the converter must ignore)."""
    g = torch.Generator().manual_seed(seed)

    def r(*shape):
        return torch.randn(*shape, generator=g) * 0.2

    sd = {
        "visual.class_embedding": r(WIDTH),
        "visual.positional_embedding": r((IMAGE // PATCH) ** 2 + 1, WIDTH),
        "visual.conv1.weight": r(WIDTH, 3, PATCH, PATCH),
        "visual.ln_pre.weight": 1 + r(WIDTH),
        "visual.ln_pre.bias": r(WIDTH),
        "visual.ln_post.weight": 1 + r(WIDTH),
        "visual.ln_post.bias": r(WIDTH),
        "visual.proj": r(WIDTH, EMBED),
        "logit_scale": torch.tensor(4.6),
        "token_embedding.weight": r(10, WIDTH),
    }
    for i in range(LAYERS):
        p = f"visual.transformer.resblocks.{i}."
        sd.update(
            {
                p + "ln_1.weight": 1 + r(WIDTH),
                p + "ln_1.bias": r(WIDTH),
                p + "ln_2.weight": 1 + r(WIDTH),
                p + "ln_2.bias": r(WIDTH),
                p + "attn.in_proj_weight": r(3 * WIDTH, WIDTH),
                p + "attn.in_proj_bias": r(3 * WIDTH),
                p + "attn.out_proj.weight": r(WIDTH, WIDTH),
                p + "attn.out_proj.bias": r(WIDTH),
                p + "mlp.c_fc.weight": r(4 * WIDTH, WIDTH),
                p + "mlp.c_fc.bias": r(4 * WIDTH),
                p + "mlp.c_proj.weight": r(WIDTH, 4 * WIDTH),
                p + "mlp.c_proj.bias": r(WIDTH),
            }
        )
    return sd


# ----------------------------------------------------------------------------------------------------------------------
# The training scripts, run in this process
# ----------------------------------------------------------------------------------------------------------------------


def training_script(name: str):
    """`training/<name>.py` as a module (the scripts are not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, REPO_ROOT / "training" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_training_script(script: str, *argv: str, entry=None):
    """Run a training script's `main(argv)` (or `entry(argv)`) in this process with a fresh accelerate state; `main`
    must return 0, `entry`'s result is returned."""
    from accelerate.state import AcceleratorState, GradientState, PartialState

    for state in (AcceleratorState, GradientState, PartialState):
        state._reset_state()
    if entry is not None:
        return entry(list(argv))
    assert training_script(script).main(list(argv)) == 0
