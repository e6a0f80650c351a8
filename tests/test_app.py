"""`cinedub app`: the web page served on 127.0.0.1 with tiny-random, called through `gradio_client` as a user's script
would, and driven in a real browser (headless Chromium, Debian's `chromium` and `chromedriver`, via Selenium).

One server per module (two dubs at once, as `cinedub app --concurrency 2`), its Gradio cache in a folder of its own
so that what a dub leaves behind can be counted; it is shut down at the end of the module.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile

pytest.importorskip("gradio", reason='the app extra: pip install "cinedub-diffusers[app]"')

from gradio_client import Client, handle_file  # noqa: E402
from gradio_client.exceptions import AppError  # noqa: E402

from _media_corpus import decoded_audio, decoded_video  # noqa: E402
from cinedub_diffusers import app as web_app  # noqa: E402
from cinedub_diffusers.cli import main  # noqa: E402
from cinedub_diffusers.testing import make_test_video  # noqa: E402

TRANSCRIPT = "A man says: <S>Hello there.<E>"
RELEASED = next(iter(web_app.SCHEDULERS))
WAIT = 120  # seconds: the longest any call here may take


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """(url, Gradio's cache folder, the folder of the test clips) of the app on 127.0.0.1, two dubs at once."""
    root = tmp_path_factory.mktemp("app")
    cache, media = root / "gradio", root / "media"
    media.mkdir()
    make_test_video(media / "clip.mp4", seconds=2.0)
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("GRADIO_TEMP_DIR", str(cache))
        demo = web_app.build_app("tiny-random", concurrency=2)
        port = _free_port()
        web_app.launch(demo, "127.0.0.1", port, prevent_thread_lock=True, quiet=True)
        try:
            yield f"http://127.0.0.1:{port}/", cache, media
        finally:
            demo.close()


@pytest.fixture
def client(server, tmp_path):
    return Client(server[0], download_files=str(tmp_path / "downloads"), verbose=False)


def _dub(client: Client, video: Path, transcript: str = TRANSCRIPT, seed: int = 3, **options):
    values = {"subtitles": None, "sound_prompt": "", "voices": [], "steps": 4, "guidance": None, "scheduler": RELEASED}
    values["voices_from_video"] = False
    values.update(options)
    return client.submit(handle_file(str(video)), transcript, seed=seed, api_name="/dub", **values)


def _files(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*") if p.is_file()}


def _check_video(dubbed: str, source: Path) -> None:
    """The input's frames, every one, in order, and audio as long as the video."""
    got, want = decoded_video(Path(dubbed)), decoded_video(source)
    assert got["error"] is None and got["frames"] == want["frames"] and got["columns"] == want["columns"]
    assert abs(decoded_audio(Path(dubbed))["seconds"] - 2.0) < 0.07  # AAC pads its last frame


def test_a_dub_through_the_api_returns_the_video_its_wav_a_spectrogram_and_the_seed(server, client):
    _, cache, media = server
    before = _files(cache)
    video, wav, image, seed = _dub(client, media / "clip.mp4", seed=3).result(timeout=WAIT)
    _check_video(video, media / "clip.mp4")
    assert soundfile.info(wav).duration == pytest.approx(2.0, abs=1e-3)
    assert Path(image).suffix == ".png" and Path(image).stat().st_size > 1000
    assert seed == 3
    # a finished dub leaves only what Gradio serves: the upload, the wav and dubbed video, the spectrogram
    added = {p.name for p in _files(cache) - before} - {"clip.mp4"}  # the upload, unless an earlier test made it
    assert sorted(added) == ["clip.dubbed.mp4", "clip.wav", "image.png"]


def test_two_dubs_at_once_both_get_their_own_results(server, client):
    clip = server[2] / "clip.mp4"
    alone = soundfile.read(_dub(client, clip, seed=4).result(timeout=WAIT)[1])[0]
    jobs = [_dub(client, clip, seed=seed, scheduler=scheduler) for seed, scheduler in ((4, RELEASED), (5, "DDIM"))]
    results = [job.result(timeout=WAIT) for job in jobs]
    assert [r[3] for r in results] == [4, 5]
    for video, *_ in results:
        _check_video(video, clip)
    first, second = (soundfile.read(r[1])[0] for r in results)
    np.testing.assert_allclose(first, alone, atol=1e-5)  # the same as dubbed alone: no state shared with the other
    assert np.abs(first - second).max() > 1e-3


def test_subtitles_upload_dubs_through_the_long_form_pipeline(server, client, tmp_path):
    subtitles = tmp_path / "scene.srt"
    subtitles.write_text("1\n00:00:00,200 --> 00:00:01,500\nANNA: Hello there.\n")
    video, wav, _, _ = _dub(client, server[2] / "clip.mp4", "", subtitles=handle_file(str(subtitles))).result(WAIT)
    _check_video(video, server[2] / "clip.mp4")
    assert soundfile.info(wav).duration == pytest.approx(2.0, abs=1e-3)


def test_the_progress_follows_the_sampler_steps(server, client):
    job = _dub(client, server[2] / "clip.mp4", steps=60)
    seen, deadline = set(), time.monotonic() + WAIT
    while not job.done() and time.monotonic() < deadline:
        for unit in job.status().progress_data or []:
            if unit.length == 60:
                seen.add(unit.index)
        time.sleep(0.02)
    job.result(timeout=WAIT)
    assert seen and max(seen) > 0, "no progress of the 60 denoising steps was reported"


def test_a_bad_video_is_the_clis_one_line_error_and_leaves_nothing(server, client, tmp_path, monkeypatch, capsys):
    cache = server[1]
    bad = tmp_path / "bad.mp4"
    bad.write_text("not a video")
    monkeypatch.chdir(tmp_path)
    assert main(["dub", "bad.mp4", "--transcript", TRANSCRIPT, "--model", "tiny-random"]) == 1
    cli_line = capsys.readouterr().err.strip()
    assert cli_line.startswith("error: video: bad.mp4: ") and "\n" not in cli_line
    before = _files(cache)
    with pytest.raises(AppError) as caught:
        _dub(client, bad).result(timeout=WAIT)
    assert f"error: {caught.value}" == cli_line
    assert {p.name for p in _files(cache) - before} <= {"bad.mp4"}  # Gradio's copy of the upload, nothing of ours


def test_voices_from_the_video_through_the_page(server, client, tmp_path, monkeypatch, capsys):
    """The page's "take each voice from the video" box is `cinedub dub --voices-from-video`: a speaker the track has
    too little speech of is the CLI's one-line refusal; a CineDub-Synth scene's speaker is cloned from its track."""
    subtitles = tmp_path / "scene.srt"
    subtitles.write_text("1\n00:00:00,200 --> 00:00:01,500\nANNA: Bonjour.\n")
    monkeypatch.chdir(server[2])  # the test clip's track is a 440 Hz tone: no speech to clone
    argv = ["dub", "clip.mp4", "--transcript-file", str(subtitles), "--voices-from-video", "--model", "tiny-random"]
    assert main([*argv, "--out", str(tmp_path / "cli")]) == 1
    cli_line = capsys.readouterr().err.strip()
    assert "ANNA" in cli_line and "\n" not in cli_line
    with pytest.raises(AppError) as caught:
        _dub(client, server[2] / "clip.mp4", "", subtitles=handle_file(str(subtitles)), voices_from_video=True).result(
            timeout=WAIT
        )
    assert f"error: {caught.value}" == cli_line.replace(str(subtitles), subtitles.name)

    from cinedub_diffusers.synthetic import SynthOptions, generate_clip

    row = generate_clip(1, 2, SynthOptions(speakers=(1, 1), duration=(13.0, 15.0), tasks=("v2sa",)), tmp_path)
    cues = []
    for n, segment in enumerate(row["segments"], 1):  # the scene's true speech, said in French
        start, end = (f"00:00:{t:06.3f}".replace(".", ",") for t in (segment["start"], segment["end"]))
        cues.append(f"{n}\n{start} --> {end}\n{segment['speaker']}: Bonjour.\n")
    subtitles.write_text("\n".join(cues))
    before = _files(server[1])
    video, wav, _, _ = _dub(
        client, tmp_path / row["video_path"], "", subtitles=handle_file(str(subtitles)), voices_from_video=True
    ).result(timeout=WAIT)
    assert soundfile.info(wav).duration == pytest.approx(row["dur"], abs=0.05)
    cloned = [p for p in _files(server[1]) - before if p.parent.name == "voices"]  # beside the dub, on the server
    assert sorted(p.name for p in cloned) == [f"{row['speakers'][0]['id']}.wav", "voices.json"]


@pytest.mark.parametrize(
    ("transcript", "options", "message"),
    [
        ("Hello.", {}, "--transcript: no <S>...<E> utterance in 'Hello.'"),
        ("@/etc/hostname", {}, "--transcript: no <S>...<E> utterance in '@/etc/hostname'"),  # never read from disk
        (TRANSCRIPT, {"steps": 2.5}, "--steps: must be a whole number, got '2.5'"),
        (TRANSCRIPT, {"seed": 2**64}, "--seed: must be within 0 to 2**64 - 1"),
        (TRANSCRIPT, {"steps": 0}, "Value 0 is less than minimum value 1."),  # Gradio's own check of the slider
        ("", {}, "give a transcript (--transcript), a sound caption (--sound-prompt), or both"),
    ],
)
def test_bad_inputs_are_one_line_messages_naming_the_flag(server, client, transcript, options, message):
    with pytest.raises(AppError) as caught:
        _dub(client, server[2] / "clip.mp4", transcript, **options).result(timeout=WAIT)
    assert str(caught.value).startswith(message) and "\n" not in str(caught.value)


def test_a_dub_that_fails_while_writing_removes_its_outputs(server, client, monkeypatch):
    """The dub writes both outputs, then fails (a full disk, say): its folder goes, the error is one line."""
    real = web_app.dub_video

    def fails_after_writing(pipe, request, args):
        real(pipe, request, args)
        assert request.wav_path.is_file() and request.mp4_path.is_file()
        raise OSError(f"{request.wav_path}: No space left on device")

    monkeypatch.setattr(web_app, "dub_video", fails_after_writing)
    before = _files(server[1])
    with pytest.raises(AppError, match=r"^clip\.wav: No space left on device$"):
        _dub(client, server[2] / "clip.mp4").result(timeout=WAIT)
    assert not _files(server[1]) - before  # the upload was there already: nothing new is left


def test_the_page_helpers():
    assert web_app.speaker_line("", "Anna", "a woman with a low voice", "Hi.") == (
        "A woman with a low voice says: <S>Hi.<E>"
    )
    assert web_app.speaker_line("A man says: <S>Yes.<E>", "Anna", "", "No.") == (
        "A man says: <S>Yes.<E> Anna says: <S>No.<E>"
    )
    with pytest.raises(ValueError, match="needs what is said"):
        web_app.speaker_line("", "Anna", "", " ")
    describe = web_app.CineDubApp.describe_task
    assert describe(TRANSCRIPT, None, "") == "v2s: speech"
    assert describe("", None, "rain") == "v2a: sound effects"
    assert describe(TRANSCRIPT, None, "rain") == "v2sa: speech and sound effects"
    image = web_app.spectrogram(np.sin(np.arange(16000) * 0.3), 16000)
    assert image.shape == (256, 768, 3) and image.dtype == np.uint8


def test_each_request_gets_its_own_scheduler_over_shared_components(server):
    from cinedub_diffusers.testing import tiny_pipeline

    pipe = tiny_pipeline()
    for name in web_app.SCHEDULERS:
        own = web_app.request_pipeline(pipe, name)
        assert own is not pipe and own.scheduler is not pipe.scheduler and own.transformer is pipe.transformer
    assert type(web_app.request_pipeline(pipe, RELEASED).scheduler) is type(pipe.scheduler)
    assert type(web_app.request_pipeline(pipe, "UniPC").scheduler).__name__ == "UniPCMultistepScheduler"
    with pytest.raises(ValueError, match="scheduler 'nope': choose one of"):
        web_app.request_pipeline(pipe, "nope")


def test_cinedub_app_without_gradio_is_one_line_naming_the_extra(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "gradio", None)  # find_spec and import both see no gradio
    assert main(["app"]) == 1
    assert capsys.readouterr().err == (
        'error: gradio is not installed (cinedub app needs it): pip install "cinedub-diffusers[app]"\n'
    )


def test_cinedub_help_and_app_help_import_no_gradio():
    code = (
        "import sys, contextlib, io\nfrom cinedub_diffusers.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
        "    main(['app', '--help'])\n"
        "print(sorted(m for m in ('gradio', 'torch') if m in sys.modules))"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"


def _chromium() -> tuple[str, str]:
    found = shutil.which("chromium"), shutil.which("chromedriver")
    if not all(found):
        message = "headless Chromium: apt-get install chromium chromium-driver (scripts/setup.sh does)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return found


def test_a_browser_uploads_a_clip_types_a_transcript_dubs_and_sees_the_video(server, tmp_path):
    """Headless Chromium: upload, type, Dub, wait for the player, then one click dubs again with another seed; the
    screenshot goes to tmp_path (and to $CINEDUB_APP_SCREENSHOT when set: docs/app_screenshot.png is made so)."""
    pytest.importorskip("selenium", reason="the dev extra's browser driver")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    browser, driver = _chromium()
    options = webdriver.ChromeOptions()
    options.binary_location = browser
    for argument in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1280,1000"):
        options.add_argument(argument)
    page = webdriver.Chrome(service=Service(driver), options=options)
    text = lambda selector: page.find_element(By.CSS_SELECTOR, selector)  # noqa: E731
    try:
        page.get(server[0])
        wait = WebDriverWait(page, WAIT)
        wait.until(lambda _: page.find_elements(By.CSS_SELECTOR, "#dub-button"))
        text("#video-input input[type=file]").send_keys(str(server[2] / "clip.mp4"))
        wait.until(lambda _: "2.00 s at 25 fps" in text("#video-info").text)
        text("#transcript textarea").send_keys(TRANSCRIPT)
        wait.until(lambda _: text("#task textarea, #task input").get_attribute("value") == "v2s: speech")
        text("#dub-button").click()
        wait.until(lambda _: page.find_elements(By.CSS_SELECTOR, "#result-video video[src*='clip.dubbed.mp4']"))
        wait.until(lambda _: text("#used-seed input").get_attribute("value") == "0")
        page.execute_script("window.scrollTo(0, 0)")
        height = page.execute_script("return document.documentElement.scrollHeight")
        page.set_window_size(1280, min(height + 160, 2400))  # the whole page, buttons included
        shot = tmp_path / "app.png"
        assert page.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
        text("#again-button").click()  # "again with another seed": one click draws a seed and dubs with it
        wait.until(lambda _: text("#used-seed input").get_attribute("value") not in ("", "0"))
    finally:
        page.quit()
    if os.environ.get("CINEDUB_APP_SCREENSHOT"):
        from PIL import Image

        with Image.open(shot) as image:  # a palette PNG: a few hundred KB -> well under 300 KB
            image.convert("RGB").quantize(64).save(os.environ["CINEDUB_APP_SCREENSHOT"], optimize=True)
