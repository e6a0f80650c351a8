"""The `cinedub` command: help without heavy imports, `cinedub convert` end to end through the console script."""

import shutil
import subprocess
import sys

from conftest import FIXTURES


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
        cinedub, "convert",
        "--checkpoint", str(FIXTURES / "official_tiny.safetensors"),
        "--model-config", str(FIXTURES / "model_config.json"),
        "--text-encoder", str(FIXTURES / "weights/google/t5gemma-ml-ml-ul2"),
        "--audio-text-encoder", str(FIXTURES / "weights/google/flan-t5-base"),
        "--output", str(tmp_path / "model"),
    ]  # fmt: skip
    ok = subprocess.run(args, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert (tmp_path / "model" / "transformer" / "config.json").is_file()

    again = subprocess.run(args, capture_output=True, text=True)  # refuses to overwrite
    assert again.returncode == 1 and "pass --overwrite" in again.stdout

    missing = subprocess.run(args[:3] + [str(tmp_path / "nope.ckpt")] + args[4:-1] + [str(tmp_path / "m2")],
                             capture_output=True, text=True)  # fmt: skip
    assert missing.returncode == 1 and "no such file" in missing.stdout and not (tmp_path / "m2").exists()


def _not_installed():  # pragma: no cover
    raise AssertionError("the `cinedub` console script is not installed: run scripts/setup.sh")
