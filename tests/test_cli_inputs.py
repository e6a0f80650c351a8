"""Bad input to `cinedub dub | synth | convert` is one `error:` line, found before any model loads; output folders
are created with the user's umask. In process (`main([...])`): no subprocess, no model unless a test needs one."""

import json
import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from transformers import T5Config, T5EncoderModel

from _helpers import FIXTURES, TINY_AUDIO_TEXT_ENCODER, TINY_CHECKPOINT, TINY_MODEL_CONFIG
from cinedub_diffusers._files import check_output_folder, check_writable_folder, staged_folder
from cinedub_diffusers.cli import main
from cinedub_diffusers.conversion import ConversionError, convert_state_dict
from cinedub_diffusers.testing import TINY_T5_WIDTH, make_test_video

LOADED = "random weights"  # what load_pipeline prints as it builds tiny-random: absent = the model never loaded
TRANSCRIPT = "A man says: <S>Hello there.<E>"


@pytest.fixture(scope="module")
def media(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("media")
    make_test_video(folder / "clip.mp4", seconds=1.0)
    make_test_video(folder / "long.mp4", seconds=12.0, size=(64, 48))
    (folder / "notes.mp4").write_text("not a video")
    (folder / "notes.wav").write_text("not audio")
    (folder / "file.txt").write_text("a file")
    np.save(folder / "clip32.npy", np.zeros((8, 32), np.float32))
    np.save(folder / "clip1024.npy", np.zeros((8, 1024), np.float32))
    np.save(folder / "sync24.npy", np.zeros((24, 24), np.float32))
    return folder


def _dub(media: Path, *extra: str, transcript: str = TRANSCRIPT) -> list[str]:
    return [
        "dub",
        "--model",
        "tiny-random",
        str(media / "clip.mp4"),
        "--transcript",
        transcript,
        "--steps",
        "1",
        *extra,
    ]


def _error(capsys, argv: list[str], code: int = 1) -> str:
    """Run `cinedub ARGV`, expect `code` and one error line and no model load; return that line."""
    try:
        assert main(argv) == code
    except SystemExit as exit:  # argparse: usage errors
        assert exit.code == code
    err = capsys.readouterr().err
    assert LOADED not in err and "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and "error: " in lines[0], err  # one line: no usage block, no traceback
    return lines[0]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--steps", "0"], "argument --steps: must be at least 1, got 0"),
        (["--guidance", "-3"], "argument --guidance: must be a finite number >= 0"),
        (["--guidance", "nan"], "argument --guidance: must be a finite number >= 0"),
        (["--seed", str(2**64)], "argument --seed: must be within 0 to 2**64 - 1"),
        (["--seed", "-1"], "argument --seed: must be within 0 to 2**64 - 1"),
    ],
)
def test_out_of_range_numbers_are_usage_errors(capsys, media, extra, message):
    assert message in _error(capsys, _dub(media, *extra), code=2)


@pytest.mark.parametrize(
    "extra, transcript, message",
    [
        ([], "A man: <S>unclosed", "--transcript: <S> without a closing <E>"),
        ([], "Just narration", "--transcript: no <S>...<E> utterance"),
        (["--task", "v2sa"], TRANSCRIPT, "v2sa request needs both a <S>...<E> transcript (--transcript) and a sound"),
        (["--reference-audio", "nope.wav"], TRANSCRIPT, "--reference-audio: no such file: nope.wav"),
        (["--reference-audio", "{media}/notes.wav"], TRANSCRIPT, "--reference-audio: "),
        (["--device", "cuda:banana"], TRANSCRIPT, "--device: 'cuda:banana' is not a torch device"),
        (["--device", "meta"], TRANSCRIPT, "--device meta: cinedub runs on cpu, cuda, mps or xpu"),
        (["--model", "{media}"], TRANSCRIPT, "is not a converted CineDub folder (no model_index.json)"),
        (["--model", "./nope"], TRANSCRIPT, "--model: no such folder: ./nope"),
        (["--clip-features", "{media}/clip32.npy"], TRANSCRIPT, "--clip-features and --sync-features go together"),
        (
            ["--clip-features", "{media}/clip1024.npy", "--sync-features", "{media}/sync24.npy"],
            TRANSCRIPT,
            "clip1024.npy is [8, 1024], but the model takes [T, 32] CLIP features (8 per second)",
        ),
        (["--out", "{media}/file.txt/out"], TRANSCRIPT, "--out: cannot create"),
        (["--out", "{media}/dub.mp3"], TRANSCRIPT, "--out {media}/dub.mp3: cinedub writes a WAV and a copy"),
    ],
)
def test_dub_input_errors_come_before_the_model(capsys, media, extra, transcript, message):
    extra = [e.replace("{media}", str(media)) for e in extra]
    line = _error(capsys, _dub(media, *extra, transcript=transcript))
    assert message.replace("{media}", str(media)) in line


