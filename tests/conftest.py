"""Shared fixtures: the official golden tensors and the converted tiny model. Nothing here downloads."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")

import json  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
# The golden fixtures live in the repository (tests/fixtures/, each with its README), so a fresh clone runs alone.
FIXTURES_ROOT = REPO_ROOT / "tests" / "fixtures"
FIXTURES = FIXTURES_ROOT / "official_tiny"
FIXTURES_10S = FIXTURES_ROOT / "official_10s"
RELEASED_PREPROCESSING = FIXTURES_ROOT / "released_preprocessing"

# Widths of the tiny encoders the fixture's checkpoint was built with (their configs say so too).
TINY_T5_WIDTH, TINY_T5GEMMA_WIDTH = 24, 40

PARITY_REPORT: dict[str, float] = {}


def relative_error(actual: torch.Tensor, expected: torch.Tensor) -> float:
    """max |actual - expected| / max |expected| (the fixture README's measure)."""
    return ((actual.double() - expected.double()).abs().max() / expected.double().abs().max().clamp_min(1e-30)).item()


def assert_parity(name: str, actual: torch.Tensor, expected: torch.Tensor, tol: float = 1e-4) -> None:
    """Assert float32 parity with a golden tensor and record the measured error for the summary table."""
    assert actual.shape == expected.shape, f"{name}: shape {tuple(actual.shape)} != golden {tuple(expected.shape)}"
    error = relative_error(actual, expected)
    PARITY_REPORT[name] = max(error, PARITY_REPORT.get(name, 0.0))
    assert error <= tol, f"{name}: max relative error {error:.3e} > {tol:.0e}"


def pytest_terminal_summary(terminalreporter):
    if PARITY_REPORT:
        terminalreporter.write_sep("-", "golden parity: max |diff| / max |golden|")
        for name, error in sorted(PARITY_REPORT.items()):
            terminalreporter.write_line(f"{name:<48} {error:.2e}")


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return FIXTURES


@pytest.fixture(scope="session")
def golden() -> dict[str, torch.Tensor]:
    tensors = {}
    for name in ("conditioners", "dit_forward", "vae", "sampling", "audio_prompt_packing"):
        tensors.update(load_file(str(FIXTURES / f"{name}.safetensors")))
    return tensors


@pytest.fixture(scope="session")
def golden_meta() -> dict:
    return json.loads((FIXTURES / "golden_meta.json").read_text())


@pytest.fixture(scope="session")
def model_config() -> dict:
    return json.loads((FIXTURES / "model_config.json").read_text())


@pytest.fixture(scope="session")
def raw_checkpoint() -> dict[str, torch.Tensor]:
    from cinedub_diffusers.conversion import load_checkpoint

    return load_checkpoint(FIXTURES / "official_tiny.ckpt")


@pytest.fixture(scope="session")
def converted(raw_checkpoint, model_config):
    """(transformer, vae) converted in memory from the fixture checkpoint (non-EMA, as the goldens)."""
    from cinedub_diffusers.conversion import convert_state_dict

    return convert_state_dict(
        raw_checkpoint, model_config, audio_prompt_embed_dim=TINY_T5_WIDTH, transcript_embed_dim=TINY_T5GEMMA_WIDTH
    )
