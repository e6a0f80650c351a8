"""A saved pipeline loads in a new process (which has imported nothing but `cinedub_diffusers`), for every component
class the package ships, and `cinedub dub --model FOLDER` runs on it."""

import json
import os
import shutil
import subprocess
import sys

import pytest

from _helpers import convert_tiny
from cinedub_diffusers import CineDubPipeline
from cinedub_diffusers.testing import make_test_video, tiny_pipeline

LOAD_IN_FRESH_PROCESS = """
import json, sys
from cinedub_diffusers import CineDubPipeline
pipe = CineDubPipeline.from_pretrained(sys.argv[1])
print(json.dumps({name: type(component).__name__ for name, component in pipe.components.items()}))
"""


def _fresh_python(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, timeout=300)


@pytest.fixture(scope="module")
def saved_folders(tmp_path_factory) -> dict[str, object]:
    """The tiny random pipeline; a pipeline freshly converted from the official fixture, and the same loaded and
    saved again."""
    root = tmp_path_factory.mktemp("saved")
    tiny_pipeline().save_pretrained(root / "tiny")
    converted = convert_tiny(root / "converted")
    CineDubPipeline.from_pretrained(converted).save_pretrained(root / "resaved")
    return {"tiny": root / "tiny", "converted": converted, "resaved": root / "resaved"}


@pytest.mark.parametrize("name", ["tiny", "converted", "resaved"])
def test_saved_pipeline_loads_in_a_fresh_interpreter(saved_folders, name):
    folder = saved_folders[name]
    recorded = json.loads((folder / "model_index.json").read_text())
    done = _fresh_python("-c", LOAD_IN_FRESH_PROCESS, str(folder))
    assert done.returncode == 0, done.stderr[-2000:]
    loaded = json.loads(done.stdout.strip().splitlines()[-1])
    for component, (_, class_name) in ((k, v) for k, v in recorded.items() if isinstance(v, list) and v[1]):
        assert loaded[component] == class_name, component
    # between them the folders hold every component class the package ships
    if name == "tiny":
        assert {"CineDubTransformer1DModel", "SynchformerVisionModel"} <= set(loaded.values())
    else:
        assert "CineDubAutoencoderOobleck" in loaded.values()


def test_a_folder_saved_before_the_models_moved_loads_in_a_fresh_interpreter(saved_folders, tmp_path):
    """Folders saved before models/transformers/ and models/autoencoders/ name the old modules in model_index.json."""
    folder = shutil.copytree(saved_folders["converted"], tmp_path / "old")
    index = json.loads((folder / "model_index.json").read_text())
    index["transformer"][0] = "cinedub_diffusers.models.transformer_cinedub"
    index["vae"][0] = "cinedub_diffusers.models.autoencoder_cinedub"
    (folder / "model_index.json").write_text(json.dumps(index))
    done = _fresh_python("-c", LOAD_IN_FRESH_PROCESS, str(folder))
    assert done.returncode == 0, done.stderr[-2000:]
    loaded = json.loads(done.stdout.strip().splitlines()[-1])
    assert loaded["transformer"] == "CineDubTransformer1DModel" and loaded["vae"] == "CineDubAutoencoderOobleck"


def test_cinedub_dub_runs_on_a_saved_folder_in_a_fresh_process(saved_folders, tmp_path):
    video = make_test_video(tmp_path / "scene.mp4", seconds=1.0)
    cli = shutil.which("cinedub")
    done = subprocess.run(
        [
            cli,
            "dub",
            str(video),
            "--transcript",
            "A man says: <S>Hi.<E>",
            "--model",
            str(saved_folders["tiny"]),
            "--steps",
            "1",
            "--out",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "out" / "scene.wav").is_file()
