"""`cinedub batch` with tiny-random, in process: unique output names, results.jsonl row by row, Ctrl-C and --resume,
errors that name the line and the id, the released example rows unchanged, and checks before the model loads."""

import _thread
import json
import signal
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from _helpers import RELEASED_ROWS
from cinedub_diffusers.cli import main
from cinedub_diffusers.media import load_audio
from cinedub_diffusers.testing import make_test_video

LOADED = "random weights"  # printed by load_pipeline as it builds tiny-random
SPEECH = "A man says: <S>Hello there.<E>"


def _rows(path: Path, rows: list) -> Path:
    path.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in rows))
    return path


def _results(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]


def _batch(requests: Path, out: Path, *extra: str) -> int:
    """One step without CFG (guidance 1): the cheapest run; what is tested is the batch, not the audio."""
    return main(
        ["batch", "--model", "tiny-random", str(requests), "--out", str(out), "--steps", "1", "--guidance", "1", *extra]
    )


@pytest.fixture(scope="module")
def released(tmp_path_factory) -> Path:
    """A copy of the released repository's layout: examples/*.jsonl naming examples/assets/... from the root."""
    root = tmp_path_factory.mktemp("cinedub_infer")
    for rows in RELEASED_ROWS.values():
        for row in rows:
            (root / row["video_path"]).parent.mkdir(parents=True, exist_ok=True)
            make_test_video(root / row["video_path"], seconds=1.0, size=(64, 48))
            if "ref_wav" in row:
                sf.write(root / row["ref_wav"], 0.1 * np.sin(np.arange(64000) / 7), 16000)
    for name, rows in RELEASED_ROWS.items():
        _rows(root / "examples" / f"{name}.jsonl", rows)
    return root


def test_the_released_example_rows_run_unchanged(capsys, released, monkeypatch, tmp_path):
    """examples/v2sa.jsonl's first row (narration after its last utterance) and examples/v2s_ap.jsonl's (a ref_wav),
    from the released repository's root as its scripts run; every released row is validated in test_validation."""
    monkeypatch.chdir(released)
    rows = [RELEASED_ROWS["v2sa"][0], RELEASED_ROWS["v2s_ap"][0]]
    requests = _rows(released / "examples" / "two.jsonl", rows)
    assert _batch(requests.relative_to(released), tmp_path / "out") == 0, capsys.readouterr().err
    results = _results(tmp_path / "out")
    assert [(r["status"], r["task"]) for r in results] == [("ok", "v2sa"), ("ok", "v2s")]
    for number, (result, row) in enumerate(zip(results, rows), start=1):
        assert result["line"] == number and result["id"] == f"line{number}-{Path(row['video_path']).stem}"
        assert len(load_audio(tmp_path / "out" / result["wav"])) == 16000
        assert (tmp_path / "out" / result["mp4"]).is_file()


def test_rows_on_one_video_get_their_own_outputs_and_errors_name_line_and_id(capsys, tmp_path):
    video = make_test_video(tmp_path / "scene.mp4", seconds=1.0, size=(64, 48))
    rows = [
        {"video_path": "scene.mp4", "trans_cap": SPEECH, "text_prompt": "clean speech"},
        {"video_path": "scene.mp4", "trans_cap": "none_speech", "text_prompt": "Rain on a tin roof."},
        "",
        {"id": "broken", "video_path": "scene.mp4", "trans_cap": "A man: <S>unclosed", "text_prompt": "clean speech"},
        "{not json",
        {"id": "twice", "video_path": "gone.mp4", "trans_cap": SPEECH},
        {"id": "twice", "video_path": "scene.mp4", "trans_cap": SPEECH},
    ]
    requests = _rows(tmp_path / "requests.jsonl", rows)
    out = tmp_path / "out"
    (out).mkdir()
    (out / "results.jsonl").write_text("an earlier run\n")
    assert _batch(requests, out) == 1
    assert "results.jsonl exists from an earlier run; pass --resume" in capsys.readouterr().err
    assert _batch(requests, out, "--overwrite") == 2  # some rows failed
    err = capsys.readouterr().err
    results = _results(out)
    assert [(r["line"], r["status"]) for r in results] == [
        (1, "ok"),
        (2, "ok"),
        (4, "error"),
        (5, "error"),
        (6, "error"),
        (7, "error"),
    ]
    first, second = (load_audio(out / r["wav"]) for r in results[:2])
    assert results[0]["wav"] == "line1-scene.wav" and results[1]["wav"] == "line2-scene.wav"
    assert not np.array_equal(first, second)  # two rows, two dubs: neither overwrote the other
    assert "error: line 4 (id broken): <S> without a closing <E>" in err
    assert "error: line 5: not valid JSON" in err
    assert "error: line 7 (id twice): line 6 has the same id 'twice'" in err
    assert results[2]["error"].startswith("<S> without a closing <E>") and video.is_file()
    assert "Traceback" not in err and "rows: 100%" in err  # a progress bar over rows


