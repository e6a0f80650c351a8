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


def test_cinedub_synth_writes_a_corpus_and_refuses_to_overwrite(tmp_path):
    import json

    cinedub = shutil.which("cinedub") or _not_installed()
    args = [cinedub, "synth", "--out", str(tmp_path / "corpus"), "--clips", "2", "--seed", "5", "--duration", "3",
            "--speakers", "2", "--no-sfx", "--workers", "1"]  # fmt: skip
    ok = subprocess.run(args, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    rows = [json.loads(line) for line in (tmp_path / "corpus" / "manifest.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(r["task"] == "v2s" and len(r["speakers"]) == 2 for r in rows)
    assert all(r["duration"] == 3.0 and r["text_prompt"] == "clean speech" for r in rows)
    again = subprocess.run(args, capture_output=True, text=True)
    assert again.returncode == 1 and "pass --overwrite" in again.stderr
    bad = subprocess.run(args[:10] + ["--speakers", "4"], capture_output=True, text=True)
    assert bad.returncode == 1 and "--speakers must be within 1-3" in bad.stderr