@pytest.mark.parametrize(
    "video, message",
    [
        ("notes.mp4", "not a media file"),
        ("nope.mp4", "VIDEO: no such file"),
    ],
)
def test_dub_refuses_a_video_it_cannot_use_before_the_model(capsys, media, video, message):
    argv = [
        "dub",
        "--model",
        "tiny-random",
        str(media / video),
        "--transcript",
        TRANSCRIPT,
        "--out",
        str(media / "out"),
    ]
    assert message in _error(capsys, argv)
    assert not (media / "out").exists()


def test_cuda_on_a_machine_without_it_is_one_line(capsys, media):
    import torch

    if torch.cuda.is_available():  # pragma: no cover - a GPU machine: check a device index it lacks instead
        line = _error(capsys, _dub(media, "--device", f"cuda:{torch.cuda.device_count()}"))
        assert "there are only" in line
        return
    line = _error(capsys, _dub(media, "--device", "cuda"))
    assert "--device cuda: CUDA is not available here" in line and "use --device cpu" in line
    if not torch.version.cuda:
        assert "this torch build has no CUDA support" in line


def test_a_model_folder_is_read_before_it_loads(capsys, media, tmp_path):
    """The model's own window and its missing encoders are known from its folder's JSON files."""
    folder = tmp_path / "model"
    (folder / "transformer").mkdir(parents=True)
    components = {
        "transformer": ["cinedub_diffusers", "CineDubTransformer1DModel"],
        "text_encoder": [None, None],
        "tokenizer": [None, None],
        "image_encoder": ["transformers", "CLIPVisionModelWithProjection"],
        "video_encoder": ["cinedub_diffusers", "SynchformerVisionModel"],
    }
    (folder / "model_index.json").write_text(json.dumps({"_class_name": "CineDubPipeline", **components}))
    (folder / "transformer" / "config.json").write_text(json.dumps({"sample_frames": 20, "latent_frame_rate": 25}))
    line = _error(capsys, _dub(media, "--model", str(folder)))
    assert "has no text_encoder / tokenizer to encode the transcript: convert it with --text-encoder" in line
    components.update(text_encoder=["transformers", "T5GemmaEncoderModel"], tokenizer=["transformers", "X"])
    (folder / "model_index.json").write_text(json.dumps({"_class_name": "CineDubPipeline", **components}))
    line = _error(capsys, _dub(media, "--model", str(folder)))
    assert "VIDEO: the clip lasts 1.00 s but the model generates 0.8 s at a time" in line


def test_dub_refuses_existing_outputs_without_overwrite(capsys, media, tmp_path):
    named = tmp_path / "my_dub.mp4"
    named.write_bytes(b"the user's file")
    line = _error(capsys, _dub(media, "--out", str(named)))
    assert f"{named} exists; pass --overwrite" in line and named.read_bytes() == b"the user's file"


def test_checks_run_without_importing_diffusers(media):
    """A fresh interpreter: an input error is reported before diffusers (the model's first import) is imported."""
    code = (
        "import sys\nfrom cinedub_diffusers.cli import main\n"
        f"rc = main(['dub', {str(media / 'long.mp4')!r}, '--transcript', 'A: <S>Hi.<E>', '--speaker-descriptions', "
        "'Zed=a cat'])\n"
        "print(rc, sorted({'diffusers', 'transformers'} & set(sys.modules)))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.stdout.strip() == "1 []", done.stdout + done.stderr
    assert done.stderr.count("\n") == 1 and "Zed speak(s) no segment" in done.stderr  # a long video's plan, too


# ----------------------------------------------------------------------------------------------------------------------
# Output folders: writability before work, the user's umask
# ----------------------------------------------------------------------------------------------------------------------


def _unwritable(tmp_path: Path) -> Path:
    """A folder this process cannot create things in, root or not."""
    if os.geteuid() != 0:
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        return locked
    if Path("/sys").is_dir():  # root may write anywhere but in sysfs
        return Path("/sys")
    pytest.skip("no folder is read-only to root here")


def test_output_folders_that_cannot_be_written_are_refused(tmp_path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    with pytest.raises(ValueError, match=r"--out: cannot create .*file.txt/sub: .*file.txt .on the way to .*is a file"):
        check_writable_folder(blocker / "sub", "--out")
    with pytest.raises(ValueError, match="--output: .*file.txt exists and is not a folder"):
        check_output_folder(blocker, overwrite=False)
    with pytest.raises(ValueError, match="--out: cannot write in"):
        check_writable_folder(_unwritable(tmp_path) / "cinedub-out", "--out")
    check_writable_folder(tmp_path / "new" / "deeper", "--out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt"]  # the probe leaves nothing behind


def test_synth_and_convert_refuse_an_unwritable_out_in_one_line(capsys, tmp_path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    synth = ["synth", "--out", str(blocker / "corpus"), "--clips", "1", "--duration", "1", "--workers", "1"]
    assert "--out: cannot create" in _error(capsys, synth)
    convert = [
        "convert",
        "--checkpoint",
        str(FIXTURES / "official_tiny.safetensors"),
        "--model-config",
        str(FIXTURES / "model_config.json"),
        "--output",
        str(blocker / "model"),
    ]
    assert main(convert) == 1
    out = capsys.readouterr().out
    assert "--output: cannot create" in out and "Traceback" not in out
    synth[2] = str(_unwritable(tmp_path) / "corpus")
    assert "--out: cannot write in" in _error(capsys, synth)


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o002])
def test_staged_folders_get_the_umask_and_replaced_ones_keep_their_mode(tmp_path, umask):
    old = os.umask(umask)
    try:
        with staged_folder(tmp_path / "new") as tmp:
            (tmp / "a").write_text("a")
        assert stat.S_IMODE((tmp_path / "new").stat().st_mode) == 0o777 & ~umask
        (tmp_path / "new").chmod(0o711)
        with staged_folder(tmp_path / "new") as tmp:
            (tmp / "b").write_text("b")
        assert stat.S_IMODE((tmp_path / "new").stat().st_mode) == 0o711
        assert [p.name for p in (tmp_path / "new").iterdir()] == ["b"]
    finally:
        os.umask(old)


def test_synth_output_folder_follows_the_umask(capsys, tmp_path):
    old = os.umask(0o022)
    try:
        argv = [
            "synth",
            "--out",
            str(tmp_path / "corpus"),
            "--clips",
            "1",
            "--duration",
            "1",
            "--speakers",
            "1",
            "--no-sfx",
            "--workers",
            "1",
        ]
        assert main(argv) == 0, capsys.readouterr().err
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "corpus").stat().st_mode) == 0o755