def test_checks_run_before_the_model_and_warnings_name_the_row(capsys, tmp_path):
    make_test_video(tmp_path / "scene.mp4", seconds=1.0, size=(64, 48))
    make_test_video(tmp_path / "long.mp4", seconds=12.0, size=(64, 48))
    sf.write(tmp_path / "a.wav", 0.1 * np.sin(np.arange(64000) / 7), 16000)
    sf.write(tmp_path / "tiny.wav", 0.1 * np.sin(np.arange(3200) / 7), 16000)
    bad = [
        {"id": "long", "video_path": "long.mp4", "trans_cap": SPEECH},
        {"id": "gone", "video_path": "nope.mp4", "trans_cap": SPEECH},
        {"id": "dur", "video_path": "scene.mp4", "trans_cap": SPEECH, "dur": 11},
        {"id": "half", "video_path": "scene.mp4", "trans_cap": SPEECH, "clip_feature": "c.npy"},
    ]
    out = tmp_path / "bad"
    assert _batch(_rows(tmp_path / "bad.jsonl", bad), out) == 2
    err = capsys.readouterr().err
    assert LOADED not in err  # every row failed its checks: the model was never loaded
    assert "line 1 (id long): video_path: the clip lasts 12.00 s but the model generates 10 s" in err
    assert "line 2 (id gone): video_path: no such file: nope.mp4" in err
    assert "line 3 (id dur): dur: the clip lasts 11.00 s" in err
    assert "line 4 (id half): the row gives a .npy clip_feature but no .npy for the other" in err
    assert [r["status"] for r in _results(out)] == ["error"] * 4

    # three speakers (CineDub-Synth rows have up to 3): the third is dropped, and said so; 0.2 s voices warn
    rows = [
        {"id": "three", "video_path": "scene.mp4", "trans_cap": SPEECH, "ref_wav": ["tiny.wav", "tiny.wav", "a.wav"]}
    ]
    out = tmp_path / "voices"
    assert _batch(_rows(tmp_path / "voices.jsonl", rows), out) == 0
    err = capsys.readouterr().err
    assert f"warning: line 1 (id three): ref_wav: the model clones at most 2 voices; ignoring {tmp_path}" in err
    assert "warning: line 1 (id three): ref_wav: the voices (0.20 s and 0.20 s) fill only 0.40 s of the 3 s" in err
    (three,) = _results(out)
    assert three["status"] == "ok" and len(three["warnings"]) == 2 and "ignoring" in three["warnings"][0]


