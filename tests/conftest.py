"""Shared fixtures (the official golden tensors, the converted tiny model) and the golden-parity report; the helpers
the test modules share are in _helpers.py. Nothing here downloads."""

import os
import sys
from pathlib import Path

# training/ first on the path, as `python training/X.py` has it: the scripts import their sibling harness.py
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "training"))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")

import json  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

from _helpers import FIXTURES, PARITY_REPORT  # noqa: E402
from cinedub_diffusers.conversion import convert_state_dict, load_checkpoint  # noqa: E402
from cinedub_diffusers.testing import TINY_T5_WIDTH, TINY_T5GEMMA_WIDTH  # noqa: E402


def pytest_terminal_summary(terminalreporter):
    if PARITY_REPORT:
        terminalreporter.write_sep("-", "golden parity: max |diff| / max |golden|")
        for name, error in sorted(PARITY_REPORT.items()):
            terminalreporter.write_line(f"{name:<48} {error:.2e}")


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
    return load_checkpoint(FIXTURES / "official_tiny.ckpt")


@pytest.fixture(scope="session")
def converted(raw_checkpoint, model_config):
    """(transformer, vae) converted in memory from the fixture checkpoint (non-EMA, as the goldens)."""
    return convert_state_dict(
        raw_checkpoint, model_config, audio_prompt_embed_dim=TINY_T5_WIDTH, transcript_embed_dim=TINY_T5GEMMA_WIDTH
    )


@pytest.fixture(scope="module")
def pipe():
    """The tiny random pipeline (seed 0, the released 10 s window), one per test module, without progress bars.
    Modules that need another pipeline define their own `pipe`."""
    from cinedub_diffusers.testing import tiny_pipeline

    pipe = tiny_pipeline(seed=0)
    pipe.set_progress_bar_config(disable=True)
    return pipe


@pytest.fixture(scope="module")
def one_thread():
    """Tiny tensor ops on one thread (on a busy machine, thread wake-ups cost more than the work); a module opts in
    with `pytestmark = pytest.mark.usefixtures("one_thread")`."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def clips(tmp_path_factory) -> Path:
    """A folder of five 1 s tones and a silent file (skipped by train_vae: nothing to learn), for VAE training."""
    import numpy as np

    from cinedub_diffusers.media import write_wav

    folder = tmp_path_factory.mktemp("vae_clips")
    rng = np.random.default_rng(0)
    t = np.arange(16000) / 16000
    for i in range(5):
        tone = 0.3 * np.sin(2 * np.pi * (200 + 100 * i) * t) * (rng.random() + 0.5)
        write_wav(folder / f"clip{i}.wav", tone.astype(np.float32), 16000)
    write_wav(folder / "silent.wav", np.zeros(8000, np.float32), 16000)
    return folder
