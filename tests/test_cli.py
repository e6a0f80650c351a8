"""The `cinedub` command: help without heavy imports, `cinedub convert` end to end through the console script."""

import shutil
import subprocess
import sys

from _helpers import FIXTURES


def test_top_level_help_imports_no_torch():
    code = (
        "import sys\nfrom cinedub_diffusers.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
        "print('heavy' if {'torch', 'diffusers', 'transformers'} & set(sys.modules) else 'light')"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "convert" in result.stdout and result.stdout.strip().endswith("light")


def test_cinedub_convert_writes_a_folder_and_reports_bad_input(tmp_path):
    cinedub = shutil.which("cinedub") or _not_installed()
    args = [
        cinedub,
        "convert",
        "--checkpoint",
        str(FIXTURES / "official_tiny.safetensors"),
        "--model-config",
        str(FIXTURES / "model_config.json"),
        "--text-encoder",
        str(FIXTURES / "weights/google/t5gemma-ml-ml-ul2"),
        "--audio-text-encoder",
        str(FIXTURES / "weights/google/flan-t5-base"),
        "--output",
        str(tmp_path / "model"),
    ]
    ok = subprocess.run(args, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert (tmp_path / "model" / "transformer" / "config.json").is_file()

    again = subprocess.run(args, capture_output=True, text=True)  # refuses to overwrite
    assert again.returncode == 1 and "pass --overwrite" in again.stdout

    missing = subprocess.run(
        args[:3] + [str(tmp_path / "nope.ckpt")] + args[4:-1] + [str(tmp_path / "m2")], capture_output=True, text=True
    )
    assert missing.returncode == 1 and "no such file" in missing.stdout and not (tmp_path / "m2").exists()


def _not_installed():  # pragma: no cover
    raise AssertionError("the `cinedub` console script is not installed: run scripts/setup.sh")


def test_cinedub_synth_writes_a_corpus_and_refuses_to_overwrite(tmp_path):
    import json

    cinedub = shutil.which("cinedub") or _not_installed()
    args = [
        cinedub,
        "synth",
        "--out",
        str(tmp_path / "corpus"),
        "--clips",
        "2",
        "--seed",
        "5",
        "--duration",
        "3",
        "--speakers",
        "2",
        "--no-sfx",
        "--workers",
        "1",
    ]
    ok = subprocess.run(args, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    rows = [json.loads(line) for line in (tmp_path / "corpus" / "manifest.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(r["task"] == "v2s" and len(r["speakers"]) == 2 for r in rows)
    assert all(r["duration"] == 3.0 and r["text_prompt"] == "clean speech" for r in rows)
    assert "(corpus version 3)" in ok.stdout and all(r["corpus_version"] == 3 for r in rows)
    again = subprocess.run(args, capture_output=True, text=True)
    assert again.returncode == 1 and "pass --overwrite" in again.stderr
    bad = subprocess.run(args[:10] + ["--speakers", "4"], capture_output=True, text=True)
    assert bad.returncode == 1 and "--speakers must be within 1-3" in bad.stderr


# ----------------------------------------------------------------------------------------------------------------------
# `cinedub dub` end to end, in process (tiny-random: random weights, what is tested is the command)
# ----------------------------------------------------------------------------------------------------------------------

# the demo's own clip's transcript (scripts/demo.sh, cinedub synth --seed 0): 237 bytes for tiny-random's ByT5
DEMO_TRANSCRIPT = (
    "The red round character on the left, an American man with a low, husky voice, says: <S>Let me see the map.<E> "
    "The blue triangle character on the right, an American woman with a soft voice, speaks quickly: <S>Set white in "
    "V one again.<E>"
)


def test_dub_takes_features_an_output_file_name_and_says_what_it_drops(tmp_path, capfd):
    """--clip-features / --sync-features replace the frames (a 0.4 s clip, too short to encode, dubs with them);
    `--out NAME.mp4` names the dubbed video (NAME.wav beside it, no folder); a third voice is dropped and 0.2 s voices
    warn; none of our own noise (tiny-random's truncation warning, diffusers' float32-modules warning) is printed."""
    import warnings

    import numpy as np
    import soundfile as sf

    from cinedub_diffusers.cli import main
    from cinedub_diffusers.media import load_audio, video_duration
    from cinedub_diffusers.testing import make_test_video

    video = make_test_video(tmp_path / "short.mp4", seconds=0.4, size=(64, 48))
    np.save(tmp_path / "clip.npy", np.zeros((3, 32), np.float32))
    np.save(tmp_path / "sync.npy", np.zeros((10, 24), np.float32))
    sf.write(tmp_path / "tiny.wav", 0.1 * np.sin(np.arange(3200) / 7), 16000)
    voices = ",".join(str(tmp_path / "tiny.wav") for _ in range(3))
    argv = [
        "dub",
        "--model",
        "tiny-random",
        str(video),
        "--transcript",
        DEMO_TRANSCRIPT,
        "--steps",
        "1",
        "--guidance",
        "1",
        "--dtype",
        "bfloat16",
        "--reference-audio",
        voices,
        "--out",
        str(tmp_path / "my_dub.mp4"),
        "--clip-features",
        str(tmp_path / "clip.npy"),
        "--sync-features",
        str(tmp_path / "sync.npy"),
    ]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(argv) == 0, capfd.readouterr().err
    err = capfd.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir() if p.stem == "my_dub") == ["my_dub.mp4", "my_dub.wav"]
    assert len(load_audio(tmp_path / "my_dub.wav")) == round(video_duration(video) * 16000)
    assert f"warning: --reference-audio: the model clones at most 2 voices; ignoring {tmp_path / 'tiny.wav'}" in err
    assert "warning: --reference-audio: the voices (0.20 s and 0.20 s) fill only 0.40 s of the 3 s" in err
    assert "kept in float32" not in err and "Traceback" not in err
    assert not [w for w in caught if "tokens long" in str(w.message)]
    assert main(argv) == 1 and "my_dub.wav exists; pass --overwrite" in capfd.readouterr().err


def test_dub_loads_a_saved_model_without_deprecation_noise(tmp_path, capfd):
    """A converted folder loads with `dtype=` (no `torch_dtype` FutureWarning) and one loading bar, not one per
    text encoder."""
    import warnings

    from cinedub_diffusers.cli import main
    from cinedub_diffusers.testing import make_test_video, tiny_pipeline

    tiny_pipeline().save_pretrained(tmp_path / "model")
    video = make_test_video(tmp_path / "scene.mp4", seconds=1.0, size=(64, 48))
    argv = [
        "dub",
        "--model",
        "tiny-random",
        str(video),
        "--transcript",
        "A man says: <S>Hi.<E>",
        "--steps",
        "1",
        "--guidance",
        "1",
        "--model",
        str(tmp_path / "model"),
        "--out",
        str(tmp_path / "out"),
    ]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(argv) == 0, capfd.readouterr().err
    err = capfd.readouterr().err
    assert not [w for w in caught if "torch_dtype" in str(w.message)]
    assert "Loading pipeline components" in err and "Loading weights" not in err
    assert (tmp_path / "out" / "scene.wav").is_file()