def test_precomputed_features_run_without_the_video_frames(capsys, tmp_path):
    """A row's .npy features (CLIP [T, D] at 8/s, Synchformer [T, D] at 24/s) replace the frames: a 0.4 s clip,
    too short to encode, dubs with them; the wav is the row's `dur` long. A `feature` naming the video itself (the
    released default) encodes the frames, and `[video, ranges]` masks those ranges of what it encodes."""
    make_test_video(tmp_path / "short.mp4", seconds=0.4, size=(64, 48))
    make_test_video(tmp_path / "scene.mp4", seconds=1.0, size=(64, 48))
    np.save(tmp_path / "clip.npy", np.random.default_rng(0).standard_normal((8, 32)).astype(np.float32))
    np.save(tmp_path / "sync.npy", np.random.default_rng(1).standard_normal((24, 24)).astype(np.float32))
    masked = ["scene.mp4", [[0.0, 1.0]]]
    rows = [
        {
            "id": "npy",
            "video_path": "short.mp4",
            "trans_cap": SPEECH,
            "clip_feature": "clip.npy",
            "sync_feature": ["sync.npy", [[0.2, 0.4]]],
            "dur": 1.0,
        },
        {"id": "frames", "video_path": "short.mp4", "trans_cap": SPEECH},
        {
            "id": "video",
            "video_path": "scene.mp4",
            "trans_cap": SPEECH,
            "feature": {"clip": "scene.mp4", "sync": "scene.mp4"},
        },
        {"id": "masked", "video_path": "scene.mp4", "trans_cap": SPEECH, "feature": {"clip": masked, "sync": masked}},
    ]
    out = tmp_path / "out"
    assert _batch(_rows(tmp_path / "requests.jsonl", rows), out) == 2
    with_features, with_frames, video, masked = _results(out)
    assert with_features["status"] == "ok" and len(load_audio(out / with_features["wav"])) == 16000
    assert "shorter than one Synchformer segment" in with_frames["error"]
    assert video["status"] == masked["status"] == "ok"
    assert not np.array_equal(load_audio(out / video["wav"]), load_audio(out / masked["wav"]))  # same seed


@pytest.fixture
def sigint_raises():
    """Python's own SIGINT handler for the test: a process started as a shell's background job (SIGINT ignored) has
    none, and `_thread.interrupt_main` then does nothing."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_ctrl_c_keeps_the_rows_done_and_resume_finishes(capsys, tmp_path, monkeypatch, sigint_raises):
    """A real SIGINT-style interrupt (`_thread.interrupt_main`, a KeyboardInterrupt raised in the main thread by the
    signal machinery) as the second row starts, once the first is in results.jsonl: no traceback, no half-written
    output, exit 130; --resume then skips the row done and dubs the rest. The interrupt is sent from the main thread
    at the row's start (a watcher thread raced the row on a loaded machine)."""
    import cinedub_diffusers.commands.batch as batch_command

    make_test_video(tmp_path / "scene.mp4", seconds=1.0, size=(64, 48))
    rows = [{"id": f"row{i}", "video_path": "scene.mp4", "trans_cap": SPEECH} for i in range(2)]
    requests, out = _rows(tmp_path / "requests.jsonl", rows), tmp_path / "out"
    run_row, calls = batch_command._run_row, []

    def interrupted_second_row(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            assert (out / "results.jsonl").read_text().count("\n") == 1  # the first row is on disk
            _thread.interrupt_main()  # delivered at the next bytecode of the real row below
        return run_row(*args, **kwargs)

    monkeypatch.setattr(batch_command, "_run_row", interrupted_second_row)
    assert _batch(requests, out) == 130
    monkeypatch.undo()
    err = capsys.readouterr().err
    assert "interrupted: 1 of 2 rows dubbed this run" in err and "rerun with --resume" in err, err
    assert "Traceback" not in err
    done = _results(out)
    assert [(r["id"], r["status"]) for r in done] == [("row0", "ok")]
    assert sorted(p.name for p in out.iterdir()) == ["results.jsonl", "row0.dubbed.mp4", "row0.wav"]  # no partial

    assert _batch(requests, out) == 1  # results.jsonl from the interrupted run: --resume or --overwrite
    assert "pass --resume to continue it or --overwrite" in capsys.readouterr().err
    assert _batch(requests, out, "--resume") == 0
    assert "2 of 2 rows dubbed (1 done before)" in capsys.readouterr().out
    results = _results(out)
    assert [(r["id"], r["status"]) for r in results] == [("row0", "ok"), ("row1", "ok")] and results[0] == done[0]