# ----------------------------------------------------------------------------------------------------------------------
# Converting without the text encoders
# ----------------------------------------------------------------------------------------------------------------------


def test_converting_without_the_text_encoders_names_the_missing_flag(raw_checkpoint, model_config, capsys, tmp_path):
    """The library names the encoder's argument, the command line its flag; nothing is written."""
    with pytest.raises(ConversionError, match="^audio_text_encoder is missing: .* takes 24-wide encoder states"):
        convert_state_dict(raw_checkpoint, model_config)
    with pytest.raises(ConversionError, match="^text_encoder is missing: the checkpoint's transcript projection"):
        convert_state_dict(raw_checkpoint, model_config, audio_prompt_embed_dim=TINY_T5_WIDTH)
    with pytest.raises(ConversionError, match="^audio_text_encoder: that encoder gives 16-wide states, but .* 24"):
        convert_state_dict(raw_checkpoint, model_config, audio_prompt_embed_dim=16)

    narrow = tmp_path / "flan-t5-16"  # a 16-wide flan-T5 where the checkpoint takes 24
    config = T5Config.from_pretrained(TINY_AUDIO_TEXT_ENCODER)
    config.d_model = 16
    T5EncoderModel(config).save_pretrained(narrow)
    for name in ("tokenizer.json", "tokenizer_config.json"):
        shutil.copy(Path(TINY_AUDIO_TEXT_ENCODER) / name, narrow / name)
    convert = [
        "convert",
        "--checkpoint",
        str(TINY_CHECKPOINT),
        "--model-config",
        str(TINY_MODEL_CONFIG),
        "--output",
        str(tmp_path / "model"),
    ]
    for extra, message in (
        ([], "--audio-text-encoder is missing: .* takes 24-wide encoder states"),
        (["--audio-text-encoder", TINY_AUDIO_TEXT_ENCODER], "--text-encoder is missing: the checkpoint's transcript"),
        (["--audio-text-encoder", str(narrow)], "--audio-text-encoder: that encoder gives 16-wide states, but .* 24"),
    ):
        assert main([*convert, *extra]) == 1
        assert re.search(f"^error: {message}", capsys.readouterr().out, re.MULTILINE)
    assert not (tmp_path / "model").exists()


def test_batch_refuses_an_unusable_run_before_any_row(capsys, media, tmp_path):
    requests = tmp_path / "requests.jsonl"
    requests.write_text(json.dumps({"video_path": str(media / "clip.mp4"), "trans_cap": TRANSCRIPT}) + "\n")
    batch = ["batch", "--model", "tiny-random", str(requests), "--steps", "1"]
    assert "--out: cannot create" in _error(capsys, [*batch, "--out", str(media / "file.txt" / "out")])
    assert "--out: cannot write in" in _error(capsys, [*batch, "--out", str(_unwritable(tmp_path) / "out")])
    assert "REQUESTS: no such file" in _error(
        capsys, ["batch", "--model", "tiny-random", str(tmp_path / "nope.jsonl"), "--out", "x"]
    )
    line = _error(capsys, [*batch, "--out", str(tmp_path / "out"), "--resume", "--overwrite"], code=2)
    assert "--resume keeps the rows done, --overwrite redoes them" in line
    assert not (tmp_path / "out").exists()


def test_one_rule_tells_a_hub_repo_id_from_a_path(tmp_path):
    from cinedub_diffusers._files import is_hub_repo_id

    assert is_hub_repo_id("google/flan-t5-base") and is_hub_repo_id("cinedub/tiny-random")
    (tmp_path / "org").mkdir()
    local = tmp_path / "org" / "name"
    local.mkdir()
    for path in ("./models/x", "/abs/x", "~/x", "a/b/c", "plain", str(local)):
        assert not is_hub_repo_id(path), path
